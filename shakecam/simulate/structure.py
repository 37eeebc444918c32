"""Shear-frame structure, base motions and the exact state-space response.

The simulator's physics core. A lumped-mass shear frame of ``n`` stories sits on
the shake table; story ``i`` (1..n) connects level ``i-1`` to level ``i`` and
level 0 is the table base. The table imposes a base motion along X; the frame's
relative displacements ``u`` (level minus base) obey

    M u'' + C u' + K u = -M 1 a_g(t)

with Rayleigh damping ``C = a M + b K``. :func:`simulate_response` solves this
exactly on the base motion's sample grid (matrix exponential with a first-order
hold on the ground acceleration), so the only approximation is the linear
interpolation of ``a_g`` between grid samples (2 kHz by default).

Units: millimetres, seconds, Hz throughout the motions; masses in kg and
stiffnesses in N/m for the structure (the equations are linear, so the response
in mm follows from the ground acceleration in mm/s^2 unchanged).

Paper replication (Lee et al., GLDD/RTS shake-table paper, section 4): a
three-story aluminium frame, 230 mm stories, 0.66 kg steel plate per floor,
f1 = 5.68 Hz (FE) / 5.15 Hz (experiment), driven by a 15 s up-chirp of
+-10 mm. A *constant* +-10 mm chirp through the first resonance of a linear
2 %-damped frame gives ~200 mm roof displacement, far past the elastic limit;
a real table is velocity limited, and :func:`demo_excitation` limits the table
velocity to 100 mm/s, which keeps the roof at ~60 mm and ~2 m/s near
resonance (see the function's docstring for the numbers).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal

log = logging.getLogger(__name__)

__all__ = [
    "ShearFrame",
    "Modal",
    "BaseMotion",
    "Motion",
    "aluminium_three_story",
    "uniform_frame",
    "upchirp",
    "band_limited_random",
    "sine",
    "demo_excitation",
    "simulate_response",
    "STORY_HEIGHT_MM",
    "PLATE_MASS_KG",
    "FLOOR_SELF_MASS_KG",
]

#: Story height of the paper's aluminium frame (mm).
STORY_HEIGHT_MM = 230.0
#: Steel plate affixed to the centre of each floor in the paper (kg).
PLATE_MASS_KG = 0.66
#: Our estimate of each floor's own mass: a 202 x 204 mm aluminium plate about
#: 3 mm thick (0.33 kg) plus half of the four columns above and below and the
#: connection hardware (~0.09 kg). Not stated in the paper (kg).
FLOOR_SELF_MASS_KG = 0.42


# --------------------------------------------------------------------------- structure


@dataclass
class Modal:
    """Modal parameters of a frame (classical modes of ``K, M``).

    Attributes
    ----------
    frequencies_hz : np.ndarray
        (n,) undamped natural frequencies, ascending (Hz).
    damping_ratios : np.ndarray
        (n,) modal damping ratios (dimensionless) of the Rayleigh damping.
    mode_shapes : np.ndarray
        (n, n) one row per mode, one column per level 1..n; each row scaled so
        its largest-magnitude entry is exactly +1.
    """

    frequencies_hz: np.ndarray
    damping_ratios: np.ndarray
    mode_shapes: np.ndarray

    @property
    def levels(self) -> list[int]:
        """Levels the mode shapes cover: ``[1, ..., n]``."""
        return list(range(1, len(self.frequencies_hz) + 1))

    def to_json_dict(self) -> dict:
        """The contract's ``truth/modal.json`` content.

        Returns
        -------
        dict
            ``{"frequencies_hz": [n], "damping_ratios": [n],
            "mode_shapes": [[n] per mode], "levels": [1..n]}`` of plain floats.
        """
        return {
            "frequencies_hz": [float(f) for f in self.frequencies_hz],
            "damping_ratios": [float(z) for z in self.damping_ratios],
            "mode_shapes": [[float(v) for v in row] for row in self.mode_shapes],
            "levels": self.levels,
        }


@dataclass
class ShearFrame:
    """Lumped-mass shear frame on a shake table.

    Parameters
    ----------
    masses_kg : np.ndarray
        (n,) lumped mass of levels 1..n (kg).
    stiffnesses_n_per_m : np.ndarray
        (n,) lateral stiffness of stories 1..n (N/m); story ``i`` connects
        level ``i-1`` to level ``i``, level 0 being the table base.
    damping_ratio : float
        Rayleigh damping ratio imposed at modes 1 and 2 (a single-story frame
        gets mass-proportional damping with this ratio at its only mode).
    """

    masses_kg: np.ndarray
    stiffnesses_n_per_m: np.ndarray
    damping_ratio: float = 0.02

    def __post_init__(self) -> None:
        self.masses_kg = np.atleast_1d(np.asarray(self.masses_kg, dtype=float))
        self.stiffnesses_n_per_m = np.atleast_1d(np.asarray(self.stiffnesses_n_per_m, dtype=float))
        if self.masses_kg.ndim != 1 or self.masses_kg.shape != self.stiffnesses_n_per_m.shape:
            raise ValueError("masses_kg and stiffnesses_n_per_m must be 1-D arrays of equal length")
        if len(self.masses_kg) == 0:
            raise ValueError("a frame needs at least one story")
        if np.any(self.masses_kg <= 0) or np.any(self.stiffnesses_n_per_m <= 0):
            raise ValueError("masses and stiffnesses must be positive")
        if not 0.0 <= self.damping_ratio < 1.0:
            raise ValueError("damping_ratio must be in [0, 1)")

    @property
    def n_stories(self) -> int:
        """Number of stories (= number of moving levels)."""
        return len(self.masses_kg)

    def mass_matrix(self) -> np.ndarray:
        """(n, n) diagonal mass matrix (kg)."""
        return np.diag(self.masses_kg)

    def stiffness_matrix(self) -> np.ndarray:
        """(n, n) tridiagonal stiffness matrix of the relative displacements (N/m)."""
        k = self.stiffnesses_n_per_m
        n = len(k)
        K = np.zeros((n, n))
        for i in range(n):
            K[i, i] += k[i]
            if i + 1 < n:
                K[i, i] += k[i + 1]
                K[i, i + 1] = K[i + 1, i] = -k[i + 1]
        return K

    def _undamped_eig(self) -> tuple[np.ndarray, np.ndarray]:
        """Angular frequencies (n,) rad/s and mass-normalised modes (n, n) as columns."""
        lam, phi = scipy.linalg.eigh(self.stiffness_matrix(), self.mass_matrix())
        return np.sqrt(lam), phi

    def rayleigh_coefficients(self) -> tuple[float, float]:
        """Rayleigh coefficients ``(a, b)`` of ``C = a M + b K``.

        Returns
        -------
        a : float
            Mass-proportional coefficient (1/s).
        b : float
            Stiffness-proportional coefficient (s).
        """
        w, _ = self._undamped_eig()
        z = self.damping_ratio
        if len(w) == 1:
            return 2.0 * z * w[0], 0.0
        w1, w2 = w[0], w[1]
        return 2.0 * z * w1 * w2 / (w1 + w2), 2.0 * z / (w1 + w2)

    def damping_matrix(self) -> np.ndarray:
        """(n, n) Rayleigh damping matrix ``a M + b K`` (N s/m)."""
        a, b = self.rayleigh_coefficients()
        return a * self.mass_matrix() + b * self.stiffness_matrix()

    def modes(self) -> Modal:
        """Natural frequencies, modal damping ratios and mode shapes.

        Returns
        -------
        Modal
            Frequencies (n,) Hz ascending, damping ratios (n,)
            ``a / (2 w) + b w / 2``, shapes (n, n) one row per mode with the
            largest-magnitude entry +1.
        """
        w, phi = self._undamped_eig()
        a, b = self.rayleigh_coefficients()
        shapes = phi.T.copy()
        for row in shapes:
            row /= row[np.argmax(np.abs(row))]
        return Modal(
            frequencies_hz=w / (2.0 * np.pi),
            damping_ratios=a / (2.0 * w) + b * w / 2.0,
            mode_shapes=shapes,
        )


def uniform_frame(n_stories: int, mass_kg: float, f1_hz: float, damping_ratio: float = 0.02) -> ShearFrame:
    """Frame of equal floor masses and equal story stiffnesses with a given f1.

    For a uniform shear frame the natural frequencies are known in closed form,
    ``w_r = 2 sqrt(k / m) sin((2 r - 1) pi / (2 (2 n + 1)))``, so the story
    stiffness giving ``f1_hz`` is exact.

    Parameters
    ----------
    n_stories : int
        Number of stories n >= 1.
    mass_kg : float
        Mass of every level 1..n (kg).
    f1_hz : float
        Wanted first natural frequency (Hz).
    damping_ratio : float
        Rayleigh damping ratio at modes 1 and 2.

    Returns
    -------
    ShearFrame
    """
    if n_stories < 1:
        raise ValueError("n_stories must be >= 1")
    s = np.sin(np.pi / (2.0 * (2 * n_stories + 1)))
    w1 = 2.0 * np.pi * f1_hz
    k = mass_kg * (w1 / (2.0 * s)) ** 2
    return ShearFrame(
        masses_kg=np.full(n_stories, float(mass_kg)),
        stiffnesses_n_per_m=np.full(n_stories, float(k)),
        damping_ratio=damping_ratio,
    )


def aluminium_three_story(f1_hz: float = 5.5, damping_ratio: float = 0.02) -> ShearFrame:
    """The paper's three-story aluminium frame as a uniform shear frame.

    Three stories of 230 mm (:data:`STORY_HEIGHT_MM`), each floor carrying the
    paper's 0.66 kg steel plate plus an estimated floor self-mass of 0.42 kg
    (1.08 kg per level), uniform story stiffness chosen so that the first
    natural frequency is ``f1_hz`` (default 5.5 Hz, between the paper's FE
    5.68 Hz and experimental 5.15 Hz). With f1 = 5.5 Hz the uniform frame has
    f2 = 15.41 Hz and f3 = 22.27 Hz (paper FE: 5.68 / 16.06 / 23.18-23.48 Hz,
    the same 1 : 2.8 : 4.1 ratios). Story stiffness 6.51 kN/m.

    Parameters
    ----------
    f1_hz : float
        First natural frequency (Hz).
    damping_ratio : float
        Rayleigh damping ratio at modes 1 and 2 (default 2 %).

    Returns
    -------
    ShearFrame
    """
    return uniform_frame(3, PLATE_MASS_KG + FLOOR_SELF_MASS_KG, f1_hz, damping_ratio)


# --------------------------------------------------------------------------- base motions


@dataclass
class BaseMotion:
    """Table base motion along X on a uniform fine time grid (reference clock).

    Attributes
    ----------
    t_s : np.ndarray
        (N,) uniformly spaced times (s).
    displacement_mm : np.ndarray
        (N,) base displacement from its rest position (mm).
    velocity_mm_s : np.ndarray
        (N,) exact (analytic) base velocity (mm/s).
    acceleration_mm_s2 : np.ndarray
        (N,) exact (analytic) base acceleration (mm/s^2).
    """

    t_s: np.ndarray
    displacement_mm: np.ndarray
    velocity_mm_s: np.ndarray
    acceleration_mm_s2: np.ndarray

    @property
    def dt_s(self) -> float:
        """Grid spacing (s)."""
        return float(self.t_s[1] - self.t_s[0])

    @property
    def fs_hz(self) -> float:
        """Grid sampling rate (Hz)."""
        return 1.0 / self.dt_s


def _time_grid(start_s: float, duration_s: float, end_s: float | None, fs_hz: float) -> np.ndarray:
    """Grid from 0 to ``end_s`` (default ``start_s + duration_s``) at ``fs_hz``."""
    if duration_s <= 0 or fs_hz <= 0 or start_s < 0:
        raise ValueError("duration_s and fs_hz must be positive and start_s >= 0")
    stop = start_s + duration_s if end_s is None else float(end_s)
    if stop < start_s + duration_s - 1e-12:
        raise ValueError("end_s must be >= start_s + duration_s")
    n = int(round(stop * fs_hz)) + 1
    return np.arange(n) / fs_hz


def _taper(tau_s: np.ndarray, duration_s: float, taper_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth C2 cosine taper window ``w`` and its first two time derivatives.

    Rises over ``[0, taper_s]`` as ``w(x) = x - sin(2 pi x) / (2 pi)``
    (``x = tau / taper_s``), whose derivative ``(1 - cos 2 pi x) / taper_s`` is a
    raised cosine, so ``w, w', w''`` are continuous everywhere and ``w' = w'' = 0``
    at both ends of the ramp; falls symmetrically over the last ``taper_s``;
    zero outside ``[0, duration_s]``.

    Parameters
    ----------
    tau_s : np.ndarray
        (N,) time since the start of the excitation (s).
    duration_s, taper_s : float
        Excitation length and ramp length (s); ``taper_s <= duration_s / 2``.

    Returns
    -------
    w, dw, d2w : np.ndarray
        (N,) window (1), its derivative (1/s) and second derivative (1/s^2).
    """
    w = np.where((tau_s >= 0) & (tau_s <= duration_s), 1.0, 0.0)
    dw = np.zeros_like(tau_s)
    d2w = np.zeros_like(tau_s)
    if taper_s <= 0:
        return w, dw, d2w
    if taper_s > duration_s / 2:
        raise ValueError("taper_s must be at most duration_s / 2")
    T = taper_s
    for sign, x in ((1.0, tau_s / T), (-1.0, (duration_s - tau_s) / T)):
        m = (x >= 0) & (x < 1)
        xm = x[m]
        w[m] = xm - np.sin(2 * np.pi * xm) / (2 * np.pi)
        # d/dtau = sign / T * d/dx
        dw[m] = sign * (1.0 - np.cos(2 * np.pi * xm)) / T
        d2w[m] = 2 * np.pi * np.sin(2 * np.pi * xm) / T**2
    return w, dw, d2w


