"""Restoration of tags lost to motion blur (shakecam/restore.py, docs/restoration.md).

Synthetic tags are blurred by averaging sub-pixel positions in LINEAR light, then
encoded with the BT.709 curve (tests/synth_blur.py), so that the blur model is the
physical one; raw detection fails on all of them at 15+ px (49 px tags, 7 px cells).
"""

from __future__ import annotations

import json
from fractions import Fraction

import av
import numpy as np
import pandas as pd
import pytest
import yaml

from shakecam.clocks import exposure_mid_tau_s
from shakecam.transfer import bt709_oetf
from shakecam.detect import DetectorConfig, detect_frame, detect_video
from shakecam.geometry import CameraModel, project_points
from shakecam.io import read_parquet, write_json, write_parquet
from shakecam.params import DEFAULT_PARAMS, merge_params
from shakecam.restore import (
    ABLATION_COLUMNS,
    RESTORED_COLUMNS,
    OtherView,
    Prediction,
    TrackModel,
    deconvolve_crop,
    find_missing,
    line_psf,
    linearize,
    predict_from_views,
    predict_missing,
    restore_missing,
    restore_video,
    wiener_deconvolve,
)
from shakecam.steps.restore import restore_step
from synth_blur import render_blurred

EXPOSURE_S = 1 / 165
CLIP_EXPOSURE_S = 1 / 60
DET = DetectorConfig()
DECONV = ("deconv",)  # the pipeline's methods
TAG = 3
CELL = 7  # 49 px tags


def _random_case(rng, L, accel=0.0, size=(200, 160)):
    ang = rng.uniform(-0.4, 0.4) + (np.pi if rng.random() < 0.5 else 0.0)
    b = L * np.array([np.cos(ang), np.sin(ang)])
    c = np.array([size[0] / 2, size[1] / 2]) + rng.uniform(-0.5, 0.5, 2)
    gray, truth = render_blurred([(TAG, CELL, c, b, accel)], size[0], size[1], rng)
    return gray, truth[0]


def _pred_for(truth, sigma_px=1.0) -> Prediction:
    v = truth.blur_px / EXPOSURE_S
    return Prediction(float(truth.mid[0]), float(truth.mid[1]), float(v[0]), float(v[1]), sigma_px, 10.0,
                      truth.side_px)


def _raw_found(gray) -> bool:
    return any(o.tag_id == TAG for q in (2.0, 1.0) for o in detect_frame(gray, DET, quad_decimate=q))


# ------------------------------------------------------------------------------------ kernels
def test_line_psf_length_direction_and_centre():
    k = line_psf(10.5, 0.0)
    assert k.sum() == pytest.approx(1.0)
    c = k.shape[0] // 2
    ys, xs = np.mgrid[: k.shape[0], : k.shape[1]]
    assert np.sum(k * xs) == pytest.approx(c, abs=1e-9) and np.sum(k * ys) == pytest.approx(c, abs=1e-9)
    # second moment of a uniform segment of length L: L^2 / 12 (+ the bilinear splat's 1/6)
    var = np.sum(k * (xs - c) ** 2)
    assert var == pytest.approx(10.5 ** 2 / 12, rel=0.03)
    kv = line_psf(8.0, np.pi / 2)
    cv = kv.shape[0] // 2
    yv, xv = np.mgrid[: kv.shape[0], : kv.shape[1]]
    assert np.sum(kv * (yv - cv) ** 2) == pytest.approx(64 / 12, rel=0.05)
    assert np.sum(kv * (xv - cv) ** 2) < 1e-9
    assert line_psf(0.2, 1.0).max() == 1.0


def test_linearize_roundtrip_and_wiener_identity():
    g = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert np.array_equal(np.rint(255.0 * bt709_oetf(linearize(g).astype(np.float64))).astype(np.uint8), g)
    lin = linearize(g)
    assert lin[0, 0] == 0.0 and lin[-1, -1] == pytest.approx(1.0) and np.all(np.diff(lin.ravel()) >= 0)
    # a delta PSF with tiny k is the identity (and the image is not shifted)
    img = np.random.default_rng(0).random((40, 50)).astype(np.float32)
    out = wiener_deconvolve(img, line_psf(0.0, 0.0), 1e-6)
    assert np.allclose(out, img, atol=1e-4)


