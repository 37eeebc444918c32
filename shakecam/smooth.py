"""Kalman filter and Rauch-Tung-Striebel smoother over incomplete displacement records.

Per tracked tag and axis, the measured displacement ``y_k`` (mm) at reference-clock
time ``t_k`` (s) is modelled as a linear-Gaussian state-space model (paper Eq. 9-10)

    x_k = A(dt_k) x_{k-1} + w_k,   w_k ~ N(0, Q(dt_k)),   dt_k = t_k - t_{k-1}
    y_k = H x_k + e_k,             e_k ~ N(0, R),         R = diag(r_1 .. r_V)

with one observation entry per camera view (multi-view fusion: each view has its own
noise variance ``r_v``; any subset of views may be missing, NaN). A missing entry gets
no correction step (paper section 3.3); the RTS smoother (Eq. 16-20) then uses the
whole record. Everything is in millimetres and seconds.

Process models (see docs/smoothing.md for the equations):

* ``paper_cv``    -- the paper's constant velocity, ``A = [[1, dt], [0, 1]]``,
  ``Q = diag(0.5, 0.5)`` per step, ``R = 0.1 mm^2``, ``x0 = 0`` (section 5.3).
* ``wna``         -- white-noise acceleration (continuous CV), ``Q = q [[dt^3/3, dt^2/2],
  [dt^2/2, dt]]``, ``q`` in mm^2/s^3.
* ``wnj``         -- white-noise jerk (constant acceleration), ``q`` in mm^2/s^5.
* ``oscillators`` -- a bank of damped oscillators at the structure's modes, each driven
  by white noise of intensity ``q_i`` (mm^2/s^3), observed as the sum of the modal
  displacements plus an optional slowly drifting offset (random walk, mm^2/s).
  Discretised exactly for every ``dt``: closed-form transition matrix and
  ``Q = P_inf - A P_inf A^T`` (stationary covariance identity), falling back to van
  Loan's matrix exponential where that identity loses precision;
  :func:`discretize_van_loan` is the reference both are tested against.

Noise parameters (``q`` values, ``r`` per view, optionally modal frequencies and damping)
are estimated by exact maximum likelihood (batched Newton on log-parameters, the likelihood
from the Kalman filter's innovations over the observed samples only);
:func:`em_view_noise` is the closed-form EM update for the per-view ``R`` of a batch of
series, each on its own clock. The model kind of a track is chosen by held-out predictive
likelihood on runs like its gaps, never by truth: :func:`shakecam.fill.select_and_fit`.
The base-excitation mean model (the shake table as the input) is :mod:`shakecam.dynamics`.

The numerical core is vectorised over a leading batch axis (series x parameter sets)
so that all tags and axes of a campaign are filtered in one Python loop over time.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any, Mapping, Sequence

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

log = logging.getLogger(__name__)

__all__ = [
    "StateSpaceModel",
    "KalmanResult",
    "SmoothResult",
    "MODEL_KINDS",
    "paper_constant_velocity",
    "white_noise_acceleration",
    "constant_acceleration",
    "oscillator_bank",
    "discretize",
    "discretize_van_loan",
    "kalman_filter",
    "rts_smoother",
    "filter_smooth",
    "log_likelihood",
    "fit_ml",
    "em_view_noise",
    "windowed_mean",
    "find_modal_frequencies",
    "smooth_track",
    "smooth_tracks",
]

MODEL_KINDS = ("paper_cv", "wna", "wnj", "oscillators")
#: smooth_tracks fits a series only with at least this many observed samples (fewer leave ML and
#: the data-scaled priors nothing to stand on); callers check it to leave such series out
MIN_OBSERVED = 8
_LOG_2PI = float(np.log(2.0 * np.pi))

# Parameters that are arrays per mode / per view; everything else is a scalar.
_PER_MODE = ("f_hz", "zeta", "q_mm2_s3")
_MIN_EM_OBS = 5  # fewer samples of a view than this: em_view_noise does not re-estimate its r
# Default parameters estimated by fit_ml for each kind.
_DEFAULT_FREE = {
    "paper_cv": (),
    "wna": ("q_mm2_s3", "r_mm2"),
    "wnj": ("q_mm2_s5", "r_mm2"),
    "oscillators": ("q_mm2_s3", "r_mm2"),
}


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class StateSpaceModel:
    """A linear-Gaussian state-space model family with its current parameter values.

    Attributes
    ----------
    kind : str
        One of :data:`MODEL_KINDS`.
    params : dict of str -> np.ndarray
        1-D float arrays. Common: ``r_mm2`` (V,) observation noise variance per view
        (mm^2). ``paper_cv``: ``q_d_mm2`` (1,) and ``q_v_mm2_s2`` (1,), the per-step
        process variances. ``wna``: ``q_mm2_s3`` (1,). ``wnj``: ``q_mm2_s5`` (1,).
        ``oscillators``: ``f_hz`` (M,) undamped natural frequencies (Hz), ``zeta`` (M,)
        damping ratios, ``q_mm2_s3`` (M,) white-noise acceleration intensities
        (two-sided spectral density, mm^2/s^3), and ``q_offset_mm2_s`` (1,) when
        ``offset`` is true.
    offset : bool
        ``oscillators`` only: add a random-walk offset state observed with the modes.
    """

    kind: str
    params: dict
    offset: bool = False

    def __post_init__(self):
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"model kind {self.kind!r}: expected one of {MODEL_KINDS}")
        clean = {k: np.atleast_1d(np.asarray(v, dtype=float)).ravel() for k, v in self.params.items()}
        object.__setattr__(self, "params", clean)

    @property
    def n_modes(self) -> int:
        """Number of oscillator modes (0 for the kinematic models)."""
        return len(self.params["f_hz"]) if self.kind == "oscillators" else 0

    @property
    def n_state(self) -> int:
        """State dimension ``n``."""
        return _n_state(self.kind, self.n_modes, self.offset)

    @property
    def n_views(self) -> int:
        """Number of observation entries per step ``V``."""
        return len(self.params["r_mm2"])

    @property
    def name(self) -> str:
        """Short model name for tables (e.g. ``oscillators[5.50Hz]``)."""
        if self.kind == "oscillators":
            fs = ",".join(f"{f:.2f}" for f in self.params["f_hz"])
            return f"oscillators[{fs}Hz{'+offset' if self.offset else ''}]"
        return self.kind

    def h_row(self) -> np.ndarray:
        """(n,) observation row mapping the state to the displacement (mm)."""
        return _h_row(self.kind, self.n_modes, self.offset)

    def with_params(self, **params) -> "StateSpaceModel":
        """A copy with some parameters replaced."""
        new = dict(self.params)
        new.update(params)
        return replace(self, params=new)

    def to_dict(self) -> dict:
        """JSON-friendly parameters (lists of floats) plus kind and offset."""
        out: dict[str, Any] = {"kind": self.kind, "offset": self.offset}
        out.update({k: [float(x) for x in v] for k, v in self.params.items()})
        return out


def _r_param(r_mm2, n_views: int) -> np.ndarray:
    r = np.atleast_1d(np.asarray(r_mm2, dtype=float)).ravel()
    if r.size == 1:
        r = np.repeat(r, n_views)
    elif n_views == 1:
        n_views = r.size
    if r.size != n_views or np.any(r <= 0):
        raise ValueError(f"r_mm2: need {n_views} positive variances, got {r}")
    return r


def paper_constant_velocity(r_mm2: float | Sequence[float] = 0.1, n_views: int = 1,
                            q_d_mm2: float = 0.5, q_v_mm2_s2: float = 0.5) -> StateSpaceModel:
    """The paper's constant-velocity model with its exact settings (section 5.3).

    State ``x = [d (mm), v (mm/s)]``, ``A = [[1, dt], [0, 1]]``, ``Q = diag(0.5, 0.5)``
    per step whatever ``dt`` is, ``R = 0.1 mm^2``, ``x0 = 0`` with ``P0 = I`` (the
    paper leaves ``P0`` unstated; identity is filterpy's default).

    Parameters
    ----------
    r_mm2 : float or (V,)
        Observation noise variance per view (mm^2).
    n_views : int
        Number of views ``V`` when ``r_mm2`` is a scalar.
    q_d_mm2, q_v_mm2_s2 : float
        Per-step process variances of displacement (mm^2) and velocity ((mm/s)^2).
    """
    return StateSpaceModel("paper_cv", {"q_d_mm2": q_d_mm2, "q_v_mm2_s2": q_v_mm2_s2,
                                        "r_mm2": _r_param(r_mm2, n_views)})


def white_noise_acceleration(q_mm2_s3: float, r_mm2: float | Sequence[float] = 0.01,
                             n_views: int = 1) -> StateSpaceModel:
    """Continuous constant velocity driven by white acceleration of intensity ``q``.

    ``A = [[1, dt], [0, 1]]``, ``Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]``.

    Parameters
    ----------
    q_mm2_s3 : float
        Acceleration white-noise spectral density (mm^2/s^3).
    r_mm2 : float or (V,)
        Observation noise variance per view (mm^2).
    n_views : int
        Number of views when ``r_mm2`` is a scalar.
    """
    return StateSpaceModel("wna", {"q_mm2_s3": q_mm2_s3, "r_mm2": _r_param(r_mm2, n_views)})


def constant_acceleration(q_mm2_s5: float, r_mm2: float | Sequence[float] = 0.01,
                          n_views: int = 1) -> StateSpaceModel:
    """Constant acceleration driven by white jerk of intensity ``q`` (WNJ).

    State ``[d, v, a]``; ``Q = q [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2],
    [dt^3/6, dt^2/2, dt]]``.

    Parameters
    ----------
    q_mm2_s5 : float
        Jerk white-noise spectral density (mm^2/s^5).
    r_mm2 : float or (V,)
        Observation noise variance per view (mm^2).
    n_views : int
        Number of views when ``r_mm2`` is a scalar.
    """
    return StateSpaceModel("wnj", {"q_mm2_s5": q_mm2_s5, "r_mm2": _r_param(r_mm2, n_views)})


def oscillator_bank(frequencies_hz: Sequence[float], damping_ratios: float | Sequence[float] = 0.02,
                    q_mm2_s3: float | Sequence[float] = 1.0e4, r_mm2: float | Sequence[float] = 0.01,
                    n_views: int = 1, offset_q_mm2_s: float | None = None) -> StateSpaceModel:
    """A bank of white-noise driven damped oscillators at the structure's modes.

    Mode ``i`` has state ``[u_i (mm), u_i' (mm/s)]`` with
    ``u_i'' + 2 zeta_i w_i u_i' + w_i^2 u_i = xi_i(t)``, ``w_i = 2 pi f_i`` and
    ``xi_i`` white with spectral density ``q_i``; the observation is
    ``sum_i u_i (+ offset)``.

    Parameters
    ----------
    frequencies_hz : (M,)
        Undamped natural frequencies (Hz).
    damping_ratios : float or (M,)
        Damping ratios (0 < zeta < 1).
    q_mm2_s3 : float or (M,)
        Driving white-noise intensities (mm^2/s^3). The stationary displacement variance
        of mode ``i`` is ``q_i / (4 zeta_i w_i^3)``.
    r_mm2 : float or (V,)
        Observation noise variance per view (mm^2).
    n_views : int
        Number of views when ``r_mm2`` is a scalar.
    offset_q_mm2_s : float, optional
        If given, add a random-walk offset state with this intensity (mm^2/s).
    """
    f = np.atleast_1d(np.asarray(frequencies_hz, dtype=float)).ravel()
    m = f.size
    if m == 0 or np.any(f <= 0):
        raise ValueError(f"frequencies_hz: need at least one positive frequency, got {f}")
    z = np.broadcast_to(np.asarray(damping_ratios, dtype=float), (m,)).copy()
    q = np.broadcast_to(np.asarray(q_mm2_s3, dtype=float), (m,)).copy()
    if np.any((z <= 0) | (z >= 1)):
        raise ValueError(f"damping_ratios: need 0 < zeta < 1, got {z}")
    params = {"f_hz": f, "zeta": z, "q_mm2_s3": q, "r_mm2": _r_param(r_mm2, n_views)}
    if offset_q_mm2_s is not None:
        params["q_offset_mm2_s"] = float(offset_q_mm2_s)
    return StateSpaceModel("oscillators", params, offset=offset_q_mm2_s is not None)


def _n_state(kind: str, n_modes: int, offset: bool) -> int:
    if kind in ("paper_cv", "wna"):
        return 2
    if kind == "wnj":
        return 3
    return 2 * n_modes + int(offset)


def _h_row(kind: str, n_modes: int, offset: bool) -> np.ndarray:
    h = np.zeros(_n_state(kind, n_modes, offset))
    if kind == "oscillators":
        h[0:2 * n_modes:2] = 1.0
        if offset:
            h[-1] = 1.0
    else:
        h[0] = 1.0
    return h


def _q_mask(kind: str, n_modes: int, offset: bool) -> np.ndarray:
    """(n,) 1 for the states whose process noise a time-varying weight scales (all but the offset:
    the weight is the forcing's level, the offset's drift is not forcing)."""
    m = np.ones(_n_state(kind, n_modes, offset))
    if kind == "oscillators" and offset:
        m[-1] = 0.0
    return m


def _forcing_scaled(Q: np.ndarray, w: np.ndarray, q_mask: np.ndarray) -> np.ndarray:
    """``Q`` (..., n, n) with the block of the forced states (``q_mask``) times ``w`` (...,)."""
    M2 = np.outer(q_mask, q_mask)
    return Q * (np.asarray(w, float)[..., None, None] * M2 + (1.0 - M2))


def _batch_params(model: StateSpaceModel, n_batch: int) -> dict[str, np.ndarray]:
    """Model parameters broadcast to (B, size) arrays."""
    return {k: np.broadcast_to(v, (n_batch, v.size)).copy() for k, v in model.params.items()}


# --------------------------------------------------------------------------- discretisation


def _osc_cont(f_hz: np.ndarray, zeta: np.ndarray) -> np.ndarray:
    """(..., 2, 2) continuous-time drift matrices of damped oscillators."""
    w = 2.0 * np.pi * f_hz
    F = np.zeros(f_hz.shape + (2, 2))
    F[..., 0, 1] = 1.0
    F[..., 1, 0] = -w * w
    F[..., 1, 1] = -2.0 * zeta * w
    return F


def discretize_van_loan(F: np.ndarray, Lq: np.ndarray, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact discretisation of ``dx = F x dt + dW``, ``E[dW dW^T] = Lq dt`` (van Loan 1978).

    ``expm([[F, Lq], [0, -F^T]] dt) = [[Phi, X], [0, Phi^-T]]``, ``A = Phi``,
    ``Q = X Phi^T = int_0^dt e^{F s} Lq e^{F^T s} ds``.

    Parameters
    ----------
    F : (..., n, n)
        Continuous drift matrices (1/s).
    Lq : (..., n, n)
        Diffusion matrices (state units^2 / s).
    dt_s : (K,)
        Time steps (s).

    Returns
    -------
    A, Q : (..., K, n, n)
        Transition matrices and process noise covariances.
    """
    n = F.shape[-1]
    F = F[..., None, :, :]
    Lq = Lq[..., None, :, :]
    dt = np.asarray(dt_s, dtype=float)[:, None, None]
    C = np.zeros(np.broadcast_shapes(F.shape[:-2], dt.shape[:-2]) + (2 * n, 2 * n))
    C[..., :n, :n] = F * dt
    C[..., :n, n:] = Lq * dt
    C[..., n:, n:] = -np.swapaxes(F, -1, -2) * dt
    E = scipy.linalg.expm(C)
    A = E[..., :n, :n]
    Q = E[..., :n, n:] @ np.swapaxes(A, -1, -2)
    return A, 0.5 * (Q + np.swapaxes(Q, -1, -2))


def _osc_discretize(f_hz, zeta, q, dt_s):
    """Exact (A, Q) of damped oscillators, shapes (B, M) params, (K,) dt -> (B, K, M, 2, 2)."""
    f = f_hz[:, None, :]
    z = zeta[:, None, :]
    qq = q[:, None, :]
    dt = dt_s[None, :, None]
    w = 2.0 * np.pi * f
    sig = z * w
    wd = w * np.sqrt(1.0 - z * z)
    e = np.exp(-sig * dt)
    c = np.cos(wd * dt)
    s = np.sin(wd * dt)
    A = np.empty(np.broadcast_shapes(f.shape, dt.shape) + (2, 2))
    A[..., 0, 0] = e * (c + sig / wd * s)
    A[..., 0, 1] = e * s / wd
    A[..., 1, 0] = -e * w * w / wd * s
    A[..., 1, 1] = e * (c - sig / wd * s)
    # Q = P_inf - A P_inf A^T with P_inf = diag(q/(4 zeta w^3), q/(4 zeta w)).
    p0 = qq / (4.0 * z * w ** 3)
    p1 = qq / (4.0 * z * w)
    Q = np.empty_like(A)
    Q[..., 0, 0] = p0 - (A[..., 0, 0] ** 2 * p0 + A[..., 0, 1] ** 2 * p1)
    Q[..., 0, 1] = -(A[..., 0, 0] * A[..., 1, 0] * p0 + A[..., 0, 1] * A[..., 1, 1] * p1)
    Q[..., 1, 0] = Q[..., 0, 1]
    Q[..., 1, 1] = p1 - (A[..., 1, 0] ** 2 * p0 + A[..., 1, 1] ** 2 * p1)
    # The identity cancels ~ 4 zeta (w dt)^3 / 3 of P_inf in Q[0, 0]: where that leaves
    # fewer than ~8 good digits, recompute those entries by van Loan.
    bad = np.broadcast_to(4.0 * z * (w * dt) ** 3 / 3.0 < 1e-7, A.shape[:-2])
    if np.any(bad):
        ib = np.nonzero(bad)
        fb = np.broadcast_to(f, bad.shape)[ib]
        zb = np.broadcast_to(z, bad.shape)[ib]
        qb = np.broadcast_to(qq, bad.shape)[ib]
        db = np.broadcast_to(dt, bad.shape)[ib]
        Lq = np.zeros(fb.shape + (2, 2))
        Lq[..., 1, 1] = qb
        # van Loan per item with its own dt: loop-free by scaling F, Lq by dt and dt = 1.
        Ab, Qb = discretize_van_loan(_osc_cont(fb, zb) * db[:, None, None], Lq * db[:, None, None], np.ones(1))
        A[ib] = Ab[:, 0]
        Q[ib] = Qb[:, 0]
    return A, Q


def discretize(model: StateSpaceModel, dt_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact discrete transition and process noise of ``model`` for each time step.

    Parameters
    ----------
    model : StateSpaceModel
    dt_s : (K,)
        Time steps (s).

    Returns
    -------
    A, Q : (K, n, n)
    """
    A, Q = _discretize_batch(model.kind, model.offset, _batch_params(model, 1), np.asarray(dt_s, float))
    return A[0], Q[0]


def _discretize_batch(kind: str, offset: bool, p: Mapping[str, np.ndarray], dt_s: np.ndarray):
    """(B, K, n, n) transition and process-noise matrices for batched parameters ``p``."""
    B = next(iter(p.values())).shape[0]
    K = dt_s.size
    dt = dt_s[None, :]
    if kind == "paper_cv":
        A = np.zeros((B, K, 2, 2))
        A[..., 0, 0] = A[..., 1, 1] = 1.0
        A[..., 0, 1] = dt
        Q = np.zeros((B, K, 2, 2))
        Q[..., 0, 0] = p["q_d_mm2"][:, :1]
        Q[..., 1, 1] = p["q_v_mm2_s2"][:, :1]
        return A, Q
    if kind == "wna":
        q = p["q_mm2_s3"][:, :1]
        A = np.zeros((B, K, 2, 2))
        A[..., 0, 0] = A[..., 1, 1] = 1.0
        A[..., 0, 1] = dt
        Q = np.empty((B, K, 2, 2))
        Q[..., 0, 0] = q * dt ** 3 / 3.0
        Q[..., 0, 1] = Q[..., 1, 0] = q * dt ** 2 / 2.0
        Q[..., 1, 1] = q * dt
        return A, Q
    if kind == "wnj":
        q = p["q_mm2_s5"][:, :1]
        A = np.zeros((B, K, 3, 3))
        A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0
        A[..., 0, 1] = A[..., 1, 2] = dt
        A[..., 0, 2] = dt ** 2 / 2.0
        Q = np.empty((B, K, 3, 3))
        Q[..., 0, 0] = q * dt ** 5 / 20.0
        Q[..., 0, 1] = Q[..., 1, 0] = q * dt ** 4 / 8.0
        Q[..., 0, 2] = Q[..., 2, 0] = q * dt ** 3 / 6.0
        Q[..., 1, 1] = q * dt ** 3 / 3.0
        Q[..., 1, 2] = Q[..., 2, 1] = q * dt ** 2 / 2.0
        Q[..., 2, 2] = q * dt
        return A, Q
    # oscillators: block diagonal modes (+ random-walk offset)
    M = p["f_hz"].shape[1]
    n = _n_state(kind, M, offset)
    Am, Qm = _osc_discretize(p["f_hz"], p["zeta"], p["q_mm2_s3"], dt_s)
    A = np.zeros((B, K, n, n))
    Q = np.zeros((B, K, n, n))
    for i in range(M):
        A[..., 2 * i:2 * i + 2, 2 * i:2 * i + 2] = Am[:, :, i]
        Q[..., 2 * i:2 * i + 2, 2 * i:2 * i + 2] = Qm[:, :, i]
    if offset:
        A[..., -1, -1] = 1.0
        Q[..., -1, -1] = p["q_offset_mm2_s"][:, :1] * dt
    return A, Q


def _prior_batch(kind: str, offset: bool, p: Mapping[str, np.ndarray], center_mm: np.ndarray,
                 scale_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Initial state mean (B, n) and covariance (B, n, n) at the first time stamp.

    ``paper_cv``: 0 and I (the paper's x0 = 0). Kinematic models: displacement centred
    on the data with a broad, data-scaled spread (``scale_mm`` ~ 3 x the observed
    standard deviation), velocity spread ``scale * 2 pi * 2 Hz`` (acceleration likewise).
    Oscillators: zero-mean modes with their stationary covariance; offset centred on
    the data with variance ``scale^2``.
    """
    B = next(iter(p.values())).shape[0]
    if kind == "paper_cv":
        return np.zeros((B, 2)), np.broadcast_to(np.eye(2), (B, 2, 2)).copy()
    s = scale_mm
    wref = 2.0 * np.pi * 2.0
    if kind in ("wna", "wnj"):
        n = 2 if kind == "wna" else 3
        m0 = np.zeros((B, n))
        m0[:, 0] = center_mm
        P0 = np.zeros((B, n, n))
        for i in range(n):
            P0[:, i, i] = (s * wref ** i) ** 2
        return m0, P0
    M = p["f_hz"].shape[1]
    n = _n_state(kind, M, offset)
    w = 2.0 * np.pi * p["f_hz"]
    m0 = np.zeros((B, n))
    P0 = np.zeros((B, n, n))
    idx = np.arange(M)
    P0[:, 2 * idx, 2 * idx] = p["q_mm2_s3"] / (4.0 * p["zeta"] * w ** 3)
    P0[:, 2 * idx + 1, 2 * idx + 1] = p["q_mm2_s3"] / (4.0 * p["zeta"] * w)
    if offset:
        m0[:, -1] = center_mm
        P0[:, -1, -1] = s ** 2
    return m0, P0


# --------------------------------------------------------------------------- filter / smoother


@dataclass
class KalmanResult:
    """Forward filter and (optionally) RTS smoother output for a batch of series.

    All arrays have a leading batch axis ``B`` (1 for a single series); ``N`` samples,
    ``n`` states. Units are those of the state (mm, mm/s, ...).

    Attributes
    ----------
    m_pred, P_pred : (B, N, n), (B, N, n, n)
        Predicted (prior) means and covariances, ``m_k^-``, ``P_k^-`` (Eq. 11-12).
    m_filt, P_filt : (B, N, n), (B, N, n, n)
        Filtered means and covariances, ``m_k``, ``P_k`` (Eq. 14-15).
    loglik : (B,)
        Log-likelihood of the observed samples, ``sum_k log p(y_k | y_{1:k-1})`` (nats).
    m_smooth, P_smooth : (B, N, n), (B, N, n, n) or None
        RTS smoothed means and covariances, ``m_k^s``, ``P_k^s`` (Eq. 19-20).
    G : (B, N, n, n) or None
        Smoother gains ``G_k`` (last one zero).
    """

    m_pred: np.ndarray
    P_pred: np.ndarray
    m_filt: np.ndarray
    P_filt: np.ndarray
    loglik: np.ndarray
    m_smooth: np.ndarray | None = None
    P_smooth: np.ndarray | None = None
    G: np.ndarray | None = None


def _step_index(n_steps: int, n_unique: int, idx: np.ndarray | None) -> np.ndarray:
    if idx is None:
        if n_unique == n_steps:
            return np.arange(n_steps)
        if n_unique == 1:
            return np.zeros(n_steps, dtype=int)
        raise ValueError(f"A has {n_unique} matrices for {n_steps} steps: pass idx")
    return np.asarray(idx, dtype=int)


def _mm(A: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Batched (B, n, n) @ (B, n, n); an explicit sum for n <= 3 (faster than matmul on tiny stacks)."""
    n = A.shape[-1]
    if n > 3:
        return A @ P
    out = A[:, :, 0, None] * P[:, None, 0, :]
    for j in range(1, n):
        out = out + A[:, :, j, None] * P[:, None, j, :]
    return out


def _mv(A: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Batched (B, n, n) @ (B, n) as a sum over columns."""
    out = A[:, :, 0] * m[:, None, 0]
    for j in range(1, A.shape[-1]):
        out = out + A[:, :, j] * m[:, None, j]
    return out


def kalman_filter(y_mm: np.ndarray, A: np.ndarray, Q: np.ndarray, H: np.ndarray, r_mm2: np.ndarray,
                  m0: np.ndarray, P0: np.ndarray, idx: np.ndarray | None = None,
                  store: bool = True, q_weight: np.ndarray | None = None,
                  q_mask: np.ndarray | None = None, r_weight: np.ndarray | None = None) -> KalmanResult:
    """Kalman filter with missing observations (paper Eq. 11-15), batched.

    At step ``k`` the prior is ``m_k^- = A_k m_{k-1}``, ``P_k^- = A_k P_{k-1} A_k^T + Q_k``
    (for ``k = 0`` the prior is ``m0, P0``); every observed (non-NaN) view is then
    assimilated by a scalar update (equivalent to the joint update because ``R`` is
    diagonal); a fully missing step has no correction.

    Parameters
    ----------
    y_mm : (B, N, V) or (N, V) or (N,)
        Observations (mm); NaN = missing.
    A, Q : (B, K, n, n) or (K, n, n)
        Transition / process noise matrices; step ``k`` uses ``A[idx[k]]`` (transition
        from ``k-1`` to ``k``; entry for ``k = 0`` unused). ``K`` is ``N`` or 1 when
        ``idx`` is None.
    H : (V, n) or (n,)
        Observation matrix (one row per view).
    r_mm2 : (B, V) or (V,)
        Observation noise variance per view (mm^2).
    m0, P0 : (B, n), (B, n, n) or (n,), (n, n)
        Prior mean and covariance of the state at the first time stamp.
    idx : (N,) int, optional
        Which of the ``K`` matrices each step uses.
    store : bool
        Keep the per-step means and covariances (False: log-likelihood only).
    q_weight : (B, N) or (N,), optional
        Per-step factor on the process noise: step ``k`` uses ``w_k Q_k`` on the states
        of ``q_mask`` (a forcing whose level varies in time, :func:`process_noise_weight`).
    q_mask : (n,), optional
        1 for the states ``q_weight`` scales (default all).
    r_weight : (B, N) or (N,), optional
        Per-step factor on every view's noise variance (noise that grows with the motion).

    Returns
    -------
    KalmanResult
        With a batch axis (B = 1 for unbatched input); the arrays are None when
        ``store`` is false.
    """
    y = np.asarray(y_mm, dtype=float)
    batched = A.ndim == 4
    if y.ndim == 1:
        y = y[:, None]
    if not batched:
        y, A, Q = y[None], A[None], Q[None]
        r_mm2, m0, P0 = np.atleast_1d(r_mm2)[None], np.asarray(m0)[None], np.asarray(P0)[None]
    H = np.atleast_2d(np.asarray(H, dtype=float))
    B, N, V = y.shape
    n = A.shape[-1]
    idx = _step_index(N, A.shape[1], idx)
    r = np.broadcast_to(np.asarray(r_mm2, dtype=float), (B, V))
    obs = ~np.isnan(y)
    y0 = np.where(obs, y, 0.0)
    any_obs = obs.any(axis=0)  # (N, V)
    At = np.ascontiguousarray(np.swapaxes(A, -1, -2))
    # Observation rows that are 0/1 selectors (all our models) are applied by indexing.
    sel = [np.flatnonzero(hv) if np.all((hv == 0) | (hv == 1)) else None for hv in H]
    regular = A.shape[1] == 1
    if regular:
        A1, A1t, Q1 = A[:, 0], At[:, 0], Q[:, 0]
    if q_weight is not None:
        qw = np.broadcast_to(np.asarray(q_weight, float).reshape(-1, N), (B, N))
        qm = np.ones(n) if q_mask is None else np.asarray(q_mask, float)
    rwt = None if r_weight is None else np.broadcast_to(np.asarray(r_weight, float).reshape(-1, N), (B, N))
    m = np.array(m0, dtype=float)
    P = np.array(P0, dtype=float)
    ll = np.zeros(B)
    if store:
        mp = np.empty((B, N, n))
        Pp = np.empty((B, N, n, n))
        mf = np.empty((B, N, n))
        Pf = np.empty((B, N, n, n))
    for k in range(N):
        if k > 0:
            if regular:
                Ak, Akt, Qk = A1, A1t, Q1
            else:
                i = idx[k]
                Ak, Akt, Qk = A[:, i], At[:, i], Q[:, i]
            if q_weight is not None:
                Qk = _forcing_scaled(Qk, qw[:, k], qm)
            m = _mv(Ak, m)
            P = _mm(_mm(Ak, P), Akt) + Qk
        if store:
            mp[:, k] = m
            Pp[:, k] = P
        for v in range(V):
            if not any_obs[k, v]:
                continue
            o = obs[:, k, v]
            sv = sel[v]
            rv = r[:, v] if rwt is None else r[:, v] * rwt[:, k]
            if sv is None:
                Ph = P @ H[v]
                S = Ph @ H[v] + rv
                e = np.where(o, y0[:, k, v] - m @ H[v], 0.0)
            elif sv.size == 1:
                Ph = P[:, :, sv[0]]
                S = Ph[:, sv[0]] + rv
                e = np.where(o, y0[:, k, v] - m[:, sv[0]], 0.0)
            else:
                Ph = P[:, :, sv].sum(axis=2)
                S = Ph[:, sv].sum(axis=1) + rv
                e = np.where(o, y0[:, k, v] - m[:, sv].sum(axis=1), 0.0)
            Kg = Ph * (o / S)[:, None]
            m = m + Kg * e[:, None]
            P = P - Kg[:, :, None] * Ph[:, None, :]
            ll -= np.where(o, 0.5 * (_LOG_2PI + np.log(S) + e * e / S), 0.0)
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        if store:
            mf[:, k] = m
            Pf[:, k] = P
    if not store:
        return KalmanResult(None, None, None, None, ll)
    return KalmanResult(mp, Pp, mf, Pf, ll)


def rts_smoother(kf: KalmanResult, A: np.ndarray, idx: np.ndarray | None = None) -> KalmanResult:
    """Rauch-Tung-Striebel backward pass (paper Eq. 17-20), batched, in place on ``kf``.

    ``G_k = P_k A_{k+1}^T (P_{k+1}^-)^{-1}``,
    ``m_k^s = m_k + G_k (m_{k+1}^s - m_{k+1}^-)``,
    ``P_k^s = P_k + G_k (P_{k+1}^s - P_{k+1}^-) G_k^T``.

    Parameters
    ----------
    kf : KalmanResult
        Output of :func:`kalman_filter` with ``store=True``.
    A : (B, K, n, n) or (K, n, n)
        The transition matrices the filter used.
    idx : (N,) int, optional
        As in :func:`kalman_filter`.

    Returns
    -------
    KalmanResult
        ``kf`` with ``m_smooth``, ``P_smooth`` and ``G`` filled in.
    """
    if A.ndim == 3:
        A = A[None]
    B, N, n = kf.m_filt.shape
    idx = _step_index(N, A.shape[1], idx)
    ms = kf.m_filt.copy()
    Ps = kf.P_filt.copy()
    G = np.zeros((B, N, n, n))
    for k in range(N - 2, -1, -1):
        Ak = A[:, idx[k + 1]]
        Ppk = kf.P_pred[:, k + 1]
        Gk = np.swapaxes(np.linalg.solve(Ppk, Ak @ kf.P_filt[:, k]), -1, -2)
        ms[:, k] += np.einsum("bij,bj->bi", Gk, ms[:, k + 1] - kf.m_pred[:, k + 1])
        Pk = Ps[:, k] + Gk @ (Ps[:, k + 1] - Ppk) @ np.swapaxes(Gk, -1, -2)
        Ps[:, k] = 0.5 * (Pk + np.swapaxes(Pk, -1, -2))
        G[:, k] = Gk
    kf.m_smooth, kf.P_smooth, kf.G = ms, Ps, G
    return kf


def _prepare_time(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique time steps (K,) and the step index (N,) of a strictly increasing clock."""
    t = np.asarray(t_s, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError("t_s: need a 1-D array of at least 2 time stamps")
    dt = np.diff(t)
    if not np.all(dt > 0):
        raise ValueError("t_s: time stamps must be strictly increasing")
    uniq, inv = np.unique(np.round(dt, 12), return_inverse=True)
    return uniq, np.concatenate([[0], inv]).astype(int)


def _as_views(y_mm: np.ndarray, n_time: int) -> np.ndarray:
    y = np.asarray(y_mm, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2 or y.shape[0] != n_time:
        raise ValueError(f"y_mm: expected ({n_time},) or ({n_time}, V), got {y.shape}")
    return y


def _data_scale(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-series centre (B,) and prior scale (B,) from (B, N, V) observations (mm)."""
    flat = y.reshape(y.shape[0], -1)
    with np.errstate(all="ignore"):
        center = np.nanmedian(flat, axis=1)
        scale = 3.0 * (np.nanstd(flat, axis=1) + 1.0)
    return np.nan_to_num(center), np.nan_to_num(scale, nan=3.0)


def _run_batch(kind, offset, p, t_s, y, store=True, smooth=True, center=None, scale=None, q_weight=None):
    """Filter (and smooth) a batch: p (B, .) params, y (B, N, V); q_weight (B, N) or None."""
    dts, idx = _prepare_time(t_s)
    if center is None:
        center, scale = _data_scale(y)
    A, Q = _discretize_batch(kind, offset, p, dts)
    m0, P0 = _prior_batch(kind, offset, p, center, scale)
    M = p["f_hz"].shape[1] if kind == "oscillators" else 0
    h = _h_row(kind, M, offset)
    H = np.broadcast_to(h, (y.shape[2], h.size))
    qm = None
    if q_weight is not None:
        qm = _q_mask(kind, M, offset)
        if kind == "oscillators":  # the modes' stationary prior under the forcing level at the first stamp
            P0 = _forcing_scaled(P0, np.asarray(q_weight, float).reshape(-1, y.shape[1])[:, 0], qm)
    res = kalman_filter(y, A, Q, H, p["r_mm2"], m0, P0, idx=idx, store=store, q_weight=q_weight, q_mask=qm)
    if store and smooth:
        rts_smoother(res, A, idx=idx)
    return res


def filter_smooth(model: StateSpaceModel, t_s: np.ndarray, y_mm: np.ndarray) -> KalmanResult:
    """Kalman filter + RTS smoother of one (possibly multi-view) series under ``model``.

    Parameters
    ----------
    model : StateSpaceModel
    t_s : (N,)
        Strictly increasing time stamps (s); irregular steps allowed.
    y_mm : (N,) or (N, V)
        Observations (mm), one column per view; NaN = missing.

    Returns
    -------
    KalmanResult
        Batch axis of length 1.
    """
    y = _as_views(y_mm, len(t_s))
    if y.shape[1] != model.n_views:
        raise ValueError(f"y_mm has {y.shape[1]} views, model has {model.n_views}")
    return _run_batch(model.kind, model.offset, _batch_params(model, 1), t_s, y[None])


def log_likelihood(model: StateSpaceModel, t_s: np.ndarray, y_mm: np.ndarray) -> float:
    """Exact log-likelihood of the observed samples under ``model`` (nats).

    Parameters
    ----------
    model : StateSpaceModel
    t_s : (N,)
        Time stamps (s).
    y_mm : (N,) or (N, V)
        Observations (mm); NaN = missing.
    """
    y = _as_views(y_mm, len(t_s))
    return float(_run_batch(model.kind, model.offset, _batch_params(model, 1), t_s, y[None],
                            store=False).loglik[0])


# --------------------------------------------------------------------------- estimation


def _bounds_for(name: str, value: np.ndarray) -> list[tuple[float, float]]:
    """Bounds on the natural log of a parameter."""
    lv = np.log(value)
    if name == "r_mm2":
        return [(np.log(1e-8), np.log(1e4))] * value.size
    if name == "zeta":
        return [(np.log(1e-4), np.log(0.5))] * value.size
    if name == "f_hz":
        return [(x - np.log(1.25), x + np.log(1.25)) for x in lv]
    return [(x - 25.0, x + 25.0) for x in lv]


def _initial_guess(kind: str, p: dict[str, np.ndarray], t_s: np.ndarray, y: np.ndarray,
                   free: Sequence[str]) -> dict[str, np.ndarray]:
    """Data-driven starting values for the free parameters (in place on a copy of p)."""
    p = {k: v.copy() for k, v in p.items()}
    B, N, V = y.shape
    dt = float(np.median(np.diff(t_s)))
    with np.errstate(all="ignore"):
        var = np.nanvar(y.reshape(B, -1), axis=1)
        d2 = np.nanvar((y[:, 2:] - 2 * y[:, 1:-1] + y[:, :-2]).reshape(B, -1), axis=1)
        d3 = np.nanvar((y[:, 3:] - 3 * y[:, 2:-1] + 3 * y[:, 1:-2] - y[:, :-3]).reshape(B, -1), axis=1)
    var = np.where(np.isfinite(var) & (var > 0), var, 1.0)
    d2 = np.where(np.isfinite(d2) & (d2 > 0), d2, var)
    d3 = np.where(np.isfinite(d3) & (d3 > 0), d3, d2)
    if "r_mm2" in free:
        p["r_mm2"] = np.broadcast_to(np.clip(0.05 * d2 / 6.0, 1e-6, None)[:, None], (B, V)).copy()
    if kind == "wna" and "q_mm2_s3" in free:
        p["q_mm2_s3"] = (d2 / dt ** 3)[:, None]
    if kind == "wnj" and "q_mm2_s5" in free:
        p["q_mm2_s5"] = (d3 / dt ** 5)[:, None]
    if kind == "oscillators":
        M = p["f_hz"].shape[1]
        w = 2 * np.pi * p["f_hz"]
        if "q_mm2_s3" in free:
            p["q_mm2_s3"] = 4.0 * p["zeta"] * w ** 3 * var[:, None] / M
        if "q_offset_mm2_s" in free:
            p["q_offset_mm2_s"] = (1e-2 * var / (t_s[-1] - t_s[0]))[:, None]
    return p


def _fit_batch(kind: str, offset: bool, p: dict[str, np.ndarray], t_s: np.ndarray, y: np.ndarray,
               free: Sequence[str], init: bool = True, maxiter: int = 40, groups: np.ndarray | None = None,
               xtol: float = 1e-4, r_floor_mm2: np.ndarray | None = None,
               r_ceiling_mm2: np.ndarray | None = None,
               q_weight: np.ndarray | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Exact ML of the ``free`` parameters of a batch of series (batched modified Newton).

    Works on the natural logs of the parameters. Series ``b`` has its own parameters,
    or those of group ``groups[b]`` (series of one group share parameters and their
    log-likelihoods add). Each iteration evaluates, in one batched filter pass, the
    log-likelihood on a finite-difference stencil (``p^2 + p + 1`` points, step 1e-3)
    around every group's candidate point, giving the value, gradient and Hessian; the
    step is Newton's with the Hessian's eigenvalues made positive plus a
    Levenberg-Marquardt term that grows on rejected steps (steps capped at 2 in
    log-space, projected on the bounds). A group stops when its accepted step is below
    ``xtol`` (log units, i.e. relative) or its damping saturates. ``r_floor_mm2`` (B,) or
    (B, V): lower bounds of the noise variances (a group takes its first series' bound).
    ``q_weight`` (B, N): a fixed time profile of the process noise (:func:`kalman_filter`).

    Returns
    -------
    p : dict of (B, size) arrays
        Fitted parameters.
    loglik : (B,)
        Log-likelihood of each series at the fit (nats).
    """
    B = y.shape[0]
    free = [f for f in free if f in p]
    if not free:
        return p, _run_batch(kind, offset, p, t_s, y, store=False, q_weight=q_weight).loglik
    if init:
        p = _initial_guess(kind, p, t_s, y, free)
    groups = np.arange(B) if groups is None else np.asarray(groups, int)
    G = int(groups.max()) + 1
    first = np.array([np.flatnonzero(groups == g)[0] for g in range(G)])
    sizes = [p[name].shape[1] for name in free]
    npar = sum(sizes)
    theta = np.concatenate([np.log(p[name][first]) for name in free], axis=1)  # (G, npar)
    bnd = np.array([np.concatenate([np.array(_bounds_for(name, p[name][g])) for name in free]) for g in first])
    lo, hi = bnd[..., 0], bnd[..., 1]
    if r_floor_mm2 is not None and "r_mm2" in free:
        j = sum(sizes[:free.index("r_mm2")])
        V = sizes[free.index("r_mm2")]
        fl = np.broadcast_to(np.asarray(r_floor_mm2, float).reshape(B, -1), (B, V))[first]
        fl = np.log(np.clip(np.where(np.isfinite(fl), fl, 1e-8), 1e-8, 1e4))
        lo[:, j:j + V] = np.maximum(lo[:, j:j + V], fl)
        hi[:, j:j + V] = np.maximum(hi[:, j:j + V], lo[:, j:j + V])
    if r_ceiling_mm2 is not None and "r_mm2" in free:  # equal to the floor: r held fixed
        j = sum(sizes[:free.index("r_mm2")])
        V = sizes[free.index("r_mm2")]
        ce = np.broadcast_to(np.asarray(r_ceiling_mm2, float).reshape(B, -1), (B, V))[first]
        ce = np.log(np.clip(np.where(np.isfinite(ce), ce, 1e4), 1e-8, 1e4))
        hi[:, j:j + V] = np.minimum(hi[:, j:j + V], ce)
        lo[:, j:j + V] = np.minimum(lo[:, j:j + V], hi[:, j:j + V])
    theta = np.clip(theta, lo, hi)
    center, scale = _data_scale(y)
    h = 1e-3
    eye = np.eye(npar)
    offs = [np.zeros(npar)]
    for i in range(npar):
        offs += [h * eye[i], -h * eye[i]]
    pairs = [(i, j) for i in range(npar) for j in range(i + 1, npar)]
    for i, j in pairs:
        offs += [h * (eye[i] + eye[j]), -h * (eye[i] + eye[j])]
    offs = np.array(offs)  # (S, npar)
    S = len(offs)

    def params_of(theta_series: np.ndarray, series: np.ndarray) -> dict[str, np.ndarray]:
        reps = len(theta_series) // len(series)
        q = {k: np.tile(v[series], (reps, 1)) for k, v in p.items()}
        j = 0
        for name, sz in zip(free, sizes):
            q[name] = np.exp(theta_series[:, j:j + sz])
            j += sz
        return q

    def derivs(th_g: np.ndarray, act: np.ndarray):
        """Value, gradient, Hessian of the negative log-likelihood of the groups ``act``."""
        series = np.flatnonzero(np.isin(groups, act))
        gidx = np.searchsorted(act, groups[series])
        th_s = th_g[gidx]  # (Bs, npar)
        stack = (th_s[None] + offs[:, None, :]).reshape(-1, npar)
        ll = _run_batch(kind, offset, params_of(stack, series), t_s, np.concatenate([y[series]] * S),
                        store=False, center=np.tile(center[series], S), scale=np.tile(scale[series], S),
                        q_weight=None if q_weight is None else np.tile(q_weight[series], (S, 1))).loglik
        ll = np.where(np.isfinite(ll), ll, -1e300).reshape(S, -1)
        fs = np.stack([-np.bincount(gidx, ll[s], minlength=len(act)) for s in range(S)])  # (S, Ga)
        f0 = fs[0]
        fp, fm = fs[1:1 + 2 * npar:2], fs[2:2 + 2 * npar:2]
        g = ((fp - fm) / (2 * h)).T
        Hm = np.zeros((len(act), npar, npar))
        Hm[:, range(npar), range(npar)] = ((fp - 2 * f0 + fm) / h ** 2).T
        for c, (i, j) in enumerate(pairs):
            fpp, fmm = fs[1 + 2 * npar + 2 * c], fs[2 + 2 * npar + 2 * c]
            Hm[:, i, j] = Hm[:, j, i] = (fpp + fmm - fp[i] - fm[i] - fp[j] - fm[j] + 2 * f0) / (2 * h ** 2)
        return f0, g, Hm

    allg = np.arange(G)
    f, g, Hm = derivs(theta, allg)
    lam = np.full(G, 1e-4)
    active = np.ones(G, bool)
    it = 0
    for it in range(maxiter):
        act = np.flatnonzero(active)
        if act.size == 0:
            break
        # Parameters on a bound with the gradient pushing outwards stay there.
        ga, Ha = g[act].copy(), Hm[act].copy()
        pinned = ((theta[act] <= lo[act] + 1e-9) & (ga > 0)) | ((theta[act] >= hi[act] - 1e-9) & (ga < 0))
        ga[pinned] = 0.0
        Ha[np.broadcast_to(pinned[:, :, None], Ha.shape) | np.broadcast_to(pinned[:, None, :], Ha.shape)] = 0.0
        Ha[pinned[:, :, None] & np.eye(npar, dtype=bool)[None]] = 1.0
        w, U = np.linalg.eigh(Ha)
        wabs = np.abs(w)
        wmax = wabs.max(axis=1, keepdims=True) + 1e-300
        wmod = np.maximum(wabs, 1e-10 * wmax) + lam[act, None] * wmax
        step = -np.einsum("gij,gj->gi", U, np.einsum("gji,gj->gi", U, ga) / wmod)
        step[pinned] = 0.0
        nrm = np.linalg.norm(step, axis=1, keepdims=True)
        step *= np.minimum(1.0, 2.0 / np.maximum(nrm, 1e-300))
        cand = np.clip(theta[act] + step, lo[act], hi[act])
        fc, gc, Hc = derivs(cand, act)
        acc = fc <= f[act]
        moved = np.abs(cand - theta[act]).max(axis=1)
        ia = act[acc]
        theta[ia], f[ia], g[ia], Hm[ia] = cand[acc], fc[acc], gc[acc], Hc[acc]
        lam[ia] = np.maximum(lam[ia] / 4.0, 1e-8)
        lam[act[~acc]] *= 10.0
        done = (acc & (moved < xtol)) | (lam[act] > 1e6)
        active[act[done]] = False
    log.debug("ML %s: %d iterations, %d/%d groups not converged", kind, it + 1, int(active.sum()), G)
    pf = params_of(theta[groups], np.arange(B))
    return pf, _run_batch(kind, offset, pf, t_s, y, store=False, q_weight=q_weight).loglik


def _process_noise_weight(kind: str, offset: bool, p: Mapping[str, np.ndarray], t_s: np.ndarray, y: np.ndarray,
                          half_window: int, n_iter: int, q_weight: np.ndarray | None = None) -> np.ndarray:
    """(B, N) time profile ``w`` of the process noise by EM, the other parameters fixed.

    The model's forcing is white with intensity ``w_k q``, ``w`` varying slowly: a
    shake-table test is quiet, then driven, then rings down or is struck, and one
    stationary ``q`` makes the band too wide in one regime and too narrow in another.
    E-step: the RTS smoother gives each step's expected process-noise energy
    ``u_k = tr(Q_k^-1 E[e_k e_k^T | y]) / m`` with ``e_k = x_k - A_k x_{k-1}`` (``Q_k`` the
    unweighted noise of the ``m`` forced states, the lag-one covariance
    ``P^s_k G_{k-1}^T``). M-step: ``w_k`` maximises the likelihood of the steps within
    ``+-half_window`` (triangular kernel), i.e. their weighted mean of ``u``. Inside a
    gap ``u`` carries no information and ``w`` comes from the observed neighbours.
    """
    dts, idx = _prepare_time(t_s)
    B, N = y.shape[0], y.shape[1]
    A, Q = _discretize_batch(kind, offset, p, dts)
    M = p["f_hz"].shape[1] if kind == "oscillators" else 0
    sub = np.flatnonzero(_q_mask(kind, M, offset))
    Qs = Q[:, :, sub[:, None], sub[None, :]]
    # the noise of a step of ~0 length is singular: such steps carry no weight
    ok = np.linalg.cond(Qs) < 1e12  # (B, K)
    Qinv = np.linalg.inv(np.where(ok[..., None, None], Qs, np.eye(sub.size)))
    w = np.ones((B, N)) if q_weight is None else np.array(q_weight, float)
    center, scale = _data_scale(y)
    step = idx[1:]
    for _ in range(max(int(n_iter), 0)):
        res = _run_batch(kind, offset, p, t_s, y, center=center, scale=scale, q_weight=w)
        ms, Ps, G = res.m_smooth, res.P_smooth, res.G
        Ak = A[:, step]  # (B, N-1, n, n): transition k-1 -> k
        d = ms[:, 1:] - np.einsum("bkij,bkj->bki", Ak, ms[:, :-1])
        C = Ps[:, 1:] @ np.swapaxes(G[:, :-1], -1, -2)  # cov(x_k, x_{k-1} | y)
        AC = Ak @ np.swapaxes(C, -1, -2)
        E = (d[..., :, None] * d[..., None, :] + Ps[:, 1:] - np.swapaxes(AC, -1, -2) - AC
             + Ak @ Ps[:, :-1] @ np.swapaxes(Ak, -1, -2))
        E = E[:, :, sub[:, None], sub[None, :]]
        u = np.einsum("bkij,bkji->bk", Qinv[:, step], E) / sub.size
        valid = ok[:, step] & np.isfinite(u)
        w_new = windowed_mean(np.maximum(u, 0.0), valid, half_window)
        w_new = np.concatenate([w_new[:, :1], w_new], axis=1)  # step 0 has no transition: its neighbour's
        fill_v = np.nanmedian(w_new, axis=1, keepdims=True)
        w_new = np.where(np.isfinite(w_new), w_new, fill_v)
        # a floor: a weight of ~0 would pin the state to the model's free motion
        w = np.maximum(w_new, 1e-4 * np.nanmedian(w_new, axis=1, keepdims=True) + 1e-300)
    return w


def windowed_mean(x: np.ndarray, valid: np.ndarray, half_window: int) -> np.ndarray:
    """(B, K) mean of ``x`` over the ``valid`` steps within +-``half_window`` (triangular kernel);
    NaN where there are none."""
    from scipy.ndimage import convolve1d

    h = max(int(half_window), 1)
    ker = 1.0 - np.abs(np.arange(-h, h + 1)) / (h + 1.0)
    num = convolve1d(np.where(valid, x, 0.0), ker, axis=1, mode="constant")
    den = convolve1d(valid.astype(float), ker, axis=1, mode="constant")
    return np.where(den > 0, num / np.maximum(den, 1e-300), np.nan)


def process_noise_weight(model: StateSpaceModel, t_s: np.ndarray, y_mm: np.ndarray, half_window: int,
                         n_iter: int = 10) -> np.ndarray:
    """Time profile of a model's process noise by EM (``w_k``: step ``k`` has noise ``w_k Q_k``).

    Parameters
    ----------
    model : StateSpaceModel
        Fitted model (its parameters are held fixed).
    t_s : (N,)
        Time stamps (s).
    y_mm : (N,) or (N, V)
        Observations (mm); NaN = missing.
    half_window : int
        Half-width (steps) of the window over which the noise level is taken as constant.
    n_iter : int
        EM iterations.

    Returns
    -------
    (N,) array
        ``w`` (dimensionless, ~1 where the fitted stationary ``q`` is right).
    """
    y = _as_views(y_mm, len(t_s))
    return _process_noise_weight(model.kind, model.offset, _batch_params(model, 1), np.asarray(t_s, float),
                                 y[None], half_window, n_iter)[0]


def fit_ml(model: StateSpaceModel, t_s: np.ndarray, y_mm: np.ndarray, free: Sequence[str] | None = None,
           init: bool = True, maxiter: int = 40) -> tuple[StateSpaceModel, float]:
    """Exact maximum likelihood of a model's noise (and optionally modal) parameters.

    The log-likelihood of the observed samples (Kalman filter innovations, missing
    samples skipped) is maximised over the natural logs of the ``free`` parameters
    with a batched modified Newton method (finite-difference gradient and Hessian, see
    ``_fit_batch``). This handles structured ``Q``
    exactly, where an EM M-step for an unconstrained ``Q`` would not apply.

    Parameters
    ----------
    model : StateSpaceModel
        Structure and starting / fixed parameter values.
    t_s : (N,)
        Time stamps (s).
    y_mm : (N,) or (N, V)
        Observations (mm); NaN = missing.
    free : sequence of str, optional
        Parameters to estimate (default: the process intensities and ``r_mm2``; add
        ``"f_hz"``, ``"zeta"``, ``"q_offset_mm2_s"`` for the oscillator bank). ``f_hz``
        is kept within +-25 % of its starting value, ``zeta`` in [1e-4, 0.5].
    init : bool
        Start from data-driven guesses for the intensities and ``r_mm2`` (True) or from
        the model's values (False).
    maxiter : int
        Newton iteration limit.

    Returns
    -------
    model : StateSpaceModel
        With the fitted parameters.
    loglik : float
        Log-likelihood at the fit (nats).
    """
    y = _as_views(y_mm, len(t_s))
    free = _DEFAULT_FREE[model.kind] if free is None else tuple(free)
    if model.offset and free is _DEFAULT_FREE[model.kind]:
        free = free + ("q_offset_mm2_s",)
    p, ll = _fit_batch(model.kind, model.offset, _batch_params(model, 1), np.asarray(t_s, float), y[None],
                       free, init=init, maxiter=maxiter)
    return model.with_params(**{k: v[0] for k, v in p.items()}), float(ll[0])


def em_view_noise(models: list[StateSpaceModel], stamps: list[np.ndarray], y: list[np.ndarray],
                  r0: np.ndarray, em_iterations: int, min_r_mm2: np.ndarray,
                  q_weights: list[np.ndarray | None] | None = None):
    """EM for the per-view noise variances, then the final KF + RTS pass, of series sharing a model structure.

    The process model is held fixed. E-step: the RTS smoother; M-step (closed form, per
    series and view ``v`` over its observed samples ``K_v``): ``r_v = mean_{k in K_v}
    [(y_kv - h m_k^s)^2 + h P_k^s h^T]``, floored at ``min_r_mm2`` (a view with fewer than
    5 samples keeps its ``r``). Each iteration cannot decrease the log-likelihood. Each series
    has its own clock (the smooth step's union of grid instants and single-view stamps).

    Parameters
    ----------
    models : list of B StateSpaceModel
        One kind / number of modes / offset; process parameters fixed.
    stamps : list of B (S_b,) arrays
        Each series' clock (s), increasing.
    y : list of B (S_b, V) arrays
        Observations (mm), NaN = missing.
    r0 : (B, V)
        Starting noise variances (mm^2).
    em_iterations : int
        EM iterations for ``r`` (0: keep ``r0``).
    min_r_mm2 : (B, V)
        Floor of every ``r_v`` (mm^2).
    q_weights : list of B (S_b,) arrays or None, optional
        The process noise's time profile at each stamp (``SmoothResult.q_weight``).

    Returns
    -------
    mean, std : list of B (S_b,) arrays
        RTS smoothed displacement and its standard deviation (mm).
    r : (B, V)
        Noise variances used in the final pass (mm^2).
    loglik : (B, em_iterations + 1)
        Log-likelihood of each series at every pass (nats): non-decreasing under EM.
    """
    B = len(models)
    V = y[0].shape[1]
    S = max(s.size for s in stamps)
    n = models[0].n_state
    h = models[0].h_row()
    A = np.broadcast_to(np.eye(n), (B, S, n, n)).copy()  # padding steps: identity, no noise
    Q = np.zeros((B, S, n, n))
    Y = np.full((B, S, V), np.nan)
    qm = _q_mask(models[0].kind, models[0].n_modes, models[0].offset)
    for b, (mdl, t, yb) in enumerate(zip(models, stamps, y)):
        if t.size > 1:
            Ab, Qb = discretize(mdl, np.diff(t))
            if q_weights is not None and q_weights[b] is not None:
                Qb = _forcing_scaled(Qb, q_weights[b][1:], qm)
            A[b, 1:t.size], Q[b, 1:t.size] = Ab, Qb
        Y[b, :t.size] = yb
    p = {k: np.stack([m.params[k] for m in models]) for k in models[0].params}
    # the library's priors (docs/smoothing.md, "Priors at the first stamp")
    center, scale = _data_scale(Y)
    m0, P0 = _prior_batch(models[0].kind, models[0].offset, p, center, scale)
    H = np.broadcast_to(h, (V, n))
    idx = np.arange(S)
    obs = np.isfinite(Y)
    cnt = obs.sum(axis=1)  # (B, V)
    floor = np.asarray(min_r_mm2, float)
    r = np.maximum(np.asarray(r0, float), floor)
    lls = []
    for it in range(em_iterations + 1):
        kf = kalman_filter(Y, A, Q, H, r, m0, P0, idx=idx, store=True)
        rts_smoother(kf, A, idx=idx)
        lls.append(kf.loglik)
        if it == em_iterations:
            break
        hm = kf.m_smooth @ h  # (B, S)
        hph = np.einsum("i,bsij,j->bs", h, kf.P_smooth, h)
        e2 = np.where(obs, (np.nan_to_num(Y) - hm[:, :, None]) ** 2 + hph[:, :, None], 0.0)
        r_new = e2.sum(axis=1) / np.maximum(cnt, 1)
        r = np.where(cnt >= _MIN_EM_OBS, np.maximum(r_new, floor), r)
    hm = kf.m_smooth @ h
    sd = np.sqrt(np.maximum(np.einsum("i,bsij,j->bs", h, kf.P_smooth, h), 0.0))
    mean = [hm[b, :stamps[b].size] for b in range(B)]
    std = [sd[b, :stamps[b].size] for b in range(B)]
    return mean, std, r, np.array(lls).T


def find_modal_frequencies(t_s: np.ndarray, y_mm: np.ndarray, n_modes: int = 1, f_min_hz: float = 0.5,
                           f_max_hz: float | None = None, rel_power: float = 0.02) -> np.ndarray:
    """Dominant frequencies of a gappy series from its Lomb-Scargle periodogram.

    Peaks of the periodogram of the detrended observed samples (views averaged) on a grid
    of ``0.1 / T`` resolution, at least ``2 / T`` apart, refined by parabolic interpolation; up to ``n_modes``
    peaks whose power is at least ``rel_power`` of the highest, ascending.

    Parameters
    ----------
    t_s : (N,)
        Time stamps (s).
    y_mm : (N,) or (N, V)
        Observations (mm); NaN = missing.
    n_modes : int
        Maximum number of frequencies returned.
    f_min_hz, f_max_hz : float
        Search band (default upper limit: 0.45 x the median sampling rate).

    Returns
    -------
    (M,) float
        Frequencies (Hz), ``1 <= M <= n_modes``.
    """
    t = np.asarray(t_s, float)
    y = _as_views(y_mm, t.size)
    cnt = np.sum(~np.isnan(y), axis=1)
    ym = np.nansum(y, axis=1) / np.maximum(cnt, 1)
    ok = cnt > 0
    if ok.sum() < 8:
        raise ValueError("find_modal_frequencies: fewer than 8 observed samples")
    tt, yy = t[ok], ym[ok]
    yy = scipy.signal.detrend(yy - yy.mean())
    T = tt[-1] - tt[0]
    if f_max_hz is None:
        f_max_hz = 0.45 / float(np.median(np.diff(t)))
    df = 0.1 / T
    freqs = np.arange(f_min_hz, f_max_hz, df)
    power = scipy.signal.lombscargle(tt, yy, 2 * np.pi * freqs)
    # Peaks at least two main-lobe half-widths (2 / T) apart: no side lobes.
    peaks, _ = scipy.signal.find_peaks(power, distance=max(int(round(2.0 / (T * df))), 1))
    if peaks.size == 0:
        peaks = np.array([int(np.argmax(power))])
    peaks = peaks[np.argsort(power[peaks])[::-1]]
    peaks = peaks[power[peaks] >= rel_power * power[peaks[0]]][:n_modes]
    out = []
    for i in peaks:
        f = freqs[i]
        if 0 < i < freqs.size - 1:
            a, b, c = power[i - 1], power[i], power[i + 1]
            den = a - 2 * b + c
            if den < 0:
                f += 0.5 * (a - c) / den * df
        out.append(f)
    return np.sort(np.array(out))


# --------------------------------------------------------------------------- high level


@dataclass
class SmoothResult:
    """Gap-filled displacement of one tag/axis with its uncertainty.

    Attributes
    ----------
    t_s : (N,)
        Time stamps (s).
    mean_mm : (N,)
        RTS smoothed displacement ``h m_k^s`` (mm).
    std_mm : (N,)
        Its standard deviation ``sqrt(h P_k^s h^T)`` (mm): the uncertainty of the true
        displacement given all observations (measurement noise not included).
    filtered_mean_mm, filtered_std_mm : (N,)
        Forward Kalman filter estimate and standard deviation (mm), causal.
    observed : (N,) bool
        Steps where at least one view had an observation.
    model_name : str
    params : dict
        Fitted model parameters (:meth:`StateSpaceModel.to_dict`).
    loglik : float
        Log-likelihood of the observed samples at the fit (nats).
    gap_std_scale : float
        Factor for ``std_mm`` on filled (unobserved) steps, calibrated on held-out
        gap-like runs by :func:`shakecam.fill.select_and_fit` (1.0: not calibrated).
        ``std_mm`` itself is the model's value; the smooth step applies the factor.
    mean_model_mm : (N,) or None
        A deterministic mean (the base excitation's forced response) that the state-space
        model was fitted around; included in ``mean_mm`` and ``filtered_mean_mm``.
    q_weight : (N,) or None
        The process noise's time profile (step ``k`` has ``w_k Q_k``), None if stationary.
    model : StateSpaceModel
        The fitted model.
    state_mean : (N, n)
        Smoothed state means.
    """

    t_s: np.ndarray
    mean_mm: np.ndarray
    std_mm: np.ndarray
    filtered_mean_mm: np.ndarray
    filtered_std_mm: np.ndarray
    observed: np.ndarray
    model_name: str
    params: dict
    loglik: float
    model: StateSpaceModel
    state_mean: np.ndarray
    gap_std_scale: float = 1.0
    mean_model_mm: np.ndarray | None = None
    q_weight: np.ndarray | None = None


def _template(kind: str, n_views: int, freqs: np.ndarray | None, damping: float | Sequence[float],
              offset: bool) -> StateSpaceModel:
    if kind == "paper_cv":
        return paper_constant_velocity(n_views=n_views)
    if kind == "wna":
        return white_noise_acceleration(1.0, n_views=n_views)
    if kind == "wnj":
        return constant_acceleration(1.0, n_views=n_views)
    if kind == "oscillators":
        return oscillator_bank(freqs, damping, n_views=n_views, offset_q_mm2_s=1e-3 if offset else None)
    raise ValueError(f"model {kind!r}: expected one of {MODEL_KINDS}")


def _fit_kind(kind: str, t: np.ndarray, y: np.ndarray, freqs: np.ndarray | None, damping, offset: bool,
              fit_modal: bool, maxiter: int, r_floor_mm2: np.ndarray | None = None,
              r_ceiling_mm2: np.ndarray | None = None, q_window: int | None = None, q_iterations: int = 10):
    """Fit one model kind to a batch y (B, N, V); freqs (B, M) or None. With ``q_window`` (steps) the process
    noise also gets a time profile (:func:`_process_noise_weight`): ML with w = 1, EM for w,
    ML again given w, EM again. Returns (B,) models, (B,) loglik, (B, N) w (None when stationary)."""
    B, N, V = y.shape
    tmpl = _template(kind, V, freqs[0] if freqs is not None else None, damping, offset)
    p = _batch_params(tmpl, B)
    if kind == "oscillators":
        p["f_hz"] = np.array(freqs, float)
    free = list(_DEFAULT_FREE[kind])
    if kind == "oscillators":
        if offset:
            free.append("q_offset_mm2_s")
        if fit_modal:
            free += ["f_hz", "zeta"]
    if kind == "paper_cv":  # the paper's fixed settings: nothing estimated
        ll = _run_batch(kind, False, p, t, y, store=False).loglik
        return [tmpl] * B, ll, None
    pf, ll = _fit_batch(kind, tmpl.offset, p, t, y, free, init=True, maxiter=maxiter,
                        r_floor_mm2=r_floor_mm2, r_ceiling_mm2=r_ceiling_mm2)
    w = None
    if q_window:
        # ML with w = 1, EM for w, ML given w (warm start), EM for w again
        wq = _process_noise_weight(kind, tmpl.offset, pf, t, y, q_window, q_iterations)
        pf, _ = _fit_batch(kind, tmpl.offset, pf, t, y, free, init=False, maxiter=maxiter,
                           r_floor_mm2=r_floor_mm2, r_ceiling_mm2=r_ceiling_mm2, q_weight=wq)
        w = _process_noise_weight(kind, tmpl.offset, pf, t, y, q_window, q_iterations, q_weight=wq)
        ll = _run_batch(kind, tmpl.offset, pf, t, y, store=False, q_weight=w).loglik
    models = [tmpl.with_params(**{k: v[b] for k, v in pf.items()}) for b in range(B)]
    return models, ll, w


def smooth_tracks(t_s: np.ndarray, y_mm: np.ndarray, model: str,
                  modal_frequencies_hz: Sequence[float] | None = None, damping_ratios: float | Sequence[float] = 0.02,
                  n_modes: int = 1, offset: bool = False, fit_modal: bool | None = None, maxiter: int = 40,
                  r_floor_mm2: Sequence[float] | np.ndarray | None = None,
                  r_ceiling_mm2: Sequence[float] | np.ndarray | None = None,
                  q_window_steps: int | None = None, q_iterations: int = 10) -> list[SmoothResult]:
    """Fit and smooth many series of one model kind on one clock in a single batched pass.

    The kind is given: the model selection (held-out predictive density on runs like the
    record's gaps, and the calibration of the filled samples' std) is
    :func:`shakecam.fill.select_and_fit`. (A selection here, by the joint density of runs of
    1-8 samples held out anywhere, preferred a polynomial model whose fill across gaps near
    resonance was 10 mm off over the oscillator's 0.1 mm: docs/smoothing.md, "Model selection".)

    Parameters
    ----------
    t_s : (N,)
        Reference-clock time stamps (s), strictly increasing (irregular allowed).
    y_mm : (B, N) or (B, N, V)
        Displacements of ``B`` series (tags x axes), ``V`` views each (mm); NaN = missing.
    model : str
        ``"paper_cv"`` (fixed paper settings), ``"wna"``, ``"wnj"`` or ``"oscillators"``
        (noise fitted by ML).
    modal_frequencies_hz : (M,), optional
        Modal frequencies for the oscillator bank (e.g. from system identification).
        If None, each series' Lomb-Scargle periodogram gives ``n_modes`` peaks.
    damping_ratios : float or (M,)
        Starting damping ratios of the oscillator bank.
    n_modes : int
        Number of modes when the frequencies are found from the data.
    offset : bool
        Oscillators: add a random-walk offset state.
    fit_modal : bool, optional
        Oscillators: also estimate frequencies and damping by ML (starting from the
        given / found values). Default: only when the frequencies are found from the
        data (it roughly quadruples the fitting time).
    maxiter : int
        Newton iteration limit per fit.
    r_floor_mm2 : (B,) or (B, V), optional
        Lower bounds of the fitted noise variances (mm^2), e.g. the noise measured at rest:
        a flexible process model otherwise explains the noise as motion (ML drives ``r`` to
        ~0) and a fill across a gap then extrapolates the neighbours' noise.
    r_ceiling_mm2 : (B,) or (B, V), optional
        Upper bounds of the noise variances (mm^2); equal to the floor, ``r`` is held fixed
        (a residual about a mean model has the measurement's noise, known from the
        series itself).
    q_window_steps : int, optional
        Give the process noise a time profile, its level taken as constant over
        ``+-q_window_steps`` (EM, :func:`process_noise_weight`); None: stationary.
    q_iterations : int
        EM iterations of that profile (twice: before and after the ML refit).

    Returns
    -------
    list of SmoothResult
        One per series.
    """
    t = np.asarray(t_s, float)
    y = np.asarray(y_mm, float)
    if y.ndim == 2:
        y = y[:, :, None]
    if y.ndim != 3 or y.shape[1] != t.size:
        raise ValueError(f"y_mm: expected (B, {t.size}) or (B, {t.size}, V), got {np.shape(y_mm)}")
    B, N, V = y.shape
    floor = None if r_floor_mm2 is None else np.broadcast_to(
        np.asarray(r_floor_mm2, float).reshape(B, -1), (B, V))
    ceiling = None if r_ceiling_mm2 is None else np.broadcast_to(
        np.asarray(r_ceiling_mm2, float).reshape(B, -1), (B, V))
    observed = ~np.all(np.isnan(y), axis=2)  # (B, N)
    if np.any(observed.sum(axis=1) < MIN_OBSERVED):
        raise ValueError(f"y_mm: every series needs at least {MIN_OBSERVED} observed samples")
    if model not in MODEL_KINDS:
        raise ValueError(f"model {model!r}: expected one of {MODEL_KINDS}")
    freqs = None
    if fit_modal is None:
        fit_modal = modal_frequencies_hz is None
    if model == "oscillators":
        if modal_frequencies_hz is not None:
            f = np.atleast_1d(np.asarray(modal_frequencies_hz, float))
            freqs = np.broadcast_to(f, (B, f.size)).copy()
        else:
            found = [find_modal_frequencies(t, y[b], n_modes=n_modes) for b in range(B)]
            M = min(len(f) for f in found)
            freqs = np.array([f[:M] for f in found])
            log.info("oscillator frequencies from Lomb-Scargle: %s Hz", np.round(freqs, 3).tolist())

    models, ll, w = _fit_kind(model, t, y, freqs, damping_ratios, offset, fit_modal, maxiter, r_floor_mm2=floor,
                              r_ceiling_mm2=ceiling, q_window=q_window_steps, q_iterations=q_iterations)
    p = {name: np.array([m.params[name] for m in models]) for name in models[0].params}
    res = _run_batch(model, models[0].offset, p, t, y, q_weight=w)
    h = models[0].h_row()
    mean = res.m_smooth @ h
    std = np.sqrt(np.maximum(np.einsum("i,bnij,j->bn", h, res.P_smooth, h), 0.0))
    fmean = res.m_filt @ h
    fstd = np.sqrt(np.maximum(np.einsum("i,bnij,j->bn", h, res.P_filt, h), 0.0))
    return [SmoothResult(t_s=t, mean_mm=mean[b], std_mm=std[b], filtered_mean_mm=fmean[b], filtered_std_mm=fstd[b],
                         observed=observed[b], model_name=models[b].name, params=models[b].to_dict(),
                         loglik=float(ll[b]), model=models[b], state_mean=res.m_smooth[b],
                         q_weight=None if w is None else w[b]) for b in range(B)]


def smooth_track(t_s: np.ndarray, y_mm: np.ndarray, model: str, **kwargs) -> SmoothResult:
    """Fit and smooth one tag/axis (single or multi-view) with one model kind.

    Parameters
    ----------
    t_s : (N,)
        Reference-clock time stamps (s).
    y_mm : (N,) or (N, V)
        Displacement observations (mm), one column per view; NaN = missing.
    model : str
        ``"paper_cv"``, ``"wna"``, ``"wnj"`` or ``"oscillators"``.
    **kwargs
        As :func:`smooth_tracks` (``modal_frequencies_hz``, ``n_modes``, ``offset``,
        ``fit_modal``, ...).

    Returns
    -------
    SmoothResult
    """
    y = _as_views(y_mm, len(t_s))
    return smooth_tracks(t_s, y[None], model=model, **kwargs)[0]