def _windowed(tau_s, duration_s, taper_s, s, ds, d2s):
    """Product rule: ``w s`` and its first two derivatives."""
    w, dw, d2w = _taper(tau_s, duration_s, taper_s)
    d = w * s
    v = dw * s + w * ds
    a = d2w * s + 2 * dw * ds + w * d2s
    return d, v, a


def _limit_velocity(d, v, a, max_velocity_mm_s):
    """Scale a motion down uniformly if its peak |velocity| exceeds the limit."""
    if max_velocity_mm_s is None:
        return d, v, a
    peak = float(np.max(np.abs(v))) if len(v) else 0.0
    if peak > max_velocity_mm_s:
        g = max_velocity_mm_s / peak
        log.debug("velocity limit: scaling motion by %.6f (peak %.3f mm/s)", g, peak)
        return d * g, v * g, a * g
    return d, v, a


def upchirp(
    duration_s: float,
    f_start_hz: float,
    f_end_hz: float,
    amplitude_mm: float,
    max_velocity_mm_s: float | None = None,
    start_s: float = 0.0,
    end_s: float | None = None,
    fs_hz: float = 2000.0,
    taper_s: float = 0.5,
    corner_sharpness: float = 4.0,
) -> BaseMotion:
    """Linear-frequency up-chirp of the table, optionally velocity limited.

    On ``tau = t - start_s`` in ``[0, duration_s]`` the displacement is
    ``w(tau) A(tau) sin(phi(tau))`` with the linear sweep
    ``phi = 2 pi (f0 tau + (f1 - f0) tau^2 / (2 D))``, the C2 taper ``w`` of
    :func:`_taper` (``taper_s`` at each end) and amplitude

        A = amplitude_mm / (1 + (f / f_c)^p)^(1/p),  f_c = vmax / (2 pi amplitude_mm)

    with ``p = corner_sharpness``: constant ``amplitude_mm`` below the corner
    frequency ``f_c``, tending to a constant velocity amplitude ``vmax`` above
    it (a real table is velocity limited). Velocity and acceleration are the
    exact derivatives of this expression. If the exact peak |velocity| still
    exceeds ``max_velocity_mm_s`` (the taper and the amplitude's slope add a
    little), the whole motion is scaled down to meet it. The base is at rest
    before ``start_s`` and from ``start_s + duration_s`` to ``end_s``
    (a free-vibration tail); displacement, velocity and acceleration start and
    end at exactly zero.

    Parameters
    ----------
    duration_s : float
        Length of the excitation D (s).
    f_start_hz, f_end_hz : float
        Instantaneous frequency at ``tau = 0`` and ``tau = D`` (Hz).
    amplitude_mm : float
        Displacement amplitude below the corner frequency (mm).
    max_velocity_mm_s : float or None
        Table velocity limit (mm/s); None for a constant-amplitude chirp.
    start_s : float
        Reference-clock time the excitation starts (s); the grid starts at 0.
    end_s : float or None
        End of the grid (s), default ``start_s + duration_s``.
    fs_hz : float
        Grid rate (Hz).
    taper_s : float
        Ramp length at each end (s).
    corner_sharpness : float
        Exponent p of the amplitude's corner (larger: closer to a hard min()).

    Returns
    -------
    BaseMotion
    """
    if f_start_hz < 0 or f_end_hz < 0:
        raise ValueError("chirp frequencies must be >= 0")
    if corner_sharpness < 2:
        raise ValueError("corner_sharpness must be >= 2")
    if max_velocity_mm_s is not None and max_velocity_mm_s <= 0:
        raise ValueError("max_velocity_mm_s must be positive")
    t = _time_grid(start_s, duration_s, end_s, fs_hz)
    tau = t - start_s
    D = duration_s
    tc = np.clip(tau, 0.0, D)
    rate = (f_end_hz - f_start_hz) / D  # Hz/s
    f = f_start_hz + rate * tc
    phi = 2 * np.pi * (f_start_hz * tc + 0.5 * rate * tc**2)
    dphi = 2 * np.pi * f
    d2phi = 2 * np.pi * rate
    A0 = float(amplitude_mm)
    if max_velocity_mm_s is None:
        A = np.full_like(tc, A0)
        dA = np.zeros_like(tc)
        d2A = np.zeros_like(tc)
    else:
        p = float(corner_sharpness)
        fc = max_velocity_mm_s / (2 * np.pi * A0)
        r = f / fc  # >= 0
        g = 1.0 + r**p
        A = A0 * g ** (-1.0 / p)
        # exact dA/df and d2A/df2
        dA_df = -A0 / fc * g ** (-1.0 / p - 1.0) * r ** (p - 1.0)
        d2A_df2 = (A0 / fc**2) * (
            (1.0 + p) * g ** (-1.0 / p - 2.0) * r ** (2.0 * p - 2.0) - (p - 1.0) * g ** (-1.0 / p - 1.0) * r ** (p - 2.0)
        )
        dA = dA_df * rate
        d2A = d2A_df2 * rate**2
    sn, cs = np.sin(phi), np.cos(phi)
    s = A * sn
    ds = dA * sn + A * dphi * cs
    d2s = d2A * sn + 2 * dA * dphi * cs + A * d2phi * cs - A * dphi**2 * sn
    d, v, a = _windowed(tau, D, taper_s, s, ds, d2s)
    d, v, a = _limit_velocity(d, v, a, max_velocity_mm_s)
    return BaseMotion(t_s=t, displacement_mm=d, velocity_mm_s=v, acceleration_mm_s2=a)


