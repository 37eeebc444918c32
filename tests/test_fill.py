"""The smooth step (shakecam/fill.py) on a small synthetic results folder.

The folder is built here, without videos or detection: campaign.yaml (two cameras,
a rolling shutter on the reference camera), stages/detect/cam1.json, the reference
camera's detections (rows of the tracked tags, for the grid's mid-exposure times) and
stages/measure/displacement.parquet with single-view ("cam1", "cam2", on each camera's
own clock) and multi-view ("all", on the reference grid) rows of an analytic damped
sinusoid, with blur-like gaps near the velocity peaks and one gap of every view.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from shakecam import clocks
from shakecam.fill import FUSED_VIEW
from shakecam.fill_check import fill_metrics
from shakecam.layout import ResultsLayout
from shakecam.steps.smooth import smooth_step
from shakecam.io import read_json, read_parquet, write_json, write_parquet
from shakecam.params import SmoothParams, merge_params, section_params

FPS = 30.0
EXPOSURE_S = 1.0 / 120.0
READOUT_S = 0.02  # cam1 rolling shutter: per-tag, slowly varying grid times
HEIGHT = 720
CAM_OFFSETS_S = {"cam2": 0.0123, "cam3": -0.0071}  # other cameras' frames start between cam1's
NOISE_SINGLE_MM = 0.05
NOISE_MULTI_MM = 0.03


def damped_sine(amplitude_mm: float, f_hz: float, zeta: float, t0_s: float):
    """Free vibration from rest at t0 (impulse): (M,) times (s) -> (M, 3) xyz displacement (mm).

    x = A exp(-zeta w t) sin(w_d t), y = 0, z = 0.02 x (a little vertical sway).
    """
    w = 2 * np.pi * f_hz
    wd = w * np.sqrt(1 - zeta ** 2)

    def fn(t):
        tt = np.clip(np.asarray(t, float) - t0_s, 0.0, None)
        x = amplitude_mm * np.exp(-zeta * w * tt) * np.sin(wd * tt)
        return np.column_stack([x, np.zeros_like(x), 0.02 * x])

    return fn


def write_synthetic_results(root: Path, truth_fns: dict, n_frames: int, seed: int = 0, fps: float = FPS,
                            gap_s: tuple[float, float] = (4.0, 4.3), miss_speed_mm_s: float = 120.0,
                            miss_prob: float = 0.6, n_cameras: int = 2) -> tuple[Path, Path, dict]:
    """A campaign folder and a results folder up to the measure step.

    Parameters
    ----------
    root : Path
        Parent folder; creates ``campaign/`` and ``results/``.
    truth_fns : dict tag_id -> (level, fn)
        ``fn(t (M,) s) -> (M, 3)`` displacement (mm) of the tag.
    n_frames : int
        Reference camera frames (cam2 records the same number).
    gap_s : (2,)
        Interval (reference clock, s) in which no camera sees any tag.
    miss_speed_mm_s, miss_prob : float
        A camera misses a tag with probability ``miss_prob`` where |dx/dt| exceeds
        ``miss_speed_mm_s`` (motion blur).
    n_cameras : int
        2 or 3 (cam1 = reference, rolling shutter; the others global shutter, offset clocks).

    Returns
    -------
    campaign_dir, results_dir : Path
    info : dict
        ``grid``: tag -> (N,) true mid-exposure times of the tag on cam1; ``measured``:
        tag -> (N,) bool, frames with a sample of any view associated; ``cam1_seen``: tag ->
        (N,) bool; ``truth``: tag -> (t (M,), xyz (M, 3)).
    """
    rng = np.random.default_rng(seed)
    camp, res = root / "campaign", root / "results"
    (camp / "videos").mkdir(parents=True)
    cams = {}
    names = ["cam1", "cam2", "cam3"][:n_cameras]
    for c in names:
        readout = READOUT_S if c == "cam1" else 0.0
        (camp / "videos" / f"{c}.mp4").write_bytes(b"")  # campaign.yaml needs the file, not its content
        cams[c] = {"video": f"videos/{c}.mp4", "exposure_s": EXPOSURE_S, "rolling_shutter_readout_s": readout,
                   "intrinsics": {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0}}
    doc = {"name": "synthetic-fill", "tag_family": "tag25h9", "tag_size_mm": 30.0, "cameras": cams,
           "sync": {"reference": "cam1", "method": "none"}, "rest_window_s": [0.0, 0.8],
           "reference_tags": {"10": [-150.0, -80.0, 0.0], "11": [150.0, -80.0, 0.0], "12": [-150.0, 80.0, 0.0],
                              "13": [150.0, 80.0, 0.0]},
           "tracked_tags": {str(t): {"label": f"L{lv}-{t}", "level": lv} for t, (lv, _) in truth_fns.items()},
           "motion_plane": {"point": [0.0, -100.0, 0.0], "normal": [0.0, 1.0, 0.0]}}
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    write_json({"camera": "cam1", "fps": fps, "n_frames": n_frames, "width": 1280, "height": HEIGHT,
                "duration_s": n_frames / fps}, res / "stages" / "detect" / "cam1.json")

    frames = np.arange(n_frames)
    rows, dets = [], []
    info = {"grid": {}, "measured": {}, "truth": {}, "cam1_seen": {}}
    for tid, (level, fn) in truth_fns.items():
        # the tag's image row moves with its vertical motion: rolling-shutter time stamps vary per frame
        row = 200.0 + 120.0 * level + 2.0 * fn(frames / fps)[:, 2]
        t1 = clocks.exposure_mid_tau_s(frames, row, fps, EXPOSURE_S, READOUT_S, HEIGHT)
        times = {"cam1": t1}
        for c in names[1:]:
            times[c] = CAM_OFFSETS_S[c] + clocks.exposure_mid_tau_s(frames, np.full(n_frames, 300.0), fps,
                                                                    EXPOSURE_S, 0.0, HEIGHT)
        tf = np.arange(0.0, n_frames / fps + 0.1, 1e-3)
        info["truth"][tid] = (tf, fn(tf))
        seen = {}
        for c, t in times.items():
            h = 1e-4
            speed = np.abs(fn(t + h)[:, 0] - fn(t - h)[:, 0]) / (2 * h)
            miss = (speed > miss_speed_mm_s) & (rng.random(n_frames) < miss_prob)
            miss |= (t >= gap_s[0]) & (t <= gap_s[1])
            seen[c] = ~miss
            xyz = fn(t) + NOISE_SINGLE_MM * rng.standard_normal((n_frames, 3))
            xyz[:, 1] = 0.0  # single view: in the motion plane by construction
            rows.append(pd.DataFrame({"time_s": t[~miss], "tag_id": np.int64(tid), "view": c,
                                      "x_mm": xyz[~miss, 0], "y_mm": xyz[~miss, 1], "z_mm": xyz[~miss, 2],
                                      "source": "measured", "n_views": np.int64(1)}))
            if c == "cam1":
                dets.append(pd.DataFrame({"frame": frames[~miss], "time_s": t[~miss], "tag_id": np.int64(tid),
                                          "u": 640.0, "v": row[~miss]}))
        # multi-view on the reference grid: cam1 at the frame and another camera on both sides of the instant
        n_seen = seen["cam1"].astype(int)
        measured = seen["cam1"].copy()
        for c in names[1:]:
            t2 = times[c]
            j = np.searchsorted(t2, t1) - 1
            jj = np.clip(j, 0, n_frames - 2)
            n_seen += (j >= 0) & (j < n_frames - 1) & seen[c][jj] & seen[c][jj + 1]
            # a frame of this camera belongs to the nearest reference frame
            k2 = np.clip(np.round((t2 - t1[0]) * fps).astype(int), 0, n_frames - 1)
            near = np.abs(t2 - t1[k2]) <= 0.5 / fps
            measured[k2[seen[c] & near]] = True
        both = seen["cam1"] & (n_seen >= 2)
        xyz = fn(t1) + NOISE_MULTI_MM * rng.standard_normal((n_frames, 3))
        rows.append(pd.DataFrame({"time_s": t1[both], "tag_id": np.int64(tid), "view": "all",
                                  "x_mm": xyz[both, 0], "y_mm": xyz[both, 1], "z_mm": xyz[both, 2],
                                  "source": "measured", "n_views": n_seen[both].astype("int64"),
                                  "reprojection_px": 0.1 + 0.0 * t1[both]}))
        measured |= both
        info["grid"][tid] = t1
        info["measured"][tid] = measured
        info["cam1_seen"][tid] = seen["cam1"]
    disp = pd.concat(rows, ignore_index=True).sort_values(["view", "tag_id", "time_s"], kind="stable")
    write_parquet(disp.reset_index(drop=True), res / "stages" / "measure" / "displacement.parquet")
    write_parquet(pd.concat(dets, ignore_index=True), res / "detections" / "cam1.parquet")
    return camp, res, info


TRUTH = {0: (2, damped_sine(20.0, 2.2, 0.02, 1.0)), 1: (1, damped_sine(9.0, 2.2, 0.02, 1.0))}
N_FRAMES = 270  # 9 s at 30 fps


@pytest.fixture(scope="module")
def smoothed(tmp_path_factory):
    root = tmp_path_factory.mktemp("fill")
    camp, res, info = write_synthetic_results(root, TRUTH, N_FRAMES)
    params = merge_params(None)
    out = smooth_step(camp, res, params)
    return camp, res, info, params, out


def test_every_tag_every_frame_sources_and_std(smoothed):
    camp, res, info, params, out = smoothed
    df = read_parquet(out)
    fused = df[df["view"] == FUSED_VIEW]
    assert set(fused["tag_id"]) == set(TRUTH)
    for tid in TRUTH:
        g = fused[fused["tag_id"] == tid].sort_values("time_s")
        assert len(g) == N_FRAMES
        # the grid is the reference camera's mid-exposure of the tag's row: its detected row where
        # detected (exact), else interpolated from the track (within a few rows' readout)
        np.testing.assert_allclose(g["time_s"].to_numpy()[info["cam1_seen"][tid]],
                                   info["grid"][tid][info["cam1_seen"][tid]], rtol=0, atol=1e-12)
        np.testing.assert_allclose(g["time_s"].to_numpy(), info["grid"][tid], rtol=0, atol=READOUT_S * 10 / HEIGHT)
        assert np.all(np.isfinite(g[["x_mm", "y_mm", "z_mm"]].to_numpy()))
        sd = g[["x_std_mm", "y_std_mm", "z_std_mm"]].to_numpy()
        assert np.all(np.isfinite(sd)) and np.all(sd > 0)
        expect = np.where(info["measured"][tid], "smoothed", "filled")
        assert (g["source"].to_numpy() == expect).all()
        filled = expect == "filled"
        assert filled.sum() >= 9  # the 0.3 s gap of every view, plus blur misses
        assert (g["n_views"].to_numpy()[filled] == 0).all() and (g["n_views"].to_numpy()[~filled] >= 1).all()
        # inside a gap the band is wider than on measured frames
        assert np.median(sd[filled, 0]) > np.median(sd[~filled, 0])


def test_filled_rmse_and_coverage(smoothed):
    camp, res, info, params, out = smoothed
    df = read_parquet(out)
    m = fill_metrics(df, info["truth"])
    for tid in TRUTH:
        rec = m["tags"][str(tid)]
        assert rec["filled"]["n"] == rec["n_filled"] > 0
        # the tag moves +-20 / +-9 mm at 2.2 Hz; gaps of up to 9 frames (0.3 s)
        assert rec["filled"]["rmse_x_mm"] < 0.5, rec
        assert rec["smoothed"]["rmse_x_mm"] < 0.06, rec  # below the single-view noise (0.05 mm) + timing
        # calibrated bands (gap_std_scale): ~0.85-1.0 here (17/20 of tag 0's filled samples);
        # uncalibrated they covered 100 % with a std 3-7x the error
        assert rec["filled"]["coverage_2sigma_x"] >= 0.8, rec
        assert rec["smoothed"]["coverage_2sigma"] >= 0.9, rec  # honest bands on measured frames too
    assert m["all"]["filled"]["n"] == sum(m["tags"][str(t)]["n_filled"] for t in TRUTH)
    no_truth = fill_metrics(df)
    assert set(no_truth["tags"]["0"]) == {"n_frames", "n_filled", "filled_fraction"}
    assert no_truth["tags"]["0"]["filled_fraction"] == pytest.approx(np.mean(~info["measured"][0]))


def test_measured_rows_pass_through_unchanged(smoothed):
    camp, res, info, params, out = smoothed
    measured = read_parquet(res / "stages" / "measure" / "displacement.parquet")
    df = read_parquet(out)
    got = df[df["view"] != FUSED_VIEW][list(measured.columns)].reset_index(drop=True)
    pd.testing.assert_frame_equal(got, measured, check_exact=True)
    assert df[df["view"] != FUSED_VIEW][["x_std_mm", "y_std_mm", "z_std_mm"]].isna().all().all()
    assert set(df["source"]) == {"measured", "smoothed", "filled"}


def test_summary_json(smoothed):
    camp, res, info, params, out = smoothed
    s = read_json(ResultsLayout(res).smooth_summary)
    assert s["views"]["multi"] == ["all"] and s["views"]["single"] == ["cam1", "cam2"]
    assert s["views"]["single_view_axes"] == ["x", "z"]  # y is the plane normal
    assert s["modal_frequencies_hz"][0] == pytest.approx(2.2, rel=0.03)
    for tid in TRUTH:
        t = s["tags"][str(tid)]
        assert t["filled_fraction"] == pytest.approx(np.mean(~info["measured"][tid]))
        for ax in ("x", "y", "z"):
            a = t["axes"][ax]
            assert a["model"] and set(a["r_mm2_per_view"]) == {"all", "cam1", "cam2"}
            ll = np.array(a["em_loglik"])
            assert np.all(np.diff(ll) >= -1e-6 * np.abs(ll[:-1]))  # EM never decreases the likelihood
        assert t["axes"]["x"]["r_mm2_per_view"]["all"] == pytest.approx(NOISE_MULTI_MM ** 2, rel=0.5)
    # per-view noise of x (tag 0, whose blur gaps leave enough single-view samples): the
    # triangulation is the better view (0.03 vs 0.05 mm)
    r = s["tags"]["0"]["axes"]["x"]["r_mm2_per_view"]
    assert r["all"] < r["cam1"] and r["all"] < r["cam2"]


def test_an_axis_no_view_measured_is_a_fill(smoothed):
    """y (the plane normal) is measured by the multi-view rows only: on a frame that only single
    views saw, its std is the calibrated fill's band, not a measured sample's."""
    camp, res, info, params, out = smoothed
    df = read_parquet(out)
    s = read_json(ResultsLayout(res).smooth_summary)
    n_only = 0
    for tid in TRUTH:
        g = df[(df["view"] == FUSED_VIEW) & (df["tag_id"] == tid)].sort_values("time_s")
        multi = np.isin(np.round(g["time_s"].to_numpy(), 9),
                        np.round(df[(df["view"] == "all") & (df["tag_id"] == tid)]["time_s"].to_numpy(), 9))
        only_single = (g["source"].to_numpy() == "smoothed") & ~multi
        axes = s["tags"][str(tid)]["axes"]
        assert axes["y"]["n_filled_axis_only"] == int(only_single.sum())
        assert axes["x"]["n_filled_axis_only"] == 0 and axes["z"]["n_filled_axis_only"] == 0
        n_only += int(only_single.sum())
        # the summary's filled / smoothed std of y count those frames as fills
        ys, fill_y = g["y_std_mm"].to_numpy(), ~multi
        assert axes["y"]["mean_std_filled_mm"] == pytest.approx(np.mean(ys[fill_y]), rel=1e-9)
        assert axes["y"]["mean_std_smoothed_mm"] == pytest.approx(np.mean(ys[multi]), rel=1e-9)
        fill_x = g["source"].to_numpy() == "filled"
        assert axes["x"]["mean_std_filled_mm"] == pytest.approx(np.mean(g["x_std_mm"].to_numpy()[fill_x]), rel=1e-9)
        if only_single.sum() >= 3:  # wider there than where the triangulation measured y
            assert np.median(ys[only_single]) > np.median(ys[multi])
    assert n_only >= 3  # the fixture's blur misses leave single-view-only frames


def test_deterministic_bytes(smoothed, tmp_path):
    camp, res, info, params, out = smoothed
    camp2, res2, _ = write_synthetic_results(tmp_path, TRUTH, N_FRAMES)
    out2 = smooth_step(camp2, res2, params)
    digest = [hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in (out, out2)]
    assert digest[0] == digest[1]
    assert ResultsLayout(res).smooth_summary.read_text().replace(str(camp), "") == \
        ResultsLayout(res2).smooth_summary.read_text().replace(str(camp2), "")


def test_virtual_gaps_take_the_reference_view_where_the_multi_view_row_is_missing(smoothed):
    """The virtual gaps' record of a tag: its `all` rows on the reference grid, and where blur left
    no `all` row but the reference camera saw the tag, that camera's row at the grid instant (not
    a gap next to the masked peaks); other cameras' rows (off the grid instants) and the plane's
    normal from single views are not used."""
    from shakecam.campaign import load_campaign
    from shakecam.fill import record_on_grid
    from shakecam.fill_check import virtual_gap_metrics

    camp, res, info, params, out = smoothed
    df = read_parquet(out)
    campaign = load_campaign(camp)
    tid = 0
    t, xyz, view = record_on_grid(campaign, df, tid, section_params(params, "smooth"))
    assert view == "all"
    m = df[(df["tag_id"] == tid) & (df["source"] == "measured")]
    a = m[m["view"] == "all"].set_index("time_s")["x_mm"]
    c1 = m[m["view"] == "cam1"].set_index("time_s")["x_mm"]
    on_all = np.isin(t, a.index.to_numpy())
    only_cam1 = np.isin(t, c1.index.to_numpy()) & ~on_all
    assert only_cam1.sum() >= 10  # blur misses of the other camera
    np.testing.assert_array_equal(xyz[on_all, 0], a.loc[t[on_all]].to_numpy())
    np.testing.assert_array_equal(xyz[only_cam1, 0], c1.loc[t[only_cam1]].to_numpy())
    assert np.all(np.isnan(xyz[~on_all & ~only_cam1, 0]))  # no view at the instant: still a gap
    assert np.all(np.isnan(xyz[only_cam1, 1]))  # the normal: single views do not measure it
    # the experiment masks the peaks of that record: the window's samples include the cam1 rows
    window = (1.0, 4.0)
    vg = virtual_gap_metrics(campaign, df, window, section_params(params, "smooth"), info["truth"], tag_id=tid)
    inside = (t >= window[0]) & (t < window[1]) & np.isfinite(xyz[:, 0])
    assert vg["medium"]["n"] == pytest.approx(0.1222 * inside.sum(), abs=2)
    # on the `all` rows alone (no fused rows: the former record) the peaks lay beside the blur's gaps
    # of `all`, filled across them: 10 mm off where the reference view measured the motion (2 mm here)
    only_all = virtual_gap_metrics(campaign, df[df["view"] != FUSED_VIEW], window, section_params(params, "smooth"),
                                   info["truth"], tag_id=tid)
    for k in ("medium", "severe"):
        assert vg[k]["rmse_mm"] < 0.4 * only_all[k]["rmse_mm"]


def test_gap_matched_heldout_runs_like_the_gaps():
    from shakecam.fill import _runs, gap_matched_heldout

    obs = np.ones(600, bool)
    for start, length in ((100, 9), (300, 9), (305 + 20, 2), (450, 1)):
        obs[start:start + length] = False
    held = gap_matched_heldout(obs, 0.1, seed=3, near_gaps_samples=30.0)
    assert not (held & ~obs).any()
    assert abs(held.sum() - 0.1 * obs.sum()) <= 9
    assert set(_runs(held)) <= {1, 2, 9}  # the record's gap lengths only
    # every run has observed, not held-out neighbours (it does not lengthen a real gap)
    edges = np.flatnonzero(np.diff(np.r_[0, held.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        assert obs[a - 1] and obs[b] and not held[a - 1] and not held[b]
    # near the gaps: most held-out samples within 60 samples of a real gap
    miss = np.flatnonzero(~obs)
    dist = np.min(np.abs(np.flatnonzero(held)[:, None] - miss[None]), axis=1)
    assert np.mean(dist <= 60) > 0.8
    np.testing.assert_array_equal(held, gap_matched_heldout(obs, 0.1, seed=3, near_gaps_samples=30.0))


def test_gap_std_scale_recovers_a_known_miscalibration():
    """Held-out errors drawn with std c * s (+ noise r): the conformal factor is c (+-2 c s then covers
    95.45 % of the fill's errors); clipped to the range, 1 with nothing held out."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    rng = np.random.default_rng(3)
    n, c_true, r = 4000, 0.3, 0.01 ** 2
    held = np.zeros(n, bool)
    for start in range(10, n - 20, 40):  # 99 runs of 5 samples
        held[start:start + 5] = True
    std = rng.uniform(0.5, 2.0, n)
    mean = np.zeros(n)
    y = c_true * std * rng.standard_normal(n) + np.sqrt(r) * rng.standard_normal(n)
    fit = SimpleNamespace(mean_mm=mean, std_mm=std, model=SimpleNamespace(params={"r_mm2": np.array([r])}))
    wide = (0.05, 20.0)
    c = gap_std_scale(y, fit, held, scale_range=wide)
    assert c == pytest.approx(c_true, rel=0.1)
    assert gap_std_scale(y, fit, held) == 1.0  # the default range: widen, never narrow
    assert gap_std_scale(y, fit, np.zeros(n, bool), scale_range=wide) == 1.0
    assert gap_std_scale(100 * y, fit, held, scale_range=wide) == 20.0  # clipped


def test_gap_std_scale_ignores_runs_held_out_at_rest():
    """Gaps where the frame moves, held-out runs only where it rests: they cannot calibrate the gaps."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    n = 600
    t = np.arange(n) / 60.0
    y = np.where(t > 5.0, 20.0 * np.sin(2 * np.pi * 2.0 * t), 0.0)
    y[400:410] = np.nan  # a gap at resonance
    held = np.zeros(n, bool)
    for start in range(20, 250, 30):  # runs at rest
        held[start:start + 5] = True
    fit = SimpleNamespace(mean_mm=np.nan_to_num(y), std_mm=np.full(n, 1.0),
                          model=SimpleNamespace(params={"r_mm2": np.array([1e-4])}))
    wide = (0.05, 20.0)
    assert gap_std_scale(y, fit, held, scale_range=wide) == 1.0
    # the same runs where it moves: calibrated (errors 0 -> the lower clip)
    held_moving = np.roll(held, 300)
    assert gap_std_scale(y, fit, held_moving & np.isfinite(y), scale_range=wide) == 0.05


def test_gap_matched_heldout_mirrors_the_gaps_phase():
    """Gaps over the peaks of an oscillation: phase-matched runs sit over peaks too, unmatched ones anywhere."""
    from shakecam.fill import _run_slices, gap_matched_heldout

    t = np.arange(1200) / 60.0
    y = 30.0 * np.sin(2 * np.pi * 5.0 * t)  # 12 samples per period
    obs = np.ones(t.size, bool)
    peaks = np.flatnonzero((np.abs(y) > 29.0) & (t > 8.0) & (t < 12.0))
    obs[peaks] = False  # runs of 1-3 samples centred on the peaks
    ym = np.where(obs, y, np.nan)

    def peak_share(held):
        mid = np.array([np.abs(y[sl]).max() for sl in _run_slices(held)])
        return float(np.mean(mid > 25.0))

    plain = gap_matched_heldout(obs, 0.1, seed=1, near_gaps_samples=60.0)
    matched = gap_matched_heldout(obs, 0.1, seed=1, near_gaps_samples=60.0, y_mm=ym, phase_tolerance=0.3,
                                  half_window=12)
    assert not (matched & ~obs).any() and matched.sum() > 0.05 * obs.sum()
    assert peak_share(matched) > 0.75 > 0.5 > peak_share(plain)  # measured 0.84 and 0.36
    np.testing.assert_array_equal(matched, gap_matched_heldout(obs, 0.1, seed=1, near_gaps_samples=60.0, y_mm=ym,
                                                               phase_tolerance=0.3, half_window=12))


def test_gap_std_scale_conformal_and_motion_level():
    """Conformal c: +-2 c s covers 95.45 % of held-out errors drawn with a known c (Student-t tails too);
    with errors proportional to the motion and runs held out where it moves 3/5 as much, the level
    scaling recovers the gaps' c."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    rng = np.random.default_rng(5)
    n, c_true, r = 6000, 0.3, 1e-6
    t = np.arange(n) / 60.0
    amp = np.where(t < 50.0, 12.0, 20.0)  # gaps in the second half, moving 5/3 as much
    signal = amp * np.sin(2 * np.pi * 2.0 * t)
    held = np.zeros(n, bool)
    for start in range(20, 2900, 25):
        held[start:start + 3] = True
    gaps = np.zeros(n, bool)
    for start in range(3100, 5900, 40):
        gaps[start:start + 3] = True
    std = np.full(n, 1.0)
    for normal, dist in ((True, rng.standard_normal), (False, lambda size: rng.standard_t(5, size) / np.sqrt(5 / 3))):
        err = c_true * (amp / 20.0) * dist(n)  # the error grows with the motion
        y = np.where(gaps, np.nan, signal + err)
        fit = SimpleNamespace(mean_mm=signal, std_mm=std, model=SimpleNamespace(params={"r_mm2": np.array([r])}))
        c = gap_std_scale(y, fit, held, half_window=30, scale_range=(0.05, 20.0))
        # 95.45 % of |e| / s below 2 c at the gaps' level: c = c_true for a normal, wider for t tails
        q = np.quantile(np.abs(err[held] * 20.0 / 12.0), 0.9545) / 2.0
        assert c == pytest.approx(q, rel=0.05)
        if normal:
            assert c == pytest.approx(c_true, rel=0.1)
        else:  # same variance, heavier tails: a wider band
            assert c > 1.1 * c_true


def test_gap_std_scale_conformal_subtracts_the_measurement_noise():
    """Held-out errors are fill error (std c s) plus the measurement's noise (variance r): with r of
    the order of s^2 (short gaps, a noisy camera) the conformal c is still the fill's own c."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    rng = np.random.default_rng(11)
    n, c_true = 8000, 0.5
    s = np.full(n, 0.04)
    held = np.zeros(n, bool)
    for start in range(10, 7000, 6):
        held[start:start + 2] = True
    gaps = np.zeros(n, bool)
    gaps[7500:7503] = True
    for r in (0.0, 0.04 ** 2, 2 * 0.04 ** 2):
        e = c_true * s * rng.standard_normal(n) + np.sqrt(r) * rng.standard_normal(n)
        fit = SimpleNamespace(mean_mm=np.zeros(n), std_mm=s, model=SimpleNamespace(params={"r_mm2": np.array([r])}))
        c = gap_std_scale(np.where(gaps, np.nan, e), fit, held, scale_range=(0.05, 20.0))
        # (the noise inside the halved score, sqrt(e^2 - r) / 2, gave 1.0 and 1.3 at the two noisy levels)
        assert c == pytest.approx(c_true, rel=0.1)
        # the default range's floor: held-out runs may widen the model's band, never narrow it
        assert gap_std_scale(np.where(gaps, np.nan, e), fit, held) == 1.0
        assert gap_std_scale(np.where(gaps, np.nan, 3 * e), fit, held) > 1.0


def test_smooth_tracks_noise_floor():
    """A floor on r holds in the fit (ML on a flexible model otherwise drives r to ~0 on a chirp)."""
    from shakecam import smooth

    t = np.arange(600) / 60.0
    rng = np.random.default_rng(2)
    y = 20 * np.sin(2 * np.pi * (1.0 + 0.3 * t) * t) + 0.05 * rng.standard_normal(t.size)
    (free,) = smooth.smooth_tracks(t, y[None], model="wna")
    (floored,) = smooth.smooth_tracks(t, y[None], model="wna", r_floor_mm2=[0.01])
    assert float(floored.model.params["r_mm2"][0]) >= 0.01 * (1 - 1e-9)
    assert float(floored.model.params["r_mm2"][0]) > float(free.model.params["r_mm2"][0])


def test_gap_std_scale_conformal_needs_21_samples_to_narrow():
    """Under 21 held-out samples the 95.45 % quantile is unbounded: the band may widen, never narrow."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    n = 600
    held = np.zeros(n, bool)
    for start in (100, 200, 300, 400):  # 4 runs of 5 = 20 samples
        held[start:start + 5] = True
    gaps = np.zeros(n, bool)
    gaps[500:505] = True
    fit = SimpleNamespace(mean_mm=np.zeros(n), std_mm=np.ones(n), model=SimpleNamespace(params={"r_mm2": np.array([0.0])}))
    wide = (0.05, 20.0)
    small = np.where(gaps, np.nan, 0.3 * np.sin(np.arange(n)))
    assert gap_std_scale(small, fit, held, scale_range=wide) == 1.0
    # (within the motion-level gain: the runs' surroundings move within a few % as much as the gap's)
    large = np.where(gaps, np.nan, 6.0 * np.sin(np.arange(n)))
    assert gap_std_scale(large, fit, held, scale_range=wide) == pytest.approx(np.max(np.abs(large[held])) / 2.0,
                                                                              rel=0.03)
    held[450:451] = True  # 21 samples: the 21st smallest, now allowed to narrow
    assert gap_std_scale(small, fit, held, scale_range=wide) == pytest.approx(np.max(np.abs(small[held])) / 2.0,
                                                                              rel=0.03)


@pytest.mark.slow
def test_base_excitation_mean_selected_and_fills_a_table_driven_roof():
    from shakecam import smooth
    from shakecam.fill import base_excitation_mean, select_and_fit

    fps = 59.94
    t = np.arange(1300) / fps
    from oscillator_truth import relative_response

    def table(tt):  # a chirp that stops 3 s before the end
        env = np.clip((tt - 1.0) / 1.0, 0, 1) * np.clip((t[-1] - 3.0 - tt) / 0.3, 0, 1)
        return 8.0 * env * np.sin(2 * np.pi * (3.5 * tt + 0.1 * tt ** 2))

    base = table(t)
    rng = np.random.default_rng(4)
    rel = relative_response(t, table, 5.5, 0.02)
    truth = base + 1.25 * rel
    y = truth + 0.02 * rng.standard_normal(t.size)
    # blur-like gaps: the fastest 15 % of the samples in the two seconds before the stop
    v = np.abs(np.gradient(truth, t))
    win = (t > t[-1] - 5.3) & (t < t[-1] - 3.3)
    gaps = win & (v > np.quantile(v[win], 0.85))
    ym = np.where(gaps, np.nan, y)
    sp = SmoothParams()
    f = smooth.find_modal_frequencies(t, ym, n_modes=1)
    mean, (bfit,) = base_excitation_mean(t, ym[None], base + 0.02 * rng.standard_normal(t.size), f[0])
    assert bfit.used and bfit.gamma[0] == pytest.approx(1.25, rel=0.05)
    f_res = smooth.find_modal_frequencies(t, ym - mean[0], n_modes=1)
    floor = [0.02 ** 2]
    (with_base,), (scores,) = select_and_fit(t, ym[None], sp.candidates, f, sp, r_floor_mm2=floor,
                                             mean_mm=mean, mean_freqs=f_res)
    (plain,), _ = select_and_fit(t, ym[None], sp.candidates, f, sp, r_floor_mm2=floor)
    assert with_base.model_name.endswith("+base") and with_base.mean_model_mm is not None
    assert set(scores) == {k + v for k in sp.candidates for v in ("", "+base")}
    err_base = np.sqrt(np.mean((with_base.mean_mm - truth)[gaps] ** 2))
    err_plain = np.sqrt(np.mean((plain.mean_mm - truth)[gaps] ** 2))
    assert err_base < 0.5 * err_plain
    # the forcing's time profile is fitted for the residual about the mean only
    assert with_base.q_weight is not None and with_base.q_weight.shape == t.shape
    assert plain.q_weight is None


def test_gap_std_scale_pools_replicate_sets():
    """Replicate held-out sets (each with its own fit) pool their scores: two sets of 12 samples
    reach the 21 samples the conformal rule needs to narrow, and give the 24-sample quantile."""
    from types import SimpleNamespace

    from shakecam.fill import gap_std_scale

    n = 600
    gaps = np.zeros(n, bool)
    gaps[500:505] = True
    held_a, held_b = np.zeros(n, bool), np.zeros(n, bool)
    for start in (100, 200, 300, 400):
        held_a[start:start + 3] = True
        held_b[start + 20:start + 23] = True
    fit_a = SimpleNamespace(mean_mm=np.zeros(n), std_mm=np.ones(n),
                            model=SimpleNamespace(params={"r_mm2": np.array([0.0])}))
    fit_b = SimpleNamespace(mean_mm=np.full(n, 0.05), std_mm=np.full(n, 0.5),
                            model=SimpleNamespace(params={"r_mm2": np.array([0.0])}))
    wide = (0.05, 20.0)
    y = np.where(gaps, np.nan, 0.3 * np.sin(np.arange(n)))
    assert gap_std_scale(y, fit_a, held_a, scale_range=wide) == 1.0  # 12 samples: may not narrow
    scores = np.sort(np.r_[np.abs(y[held_a]) / 1.0, np.abs(y[held_b] - 0.05) / 0.5])
    k = int(np.ceil(25 * 0.9545)) - 1
    assert gap_std_scale(y, [fit_a, fit_b], [held_a, held_b], scale_range=wide) == pytest.approx(scores[k] / 2.0,
                                                                                                rel=0.03)  # the motion-level gain


def test_gap_std_scale_keeps_runs_forced_like_the_gaps():
    """With a forcing profile, runs in another forcing regime (an impact, the quiet before a test) do not set c."""
    from types import SimpleNamespace

    from shakecam.fill import _runs_forced_like_the_gaps, gap_std_scale

    n = 1000
    w = np.ones(n)
    w[700:800] = 50.0  # an impact
    w[:100] = 0.01  # at rest
    gaps = np.zeros(n, bool)
    gaps[500:505] = True
    held = np.zeros(n, bool)
    starts = (20, 200, 250, 300, 350, 400, 450, 720, 760)
    for s in starts:
        held[s:s + 5] = True  # 6 runs where w = 1 (30 samples), one at rest, two at the impact
    e = np.zeros(n)
    e[200:460] = 0.5 * np.sin(np.arange(260))  # |e| / s up to 0.5 in the gaps' regime
    e[720:725] = 8.0  # the impact's runs are filled badly
    e[20:25] = 3.0
    y = np.where(gaps, np.nan, e)
    fit = SimpleNamespace(mean_mm=np.zeros(n), std_mm=np.ones(n), q_weight=w,
                          model=SimpleNamespace(params={"r_mm2": np.array([0.0])}))
    kept = _runs_forced_like_the_gaps(y, fit, held, 2.0)
    assert kept[200:455].sum() == 30 and not kept[720:725].any() and not kept[760:765].any() and not kept[20:25].any()
    assert np.array_equal(_runs_forced_like_the_gaps(y, fit, held, None), held)
    assert np.array_equal(_runs_forced_like_the_gaps(y, SimpleNamespace(q_weight=None), held, 2.0), held)
    few = np.zeros(n, bool)
    few[200:205] = few[720:725] = few[760:765] = True  # one run in the regime: too few, all kept
    assert np.array_equal(_runs_forced_like_the_gaps(y, fit, few, 2.0), few)
    wide = (0.05, 20.0)
    # the impact's run sets c without the guard (|e| / 2 s = 4, times the motion-level gain's root,
    # 1/2..2); with it (the default ratio, 2) the runs in the gaps' regime do (|e| / 2 s <= 0.25)
    c_all = gap_std_scale(y, fit, held, scale_range=wide, forcing_ratio=None)
    c = gap_std_scale(y, fit, held, scale_range=wide)
    assert c_all >= 2.0 and c <= 0.5 and np.isfinite(c)


def _correlated_error(rng, n: int, sigma: float, span: int = 9) -> np.ndarray:
    """(n,) zero-mean error with std ``sigma``, correlated over ~``span`` samples (moving average)."""
    e = np.convolve(rng.standard_normal(n + span), np.ones(span), mode="valid")[:n]
    return sigma * e / np.sqrt(span)


def test_level_accuracy_recovers_correlated_errors_of_a_rigid_floor():
    from shakecam.fill import level_accuracy

    rng = np.random.default_rng(3)
    n, fps = 2400, 60.0
    t = np.arange(n) / fps
    motion = 40.0 * np.sin(2 * np.pi * 5.0 * t)
    # the error doubles halfway (more blur later in a test): 0.02 then 0.04 mm, per tag, independent
    level = np.where(t < t[n // 2], 0.02, 0.04)
    for n_tags in (2, 3):
        d = [motion + level * _correlated_error(rng, n, 1.0) for _ in range(n_tags)]
        measured = [np.ones(n, bool)] * n_tags
        acc = level_accuracy([t] * n_tags, d, measured, half_window=12)
        assert acc is not None and len(acc) == n_tags
        for a in acc:
            first, second = a[100:n // 2 - 100], a[n // 2 + 100:-100]
            assert np.sqrt(np.mean(first ** 2)) == pytest.approx(0.02, rel=0.15)
            assert np.sqrt(np.mean(second ** 2)) == pytest.approx(0.04, rel=0.15)
    # one tag on the level, or no frame every tag measured: nothing to compare
    assert level_accuracy([t], [motion], [np.ones(n, bool)], 12) is None
    assert level_accuracy([t, t], [motion, motion], [np.ones(n, bool), np.zeros(n, bool)], 12) is None


def test_level_accuracy_reads_the_other_tags_at_their_own_instants():
    # a rolling shutter exposes two tags of one floor 4 ms apart: the same motion at other instants
    from shakecam.fill import level_accuracy

    fps = 60.0
    t1 = np.arange(1200) / fps
    t2 = t1 + 0.004
    f = 5.5
    d1, d2 = (50.0 * np.sin(2 * np.pi * f * tt) for tt in (t1, t2))
    ones = np.ones(t1.size, bool)
    acc = level_accuracy([t1, t2], [d1, d2], [ones, ones], half_window=11)
    naive = np.sqrt(np.mean((d1 - d2) ** 2) / 2)  # frame by frame: 50 mm x 2 pi 5.5 Hz x 4 ms / 2
    assert naive > 3.0
    for a in acc:
        # the cubic spline's error at 0.58 rad per frame: 0.009 % of the amplitude inside, up to
        # 0.07 % at its not-a-knot ends
        assert np.max(a[30:-30]) < 0.006 and np.max(a) < 0.05


def test_fused_std_carries_the_level_accuracy(tmp_path):
    """Two tags of one floor, each measured with its own slowly varying error (shared by its views):
    the smoother's noise-only std misses it; with the level's spread the band covers the truth."""
    fn = damped_sine(20.0, 2.2, 0.02, 1.0)
    truth = {0: (2, fn), 1: (2, fn)}
    camp, res, info = write_synthetic_results(tmp_path / "a", truth, N_FRAMES)
    path = res / "stages" / "measure" / "displacement.parquet"
    disp = read_parquet(path)
    rng = np.random.default_rng(7)
    sigma = 0.08
    tf = np.arange(0.0, N_FRAMES / FPS + 0.1, 1.0 / FPS)
    for tid in truth:
        err = _correlated_error(rng, tf.size, sigma, span=15)  # over 0.5 s: the smoother follows it
        sel = disp["tag_id"] == tid
        disp.loc[sel, "x_mm"] += np.interp(disp.loc[sel, "time_s"], tf, err)
    write_parquet(disp, path)
    cover, filled_std = {}, {}
    for on in (False, True):
        params = merge_params({"smooth": {"level_accuracy": on}})
        out = smooth_step(camp, res, params)
        df = read_parquet(out)
        f = df[(df["view"] == FUSED_VIEW) & (df["source"] == "filled")]
        filled_std[on] = f["x_std_mm"].to_numpy()
        m = fill_metrics(df, info["truth"])
        cover[on] = [m["tags"][str(t)]["smoothed"]["coverage_2sigma_x"] for t in truth]
        rmse = [m["tags"][str(t)]["smoothed"]["rmse_x_mm"] for t in truth]
        s = read_json(ResultsLayout(res).smooth_summary)["tags"]["0"]["axes"]["x"]
        if on:
            assert s["accuracy_std_mm"]["median"] == pytest.approx(sigma, rel=0.35), s["accuracy_std_mm"]
        else:
            assert s["accuracy_std_mm"] is None
    # noise-only band: 0.74 / 0.85 (the EM's r takes up part of the error); with the level's spread 0.95 / 0.99
    assert np.mean(cover[False]) < 0.82, cover
    assert min(cover[True]) >= 0.9, cover
    assert min(rmse) > 0.5 * sigma  # the estimates follow the error (the views share it): not a smoothing gain
    # filled frames keep their calibrated band
    assert filled_std[True].size > 0
    np.testing.assert_array_equal(filled_std[True], filled_std[False])


def test_short_record_calibrates_on_enough_held_out_samples(monkeypatch):
    """A 4 s record at 30 fps holds out about 12 samples per set: more sets are drawn (each a
    refit) until the calibration sees the 21 samples the conformal rank needs; a long record
    keeps one set. With fewer than 3 runs left by the guards the model's own band used to stay
    (on an independent simulator's 4 s campaign it covered 0.59 / 0.67 of the virtual gaps)."""
    from shakecam import fill

    seen = []
    real = fill.gap_std_scale

    def spy(y_mm, fit, held, half_window=None):
        seen.append([np.asarray(h, bool) for h in held])
        return real(y_mm, fit, held, half_window=half_window)

    monkeypatch.setattr(fill, "gap_std_scale", spy)
    sp = SmoothParams()
    rng = np.random.default_rng(3)

    def record(seconds):
        t = np.arange(int(seconds * FPS)) / FPS
        y = 20.0 * np.sin(2 * np.pi * 4.0 * t) * np.minimum(t / 2.0, 1.0) + rng.normal(0, 0.03, t.size)
        gaps = (np.abs(y) > 17.0) & (t > 2.0)
        gaps &= np.r_[True, ~gaps[:-1]]  # single-sample gaps at the peaks
        return t, np.where(gaps, np.nan, y)

    for seconds, sets in ((4.0, None), (40.0, 1)):
        seen.clear()
        t, y = record(seconds)
        fill.select_and_fit(t, y[None], ["oscillators"], [4.0], sp)
        (helds,) = seen
        per_set = [int(h.sum()) for h in helds]
        assert all(not np.any(h & ~np.isfinite(y)) for h in helds)  # held out of observed samples only
        if sets is None:
            assert len(helds) > 1 and per_set[0] < 21 <= sum(per_set), per_set
            assert len(helds) == int(np.ceil(21 / per_set[0]))
        else:
            assert len(helds) == sets and per_set[0] >= 21, per_set


@pytest.mark.slow
def test_the_plane_normal_beyond_the_last_multi_view_row_is_the_plane(tmp_path):
    """At a record's end the other camera stops first: the last frames have single views only, and
    the last multi-view rows are the worst (read by short stencils). A smoother extrapolated y (the
    plane's normal) from them, 13 mm off over 4 frames on an independent simulator's campaign. There
    the fused y is the single views' plane constraint, with the tag's spread about the plane as std."""
    camp, res, info = write_synthetic_results(tmp_path / "a", TRUTH, N_FRAMES)
    path = res / "stages" / "measure" / "displacement.parquet"
    disp = read_parquet(path)
    tid, n_end = 0, 5
    multi = (disp["view"] == "all") & (disp["tag_id"] == tid)
    t_multi = np.sort(disp.loc[multi, "time_s"].to_numpy())
    cut = t_multi[-n_end]
    disp = disp[~(multi & (disp["time_s"] >= cut))].copy()
    last = (disp["view"] == "all") & (disp["tag_id"] == tid) & (disp["time_s"] >= t_multi[-n_end - 4])
    disp.loc[last, "y_mm"] += np.linspace(0.5, 2.0, int(last.sum()))  # a depth trend in the last 4 rows
    write_parquet(disp, path)
    smooth_step(camp, res, merge_params(None))
    df = read_parquet(res / "displacement.parquet")
    g = df[(df["view"] == FUSED_VIEW) & (df["tag_id"] == tid)].sort_values("time_s")
    end = g["time_s"].to_numpy() >= cut - 1e-9
    single_only = end & (g["source"].to_numpy() == "smoothed")
    assert single_only.sum() >= n_end - 1
    y = g["y_mm"].to_numpy()
    assert np.all(y[single_only] == 0.0)  # the single views' y: in the plane by construction
    ys = g["y_std_mm"].to_numpy()[single_only]
    m = disp[(disp["view"] == "all") & (disp["tag_id"] == tid)]
    spread = np.sqrt(np.mean(m["y_mm"].to_numpy() ** 2))  # the multi-view y about the plane (y = 0)
    assert ys == pytest.approx(np.full(ys.size, spread), rel=0.05)
    s = read_json(ResultsLayout(res).smooth_summary)["tags"][str(tid)]["axes"]
    t_left = np.sort(m["time_s"].to_numpy())
    tg = g["time_s"].to_numpy()
    beyond = ((tg < t_left[0] - 1e-9) | (tg > t_left[-1] + 1e-9)) & (g["source"].to_numpy() == "smoothed")
    assert s["y"]["n_plane_constraint"] == int(beyond.sum()) and s["x"]["n_plane_constraint"] == 0
    # without it the trend is extrapolated: the model's y runs off past the last row
    import shakecam.fill as fill

    saved = fill._plane_beyond_span
    try:
        fill._plane_beyond_span = lambda *a: 0
        smooth_step(camp, res, merge_params(None))
    finally:
        fill._plane_beyond_span = saved
    g0 = read_parquet(res / "displacement.parquet")
    g0 = g0[(g0["view"] == FUSED_VIEW) & (g0["tag_id"] == tid)].sort_values("time_s")
    assert np.max(np.abs(g0["y_mm"].to_numpy()[single_only])) > 1.0


@pytest.mark.parametrize("overrides, field", [
    ({"model": "kalman"}, "smooth.model"),
    ({"candidates": ["wna", "kalman"]}, "smooth.candidates"),
    ({"single_views": "sometimes"}, "smooth.single_views"),
    ({"modal_frequencies_hz": [4.0, 0.0]}, "smooth.modal_frequencies_hz"),
    ({"n_modes": 0}, "smooth.n_modes"),
    ({"damping_ratio": 1.5}, "smooth.damping_ratio"),
    ({"base_input": "yes"}, "smooth.base_input"),
    ({"heldout_fraction": 0.2}, "smooth.heldout_fraction"),  # an internal constant now (fill.HELDOUT_FRACTION)
])
def test_smooth_params_are_checked_when_loaded(overrides, field):
    """A bad or unknown smooth parameter fails when params.yaml is loaded, naming the file and the key."""
    from shakecam.errors import CampaignError

    with pytest.raises(CampaignError) as e:
        merge_params({"smooth": overrides}, "params.yaml")
    assert str(e.value).startswith(f"params.yaml: {field}: "), str(e.value)
    assert section_params(merge_params({"smooth": {"model": "wna", "modal_frequencies_hz": [4.0]}}),
                          "smooth") == SmoothParams(model="wna", modal_frequencies_hz=[4.0])


def test_smooth_params_know_the_smoothers_model_kinds():
    from shakecam import smooth
    from shakecam.params import SMOOTH_MODEL_KINDS

    assert SMOOTH_MODEL_KINDS == smooth.MODEL_KINDS
