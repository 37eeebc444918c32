"""Reference tags surveyed from the video (shakecam/survey.py, docs/survey.md).

- synthetic geometry: known tags projected through known cameras, corner noise -> the
  surveyed centres against the truth, in the frame the survey defines (no alignment);
- the frame convention: z towards the structure, x along the table's first swing, origin at
  the reference tags' centroid; the fallback without motion warns;
- campaign.yaml's list form and its validation;
- tiny-independent (an independent simulator): the sync step surveys the reference tags.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from shakecam.campaign import load_campaign
from shakecam.errors import CampaignError
from shakecam.geometry import CameraModel, project_points
from shakecam.survey import survey_tags

from conftest import DATA, look_at

TAG_MM = 40.0
K = np.array([[1100.0, 0.0, 640.0], [0.0, 1100.0, 360.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])


def _look_at(centre, target) -> CameraModel:
    return look_at(centre, target, K, DIST)


def _tag_corners(centre, eu, ev, size=TAG_MM) -> np.ndarray:
    h = size / 2
    return np.array([centre + h * (a * eu + b * ev) for a, b in ((-1, 1), (1, 1), (1, -1), (-1, -1))])


def _scene(seed=0, motion_dir_deg=0.0, first_swing=1.0, n_cams=3):
    """Reference tags on the table (z = 0, various yaws), tracked tags on a face y = -60,
    cameras in front and above; the table moves along ``motion_dir_deg`` in its plane."""
    rng = np.random.default_rng(seed)
    ref = {}
    for k, (x, y) in enumerate([(-300, -150), (-150, -170), (0, -140), (150, -160), (300, -150),
                                (-300, -260), (-100, -250), (100, -270), (300, -250), (0, -330)]):
        yaw = rng.uniform(0, 2 * np.pi)
        eu = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        ref[10 + k] = (np.array([x, y, 0.0]) + rng.normal(0, 2, 3) * [1, 1, 0], eu, np.cross([0, 0, 1.0], eu))
    tracked = {}
    for k, (x, z, lvl) in enumerate([(-60, 30, 0), (60, 30, 0), (-60, 250, 1), (60, 250, 1), (-60, 470, 2)]):
        tracked[k] = (np.array([x, -60.0, z]), np.array([1.0, 0, 0]), np.array([0.0, 0, -1.0]), lvl)
    cams = {}
    for i, cx in enumerate(np.linspace(-500, 500, n_cams)):
        cams[f"cam{i + 1}"] = _look_at(np.array([cx, -1400.0, 800.0 + 50 * i]), np.array([0.0, -150, 150]))
    a = np.radians(motion_dir_deg)
    direction = np.array([np.cos(a), np.sin(a), 0.0]) * first_swing
    return ref, tracked, cams, direction


def _observe(ref, tracked, cams, direction, noise_px=0.05, seed=1, n_rest=20, n_move=120, fps=30.0):
    rng = np.random.default_rng(seed)
    tags = {**{t: v for t, v in ref.items()}, **{t: v[:3] for t, v in tracked.items()}}
    table = set(ref) | {t for t, v in tracked.items() if v[3] == 0}
    corners, motion = {}, {}
    for name, cam in cams.items():
        corners[name] = {}
        rows = []
        for tid, (c, eu, ev) in tags.items():
            uv = project_points(_tag_corners(c, eu, ev), cam)
            corners[name][tid] = uv + rng.normal(0, noise_px / np.sqrt(n_rest), uv.shape)
            if tid not in table:
                continue
            f = np.arange(n_rest + n_move)
            tt = f / fps
            amp = np.where(f < n_rest, 0.0, 8.0 * np.sin(2 * np.pi * 1.5 * (tt - n_rest / fps)))
            p = project_points(c + amp[:, None] * direction, cam) + rng.normal(0, noise_px, (f.size, 2))
            rows.append(pd.DataFrame({"tag_id": tid, "frame": f, "u": p[:, 0], "v": p[:, 1], "time_s": tt,
                                      "rest": f < n_rest}))
        motion[name] = pd.concat(rows, ignore_index=True)
    return corners, motion


def _survey(ref, tracked, cams, direction, **kw):
    corners, motion = _observe(ref, tracked, cams, direction, **kw)
    intr = {n: (c.K, c.dist) for n, c in cams.items()}
    return survey_tags(intr, corners, TAG_MM, sorted(ref), {t: v[3] for t, v in tracked.items()}, motion)


def _truth_in_survey_frame(ref, tracked, direction):
    """Truth positions in the survey's convention: z up, x along the first swing, origin at the centroid."""
    x = direction / np.linalg.norm(direction)
    R = np.vstack([x, np.cross([0, 0, 1.0], x), [0, 0, 1.0]])
    origin = np.mean([v[0] for v in ref.values()], axis=0)
    return ({t: R @ (v[0] - origin) for t, v in ref.items()}, {t: R @ (v[0] - origin) for t, v in tracked.items()})


