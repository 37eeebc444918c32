"""Global deblurring ("gdd", the paper's GDD) and the restoration ablation table.

Synthetic frames (tests/synth_blur.py, linear-light blur, exact truth); the learned
model is replaced by known functions (identity, a Wiener deconvolution with the true
blur) so that what is tested is the tiling, the blending, the mapping back to frame
coordinates, the validation and the counting, not the GAN.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from shakecam.detect import DetectorConfig, detect_frame
from shakecam.metrics import ablation_methods, ablation_table, format_ablation_table
from shakecam.restore import (
    ABLATION_COLUMNS,
    ablation_timing,
    Prediction,
    _chain,
    RestoreOutcome,
    deblur_tiled,
    deconvolve_crop,
    gdd_region,
    restore_frame_gdd,
    restore_video,
)
from synth_blur import render_blurred

EXPOSURE_S = 1 / 165
DET = DetectorConfig()
CELL = 7  # 49 px tags


def _pred(truth, sigma_px=1.0, side=None) -> Prediction:
    v = truth.blur_px / EXPOSURE_S
    return Prediction(float(truth.mid[0]), float(truth.mid[1]), float(v[0]), float(v[1]), sigma_px, 10.0,
                      truth.side_px if side is None else side)


# ------------------------------------------------------------------------------------- tiling
@pytest.mark.parametrize("shape, tile, overlap", [((300, 417), 128, 32), ((100, 90), 192, 32),
                                                  ((257, 513), 192, 48), ((200, 129), 64, 0)])
def test_tiling_with_identity_returns_the_image_exactly(shape, tile, overlap):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    seen = []

    def ident(t):
        seen.append(t.shape)
        return t.copy()

    out, n = deblur_tiled(img, ident, tile, overlap)
    assert np.array_equal(out, img) and n == len(seen)
    assert all(h <= tile and w <= tile for h, w in seen)


def test_tiling_puts_each_tile_back_where_it_came_from():
    """A position-revealing fake: each tile is replaced by a constant (its mean); the
    blended result must equal, pixel by pixel, the weighted mix of the tiles covering
    it, i.e. never take a value from a tile that does not cover the pixel."""
    img = np.zeros((150, 260), np.uint8)
    img[:, 130:] = 200  # left half 0, right half 200
    out, n = deblur_tiled(img, lambda t: np.full_like(t, int(round(t.mean()))), 64, 16)
    assert n > 4
    # far from the step (more than a tile away) every covering tile is uniform
    assert np.all(out[:, :60] == 0) and np.all(out[:, 200:] == 200)


def test_gdd_maps_corners_back_to_frame_coordinates():
    """Tags on tile seams of a 520x360 frame, sharp, identity 'deblurring': every tag found
    by GDD at its true centre (< 0.5 px) with the corners of a direct detection (< 0.5 px)."""
    rng = np.random.default_rng(1)
    centres = [(120.3, 100.7), (178.6, 180.2), (300.1, 96.4), (400.8, 250.5), (250.2, 260.9)]
    tags = [(3 + i, CELL, np.array(c), np.array([0.0, 0.0]), 0.0) for i, c in enumerate(centres)]
    gray, truths = render_blurred(tags, 520, 360, rng)
    targets = [(t.tag_id, Prediction(float(t.mid[0]) + 1.0, float(t.mid[1]) - 1.0, 0.0, 0.0, 1.0, 10.0, t.side_px))
               for t in truths]
    outs, info = restore_frame_gdd(gray, targets, EXPOSURE_S, DET, lambda t: t.copy(), tile_px=128, overlap_px=32)
    assert info["n_tiles"] > 4 and info["other_id_in_crop"] == 0
    direct = {o.tag_id: o for o in detect_frame(gray, DET, quad_decimate=1.0)}
    for t in truths:
        o = outs[t.tag_id]
        assert o.source == "gdd", (t.tag_id, o.reason, o.rejections)
        ob = o.observation
        assert np.hypot(ob.u - t.mid[0], ob.v - t.mid[1]) < 0.5
        assert np.max(np.abs(ob.corners - direct[t.tag_id].corners)) < 0.5


def test_gdd_with_a_known_deconvolution_restores_blurred_tags_across_seams():
    """Tags of one level share the blur (16 px); the fake model deconvolves each tile with
    it. Raw detection finds none; GDD restores them at the true mid-exposure centre."""
    rng = np.random.default_rng(2)
    b = np.array([16.0, 1.5])
    centres = [(130.4, 110.2), (262.7, 118.9), (390.1, 104.6)]
    tags = [(3 + i, CELL, np.array(c), b, 0.0) for i, c in enumerate(centres)]
    gray, truths = render_blurred(tags, 520, 240, rng)
    assert not any(o.tag_id in (3, 4, 5) for q in (2.0, 1.0) for o in detect_frame(gray, DET, quad_decimate=q))
    outs, info = restore_frame_gdd(gray, [(t.tag_id, _pred(t)) for t in truths], EXPOSURE_S, DET,
                                   lambda t: deconvolve_crop(t, b, 0.01), tile_px=160, overlap_px=48)
    n = 0
    for t in truths:
        o = outs[t.tag_id]
        if o.observation is not None:
            n += 1
            assert np.hypot(o.observation.u - t.mid[0], o.observation.v - t.mid[1]) < 0.5
    assert n >= 2, {k: (o.reason, dict(o.rejections)) for k, o in outs.items()}
    x0, y0, x1, y1 = info["region"]
    assert info["region_px"] == (x1 - x0) * (y1 - y0) < gray.size


def test_gdd_validation_rejects_wrong_ids_and_far_detections():
    """Tag 5 sits where tag 3 is predicted: counted as another id, never restored as 3.
    Tag 4 predicted 9 px off with a tight sigma: its detection is rejected (position)."""
    rng = np.random.default_rng(3)
    gray, truths = render_blurred([(5, CELL, np.array([100.2, 90.6]), np.zeros(2), 0.0),
                                   (4, CELL, np.array([260.5, 95.1]), np.zeros(2), 0.0)], 380, 200, rng)
    t5, t4 = truths
    targets = [(3, Prediction(float(t5.mid[0]), float(t5.mid[1]), 0.0, 0.0, 1.0, 10.0, t5.side_px)),
               (4, Prediction(float(t4.mid[0]) + 9.0, float(t4.mid[1]), 0.0, 0.0, 0.5, 10.0, t4.side_px))]
    outs, info = restore_frame_gdd(gray, targets, EXPOSURE_S, DET, lambda t: t.copy())
    assert outs[3].observation is None and outs[3].reason == "not_found"
    assert info["other_id_in_crop"] >= 1 and outs[3].rejections["other_id_in_crop"] == info["other_id_in_crop"]
    assert outs[4].observation is None and outs[4].reason == "rejected" and outs[4].rejections["position"] >= 1
    # no model: nothing tried
    outs, info = restore_frame_gdd(gray, targets, EXPOSURE_S, DET, None)
    assert {o.reason for o in outs.values()} == {"no_model"} and info["n_tiles"] == 0


def test_gdd_region_is_the_bounding_box_of_the_crops_plus_margin():
    assert gdd_region([(10, 20, 50, 60), (100, 5, 140, 40)], (200, 300), 8) == (2, 0, 148, 68)
    assert gdd_region([(0, 0, 50, 60)], (55, 45), 8) == (0, 0, 45, 55)
    assert gdd_region([], (10, 10), 8) is None


def test_chain_first_validated_method_wins_and_adds_up():
    a = RestoreOutcome(reason="blur_too_small", n_crops=0, seconds=0.001)
    b = RestoreOutcome(reason="rejected", n_crops=3, seconds=0.01)
    b.rejections["position"] = 2
    c = RestoreOutcome(observation=object(), source="ldd", n_crops=1, seconds=0.02)
    r = _chain([a, b, c])
    assert r.source == "ldd" and r.n_crops == 4 and r.seconds == pytest.approx(0.031) and r.rejections["position"] == 2
    assert _chain([a, b]).reason == "blur_too_small"
    assert _chain([b]).reason == "rejected" and _chain([RestoreOutcome(reason="not_found")]).reason == "not_found"


def test_methods_and_tiles_are_checked():
    from shakecam.params import merge_params

    every = ["gdd", "ldd", "deconv"]
    assert merge_params({"restore": {"methods": every}})["restore"]["methods"] == every
    with pytest.raises(ValueError, match="methods"):
        restore_video("none.mp4", None, [3], EXPOSURE_S, 0.0, ("gan",), DET)
    with pytest.raises(ValueError, match="tile_px"):
        deblur_tiled(np.zeros((100, 100), np.uint8), lambda t: t, 64, 32)


# ---------------------------------------------------------------------------------- ablation
def _tiny_campaign():
    cams = {c: SimpleNamespace(exposure_s=0.0, rolling_shutter_readout_s=0.0) for c in ("cam1", "cam2")}
    tracked = {0: SimpleNamespace(level=1), 1: SimpleNamespace(level=1)}
    return SimpleNamespace(cameras=cams, tracked_tags=tracked, sync_reference="cam1")


def _abl_row(cam, frame, tag, method, success, fps=10.0, n_crops=1, ms=1.0):
    r = dict.fromkeys(ABLATION_COLUMNS, np.nan)
    r.update(camera=cam, frame=frame, tag_id=tag, method=method, success=success, chosen=False,
             reason=None if success else "not_found", tau_s=frame / fps if success else np.nan,
             ms=ms, n_crops=n_crops, rej_position=0, rej_size=0, rej_wrong_id=0, other_id_in_crop=0)
    return r


def test_ablation_table_counts_a_constructed_case():
    """2 cameras x 10 frames x 2 tags at 10 fps, windows [0, 0.5) and [0.5, 1.0).
    Raw misses: cam1 (2, 0), (3, 0), (7, 1); cam2 (3, 0), (7, 1).
    gdd restores cam1 (2, 0); ldd cam1 (2, 0), (3, 0); deconv everything but cam2 (7, 1)."""
    fps, n = 10.0, 10
    camp = _tiny_campaign()
    infos = {c: {"n_frames": n, "fps": fps, "height": 100} for c in camp.cameras}
    sync = {c: {"offset_s": 0.0, "drift_ppm": 0.0} for c in camp.cameras}
    miss = {"cam1": {(2, 0), (3, 0), (7, 1)}, "cam2": {(3, 0), (7, 1)}}
    dets = {}
    for c in camp.cameras:
        rows = [(k, t) for k in range(n) for t in (0, 1) if (k, t) not in miss[c]]
        dets[c] = pd.DataFrame({"frame": [k for k, _ in rows], "tag_id": [t for _, t in rows],
                                "time_s": [k / fps for k, _ in rows], "source": "raw"})
    restored = {"gdd": {("cam1", 2, 0)}, "ldd": {("cam1", 2, 0), ("cam1", 3, 0)},
                "deconv": {("cam1", 2, 0), ("cam1", 3, 0), ("cam1", 7, 1), ("cam2", 3, 0)}}
    abl = pd.DataFrame([_abl_row(c, k, t, m, (c, k, t) in restored[m], n_crops=0 if m == "gdd" else 2,
                                 ms=30.0 if m == "gdd" else 4.0)
                        for m in ("gdd", "ldd", "deconv") for c in miss for k, t in sorted(miss[c])],
                       columns=ABLATION_COLUMNS)
    windows = {"first": [0.0, 0.5], "second": [0.5, 1.0]}
    # time_s of frame k is k / fps + half the frame's exposure (0 here): frames 0-4, 5-9
    tab = ablation_table(camp, dets, abl, infos, sync, windows)
    assert tab["order"]["rows"] == ["raw", "GDD", "GLDD", "+deconv", "LDD alone", "deconv alone"]
    assert [n for n, _ in ablation_methods({"gdd", "ldd", "deconv"})] == ["raw", "GDD", "GLDD", "+deconv"]
    raw = tab["hit_miss"]["table"]["raw"]
    assert {c: raw["first"][c]["mis"] for c in ("cam1", "cam2", "multi")} == {"cam1": 2, "cam2": 1, "multi": 1}
    assert {c: raw["second"][c]["mis"] for c in ("cam1", "cam2", "multi")} == {"cam1": 1, "cam2": 1, "multi": 1}
    left, share = tab["misses_left"], tab["restored_share"]
    assert left["GDD"]["first"] == {"cam1": 1, "cam2": 1, "multi": 1}  # multi: (3, 0) still missed by both
    assert share["GDD"]["first"]["cam1"] == 0.5 and share["GDD"]["first"]["multi"] == 0.0
    assert left["GLDD"]["first"] == {"cam1": 0, "cam2": 1, "multi": 0}
    assert share["GLDD"]["first"]["multi"] == 1.0 and share["GLDD"]["second"]["cam1"] == 0.0
    assert left["+deconv"]["second"] == {"cam1": 0, "cam2": 1, "multi": 0}
    assert left["deconv alone"]["first"] == {"cam1": 0, "cam2": 0, "multi": 0}
    assert left["LDD alone"]["second"]["cam1"] == 1
    assert tab["methods"]["deconv"]["restored"] == 4 and tab["methods"]["gdd"]["attempts"] == 5
    t = ablation_timing(abl)
    # gdd: a frame's time is the sum of its rows (5 samples in 5 distinct (camera, frame) here)
    assert t["gdd"]["frames"] == 5 and t["gdd"]["ms_per_frame"] == pytest.approx(30.0)
    assert t["deconv"]["ms_per_crop"] == pytest.approx(2.0) and t["ldd"]["crops"] == 10
    lines = format_ablation_table({"ablation": tab}, {"gdd": {"n": 1, "wrong_id": 0, "err_px_median": 0.1}}, t)
    assert any("GLDD" in ln for ln in lines) and any("ms/frame" in ln for ln in lines)
    assert any("wrong-id restorations gdd 0/1" in ln for ln in lines)


def test_report_ablation_table_from_metrics():
    from shakecam.report import _ablation_table

    assert _ablation_table({}) == ""
    ab = {"order": {"rows": ["raw", "GDD"], "windows": ["mild", "all"]},
          "hit_miss": {"table": {"raw": {"mild": {"cam1": {"mis": 4}, "multi": {"mis": 2}}}}},
          "restored_share": {"GDD": {"mild": {"cam1": 0.25, "multi": None}}},
          "misses_left": {"GDD": {"mild": {"cam1": 3, "multi": 2}}}}
    html = _ablation_table({"restoration": {"ablation": ab}})
    # no times in the report (a cached output; they differ between identical runs): where they are
    assert "Restoration ablation" in html and "3 (25%)" in html and "stages/timing/restore-methods.json" in html