def sine(
    duration_s: float,
    f_hz: float,
    amplitude_mm: float,
    start_s: float = 0.0,
    end_s: float | None = None,
    fs_hz: float = 2000.0,
    taper_s: float = 0.5,
    phase_rad: float = 0.0,
) -> BaseMotion:
    """Tapered harmonic base motion ``w(tau) amplitude sin(2 pi f tau + phase)``.

    Parameters
    ----------
    duration_s : float
        Excitation length (s).
    f_hz : float
        Frequency (Hz).
    amplitude_mm : float
        Amplitude between the tapers (mm).
    start_s, end_s, fs_hz, taper_s
        As in :func:`upchirp`.
    phase_rad : float
        Phase at ``tau = 0`` (rad); with a nonzero phase and ``taper_s = 0``
        the motion starts with a jump.

    Returns
    -------
    BaseMotion
    """
    t = _time_grid(start_s, duration_s, end_s, fs_hz)
    tau = t - start_s
    w0 = 2 * np.pi * f_hz
    arg = w0 * np.clip(tau, 0.0, duration_s) + phase_rad
    s = amplitude_mm * np.sin(arg)
    ds = amplitude_mm * w0 * np.cos(arg)
    d2s = -(w0**2) * s
    d, v, a = _windowed(tau, duration_s, taper_s, s, ds, d2s)
    return BaseMotion(t_s=t, displacement_mm=d, velocity_mm_s=v, acceleration_mm_s2=a)