# --------------------------------------------------------------------------------- restoration
def test_deconvolution_restores_tags_past_the_blur_cliff(capsys):
    """With the true velocity, Wiener deconvolution restores >= 90 % at 15-25 px blur
    (raw detection: 0 %), always with the right id, near the mid-exposure position."""
    rows = []
    for L in (15, 20, 25, 30):
        rng = np.random.default_rng(100 + L)
        n, raw, ok, errs = 12, 0, 0, []
        for _ in range(n):
            gray, truth = _random_case(rng, L)
            raw += _raw_found(gray)
            out = restore_missing(gray, TAG, _pred_for(truth), EXPOSURE_S, DECONV, DET)
            if out.observation is not None:
                assert out.observation.tag_id == TAG and out.source == "deconv"
                ok += 1
                errs.append([out.observation.u - truth.mid[0], out.observation.v - truth.mid[1]])
        e = np.array(errs).reshape(-1, 2)
        rows.append((L, raw / n, ok / n, e.mean(axis=0), e.std(axis=0)))
        assert raw / n <= 0.1, f"L={L}: raw detection should fail ({raw}/{n})"
        if L <= 25:
            assert ok / n >= 0.9, f"L={L}: restored {ok}/{n}"
            assert np.all(np.abs(e.mean(axis=0)) < 0.6) and np.all(e.std(axis=0) < 1.0)
    with capsys.disabled():
        print("\nblur px | raw | restored | centre error vs mid-exposure: mean (u, v), std (u, v) px")
        for L, r, s, m, sd in rows:
            print(f"  {L:5d} | {r:4.0%} | {s:6.0%} | ({m[0]:+.2f}, {m[1]:+.2f}), ({sd[0]:.2f}, {sd[1]:.2f})")


def test_deconvolution_recovers_the_streak_midpoint_under_acceleration(capsys):
    """Accelerating motion: the restored centre is the streak midpoint, not mid-exposure."""
    rng = np.random.default_rng(7)
    d_mid, d_streak = [], []
    for _ in range(8):
        gray, truth = _random_case(rng, 18, accel=0.6)  # streak midpoint 0.15 L = 2.7 px ahead
        out = restore_missing(gray, TAG, _pred_for(truth, sigma_px=2.0), EXPOSURE_S, DECONV, DET)
        if out.observation is not None:
            p = np.array([out.observation.u, out.observation.v])
            d_mid.append(np.linalg.norm(p - truth.mid))
            d_streak.append(np.linalg.norm(p - truth.streak_mid))
    assert len(d_mid) >= 6
    # the streak's brightness is not uniform under acceleration: the restored centre sits
    # between the two, nearer the streak midpoint (see docs/restoration.md)
    assert np.median(d_streak) < np.median(d_mid)
    with capsys.disabled():
        print(f"\naccelerating (18 px, midpoint 2.7 px ahead): |err| vs streak midpoint {np.median(d_streak):.2f} px, "
              f"vs mid-exposure {np.median(d_mid):.2f} px ({len(d_mid)}/8 restored)")


def test_no_wrong_id_restoration_with_another_tag_nearby():
    """A prediction of tag 3 on top of (blurred) tag 5: never a restoration labelled 3
    elsewhere than where tag 3 really is."""
    rng = np.random.default_rng(3)
    n_restored = n_other = 0
    for i in range(8):
        L = 18.0
        b = L * np.array([1.0, 0.1])
        c5 = np.array([110.0, 90.0]) + rng.uniform(-0.5, 0.5, 2)
        c3 = c5 + np.array([90.0, 0.0])
        tags = [(5, CELL, c5, b, 0.0)] + ([(TAG, CELL, c3, b, 0.0)] if i % 2 else [])
        gray, truths = render_blurred(tags, 260, 180, rng)
        # the wrong tag's blur and place, the expected id 3
        pred = Prediction(float(c5[0]), float(c5[1]), b[0] / EXPOSURE_S, b[1] / EXPOSURE_S, 3.0, 10.0, 49.0)
        out = restore_missing(gray, TAG, pred, EXPOSURE_S, DECONV, DET)
        n_other += out.rejections["other_id_in_crop"]
        if out.observation is not None:
            n_restored += 1
            assert np.hypot(out.observation.u - c3[0], out.observation.v - c3[1]) < 2.0
    assert n_restored == 0
    assert n_other >= 4  # tag 5 was restored and recognised as not ours


