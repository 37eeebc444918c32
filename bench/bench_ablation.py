"""Restoration ablation on a processed campaign: raw / +LDD (learned) / +deconv / +LDD+deconv.

    .venv/bin/python bench/bench_ablation.py data/campaigns/demo data/results/demo

Copies the results folder (detections, sync, poses) to a scratch folder, runs the restore
step once per method set, and prints the misses left per window (the paper's Table 2
windows) and the restored share of raw misses, with ms per crop.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from shakecam.io import read_json, read_parquet
from shakecam.metrics import auto_windows, hit_miss_table
from shakecam.params import load_params
from shakecam.pipeline import StagePaths, _load_raw, recording_spans
from shakecam.campaign import load_campaign
from shakecam import clocks
from shakecam.restore import restore_step

METHOD_SETS = {"+LDD (ghost-v1)": ["ldd"], "+deconv": ["deconv"], "+LDD+deconv": ["deconv", "ldd"]}


def misses(campaign, paths, dets, infos, sync, windows):
    t = hit_miss_table(campaign, dets, infos, sync, windows, [("m", sorted({s for d in dets.values() for s in d["source"].unique()}))])
    return {w: {c: v["mis"] for c, v in row.items()} for w, row in t["table"]["m"].items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", type=Path)
    ap.add_argument("results", type=Path)
    ap.add_argument("--params", default="params.yaml")
    args = ap.parse_args()
    campaign = load_campaign(args.campaign)
    params = load_params(args.params)
    src = StagePaths(args.results)
    windows = read_json(src.metrics)["detection"]["windows"] if src.metrics.is_file() else None
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "r"
        (work / "stages").mkdir(parents=True)
        shutil.copytree(src.detect_dir, work / "stages" / "detect")
        for f in ("sync.json", "poses.json"):
            shutil.copy(src.root / f, work / f)
        paths = StagePaths(work)
        raw, infos = _load_raw(campaign, paths)
        sync = read_json(paths.sync)
        dets = {}
        for c, d in raw.items():
            d = d.copy()
            d["time_s"] = clocks.to_reference_s(d["tau_s"].to_numpy(), sync[c]["offset_s"], sync[c]["drift_ppm"])
            dets[c] = d
        if windows is None:
            windows = {"all": recording_spans(campaign, infos, sync)[campaign.sync_reference]}
        order = [w for w in ("mild", "medium", "severe", "all") if w in windows]
        base = misses(campaign, paths, dets, infos, sync, windows)
        rows = [("raw", base, None)]
        for name, methods in METHOD_SETS.items():
            p = {**params, "restore": {**params["restore"], "methods": methods}}
            t0 = time.perf_counter()
            restore_step(args.campaign, work, p)
            wall = time.perf_counter() - t0
            summ = read_json(paths.restore_dir / "summary.json")
            ms = [v.get("ms_per_crop") for v in summ["cameras"].values() if v.get("ms_per_crop")]
            both = {c: __import__("pandas").concat([dets[c], _restored(paths, c, sync[c])]) for c in dets}
            rows.append((name, misses(campaign, paths, both, infos, sync, windows), (wall, ms)))
        cams = list(base[order[0]])
        print(f"{'method':<18}" + "".join(f"{w:>{9 * len(cams)}}" for w in order))
        print(f"{'':<18}" + "".join("".join(f"{c:>9}" for c in cams) for _ in order))
        for name, m, extra in rows:
            print(f"{name:<18}" + "".join("".join(f"{m[w][c]:>9}" for c in cams) for w in order))
        print("\nrestored share of raw misses (multi = any camera):")
        for name, m, extra in rows[1:]:
            share = {w: 1 - sum(m[w][c] for c in cams if c != "multi") / max(1, sum(base[w][c] for c in cams if c != "multi"))
                     for w in order}
            t = f"  restore {extra[0]:.0f} s, {min(extra[1]):.1f}-{max(extra[1]):.1f} ms per crop" if extra and extra[1] else ""
            print(f"  {name:<18}" + "  ".join(f"{w} {100 * share[w]:.1f}%" for w in order) + t)


def _restored(paths, camera, sync_c):
    d = read_parquet(paths.restored_detections(camera))
    d["time_s"] = clocks.to_reference_s(d["tau_s"].to_numpy(), sync_c["offset_s"], sync_c["drift_ppm"])
    return d


if __name__ == "__main__":
    main()