def band_limited_random(
    duration_s: float,
    f_low_hz: float,
    f_high_hz: float,
    rms_mm: float,
    seed: int,
    start_s: float = 0.0,
    end_s: float | None = None,
    fs_hz: float = 2000.0,
    taper_s: float = 0.5,
    max_velocity_mm_s: float | None = None,
) -> BaseMotion:
    """Band-limited random base motion: a random-phase multisine.

    A sum of sinusoids at every frequency ``k / duration_s`` inside
    ``[f_low_hz, f_high_hz]`` with equal amplitudes (flat displacement
    spectrum) and phases uniform from ``numpy.random.default_rng(seed)``,
    scaled so that the untapered displacement has RMS ``rms_mm``, then tapered
    as in :func:`upchirp`. Velocity and acceleration are the exact derivatives.

    Parameters
    ----------
    duration_s : float
        Excitation length (s).
    f_low_hz, f_high_hz : float
        Band (Hz), ``0 < f_low_hz < f_high_hz``.
    rms_mm : float
        RMS displacement before tapering (mm).
    seed : int
        Random seed.
    start_s, end_s, fs_hz, taper_s
        As in :func:`upchirp`.
    max_velocity_mm_s : float or None
        If given, the whole motion is scaled down so its |velocity| stays below.

    Returns
    -------
    BaseMotion
    """
    if not 0 < f_low_hz < f_high_hz:
        raise ValueError("need 0 < f_low_hz < f_high_hz")
    rng = np.random.default_rng(seed)
    t = _time_grid(start_s, duration_s, end_s, fs_hz)
    tau = t - start_s
    tc = np.clip(tau, 0.0, duration_s)
    k = np.arange(int(np.ceil(f_low_hz * duration_s)), int(np.floor(f_high_hz * duration_s)) + 1)
    if len(k) == 0:
        k = np.array([max(1, int(round(0.5 * (f_low_hz + f_high_hz) * duration_s)))])
    freqs_hz = k / duration_s
    phases = rng.uniform(0.0, 2 * np.pi, len(freqs_hz))
    amp = rms_mm * np.sqrt(2.0 / len(freqs_hz))
    s = np.zeros_like(tc)
    ds = np.zeros_like(tc)
    d2s = np.zeros_like(tc)
    for f, ph in zip(freqs_hz, phases):
        w0 = 2 * np.pi * f
        arg = w0 * tc + ph
        sn = np.sin(arg)
        s += amp * sn
        ds += amp * w0 * np.cos(arg)
        d2s -= amp * w0**2 * sn
    d, v, a = _windowed(tau, duration_s, taper_s, s, ds, d2s)
    d, v, a = _limit_velocity(d, v, a, max_velocity_mm_s)
    return BaseMotion(t_s=t, displacement_mm=d, velocity_mm_s=v, acceleration_mm_s2=a)


