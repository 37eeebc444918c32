"""Structural dynamics of a structure on a shake table: the base-excitation mean model.

A floor's motion relative to the table is, mode by mode, the response of a damped
oscillator to the table's acceleration. :func:`fit_base_excitation` fits that forced
response to measured series given the table's (base tags') measured motion; the smooth
step (:func:`shakecam.fill.base_excitation_mean`) uses it as a deterministic mean, and the
state-space models of :mod:`shakecam.smooth` fill what it leaves (docs/smoothing.md, "The
shake table as the input"). :func:`second_difference` is the three-point acceleration of a
sampled track (also the measure step's exposure correction). Millimetres and seconds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import scipy.interpolate
import scipy.linalg

__all__ = ["BaseExcitationFit", "base_unit_responses", "fit_base_excitation", "forced_response",
           "second_difference"]


def forced_response(t_s: np.ndarray, base_acc_mm_s2: np.ndarray, f_hz: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """Relative displacement of unit-participation oscillators driven by a base acceleration.

    ``x'' + 2 zeta w x' + w^2 x = -a_base(t)``, at rest at ``t_s[0]``, with the input
    linear between samples (first-order hold): exact per step, through the matrix
    exponential of the system augmented by the input and its slope. Irregular steps
    are allowed (one exponential per distinct step).

    Parameters
    ----------
    t_s : (N,)
        Strictly increasing time stamps (s).
    base_acc_mm_s2 : (N,)
        Base acceleration at ``t_s`` (mm/s^2), finite.
    f_hz, zeta : (G,)
        Natural frequencies (Hz) and damping ratios of the oscillators.

    Returns
    -------
    (G, N)
        Each oscillator's relative displacement (mm) per unit participation.
    """
    t = np.asarray(t_s, float)
    u = np.asarray(base_acc_mm_s2, float)
    f = np.atleast_1d(np.asarray(f_hz, float))
    z = np.broadcast_to(np.atleast_1d(np.asarray(zeta, float)), f.shape)
    G, N = f.size, t.size
    if t.ndim != 1 or t.size < 2:
        raise ValueError("t_s: need a 1-D array of at least 2 time stamps")
    dt = np.diff(t)
    if not np.all(dt > 0):
        raise ValueError("t_s: time stamps must be strictly increasing")
    # one exponential per distinct step, the steps taken to 1 ns (a phase error of ~3e-8 rad per
    # step; rounded to 1e-12 s first, as the smoother's clock is)
    dq, iq = np.unique(np.round(np.round(dt, 12), 9), return_inverse=True)
    idx = np.concatenate([[0], iq]).astype(int)
    w = 2.0 * np.pi * f
    M = np.zeros((dq.size, G, 4, 4))
    M[..., 0, 1] = 1.0
    M[..., 1, 0], M[..., 1, 1], M[..., 1, 2] = -w ** 2, -2.0 * z * w, -1.0  # the input: -a_base
    M[..., 2, 3] = 1.0  # the input's slope on the step
    E = scipy.linalg.expm(M * dq[:, None, None, None])[..., :2, :]
    out = np.zeros((G, N))
    x = np.zeros((G, 2))
    for k in range(1, N):
        e = E[idx[k]]
        slope = (u[k] - u[k - 1]) / dq[idx[k]]
        x = np.einsum("gij,gj->gi", e[:, :, :2], x) + e[:, :, 2] * u[k - 1] + e[:, :, 3] * slope
        out[:, k] = x[:, 0]
    return out


def second_difference(t_s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Three-point second derivative of ``y`` (..., N) on the clock ``t_s`` (N,); the ends copy their neighbour."""
    t = np.asarray(t_s, float)
    y = np.asarray(y, float)
    h1, h2 = np.diff(t)[:-1], np.diff(t)[1:]
    out = np.empty_like(y)
    out[..., 1:-1] = 2.0 * ((y[..., 2:] - y[..., 1:-1]) / h2 - (y[..., 1:-1] - y[..., :-2]) / h1) / (h1 + h2)
    out[..., 0], out[..., -1] = out[..., 1], out[..., -2]
    return out


