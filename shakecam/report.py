"""report.html: the self-contained campaign report a person reads (campaign-format.md, "Output").

Built from the results folder alone (``build_report(results_dir)``); the campaign folder, when
given, adds the tracked tags' labels and levels, the reference tags' positions and, for a
synthetic campaign, the true motion drawn under the measured one. A ``campaign.yaml`` copy in
the results folder is used when there is no campaign folder.

One HTML file: inline CSS, every plot a matplotlib PNG embedded as base64 (``<img id="fig-..."
alt="...">``), no scripts, no external resources. Every section is built independently: a
missing input (no modal.json yet, no metrics.json, no truth) makes that section say so, and
an unexpected failure in one section is logged and reported in place, never a crash.

Sections and figure ids:

- detection timeline per camera (``fig-detection-timeline-<camera>``): frames x tracked tags
  grouped by level, dots for raw detections, restored ones (source != "raw") and misses
  (paper Fig. 10 / 12);
- hit/miss table (metrics.json "detection", paper Table 2 layout);
- displacement per level (``fig-displacement-level-<level>``), one panel per view: measured
  samples, smoothed line, filled samples, +-2 sigma band where std columns exist, truth;
- errors vs truth (``fig-truth-rmse``) and vs the LVDT (tables);
- gap filling and uncertainty (tables): per tag the filled share, the model, its held-out
  factor, the std's precision and accuracy parts and, with truth, RMSE and +-2 sigma
  coverage of the smoothed and filled frames; the paper's virtual gap experiment
  (metrics.json "gap_filling") against the paper's RTS RMSE;
- sync (table per camera, audio / motion details from sync.json);
- camera poses and reprojection errors (``fig-poses``);
- modal identification: the record and segment (``fig-sysid-record``), Table 1 layout
  (frequency, damping, MAC per method and mode, against truth when known), stabilisation
  diagram with the FDD spectrum (``fig-stabilisation``), mode shapes (``fig-mode-shapes``).
"""

from __future__ import annotations

import base64
import html
import io
import logging
from pathlib import Path
from typing import Any, Callable

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import yaml  # noqa: E402

from .io import atomic_path, read_json, read_parquet  # noqa: E402

log = logging.getLogger(__name__)

__all__ = ["build_report", "figure_ids"]

_CSS = """
body{font-family:DejaVu Sans,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1300px;color:#222;line-height:1.4}
h1{font-size:1.6em;border-bottom:2px solid #345;padding-bottom:4px}
h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #bbb;padding-bottom:2px;color:#234}
h3{font-size:1.05em;color:#345}
table{border-collapse:collapse;margin:8px 0 16px 0;font-size:0.85em}
th,td{border:1px solid #bbb;padding:3px 7px;text-align:right}
th{background:#e8edf2}
td.l,th.l{text-align:left}
tr:nth-child(even) td{background:#f7f9fb}
img{max-width:100%;display:block;margin:8px 0;border:1px solid #ddd}
p.missing{color:#8a5a00;background:#fff6e0;border-left:4px solid #e0a000;padding:6px 10px}
p.error{color:#900;background:#fdecec;border-left:4px solid #c00;padding:6px 10px}
section.warnings{background:#fff6e0;border-left:4px solid #d80;padding:2px 12px;margin-top:12px}
p.note{color:#555;font-size:0.9em}
nav ul{columns:3;font-size:0.9em}
code{background:#f0f0f0;padding:0 3px}
"""

#: marker colours used consistently across plots
_C_RAW, _C_RESTORED, _C_MISSED = "#1f77b4", "#ff7f0e", "#d62728"
_C_MEASURED, _C_SMOOTHED, _C_FILLED, _C_TRUTH = "#1f77b4", "#2ca02c", "#d62728", "#000000"
_METHOD_COLOURS = {"fdd": "#1f77b4", "sobi": "#ff7f0e", "ssi": "#2ca02c", "truth": "#000000"}


# ------------------------------------------------------------------------------------ helpers
def _e(x: Any) -> str:
    return html.escape(str(x))


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "&ndash;"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _e(v)
    if not np.isfinite(f):
        return "&ndash;"
    return f"{f:.{nd}f}"


def _missing(text: str) -> str:
    return f'<p class="missing">{_e(text)}</p>'


def _img(fig, fig_id: str, alt: str, dpi: int = 80) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img id="{_e(fig_id)}" alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def _table(header: list[list[tuple[str, int]]], rows: list[list[str]], left_cols: int = 1) -> str:
    """header: rows of (html text, colspan); rows: cells already formatted as HTML."""
    out = ["<table>"]
    for hr in header:
        out.append("<tr>" + "".join(f'<th colspan="{span}"' + (' class="l"' if k < left_cols else "") + f">{txt}</th>"
                                    for k, (txt, span) in enumerate(hr)) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f'<td class="l">{c}</td>' if k < left_cols else f"<td>{c}</td>"
                                    for k, c in enumerate(r)) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _view_order(views) -> list[str]:
    def key(v):
        if v == "fused":
            return (3, v)
        if v == "all":
            return (2, v)
        return (1 if "+" in v else 0, v)
    return sorted(set(views), key=key)


