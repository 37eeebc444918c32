"""Output-only modal identification from level displacements: FDD, SOBI, SSI-cov, MAC.

Input everywhere is a uniformly sampled, gap-free displacement record
``y_mm`` of shape (N, L) (N samples, L levels) at ``fs_hz``. The pipeline
runs this on the smoothed record (gaps filled by the RTS smoother) and reports
the filled fraction itself; NaN is refused here with a ``ValueError`` that says
how many samples are missing, so an identification never runs silently on holes.

Three methods, one result type (:class:`ModalResult`):

- :func:`fdd` - frequency domain decomposition (Brincker et al., 2001): Welch
  cross-spectral density matrix, SVD per frequency line, automatic peak picking
  of the first singular value by prominence, frequency refined below the bin
  width (zero-padded spectrum + parabolic interpolation of the log peak), damping
  and a second frequency estimate from the enhanced FDD (SDOF bell -> inverse
  FFT -> zero crossings and logarithmic decrement), shapes from the first
  singular vectors.
- :func:`sobi` - second-order blind identification (Belouchrani et al., 1997):
  whitening, joint approximate diagonalisation of lagged covariance matrices by
  Jacobi rotations (Cardoso & Souloumiac, 1996), one source per mode; frequency
  from the refined spectral peak of each source, damping from the log decrement
  of its autocorrelation; shapes from the mixing-matrix columns.
- :func:`ssi_cov` - covariance-driven stochastic subspace identification (Van
  Overschee & De Moor): block Toeplitz of output covariances, SVD, model orders
  2..2*n_max, stabilisation diagram, automatic selection of stable poles by
  clustering.

:func:`identify` runs the chosen methods on a record; :func:`compare_with_truth`
and :func:`modal_assurance_table` compare results with the simulator's truth or
with each other (paper Table 1 layout). The library never imports prefect or dvc.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import signal, stats
from scipy.optimize import linear_sum_assignment

from .blas import one_blas_thread

logger = logging.getLogger(__name__)

METHODS = ("fdd", "sobi", "ssi")

__all__ = [
    "METHODS",
    "ModalResult",
    "StabilisationDiagram",
    "assess_modes",
    "check_record",
    "compare_with_truth",
    "fdd",
    "identified_modes",
    "identify",
    "mac",
    "modal_assurance_table",
    "normalise_shapes",
    "not_identified_modes",
    "sobi",
    "ssi_cov",
]


# ----------------------------------------------------------------------------
# Result types
# ----------------------------------------------------------------------------


@dataclass
class ModalResult:
    """Modal parameters identified by one method.

    Attributes
    ----------
    method : str
        ``"fdd"``, ``"sobi"`` or ``"ssi"``.
    frequencies_hz : numpy.ndarray
        (n_modes,) natural frequencies in Hz, ascending.
    damping_ratios : numpy.ndarray
        (n_modes,) damping ratios (fraction of critical, 0.02 = 2 %); NaN where the
        method could not estimate one.
    mode_shapes : numpy.ndarray
        (n_modes, L) real mode shapes, one row per mode, one column per level in
        ``levels``; each row scaled so that its largest absolute entry is +1.
    levels : list of int
        The L levels the shapes cover, in column order (e.g. ``[1, 2, 3]``).
    extra : dict
        Method-specific diagnostics for plots and provenance (spectra,
        stabilisation diagram, settings). Arrays are numpy arrays.
    identified : numpy.ndarray or None
        (n_modes,) bool: whether the record shows the mode (:func:`assess_modes`);
        None until assessed.
    reasons : list of str or None
        Per mode, why it is not identified (None for an identified mode).
    frequency_std_hz : numpy.ndarray or None
        (n_modes,) standard deviation of each frequency (Hz), from :func:`assess_modes`.
    """

    method: str
    frequencies_hz: np.ndarray
    damping_ratios: np.ndarray
    mode_shapes: np.ndarray
    levels: list[int]
    extra: dict[str, Any] = field(default_factory=dict)
    identified: np.ndarray | None = None
    reasons: list[str | None] | None = None
    frequency_std_hz: np.ndarray | None = None

    @property
    def n_modes(self) -> int:
        """Number of identified modes."""
        return int(len(self.frequencies_hz))

    def to_json_dict(self, include_extra: bool = False) -> dict[str, Any]:
        """The modal.json entry for this method (campaign-format contract).

        Parameters
        ----------
        include_extra : bool
            Also include ``extra`` (converted to JSON types) under ``"extra"``.

        Returns
        -------
        dict
            ``{"frequencies_hz": [...], "damping_ratios": [...],
            "mode_shapes": [[...per level...], ...], "levels": [...]}``; NaN
            damping is written as ``None`` (JSON null). An assessed result
            (:func:`assess_modes`) adds per mode ``identified`` (bool),
            ``reason`` (why not identified, null when identified) and
            ``frequency_std_hz``.
        """
        out: dict[str, Any] = {
            "frequencies_hz": [float(f) for f in self.frequencies_hz],
            "damping_ratios": [None if not np.isfinite(z) else float(z) for z in self.damping_ratios],
            "mode_shapes": [[float(v) for v in row] for row in np.asarray(self.mode_shapes)],
            "levels": [int(lv) for lv in self.levels],
        }
        if self.identified is not None:
            out["identified"] = [bool(v) for v in self.identified]
            out["reason"] = list(self.reasons) if self.reasons is not None else [None] * self.n_modes
        if self.frequency_std_hz is not None:
            out["frequency_std_hz"] = [None if not np.isfinite(v) else float(v) for v in self.frequency_std_hz]
        if include_extra:
            out["extra"] = _jsonable(self.extra)
        return out


@dataclass
class StabilisationDiagram:
    """All physical poles of SSI over model orders, with their stability labels.

    Attributes
    ----------
    orders : numpy.ndarray
        (P,) model order of each pole.
    frequencies_hz : numpy.ndarray
        (P,) pole frequency in Hz (undamped natural frequency).
    damping_ratios : numpy.ndarray
        (P,) pole damping ratio.
    mode_shapes : numpy.ndarray
        (P, L) normalised real shapes.
    stable : numpy.ndarray
        (P,) bool: stable in frequency, damping and MAC w.r.t. the previous order.
    stable_frequency : numpy.ndarray
        (P,) bool: stable in frequency only.
    cluster : numpy.ndarray
        (P,) int: index of the selected mode this pole supports, -1 if none.
    """

    orders: np.ndarray
    frequencies_hz: np.ndarray
    damping_ratios: np.ndarray
    mode_shapes: np.ndarray
    stable: np.ndarray
    stable_frequency: np.ndarray
    cluster: np.ndarray

    def to_json_dict(self) -> dict[str, list]:
        """Columns as JSON lists (for the report's stabilisation plot)."""
        return {
            "orders": self.orders.astype(int).tolist(),
            "frequencies_hz": self.frequencies_hz.tolist(),
            "damping_ratios": self.damping_ratios.tolist(),
            "stable": self.stable.astype(bool).tolist(),
            "stable_frequency": self.stable_frequency.astype(bool).tolist(),
            "cluster": self.cluster.astype(int).tolist(),
        }


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, StabilisationDiagram):
        return obj.to_json_dict()
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


# ----------------------------------------------------------------------------
# Shared helpers
# ----------------------------------------------------------------------------


