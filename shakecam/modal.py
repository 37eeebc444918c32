"""The pipeline's ``sysid`` step: level displacements -> modal.json (docs/sysid.md).

From the results folder's displacement table this module builds the record the
identification methods need, runs :func:`shakecam.sysid.identify` on a segment,
and writes

- ``results/modal.json``: one entry per method (``"fdd"``, ``"sobi"``, ``"ssi"``)
  with the contract keys (frequencies_hz, damping_ratios, mode_shapes, levels)
  plus ``segment_s`` ([t0, t1] on the reference clock), ``filled_fraction``
  (share of the segment's tag samples that were not measured but filled by the
  smoother or interpolated here), ``n_samples``, ``fs_hz``, and ``error`` (a
  message, with empty lists) when a method could not run;
- ``results/stages/sysid/stabilisation.json``: the SSI stabilisation diagram
  (every physical pole over model orders, stable flags, selected clusters) and
  the FDD first singular value spectrum with its picked peaks, for the report;
- ``results/stages/sysid/input.json``: how the record was made (rows used,
  grid, segment detection, filled fractions per level).

The record
----------
X displacement (the excitation axis) of the tracked tags, averaged over the
tags of each level; levels above 0 are identified, relative to the base
(level 0, the table) when the base is tracked: a shear frame's modes live in
relative coordinates (the truth's shapes are relative too). Rows:

1. the smoother's ``view == "fused"`` rows (source ``"smoothed"`` / ``"filled"``)
   when present: already uniform and gap-free; ``"filled"`` rows count as filled;
2. otherwise the multi-view ``view == "all"`` measured rows (else the best other
   view, multi-view first), linearly interpolated onto a uniform grid (the
   median sample interval) over the span every used tag covers; a grid point
   farther than 0.75 sample intervals from every measurement of a tag is a
   filled sample of that tag. Nothing is ever passed on as NaN.

Segment
-------
``SysidParams.segment`` (params.yaml ``sysid.segment``):

- ``"free"`` (default): the free vibration after the excitation. The base
  level's X velocity (central differences of the base record) is turned into an
  envelope by a centred moving RMS over ``ENVELOPE_WINDOW_S`` (0.2 s); the
  excitation ends at the last time this envelope exceeds
  ``max(FREE_THRESHOLD * peak, 3 * floor)``, where ``FREE_THRESHOLD`` is 0.05 and
  the floor is the envelope's 10th percentile (measurement noise while the table
  is at rest). The segment runs from that time plus ``FREE_GUARD_S`` (0.05 s) to
  the end of the record. Only the *last* exceedance matters, so the envelope need only
  smooth the measurement noise (dips at the velocity zero crossings of a slow motion do not
  matter); a short window keeps the start of the decay, where the fast-decaying high modes
  live (mode 3 of the demo frame loses 1/e in ~0.3 s). Without a base level, or when less than
  ``MIN_FREE_S`` (2 s) of free vibration is left, the whole record is used and
  ``input.json`` says why.
- ``"all"``: the whole record.
- ``[t0, t1]``: an explicit window on the reference clock (s).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from . import sysid
from .campaign import Campaign, load_campaign
from .errors import CampaignError
from .io import read_json
from .layout import ResultsLayout

log = logging.getLogger(__name__)

__all__ = [
    "LevelRecord",
    "detect_free_vibration",
    "level_record",
    "load_modal_results",
    "modal_summary",
    "modal_truth_metrics",
    "record_noise",
]

# The free vibration's detection (module docstring, "Segment"): where the base's |velocity|
# envelope last exceeds max(FREE_THRESHOLD * peak, 3 * its 10th percentile). 5 % of the peak: the
# table's residual motion after a chirp or a tap sits below it, a structure's free decay does not
# feed back to the base; a 0.2 s window smooths the measurement noise yet keeps the start of the
# decay, where the fast-decaying high modes live (mode 3 of the demo frame loses 1/e in ~0.3 s)
FREE_THRESHOLD = 0.05
ENVELOPE_WINDOW_S = 0.2
#: after the excitation's end, before the segment starts: half the envelope window's reach
FREE_GUARD_S = 0.05
#: less free vibration than this and the whole record is identified: 2 s hold >= 10 cycles of
#: the lowest mode of a lab frame (>= 5 Hz), the least for FDD's and SSI's correlations
MIN_FREE_S = 2.0

#: views to fall back to, best first, when there are no fused rows
_VIEW_PREFERENCE = ("all",)


# ------------------------------------------------------------------------------------- the record
class LevelRecord:
    """Uniformly sampled X displacement per level.

    Attributes
    ----------
    t_s : (N,) uniform grid, reference clock (s)
    y_mm : (N, L) level displacement (mean of its tags), relative to the base when ``relative``
    levels : the L levels (> 0) of the columns
    filled : (N, L) float in [0, 1]: share of the level's tags whose sample is filled, not measured
    base_mm : (N,) base (level 0) absolute X displacement, or None
    base_filled : (N,) like ``filled`` for the base, or None
    relative : whether ``y_mm`` is relative to the base
    view, source : which rows were used ("fused", "smoothed/filled") or ("all", "measured, interpolated")
    tags : level -> tag ids averaged
    """

    def __init__(self, t_s, y_mm, levels, filled, base_mm, base_filled, relative, view, source, tags):
        self.t_s = np.asarray(t_s, float)
        self.y_mm = np.asarray(y_mm, float)
        self.levels = [int(v) for v in levels]
        self.filled = np.asarray(filled, float)
        self.base_mm = None if base_mm is None else np.asarray(base_mm, float)
        self.base_filled = None if base_filled is None else np.asarray(base_filled, float)
        self.relative = bool(relative)
        self.view = view
        self.source = source
        self.tags = tags

    @property
    def fs_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.t_s)))

    def filled_fraction(self, window_s: Sequence[float] | None = None) -> tuple[float, dict[int, float]]:
        """Share of filled tag samples in the window: overall (levels and, when relative, the base)
        and per level."""
        sel = np.ones(len(self.t_s), bool) if window_s is None else \
            (self.t_s >= window_s[0]) & (self.t_s <= window_s[1])
        per = {lv: float(self.filled[sel, k].mean()) if sel.any() else 0.0 for k, lv in enumerate(self.levels)}
        cols = [self.filled[sel]]
        if self.relative and self.base_filled is not None:
            per[0] = float(self.base_filled[sel].mean()) if sel.any() else 0.0
            cols.append(self.base_filled[sel, None])
        allf = np.concatenate(cols, axis=1) if sel.any() else np.zeros((0, 1))
        return (float(allf.mean()) if allf.size else 0.0), per


def _tag_levels(campaign: Campaign | Mapping[int, int]) -> dict[int, int]:
    if isinstance(campaign, Campaign):
        return {int(t): int(tag.level) for t, tag in campaign.tracked_tags.items()}
    return {int(t): int(lv) for t, lv in campaign.items()}


def _fused_rows(disp: pd.DataFrame) -> pd.DataFrame:
    return disp[(disp["view"] == "fused") & disp["source"].isin(["smoothed", "filled"])]


def _choose_measured_view(disp: pd.DataFrame, tag_ids: Sequence[int]) -> str | None:
    d = disp[(disp["source"] == "measured") & disp["tag_id"].isin(tag_ids)]
    views = list(dict.fromkeys(d["view"]))
    if not views:
        return None
    for v in _VIEW_PREFERENCE:
        if v in views:
            return v
    # multi-view combinations first (more cameras first), then the single view with most samples
    counts = d.groupby("view")["x_mm"].apply(lambda s: int(np.isfinite(s.to_numpy(float)).sum()))
    return sorted(views, key=lambda v: (-v.count("+"), -counts.get(v, 0), v))[0]


def _uniform_grid(times: list[np.ndarray]) -> np.ndarray:
    """Uniform grid over the span every series covers, at their median sample interval."""
    dts = np.concatenate([np.diff(t) for t in times if len(t) > 1])
    dts = dts[dts > 0]
    if dts.size == 0:
        raise ValueError("too few samples for a time grid")
    dt = float(np.median(dts))
    t0 = max(t[0] for t in times)
    t1 = min(t[-1] for t in times)
    if t1 - t0 < 2 * dt:
        raise ValueError(f"the tags' records do not overlap ({t0:.3f}..{t1:.3f} s)")
    # the grid lies on the first series' phase so measured samples are hit, not straddled
    n = int(np.floor((t1 - t0) / dt + 1e-6)) + 1
    return t0 + dt * np.arange(n)


def _interp_tag(t: np.ndarray, x: np.ndarray, grid: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """x on the grid (linear) and the filled flag (grid point > 0.75 dt from any measurement)."""
    ok = np.isfinite(x)
    t, x = t[ok], x[ok]
    xi = np.interp(grid, t, x)
    j = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
    near = np.minimum(np.abs(t[j] - grid), np.abs(t[j - 1] - grid))
    return xi, near > 0.75 * dt


def level_record(disp: pd.DataFrame, tag_levels: Campaign | Mapping[int, int]) -> LevelRecord:
    """The uniform, gap-free X record per level (see the module docstring for the rules).

    Raises
    ------
    ValueError
        No rows for any tracked tag above level 0.
    """
    levels_of = _tag_levels(tag_levels)
    fused = _fused_rows(disp)
    fused = fused[fused["tag_id"].isin(list(levels_of))]
    use_fused = len(fused) > 0 and any(levels_of.get(int(t), 0) > 0 for t in fused["tag_id"].unique())
    if use_fused:
        rows, view, source = fused, "fused", "smoothed/filled"
    else:
        view = _choose_measured_view(disp, list(levels_of))
        if view is None:
            raise ValueError("no measured displacement rows for the tracked tags")
        rows = disp[(disp["view"] == view) & (disp["source"] == "measured") & disp["tag_id"].isin(list(levels_of))]
        source = "measured, interpolated onto a uniform grid"
    series: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}
    for tid, g in rows.groupby("tag_id"):
        g = g.sort_values("time_s")
        t = g["time_s"].to_numpy(float)
        x = g["x_mm"].to_numpy(float)
        ok = np.isfinite(t) & np.isfinite(x)
        if ok.sum() < 2:
            continue
        filled = (g["source"].to_numpy() == "filled")[ok] if use_fused else None
        series[int(tid)] = (t[ok], x[ok], filled)
    levels = sorted({levels_of[t] for t in series if levels_of[t] > 0})
    if not levels:
        raise ValueError(f"no usable rows (view {view!r}) for a tracked tag above level 0")
    grid = _uniform_grid([s[0] for s in series.values()])
    dt = float(grid[1] - grid[0])
    on_grid: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for tid, (t, x, filled) in series.items():
        xi, gap = _interp_tag(t, x, grid, dt)
        if filled is not None:
            # fused rows: filled where the nearest row is a "filled" one (or where the grid has a hole)
            j = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
            nearest = np.where(np.abs(t[j] - grid) < np.abs(t[j - 1] - grid), j, j - 1)
            gap = gap | filled[nearest]
        on_grid[tid] = (xi, gap.astype(float))

    def level_mean(lv):
        ids = [t for t in on_grid if levels_of[t] == lv]
        return (np.mean([on_grid[t][0] for t in ids], axis=0), np.mean([on_grid[t][1] for t in ids], axis=0), ids)

    base_mm = base_filled = None
    tags = {}
    if any(levels_of[t] == 0 for t in on_grid):
        base_mm, base_filled, tags[0] = level_mean(0)
    cols, fcols = [], []
    for lv in levels:
        y, f, tags[lv] = level_mean(lv)
        cols.append(y)
        fcols.append(f)
    y = np.column_stack(cols)
    relative = base_mm is not None
    if relative:
        y = y - base_mm[:, None]
    return LevelRecord(grid, y, levels, np.column_stack(fcols), base_mm, base_filled, relative, view, source, tags)


def detect_free_vibration(t_s: np.ndarray, base_mm: np.ndarray, threshold: float = FREE_THRESHOLD,
                          window_s: float = ENVELOPE_WINDOW_S, guard_s: float = FREE_GUARD_S) -> dict[str, Any]:
    """Where the base's motion dies out: the start of the free vibration.

    Parameters
    ----------
    t_s : (N,) uniform grid (s)
    base_mm : (N,) base X displacement (mm)
    threshold : fraction of the velocity envelope's peak that counts as still excited
    window_s : centred moving-RMS window of the envelope (s)
    guard_s : added after the last exceedance (s)

    Returns
    -------
    dict
        ``excitation_end_s`` (last time the envelope exceeds the threshold), ``free_start_s``
        (``excitation_end_s + guard_s``), ``peak_velocity_mm_s``, ``floor_velocity_mm_s``,
        ``threshold_mm_s``.
    """
    t = np.asarray(t_s, float)
    x = np.asarray(base_mm, float)
    dt = float(np.median(np.diff(t)))
    v = np.gradient(x, dt)
    w = max(1, int(round(window_s / dt)))
    kernel = np.ones(w) / w
    env = np.sqrt(np.convolve(v ** 2, kernel, mode="same"))
    peak = float(env.max())
    floor = float(np.percentile(env, 10))
    thr = max(threshold * peak, 3.0 * floor)
    above = np.flatnonzero(env > thr)
    end = float(t[above[-1]]) if above.size else float(t[0])
    return {"excitation_end_s": end, "free_start_s": min(end + guard_s, float(t[-1])),
            "peak_velocity_mm_s": peak, "floor_velocity_mm_s": floor, "threshold_mm_s": float(thr)}


def choose_segment(rec: LevelRecord, seg) -> tuple[tuple[float, float], dict[str, Any]]:
    """The identification window [t0, t1] for ``seg`` ("free", "all" or [t0, t1], as
    shakecam.params.SysidParams.segment) and how it was chosen (for input.json)."""
    t_first, t_last = float(rec.t_s[0]), float(rec.t_s[-1])
    info: dict[str, Any] = {"requested": seg}
    if isinstance(seg, (list, tuple)):
        if len(seg) != 2 or not all(isinstance(v, (int, float)) for v in seg) or not seg[1] > seg[0]:
            raise CampaignError("params", "sysid.segment", f"expected 'free', 'all' or [t0, t1] with t1 > t0, got {seg!r}")
        t0, t1 = max(float(seg[0]), t_first), min(float(seg[1]), t_last)
        if t1 <= t0:
            raise CampaignError("params", "sysid.segment",
                                f"{list(seg)} s lies outside the record {t_first:.3f}..{t_last:.3f} s")
        info["mode"] = "window"
        return (t0, t1), info
    if seg == "all":
        info["mode"] = "all"
        return (t_first, t_last), info
    if seg != "free":
        raise CampaignError("params", "sysid.segment", f"expected 'free', 'all' or [t0, t1], got {seg!r}")
    if rec.base_mm is None:
        log.warning("sysid: no base level (0) tracked: cannot detect the free vibration, using the whole record")
        info.update(mode="all", reason="no base level (0) among the tracked tags")
        return (t_first, t_last), info
    det = detect_free_vibration(rec.t_s, rec.base_mm, FREE_THRESHOLD, ENVELOPE_WINDOW_S, FREE_GUARD_S)
    info.update(det)
    t0 = det["free_start_s"]
    if t_last - t0 < MIN_FREE_S:
        log.warning("sysid: only %.2f s of free vibration after %.2f s: using the whole record", t_last - t0, t0)
        info.update(mode="all", reason=f"only {t_last - t0:.2f} s of free vibration (min_free_s "
                                       f"{MIN_FREE_S})")
        return (t_first, t_last), info
    info["mode"] = "free"
    log.info("sysid: excitation ends at %.2f s (base |v| envelope < %.1f mm/s of peak %.1f): free vibration "
             "%.2f..%.2f s", det["excitation_end_s"], det["threshold_mm_s"], det["peak_velocity_mm_s"], t0, t_last)
    return (t0, t_last), info


# ----------------------------------------------------------------------------------- comparisons
def load_modal_results(modal: Mapping[str, Any] | str | Path) -> dict[str, sysid.ModalResult]:
    """modal.json (a path or its content) -> {method: ModalResult}; methods with an error or no mode skipped."""
    if not isinstance(modal, Mapping):
        modal = read_json(modal)
    out = {}
    for m, r in modal.items():
        if not isinstance(r, Mapping) or "frequencies_hz" not in r or not r["frequencies_hz"]:
            continue
        z = np.array([np.nan if v is None else v for v in r.get("damping_ratios", [])], float)
        res = sysid.ModalResult(m, np.asarray(r["frequencies_hz"], float), z,
                                np.atleast_2d(np.asarray(r["mode_shapes"], float)), list(r["levels"]))
        if r.get("identified") is not None:
            res.identified = np.asarray(r["identified"], bool)
            res.reasons = list(r.get("reason") or [None] * res.n_modes)
        if r.get("frequency_std_hz") is not None:
            res.frequency_std_hz = np.array([np.nan if v is None else v for v in r["frequency_std_hz"]], float)
        out[m] = res
    return out


def modal_summary(modal: Mapping[str, Any] | str | Path) -> dict[str, dict[str, Any]]:
    """metrics.json's ``modal`` entry: per method the identified modes only, and the others named.

    ``{method: {"frequencies_hz", "damping_ratios", "frequency_std_hz", "not_identified":
    [{"mode", "frequency_hz", "reason"}, ...]}}``; a method that failed keeps its ``error``.
    A modal.json written before the identification criteria (no ``identified``) passes unchanged.
    """
    if not isinstance(modal, Mapping):
        modal = read_json(modal)
    out: dict[str, dict[str, Any]] = {}
    for m, r in modal.items():
        if not isinstance(r, Mapping):
            continue
        f = list(r.get("frequencies_hz") or [])
        ok = list(r.get("identified") or [True] * len(f))
        z = list(r.get("damping_ratios") or [None] * len(f))
        sd = list(r.get("frequency_std_hz") or [None] * len(f))
        why = list(r.get("reason") or [None] * len(f))
        out[m] = {"frequencies_hz": [v for v, k in zip(f, ok) if k],
                  "damping_ratios": [v for v, k in zip(z, ok) if k],
                  "frequency_std_hz": [v for v, k in zip(sd, ok) if k],
                  "not_identified": [{"mode": i + 1, "frequency_hz": f[i], "reason": why[i]}
                                     for i, k in enumerate(ok) if not k]}
        if r.get("error"):
            out[m]["error"] = r["error"]
    return out


def record_noise(disp: pd.DataFrame, tag_levels: Campaign | Mapping[int, int], rec: LevelRecord,
                 window_s: Sequence[float], rest_window_s: Sequence[float] | None = None) -> dict[str, Any]:
    """The identification record's measurement noise per level (mm), a lower bound of the noise floor.

    From the record itself, first that applies:

    1. ``"smoother std"``: the fused rows' ``x_std_mm`` (docs/smoothing.md: the posterior std of the
       displacement, with the level's tag disagreement) on the segment's smoothed (not filled) rows,
       median per tag; a level's std is its tags' mean over sqrt(n tags) (its record is their mean),
       and, relative to the base, the base's is added in quadrature;
    2. ``"rest window"``: the std of the level record (as identified: relative to the base when it
       is) inside ``rest_window_s``, where the structure stands still;
    3. none: ``{"std_mm": None, "source": None}``.

    Returns ``{"std_mm": [per level] or None, "source": str or None}``.
    """
    levels_of = _tag_levels(tag_levels)
    t0, t1 = float(window_s[0]), float(window_s[1])
    if "x_std_mm" in disp.columns:
        rows = disp[(disp["view"] == "fused") & (disp["source"] == "smoothed") & disp["tag_id"].isin(list(levels_of))
                    & (disp["time_s"] >= t0) & (disp["time_s"] <= t1)]
        per_tag = rows.groupby("tag_id")["x_std_mm"].median()
        per_tag = per_tag[np.isfinite(per_tag.to_numpy(float))]

        def level_std(lv):
            sd = [float(v) for t, v in per_tag.items() if levels_of.get(int(t)) == lv]
            return float(np.sqrt(np.mean(np.square(sd)) / len(sd))) if sd else None

        stds = [level_std(lv) for lv in rec.levels]
        base = level_std(0) if rec.relative else 0.0
        if all(v is not None for v in stds) and base is not None:
            return {"std_mm": [float(np.hypot(v, base)) for v in stds], "source": "smoother std"}
    if rest_window_s is not None:
        sel = (rec.t_s >= float(rest_window_s[0])) & (rec.t_s <= float(rest_window_s[1]))
        if sel.sum() >= 8:
            y = rec.y_mm[sel]
            return {"std_mm": [float(v) for v in np.std(y - y.mean(axis=0), axis=0)], "source": "rest window"}
    return {"std_mm": None, "source": None}


def modal_truth_metrics(campaign_dir, results_dir) -> dict | None:
    """Frequency errors (%) and MAC per method and mode against truth/modal.json.

    Only identified modes are compared. Returns ``{method: {"frequency_error_pct", "mac",
    "damping_error_pct", "frequencies_hz", "truth_frequencies_hz", "identified",
    "frequency_std_hz", "not_identified"}}`` (one entry per truth mode, None where no identified
    mode matched; see :func:`shakecam.sysid.compare_with_truth`), or None without
    truth/modal.json or modal.json.
    """
    campaign = campaign_dir if isinstance(campaign_dir, Campaign) else load_campaign(campaign_dir)
    paths = ResultsLayout(results_dir)
    truth_dir = campaign.truth_dir
    if truth_dir is None or not (truth_dir / "modal.json").is_file():
        return None
    if not paths.modal.is_file():
        log.warning("modal_truth_metrics: %s not found (run the sysid step)", paths.modal)
        return None
    results = load_modal_results(paths.modal)
    if not results:
        return {}
    truth = read_json(truth_dir / "modal.json")
    out = sysid.compare_with_truth(results, truth)
    for m, r in out.items():
        log.info("modal vs truth %s (identified modes only): f err %s %%, MAC %s%s", m,
                 [None if v is None else round(v, 3) for v in r["frequency_error_pct"]],
                 [None if v is None else round(v, 4) for v in r["mac"]],
                 "; not identified: " + ", ".join(f"{d['frequency_hz']:.3f} Hz" for d in r["not_identified"])
                 if r["not_identified"] else "")
    return out