@dataclass
class BaseExcitationFit:
    """A base-excitation mean model of one series: ``base(t) + sum_j gamma_j x_j(t)``.

    Attributes
    ----------
    gamma : (M,)
        Participation of each oscillator in the series (mm per mm of unit response).
    f_hz, zeta : (M,)
        Their natural frequencies (Hz) and damping ratios.
    r2 : float
        Share of the variance of ``y - base`` (observed samples) the forced response explains.
    used : bool
        Whether the mean model is applied (``r2 >= min_r2``).
    """

    gamma: np.ndarray
    f_hz: np.ndarray
    zeta: np.ndarray
    r2: float
    used: bool

    def to_dict(self) -> dict:
        return {"gamma": [float(g) for g in self.gamma], "f_hz": [float(f) for f in self.f_hz],
                "zeta": [float(z) for z in self.zeta], "r2": float(self.r2), "used": bool(self.used)}


def base_unit_responses(t_s: np.ndarray, base_mm: np.ndarray, f_hz: np.ndarray, zeta: np.ndarray,
                        upsample: int = 4) -> np.ndarray:
    """Unit-participation relative responses to a sampled base displacement (:func:`forced_response`).

    The base is a band-limited signal between its samples, not a piecewise-linear one: it is
    interpolated by a cubic spline onto a grid ``upsample`` times finer, differentiated
    twice there, and the oscillators run on that grid. With the second difference of the
    samples themselves (``upsample=1``) the modelled table acceleration has the
    three-point difference's gain ``sinc^2(f / fps)`` and the linear hold's again: a mode
    at 10.5 Hz filmed at 30 fps came out 2.3x too small and 9 % off in shape (a 4 Hz
    mode: 10 %; at 60 fps 3.7 %), against 1.15x and 2.4 % (1.4 %; 1.0 %) on a 4x grid
    (measured against an ODE solution, tests/test_smooth.py).

    Parameters
    ----------
    t_s : (N,)
        Strictly increasing time stamps (s).
    base_mm : (N,)
        Base displacement at ``t_s`` (mm), finite.
    f_hz, zeta : (G,)
        Natural frequencies (Hz) and damping ratios.
    upsample : int
        Fine steps per sample (1: the samples' own second difference).

    Returns
    -------
    (G, N)
        Relative displacement (mm) per unit participation at ``t_s``.
    """
    t = np.asarray(t_s, float)
    b = np.asarray(base_mm, float)
    L = max(int(upsample), 1)
    if L == 1 or t.size < 4:
        return forced_response(t, second_difference(t, b), f_hz, zeta)
    tf = np.interp(np.arange((t.size - 1) * L + 1) / L, np.arange(t.size), t)
    bf = scipy.interpolate.make_interp_spline(t, b, k=3)(tf)
    return forced_response(tf, second_difference(tf, bf), f_hz, zeta)[:, ::L]


def _blocked_cv_ss(C: np.ndarray, y: np.ndarray, obs: np.ndarray, folds: int) -> float:
    """Sum of squared errors of ``y ~ C gamma`` on each of ``folds`` contiguous blocks of the
    observed samples, fitted on the others."""
    idx = np.flatnonzero(obs)
    ss = 0.0
    for blk in np.array_split(idx, folds):
        train = np.ones(idx.size, bool)
        train[np.searchsorted(idx, blk)] = False
        g = np.linalg.lstsq(C[idx[train]], y[idx[train]], rcond=None)[0]
        e = y[blk] - C[blk] @ g
        ss += float(e @ e)
    return ss


