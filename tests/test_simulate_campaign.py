"""The simulator writes a complete campaign in the contract format, with honest truth.

One smoke campaign is simulated per module (fixture); the checks read it like
the pipeline would (PyAV, pupil-apriltags) and compare with truth/.
"""

from __future__ import annotations

import json
from fractions import Fraction

import av
import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from shakecam.simulate import SCENARIOS, build_world, frame_noise_rng, simulate_campaign
from shakecam.simulate.render import CameraRenderer
from shakecam.transfer import bt709_inverse_oetf, bt709_oetf

pytest.importorskip("pupil_apriltags")


def _detector():
    """The project's long-lived, teardown-safe pupil-apriltags detector (freeing one can corrupt memory)."""
    from shakecam.detect import get_detector

    return get_detector("tag25h9", quad_decimate=1.0)


@pytest.fixture(scope="module")
def smoke(smoke_campaign):
    """The session's smoke campaign (tests/conftest.py simulates it once)."""
    return smoke_campaign


def _decode_gray(path, k: int) -> np.ndarray:
    with av.open(str(path)) as c:
        for i, fr in enumerate(c.decode(video=0)):
            if i == k:
                return fr.to_ndarray(format="gray")
    raise IndexError(k)


def _json(path):
    return json.loads(path.read_text())


def test_scenarios_are_registered():
    assert {"demo", "smoke", "rolling"} <= set(SCENARIOS)


def test_campaign_yaml_follows_the_contract(smoke):
    doc = yaml.safe_load((smoke / "campaign.yaml").read_text())
    assert list(doc) == [
        "name", "tag_family", "tag_size_mm", "cameras", "sync", "rest_window_s", "reference_tags", "tracked_tags", "motion_plane", "lvdt",
    ]
    assert doc["tag_family"] == "tag25h9" and isinstance(doc["tag_size_mm"], float)
    assert doc["sync"] == {"reference": "cam1", "method": "audio"}
    for name, cam in doc["cameras"].items():
        assert (smoke / cam["video"]).is_file()
        assert set(cam["intrinsics"]) == {"fx", "fy", "cx", "cy", "distortion"}
        assert all(isinstance(cam["intrinsics"][k], float) for k in ("fx", "fy", "cx", "cy"))
        assert len(cam["intrinsics"]["distortion"]) == 5
        assert cam["exposure_s"] > 0 and cam["rolling_shutter_readout_s"] >= 0
    ref = np.array(list(doc["reference_tags"].values()), float)
    assert ref.shape[0] >= 12 and ref.shape[1] == 3
    assert np.linalg.matrix_rank(ref[:, :2] - ref[:, :2].mean(axis=0)) == 2  # non-collinear
    levels = [t["level"] for t in doc["tracked_tags"].values()]
    assert sorted(set(levels)) == [0, 1, 2] and all(levels.count(l) == 2 for l in set(levels))
    assert not set(doc["tracked_tags"]) & set(doc["reference_tags"])
    assert doc["motion_plane"]["normal"] == [0.0, 1.0, 0.0]
    a, b = doc["rest_window_s"]
    assert 0 <= a < b
    # the project's own loader accepts it
    campaign_mod = pytest.importorskip("shakecam.campaign")
    campaign_mod.load_campaign(smoke / "campaign.yaml")