class _Context:
    """Everything the sections read, loaded lazily and defensively."""

    def __init__(self, results_dir: Path, campaign_dir: Path | None):
        self.root = Path(results_dir)
        self.campaign_dir = Path(campaign_dir) if campaign_dir else None
        self.campaign_doc = self._campaign_doc()
        self.tracked: dict[int, tuple[str, int | None]] = {}
        for k, v in (self.campaign_doc.get("tracked_tags") or {}).items():
            try:
                v = v or {}
                self.tracked[int(k)] = (str(v.get("label", f"T{k}")), int(v["level"]) if "level" in v else None)
            except (TypeError, ValueError):
                log.warning("report: tracked tag %r in campaign.yaml not understood", k)
        self._cache: dict[str, Any] = {}
        self.reference_tags = {}
        ref_doc = self.campaign_doc.get("reference_tags") or {}
        if isinstance(ref_doc, list):  # ids only: the positions the sync step surveyed (shakecam/survey.py)
            ref_doc = next((p["survey"]["reference_tags_mm"] for p in (self.json("poses.json") or {}).values()
                            if isinstance(p, dict) and "survey" in p), {})
        for k, v in ref_doc.items():
            try:
                self.reference_tags[int(k)] = np.asarray(v, float)
            except (TypeError, ValueError):
                pass

    def _campaign_doc(self) -> dict:
        candidates = []
        if self.campaign_dir is not None:
            candidates.append(self.campaign_dir / "campaign.yaml" if self.campaign_dir.is_dir() else self.campaign_dir)
        candidates.append(self.root / "campaign.yaml")
        for p in candidates:
            if p.is_file():
                try:
                    doc = yaml.safe_load(p.read_text()) or {}
                    if isinstance(doc, dict):
                        self.campaign_yaml = p
                        return doc
                except yaml.YAMLError:
                    log.warning("report: %s is not valid YAML; labels and levels unknown", p)
        self.campaign_yaml = None
        return {}

    def json(self, rel: str):
        if rel not in self._cache:
            p = self.root / rel
            self._cache[rel] = read_json(p) if p.is_file() else None
        return self._cache[rel]

    @property
    def displacement(self) -> pd.DataFrame | None:
        if "disp" not in self._cache:
            d = None
            for rel in ("displacement.parquet", "stages/measure/displacement.parquet"):
                if (self.root / rel).is_file():
                    d = read_parquet(self.root / rel)
                    self._cache["disp_file"] = rel
                    break
            self._cache["disp"] = d
        return self._cache["disp"]

    @property
    def truth_dir(self) -> Path | None:
        if self.campaign_dir is not None and (self.campaign_dir / "truth").is_dir():
            return self.campaign_dir / "truth"
        return None

    @property
    def truth_motion(self):
        if "truth_motion" not in self._cache:
            tm = None
            if self.truth_dir is not None and (self.truth_dir / "motion.parquet").is_file():
                from .evaluate import load_truth_motion
                tm = load_truth_motion(self.truth_dir)
            self._cache["truth_motion"] = tm
        return self._cache["truth_motion"]

    @property
    def truth_modal(self):
        if self.truth_dir is not None and (self.truth_dir / "modal.json").is_file():
            return read_json(self.truth_dir / "modal.json")
        return None

    def level_of(self, tid: int) -> int | None:
        return self.tracked.get(int(tid), (None, None))[1]

    def label_of(self, tid: int) -> str:
        lab, lv = self.tracked.get(int(tid), (f"tag {tid}", None))
        return f"{lab} (#{tid})"

    def tracked_ids(self) -> list[int]:
        if self.tracked:
            return list(self.tracked)
        d = self.displacement
        return sorted(int(t) for t in d["tag_id"].unique()) if d is not None else []

    def cameras(self) -> list[str]:
        cams = list((self.campaign_doc.get("cameras") or {}).keys())
        if cams:
            return [str(c) for c in cams]
        ddir = self.root / "detections"
        return sorted(p.stem for p in ddir.glob("*.parquet")) if ddir.is_dir() else []


# ----------------------------------------------------------------------------------- sections
def _section_summary(ctx: _Context) -> str:
    m = ctx.json("metrics.json") or {}
    prov = m.get("provenance") or {}
    ctx.displacement  # noqa: B018 (loads it, so the file it came from is known)
    rows = [["campaign", _e(m.get("campaign") or ctx.campaign_doc.get("name") or "?")],
            ["results folder", _e(ctx.root)],
            ["campaign.yaml", _e(ctx.campaign_yaml or "not found (labels and levels unknown)")],
            ["cameras", _e(", ".join(ctx.cameras()) or "?")],
            ["tracked tags", _e(len(ctx.tracked_ids()))],
            ["displacement file", _e(ctx._cache.get("disp_file") or ("none" if ctx.displacement is None else "?"))],
            ["reference frames", _fmt(m.get("n_reference_frames"))],
            ["multi-view frames", _fmt(m.get("n_multiview_frames"))],
            ["shakecam version", _e(prov.get("shakecam_version", "?"))],
            ["code commit (the last that changed shakecam/, flows/, tasks/)",
             _e(prov.get("code_commit") or prov.get("git_commit") or "?")]]
    return _table([], rows, left_cols=1)


def _level_groups(ctx: _Context, ids: list[int]) -> list[tuple[int | None, list[int]]]:
    by: dict = {}
    for t in ids:
        by.setdefault(ctx.level_of(t), []).append(t)
    keys = sorted(by, key=lambda lv: (lv is None, -(lv if lv is not None else 0)))
    return [(lv, sorted(by[lv])) for lv in keys]


def _section_timeline(ctx: _Context) -> str:
    cams = ctx.cameras()
    if not cams:
        return _missing("No detections found (detections/<camera>.parquet): run the detect and measure steps.")
    ids = ctx.tracked_ids()
    parts = []
    for cam in cams:
        p = ctx.root / "detections" / f"{cam}.parquet"
        if not p.is_file():
            parts.append(_missing(f"Camera {cam}: detections/{cam}.parquet not found."))
            continue
        d = read_parquet(p)
        d = d[d["tag_id"].isin(ids)] if ids else d
        info = ctx.json(f"stages/detect/{cam}.json") or {}
        n_frames = int(info.get("n_frames") or (int(d["frame"].max()) + 1 if len(d) else 0))
        fps = info.get("fps")
        groups = _level_groups(ctx, ids or sorted(int(t) for t in d["tag_id"].unique()))
        order = [t for _, g in groups for t in g]
        ypos = {t: k for k, t in enumerate(order)}
        fig, ax = plt.subplots(figsize=(14, 0.8 + 0.32 * max(len(order), 1)))
        frames = np.arange(n_frames)
        n_raw = n_res = n_mis = 0
        for t in order:
            g = d[d["tag_id"] == t]
            raw_f = np.unique(g.loc[g["source"] == "raw", "frame"].to_numpy())
            res_f = np.setdiff1d(np.unique(g.loc[g["source"] != "raw", "frame"].to_numpy()), raw_f)
            mis_f = np.setdiff1d(frames, np.union1d(raw_f, res_f))
            y = ypos[t]
            ax.scatter(raw_f, np.full(raw_f.size, y), s=2, c=_C_RAW, marker="s", linewidths=0, rasterized=True)
            ax.scatter(res_f, np.full(res_f.size, y), s=6, c=_C_RESTORED, marker="o", linewidths=0)
            ax.scatter(mis_f, np.full(mis_f.size, y), s=6, c=_C_MISSED, marker="x", linewidths=0.8)
            n_raw, n_res, n_mis = n_raw + raw_f.size, n_res + res_f.size, n_mis + mis_f.size
        ax.set_yticks(range(len(order)))
        ax.set_yticklabels([ctx.label_of(t) for t in order], fontsize=8)
        y0 = -0.5
        for lv, g in groups:
            ax.axhline(y0 + len(g), color="#999", lw=0.6)
            ax.text(1.005, (y0 + y0 + len(g)) / 2 + 0.5, f"level {lv if lv is not None else '?'}",
                    transform=ax.get_yaxis_transform(), va="center", fontsize=8)
            y0 += len(g)
        ax.set_ylim(-0.5, len(order) - 0.5)
        ax.set_xlim(-0.5, max(n_frames, 1) - 0.5)
        xl = f"frame ({fps:.3f} fps)" if fps else "frame"
        ax.set_xlabel(xl)
        ax.set_title(f"{cam}: raw {n_raw}, restored {n_res}, missed {n_mis} tag-frames", fontsize=10, loc="left")
        from matplotlib.lines import Line2D
        ax.legend(handles=[Line2D([], [], color=_C_RAW, marker="s", ls="", label="raw"),
                           Line2D([], [], color=_C_RESTORED, marker="o", ls="", label="restored (source != raw)"),
                           Line2D([], [], color=_C_MISSED, marker="x", ls="", label="missed")],
                  loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=8, frameon=False)
        parts.append(f"<h3>{_e(cam)}</h3>" + _img(fig, f"fig-detection-timeline-{cam}",
                                                 f"detection timeline of camera {cam}: raw, restored, missed per tag"))
    return "\n".join(parts)


