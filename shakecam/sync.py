"""Clock synchronisation of cameras: audio cross-correlation and motion refinement.

Clock model (docs/campaign-format.md, "Clocks"): a moment at time ``tau`` on camera
c's own clock is at reference-clock time

    t = offset_s + tau * (1 + drift_ppm * 1e-6)

The reference camera has offset_s = 0, drift_ppm = 0.

Two estimators:

- `estimate_audio_sync`: a whitened (GCC-PHAT) cross-correlation of the whole
  soundtracks gives the coarse offset; correlating short windows along the record
  gives the offset as a function of camera time, and a robust straight-line fit
  through them gives offset_s (at tau = 0) and drift_ppm. The audio offset is off
  by the difference of the acoustic paths from the sound source to the two
  microphones (~2.9 ms per metre).
- `refine_sync_with_motion`: a nonlinear least-squares fit of the table-base motion
  seen by the camera onto the same motion seen by the reference camera, to
  sub-frame precision; this removes the acoustic path error.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np
from scipy import fft as sp_fft
from scipy import interpolate, optimize, signal, stats

logger = logging.getLogger(__name__)

__all__ = [
    "LagCurve",
    "AudioSync",
    "MotionSync",
    "estimate_audio_sync",
    "refine_sync_with_motion",
    "MotionOffset",
    "image_motion",
    "estimate_motion_offset",
    "motion_timing_error_s",
    "acoustic_path_bound_s",
    "DriftChoice",
    "choose_drift",
    "StructureOffset",
    "structure_offset",
]

#: Default whitening band of the audio correlation, Hz (clipped to 0.45 x rate).
DEFAULT_BAND_HZ = (100.0, 12000.0)
#: Window offsets within this distance of the fitted line count as consistent, s.
_CONSISTENCY_TOL_S = 2e-4
#: Maximum number of points of the lag curve kept for plotting.
_LAG_CURVE_POINTS = 4000


@dataclass
class LagCurve:
    """Whole-record whitened cross-correlation, for plotting.

    Attributes
    ----------
    lags_s : ndarray, shape (L,)
        Candidate clock offsets (reference minus camera clock, i.e. ``offset_s``
        if there were no drift), s, ascending. Max-pooled to at most 4000 points.
    correlation : ndarray, shape (L,)
        GCC-PHAT correlation at those offsets (dimensionless, peak <= 1).
    """

    lags_s: np.ndarray
    correlation: np.ndarray


@dataclass
class AudioSync:
    """Result of `estimate_audio_sync`.

    Attributes
    ----------
    offset_s : float
        Reference-clock time of camera time tau = 0, s.
    drift_ppm : float
        Clock-rate difference of the camera relative to the reference, ppm.
    confidence : float
        In [0, 1]: ~1 for a sharp, unique correlation peak with consistent windows;
        ~0 for unrelated recordings.
    lag_curve : LagCurve
        Whole-record correlation for plotting.
    window_times_s : ndarray, shape (W,)
        Window centres on the camera's clock, s.
    window_offsets_s : ndarray, shape (W,)
        Offset t - tau measured in each window, s; NaN where a window had no peak.
    window_inliers : ndarray of bool, shape (W,)
        Windows used in the final line fit.
    offset_std_s : float
        Standard error of offset_s from the line fit, s (NaN with < 3 windows).
    drift_std_ppm : float
        Standard error of drift_ppm from the line fit, ppm (NaN with < 3 windows).
    peak_ratio : float
        Second-highest / highest whole-record correlation peak.
    peak_to_noise : float
        Whole-record peak / robust std of the correlation.
    """

    offset_s: float
    drift_ppm: float
    confidence: float
    lag_curve: LagCurve = field(repr=False)
    window_times_s: np.ndarray = field(repr=False)
    window_offsets_s: np.ndarray = field(repr=False)
    window_inliers: np.ndarray = field(repr=False)
    offset_std_s: float = float("nan")
    drift_std_ppm: float = float("nan")
    peak_ratio: float = float("nan")
    peak_to_noise: float = float("nan")

    def details_json_dict(self) -> dict[str, Any]:
        """JSON-ready details for sync.json's "details" (NaN -> None)."""

        def clean(values: np.ndarray) -> list:
            return [None if not np.isfinite(v) else float(v) for v in np.asarray(values, float)]

        return {
            "offset_s": float(self.offset_s),
            "drift_ppm": float(self.drift_ppm),
            "confidence": float(self.confidence),
            "offset_std_s": None if not np.isfinite(self.offset_std_s) else self.offset_std_s,
            "drift_std_ppm": None if not np.isfinite(self.drift_std_ppm) else self.drift_std_ppm,
            "peak_ratio": None if not np.isfinite(self.peak_ratio) else self.peak_ratio,
            "peak_to_noise": None if not np.isfinite(self.peak_to_noise) else self.peak_to_noise,
            "window_times_s": clean(self.window_times_s),
            "window_offsets_s": clean(self.window_offsets_s),
            "window_inliers": [bool(v) for v in self.window_inliers],
        }


@dataclass
class MotionSync:
    """Result of `refine_sync_with_motion`.

    Attributes
    ----------
    offset_s : float
        Refined reference-clock time of camera time tau = 0, s.
    drift_ppm : float
        Refined (or, with fit_drift=False, the given) drift, ppm.
    rms_mm : float
        RMS residual of the inlier samples, mm.
    n_samples : int
        Number of camera samples used (inliers).
    shift_std_s : float
        Estimated standard deviation of offset_s, s.
    drift_std_ppm : float
        Estimated standard deviation of drift_ppm, ppm (0 with fit_drift=False).
    scale : float
        Fitted nuisance scale a (cam_x ~ a * ref_x + b).
    bias_mm : float
        Fitted nuisance bias b, mm.
    shift_s : float
        offset_s minus the offset given on input, s.
    n_outliers : int
        Usable samples rejected as outliers (|residual| > 4 robust sigma).
    timing_std_s : float
        RMS over the used samples of the std of their mapped reference time
        (offset and drift errors combined): the timing precision where the data
        are, s. Smaller than shift_std_s, which extrapolates to tau = 0.
    offset_drift_cov : float
        Covariance of offset_s and drift_ppm, s ppm (0 with fit_drift=False).
    white_shift_std_s : float
        The std of offset_s the residuals would give were they independent, s: the
        least-squares textbook figure; shift_std_s allows for their correlation.
    tau_mean_s : float
        Mean camera time of the samples used, s: where the offset is best known.
    timing_error_s : (float, float)
        The stds of the detections' timing error (constant, wandering) allowed for in
        shift_std_s, drift_std_ppm and timing_std_s, s (`motion_timing_error_s`).
    """

    offset_s: float
    drift_ppm: float
    rms_mm: float
    n_samples: int
    shift_std_s: float
    drift_std_ppm: float = float("nan")
    scale: float = float("nan")
    bias_mm: float = float("nan")
    shift_s: float = float("nan")
    n_outliers: int = 0
    timing_std_s: float = float("nan")
    offset_drift_cov: float = float("nan")
    white_shift_std_s: float = float("nan")
    tau_mean_s: float = float("nan")
    timing_error_s: tuple = (0.0, 0.0)

    def details_json_dict(self) -> dict[str, Any]:
        """JSON-ready details for sync.json's "details" (non-finite -> None)."""
        out: dict[str, Any] = {}
        for key, value in asdict(self).items():
            if isinstance(value, float) and not np.isfinite(value):
                value = None
            out[key] = value
        return out


# --------------------------------------------------------------------------- audio


def _as_mono(samples: Any, name: str) -> np.ndarray:
    """Float64 mono signal (n,) from (n,) or (n, channels) / (channels, n) samples."""
    x = np.asarray(samples)
    if x.ndim == 2:
        ch_axis = 0 if x.shape[0] < x.shape[1] else 1
        x = x.mean(axis=ch_axis)
    if x.ndim != 1:
        raise ValueError(f"{name}: expected shape (n,) or (n, channels), got {np.shape(samples)}")
    x = x.astype(np.float64)
    if x.size < 16:
        raise ValueError(f"{name}: only {x.size} samples")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: contains NaN or inf")
    return x - x.mean()


