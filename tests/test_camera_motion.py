"""A camera that moves during the record (shakecam/camera_motion.py): found, re-posed, its pixels
read in its rest pose; the simulator's bumped camera (slow: simulate, detect, sync, measure)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from conftest import look_at
from shakecam.camera_motion import (DETECTION_BIAS_PX, camera_motion, in_rest_pose_pixels, rotation_shift_roll,
                                    segments_from_json, steady_detections)
from shakecam.geometry import project_points
from shakecam.simulate.scene import bump_rotation

K = np.array([[600.0, 0.0, 321.5], [0.0, 600.0, 181.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.05, 0.02, 0.0, 0.0, 0.0])
FPS = 30.0


def _reference_tags() -> dict[int, np.ndarray]:
    """Tags on the table's top (z = 0) in front of and beside the frame, as the simulator lays them out."""
    xy = [(x, -270.0) for x in np.linspace(-270, 270, 7)] + [(x, -160.0) for x in np.linspace(-180, 180, 5)]
    xy += [(-220.0, 0.0), (220.0, 0.0), (-220.0, 120.0), (220.0, 120.0)]
    return {8 + i: np.array([x, y, 0.0]) for i, (x, y) in enumerate(xy)}


def _camera(azimuth_deg: float):
    az, el, dist = np.radians(azimuth_deg), np.radians(22.0), 1250.0
    target = np.array([0.0, -80.0, 240.0])
    centre = target + dist * np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
    cam = look_at(centre, target, K, DIST)
    return type(cam)(K=K, dist=DIST, R=cam.R, t=cam.t)


def _record(camera, n_frames=240, bump_frame=None, shift_px=(1.6, -1.2), roll_deg=0.1, swing_frames=0, seed=0,
            noise_px=0.02):
    """One camera's reference-tag detections over a record: rest 1 s, 6 s of the table moving along X
    (a few sines, up to ~5 mm), 1 s still; the camera turned from ``bump_frame`` on (over
    ``swing_frames`` frames). Each tag has its own small bias (the detector's pixel locking) and noise."""
    rng = np.random.default_rng(seed)
    tags = _reference_tags()
    t = np.arange(n_frames) / FPS
    moving = (t > 1.0) & (t < 7.0)
    x = moving * (2.5 * np.sin(2 * np.pi * 2.1 * t) + 1.8 * np.sin(2 * np.pi * 3.9 * t + 1.0)
                  + 0.9 * np.sin(2 * np.pi * 5.3 * t + 2.0)) * np.sin(np.pi * np.clip((t - 1.0) / 6.0, 0, 1))
    dR = bump_rotation(K, shift_px, roll_deg)
    rows = []
    bias = {tid: rng.normal(0.0, 0.5 * DETECTION_BIAS_PX, 2) for tid in tags}
    for k in range(n_frames):
        cam = camera
        if bump_frame is not None and k >= bump_frame:
            # a swing: the turn grows over swing_frames frames
            a = min(1.0, (k - bump_frame + 1) / (swing_frames + 1)) if swing_frames else 1.0
            w = a * _rotvec(dR)
            dRk = _rodrigues(w)
            cam = type(camera)(K=K, dist=DIST, R=dRk @ camera.R, t=dRk @ camera.t)
        X = np.array(list(tags.values())) + np.array([x[k], 0.0, 0.0])
        uv = project_points(X, cam)
        for (tid, _), p in zip(tags.items(), uv):
            p = p + bias[tid] + rng.normal(0.0, noise_px, 2)
            rows.append((k, tid, p[0], p[1], k / FPS + 1.0 / 240))
    det = pd.DataFrame(rows, columns=["frame", "tag_id", "u", "v", "tau_s"])
    rest = ((det["tau_s"] > 0.3) & (det["tau_s"] < 0.9)).to_numpy()
    return det, rest, tags, x


def _rotvec(R):
    import cv2

    return cv2.Rodrigues(R)[0].ravel()


def _rodrigues(w):
    import cv2

    return cv2.Rodrigues(np.asarray(w, float).reshape(3, 1))[0]


@pytest.mark.parametrize("azimuth_deg", [-10.0, 24.0])
def test_a_camera_that_never_moved_has_one_segment_and_keeps_its_detections(azimuth_deg):
    cam = _camera(azimuth_deg)
    det, rest, tags, _ = _record(cam)
    m = camera_motion(det, rest, tags, cam, FPS, 240)
    assert not m.moved and len(m.segments) == 1 and len(m.transition_frames) == 0
    seg = m.segments[0]
    assert (seg.first_frame, seg.last_frame) == (0, 239) and seg.camera is cam
    assert steady_detections(det, m, cam) is det  # nothing changes downstream


