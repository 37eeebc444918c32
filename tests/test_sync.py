"""Tests of shakecam.sync on synthetic recordings with known clocks."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from scipy import signal

from shakecam.sync import (AudioSync, choose_drift, estimate_audio_sync, estimate_motion_offset, image_motion,
                           motion_timing_error_s, refine_sync_with_motion)

FS = 48_000.0
OFFSET_S = 2.5432109  # camera tau = 0 at this reference time: not a whole number of samples
DRIFT_PPM = 37.5
CAM_START_S = 0.0213  # first camera audio sample on the camera clock (container timestamp)


def fractional_delay(x: np.ndarray, pos: np.ndarray, half_taps: int = 16) -> np.ndarray:
    """Band-limited value of the sampled signal x at fractional sample positions pos.

    Windowed-sinc interpolation with 2 * half_taps taps and a (1 - (d/H)^2)^2 window;
    sinc(d - k) = (-1)^k sin(pi d) / (pi (d - k)) so only one sine is evaluated.
    Accurate to ~-50 dB for content below 0.33 of the sample rate: far below the
    noise the tests add.

    Parameters
    ----------
    x : ndarray, shape (n,)
    pos : ndarray, shape (m,), in samples; must stay half_taps inside x.
    """
    n0 = np.floor(pos).astype(np.int64)
    frac = np.maximum(pos - n0, 1e-9)  # avoid 0/0 at integer positions
    sin_pi = np.sin(np.pi * frac) / np.pi
    acc = np.zeros(pos.shape)
    h2 = float(half_taps * half_taps)
    for k in range(-half_taps + 1, half_taps + 1):
        d = frac - k
        w = 1.0 - d * d / h2
        term = x[n0 + k] * (w * w / d)
        if k % 2:
            acc -= term
        else:
            acc += term
    return acc * sin_pi


def lab_sound(rng, duration_s: float) -> np.ndarray:
    """Broadband lab sound at FS: low-passed noise (< 15 kHz), actuator hiss modulated
    by the motion, and a 120 Hz hum. Shape (round(duration_s * FS),)."""
    n = int(round(duration_s * FS))
    t = np.arange(n) / FS
    sos = signal.butter(8, 15_000.0, fs=FS, output="sos")
    broadband = signal.sosfilt(sos, rng.normal(size=n))
    sos_b = signal.butter(4, [300.0, 3000.0], btype="band", fs=FS, output="sos")
    hiss = signal.sosfilt(sos_b, rng.normal(size=n)) * (1.0 + 0.9 * np.sin(2 * np.pi * 1.7 * t))
    hum = 0.3 * np.sin(2 * np.pi * 120.0 * t)
    return broadband + 2.0 * hiss + hum


def record_pair(rng, ref_len_s=25.0, cam_len_s=24.0, snr_noise=0.5):
    """Reference and camera recordings of one sound with the module's clock model."""
    pad = 64
    source = lab_sound(rng, OFFSET_S + cam_len_s + 1.0 + 2 * pad / FS)
    # Source sample n is at reference time (n - pad) / FS.
    ref = source[pad : pad + int(ref_len_s * FS)].copy()
    tau = CAM_START_S + np.arange(int(cam_len_s * FS)) / FS
    t_ref = OFFSET_S + tau * (1.0 + DRIFT_PPM * 1e-6)
    cam = fractional_delay(source, t_ref * FS + pad)
    scale = np.std(source)
    ref += rng.normal(0.0, snr_noise * scale, ref.size)
    cam = 0.6 * cam + rng.normal(0.0, 0.6 * snr_noise * scale, cam.size)
    return ref, cam


@pytest.fixture(scope="module")
def audio_pair():
    return record_pair(np.random.default_rng(11))


def test_audio_sync_recovers_offset_and_drift(audio_pair, caplog):
    ref, cam = audio_pair
    caplog.set_level(logging.INFO, logger="shakecam.sync")
    t0 = time.perf_counter()
    res = estimate_audio_sync(ref, FS, 0.0, cam, FS, CAM_START_S)
    elapsed = time.perf_counter() - t0
    logging.getLogger(__name__).info("audio sync took %.2f s", elapsed)
    assert isinstance(res, AudioSync)
    assert abs(res.offset_s - OFFSET_S) < 0.05e-3
    assert abs(res.drift_ppm - DRIFT_PPM) < 3.0
    assert res.confidence > 0.8
    assert res.window_inliers.sum() >= 8
    assert res.offset_std_s < 1e-5 and res.drift_std_ppm < 1.0
    # The plotted curve peaks at the offset (to within the drift smear).
    assert abs(res.lag_curve.lags_s[np.argmax(res.lag_curve.correlation)] - OFFSET_S) < 2e-3
    assert res.lag_curve.lags_s.size <= 4000
    assert elapsed < 4.0, f"audio sync took {elapsed:.2f} s (target < 2 s on a free core)"
    d = res.details_json_dict()
    assert d["window_inliers"].count(True) == int(res.window_inliers.sum())