def _section_hitmiss(ctx: _Context) -> str:
    m = ctx.json("metrics.json")
    if m is None:
        return _missing("No metrics.json yet: run the metrics step.")
    det = m.get("detection")
    if not det or not det.get("table"):
        return _missing("metrics.json has no detection table.")
    table, windows = det["table"], det.get("windows") or {}
    order = det.get("order") or {}
    methods = [m for m in order.get("methods", []) if m in table] or list(table)
    wnames = [w for w in order.get("windows", []) if w in windows] or list(windows) or list(table[methods[0]])
    cams = list(table[methods[0]][wnames[0]])
    h1 = [("method", 1), ("", 1)] + [(f"{_e(w)}<br>{windows[w][0]:.2f}&ndash;{windows[w][1]:.2f} s"
                                      if w in windows else _e(w), len(cams)) for w in wnames]
    h2 = [("", 1), ("", 1)] + [(_e(c), 1) for _ in wnames for c in cams]
    rows = []
    for meth in methods:
        for key in ("det", "mis"):
            cells = [_e(meth) if key == "det" else "", key]
            for w in wnames:
                for c in cams:
                    cells.append(_fmt(table.get(meth, {}).get(w, {}).get(c, {}).get(key)))
            rows.append(cells)
    note = ('<p class="note">Tracked tag-frames detected (det) and missed (mis) per time window and camera; '
            '"multi" counts a tag-frame of the reference camera as detected when any camera saw the tag within '
            'half a frame. Methods are cumulative (raw, then with each restoration method).</p>')
    return _table([h1, h2], rows, left_cols=2) + note + _ablation_table(m)


def _ablation_table(m: dict) -> str:
    """metrics.json "restoration" (restore.ablation): misses left and restored share of the raw
    misses per window and camera for raw / GDD / GLDD / +deconv (and each method alone)."""
    ab = (m.get("restoration") or {}).get("ablation")
    if not ab:
        return ""
    rows_order = ab["order"]["rows"]
    wnames = [w for w in ab["order"]["windows"] if w != "all"] or ab["order"]["windows"]
    raw = ab["hit_miss"]["table"]["raw"]
    cams = list(raw[wnames[0]])
    h1 = [("method", 1)] + [(_e(w), len(cams)) for w in wnames]
    h2 = [("", 1)] + [(_e(c), 1) for _ in wnames for c in cams]
    rows = [["raw misses"] + [_fmt(raw[w][c]["mis"]) for w in wnames for c in cams]]
    for r in rows_order[1:]:
        cells = [_e(r)]
        for w in wnames:
            for c in cams:
                sh = ab["restored_share"][r][w][c]
                cells.append(f"{ab['misses_left'][r][w][c]} ({'' if sh is None else f'{100 * sh:.0f}%'})")
        rows.append(cells)
    note = ('<p class="note">Restoration ablation (restore.ablation; the paper\'s Table 2): misses left after each '
            'method row and, in brackets, the share of the raw misses it restored. GDD: the learned model over the '
            'region of the frame\'s missing tags, GLDD: GDD then the model on each tag\'s crop, +deconv: then '
            'Wiener deconvolution with the predicted blur; "alone": one method on the raw misses. Each method\'s '
            'time per frame or crop: stages/timing/restore-methods.json (times differ between runs; this '
            'report does not).</p>')
    return "<h3>Restoration ablation</h3>" + _table([h1, h2], rows, left_cols=1) + note


def _std_col(d: pd.DataFrame) -> str | None:
    for c in ("x_std_mm", "std_x_mm", "x_sigma_mm"):
        if c in d.columns:
            return c
    return None


def _section_displacement(ctx: _Context) -> str:
    d = ctx.displacement
    if d is None:
        return _missing("No displacement table (displacement.parquet or stages/measure/displacement.parquet).")
    ids = ctx.tracked_ids()
    views = _view_order(d["view"].unique())
    stdc = _std_col(d)
    groups = sorted(_level_groups(ctx, ids), key=lambda g: (g[0] is None, g[0] if g[0] is not None else 0))
    truth = ctx.truth_motion
    parts = [f'<p class="note">X (excitation axis) displacement from rest, per view. Measured samples as dots, '
             f'smoothed as a line, filled samples as red dots'
             f'{", shaded band = &plusmn;2&sigma; (" + _e(stdc) + ")" if stdc else " (no std columns in this table)"}'
             f'{", truth in black" if truth else ""}.</p>']
    for lv, tags in groups:
        fig, axes = plt.subplots(len(views), 1, figsize=(14, 1.9 * len(views) + 0.6), sharex=True, squeeze=False)
        for ax, view in zip(axes[:, 0], views):
            dv = d[(d["view"] == view) & d["tag_id"].isin(tags)]
            for k, t in enumerate(tags):
                g = dv[dv["tag_id"] == t].sort_values("time_s")
                ls = "-" if k == 0 else "--"
                if truth and t in truth:
                    tt, xyz = truth[t]
                    ax.plot(tt, xyz[:, 0], color=_C_TRUTH, lw=0.6, ls=ls, alpha=0.7,
                            label="truth" if k == 0 else None)
                meas = g[g["source"] == "measured"]
                if view == "fused" and meas.empty:
                    alld = d[(d["view"] == "all") & (d["tag_id"] == t) & (d["source"] == "measured")]
                    ax.plot(alld["time_s"], alld["x_mm"], ".", ms=1.5, color="#888",
                            label="measured (all views)" if k == 0 else None)
                if len(meas):
                    ax.plot(meas["time_s"], meas["x_mm"], ".", ms=2, color=_C_MEASURED, alpha=0.8,
                            label="measured" if k == 0 else None)
                sm = g[g["source"].isin(["smoothed", "filled"])]
                if len(sm):
                    ax.plot(sm["time_s"], sm["x_mm"], ls, lw=0.9, color=_C_SMOOTHED,
                            label="smoothed" if k == 0 else None)
                    if stdc and sm[stdc].notna().any():
                        ax.fill_between(sm["time_s"], sm["x_mm"] - 2 * sm[stdc], sm["x_mm"] + 2 * sm[stdc],
                                        color=_C_SMOOTHED, alpha=0.25, lw=0, label="±2σ" if k == 0 else None)
                fl = g[g["source"] == "filled"]
                if len(fl):
                    ax.plot(fl["time_s"], fl["x_mm"], "o", ms=2.5, color=_C_FILLED, label="filled" if k == 0 else None)
            ax.set_ylabel(f"{view}\nx (mm)", fontsize=8)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper left", fontsize=7, ncol=6, frameon=False)
        axes[-1, 0].set_xlabel("time (s, reference clock)")
        names = ", ".join(ctx.label_of(t) for t in tags)
        axes[0, 0].set_title(f"level {lv if lv is not None else '?'}: {names} (solid: first tag, dashed: second)",
                             fontsize=10)
        parts.append(f"<h3>Level {_e(lv if lv is not None else '?')}</h3>" +
                     _img(fig, f"fig-displacement-level-{lv if lv is not None else 'unknown'}",
                          f"displacement time histories of level {lv} per view"))
    return "\n".join(parts)


