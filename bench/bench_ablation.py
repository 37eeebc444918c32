"""Restoration ablation on a processed campaign (the paper's Table 2): raw / +GDD / +GLDD / +deconv.

    .venv/bin/python bench/bench_ablation.py data/campaigns/demo data/results/demo

Copies what the restore step reads (raw detections, sync, poses) to a scratch folder and
runs the restore step ONCE with ``restore.ablation: true``: every raw miss is tried by
every method independently (gdd: the learned model in tiles over the region of the
frame's missing tags; ldd: the model on the tag's crop; deconv: Wiener deconvolution),
stages/restore/ablation.parquet records each outcome, and the table is counted by
shakecam.metrics.ablation_table (the same code as metrics.json "restoration"). Prints
the misses left and the restored share of the raw misses per window, camera and
multi-view, the ms per frame (gdd) / per crop (ldd, deconv), the rejected candidates per
method and, with a truth/ folder, the wrong-id restorations against truth. The model is
params.yaml ``restore.deblur_model``. The results folder given is not written.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from shakecam import clocks
from shakecam.campaign import load_campaign
from shakecam.evaluate import restoration_identity_check
from shakecam.io import read_json, read_parquet, write_json
from shakecam.metrics import format_ablation_table, restoration_metrics
from shakecam.params import load_params
from shakecam.layout import ResultsLayout, read_raw_detections
from shakecam.metrics import recording_spans
from shakecam.steps.restore import restore_step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", type=Path)
    ap.add_argument("results", type=Path)
    ap.add_argument("--params", default="params.yaml")
    ap.add_argument("--json", type=Path, help="also write the restoration metrics here")
    args = ap.parse_args()
    campaign = load_campaign(args.campaign)
    params = load_params(args.params)
    params = {**params, "restore": {**params["restore"], "ablation": True}}
    src = ResultsLayout(args.results)
    windows = read_json(src.metrics)["detection"]["windows"] if src.metrics.is_file() else None
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) / "r"
        (work / "stages").mkdir(parents=True)
        shutil.copytree(src.detect_dir, work / "stages" / "detect")
        for f in ("sync.json", "poses.json"):
            shutil.copy(src.root / f, work / f)
        paths = ResultsLayout(work)
        t0 = time.perf_counter()
        restore_step(args.campaign, work, params)
        wall = time.perf_counter() - t0
        raw, infos = read_raw_detections(campaign, paths)
        sync = read_json(paths.sync)
        dets = {}
        for c, d in raw.items():
            d = d.copy()
            d["time_s"] = clocks.to_reference_s(d["tau_s"].to_numpy(), sync[c]["offset_s"], sync[c]["drift_ppm"])
            dets[c] = d
        if windows is None:
            windows = {"all": recording_spans(campaign, infos, sync)[campaign.sync_reference]}
        rest = restoration_metrics(campaign, paths.ablation, dets, infos, sync, windows)
        identity = None
        if campaign.truth_dir is not None and (campaign.truth_dir / "scene.json").is_file():
            identity = restoration_identity_check(read_parquet(paths.ablation),
                                                  campaign.truth_dir)
    print(f"restore step with ablation: {wall:.0f} s (model {params['restore']['deblur_model']})")
    for line in format_ablation_table(rest, identity):
        print(line)
    if args.json:
        write_json({"restoration": rest, "identity_vs_truth": identity, "restore_wall_s": wall}, args.json)


if __name__ == "__main__":
    main()