def test_validation_rejects_far_detections_and_counts_them():
    rng = np.random.default_rng(11)
    gray, truth = _random_case(rng, 16)
    pred = _pred_for(truth, sigma_px=0.5)
    off = Prediction(pred.u + 9.0, pred.v, pred.vu, pred.vv, 0.5, 10.0, pred.side_px)  # bound 3.5 px
    out = restore_missing(gray, TAG, off, EXPOSURE_S, DECONV, DET)
    assert out.observation is None and out.rejections["position"] >= 1 and out.reason == "rejected"
    small = Prediction(pred.u, pred.v, pred.vu, pred.vv, 0.5, 10.0, 0.6 * pred.side_px)
    out = restore_missing(gray, TAG, small, EXPOSURE_S, DECONV, DET)
    assert out.observation is None and out.rejections["size"] >= 1
    # exposure unknown: nothing to deconvolve with
    assert restore_missing(gray, TAG, pred, 0.0, DECONV, DET).reason == "no_exposure"


def test_learned_deblurring_hook():
    """methods [ldd]: any crop -> crop callable is used and labelled "ldd"."""
    rng = np.random.default_rng(5)
    gray, truth = _random_case(rng, 16)
    pred = _pred_for(truth)
    calls = []

    def deblur(crop):  # stands in for the GAN: a fixed 16 px horizontal-ish deconvolution
        calls.append(crop.shape)
        return deconvolve_crop(crop, truth.blur_px, 0.02)

    out = restore_missing(gray, TAG, pred, EXPOSURE_S, ("ldd",), DET, deblur_fn=deblur)
    assert calls and out.source == "ldd" and out.observation.tag_id == TAG
    out = restore_missing(gray, TAG, pred, EXPOSURE_S, ("ldd", "deconv"), DET, deblur_fn=lambda c: c.copy())
    assert out.source == "deconv"  # identity "model" finds nothing, deconvolution does
    with pytest.raises(ValueError, match="uint8"):
        restore_missing(gray, TAG, pred, EXPOSURE_S, ("ldd",), DET, deblur_fn=lambda c: c.astype(float))


# ---------------------------------------------------------------------------------- prediction
def test_prediction_across_a_gap_of_a_sinusoidal_track():
    """A 5.6 Hz, 40 px sinusoid at 60 fps with 4 frames missing around a zero crossing
    (fastest motion): predicted within its own 3-sigma bound and a px, velocity within 5 %."""
    fps, f, A = 60.0, 5.6, 40.0
    rng = np.random.default_rng(0)
    t = np.arange(120) / fps + 0.5 * EXPOSURE_S
    u = 500 + A * np.sin(2 * np.pi * f * t) + rng.normal(0, 0.1, t.size)
    v = 300 + 0.2 * A * np.sin(2 * np.pi * f * t) + rng.normal(0, 0.1, t.size)
    # zero crossing (upward) nearest frame 60
    k0 = int(np.argmin(np.abs(((f * t) % 1.0)[50:70] - 0.0))) + 50
    gap = np.arange(k0 - 2, k0 + 2)
    keep = ~np.isin(np.arange(t.size), gap)
    tr = TrackModel(t[keep], np.column_stack([u, v])[keep], np.full(keep.sum(), 49.0), fps)
    for k in gap:
        p = tr.predict(t[k])
        true_u = 500 + A * np.sin(2 * np.pi * f * t[k])
        true_vu = A * 2 * np.pi * f * np.cos(2 * np.pi * f * t[k])
        err = np.hypot(p.u - true_u, p.v - (300 + 0.2 * A * np.sin(2 * np.pi * f * t[k])))
        assert err < 3 * p.sigma_px + 0.3 and err < 1.0, (k, err, p)
        assert abs(p.vu - true_vu) < 0.05 * abs(true_vu), (k, p.vu, true_vu)
        assert p.sigma_px < 2.0