@pytest.mark.parametrize("azimuth_deg", [-10.0, 24.0])
def test_a_knocked_camera_is_found_at_its_frame_and_re_posed(azimuth_deg):
    """2 px and 0.1 deg during the table's motion: found at its frame, its turn within 0.1 px and
    0.01 deg with the table's X free (a frontal camera tells the two apart by its tags' depth alone),
    within 0.02 px with the table's X known where it is still."""
    cam = _camera(azimuth_deg)
    det, rest, tags, x = _record(cam, bump_frame=120)
    m = camera_motion(det, rest, tags, cam, FPS, 240)
    assert m.moved and len(m.changes) == 1 and len(m.segments) == 2, m.changes
    c = m.changes[0]
    assert (c.last_frame_before, c.first_frame_after) == (119, 120)
    assert c.sigmas > 20
    s1 = m.segments[1]
    assert np.hypot(*(s1.shift_px - [1.6, -1.2])) < 0.1 and abs(s1.roll_deg - 0.1) < 0.01, (s1.shift_px, s1.roll_deg)
    # the table's X known where it is still (the other cameras): the turn alone carries the tags' errors
    t_frame = np.arange(240) / FPS + 1.0 / 240
    still = (t_frame < 0.95) | (t_frame > 7.05)
    m2 = camera_motion(det, rest, tags, cam, FPS, 240,
                       table_x_at=lambda tau: np.where(np.interp(tau, t_frame, still.astype(float)) == 1.0,
                                                       np.interp(tau, t_frame, x), np.nan))
    s2 = m2.segments[1]
    assert s2.n_still >= 20
    assert np.hypot(*(s2.shift_px - [1.6, -1.2])) < 0.02 and abs(s2.roll_deg - 0.1) < 0.005, (s2.shift_px, s2.roll_deg)
    # the later pixels read in the rest pose: a reference tag lands where it was at rest
    steady = steady_detections(det, m2, cam)
    late = steady[(steady["frame"] > 215) & (steady["tag_id"] == 10)][["u", "v"]].to_numpy()
    at_rest = det[rest & (det["tag_id"] == 10).to_numpy()][["u", "v"]].median().to_numpy()
    assert np.all(np.abs(np.median(late, axis=0) - at_rest) < 0.03), (np.median(late, axis=0), at_rest)


def test_a_camera_still_swinging_leaves_a_transition_out():
    cam = _camera(24.0)
    det, rest, tags, _ = _record(cam, bump_frame=120, swing_frames=4)
    m = camera_motion(det, rest, tags, cam, FPS, 240)
    assert len(m.changes) == 1, m.changes
    assert 2 <= len(m.transition_frames) <= 5 and set(m.transition_frames) <= set(range(118, 125)), m.transition_frames
    steady = steady_detections(det, m, cam)
    assert not steady["frame"].isin(m.transition_frames).any()
    assert len(steady) == len(det) - len(m.transition_frames) * len(tags)


def test_a_small_move_below_what_the_detectors_bias_could_fake_is_not_reported():
    cam = _camera(-10.0)  # square-on: the turn along the table's X is the least determined
    det, rest, tags, _ = _record(cam, bump_frame=120, shift_px=(0.05, 0.0), roll_deg=0.0)
    assert not camera_motion(det, rest, tags, cam, FPS, 240).moved


def test_pixels_of_a_turned_camera_read_in_its_rest_pose_exactly():
    rest = _camera(24.0)
    dR = bump_rotation(K, (1.6, -1.2), 0.1)
    turned = type(rest)(K=K, dist=DIST, R=dR @ rest.R, t=dR @ rest.t)
    X = np.array([[x, y, z] for x in (-200, 0, 200) for y in (-250, 0) for z in (0, 300, 600)], float)
    back = in_rest_pose_pixels(project_points(X, turned), turned, rest)
    assert np.max(np.abs(back - project_points(X, rest))) < 1e-6


def test_a_bump_reads_back_as_its_shift_and_roll():
    for shift, roll in [((1.6, -1.2), 0.1), ((0.0, 3.0), -0.4), ((-5.0, 0.0), 0.0)]:
        got_shift, got_roll = rotation_shift_roll(bump_rotation(K, shift, roll), K)
        assert np.allclose(got_shift, shift, atol=1e-9) and abs(got_roll - roll) < 1e-9


def test_the_segments_come_back_from_poses_json():
    cam = _camera(24.0)
    det, rest, tags, _ = _record(cam, bump_frame=120)
    m = camera_motion(det, rest, tags, cam, FPS, 240)
    doc = {**cam.to_json_dict(), "segments": [s.to_json_dict() for s in m.segments],
           "camera_motion": m.to_json_dict(lambda tau: tau + 0.35)}
    back = segments_from_json(doc)
    assert [(s.first_frame, s.last_frame) for s in back.segments] == [(s.first_frame, s.last_frame) for s in m.segments]
    assert np.allclose(back.segments[1].camera.R, m.segments[1].camera.R)
    assert doc["camera_motion"]["changes"][0]["time_s"] == pytest.approx(m.changes[0].tau_s + 0.35)
    pd.testing.assert_frame_equal(steady_detections(det, back, cam), steady_detections(det, m, cam))
    one = {**cam.to_json_dict(), "segments": [m.segments[0].to_json_dict()]}
    assert segments_from_json(one) is None and segments_from_json(cam.to_json_dict()) is None


