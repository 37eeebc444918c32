"""Displacement from exact projections: single view, DLT pairs and all, cameras not frame-locked."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pandas as pd
import pytest

from shakecam import clocks
from shakecam.geometry import CameraModel, project_points
from shakecam.measure import EXACT_ORDER, exposure_corrected, interpolate_track, multi_view_displacement, single_view_displacement, view_names


def look_at(K, eye, target, dist=None):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return CameraModel(K=K, dist=np.zeros(5) if dist is None else dist, R=R, t=-R @ eye)


K = np.array([[1300.0, 0, 955.0], [0, 1300.0, 545.0], [0, 0, 1]])
CAMS = {
    "cam1": look_at(K, [0, -1300, 350], [0, -100, 300]),
    "cam2": look_at(K, [-700, -1100, 450], [0, -100, 300], dist=np.array([-0.05, 0.01, 0, 0, 0])),
    "cam3": look_at(K, [650, -1150, 250], [0, -100, 300]),
}
REST = np.array([[40.0, -101.0, 460.0], [-40.0, -101.0, 0.0]])  # tag 0 on a floor, tag 6 on the base
F_HZ, A_MM = 2.0, 25.0


def truth_x(t):
    return A_MM * np.sin(2 * np.pi * F_HZ * t) * (t > 0.5) * np.minimum(1, np.maximum(0, t - 0.5))


def sample_camera(name, offset_s, drift_ppm, fps=59.94, n=300):
    tau = clocks.exposure_mid_tau_s(np.arange(n), np.full(n, 540.0), fps, 0.006, 0.0, 1080)
    t = clocks.to_reference_s(tau, offset_s, drift_ppm)
    rows = []
    for tid, rest in zip((0, 6), REST):
        xyz = np.tile(rest, (n, 1))
        xyz[:, 0] += truth_x(t)
        uv = project_points(xyz, CAMS[name])
        rows.append(pd.DataFrame({"frame": np.arange(n), "tag_id": tid, "time_s": t, "u": uv[:, 0], "v": uv[:, 1]}))
    return pd.concat(rows, ignore_index=True)


def test_single_view_on_the_motion_plane_is_exact():
    det = sample_camera("cam2", 0.0, 0.0)
    disp = single_view_displacement(det, CAMS["cam2"], "cam2", [0, -101.0, 0], [0, 1.0, 0], (0.0, 0.4))
    true = truth_x(disp["time_s"].to_numpy())
    np.testing.assert_allclose(disp["x_mm"], true, atol=1e-6)
    np.testing.assert_allclose(disp[["y_mm", "z_mm"]], 0.0, atol=1e-6)


def test_interpolate_track_is_exact_for_cubics_and_never_extrapolates():
    t = np.cumsum(np.full(20, 1 / 60.0))
    frame = np.arange(20)
    uv = np.column_stack([3 * t ** 3 - t + 1, -2 * t ** 2 + 5])
    tq = np.array([t[3] + 0.004, t[10] + 0.011, t[0] - 0.001, t[-1] + 0.001, t[5]])
    out = interpolate_track(t, frame, uv, tq)
    np.testing.assert_allclose(out[:2, 0], 3 * tq[:2] ** 3 - tq[:2] + 1, atol=1e-12)
    np.testing.assert_allclose(out[:2, 1], -2 * tq[:2] ** 2 + 5, atol=1e-12)
    assert np.all(np.isnan(out[2:4]))
    np.testing.assert_allclose(out[4], uv[5])
    # a gap wider than max_gap_frames + 1 is not bridged
    keep = np.r_[0:8, 11:20]
    out = interpolate_track(t[keep], frame[keep], uv[keep], np.array([t[9]]), max_gap_frames=1)
    assert np.all(np.isnan(out))
    # ... but a query on a sample next to such a gap is that sample (on either side of it)
    out, order, _ = interpolate_track(t[keep], frame[keep], uv[keep], np.array([t[7], t[11], t[19]]),
                                      max_gap_frames=1, return_order=True)
    np.testing.assert_array_equal(out, uv[[7, 11, 19]])
    assert np.all(order == EXACT_ORDER)
    lone = np.r_[0:3, 6, 10:20]  # a lone sample between two wide gaps
    np.testing.assert_array_equal(interpolate_track(t[lone], frame[lone], uv[lone], np.array([t[6]]))[0], uv[6])


def test_interpolate_track_keeps_resonance_peaks_between_frames():
    # a 5.5 Hz peak read half-way between 60 fps frames: the 4-point rule shrinks it by
    # 1 - (9 cos(x/2) - cos(3x/2)) / 8 = 0.25 % (x = omega dt); the 6-point rule by 0.02 %
    fps, f, a = 60.0, 5.5, 50.0
    x = 2 * np.pi * f / fps
    t = np.arange(40) / fps
    uv = np.column_stack([a * np.cos(2 * np.pi * f * (t - t[20] - 0.5 / fps)), np.zeros(40)])
    peak = interpolate_track(t, np.arange(40), uv, np.array([t[20] + 0.5 / fps]))[0, 0]
    cubic = a * (9 * np.cos(x / 2) - np.cos(3 * x / 2)) / 8
    quintic = a * (150 * np.cos(x / 2) - 25 * np.cos(3 * x / 2) + 3 * np.cos(5 * x / 2)) / 128
    assert a - cubic > 0.1  # what the 4-point rule lost (0.12 mm)
    np.testing.assert_allclose(peak, quintic, atol=1e-9)
    assert abs(peak - a) < 0.015
    # with a frame missing among the outer neighbours (no gap allowed), the 4-point rule
    keep = np.r_[0:18, 19:40]
    p4 = interpolate_track(t[keep], np.arange(40)[keep], uv[keep], np.array([t[20] + 0.5 / fps]), max_gap_frames=0)[0, 0]
    np.testing.assert_allclose(p4, cubic, atol=1e-9)


def test_exposure_corrected_recovers_mid_exposure_positions():
    # a frame records the mean position over its shutter time: A cos(w t) sinc(w T / 2)
    fps, f, a, T = 60.0, 5.5, 300.0, 1 / 165
    w = 2 * np.pi * f
    frame = np.arange(120)
    t = frame / fps + 0.37
    mid = a * np.cos(w * t)
    recorded = mid * np.sin(w * T / 2) / (w * T / 2)
    det = pd.DataFrame({"tag_id": 3, "frame": frame, "time_s": t, "u": recorded + 900.0, "v": 0.5 * recorded})
    det = det.drop(index=[50]).iloc[::-1]  # a missing frame; rows in any order
    out = exposure_corrected(det, T).sort_values("frame")
    rec = det.sort_values("frame")
    inner = ~out["frame"].isin([0, 49, 51, 119]).to_numpy()  # rows with both neighbour frames
    err = out["u"].to_numpy() - 900.0 - a * np.cos(w * out["time_s"].to_numpy())
    bias = rec["u"].to_numpy() - 900.0 - a * np.cos(w * rec["time_s"].to_numpy())
    assert np.abs(bias).max() > 0.5  # 0.18 % of 300 px
    assert np.abs(err[inner]).max() < 0.04 * np.abs(bias).max()
    np.testing.assert_allclose(out["v"].to_numpy()[inner], 0.5 * (out["u"].to_numpy()[inner] - 900.0), atol=1e-9)
    np.testing.assert_array_equal(out["u"].to_numpy()[~inner], rec["u"].to_numpy()[~inner])
    pd.testing.assert_frame_equal(exposure_corrected(det, 0.0), det)


@pytest.mark.parametrize("offsets", [(0.0, 0.0042, -0.0071)])
def test_multi_view_dlt_with_unsynchronised_cameras(offsets):
    drifts = (0.0, 30.0, -45.0)
    tracks = {c: sample_camera(c, o, d) for c, o, d in zip(CAMS, offsets, drifts)}
    ref = tracks["cam1"]
    grid = ref[["tag_id", "frame", "time_s"]]
    disp = multi_view_displacement(tracks, CAMS, grid, (0.0, 0.4))
    assert {v for v, _ in view_names(list(CAMS))} == set(disp["view"])
    for view, g in disp.groupby("view"):
        err = g["x_mm"].to_numpy() - truth_x(g["time_s"].to_numpy())
        # interpolating the other cameras' tracks by < 1 frame: cubic error of a 2 Hz, 25 mm sine
        assert np.sqrt(np.mean(err ** 2)) < 0.01, view
        assert np.sqrt(np.mean(g[["y_mm", "z_mm"]].to_numpy() ** 2)) < 0.01
        # at the record's ends only linear interpolation is possible: a Delta^2/8 bound
        assert np.abs(err).max() < A_MM * (2 * np.pi * F_HZ / 59.94) ** 2 / 8 + 1e-3
    n_all = (disp["view"] == "all").sum()
    assert n_all >= 0.98 * len(grid)


def test_library_never_imports_prefect_or_dvc():
    code = ("import importlib, pkgutil, sys, shakecam\n"
            "for m in pkgutil.walk_packages(shakecam.__path__, 'shakecam.'):\n"
            "    importlib.import_module(m.name)\n"
            "bad = [m for m in sys.modules if m.split('.')[0] in ('prefect', 'dvc', 'prefect_dask')]\n"
            "print(bad); sys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


def test_interpolate_track_reports_its_stencil():
    t = np.arange(30) / 60.0
    frame = np.arange(30)
    uv = np.column_stack([np.sin(5 * t), np.cos(5 * t)])
    keep = ~np.isin(frame, [7, 8])  # two misses in a row: frames 6 -> 9 are 3 apart
    tq = np.array([t[15] + 0.004, t[15], t[9] + 0.004, t[28] + 0.004, t[29], 1.0])
    out, order, err = interpolate_track(t[keep], frame[keep], uv[keep], tq, max_gap_frames=1, return_order=True)
    from shakecam.measure import EXACT_ORDER

    assert order.tolist() == [6, EXACT_ORDER, 2, 2, EXACT_ORDER, 0]
    assert np.isnan(out[-1]).all() and np.isfinite(out[:-1]).all()
    true = np.column_stack([np.sin(5 * tq[:-1]), np.cos(5 * tq[:-1])])
    assert np.all(err[[0, 1, 4, 5]] == 0)
    # a linear answer's error estimate: the chord's sag, within 10 % of the actual error here
    np.testing.assert_allclose(err[[2, 3]], np.abs(out[[2, 3]] - true[[2, 3]]), rtol=0.1)
    np.testing.assert_array_equal(out, interpolate_track(t[keep], frame[keep], uv[keep], tq, max_gap_frames=1))


def test_interpolate_track_estimates_the_error_of_its_2_and_4_point_answers():
    """At a record's ends only the 4-point and linear rules have samples on both sides: at 30 fps
    and 4 Hz they are off by 1.2 % and 9 % of the amplitude at a peak, and their remainder
    estimates (divided differences) match the actual errors over all phases (rms within 10 %)."""
    w = 2 * np.pi * 4.0
    est, actual = {2: [], 4: []}, {2: [], 4: []}
    for ph in np.linspace(0, 2 * np.pi, 37)[:-1]:
        t, frame = np.arange(30) / 30.0, np.arange(30)
        uv = 20.0 * np.column_stack([np.sin(w * t + ph), np.cos(w * t + ph)])
        tq = np.array([t[27] + 0.0123, t[28] + 0.0123, t[1] + 0.02, t[0] + 0.02, t[14] + 0.0123])
        out, order, err = interpolate_track(t, frame, uv, tq, max_gap_frames=1, return_order=True)
        assert order.tolist() == [4, 2, 4, 2, 6]
        assert np.all(err[4] == 0)  # the 6-point rule's error is not estimated (0.17 % here)
        true = 20.0 * np.column_stack([np.sin(w * tq + ph), np.cos(w * tq + ph)])
        for p in (2, 4):
            est[p] += list(err[order == p].ravel())
            actual[p] += list(np.abs(out - true)[order == p].ravel())
    for p, (lo, hi) in ((2, (0.9, 1.4)), (4, (0.1, 0.2))):
        rms_e, rms_a = np.sqrt(np.mean(np.square(est[p]))), np.sqrt(np.mean(np.square(actual[p])))
        assert lo < rms_a < hi, (p, rms_a)
        assert abs(rms_e / rms_a - 1) < 0.1, (p, rms_e, rms_a)


def test_dlt_down_weights_a_coordinate_read_by_linear_interpolation_at_a_peak():
    """A camera with two misses in a row next to a resonance peak: its chord there barely counts."""
    fps, f_hz, amp = 59.94, 5.5, 50.0

    def track(name, offset_s):
        n = 120
        t = np.arange(n) / fps + offset_s
        xyz = np.tile(REST[0], (n, 1))
        xyz[:, 0] += amp * np.sin(2 * np.pi * f_hz * (t - 0.5)) * (t > 0.5)
        uv = project_points(xyz, CAMS[name])
        return pd.DataFrame({"frame": np.arange(n), "tag_id": 0, "time_s": t, "u": uv[:, 0], "v": uv[:, 1]})

    tracks = {"cam1": track("cam1", 0.0), "cam2": track("cam2", 0.0081), "cam3": track("cam3", -0.0043)}
    ref = tracks["cam1"]
    t_ref = ref["time_s"].to_numpy()
    x_ref = np.sin(2 * np.pi * f_hz * (t_ref - 0.5)) * (t_ref > 0.5)
    k = int(np.argmax(np.where(t_ref > 1.0, np.abs(x_ref), 0)))  # a peak
    cam2 = tracks["cam2"]
    f0 = int(cam2["frame"].to_numpy()[np.searchsorted(cam2["time_s"].to_numpy(), t_ref[k]) - 1])  # just before
    tracks["cam2"] = cam2[~cam2["frame"].isin([f0 - 2, f0 - 1, f0 + 2, f0 + 3])]  # linear only around the peak
    disp = multi_view_displacement(tracks, CAMS, ref[["tag_id", "frame", "time_s"]], (0.0, 0.4),
                                   max_interp_error_px=None)  # every reading counts, weighted
    all_ = disp[disp["view"] == "all"].set_index("time_s")
    pair = disp[disp["view"] == "cam1+cam2"].set_index("time_s")
    t_k = t_ref[k]
    true = amp * np.sin(2 * np.pi * f_hz * (t_k - 0.5))
    import shakecam.measure as measure

    plain = {}
    saved = measure.DETECTION_NOISE_PX
    try:
        measure.DETECTION_NOISE_PX = np.inf  # every row weighs 1: the unweighted DLT
        d0 = multi_view_displacement(tracks, CAMS, ref[["tag_id", "frame", "time_s"]], (0.0, 0.4),
                                     max_interp_error_px=None)
    finally:
        measure.DETECTION_NOISE_PX = saved
    for v in ("all", "cam1+cam2"):
        plain[v] = d0[d0["view"] == v].set_index("time_s").loc[t_k]
    # unweighted, cam2's chord pulls the point by 0.2 mm in x and 1.5 mm in depth (y); weighted, its
    # u row (along the motion) hardly counts and the point is within 0.02 / 0.05 mm
    assert abs(plain["all"]["x_mm"] - true) > 0.1 and abs(plain["all"]["y_mm"]) > 1.0
    assert abs(all_.loc[t_k, "x_mm"] - true) < 0.02 and abs(all_.loc[t_k, "y_mm"]) < 0.05
    # a pair cannot do without cam2's u row (depth): unweighted
    assert pair.loc[t_k, "x_mm"] == plain["cam1+cam2"]["x_mm"]
    # where every view was read by 4-6 points nothing changes
    both = d0.merge(disp, on=["time_s", "tag_id", "view"], suffixes=("_0", "_w"))
    sharp = np.abs(both["time_s"] - t_k) > 0.1
    np.testing.assert_allclose(both.loc[sharp & (both["time_s"] > 0.1) & (both["time_s"] < 1.9), "x_mm_w"],
                               both.loc[sharp & (both["time_s"] > 0.1) & (both["time_s"] < 1.9), "x_mm_0"], atol=1e-9)
    # with max_interp_error_px the chord does not count at all: the pair has no row at the peak (its
    # unweighted chord was off), "all" is cam1 + cam3, and the rows elsewhere are the same (but at the
    # record's ends, read by the linear rule too)
    assert abs(pair.loc[t_k, "x_mm"] - true) > 0.1
    ds = multi_view_displacement(tracks, CAMS, ref[["tag_id", "frame", "time_s"]], (0.0, 0.4), max_interp_error_px=0.2)
    pair_s = ds[ds["view"] == "cam1+cam2"].set_index("time_s")
    all_s = ds[ds["view"] == "all"].set_index("time_s")
    assert t_k not in pair_s.index and t_k in pair.index
    assert all_s.loc[t_k, "n_views"] == 2 and abs(all_s.loc[t_k, "x_mm"] - true) < 0.02
    assert abs(all_s.loc[t_k, "y_mm"]) < 0.05
    same = ds.merge(disp, on=["time_s", "tag_id", "view"], suffixes=("_s", "_w"))
    far = (np.abs(same["time_s"] - t_k) > 0.1) & (same["time_s"] > 0.1) & (same["time_s"] < 1.9)
    np.testing.assert_allclose(same.loc[far, "x_mm_s"], same.loc[far, "x_mm_w"], atol=1e-9)


def test_all_view_displacement_does_not_step_when_a_view_drops_out():
    """Pose errors: the three rays miss each other and the DLT point depends on which views see the
    tag. A static tag must keep a zero displacement when one camera loses it during the record (blur
    near resonance): the rest point is triangulated with each row's own views and weights."""
    tracks = {c: sample_camera(c, 0.0, 0.0) for c in CAMS}
    for name, d in tracks.items():  # the tags stand still
        for tid, rest in zip((0, 6), REST):
            m = d["tag_id"] == tid
            d.loc[m, ["u", "v"]] = project_points(np.tile(rest, (int(m.sum()), 1)), CAMS[name])
    # cam3's pixels as a camera 0.15 deg off its solved pose would see them: the rays no longer meet
    cam = CAMS["cam3"]
    rot = cv2.Rodrigues(np.array([0.0, np.deg2rad(0.15), 0.0]))[0]
    seen_by = CameraModel(K=cam.K, dist=cam.dist, R=rot @ cam.R, t=rot @ cam.t)
    d3 = tracks["cam3"]
    for tid, rest in zip((0, 6), REST):
        m = d3["tag_id"] == tid
        d3.loc[m, ["u", "v"]] = project_points(np.tile(rest, (int(m.sum()), 1)), seen_by)
    # cam2 loses tag 0 on frames 150-299
    d2 = tracks["cam2"]
    tracks["cam2"] = d2[~((d2["tag_id"] == 0) & (d2["frame"] >= 150))].reset_index(drop=True)
    grid = tracks["cam1"][["tag_id", "frame", "time_s"]]
    disp = multi_view_displacement(tracks, CAMS, grid, (0.0, 0.4))
    g = disp[(disp["view"] == "all") & (disp["tag_id"] == 0)].sort_values("time_s")
    assert (g["n_views"] == 2).sum() > 100 and (g["n_views"] == 3).sum() > 100
    step = np.abs(g[["x_mm", "y_mm", "z_mm"]].to_numpy()).max()
    assert step < 1e-6, step  # 3.2 mm with the rest point of all three views (before)
