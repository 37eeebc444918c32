"""shakecam.detect on synthetic H.264 videos with exact truth (tests/synth_tags.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from shakecam.detect import FOLLOWED_HAMMING, DetectorConfig, detect_frame, detect_video, get_detector
from shakecam.errors import VideoError
from shakecam.subpixel import projective_centre

sys.path.insert(0, str(Path(__file__).parent))
from synth_tags import SynthScene, SynthTag, _render_tag, _tag_fine, background, write_video  # noqa: E402

EXPECTED = {0, 3, 7, 12, 21, 30}
STRANGER = 17  # present in the video, not expected: must never be reported


def _scene(exposure_s: float = 0.0, amp_px: float = 7.0, freq_hz: float = 1.5, n_frames: int = 36):
    tags = []
    rng = np.random.default_rng(3)
    for i, tid in enumerate(sorted(EXPECTED) + [STRANGER]):
        r, c = divmod(i, 4)
        tags.append(SynthTag(tid, 70 + 110 * c + rng.uniform(0, 1), 70 + 120 * r + rng.uniform(0, 1),
                             cell_px=6 + i % 3, amp_u_px=amp_px, amp_v_px=0.3 * amp_px,
                             freq_hz=freq_hz, phase_rad=i))
    return SynthScene(width=480, height=300, n_frames=n_frames, tags=tags, exposure_s=exposure_s,
                      n_sub=12, seed=5)


@pytest.fixture(scope="module")
def sharp_clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("detect") / "sharp.mp4"
    truth = write_video(_scene(), path)
    return path, truth[truth.tag_id != STRANGER].reset_index(drop=True)


@pytest.fixture(scope="module")
def sharp_results(sharp_clip):
    path, _ = sharp_clip
    return {s: detect_video(path, EXPECTED, DetectorConfig(strategy=s, full_frame_every=15), progress=False)
            for s in ("full", "track")}


def _match(df: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    return truth.merge(df, on=["frame", "tag_id"], how="left", suffixes=("_true", ""))


@pytest.mark.parametrize("strategy", ["full", "track"])
def test_sharp_recall_accuracy_no_false_positives(sharp_clip, sharp_results, strategy):
    _, truth = sharp_clip
    df = sharp_results[strategy]
    assert list(df.columns) == ["frame", "tag_id", "u", "v", "corners", "decision_margin", "hamming", "source"]
    assert df["frame"].dtype == np.int64 and df["tag_id"].dtype == np.int64 and df["hamming"].dtype == np.int64
    assert set(df["tag_id"]) == EXPECTED  # ids right; the unexpected tag never reported
    assert not df.duplicated(["frame", "tag_id"]).any()
    m = _match(df, truth)
    assert m["u"].notna().all(), "recall must be 100% on sharp frames"
    assert len(df) == len(truth), "no detection without a true tag behind it"
    du, dv = m["u"] - m["u_true"], m["v"] - m["v_true"]
    # the template fit removes pupil's ~-0.1 px edge bias (measured rms 0.015 px, max 0.024)
    for d in (du, dv):
        assert np.sqrt(np.mean(d**2)) < 0.03
        assert abs(d.mean()) < 0.01
        assert d.abs().max() < 0.06
    assert df.attrs["detect_stats"]["not_refined"] == 0
    corners = np.array(df["corners"].tolist())  # (N, 4, 2)
    centres = np.array([projective_centre(c) for c in corners])
    np.testing.assert_allclose(centres, df[["u", "v"]].to_numpy(), atol=1e-9)
    assert (df["source"] == "raw").all()
    decoded = df["hamming"] != FOLLOWED_HAMMING
    assert (df.loc[decoded, "decision_margin"] > 100).all() and (df.loc[decoded, "hamming"] <= 1).all()
    # tracking: a sharp tag fitted in the previous frame is followed by its fit, not decoded again
    followed = (~decoded).sum()
    assert followed == df.attrs["detect_stats"]["followed"]
    assert df.loc[~decoded, "decision_margin"].isna().all()
    assert (followed > 0.8 * len(df)) if strategy == "track" else followed == 0


def test_detector_alone_keeps_its_edge_bias_and_mean_of_corners(sharp_clip, sharp_results):
    """``subpixel="none"``: the detector's corners, centre = their mean, and its known bias."""
    path, truth = sharp_clip
    df = detect_video(path, EXPECTED, DetectorConfig(strategy="full", subpixel="none"), progress=False)
    m = _match(df, truth)
    assert m["u"].notna().all()
    du, dv = m["u"] - m["u_true"], m["v"] - m["v_true"]
    # pupil's edge refinement leaves a ~-0.1 px bias on both axes (docs/detection.md)
    for d in (du, dv):
        assert 0.05 < np.sqrt(np.mean(d**2)) < 0.15
        assert abs(d.mean()) < 0.15
        assert d.abs().max() < 0.35
    corners = np.array(df["corners"].tolist())
    np.testing.assert_allclose(corners.mean(axis=1), df[["u", "v"]].to_numpy(), atol=1e-9)
    # the same tags, refined: 4x closer to the truth
    ref = _match(sharp_results["full"], truth)
    rms = lambda mm: np.sqrt(np.mean((mm["u"] - mm["u_true"]) ** 2 + (mm["v"] - mm["v_true"]) ** 2))
    assert rms(ref) < rms(m) / 4