def fit_base_excitation(t_s: np.ndarray, y_mm: np.ndarray, base_mm: np.ndarray, f0_hz: float, n_modes: int = 3,
                        zetas: Sequence[float] = (0.005, 0.01, 0.02, 0.03, 0.05, 0.08),
                        f_span: float = 0.15, f_step: float = 0.005, min_gain: float = 0.1,
                        min_r2: float = 0.5, cv_folds: int = 5) -> tuple[list[BaseExcitationFit], np.ndarray]:
    """Least-squares base-excitation mean of series moving with a measured base (shake table).

    A structure on a shake table is driven by the table: its floors' motion relative to
    the table is, mode by mode, the response of a damped oscillator to the table's
    acceleration. Modelled as white forcing (the state-space models alone), that response
    is predictable only a fraction of a period ahead; with the table's measured motion
    as the input it is predictable across any gap, including where the excitation
    changes (the ramp-down and stop of a test, where white forcing fails most). Here
    the modes' forced responses are the series' mean: ``m(t) = base(t) + sum_j gamma_j
    x_j(t)``, ``x_j`` the unit response to ``base''`` (:func:`base_unit_responses`: the
    base splined onto a 4x finer grid). Modes are added greedily: the first near ``f0``
    (``f0 (1 +- f_span)``), each further one above 1.5 x the highest so far, up to 0.4 x
    the sampling rate; each by a coarse grid in ``(f, zeta)`` (steps of ``f_step`` in
    relative frequency, ``zetas``), refined twice by 10x finer grids around the best (near
    resonance the fit is sharp in ``f``: 0.13 % of ``f`` moved the demo roof's residual by
    40 %), the ``gamma`` jointly by least squares. A mode is kept only where it lowers the
    residual sum of squares by at least ``min_gain`` of it, and each mode after the first
    only where it also lowers by ``min_gain`` the error on ``cv_folds`` contiguous blocks of
    the record, each predicted with ``gamma`` fitted on the others. (Fitted on a record
    whose peaks are gaps, a light second mode passed the in-sample test and followed the
    rest, then missed the gaps: the demo's severe virtual gaps went from 0.15 to 0.30 mm.)
    What the mean leaves
    (nonlinearity, the response's start, noise) is for the state-space model of ``y - m``.

    Parameters
    ----------
    t_s : (N,)
        Clock (s).
    y_mm : (B, N)
        Series (mm), NaN = missing.
    base_mm : (N,)
        The base's displacement on the same axis at ``t_s`` (mm), finite.
    f0_hz : float
        Centre of the first mode's search (the record's dominant frequency).
    n_modes : int
        Most modes in the mean.
    min_r2 : float
        The mean is applied only where the forced response explains at least this share
        of the relative motion's variance (else ``mean = NaN`` row and ``used = False``).
    cv_folds : int
        Blocks of the blocked cross-validation of further modes (< 2: in-sample test only).

    Returns
    -------
    fits : list of B BaseExcitationFit
    mean : (B, N)
        The mean model at ``t_s`` (mm); NaN rows where not used.
    """
    t = np.asarray(t_s, float)
    y = np.atleast_2d(np.asarray(y_mm, float))
    base = np.asarray(base_mm, float)
    B, N = y.shape
    obs = np.isfinite(y)
    rel = np.where(obs, y - base, 0.0)
    zg = np.asarray(zetas, float)
    f_max = 0.4 / float(np.median(np.diff(t)))

    def best_of(X: np.ndarray, rows: np.ndarray, target: np.ndarray):
        """Per series b: the best of the candidates rows[b] (indices into X) for target[b], gamma, SS."""
        Xc = X[rows] * obs[:, None, :]  # (B, C, N)
        xx = np.einsum("bcn,bcn->bc", Xc, Xc)
        xy = np.einsum("bcn,bn->bc", Xc, target)
        gam = np.where(xx > 0, xy / np.where(xx > 0, xx, 1.0), 0.0)
        ss = np.sum(target * target, axis=1)[:, None] - gam * xy
        j = np.argmin(ss, axis=1)
        return rows[np.arange(B), j]

    cols: list[list[np.ndarray]] = [[] for _ in range(B)]
    modes: list[list[tuple[float, float]]] = [[] for _ in range(B)]
    gam = [np.zeros(0) for _ in range(B)]
    resid = rel.copy()
    ss_now = np.sum(resid * resid, axis=1)
    active = np.ones(B, bool)
    for m in range(max(int(n_modes), 1)):
        if m == 0:
            fs = f0_hz * (1.0 + np.arange(-f_span, f_span + 0.5 * f_step, f_step))
        else:
            lo = 1.5 * max((max(f for f, _ in md) for md in modes if md), default=f0_hz)
            if lo >= f_max:
                break
            fs = lo * (1.0 + 2 * f_step) ** np.arange(int(np.log(f_max / lo) / np.log1p(2 * f_step)) + 1)
        ff, zz = (v.ravel() for v in np.meshgrid(fs, zg, indexing="ij"))
        g = best_of(base_unit_responses(t, base, ff, zz), np.broadcast_to(np.arange(ff.size), (B, ff.size)), resid)
        fb, zb = ff[g], zz[g]
        for width_f, width_z in ((f_step * (1 if m == 0 else 2), 0.5), (0.1 * f_step, 0.05)):
            # 10x finer grids around each series' best (21 frequencies x 11 damping ratios)
            df = np.linspace(-width_f, width_f, 21)
            dz = np.exp(np.linspace(-width_z, width_z, 11))
            f2 = (fb[:, None, None] * (1.0 + df)[None, :, None] * np.ones_like(dz)).reshape(B, -1)
            z2 = (zb[:, None, None] * np.ones_like(df)[None, :, None] * dz).reshape(B, -1)
            X2 = base_unit_responses(t, base, f2.ravel(), z2.ravel())
            j = best_of(X2, np.arange(f2.size).reshape(B, -1), resid)
            fb, zb = f2.ravel()[j], z2.ravel()[j]
        for b in np.flatnonzero(active):
            C = np.column_stack(cols[b] + [X2[j[b]]])
            sol = np.linalg.lstsq(C[obs[b]], rel[b, obs[b]], rcond=None)[0]
            r = np.where(obs[b], rel[b] - C @ sol, 0.0)
            ss = float(r @ r)
            gains = ss <= (1.0 - min_gain) * ss_now[b]
            if gains and m > 0 and cv_folds > 1:
                # a further mode must also predict blocks of the record it was not fitted on: fitted
                # where gaps took the peaks, a light mode can follow the rest and miss the gaps
                cv_new = _blocked_cv_ss(C, rel[b], obs[b], cv_folds)
                cv_old = _blocked_cv_ss(np.column_stack(cols[b]), rel[b], obs[b], cv_folds)
                gains = cv_new <= (1.0 - min_gain) * cv_old
            if gains:
                cols[b].append(X2[j[b]])
                modes[b].append((float(f2.ravel()[j[b]]), float(z2.ravel()[j[b]])))
                gam[b], resid[b], ss_now[b] = sol, r, ss
            else:
                active[b] = False
        if not active.any():
            break
    fits, mean = [], np.full(y.shape, np.nan)
    for b in range(B):
        ro = rel[b, obs[b]]
        tot = float(np.sum((ro - ro.mean()) ** 2)) if ro.size else 0.0
        r2 = 1.0 - float(ss_now[b]) / tot if tot > 0 and cols[b] else 0.0
        used = bool(r2 >= min_r2 and obs[b].sum() >= 8)
        fits.append(BaseExcitationFit(np.asarray(gam[b], float), np.array([f for f, _ in modes[b]]),
                                      np.array([z for _, z in modes[b]]), r2, used))
        if used:
            mean[b] = base + np.column_stack(cols[b]) @ gam[b]
    return fits, mean
