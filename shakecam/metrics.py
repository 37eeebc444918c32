"""Metrics a machine compares and tables a person reads.

- detection hit/miss counts per camera, per method (source) and per time window, in the
  layout of the paper's Table 2 (cam1 .. camN and "multi": a tag at a reference-camera
  frame counts as hit when any camera saw it within half a frame);
- the restoration ablation (raw / +GDD / +GLDD / +deconv, the paper's Table 2) from one
  restore run with ``restore.ablation`` (stages/restore/ablation.parquet): restored share
  of the raw misses and misses left per window and camera, rejected candidates per
  method, ms per frame / crop;
- RMSE of the table-base displacement against an LVDT record, after aligning the LVDT's
  own clock.
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from . import clocks
from .campaign import Campaign

log = logging.getLogger(__name__)

__all__ = ["auto_windows", "hit_miss_table", "format_hit_miss_table", "lvdt_comparison", "base_displacement",
           "ablation_methods", "ablation_table", "restoration_metrics", "format_ablation_table"]


def auto_windows(disp: pd.DataFrame, tracked_levels: dict[int, int], t_span: tuple[float, float]) -> dict:
    """The paper's mild / medium / severe windows: the three seconds before resonance.

    In the paper (and in a lab's sweep through the first mode) the chirp passes resonance
    as the excitation ends: the windows are the three 1-s windows before the end of the
    excitation, found from the table base's measured motion (always detected: the base
    barely blurs). Without a base level, the peak |x| of the uppermost level is used
    (biased early when the top tags are lost at the peak). Also returns "all".
    """
    from .modal import detect_free_vibration

    windows = {}
    end = None
    base_ids = [t for t, lv in tracked_levels.items() if lv == 0]
    if base_ids:
        tb, xb = base_displacement(disp, base_ids)
        if len(tb) > 100:
            dt = float(np.median(np.diff(tb)))
            grid = np.arange(tb[0], tb[-1], dt)
            end = detect_free_vibration(grid, np.interp(grid, tb, xb))["excitation_end_s"]
    if end is None:
        top = max(tracked_levels.values())
        top_ids = [t for t, lv in tracked_levels.items() if lv == top]
        d = disp[disp["tag_id"].isin(top_ids) & (disp["source"] == "measured")]
        if "all" in set(d["view"]):
            d = d[d["view"] == "all"]
        if len(d):
            end = float(d["time_s"].iloc[int(np.nanargmax(np.abs(d["x_mm"].to_numpy())))])
    if end is not None:
        windows = {"mild": [end - 3.0, end - 2.0], "medium": [end - 2.0, end - 1.0], "severe": [end - 1.0, end]}
    windows["all"] = [float(t_span[0]), float(t_span[1])]
    return windows


def _frame_times(info: dict, cam_cfg, sync: dict) -> np.ndarray:
    frames = np.arange(int(info["n_frames"]))
    tau = clocks.exposure_mid_tau_s(frames, np.full(len(frames), info["height"] / 2.0), clocks.frame_clock(info),
                                    cam_cfg.exposure_s, cam_cfg.rolling_shutter_readout_s, info["height"])
    return clocks.to_reference_s(tau, sync["offset_s"], sync["drift_ppm"])


def hit_miss_table(campaign, detections: dict[str, pd.DataFrame], infos: dict[str, dict], sync: dict,
                   windows: dict, sources_cumulative: list[tuple[str, list[str]]] | None = None) -> dict:
    """Hit/miss counts of the tracked tags per method, window and camera (+ "multi").

    detections: camera -> contract detections (frame, tag_id, time_s, source).
    sources_cumulative: [(method name, [sources counted])], e.g. [("raw", ["raw"]),
    ("GDD", ["raw", "gdd"]), ("GLDD", ["raw", "gdd", "ldd"])]; default: whatever sources exist.
    Returns {method: {window: {camera|"multi": {"det", "mis", "expected"}}}, "per_level": ...}.
    """
    tracked = campaign.tracked_tags
    ids = list(tracked)
    if sources_cumulative is None:
        sources_cumulative = ablation_methods({s for d in detections.values() for s in d["source"].unique()})
    ref = campaign.sync_reference
    frame_t = {c: _frame_times(infos[c], campaign.cameras[c], sync[c]) for c in campaign.cameras}
    out: dict = {}
    per_level: dict = {}
    for method, srcs in sources_cumulative:
        out[method] = {}
        per_level[method] = {}
        # (camera, tag) -> sorted reference times of hits, for the multi-view count
        hit_times = {}
        hit_frames = {}
        for c, d in detections.items():
            d = d[d["tag_id"].isin(ids) & d["source"].isin(srcs)]
            hit_frames[c] = d[["frame", "tag_id"]].drop_duplicates()
            for tid, g in d.groupby("tag_id"):
                hit_times[(c, int(tid))] = np.sort(g["time_s"].to_numpy())
        for wname, (t0, t1) in windows.items():
            row = {}
            lv_row = {}
            for c in campaign.cameras:
                ft = frame_t[c]
                in_w = np.flatnonzero((ft >= t0) & (ft < t1))
                hf = hit_frames[c]
                hf = hf[hf["frame"].isin(in_w)]
                expected = len(in_w) * len(ids)
                det = len(hf)
                row[c] = {"det": int(det), "mis": int(expected - det), "expected": int(expected)}
                lv_counts = hf["tag_id"].map(lambda t: tracked[int(t)].level).value_counts()
                for lv in sorted({t.level for t in tracked.values()}):
                    n_tags = sum(1 for t in tracked.values() if t.level == lv)
                    lv_row.setdefault(str(lv), {})[c] = int(len(in_w) * n_tags - lv_counts.get(lv, 0))
            # multi: reference-camera frames; hit if any camera saw the tag within half its frame
            ft = frame_t[ref]
            in_w = np.flatnonzero((ft >= t0) & (ft < t1))
            tq = ft[in_w]
            det_multi = 0
            lv_multi = {}
            for tid in ids:
                seen = np.zeros(len(tq), bool)
                for c in campaign.cameras:
                    ht = hit_times.get((c, tid))
                    if ht is None or len(ht) == 0:
                        continue
                    half = 0.5 / infos[c]["fps"]
                    j = np.clip(np.searchsorted(ht, tq), 1, len(ht) - 1) if len(ht) > 1 else np.zeros(len(tq), int)
                    near = np.minimum(np.abs(ht[j] - tq), np.abs(ht[np.maximum(j - 1, 0)] - tq))
                    seen |= near <= half + 1e-9
                det_multi += int(seen.sum())
                lv = str(tracked[tid].level)
                lv_multi[lv] = lv_multi.get(lv, 0) + int(len(tq) - seen.sum())
            expected = len(in_w) * len(ids)
            row["multi"] = {"det": int(det_multi), "mis": int(expected - det_multi), "expected": int(expected)}
            for lv, m in lv_multi.items():
                lv_row.setdefault(lv, {})["multi"] = m
            out[method][wname] = row
            per_level[method][wname] = lv_row
    # JSON is written with sorted keys: the reading order travels explicitly
    order = {"windows": sorted(windows, key=lambda w: (w == "all", windows[w][0])), "methods": list(out)}
    return {"windows": windows, "table": out, "misses_per_level": per_level, "order": order}


#: restoration methods in the order of the paper's ablation (Table 2): raw, +GDD, +GLDD, then ours
ABLATION_ORDER = ("raw", "gdd", "ldd", "deconv")
ABLATION_NAMES = {"raw": "raw", "gdd": "GDD", "ldd": "GLDD", "deconv": "+deconv"}


def ablation_methods(sources: set[str]) -> list[tuple[str, list[str]]]:
    """Cumulative method rows of the ablation: [("raw", ["raw"]), ("GDD", ["raw", "gdd"]), ...]."""
    order = [s for s in ABLATION_ORDER if s in sources or s == "raw"]
    order += sorted(s for s in sources if s not in ABLATION_ORDER)
    return [(ABLATION_NAMES.get(s, "+" + s), order[: i + 1]) for i, s in enumerate(order)]


#: independent rows of the ablation besides the cumulative ones: each method alone on the raw misses
ABLATION_ALONE = {"ldd": "LDD alone", "deconv": "deconv alone"}


def ablation_table(campaign, detections: dict[str, pd.DataFrame], ablation: pd.DataFrame, infos: dict[str, dict],
                   sync: dict, windows: dict) -> dict:
    """The paper's ablation (Table 2) from the per-method outcomes of one restore run.

    Each method's validated restorations (``ablation``, stages/restore/ablation.parquet)
    are added to the raw detections as detections of source = the method, and counted
    by :func:`hit_miss_table`: the cumulative rows of :func:`ablation_methods` (raw, GDD,
    GLDD = GDD then LDD, +deconv = all) and each crop method alone on the raw misses.

    Parameters
    ----------
    campaign : Campaign
    detections : dict
        camera -> contract detections (frame, tag_id, time_s, source); only source "raw" is used.
    ablation : pd.DataFrame
        :data:`shakecam.restore.ABLATION_COLUMNS`.
    infos, sync, windows : dict
        As for :func:`hit_miss_table`.

    Returns
    -------
    dict
        ``hit_miss`` (the :func:`hit_miss_table` of those rows), ``restored_share``
        {row: {window: {camera|"multi": share of the raw misses restored (None without
        misses)}}}, ``misses_left`` {row: {window: {camera|"multi": n}}}, ``methods``
        {method: {"attempts", "restored", "wrong_id_restorations", "rejected" by reason}},
        ``order``.
    """
    ok = ablation[ablation["success"].astype(bool)]
    methods = [m for m in dict.fromkeys(ablation["method"]) if isinstance(m, str)]
    dets = {}
    for c, d in detections.items():
        raw = d[d["source"] == "raw"][["frame", "tag_id", "time_s", "source"]]
        r = ok[ok["camera"] == c]
        add = pd.DataFrame({"frame": r["frame"].to_numpy(np.int64), "tag_id": r["tag_id"].to_numpy(np.int64),
                            "time_s": clocks.to_reference_s(r["tau_s"].to_numpy(float), sync[c]["offset_s"],
                                                            sync[c]["drift_ppm"]),
                            "source": r["method"].to_numpy(object)})
        dets[c] = pd.concat([raw, add], ignore_index=True) if len(add) else raw
    rows = ablation_methods(set(methods))
    rows += [(name, ["raw", m]) for m, name in ABLATION_ALONE.items() if m in methods]
    hm = hit_miss_table(campaign, dets, infos, sync, windows, rows)
    base = hm["table"]["raw"]
    share: dict = {}
    left: dict = {}
    for name, _ in rows[1:]:
        share[name], left[name] = {}, {}
        for w, row in hm["table"][name].items():
            share[name][w] = {c: ((base[w][c]["mis"] - v["mis"]) / base[w][c]["mis"] if base[w][c]["mis"] else None)
                              for c, v in row.items()}
            left[name][w] = {c: int(v["mis"]) for c, v in row.items()}
    per_method = {}
    for m in methods:
        a = ablation[ablation["method"] == m]
        tried = a[~a["reason"].isin(["no_exposure", "blur_too_small", "blur_too_large", "outside", "no_model"])
                  | a["success"].astype(bool)]
        okm = a[a["success"].astype(bool)]
        per_method[m] = {
            "attempts": int(len(tried)), "restored": int(len(okm)),
            # candidates refused by the validation, by reason (a detection of another id is
            # never a candidate: other_id_in_crop); whether a restoration is truly of its id
            # needs the truth: shakecam.evaluate.restoration_identity_check
            "rejected": {"position": int(a["rej_position"].sum()), "size": int(a["rej_size"].sum()),
                         "wrong_id": int(a["rej_wrong_id"].sum()),
                         "other_id_in_crop": int(a["other_id_in_crop"].sum())},
            "failed": {str(k): int(v) for k, v in a.loc[~a["success"].astype(bool), "reason"].value_counts().items()},
        }
    return {"hit_miss": hm, "restored_share": share, "misses_left": left, "methods": per_method,
            "order": {"rows": [n for n, _ in rows], "windows": hm["order"]["windows"]}}


def restoration_metrics(campaign, ablation_path, detections: dict[str, pd.DataFrame], infos: dict[str, dict],
                        sync: dict, windows: dict) -> dict | None:
    """metrics.json "restoration": ``ablation`` (:func:`ablation_table`) from the ablation table
    (stages/restore/ablation.parquet); None when the restore step ran without ``restore.ablation``.
    The methods' times are not in it (they differ between identical runs, and metrics.json is a
    cached output): stages/timing/restore-methods.json, printed by :func:`summary_lines`."""
    from pathlib import Path

    from .io import read_parquet

    path = Path(ablation_path)
    if not path.is_file():
        return None
    abl = read_parquet(path)
    if not len(abl):
        return None
    return {"ablation": ablation_table(campaign, detections, abl, infos, sync, windows)}


def format_ablation_table(restoration: dict, identity: dict | None = None, timing_ms: dict | None = None) -> list[str]:
    """The ablation as console lines: misses left and restored share of the raw misses
    per window, camera and multi-view; ms per frame / crop; rejected candidates per
    method; with ``identity`` (metrics.json truth.restoration) the wrong-id count against truth."""
    ab = restoration["ablation"]
    wnames = [w for w in ab["order"]["windows"] if w != "all"] or ab["order"]["windows"]
    rows = ab["order"]["rows"]
    raw = ab["hit_miss"]["table"]["raw"]
    cams = list(raw[wnames[0]])
    lines = ["Restoration ablation (paper Table 2): misses left, restored share of raw misses",
             f"  {'':<13}" + "".join(f"{w:^{11 * len(cams)}}" for w in wnames),
             f"  {'':<13}" + "".join("".join(f"{c:>11}" for c in cams) for _ in wnames)]
    lines.append(f"  {'raw':<13}" + "".join("".join(f"{raw[w][c]['mis']:>11}" for c in cams) for w in wnames))
    for r in rows[1:]:
        cells = []
        for w in wnames:
            for c in cams:
                sh = ab["restored_share"][r][w][c]
                cells.append(f"{ab['misses_left'][r][w][c]:>4} {'' if sh is None else f'{100 * sh:.0f}%':>5}")
        lines.append(f"  {r:<13}" + "".join(f"{x:>11}" for x in cells))
    t = timing_ms or {}
    parts = []
    for m in ("gdd", "ldd", "deconv"):
        if m in t:
            parts.append(f"{m} {t[m]['ms_per_frame']:.0f} ms/frame" if m == "gdd" else f"{m} {t[m]['ms_per_crop']:.1f} ms/crop")
    if parts:
        lines.append("  time: " + ", ".join(parts))
    lines.append("  rejected candidates (position/size/wrong id; other ids seen): " + ", ".join(
        f"{m} {d['rejected']['position']}/{d['rejected']['size']}/{d['rejected']['wrong_id']}; "
        f"{d['rejected']['other_id_in_crop']}" for m, d in ab["methods"].items()))
    if identity:
        lines.append("  against truth: wrong-id restorations " + ", ".join(
            f"{m} {v['wrong_id']}/{v['n']}" for m, v in identity.items()) + "; median error " + ", ".join(
            f"{m} {v['err_px_median']:.2f} px" for m, v in identity.items() if v["err_px_median"] is not None))
    return lines


def format_hit_miss_table(table: dict) -> str:
    """The hit/miss table as text, in the layout of the paper's Table 2."""
    windows = table["windows"]
    order = table.get("order") or {}
    methods = order.get("methods") or list(table["table"])
    if not methods:
        return "(no detections)"
    first = table["table"][methods[0]]
    wnames = order.get("windows") or list(windows)
    cams = list(first[wnames[0]])
    head1 = f"{'method':<8}{'':<5}" + "".join(
        f"{(w + ' %.2f-%.2fs' % tuple(windows[w])):<{9 * len(cams)}}" for w in wnames)
    head2 = f"{'':<13}" + "".join("".join(f"{c:>9}" for c in cams) for _ in wnames)
    lines = [head1.rstrip(), head2]
    for m in methods:
        for key in ("det", "mis"):
            cells = "".join("".join(f"{table['table'][m][w][c][key]:>9}" for c in cams) for w in wnames)
            lines.append(f"{m if key == 'det' else '':<8}{key:<5}{cells}")
    return "\n".join(lines)