def test_tracking_matches_full_frame_baseline(sharp_results):
    full, track = sharp_results["full"], sharp_results["track"]
    assert track.attrs["detect_stats"]["full_scans"] < full.attrs["detect_stats"]["full_scans"] / 4
    pairs = full[["frame", "tag_id"]].merge(track, on=["frame", "tag_id"], how="outer", indicator=True)
    assert (pairs["_merge"] == "both").all()
    m = full.merge(track, on=["frame", "tag_id"], suffixes=("_full", "_track"))
    assert np.abs(m["u_full"] - m["u_track"]).max() < 0.3
    assert np.abs(m["v_full"] - m["v_track"]).max() < 0.3


def test_periodic_full_scans_only_while_a_tag_is_not_held(sharp_clip, sharp_results):
    """Every expected tag found in every frame: the first frame's full scan is the only one; an
    expected tag never seen keeps the periodic scans (every full_frame_every frames) going."""
    path, _ = sharp_clip
    track = sharp_results["track"]  # full_frame_every=15 over 36 frames, every tag in every frame
    assert len(track) == 36 * len(EXPECTED) and track.attrs["detect_stats"]["full_scans"] == 1
    absent = detect_video(path, EXPECTED | {40}, DetectorConfig(full_frame_every=15), progress=False)
    cfg = DetectorConfig()
    # the first frame's, the search scans of the next frames (frames 1-4), then the periodic ones
    # (frames 19 and 34)
    assert absent.attrs["detect_stats"]["full_scans"] == 1 + cfg.search_scans + 2
    pd.testing.assert_frame_equal(absent[["frame", "tag_id"]], track[["frame", "tag_id"]])


def test_tracking_at_least_as_good_under_blur(tmp_path):
    """1/60 s exposure, 44 px at 3 Hz: streaks up to ~16 px, past the blur cliff (~2 cells)."""
    path = tmp_path / "blur.mp4"
    truth = write_video(_scene(exposure_s=1 / 60, amp_px=44.0, freq_hz=3.0, n_frames=48), path)
    truth = truth[truth.tag_id != STRANGER]
    assert truth["blur_px"].max() > 14
    recall, found = {}, {}
    for strategy in ("full", "track"):
        df = found[strategy] = detect_video(path, EXPECTED, DetectorConfig(strategy=strategy), progress=False)
        m = _match(df, truth)
        recall[strategy] = m["u"].notna().mean()
        assert len(df) == m["u"].notna().sum()  # no false positives
        sharp = m[m["blur_px"] < 6]
        assert sharp["u"].notna().all()  # mildly blurred frames: all found
    assert recall["track"] >= recall["full"] > 0.75
    # a tag is followed by its fit only where the detector finds it too: the blur misses stay the
    # detector's (restoration's work); the blurred ones are searched by the detector again
    followed = found["track"][found["track"]["hamming"] == FOLLOWED_HAMMING]
    assert 0 < len(followed) < len(found["track"])
    assert followed.merge(found["full"], on=["frame", "tag_id"]).shape[0] == len(followed)
    assert truth.merge(followed, on=["frame", "tag_id"])["blur_px"].max() < 14


def _single_tag_image(tag_id: int, u: float, v: float, rotation_k: int = 0) -> np.ndarray:
    fine = np.ascontiguousarray(np.rot90(_tag_fine(tag_id, 8, 2), rotation_k))
    frame = np.full((200, 240), 180.0, np.float32)
    _render_tag(frame, fine, SynthTag(tag_id, u, v, cell_px=8), np.array([u]), np.array([v]), 2)
    return np.rint(frame).astype(np.uint8)