def test_audio_sync_camera_as_reference_inverts(audio_pair):
    """Swapping roles gives the inverse clock map (offset -> -offset/(1+d), drift -> -d)."""
    ref, cam = audio_pair
    n = int(12.0 * FS)
    res = estimate_audio_sync(cam[:n], FS, CAM_START_S, ref[:n], FS, 0.0)
    d = DRIFT_PPM * 1e-6
    assert abs(res.offset_s - (-OFFSET_S / (1 + d))) < 0.05e-3
    assert abs(res.drift_ppm - (-d / (1 + d) * 1e6)) < 3.0


def test_audio_sync_other_rate(audio_pair):
    """A camera recording at 44.1 kHz (10 s of it) is resampled to the reference rate."""
    ref, cam = audio_pair
    cam_441 = signal.resample_poly(cam[: int(9.0 * FS)], 147, 160)
    res = estimate_audio_sync(ref[: int(12 * FS)], FS, 0.0, cam_441, 44_100.0, CAM_START_S)
    assert abs(res.offset_s - OFFSET_S) < 0.1e-3
    assert abs(res.drift_ppm - DRIFT_PPM) < 10.0
    assert res.confidence > 0.5


def test_audio_sync_unrelated_noise_low_confidence():
    rng = np.random.default_rng(13)
    ref = lab_sound(rng, 12.0)
    cam = lab_sound(np.random.default_rng(14), 12.0)
    res = estimate_audio_sync(ref, FS, 0.0, cam, FS, 0.0)
    assert res.confidence < 0.2


def test_audio_sync_bad_input():
    x = np.zeros(1000)
    with pytest.raises(ValueError, match="ref_rate_hz"):
        estimate_audio_sync(x, 0.0, 0.0, x, FS, 0.0)
    with pytest.raises(ValueError, match="cam_samples"):
        estimate_audio_sync(x, FS, 0.0, np.full(1000, np.nan), FS, 0.0)


# ------------------------------------------------------------------------------ motion

FPS = 60_000.0 / 1001.0
EXPOSURE_S = 1.0 / 165.0


def table_chirp_mm(t_s: np.ndarray) -> np.ndarray:
    """Table base X displacement: 0.5 -> 6 Hz chirp over 0..22 s, +-10 mm at low frequency,
    velocity-limited to ~100 mm/s above the corner frequency; tapered ends."""
    f0, f1, T = 0.5, 6.0, 22.0
    tt = np.clip(t_s, 0.0, T)
    f = f0 + (f1 - f0) * tt / T
    phase = 2 * np.pi * (f0 * tt + 0.5 * (f1 - f0) * tt**2 / T)
    amp = np.minimum(10.0, 100.0 / (2 * np.pi * f))
    taper = np.clip(np.minimum(tt, T - tt) / 1.0, 0.0, 1.0)
    return amp * taper * np.sin(phase)


def motion_pair(rng, noise_mm: float, n_outliers: int = 0):
    k = np.arange(int(22.0 * FPS))
    ref_t = k / FPS + 0.5 * EXPOSURE_S + 0.004  # mid-exposure of the table tags' rows
    ref_x = table_chirp_mm(ref_t) + rng.normal(0.0, noise_mm, ref_t.size)
    j = np.arange(int(19.8 * FPS))
    tau = j / FPS + 0.5 * EXPOSURE_S + 0.011
    t_true = OFFSET_S + tau * (1.0 + DRIFT_PPM * 1e-6)
    # A pose error scales and shifts this camera's measurement.
    cam_x = 0.985 * table_chirp_mm(t_true) + 0.31 + rng.normal(0.0, noise_mm, tau.size)
    if n_outliers:
        bad = rng.choice(tau.size, n_outliers, replace=False)
        cam_x[bad] += rng.choice([-1, 1], n_outliers) * rng.uniform(2.0, 8.0, n_outliers)
    cam_x[100:110] = np.nan
    ref_x[300:305] = np.nan
    return ref_t, ref_x, tau, cam_x