def check_record(y_mm: np.ndarray, fs_hz: float) -> np.ndarray:
    """Validate a displacement record and return it as a float (N, L) array.

    Parameters
    ----------
    y_mm : array_like
        (N, L) displacements in mm (or (N,) for one level).
    fs_hz : float
        Sampling rate in Hz.

    Returns
    -------
    numpy.ndarray
        (N, L) float64 copy.

    Raises
    ------
    ValueError
        On NaN/inf samples (the message gives the count), a non-positive
        sampling rate or a record too short to identify anything.
    """
    y = np.asarray(y_mm, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2:
        raise ValueError(f"y_mm must be (N, L), got shape {y.shape}")
    n_nan = int(np.count_nonzero(~np.isfinite(y)))
    if n_nan:
        per_level = np.count_nonzero(~np.isfinite(y), axis=0).tolist()
        raise ValueError(
            f"y_mm has {n_nan} NaN/inf samples of {y.size} (per level {per_level}); "
            "identification needs a gap-free record: run it on the smoothed (filled) record"
        )
    if not np.isfinite(fs_hz) or fs_hz <= 0:
        raise ValueError(f"fs_hz must be a positive number, got {fs_hz!r}")
    if y.shape[0] < 32:
        raise ValueError(f"record too short for identification: {y.shape[0]} samples (need >= 32)")
    return y.copy()


def normalise_shapes(phi: np.ndarray) -> np.ndarray:
    """Real-normalise (possibly complex) mode shapes, largest |entry| = +1.

    A complex shape is rotated by the phase that maximises the norm of its real
    part (the principal direction of its entries in the complex plane), then the
    real part is kept and scaled so that its entry of largest magnitude is +1.

    Parameters
    ----------
    phi : array_like
        (n_modes, L) or (L,) shapes, real or complex.

    Returns
    -------
    numpy.ndarray
        Real array of the same shape.
    """
    arr = np.atleast_2d(np.asarray(phi))
    out = np.empty(arr.shape, dtype=float)
    for i, row in enumerate(arr):
        row = np.asarray(row, dtype=complex)
        # angle maximising ||Re(exp(-i theta) row)||^2: half the angle of sum(row^2)
        theta = 0.5 * np.angle(np.sum(row * row))
        real = np.real(row * np.exp(-1j * theta))
        k = int(np.argmax(np.abs(real)))
        scale = real[k] if real[k] != 0 else 1.0
        out[i] = real / scale
    return out if np.ndim(phi) > 1 else out[0]


def mac(phi_a: np.ndarray, phi_b: np.ndarray) -> np.ndarray:
    """Modal assurance criterion between two sets of shapes.

    ``MAC_ij = |a_i^H b_j|^2 / ((a_i^H a_i) (b_j^H b_j))``.

    Parameters
    ----------
    phi_a : array_like
        (n_a, L) or (L,) shapes (real or complex), one per row.
    phi_b : array_like
        (n_b, L) or (L,) shapes.

    Returns
    -------
    numpy.ndarray
        (n_a, n_b) MAC values in [0, 1].
    """
    a = np.atleast_2d(np.asarray(phi_a))
    b = np.atleast_2d(np.asarray(phi_b))
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"shapes cover different numbers of levels: {a.shape[1]} vs {b.shape[1]}")
    num = np.abs(np.conj(a) @ b.T) ** 2
    den = np.real(np.sum(np.conj(a) * a, axis=1))[:, None] * np.real(np.sum(np.conj(b) * b, axis=1))[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(den > 0, num / den, 0.0)
    return np.clip(out, 0.0, 1.0)


def _default_f_range(fs_hz: float, n_samples: int, f_range_hz: Sequence[float] | None) -> tuple[float, float]:
    if f_range_hz is not None:
        f_lo, f_hi = float(f_range_hz[0]), float(f_range_hz[1])
        if not 0 <= f_lo < f_hi:
            raise ValueError(f"f_range_hz must be (f_min, f_max) with 0 <= f_min < f_max, got {f_range_hz}")
        return f_lo, min(f_hi, 0.5 * fs_hz)
    # below two cycles in the record nothing can be identified; stay off Nyquist
    return 2.0 * fs_hz / n_samples, 0.45 * fs_hz


def _parabolic_peak(y: np.ndarray, k: int) -> tuple[float, float]:
    """Sub-bin offset and height of a peak at index k by a parabola through k-1, k, k+1."""
    if k <= 0 or k >= len(y) - 1:
        return 0.0, float(y[k])
    a, b, c = y[k - 1], y[k], y[k + 1]
    den = a - 2 * b + c
    if den >= 0:
        return 0.0, float(b)
    delta = 0.5 * (a - c) / den
    return float(delta), float(b - 0.25 * (a - c) * delta)


def _refined_spectral_peak(f_hz: np.ndarray, power: np.ndarray, k: int) -> float:
    """Frequency of a spectral peak refined by a parabola on the log power."""
    logp = np.log(np.maximum(power, np.finfo(float).tiny))
    delta, _ = _parabolic_peak(logp, k)
    return float(f_hz[k] + delta * (f_hz[1] - f_hz[0]))


def _sdof_from_correlation(r: np.ndarray, dt_s: float, r_hi: float = 0.9, r_lo: float = 0.1) -> tuple[float, float]:
    """Frequency and damping of a single-mode correlation function.

    Parameters
    ----------
    r : numpy.ndarray
        (K,) correlation function of one mode, lag 0 first (any scale).
    dt_s : float
        Lag step in s.
    r_hi, r_lo : float
        Only extrema whose normalised magnitude lies in [r_lo, r_hi] are used
        (skips the distorted first lobe and the noisy tail), as in EFDD.

    Returns
    -------
    f_hz : float
        Undamped natural frequency from the zero-crossing period and the decay
        (NaN if fewer than 2 usable crossings).
    zeta : float
        Damping ratio from the logarithmic decrement of the extrema envelope
        (NaN if fewer than 2 usable extrema).
    """
    r = np.asarray(r, dtype=float)
    if r.size < 4 or r[0] == 0:
        return float("nan"), float("nan")
    rn = r / r[0]
    # stop at the first point where the envelope drops below r_lo for good
    ext = signal.argrelextrema(np.abs(rn), np.greater)[0]
    ext = ext[(np.abs(rn[ext]) <= r_hi)]
    # keep the contiguous run of extrema above r_lo
    keep = []
    for e in ext:
        if np.abs(rn[e]) < r_lo:
            break
        keep.append(e)
    ext = np.asarray(keep, dtype=int)
    zeta = float("nan")
    sigma_1_s = float("nan")
    if ext.size >= 2:
        # refine the extrema positions and heights with parabolas on |r|
        t_ext, a_ext = [], []
        for e in ext:
            d, h = _parabolic_peak(np.abs(rn), int(e))
            t_ext.append((e + d) * dt_s)
            a_ext.append(h)
        t_ext = np.asarray(t_ext)
        lna = np.log(np.asarray(a_ext))
        slope = np.polyfit(t_ext, lna, 1)[0]
        sigma_1_s = -slope
    # zero crossings (linear interpolation) up to the last usable extremum
    last = ext[-1] + 1 if ext.size else len(rn)
    s = np.sign(rn[:last])
    idx = np.nonzero(s[:-1] * s[1:] < 0)[0]
    f_hz = float("nan")
    if idx.size >= 2:
        tz = (idx + rn[idx] / (rn[idx] - rn[idx + 1])) * dt_s
        half_period_s = np.polyfit(np.arange(idx.size), tz, 1)[0]
        fd_hz = 0.5 / half_period_s
        if np.isfinite(sigma_1_s) and sigma_1_s > 0:
            wd = 2 * np.pi * fd_hz
            wn = np.hypot(wd, sigma_1_s)
            zeta = float(sigma_1_s / wn)
            f_hz = float(wn / (2 * np.pi))
        else:
            f_hz = float(fd_hz)
    elif np.isfinite(sigma_1_s) and ext.size >= 2:
        fd_hz = 1.0 / (2 * np.mean(np.diff(t_ext)))
        wn = np.hypot(2 * np.pi * fd_hz, sigma_1_s)
        zeta = float(sigma_1_s / wn)
        f_hz = float(wn / (2 * np.pi))
    return f_hz, zeta


# ----------------------------------------------------------------------------
# FDD
# ----------------------------------------------------------------------------


def default_segment_samples(n_samples: int, fs_hz: float) -> int:
    """Welch segment length chosen from the record length.

    Short records (< 16 s, e.g. a free vibration) use one segment covering the
    whole record (the best resolution; the rectangular window keeps the start
    of the decay, where the high modes live). Longer records are cut into
    segments of about T / n with n = floor(T / 8 s) (at most 16), giving
    2n - 1 averages at 50 % overlap and segments of at least 8 s.

    Parameters
    ----------
    n_samples : int
        Record length N.
    fs_hz : float
        Sampling rate in Hz.

    Returns
    -------
    int
        Segment length in samples.
    """
    duration_s = n_samples / fs_hz
    if duration_s < 16.0:
        return int(n_samples)
    n_avg = int(min(16, np.floor(duration_s / 8.0)))
    return int(n_samples // n_avg)


def fdd(
    y_mm: np.ndarray,
    fs_hz: float,
    n_modes: int = 3,
    levels: Sequence[int] | None = None,
    f_range_hz: Sequence[float] | None = None,
    segment_s: float | None = None,
    window: str = "auto",
    zero_pad: int = 8,
    bell_mac: float = 0.8,
    frequency_estimate: str = "efdd",
) -> ModalResult:
    """Frequency domain decomposition with sub-bin frequency refinement.

    The resolution trap: a plain peak pick reads the frequency off the Welch
    grid, whose spacing is ``fs / nperseg`` = 1 / T_segment (0.2 Hz, 3.6 % of
    5.6 Hz, on a 5 s free vibration). Here the CSD is evaluated on a grid
    ``zero_pad`` times finer (zero-padded FFT, which is the exact spectrum of the
    windowed segment between the bins, not a smoothing) and the log peak is
    refined by a parabola through its three neighbouring lines. The enhanced FDD
    (EFDD) estimate from the SDOF bell is computed as well and kept in
    ``extra["frequencies_efdd_hz"]``; its damping is the reported damping.

    Parameters
    ----------
    y_mm : array_like
        (N, L) displacements in mm, uniformly sampled, no NaN.
    fs_hz : float
        Sampling rate in Hz.
    n_modes : int
        Number of peaks to pick (the n_modes most prominent in ``f_range_hz``).
    levels : sequence of int, optional
        Level labels of the L columns (default 1..L).
    f_range_hz : (float, float), optional
        Search band (default: 2 cycles per record .. 0.45 fs).
    segment_s : float, optional
        Welch segment length in s (default from :func:`default_segment_samples`).
    window : str
        ``"auto"`` (rectangular for a single segment, Hann otherwise) or any
        scipy window name.
    zero_pad : int
        FFT length = next power of two >= zero_pad * nperseg.
    bell_mac : float
        EFDD: lines around the peak whose first singular vector has MAC >= this
        with the peak's vector form the SDOF bell.
    frequency_estimate : {"efdd", "peak"}
        Which estimate becomes ``frequencies_hz`` (both stay in extra). With
        ``"efdd"`` the parabolic peak is used where the EFDD fit fails or lands
        more than half a native bin away from it.

    Returns
    -------
    ModalResult
        ``extra`` holds ``frequency_grid_hz`` (F,), ``singular_values`` (F, L),
        ``frequencies_peak_hz``, ``frequencies_efdd_hz``, ``frequencies_bin_hz``
        (the plain grid pick, for reference), ``nperseg``, ``nfft``, ``window``.
    """
    y = check_record(y_mm, fs_hz)
    n, n_levels = y.shape
    levels = list(levels) if levels is not None else list(range(1, n_levels + 1))
    f_lo, f_hi = _default_f_range(fs_hz, n, f_range_hz)
    nperseg = int(round(segment_s * fs_hz)) if segment_s else default_segment_samples(n, fs_hz)
    nperseg = int(min(max(nperseg, 16), n))
    win = window
    if window == "auto":
        win = "boxcar" if nperseg >= n else "hann"
    nfft = int(2 ** np.ceil(np.log2(max(zero_pad, 1) * nperseg)))
    yc = y - y.mean(axis=0)
    # G[a, b, f] = CSD of channel a with channel b
    f_grid, g = signal.csd(
        yc.T[:, None, :], yc.T[None, :, :], fs=fs_hz, window=win, nperseg=nperseg,
        noverlap=nperseg // 2, nfft=nfft, detrend="constant", scaling="density", axis=-1,
    )
    g = np.moveaxis(g, -1, 0)  # (F, L, L)
    g = 0.5 * (g + np.conj(np.swapaxes(g, 1, 2)))  # exact Hermitian symmetry
    u, s, _ = np.linalg.svd(g)
    s1 = s[:, 0]
    band = np.nonzero((f_grid >= f_lo) & (f_grid <= f_hi))[0]
    if band.size < 3:
        raise ValueError(f"f_range_hz {f_lo:.3g}..{f_hi:.3g} Hz holds fewer than 3 spectral lines")
    df_hz = f_grid[1] - f_grid[0]
    bin_hz = fs_hz / nperseg
    log_s1 = np.log10(np.maximum(s1, np.finfo(float).tiny))
    # peaks at least 2 native bins apart, ranked by prominence of the log spectrum
    distance = max(1, int(round(2 * bin_hz / df_hz)))
    pk_all, props = signal.find_peaks(log_s1[band], distance=distance, prominence=0.0)
    pk_all = band[pk_all]
    single_segment = nperseg >= n
    shape_nperseg = nperseg
    f_hann = u_hann = None
    if single_segment:
        # One segment makes G rank one: its singular vector is the record's spectrum, in
        # which a dominant mode's 1/f tail (the abrupt start of a free decay, not a window
        # effect) swamps a weak mode: mode 1 at 50x mode 3 hides mode 3's peak and gives
        # its shape MAC ~ 0. Peaks are therefore found, and shapes read, on a Hann Welch
        # CSD of quarter-record segments (leakage falling as 1/f^3, 7 averages); each
        # frequency is then refined on the fine single-segment spectrum where that has
        # its own peak within one Hann bin, else on the Hann spectrum.
        shape_nperseg = max(16, n // 4)
        f_hann, g_hann = signal.csd(
            yc.T[:, None, :], yc.T[None, :, :], fs=fs_hz, window="hann", nperseg=shape_nperseg,
            noverlap=shape_nperseg // 2, nfft=int(2 ** np.ceil(np.log2(max(zero_pad, 1) * shape_nperseg))),
            detrend="constant", scaling="density", axis=-1,
        )
        g_hann = np.moveaxis(g_hann, -1, 0)
        u_hann, s_hann, _ = np.linalg.svd(0.5 * (g_hann + np.conj(np.swapaxes(g_hann, 1, 2))))
        s1_hann = s_hann[:, 0]
        band_h = np.nonzero((f_hann >= f_lo) & (f_hann <= f_hi))[0]
        hann_bin_hz = fs_hz / shape_nperseg
        log_h = np.log10(np.maximum(s1_hann, np.finfo(float).tiny))
        dist_h = max(1, int(round(2 * hann_bin_hz / (f_hann[1] - f_hann[0]))))
        pk_h, props_h = signal.find_peaks(log_h[band_h], distance=dist_h, prominence=0.0)
        pk_h = band_h[pk_h]
        order_h = np.argsort(props_h["prominences"])[::-1][:n_modes]
        peaks_h = np.sort(pk_h[order_h])
        f_coarse = np.array([_refined_spectral_peak(f_hann, s1_hann, int(k)) for k in peaks_h])
        peaks = []
        fine_ok = []
        for fc in f_coarse:
            near = pk_all[np.abs(f_grid[pk_all] - fc) <= hann_bin_hz]
            if near.size:
                peaks.append(int(near[np.argmax(s1[near])]))
                fine_ok.append(True)
            else:
                peaks.append(int(np.argmin(np.abs(f_grid - fc))))
                fine_ok.append(False)
        peaks = np.asarray(peaks, dtype=int)
        fine_ok = np.asarray(fine_ok, dtype=bool)
        f_peak = np.where(fine_ok, [_refined_spectral_peak(f_grid, s1, int(k)) for k in peaks], f_coarse) \
            if peaks.size else np.zeros(0)
    else:
        order = np.argsort(props["prominences"])[::-1][:n_modes]
        peaks = np.sort(pk_all[order])
        fine_ok = np.ones(peaks.size, dtype=bool)
        f_peak = np.array([_refined_spectral_peak(f_grid, s1, int(k)) for k in peaks])
    if peaks.size < n_modes:
        logger.warning("fdd: found %d peaks in %.3g..%.3g Hz, %d requested", peaks.size, f_lo, f_hi, n_modes)
    # EFDD on each bell
    f_efdd = np.full(peaks.size, np.nan)
    z_efdd = np.full(peaks.size, np.nan)
    shapes = np.empty((peaks.size, n_levels), dtype=complex)
    shapes_single = np.empty((peaks.size, n_levels), dtype=complex)
    win_corr = _window_autocorrelation(win, nperseg, nfft) if nperseg < n else None
    for i, k in enumerate(peaks):
        phi = u[k, :, 0]
        shapes_single[i] = phi
        shapes[i] = u_hann[int(np.argmin(np.abs(f_hann - f_peak[i]))), :, 0] if single_segment else phi
        if not fine_ok[i]:
            continue  # no bell of its own on the fine spectrum: frequency from the Hann peak
        m = mac(u[:, :, 0], phi)[:, 0]
        lo = k
        while lo > 0 and m[lo - 1] >= bell_mac and s1[lo - 1] <= s1[lo] * 1.5:
            lo -= 1
        hi = k
        while hi < len(s1) - 1 and m[hi + 1] >= bell_mac and s1[hi + 1] <= s1[hi] * 1.5:
            hi += 1
        bell = np.zeros_like(s1)
        bell[lo : hi + 1] = s1[lo : hi + 1]
        r = np.fft.irfft(bell, n=nfft)[: nperseg]
        if win_corr is not None:
            r = r / np.maximum(win_corr[: r.size], 1e-3)
        f_efdd[i], z_efdd[i] = _sdof_from_correlation(r, 1.0 / fs_hz)
    if frequency_estimate == "efdd":
        # trust the EFDD estimate only where it stays within half a native bin of the peak
        ok = np.isfinite(f_efdd) & (np.abs(f_efdd - f_peak) <= 0.5 * bin_hz)
        freqs = np.where(ok, f_efdd, f_peak)
    elif frequency_estimate == "peak":
        freqs = f_peak
    else:
        raise ValueError(f"frequency_estimate must be 'peak' or 'efdd', got {frequency_estimate!r}")
    logger.info(
        "fdd: nperseg=%d (%.2f s, bin %.3f Hz), nfft=%d, window=%s, peaks %s Hz",
        nperseg, nperseg / fs_hz, bin_hz, nfft, win, np.round(freqs, 3).tolist(),
    )
    bin_pick = np.round(f_grid[peaks] / bin_hz) * bin_hz
    return ModalResult(
        method="fdd",
        frequencies_hz=np.asarray(freqs, dtype=float),
        damping_ratios=z_efdd,
        mode_shapes=normalise_shapes(shapes).reshape(peaks.size, n_levels),
        levels=levels,
        extra={
            "frequency_grid_hz": f_grid,
            "singular_values": s,
            "peak_indices": peaks,
            "frequencies_peak_hz": f_peak,
            "frequencies_efdd_hz": f_efdd,
            "frequencies_bin_hz": bin_pick,
            "nperseg": nperseg,
            "nfft": nfft,
            "window": win,
            "f_range_hz": (f_lo, f_hi),
            "shape_nperseg": shape_nperseg,
            "fine_peak_found": fine_ok,
            "mode_shapes_single_segment": normalise_shapes(shapes_single).reshape(peaks.size, n_levels),
        },
    )


def _window_autocorrelation(window: str, nperseg: int, nfft: int) -> np.ndarray:
    """Normalised autocorrelation of the Welch window, (nperseg,) lag 0 = 1.

    The inverse FFT of a Welch spectrum is the true correlation multiplied by
    this taper; dividing it out removes the extra apparent damping.
    """
    w = signal.get_window(window, nperseg)
    wf = np.fft.rfft(w, n=nfft)
    rw = np.fft.irfft(np.abs(wf) ** 2, n=nfft)[:nperseg]
    return rw / rw[0]


# ----------------------------------------------------------------------------
# SOBI
# ----------------------------------------------------------------------------


def _joint_diagonalise(mats: np.ndarray, tol: float = 1e-10, max_sweeps: int = 200) -> np.ndarray:
    """Joint approximate diagonalisation of real symmetric matrices (Jacobi).

    Cardoso & Souloumiac (1996): sweeps of Givens rotations, each pair (p, q)
    rotated by the closed-form angle that maximises the sum of squared
    diagonal entries over all matrices.

    Parameters
    ----------
    mats : numpy.ndarray
        (K, n, n) symmetric matrices.
    tol : float
        Stop when every rotation's |sin| is below tol.
    max_sweeps : int
        Safety limit on the number of sweeps.

    Returns
    -------
    numpy.ndarray
        (n, n) orthogonal V such that V.T @ mats[k] @ V is nearly diagonal.
    """
    m = np.array(mats, dtype=float)
    n = m.shape[1]
    v = np.eye(n)
    for sweep in range(max_sweeps):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                g = np.vstack([m[:, p, p] - m[:, q, q], m[:, p, q] + m[:, q, p]])  # (2, K)
                gg = g @ g.T
                ton = gg[0, 0] - gg[1, 1]
                toff = gg[0, 1] + gg[1, 0]
                theta = 0.5 * np.arctan2(toff, ton + np.hypot(ton, toff))
                c, s = np.cos(theta), np.sin(theta)
                if abs(s) > tol:
                    rotated = True
                    rot = np.array([[c, -s], [s, c]])
                    pq = [p, q]
                    v[:, pq] = v[:, pq] @ rot
                    m[:, pq, :] = np.einsum("ji,kjl->kil", rot, m[:, pq, :])
                    m[:, :, pq] = m[:, :, pq] @ rot
        if not rotated:
            logger.debug("joint diagonalisation converged after %d sweeps", sweep + 1)
            break
    else:
        logger.warning("joint diagonalisation stopped after %d sweeps without converging", max_sweeps)
    return v


def sobi(
    y_mm: np.ndarray,
    fs_hz: float,
    n_modes: int = 3,
    levels: Sequence[int] | None = None,
    f_range_hz: Sequence[float] | None = None,
    lags: Iterable[int] | None = None,
    zero_pad: int = 8,
) -> ModalResult:
    """Second-order blind identification of modes.

    The record is centred and whitened with the n_src = min(n_modes, L) leading
    principal components (with n_src < L the mean of the discarded eigenvalues
    is taken as the noise variance and removed). The symmetrised lagged
    covariances of the whitened data are jointly diagonalised; each resulting
    source is one modal coordinate, each column of the mixing matrix one mode
    shape.

    Parameters
    ----------
    y_mm : array_like
        (N, L) displacements in mm, uniformly sampled, no NaN.
    fs_hz : float
        Sampling rate in Hz.
    n_modes : int
        Number of modes (sources) sought; at most L.
    levels : sequence of int, optional
        Level labels of the L columns (default 1..L).
    f_range_hz : (float, float), optional
        Band the sources' frequencies must fall in (sources outside are dropped
        with a warning).
    lags : iterable of int, optional
        Covariance lags in samples (default 1..K, K covering one period of the
        lowest frequency in range and at most N/4).
    zero_pad : int
        Zero padding of each source's periodogram for the peak refinement.

    Returns
    -------
    ModalResult
        ``extra`` holds ``lags`` and ``mixing_matrix`` (L, n_src).
    """
    y = check_record(y_mm, fs_hz)
    n, n_levels = y.shape
    levels = list(levels) if levels is not None else list(range(1, n_levels + 1))
    f_lo, f_hi = _default_f_range(fs_hz, n, f_range_hz)
    n_src = int(min(n_modes, n_levels))
    if n_modes > n_levels:
        logger.warning("sobi: %d modes requested but only %d levels: identifying %d", n_modes, n_levels, n_src)
    yc = y - y.mean(axis=0)
    r0 = yc.T @ yc / n
    evals, evecs = np.linalg.eigh(r0)
    evals, evecs = evals[::-1], evecs[:, ::-1]
    noise_var = float(np.mean(evals[n_src:])) if n_src < n_levels else 0.0
    lam = np.maximum(evals[:n_src] - noise_var, evals[0] * 1e-12)
    w = (evecs[:, :n_src] / np.sqrt(lam)).T  # (n_src, L) whitening
    w_inv = evecs[:, :n_src] * np.sqrt(lam)  # (L, n_src)
    z = yc @ w.T  # (N, n_src)
    if lags is None:
        k_max = int(np.ceil(fs_hz / max(f_lo, fs_hz / n)))
        k_max = int(min(max(k_max, 10), n // 4))
        lag_arr = np.arange(1, k_max + 1)
    else:
        lag_arr = np.asarray(list(lags), dtype=int)
    covs = np.empty((lag_arr.size, n_src, n_src))
    for i, tau in enumerate(lag_arr):
        c = z[tau:].T @ z[:-tau] / (n - tau)
        covs[i] = 0.5 * (c + c.T)
    v = _joint_diagonalise(covs)
    sources = z @ v  # (N, n_src)
    mixing = w_inv @ v  # (L, n_src)
    nfft = int(2 ** np.ceil(np.log2(zero_pad * n)))
    f_grid = np.fft.rfftfreq(nfft, 1.0 / fs_hz)
    freqs = np.full(n_src, np.nan)
    zetas = np.full(n_src, np.nan)
    f_corr = np.full(n_src, np.nan)
    for j in range(n_src):
        s = sources[:, j] - sources[:, j].mean()
        p = np.abs(np.fft.rfft(s, n=nfft)) ** 2
        inband = np.nonzero((f_grid >= f_lo) & (f_grid <= f_hi))[0]
        k = int(inband[np.argmax(p[inband])])
        freqs[j] = _refined_spectral_peak(f_grid, p, k)
        # biased autocorrelation (sum over the overlap): a free decay's envelope
        # is exp(-sigma tau) without the 1/(N - tau) distortion
        r = np.fft.irfft(np.abs(np.fft.rfft(s, n=2 * nfft)) ** 2)[:n]
        f_corr[j], zetas[j] = _sdof_from_correlation(r, 1.0 / fs_hz)
    order = np.argsort(freqs)
    freqs, zetas, mixing_sorted, f_corr = freqs[order], zetas[order], mixing[:, order], f_corr[order]
    keep = (freqs >= f_lo) & (freqs <= f_hi)
    if not np.all(keep):
        logger.warning("sobi: dropping %d sources outside %.3g..%.3g Hz", int(np.sum(~keep)), f_lo, f_hi)
    logger.info("sobi: %d lags, sources at %s Hz", lag_arr.size, np.round(freqs, 3).tolist())
    return ModalResult(
        method="sobi",
        frequencies_hz=freqs[keep],
        damping_ratios=zetas[keep],
        mode_shapes=normalise_shapes(mixing_sorted[:, keep].T).reshape(int(keep.sum()), n_levels),
        levels=levels,
        extra={"lags": lag_arr, "mixing_matrix": mixing_sorted, "f_range_hz": (f_lo, f_hi),
               "frequencies_correlation_hz": f_corr[keep]},
    )


# ----------------------------------------------------------------------------
# SSI-cov
# ----------------------------------------------------------------------------


def _block_toeplitz(y: np.ndarray, n_block_rows: int) -> np.ndarray:
    """Block Toeplitz matrix of output covariances, (i L, i L).

    Built as Y_f Y_p^T / M from the future and past block Hankel matrices over
    the same M columns, so that block (a, b) is the covariance at lag
    i + a - b and the matrix factorises exactly as observability x controllability.
    """
    n, n_levels = y.shape
    i = n_block_rows
    m = n - 2 * i + 1
    if m < n_levels * i:
        raise ValueError(f"record too short for {i} block rows: {n} samples")
    # past rows: y_{k+i-1}, ..., y_k ; future rows: y_{k+i}, ..., y_{k+2i-1}
    yp = np.vstack([y[i - 1 - r : i - 1 - r + m].T for r in range(i)])
    yf = np.vstack([y[i + r : i + r + m].T for r in range(i)])
    return yf @ yp.T / m


def ssi_cov(
    y_mm: np.ndarray,
    fs_hz: float,
    n_modes: int = 3,
    levels: Sequence[int] | None = None,
    f_range_hz: Sequence[float] | None = None,
    n_block_rows: int | None = None,
    n_max: int = 20,
    freq_tol: float = 0.01,
    damping_tol: float = 0.1,
    mac_tol: float = 0.02,
    damping_max: float = 0.2,
    cluster_tol: float = 0.02,
) -> ModalResult:
    """Covariance-driven SSI with a stabilisation diagram and automatic pole selection.

    For each model order n = 2, 4, ..., 2 n_max: O = U_n S_n^(1/2) from the SVD
    of the block Toeplitz matrix, C = first block row of O, A = O_up^+ O_down;
    eigenvalues mu of A give continuous poles s = fs ln(mu), frequency |s| / 2 pi,
    damping -Re(s) / |s|, shapes C psi. A pole is stable when a pole of the
    previous order lies within ``freq_tol`` (relative) in frequency,
    ``damping_tol`` (relative) in damping and has MAC >= 1 - ``mac_tol``.
    Stable poles are clustered by frequency (a new cluster starts where sorted
    frequencies jump by more than ``cluster_tol``, relative; members farther than
    ``cluster_tol`` from their cluster's median are dropped); the n_modes clusters
    with the most members are the modes, with the median frequency and damping
    of their members and the shape of the member at the median frequency (of an
    even count, the lower of the middle two).

    Parameters
    ----------
    y_mm : array_like
        (N, L) displacements in mm, uniformly sampled, no NaN.
    fs_hz : float
        Sampling rate in Hz.
    n_modes : int
        Number of modes to select.
    levels : sequence of int, optional
        Level labels of the L columns (default 1..L).
    f_range_hz : (float, float), optional
        Band of physical poles (default 2 cycles per record .. 0.45 fs).
    n_block_rows : int, optional
        Block rows i of the Toeplitz matrix (default 20, as pyOMA2, raised so that
        i L >= 2 n_max and capped by the record length). 20 lags at 60 Hz span
        1.8 periods of a 5.5 Hz mode; on a 5 s free decay 10-20 works best, 60
        block rows lets the quickly decaying third mode fall apart.
    n_max : int
        Highest order is 2 n_max.
    freq_tol, damping_tol, mac_tol : float
        Stability tolerances between consecutive orders.
    damping_max : float
        Poles with damping outside (0, damping_max) are not physical.
    cluster_tol : float
        Relative frequency gap that separates clusters.

    Returns
    -------
    ModalResult
        ``extra`` holds ``stabilisation`` (:class:`StabilisationDiagram`),
        ``singular_values`` of the Toeplitz matrix, ``n_block_rows``,
        ``cluster_sizes`` and the tolerances.
    """
    y = check_record(y_mm, fs_hz)
    n, n_levels = y.shape
    levels = list(levels) if levels is not None else list(range(1, n_levels + 1))
    f_lo, f_hi = _default_f_range(fs_hz, n, f_range_hz)
    yc = y - y.mean(axis=0)
    if n_block_rows is None:
        i_order = int(np.ceil(2 * n_max / n_levels)) + 1
        i_limit = max(2, (n + 1) // (2 + n_levels) - 1)
        n_block_rows = int(min(max(i_order, 20), i_limit))
    i = int(n_block_rows)
    max_order = min(2 * n_max, i * n_levels)
    t_mat = _block_toeplitz(yc, i)
    u, sv, _ = np.linalg.svd(t_mat)
    prev: list[tuple[float, float, np.ndarray]] = []
    orders_list, f_list, z_list, phi_list, stab_list, stabf_list = [], [], [], [], [], []
    for order in range(2, max_order + 1, 2):
        obs = u[:, :order] * np.sqrt(sv[:order])
        c_mat = obs[:n_levels]
        a_mat = np.linalg.lstsq(obs[:-n_levels], obs[n_levels:], rcond=None)[0]
        mu, psi = np.linalg.eig(a_mat)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.log(mu.astype(complex)) * fs_hz
        f_p = np.abs(lam) / (2 * np.pi)
        z_p = -np.real(lam) / np.abs(lam)
        ok = (np.imag(lam) > 0) & np.isfinite(f_p) & (f_p >= f_lo) & (f_p <= f_hi) & (z_p > 0) & (z_p < damping_max)
        phis = normalise_shapes((c_mat @ psi[:, ok]).T).reshape(int(ok.sum()), n_levels)
        current = []
        for f_j, z_j, phi_j in zip(f_p[ok], z_p[ok], phis):
            stable = stable_f = False
            for f_q, z_q, phi_q in prev:
                if abs(f_j - f_q) <= freq_tol * f_q:
                    stable_f = True
                    if abs(z_j - z_q) <= damping_tol * z_q and mac(phi_j, phi_q)[0, 0] >= 1 - mac_tol:
                        stable = True
                        break
            orders_list.append(order)
            f_list.append(f_j)
            z_list.append(z_j)
            phi_list.append(phi_j)
            stab_list.append(stable)
            stabf_list.append(stable_f)
            current.append((f_j, z_j, phi_j))
        prev = current
    diag = StabilisationDiagram(
        orders=np.asarray(orders_list, dtype=int),
        frequencies_hz=np.asarray(f_list, dtype=float),
        damping_ratios=np.asarray(z_list, dtype=float),
        mode_shapes=np.asarray(phi_list, dtype=float).reshape(len(phi_list), n_levels),
        stable=np.asarray(stab_list, dtype=bool),
        stable_frequency=np.asarray(stabf_list, dtype=bool),
        cluster=np.full(len(orders_list), -1, dtype=int),
    )
    freqs, zetas, shapes, sizes = _select_stable_poles(diag, n_modes, cluster_tol)
    logger.info(
        "ssi: i=%d block rows, orders 2..%d, %d stable poles, modes %s Hz (cluster sizes %s)",
        i, max_order, int(diag.stable.sum()), np.round(freqs, 3).tolist(), sizes,
    )
    return ModalResult(
        method="ssi",
        frequencies_hz=freqs,
        damping_ratios=zetas,
        mode_shapes=shapes,
        levels=levels,
        extra={
            "stabilisation": diag,
            "singular_values": sv,
            "n_block_rows": i,
            "max_order": max_order,
            "cluster_sizes": sizes,
            "tolerances": {"freq": freq_tol, "damping": damping_tol, "mac": mac_tol, "cluster": cluster_tol},
            "f_range_hz": (f_lo, f_hi),
        },
    )


def _select_stable_poles(
    diag: StabilisationDiagram, n_modes: int, cluster_tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Cluster the stable poles by frequency and keep the n_modes biggest clusters.

    Writes the cluster index of each supporting pole into ``diag.cluster``.
    """
    n_levels = diag.mode_shapes.shape[1] if diag.mode_shapes.ndim == 2 else 0
    idx = np.nonzero(diag.stable)[0]
    if idx.size == 0:
        logger.warning("ssi: no stable poles; no modes selected")
        return np.empty(0), np.empty(0), np.empty((0, n_levels)), []
    idx = idx[np.argsort(diag.frequencies_hz[idx])]
    f_sorted = diag.frequencies_hz[idx]
    breaks = np.nonzero(np.diff(f_sorted) > cluster_tol * f_sorted[:-1])[0] + 1
    groups = []
    for g in np.split(idx, breaks):
        # gap clustering can chain; keep the members near the cluster's median
        f_med = np.median(diag.frequencies_hz[g])
        g = g[np.abs(diag.frequencies_hz[g] - f_med) <= cluster_tol * f_med]
        if g.size:
            groups.append(g)
    # biggest first; ties broken towards the lower damping scatter
    groups.sort(key=lambda g: (-len(g), float(np.std(diag.damping_ratios[g]))))
    chosen = groups[:n_modes]
    if len(chosen) < n_modes:
        logger.warning("ssi: only %d clusters of stable poles, %d modes requested", len(chosen), n_modes)
    chosen.sort(key=lambda g: float(np.median(diag.frequencies_hz[g])))
    freqs, zetas, shapes, sizes = [], [], [], []
    for c, g in enumerate(chosen):
        f_med = float(np.median(diag.frequencies_hz[g]))
        freqs.append(f_med)
        zetas.append(float(np.median(diag.damping_ratios[g])))
        # the shape of the member at the median frequency (members are in frequency order), the lower
        # middle one of an even count: "closest to the median" ties there by construction, and the
        # last bits decided the tie (a lab run's unidentified mode's shape moved by 1e-3 between
        # processes)
        shapes.append(diag.mode_shapes[g[(len(g) - 1) // 2]])
        sizes.append(int(len(g)))
        diag.cluster[g] = c
    return np.asarray(freqs), np.asarray(zetas), np.asarray(shapes).reshape(len(chosen), n_levels), sizes


# ----------------------------------------------------------------------------
# Which modes the record shows (docs/sysid.md, "Identified or not")
# ----------------------------------------------------------------------------

#: Probability that pure noise passes the spectral peak test *somewhere in the band*: the test is
#: run at the frequency a method picked as the most prominent, so the threshold is corrected for
#: every independent spectral cell the method could have picked (a Bonferroni bound).
FALSE_ALARM_PROBABILITY = 0.01
#: The mode's peak is the spectrum's highest local maximum within this many native bins of the
#: mode's frequency: another method's frequency, or one refined between the lines, may sit a
#: fraction of a bin off the line of the peak. No local maximum there: the frequency lies on the
#: flank of another peak and is no mode of its own.
PEAK_SEARCH_BINS = 1.0
#: Window of the averaged spectrum the peak test reads: the 4-term Blackman-Harris, sidelobes at
#: -92 dB. A free decay's first mode stands 45-65 dB above the floor; Hann's sidelobes (-31 dB at
#: 2.5 bins, -41 dB at 3.5) then stand 20-200x above the floor and look like peaks (the paper's
#: chirp: FDD picked them at 8.6 and 10.2 Hz, SOBI at 3.6 Hz, beside a 5.5 Hz mode 1).
ASSESSMENT_WINDOW = "blackmanharris"
#: Half-power half-width of the Blackman-Harris main lobe (native bins; 3 dB bandwidth 1.90 bins,
#: Harris 1978 table 1): the part of a peak's width that is the window's, not the mode's damping.
WINDOW_HALF_POWER_BINS = 0.95
#: Correlation of adjacent Blackman-Harris segments at 50 % overlap (Harris 1978, table 1: 3.8 %),
#: for the equivalent degrees of freedom of the averaged spectrum: nu = 2 K / (1 + 2 c^2).
WINDOW_OVERLAP_CORRELATION = 0.038
#: The shoulders on each side of the peak start PEAK_EXCLUSION_BINS native bins plus
#: PEAK_EXCLUSION_HALF_WIDTHS half-power half-widths of the peak (measured on it, less the
#: window's) from it. The Blackman-Harris main lobe is down 20 dB at 2.4 bins, 40 dB at 3.1 and
#: 60 dB at 3.6 (a shoulder's median sits ~3.5 bins out); a damped mode's own (Lorentzian) bell
#: is down to 10 % at 3 half-widths. So a mode does not lift its own shoulders much, and the
#: peak-to-floor ratio of a clear mode is not capped by its own bell (on a 60 s ambient record
#: with 0.12 Hz bins mode 3's bell is 4 bins wide: shoulders at 2 half-widths capped it at 7x).
#: Towards a neighbouring mode the shoulder stops short of the neighbour's own exclusion zone.
PEAK_EXCLUSION_BINS = 2.0
PEAK_EXCLUSION_HALF_WIDTHS = 3.0
#: Each shoulder holds at least this many degrees of freedom (native bins x the spectrum's dof per
#: line, 3 bins at least): its median is that side's floor, local enough to follow a coloured
#: noise spectrum and a strong neighbour's Lorentzian tail (a decay's own spectrum falls as
#: 1/df^2: 3000x the noise 3 Hz from the paper chirp's mode 1), yet not a noisy median of a few
#: lines. The peak must stand above *both* shoulders: a wiggle on a neighbour's tail stands above
#: the downhill side only.
FLOOR_SHOULDER_DOF = 24.0
MIN_SHOULDER_BINS = 3.0
#: An SSI mode must be stable (frequency, damping and MAC) in at least this share of the model
#: orders from the first order it is stable in up to the highest: a structural mode, once the
#: order can hold it, stays at (nearly) every higher order, while noise poles come and go. A weak
#: mode appears late (ambient mode 3 of the analytic frame from order 14-18 on, then stable in
#: 57-69 % of the orders); spurious clusters on the paper's chirp held 14-31 % of theirs.
MIN_STABLE_ORDER_FRACTION = 0.5
#: ... and in at least this many orders (a pole stable only at the top orders passes the share
#: with 1-2 members: noise clusters held 1-5, real modes 7-20 of the default 20 orders).
MIN_STABLE_ORDERS = 5
#: A segment whose last-quarter RMS is below this share of its first-quarter RMS is a free decay:
#: its frequency error is set by the measurement noise alone; otherwise the response is treated as
#: stationary random and the finite record adds its statistical error (half-power bandwidth / T).
FREE_DECAY_RMS_RATIO = 0.5


def _half_power_half_width(f: np.ndarray, p: np.ndarray, k: int) -> float:
    """Half-width (Hz) at half the peak's power, the wider of the two sides (linear interpolation)."""
    half = 0.5 * p[k]
    widths = []
    for step in (-1, 1):
        j = k
        while 0 <= j + step < len(p) and p[j + step] > half:
            j += step
        if 0 <= j + step < len(p):
            # interpolate between j (above half) and j + step (at or below)
            frac = (p[j] - half) / max(p[j] - p[j + step], 1e-300)
            widths.append(abs(f[j] + frac * (f[j + step] - f[j]) - f[k]))
        else:
            widths.append(abs(f[j] - f[k]))
    return float(max(widths))


def _welch_trace(y: np.ndarray, fs_hz: float) -> dict[str, Any]:
    """Averaged auto-spectra (``ASSESSMENT_WINDOW``) of the centred record, summed over the levels.

    The segment is the FDD's: quarter-record segments on a short record (one FDD segment), the
    FDD's Welch segment on a long one.
    """
    n = y.shape[0]
    nperseg = default_segment_samples(n, fs_hz)
    if nperseg >= n:
        nperseg = max(16, n // 4)
    nperseg = int(min(nperseg, n))
    step = nperseg - nperseg // 2
    n_seg = 1 + (n - nperseg) // step
    nfft = int(2 ** np.ceil(np.log2(4 * nperseg)))
    f, p = signal.welch(y - y.mean(axis=0), fs=fs_hz, window=ASSESSMENT_WINDOW, nperseg=nperseg,
                        noverlap=nperseg // 2, nfft=nfft, detrend="constant", scaling="density", axis=0)
    dof = 2.0 * n_seg / (1.0 + 2.0 * WINDOW_OVERLAP_CORRELATION ** 2) if n_seg > 1 else 2.0
    return {"f_hz": f, "trace": p.sum(axis=1), "nperseg": nperseg, "dof": float(dof), "bin_hz": fs_hz / nperseg,
            "window": ASSESSMENT_WINDOW, "duration_s": n / fs_hz}


def assess_modes(
    result: ModalResult,
    y_mm: np.ndarray,
    fs_hz: float,
    f_range_hz: Sequence[float] | None = None,
    noise_std_mm: Sequence[float] | float | None = None,
    free_decay: bool | None = None,
) -> ModalResult:
    """Decide which of a result's modes the record shows, and each frequency's standard deviation.

    A mode is **not identified** when (first reason that applies):

    - ``no frequency estimate``: the method gave none (NaN);
    - ``outside the band``: the frequency lies outside ``f_range_hz``;
    - ``a duplicate``: another of the method's modes stands on the same peak of the averaged
      spectrum and is nearer to it;
    - ``no spectral floor below it``: no shoulder between 0 Hz and the peak (it sits in the lobe of
      0 Hz, the removed mean and drift, or its peak is as wide as the distance to 0 Hz);
    - ``no spectral peak of its own``: the spectrum has no local maximum within
      ``PEAK_SEARCH_BINS`` of it (it lies on another peak's flank);
    - ``below the noise floor``: the spectrum's peak does not stand above the floor of *both* its
      shoulders (the median of each, corrected to a mean) by more than noise would at its most
      prominent line in the band: the ``1 - FALSE_ALARM_PROBABILITY / n_cells`` quantile of
      F(nu, nu_shoulder), n_cells the independent lines in the band, nu the spectrum's degrees
      of freedom (levels counted as one: their noise shares the base's). The floor is the
      record's own (measurement noise as the smoother left it, the tails of other modes); with
      ``noise_std_mm`` it is at least that noise's white level. The spectrum is the
      Blackman-Harris Welch average on FDD's segments (:func:`_welch_trace`);
    - ``unstable in the stabilisation diagram`` (SSI): its stable poles hold fewer than
      ``MIN_STABLE_ORDER_FRACTION`` of the orders from their first one, or fewer than
      ``MIN_STABLE_ORDERS``.

    ``frequency_std_hz`` adds in quadrature:

    - the noise term, the Cramer-Rao bound of a damped sinusoid's frequency in noise,
      ``zeta f sqrt(2 S_n / E)`` (``zeta f`` the half-power half-width, ``E`` the mode's energy in
      the segment: ``T`` times the spectrum's excess over the floor integrated over the peak;
      ``S_n`` the floor);
    - on a stationary (not decaying) record, the statistical error of a finite record of a random
      response, ``0.5 sqrt(2 zeta f / T)`` (the peak is seen in ``2 zeta f T`` independent cells);
    - the method's own scatter: SSI the std of its cluster's poles over model orders, SOBI half
      the difference between its spectral and correlation estimates, FDD the larger of half the
      EFDD - peak difference and its distance from the test spectrum's own peak (the one-segment
      spectrum FDD reads is pulled by the other modes' tails).

    Parameters
    ----------
    result : ModalResult
        One method's modes; filled in place (``identified``, ``reasons``, ``frequency_std_hz`` and
        ``extra["assessment"]``) and returned.
    y_mm : array_like
        (N, L) the record the result was identified on.
    fs_hz : float
        Sampling rate.
    f_range_hz : (float, float), optional
        The band searched (default: the result's ``extra["f_range_hz"]``, else the default band).
    noise_std_mm : float or (L,) floats, optional
        Measurement noise std per level (mm), a lower bound for the floor.
    free_decay : bool, optional
        Whether the record is a free decay (default: detected, ``FREE_DECAY_RMS_RATIO``).
    """
    y = check_record(y_mm, fs_hz)
    n, n_levels = y.shape
    if f_range_hz is None:
        f_range_hz = result.extra.get("f_range_hz")
    f_lo, f_hi = _default_f_range(fs_hz, n, f_range_hz)
    white = 0.0
    if noise_std_mm is not None:
        sd = np.broadcast_to(np.asarray(noise_std_mm, float), (n_levels,))
        white = float(np.sum(2.0 * sd ** 2 / fs_hz))  # one-sided PSD of white noise, summed over levels
    yc = y - y.mean(axis=0)
    if free_decay is None:
        q = max(1, n // 4)
        free_decay = bool(np.sqrt(np.mean(yc[-q:] ** 2)) < FREE_DECAY_RMS_RATIO * np.sqrt(np.mean(yc[:q] ** 2)))
    freqs = np.asarray(result.frequencies_hz, float)
    zetas = np.asarray(result.damping_ratios, float)
    finite_z = zetas[np.isfinite(zetas) & (zetas > 0)]
    zeta_fallback = float(np.median(finite_z)) if finite_z.size else float("nan")
    zeta_eff = np.array([z if np.isfinite(z) and z > 0 else zeta_fallback for z in zetas]) if zetas.size \
        else np.zeros(0)
    n_orders = int(result.extra.get("max_order", 0)) // 2
    diag = result.extra.get("stabilisation")
    # duplicates, on the averaged spectrum: two modes on one peak are one mode (the nearer keeps it)
    avg = _welch_trace(y, fs_hz)
    avg_max = signal.find_peaks(avg["trace"])[0]
    line: dict[int, int] = {}
    for i, f_i in enumerate(freqs):
        if np.isfinite(f_i):
            c = avg_max[np.abs(avg["f_hz"][avg_max] - f_i) <= PEAK_SEARCH_BINS * avg["bin_hz"]]
            if c.size:
                line[i] = int(c[np.argmax(avg["trace"][c])])
    duplicate_of: dict[int, int] = {}
    for i, k in line.items():
        rivals = [j for j, kj in line.items() if j != i and kj == k and
                  (abs(freqs[j] - avg["f_hz"][k]), j) < (abs(freqs[i] - avg["f_hz"][k]), i)]
        if rivals:
            duplicate_of[i] = rivals[0]
    identified, reasons, std_hz, details = [], [], [], []
    for i, f_i in enumerate(freqs):
        d: dict[str, Any] = {"frequency_hz": float(f_i)}
        if not np.isfinite(f_i):
            identified.append(False)
            reasons.append("no frequency estimate")
            std_hz.append(float("nan"))
            details.append(d)
            continue
        others = [j for j in range(freqs.size) if j != i and np.isfinite(freqs[j]) and j not in duplicate_of]
        sp = avg
        f, tr, b, dof = sp["f_hz"], sp["trace"], sp["bin_hz"], sp["dof"]
        df = float(f[1] - f[0])
        shoulder_bins = max(MIN_SHOULDER_BINS, FLOOR_SHOULDER_DOF / dof)
        dof_floor = dof * shoulder_bins
        n_cells = max(1.0, (f_hi - f_lo) / b)
        ratio_thr = float(stats.f.isf(FALSE_ALARM_PROBABILITY / n_cells, dof, dof_floor))
        median_to_mean = float(stats.chi2.median(dof) / dof)
        local_max = signal.find_peaks(tr)[0]
        inside = (f >= b) & (f <= 0.5 * fs_hz - b)
        cand = local_max[np.abs(f[local_max] - f_i) <= PEAK_SEARCH_BINS * b]
        k_peak = int(cand[np.argmax(tr[cand])]) if cand.size else int(np.argmin(np.abs(f - f_i)))
        peak = float(tr[k_peak])
        # the peak's own half-power half-width, less the window's (quadrature): the exclusion is the
        # record's, not the method's damping (one peak, one verdict whichever method points at it)
        hw_meas = _half_power_half_width(f, tr, k_peak)
        hw_peak = float(np.sqrt(max(hw_meas ** 2 - (WINDOW_HALF_POWER_BINS * b) ** 2, 0.0)))
        excl = PEAK_EXCLUSION_BINS * b + PEAK_EXCLUSION_HALF_WIDTHS * hw_peak
        # the Cramer-Rao term wants the mode's true half-width: the method's damping, else the peak's
        half_width = zeta_eff[i] * f_i if np.isfinite(zeta_eff[i]) else max(hw_peak, 0.5 * b)
        # the peak's own frequency, refined between the lines (parabola on the log spectrum)
        f_pk = _refined_spectral_peak(f, tr, k_peak) if cand.size else float(f[k_peak])
        sides = []
        for sign in (-1.0, 1.0):
            dist = sign * (f - f_pk)
            excl_side = excl
            # stop short of a neighbouring mode's peak (its main lobe is no floor)
            gaps = [sign * (freqs[j] - f_pk) for j in others if sign * (freqs[j] - f_pk) > 0]
            if gaps:
                room = min(gaps) - (PEAK_EXCLUSION_BINS + shoulder_bins) * b
                excl_side = max(PEAK_EXCLUSION_BINS * b, min(excl, room))
            shoulder = inside & (dist > excl_side) & (dist <= excl_side + shoulder_bins * b)
            if shoulder.any():
                sides.append(float(np.median(tr[shoulder]) / median_to_mean))
            elif sign < 0:
                sides = []  # no floor below it: the mode sits in the lobe of 0 Hz (the removed mean, drift)
                break
        floor = max(sides) if sides else float("nan")  # the higher shoulder: a peak rises above both
        if np.isfinite(floor):
            floor = max(floor, white)
        ratio = peak / floor if floor > 0 else float("nan")
        d.update(spectrum=sp["window"], peak_frequency_hz=f_pk, peak_half_width_hz=hw_peak, peak_psd=peak,
                 floor_psd=floor,
                 peak_to_floor=ratio, threshold=ratio_thr, local_maximum=bool(cand.size))
        reason = None
        if not f_lo <= f_i <= f_hi:
            reason = f"outside the band {f_lo:.3g}-{f_hi:.3g} Hz"
        elif i in duplicate_of:
            j = duplicate_of[i]
            reason = f"a duplicate of mode {j + 1} ({freqs[j]:.3g} Hz): both stand on one spectral peak"
        elif not np.isfinite(ratio):
            reason = (f"no spectral floor below it: no shoulder between 0 Hz and its peak at {f_pk:.3g} Hz "
                      f"(half-power half-width {hw_meas:.2g} Hz, resolution {b:.2g} Hz)")
        elif not cand.size:
            reason = (f"no spectral peak of its own: {f_i:.3g} Hz lies on the flank of another peak "
                      f"(resolution {b:.2g} Hz)")
        elif not ratio >= ratio_thr:
            reason = (f"below the noise floor: the spectrum's peak at {f_pk:.3g} Hz is {ratio:.2g} x the floor "
                      f"beside it, noise alone reaches {ratio_thr:.2g} x somewhere in the band "
                      f"(false-alarm probability {FALSE_ALARM_PROBABILITY:g})")
        elif result.method == "ssi" and isinstance(diag, StabilisationDiagram) and n_orders and \
                np.any(diag.cluster == i):
            first = int(diag.orders[diag.cluster == i].min())
            n_from = (2 * n_orders - first) // 2 + 1  # orders first, first + 2, ..., the highest
            n_stable = int(np.unique(diag.orders[diag.cluster == i]).size)
            d.update(stable_orders=n_stable, orders_from_first=n_from)
            if n_stable < max(MIN_STABLE_ORDERS, MIN_STABLE_ORDER_FRACTION * n_from):
                reason = (f"unstable in the stabilisation diagram: stable in {n_stable} of the {n_from} model "
                          f"orders from order {first} on (needs {MIN_STABLE_ORDER_FRACTION:.0%} and at least "
                          f"{MIN_STABLE_ORDERS})")
        # the frequency's std: noise (Cramer-Rao), finite record (stationary), method scatter
        bell = np.abs(f - f_pk) <= excl
        energy = float(np.sum(np.maximum(tr[bell] - floor, 0.0)) * df * sp["duration_s"]) if floor > 0 else 0.0
        var = (half_width ** 2) * 2.0 * floor / energy if energy > 0 else float("inf")
        var_stat = 0.0 if free_decay else 0.25 * 2.0 * half_width / sp["duration_s"]
        var_method = 0.0
        if result.method == "ssi" and isinstance(diag, StabilisationDiagram):
            members = diag.frequencies_hz[diag.cluster == i]
            if members.size > 1:
                var_method = float(np.var(members, ddof=1))
        elif result.method in ("fdd", "sobi"):
            # two estimates of the same frequency (FDD: EFDD and parabolic peak; SOBI: the source's
            # spectral peak and its correlation's zero crossings): their spread is the method's own
            if result.method == "fdd":
                fe = np.asarray(result.extra.get("frequencies_efdd_hz", []), float)
                fp = np.asarray(result.extra.get("frequencies_peak_hz", []), float)
            else:
                fe = np.asarray(result.extra.get("frequencies_correlation_hz", []), float)
                fp = freqs
            if i < fe.size and i < fp.size and np.isfinite(fe[i]) and np.isfinite(fp[i]):
                var_method = (0.5 * (fe[i] - fp[i])) ** 2
            if result.method == "fdd" and cand.size:
                # FDD reads a one-segment spectrum, where the other modes' tails (the abrupt start of
                # a decay) pull its peak; the test spectrum's own peak measures that pull
                var_method = max(var_method, (f_i - f_pk) ** 2)
        d.update(energy_mm2_s=energy, std_noise_hz=float(np.sqrt(var)), std_record_hz=float(np.sqrt(var_stat)),
                 std_method_hz=float(np.sqrt(var_method)))
        identified.append(reason is None)
        reasons.append(reason)
        std_hz.append(float(np.sqrt(var + var_stat + var_method)))
        details.append(d)
    result.identified = np.asarray(identified, dtype=bool)
    result.reasons = reasons
    result.frequency_std_hz = np.asarray(std_hz, dtype=float)
    result.extra["assessment"] = {
        "modes": details, "free_decay": bool(free_decay), "white_floor_psd": white,
        "false_alarm_probability": FALSE_ALARM_PROBABILITY,
    }
    for i in np.flatnonzero(~result.identified):
        logger.warning("%s mode %d (%.3f Hz) not identified: %s", result.method, i + 1, freqs[i], reasons[i])
    return result


# ----------------------------------------------------------------------------
# Orchestration and comparisons
# ----------------------------------------------------------------------------


def identify(
    t_s: np.ndarray,
    y_mm: np.ndarray,
    levels: Sequence[int],
    methods: Sequence[str] = METHODS,
    n_modes: int = 3,
    segment_s: float | None = None,
    f_range_hz: Sequence[float] | None = None,
    time_window_s: Sequence[float] | None = None,
    noise_std_mm: Sequence[float] | float | None = None,
    free_decay: bool | None = None,
) -> dict[str, ModalResult]:
    """Run the chosen identification methods on one displacement record.

    Parameters
    ----------
    t_s : array_like
        (N,) sample times in s on a uniform grid (the caller resamples).
    y_mm : array_like
        (N, L) displacements in mm, one column per entry of ``levels``; no NaN
        (inside ``time_window_s``).
    levels : sequence of int
        The L level labels.
    methods : sequence of str
        Any of ``"fdd"``, ``"sobi"``, ``"ssi"``.
    n_modes : int
        Number of modes per method.
    segment_s : float, optional
        FDD Welch segment length in s (default: from the record length).
    f_range_hz : (float, float), optional
        Frequency band searched by every method.
    time_window_s : (float, float), optional
        Only samples with t0 <= t_s <= t1 are used (e.g. the free vibration after
        the excitation); default the whole record.
    noise_std_mm : float or (L,) floats, optional
        Measurement noise per level (mm), a lower bound of the noise floor in
        :func:`assess_modes`.
    free_decay : bool, optional
        Whether the record is a free decay (default: detected; :func:`assess_modes`).

    Returns
    -------
    dict of str to ModalResult
        One entry per method, in the order given, each assessed by :func:`assess_modes`
        (``identified``, ``reasons``, ``frequency_std_hz``).

    Raises
    ------
    ValueError
        Unknown method, non-uniform time grid, shape mismatch or NaN in y_mm.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y_mm, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if t.ndim != 1 or t.shape[0] != y.shape[0]:
        raise ValueError(f"t_s (N,) and y_mm (N, L) disagree: {t.shape} vs {y.shape}")
    if len(levels) != y.shape[1]:
        raise ValueError(f"{len(levels)} levels given for {y.shape[1]} columns of y_mm")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown identification method(s) {unknown}; choose from {list(METHODS)}")
    if time_window_s is not None:
        sel = (t >= time_window_s[0]) & (t <= time_window_s[1])
        t, y = t[sel], y[sel]
    if t.size < 32:
        raise ValueError(f"record too short for identification: {t.size} samples")
    dt = np.diff(t)
    dt_s = float(np.median(dt))
    if dt_s <= 0 or np.max(np.abs(dt - dt_s)) > 1e-3 * dt_s:
        raise ValueError(
            f"t_s is not a uniform grid (dt {dt.min():.6g}..{dt.max():.6g} s): resample before identification"
        )
    fs_hz = 1.0 / dt_s
    y = check_record(y, fs_hz)
    logger.info("identify: %d samples (%.2f s) at %.3f Hz, levels %s, methods %s",
                y.shape[0], y.shape[0] * dt_s, fs_hz, list(levels), list(methods))
    out: dict[str, ModalResult] = {}
    # One BLAS thread (shakecam.blas): the last bits of the modes moved between a 2-core local
    # run and a Dask worker; the same record must give the same modal.json.
    with one_blas_thread():
        for m in methods:
            if m == "fdd":
                out[m] = fdd(y, fs_hz, n_modes, levels, f_range_hz, segment_s=segment_s)
            elif m == "sobi":
                out[m] = sobi(y, fs_hz, n_modes, levels, f_range_hz)
            else:
                out[m] = ssi_cov(y, fs_hz, n_modes, levels, f_range_hz)
            assess_modes(out[m], y, fs_hz, out[m].extra.get("f_range_hz"), noise_std_mm=noise_std_mm,
                         free_decay=free_decay)
            out[m].extra["fs_hz"] = fs_hz
            out[m].extra["t_range_s"] = (float(t[0]), float(t[-1]))
    return out


def identified_modes(result: ModalResult) -> ModalResult:
    """The result restricted to its identified modes (all of them when it was never assessed).

    Comparisons (truth, Table 1, MAC between methods) use only these: a mode the record does not
    show is no result, whatever its frequency.
    """
    if result.identified is None:
        return result
    keep = np.asarray(result.identified, dtype=bool)
    if keep.all():
        return result
    idx = np.flatnonzero(keep)
    return ModalResult(
        method=result.method,
        frequencies_hz=np.asarray(result.frequencies_hz)[idx],
        damping_ratios=np.asarray(result.damping_ratios)[idx],
        mode_shapes=np.atleast_2d(np.asarray(result.mode_shapes))[idx].reshape(idx.size, len(result.levels)),
        levels=list(result.levels),
        extra=result.extra,
        identified=np.ones(idx.size, dtype=bool),
        reasons=[None] * idx.size,
        frequency_std_hz=None if result.frequency_std_hz is None else np.asarray(result.frequency_std_hz)[idx],
    )


def not_identified_modes(result: ModalResult) -> list[dict[str, Any]]:
    """``[{"mode": k (1-based), "frequency_hz", "reason"}, ...]`` for the modes not identified."""
    if result.identified is None:
        return []
    reasons = result.reasons or [None] * result.n_modes
    return [{"mode": int(i + 1), "frequency_hz": float(result.frequencies_hz[i]), "reason": reasons[i]}
            for i in np.flatnonzero(~np.asarray(result.identified, dtype=bool))]


def _truth_arrays(truth_modal: Mapping[str, Any] | ModalResult) -> tuple[np.ndarray, np.ndarray, list[int]]:
    if isinstance(truth_modal, ModalResult):
        return truth_modal.frequencies_hz, truth_modal.mode_shapes, list(truth_modal.levels)
    f = np.asarray(truth_modal["frequencies_hz"], dtype=float)
    phi = np.atleast_2d(np.asarray(truth_modal["mode_shapes"], dtype=float))
    lv = list(truth_modal.get("levels", range(1, phi.shape[1] + 1)))
    return f, phi, lv


def _match_modes(f_ref: np.ndarray, f_id: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one pairs (ref index, identified index) minimising relative frequency distance."""
    if f_ref.size == 0 or f_id.size == 0:
        return []
    cost = np.abs(f_id[None, :] - f_ref[:, None]) / f_ref[:, None]
    r, c = linear_sum_assignment(cost)
    return sorted(zip(r.tolist(), c.tolist()))


def _shapes_on_levels(phi: np.ndarray, lv_from: Sequence[int], lv_to: Sequence[int]) -> np.ndarray:
    pos = {lv: k for k, lv in enumerate(lv_from)}
    missing = [lv for lv in lv_to if lv not in pos]
    if missing:
        raise ValueError(f"reference shapes lack levels {missing}")
    return phi[:, [pos[lv] for lv in lv_to]]


def compare_with_truth(
    results: Mapping[str, ModalResult], truth_modal: Mapping[str, Any] | ModalResult
) -> dict[str, Any]:
    """Frequency errors and MAC of each method against the truth.

    Truth modes are matched one-to-one to the *identified* modes (:func:`identified_modes`) by
    nearest frequency; truth shapes are restricted to the levels the result covers.

    Parameters
    ----------
    results : mapping of str to ModalResult
        Output of :func:`identify`.
    truth_modal : mapping or ModalResult
        truth/modal.json content: ``frequencies_hz`` (n,), ``damping_ratios`` (n,),
        ``mode_shapes`` (n, L_truth) and optionally ``levels`` (default 1..L_truth).

    Returns
    -------
    dict
        Per method: ``{"frequency_error_pct": [...], "mac": [...],
        "damping_error_pct": [...], "frequencies_hz": [...], "truth_frequencies_hz": [...],
        "identified": [...], "frequency_std_hz": [...], "not_identified": [...]}`` with one
        entry per truth mode (None where no identified mode was matched; ``identified`` False
        there) and ``not_identified`` the method's modes the record does not show
        (:func:`not_identified_modes`), which are never compared.
    """
    f_t, phi_t, lv_t = _truth_arrays(truth_modal)
    z_t = None
    if not isinstance(truth_modal, ModalResult) and truth_modal.get("damping_ratios") is not None:
        z_t = np.asarray(truth_modal["damping_ratios"], dtype=float)
    elif isinstance(truth_modal, ModalResult):
        z_t = truth_modal.damping_ratios
    out: dict[str, Any] = {}
    for name, res_all in results.items():
        res = identified_modes(res_all)
        n_t = f_t.size
        ferr: list[float | None] = [None] * n_t
        macs: list[float | None] = [None] * n_t
        zerr: list[float | None] = [None] * n_t
        fid: list[float | None] = [None] * n_t
        fstd: list[float | None] = [None] * n_t
        phi_ref = _shapes_on_levels(phi_t, lv_t, res.levels)
        for i, j in _match_modes(f_t, res.frequencies_hz):
            fid[i] = float(res.frequencies_hz[j])
            if res.frequency_std_hz is not None and np.isfinite(res.frequency_std_hz[j]):
                fstd[i] = float(res.frequency_std_hz[j])
            ferr[i] = float(100.0 * (res.frequencies_hz[j] - f_t[i]) / f_t[i])
            macs[i] = float(mac(res.mode_shapes[j], phi_ref[i])[0, 0])
            if z_t is not None and np.isfinite(res.damping_ratios[j]) and z_t[i] > 0:
                zerr[i] = float(100.0 * (res.damping_ratios[j] - z_t[i]) / z_t[i])
        out[name] = {
            "frequencies_hz": fid,
            "truth_frequencies_hz": f_t.tolist(),
            "frequency_error_pct": ferr,
            "mac": macs,
            "damping_error_pct": zerr,
            "identified": [v is not None for v in fid],
            "frequency_std_hz": fstd,
            "not_identified": not_identified_modes(res_all),
        }
    return out


def modal_assurance_table(
    results: Mapping[str, ModalResult],
    reference: str | Mapping[str, Any] | ModalResult | None = None,
) -> pd.DataFrame:
    """Frequency and MAC per mode and method, the paper's Table 1 layout.

    Parameters
    ----------
    results : mapping of str to ModalResult
        Output of :func:`identify`.
    reference : str, mapping or ModalResult, optional
        Shapes the MAC is taken against: a method name in ``results``, the
        truth/modal.json mapping, or a ModalResult. Default: the truth is
        unknown, so the first method is the reference (its MAC column is 1).

    Returns
    -------
    pandas.DataFrame
        Index ``mode`` (1..n_ref); columns a MultiIndex (method,
        {"frequency_hz", "mac"}); modes are matched by nearest frequency, NaN
        where a method has no matching mode. A reference that is not a method
        gets its own "reference" column group with its frequencies (MAC 1).
        Only identified modes (:func:`identified_modes`) enter the table.
    """
    if not results:
        raise ValueError("no results to tabulate")
    results = {k: identified_modes(r) for k, r in results.items()}
    if reference is None:
        reference = next(iter(results))
    if isinstance(reference, str):
        if reference not in results:
            raise ValueError(f"reference method {reference!r} not among {list(results)}")
        ref = results[reference]
        f_r, phi_r, lv_r = ref.frequencies_hz, ref.mode_shapes, list(ref.levels)
        groups = dict(results)
    else:
        f_r, phi_r, lv_r = _truth_arrays(reference)
        groups = {"reference": ModalResult("reference", f_r, np.full(f_r.size, np.nan), phi_r, lv_r)}
        groups.update(results)
    data: dict[tuple[str, str], list[float]] = {}
    for name, res in groups.items():
        fcol = [np.nan] * f_r.size
        mcol = [np.nan] * f_r.size
        phi_ref = _shapes_on_levels(phi_r, lv_r, res.levels)
        for i, j in _match_modes(f_r, res.frequencies_hz):
            fcol[i] = float(res.frequencies_hz[j])
            mcol[i] = float(mac(res.mode_shapes[j], phi_ref[i])[0, 0])
        data[(name, "frequency_hz")] = fcol
        data[(name, "mac")] = mcol
    df = pd.DataFrame(data, index=pd.Index(np.arange(1, f_r.size + 1), name="mode"))
    df.columns = pd.MultiIndex.from_tuples(df.columns, names=["method", "quantity"])
    return df