def test_corner_convention_and_order():
    u, v, half = 120.25, 95.5, 28.0  # 56 px tag
    gray = _single_tag_image(5, u, v)
    (obs,) = detect_frame(gray, DetectorConfig())
    assert obs.tag_id == 5 and obs.hamming == 0
    expected = np.array([[u - half, v - half], [u + half, v - half], [u + half, v + half], [u - half, v + half]])
    np.testing.assert_allclose(obs.corners, expected, atol=0.25)  # [TL, TR, BR, BL], OpenCV pixels
    assert obs.u == pytest.approx(u, abs=0.2) and obs.v == pytest.approx(v, abs=0.2)
    # same corners, same order as OpenCV aruco (the reference convention), also rotated
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_25h9), params)
    for rot in range(4):
        gray = _single_tag_image(5, u, v, rot)
        (obs,) = detect_frame(gray, DetectorConfig())
        corners, ids, _ = aruco.detectMarkers(gray)
        assert np.asarray(ids).reshape(-1).tolist() == [5]  # OpenCV 5: ids shape (N,)
        # aruco's own sub-pixel corners are off by up to ~0.3 px here; 1 px checks the order
        np.testing.assert_allclose(obs.corners, corners[0].reshape(4, 2), atol=1.0)
    # a crop returns full-frame coordinates
    (crop_obs,) = detect_frame(gray, DetectorConfig(), region=(60, 40, 190, 160), quad_decimate=2.0)
    np.testing.assert_allclose(crop_obs.corners, obs.corners, atol=0.05)


def test_no_false_positives_from_texture():
    rng = np.random.default_rng(11)
    cfg = DetectorConfig()
    for _ in range(3):
        bg = background(640, 360, rng) + rng.normal(0, 2, (360, 640))
        gray = np.clip(np.rint(bg), 0, 255).astype(np.uint8)
        assert detect_frame(gray, cfg) == []
        assert detect_frame(gray, cfg, quad_decimate=1.0) == []


def test_detector_cache_and_decode_sharpening():
    a = get_detector("tag25h9", 2.0, decode_sharpening=0.25)
    assert get_detector("tag25h9", 2.0, decode_sharpening=0.25) is a
    assert a.tag_detector_ptr.contents.decode_sharpening == pytest.approx(0.25)  # not int(0.25) == 0
    with pytest.raises(ValueError, match="unknown AprilTag family"):
        get_detector("tag99h1")


def test_detector_settings_layout_and_segmentation_contrast():
    """The struct view of libapriltag's settings reads its defaults; the contrast floor follows the margin."""
    from shakecam.detect import detector_settings, segmentation_contrast

    det = get_detector("tag25h9", 2.0, min_white_black_diff=17)
    s = detector_settings(det)
    assert (s.nthreads, s.quad_decimate, s.refine_edges, s.debug) == (1, 2.0, 1, 0)
    assert s.decode_sharpening == pytest.approx(0.25)
    # libapriltag's own defaults: the fields after the binding's struct are where we think they are
    assert (s.min_cluster_pixels, s.max_nmaxima, s.max_line_fit_mse, s.deglitch) == (5, 10, 10.0, 0)
    assert s.cos_critical_rad == pytest.approx(np.cos(np.radians(10)), rel=1e-6)
    assert s.min_white_black_diff == 17
    assert detector_settings(get_detector("tag25h9", 2.0)).min_white_black_diff == 5  # libapriltag's
    assert segmentation_contrast(25.0) == 20 and segmentation_contrast(3.0) == 5


def test_detect_raw_is_pupils_detect():
    """detect_raw (one persistent buffer) finds what pupil's own detect finds, on strided crops too."""
    rng = np.random.default_rng(2)
    gray = np.clip(np.rint(background(300, 200, rng) + rng.normal(0, 2, (200, 300))), 0, 255).astype(np.uint8)
    for tid, (u, v) in zip((3, 12, 30), ((60, 60), (160, 80), (240, 140))):
        fine = _tag_fine(tid, 6, 2)
        frame = gray.astype(np.float64)
        _render_tag(frame, fine, SynthTag(tid, u + 0.3, v + 0.7, cell_px=6), np.array([u + 0.3]), np.array([v + 0.7]), 2)
        gray = np.clip(np.rint(frame), 0, 255).astype(np.uint8)
    n = 0
    for dec in (1.0, 1.5, 2.0):
        det = get_detector("tag25h9", dec)
        for img in (gray, gray[10:190, 5:290], gray[30:120, 100:220], gray[::1, 120:], np.zeros((20, 30), np.uint8)):
            ours, theirs = det.detect_raw(img), det.detect(img)
            assert [(d.tag_id, d.hamming, d.decision_margin) for d in theirs] == [o[:3] for o in ours]
            for d, o in zip(theirs, ours):
                np.testing.assert_array_equal(o[3], d.corners)
            n += len(ours)
    assert n >= 12


