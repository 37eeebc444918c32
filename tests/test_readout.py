"""The readout and exposure a campaign leaves out, from the footage (shakecam.readout,
shakecam.camera_timing); the pipeline's figures on the rolling-shutter campaign are in
tests/test_readout_pipeline.py (slow)."""

import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import DATA
from shakecam import clocks
from shakecam.campaign import load_campaign
from shakecam.conditions import campaign_conditions
from shakecam.errors import CampaignError
from shakecam.camera_timing import (ReadoutEstimate, camera_timing_summary, campaign_with_camera_timing, fit_readouts,
                                    retimed)
from shakecam.readout import MIN_ROW_SPAN, estimate_readouts

FPS, H, EXPOSURE = 30.0, 360, 1 / 120


def _motion(t, amp, phase):
    """A chirp (1 -> 4 Hz over 4 s) a tag follows: one shift fits it, not a period off."""
    return amp * np.sin(2 * np.pi * (1.0 + 0.375 * t) * t + phase)


def _camera(name, rows, amps, readout_s, offset_s, drift_ppm, rng, n_frames=130, gain=1.0, noise_px=0.03):
    """Detections (tag_id, frame, u, v, tau_s) of tags at ``rows`` (px) moving along u, time stamps
    timed as a global shutter's while row r is exposed readout_s * r / H later."""
    out = []
    k = np.arange(n_frames)
    for tid, (row, amp) in enumerate(zip(rows, amps)):
        tau_true = clocks.exposure_mid_tau_s(k, np.full(k.size, row), FPS, EXPOSURE, readout_s, H)
        t = clocks.to_reference_s(tau_true, offset_s, drift_ppm)
        u = 100 + 20 * tid + gain * _motion(t, amp, 0.3 * tid) + rng.normal(0, noise_px, k.size)
        v = row + 0.05 * _motion(t, amp, 0.3 * tid) + rng.normal(0, noise_px, k.size)
        out.append(pd.DataFrame({"tag_id": tid, "frame": k, "u": u, "v": v}))
    d = pd.concat(out, ignore_index=True)
    d["tau_s"] = clocks.exposure_mid_tau_s(d["frame"].to_numpy(), d["v"].to_numpy(), FPS, EXPOSURE, 0.0, H)
    return d


INFO = {"fps": FPS, "height": H, "n_frames": 130}


def test_readout_from_the_tags_time_shifts_against_a_global_shutter():
    rng = np.random.default_rng(1)
    rows = [30, 70, 110, 160, 200, 250, 290, 330]
    amps = [9, 8, 6, 5, 3, 2, 2, 2]  # the upper floors move more, the table least
    dets = {"cam1": _camera("cam1", [r + 10 for r in rows], amps, 0.0, 0.0, 0.0, rng),
            "cam2": _camera("cam2", rows, amps, 0.024, 0.35, 30.0, rng, gain=-0.8)}
    # the first sync, on rows timed as a global shutter's, fits the table's rows: off by ~0.8 readouts
    sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0}, "cam2": {"offset_s": 0.35 + 0.8 * 0.024, "drift_ppm": 30.0}}
    est, why = estimate_readouts(dets, {"cam1": INFO, "cam2": INFO}, sync, {"cam1": 0.0, "cam2": 0.0}, ["cam2"], [])
    assert why == {}
    e = est["cam2"]
    assert abs(e.readout_s - 0.024) < max(3 * e.std_s, 1e-4), (e.readout_s, e.std_s)
    assert 1e-5 < e.std_s < 5e-4 and e.n_tags == 8 and e.against == ["cam1"]
    assert e.applied_s == e.readout_s and e.to_json()["rolling_shutter_readout_s"] == e.readout_s


def test_a_global_shutter_gives_about_zero_with_its_std():
    rng = np.random.default_rng(2)
    rows = [30, 90, 150, 210, 270, 330]
    amps = [8, 7, 5, 4, 2, 2]
    dets = {"cam1": _camera("cam1", rows, amps, 0.0, 0.0, 0.0, rng),
            "cam2": _camera("cam2", rows, amps, 0.0, -1.2, -40.0, rng)}
    sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0}, "cam2": {"offset_s": -1.2, "drift_ppm": -40.0}}
    est, _ = estimate_readouts(dets, {"cam1": INFO, "cam2": INFO}, sync, {"cam1": 0.0, "cam2": 0.0}, ["cam2"], [])
    e = est["cam2"]
    assert abs(e.readout_s) < 3 * e.std_s and e.applied_s == max(e.readout_s, 0.0)