@pytest.mark.slow
def test_the_simulators_bumped_camera_is_found_and_its_roof_measured_after_it(tmp_path):
    """The bump scenario (cam2 turned by 2 px and 0.1 deg at 4.0 s, during the table's random motion):
    detect, sync, measure in-process. Bounds ~2x of what it measured (2026-12-22, docs/measurement.md):
    found 4 ms after the bump, at its frame; shift 0.014 px and roll 0.003 deg off; the roof's `all`
    x RMSE 0.021 / 0.022 mm before (1.5-4.0 s), 0.024 / 0.018 mm after (4.0-6.5 s); cam2 alone
    0.040 / 0.040 -> 0.036 / 0.037 mm (re-posed and aligned on cam1, measure.segment_offsets; 0.094 /
    0.073 without the alignment); without re-posing cam2 is 4.1 / 3.8 mm off after it."""
    import json
    import shutil

    from conftest import REPO
    from shakecam.evaluate import load_truth_motion
    from shakecam.params import load_params_file
    from shakecam.simulate import simulate_campaign
    from shakecam.steps.detect import detect_step
    from shakecam.steps.measure import measure_step
    from shakecam.steps.sync import sync_step

    from shakecam.evaluate import displacement_errors

    def window_rmse(disp, truth, window):  # {view: {roof tag: x RMSE, mm}}, as bench/bench_camera_bump.py
        t = disp["time_s"].to_numpy()
        e = displacement_errors(disp[(t >= window[0]) & (t < window[1])], truth)
        return {v: {tag: e[v][str(tag)]["rmse_x_mm"] for tag in (0, 1)} for v in ("cam2", "all")}

    BEFORE_S, AFTER_S = (1.5, 4.0), (4.0, 6.5)
    camp = simulate_campaign("bump", tmp_path / "bump", seed=0, progress=False)
    res = tmp_path / "res"
    params = load_params_file(str(REPO / "params.yaml"))
    for cam in ("cam1", "cam2"):
        detect_step(camp, res, cam, params, progress=False)
    sync_step(camp, res, params)
    measure_step(camp, res, params)
    poses = json.loads((res / "poses.json").read_text())
    assert not poses["cam1"]["camera_motion"]["moved"] and len(poses["cam1"]["segments"]) == 1
    changes = poses["cam2"]["camera_motion"]["changes"]
    assert len(changes) == 1, changes
    bump = json.loads((camp / "truth" / "scene.json").read_text())["cameras"]["cam2"]["bump"]
    c = changes[0]
    assert abs(c["time_s"] - bump["time_s"]) < 0.5 and abs(c["first_frame_after"] - bump["first_frame"]) <= 1, c
    assert np.hypot(*(np.asarray(c["shift_px"]) - bump["shift_px"])) < 0.03, c
    assert abs(c["roll_deg"] - bump["roll_deg"]) < 0.005, c

    truth = load_truth_motion(camp / "truth")
    disp = pd.read_parquet(res / "stages" / "measure" / "displacement.parquet")
    before, after = window_rmse(disp, truth, BEFORE_S), window_rmse(disp, truth, AFTER_S)
    for tag in (0, 1):
        assert after["all"][tag] < 0.05 and after["all"][tag] < 1.5 * before["all"][tag], (before, after)
        assert after["cam2"][tag] < 0.1 and after["cam2"][tag] < 1.5 * before["cam2"][tag], (before, after)
    # the same without the re-posing: the rest pose throughout for the measurement
    off = tmp_path / "off"
    shutil.copytree(res, off)
    for p in poses.values():
        p.pop("segments"), p.pop("camera_motion")
    (off / "poses.json").write_text(json.dumps(poses))
    measure_step(camp, off, params)
    stale = window_rmse(pd.read_parquet(off / "stages" / "measure" / "displacement.parquet"), truth, AFTER_S)
    assert min(stale["cam2"].values()) > 1.0, stale


def test_a_camera_without_enough_reference_tags_keeps_its_rest_pose():
    cam = _camera(24.0)
    det, rest, tags, _ = _record(cam, n_frames=60)
    few = det[det["tag_id"] < 11].reset_index(drop=True)  # 3 tags: no frame can be solved
    m = camera_motion(few, rest[(det["tag_id"] < 11).to_numpy()], tags, cam, FPS, 60)
    assert not m.moved and [(s.first_frame, s.last_frame) for s in m.segments] == [(0, 59)]
    assert steady_detections(few, m, cam) is few