def demo_excitation(
    f1_hz: float = 5.5,
    start_s: float = 2.0,
    duration_s: float = 15.0,
    tail_s: float = 5.0,
    f_start_hz: float = 0.5,
    resonance_at_s: float = 13.5,
    amplitude_mm: float = 10.0,
    max_velocity_mm_s: float = 100.0,
    fs_hz: float = 2000.0,
    taper_s: float = 0.5,
) -> BaseMotion:
    """The demo's paper-like excitation: velocity-limited 15 s up-chirp + tail.

    A linear up-chirp from ``f_start_hz`` whose instantaneous frequency reaches
    ``f1_hz`` at ``resonance_at_s`` after the excitation start, i.e.
    ``f_end = f_start + (f1 - f_start) duration / resonance_at``
    (6.056 Hz for the defaults), +-``amplitude_mm`` limited to
    ``max_velocity_mm_s`` table velocity (corner at 1.59 Hz for the defaults),
    followed by ``tail_s`` of free vibration. The response of a 2 %-damped
    mode lags the sweep: with the defaults (sweep rate 0.37 Hz/s, f_end =
    6.056 Hz for f1 = 5.5 Hz) the roof of :func:`aluminium_three_story` peaks
    ~14.6 s after the excitation start at ~60 mm and ~2.1 m/s (a
    constant-amplitude +-10 mm chirp would give ~190 mm); peak roof / 2nd /
    1st floor speeds are ~0.95 / 0.79 / 0.48 m/s in 12-13 s, ~1.8 / 1.4 / 0.8
    m/s in 13-14 s and ~2.1 / 1.7 / 0.9 m/s in 14-15 s. The excitation starts at
    ``start_s`` on the reference clock so that the structure is at rest in the
    campaign's rest window (e.g. [0, 1] s). The paper's mild / medium / severe
    blur windows are 12-13, 13-14 and 14-15 s after the excitation start.

    Parameters
    ----------
    f1_hz : float
        First natural frequency of the frame the chirp is designed for (Hz).
    start_s, duration_s, tail_s : float
        Excitation start, length and free-vibration tail (s).
    f_start_hz : float
        Initial frequency (Hz).
    resonance_at_s : float
        Time after the excitation start at which the sweep passes ``f1_hz`` (s).
    amplitude_mm, max_velocity_mm_s, fs_hz, taper_s
        As in :func:`upchirp`.

    Returns
    -------
    BaseMotion
        On ``[0, start_s + duration_s + tail_s]`` at ``fs_hz``.
    """
    f_end_hz = f_start_hz + (f1_hz - f_start_hz) * duration_s / resonance_at_s
    return upchirp(
        duration_s,
        f_start_hz,
        f_end_hz,
        amplitude_mm,
        max_velocity_mm_s=max_velocity_mm_s,
        start_s=start_s,
        end_s=start_s + duration_s + tail_s,
        fs_hz=fs_hz,
        taper_s=taper_s,
    )