def _section_errors(ctx: _Context) -> str:
    m = ctx.json("metrics.json")
    if m is None:
        return _missing("No metrics.json yet: run the metrics step.")
    parts = ["<h3>Against truth</h3>"]
    tr = m.get("truth")
    if not tr:
        parts.append(_missing("No errors against truth in metrics.json (not a synthetic campaign, or the metrics "
                              "step ran without truth)."))
    else:
        de = tr.get("displacement_error") or {}
        if de:
            tags = sorted({int(t) for v in de.values() for t in v})
            views = _view_order(de)
            rows = []
            for v in views:
                rows.append([_e(v)] + [_fmt((de[v].get(str(t)) or {}).get("rmse_x_mm")) for t in tags])
            parts.append("<p>RMSE of X (mm) per view and tag:</p>" +
                         _table([[("view", 1)] + [(_e(ctx.label_of(t)), 1) for t in tags]], rows))
            fig, ax = plt.subplots(figsize=(14, 3.6))
            w = 0.8 / max(len(views), 1)
            for k, v in enumerate(views):
                vals = [(de[v].get(str(t)) or {}).get("rmse_x_mm") for t in tags]
                ax.bar(np.arange(len(tags)) + (k - (len(views) - 1) / 2) * w,
                       [np.nan if x is None else x for x in vals], w, label=v)
            ax.set_xticks(range(len(tags)))
            ax.set_xticklabels([ctx.label_of(t) for t in tags], fontsize=8, rotation=15)
            ax.set_ylabel("RMSE x (mm)")
            ax.legend(fontsize=7, ncol=4)
            ax.grid(axis="y", alpha=0.3)
            ax.set_title("displacement error against truth per tag and view", fontsize=10)
            parts.append(_img(fig, "fig-truth-rmse", "RMSE of X displacement against truth per tag and view"))
        bm = tr.get("base_multiview")
        if bm:
            parts.append("<p>Base level, multi-view: RMSE x " + _fmt(bm.get("rmse_x_mm")) + " mm, 3-D " +
                         _fmt(bm.get("rmse_3d_mm")) + " mm, coverage " + _fmt(bm.get("coverage_min")) + "</p>")
        se = tr.get("sync_error")
        if se:
            rows = [[_e(c), _fmt(s.get("offset_s"), 6), _fmt(s.get("truth_offset_s"), 6),
                     _fmt(s.get("offset_error_ms"), 3), _fmt(s.get("drift_ppm"), 1), _fmt(s.get("truth_drift_ppm"), 1),
                     _fmt(s.get("drift_error_ppm"), 1)] for c, s in se.items()]
            parts.append("<p>Sync against truth:</p>" + _table(
                [[("camera", 1), ("offset (s)", 1), ("truth (s)", 1), ("error (ms)", 1), ("drift (ppm)", 1),
                  ("truth (ppm)", 1), ("error (ppm)", 1)]], rows))
    parts.append("<h3>Against the LVDT</h3>")
    lv = m.get("lvdt")
    if not lv:
        parts.append(_missing("No LVDT comparison in metrics.json (no reference/lvdt.csv, or no base level)."))
    else:
        parts.append(_table([[("quantity", 1), ("value", 1)]],
                            [["RMSE base x (mm)", _fmt(lv.get("rmse_mm"))],
                             ["max |error| (mm)", _fmt(lv.get("max_abs_error_mm"))],
                             ["samples", _fmt(lv.get("n_samples"))],
                             ["LVDT clock offset (s)", _fmt(lv.get("offset_s"), 4)],
                             ["LVDT clock drift (ppm)", _fmt(lv.get("drift_ppm"), 1)]]))
    return "\n".join(parts)