VIEW_K = np.array([[1200.0, 0, 640], [0, 1200.0, 360], [0, 0, 1]])


def _looking_at_origin(centre) -> CameraModel:
    z = -np.asarray(centre, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    return CameraModel(VIEW_K, np.zeros(5), R, -R @ np.asarray(centre, float))


def test_cross_camera_prediction_through_the_poses():
    """Two other cameras see the tag: triangulated and projected into the third within 0.5 px."""
    cams = [_looking_at_origin([0.0, -2000.0, 300.0]), _looking_at_origin([-800.0, -1800.0, 300.0]),
            _looking_at_origin([800.0, -1800.0, 300.0])]
    fps, f, A = 60.0, 5.0, 50.0
    t = np.arange(90) / fps

    def X(ts):
        ts = np.atleast_1d(ts)
        return np.column_stack([A * np.sin(2 * np.pi * f * ts), np.zeros_like(ts), 200 + 0 * ts])

    views = []
    for i, cam in enumerate(cams[1:], start=1):
        uv = project_points(X(t), cam)
        views.append(OtherView(f"c{i}", cam, 0.0, 0.0, {TAG: TrackModel(t, uv, np.full(len(t), 40.0), fps)}))
    tq = t[45] + 0.3 / fps  # not on any frame
    p = predict_from_views(TAG, tq, cams[0], views)
    truth = project_points(X(tq), cams[0])[0]
    vel = (project_points(X(tq + 1e-4), cams[0])[0] - project_points(X(tq - 1e-4), cams[0])[0]) / 2e-4
    assert p is not None and p.source == "views"
    assert np.hypot(p.u - truth[0], p.v - truth[1]) < 0.5
    assert np.linalg.norm([p.vu - vel[0], p.vv - vel[1]]) < 0.03 * np.linalg.norm(vel)
    # one other view + the motion plane (y = 0)
    p1 = predict_from_views(TAG, tq, cams[0], views[:1], plane_point=[0, 0, 0], plane_normal=[0, 1, 0])
    assert np.hypot(p1.u - truth[0], p1.v - truth[1]) < 0.5


def test_a_knocked_cameras_misses_are_predicted_through_the_pose_of_their_frames():
    """The restored camera turned by 2 px and 0.1 deg at frame 45 (shakecam/camera_motion.py): its
    misses after the knock predicted from the other camera through that segment's pose land on the
    tag's true pixel (within 0.1 px) and join the track's prediction; through the rest pose they were
    2 px off, and refused as disagreeing with the track."""
    from shakecam.camera_motion import CameraMotion, PoseSegment
    from shakecam.simulate.scene import bump_rotation

    rest = _looking_at_origin([0.0, -2000.0, 300.0])
    other = _looking_at_origin([-800.0, -1800.0, 300.0])
    dR = bump_rotation(VIEW_K, (1.6, -1.2), 0.1)
    turned = CameraModel(VIEW_K, np.zeros(5), dR @ rest.R, dR @ rest.t)
    fps, knock, n = 60.0, 45, 90
    t = np.arange(n) / fps

    def X(ts):
        ts = np.atleast_1d(ts)
        return np.column_stack([50.0 * np.sin(2 * np.pi * 2.0 * ts), np.zeros_like(ts), 200 + 0 * ts])

    uv = np.where((np.arange(n) >= knock)[:, None], project_points(X(t), turned), project_points(X(t), rest))
    missing = pd.DataFrame({"frame": [60, 61, 62], "tag_id": TAG})
    keep = ~np.isin(np.arange(n), missing["frame"])
    side = 40.0
    corners = [[[u - side / 2, v - side / 2], [u + side / 2, v - side / 2], [u + side / 2, v + side / 2],
                [u - side / 2, v + side / 2]] for u, v in uv[keep]]
    raw = pd.DataFrame({"frame": np.arange(n)[keep], "tag_id": TAG, "u": uv[keep, 0], "v": uv[keep, 1],
                        "corners": corners, "tau_s": t[keep]})
    views = [OtherView("other", other, 0.0, 0.0, {TAG: TrackModel(t, project_points(X(t), other), np.full(n, side), fps)})]
    zero = np.zeros(3)
    motion = CameraMotion([PoseSegment(0, knock - 1, rest, zero, np.zeros(2), 0.0, knock, 0.01),
                           PoseSegment(knock, n - 1, turned, np.array([1e-3, 0.0, 0.0]), np.array([1.6, -1.2]), 0.1,
                                       n - knock, 0.01)], [], np.empty(0, np.int64), 0.01)
    truth = project_points(X(t[missing["frame"]]), turned)
    p = predict_missing(raw, missing, fps, 720, 0.0, 0.0, camera=rest, views=views, plane_point=[0, 0, 0],
                        plane_normal=[0, 1, 0], motion=motion)
    assert list(p["frame"]) == [60, 61, 62] and set(p["pred_source"]) == {"track+views"}, p
    err = np.hypot(p["u"] - truth[:, 0], p["v"] - truth[:, 1]).to_numpy()
    assert np.all(err < 0.1), err
    # through the rest pose the other view's prediction was 2 px off: refused, the track alone
    p = predict_missing(raw, missing, fps, 720, 0.0, 0.0, camera=rest, views=views, plane_point=[0, 0, 0],
                        plane_normal=[0, 1, 0])
    assert all(s.startswith("track (disagree") for s in p["pred_source"]), p


def test_find_missing_lists_only_gaps_inside_tracks():
    raw = pd.DataFrame({"frame": [0, 1, 4, 5, 30, 2, 3], "tag_id": [1, 1, 1, 1, 1, 2, 2]})
    m = find_missing(raw, [1, 2, 9], n_frames=40, max_gap_frames=5)
    assert m[m.tag_id == 1].frame.tolist() == [2, 3]  # the 24-frame gap is too long
    assert len(m[m.tag_id == 2]) == 0 and len(m[m.tag_id == 9]) == 0


# ------------------------------------------------------------------------- video and pipeline step
@pytest.fixture(scope="module")
def blurred_clip(tmp_path_factory):
    """A 36-frame 60 fps clip, 1/60 s exposure: tag 3 on a 3 Hz, 60 px sinusoid (streaks up
    to 19 px), tags 10-13 static; written with H.264 (crf 10)."""
    out_dir = tmp_path_factory.mktemp("restore_clip")
    path = out_dir / "cam1.mp4"
    fps, n = 60, 36
    W, H = 320, 240
    rng = np.random.default_rng(4)
    A, f = 60.0, 3.0
    truth = []
    container = av.open(str(path), "w")
    vs = container.add_stream("libx264", rate=Fraction(fps))
    vs.width, vs.height, vs.pix_fmt = W, H, "yuv420p"
    vs.options = {"crf": "10", "preset": "ultrafast", "tune": "grain"}
    for k in range(n):
        t_mid = k / fps + CLIP_EXPOSURE_S / 2
        pos = lambda tt: np.array([160 + A * np.sin(2 * np.pi * f * tt), 120.0])  # noqa: E731
        c = pos(t_mid)
        b = pos(t_mid + CLIP_EXPOSURE_S / 2) - pos(t_mid - CLIP_EXPOSURE_S / 2)
        tags = [(TAG, CELL, c, b, 0.0)] + [(10 + i, 4, (30.0 + 260 * (i % 2), 30.0 + 180 * (i // 2)), (0.0, 0.0), 0.0)
                                           for i in range(4)]
        gray, _ = render_blurred(tags, W, H, rng, bg_seed=1)
        truth.append({"frame": k, "u": c[0], "v": c[1], "blur_px": float(np.hypot(*b))})
        frame = av.VideoFrame.from_ndarray(gray, format="gray").reformat(format="yuv420p")
        frame.pts = k
        for p in vs.encode(frame):
            container.mux(p)
    for p in vs.encode():
        container.mux(p)
    container.close()
    raw = detect_video(path, {TAG, 10, 11, 12, 13}, DET, progress=False)
    raw["tau_s"] = exposure_mid_tau_s(raw["frame"].to_numpy(), raw["v"].to_numpy(), fps, CLIP_EXPOSURE_S, 0.0, H)
    return path, raw, pd.DataFrame(truth), out_dir


def test_restore_video_restores_raw_misses(blurred_clip):
    path, raw, truth, _ = blurred_clip
    missing = find_missing(raw, [TAG], 36)
    assert len(missing) >= 4  # the fast part of the cycle is lost by raw detection
    df = restore_video(path, raw, [TAG], CLIP_EXPOSURE_S, 0.0, DECONV, DET)
    assert list(df.columns) == RESTORED_COLUMNS
    st = df.attrs["restore_stats"]
    assert st.attempts == len(missing) and st.n_crops >= st.attempts
    assert len(df) >= 0.75 * len(missing), df.attrs["outcomes"]
    assert set(df["source"]) == {"deconv"} and set(df["tag_id"]) == {TAG}
    assert not set(zip(df.frame, df.tag_id)) & set(zip(raw.frame, raw.tag_id))
    m = df.merge(truth, on="frame")
    err = np.hypot(m.u_x - m.u_y, m.v_x - m.v_y)
    assert err.max() < 1.5, m
    assert np.allclose(df["tau_s"], df["frame"] / 60 + CLIP_EXPOSURE_S / 2)


def test_ablation_tries_every_method_and_keeps_the_pipelines_choice(blurred_clip):
    """restore.ablation: every sample tried by gdd, ldd and deconv independently (a fake
    model: identity); the restored detections are those of the run without ablation."""
    path, raw, truth, _ = blurred_clip
    calls = []

    def ident(c):
        calls.append(c.shape)
        return c.copy()

    plain = restore_video(path, raw, [TAG], CLIP_EXPOSURE_S, 0.0, DECONV, DET, deblur_fn=ident)
    assert not calls  # methods [deconv]: the model is not used
    df = restore_video(path, raw, [TAG], CLIP_EXPOSURE_S, 0.0, DECONV, DET, ablation=True, deblur_fn=ident)
    abl = df.attrs["ablation"]
    pd.testing.assert_frame_equal(df.reset_index(drop=True), plain.reset_index(drop=True))
    assert list(abl.columns) == ABLATION_COLUMNS[1:]
    n = df.attrs["restore_stats"].attempts
    assert abl.groupby("method").size().to_dict() == {"deconv": n, "gdd": n, "ldd": n}
    assert calls and abl.loc[abl.method == "gdd", "n_crops"].eq(0).all()
    chosen = abl[abl["chosen"]]
    assert set(chosen["method"]) == {"deconv"} and len(chosen) == len(df)
    ok = abl[abl["success"] & (abl.method == "deconv")]
    assert np.allclose(np.sort(ok["tau_s"]), np.sort(df["tau_s"]))
    st = df.attrs["restore_stats"].to_json()
    assert st["ablation"] and st["methods"]["gdd"]["frames"] > 0 and st["methods"]["deconv"]["crops"] > 0
    assert not [k for k in json.dumps(st).split('"') if k.startswith("ms_") or k.endswith("_seconds")]  # no times
    assert df.attrs["restore_stats"].timing_json()["methods"]["deconv"]["ms_per_crop"] > 0
    # the identity "model" + detection over the region finds the least blurred tags (3-9 px
    # near the turning points) that the raw pass missed: gdd restores them, raw detection
    # in the region being what GDD amounts to with a model that does nothing
    g = abl[(abl.method == "gdd") & abl.success].merge(truth, on="frame")
    assert len(g) >= 1 and np.hypot(g.u_x - g.u_y, g.v_x - g.v_y).max() < 1.5 and g.blur_px_x.max() < 10
    # methods [gdd, deconv]: gdd first, deconv for the rest; together the same samples
    df2 = restore_video(path, raw, [TAG], CLIP_EXPOSURE_S, 0.0, ("gdd", "deconv"), DET,
                        deblur_fn=ident)
    assert set(df2["source"]) == {"gdd", "deconv"}
    assert set(df2.loc[df2.source == "gdd", "frame"]) == set(g["frame"])
    assert set(zip(df2.frame, df2.tag_id)) == set(zip(plain.frame, plain.tag_id)) | set(zip(g.frame, g.tag_id))
    d = df2[df2.source == "deconv"].merge(plain, on=["frame", "tag_id"])
    assert np.allclose(d.u_x, d.u_y) and np.allclose(d.v_x, d.v_y)


def test_restore_step_writes_tables_and_summary(blurred_clip):
    path, raw, truth, out_dir = blurred_clip
    camp = out_dir / "campaign"
    (camp / "videos").mkdir(parents=True)
    (camp / "videos" / "cam1.mp4").write_bytes(path.read_bytes())
    doc = {"name": "restore-test", "tag_family": "tag25h9", "tag_size_mm": 30.0,
           "cameras": {"cam1": {"video": "videos/cam1.mp4", "exposure_s": CLIP_EXPOSURE_S,
                                "intrinsics": {"fx": 800.0, "fy": 800.0, "cx": 160.0, "cy": 120.0}}},
           "sync": {"reference": "cam1", "method": "none"}, "rest_window_s": [0.0, 0.1],
           "reference_tags": {str(10 + i): [float(i % 2) * 100, float(i // 2) * 100, 0.0] for i in range(4)},
           "tracked_tags": {str(TAG): {"label": "F1", "level": 1}},
           "motion_plane": {"point": [0, 0, 0], "normal": [0, 1, 0]}}
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc))
    res = out_dir / "results"
    write_parquet(raw, res / "stages" / "detect" / "cam1.parquet")
    write_json({"camera": "cam1", "fps": 60.0, "n_frames": 36, "width": 320, "height": 240}, res / "stages" / "detect" / "cam1.json")
    write_json({"cam1": {"offset_s": 0.0, "drift_ppm": 0.0, "confidence": 1.0}}, res / "sync.json")
    params = merge_params({"restore": {"methods": ["deconv"]}})
    assert "restore" in DEFAULT_PARAMS
    paths = restore_step(camp, res, params)
    assert [p.name for p in paths] == ["cam1.parquet", "summary.json"]
    df = read_parquet(paths[0])
    assert list(df.columns) == RESTORED_COLUMNS and len(df) > 0
    summary = json.loads(paths[1].read_text())["cameras"]["cam1"]
    assert summary["restored"]["deconv"] == len(df)
    # with the ablation (no model file: the learned methods are left out with a warning)
    pa = merge_params({"restore": {"deblur_model": str(out_dir / "none.pt")}})
    pa["restore"]["ablation"] = True
    pp = restore_step(camp, res, pa)
    assert [p.name for p in pp] == ["cam1.parquet", "ablation.parquet", "summary.json"]
    abl = read_parquet(pp[1])
    # the times (ms per try) apart from the cached table: in stages/timing/restore-methods.json
    assert list(abl.columns) == [c for c in ABLATION_COLUMNS if c != "ms"] and set(abl["method"]) == {"deconv"}
    times = json.loads((res / "stages" / "timing" / "restore-methods.json").read_text())
    assert times["ablation"]["deconv"]["ms_per_crop"] > 0 and times["cameras"]["cam1"]["ms_per_crop"] > 0
    assert int(abl["success"].sum()) == len(read_parquet(pp[0])) == len(df)
    restore_step(camp, res, params)
    assert not (res / "stages" / "restore" / "ablation.parquet").exists()  # no stale ablation
    assert summary["by_level"]["1"]["restored"] == len(df)
    assert summary["n_crops"] > 0 and "ms_per_crop" not in summary