def test_motion_sync_recovers_subframe_offset():
    rng = np.random.default_rng(21)
    ref_t, ref_x, tau, cam_x = motion_pair(rng, noise_mm=0.005, n_outliers=8)
    res = refine_sync_with_motion(
        ref_t, ref_x, tau, cam_x, offset_s=OFFSET_S + 3e-3, drift_ppm=DRIFT_PPM + 1.0
    )
    assert abs(res.offset_s - OFFSET_S) < 0.02e-3
    assert abs(res.drift_ppm - DRIFT_PPM) < 2.0
    assert abs(res.shift_s + 3e-3) < 0.05e-3
    assert abs(res.scale - 0.985) < 1e-3 and abs(res.bias_mm - 0.31) < 0.01
    assert res.rms_mm < 0.02 and res.n_outliers >= 8
    # Samples mapped past the reference's end (tau > ~19.4 s) are not used.
    assert res.n_samples < np.isfinite(cam_x).sum() - 8
    assert 0 < res.shift_std_s < 0.02e-3
    d = res.details_json_dict()
    assert d["n_samples"] == res.n_samples and d["offset_s"] == res.offset_s


def test_motion_sync_noisy_std_is_honest():
    """0.05 mm noise on both series (~70 mm/s rms): errors within 4 reported sigmas.

    Fitting the drift too, the offset at tau = 0 is an extrapolation (~60 us rms
    over seeds, the Cramer-Rao bound); the timing where the data are is ~3x better,
    and with the drift fixed (to the audio's) the offset is ~25 us.
    """
    rng = np.random.default_rng(22)
    ref_t, ref_x, tau, cam_x = motion_pair(rng, noise_mm=0.05)
    res = refine_sync_with_motion(ref_t, ref_x, tau, cam_x, OFFSET_S - 4e-3, DRIFT_PPM - 3.0)
    err = res.offset_s - OFFSET_S
    assert abs(err) < 0.2e-3
    assert abs(err) < 4 * res.shift_std_s
    assert res.timing_std_s < 0.05e-3 and res.timing_std_s < res.shift_std_s
    assert abs(res.drift_ppm - DRIFT_PPM) < 4 * res.drift_std_ppm
    # Fixing the drift (e.g. to the audio's) tightens the offset.
    fixed = refine_sync_with_motion(
        ref_t, ref_x, tau, cam_x, OFFSET_S - 4e-3, DRIFT_PPM, fit_drift=False
    )
    assert fixed.drift_ppm == DRIFT_PPM and fixed.shift_std_s < res.shift_std_s
    assert abs(fixed.offset_s - OFFSET_S) < min(4 * fixed.shift_std_s, 0.1e-3)


def test_motion_sync_bad_input():
    rng = np.random.default_rng(23)
    ref_t, ref_x, tau, cam_x = motion_pair(rng, noise_mm=0.01)
    with pytest.raises(ValueError, match="samples"):
        refine_sync_with_motion(ref_t, ref_x[:-1], tau, cam_x, OFFSET_S, DRIFT_PPM)
    with pytest.raises(ValueError, match="time span"):
        refine_sync_with_motion(ref_t, ref_x, tau, cam_x, 100.0, DRIFT_PPM)


# ------------------------------------------------------------------ motion alone, no audio


def test_motion_offset_over_the_whole_range_other_rate_other_sign():
    """A camera 7.3 s late at 30 fps against a 59.94 fps reference, its motion measured with the
    other sign and another scale (image motion: px along its own direction): the coarse offset
    lands within a few ms (its grid is half a frame), so the refinement's +-20 ms reaches it."""
    rng = np.random.default_rng(31)
    k = np.arange(int(26.0 * FPS))
    ref_t = k / FPS + 0.5 * EXPOSURE_S
    ref_x = table_chirp_mm(ref_t - 2.0) + rng.normal(0.0, 0.01, ref_t.size)
    offset = 7.3123
    tau = np.arange(int(18.0 * 30)) / 30.0 + 0.004
    cam = -3.7 * table_chirp_mm(offset + tau - 2.0) + rng.normal(0.0, 0.03, tau.size)
    cam[200:230] = np.nan  # a lost tag
    res = estimate_motion_offset(ref_t, ref_x, tau, cam, max_offset_s=60.0, signed=False)
    assert abs(res.offset_s - offset) < 4e-3, res
    # part of the reference's motion is outside the camera's record: the peak is below 1; either sign
    # counts as a rival lobe, so the neighbouring half period lowers the confidence
    assert res.peak < -0.8 and res.confidence > 0.5 and res.overlap_s > 15.0
    # signed (the table's X): the other sign is not the same motion; the same sign is
    signed = estimate_motion_offset(ref_t, ref_x, tau, -cam, max_offset_s=60.0, signed=True)
    assert abs(signed.offset_s - offset) < 4e-3 and signed.peak > 0.8 and signed.peak_ratio < res.peak_ratio
    # the search range is respected: nothing within +-5 s overlaps well
    near = estimate_motion_offset(ref_t, ref_x, tau, -cam, max_offset_s=5.0, signed=True)
    assert abs(near.offset_s) <= 5.0 and near.confidence < signed.confidence
    ms = refine_sync_with_motion(ref_t, ref_x, tau, -cam / 3.7, signed.offset_s, 0.0)
    assert abs(ms.offset_s - offset) < 0.2e-3