def _check_positive(value: float, name: str) -> float:
    value = float(value)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be a positive number, got {value}")
    return value


def _band_weights(nfft: int, rate_hz: float, band_hz: tuple[float, float]) -> np.ndarray:
    """Smooth (raised-cosine edged) band-pass weights on rfft bins, shape (nfft//2+1,)."""
    f = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    lo, hi = float(band_hz[0]), min(float(band_hz[1]), 0.45 * rate_hz)
    if not 0 <= lo < hi:
        raise ValueError(f"band_hz: need 0 <= low < high (< 0.45 x rate), got {band_hz}")
    w = ((f >= lo) & (f <= hi)).astype(np.float64)
    edge = 0.1 * lo if lo > 0 else 0.0
    if edge > 0:
        m = (f >= lo - edge) & (f < lo)
        w[m] = 0.5 - 0.5 * np.cos(np.pi * (f[m] - (lo - edge)) / edge)
    edge = 0.05 * hi
    m = (f > hi) & (f <= hi + edge)
    w[m] = 0.5 + 0.5 * np.cos(np.pi * (f[m] - hi) / edge)
    return w


def _phat(cross: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """GCC-PHAT weighting of a cross-spectrum: unit magnitude within the band."""
    mag = np.abs(cross)
    floor = 1e-12 * (mag.max() if mag.size and mag.max() > 0 else 1.0)
    return weights * cross / np.maximum(mag, floor)


def _refine_peak(G: np.ndarray, nfft: int, k_int: int, corr: np.ndarray) -> float:
    """Sub-sample peak of the correlation irfft(G, nfft) near integer lag ``k_int``.

    Band-limited (exact) interpolation: Newton iterations on the continuous
    correlation c(tau) = Re sum_k G_k exp(2 pi i k tau / nfft), started from the
    parabolic vertex, confined to +-1 sample.

    Returns
    -------
    float
        Peak lag, samples (same sign convention as ``k_int``).
    """
    ym, y0, yp = corr[(k_int - 1) % nfft], corr[k_int % nfft], corr[(k_int + 1) % nfft]
    denom = ym - 2.0 * y0 + yp
    frac = 0.5 * (ym - yp) / denom if denom < 0 else 0.0
    frac = float(np.clip(frac, -0.5, 0.5))
    nz = np.flatnonzero(G)
    g = G[nz]
    omega = 2.0 * np.pi * nz / nfft
    # rfft bins stand for a conjugate pair except DC and Nyquist; the factor 2 is
    # common to all in-band bins and irrelevant for locating the extremum.
    tau = k_int + frac
    for _ in range(8):
        ph = np.exp(1j * omega * tau) * g
        d1 = -np.sum(omega * ph.imag)
        d2 = -np.sum(omega**2 * ph.real)
        if not d2 < 0:
            break
        step = -d1 / d2
        tau = float(np.clip(tau + step, k_int - 1.0, k_int + 1.0))
        if abs(step) < 1e-6:
            break
    return tau


def _gcc(
    a: np.ndarray, b: np.ndarray, rate_hz: float, band_hz: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray, int]:
    """Linear GCC-PHAT correlation of a and b: corr[k] ~ sum_n a[n + k] b[n].

    Returns
    -------
    corr : ndarray, shape (nfft,)
        Circular array; negative lags at the end.
    G : ndarray, shape (nfft // 2 + 1,)
        Weighted cross-spectrum (for sub-sample refinement).
    nfft : int
    """
    nfft = sp_fft.next_fast_len(a.size + b.size, real=True)
    A = sp_fft.rfft(a, nfft)
    B = sp_fft.rfft(b, nfft)
    G = _phat(A * np.conj(B), _band_weights(nfft, rate_hz, band_hz))
    corr = sp_fft.irfft(G, nfft)
    # Normalise so a perfect, in-band, noiseless match peaks at ~1.
    norm = np.sum(np.abs(G)) * 2.0 / nfft
    if norm > 0:
        corr /= norm
        G = G / norm
    return corr, G, nfft


def _robust_std(x: np.ndarray, max_points: int = 50_000) -> float:
    """1.4826 x MAD of x (N,), on an evenly strided subset of at most max_points."""
    step = max(1, x.size // max_points)
    sub = x[::step]
    mad = float(np.median(np.abs(sub - np.median(sub))))
    return 1.4826 * mad if mad > 0 else float(np.std(sub))


def _pool_curve(lags_s: np.ndarray, corr: np.ndarray, n_max: int) -> LagCurve:
    """Max-pool a correlation curve to at most n_max points (keeping the peaks)."""
    n = lags_s.size
    if n <= n_max:
        return LagCurve(lags_s.copy(), corr.copy())
    edges = np.linspace(0, n, n_max + 1).astype(int)
    idx = np.array(
        [lo + int(np.argmax(corr[lo:hi])) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]
    )
    return LagCurve(lags_s[idx], corr[idx])


def _robust_line(
    x: np.ndarray, y: np.ndarray, floor: float
) -> tuple[float, float, np.ndarray, float, float]:
    """Robust straight line y = c0 + c1 * x: Theil-Sen start, then iterated LS on inliers.

    Returns
    -------
    c0, c1 : float
        Intercept (at x = 0) and slope.
    inliers : ndarray of bool, shape (n,)
    c0_std, c1_std : float
        Standard errors from the inlier least squares (NaN with < 3 inliers).
    """
    n = x.size
    if n == 1:
        return float(y[0]), 0.0, np.ones(1, dtype=bool), np.nan, np.nan
    slope, intercept, _, _ = stats.theilslopes(y, x)
    inl = np.ones(n, dtype=bool)
    for _ in range(10):
        r = y - (intercept + slope * x)
        sigma = 1.4826 * np.median(np.abs(r[inl] - np.median(r[inl]))) if inl.sum() > 2 else 0.0
        new = np.abs(r) <= max(3.5 * sigma, floor)
        if new.sum() < 2:
            break
        xm = x[new].mean()
        if np.ptp(x[new]) > 0:
            slope, c = np.polyfit(x[new] - xm, y[new], 1)
        else:
            slope, c = 0.0, float(np.mean(y[new]))
        intercept = c - slope * xm
        if np.array_equal(new, inl):
            inl = new
            break
        inl = new
    c0_std = c1_std = np.nan
    m = int(inl.sum())
    if m >= 3 and np.ptp(x[inl]) > 0:
        r = y[inl] - (intercept + slope * x[inl])
        s2 = np.sum(r**2) / (m - 2)
        xi = x[inl]
        sxx = np.sum((xi - xi.mean()) ** 2)
        c1_std = float(np.sqrt(s2 / sxx))
        c0_std = float(np.sqrt(s2 * (1.0 / m + xi.mean() ** 2 / sxx)))
    return float(intercept), float(slope), inl, c0_std, c1_std


def estimate_audio_sync(
    ref_samples: Any,
    ref_rate_hz: float,
    ref_start_s: float,
    cam_samples: Any,
    cam_rate_hz: float,
    cam_start_s: float,
    max_offset_s: float = 60.0,
    window_s: float = 4.0,
    band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
) -> AudioSync:
    """Clock offset and drift of a camera relative to the reference from their soundtracks.

    1. Whole-record GCC-PHAT (whitened within ``band_hz``) cross-correlation, searched
       over offsets |offset_s| <= max_offset_s: the coarse lag.
    2. Windows of ``window_s`` (half-overlapping) along the camera record, each
       correlated with the reference around the coarse lag and refined below one
       sample by band-limited interpolation: the offset t - tau at each window's
       centre.
    3. Robust line fit offset(tau) = offset_s + tau * drift (Theil-Sen start, outlier
       windows rejected).

    Parameters
    ----------
    ref_samples : array_like, shape (n_ref,) or (n_ref, channels)
        Reference camera's audio (any scale).
    ref_rate_hz : float
        Its sample rate, Hz (nominal; the reference clock defines time).
    ref_start_s : float
        Time of ref_samples[0] on the reference camera's clock, s.
    cam_samples : array_like, shape (n_cam,) or (n_cam, channels)
        The camera's audio.
    cam_rate_hz : float
        Its nominal sample rate, Hz (resampled to ref_rate_hz if different).
    cam_start_s : float
        Time of cam_samples[0] on the camera's own clock, s.
    max_offset_s : float
        Largest |offset_s| searched, s.
    window_s : float
        Length of the drift windows, s.
    band_hz : (float, float)
        Whitening band, Hz.

    Returns
    -------
    AudioSync
    """
    ref_rate_hz = _check_positive(ref_rate_hz, "ref_rate_hz")
    cam_rate_hz = _check_positive(cam_rate_hz, "cam_rate_hz")
    max_offset_s = _check_positive(max_offset_s, "max_offset_s")
    window_s = _check_positive(window_s, "window_s")
    ref_start_s = float(ref_start_s)
    cam_start_s = float(cam_start_s)
    if not (np.isfinite(ref_start_s) and np.isfinite(cam_start_s)):
        raise ValueError("ref_start_s / cam_start_s: must be finite")
    ref = _as_mono(ref_samples, "ref_samples")
    cam = _as_mono(cam_samples, "cam_samples")
    fs = ref_rate_hz
    if cam_rate_hz != ref_rate_hz:
        ratio = Fraction(ref_rate_hz / cam_rate_hz).limit_denominator(1000)
        cam = signal.resample_poly(cam, ratio.numerator, ratio.denominator)
        logger.info(
            "audio sync: resampled camera audio %.1f Hz -> %.1f Hz (x %s)",
            cam_rate_hz,
            ref_rate_hz,
            ratio,
        )
    na, nb = ref.size, cam.size

    # ---- 1. coarse lag: ref[n + k] ~ cam[n]  <=>  offset = k / fs + ref_start - cam_start
    corr, G, nfft = _gcc(ref, cam, fs, band_hz)
    base_s = ref_start_s - cam_start_s
    k_lo = max(int(np.ceil((-max_offset_s - base_s) * fs)), -(nb - 1))
    k_hi = min(int(np.floor((max_offset_s - base_s) * fs)), na - 1)
    min_overlap = int(min(window_s * fs, 0.25 * min(na, nb)))
    k_lo = max(k_lo, min_overlap - nb)
    k_hi = min(k_hi, na - min_overlap)
    if k_lo > k_hi:
        raise ValueError(
            "estimate_audio_sync: no offset within max_offset_s gives the recordings "
            f"{min_overlap / fs:.2f} s of overlap"
        )
    lags = np.arange(k_lo, k_hi + 1)
    c_range = corr[lags % nfft]
    i_peak = int(np.argmax(c_range))
    k_peak = int(lags[i_peak])
    peak = float(c_range[i_peak])
    duration_s = min(na, nb) / fs
    excl = int(round((5e-3 + 2e-4 * duration_s) * fs))
    outside = np.abs(lags - k_peak) > excl
    second = float(c_range[outside].max()) if np.any(outside) else 0.0
    noise = _robust_std(c_range)
    peak_to_noise = peak / noise if noise > 0 else np.inf
    peak_ratio = second / peak if peak > 0 else 1.0
    # Parabolic vertex only: the whole-record peak is smeared by the drift anyway,
    # the windows below give the precise estimate.
    ym, y0, yp = corr[(k_peak - 1) % nfft], corr[k_peak % nfft], corr[(k_peak + 1) % nfft]
    curv = ym - 2.0 * y0 + yp
    k_frac = k_peak + (float(np.clip(0.5 * (ym - yp) / curv, -0.5, 0.5)) if curv < 0 else 0.0)
    global_offset_s = k_frac / fs + base_s
    lag_curve = _pool_curve(lags / fs + base_s, c_range, _LAG_CURVE_POINTS)
    logger.debug(
        "audio sync: coarse offset %.6f s, peak %.3f, second/peak %.3f, peak/noise %.1f",
        global_offset_s,
        peak,
        peak_ratio,
        peak_to_noise,
    )

    # ---- 2. windows along the camera record around the coarse lag
    W = int(round(window_s * fs))
    n_lo, n_hi = max(0, -k_peak), min(nb, na - k_peak)
    if n_hi - n_lo < W:
        W = max(int(n_hi - n_lo), 16)
    hop = max(W // 2, 1)
    starts = np.arange(n_lo, n_hi - W + 1, hop)
    search = excl
    taper = signal.windows.hann(W, sym=False)
    w_times, w_offsets = [], []
    search = min(search, W // 4)
    # Zero padding by `search` keeps lags |k| <= search free of circular wrap-around.
    nfft_w = sp_fft.next_fast_len(W + search + 1, real=True)
    band_w = _band_weights(nfft_w, fs, band_hz)
    for s in starts:
        a = ref[s + k_peak : s + k_peak + W] * taper
        b = cam[s : s + W] * taper
        tau_c = cam_start_s + (s + 0.5 * (W - 1)) / fs
        w_times.append(tau_c)
        if not (np.any(a) and np.any(b)):
            w_offsets.append(np.nan)
            continue
        Gw = _phat(sp_fft.rfft(a, nfft_w) * np.conj(sp_fft.rfft(b, nfft_w)), band_w)
        cw = sp_fft.irfft(Gw, nfft_w)
        wl = np.arange(-search, search + 1)
        cr = cw[wl % nfft_w]
        j = int(np.argmax(cr))
        noise_w = _robust_std(cw)
        if noise_w > 0 and cr[j] / noise_w < 6.0:
            w_offsets.append(np.nan)  # no clear peak in this window (silence, noise)
            continue
        kw = _refine_peak(Gw, nfft_w, int(wl[j]), cw)
        w_offsets.append((k_peak + kw) / fs + base_s)
    w_times_arr = np.asarray(w_times, dtype=np.float64)
    w_offsets_arr = np.asarray(w_offsets, dtype=np.float64)

    # ---- 3. robust line offset(tau) = offset + drift * tau
    valid = np.isfinite(w_offsets_arr)
    inliers = np.zeros(w_times_arr.size, dtype=bool)
    offset_std = drift_std = np.nan
    if valid.sum() >= 2:
        c0, c1, inl, offset_std, drift_std = _robust_line(
            w_times_arr[valid], w_offsets_arr[valid], floor=0.25 / fs
        )
        inliers[np.flatnonzero(valid)[inl]] = True
        if inl.sum() >= 2:
            offset_s, drift = c0, c1
        else:
            offset_s, drift = global_offset_s, 0.0
    elif valid.sum() == 1:
        logger.warning("audio sync: only 1 usable window; drift set to 0")
        offset_s, drift = float(w_offsets_arr[valid][0]), 0.0
        inliers[valid] = True
    else:
        logger.warning(
            "audio sync: no usable window; drift set to 0, offset from the whole record"
        )
        offset_s, drift = global_offset_s, 0.0
    drift_ppm = drift * 1e6
    drift_std_ppm = drift_std * 1e6

    # ---- confidence: unique sharp peak x window consistency
    ratio_term = float(np.clip((1.0 - peak_ratio) / 0.5, 0.0, 1.0))
    snr_term = float(np.clip((peak_to_noise - 6.0) / 10.0, 0.0, 1.0))
    if w_times_arr.size:
        pred = offset_s + drift * w_times_arr
        consistent = np.abs(w_offsets_arr - pred) <= _CONSISTENCY_TOL_S
        consistency = float(np.mean(consistent))  # NaN windows count as inconsistent
        agrees = abs(global_offset_s - (offset_s + drift * np.mean(w_times_arr))) <= excl / fs
    else:
        consistency, agrees = 0.0, False
    confidence = ratio_term * snr_term * consistency * (1.0 if agrees else 0.5)
    logger.info(
        "audio sync: offset %.6f s, drift %.2f ppm, confidence %.2f (%d/%d windows)",
        offset_s,
        drift_ppm,
        confidence,
        int(inliers.sum()),
        w_times_arr.size,
    )
    return AudioSync(
        offset_s=float(offset_s),
        drift_ppm=float(drift_ppm),
        confidence=float(confidence),
        lag_curve=lag_curve,
        window_times_s=w_times_arr,
        window_offsets_s=w_offsets_arr,
        window_inliers=inliers,
        offset_std_s=float(offset_std),
        drift_std_ppm=float(drift_std_ppm),
        peak_ratio=float(peak_ratio),
        peak_to_noise=float(peak_to_noise),
    )


# -------------------------------------------------------------------------- motion


def _reference_interpolator(
    t_s: np.ndarray, x_mm: np.ndarray
) -> tuple[interpolate.BSpline, interpolate.BSpline, np.ndarray, np.ndarray, float]:
    """Quintic interpolating spline of the reference series and its valid support.

    Returns
    -------
    spline, derivative : BSpline
    gap_lo, gap_hi : ndarray, shape (G,)
        Open intervals (gaps longer than 1.5 sample intervals between finite samples)
        where the interpolation is not trusted, s.
    dt : float
        Median sample interval, s.
    """
    order = np.argsort(t_s, kind="stable")
    t, x = t_s[order], x_mm[order]
    if np.any(np.diff(t) <= 0):
        raise ValueError("ref_t_s: time stamps must be distinct")
    dt = float(np.median(np.diff(t)))
    spline = interpolate.make_interp_spline(t, x, k=5)
    gaps = np.flatnonzero(np.diff(t) > 1.5 * dt)
    return spline, spline.derivative(), t[gaps], t[gaps + 1], dt


#: Lags (in samples) over which the motion fit's residuals are taken to be correlated:
#: neighbouring camera samples share the reference's interpolated noise and the detector's
#: slowly varying errors (lag-1 correlation 0.2-0.5 and 0.1-0.2 out to 7 lags on the demo
#: and the smoke campaigns); the Newey-West rule's 4 (m / 100)^(2/9) gives 7 lags for the
#: demo's ~1300 samples and 4 for the smoke's ~120.
def _hac_lags(m: int) -> int:
    return max(1, int(np.floor(4.0 * (m / 100.0) ** (2.0 / 9.0))))


def _hac_covariance(J: np.ndarray, r: np.ndarray, tau: np.ndarray, bread: np.ndarray, dof: int) -> np.ndarray:
    """Least-squares parameter covariance robust to correlated residuals (Newey-West,
    Bartlett weights over `_hac_lags` lags, samples in time order): (p, p).

    J (m, p) the Jacobian, r (m,) the residuals, tau (m,) the samples' times, bread = (J'J)^-1.
    Independent residuals give the textbook s^2 (J'J)^-1 back (up to the dof factor)."""
    order = np.argsort(tau, kind="stable")
    g = J[order] * r[order, None]
    meat = g.T @ g
    for lag in range(1, min(_hac_lags(len(r)), len(r) - 1) + 1):
        w = 1.0 - lag / (_hac_lags(len(r)) + 1.0)
        c = g[lag:].T @ g[:-lag]
        meat += w * (c + c.T)
    return bread @ meat @ bread * (len(r) / max(dof, 1))


def _timing_error_covariance(J: np.ndarray, tau: np.ndarray, bread: np.ndarray,
                             std_s: tuple[float, float]) -> np.ndarray:
    """Parameter covariance (p, p) from a timing error e(t) of the camera's samples: a part
    constant over the record (std ``std_s[0]``) plus a stationary part (std ``std_s[1]``,
    exponential correlation over MOTION_TIMING_WANDER_CORRELATION_S). A sample's residual moves
    by J[:, 0] e (J's first column is the derivative by the offset), so the parameters by
    bread J' diag(J[:, 0]) e. Samples are pooled in bins a quarter of the correlation time
    long, which keeps it O(m) on long records."""
    bias_s, wander_s = std_s
    if not (bias_s > 0 or wander_s > 0):
        return np.zeros_like(bread)
    tc = MOTION_TIMING_WANDER_CORRELATION_S
    k = np.floor((tau - tau.min()) / (0.25 * tc)).astype(int)
    g = np.zeros((k.max() + 1, J.shape[1]))
    np.add.at(g, k, J * J[:, :1])
    t_bin = np.bincount(k, tau, minlength=g.shape[0]) / np.maximum(np.bincount(k, minlength=g.shape[0]), 1)
    kernel = bias_s**2 + wander_s**2 * np.exp(-np.abs(t_bin[:, None] - t_bin[None, :]) / tc)
    return bread @ (g.T @ kernel @ g) @ bread


def refine_sync_with_motion(
    ref_t_s: Any,
    ref_x_mm: Any,
    cam_tau_s: Any,
    cam_x_mm: Any,
    offset_s: float,
    drift_ppm: float,
    max_shift_s: float = 0.02,
    fit_drift: bool = True,
    timing_error_s: tuple[float, float] = (0.0, 0.0),
) -> MotionSync:
    """Sub-frame refinement of a camera's clock from a motion both cameras see.

    Fits, by robust (soft-L1) nonlinear least squares,

        cam_x(tau_j) ~ a * ref_x(offset + tau_j * (1 + drift * 1e-6)) + b

    over (offset, drift, a, b), with the reference series interpolated by a quintic
    spline (accurate for content well below its Nyquist frequency, e.g. <= 6 Hz at
    60 Hz sampling). A grid search over +-max_shift_s seeds the fit; the offset stays
    within +-max_shift_s of the given one. Camera samples that map outside the
    reference's time span (or into a gap of it), or that are NaN, are ignored.

    Parameters
    ----------
    ref_t_s : array_like, shape (N,)
        Reference samples' time stamps on the reference clock (mid-exposure), s.
    ref_x_mm : array_like, shape (N,)
        Reference measurement of the motion (e.g. table-base X), mm; NaN = missing.
    cam_tau_s : array_like, shape (M,)
        Camera samples' time stamps on the camera's own clock (mid-exposure), s.
    cam_x_mm : array_like, shape (M,)
        Camera measurement of the same motion, mm; NaN = missing.
    offset_s : float
        Initial offset (e.g. from `estimate_audio_sync`), s.
    drift_ppm : float
        Initial drift, ppm.
    max_shift_s : float
        Largest correction of offset_s searched, s.
    fit_drift : bool
        Fit the drift too (default); otherwise keep drift_ppm fixed.
    timing_error_s : (float, float)
        Stds of the timing error of the camera's samples against the reference's: constant over
        the record, and wandering (correlation time MOTION_TIMING_WANDER_CORRELATION_S), s
        (`motion_timing_error_s`).
        It hardly shows in the residuals (a timing error of a smooth motion looks like an
        offset, its trend like a drift), so it is propagated through the fit into the stds
        of offset and drift.

    Returns
    -------
    MotionSync

    Raises
    ------
    ValueError
        Bad shapes, too few overlapping samples, or no motion to fit.
    """
    ref_t = np.asarray(ref_t_s, dtype=np.float64).ravel()
    ref_x = np.asarray(ref_x_mm, dtype=np.float64).ravel()
    tau = np.asarray(cam_tau_s, dtype=np.float64).ravel()
    y = np.asarray(cam_x_mm, dtype=np.float64).ravel()
    if ref_t.size != ref_x.size:
        raise ValueError(f"ref_t_s has {ref_t.size} samples but ref_x_mm has {ref_x.size}")
    if tau.size != y.size:
        raise ValueError(f"cam_tau_s has {tau.size} samples but cam_x_mm has {y.size}")
    offset0 = float(offset_s)
    drift0 = float(drift_ppm)
    max_shift_s = _check_positive(max_shift_s, "max_shift_s")
    if not (np.isfinite(offset0) and np.isfinite(drift0)):
        raise ValueError("offset_s / drift_ppm: must be finite")

    ok_ref = np.isfinite(ref_t) & np.isfinite(ref_x)
    if ok_ref.sum() < 12:
        raise ValueError(f"refine_sync_with_motion: only {int(ok_ref.sum())} finite reference samples")
    spline, dspline, gap_lo, gap_hi, dt = _reference_interpolator(ref_t[ok_ref], ref_x[ok_ref])
    t_first, t_last = ref_t[ok_ref].min() + 2 * dt, ref_t[ok_ref].max() - 2 * dt

    def mapped(shift: float, drift: float, tau_s: np.ndarray) -> np.ndarray:
        return offset0 + shift + tau_s * (1.0 + drift * 1e-6)

    ok = np.isfinite(tau) & np.isfinite(y)
    for shift in (-max_shift_s, max_shift_s):
        t_map = mapped(shift, drift0, np.where(ok, tau, 0.0))
        ok &= (t_map >= t_first) & (t_map <= t_last)
        if gap_lo.size:
            idx = np.searchsorted(gap_lo, t_map) - 1
            in_gap = (idx >= 0) & (t_map < gap_hi[np.clip(idx, 0, None)])
            ok &= ~in_gap
    # Also exclude samples whose whole shift range straddles a gap.
    if gap_lo.size and np.any(ok):
        lo = mapped(-max_shift_s, drift0, tau[ok])
        hi = mapped(max_shift_s, drift0, tau[ok])
        straddle = (np.searchsorted(gap_lo, hi) - np.searchsorted(gap_lo, lo)) > 0
        ok[np.flatnonzero(ok)[straddle]] = False
    n_ok = int(ok.sum())
    if n_ok < 12:
        raise ValueError(
            f"refine_sync_with_motion: only {n_ok} camera samples map inside the reference's "
            "time span (check offset_s)"
        )
    tau_u, y_u = tau[ok], y[ok]

    # ---- grid search of the shift (linear fit of a, b at each)
    step = min(1e-3, max_shift_s / 10.0)
    shifts = np.arange(-max_shift_s, max_shift_s + 0.5 * step, step)
    best = (np.inf, 0.0, 1.0, 0.0)
    for sh in shifts:
        f = spline(mapped(sh, drift0, tau_u))
        A = np.column_stack([f, np.ones_like(f)])
        coef, *_ = np.linalg.lstsq(A, y_u, rcond=None)
        r = A @ coef - y_u
        cost = float(np.median(np.abs(r)))
        if cost < best[0]:
            best = (cost, float(sh), float(coef[0]), float(coef[1]))
    _, shift_init, a_init, b_init = best
    if not np.isfinite(a_init) or abs(a_init) < 1e-6:
        raise ValueError("refine_sync_with_motion: the camera signal does not follow the reference")

    # ---- nonlinear least squares: p = [shift_s, drift_ppm (or fixed), a, b]
    def unpack(p: np.ndarray) -> tuple[float, float, float, float]:
        if fit_drift:
            return p[0], p[1], p[2], p[3]
        return p[0], drift0, p[1], p[2]

    def resid(p: np.ndarray) -> np.ndarray:
        sh, dr, a, b = unpack(p)
        return a * spline(mapped(sh, dr, tau_u)) + b - y_u

    def jac(p: np.ndarray) -> np.ndarray:
        sh, dr, a, b = unpack(p)
        t_map = mapped(sh, dr, tau_u)
        fp = dspline(t_map)
        cols = [a * fp]
        if fit_drift:
            cols.append(a * fp * tau_u * 1e-6)
        cols += [spline(t_map), np.ones_like(tau_u)]
        return np.column_stack(cols)

    if fit_drift:
        p0 = np.array([shift_init, drift0, a_init, b_init])
        lb = np.array([-max_shift_s, -np.inf, -np.inf, -np.inf])
        ub = np.array([max_shift_s, np.inf, np.inf, np.inf])
    else:
        p0 = np.array([shift_init, a_init, b_init])
        lb = np.array([-max_shift_s, -np.inf, -np.inf])
        ub = np.array([max_shift_s, np.inf, np.inf])
    p0[0] = np.clip(p0[0], lb[0] + 1e-12, ub[0] - 1e-12)

    def robust_sigma(r: np.ndarray) -> float:
        s = 1.4826 * float(np.median(np.abs(r - np.median(r))))
        return s if s > 0 else float(np.std(r)) + 1e-12

    p = p0
    sol = None
    for _ in range(2):
        f_scale = 2.0 * robust_sigma(resid(p))
        sol = optimize.least_squares(
            resid,
            p,
            jac=jac,
            bounds=(lb, ub),
            loss="soft_l1",
            f_scale=f_scale,
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=200,
        )
        p = sol.x
    sh, dr, a, b = unpack(p)
    r = resid(p)
    sigma = robust_sigma(r)
    inl = np.abs(r) <= 4.0 * sigma
    J = jac(p)[inl]
    m, n_par = int(inl.sum()), J.shape[1]
    rms = float(np.sqrt(np.mean(r[inl] ** 2)))
    s2 = float(np.sum(r[inl] ** 2) / max(m - n_par, 1))
    JtJ = J.T @ J
    try:
        bread = np.linalg.inv(JtJ)
        cov_white = s2 * bread
        cov = _hac_covariance(J, r[inl], tau_u[inl], bread, m - n_par)
        cov = cov + _timing_error_covariance(J, tau_u[inl], bread, timing_error_s)
        shift_std = float(np.sqrt(cov[0, 0]))
        white_std = float(np.sqrt(cov_white[0, 0]))
        if fit_drift:
            drift_std = float(np.sqrt(cov[1, 1]))
            offset_drift_cov = float(cov[0, 1])
            g = np.column_stack([np.ones(m), tau_u[inl] * 1e-6])  # d t_j / d(shift, drift)
            var_t = np.einsum("ij,jk,ik->i", g, cov[:2, :2], g)
            timing_std = float(np.sqrt(np.mean(np.clip(var_t, 0.0, None))))
        else:
            drift_std, offset_drift_cov, timing_std = 0.0, 0.0, shift_std
    except np.linalg.LinAlgError:
        shift_std = drift_std = timing_std = white_std = np.inf
        offset_drift_cov = np.nan
    if np.abs(sh) >= max_shift_s * (1 - 1e-6):
        logger.warning(
            "motion sync: the shift hit the search limit (%.4f s); the starting offset may be wrong",
            sh,
        )
    logger.info(
        "motion sync: shift %+.3f ms, drift %.2f ppm (+-%.2f), offset std %.3f ms, rms %.4f mm, "
        "%d samples, %d outliers",
        sh * 1e3,
        dr,
        drift_std,
        shift_std * 1e3,
        rms,
        m,
        n_ok - m,
    )
    return MotionSync(
        offset_s=float(offset0 + sh),
        drift_ppm=float(dr),
        rms_mm=rms,
        n_samples=m,
        shift_std_s=shift_std,
        drift_std_ppm=drift_std,
        scale=float(a),
        bias_mm=float(b),
        shift_s=float(sh),
        n_outliers=int(n_ok - m),
        timing_std_s=timing_std,
        offset_drift_cov=offset_drift_cov,
        white_shift_std_s=white_std,
        tau_mean_s=float(np.mean(tau_u[inl])),
        timing_error_s=tuple(float(v) for v in timing_error_s),
    )


# ------------------------------------------------------------------- motion, coarse

#: Two samples of a motion series further apart than this many median sample intervals
#: bound a gap: nothing is interpolated across it (a lost tag, a dropped frame).
_MAX_GAP_INTERVALS = 1.5
#: The correlation grid is this many times finer than the faster series' sample interval,
#: so that the lag is quantised well below a frame before the parabolic vertex.
_GRID_OVERSAMPLING = 2
#: The peak-ratio term of the motion coarse confidence falls from 1 to 0 as the second
#: lobe rises from (1 - this) of the peak to the peak (the audio's rule, estimate_audio_sync).
_PEAK_RATIO_SPAN = 0.5


@dataclass
class MotionOffset:
    """Result of `estimate_motion_offset`: a camera's clock offset from a motion both see.

    Attributes
    ----------
    offset_s : float
        Reference-clock time of camera time tau = 0, s, without drift: the offset where the
        two motions line up best, to a fraction of the correlation grid (``grid_s``).
    peak : float
        Normalised cross-correlation of the two velocities at the offset, in [-1, 1]
        (~1: the same motion; its sign is the camera's sign relative to the reference's
        when ``signed`` is False).
    peak_ratio : float
        Highest correlation outside the main lobe / the peak's (|.| when not signed): near 1
        the motion repeats itself (a steady sine) and the offset may be a period off.
    confidence : float
        In [0, 1]: |peak| x the peak-ratio term; ~0 for unrelated motions.
    grid_s : float
        Interval of the correlation grid, s.
    overlap_s : float
        Time both series cover at the offset, s.
    lag_curve : LagCurve
        Correlation against offset, for plotting.
    """

    offset_s: float
    peak: float
    peak_ratio: float
    confidence: float
    grid_s: float
    overlap_s: float
    lag_curve: LagCurve = field(repr=False)

    def details_json_dict(self) -> dict[str, Any]:
        """JSON-ready details for sync.json's "details" (non-finite -> None)."""
        out = {}
        for key in ("offset_s", "peak", "peak_ratio", "confidence", "grid_s", "overlap_s"):
            v = float(getattr(self, key))
            out[key] = v if np.isfinite(v) else None
        return out


def image_motion(frame: Any, tag_id: Any, u_px: Any, v_px: Any, tau_s: Any) -> tuple[np.ndarray, np.ndarray]:
    """One camera's view of the table's motion in its image, without a pose: per frame, the
    base tags' image displacements along their common main direction of motion.

    The table moves rigidly, so every base tag's image track moves along nearly the same image
    direction (perspective bends it a little): each tag's median position is removed, the main
    axis of all the displacements pooled (their first principal component) is the direction,
    and each frame's value is the mean of its tags' projections onto it. Its sign and scale
    (px per mm) are the camera's own; `estimate_motion_offset` with ``signed=False`` accepts that.

    Parameters
    ----------
    frame, tag_id, u_px, v_px, tau_s : array_like, shape (N,)
        The base tags' detections (any tags fixed to the table; each camera its own subset):
        frame index, tag id, image position, px, and time stamp on the camera's clock, s.

    Returns
    -------
    tau_s : ndarray, shape (F,)
        Per frame with a base tag, the mean time stamp of its tags (rolling-shutter rows), s.
    s_px : ndarray, shape (F,)
        The displacement along the main direction, px.
    """
    frame = np.asarray(frame).ravel()
    tag = np.asarray(tag_id).ravel()
    uv = np.column_stack([np.asarray(u_px, float).ravel(), np.asarray(v_px, float).ravel()])
    tau = np.asarray(tau_s, float).ravel()
    if not (frame.size == tag.size == uv.shape[0] == tau.size):
        raise ValueError("image_motion: frame, tag_id, u_px, v_px and tau_s must have the same length")
    ok = np.all(np.isfinite(uv), axis=1) & np.isfinite(tau)
    frame, tag, uv, tau = frame[ok], tag[ok], uv[ok], tau[ok]
    if frame.size == 0:
        return np.empty(0), np.empty(0)
    disp = np.empty_like(uv)
    for t in np.unique(tag):
        m = tag == t
        disp[m] = uv[m] - np.median(uv[m], axis=0)
    # main axis: the first right-singular vector of the pooled displacements
    _, _, vt = np.linalg.svd(disp - disp.mean(axis=0), full_matrices=False)
    s = disp @ vt[0]
    frames, inv = np.unique(frame, return_inverse=True)
    n = np.bincount(inv)
    return np.bincount(inv, tau) / n, np.bincount(inv, s) / n


def _on_grid(t: np.ndarray, x: np.ndarray, dt: float) -> tuple[float, np.ndarray, np.ndarray]:
    """A series' velocity on a uniform grid from its first sample: (t0, velocity (G,), valid (G,)).

    Linear interpolation between consecutive samples, none across gaps (_MAX_GAP_INTERVALS);
    the velocity is the grid's first difference, valid where both its grid points are."""
    ok = np.isfinite(t) & np.isfinite(x)
    t, x = t[ok], x[ok]
    order = np.argsort(t, kind="stable")
    t, x = t[order], x[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, x = t[keep], x[keep]
    if t.size < 4:
        raise ValueError(f"estimate_motion_offset: only {t.size} usable samples")
    step = float(np.median(np.diff(t)))
    g = t[0] + dt * np.arange(int(np.floor((t[-1] - t[0]) / dt)) + 1)
    val = np.interp(g, t, x)
    i = np.clip(np.searchsorted(t, g, side="right"), 1, t.size - 1)
    valid = (t[i] - t[i - 1]) <= _MAX_GAP_INTERVALS * step
    vel = np.diff(val) / dt
    vvalid = valid[1:] & valid[:-1]
    vel = np.where(vvalid, vel, 0.0)
    if vvalid.any():
        vel = np.where(vvalid, vel - vel[vvalid].mean(), 0.0)
    return float(g[0]), vel, vvalid


def estimate_motion_offset(
    ref_t_s: Any,
    ref_x: Any,
    cam_tau_s: Any,
    cam_x: Any,
    max_offset_s: float = 60.0,
    signed: bool = True,
) -> MotionOffset:
    """A camera's clock offset from a motion it and the reference camera both see, over the
    whole plausible range of offsets: no audio, no starting guess.

    Both series' velocities (first differences on a common uniform grid, interpolated within
    runs of samples, zero across gaps) are cross-correlated and normalised by both series'
    whole energies, so that an offset where only a little of the motion overlaps cannot win
    on a high local correlation. The highest peak within |offset| <= max_offset_s, refined by
    its parabolic vertex, is the offset. Drift is left out: over a record of T s it moves the
    motions against each other by drift x T (6 ms for 100 ppm over 60 s), well inside the
    peak; `refine_sync_with_motion` fits it.

    Parameters
    ----------
    ref_t_s : array_like, shape (N,)
        Reference series' time stamps on the reference clock, s.
    ref_x : array_like, shape (N,)
        Reference measurement of the motion (any unit; NaN = missing).
    cam_tau_s : array_like, shape (M,)
        Camera series' time stamps on the camera's own clock, s (any sample rate).
    cam_x : array_like, shape (M,)
        The camera's measurement of the same motion (NaN = missing).
    max_offset_s : float
        Largest |offset| searched, s.
    signed : bool
        True: the two measure the motion with the same sign (e.g. the table's world X);
        False: either sign (image motion, whose direction is each camera's own): the peak of
        |correlation|, and a lobe of either sign counts as a rival in ``peak_ratio``.

    Returns
    -------
    MotionOffset

    Raises
    ------
    ValueError
        Too few samples, no motion, or no offset within max_offset_s overlaps the two.
    """
    ref_t = np.asarray(ref_t_s, float).ravel()
    rx = np.asarray(ref_x, float).ravel()
    tau = np.asarray(cam_tau_s, float).ravel()
    cx = np.asarray(cam_x, float).ravel()
    if ref_t.size != rx.size or tau.size != cx.size:
        raise ValueError("estimate_motion_offset: times and values must have the same length")
    max_offset_s = _check_positive(max_offset_s, "max_offset_s")

    def interval(t: np.ndarray) -> float:
        t = np.sort(t[np.isfinite(t)])
        d = np.diff(t)
        d = d[d > 0]
        if d.size == 0:
            raise ValueError("estimate_motion_offset: fewer than two distinct time stamps")
        return float(np.median(d))

    dt = min(interval(ref_t), interval(tau)) / _GRID_OVERSAMPLING
    t0a, a, va = _on_grid(ref_t, rx, dt)
    t0b, b, vb = _on_grid(tau, cx, dt)
    ea, eb = float(np.sum(a**2)), float(np.sum(b**2))
    if not (ea > 0 and eb > 0):
        raise ValueError("estimate_motion_offset: no motion in one of the series")
    na, nb = a.size, b.size
    nfft = sp_fft.next_fast_len(na + nb, real=True)
    corr = sp_fft.irfft(sp_fft.rfft(a, nfft) * np.conj(sp_fft.rfft(b, nfft)), nfft)
    corr /= np.sqrt(ea * eb)
    # a[n + k] ~ b[n]  <=>  offset = t0a - t0b + k dt (camera sample n at reference time t0b + n dt + offset)
    base = t0a - t0b
    k_lo = max(int(np.ceil((-max_offset_s - base) / dt)), -(nb - 1))
    k_hi = min(int(np.floor((max_offset_s - base) / dt)), na - 1)
    if k_lo > k_hi:
        raise ValueError("estimate_motion_offset: no offset within max_offset_s overlaps the two series")
    lags = np.arange(k_lo, k_hi + 1)
    c = corr[lags % nfft]
    score = c if signed else np.abs(c)
    i = int(np.argmax(score))
    peak = float(c[i])
    # main lobe: out to the first sign changes on either side of the peak
    same = (c * np.sign(peak)) > 0
    lo = i
    while lo > 0 and same[lo - 1]:
        lo -= 1
    hi = i
    while hi < c.size - 1 and same[hi + 1]:
        hi += 1
    outside = np.ones(c.size, bool)
    outside[lo : hi + 1] = False
    second = float(score[outside].max()) if outside.any() else 0.0
    ratio = max(second, 0.0) / abs(peak) if peak != 0 else 1.0
    ym, y0, yp = (score[max(i - 1, 0)], score[i], score[min(i + 1, c.size - 1)])
    curv = ym - 2.0 * y0 + yp
    frac = float(np.clip(0.5 * (ym - yp) / curv, -0.5, 0.5)) if curv < 0 and 0 < i < c.size - 1 else 0.0
    offset = base + (lags[i] + frac) * dt
    k = int(lags[i])
    # the time both series cover at this lag (valid grid points of both)
    ia = np.arange(max(0, k), min(na, nb + k))
    overlap = float(np.sum(va[ia] & vb[ia - k]) * dt) if ia.size else 0.0
    confidence = float(np.clip(abs(peak), 0.0, 1.0) * np.clip((1.0 - ratio) / _PEAK_RATIO_SPAN, 0.0, 1.0))
    logger.info("motion coarse sync: offset %.4f s, peak %.3f, second/peak %.3f, confidence %.2f, overlap %.1f s",
                offset, peak, ratio, confidence, overlap)
    return MotionOffset(
        offset_s=float(offset),
        peak=peak,
        peak_ratio=float(ratio),
        confidence=confidence,
        grid_s=float(dt),
        overlap_s=overlap,
        lag_curve=_pool_curve(base + lags * dt, c, _LAG_CURVE_POINTS),
    )



# ------------------------------------------------------------- audio and motion together

#: Speed of sound in air at 20 C, m/s: the audio offset of a camera is off by the difference
#: of its and the reference's acoustic paths from the sound, at most their distance / this.
SPEED_OF_SOUND_M_S = 343.0
#: Two estimates disagree when they differ by more than this many stds of their difference
#: (both stds in quadrature): 3 sigma, a chance of 0.3 % for two right estimates.
DISAGREEMENT_SIGMAS = 3.0
#: Timing error of a camera's detections against the true mid-exposure times, as a share of
#: its frame interval. Regressed on the true image velocity, the reference tags' detection
#: errors on simulated campaigns say each camera's detections run early or late by a time that
#: is partly the camera's own for the whole record and partly wanders along it (smoke cam1
#: -49..+94 us in 0.55 s slices, cam2 -19..-118 us at 30 fps; demo cam2 -84..-15 us, cam3
#: -76..-22 us in 2.5 s slices at 59.94 fps): 0.1-0.4 % of a frame interval, far beyond the
#: motion fit's statistical std (3-30 us) and nearly invisible in its residuals (a timing error
#: of a smooth motion looks like an offset, its trend like a drift). The shares used are
#: calibrated on simulated campaigns (docs/sync.md, "Honest stds"). The part constant over
#: the record (an offset error only):
MOTION_TIMING_BIAS_FRACTION = 0.0025
#: ... the part that wanders (the drift's error), and its correlation time, s:
MOTION_TIMING_WANDER_FRACTION = 0.0015
MOTION_TIMING_WANDER_CORRELATION_S = 1.5


def motion_timing_error_s(ref_interval_s: float, cam_interval_s: float) -> tuple[float, float]:
    """The stds of the timing error of a camera's table motion against the reference camera's,
    s: (constant over the record, wandering); each camera's own share of its frame interval
    (MOTION_TIMING_BIAS_FRACTION, MOTION_TIMING_WANDER_FRACTION) in quadrature."""
    pair = float(np.hypot(ref_interval_s, cam_interval_s))
    return MOTION_TIMING_BIAS_FRACTION * pair, MOTION_TIMING_WANDER_FRACTION * pair


#: A tag's timing error against the reference's, written as a position error that runs against
#: its motion (px, each camera's share): over a tag's speed it is a time, long for a slow tag,
#: short for a fast one. On simulated campaigns (the offset each tracked tag's image motion gives
#: alone, against truth) the upper floors' tags, at 90-320 px/s, are within +-12 us, 0.0001-0.0023 px;
#: the table's tags, at 20-50 px/s, run 60-230 us late (0.002-0.0055 px: the lossy video, their
#: lossless renders are within 0.02 ms), which is why they are not used here; docs/sync.md.
STRUCTURE_POSITION_ERROR_PX = 0.0025
#: A tag's own offset is left out of the structure's where it is this many of its stds from the
#: weighted median of the tags' offsets (a track the detector bent).
STRUCTURE_OUTLIER_SIGMAS = 4.0


@dataclass
class StructureOffset:
    """A camera's offset from the image motions of the tracked tags both it and the reference see
    (:func:`structure_offset`): their weighted mean, its std, and each tag's own."""

    offset_s: float
    offset_std_s: float
    tau_mean_s: float  # camera clock, s: where the offset is pinned (the drift's lever arm back to tau = 0)
    tags: dict  # tag id -> {"offset_s", "std_s" (its fit's), "position_std_s" (the video's error), "speed_px_s", "used"}

    def to_json_dict(self) -> dict:
        return {"offset_s": float(self.offset_s), "offset_std_s": float(self.offset_std_s),
                "tags": {str(k): v for k, v in sorted(self.tags.items())}}


def _speed_px_s(tau: np.ndarray, s: np.ndarray) -> tuple[float, float]:
    """The rms image speed of a series (px/s) over its consecutive samples, and the time its offset
    is pinned at (s): the samples' times weighted by the squared speed, the information a time
    shift has in each."""
    dt, ds = np.diff(tau), np.diff(s)
    ok = dt > 0
    if not ok.any():
        return 0.0, float("nan")
    v2 = (ds[ok] / dt[ok]) ** 2
    mid = 0.5 * (tau[1:] + tau[:-1])[ok]
    return float(np.sqrt(np.mean(v2))), float(np.sum(v2 * mid) / np.sum(v2)) if np.sum(v2) > 0 else float("nan")


def structure_offset(ref_series: dict, cam_series: dict, offset_s: float, drift_ppm: float,
                     max_shift_s: float = 0.002, min_samples: int = 50) -> StructureOffset | None:
    """A camera's clock offset from the tracked tags' image motions, the drift fixed.

    The table moves slowly (tens of px/s), and in a lossy video the table's tags run up to a few
    tenths of a millisecond late (a few thousandths of a pixel against the motion over a slow
    speed), a camera's own amount, which is an error of its offset from the table motion. The
    structure's tags move five to ten times faster near resonance, and their timing errors are a
    tenth of the table's (:data:`STRUCTURE_POSITION_ERROR_PX`). Every camera sees each tag's one
    physical motion: per tag seen by both, its image motion
    (:func:`image_motion`) is fitted like the table's (:func:`refine_sync_with_motion`, the drift
    fixed, the offset within ``max_shift_s`` of ``offset_s``), with a std that adds to the fit's the
    position error over each camera's speed of that tag, in quadrature. The tags' offsets are
    weighted by their stds; that position error is taken as common to the tags (it is the video's),
    so the mean's std adds the weighted mean of the tags' position stds to the fits' part, not
    averaged down. A tag more than :data:`STRUCTURE_OUTLIER_SIGMAS` of its std from the weighted
    median is left out.

    ref_series, cam_series: tag id -> (time stamps (own clock, the reference's is the reference
    clock), image displacement px), as :func:`image_motion` gives. Returns None where no tag has
    ``min_samples`` samples in both and a fit. ``tau_mean_s`` is where the offset is pinned (each
    tag's samples weighted by their squared speed): a drift error moves the offset at tau = 0 by
    that lever arm.
    """
    tags: dict = {}
    for tid in sorted(set(ref_series) & set(cam_series)):
        (rt, rs), (ct, cs) = ref_series[tid], cam_series[tid]
        if len(rt) < min_samples or len(ct) < min_samples:
            continue
        try:
            ms = refine_sync_with_motion(rt, rs, ct, cs, offset_s, drift_ppm, max_shift_s=max_shift_s,
                                         fit_drift=False)
        except ValueError:
            continue
        (v_ref, _), (v_cam, pinned) = _speed_px_s(rt, rs), _speed_px_s(ct, cs)
        if not (v_ref > 0 and v_cam > 0 and np.isfinite(ms.shift_std_s)) or abs(ms.shift_s) >= max_shift_s * (1 - 1e-6):
            continue
        pos = float(np.hypot(STRUCTURE_POSITION_ERROR_PX / v_ref, STRUCTURE_POSITION_ERROR_PX / v_cam))
        tags[int(tid)] = {"offset_s": float(ms.offset_s), "std_s": float(ms.shift_std_s), "position_std_s": pos,
                          "speed_px_s": float(np.sqrt(v_ref * v_cam)), "n_samples": int(ms.n_samples), "used": True,
                          "tau_mean_s": pinned}
    if not tags:
        return None
    ids = sorted(tags)
    o = np.array([tags[t]["offset_s"] for t in ids])
    fit_std = np.array([tags[t]["std_s"] for t in ids])
    pos_std = np.array([tags[t]["position_std_s"] for t in ids])
    total = np.hypot(fit_std, pos_std)
    w = 1.0 / total ** 2
    order = np.argsort(o)
    cw = np.cumsum(w[order])
    median = float(o[order][np.searchsorted(cw, 0.5 * cw[-1])])
    used = np.abs(o - median) <= STRUCTURE_OUTLIER_SIGMAS * total
    for t, u in zip(ids, used):
        tags[t]["used"] = bool(u)
    w = np.where(used, w, 0.0)
    mean = float(np.sum(w * o) / np.sum(w))
    std = float(np.sqrt(np.sum(w ** 2 * fit_std ** 2)) / np.sum(w) + np.sum(w * pos_std) / np.sum(w))
    tau_mean = float(np.sum(w * np.array([tags[t].pop("tau_mean_s") for t in ids])) / np.sum(w))
    return StructureOffset(mean, std, tau_mean, tags)


def acoustic_path_bound_s(camera_distance_mm: float) -> float:
    """The largest audio offset error from the acoustic paths, s: two microphones ``camera_distance_mm``
    apart hear any sound at most that distance / the speed of sound apart (triangle inequality)."""
    return float(camera_distance_mm) * 1e-3 / SPEED_OF_SOUND_M_S


@dataclass
class DriftChoice:
    """Result of `choose_drift`: the drift used and how it compares between audio and motion.

    Attributes
    ----------
    drift_ppm, drift_std_ppm : float
        The drift used and its std, ppm.
    source : str
        "audio+motion" (inverse-variance mean of both), "audio" or "motion".
    difference_ppm : float
        Motion minus audio drift, ppm (NaN where one is missing).
    sigmas : float
        |difference| / std of the difference (NaN where unknown).
    agree : bool or None
        Whether the two agree within DISAGREEMENT_SIGMAS (None where not both are known).
    reason : str
        Why this drift, in a sentence.
    """

    drift_ppm: float
    drift_std_ppm: float
    source: str
    difference_ppm: float = float("nan")
    sigmas: float = float("nan")
    agree: bool | None = None
    reason: str = ""


def choose_drift(audio_ppm: float | None, audio_std_ppm: float | None, motion_ppm: float,
                 motion_std_ppm: float, max_motion_std_ppm: float) -> DriftChoice:
    """The clock drift of a camera from its audio and its table motion.

    Both measure the same clock rate (the acoustic path adds a constant delay, not a rate), so
    where both are known and agree, their inverse-variance mean is used. Where they disagree
    beyond DISAGREEMENT_SIGMAS, one of them is wrong: the audio's is used (a direct comparison of
    two clocks over the whole record, while the motion's leans on the timing of every detection)
    and ``agree`` is False for the warnings. Without an audio std (fewer than 3 windows) the
    motion's is used when its std is at most ``max_motion_std_ppm``, else the audio's.
    Without audio: the motion's.
    """
    m_ok = np.isfinite(motion_ppm) and np.isfinite(motion_std_ppm) and motion_std_ppm > 0
    if audio_ppm is None or not np.isfinite(audio_ppm):
        return DriftChoice(float(motion_ppm), float(motion_std_ppm), "motion",
                           reason="no audio drift: the table motion's")
    a_std = float(audio_std_ppm) if audio_std_ppm is not None and np.isfinite(audio_std_ppm) else float("nan")
    if not m_ok:
        return DriftChoice(float(audio_ppm), a_std, "audio", reason="the table motion gives no drift: the audio's")
    diff = float(motion_ppm - audio_ppm)
    if not (np.isfinite(a_std) and a_std > 0):
        if motion_std_ppm <= max_motion_std_ppm:
            return DriftChoice(float(motion_ppm), float(motion_std_ppm), "motion", diff,
                               reason=f"audio drift without a std (fewer than 3 windows): the table motion's "
                                      f"(+-{motion_std_ppm:.2f} ppm <= {max_motion_std_ppm:g})")
        return DriftChoice(float(audio_ppm), a_std, "audio", diff,
                           reason=f"audio drift without a std, the table motion's too uncertain "
                                  f"(+-{motion_std_ppm:.2f} ppm > {max_motion_std_ppm:g}): the audio's")
    std_diff = float(np.hypot(a_std, motion_std_ppm))
    sig = abs(diff) / std_diff
    if sig > DISAGREEMENT_SIGMAS:
        return DriftChoice(float(audio_ppm), a_std, "audio", diff, sig, False,
                           reason=f"audio {audio_ppm:.2f} +- {a_std:.2f} ppm and table motion {motion_ppm:.2f} +- "
                                  f"{motion_std_ppm:.2f} ppm disagree ({sig:.1f} sigma > {DISAGREEMENT_SIGMAS:g}): "
                                  "the audio's")
    wa, wm = 1.0 / a_std**2, 1.0 / motion_std_ppm**2
    return DriftChoice(float((wa * audio_ppm + wm * motion_ppm) / (wa + wm)), float(1.0 / np.sqrt(wa + wm)),
                       "audio+motion", diff, sig, True,
                       reason=f"audio and table motion agree ({sig:.1f} sigma): their inverse-variance mean")