def test_one_camera_alone_from_the_table_tags_at_its_front_and_back():
    """No other camera (and no known readout): the table's tags move as one, so their shifts
    against each other by row give the readout within the camera."""
    rng = np.random.default_rng(3)
    rows = [120, 160, 200, 240, 280, 320, 350]
    dets = {"cam1": _camera("cam1", rows, [4] * len(rows), 0.020, 0.0, 0.0, rng, noise_px=0.02)}
    # every tag the same motion: the table's
    d = dets["cam1"]
    t_true = clocks.exposure_mid_tau_s(d["frame"].to_numpy(), d["v"].to_numpy(), FPS, EXPOSURE, 0.020, H)
    d["u"] = 100 + 20 * d["tag_id"] + _motion(t_true, 4.0, 0.0) + rng.normal(0, 0.02, len(d))
    est, why = estimate_readouts(dets, {"cam1": INFO}, {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0}}, {"cam1": 0.0},
                                 ["cam1"], base_tags=range(len(rows)))
    e = est["cam1"]
    assert abs(e.readout_s - 0.020) < max(3 * e.std_s, 1e-3), (e.readout_s, e.std_s)
    assert e.against == ["cam1"]


def test_rows_in_a_narrow_band_give_no_readout_and_say_why():
    rng = np.random.default_rng(4)
    rows = [200, 205, 210, 215]
    dets = {"cam1": _camera("cam1", rows, [5] * 4, 0.0, 0.0, 0.0, rng),
            "cam2": _camera("cam2", rows, [5] * 4, 0.024, 0.0, 0.0, rng)}
    sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0}, "cam2": {"offset_s": 0.0, "drift_ppm": 0.0}}
    est, why = estimate_readouts(dets, {"cam1": INFO, "cam2": INFO}, sync, {"cam1": 0.0, "cam2": 0.0}, ["cam2"], [])
    assert est == {} and f">= {MIN_ROW_SPAN:g}" in why["cam2"], why


def test_fit_readouts_two_unknown_cameras_and_the_scatter_in_the_std():
    rng = np.random.default_rng(5)
    n = 40
    row, other_row = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    within = rng.uniform(0.5, 1, n)
    std = np.full(n, 1e-4)
    obs = pd.concat([
        pd.DataFrame({"camera": "a", "other": "b", "row": row, "other_row": other_row,
                      "shift_s": 0.003 + 0.02 * row - 0.01 * other_row + rng.normal(0, 1e-4, n), "shift_std_s": std}),
        pd.DataFrame({"camera": "a", "other": "a", "row": within, "other_row": 0.7,
                      "shift_s": -0.014 + 0.02 * within + rng.normal(0, 1e-4, n), "shift_std_s": std}),
    ], ignore_index=True)
    fit = fit_readouts(obs, ["a", "b"])
    assert abs(fit["a"][0] - 0.02) < 4 * fit["a"][1] and abs(fit["b"][0] - 0.01) < 4 * fit["b"][1]
    # shifts that scatter 5 times their stated stds: the std grows with them
    loud = obs.assign(shift_s=obs["shift_s"] + rng.normal(0, 5e-4, len(obs)))
    assert fit_readouts(loud, ["a", "b"])["a"][1] > 3 * fit["a"][1]


def test_retimed_is_the_detect_steps_time_stamp_bit_for_bit():
    frame = np.arange(50)
    v = np.linspace(-3, 400, 50)
    d = pd.DataFrame({"frame": frame, "v": v, "tau_s": clocks.exposure_mid_tau_s(frame, v, 30.0, 0.01, 0.0, H)})
    r = retimed(d, INFO, 0.01, 0.024)
    assert np.array_equal(r["tau_s"].to_numpy(), clocks.exposure_mid_tau_s(frame, v, 30.0, 0.01, 0.024, H))
    assert np.array_equal(retimed(r, INFO, 0.01, 0.0)["tau_s"].to_numpy(), d["tau_s"].to_numpy())