def test_a_moved_cameras_later_segment_is_aligned_on_the_unmoved_camera_per_tag():
    """A roof tag moving along X in its plane, seen by an unmoved camera and by one whose later segment,
    read in its rest pose, sits (0.03, -0.02) px off (what a turn through slightly wrong intrinsics
    leaves): segment_offsets finds that offset within 0.008 px (0.01 px noise) although each camera has its own static
    error and the cameras are not frame-locked; with_segment_offsets takes it off that segment only."""
    from shakecam.camera_motion import CameraMotion, PoseSegment
    from shakecam.geometry import ray_plane_intersection
    from shakecam.measure import segment_offsets, with_segment_offsets

    cams = {"cam1": _camera(-10.0), "cam2": _camera(24.0)}
    plane_point, plane_normal = np.array([0.0, -40.0, 0.0]), np.array([0.0, 1.0, 0.0])
    rng = np.random.default_rng(3)
    n, knock, true_offset = 240, 120, np.array([0.03, -0.02])
    tracks = {}
    for name, lag_s, static in (("cam1", 0.0, (0.02, -0.01)), ("cam2", 0.013, (-0.015, 0.02))):
        t = np.arange(n) / FPS + lag_s
        x = (t > 1.0) * (4.0 * np.sin(2 * np.pi * 2.3 * t) + 2.0 * np.sin(2 * np.pi * 4.1 * t + 0.5))
        rows = []
        for tid, z in ((0, 330.0), (1, 200.0)):
            X = np.column_stack([x, np.full(n, -40.0), np.full(n, z)])
            uv = project_points(X, cams[name]) + np.asarray(static) + rng.normal(0.0, 0.01, (n, 2))
            if name == "cam2":
                uv[knock:] += true_offset * (1.0 if tid == 0 else 0.5)
            rows.append(pd.DataFrame({"frame": np.arange(n), "tag_id": tid, "time_s": t, "u": uv[:, 0], "v": uv[:, 1]}))
        tracks[name] = pd.concat(rows, ignore_index=True)
    zero = np.zeros(3)
    segs = [PoseSegment(0, knock - 1, cams["cam2"], zero, np.zeros(2), 0.0, knock, 0.02),
            PoseSegment(knock, n - 1, cams["cam2"], np.array([1e-3, 0.0, 0.0]), np.array([1.6, 0.0]), 0.0, n - knock, 0.02)]
    motion = CameraMotion(segs, [], np.empty(0, np.int64), 0.01)
    offsets = segment_offsets(tracks, cams, {"cam1": None, "cam2": motion}, plane_point, plane_normal)
    assert set(offsets) == {"cam2"} and set(offsets["cam2"]) == {1}, offsets
    for tid, scale in ((0, 1.0), (1, 0.5)):
        assert np.all(np.abs(offsets["cam2"][1][tid] - scale * true_offset) < 0.008), offsets
    fixed = with_segment_offsets(tracks["cam2"], motion, offsets["cam2"])
    before = fixed["frame"] < knock
    assert np.array_equal(fixed[before][["u", "v"]].to_numpy(), tracks["cam2"][before][["u", "v"]].to_numpy())
    late = ~before & (fixed["tag_id"] == 0)
    shift = (tracks["cam2"][late][["u", "v"]].to_numpy() - fixed[late][["u", "v"]].to_numpy()).mean(axis=0)
    assert np.allclose(shift, offsets["cam2"][1][0])
    # the single view after the knock: its X back on the truth, as before the knock
    xyz = ray_plane_intersection(fixed[fixed["tag_id"] == 0][["u", "v"]].to_numpy(), cams["cam2"], plane_point, plane_normal)
    raw = ray_plane_intersection(tracks["cam2"][tracks["cam2"]["tag_id"] == 0][["u", "v"]].to_numpy(), cams["cam2"],
                                 plane_point, plane_normal)
    t2 = np.arange(n) / FPS + 0.013
    x2 = (t2 > 1.0) * (4.0 * np.sin(2 * np.pi * 2.3 * t2) + 2.0 * np.sin(2 * np.pi * 4.1 * t2 + 0.5))
    err_fixed, err_raw = xyz[:, 0] - x2, raw[:, 0] - x2
    step = lambda e: np.median(e[knock:]) - np.median(e[:knock])  # noqa: E731
    assert abs(step(err_fixed)) < 0.25 * abs(step(err_raw)), (step(err_fixed), step(err_raw))
    # no camera that never moved: nothing to align on
    assert segment_offsets(tracks, cams, {"cam1": motion, "cam2": motion}, plane_point, plane_normal) == {}
