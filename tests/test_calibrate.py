"""shakecam.calibrate on simulated calibration clips (truth: the lens they were rendered with).

Issue 22's figures: focal length within 0.3 %, principal point within 2 px, RMS <= 0.3 px,
for ChArUco and checkerboard, pinhole (mild and strong distortion) and fisheye. Plus the
fisheye lens model in geometry/campaign, the image-size check and the CLI round trip.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from conftest import REPO
from shakecam.calibrate import MIN_VIEWS, BoardSpec, calibrate_video, sharpness
from shakecam.campaign import check_intrinsics_fit_video, load_campaign
from shakecam.errors import CampaignError
from shakecam.geometry import CameraModel, project_points, solve_pose, undistort_points
from shakecam.simulate.calibration import (BOARDS, CalibrationClip, Lens, board_pose, calibration_clips, render_clip,
                                          simulate_calibration)

#: The clips rendered here (the bench adds fisheye + checkerboard): ChArUco and
#: checkerboard, pinhole with mild (phone) and strong (action camera) distortion, fisheye.
CLIPS = ["phone-charuco", "action-checkerboard", "fisheye-charuco"]


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration-clips")
    simulate_calibration(out, seed=0, preset="test", clips=CLIPS, progress=False)
    return out


def _clip(name):
    return next(c for c in calibration_clips("test") if c.name == name)


def _exposure_motion_px(clip, path, frame: int) -> float:
    """Largest image motion of the board's corners during frame ``frame``'s exposure (truth)."""
    t0 = frame / float(clip.fps)
    uv = []
    for t in (t0, t0 + clip.exposure_s):
        R, tt = path(t)
        cam = CameraModel(clip.K, clip.dist, R, tt, model=clip.lens.model)
        uv.append(project_points(clip.board.corners_mm(), cam))
    return float(np.max(np.linalg.norm(uv[1] - uv[0], axis=1)))


@pytest.mark.parametrize("name", CLIPS)
@pytest.mark.slow
def test_calibration_recovers_the_true_lens(clips, name):
    clip = _clip(name)
    truth = json.loads((clips / "truth" / "cameras.json").read_text())[name]
    K = np.array(truth["K"])
    r = calibrate_video(clips / "videos" / f"{name}.mp4", clip.board, truth["model"])
    assert r.model == truth["model"] and len(r.distortion) == (4 if truth["model"] == "fisheye" else 5)
    assert r.image_size == (truth["width"], truth["height"])
    assert abs(r.fx / K[0, 0] - 1) <= 0.003 and abs(r.fy / K[1, 1] - 1) <= 0.003, (r.fx, r.fy, K)
    assert abs(r.cx - K[0, 2]) <= 2.0 and abs(r.cy - K[1, 2]) <= 2.0, (r.cx, r.cy, K)
    assert r.rms_px <= 0.3
    # The standard deviations are real figures, and the errors are within a few of them.
    assert all(np.isfinite(v) and v > 0 for v in r.std.values())
    assert abs(r.fx - K[0, 0]) <= 5 * r.std["fx"] + 0.1
    assert 0.3 < r.coverage <= 1.0
    assert len(r.frames_used) >= MIN_VIEWS
    # Blur rejection: some detected views were dropped, and the views used are the still ones.
    assert r.counts["sharp"] < r.counts["detected"]
    path = board_pose(clip, seed=0)
    motion = [_exposure_motion_px(clip, path, f) for f in r.frames_used]
    assert np.median(motion) < 0.5, motion
    assert np.max(motion) < 3.0, motion


def test_sharpness_falls_with_motion_blur():
    board = BOARDS["checkerboard"]
    tex, _ = board.texture(24)
    img = cv2.resize((tex * 200 + 30).astype(np.float32), None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    gray = img.astype(np.uint8)
    found = cv2.findChessboardCorners(gray, (board.cols, board.rows))[1].reshape(-1, 2)
    values = []
    for length in (1, 3, 5, 9):
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2, :] = 1.0 / length  # horizontal motion blur
        values.append(sharpness(cv2.filter2D(gray, -1, kernel), found))
    assert all(a > b for a, b in zip(values, values[1:])), values
    assert values[2] < 0.6 * values[0], values  # 5 px of motion: rejected by the default share


def test_fisheye_camera_model_projects_undistorts_and_poses():
    K = np.array([[230.0, 0.0, 321.0], [0.0, 230.0, 238.0], [0.0, 0.0, 1.0]])
    D = np.array([0.045, -0.012, 0.006, -0.0015])
    R = cv2.Rodrigues(np.array([0.2, -0.1, 0.05]))[0]
    cam = CameraModel(K, D, R, [20.0, -10.0, 600.0], model="fisheye")
    rng = np.random.default_rng(1)
    X = rng.uniform([-700, -500, -100], [700, 500, 100], size=(60, 3))
    uv = project_points(X, cam)
    # Undistorted pixels are the ideal pinhole projection with the same K.
    Xc = X @ R.T + cam.t
    pin = (Xc[:, :2] / Xc[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    np.testing.assert_allclose(undistort_points(uv, K, D, "fisheye"), pin, atol=1e-6)
    res = solve_pose(X, uv + rng.normal(0, 0.1, uv.shape), K, D, model="fisheye")
    assert res.camera.model == "fisheye" and res.rms_px < 0.2
    np.testing.assert_allclose(res.camera.t, cam.t, atol=0.5)
    # JSON: fisheye carries its model; pinhole stays as it was (no "model" key).
    back = CameraModel.from_json_dict(json.loads(json.dumps(cam.to_json_dict())))
    assert back.model == "fisheye" and back.dist.shape == (4,)
    assert "model" not in CameraModel(K, np.zeros(5), R, cam.t).to_json_dict()
    with pytest.raises(ValueError, match="4 fisheye coefficients"):
        CameraModel(K, np.zeros(5), R, cam.t, model="fisheye")


# --------------------------------------------------------------------------- campaign


def _campaign(tmp_path, video, intrinsics: dict):
    doc = {
        "name": "calib-check",
        "tag_family": "tag25h9",
        "tag_size_mm": 30.0,
        "cameras": {"cam1": {"video": str(video), "intrinsics": intrinsics},
                    "cam2": {"video": str(video), "intrinsics": {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}}},
        "sync": {"reference": "cam1", "method": "none"},
        "rest_window_s": [0.0, 1.0],
        "reference_tags": {"10": [0, 0, 0], "11": [100, 0, 0], "12": [0, 100, 0], "13": [100, 100, 0]},
        "tracked_tags": {"0": {"label": "roof", "level": 1}},
        "motion_plane": {"point": [0, 0, 0], "normal": [0, 1, 0]},
    }
    text = "# a lab's campaign: this comment must survive `shakecam calibrate --campaign`\n" + yaml.safe_dump(doc, sort_keys=False)
    (tmp_path / "campaign.yaml").write_text(text)
    return tmp_path


def test_campaign_fisheye_model_and_image_size(tmp_path):
    video = tmp_path / "v.mp4"
    video.write_bytes(b"\0")
    c = load_campaign(_campaign(tmp_path, video, {"fx": 230, "fy": 230, "cx": 320, "cy": 240, "distortion": [0.04, -0.01, 0.0, 0.0],
                                                  "distortion_model": "fisheye", "image_size": [640, 480]}))
    cam = c.cameras["cam1"]
    assert cam.distortion_model == "fisheye" and cam.dist.shape == (4,) and cam.image_size == (640, 480)
    assert c.cameras["cam2"].distortion_model == "pinhole" and c.cameras["cam2"].dist.shape == (5,)
    with pytest.raises(CampaignError, match="cameras.cam1.intrinsics.distortion.*4 coefficients"):
        load_campaign(_campaign(tmp_path, video, {"fx": 230, "fy": 230, "cx": 320, "cy": 240, "distortion": [0.0] * 5,
                                                  "distortion_model": "fisheye"}))
    with pytest.raises(CampaignError, match="distortion_model"):
        load_campaign(_campaign(tmp_path, video, {"fx": 230, "fy": 230, "cx": 320, "cy": 240, "distortion_model": "kannala"}))
    with pytest.raises(CampaignError, match="image_size"):
        load_campaign(_campaign(tmp_path, video, {"fx": 230, "fy": 230, "cx": 320, "cy": 240, "image_size": [640.5, 480]}))


@pytest.mark.slow
def test_intrinsics_of_another_size_are_an_error_naming_camera_and_sizes(clips, tmp_path):
    from shakecam.steps.validate import validate_inputs

    video = clips / "videos" / "phone-charuco.mp4"  # 640 x 480
    good = {"fx": 544.0, "fy": 544.0, "cx": 322.0, "cy": 237.0, "image_size": [640, 480]}
    assert validate_inputs(_campaign(tmp_path, video, good)).cameras["cam1"].image_size == (640, 480)
    with pytest.raises(CampaignError) as err:
        validate_inputs(_campaign(tmp_path, video, {**good, "image_size": [1920, 1080]}))
    msg = str(err.value)
    assert "cam1" in msg and "1920x1080" in msg and "640x480" in msg and "image_size" in msg
    # Without image_size, a principal point outside the frame is caught too.
    no_size = {k: v for k, v in good.items() if k != "image_size"}
    with pytest.raises(CampaignError, match=r"intrinsics.cy: camera cam1: cy = 540 px lies outside the video's 640x480"):
        validate_inputs(_campaign(tmp_path, video, {**no_size, "cy": 540.0}))
    c = load_campaign(_campaign(tmp_path, video, no_size))
    check_intrinsics_fit_video(c, "cam1", 640, 480)  # no size given, centre inside: fine


@pytest.mark.slow
def test_cli_calibrate_round_trip_into_campaign(clips, tmp_path):
    video = clips / "videos" / "phone-charuco.mp4"
    camp = _campaign(tmp_path, video, {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0})
    before = load_campaign(camp)
    out = tmp_path / "intrinsics.yaml"
    code = (
        "import sys; from flows.cli import main; "
        f"rc = main(['calibrate', {str(video)!r}, '--board', 'charuco', '--squares', '7x5', '--square-mm', '30', "
        f"'--marker-mm', '22', '--dictionary', 'DICT_5X5_100', '--out', {str(out)!r}, '--campaign', {str(camp)!r}, "
        "'--camera', 'cam1', '--no-progress']); "
        "heavy = [m for m in ('prefect', 'torch') if m in sys.modules]; "
        "print('HEAVY', heavy); sys.exit(rc or (3 if heavy else 0))"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "HEAVY []" in proc.stdout
    doc = yaml.safe_load(out.read_text())
    intr = doc["intrinsics"]
    assert intr["image_size"] == [640, 480] and intr["distortion_model"] == "pinhole" and len(intr["distortion"]) == 5
    assert doc["calibration"]["rms_px"] <= 0.3 and set(doc["calibration"]["std"]) >= {"fx", "cx", "k1", "k3"}
    text = (camp / "campaign.yaml").read_text()
    assert text.startswith("# a lab's campaign: this comment must survive")
    after = load_campaign(camp)
    cam = after.cameras["cam1"]
    assert cam.K[0, 0] == intr["fx"] and cam.K[1, 2] == intr["cy"] and cam.image_size == (640, 480)
    np.testing.assert_array_equal(cam.dist, intr["distortion"])
    truth = json.loads((clips / "truth" / "cameras.json").read_text())["phone-charuco"]
    assert abs(cam.K[0, 0] / truth["K"][0][0] - 1) <= 0.003
    # The rest of the campaign is as it was.
    np.testing.assert_array_equal(after.cameras["cam2"].K, before.cameras["cam2"].K)
    assert after.reference_tags.keys() == before.reference_tags.keys() and after.name == before.name
    # A bad camera name is one clear line, exit code 2.
    proc = subprocess.run([sys.executable, "-m", "flows.cli", "calibrate", str(video), "--board", "charuco",
                           "--campaign", str(camp), "--camera", "cam9", "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=600, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 2 and "cameras.cam9" in proc.stderr


def test_board_spec_checks_its_arguments():
    with pytest.raises(ValueError, match="marker_mm"):
        BoardSpec("charuco", 7, 5, 30.0, 35.0, "DICT_5X5_100")
    with pytest.raises(ValueError, match="dictionary"):
        BoardSpec("charuco", 7, 5, 30.0, 22.0, "DICT_NOPE")
    with pytest.raises(ValueError, match="markers"):
        BoardSpec("charuco", 20, 15, 30.0, 22.0, "DICT_5X5_50")
    assert BoardSpec("checkerboard", 9, 6, 25.0).squares == (10, 7)


def test_lens_from_given_intrinsics_gives_them_back():
    K = np.array([[1300.0, 0.0, 963.5], [0.0, 1297.4, 547.5], [0.0, 0.0, 1.0]])
    lens = Lens.from_intrinsics("cam3", K, [-0.06, 0.035, 0.0004, -0.0003, 0.0], 1920, 1080)
    np.testing.assert_allclose(lens.K(1920, 1080), K, rtol=0, atol=1e-9)
    assert lens.model == "pinhole" and lens.dist == (-0.06, 0.035, 0.0004, -0.0003, 0.0)
    fish = Lens.from_intrinsics("f", K, [0.04, -0.01, 0.006, -0.001], 1920, 1080, model="fisheye")
    np.testing.assert_allclose(fish.K(1920, 1080), K, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="5 distortion"):
        Lens.from_intrinsics("cam3", K, [0.1, 0.0, 0.0, 0.0], 1920, 1080)
    with pytest.raises(ValueError, match="skew"):
        Lens.from_intrinsics("cam3", K + [[0, 1.0, 0], [0, 0, 0], [0, 0, 0]], [0.0] * 5, 1920, 1080)


def test_render_clip_films_a_given_camera(tmp_path):
    """A clip through a given camera's lens (bench/bench_selfcal.py's use): the video has the camera's
    size and the board where that lens puts it in a still frame."""
    from fractions import Fraction

    from shakecam.calibrate import detect_board
    from shakecam.video import iter_gray_frames, probe_video

    W, H = 320, 240
    K = np.array([[230.0, 0.0, 161.0], [0.0, 230.5, 118.0], [0.0, 0.0, 1.0]])
    lens = Lens.from_intrinsics("camX", K, [-0.05, 0.02, 0.0, 0.0, 0.0], W, H)
    clip = CalibrationClip("camX-checkerboard", lens, BOARDS["checkerboard"], W, H, Fraction(5), 1.2)
    video = render_clip(clip, tmp_path / "camX.mp4", seed=0)
    info = probe_video(video)
    assert (info.width, info.height, info.n_frames) == (W, H, clip.n_frames)
    path = board_pose(clip, seed=0)
    errs = []
    for k, gray in iter_gray_frames(video):
        hit = detect_board(gray, clip.board)
        if hit is None:
            continue
        R, t = path(k / float(clip.fps) + 0.5 * clip.exposure_s)
        uv = project_points(hit[0], CameraModel(K, lens.dist, R, t))
        errs.append(float(np.median(np.linalg.norm(uv - hit[1], axis=1))))
    assert len(errs) >= 2 and min(errs) < 0.3, errs
