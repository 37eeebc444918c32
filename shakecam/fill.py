"""The pipeline's smooth step: multi-view fusion and gap filling on the reference camera's frames.

The measure step writes one displacement track per view (``cam1``, ``cam2``, ...
single-camera ray/plane intersections at each camera's own time stamps; ``cam1+cam2``,
..., ``all`` triangulations on the reference camera's time stamps). This step turns
them, per tracked tag and axis, into one estimate with a standard deviation at every
frame of the reference camera (docs/smoothing.md, "In the pipeline"):

1. **Association.** The reference grid (:func:`shakecam.measure.reference_grid`: the
   reference camera's mid-exposure time of the tag's row, every frame) is the output
   clock. Multi-view rows lie on it. A single-view sample belongs to the grid instant
   nearest to it (within half a reference frame period); the grid instant counts as
   *measured* when at least one used view has a sample there (``source = "smoothed"``),
   else it is *filled*.
2. **Views as measurements.** Each used view is one observation column with its own
   noise variance ``r_v``. By default (``single_views: always``) every single-camera
   sample is a measurement; with ``single_views: gaps`` one is used only at instants where
   no multi-view row exists (the triangulation already contains that camera's pixels).
   Single-view samples keep their own time stamps (no
   interpolation): the state-space clock of a tag is the union of its grid instants and
   those stamps, with the exact per-step ``dt``. A single view measures in the motion
   plane, so its component along the plane normal is the plane assumption, not a
   measurement: it is used for an axis only where the normal's component on that axis
   is below 0.5 (for the usual normal [0, 1, 0]: x and z, not y), unless the campaign
   has no multi-view track (one camera): then the plane constraint is all there is.
3. **Model and process noise** (batched :func:`shakecam.smooth.smooth_tracks` calls for
   all tags x axes): per series a *fit column* on the reference frames (the first
   listed multi-view present at the instant, else the single views, other cameras'
   tracks interpolated to the instant between two of their consecutive frames) on the
   nominal frame clock ``k / fps`` (the models are time invariant; rolling-shutter
   variations of ``dt`` are microseconds). ``model: auto`` picks the kind per series by
   held-out likelihood (:func:`select_and_fit`): runs as long as the record's own gaps
   and near them are held out, and the score is the marginal predictive density of the
   held-out samples (what a filled sample's mean and std claim); noise by exact ML.
   Modal frequencies for the oscillator bank are found once per campaign (Lomb-Scargle
   of the most moving series) unless given.
4. **Per-view noise** by EM (closed-form ``r_v`` update, the process model held fixed)
   on the exact union clock, each ``r_v`` floored at that view's noise in the rest
   window (``(1.4826 MAD)^2``), then the final Kalman filter + RTS smoother pass:
   ``sqrt(h P^s h^T)``, the posterior standard deviation of the displacement the views
   measure (their white noise excluded); on filled frames times the held-out
   calibration (:func:`gap_std_scale`).
5. **Accuracy** (``smooth.level_accuracy``, :func:`level_accuracy`): the measure step's
   errors that are correlated in time (pose, blur bias, timing) are not white noise and
   the smoother follows them. Where a level has two or more tags, their spread about
   each other (a rigid floor moves as one) gives an accuracy std per frame, added in
   quadrature on measured frames: the fused row's ``x_std_mm`` ... On the demo it lifts
   their +-2 std coverage of the truth from 0.54 to 0.96. Filled frames keep the
   calibrated band (its held-out scores already hold a measurement's own error).

``results/displacement.parquet`` = the measured rows unchanged + the ``view = "fused"``
rows (time_s, tag_id, view, x_mm, y_mm, z_mm, source "smoothed" | "filled", n_views
(cameras contributing at the instant, 0 where filled), x_std_mm, y_std_mm, z_std_mm);
``results/stages/smooth/summary.json`` holds the models, parameters and filled
fractions. Their checks (the fused rows against truth, the paper's virtual gaps) are
:mod:`shakecam.fill_check`, which this module does not import.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import dynamics, smooth
from .campaign import Campaign
from .errors import CampaignError
from .measure import interpolate_track
from .measure import nearest_sample as _nearest
from .params import SmoothParams

log = logging.getLogger(__name__)

__all__ = ["FUSED_VIEW", "AXES", "fuse_and_fill", "resolve_views", "record_on_grid", "gap_matched_heldout",
           "select_and_fit", "gap_std_scale", "base_excitation_mean", "rest_noise_mm2", "level_accuracy",
           "lowest_frequency", "splined_mean"]

FUSED_VIEW = "fused"
AXES = ("x", "y", "z")

# The smoother's internal settings (params.yaml ``smooth`` holds only what a lab user has a reason
# to change: shakecam.params.SmoothParams). Figures: docs/smoothing.md.

# ---- held-out model selection (select_and_fit)
#: share of each series' observed samples held out (9-12 samples of a 4 s record at 30 fps, 50-77
#: on the demo): a score over several runs, and a training fit that is still the record's
HELDOUT_FRACTION = 0.1
#: held-out runs start near the real gaps, the preference decaying over this many periods of the
#: lowest oscillator frequency (decaying over 0.5 s instead, the bench's medium mask picked WNJ
#: over the oscillator, with twice the RMSE) ...
HELDOUT_NEAR_GAPS_PERIODS = 1.0
#: ... or over this many seconds when no oscillator frequency is known (a period at 2 Hz)
HELDOUT_NEAR_GAPS_S = 0.5
#: seed of the held-out draws (series ``b`` draws with ``SEED + b``): reruns give identical bytes
SEED = 0
#: Newton iterations of each ML fit (one that has not converged by then keeps its best point;
#: logged at debug level)
ML_MAXITER = 40

# ---- the process noise's time profile (docs/smoothing.md, "A forcing that varies in time").
# Only for the residuals about the base-excitation mean: on a plain variant's quiet axis it took
# the measurement noise's growth at resonance for forcing (the demo's tag 1 y: 0.030 -> 0.106 mm),
# and stationary the `+base` variants lost the selection (-9 to -28 nats/sample held out)
#: the level is constant over +-this many periods of the lowest oscillator frequency (15 frames
#: without one): 0.5 and 2 moved the demo's selection or calibration either way (session 11)
PROCESS_NOISE_WINDOW_PERIODS = 1.0
#: EM iterations of the profile, before and after the ML refit given it
PROCESS_NOISE_ITERATIONS = 10

# ---- per-view noise on the exact clock (shakecam.smooth.em_view_noise)
#: EM iterations for the per-view noise variances (closed-form updates from a good start: the
#: selection's ML noise; the log-likelihood is in summary.json, em_loglik)
EM_ITERATIONS = 5
#: floor of every noise variance, mm^2 (0.01 mm): ML otherwise drives r to its 1e-8 bound on a
#: chirp, and the bands then ignore the measurement noise
MIN_R_MM2 = 1.0e-4

# ---- calibration of the filled samples' std (gap_std_scale; docs/smoothing.md, "Calibrated std")
#: the factor's range: held out among observed neighbours, runs are easier to fill than gaps in a
#: dense mask, so they may widen the model's band, never narrow it (floor 0.05 until session 7:
#: under-covered); 20 is far above every factor measured (about 3 at most, on the bench)
GAP_STD_SCALE_RANGE = (1.0, 20.0)
#: calibration runs mirror the gaps' phase in the oscillation within this tolerance (local RMS
#: units): runs at other phases than the gaps are easier or harder to fill and bias the factor
CALIBRATION_PHASE_TOLERANCE = 0.3
#: held-out sets are added until each series holds out this many samples: the split-conformal
#: 95.45 % rank exists from 21 (a 4 s record holds out 9-12 in one set) ...
CALIBRATION_MIN_SAMPLES = 21
#: ... up to this many sets (each a refit of the chosen kind)
CALIBRATION_MAX_REPLICATES = 8
#: with a forcing profile, only runs whose forcing level lies within this factor of the gaps'
#: 5-95 % range count (a run at a hammer tap set the demo's severe factor: 1.26 -> 1.17)
CALIBRATION_FORCING_RATIO = 2.0

# ---- the base-excitation mean (base_excitation_mean; docs/smoothing.md, "The shake table as the input")
#: at most this many modes in the forced response (a mode after the first is kept only where it
#: also predicts unseen blocks of the record: dynamics.fit_base_excitation)
BASE_INPUT_MODES = 3
#: the mean is used only where the forced response explains at least this share of the motion
#: relative to the base (below it the series is left to the plain models)
BASE_INPUT_MIN_R2 = 0.5


# ------------------------------------------------------------------------------------ views
def resolve_views(requested, campaign: Campaign, available) -> tuple[list[str], list[str]]:
    """Split the ``views`` parameter into (multi-view names, single-camera names) present in the data.

    Parameters
    ----------
    requested : list of str
        View names; ``"single"`` stands for every camera of the campaign (in campaign
        order); other names are views of displacement.parquet (``"all"``, ``"cam1+cam2"``,
        ``"cam2"``).
    campaign : Campaign
    available : iterable of str
        Views present in the measured rows.

    Returns
    -------
    multi, single : list of str
        Used multi-view names (in the requested order, the first is the primary) and
        camera names.
    """
    available = set(available)
    multi, single = [], []
    for name in requested:
        if name == "single":
            names = list(campaign.cameras)
        else:
            names = [name]
        for v in names:
            target = single if v in campaign.cameras else multi
            if v in available and v not in target:
                target.append(v)
            elif v not in available and name != "single":
                log.info("smooth: view %s not in the measured rows; skipped", v)
    return multi, single


# ------------------------------------------------------------------------------ association
@dataclass
class _TagData:
    """One tag's observations, associated to its reference grid.

    Attributes
    ----------
    grid_t : (N,) float
        Reference-clock time of each reference frame (s).
    stamps : (S,) float
        State-space clock: the grid instants and the used single-view stamps, increasing (s).
    grid_pos : (N,) int
        Index of each grid instant in ``stamps``.
    y : (S, V, 3) float
        Observations (mm) per stamp, view column and axis; NaN = missing.
    fit : (N, 3) float
        Fit column on the grid (mm), NaN where nothing observed.
    measured : (N,) bool
        Some used view has a sample at the grid instant.
    n_views : (N,) int
        Cameras contributing at the grid instant.
    n_obs : (V,) int
        Used samples per view column.
    measured_axes : (N, 3) bool
        Per axis: some used view measures that axis at the grid instant (single views do not
        measure the axis along the motion plane's normal).
    plane : (N, 3) float
        On the axes single views do not measure: their value at the grid instant (the motion
        plane's constraint, mean over the cameras that saw the tag there), NaN elsewhere.
    """

    grid_t: np.ndarray
    stamps: np.ndarray
    grid_pos: np.ndarray
    y: np.ndarray
    fit: np.ndarray
    measured: np.ndarray
    n_views: np.ndarray
    n_obs: np.ndarray
    measured_axes: np.ndarray
    plane: np.ndarray


def _single_view_axes(campaign: Campaign, multi: list[str]) -> np.ndarray:
    """(3,) bool: the axes single views measure, those in the motion plane; every axis without a
    multi-view track (nothing else observes the plane's normal: their plane constraint is used)."""
    if not multi:
        return np.ones(3, bool)
    return np.abs(np.asarray(campaign.motion_plane_normal, float)) < 0.5


def _frame_numbers(t: np.ndarray) -> np.ndarray:
    """Frame numbers (M,) of one camera's samples from their times (M,), s, for gap lengths."""
    if t.size < 2:
        return np.zeros(t.size, dtype=int)
    period = float(np.median(np.diff(t)))
    return np.round((t - t[0]) / period).astype(int)


def _associate(measured: pd.DataFrame, tag_id: int, grid_t: np.ndarray, multi: list[str], single: list[str],
               single_axes: np.ndarray, single_mode: str) -> _TagData:
    """Observations of one tag on its grid and union clock (see the module docstring)."""
    N = grid_t.size
    period = float(np.median(np.diff(grid_t))) if N > 1 else 1.0
    tol_same = 1e-6  # s: a single-view stamp this close to a grid instant is that instant
    V = len(multi) + len(single)
    d = measured[measured["tag_id"] == tag_id]
    cols = ["x_mm", "y_mm", "z_mm"]

    multi_obs = np.full((N, len(multi), 3), np.nan)
    multi_nv = np.zeros((N, len(multi)), dtype=int)
    for i, v in enumerate(multi):
        g = d[d["view"] == v].sort_values("time_s", kind="stable")
        if len(g) == 0:
            continue
        k, dist = _nearest(grid_t, g["time_s"].to_numpy(float))
        ok = dist <= 0.25 * period
        multi_obs[k[ok], i] = g[cols].to_numpy(float, copy=True)[ok]
        nv = g["n_views"].to_numpy() if "n_views" in g else np.full(len(g), 2)
        multi_nv[k[ok], i] = nv[ok]
    has_multi = np.any(np.isfinite(multi_obs[:, :, 0]), axis=1)

    fit = np.full((N, 3), np.nan)
    for i in range(len(multi)):  # first listed multi-view present at the instant
        m = np.isnan(fit) & np.isfinite(multi_obs[:, i])
        fit[m] = multi_obs[:, i][m]

    extra_t, extra_v, extra_y = [], [], []  # single-view samples on their own stamps
    on_grid = np.full((N, len(single), 3), np.nan)
    single_at = np.zeros((N, len(single)), dtype=bool)
    interp_fill = np.full((N, 3), np.nan)
    exact_fill = np.full((N, 3), np.nan)
    plane_sum, plane_n = np.zeros((N, 3)), np.zeros((N, 3))
    for j, cam in enumerate(single):
        g = d[d["view"] == cam].sort_values("time_s", kind="stable")
        g = g[np.isfinite(g["x_mm"].to_numpy(float))]
        if len(g) == 0:
            continue
        t = g["time_s"].to_numpy(float)
        xyz = g[cols].to_numpy(float, copy=True)
        k, dist = _nearest(grid_t, t)
        assoc = dist <= 0.5 * period
        # the axes a single view does not measure: its value there is the plane's constraint
        normal_ax = np.isfinite(xyz) & ~np.asarray(single_axes, bool)[None, :]
        np.add.at(plane_sum, k[assoc], np.where(normal_ax, xyz, 0.0)[assoc])
        np.add.at(plane_n, k[assoc], normal_ax[assoc].astype(float))
        xyz[:, ~single_axes] = np.nan
        single_at[k[assoc], j] = True
        keep = assoc.copy()
        if single_mode == "gaps":
            keep &= ~has_multi[k]
        same = keep & (dist <= tol_same)
        ks, vs = k[same], xyz[same]
        on_grid[ks, j] = vs
        exact_fill[ks] = np.where(np.isnan(exact_fill[ks]), vs, exact_fill[ks])
        own = keep & ~same
        extra_t.append(t[own])
        extra_v.append(np.full(int(own.sum()), len(multi) + j))
        extra_y.append(xyz[own])
        if np.any(dist[assoc] <= tol_same):
            continue  # this camera's samples lie on the grid (the reference camera)
        # fit column: another camera's track interpolated to the grid instants between two of its
        # consecutive frames (as the measure step associates pixels), never across its own gaps
        frames = _frame_numbers(t)
        qx = interpolate_track(t, frames, xyz[:, :2], grid_t, 0)
        qz = interpolate_track(t, frames, np.column_stack([xyz[:, 2], xyz[:, 2]]), grid_t, 0)
        q = np.column_stack([qx, qz[:, 0]])
        m = np.isnan(interp_fill) & np.isfinite(q)
        interp_fill[m] = q[m]
    for src in (exact_fill, interp_fill):
        m = np.isnan(fit) & np.isfinite(src)
        fit[m] = src[m]

    et = np.concatenate(extra_t) if extra_t else np.zeros(0)
    ev = np.concatenate(extra_v).astype(int) if extra_v else np.zeros(0, int)
    ey = np.concatenate(extra_y) if extra_y else np.zeros((0, 3))
    stamps, inv = np.unique(np.concatenate([grid_t, et]), return_inverse=True)
    grid_pos, extra_pos = inv[:N], inv[N:]
    y = np.full((stamps.size, V, 3), np.nan)
    y[grid_pos, :len(multi)] = multi_obs
    y[grid_pos, len(multi):] = on_grid
    y[extra_pos, ev] = ey

    if single_mode == "gaps":
        single_used = single_at & ~has_multi[:, None]
    else:
        single_used = single_at
    measured_k = has_multi | single_used.any(axis=1)
    # an axis that no single view measures (along the plane's normal) is a fill where only single views saw the tag
    measured_axes = has_multi[:, None] | (single_used.any(axis=1)[:, None] & np.asarray(single_axes, bool)[None, :])
    n_views = np.where(has_multi, multi_nv.max(axis=1) if multi else 0, single_used.sum(axis=1)).astype("int64")
    n_obs = np.sum(np.isfinite(y[:, :, 0]) | np.isfinite(y[:, :, 2]), axis=0)
    plane = np.where(plane_n > 0, plane_sum / np.maximum(plane_n, 1), np.nan)
    return _TagData(grid_t=grid_t, stamps=stamps, grid_pos=grid_pos, y=y, fit=fit, measured=measured_k,
                    n_views=n_views, n_obs=n_obs, measured_axes=measured_axes, plane=plane)


def record_on_grid(campaign: Campaign, displacement: pd.DataFrame, tid: int, sp: SmoothParams) -> tuple | None:
    """One tag's measured record on its reference grid, as the smooth step associates its views.

    (t (N,), xyz (N, 3), view): at the fused rows' instants, the first multi-view row, else a single
    view's row at the grid instant itself (the reference camera; none interpolated between frames),
    and the view that leads. It is what the smooth step fills from, on the grid alone: the record of
    the virtual gaps (:func:`shakecam.fill_check.virtual_gap_metrics`). None without fused rows or
    measured smooth views.
    """
    fused = displacement[(displacement["tag_id"] == tid) & (displacement["view"] == FUSED_VIEW)]
    if len(fused) < 2:
        return None
    measured = displacement[(displacement["source"] == "measured") & (displacement["view"] != FUSED_VIEW)]
    try:
        multi, single = resolve_views(sp.views, campaign, measured["view"].unique())
    except CampaignError:
        return None
    if not multi and not single:
        return None
    t = np.sort(fused["time_s"].to_numpy(float))
    td = _associate(measured, tid, t, multi, single, _single_view_axes(campaign, multi), "gaps")
    at_grid = td.y[td.grid_pos]  # (N, V, 3): each view at the grid instants themselves
    xyz = np.full((t.size, 3), np.nan)
    for v in range(at_grid.shape[1]):
        m = np.isnan(xyz) & np.isfinite(at_grid[:, v])
        xyz[m] = at_grid[:, v][m]
    return t, xyz, (multi[0] if multi else single[0])


def _plane_beyond_span(td: _TagData, axis: int, mean: np.ndarray, std: np.ndarray) -> int:
    """Frames before the first or after the last that measured ``axis`` (one along the plane's
    normal, which only multi-view rows measure) but that single views saw: there the estimate is
    the plane's constraint, with the axis' spread about it as its std. In place; returns the count.

    A smoother extrapolates such an axis from the last multi-view rows, and at a record's end those
    are the worst (the other cameras read by the 4-point or linear rule, depth from a fraction of a
    pixel): on an independent simulator's 4 s campaign the roof's y went 13 mm off over 4 frames,
    with a std of 1.3 mm. The single views' plane constraint is what they measure there; how far
    the tag leaves the plane is known from the frames that measured the axis.
    """
    idx = np.flatnonzero(td.measured_axes[:, axis])
    frames = np.arange(td.grid_t.size)
    on = np.isfinite(td.plane[:, axis])
    beyond = on & ((frames < idx[0]) | (frames > idx[-1]))
    if not beyond.any():
        return 0
    both = td.measured_axes[:, axis] & on & np.isfinite(td.fit[:, axis])
    dev = (td.fit[both, axis] - td.plane[both, axis]) if both.any() else td.fit[idx, axis] - np.nanmean(td.fit[idx, axis])
    spread = float(np.sqrt(np.nanmean(dev ** 2)))
    mean[beyond] = td.plane[beyond, axis]
    std[beyond] = spread
    return int(beyond.sum())


def _rest_noise_mm2(measured: pd.DataFrame, tag_id: int, views: list[str], rest_window_s) -> np.ndarray:
    """Measurement noise variance (V, 3) of each view and axis from the rest window (mm^2), NaN if unknown.

    While the structure is at rest the displacement is zero, so the spread of a view's
    samples there is its measurement noise (at rest: no blur, a lower bound for the
    noise in motion). Robust: ``(1.4826 MAD)^2`` over at least 5 samples.
    """
    out = np.full((len(views), 3), np.nan)
    d = measured[(measured["tag_id"] == tag_id) & (measured["time_s"] >= rest_window_s[0])
                 & (measured["time_s"] <= rest_window_s[1])]
    for i, v in enumerate(views):
        xyz = d.loc[d["view"] == v, ["x_mm", "y_mm", "z_mm"]].to_numpy(float)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        if len(xyz) >= 5:
            out[i] = _mad_variance(xyz)
    return out


def _mad_variance(v: np.ndarray) -> np.ndarray:
    """Robust variance per column (or of a 1-D array): ``(1.4826 MAD)^2``."""
    return (1.4826 * np.median(np.abs(v - np.median(v, axis=0)), axis=0)) ** 2


def rest_noise_mm2(y_rest: np.ndarray, floor_mm2: float = MIN_R_MM2) -> float:
    """Noise variance of a series at rest (mm^2): ``(1.4826 MAD)^2`` of its finite samples (at least 5),
    floored at ``floor_mm2``; the floor alone when there are too few."""
    v = np.asarray(y_rest, float)
    v = v[np.isfinite(v)]
    floor = float(floor_mm2)
    return max(float(_mad_variance(v)), floor) if v.size >= 5 else floor


# ------------------------------------------------------------------------- model selection
def _run_slices(mask: np.ndarray) -> list[slice]:
    """The runs of True in a 1-D bool array, as slices."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    e = np.flatnonzero(np.diff(m.astype(np.int8)))
    return [slice(int(a), int(b)) for a, b in zip(e[0::2], e[1::2])]


def _runs(mask: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a 1-D bool array."""
    return np.array([sl.stop - sl.start for sl in _run_slices(mask)], int)


def gap_matched_heldout(observed: np.ndarray, fraction: float = 0.1, seed: int = 0,
                        near_gaps_samples: float = 0.0, y_mm: np.ndarray | None = None,
                        phase_tolerance: float = 0.0, half_window: int = 15) -> np.ndarray:
    """Held-out runs of observed steps like the record's own gaps: their lengths, and near them.

    On runs of 1-8 samples held out anywhere (the former ``smooth.heldout_mask``) a model
    that wins (a polynomial, in the slow parts of a record) can lose badly
    across the record's real gaps, which happen where the motion is fastest (blur near
    resonance) and last a good part of a period there. Here run lengths are drawn from
    the lengths of the record's interior gaps, length-biased (a missing sample lies in a
    gap of length ``L`` with probability ~ ``L x count(L)``, so the held-out samples are
    weighted like the samples that will be filled), and with ``near_gaps_samples > 0``
    a run starts at step ``k`` with probability ~ ``exp(-distance(k, nearest real gap) /
    near_gaps_samples)``. With no interior gap: 1-8 samples, anywhere. Each run lies inside
    an observed stretch with an observed, not held-out neighbour on both sides (it does
    not lengthen a real gap).

    With ``y_mm`` and ``phase_tolerance > 0`` each run mirrors one real gap (drawn
    length-biased): its length, and where in the oscillation it sits. A gap over a peak
    has both observed neighbours far out on the same side of the local mean; one over a
    zero crossing has them near it, on opposite sides. With ``z`` the neighbours'
    deviations from the local mean in units of the local RMS (``+-half_window`` steps),
    the feature is ``(|z_before + z_after| / 2, |z_before - z_after| / 2)``, and a start
    is weighted by ``exp(-|feature - gap's feature|^2 / (2 phase_tolerance^2))``. Runs
    held out at other phases than the gaps are easier (or harder) to fill than the gaps
    and bias the calibration of :func:`gap_std_scale`.

    Parameters
    ----------
    observed : (N,) bool
        Steps with an observation.
    fraction : float
        Target fraction of the observed steps to hold out.
    seed : int
        Seed for ``numpy.random.default_rng``.
    near_gaps_samples : float
        Decay length (samples) of the preference for starts near real gaps; 0 = uniform.
    y_mm : (N,), optional
        The series (NaN where not observed), for phase matching.
    phase_tolerance : float
        Width of the phase match (units of local RMS); 0 = no phase matching.
    half_window : int
        Half-width (steps) of the local mean and RMS.

    Returns
    -------
    (N,) bool
        Held-out steps (a subset of ``observed``).
    """
    obs = np.asarray(observed, bool)
    held = np.zeros(obs.size, bool)
    idx = np.flatnonzero(obs)
    if idx.size < 3:
        return held
    first, last = int(idx[0]), int(idx[-1])
    lengths = _runs(~obs[first:last + 1])
    starts = np.arange(first + 1, last)
    if lengths.size == 0:
        lengths = np.arange(1, 9)
        w = np.ones(starts.size)
    else:
        miss = first + np.flatnonzero(~obs[first:last + 1])
        j = np.clip(np.searchsorted(miss, starts), 1, miss.size) if miss.size > 1 else np.ones(starts.size, int)
        dist = np.minimum(np.abs(starts - miss[j - 1]), np.abs(miss[np.minimum(j, miss.size - 1)] - starts))
        w = np.exp(-dist / float(near_gaps_samples)) if near_gaps_samples > 0 else np.ones(starts.size)
    if not w.sum() > 0:
        return held
    w = w / w.sum()
    weights = lengths / lengths.sum()
    rng = np.random.default_rng(seed)
    target = int(round(fraction * obs.sum()))
    phase = None
    if y_mm is not None and phase_tolerance > 0 and lengths.size and int(np.sum(~obs[first:last + 1])) > 0:
        z = _local_z(np.where(obs, np.asarray(y_mm, float), np.nan), max(int(half_window), 1))
        gaps = _run_slices(~obs[first:last + 1])
        g_start = first + np.array([g.start for g in gaps])
        g_len = np.array([g.stop - g.start for g in gaps])
        gap_feat = _phase_feature(z[g_start - 1], z[g_start + g_len])
        ok = np.all(np.isfinite(gap_feat), axis=1)
        if ok.any():
            g_len, gap_feat = g_len[ok], gap_feat[ok]
            cand = {}
            for L in np.unique(g_len):
                after = np.minimum(starts + L, obs.size - 1)
                cand[int(L)] = _phase_feature(z[starts - 1], z[after])
            phase = (g_len, gap_feat, g_len / g_len.sum(), cand)
    for _ in range(50 * max(target, 1)):
        if held.sum() >= target:
            break
        if phase is None:
            L = int(rng.choice(lengths, p=weights))
            p = w
        else:
            g_len, gap_feat, g_w, cand = phase
            g = int(rng.choice(g_len.size, p=g_w))
            L = int(g_len[g])
            d2 = np.sum((cand[L] - gap_feat[g]) ** 2, axis=1)
            p = w * np.exp(-0.5 * np.where(np.isfinite(d2), d2, np.inf) / phase_tolerance ** 2)
            if not p.sum() > 0:
                continue
            p = p / p.sum()
        start = int(rng.choice(starts, p=p))
        win = slice(start - 1, start + L + 1)
        if start + L <= last and obs[win].all() and not held[win].any():
            held[start:start + L] = True
    return held


def _local_mean_std(y: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std of the observed samples within +-half steps of each step (NaN-aware)."""
    fin = np.isfinite(y)
    v = np.where(fin, y, 0.0)
    k = np.ones(2 * half + 1)
    n = np.convolve(fin.astype(float), k, mode="same")
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.convolve(v, k, mode="same") / n
        return mean, np.sqrt(np.maximum(np.convolve(v * v, k, mode="same") / n - mean ** 2, 0.0))


def _local_z(y: np.ndarray, half: int) -> np.ndarray:
    """Deviation from the local mean in units of the local std about it (+-half steps); NaN where not observed."""
    mean, std = _local_mean_std(y, half)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isfinite(y), (y - mean) / np.maximum(std, 1e-150), np.nan)


def _phase_feature(z_before: np.ndarray, z_after: np.ndarray) -> np.ndarray:
    """(|zb + za| / 2, |zb - za| / 2): over a peak (large, small), over a zero crossing (small, large)."""
    return np.column_stack([np.abs(z_before + z_after) / 2, np.abs(z_before - z_after) / 2])


def select_and_fit(t_s: np.ndarray, y_mm: np.ndarray, kinds: list[str], freqs, sp: SmoothParams,
                   r_floor_mm2: np.ndarray | None = None, mean_mm: np.ndarray | None = None,
                   mean_freqs=None) -> tuple[list[smooth.SmoothResult], list[dict]]:
    """Model kind per series by held-out predictive likelihood on gap-like runs, then ML on all data.

    Every candidate is fitted (batched :func:`shakecam.smooth.smooth_tracks`) on the record
    minus the runs of :func:`gap_matched_heldout`; its score is the mean *marginal*
    predictive log-density of the held-out samples given the training samples,
    ``log N(y_k; m^s_k, (s^s_k)^2 + r)`` with the RTS mean and std of the training fit:
    the distribution the step reports for a filled sample. (The joint density
    ``log p(y_held | y_train)`` that the former ``smooth_tracks(model="auto")`` scored factorises
    along each held-out run into one-step-ahead terms that every smooth model predicts
    well, so across gaps of ~10 frames near resonance it preferred a polynomial model
    whose gap fill was 10 mm off over the oscillator's 0.1 mm.) The best kind of each
    series is refitted on all its observed samples. Never by truth.

    Parameters
    ----------
    t_s : (N,)
        Clock (s).
    y_mm : (B, N)
        Series (mm), NaN = missing; each with at least 8 observed samples.
    kinds : list of str
        Candidate kinds (one: no selection).
    freqs : (M,) or None
        Oscillator frequencies (Hz).
    sp : SmoothParams
        The ``smooth`` parameters (the oscillators' damping, modes, offset, fit_modal).
    r_floor_mm2 : (B,), optional
        Lower bounds of each series' noise variance (mm^2), e.g. its noise at rest.
    mean_mm : (B, N), optional
        A deterministic mean model per series (the base excitation's forced response,
        :func:`base_excitation_mean`; rows of 0 = none): every kind is also scored on
        ``y - mean`` on the same held-out runs (with ``mean_freqs`` for the oscillators),
        and per series the better of the two variants wins; the results' means then
        include it (``SmoothResult.mean_model_mm``).
    mean_freqs : (M,), optional
        Oscillator frequencies of the residuals ``y - mean`` (default ``freqs``).

    Returns
    -------
    results : list of B SmoothResult
        Fits on all data (V = 1).
    heldout : list of B dict
        Held-out score per candidate (empty without selection); a candidate on the residual
        about the mean model is named ``"<kind>+base"``.
    """
    B = y_mm.shape[0]
    floor = None if r_floor_mm2 is None else np.broadcast_to(np.asarray(r_floor_mm2, float), (B,))
    obs = np.isfinite(y_mm)
    dt = float(np.median(np.diff(t_s)))
    half = _motion_window(freqs, dt)
    f_lo = lowest_frequency(freqs)
    if f_lo is not None:
        near = HELDOUT_NEAR_GAPS_PERIODS / (f_lo * dt)  # periods of the lowest oscillator frequency
    else:
        near = HELDOUT_NEAR_GAPS_S / dt
    frac, seed = HELDOUT_FRACTION, SEED
    # variants: the series itself, and its residual about the mean model where one is given
    with_mean = mean_mm is not None and bool(np.any(np.asarray(mean_mm) != 0))
    variants = {"": (y_mm, freqs)}
    if with_mean:
        mean_mm = np.asarray(mean_mm, float)
        variants["+base"] = (y_mm - mean_mm, freqs if mean_freqs is None else mean_freqs)
    cands = [(v, k) for v in variants for k in kinds]

    # the residuals about the mean model get a process noise whose level varies in time, constant over
    # +-PROCESS_NOISE_WINDOW_PERIODS periods
    q_window = max(int(round(PROCESS_NOISE_WINDOW_PERIODS * half)), 1)

    def kw(v: str) -> dict:
        return dict(modal_frequencies_hz=variants[v][1], damping_ratios=float(sp.damping_ratio),
                    n_modes=int(sp.n_modes), offset=bool(sp.offset), fit_modal=bool(sp.fit_modal),
                    maxiter=ML_MAXITER, q_window_steps=q_window if v else None,
                    q_iterations=PROCESS_NOISE_ITERATIONS)

    scores: dict[tuple, np.ndarray] = {}
    sel_fits: dict[tuple, list] = {}
    # the residual about the mean has the measurement's noise: r of the series' own best model, fixed
    # (free, ML would explain the residual's structure as noise and then not follow it: the stop of
    # a test, 4 mm off measured frames)
    r_fixed = None

    def r_bounds(v: str, sel=slice(None)):
        if v and r_fixed is not None:
            return r_fixed[sel], r_fixed[sel]
        return (None if floor is None else floor[sel]), None

    held = np.zeros_like(obs)
    if len(cands) > 1:
        held = np.array([gap_matched_heldout(obs[b], frac, seed + b, near) for b in range(B)])
        for v, k in cands:
            yv = variants[v][0]
            if v and r_fixed is None:
                plain = [max(kinds, key=lambda k_: scores[("", k_)][b]) for b in range(B)]
                r_fixed = np.array([float(np.mean(sel_fits[("", plain[b])][b].model.params["r_mm2"]))
                                    for b in range(B)])
            lo_r, hi_r = r_bounds(v)
            fits = smooth.smooth_tracks(t_s, np.where(held, np.nan, yv), model=k, r_floor_mm2=lo_r,
                                        r_ceiling_mm2=hi_r, **kw(v))
            sc = _marginal_scores(fits, yv, held, first=(v, k) == cands[0])
            if v:
                sc[~np.any(mean_mm != 0, axis=1)] = -np.inf  # no mean model for the series: nothing to try
            scores[(v, k)] = sc
            sel_fits[(v, k)] = fits
            log.info("smooth: held-out marginal log-density %s%s: %s nats/sample", k, v, np.round(sc, 3).tolist())
        best = [max(cands, key=lambda c: scores[c][b]) for b in range(B)]
        if with_mean:
            # the mean model must also explain the observed samples, not only the held-out runs: the
            # log-likelihood of the training samples of each variant's best kind (comparable: the
            # mean is deterministic, p(y) = p(y - mean))
            for b in range(B):
                if best[b][0]:
                    ll = {v: max(sel_fits[(v, k)][b].loglik for k in kinds) for v in variants}
                    if not ll["+base"] > ll[""]:
                        best[b] = max([c for c in cands if not c[0]], key=lambda c: scores[c][b])
    else:
        best = [cands[0]] * B
    # Calibration of the filled samples' std: on runs that mirror the gaps (length, phase), with
    # the chosen kind fitted without them.
    held_c = _calibration_runs(y_mm, frac, seed, near, half)
    results: list = [None] * B
    for c in cands:
        v, k = c
        sel = np.array([b for b in range(B) if best[b] == c], int)
        if not sel.size:
            continue
        yv = variants[v][0][sel]
        fl, ce = r_bounds(v, sel)
        cal = [smooth.smooth_tracks(t_s, np.where(hc[sel], np.nan, yv), model=k, r_floor_mm2=fl, r_ceiling_mm2=ce,
                                    **kw(v)) for hc in held_c]
        scale = np.array([gap_std_scale(yv[j], [cc[j] for cc in cal], [hc[b] for hc in held_c], half_window=half)
                          for j, b in enumerate(sel)])
        final = smooth.smooth_tracks(t_s, yv, model=k, r_floor_mm2=fl, r_ceiling_mm2=ce, **kw(v))
        for j, (b, r) in enumerate(zip(sel, final)):
            r.gap_std_scale = float(scale[j])
            if v:
                r.mean_model_mm = mean_mm[b].copy()
                r.mean_mm = r.mean_mm + mean_mm[b]
                r.filtered_mean_mm = r.filtered_mean_mm + mean_mm[b]
                r.model_name = r.model_name + v
            results[b] = r
    log.info("smooth: std scale on filled steps (held-out calibration) %s",
             np.round([r.gap_std_scale for r in results], 3).tolist())
    return results, [{k + v: float(scores[(v, k)][b]) for v, k in cands} if scores else {} for b in range(B)]


def _marginal_scores(fits: list, y_mm: np.ndarray, held: np.ndarray, first: bool) -> np.ndarray:
    """(B,) mean marginal predictive log-density of each series' held-out samples (nats/sample),
    ``log N(y; m^s, s^2 + r)`` under its fit without them; a series with nothing held out scores 0
    for the ``first`` candidate and -inf for the others (the first kind wins)."""
    sc = np.zeros(len(fits))
    for b, f in enumerate(fits):
        if not held[b].any():
            sc[b] = 0.0 if first else -np.inf
            continue
        var = f.std_mm[held[b]] ** 2 + _noise_mm2(f)[held[b]]
        e = y_mm[b, held[b]] - f.mean_mm[held[b]]
        sc[b] = float(np.mean(-0.5 * (np.log(2 * np.pi * var) + e * e / var)))
    return sc


def _calibration_runs(y_mm: np.ndarray, fraction: float, seed: int, near: float, half: int) -> list[np.ndarray]:
    """The calibration's held-out sets, each (B, N): runs that mirror the gaps' lengths and phase
    (:func:`gap_matched_heldout` with CALIBRATION_PHASE_TOLERANCE). A short record holds out few
    samples per set (the 4 s lab campaigns: 9-11 in 2-5 runs), and with fewer than 3 runs left by
    the guards the model's own band stayed (2x too narrow on an independent simulator's 4 s
    campaign): more sets until the 95.45 % conformal rank exists (:func:`_calibration_sets`)."""
    obs = np.isfinite(y_mm)

    def draw(i: int) -> np.ndarray:
        return np.array([gap_matched_heldout(obs[b], fraction, seed + b + 7919 * i, near, y_mm=y_mm[b],
                                             phase_tolerance=CALIBRATION_PHASE_TOLERANCE, half_window=half)
                         for b in range(y_mm.shape[0])])
    sets = [draw(0)]
    return sets + [draw(i) for i in range(1, _calibration_sets(list(sets[0])))]


def _calibration_sets(held: list[np.ndarray]) -> int:
    """Held-out sets for the calibration: enough that each series holds out at least
    CALIBRATION_MIN_SAMPLES (the split-conformal 95.45 % quantile needs 21), at most
    CALIBRATION_MAX_REPLICATES; 1 when nothing is held out."""
    counts = [int(np.sum(h)) for h in held if np.any(h)]
    if not counts:
        return 1
    sets = int(np.ceil(float(CALIBRATION_MIN_SAMPLES) / min(counts)))
    return int(np.clip(sets, 1, CALIBRATION_MAX_REPLICATES))


def _spread(profile: np.ndarray | None) -> dict | None:
    """Quantiles of a noise profile for summary.json."""
    if profile is None:
        return None
    return {k: float(np.quantile(profile, q)) for k, q in (("p05", 0.05), ("median", 0.5), ("p95", 0.95),
                                                          ("max", 1.0))}


def _noise_mm2(fit: smooth.SmoothResult) -> np.ndarray:
    """(N,) measurement noise variance of a fit at each step (mm^2): its r."""
    r = float(np.mean(fit.model.params["r_mm2"]))
    return r * np.ones(np.shape(fit.mean_mm))


def _motion_window(freqs, dt_s: float) -> int:
    """Half-width (steps) for the local motion level: one period of the lowest oscillator frequency, else 15."""
    f = lowest_frequency(freqs)
    if f is None or not dt_s > 0:
        return 15
    return int(np.clip(round(1.0 / (f * dt_s)), 5, 300))


def lowest_frequency(freqs) -> float | None:
    """The lowest positive finite frequency (Hz) of ``freqs``, None without one: the record's
    dominant mode, which sets the base-excitation search and the held-out runs' reach."""
    f = np.asarray(freqs if freqs is not None else [], float).ravel()
    f = f[np.isfinite(f) & (f > 0)]
    return float(f.min()) if f.size else None


def _interior_gaps(y_mm: np.ndarray, held: np.ndarray) -> np.ndarray:
    """The real gaps between the first and last samples: NaN in ``y_mm`` and not held out."""
    obs = np.isfinite(y_mm) | held
    idx = np.flatnonzero(obs)
    gap = np.zeros(obs.size, bool)
    if idx.size:
        gap[idx[0]:idx[-1] + 1] = ~obs[idx[0]:idx[-1] + 1]
    return gap


def _gap_level(y_mm: np.ndarray, held: np.ndarray, half: int) -> tuple[np.ndarray, float]:
    """Local motion level with the held-out samples removed, and its median over the real interior gaps
    (NaN without interior gaps)."""
    level = _local_mean_std(np.where(held, np.nan, y_mm), max(half, 1))[1]  # local motion level
    gap = _interior_gaps(y_mm, held)
    return level, (float(np.nanmedian(level[gap])) if gap.any() else float("nan"))


def _runs_moving_like_the_gaps(y_mm: np.ndarray, held: np.ndarray, half: int) -> np.ndarray:
    """The held-out runs whose surroundings move at least half as much as the real gaps' do.

    A run held out where the structure is at rest says nothing about a gap at resonance
    (on a 4 s record with 40 % of its motion masked, such runs set the std 10x too small).
    Motion level = std of the observed samples within +-``half`` steps. Without interior
    gaps every run is kept.
    """
    level, ref = _gap_level(y_mm, held, half)
    if not np.isfinite(ref):
        return held
    out = held.copy()
    for sl in _run_slices(held):
        if not np.nanmean(level[sl]) >= 0.5 * ref:
            out[sl] = False
    return out


def _runs_forced_like_the_gaps(y_mm: np.ndarray, fit, held: np.ndarray, ratio: float | None) -> np.ndarray:
    """The held-out runs whose forcing level lies within ``ratio`` of the real gaps' (5-95 % range).

    A fit with a forcing profile (``fit.q_weight``) says which regime each step is in: a
    held-out run at a hammer tap (forcing 20-70x the stationary level) or in the quiet before
    a test (0.01x) measures another regime's errors than gaps at resonance (0.1-2x): conformal
    calibration assumes the runs exchangeable with the gaps. Without a profile, or when fewer
    than 3 runs would be left, every run is kept.
    """
    w = getattr(fit, "q_weight", None)
    if not ratio or w is None:
        return held
    gap = _interior_gaps(y_mm, held)
    if not gap.any():
        return held
    lo, hi = np.quantile(w[gap], [0.05, 0.95])
    out = held.copy()
    runs = _run_slices(held)
    kept = 0
    for sl in runs:
        level = float(np.mean(w[sl]))
        if lo / ratio <= level <= hi * ratio:
            kept += 1
        else:
            out[sl] = False
    return out if kept >= 3 else held


def gap_std_scale(y_mm: np.ndarray, fit, held: np.ndarray, half_window: int | None = None,
                  scale_range: tuple[float, float] = GAP_STD_SCALE_RANGE,
                  forcing_ratio: float | None = CALIBRATION_FORCING_RATIO) -> float:
    """Calibration factor for the std of filled samples, from held-out gap-like runs.

    The model's smoother std on a gap assumes its process noise is white and stationary.
    A forced response near resonance is neither (it is far more predictable across a
    gap than white forcing of the same power): in the paper's virtual experiment on the
    demo roof the +-2 sigma band covered 100 % of the truth with a std 3-7x the actual
    error. On the held-out runs ``e = y - m`` has ``E[e^2] = c^2 s^2 + r`` (truth error
    scaled by c, plus measurement noise).

    * Motion level: the error of a fill across a gap grows with the motion's amplitude
      there (an amplitude or phase error of the model is a share of the motion), while
      held-out runs lie where it moves less than in the gaps (the gaps are where it moves
      most). Each run's fill error (its ``e^2 - r``) is scaled by ``g = (gaps' level /
      run's level)^2`` (clipped to 1/4..4), level = local std.
    * Conformal factor: ``c`` is taken so that the band on the measurement,
      ``+-2 sqrt(c^2 s^2 / g + r)`` (under the model as likely to cover ``y`` as ``+-2 c s``
      the truth), covers 95.45 % of the held-out samples (split-conformal: the
      ``ceil((n + 1) 0.9545)``-th smallest score ``sqrt(g (e^2 / 4 - r)) / s``, the least
      ``c`` that covers the sample; with fewer than 21 samples that rank is past the last,
      and the model's band is only ever widened, to the largest score, never narrowed). It
      aims at the coverage itself, so heavy tails (a few runs over a peak filled badly)
      widen the band as they should. (A chi-square bound on the RMS and the unscaled
      errors were measured and lost: docs/smoothing.md, session 11.)

    Clipped to ``scale_range``. Never by truth. (Pooling the estimate over a campaign's
    series was tried: worse, because the quiet axes' runs pull it down.)

    Parameters
    ----------
    y_mm : (N,)
        The series with the real gaps (NaN) and the held-out samples observed.
    fit : SmoothResult or list of SmoothResult
        The fit on the series minus the held-out samples (one per held-out set).
    held : (N,) bool, or (R, N) with a list of R fits
        Held-out steps (replicate sets are pooled).
    half_window : int, optional
        Half-width (steps) of the local motion level (default 15).
    scale_range : (lo, hi)
        The factor's range (default GAP_STD_SCALE_RANGE: widen, never narrow).
    forcing_ratio : float or None
        :func:`_runs_forced_like_the_gaps`' ratio (None: every run, whatever its forcing).

    Returns
    -------
    float
        The factor (1.0 when nothing was held out).
    """
    fits = list(fit) if isinstance(fit, (list, tuple)) else [fit]
    helds = [np.asarray(h, bool) for h in (held if isinstance(fit, (list, tuple)) else [held])]
    if not any(h.any() for h in helds):
        return 1.0
    half = int(half_window) if half_window else 15
    scores, n_runs = [], 0
    for f, h in zip(fits, helds):
        h = _runs_forced_like_the_gaps(y_mm, f, _runs_moving_like_the_gaps(y_mm, h, half), forcing_ratio)
        runs = _run_slices(h)
        if not runs:
            continue
        e2 = (y_mm - f.mean_mm) ** 2
        s2 = f.std_mm ** 2
        r = _noise_mm2(f)
        if not (np.all(np.isfinite(e2[h])) and np.all(np.isfinite(s2[h]))) or np.sum(s2[h]) <= 0:
            continue
        level, ref = _gap_level(y_mm, h, half)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio2 = [(ref / np.nanmean(level[sl])) ** 2 for sl in runs]
        # no motion about the run nor the gaps (0 / 0): no evidence for a gain
        gain = [np.clip(g, 0.25, 4.0) if np.isfinite(ref) and not np.isnan(g) else 1.0 for g in ratio2]
        n_runs += len(runs)
        for g, sl in zip(gain, runs):
            # the smallest c whose band on y, +-2 sqrt(c^2 s^2 / g + r), covers the sample (noise
            # subtracted after the halving: sqrt(e^2 - r) / 2 would leave 3/4 of it in the score,
            # and c 1.5-2.6x too large where r is of the order of s^2, on short gaps)
            scores.append(np.sqrt(g * np.maximum(e2[sl] / 4.0 - r[sl], 0.0) / np.maximum(s2[sl], 1e-300)))
    if n_runs < 3:
        return 1.0  # no held-out run where the structure moves as it does in the gaps: keep the model's std
    # split-conformal: the factor that makes +-2 c s cover 95.4 % of the held-out samples
    score = np.sort(np.concatenate(scores))
    k = int(np.ceil((score.size + 1) * 0.9545)) - 1
    if k >= score.size:
        # under 21 samples the 95.45 % quantile is unbounded (the conformal rule's +inf):
        # too little evidence to narrow the model's band, only to widen it
        c2 = max(1.0, float(score[-1])) ** 2
    else:
        c2 = float(score[k]) ** 2
    lo, hi = float(scale_range[0]), float(scale_range[1])
    return float(np.clip(np.sqrt(max(c2, 0.0)), lo, hi))


# ------------------------------------------------------------------------------------- core
def _fill_short_gaps(t: np.ndarray, y: np.ndarray, min_fraction: float = 0.9) -> np.ndarray | None:
    """``y`` (N,) with its NaNs filled by a cubic spline through the observed samples, or None
    when fewer than ``min_fraction`` of them are observed."""
    obs = np.isfinite(y)
    if obs.sum() < max(8, min_fraction * y.size):
        return None
    if obs.all():
        return y.astype(float, copy=True)
    from scipy.interpolate import CubicSpline

    out = y.astype(float, copy=True)
    out[~obs] = CubicSpline(t[obs], y[obs])(t[~obs])
    return out


def splined_mean(tracks: list[tuple[np.ndarray, np.ndarray]], t: np.ndarray) -> np.ndarray | None:
    """Mean over tracks ``(t_k, y_k)`` of their cubic splines at ``t`` (NaN outside a track and
    more than 1.5 sample periods from its nearest sample), None without a track of 8 samples: the
    base tags' motion at another tag's instants (the base-excitation input)."""
    from scipy.interpolate import CubicSpline

    out = []
    for tk, yk in tracks:
        ok = np.isfinite(yk)
        if ok.sum() < 8:
            continue
        tk, yk = tk[ok], yk[ok]
        v = CubicSpline(tk, yk)(t)
        k, dist = _nearest(tk, t)
        out.append(np.where(dist <= 1.5 * float(np.median(np.diff(tk))), v, np.nan))
    if not out:
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.stack(out), axis=0)


def _base_at(data: dict, base_ids: list[int], axis: int, t: np.ndarray) -> np.ndarray | None:
    """The base tags' mean fit column on ``axis`` at the instants ``t`` (:func:`splined_mean`)."""
    return splined_mean([(data[b].grid_t, data[b].fit[:, axis]) for b in base_ids], t)


def base_excitation_mean(t_s: np.ndarray, y_mm: np.ndarray, base_mm: np.ndarray | None,
                         f0_hz: float | None) -> tuple[np.ndarray, list]:
    """The base-excitation mean model of series on a shake table (:func:`shakecam.dynamics.fit_base_excitation`).

    :func:`select_and_fit` then scores every kind also on ``y - mean`` and keeps, per series,
    the better variant; with the mean, the estimate is the mean plus the residual's fill.

    Parameters
    ----------
    t_s : (N,)
        Clock (s).
    y_mm : (B, N)
        Series (mm), NaN = missing.
    base_mm : (N,) or None
        The base's measured displacement on the same axis (NaN = missing; a spline bridges
        its gaps when at least 90 % of it is observed).
    f0_hz : float or None
        The record's dominant frequency (centre of the search).

    Returns
    -------
    mean : (B, N)
        The mean model (mm); 0 where not used.
    fits : list of B (shakecam.dynamics.BaseExcitationFit or None)
    """
    y = np.atleast_2d(np.asarray(y_mm, float))
    zero = np.zeros_like(y)
    if base_mm is None or f0_hz is None or not np.isfinite(f0_hz) or f0_hz <= 0:
        return zero, [None] * y.shape[0]
    base = _fill_short_gaps(np.asarray(t_s, float), np.asarray(base_mm, float))
    if base is None:
        return zero, [None] * y.shape[0]
    fits, mean = dynamics.fit_base_excitation(t_s, y, base, float(f0_hz), n_modes=BASE_INPUT_MODES,
                                            min_r2=BASE_INPUT_MIN_R2)
    return np.where(np.isfinite(mean), mean, 0.0), fits


def _stamp_values(grid_t: np.ndarray, values: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """A function known on the grid instants, at the union clock's stamps (cubic spline between instants)."""
    if stamps.size == grid_t.size and np.array_equal(stamps, grid_t):
        return values
    from scipy.interpolate import CubicSpline

    out = CubicSpline(grid_t, values)(stamps)
    on = np.searchsorted(grid_t, stamps)
    hit = (on < grid_t.size) & (grid_t[np.minimum(on, grid_t.size - 1)] == stamps)
    out[hit] = values[on[hit]]
    return out


def level_accuracy(t_s: list[np.ndarray], d_mm: list[np.ndarray], measured: list[np.ndarray],
                   half_window: int) -> list[np.ndarray] | None:
    """Accuracy std (mm) of each tag of one level on one axis, from how the level's tags disagree.

    The smoother's std of a measured frame is the noise-only precision: it does not see the
    measure step's errors that are correlated in time (pose, a blurred tag's sub-pixel bias,
    the timing of a moving tag), 2-4x that std on the demo. A floor of a shake-table frame is
    rigid in its plane, so its tags move as one; with independent errors of equal variance
    ``sigma^2``, tag ``i``'s deviation from the mean of the other ``n - 1`` has variance
    ``sigma^2 n / (n - 1)``. So ``sigma_i^2(t)`` is the windowed mean (+-``half_window`` steps,
    triangular) of ``(d_i - mean_j d_j)^2 (n - 1) / n`` over the frames every tag measured.
    Real relative motion (torsion, an out-of-plane floor mode) counts as error: the term is
    conservative there. Errors common to the level's tags (one camera's pose, the sync offset)
    are not in it.

    Parameters
    ----------
    t_s : list of n (N_i,) arrays
        Each tag's clock, increasing (the reference frames; a rolling shutter exposes each
        tag's row at its own instant, so the others are read at tag ``i``'s instants by a
        cubic spline, and count as measured there when their nearest frame, within half a
        frame, is).
    d_mm : list of n (N_i,) arrays
        Each tag's estimate on that clock (mm), finite where the spline reads it.
    measured : list of n (N_i,) bool arrays
        Frames where the tag was measured (filled frames carry the fill's error, not the
        measurement's).
    half_window : int
        Half-width (frames) of the window.

    Returns
    -------
    list of n (N_i,) arrays, or None
        Per tag, on its clock; None with fewer than 2 tags or no frame every tag measured.
    """
    from scipy.interpolate import CubicSpline

    n = len(d_mm)
    if n < 2:
        return None
    t = [np.asarray(x, float) for x in t_s]
    d = [np.asarray(x, float) for x in d_mm]
    meas = [np.asarray(m, bool) & np.isfinite(x) for m, x in zip(measured, d)]
    out, any_ok = [], False
    for i in range(n):
        others, ok = [], meas[i].copy()
        for j in range(n):
            if j == i:
                continue
            if t[j].shape == t[i].shape and np.allclose(t[j], t[i], rtol=0.0, atol=1e-7):
                others.append(d[j])
                ok &= meas[j]
                continue
            fin = np.isfinite(d[j])
            if fin.sum() < 4:
                return None
            others.append(CubicSpline(t[j][fin], d[j][fin], extrapolate=False)(t[i]))
            # tag j measured at tag i's instant: its nearest frame, within half a frame
            k, dist = _nearest(t[j], t[i])
            ok &= meas[j][k] & (dist <= 0.5 * float(np.median(np.diff(t[j]))))
        dev2 = (d[i] - np.mean(others, axis=0)) ** 2 * (n - 1) / n
        valid = ok & np.isfinite(dev2)
        any_ok |= bool(valid.any())
        w = smooth.windowed_mean(dev2[None], valid[None], half_window)[0]
        w = np.where(np.isfinite(w), w, np.nanmedian(w) if np.isfinite(w).any() else 0.0)
        out.append(np.sqrt(w))
    return out if any_ok else None


def _base_excitation_means(campaign: Campaign, data: dict, series: list[tuple], fit_cols: list[np.ndarray],
                           t_nom: np.ndarray, freqs, kinds: list[str], sp: SmoothParams) -> tuple[dict, dict, object]:
    """The base-excitation mean of every moving series on the nominal clock (the shake table's
    measured motion as the input, :func:`base_excitation_mean`), per axis: (mean per series, 0 where
    not used; its BaseExcitationFit per moving series; the residuals' oscillator frequencies, None
    when not needed)."""
    n_frames = t_nom.size
    tags = sorted(data)
    mean_grid = {s: np.zeros(n_frames) for s in series}
    base_fits: dict[tuple, object] = {}
    base_ids = [t for t in tags if campaign.tracked_tags[t].level == 0 and data[t].grid_t.size == n_frames]
    moving = [i for i, (tid, _) in enumerate(series) if campaign.tracked_tags[tid].level != 0]
    if sp.base_input and base_ids and moving:
        f0 = lowest_frequency(freqs)
        if f0 is None:  # no oscillator frequencies yet: the periodogram of the most moving series
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                ib = moving[int(np.nanargmax([np.nanstd(fit_cols[i]) for i in moving]))]
            f0 = float(np.atleast_1d(smooth.find_modal_frequencies(t_nom, fit_cols[ib], n_modes=1))[0])
        for i in moving:
            tid, a = series[i]
            # the base at this tag's own instants (a rolling shutter exposes rows at different times)
            base = _base_at(data, base_ids, a, data[tid].grid_t)
            m, fits = base_excitation_mean(t_nom, fit_cols[i][None], base, f0)
            base_fits[series[i]] = fits[0]
            if fits[0] is not None and fits[0].used:
                mean_grid[series[i]] = m[0]
        n_used = sum(1 for f in base_fits.values() if f is not None and f.used)
        log.info("smooth: base-excitation mean (base tags %s) fitted on %d of %d series", base_ids, n_used,
                 len(moving))
    any_mean = any(np.any(m != 0) for m in mean_grid.values())
    mean_freqs = None
    if any_mean and sp.modal_frequencies_hz is None and "oscillators" in kinds:
        # the residuals' frequencies: the periodogram of the most moving series' residual
        with_m = [i for i, s in enumerate(series) if np.any(mean_grid[s] != 0)]
        with np.errstate(all="ignore"):
            ib = with_m[int(np.nanargmax([np.nanstd(fit_cols[i] - mean_grid[series[i]]) for i in with_m]))]
        mean_freqs = smooth.find_modal_frequencies(t_nom, fit_cols[ib] - mean_grid[series[ib]],
                                                   n_modes=sp.n_modes)
    return mean_grid, base_fits, mean_freqs


def _exact_clock_pass(data: dict, series: list[tuple], results: list, mean_grid: dict, rest_r: dict,
                      V: int) -> tuple[list, dict, dict, dict, dict]:
    """Per-view noise (EM) and the final KF + RTS pass of every series on its tag's exact clock,
    batched by model structure (:func:`shakecam.smooth.em_view_noise`), about the base-excitation
    mean: (per-view models, estimate and std per series on the grid, r per view, EM log-likelihoods)."""
    groups: dict[tuple, list[int]] = {}
    models = []
    for i, res in enumerate(results):
        r1 = float(res.model.params["r_mm2"][0])
        mv = res.model.with_params(r_mm2=np.full(V, r1))
        models.append(mv)
        groups.setdefault((mv.kind, mv.n_modes, mv.offset), []).append(i)
    est_mean = {s: None for s in series}
    est_std = {s: None for s in series}
    r_used: dict[tuple, np.ndarray] = {}
    em_ll: dict[tuple, list] = {}

    def at_stamps(i, profile):
        """A noise profile on the nominal clock, at series i's exact stamps."""
        td = data[series[i][0]]
        return None if profile is None else np.interp(td.stamps, td.grid_t, profile)

    for key, members in sorted(groups.items(), key=lambda kv: kv[1][0]):
        st = [data[series[i][0]].stamps for i in members]
        # the residual about the base-excitation mean, on each tag's exact clock
        ys = [data[series[i][0]].y[:, :, series[i][1]]
              - _stamp_values(data[series[i][0]].grid_t, mean_grid[series[i]], data[series[i][0]].stamps)[:, None]
              for i in members]
        r0 = np.stack([models[i].params["r_mm2"] for i in members])
        # floor: the configured minimum, raised to each view's noise at rest (ML on a deterministic
        # forced response would otherwise drive r to ~0 and make the bands on measured frames too narrow)
        floor = np.stack([np.fmax(rest_r[series[i][0]][:, series[i][1]], MIN_R_MM2) for i in members])
        qw = [at_stamps(i, results[i].q_weight) for i in members]
        mean, std, r, ll = smooth.em_view_noise([models[i] for i in members], st, ys, r0, EM_ITERATIONS, floor,
                                                q_weights=qw)
        for j, i in enumerate(members):
            s = series[i]
            gp = data[s[0]].grid_pos
            est_mean[s], est_std[s] = mean[j][gp] + mean_grid[s], std[j][gp]
            r_used[s] = r[j]
            em_ll[s] = ll[j].tolist()
    return models, est_mean, est_std, r_used, em_ll


def _level_accuracies(campaign: Campaign, data: dict, series: list[tuple], est_mean: dict,
                      half: int) -> dict:
    """:func:`level_accuracy` of every level and axis with 2+ tags: the accuracy std per series."""
    accuracy: dict[tuple, np.ndarray] = {}
    by_level: dict[tuple, list[tuple]] = {}
    for s in series:
        by_level.setdefault((campaign.tracked_tags[s[0]].level, s[1]), []).append(s)
    for members in by_level.values():
        acc = level_accuracy([data[s[0]].grid_t for s in members], [est_mean[s] for s in members],
                             [data[s[0]].measured_axes[:, s[1]] for s in members], half)
        for s, a_ in zip(members, acc or []):
            accuracy[s] = a_
    return accuracy


def _fused_axis(td: _TagData, a: int, res: smooth.SmoothResult, mean: np.ndarray, std: np.ndarray,
                accuracy: np.ndarray | None, model: smooth.StateSpaceModel, heldout: dict, em_ll: list,
                base_fit, rest_r: np.ndarray, view_cols: list[str], single_axis: bool) -> tuple:
    """One tag's axis on its grid: (estimate, std, summary.json record) from the exact-clock pass's
    ``mean`` and ``std`` (mm), the fit ``res`` and the level's ``accuracy`` std (None without).

    The std of filled frames is the model's times its held-out calibration; before the first or
    after the last frame that measured an axis single views do not measure, the plane's
    constraint (:func:`_plane_beyond_span`, in place); measured frames add the accuracy term.
    """
    meas = td.measured_axes[:, a]  # this axis measured at the frame (a fill where not)
    # filled steps: the model's std times its held-out calibration (gap_std_scale)
    std = np.where(meas, std, std * res.gap_std_scale)
    n_plane = 0
    if not single_axis and meas.any():
        n_plane = _plane_beyond_span(td, a, mean, std)
    precision = std
    if accuracy is not None:
        # measured frames: precision and accuracy, independent, in quadrature. Filled frames
        # keep their calibrated band: its held-out scores are against measurements, so each
        # already holds a measurement's own error
        std = np.where(meas, np.sqrt(std ** 2 + accuracy ** 2), std)
    doc = {
        "model": res.model_name, "params": model.to_dict(),
        "heldout_nats_per_sample": heldout,
        "fit_loglik": res.loglik, "em_loglik": em_ll, "gap_std_scale": res.gap_std_scale,
        # the process noise's time profile w (noise w q): its spread over the record
        "process_noise_weight": _spread(res.q_weight),
        "base_excitation": None if base_fit is None else {**base_fit.to_dict(),
                                                          "selected": res.mean_model_mm is not None},
        "r_mm2_per_view": {v: float(model.params["r_mm2"][j]) for j, v in enumerate(view_cols)},
        "rest_r_mm2_per_view": {v: (None if np.isnan(rest_r[j]) else float(rest_r[j]))
                                for j, v in enumerate(view_cols)},
        "mean_std_filled_mm": float(np.mean(std[~meas])) if (~meas).any() else None,
        "mean_std_smoothed_mm": float(np.mean(std[meas])) if meas.any() else None,
        # frames where the tag was measured but not this axis (single views only, normal axis)
        "n_filled_axis_only": int(np.sum(td.measured & ~meas)),
        # ... of which before the first or after the last frame that measured it: the plane's
        # constraint, not the model's extrapolation (_plane_beyond_span)
        "n_plane_constraint": n_plane,
        # the smoother's own (noise-only) std on measured frames, and the level's accuracy term
        "mean_precision_smoothed_mm": float(np.mean(precision[meas])) if meas.any() else None,
        "accuracy_std_mm": _spread(accuracy),
    }
    return mean, std, doc


def fuse_and_fill(campaign: Campaign, measured: pd.DataFrame, grid: pd.DataFrame, fps: float,
                  sp: SmoothParams) -> tuple[pd.DataFrame, dict]:
    """Fused, gap-filled displacement of every tracked tag at every reference frame.

    Parameters
    ----------
    campaign : Campaign
    measured : DataFrame
        The measure step's rows (time_s, tag_id, view, x_mm, y_mm, z_mm, n_views, ...).
    grid : DataFrame
        (tag_id, frame, time_s): the reference grid (:func:`shakecam.measure.reference_grid`).
    fps : float
        Reference camera frame rate (Hz), for the nominal fitting clock.
    sp : SmoothParams
        The ``smooth`` parameters.

    Returns
    -------
    fused : DataFrame
        One row per tracked tag and reference frame: time_s, tag_id, view ("fused"),
        x_mm, y_mm, z_mm, source ("smoothed" | "filled"), n_views, x_std_mm, y_std_mm,
        z_std_mm (mm; NaN for a tag/axis without enough observations).
    summary : dict
        Models, parameters, per-view noise and filled fractions per tag (JSON-ready).
    """
    t_start = time.perf_counter()
    multi, single = resolve_views(sp.views, campaign, measured["view"].unique())
    if not multi and not single:
        raise CampaignError("params", "smooth.views", f"none of {sp.views} in the measured rows "
                                                       f"(views: {sorted(measured['view'].unique())})")
    view_cols = multi + single
    tags = sorted(campaign.tracked_tags)
    single_axes = _single_view_axes(campaign, multi)
    in_plane = np.abs(np.asarray(campaign.motion_plane_normal, float)) < 0.5
    if not multi and not in_plane.all():
        # nothing but single views observes the axis along the plane normal: use their plane constraint
        log.info("smooth: no multi-view track; axis %s from the single views' plane constraint",
                 ",".join(AXES[i] for i in range(3) if not in_plane[i]))
    data: dict[int, _TagData] = {}
    for tid in tags:
        g = grid[grid["tag_id"] == tid].sort_values("frame", kind="stable")
        data[tid] = _associate(measured, tid, g["time_s"].to_numpy(float), multi, single, single_axes,
                               sp.single_views)
    rest_r = {tid: _rest_noise_mm2(measured, tid, view_cols, campaign.rest_window_s) for tid in tags}

    # ---- model selection + process noise: batched smooth_tracks calls on the nominal frame clock
    n_frames = max((data[t].grid_t.size for t in tags), default=0)
    t_nom = np.arange(n_frames) / float(fps)
    series, fit_cols = [], []
    for tid in tags:
        for a in range(3):
            col = data[tid].fit[:, a]
            if data[tid].grid_t.size == n_frames and np.sum(np.isfinite(col)) >= smooth.MIN_OBSERVED:
                series.append((tid, a))
                fit_cols.append(col)
            else:
                log.warning("smooth: tag %d axis %s has %d observed frames: not estimated", tid, AXES[a],
                            int(np.sum(np.isfinite(col))))
    kinds = list(sp.candidates) if sp.model == "auto" else [sp.model]
    freqs = sp.modal_frequencies_hz
    if freqs is None and "oscillators" in kinds and series:
        # once per campaign: the periodogram of the series that moves most (x of the top floor)
        with np.errstate(all="ignore"):
            spread = [np.nanstd(c) for c in fit_cols]
        ib = int(np.nanargmax(spread))
        freqs = smooth.find_modal_frequencies(t_nom, fit_cols[ib], n_modes=sp.n_modes)
        log.info("smooth: modal frequencies %s Hz (Lomb-Scargle of tag %d axis %s)", np.round(freqs, 3).tolist(),
                 series[ib][0], AXES[series[ib][1]])
    # ---- base-excitation mean (the shake table's measured motion as the input), per axis
    mean_grid, base_fits, mean_freqs = _base_excitation_means(campaign, data, series, fit_cols, t_nom, freqs, kinds, sp)
    any_mean = any(np.any(m != 0) for m in mean_grid.values())
    results: list[smooth.SmoothResult] = []
    heldout: list[dict] = []
    if series:
        # noise floor of each fitted series: its views' noise at rest (ML otherwise lets r -> 0)
        min_r = MIN_R_MM2
        r_floor = np.array([max(float(np.nanmin(rest_r[tid][:, a])), min_r) if np.isfinite(rest_r[tid][:, a]).any()
                            else min_r for tid, a in series])
        # per series, the held-out selection decides between the series and its residual about the mean
        results, heldout = select_and_fit(t_nom, np.stack(fit_cols), kinds, freqs, sp, r_floor_mm2=r_floor,
                                          mean_mm=np.stack([mean_grid[s] for s in series]) if any_mean else None,
                                          mean_freqs=mean_freqs)
        for s_, r_ in zip(series, results):
            if r_.mean_model_mm is None:
                mean_grid[s_] = np.zeros(n_frames)
    t_fit = time.perf_counter() - t_start

    # ---- per-view noise (EM) and the final pass on each tag's exact clock, batched by structure
    models, est_mean, est_std, r_used, em_ll = _exact_clock_pass(data, series, results, mean_grid, rest_r,
                                                                 len(view_cols))
    t_all = time.perf_counter() - t_start

    # ---- accuracy of the measured motion: the spread of the tags of each level (a rigid floor)
    accuracy = (_level_accuracies(campaign, data, series, est_mean, _motion_window(freqs, 1.0 / float(fps)))
                if sp.level_accuracy else {})

    # ---- rows and summary
    rows = []
    summary_tags: dict = {}
    by_series = {s: results[i] for i, s in enumerate(series)}
    for tid in tags:
        td = data[tid]
        N = td.grid_t.size
        vals = np.full((N, 3), np.nan)
        sds = np.full((N, 3), np.nan)
        axes_doc = {}
        for a in range(3):
            s = (tid, a)
            if s not in by_series:
                axes_doc[AXES[a]] = {"model": None, "reason": f"fewer than {smooth.MIN_OBSERVED} observed frames"}
                continue
            vals[:, a], sds[:, a], axes_doc[AXES[a]] = _fused_axis(
                td, a, by_series[s], est_mean[s], est_std[s], accuracy.get(s),
                models[series.index(s)].with_params(r_mm2=r_used[s]), heldout[series.index(s)], em_ll[s],
                base_fits.get(s), rest_r[tid][:, a], view_cols, bool(single_axes[a]))
        tag = campaign.tracked_tags[tid]
        summary_tags[str(tid)] = {
            "label": tag.label, "level": tag.level, "n_frames": int(N),
            "n_measured": int(td.measured.sum()), "filled_fraction": float(np.mean(~td.measured)) if N else None,
            "n_samples_per_view": {v: int(td.n_obs[j]) for j, v in enumerate(view_cols)},
            "axes": axes_doc,
        }
        rows.append(pd.DataFrame({
            "time_s": td.grid_t, "tag_id": np.full(N, tid, dtype="int64"), "view": FUSED_VIEW,
            "x_mm": vals[:, 0], "y_mm": vals[:, 1], "z_mm": vals[:, 2],
            "source": np.where(td.measured, "smoothed", "filled"), "n_views": td.n_views.astype("int64"),
            "x_std_mm": sds[:, 0], "y_std_mm": sds[:, 1], "z_std_mm": sds[:, 2]}))
    fused = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()
    log.info("smooth: %d tags x 3 axes, %d series fitted in %.1f s (model + noise) + %.1f s (EM, final pass)",
             len(tags), len(series), t_fit, t_all - t_fit)
    summary = {
        "campaign": campaign.name,
        "views": {"multi": multi, "single": single, "single_views": sp.single_views,
                  "single_view_axes": [AXES[a] for a in range(3) if single_axes[a]]},
        "model": sp.model, "candidates": kinds,
        "modal_frequencies_hz": None if freqs is None else [float(f) for f in np.atleast_1d(freqs)],
        "n_reference_frames": int(n_frames),
        "filled_fraction": float(np.mean(fused["source"] == "filled")) if len(fused) else None,
        "tags": summary_tags,
    }
    return fused, summary
