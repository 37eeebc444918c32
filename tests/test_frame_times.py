"""Frame times from the container's time stamps, not k / fps (a phone's variable frame rate,
dropped frames): shakecam.video.frame_start_times_s, shakecam.clocks, the detect step."""

from __future__ import annotations

import numpy as np
import pytest

from shakecam import clocks
from shakecam.campaign import load_campaign
from shakecam.io import read_json, read_parquet
from shakecam.video import frame_timing_facts

FPS = 30.0


def test_frame_timing_facts_count_drops_and_a_variable_rate():
    t = np.arange(100) / FPS
    assert frame_timing_facts(t, FPS) == {"n_dropped_frames": 0, "dropped_after_frames": [],
                                          "frame_interval_min_s": pytest.approx(1 / FPS),
                                          "frame_interval_max_s": pytest.approx(1 / FPS), "variable_frame_rate": False}
    dropped = np.delete(t, [10, 40, 41])
    f = frame_timing_facts(dropped, FPS)
    assert f["n_dropped_frames"] == 3 and f["dropped_after_frames"] == [9, 38] and not f["variable_frame_rate"]
    jitter = t + 0.003 * np.sin(np.arange(100))
    assert frame_timing_facts(jitter, FPS)["variable_frame_rate"]


def test_frame_start_of_a_clock():
    times = np.array([0.0, 0.034, 0.066, 0.134])  # a drop after frame 2
    np.testing.assert_allclose(clocks.frame_start_s([0, 1, 3], times), [0.0, 0.034, 0.134])
    np.testing.assert_allclose(clocks.frame_start_s([0.5, 4.0, -1.0], times), [0.017, 0.134 + 0.134 / 3, -0.134 / 3])
    assert clocks.frame_start_s(np.array([3, 6]), FPS).tolist() == [3 / FPS, 6 / FPS]  # a frame rate: k / fps
    assert clocks.frame_clock({"fps": FPS}) == FPS
    info = {"fps": FPS, "frame_start_s": times}
    np.testing.assert_allclose(clocks.exposure_mid_tau_s([3], [100.0], clocks.frame_clock(info), 0.01, 0.02, 400),
                               [0.134 + 0.005 + 0.005])


@pytest.fixture(scope="module")
def vfr_detections(tmp_path_factory):
    """The vfr scenario's first 70 frames (cam2: variable frame rate, drops at 20, 61, 62) detected."""
    from shakecam.params import merge_params
    from shakecam.simulate import simulate_campaign
    from shakecam.steps.detect import detect_step

    root = tmp_path_factory.mktemp("vfr")
    camp = simulate_campaign("vfr", root / "camp", seed=0, progress=False, max_frames=70)
    res = root / "res"
    for cam in ("cam1", "cam2"):
        detect_step(camp, res, cam, merge_params(None), progress=False)
    return camp, res


@pytest.mark.slow
def test_every_detection_is_timed_by_the_file_not_by_its_index(vfr_detections):
    camp, res = vfr_detections
    truth = read_json(camp / "truth" / "scene.json")["cameras"]
    cam2 = truth["cam2"]
    true_start = np.asarray(cam2["frame_start_tau_s"])
    det = read_parquet(res / "stages" / "detect" / "cam2.parquet")
    assert len(det) > 500
    true_tau = true_start[det["frame"].to_numpy()] + 0.5 * cam2["exposure_s"]
    err = np.abs(det["tau_s"].to_numpy() - true_tau)
    assert err.max() < 1e-4, err.max()  # the 90 kHz time stamps: 6 us at most
    # k / fps would have been a frame period off after the first drop
    assert np.max(np.abs(det["frame"].to_numpy() / cam2["fps"] + 0.5 * cam2["exposure_s"] - true_tau)) > 0.03
    facts = read_json(res / "stages" / "detect" / "cam2.json")["frame_times"]
    assert facts["n_dropped_frames"] == 3 and facts["variable_frame_rate"] and facts["from_time_stamps"]
    assert (res / "stages" / "detect" / "cam2.frames.parquet").is_file()


@pytest.mark.slow
def test_a_constant_frame_rate_keeps_k_over_fps(vfr_detections):
    camp, res = vfr_detections
    facts = read_json(res / "stages" / "detect" / "cam1.json")["frame_times"]
    assert facts["n_dropped_frames"] == 0 and not facts["variable_frame_rate"] and not facts["from_time_stamps"]
    assert not (res / "stages" / "detect" / "cam1.frames.parquet").exists()
    det = read_parquet(res / "stages" / "detect" / "cam1.parquet")
    exposure_s = load_campaign(camp).cameras["cam1"].exposure_s
    np.testing.assert_array_equal(det["tau_s"].to_numpy(), det["frame"].to_numpy() / 30.0 + 0.5 * exposure_s)