def test_full_frame_decimation_scans_only_what_it_needs(monkeypatch):
    """choose_full_frame_decimate: decimation 2 finding every expected tag takes one scan; its detections come back."""
    import shakecam.detect as detect

    gray = _single_tag_image(5, 120.25, 95.5)
    calls = []
    real = detect.detect_frame
    monkeypatch.setattr(detect, "detect_frame", lambda g, c, region=None, quad_decimate=None, refine=True:
                        calls.append(quad_decimate) or real(g, c, region, quad_decimate, refine))
    cfg, found = detect.choose_full_frame_decimate(gray, {5}, DetectorConfig())
    assert cfg.quad_decimate_full == 2.0 and [o.tag_id for o in found] == [5] and calls == [2.0]
    calls.clear()
    # an expected tag no scan finds: every finer decimation is tried, and 2 kept (it loses nothing they find)
    cfg, found = detect.choose_full_frame_decimate(gray, {5, 9}, DetectorConfig())
    assert cfg.quad_decimate_full == 2.0 and calls == [2.0, 1.5, 1.0]


def test_detection_does_not_depend_on_opencv_threads(sharp_clip):
    """detect_video runs OpenCV at one thread (the warps' last bits depend on the count) and restores it."""
    from shakecam.blas import one_opencv_thread

    path, _ = sharp_clip
    before = cv2.getNumThreads()
    try:
        out = []
        for n in (3, 1):
            cv2.setNumThreads(n)
            out.append(detect_video(path, EXPECTED, DetectorConfig(), progress=False, stop_frame=12))
            assert cv2.getNumThreads() == n
        pd.testing.assert_frame_equal(out[0], out[1], check_exact=True)
        cv2.setNumThreads(2)
        with one_opencv_thread():
            with one_opencv_thread():
                assert cv2.getNumThreads() == 1
            assert cv2.getNumThreads() == 1  # the outer block still holds it
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(before)