def _tiny(tmp_path, **cam1):
    """The independent simulator's campaign (tests/data) with cam1's timing fields set (None: left out)."""
    camp = tmp_path / "tiny"
    shutil.copytree(DATA / "tiny-independent", camp)
    doc = yaml.safe_load((camp / "campaign.yaml").read_text())
    for key, value in cam1.items():
        if value is None:
            doc["cameras"]["cam1"].pop(key, None)
        else:
            doc["cameras"]["cam1"][key] = value
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc))
    return load_campaign(camp)


def test_estimate_or_left_out_is_estimated_and_a_number_is_kept(tmp_path):
    c = _tiny(tmp_path, exposure_s="estimate", rolling_shutter_readout_s=None)
    cam1, cam2 = c.cameras["cam1"], c.cameras["cam2"]
    assert (cam1.exposure_s, cam1.exposure_given, cam1.rolling_shutter_readout_s, cam1.readout_given) == (0, False, 0, False)
    assert cam2.exposure_given and cam2.readout_given
    timed = campaign_with_camera_timing(c, {"cam1": 0.004, "cam2": 0.5}, {"cam1": 0.021, "cam2": 0.5})
    assert timed.cameras["cam1"].exposure_s == 0.004 and timed.cameras["cam1"].rolling_shutter_readout_s == 0.021
    assert timed.cameras["cam2"] == cam2  # campaign.yaml's values are never replaced
    with pytest.raises(CampaignError, match="cameras.cam1.exposure_s"):
        _tiny(tmp_path / "bad", exposure_s="auto")


def test_camera_timing_summary_says_where_each_value_came_from_and_warns_what_is_assumed(tmp_path):
    c = _tiny(tmp_path, exposure_s=None, rolling_shutter_readout_s=None)
    est = ReadoutEstimate(readout_s=-1e-5, std_s=4e-5, applied_s=0.0, assumed_s=0.0, n_tags=9, row_span=0.7,
                          chi2_dof=0.8, against=["cam2"], tags=[]).to_json()
    s = camera_timing_summary(c, {}, {"cam1": est})
    assert s["cam1"]["readout_from"] == "estimated" and s["cam1"]["rolling_shutter_readout_s"] == 0.0
    assert s["cam1"]["rolling_shutter_readout_std_s"] == 4e-5 and s["cam1"]["exposure_from"] == "assumed"
    assert s["cam2"]["readout_from"] == "campaign" and s["cam2"]["exposure_from"] == "campaign"
    w = campaign_conditions(c, s)
    assert len(w) == 1 and w[0].startswith("camera cam1: exposure_s not given"), w  # the readout is known now
    # not estimable: said so, and why
    s = camera_timing_summary(c, {}, {"cam1": {"rolling_shutter_readout_s": None, "not_estimable": "2 tags"}})
    w = campaign_conditions(c, s)
    assert any(x.startswith("camera cam1: rolling_shutter_readout_s not given and not estimable from the footage "
                            "(2 tags)") for x in w), w
    # estimated, but loosely: a warning with the figures
    s = camera_timing_summary(c, {}, {"cam1": {**est, "rolling_shutter_readout_s": 0.02,
                                               "rolling_shutter_readout_std_s": 0.004}})
    assert any("20.0 +- 4.0 ms" in x for x in campaign_conditions(c, s))


