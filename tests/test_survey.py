"""Reference tags surveyed from the video (shakecam/survey.py, docs/survey.md).

- synthetic geometry: known tags projected through known cameras, corner noise -> the
  surveyed centres against the truth, in the frame the survey defines (no alignment);
- the frame convention: z towards the structure, x along the table's first swing, origin at
  the reference tags' centroid; the fallback without motion warns;
- the lenses adjusted with the tags where the rest geometry pins them;
- the rest corners' refit: each camera's blur found from the tags, the template blurred by
  it as a tag's perspective maps it, on renders of foreshortened tags with a narrow quiet zone;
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


def test_lenses_adjusted_where_the_geometry_pins_them():
    # the campaign's lenses calibrated 0.2-0.25 % off in focal length and 1.5-2 px in their
    # principal points (a calibration's usual errors, the demo's simulated ones)
    ref, tracked, cams, direction = _scene()
    corners, motion = _observe(ref, tracked, cams, direction)
    truth_ref, _ = _truth_in_survey_frame(ref, tracked, direction)

    def off(cam, sign):
        K = cam.K.copy()
        K[0, 0] *= 1 + 0.0025 * sign
        K[1, 1] *= 1 + 0.002 * sign
        K[0, 2] += 2.0 * sign
        K[1, 2] -= 1.5
        return K

    intr = {n: (off(c, (-1) ** i), c.dist) for i, (n, c) in enumerate(cams.items())}
    levels = {t: v[3] for t, v in tracked.items()}
    rms = {}
    for refine in (False, True):
        res = survey_tags(intr, corners, TAG_MM, sorted(ref), levels, motion, refine_intrinsics=refine)
        err = np.array([res.reference_mm[t] - truth_ref[t] for t in ref])
        rms[refine] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
    # measured: 0.35 mm with the lenses as given, 0.11 adjusted (corner noise 0.05 px / sqrt(20))
    assert rms[True] < 0.2 < rms[False], rms
    lenses = res.frame["lenses"]
    assert lenses["used"]
    assert res.residual_rms_px < 0.015
    assert any("intrinsics off" in w for w in res.warnings)
    assert not any("before converging" in w for w in res.warnings)
    # the corrections go back towards the true lenses: cam2's fx was 0.25 % short
    assert lenses["cam2"]["change_px"]["fx"] > 0.5 * 0.0025 * cams["cam2"].K[0, 0]


def test_lenses_kept_where_the_geometry_does_not_pin_them():
    # two cameras, the tags 5x smaller in the image: the lens prior dominates, the lenses stay
    ref, tracked, cams, direction = _scene(seed=4, n_cams=2)
    small = {n: CameraModel(K=np.diag([220.0, 220.0, 1.0]) + np.array([[0, 0, 128.0], [0, 0, 72.0], [0, 0, 0]]),
                            dist=np.zeros(5), R=c.R, t=c.t) for n, c in cams.items()}
    corners, motion = _observe(ref, tracked, small, direction, noise_px=0.1)
    intr = {n: (c.K, c.dist) for n, c in small.items()}
    res = survey_tags(intr, corners, TAG_MM, sorted(ref), {t: v[3] for t, v in tracked.items()}, motion,
                      refine_intrinsics=True)
    assert res.frame["lenses"]["used"] is False
    for n, c in small.items():
        np.testing.assert_array_equal(res.cameras[n].K, c.K)


FAMILY = "tag25h9"


def _render_tag(tag_id, side_px, squash, offset_px, psf_px, quiet_cells, fine=8):
    """A tag in linear light, exact geometry: ``side_px`` across, ``squash`` x that down (a tag
    seen obliquely), printed with ``quiet_cells`` of white on a darker surround, blurred by a
    Gaussian PSF, integrated over each pixel, encoded by BT.709 to 8 bits. Returns (gray, corners)."""
    import cv2

    from shakecam.subpixel import ARUCO_DICTIONARIES, code_cells
    from shakecam.transfer import bt709_oetf

    cells = code_cells(FAMILY)
    bits = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[FAMILY]), tag_id,
                                         cells, borderBits=1) > 127
    cell_u, cell_v = side_px / cells, side_px * squash / cells
    size = int(np.ceil(side_px + 2 * quiet_cells * cell_u + 16))
    xs = (np.arange(size * fine) + 0.5) / fine - 0.5  # the fine grid's pixel centres, OpenCV convention
    X, Y = np.meshgrid(xs, xs)
    cu, cv_ = size / 2 + offset_px[0], size / 2 + offset_px[1]
    a, b = (X - cu) / cell_u + cells / 2, (Y - cv_) / cell_v + cells / 2
    inside = (a >= 0) & (a < cells) & (b >= 0) & (b < cells)
    white = np.where(inside, bits[np.clip(b.astype(int), 0, cells - 1), np.clip(a.astype(int), 0, cells - 1)], True)
    paper = (a >= -quiet_cells) & (a < cells + quiet_cells) & (b >= -quiet_cells) & (b < cells + quiet_cells)
    linear = np.where(paper, np.where(white, 0.9, 0.03), 0.25).astype(np.float32)
    linear = cv2.GaussianBlur(linear, (0, 0), psf_px * fine).reshape(size, fine, size, fine).mean(axis=(1, 3))
    gray = np.rint(255 * bt709_oetf(linear)).astype(np.uint8)
    h, k = side_px / 2, side_px * squash / 2
    return gray, np.array([[cu - h, cv_ - k], [cu + h, cv_ - k], [cu + h, cv_ + k], [cu - h, cv_ + k]])


def _edge_shift_px(corners, truth):
    """How far each side of the found square lies outside the true one, across (u) and down (v), px."""
    du = 0.5 * (corners[1, 0] - corners[0, 0] + corners[2, 0] - corners[3, 0]) - (truth[1, 0] - truth[0, 0])
    dv = 0.5 * (corners[3, 1] - corners[0, 1] + corners[2, 1] - corners[1, 1]) - (truth[3, 1] - truth[0, 1])
    return np.array([du, dv]) / 2


def test_refit_finds_foreshortened_tags_true_size_with_a_narrow_quiet_zone():
    # tiny-independent's table tags: 17-24 px, foreshortened to 0.6, 1.25 cells of white
    from shakecam.subpixel import TemplateFitSettings, fit_tag, refine_corners
    from shakecam.survey import REFIT_MARGIN_CELLS, _to_linear, estimate_psf

    rng = np.random.default_rng(0)
    tags = []
    for tid in range(12):
        gray, truth = _render_tag(tid, rng.uniform(17, 24), 0.6, rng.uniform(-0.5, 0.5, 2), 0.75, 1.25)
        tags.append((_to_linear(gray, "bt709"), truth, truth + rng.normal(0, 0.2, truth.shape), tid))
    settings = TemplateFitSettings(margin_cells=REFIT_MARGIN_CELLS)
    psf, rho = estimate_psf([(img, start, tid) for img, _, start, tid in tags], FAMILY, settings)
    # a 0.75 px Gaussian on 1 px pixels: measured 0.91 px as one Gaussian
    assert 0.8 < psf < 1.0 and rho > 0.99, (psf, rho)
    found = np.array([_edge_shift_px(fit_tag(img, start, FAMILY, tid, settings, psf_px=psf)[0], truth)
                      for img, truth, start, tid in tags])
    # the detector's template (isotropic 0.9 px blur, one cell of margin reaching the paper's
    # edge): measured -0.12 px across, +0.01 down (the PSF-mapped one with 0.75 cell of
    # margin: -0.03 / +0.04)
    detector = np.array([_edge_shift_px(refine_corners(img, start, FAMILY, tid), truth)
                         for img, truth, start, tid in tags])
    assert detector[:, 0].mean() < -0.06, detector.mean(axis=0)
    # measured +0.005 / -0.001 px; a tag's own error (its sub-pixel placement) is 0.02-0.03 px
    assert np.all(np.abs(found.mean(axis=0)) < 0.012), found.mean(axis=0)


def test_psf_estimate_follows_the_blur():
    from shakecam.subpixel import TemplateFitSettings
    from shakecam.survey import REFIT_MARGIN_CELLS, _to_linear, estimate_psf

    settings = TemplateFitSettings(margin_cells=REFIT_MARGIN_CELLS)
    found = []
    for psf in (0.4, 1.0):
        rng = np.random.default_rng(1)
        tags = []
        for tid in range(4):
            gray, truth = _render_tag(tid, 22.0, 1.0, rng.uniform(-0.5, 0.5, 2), psf, 2.0)
            tags.append((_to_linear(gray, "bt709"), truth, tid))
        found.append(estimate_psf(tags, FAMILY, settings)[0])
    # a Gaussian on 1 px pixels, seen through the fit's bilinear resampling: measured 0.65, 1.12
    assert 0.5 < found[0] < 0.8 and 1.0 < found[1] < 1.25, found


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
    # scale: the detector's quads of these 17-25 px tags are ~0.6 % small (measured against the
    # truth's projected corners), and the survey with them ~0.8 % large; refitted on BT.709-
    # linearised rest frames with each camera's PSF, within the tags' narrow quiet zone, the
    # survey is 0.06 % large (docs/survey.md)
    scale = np.sqrt(np.sum(B0 ** 2) / np.sum(A ** 2))
    assert 0.9975 < scale < 1.0025, scale
    corners = survey["frame"]["corners"]
    assert corners["tags_refitted"] == {"cam1": 18, "cam2": 18}
    # each camera's blur: 0.74 px
    assert all(0.6 < v < 0.9 for v in corners["psf_px"].values()), corners
    # two 640x360 cameras do not pin the lenses: the campaign's are kept
    assert survey["frame"]["lenses"]["used"] is False
    # the frame: the best rotation from the survey's frame onto the truth's is small
    U, _, Vt = np.linalg.svd(A.T @ B0)
    R = (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T
    angle = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle < 0.2, angle
    shape = np.sqrt(np.mean(np.sum((scale * A @ R.T - B0) ** 2, axis=1)))
    assert shape < 0.3, shape
    # measured 0.45 mm (1.16 before the PSF-mapped refit); rigid 0.23 (1.11)
    assert direct < 0.9, direct
    rigid = np.sqrt(np.mean(np.sum((A @ R.T - B0) ** 2, axis=1)))
    assert rigid < 0.5, rigid
    assert survey["residual_rms_px"] < 0.1
    # the estimated motion plane: the tracked tags' face, normal y
    assert survey["motion_plane"]["normal"] == [0.0, 1.0, 0.0]
    tracked_y = scene["tags"]["0"]["centre_mm"][1] - B.mean(axis=0)[1]
    assert abs(survey["motion_plane"]["point"][1] - tracked_y) < 1.5
    assert survey["warnings"] == []
    # the poses fitted to the surveyed tags reproject them well
    assert poses["cam1"]["reprojection_rms_px"] < 0.1 and poses["cam2"]["reprojection_rms_px"] < 0.1