def test_synthetic_survey_recovers_the_tags_in_the_defined_frame():
    ref, tracked, cams, direction = _scene()
    res = _survey(ref, tracked, cams, direction)
    truth_ref, truth_trk = _truth_in_survey_frame(ref, tracked, direction)
    err = np.array([res.reference_mm[t] - truth_ref[t] for t in ref])
    rms = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    # 0.05 px corner noise on ~30 px tags at ~1.6 m: the frame costs a few 0.01 mm
    assert rms < 0.15, rms
    std = np.array([res.reference_std_mm[t] for t in ref])
    # the stated std explains the errors (a 3-sigma band, per coordinate)
    assert np.all(np.abs(err) < 4 * std + 0.01), (err, std)
    assert np.all(std < 0.3)
    trk_err = np.array([res.tracked_mm[t] - truth_trk[t] for t in tracked])
    assert np.sqrt(np.mean(np.sum(trk_err ** 2, axis=1))) < 0.5
    assert res.residual_rms_px < 0.1
    # motion plane: the tracked tags' face y = -60 (in the survey frame: y of the truth)
    assert abs(res.motion_plane_point[1] - truth_trk[0][1]) < 0.3
    np.testing.assert_allclose(res.motion_plane_normal, [0, 1, 0])
    assert res.warnings == []
    assert res.frame["motion"]["cross_motion_ratio"] < 0.05


def test_frame_follows_the_first_swing_and_the_structure():
    # the table moves along 30 deg in its plane, first swing negative: x = -(cos 30, sin 30)
    ref, tracked, cams, direction = _scene(seed=3, motion_dir_deg=30.0, first_swing=-1.0, n_cams=2)
    res = _survey(ref, tracked, cams, direction, noise_px=0.02)
    truth_ref, truth_trk = _truth_in_survey_frame(ref, tracked, direction)
    err = np.array([res.reference_mm[t] - truth_ref[t] for t in ref])
    assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.1
    # origin at the reference tags' centroid, on the table plane
    np.testing.assert_allclose(np.mean(list(res.reference_mm.values()), axis=0), 0.0, atol=1e-6)
    # z towards the structure: tracked tags above the table
    assert all(p[2] > 0 for p in res.tracked_mm.values())
    # the cameras' centres in the surveyed frame match theirs in the truth, rotated the same way
    x = direction / np.linalg.norm(direction)
    R = np.vstack([x, np.cross([0, 0, 1.0], x), [0, 0, 1.0]])
    origin = np.mean([v[0] for v in ref.values()], axis=0)
    for name, cam in cams.items():
        np.testing.assert_allclose(res.cameras[name].centre_mm(), R @ (cam.centre_mm() - origin), atol=2.0)


def test_without_motion_the_frame_falls_back_and_warns():
    ref, tracked, cams, direction = _scene(seed=5, n_cams=2)
    corners, _ = _observe(ref, tracked, cams, direction)
    intr = {n: (c.K, c.dist) for n, c in cams.items()}
    res = survey_tags(intr, corners, TAG_MM, sorted(ref), {t: v[3] for t, v in tracked.items()}, None)
    assert any("x direction" in w for w in res.warnings)
    assert "image x axis" in res.frame["x"]
    # still a rigid copy of the truth: distances between tags are kept
    ids = sorted(ref)
    d_s = np.linalg.norm(res.reference_mm[ids[0]] - res.reference_mm[ids[-1]])
    d_t = np.linalg.norm(ref[ids[0]][0] - ref[ids[-1]][0])
    assert abs(d_s - d_t) < 0.3


def test_cameras_without_a_shared_tag_cannot_be_chained():
    ref, tracked, cams, direction = _scene(seed=2, n_cams=2)
    corners, _ = _observe(ref, tracked, cams, direction)
    ids = sorted(ref)
    corners["cam1"] = {t: v for t, v in corners["cam1"].items() if t in ids[:5]}
    corners["cam2"] = {t: v for t, v in corners["cam2"].items() if t in ids[5:]}
    intr = {n: (c.K, c.dist) for n, c in cams.items()}
    with pytest.raises(ValueError, match="share no tag"):
        survey_tags(intr, corners, TAG_MM, ids, {}, None)