def test_motion_offset_bad_input():
    t = np.arange(100) / 30.0
    with pytest.raises(ValueError, match="no motion"):
        estimate_motion_offset(t, np.zeros(100), t, np.sin(t))
    with pytest.raises(ValueError, match="same length"):
        estimate_motion_offset(t, np.sin(t)[:-1], t, np.sin(t))


def test_image_motion_pools_the_tags_each_camera_sees():
    """Tags at different depths (px per mm) along one image direction, each seen part of the
    time: the frame series follows the motion, one sign throughout."""
    rng = np.random.default_rng(32)
    tau = np.arange(300) / 30.0
    x = table_chirp_mm(tau + 3.0)
    direction = np.array([0.96, 0.28])
    rows = []
    for tag, (scale, start) in {10: (1.1, 0), 11: (0.9, 100), 12: (1.3, 0)}.items():
        for j in range(start, 300):
            if tag == 12 and 150 <= j < 200:
                continue
            u, v = np.array([400.0 + 50 * tag, 300.0]) + scale * x[j] * direction + rng.normal(0, 0.02, 2)
            rows.append((j, tag, u, v, tau[j] + 1e-4 * tag))
    f, t, u, v, ts = (np.array(c) for c in zip(*rows))
    t_out, s = image_motion(f, t, u, v, ts)
    assert t_out.size == 300 and np.all(np.diff(t_out) > 0)
    c = np.corrcoef(s, x)[0, 1]
    assert abs(c) > 0.99, c


def test_drift_chosen_by_the_stds_of_audio_and_motion():
    both = choose_drift(35.0, 0.1, 36.0, 1.0, 5.0)  # agree: inverse-variance mean, near the audio's
    assert both.source == "audio+motion" and both.agree and abs(both.drift_ppm - 35.0099) < 1e-3
    assert both.drift_std_ppm < 0.1
    # the held-back campaign: audio 67.19, motion 17.05 +- 3.65 ppm: they disagree, the audio's is used
    bad = choose_drift(67.19, 0.3, 17.05, 3.65, 5.0)
    assert bad.source == "audio" and bad.agree is False and bad.drift_ppm == 67.19 and bad.sigmas > 13
    assert "disagree" in bad.reason
    alone = choose_drift(None, None, 12.0, 40.0, 5.0)
    assert alone.source == "motion" and alone.agree is None and alone.drift_std_ppm == 40.0
    # audio without a std: the motion's where it is precise enough, else the audio's
    assert choose_drift(30.0, float("nan"), 31.0, 2.0, 5.0).source == "motion"
    assert choose_drift(30.0, float("nan"), 31.0, 20.0, 5.0).source == "audio"


def test_motion_timing_error_widens_the_stds():
    """The detections' timing error looks like an offset (and its wander like a drift): it is
    not in the residuals, so it is added through the fit; independent residuals are left as the
    textbook least-squares std."""
    rng = np.random.default_rng(33)
    ref_t, ref_x, tau, cam_x = motion_pair(rng, noise_mm=0.02)
    plain = refine_sync_with_motion(ref_t, ref_x, tau, cam_x, OFFSET_S + 1e-3, DRIFT_PPM)
    assert 0.7 < plain.shift_std_s / plain.white_shift_std_s < 1.5  # white noise: HAC ~ textbook
    err = motion_timing_error_s(1 / FPS, 1 / FPS)
    assert err[0] > 0 and err[1] > 0 and err[0] == pytest.approx(0.0025 * np.hypot(1 / FPS, 1 / FPS))
    wide = refine_sync_with_motion(ref_t, ref_x, tau, cam_x, OFFSET_S + 1e-3, DRIFT_PPM, timing_error_s=err)
    assert wide.offset_s == pytest.approx(plain.offset_s, abs=1e-9)  # the estimate is the same
    assert wide.shift_std_s > plain.shift_std_s and wide.drift_std_ppm > plain.drift_std_ppm
    # a timing error constant over the record adds (about) its std to the offset's
    const = refine_sync_with_motion(ref_t, ref_x, tau, cam_x, OFFSET_S + 1e-3, DRIFT_PPM, fit_drift=False,
                                    timing_error_s=(50e-6, 0.0))
    assert np.hypot(const.shift_std_s, 0) == pytest.approx(np.hypot(50e-6, const.white_shift_std_s), rel=0.3)


