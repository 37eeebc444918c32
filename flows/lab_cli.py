"""`shakecam run-all` (every campaign of a lab) and `shakecam compare` (metrics across runs).

Registered in flows/cli.py by ``lab_cli.register(sub)`` (docs/lab.md).

Exit codes of run-all: 0 every campaign ok; 1 at least one campaign failed (the others
completed; lab_summary.json and the table say which and why); 2 bad invocation (no
campaigns, two campaigns with the same folder name, bad params.yaml or registry).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path


# -------------------------------------------------------------------------------------- run-all
def cmd_run_all(args) -> int:
    from flows.campaign import task_runner_for
    from shakecam.params import load_params_file
    from flows.lab import campaign_names, discover_campaigns, process_lab
    from shakecam.errors import CampaignError

    params = load_params_file(args.params)
    dirs = [Path(d) for d in args.campaigns]
    if args.registry:
        dirs += discover_campaigns(args.registry)
    if not dirs:
        raise CampaignError(args.registry or "run-all", None, "no campaigns given (CAMPAIGN_DIR... or --registry)")
    campaign_names(dirs)  # duplicates: before Prefect starts
    if args.dask_address and not os.environ.get("PREFECT_API_URL"):
        print("warning: --dask-address without PREFECT_API_URL: every Dask worker starts its own temporary "
              "Prefect server (slow). Start `prefect server start` and export PREFECT_API_URL to this "
              "process and to the workers (docs/lab.md).", file=sys.stderr)
    flow = process_lab.with_options(task_runner=task_runner_for(args.dask_address))
    summary = flow([str(d) for d in dirs], str(args.out), params, max_concurrent_cameras=args.max_concurrent_cameras,
                   evaluate=args.evaluate, progress=args.progress, resume=not args.no_resume)
    print(format_summary(summary))
    return 0 if summary["n_failed"] == 0 and summary["n_ok"] == summary["n_campaigns"] else 1


def format_summary(summary: dict) -> str:
    rows = []
    for name, c in summary["campaigns"].items():
        cams = c.get("cameras", {})
        n_skip = sum(v == "skipped" for v in cams.values()) + sum(v == "skipped" for v in c.get("steps", {}).values())
        detail = c["metrics"] if c["status"] == "ok" else f"{c.get('failed_step')}: {c.get('error')}"
        rows.append([name, c["status"], str(n_skip), detail])
    lines = _table(["campaign", "status", "resumed steps", "metrics / error"], rows)
    lines.append(f"{summary['n_ok']} of {summary['n_campaigns']} campaigns ok; summary: "
                 f"{Path(summary['results_root']) / 'lab_summary.json'}")
    return "\n".join(lines)


# -------------------------------------------------------------------------------------- compare
def metrics_files(paths) -> list[Path]:
    """metrics.json files named by the arguments: a file, a results folder (its metrics.json) or a
    results root (every <campaign>/metrics.json under it)."""
    from shakecam.errors import CampaignError

    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_file():
            out.append(p)
        elif (p / "metrics.json").is_file():
            out.append(p / "metrics.json")
        elif p.is_dir() and sorted(p.glob("*/metrics.json")):
            out.extend(sorted(p.glob("*/metrics.json")))
        else:
            raise CampaignError(p, None, "no metrics.json here (a metrics file, a results folder or a results root)")
    return out


def _flat(d, prefix=""):
    out = {}
    for k, v in (d or {}).items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _fmt(x, spec=".3f") -> str:
    return "-" if x is None else format(x, spec)


def headline(m: dict) -> dict:
    """The headline figures of one metrics.json (None where absent)."""
    prov = m.get("provenance") or {}
    truth = m.get("truth") or {}
    sync_err = [abs(e["offset_error_ms"]) for e in (truth.get("sync_error") or {}).values()
                if e.get("offset_error_ms") is not None]
    drift_err = [abs(e["drift_error_ppm"]) for e in (truth.get("sync_error") or {}).values()
                 if e.get("drift_error_ppm") is not None]
    det = m.get("detection") or {}
    table = det.get("table") or {}
    source = list(table)[-1] if table else None  # the last source: the final detections (raw + restored)
    windows = [w for w in (det.get("windows") or {}) if w != "all"]
    windows = sorted(windows, key=lambda w: (det["windows"][w][0], w))
    misses = {w: table[source][w]["multi"]["mis"] for w in windows
              if source and w in table[source] and "multi" in table[source][w]}
    modal = {meth: r.get("frequencies_hz") for meth, r in (m.get("modal") or {}).items()}
    return {
        "campaign": m.get("campaign"),
        "code_commit": prov.get("code_commit") or prov.get("git_commit"),  # the latter: metrics.json before 2026-12-21
        "version": prov.get("shakecam_version"),
        "model_version": prov.get("model_version"),
        "dataset_version": prov.get("dataset_version"),
        "params": prov.get("params"),
        "sync_offset_error_ms": max(sync_err) if sync_err else None,
        "sync_drift_error_ppm": max(drift_err) if drift_err else None,
        "base_rmse_mm": (truth.get("base_multiview") or {}).get("rmse_x_mm"),
        "lvdt_rmse_mm": (m.get("lvdt") or {}).get("rmse_mm"),
        "misses_source": source,
        "misses_per_window": misses,
        "modal_frequencies_hz": modal,
    }


def compare_table(paths) -> list[str]:
    """Lines of a table with one row per metrics.json: provenance, then the headline metrics."""
    from flows.lab import hash_json
    from shakecam.io import read_json

    files = metrics_files(paths)
    heads = [headline(read_json(f)) for f in files]
    ref = _flat(heads[0]["params"]) if heads else {}
    methods = sorted({k for h in heads for k in h["modal_frequencies_hz"]})
    windows = []
    for h in heads:
        windows += [w for w in h["misses_per_window"] if w not in windows]
    header = ["metrics", "campaign", "commit", "params", "params vs first row", "sync err ms", "drift err ppm",
              "base RMSE mm", "LVDT RMSE mm", "misses " + "/".join(windows)] + [f"{meth} f Hz" for meth in methods]
    rows = []
    for f, h in zip(files, heads):
        flat = _flat(h["params"])
        diff = [f"{k}={flat.get(k)}" for k in sorted(set(flat) | set(ref)) if flat.get(k) != ref.get(k)]
        rows.append([
            _label(f), h["campaign"] or "-", (h["code_commit"] or "-")[:8],
            hash_json(h["params"])[:8] if h["params"] is not None else "-",
            ", ".join(diff) or "-",
            _fmt(h["sync_offset_error_ms"]), _fmt(h["sync_drift_error_ppm"], ".2f"),
            _fmt(h["base_rmse_mm"]), _fmt(h["lvdt_rmse_mm"]),
            "/".join(str(h["misses_per_window"].get(w, "-")) for w in windows) or "-",
        ] + [", ".join(f"{x:.2f}" for x in (h["modal_frequencies_hz"].get(meth) or [])) or "-" for meth in methods])
    return _table(header, rows)


def _label(path: Path) -> str:
    # <root>/<campaign>/metrics.json -> <root>/<campaign>: what the user named, shortest readable form
    p = path.parent if path.name == "metrics.json" else path
    try:
        return str(p.resolve().relative_to(Path.cwd()))
    except ValueError:
        return str(p)


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(v).ljust(w) for v, w in zip(r, widths)).rstrip()  # noqa: E731
    return [line(header), line(["-" * w for w in widths]), *(line(r) for r in rows)]


def cmd_compare(args) -> int:
    print("\n".join(compare_table(args.metrics)))
    return 0


# ------------------------------------------------------------------------------- registration
def register(subparsers) -> None:
    """Add `run-all` and `compare` to shakecam's subcommands (flows/cli.py build_parser)."""
    s = subparsers.add_parser("run-all", help="process many campaigns (cameras in parallel, resumable)",
                              description="Process every campaign given or found in a registry; "
                                          "exit 0 all ok, 1 some campaign failed, 2 bad invocation.")
    s.add_argument("campaigns", nargs="*", type=Path, metavar="CAMPAIGN_DIR")
    s.add_argument("--registry", default=None,
                   help="a folder of campaign folders (e.g. data/campaigns) or a YAML file with campaigns: [...]")
    s.add_argument("--out", required=True, type=Path, help="results root: one results folder per campaign")
    s.add_argument("--params", default=None, help="params.yaml (default: ./params.yaml if present)")
    s.add_argument("--dask-address", default=None, help="run tasks on this Dask scheduler (tcp://...)")
    s.add_argument("--max-concurrent-cameras", type=int, default=2,
                   help="detection tasks in flight over the whole lab (default 2)")
    s.add_argument("--evaluate", action="store_true", help="also compare with truth/ when present")
    s.add_argument("--no-resume", action="store_true", help="redo every step even when its manifest matches")
    s.add_argument("--progress", action="store_true", help="progress bars per camera")
    s.set_defaults(func=cmd_run_all)

    s = subparsers.add_parser("compare", help="table of headline metrics across runs, versions or experiments")
    s.add_argument("metrics", nargs="+", metavar="METRICS",
                   help="metrics.json files, results folders or results roots")
    s.set_defaults(func=cmd_compare)
