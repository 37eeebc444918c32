"""Wall time of the demo campaign end to end, step by step, and its headline figures.

    .venv/bin/python bench/bench_demo.py [--out /tmp/shakecam-bench] [--scenario demo] [--keep]

Runs, as a user would: `shakecam simulate`, then `shakecam run --evaluate` (detection of
all cameras in parallel, sync, restoration, measurement, smoothing, identification,
metrics, report), and prints the wall time of each, the detection frames/s per camera
(from the detect stage's own timing), every step's wall time and peak memory
(stages/timing/) and the Done-when figures from metrics.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam.layout import ResultsLayout  # noqa: E402


def run(*args: str) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    if r.returncode != 0:
        sys.exit(f"failed: shakecam {' '.join(args)}")
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/shakecam-bench"))
    ap.add_argument("--scenario", default="demo")
    ap.add_argument("--keep", action="store_true", help="reuse an existing simulated campaign")
    args = ap.parse_args()
    campaign = args.out / "campaigns" / args.scenario
    results = args.out / "results" / args.scenario
    t_sim = 0.0
    if not (args.keep and (campaign / "campaign.yaml").is_file()):
        shutil.rmtree(campaign, ignore_errors=True)
        t_sim = run("simulate", "--scenario", args.scenario, "--out", str(campaign), "--no-progress")
    shutil.rmtree(results, ignore_errors=True)
    t_run = run("run", str(campaign), "--out", str(results), "--evaluate", "--no-progress")
    m = json.loads((results / "metrics.json").read_text())
    print("\n=== bench_demo ===")
    print(f"scenario {args.scenario}: simulate {t_sim:.0f} s, pipeline (run --evaluate) {t_run:.0f} s, "
          f"total {t_sim + t_run:.0f} s ({(t_sim + t_run) / 60:.1f} min) on {os.cpu_count()} cores")
    for f in sorted(ResultsLayout(results).timing_dir.glob("*.json")):
        s = json.loads(f.read_text())
        line = f"  {f.stem:<14} {s['wall_s']:7.1f} s, process peak RSS {s['process_peak_rss_mb']:7.0f} MB"
        if "frames_per_s" in s:
            line += f", {s['frames_per_s']:.1f} frames/s ({s['n_frames']} frames, cameras in parallel)"
        print(line)
    tr = m.get("truth", {})
    for cam, e in tr.get("sync_error", {}).items():
        print(f"  sync {cam}: offset error {e['offset_error_ms']:+.3f} ms, drift error {e['drift_error_ppm']:+.2f} ppm")
    if "base_multiview" in tr:
        b = tr["base_multiview"]
        print(f"  base multi-view: RMSE x {b['rmse_x_mm']:.3f} mm, coverage >= {100 * b['coverage_min']:.2f}%")


if __name__ == "__main__":
    main()