def test_simulated_camera_without_audio(tmp_path):
    """The simulator's cameras that record no sound (simulate --no-audio): a video stream only;
    copy_without_audio makes the same from a file with sound, frames untouched."""
    from fractions import Fraction

    from shakecam.simulate.writer import CameraVideoWriter, copy_without_audio
    from shakecam.video import iter_gray_frames, probe_video

    rng = np.random.default_rng(34)
    frames = [rng.integers(16, 235, (64, 96), dtype=np.uint8) for _ in range(5)]
    with CameraVideoWriter(tmp_path / "silent.mp4", 96, 64, Fraction(30), None) as w:
        for f in frames:
            w.write(f)
    info = probe_video(tmp_path / "silent.mp4")
    assert not info.has_audio and info.n_frames == 5
    with CameraVideoWriter(tmp_path / "sound.mp4", 96, 64, Fraction(30), rng.uniform(-0.1, 0.1, 48000 // 6)) as w:
        for f in frames:
            w.write(f)
    assert probe_video(tmp_path / "sound.mp4").has_audio
    copy_without_audio(tmp_path / "sound.mp4", tmp_path / "stripped.mp4")
    assert not probe_video(tmp_path / "stripped.mp4").has_audio
    a = [np.asarray(f[-1]) for f in iter_gray_frames(tmp_path / "sound.mp4")]
    b = [np.asarray(f[-1]) for f in iter_gray_frames(tmp_path / "stripped.mp4")]
    assert len(a) == len(b) == 5 and all(np.array_equal(x, y) for x, y in zip(a, b))


def test_the_structures_tags_give_the_offset_and_a_bent_track_is_left_out():
    """Three tags on the structure, each camera's image motion of each its own scale and sign, a
    camera 30 ppm fast and 0.35 s late: structure_offset recovers the offset within 5 us from a
    start 0.3 ms off, states a std that covers it (the video's position error included), weights
    the fast tags most, and leaves out a tag whose track runs 1 ms late in one camera."""
    from shakecam.sync import STRUCTURE_POSITION_ERROR_PX, structure_offset

    rng = np.random.default_rng(5)
    offset, drift, fps = 0.35, 30.0, 30.0
    t_ref = np.arange(0, 8.0, 1 / fps) + 0.004
    tau = np.arange(0, 8.0, 1 / fps) + 0.011
    t_cam = offset + tau * (1 + drift * 1e-6)

    def motion(t, amp):  # a chirp through resonance, the tag's own amplitude (px)
        return amp * np.sin(2 * np.pi * (1.0 * t + 0.2 * t ** 2)) * np.clip(t / 2.0, 0, 1)

    ref, cam = {}, {}
    for tid, amp, scale, late in ((0, 9.0, -0.8, 0.0), (1, 6.0, 1.1, 0.0), (2, 1.0, 0.9, 0.0), (3, 9.0, 1.0, 0.001)):
        ref[tid] = (t_ref, motion(t_ref, amp) + rng.normal(0, 0.01, t_ref.size))
        cam[tid] = (tau, scale * motion(t_cam - late, amp) + 3.0 + rng.normal(0, 0.01, tau.size))
    s = structure_offset(ref, cam, offset + 3e-4, drift)
    assert s is not None
    assert [s.tags[t]["used"] for t in range(4)] == [True, True, True, False], s.tags
    err = s.offset_s - offset
    assert abs(err) < 5e-6 and abs(err) < 2 * s.offset_std_s, (err, s.offset_std_s)
    # the std: the position error over the tags' speeds dominates (the fits' own is ~1 us)
    assert s.offset_std_s >= min(STRUCTURE_POSITION_ERROR_PX / v["speed_px_s"] for v in s.tags.values())
    assert s.tags[0]["position_std_s"] < s.tags[2]["position_std_s"]  # the fast tag's is the smaller
    assert structure_offset({0: (t_ref[:20], ref[0][1][:20])}, {0: (tau[:20], cam[0][1][:20])}, offset, drift) is None
