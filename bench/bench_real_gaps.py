"""Gap filling on real gaps: the smooth step on a campaign's detections without restoration.

    .venv/bin/python bench/bench_real_gaps.py [--campaign demo] [--out /tmp/shakecam-real-gaps]
                                              [--set measure.max_interp_error_px=0.2 ...]

The demo's restoration recovers every frame, so its fused rows have no filled frame and
metrics.json's ``gap_filling.all.filled`` is empty. Here the detections of a finished run
(``data/results/<campaign>/stages/detect``, after ``make demo``) are copied to ``--out``, and
restore (``restore.enabled: false``), measure and smooth run again on them: the frames that
blur hides from every camera become real gaps (at the zero crossings near resonance, and
after the table stops and the frame is struck). The fused rows are scored against the
campaign's truth: filled and smoothed frames, per roof and second-floor tag, before and
after the end of the excitation (``--split-s``, default 17.0 s for the demo). About 3 min.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_demo import run  # noqa: E402  (the shakecam command line, exits on failure)
from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.evaluate import load_truth_motion  # noqa: E402
from shakecam.fill_check import fill_metrics  # noqa: E402
from shakecam.params import load_params  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="demo")
    ap.add_argument("--out", type=Path, default=Path("/tmp/shakecam-real-gaps"))
    ap.add_argument("--split-s", type=float, default=17.0, help="report frames before / after this time (s)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a parameter of params.yaml (YAML value), repeatable")
    a = ap.parse_args()
    campaign_dir = REPO / "data" / "campaigns" / a.campaign
    detect = REPO / "data" / "results" / a.campaign / "stages" / "detect"
    if not detect.is_dir():
        print(f"{detect}: not found; run `make demo` (or the pipeline on --campaign) first", file=sys.stderr)
        return 2
    campaign = load_campaign(campaign_dir)
    if campaign.truth_dir is None:
        print(f"{campaign.name}: no truth/ folder", file=sys.stderr)
        return 2
    results = a.out / a.campaign
    if results.exists():
        shutil.rmtree(results)
    # the finished run (detections, sync, poses do not depend on restoration), less what restore
    # and its successors wrote
    shutil.copytree(detect.parents[1], results)
    for stale in ("stages/restore", "stages/measure", "stages/smooth", "stages/sysid"):
        shutil.rmtree(results / stale, ignore_errors=True)
    for stale in ("displacement.parquet", "metrics.json", "report.html", "modal.json"):
        (results / stale).unlink(missing_ok=True)
    params = load_params(REPO / "params.yaml")
    params["restore"]["enabled"] = False
    for kv in a.set:
        key, _, value = kv.partition("=")
        sec, _, k = key.partition(".")
        if sec not in params or k not in params[sec]:
            ap.error(f"--set {kv}: no parameter {key!r}")
        params[sec][k] = yaml.safe_load(value)
    p = a.out / "params.yaml"
    p.write_text(yaml.safe_dump(params))
    for step in ("restore", "measure", "smooth"):
        run(step, str(campaign_dir), "--out", str(results), "--params", str(p))

    disp = pd.read_parquet(results / "displacement.parquet")
    truth = load_truth_motion(campaign.truth_dir)
    m = fill_metrics(disp, truth)["all"]
    print(f"\n{a.campaign} without restoration ({' '.join(a.set) or 'params.yaml'}): "
          f"{m['n_filled']} of {m['n_frames']} fused rows filled")
    for src in ("filled", "smoothed"):
        r = m[src]
        if r.get("n"):
            print(f"  {src:8s} n {r['n']:5d}  RMSE x / y / z {r['rmse_x_mm']:.3f} / {r['rmse_y_mm']:.3f} / "
                  f"{r['rmse_z_mm']:.3f} mm  max |x| {r['max_abs_x_mm']:.2f} mm  +-2 std coverage x "
                  f"{r['coverage_2sigma_x']:.3f}, all axes {r['coverage_2sigma']:.3f}  mean std x {r['mean_std_x_mm']:.3f} mm")
    print(f"\nfilled frames per tag, before / after {a.split_s} s (x and y: RMSE mm, +-2 std coverage)")
    fused = disp[(disp["view"] == "fused") & (disp["source"] == "filled")]
    for tid in sorted(fused["tag_id"].unique()):
        g = fused[fused["tag_id"] == tid]
        tt, xyz = truth[int(tid)]
        parts = []
        for lo, hi in ((-np.inf, a.split_s), (a.split_s, np.inf)):
            s = (g["time_s"] >= lo) & (g["time_s"] < hi)
            if not s.any():
                parts.append("      -")
                continue
            txt = f"n {int(s.sum()):3d}"
            for i, ax in ((0, "x"), (1, "y")):
                e = g[ax + "_mm"][s] - np.interp(g["time_s"][s], tt, xyz[:, i])
                cov = np.mean(np.abs(e) <= 2 * g[ax + "_std_mm"][s])
                txt += f"  {ax} {np.sqrt(np.mean(e ** 2)):.3f} ({cov:.2f})"
            parts.append(txt)
        print(f"  tag {int(tid)}: " + "   |   ".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
