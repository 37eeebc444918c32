"""The lab's sound and each camera's recording of it.

There is one sound in the lab, on the reference clock (:func:`lab_sound`):
a broadband noise floor (room, fans), a servo/hydraulic component whose level
(and whine pitch) follows the table's speed, and a few sharp transients (a
clap near the start, random clicks) that give cross-correlation a sharp peak.
It is band limited to 0.42 of its sampling rate so that it can be evaluated at
any time exactly (to ~1e-4 relative) by windowed-sinc interpolation.

Each camera hears that sound through its own clock and position
(:func:`record`): its sample j is at camera time ``tau_j = j / rate_hz``, i.e.
reference time ``t = offset_s + tau_j (1 + drift_ppm 1e-6)``, and it hears the
sound emitted ``acoustic_delay_s`` earlier (:func:`acoustic_delay_s`: path
length over the speed of sound, ~2.9 ms per metre).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np
import scipy.special

from .structure import BaseMotion

log = logging.getLogger(__name__)

__all__ = ["SourceSound", "lab_sound", "record", "acoustic_delay_s", "sinc_interpolate"]

#: The lab sound's content ends at this fraction of its sampling rate.
BAND_EDGE_FRACTION = 0.42
#: Windowed-sinc interpolation half width (source samples, at full bandwidth).
SINC_HALF_WIDTH = 32
#: Kaiser window shape of the interpolation kernel.
SINC_KAISER_BETA = 9.0
#: Number of tabulated fractional positions of the kernel (linearly interpolated).
SINC_PHASES = 4096
_CHUNK = 16384


@dataclass
class SourceSound:
    """A sound on the reference clock, sampled uniformly.

    Attributes
    ----------
    t0_s : float
        Reference-clock time of sample 0 (s).
    rate_hz : float
        Sampling rate (Hz).
    samples : np.ndarray
        (M,) float64 pressure at the source, full scale ~1 (dimensionless).
    """

    t0_s: float
    rate_hz: float
    samples: np.ndarray

    @property
    def times_s(self) -> np.ndarray:
        """(M,) reference-clock time of each sample (s)."""
        return self.t0_s + np.arange(len(self.samples)) / self.rate_hz

    @property
    def duration_s(self) -> float:
        """Length of the sound (s)."""
        return len(self.samples) / self.rate_hz

    def at(self, t_s, cutoff: float = 1.0) -> np.ndarray:
        """The sound at arbitrary reference times (band-limited interpolation).

        Parameters
        ----------
        t_s : array_like
            (K,) reference-clock times (s); outside the sound it is silent.
        cutoff : float
            Low-pass cutoff as a fraction of the sound's Nyquist frequency
            (1 = none beyond the interpolation itself).

        Returns
        -------
        np.ndarray
            (K,) float64 values.
        """
        x = (np.asarray(t_s, dtype=float) - self.t0_s) * self.rate_hz
        return sinc_interpolate(self.samples, x, cutoff=cutoff)


# --------------------------------------------------------------------------- interpolation


@lru_cache(maxsize=8)
def _kernel_table(cutoff: float, half_width: int, beta: float, phases: int) -> tuple[np.ndarray, np.ndarray]:
    """Tabulated windowed-sinc kernel.

    Returns
    -------
    table : np.ndarray
        (phases + 1, 2 K) kernel for fractional positions ``p / phases``,
        each row normalised to unit sum (exact DC gain).
    offsets : np.ndarray
        (2 K,) integer tap offsets ``-K+1 .. K`` relative to ``floor(x)``.
    """
    K = int(np.ceil(half_width / cutoff))
    offsets = np.arange(-K + 1, K + 1)
    frac = np.arange(phases + 1)[:, None] / phases
    d = frac - offsets[None, :]  # distance from the query point to each tap (samples)
    arg = np.clip(1.0 - (d / K) ** 2, 0.0, None)
    win = scipy.special.i0(beta * np.sqrt(arg)) / scipy.special.i0(beta)
    h = cutoff * np.sinc(cutoff * d) * win
    h /= h.sum(axis=1, keepdims=True)
    return h, offsets


def sinc_interpolate(
    samples: np.ndarray,
    x: np.ndarray,
    cutoff: float = 1.0,
    half_width: int = SINC_HALF_WIDTH,
    beta: float = SINC_KAISER_BETA,
) -> np.ndarray:
    """Band-limited interpolation of a uniformly sampled signal.

    Kaiser-windowed sinc of ``2 ceil(half_width / cutoff)`` taps, tabulated at
    :data:`SINC_PHASES` fractional positions and linearly interpolated between
    them. For content below ~0.45 of the sampling rate the error is ~1e-4
    relative; integer positions reproduce the samples exactly.

    Parameters
    ----------
    samples : np.ndarray
        (M,) signal; zero outside ``[0, M)``.
    x : np.ndarray
        (K,) fractional sample positions.
    cutoff : float
        Kernel cutoff as a fraction of Nyquist, in (0, 1] (use < 1 when
        resampling to a lower rate, as an anti-alias filter).
    half_width : int
        Kernel half width in samples at ``cutoff = 1``.
    beta : float
        Kaiser window parameter.

    Returns
    -------
    np.ndarray
        (K,) float64 interpolated values.
    """
    if not 0 < cutoff <= 1:
        raise ValueError("cutoff must be in (0, 1]")
    table, offsets = _kernel_table(float(cutoff), int(half_width), float(beta), SINC_PHASES)
    K = -offsets[0] + 1
    pad = K + 2
    src = np.concatenate([np.zeros(pad), np.asarray(samples, dtype=float), np.zeros(pad)])
    x = np.asarray(x, dtype=float)
    shape = x.shape
    x = x.ravel()
    out = np.empty(len(x))
    last = len(src) - 1
    for a in range(0, len(x), _CHUNK):
        xc = x[a : a + _CHUNK]
        n0 = np.floor(xc)
        p = (xc - n0) * SINC_PHASES
        p0 = np.minimum(p.astype(np.int64), SINC_PHASES - 1)
        w = (p - p0)[:, None]
        kern = table[p0] * (1.0 - w) + table[p0 + 1] * w
        idx = np.clip(n0.astype(np.int64)[:, None] + offsets[None, :] + pad, 0, last)
        out[a : a + _CHUNK] = np.einsum("ij,ij->i", kern, src[idx])
    return out.reshape(shape)


# --------------------------------------------------------------------------- the lab's sound


def _band_limit(x: np.ndarray, rate_hz: float, f_lo_hz: float, f_hi_hz: float, tilt: float = 0.0) -> np.ndarray:
    """Zero-phase band-pass in the frequency domain with raised-cosine edges.

    Parameters
    ----------
    x : np.ndarray
        (M,) signal (zero padded internally, so nothing wraps around).
    rate_hz : float
        Sampling rate (Hz).
    f_lo_hz, f_hi_hz : float
        Pass band (Hz); edges roll off over 20 % of the edge frequency.
    tilt : float
        Spectral slope of the amplitude, ``(f / f_lo) ** -tilt`` (0.5: pink).

    Returns
    -------
    np.ndarray
        (M,) filtered signal.
    """
    n = len(x)
    nfft = 1 << int(np.ceil(np.log2(n + 4096)))
    X = np.fft.rfft(x, nfft)
    f = np.fft.rfftfreq(nfft, 1.0 / rate_hz)
    g = np.ones_like(f)
    lo0, lo1 = 0.8 * f_lo_hz, f_lo_hz
    hi0, hi1 = f_hi_hz, 1.1 * f_hi_hz
    g[f < lo0] = 0.0
    m = (f >= lo0) & (f < lo1)
    g[m] = 0.5 - 0.5 * np.cos(np.pi * (f[m] - lo0) / (lo1 - lo0))
    m = (f > hi0) & (f <= hi1)
    g[m] = 0.5 + 0.5 * np.cos(np.pi * (f[m] - hi0) / (hi1 - hi0))
    g[f > hi1] = 0.0
    if tilt:
        g *= (np.maximum(f, f_lo_hz) / f_lo_hz) ** (-tilt)
    return np.fft.irfft(X * g, nfft)[:n]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else 0.0


def lab_sound(
    t0_s: float,
    duration_s: float,
    rate_hz: float,
    base: BaseMotion,
    seed: int,
    clap_times_s: Sequence[float] | None = None,
    click_rate_hz: float = 0.3,
    noise_rms: float = 0.004,
    servo_rms: float = 0.03,
    clap_peak: float = 0.5,
) -> SourceSound:
    """The one sound in the lab, on the reference clock.

    Components (all emitted from one source, e.g. the table's actuator):

    - noise floor: pink-ish broadband noise 40 Hz .. band edge plus a fan hum
      at 100 / 200 / 300 Hz, RMS ``noise_rms``;
    - servo / hydraulic: band-passed noise 200 Hz - 8 kHz and a motor whine
      whose pitch rises with the table speed (300 Hz + 8 Hz per mm/s),
      both with a level following the smoothed table |velocity| (idle 5 %),
      RMS ``servo_rms`` at the table's peak speed;
    - transients: claps (10 ms decaying noise bursts with a sharp onset,
      peak ``clap_peak``) at ``clap_times_s`` (default one at ``t0_s + 0.5``)
      and random clicks (1.5 ms decaying 2-5 kHz tones) at ``click_rate_hz``.

    The sum is band limited to :data:`BAND_EDGE_FRACTION` of ``rate_hz``.

    Parameters
    ----------
    t0_s : float
        Reference-clock time of the first sample (s); cover every camera's
        recording (earliest start minus the largest acoustic delay).
    duration_s : float
        Length (s).
    rate_hz : float
        Sampling rate (Hz), e.g. 48000.
    base : BaseMotion
        The table motion (its velocity drives the servo component; the table
        is at rest outside ``base.t_s``).
    seed : int
        Random seed; same inputs give the same samples.
    clap_times_s : sequence of float or None
        Reference-clock times of claps (s).
    click_rate_hz : float
        Mean number of random clicks per second.
    noise_rms, servo_rms, clap_peak : float
        Levels (full scale 1).

    Returns
    -------
    SourceSound
    """
    if duration_s <= 0 or rate_hz <= 0:
        raise ValueError("duration_s and rate_hz must be positive")
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * rate_hz))
    t = t0_s + np.arange(n) / rate_hz
    f_edge = BAND_EDGE_FRACTION * rate_hz

    # noise floor: pink-ish noise + fan hum
    floor = _band_limit(rng.standard_normal(n), rate_hz, 40.0, f_edge, tilt=0.5)
    hum_phase = rng.uniform(0, 2 * np.pi, 3)
    hum = sum(a * np.sin(2 * np.pi * f * t + p) for a, f, p in zip((1.0, 0.5, 0.25), (100.0, 200.0, 300.0), hum_phase))
    floor = floor / max(_rms(floor), 1e-30) + 0.3 * hum / max(_rms(hum), 1e-30)
    floor *= noise_rms / max(_rms(floor), 1e-30)

    # servo / hydraulic: level and whine pitch follow the table speed
    speed = np.interp(t, base.t_s, np.abs(base.velocity_mm_s), left=0.0, right=0.0)
    win = max(1, int(round(0.02 * rate_hz)))
    speed = np.convolve(speed, np.ones(win) / win, mode="same")
    vmax = float(np.max(np.abs(base.velocity_mm_s))) if len(base.velocity_mm_s) else 0.0
    env = 0.05 + 0.95 * (speed / vmax if vmax > 0 else np.zeros_like(speed))
    hiss = _band_limit(rng.standard_normal(n), rate_hz, 200.0, min(8000.0, f_edge))
    hiss /= max(_rms(hiss), 1e-30)
    f_whine = 300.0 + 8.0 * speed
    whine = np.sin(2 * np.pi * np.cumsum(f_whine) / rate_hz + rng.uniform(0, 2 * np.pi))
    servo = servo_rms * env * (0.8 * hiss + 0.6 * np.sqrt(2) * whine)

    # transients
    trans = np.zeros(n)
    if clap_times_s is None:
        clap_times_s = [t0_s + 0.5]
    clap_len = int(0.08 * rate_hz)
    tau_c = np.arange(clap_len) / rate_hz
    for tc in clap_times_s:
        burst = rng.standard_normal(clap_len) * np.exp(-tau_c / 0.010) * (1.0 - np.exp(-tau_c / 0.0002))
        burst *= clap_peak / max(np.max(np.abs(burst)), 1e-30)
        _add_at(trans, burst, (tc - t0_s) * rate_hz)
    n_clicks = rng.poisson(click_rate_hz * duration_s)
    click_len = int(0.012 * rate_hz)
    tau_k = np.arange(click_len) / rate_hz
    for tk, fk, ak in zip(
        rng.uniform(t0_s, t0_s + duration_s, n_clicks),
        rng.uniform(2000.0, min(5000.0, 0.9 * f_edge), n_clicks),
        rng.uniform(0.05, 0.2, n_clicks),
    ):
        click = ak * np.sin(2 * np.pi * fk * tau_k) * np.exp(-tau_k / 0.0015)
        _add_at(trans, click, (tk - t0_s) * rate_hz)
    trans = _band_limit(trans, rate_hz, 100.0, f_edge)

    samples = _band_limit(floor + servo, rate_hz, 20.0, f_edge) + trans
    log.debug("lab sound: %d samples at %g Hz, %d claps, %d clicks", n, rate_hz, len(clap_times_s), n_clicks)
    return SourceSound(t0_s=float(t0_s), rate_hz=float(rate_hz), samples=samples)


def _add_at(dst: np.ndarray, burst: np.ndarray, start: float) -> None:
    """Add ``burst`` into ``dst`` starting at (rounded) sample ``start``, clipped to ``dst``."""
    i0 = int(round(start))
    a, b = max(0, i0), min(len(dst), i0 + len(burst))
    if b > a:
        dst[a:b] += burst[a - i0 : b - i0]


# --------------------------------------------------------------------------- recording


def acoustic_delay_s(source_xyz_mm, mic_xyz_mm, speed_m_s: float = 343.0):
    """Travel time of sound from a source to a microphone.

    Parameters
    ----------
    source_xyz_mm : array_like
        (..., 3) source position (mm).
    mic_xyz_mm : array_like
        (..., 3) microphone position (mm), broadcast against the source.
    speed_m_s : float
        Speed of sound (m/s); 343 m/s in air at 20 degC.

    Returns
    -------
    float or np.ndarray
        (...) delay (s).
    """
    d_mm = np.linalg.norm(np.asarray(mic_xyz_mm, dtype=float) - np.asarray(source_xyz_mm, dtype=float), axis=-1)
    out = d_mm * 1e-3 / speed_m_s
    return float(out) if np.ndim(out) == 0 else out


def record(
    source: SourceSound,
    offset_s: float,
    drift_ppm: float,
    acoustic_delay_s: float,
    gain: float,
    noise_std: float,
    n_samples: int,
    rate_hz: float,
    seed: int,
) -> np.ndarray:
    """What one camera's microphone records.

    Sample j is taken at camera-clock time ``tau_j = j / rate_hz``, i.e. at
    reference time ``t_j = offset_s + tau_j (1 + drift_ppm 1e-6)``, and holds
    the source as emitted at ``t_j - acoustic_delay_s`` (band-limited
    interpolation, exact to ~1e-4 relative and far below a microsecond in
    timing), times ``gain``, plus the camera's own white noise of standard
    deviation ``noise_std``, clipped to [-1, 1] like an ADC. If ``rate_hz`` is
    below the source's rate the interpolation kernel also low-passes at the
    camera's Nyquist frequency (anti-alias).

    Parameters
    ----------
    source : SourceSound
        The lab's sound (silent outside its span).
    offset_s, drift_ppm : float
        The camera's clock: reference time of its sample 0 (s) and rate error.
    acoustic_delay_s : float
        Source-to-microphone travel time (s), see :func:`acoustic_delay_s`.
    gain : float
        Microphone gain (dimensionless).
    noise_std : float
        Camera's own noise (full scale 1).
    n_samples : int
        Number of samples.
    rate_hz : float
        Camera's audio rate (Hz) on its own clock.
    seed : int
        Random seed of the camera's noise.

    Returns
    -------
    np.ndarray
        (n_samples,) float32 recording.
    """
    if n_samples < 0 or rate_hz <= 0:
        raise ValueError("n_samples must be >= 0 and rate_hz positive")
    tau = np.arange(n_samples) / rate_hz
    t_emit = offset_s + tau * (1.0 + drift_ppm * 1e-6) - acoustic_delay_s
    cutoff = min(1.0, rate_hz / source.rate_hz)
    y = gain * source.at(t_emit, cutoff=cutoff)
    if noise_std > 0:
        y = y + noise_std * np.random.default_rng(seed).standard_normal(n_samples)
    return np.clip(y, -1.0, 1.0).astype(np.float32)