def _section_gap_filling(ctx: _Context) -> str:
    from .fill_check import PAPER_VIRTUAL_GAP_RMSE_MM

    m = ctx.json("metrics.json")
    gf = (m or {}).get("gap_filling")
    summ = ctx.json("stages/smooth/summary.json") or {}
    if not gf and not summ:
        return _missing("No gap-filling figures yet: run the smooth and metrics steps.")
    parts = ['<p class="note">The fused track of each tag (view "fused"): smoothed where a view measured '
             'it, filled where none did. Its std on measured frames is the smoother\'s precision in '
             'quadrature with the level\'s accuracy term (the spread of the level\'s tags); on filled '
             'frames, the model\'s std times its held-out factor c (docs/smoothing.md).</p>']
    tags = (gf or {}).get("tags") or {}
    st = summ.get("tags") or {}
    ids = sorted({int(t) for t in tags} | {int(t) for t in st})
    if ids:
        rows = []
        for t in ids:
            rec, sx = tags.get(str(t)) or {}, ((st.get(str(t)) or {}).get("axes") or {}).get("x") or {}
            sm, fl = rec.get("smoothed") or {}, rec.get("filled") or {}
            ff = rec.get("filled_fraction", (st.get(str(t)) or {}).get("filled_fraction"))
            acc = sx.get("accuracy_std_mm") or {}
            rows.append([_e(ctx.label_of(t)), _fmt(None if ff is None else 100 * ff, 1), _e(sx.get("model") or "?"),
                         _fmt(sx.get("gap_std_scale"), 2), _fmt(sx.get("mean_precision_smoothed_mm"), 4),
                         _fmt(acc.get("median"), 4), _fmt(sx.get("mean_std_filled_mm"), 3),
                         _fmt(sm.get("rmse_x_mm"), 3), _fmt(sm.get("coverage_2sigma_x"), 3),
                         _fmt(fl.get("rmse_x_mm"), 3), _fmt(fl.get("coverage_2sigma_x"), 3)])
        parts.append("<p>Per tag, X axis (coverage: share of frames whose &plusmn;2&sigma; band holds the truth; "
                     "&ndash; without truth or without such frames):</p>" + _table(
                         [[("tag", 1), ("filled (%)", 1), ("model", 1), ("c", 1), ("precision (mm)", 1),
                           ("accuracy, median (mm)", 1), ("filled std (mm)", 1), ("smoothed RMSE (mm)", 1),
                           ("smoothed coverage", 1), ("filled RMSE (mm)", 1), ("filled coverage", 1)]], rows))
    vg = (gf or {}).get("virtual_gaps") or {}
    masks = [k for k in ("medium", "severe") if (vg.get(k) or {}).get("n")]
    if masks:
        # every tag of the uppermost level (metrics.json "tags"; older files: the first tag), then the
        # level's samples pooled
        per_tag = vg.get("tags") or {str(vg["tag_id"]): vg}
        pooled = vg.get("level") or {}
        rows = []
        for k in masks:
            paper = _fmt((PAPER_VIRTUAL_GAP_RMSE_MM.get(k) or {}).get("rts"))
            for t, rec in per_tag.items():
                r = rec.get(k) or {}
                if not r.get("n"):
                    continue
                rows.append([_e(ctx.label_of(int(t))), _e(k),
                             _fmt(r.get("threshold_mm"), 1), _fmt(r.get("n")), _e(r.get("model") or "?"),
                             _fmt(r.get("rmse_mm")), _fmt(r.get("max_abs_mm")), _fmt(r.get("mean_std_mm")),
                             _fmt(r.get("coverage_2sigma")), _fmt(r.get("gap_std_scale"), 2), paper])
            p_ = pooled.get(k) or {}
            if (p_.get("n_tags") or 0) > 1:
                rows.append([f"level {_fmt(pooled.get('level'))}, pooled", _e(k), "&ndash;", _fmt(p_.get("n")),
                             "&ndash;", _fmt(p_.get("rmse_mm")), _fmt(p_.get("max_abs_mm")),
                             _fmt(p_.get("mean_std_mm")), _fmt(p_.get("coverage_2sigma")), "&ndash;", paper])
        win = vg.get("window_s") or []
        span = f"{_fmt(win[0], 2)}-{_fmt(win[1], 2)} s" if len(win) == 2 else "the window"
        where = f"the uppermost level's tags ({_e(vg.get('axis', 'x'))}, view {_e(vg.get('view', '?'))})"
        parts.append(f"<p>The paper's virtual gap experiment (section 5.3) on {where}: the peaks of "
                     f"{span} masked (the paper's fractions of the window), filled by the smooth step's own "
                     f"selection and calibration, scored against "
                     f"{_e(vg[masks[0]].get('reference') or 'truth')}. A tag's coverage is a share of a few "
                     f"correlated gaps; the level's row pools its tags' samples:</p>" + _table(
                         [[("tag", 1), ("mask", 1), ("threshold (mm)", 1), ("samples", 1), ("model", 1),
                           ("RTS RMSE (mm)", 1), ("max |error| (mm)", 1), ("mean std (mm)", 1),
                           ("&plusmn;2&sigma; coverage", 1), ("c", 1), ("paper RTS RMSE (mm)", 1)]], rows))
    elif gf is not None:
        parts.append(_missing("No virtual gap experiment in metrics.json (metrics.virtual_gaps off, or no "
                              "multi-view track of the uppermost level)."))
    return "\n".join(parts)


def _section_sync(ctx: _Context) -> str:
    s = ctx.json("sync.json")
    if s is None:
        return _missing("No sync.json yet: run the sync step.")
    rows = []
    for c, v in s.items():
        det = v.get("details") or {}
        au, mo = det.get("audio") or {}, det.get("motion") or {}
        rows.append([_e(c), _fmt(v.get("offset_s"), 6), _fmt(v.get("drift_ppm"), 1), _fmt(v.get("confidence"), 2),
                     _fmt(au.get("offset_s"), 6), _fmt(au.get("drift_ppm"), 1), _fmt(au.get("confidence"), 2),
                     _fmt(mo.get("offset_s"), 6), _fmt(mo.get("rms_mm"), 3),
                     _fmt(None if mo.get("shift_std_s") is None else 1e6 * mo["shift_std_s"], 1),
                     _fmt(mo.get("drift_std_ppm"), 1), _fmt(mo.get("n_samples"))])
    ref = (ctx.campaign_doc.get("sync") or {}).get("reference")
    head = [[("camera", 1), ("final", 3), ("audio cross-correlation", 3), ("table-motion refinement", 5)],
            [("", 1), ("offset (s)", 1), ("drift (ppm)", 1), ("confidence", 1), ("offset (s)", 1), ("drift (ppm)", 1),
             ("peak confidence", 1), ("offset (s)", 1), ("rms (mm)", 1), ("shift std (&micro;s)", 1),
             ("drift std (ppm)", 1), ("samples", 1)]]
    note = (f'<p class="note">Reference clock: {_e(ref or "?")}. Camera time t = offset + tau (1 + drift 1e-6). '
            'The audio confidence is the normalised cross-correlation peak.</p>')
    return _table(head, rows) + note + _camera_timing_note(ctx)


def _camera_timing_note(ctx: _Context) -> str:
    """The exposures and readouts campaign.yaml left out and the footage gave (metrics.json's
    camera_timing; docs/camera-timing.md), one sentence per camera."""
    timing = (ctx.json("metrics.json") or {}).get("camera_timing") or {}
    parts = []
    for cam, t in timing.items():
        what = []
        for name, key, std, src in (("exposure", "exposure_s", "exposure_std_s", "exposure_from"),
                                    ("readout", "rolling_shutter_readout_s", "rolling_shutter_readout_std_s",
                                     "readout_from")):
            if t.get(src) == "estimated" and t.get(key) is not None and t.get(std) is not None:
                what.append(f"{name} {1e3 * t[key]:.2f} &plusmn; {1e3 * t[std]:.2f} ms")
        if what:
            parts.append(f"{_e(cam)}: {', '.join(what)}")
    if not parts:
        return ""
    return ('<p class="note">Estimated from the footage (left out of campaign.yaml; docs/camera-timing.md): '
            + "; ".join(parts) + ".</p>")


