"""The exposure shakecam.exposure estimates from the footage, per camera, against campaign.yaml's.

Usage::

    .venv/bin/python bench/bench_exposure.py data/campaigns/demo data/results/demo

Reads each camera's raw detections (RESULTS/stages/detect/<camera>.parquet, the detect step's)
and video, runs ``exposure_from_footage`` as the detect step does when campaign.yaml leaves
exposure_s out, and prints the estimate, its std and the error against campaign.yaml's value
(the simulator writes the true one there).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.exposure import exposure_from_footage  # noqa: E402
from shakecam.video import probe_video  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", type=Path)
    ap.add_argument("results", type=Path)
    args = ap.parse_args(argv)
    campaign = load_campaign(args.campaign)
    for name, cam in campaign.cameras.items():
        det = pd.read_parquet(args.results / "stages" / "detect" / f"{name}.parquet")
        t0 = time.perf_counter()
        exposure_s, facts = exposure_from_footage(cam.video, det, probe_video(cam.video).fps)
        est = facts["exposure_estimate"]
        wall = time.perf_counter() - t0
        if est.get("exposure_s") is None:
            print(f"{name}: not estimable ({est['not_estimable']}), {wall:.1f} s")
            continue
        given = cam.exposure_s
        err = f"{(exposure_s / given - 1) * 100:+.2f} % against campaign.yaml's {given * 1e3:.3f} ms" if given else ""
        print(f"{name}: {exposure_s * 1e3:.3f} +- {est['exposure_std_s'] * 1e3:.3f} ms from {est['n_samples']} "
              f"detections, {err} ({wall:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