def test_truth_files(smoke):
    truth = smoke / "truth"
    sync = _json(truth / "sync.json")
    assert sync["cam1"] == {"offset_s": 0.0, "drift_ppm": 0.0}
    assert sync["cam2"]["offset_s"] != 0.0 and sync["cam2"]["drift_ppm"] != 0.0
    cams = _json(truth / "cameras.json")
    for c in cams.values():
        R = np.array(c["R"])
        assert np.array(c["K"]).shape == (3, 3) and len(c["dist"]) == 5 and len(c["t"]) == 3
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    modal = _json(truth / "modal.json")
    assert len(modal["frequencies_hz"]) == len(modal["mode_shapes"]) == 2
    assert modal["frequencies_hz"][0] == pytest.approx(4.0, rel=1e-6)
    motion = pd.read_parquet(truth / "motion.parquet")
    assert list(motion.columns) == ["time_s", "tag_id", "x_mm", "y_mm", "z_mm"]
    doc = yaml.safe_load((smoke / "campaign.yaml").read_text())
    all_ids = {int(i) for i in doc["reference_tags"]} | {int(i) for i in doc["tracked_tags"]}
    assert set(motion.tag_id.unique()) == all_ids
    t = np.sort(motion.loc[motion.tag_id == 0, "time_s"].to_numpy())
    assert np.max(np.diff(t)) <= 1e-3 + 1e-9  # >= 1 kHz
    # reference tags move with the table; at rest in the rest window everything is still
    ref_id = int(next(iter(doc["reference_tags"])))
    m_ref = motion[motion.tag_id == ref_id].set_index("time_s")["x_mm"]
    m_base = motion[motion.tag_id == 4].set_index("time_s")["x_mm"]
    np.testing.assert_allclose(m_ref.to_numpy(), m_base.to_numpy())
    a, b = doc["rest_window_s"]
    rest = motion[(motion.time_s >= a) & (motion.time_s <= b)]
    assert np.abs(rest[["x_mm", "y_mm", "z_mm"]].to_numpy()).max() == 0.0
    assert motion.loc[motion.tag_id == 0, "x_mm"].abs().max() > 10.0  # the roof really moves
    scene = _json(truth / "scene.json")
    for c in scene["cameras"].values():
        assert 0.001 < c["acoustic_delay_s"] < 0.02


def test_videos_have_the_expected_streams(smoke):
    scene = _json(smoke / "truth" / "scene.json")
    for name, info in scene["cameras"].items():
        with av.open(str(smoke / "videos" / f"{name}.mp4")) as c:
            v, a = c.streams.video[0], c.streams.audio[0]
            assert v.codec_context.name in ("h264", "libx264")
            assert v.average_rate == Fraction(30) and (v.width, v.height) == (640, 360)
            assert a.codec_context.name == "aac" and a.codec_context.sample_rate == 48000
            assert a.codec_context.layout.nb_channels == 1
            n = sum(1 for p in c.demux(v) if p.size)
            assert n == info["n_frames"]
        assert info["audio"]["check"]["lag_samples"] == 0
        assert info["audio"]["check"]["first_pts_s"] == 0.0
        assert info["audio"]["check"]["correlation"] > 0.7  # AAC is lossy on the noise-like lab sound


def test_video_decodes_frame_by_frame(smoke):
    scene = _json(smoke / "truth" / "scene.json")
    with av.open(str(smoke / "videos" / "cam2.mp4")) as c:
        pts = [fr.pts for fr in c.decode(video=0)]
        tb = c.streams.video[0].time_base
    assert len(pts) == scene["cameras"]["cam2"]["n_frames"]
    np.testing.assert_allclose(np.array(pts) * float(tb), np.arange(len(pts)) / 30.0, atol=1e-9)  # pts = k / fps


def test_lvdt_is_the_table_on_its_own_clock(smoke):
    lvdt = pd.read_csv(smoke / "reference" / "lvdt.csv")
    assert list(lvdt.columns) == ["time_s", "displacement_mm"]
    scene = _json(smoke / "truth" / "scene.json")
    off = scene["lvdt"]["offset_s"]
    world = build_world("smoke", 0)
    truth = world.motion.displacement_mm(off + lvdt.time_s.to_numpy())[:, 0]
    resid = lvdt.displacement_mm.to_numpy() - truth
    assert np.std(resid) == pytest.approx(scene["lvdt"]["noise_mm"], rel=0.2)
    assert np.abs(truth).max() > 3.0