def _section_poses(ctx: _Context) -> str:
    p = ctx.json("poses.json")
    if p is None:
        return _missing("No poses.json yet: run the sync step (it solves the camera poses).")
    rows, centres, dirs = [], {}, {}
    for c, v in p.items():
        R, t = np.asarray(v["R"], float), np.asarray(v["t"], float)
        C = -R.T @ t
        centres[c], dirs[c] = C, R[2]
        # a camera that moved during the record (poses.json camera_motion): when and how far
        moves = ((v.get("camera_motion") or {}).get("changes") or [])
        moved = "; ".join(f"at {m['time_s']:.3f} s: {np.hypot(*m['shift_px']):.2f} px, {m['roll_deg']:+.3f} deg"
                          for m in moves) or ("no" if "camera_motion" in v else "not watched")
        rows.append([_e(c), _fmt(v.get("reprojection_rms_px"), 3), _fmt(v.get("n_reference_tags")),
                     _fmt(v.get("n_rest_frames")), ", ".join(f"{x:.0f}" for x in C), _fmt(np.linalg.norm(C), 0),
                     _e(moved)])
    out = _table([[("camera", 1), ("reprojection rms (px)", 1), ("reference tags", 1), ("rest frames", 1),
                   ("centre X, Y, Z (mm)", 1), ("distance (mm)", 1), ("moved during the record", 1)]], rows)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(14, 4.2), gridspec_kw={"width_ratios": [1, 1.4]})
    if ctx.reference_tags:
        rt = np.array(list(ctx.reference_tags.values()))
        a1.plot(rt[:, 0], rt[:, 1], "ks", ms=4, label="reference tags")
    for k, (c, C) in enumerate(centres.items()):
        col = f"C{k}"
        a1.plot(C[0], C[1], "o", color=col, ms=7, label=c)
        dvec = dirs[c][:2] / (np.linalg.norm(dirs[c][:2]) + 1e-12) * 0.25 * max(np.linalg.norm(C[:2]), 1.0)
        a1.annotate("", xy=(C[0] + dvec[0], C[1] + dvec[1]), xytext=(C[0], C[1]),
                    arrowprops={"arrowstyle": "->", "color": col})
    a1.set_aspect("equal", adjustable="datalim")
    a1.set_xlabel("X (mm)")
    a1.set_ylabel("Y (mm)")
    a1.set_title("camera centres and viewing directions (plan)", fontsize=10)
    a1.grid(alpha=0.3)
    a1.legend(fontsize=7)
    tags = sorted({int(k) for v in p.values() for k in (v.get("residuals_px") or {})})
    w = 0.8 / max(len(p), 1)
    for k, (c, v) in enumerate(p.items()):
        res = v.get("residuals_px") or {}
        a2.bar(np.arange(len(tags)) + (k - (len(p) - 1) / 2) * w, [res.get(str(t), np.nan) for t in tags], w, label=c)
    a2.set_xticks(range(len(tags)))
    a2.set_xticklabels([str(t) for t in tags], fontsize=8)
    a2.set_xlabel("reference tag")
    a2.set_ylabel("reprojection residual (px)")
    a2.set_title("PnP residual per reference tag (rest window)", fontsize=10)
    a2.grid(axis="y", alpha=0.3)
    a2.legend(fontsize=7)
    return out + _img(fig, "fig-poses", "camera poses in plan and reprojection residual per reference tag")