# --------------------------------------------------------------------------- response


@dataclass
class Motion:
    """Absolute X motion of every level of the frame (level 0 = table base).

    Attributes
    ----------
    t_s : np.ndarray
        (N,) uniform time grid, reference clock (s).
    levels_mm : np.ndarray
        (N, n+1) absolute X displacement from rest of levels 0 (base) .. n (mm).
    velocities_mm_s : np.ndarray
        (N, n+1) absolute X velocity of levels 0 .. n (mm/s).
    accelerations_mm_s2 : np.ndarray or None
        (N, n+1) absolute X acceleration of levels 0 .. n (mm/s^2), if known.
    """

    t_s: np.ndarray
    levels_mm: np.ndarray
    velocities_mm_s: np.ndarray
    accelerations_mm_s2: np.ndarray | None = field(default=None)

    @property
    def n_levels(self) -> int:
        """Number of levels including the base (n + 1)."""
        return self.levels_mm.shape[1]

    def _locate(self, t_s) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Interval index (M,), normalised position in it (M,), clip mask, step."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float)).ravel()
        t0 = self.t_s[0]
        h = float(self.t_s[1] - self.t_s[0])
        n = len(self.t_s)
        x = (t - t0) / h
        outside = (x < 0) | (x > n - 1)
        xc = np.clip(x, 0.0, n - 1)
        i = np.minimum(np.floor(xc).astype(np.int64), n - 2)
        s = xc - i
        return i, s, outside, h

    def displacement_mm(self, t_s) -> np.ndarray:
        """Displacement of all levels at arbitrary reference-clock times.

        Cubic Hermite interpolation between grid samples using the exact
        velocities (error ~ h^4 x'''' / 384, ~1e-8 mm at 2 kHz). Outside the
        grid the end values are held.

        Parameters
        ----------
        t_s : array_like
            (M,) query times, reference clock (s); a scalar counts as (1,).

        Returns
        -------
        np.ndarray
            (M, n+1) displacement of levels 0..n (mm).
        """
        i, s, _, h = self._locate(t_s)
        s = s[:, None]
        s2 = s * s
        s3 = s2 * s
        h00 = 2 * s3 - 3 * s2 + 1
        h10 = s3 - 2 * s2 + s
        h01 = -2 * s3 + 3 * s2
        h11 = s3 - s2
        x, v = self.levels_mm, self.velocities_mm_s
        return h00 * x[i] + h10 * h * v[i] + h01 * x[i + 1] + h11 * h * v[i + 1]

    def velocity_mm_s(self, t_s) -> np.ndarray:
        """Velocity of all levels at arbitrary reference-clock times.

        The derivative of the cubic Hermite interpolant of
        :meth:`displacement_mm` (consistent with it); zero outside the grid.

        Parameters
        ----------
        t_s : array_like
            (M,) query times, reference clock (s).

        Returns
        -------
        np.ndarray
            (M, n+1) velocity of levels 0..n (mm/s).
        """
        i, s, outside, h = self._locate(t_s)
        s = s[:, None]
        s2 = s * s
        d00 = (6 * s2 - 6 * s) / h
        d10 = 3 * s2 - 4 * s + 1
        d01 = (-6 * s2 + 6 * s) / h
        d11 = 3 * s2 - 2 * s
        x, v = self.levels_mm, self.velocities_mm_s
        out = d00 * x[i] + d10 * v[i] + d01 * x[i + 1] + d11 * v[i + 1]
        out[outside] = 0.0
        return out

    def time_of_peak_response(self, level: int, relative: bool = False) -> float:
        """Time of the largest |displacement| of one level (grid resolution).

        Parameters
        ----------
        level : int
            Level 0 (base) .. n.
        relative : bool
            If True, use the displacement relative to the base (drift of the
            level over the table) instead of the absolute one.

        Returns
        -------
        float
            Reference-clock time (s).
        """
        x = self.levels_mm[:, level]
        if relative:
            x = x - self.levels_mm[:, 0]
        return float(self.t_s[int(np.argmax(np.abs(x)))])

    def peak(self, level: int, t_from_s: float = -np.inf, t_to_s: float = np.inf) -> tuple[float, float]:
        """Peak |displacement| and peak |velocity| of a level in a time window.

        Parameters
        ----------
        level : int
            Level 0 .. n.
        t_from_s, t_to_s : float
            Window on the reference clock (s), inclusive.

        Returns
        -------
        (float, float)
            Peak |displacement| (mm) and peak |velocity| (mm/s); NaN if empty.
        """
        m = (self.t_s >= t_from_s) & (self.t_s <= t_to_s)
        if not np.any(m):
            return float("nan"), float("nan")
        return (
            float(np.max(np.abs(self.levels_mm[m, level]))),
            float(np.max(np.abs(self.velocities_mm_s[m, level]))),
        )