def _rest_frame_errors(gray, cam_truth, scene, tag_size_mm):
    """Detected corner mean (OpenCV convention) minus projected corner mean, per detected tag."""
    K, D = np.array(cam_truth["K"]), np.array(cam_truth["dist"])
    rvec, _ = cv2.Rodrigues(np.array(cam_truth["R"]))
    t = np.array(cam_truth["t"])
    dets = {d.tag_id: d for d in _detector().detect(gray) if d.hamming == 0}
    errs = {}
    h = 0.5 * tag_size_mm
    for tid, tg in scene["tags"].items():
        d = dets.get(int(tid))
        if d is None:
            continue
        c, u, v = (np.array(tg[k]) for k in ("centre_mm", "eu", "ev"))
        corners = np.array([c - h * u - h * v, c + h * u - h * v, c + h * u + h * v, c - h * u + h * v])
        uv, _ = cv2.projectPoints(corners, rvec, t, K, D)
        errs[int(tid)] = d.corners.mean(axis=0) - 0.5 - uv.reshape(-1, 2).mean(axis=0)
    return errs


def test_rest_frame_detections_match_projected_truth(smoke):
    scene = _json(smoke / "truth" / "scene.json")
    cams = _json(smoke / "truth" / "cameras.json")
    doc = yaml.safe_load((smoke / "campaign.yaml").read_text())
    tracked = {int(i) for i in doc["tracked_tags"]}
    for name in cams:
        sync = scene["cameras"][name]
        offset = _json(smoke / "truth" / "sync.json")[name]["offset_s"]
        a, b = doc["rest_window_s"]
        k = int(np.ceil((0.5 * (a + b) - offset) * sync["fps"]))
        errs = _rest_frame_errors(_decode_gray(smoke / "videos" / f"{name}.mp4", k), cams[name], scene, doc["tag_size_mm"])
        assert tracked <= set(errs), f"{name}: tracked tags missing at rest"
        assert len(errs) >= 15
        e = np.linalg.norm(np.array(list(errs.values())), axis=1)
        assert np.median(e) < 0.1 and e.max() < 0.3, f"{name}: {np.round(e, 3)}"


def test_same_seed_gives_identical_files(tmp_path):
    a = simulate_campaign("smoke", tmp_path / "a", seed=3, progress=False, workers=1, max_frames=12)
    b = simulate_campaign("smoke", tmp_path / "b", seed=3, progress=False, workers=1, max_frames=12)
    for rel in ("campaign.yaml", "truth/motion.parquet", "truth/scene.json", "truth/cameras.json", "reference/lvdt.csv", "videos/cam1.mp4", "videos/cam2.mp4"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    np.testing.assert_array_equal(_decode_gray(a / "videos/cam2.mp4", 11), _decode_gray(b / "videos/cam2.mp4", 11))


def test_rolling_shutter_and_distortion_render_where_the_truth_projects():
    """The remap (distortion) path at rest, and the rolling shutter's row timing under motion."""
    world = build_world("rolling", 0)
    cam = world.cameras[1]
    assert cam.has_distortion and cam.rolling_shutter_readout_s > 0
    r = CameraRenderer(world.scene, cam, world.motion, world.scenario.render)
    luma = r.sensor(r.render_linear(8), frame_noise_rng(0, 1, 8))
    gray = np.clip((luma.astype(np.float32) - 16) * 255 / 219 + 0.5, 0, 255).astype(np.uint8)
    truth = {"K": cam.K, "dist": cam.dist, "R": cam.R, "t": cam.t_mm}
    scene = {"tags": {str(i): {"centre_mm": t.centre_mm, "eu": t.eu_mm, "ev": t.ev_mm} for i, t in world.scene.tags.items()}}
    errs = _rest_frame_errors(gray, truth, scene, world.scene.tag_size_mm)
    assert len(errs) >= 12
    e = np.linalg.norm(np.array(list(errs.values())), axis=1)
    assert np.median(e) < 0.1 and e.max() < 0.3
    # rolling shutter: lower rows are exposed later (row r at readout * r / H)
    t_top = r._sub_times(40, 1, 0.0)[0]
    t_bottom = r._sub_times(40, 1, cam.height_px)[0]
    assert t_bottom - t_top == pytest.approx(cam.rolling_shutter_readout_s * (1 + cam.drift_ppm * 1e-6), rel=1e-9)


def test_transfer_curve_round_trips():
    x = np.linspace(0, 1, 101)
    np.testing.assert_allclose(bt709_inverse_oetf(bt709_oetf(x)), x, atol=1e-12)