# --------------------------------------------------------------------------- campaign.yaml
def _campaign_copy(tmp_path, edit) -> "object":
    dst = tmp_path / "c"
    shutil.copytree(DATA / "tiny-independent", dst, ignore=shutil.ignore_patterns("videos"))
    (dst / "videos").mkdir()
    for v in (DATA / "tiny-independent" / "videos").iterdir():
        (dst / "videos" / v.name).symlink_to(v)
    doc = yaml.safe_load((dst / "campaign.yaml").read_text())
    edit(doc)
    (dst / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst


def _ids_only(doc):
    doc["reference_tags"] = sorted(int(k) for k in doc["reference_tags"])


def test_campaign_list_form_needs_a_survey(tmp_path):
    c = load_campaign(_campaign_copy(tmp_path, _ids_only))
    assert c.reference_survey and not c.motion_plane_estimated
    assert sorted(c.reference_tags) == list(range(10, 22))
    assert all(np.all(np.isnan(v)) for v in c.reference_tags.values())
    np.testing.assert_allclose(c.motion_plane_normal, [0, 1, 0])


def test_campaign_mapping_form_unchanged():
    c = load_campaign(DATA / "tiny-independent")
    assert not c.reference_survey and not c.motion_plane_estimated
    np.testing.assert_allclose(c.reference_tags[10], [-240.0, -150.0, 0.0])


def test_motion_plane_left_out_only_with_a_survey(tmp_path):
    def both(doc):
        _ids_only(doc)
        del doc["motion_plane"]

    c = load_campaign(_campaign_copy(tmp_path / "a", both))
    assert c.motion_plane_estimated and np.all(np.isnan(c.motion_plane_point))
    with pytest.raises(CampaignError, match="motion_plane"):
        load_campaign(_campaign_copy(tmp_path / "b", lambda d: d.pop("motion_plane")))


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.update(reference_tags=[10, 11]), "at least 3"),
    (lambda d: d.update(reference_tags=[10, 11, "x"]), r"reference_tags\[2\]"),
    (lambda d: d.update(reference_tags=[10, 11, 11, 12]), "listed twice"),
    (lambda d: d.update(reference_tags=[10, 11, 12, 13.5]), "integer"),
    (lambda d: (_ids_only(d), d["cameras"].pop("cam2")), ">= 2 cameras"),
])
def test_campaign_list_form_errors(tmp_path, edit, match):
    with pytest.raises(CampaignError, match=match):
        load_campaign(_campaign_copy(tmp_path, edit))


# ----------------------------------------------------------------------- tiny-independent
@pytest.fixture(scope="session")
def tiny_surveyed(tmp_path_factory):
    """tiny-independent with its reference coordinates and motion plane removed: detect + sync."""
    from shakecam.params import load_params
    from shakecam.steps.detect import detect_step
    from shakecam.steps.sync import sync_step

    def strip(doc):
        _ids_only(doc)
        del doc["motion_plane"]

    root = tmp_path_factory.mktemp("survey")
    campaign = _campaign_copy(root, strip)
    results = root / "results"
    params = load_params(None)
    for cam in ("cam1", "cam2"):
        detect_step(campaign, results, cam, params, progress=False)
    sync_step(campaign, results, params)
    return campaign, results


@pytest.mark.slow
def test_tiny_independent_survey_against_truth(tiny_surveyed):
    campaign, results = tiny_surveyed
    poses = json.loads((results / "poses.json").read_text())
    survey = poses["cam1"]["survey"]
    assert survey == poses["cam2"]["survey"]
    scene = json.loads((DATA / "tiny-independent" / "truth" / "scene.json").read_text())
    ids = sorted(int(k) for k in survey["reference_tags_mm"])
    assert ids == list(range(10, 22))
    A = np.array([survey["reference_tags_mm"][str(i)] for i in ids])
    B = np.array([scene["tags"][str(i)]["centre_mm"] for i in ids])
    B0 = B - B.mean(axis=0)
    # the truth's frame has the survey's convention (z up, the first swing +x): no rotation needed
    direct = np.sqrt(np.mean(np.sum((A - B0) ** 2, axis=1)))
    # scale: the detector's quads of these 17-25 px tags are ~0.9 % small (measured against the
    # truth's projected corners); refitted on BT.709-linearised rest frames ~0.4 % small, so the
    # survey comes out ~0.5 % large (docs/survey.md)
    scale = np.sqrt(np.sum(B0 ** 2) / np.sum(A ** 2))
    assert 0.990 < scale < 0.999, scale
    assert survey["frame"]["corners"]["tags_refitted"] == {"cam1": 18, "cam2": 18}
    # the frame: the best rotation from the survey's frame onto the truth's is small
    U, _, Vt = np.linalg.svd(A.T @ B0)
    R = (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle < 0.2, angle
    shape = np.sqrt(np.mean(np.sum((scale * A @ R.T - B0) ** 2, axis=1)))
    assert shape < 0.3, shape
    assert direct < 1.3, direct
    assert survey["residual_rms_px"] < 0.1
    # the estimated motion plane: the tracked tags' face, normal y
    assert survey["motion_plane"]["normal"] == [0.0, 1.0, 0.0]
    tracked_y = scene["tags"]["0"]["centre_mm"][1] - B.mean(axis=0)[1]
    assert abs(survey["motion_plane"]["point"][1] - tracked_y) < 1.5
    assert survey["warnings"] == []
    # the poses fitted to the surveyed tags reproject them well
    assert poses["cam1"]["reprojection_rms_px"] < 0.1 and poses["cam2"]["reprojection_rms_px"] < 0.1