def test_many_detectors_exit_cleanly():
    """pupil's Detector.__del__ corrupts the heap; ours are never freed: exit code 0, no malloc abort."""
    code = textwrap.dedent("""
        import gc
        import numpy as np
        from shakecam.detect import DetectorConfig, detect_frame, get_detector
        img = np.full((120, 160), 200, np.uint8)
        for i in range(12):
            cfg = DetectorConfig(family=["tag25h9", "tag36h11", "tag16h5"][i % 3],
                                 quad_decimate_full=1.0 + (i % 4) / 2)
            detect_frame(img, cfg)
            detect_frame(img, cfg, region=(10, 10, 90, 90))
            get_detector(cfg.family, 3.0 + i)
            gc.collect()
        print("ok")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "malloc" not in proc.stderr and "ok" in proc.stdout


def test_parquet_schema(sharp_results, tmp_path):
    df = sharp_results["track"]
    path = tmp_path / "cam.parquet"
    df.to_parquet(path, index=False)
    schema = pq.read_schema(path)
    assert schema.field("corners").type == pa.list_(pa.list_(pa.float64()))
    back = pd.read_parquet(path)
    assert np.array(back["corners"].map(lambda c: np.stack(c)).tolist()).shape == (len(df), 4, 2)


def test_detect_video_errors(tmp_path):
    with pytest.raises(VideoError, match="missing.mp4: file not found"):
        detect_video(tmp_path / "missing.mp4", {1}, progress=False)
    with pytest.raises(VideoError, match="expected_ids"):
        detect_video(tmp_path / "missing.mp4", set(), progress=False)
    with pytest.raises(ValueError, match="strategy"):
        DetectorConfig(strategy="magic")


def test_detection_in_parallel_threads_does_not_crash(tmp_path):
    """Camera tasks run in a thread pool: each thread must get its own Detector.

    Sharing one pupil-apriltags Detector between two threads crashed the process
    (segmentation fault) in the pipeline; the subprocess must exit cleanly.
    """
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent('''
        import threading
        import cv2, numpy as np
        from shakecam.detect import DetectorConfig, detect_frame
        d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_25h9)
        img = np.full((480, 640), 255, np.uint8)
        for i in range(6):
            tag = cv2.aruco.generateImageMarker(d, i, 56)
            img[40 + 70 * (i // 3) * 2: 96 + 70 * (i // 3) * 2, 40 + 180 * (i % 3): 96 + 180 * (i % 3)] = tag
        cfg = DetectorConfig()
        found = []
        def work():
            for _ in range(40):
                found.append(len(detect_frame(img, cfg)))
        threads = [threading.Thread(target=work) for _ in range(3)]
        [t.start() for t in threads]
        [t.join() for t in threads]
        assert set(found) == {6}, set(found)
        print("ok")
    ''')
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr[-2000:]
    assert "malloc" not in r.stderr


def test_tracked_fit_matches_the_exhaustive_fit(sharp_clip, sharp_results):
    """detect_video refines only the detection it keeps per tag and frame, by the fast fit started
    from the tag's previous fit. Against the exhaustive path (every detection found by the same
    tracking without refinement, then fitted by OpenCV's ECC from the detector's corners, as before
    issue 25) the centres agree within 0.01 px, same (frame, tag) pairs."""
    from shakecam.subpixel import refine_corners_ecc
    from shakecam.video import iter_gray_frames

    path, _ = sharp_clip
    fast = sharp_results["track"]
    raw = detect_video(path, EXPECTED, DetectorConfig(strategy="track", full_frame_every=15, subpixel="none"),
                       progress=False)
    by_frame = {k: g for k, g in raw.groupby("frame")}
    rows = []
    for k, gray in iter_gray_frames(path):
        for _, r in by_frame.get(k, raw.iloc[:0]).iterrows():
            c = refine_corners_ecc(gray, np.stack(r["corners"]), "tag25h9", int(r["tag_id"]))
            assert c is not None
            rows.append((k, int(r["tag_id"]), *projective_centre(c)))
    exhaustive = pd.DataFrame(rows, columns=["frame", "tag_id", "u", "v"])
    m = fast.merge(exhaustive, on=["frame", "tag_id"], how="outer", suffixes=("_fast", "_ecc"), indicator=True)
    assert (m["_merge"] == "both").all()
    d = np.hypot(m["u_fast"] - m["u_ecc"], m["v_fast"] - m["v_ecc"])
    assert d.max() < 0.01, d.max()


def test_decoded_ahead_yields_in_order_raises_and_stops(sharp_clip):
    """The decode thread: the same frames in order; an error raised in it reaches the caller;
    a caller that stops early stops (and joins) it."""
    import threading

    from shakecam.detect import decoded_ahead
    from shakecam.video import iter_gray_frames

    path, _ = sharp_clip
    direct = list(iter_gray_frames(path, 0, 12))
    ahead = list(decoded_ahead(iter_gray_frames(path, 0, 12), depth=2))
    assert [k for k, _ in ahead] == list(range(12))
    assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(direct, ahead))

    def failing():
        yield 0, np.zeros((2, 2), np.uint8)
        raise VideoError(path, "frame 1", "decoding failed (test)")

    with pytest.raises(VideoError, match="frame 1"):
        for _ in decoded_ahead(failing()):
            pass
    before = threading.active_count()
    for k, _ in decoded_ahead(iter_gray_frames(path), depth=1):
        if k == 2:
            break
    assert threading.active_count() == before


@pytest.mark.parametrize("color_range", [1, 2])
def test_gray_frames_are_swscale_s_bit_for_bit(tmp_path, color_range):
    """iter_gray_frames converts luma to gray by a table (shakecam.video._GrayConverter): the same
    bytes as PyAV's ``to_ndarray(format="gray")`` (libswscale), for limited (1) and full (2) range,
    every luma value."""
    import av

    from shakecam.video import _GrayConverter, iter_gray_frames

    path = tmp_path / f"range{color_range}.mp4"
    rng = np.random.default_rng(color_range)
    with av.open(str(path), mode="w") as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        stream.options = {"crf": "0"}
        stream.codec_context.color_range = color_range
        for k in range(4):
            buf = np.full((72, 64), 128, np.uint8)
            buf[:48] = rng.integers(0, 256, (48, 64), dtype=np.uint8)
            buf[:4] = np.arange(256, dtype=np.uint8).reshape(4, 64)  # every luma value
            frame = av.VideoFrame.from_ndarray(buf, format="yuv420p")
            frame.pts, frame.color_range = k, color_range
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    with av.open(str(path)) as container:
        frames = list(container.decode(video=0))
        reference = [f.to_ndarray(format="gray") for f in frames]
        converter = _GrayConverter()
        converter(frames[0])
        assert converter._lut is not None  # the table, not the fallback
    ours = [g for _, g in iter_gray_frames(path)]
    assert len(ours) == len(reference) == 4
    for a, b in zip(ours, reference):
        assert a.dtype == np.uint8 and a.shape == (48, 64) and a.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(a, b)