# ------------------------------------------------------------------------------------ exposure
def _tag_image(centre, side_px, shape=(120, 160), blur=(0.0, 0.0), rng=None, noise=0.004):
    """A linear-light tag (8 x 8 cells, black border, random code) on white, centred at ``centre``
    (px), smeared along ``blur`` (du, dv px over the exposure), blurred by a lens and box-filtered
    to pixels (4 x 4 supersampling), with noise; and its corners (4, 2)."""
    code = np.random.default_rng(0).integers(0, 2, (8, 8)).astype(float)
    code[0, :] = code[-1, :] = code[:, 0] = code[:, -1] = 0.0
    ss = 4
    ys, xs = np.mgrid[0:shape[0] * ss, 0:shape[1] * ss]
    x0, y0 = (xs + 0.5) / ss - 0.5, (ys + 0.5) / ss - 0.5
    acc = np.zeros(x0.shape)
    steps = 33
    for f in (np.arange(steps) + 0.5) / steps - 0.5:
        cx, cy = centre[0] + f * blur[0], centre[1] + f * blur[1]
        i = np.floor((y0 - cy) / side_px * 8 + 4).astype(int)
        j = np.floor((x0 - cx) / side_px * 8 + 4).astype(int)
        inside = (i >= 0) & (i < 8) & (j >= 0) & (j < 8)
        acc += np.where(inside, code[np.clip(i, 0, 7), np.clip(j, 0, 7)], 1.0)
    # a lens's blur (a Gaussian of 0.6 px) before the pixels' box
    from scipy import ndimage

    acc = ndimage.gaussian_filter(acc / steps, 0.6 * ss)
    img = 0.05 + 0.8 * acc.reshape(shape[0], ss, shape[1], ss).mean(axis=(1, 3))
    h = side_px / 2
    corners = np.array([[-h, h], [h, h], [h, -h], [-h, -h]]) + centre
    return img + (rng.normal(0, noise, img.shape) if rng is not None else 0.0), corners


@pytest.mark.parametrize("length", [2.0, 6.0, 12.0])
def test_blur_length_of_a_moving_tag_against_its_rest_picture(length):
    from shakecam.exposure import fit_blur_length

    rng = np.random.default_rng(7)
    d = np.array([np.cos(0.3), np.sin(0.3)])
    rest, rc = _tag_image((60.3, 58.7), 32.0, rng=rng)
    moving, mc = _tag_image((95.6, 61.2), 32.0, blur=tuple(length * d), rng=rng)
    got = fit_blur_length(rest, rc, moving, mc + 0.3, d, max_length_px=2.0 * length)  # corners a bit off
    assert got is not None
    # the rest picture read between its pixels (cubic) is a little smoother than the tag: a streak
    # of 2 px reads 1.93-1.97 px, of 4 px 3.98-3.99 px (noise-free)
    assert abs(got[0] - length) < max(0.03 * length, 0.1), got


def test_image_speed_of_a_30_fps_sinusoid_within_a_fraction_of_a_percent():
    from shakecam.exposure import image_speeds

    k = np.arange(60)
    tau = k / 30.0
    w = 2 * np.pi * 4.0
    d = pd.DataFrame({"tag_id": 0, "frame": k, "u": 10 * np.sin(w * tau), "v": 5.0, "tau_s": tau})
    s = image_speeds(d)
    assert len(s) == 60 - 4  # the 5-point rule next to the ends, none at them
    true = np.abs(10 * w * np.cos(w * s["frame"].to_numpy() / 30.0))
    err = s["speed_px_s"].to_numpy() / true - 1
    fast = true > 0.8 * true.max()
    seven = (s["frame"] >= 3) & (s["frame"] <= 56)
    assert np.all(np.abs(err[fast & seven]) < 0.004) and np.all(np.abs(err[fast]) < 0.02)


def test_base_displacement_one_instant_per_frame_under_a_rolling_shutter():
    """The reference camera's rows are timed apart by its readout: the table's tags of one frame
    are one instant of the base's motion (they were 236 instants 20-130 us apart for 118 frames, and
    the LVDT check failed on the rolling campaign with its readouts estimated)."""
    from shakecam.metrics import base_displacement

    t = np.arange(100) / 30.0
    x = np.sin(2 * np.pi * t)
    disp = pd.concat([pd.DataFrame({"time_s": t + dt, "tag_id": tid, "view": "all", "source": "measured",
                                    "x_mm": x + e}) for tid, dt, e in ((4, 0.0, 0.01), (5, 0.0021, -0.01))])
    tb, xb = base_displacement(disp, [4, 5])
    assert len(tb) == 100 and np.allclose(tb, t + 0.00105) and np.allclose(xb, x)
    disp["time_s"] = np.r_[t, t]  # a global shutter: the same instants
    tb, xb = base_displacement(disp, [4, 5])
    assert np.array_equal(tb, t) and np.allclose(xb, x)
