"""Checks of the gap filling: the fused rows against truth, and the paper's virtual experiment.

The smooth step (:mod:`shakecam.fill`) fuses and fills; this module scores what it does, for the
metrics step (metrics.json ``gap_filling``) and the benches (docs/smoothing.md):

* :func:`fill_metrics`: the fused rows of displacement.parquet against the simulator's truth,
  separately on smoothed and filled frames.
* The virtual experiment of the paper (section 5.3) on a measured series: the peaks of a window
  masked (:func:`peak_mask`, by the paper's fractions :data:`PAPER_MASK_FRACTIONS`), filled by the
  smooth step's own selection, base-excitation mean and calibration (:func:`fill_virtual_gaps`),
  and the fill scored on the masked samples (:func:`virtual_gap_scores`) against truth or the
  masked measurements: :func:`virtual_gap_check` on one series, :func:`virtual_gap_metrics` on
  every tag of the uppermost level (what metrics.json holds), :func:`pool_virtual_gaps` the
  level's samples taken together.

The fusion does not depend on its checks: :mod:`shakecam.fill` never imports this module.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from . import smooth
from .campaign import Campaign
from .fill import (AXES, FUSED_VIEW, base_excitation_mean, lowest_frequency, record_on_grid, rest_noise_mm2,
                   select_and_fit, splined_mean)
from .parallel import map_processes
from .params import SmoothParams

log = logging.getLogger(__name__)

__all__ = ["fill_metrics", "PAPER_MASK_FRACTIONS", "PAPER_VIRTUAL_GAP_RMSE_MM", "peak_mask", "fill_virtual_gaps",
           "virtual_gap_scores", "virtual_gap_check", "pool_virtual_gaps", "virtual_gap_metrics"]


# ------------------------------------------------------------------ fused rows against truth
def fill_metrics(displacement: pd.DataFrame, truth: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
                 view: str = FUSED_VIEW) -> dict:
    """Scores of the fused rows for metrics.json, per tag (and pooled over tags).

    Parameters
    ----------
    displacement : DataFrame
        displacement.parquet (rows of ``view`` with source "smoothed" / "filled" and
        the std columns).
    truth : dict tag_id -> (time_s (M,), xyz_mm (M, 3)), optional
        :func:`shakecam.evaluate.load_truth_motion`; interpolated linearly to the rows' times.
    view : str
        The fused view name.

    Returns
    -------
    dict
        ``{"tags": {tag: {"n_frames", "n_filled", "filled_fraction", ...}}, "all": {...}}``.
        With truth, per tag and for "filled" and "smoothed" samples: ``n``,
        ``rmse_x_mm``, ``rmse_y_mm``, ``rmse_z_mm``, ``rmse_3d_mm``, ``max_abs_x_mm``,
        ``coverage_2sigma_x`` (fraction with ``|error_x| <= 2 x_std_mm``) and
        ``coverage_2sigma`` (all three axes pooled), ``mean_std_x_mm``. Samples
        outside the truth's time span or with NaN estimates are left out.
    """
    d = displacement[displacement["view"] == view]
    cols = ["x_mm", "y_mm", "z_mm"]
    std_cols = ["x_std_mm", "y_std_mm", "z_std_mm"]
    out: dict = {"tags": {}}
    pooled: dict[str, list] = {"filled": [], "smoothed": []}
    for tid, g in d.groupby("tag_id", sort=True):
        filled = (g["source"] == "filled").to_numpy()
        rec: dict = {"n_frames": int(len(g)), "n_filled": int(filled.sum()),
                     "filled_fraction": float(filled.mean()) if len(g) else None}
        if truth is not None and int(tid) in truth:
            tt, xyz = truth[int(tid)]
            t = g["time_s"].to_numpy(float)
            inside = (t >= tt[0]) & (t <= tt[-1])
            true = np.column_stack([np.interp(t, tt, xyz[:, k]) for k in range(3)])
            e = g[cols].to_numpy(float) - true
            sd = g[std_cols].to_numpy(float)
            ok = inside & np.all(np.isfinite(e), axis=1)
            for src, m in (("filled", filled), ("smoothed", ~filled)):
                sel = ok & m
                rec[src] = _error_stats(e[sel], sd[sel])
                pooled[src].append((e[sel], sd[sel]))
        out["tags"][str(int(tid))] = rec
    n = sum(r["n_frames"] for r in out["tags"].values())
    nf = sum(r["n_filled"] for r in out["tags"].values())
    out["all"] = {"n_frames": int(n), "n_filled": int(nf), "filled_fraction": float(nf / n) if n else None}
    if truth is not None:
        for src, parts in pooled.items():
            if parts:
                out["all"][src] = _error_stats(np.concatenate([p[0] for p in parts]),
                                               np.concatenate([p[1] for p in parts]))
    return out


def _error_stats(e: np.ndarray, sd: np.ndarray) -> dict:
    """RMSE per axis and 3-D, max |x|, +-2 std coverage of errors e (M, 3) with stds sd (M, 3), mm."""
    if e.shape[0] == 0:
        return {"n": 0}
    with np.errstate(invalid="ignore"):
        cover = np.abs(e) <= 2.0 * sd
    return {"n": int(e.shape[0]),
            "rmse_x_mm": float(np.sqrt(np.mean(e[:, 0] ** 2))),
            "rmse_y_mm": float(np.sqrt(np.mean(e[:, 1] ** 2))),
            "rmse_z_mm": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "rmse_3d_mm": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
            "max_abs_x_mm": float(np.max(np.abs(e[:, 0]))),
            "coverage_2sigma_x": float(np.mean(cover[:, 0])),
            "coverage_2sigma": float(np.mean(cover)),
            "mean_std_x_mm": float(np.mean(sd[:, 0]))}


# ------------------------------------------------------------------------- virtual gaps
#: the paper's virtual experiment (section 5.3) masks |d| > 10 / 15 mm in the last 3 s of the
#: excitation: 12.22 % / 38.89 % of its window. Thresholds by those fractions make the test
#: comparable across structures of any amplitude (docs/smoothing.md).
PAPER_MASK_FRACTIONS = {"medium": 0.1222, "severe": 0.3889}
# the paper's KF and RTS RMSE on its virtual gaps (section 5.3): the reference of the report and the bench
PAPER_VIRTUAL_GAP_RMSE_MM = {"medium": {"kf": 4.72, "rts": 0.727}, "severe": {"kf": 13.81, "rts": 1.640}}


def peak_mask(t_s: np.ndarray, d_mm: np.ndarray, window_s, fraction: float) -> tuple[np.ndarray, float]:
    """The samples of ``window_s`` with the largest ``|d|``, ``fraction`` of the window's samples.

    Parameters
    ----------
    t_s, d_mm : (N,)
        Times (s) and displacement from rest (mm); NaN samples are never masked.
    window_s : (t0, t1)
        The window (s), half-open.
    fraction : float
        Share of the window's finite samples to mask.

    Returns
    -------
    mask : (N,) bool
    threshold_mm : float
        The ``|d|`` above which samples are masked.
    """
    d = np.asarray(d_mm, float)
    inside = (t_s >= window_s[0]) & (t_s < window_s[1]) & np.isfinite(d)
    if not inside.any():
        return np.zeros(d.size, bool), float("nan")
    a = np.abs(d)
    thr = float(np.quantile(a[inside], 1.0 - fraction))
    return inside & (a > thr), thr


def fill_virtual_gaps(t_s: np.ndarray, y_mm: np.ndarray, mask: np.ndarray, sp: SmoothParams,
                      r_floor_mm2: float, freqs=None, base_mm: np.ndarray | None = None) -> tuple:
    """The smooth step's fill of a series whose ``mask`` samples are taken out: the virtual gaps.

    As the smooth step does it on a tag's axis: the kind by held-out runs among
    ``sp.candidates`` (or ``sp.model`` alone, :func:`shakecam.fill.select_and_fit`), each also
    tried on the residual about the base-excitation mean (:func:`shakecam.fill.base_excitation_mean`,
    with ``sp.base_input`` and ``base_mm``), and the calibrated std on filled samples.

    Parameters
    ----------
    t_s, y_mm : (N,)
        The series (s, mm), NaN = not measured.
    mask : (N,) bool
        The samples to fill (taken out of ``y_mm``).
    sp : SmoothParams
        The ``smooth`` parameters.
    r_floor_mm2 : float
        The floor of the noise variance (the series' noise at rest, :func:`shakecam.fill.rest_noise_mm2`).
    freqs : optional
        Oscillator frequencies (Hz), of the series and of its residual about the base-excitation
        mean; default: Lomb-Scargle of each.
    base_mm : (N,), optional
        The base's measured displacement on the same axis at ``t_s``.

    Returns
    -------
    fit : shakecam.smooth.SmoothResult
        The fill: ``mean_mm``, ``filtered_mean_mm`` (the causal KF), ``std_mm`` (the model's),
        ``gap_std_scale`` (its calibration on filled samples), ``model_name``.
    base_fit : shakecam.dynamics.BaseExcitationFit or None
        The base-excitation mean's fit (None without a base or a frequency).
    """
    t = np.asarray(t_s, float)
    kinds = list(sp.candidates) if sp.model == "auto" else [sp.model]
    base = base_mm if sp.base_input else None
    ym = np.where(mask, np.nan, np.asarray(y_mm, float))
    f = freqs if freqs is not None else smooth.find_modal_frequencies(t, ym, n_modes=sp.n_modes)
    mean, (bfit,) = base_excitation_mean(t, ym[None], base, lowest_frequency(f))
    f_res = None
    if bfit is not None and bfit.used:  # the residual's own frequencies
        f_res = freqs if freqs is not None else smooth.find_modal_frequencies(t, ym - mean[0], n_modes=sp.n_modes)
    (r,), _ = select_and_fit(t, ym[None], kinds, f, sp, r_floor_mm2=[r_floor_mm2],
                             mean_mm=mean if f_res is not None else None, mean_freqs=f_res)
    return r, bfit


def virtual_gap_scores(e_mm: np.ndarray, std_mm: np.ndarray) -> dict:
    """A fill's errors ``e_mm`` (M,) on the masked samples with its stds ``std_mm`` (M,), mm:
    ``rmse_mm``, ``max_abs_mm``, ``coverage_2sigma`` (share with ``|e| <= 2 std``), ``mean_std_mm``."""
    return {"rmse_mm": float(np.sqrt(np.mean(e_mm ** 2))), "max_abs_mm": float(np.max(np.abs(e_mm))),
            "coverage_2sigma": float(np.mean(np.abs(e_mm) <= 2 * std_mm)), "mean_std_mm": float(np.mean(std_mm))}


def virtual_gap_check(t_s: np.ndarray, y_mm: np.ndarray, window_s, sp: SmoothParams, truth_mm: np.ndarray | None = None,
                      freqs=None, fractions: dict | None = None, base_mm: np.ndarray | None = None,
                      rest_window_s=None) -> dict:
    """The paper's virtual gap experiment on a measured series: mask its peaks, fill, score.

    Per mask (the window's largest ``|y - rest|``, :func:`peak_mask`), the smooth step's own
    fill (:func:`fill_virtual_gaps`) of the series with the masked samples removed; its mean and
    calibrated std are scored (:func:`virtual_gap_scores`) against ``truth_mm`` where given, else
    against the masked measurements themselves (then the error includes their noise). Rest (the
    level the peaks are measured from, 0 without samples, and the noise floor) is the series in
    ``rest_window_s``.

    Parameters
    ----------
    t_s, y_mm : (N,)
        A measured series (s, mm), NaN = not measured.
    window_s : (t0, t1)
        Where to mask (the last 3 s of the excitation).
    sp : SmoothParams
        The ``smooth`` parameters.
    truth_mm : (N,), optional
        True displacement at ``t_s`` (mm).
    freqs : optional
        Oscillator frequencies (Hz); default: Lomb-Scargle of the masked series.
    fractions : dict name -> fraction, optional
        Default :data:`PAPER_MASK_FRACTIONS`.
    base_mm : (N,), optional
        The base's measured displacement on the same axis at ``t_s``: the smooth step's
        base-excitation mean is fitted on the masked series (with ``sp.base_input``).
    rest_window_s : (t0, t1), optional
        The campaign's rest window (reference clock); default: the series' first second.

    Returns
    -------
    dict
        Per mask: ``threshold_mm``, ``n``, ``model``, ``rmse_mm``, ``max_abs_mm``,
        ``coverage_2sigma``, ``mean_std_mm``, ``gap_std_scale``, ``reference``
        ("truth" / "measured"); with ``truth_mm`` also ``rmse_vs_measured_mm`` (the fill
        against the masked measurements) and ``measurement_rmse_mm`` (their error
        against truth).
    """
    t = np.asarray(t_s, float)
    y = np.asarray(y_mm, float)
    y_rest = _rest_samples(t, y, rest_window_s)
    rest = float(np.nanmedian(y_rest)) if np.isfinite(y_rest).any() else 0.0
    ref = y if truth_mm is None else np.asarray(truth_mm, float)
    out = {}
    for name, frac in (fractions or PAPER_MASK_FRACTIONS).items():
        mask, thr = peak_mask(t, y - rest, window_s, frac)
        mask &= np.isfinite(ref)
        if mask.sum() == 0:
            out[name] = {"n": 0}
            continue
        r, bfit = fill_virtual_gaps(t, y, mask, sp, rest_noise_mm2(y_rest), freqs, base_mm)
        out[name] = {"threshold_mm": thr, "n": int(mask.sum()), "model": r.model_name,
                     **virtual_gap_scores(r.mean_mm[mask] - ref[mask], r.std_mm[mask] * r.gap_std_scale),
                     "gap_std_scale": float(r.gap_std_scale),
                     "base_excitation": None if bfit is None else {**bfit.to_dict(),
                                                                   "selected": r.mean_model_mm is not None},
                     "reference": "measured" if truth_mm is None else "truth"}
        if truth_mm is not None:
            # the split of the error against truth: the fill against the masked measurements (what
            # held-out runs can see), and the measurements' own error there (what they cannot)
            out[name]["rmse_vs_measured_mm"] = float(np.sqrt(np.mean((r.mean_mm[mask] - y[mask]) ** 2)))
            out[name]["measurement_rmse_mm"] = float(np.sqrt(np.mean((y[mask] - ref[mask]) ** 2)))
    return out


def _rest_samples(t: np.ndarray, y: np.ndarray, rest_window_s=None) -> np.ndarray:
    """The samples of ``y`` in the rest window; without a window, in the series' first second.

    A window holding few samples of the series stays what it is (:func:`shakecam.fill.rest_noise_mm2` then
    gives the floor): its first second is not rest where a view starts late. The `all` rows
    begin when the last camera starts, after the table had started on a variant campaign;
    the noise floor was then the motion's (4 mm), and every fill's band collapsed to 0.
    """
    if rest_window_s is None:
        return y[t < t[0] + 1.0]
    return y[(t >= float(rest_window_s[0])) & (t <= float(rest_window_s[1]))]


def base_motion(campaign: Campaign, displacement: pd.DataFrame, view: str, axis: int,
                t: np.ndarray) -> np.ndarray | None:
    """The base tags' (level 0) mean measured displacement of ``view`` on ``axis`` at ``t``
    (:func:`shakecam.fill.splined_mean`), None without base tags: the virtual gaps' base input
    where a tag has no fused rows."""
    ids = [t_ for t_, tag in campaign.tracked_tags.items() if tag.level == 0]
    d = displacement[displacement["tag_id"].isin(ids) & (displacement["source"] == "measured")
                     & (displacement["view"] == view)]
    tracks = []
    for _, g in d.groupby("tag_id"):
        g = g.sort_values("time_s", kind="stable")
        tracks.append((g["time_s"].to_numpy(float), g[AXES[axis] + "_mm"].to_numpy(float)))
    return splined_mean(tracks, t)


def pool_virtual_gaps(records: list[dict]) -> dict:
    """Several tags' :func:`virtual_gap_check` records of one mask pooled over their masked samples.

    The tags of one floor are masked where the floor moves most, so their samples are of one
    experiment; pooled, the coverage is a share of twice (three times ...) the samples of one
    tag, which on a few correlated gaps is a coarse estimate (docs/smoothing.md).

    Parameters
    ----------
    records : list of dict
        Per tag, one mask's record (``n``, ``rmse_mm``, ``max_abs_mm``, ``coverage_2sigma``,
        ``mean_std_mm``); records with ``n == 0`` are skipped.

    Returns
    -------
    dict
        ``n`` (total), ``n_tags``, ``rmse_mm`` (over all samples), ``max_abs_mm``,
        ``coverage_2sigma`` and ``mean_std_mm`` (sample-weighted means); ``{"n": 0}`` when
        no record has samples.
    """
    recs = [r for r in records if r.get("n")]
    if not recs:
        return {"n": 0}
    n = np.array([r["n"] for r in recs], float)
    w = n / n.sum()
    return {"n": int(n.sum()), "n_tags": len(recs),
            "rmse_mm": float(np.sqrt(np.sum(w * np.array([r["rmse_mm"] for r in recs]) ** 2))),
            "max_abs_mm": float(max(r["max_abs_mm"] for r in recs)),
            "coverage_2sigma": float(np.sum(w * np.array([r["coverage_2sigma"] for r in recs]))),
            "mean_std_mm": float(np.sum(w * np.array([r["mean_std_mm"] for r in recs])))}


def _tag_virtual_gaps(campaign: Campaign, displacement: pd.DataFrame, window_s, sp: SmoothParams, truth: dict | None,
                      tid: int) -> dict:
    """:func:`virtual_gap_check` on one tag's record ({} when it has none).

    The record (:func:`shakecam.fill.record_on_grid`): the tag's multi-view rows on its reference grid,
    and where there is none, a single view sampled at the grid instant itself, as the smooth
    step has them; the base tags' the same way. (On the multi-view rows alone, a stretch that
    only single views measured was a real gap beside the masked peaks: on a campaign whose two
    cameras both saw the roof only at its turning points for 0.5 s, the peaks beside it were
    filled across 0.5 s, 5 mm off. Single views interpolated onto the grid, as the fit columns
    have them, are not used: between two frames at 30 fps they are a share of the amplitude
    off at a peak.)
    Without fused rows, the multi-view rows alone (view "all", else the non-fused view with
    most rows).
    """
    d = displacement[(displacement["tag_id"] == tid) & (displacement["source"] == "measured")]
    d = d[d["view"] != FUSED_VIEW]
    if d.empty:
        return {}
    cols = ["x_mm", "y_mm", "z_mm"]
    rec = record_on_grid(campaign, displacement, tid, sp)
    if rec is None:
        view = "all" if (d["view"] == "all").any() else str(d["view"].value_counts().idxmax())
        dv = d[d["view"] == view].sort_values("time_s", kind="stable")
        t, xyz = dv["time_s"].to_numpy(float), dv[cols].to_numpy(float)
    else:
        t, xyz, view = rec
    a = int(np.nanargmax([np.nanstd(xyz[:, i]) if np.sum(np.isfinite(xyz[:, i])) > 1 else -1.0 for i in range(3)]))
    y = xyz[:, a]
    if np.sum(np.isfinite(y)) < smooth.MIN_OBSERVED:
        return {}
    if rec is None:
        base = base_motion(campaign, displacement, view, a, t)
    else:
        base_recs = [record_on_grid(campaign, displacement, b, sp)
                     for b, tag in campaign.tracked_tags.items() if tag.level == 0]
        base = splined_mean([(r[0], r[1][:, a]) for r in base_recs if r is not None], t)
    true = None
    if truth is not None and int(tid) in truth:
        tt, txyz = truth[int(tid)]
        true = np.where((t >= tt[0]) & (t <= tt[-1]), np.interp(t, tt, txyz[:, a]), np.nan)
    res = virtual_gap_check(t, y, window_s, sp, truth_mm=true, base_mm=base, rest_window_s=campaign.rest_window_s)
    log.info("smooth: virtual gaps on tag %d %s (%s): %s", tid, AXES[a], view,
             {k_: (v.get("rmse_mm"), v.get("coverage_2sigma")) for k_, v in res.items()})
    return {"tag_id": int(tid), "view": view, "axis": AXES[a], **res}


def virtual_gap_metrics(campaign: Campaign, displacement: pd.DataFrame, window_s, sp: SmoothParams,
                        truth: dict | None = None, tag_id: int | None = None) -> dict:
    """:func:`virtual_gap_check` on the uppermost tracked level's measured motion (metrics.json).

    Each tag of the uppermost level (or ``tag_id`` alone) is checked on the record the smooth
    step fills from (:func:`_tag_virtual_gaps`), on the axis that moves most.
    With ``truth`` (:func:`shakecam.evaluate.load_truth_motion`) the fill is scored against it.

    Returns
    -------
    dict
        ``{"tag_id", "view", "axis", "window_s", "medium": {...}, "severe": {...}}`` of the
        first tag with a usable series; with the whole level also ``"tags"`` (every tag's
        record by id) and ``"level"`` (per mask, :func:`pool_virtual_gaps` of the tags).
        ``{}`` when there is no usable series.
    """
    if not campaign.tracked_tags or len(window_s) != 2:
        return {}
    top = max(tag.level for tag in campaign.tracked_tags.values())
    ids = (sorted(t for t, tag in campaign.tracked_tags.items() if tag.level == top) if tag_id is None
           else [int(tag_id)])
    # one fill per tag and mask, each a whole model selection (~15 s on the demo): the tags in parallel
    # (each process gets the rows it reads: the tag's and the base tags')
    base_ids = [b for b, tag in campaign.tracked_tags.items() if tag.level == 0]
    recs = map_processes(_tag_virtual_gaps, [
        (campaign, displacement[displacement["tag_id"].isin([tid, *base_ids])], window_s, sp, truth, tid)
        for tid in ids])
    per_tag = {tid: rec for tid, rec in zip(ids, recs) if rec}
    if not per_tag:
        return {}
    first = per_tag[min(per_tag)]
    out = {"tag_id": first["tag_id"], "view": first["view"], "axis": first["axis"],
           "window_s": [float(w) for w in window_s],
           **{k: v for k, v in first.items() if k not in ("tag_id", "view", "axis")}}
    if tag_id is None:
        masks = [k for k in first if isinstance(first[k], dict)]
        out["tags"] = {str(t): r for t, r in per_tag.items()}
        out["level"] = {"level": int(top), **{k: pool_virtual_gaps([r.get(k) or {} for r in per_tag.values()])
                                              for k in masks}}
    return out