def _section_modal(ctx: _Context) -> str:
    from . import sysid
    from .modal import level_record, load_modal_results

    modal = ctx.json("modal.json")
    if modal is None:
        return _missing("No modal.json yet: run the sysid step.")
    inp = ctx.json("stages/sysid/input.json") or {}
    parts = []
    results = load_modal_results(modal)
    errors = {m: r["error"] for m, r in modal.items() if isinstance(r, dict) and r.get("error")}
    for m, e in errors.items():
        parts.append(f'<p class="error">{_e(m)}: identification failed: {_e(e)}</p>')
    any_m = next((r for r in modal.values() if isinstance(r, dict)), {})
    seg = any_m.get("segment_s")
    ff = any_m.get("filled_fraction")
    seg_info = inp.get("segment") or {}
    desc = [f"Record: {_e(inp.get('view', '?'))} rows ({_e(inp.get('source', '?'))}), levels "
            f"{_e(inp.get('levels', any_m.get('levels', '?')))}"
            f"{' relative to the base' if inp.get('relative_to_base') else ''}, "
            f"{_fmt(any_m.get('fs_hz'), 3)} Hz, {_fmt(any_m.get('n_samples'))} samples."]
    if seg:
        desc.append(f"Segment {seg[0]:.2f}&ndash;{seg[1]:.2f} s ({_e(seg_info.get('mode', '?'))}"
                    + (f"; excitation ends at {seg_info['excitation_end_s']:.2f} s" if "excitation_end_s" in seg_info
                       else "") + (f"; {_e(seg_info['reason'])}" if seg_info.get("reason") else "") + ").")
    if ff is not None:
        desc.append(f"Filled (not measured) share of the segment's samples: {100 * ff:.1f} %.")
    parts.append("<p>" + " ".join(desc) + "</p>")
    if ff is not None and ff > 0.05:
        parts.append(f'<p class="missing">{100 * ff:.1f} % of the identification segment was filled by the smoother '
                     'or interpolated: treat damping and high modes with care.</p>')

    # the record and the segment
    d = ctx.displacement
    if d is not None and ctx.tracked:
        try:
            rec = level_record(d, {t: lv for t, (_, lv) in ctx.tracked.items() if lv is not None})
            fig, ax = plt.subplots(figsize=(14, 3.4))
            for k, lv in enumerate(rec.levels):
                ax.plot(rec.t_s, rec.y_mm[:, k], lw=0.7, label=f"level {lv}" + (" - base" if rec.relative else ""))
            if rec.base_mm is not None:
                ax.plot(rec.t_s, rec.base_mm, lw=0.7, color="#666", label="base (level 0)")
            if seg:
                ax.axvspan(seg[0], seg[1], color="#ffd27f", alpha=0.35, label="identification segment")
            ax.set_xlabel("time (s)")
            ax.set_ylabel("x (mm)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, ncol=6, loc="upper left")
            ax.set_title("identification record (mean of the tags of each level)", fontsize=10)
            parts.append(_img(fig, "fig-sysid-record", "identification record per level with the chosen segment"))
        except ValueError as exc:
            parts.append(_missing(f"The identification record could not be rebuilt: {exc}"))

    # modes a method picked but the record does not show (sysid.assess_modes): named, never results
    not_ident = {m: sysid.not_identified_modes(r) for m, r in results.items()}
    rows_ni = [[_e(m.upper()), str(d["mode"]), _fmt(d["frequency_hz"]), _e(d["reason"] or "")]
               for m, ds in not_ident.items() for d in ds]
    if rows_ni:
        parts.append(f'<p class="missing">{len(rows_ni)} mode(s) picked by a method are not identified: the record '
                     'does not show them (their spectral peak is within the noise, they are unstable in the '
                     'stabilisation diagram, ...). They are not results and are left out of the tables and '
                     'plots below.</p>')
        parts.append(_table([[("method", 1), ("mode", 1), ("picked at (Hz)", 1), ("why not identified", 1)]],
                            rows_ni, left_cols=4))
    results = {m: sysid.identified_modes(r) for m, r in results.items()}
    results = {m: r for m, r in results.items() if r.n_modes}
    truth = ctx.truth_modal
    tab = ref = None
    if not results:
        # no table, no shapes; the stabilisation diagram and spectrum below still show what was picked
        parts.append(_missing("modal.json holds no identified modes."))
    else:
        try:
            ref = truth if truth is not None else ("ssi" if "ssi" in results else next(iter(results)))
            tab = sysid.modal_assurance_table(results, ref)
        except ValueError as exc:
            parts.append(_missing(f"Modal table not available: {exc}"))
    if tab is not None:
        meths = [m for m in results]
        ref_name = "truth" if truth is not None else f"{ref} (reference)"
        h1 = [("mode", 1)] + ([("truth", 2)] if truth is not None else []) + [(_e(m.upper()), 4 if truth is not None
                                                                               else 3) for m in meths]
        h2 = [("", 1)] + ([("f (Hz)", 1), ("&zeta; (%)", 1)] if truth is not None else [])
        for _ in meths:
            h2 += [("f &plusmn; std (Hz)", 1)] + ([("error (%)", 1)] if truth is not None else []) + \
                [("&zeta; (%)", 1), (f"MAC vs {_e(ref_name)}", 1)]
        rows = []
        for i, mode in enumerate(tab.index):
            r = [str(mode)]
            if truth is not None:
                ft = truth["frequencies_hz"][i]
                zt = (truth.get("damping_ratios") or [None] * len(truth["frequencies_hz"]))[i]
                r += [_fmt(ft), _fmt(None if zt is None else 100 * zt, 2)]
            for m in meths:
                f = tab[(m, "frequency_hz")].iloc[i]
                mac = tab[(m, "mac")].iloc[i]
                res = results[m]
                z = None
                f_cell = _fmt(f) if np.isfinite(f) or not not_ident.get(m) else "not identified"
                if np.isfinite(f):
                    j = int(np.argmin(np.abs(res.frequencies_hz - f)))
                    z = res.damping_ratios[j] * 100 if np.isfinite(res.damping_ratios[j]) else None
                    if res.frequency_std_hz is not None and np.isfinite(res.frequency_std_hz[j]):
                        f_cell += f" &plusmn; {_fmt(res.frequency_std_hz[j], 4)}"
                r.append(f_cell)
                if truth is not None:
                    r.append(_fmt(100 * (f - truth["frequencies_hz"][i]) / truth["frequencies_hz"][i]
                                  if np.isfinite(f) else None, 2))
                r += [_fmt(z, 2), _fmt(mac, 3)]
            rows.append(r)
        parts.append(_table([h1, h2], rows))
        parts.append('<p class="note">Identified modes only, matched one-to-one to the reference by nearest '
                     'frequency; std: the frequency\'s standard deviation (noise, record length and the '
                     'method\'s own scatter, docs/sysid.md). FDD damping is '
                     'an EFDD estimate; SSI is the most reliable damping on short records (docs/sysid.md).</p>')

    # stabilisation diagram + FDD spectrum
    stab = ctx.json("stages/sysid/stabilisation.json") or {}
    if stab.get("ssi") or stab.get("fdd"):
        fig, ax = plt.subplots(figsize=(14, 4.6))
        s = stab.get("ssi")
        if s:
            o = np.asarray(s["orders"], float)
            f = np.asarray(s["frequencies_hz"], float)
            st = np.asarray(s["stable"], bool)
            sf = np.asarray(s["stable_frequency"], bool) & ~st
            un = ~(st | sf)
            ax.plot(f[un], o[un], ".", color="#bbb", ms=4, label="pole")
            ax.plot(f[sf], o[sf], "o", mfc="none", color="#1f77b4", ms=4, label="stable in frequency")
            ax.plot(f[st], o[st], "o", color="#2ca02c", ms=4, label="stable (f, ζ, MAC)")
            ok_ssi = (modal.get("ssi") or {}).get("identified") or []
            seen_lab = set()
            for k, fs in enumerate(s.get("selected_frequencies_hz") or []):
                ok = ok_ssi[k] if k < len(ok_ssi) else True
                lab = "SSI selected" if ok else "SSI selected, not identified"
                ax.axvline(fs, color="#2ca02c" if ok else "#999", lw=0.8, ls="--" if ok else ":",
                           label=None if lab in seen_lab else lab)
                seen_lab.add(lab)
            ax.set_ylabel("model order")
        if truth is not None:
            for k, ft in enumerate(truth["frequencies_hz"]):
                ax.axvline(ft, color="k", lw=0.8, ls=":", label="truth" if k == 0 else None)
        fsp = stab.get("fdd")
        if fsp:
            ax2 = ax.twinx()
            fg = np.asarray(fsp["frequency_hz"], float)
            s1 = np.asarray(fsp["first_singular_value"], float)
            lo, hi = fsp.get("f_range_hz") or (fg[0], fg[-1])
            sel = (fg >= 0) & (fg <= max(hi * 1.1, 1e-9))
            ax2.semilogy(fg[sel], s1[sel], color="#1f77b4", lw=0.8, alpha=0.7, label="FDD first singular value")
            ok_fdd = (modal.get("fdd") or {}).get("identified") or []
            seen_lab = set()
            for k, fp in enumerate(fsp.get("peak_frequencies_hz") or []):
                ok = ok_fdd[k] if k < len(ok_fdd) else True
                lab = "FDD peak" if ok else "FDD peak, not identified"
                ax2.axvline(fp, color="#1f77b4" if ok else "#999", lw=0.8, ls="-." if ok else ":", alpha=0.6,
                            label=None if lab in seen_lab else lab)
                seen_lab.add(lab)
            top = float(np.nanmax(s1[sel])) if sel.any() else 1.0
            if top > 0:
                ax2.set_ylim(top * 1e-6, top * 3)  # 60 dB: the mean-removed DC line would squash the peaks
            ax2.set_ylabel("FDD s1 (mm²/Hz)")
            ax2.legend(loc="upper right", fontsize=7)
            ax.set_xlim(0, max(hi * 1.1, 1e-9))
        ax.set_xlabel("frequency (Hz)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
        ax.set_title("SSI-cov stabilisation diagram with the FDD spectrum", fontsize=10)
        parts.append(_img(fig, "fig-stabilisation", "SSI stabilisation diagram with the FDD first singular value"))
    else:
        parts.append(_missing("No stabilisation diagram (stages/sysid/stabilisation.json) in the results."))

    # mode shapes
    if not results:
        return "\n".join(parts)
    n_modes = max(r.n_modes for r in results.values())
    if truth is not None:
        n_modes = max(n_modes, len(truth["frequencies_hz"]))
    f_ref = np.asarray(truth["frequencies_hz"], float) if truth is not None else \
        results[ref if isinstance(ref, str) else next(iter(results))].frequencies_hz
    n_modes = len(f_ref)
    fig, axes = plt.subplots(1, max(n_modes, 1), figsize=(4 * max(n_modes, 1) + 1, 4.2), squeeze=False, sharey=True)
    relative = bool(inp.get("relative_to_base", True))
    for i in range(n_modes):
        ax = axes[0, i]
        if truth is not None:
            lv_t = list(truth.get("levels") or range(1, len(truth["mode_shapes"][i]) + 1))
            ax.plot([0.0] + list(truth["mode_shapes"][i]), [0] + lv_t, "k:", marker="s", ms=4, label="truth")
        for m, r in results.items():
            if not r.n_modes:
                continue
            j = int(np.argmin(np.abs(r.frequencies_hz - f_ref[i])))
            if abs(r.frequencies_hz[j] - f_ref[i]) > 0.15 * f_ref[i]:
                continue
            phi = np.asarray(r.mode_shapes[j], float)
            if truth is not None:  # sign aligned with truth for display
                tt = np.asarray(truth["mode_shapes"][i], float)
                pos = {lv: k for k, lv in enumerate(truth.get("levels") or range(1, len(tt) + 1))}
                common = [k for k, lv in enumerate(r.levels) if lv in pos]
                if common and np.dot(phi[common], tt[[pos[r.levels[k]] for k in common]]) < 0:
                    phi = -phi
            xs = ([0.0] if relative else []) + list(phi)
            ys = ([0] if relative else []) + list(r.levels)
            ax.plot(xs, ys, "-o", color=_METHOD_COLOURS.get(m), ms=4, label=f"{m} {r.frequencies_hz[j]:.2f} Hz")
        ax.axvline(0, color="#999", lw=0.6)
        ax.set_title(f"mode {i + 1} ({f_ref[i]:.2f} Hz)", fontsize=10)
        ax.set_xlabel("shape (max |entry| = 1)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("level")
    parts.append(_img(fig, "fig-mode-shapes", "identified mode shapes per method" +
                      (" against truth" if truth is not None else "")))
    return "\n".join(parts)


_SECTIONS: list[tuple[str, str, Callable[[_Context], str]]] = [
    ("summary", "Summary", _section_summary),
    ("detection-timeline", "Detection timeline", _section_timeline),
    ("hit-miss", "Hit/miss table", _section_hitmiss),
    ("displacement", "Displacement time histories", _section_displacement),
    ("errors", "Errors against truth and LVDT", _section_errors),
    ("gap-filling", "Gap filling and uncertainty", _section_gap_filling),
    ("sync", "Clock synchronisation", _section_sync),
    ("poses", "Camera poses and reprojection errors", _section_poses),
    ("modal", "Modal identification", _section_modal),
]


def figure_ids(report_html: str) -> list[str]:
    """The ids of the embedded figures in a report (for tests and checks)."""
    import re

    return re.findall(r'<img id="([^"]+)"', report_html)


def build_report(results_dir, campaign_dir=None) -> Path:
    """Write results/report.html from the results folder (campaign folder optional).

    Returns the report's path. Never fails on a missing or unreadable input: the section
    concerned says what is missing (a failure inside a section is logged with its traceback
    and shown as an error paragraph).
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        from .errors import CampaignError
        raise CampaignError(results_dir, None, "results folder not found")
    ctx = _Context(results_dir, Path(campaign_dir) if campaign_dir else None)
    name = (ctx.json("metrics.json") or {}).get("campaign") or ctx.campaign_doc.get("name") or results_dir.name
    body = []
    n_fail = 0
    for sid, title, fn in _SECTIONS:
        try:
            content = fn(ctx)
        except Exception as exc:  # one broken input must not take the whole report down
            log.exception("report section %s failed", sid)
            n_fail += 1
            content = f'<p class="error">This section could not be built: {_e(type(exc).__name__)}: {_e(exc)}</p>'
        body.append(f'<section id="{sid}"><h2>{_e(title)}</h2>\n{content}\n</section>')
    nav = "<nav><ul>" + "".join(f'<li><a href="#{sid}">{_e(t)}</a></li>' for sid, t, _ in _SECTIONS) + "</ul></nav>"
    warnings = (ctx.json("metrics.json") or {}).get("warnings") or []
    warn = ('<section id="warnings" class="warnings"><h2>Warnings</h2>\n<p>Conditions this run could not handle, '
            "or handled only by assumption; the figures below hold under them.</p>\n<ul>"
            + "".join(f"<li>{_e(w)}</li>" for w in warnings) + "</ul>\n</section>\n") if warnings else ""
    doc = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
           f'<meta name="viewport" content="width=device-width, initial-scale=1">'
           f"<title>shakecam report: {_e(name)}</title><style>{_CSS}</style></head>\n<body>\n"
           f"<h1>shakecam report: {_e(name)}</h1>\n{warn}{nav}\n" + "\n".join(body) + "\n</body></html>\n")
    out = results_dir / "report.html"
    with atomic_path(out, suffix=".html") as tmp:
        tmp.write_text(doc, encoding="utf-8")
    log.info("report: %s (%d figures, %.1f MB%s)", out, len(figure_ids(doc)), len(doc) / 1e6,
             f", {n_fail} section(s) failed" if n_fail else "")
    return out