def base_displacement(disp: pd.DataFrame, base_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """The table base's X displacement (mean of the base-level tags, best multi-view) over time."""
    d = disp[disp["tag_id"].isin(base_ids) & (disp["source"] == "measured")]
    views = set(d["view"])
    view = "all" if "all" in views else (sorted(views)[0] if views else None)
    if view is None:
        return np.empty(0), np.empty(0)
    d = d[d["view"] == view].sort_values("time_s", kind="stable")
    # one instant per frame: the tags' rows of one frame lie within a rolling shutter's readout of
    # each other (the same instant with a global shutter), frames a frame interval apart (the tag
    # seen most often gives it); a new instant where a row is more than half an interval after the
    # instant's first
    t = d["time_s"].to_numpy(float)
    if t.size == 0:
        return np.empty(0), np.empty(0)
    first = d.groupby("tag_id")["time_s"].size().idxmax()
    ta = np.sort(d.loc[d["tag_id"] == first, "time_s"].to_numpy(float))
    half = 0.5 * float(np.median(np.diff(ta))) if ta.size > 1 else np.inf
    group = np.zeros(t.size, np.int64)
    start = t[0]
    for i in range(1, t.size):
        if t[i] - start > half:
            start = t[i]
            group[i] = group[i - 1] + 1
        else:
            group[i] = group[i - 1]
    g = d.assign(_g=group).groupby("_g").agg(t=("time_s", "mean"), x=("x_mm", "mean"))
    return g["t"].to_numpy(float), g["x"].to_numpy(float)


def lvdt_comparison(t_meas: np.ndarray, x_meas: np.ndarray, t_lvdt: np.ndarray, x_lvdt: np.ndarray,
                    rest_window_s, max_offset_s: float = 30.0) -> dict:
    """Align the LVDT's clock to the reference clock and compute the RMSE of the measured base.

    The LVDT clock offset is found by cross-correlating both records resampled to 200 Hz, then
    refined below a sample by least squares (shakecam.sync.refine_sync_with_motion).
    Returns {"offset_s", "rmse_mm", "n_samples", "max_abs_error_mm"}.
    """
    from .sync import refine_sync_with_motion

    ok = np.isfinite(x_meas)
    t_meas, x_meas = t_meas[ok], x_meas[ok]
    if len(t_meas) < 50:
        return {"offset_s": None, "rmse_mm": None, "n_samples": 0}
    fs = 200.0
    tg = np.arange(t_meas[0], t_meas[-1], 1 / fs)
    xm = np.interp(tg, t_meas, x_meas)
    tl = np.arange(t_lvdt[0], t_lvdt[-1], 1 / fs)
    xl = np.interp(tl, t_lvdt, x_lvdt)
    xm0, xl0 = xm - xm.mean(), xl - xl.mean()
    n = 1 << int(np.ceil(np.log2(len(xm0) + len(xl0))))
    cc = np.fft.irfft(np.fft.rfft(xm0, n) * np.conj(np.fft.rfft(xl0, n)), n)
    lags = np.concatenate([np.arange(0, n // 2), np.arange(-n // 2, 0)])
    allowed = np.abs(lags / fs + tg[0] - tl[0]) <= max_offset_s
    k = int(np.argmax(np.where(allowed, cc, -np.inf)))
    coarse = lags[k] / fs + tg[0] - tl[0]  # t_ref = t_lvdt + coarse
    ms = refine_sync_with_motion(t_meas, x_meas, t_lvdt, x_lvdt, coarse, 0.0, max_shift_s=2.0 / fs)
    t_on_ref = clocks.to_reference_s(t_lvdt, ms.offset_s, ms.drift_ppm)
    inside = (t_meas >= t_on_ref[0]) & (t_meas <= t_on_ref[-1])
    x_l = np.interp(t_meas[inside], t_on_ref, x_lvdt)
    err = x_meas[inside] - x_l
    rest = (t_meas[inside] >= rest_window_s[0]) & (t_meas[inside] <= rest_window_s[1])
    if rest.any():
        err = err - np.median(err[rest])  # both zeroed at rest: the LVDT's zero is arbitrary
    return {"offset_s": float(ms.offset_s), "drift_ppm": float(ms.drift_ppm), "rmse_mm": float(np.sqrt(np.mean(err ** 2))),
            "max_abs_error_mm": float(np.max(np.abs(err))), "n_samples": int(inside.sum())}


def summary_lines(metrics_path) -> list[str]:
    """The headline figures of a metrics.json, as lines for the console (with the restore methods'
    times of stages/timing/ beside it, where present)."""
    from pathlib import Path

    from .io import read_json
    from .layout import ResultsLayout

    m = read_json(metrics_path)
    times_path = ResultsLayout(Path(metrics_path).parent).restore_times
    restore_times = read_json(times_path) if times_path.is_file() else {}
    lines = ["", "Sync (reference clock):"]
    for cam, s in m.get("sync", {}).items():
        lines.append(f"  {cam:<8} offset {s['offset_s']:+.6f} s  drift {s['drift_ppm']:+7.2f} ppm  "
                     f"confidence {s.get('confidence', float('nan')):.2f}")
    lines.append("Camera poses (reference tags at rest):")
    for cam, p in m.get("poses", {}).items():
        lines.append(f"  {cam:<8} reprojection rms {p['reprojection_rms_px']:.3f} px over {p['n_reference_tags']} tags")
    if m.get("lvdt") and m["lvdt"].get("rmse_mm") is not None:
        lv = m["lvdt"]
        lines.append(f"Base vs LVDT: RMSE {lv['rmse_mm']:.3f} mm over {lv['n_samples']} samples "
                     f"(LVDT clock offset {lv['offset_s']:+.4f} s)")
    tr = m.get("truth") or {}
    if tr.get("sync_error"):
        lines.append("Against truth:")
        for cam, e in tr["sync_error"].items():
            lines.append(f"  {cam:<8} sync offset error {e['offset_error_ms']:+.3f} ms, drift error "
                         f"{e['drift_error_ppm']:+.2f} ppm")
    if tr.get("base_multiview"):
        b = tr["base_multiview"]
        lines.append(f"  base level, multi-view: RMSE x {b['rmse_x_mm']:.3f} mm, 3-D {b['rmse_3d_mm']:.3f} mm, "
                     f"coverage >= {100 * b['coverage_min']:.1f}% of frames")
    if m.get("restoration"):
        lines += format_ablation_table(m["restoration"], tr.get("restoration"), restore_times.get("ablation"))
    if m.get("warnings"):
        lines.append(f"Warnings ({len(m['warnings'])}, also at the top of report.html):")
        lines += [f"  - {w}" for w in m["warnings"]]
    return lines


def recording_spans(campaign: Campaign, infos: dict[str, dict], sync: dict) -> dict[str, list[float]]:
    """Per camera, [start, end) of its record on the reference clock (exposure start of the
    first frame to the end of the last frame's interval)."""
    out = {}
    for name in campaign.cameras:
        n = infos[name]["n_frames"]
        s = sync[name]
        t = clocks.to_reference_s(clocks.frame_start_s(np.array([0, n]), clocks.frame_clock(infos[name])),
                                  s["offset_s"], s["drift_ppm"])
        out[name] = [float(t[0]), float(t[1])]
    return out


def multiview_frames(campaign: Campaign, infos: dict[str, dict], spans: dict[str, list[float]]) -> int:
    """Reference-camera frames during which at least two cameras were recording."""
    ref = campaign.sync_reference
    info = infos[ref]
    t = clocks.frame_start_s(np.arange(int(info["n_frames"])), clocks.frame_clock(info)) + 0.5 / info["fps"]
    n_rec = sum(((t >= a) & (t < b)).astype(int) for a, b in spans.values())
    return int(np.sum(n_rec >= 2))