def state_space(frame: ShearFrame) -> tuple[np.ndarray, np.ndarray]:
    """Continuous state-space model of the relative motion.

    State ``x = [u, u']`` (2n,), input the ground acceleration ``a_g``:
    ``x' = A x + B a_g`` with ``A = [[0, I], [-M^-1 K, -M^-1 C]]``,
    ``B = [0, -1]``.

    Returns
    -------
    A : np.ndarray
        (2n, 2n) system matrix (1/s, 1/s^2 blocks).
    B : np.ndarray
        (2n,) input vector.
    """
    n = frame.n_stories
    Minv = np.diag(1.0 / frame.masses_kg)
    A = np.zeros((2 * n, 2 * n))
    A[:n, n:] = np.eye(n)
    A[n:, :n] = -Minv @ frame.stiffness_matrix()
    A[n:, n:] = -Minv @ frame.damping_matrix()
    B = np.zeros(2 * n)
    B[n:] = -1.0
    return A, B


def foh_discretise(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact discretisation with a first-order hold on the input.

    For an input linear between samples,
    ``x[k+1] = Phi x[k] + G0 u[k] + G1 u[k+1]`` exactly, from the matrix
    exponential of the augmented matrix ``[[A, B, 0], [0, 0, 1/h], [0, 0, 0]] h``.

    Parameters
    ----------
    A : np.ndarray
        (m, m) system matrix.
    B : np.ndarray
        (m,) input vector.
    dt_s : float
        Step h (s).

    Returns
    -------
    Phi : np.ndarray
        (m, m) state transition over one step.
    G0, G1 : np.ndarray
        (m,) input vectors for ``u[k]`` and ``u[k+1]``.
    """
    m = A.shape[0]
    Z = np.zeros((m + 2, m + 2))
    Z[:m, :m] = A * dt_s
    Z[:m, m] = B * dt_s
    Z[m, m + 1] = 1.0
    E = scipy.linalg.expm(Z)
    Phi = E[:m, :m]
    Gam1 = E[:m, m]
    Gam2 = E[:m, m + 1]
    return Phi, Gam1 - Gam2, Gam2


def _propagate(Phi: np.ndarray, G0: np.ndarray, G1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Run ``x[k+1] = Phi x[k] + G0 u[k] + G1 u[k+1]`` from ``x[0] = 0``.

    Diagonalises ``Phi`` and runs one complex first-order recursion per mode
    with :func:`scipy.signal.lfilter` (fast); falls back to a plain loop if
    ``Phi``'s eigenvectors are ill-conditioned (near-defective system).

    Returns
    -------
    np.ndarray
        (N, m) states.
    """
    lam, V = np.linalg.eig(Phi)
    if np.linalg.cond(V) < 1e8:
        Vinv = np.linalg.inv(V)
        g0 = Vinv @ G0
        g1 = Vinv @ G1
        q = np.empty((len(u), len(lam)), dtype=complex)
        uc = u.astype(complex)
        for j in range(len(lam)):
            # y[k] = g1 u[k] + g0 u[k-1] + lam y[k-1], with y[0] = 0
            q[:, j], _ = scipy.signal.lfilter([g1[j], g0[j]], [1.0, -lam[j]], uc, zi=[-g1[j] * uc[0]])
        return (q @ V.T).real
    log.debug("state transition near defective: propagating with a loop")
    x = np.zeros((len(u), Phi.shape[0]))
    for k in range(len(u) - 1):
        x[k + 1] = Phi @ x[k] + G0 * u[k] + G1 * u[k + 1]
    return x


def simulate_response(frame: ShearFrame, base: BaseMotion) -> Motion:
    """Exact linear response of the frame to a base motion, on the base grid.

    Solves ``M u'' + C u' + K u = -M 1 a_g`` for the relative displacements
    from rest at ``base.t_s[0]`` with the ground acceleration linear between
    samples (exact first-order-hold discretisation, :func:`foh_discretise`).
    Absolute motion of level i = base + relative.

    Parameters
    ----------
    frame : ShearFrame
        The structure (n stories).
    base : BaseMotion
        Table motion on a uniform grid (N,); the frame is at rest at its first
        sample.

    Returns
    -------
    Motion
        (N, n+1) absolute displacements, velocities and accelerations of
        levels 0 (base) .. n.
    """
    n = frame.n_stories
    A, B = state_space(frame)
    Phi, G0, G1 = foh_discretise(A, B, base.dt_s)
    ag = np.asarray(base.acceleration_mm_s2, dtype=float)
    x = _propagate(Phi, G0, G1, ag)
    u, du = x[:, :n], x[:, n:]
    # relative acceleration from the equation of motion; absolute = relative + a_g
    ddu = x @ A[n:, :].T - ag[:, None]
    levels = np.column_stack([base.displacement_mm, base.displacement_mm[:, None] + u])
    vel = np.column_stack([base.velocity_mm_s, base.velocity_mm_s[:, None] + du])
    acc = np.column_stack([ag, ag[:, None] + ddu])
    return Motion(t_s=np.asarray(base.t_s, dtype=float), levels_mm=levels, velocities_mm_s=vel, accelerations_mm_s2=acc)


def add_impacts(frame: ShearFrame, motion: Motion, impacts: list[tuple[float, int, float]]) -> Motion:
    """Add the free response to hammer taps (an impact test) to a motion, by superposition.

    A tap on level ``i`` (1..n) at ``t_s`` changes that level's velocity by
    ``delta_velocity_mm_s`` (an impulse of mass * dv); the linear frame then rings in
    all its modes, which is how labs excite the higher modes for identification.
    Exact: the tap's state is propagated with the matrix exponential on the grid.

    impacts: [(t_s, level, delta_velocity_mm_s), ...]. The base is not affected.
    """
    n = frame.n_stories
    A, _ = state_space(frame)
    t = np.asarray(motion.t_s, dtype=float)
    dt = float(t[1] - t[0])
    Phi = scipy.linalg.expm(A * dt)
    levels = motion.levels_mm.copy()
    vel = motion.velocities_mm_s.copy()
    acc = None if motion.accelerations_mm_s2 is None else motion.accelerations_mm_s2.copy()
    for t_imp, level, dv in impacts:
        if not 1 <= int(level) <= n:
            raise ValueError(f"impact level must be 1..{n}, got {level}")
        k0 = int(np.searchsorted(t, t_imp))
        if k0 >= len(t):
            continue
        x = np.zeros(2 * n)
        x[n + int(level) - 1] = float(dv)
        states = np.empty((len(t) - k0, 2 * n))
        for j in range(len(t) - k0):
            states[j] = x
            x = Phi @ x
        levels[k0:, 1:] += states[:, :n]
        vel[k0:, 1:] += states[:, n:]
        if acc is not None:
            acc[k0:, 1:] += states @ A[n:, :].T
    return Motion(t_s=t, levels_mm=levels, velocities_mm_s=vel, accelerations_mm_s2=acc)
