"""Restoration bench: share of blurred tags restored by Wiener deconvolution vs blur length.

Tags of 49 px (tag25h9, 7 px cells) blurred in linear light (tests/synth_blur.py), raw
detection (decimate 2 and 1) vs ``restore_missing`` with the true velocity and with the
velocity off by +4 % and -6 %. (The table in docs/restoration.md also has two options measured
to lose and since deleted: every length tried, and the output re-encoded by the gamma curve.)

    .venv/bin/python bench/bench_restore.py --lengths 10,15,20,25,30,35 --n 30
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from shakecam.detect import DetectorConfig, detect_frame  # noqa: E402
from shakecam.restore import (Prediction, deconvolve_crop, line_psf, linearize, restore_missing,  # noqa: E402
                              wiener_deconvolve)
from synth_blur import render_blurred  # noqa: E402

EXPOSURE_S = 1 / 165


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", default="10,15,20,25,30,35")
    ap.add_argument("--n", type=int, default=30)
    args = ap.parse_args()
    det = DetectorConfig()
    variants = {"exact v": 1.0, "v +4%": 1.04, "v -6%": 0.94}  # the predicted velocity's factor
    print("| L px | raw | " + " | ".join(variants) + " | centre err mean/std px (exact v) | ms/crop |")
    for L in [int(x) for x in args.lengths.split(",")]:
        rng = np.random.default_rng(100 + L)
        ok = {k: 0 for k in variants}
        raw, errs, ms = 0, [], []
        for _ in range(args.n):
            ang = rng.uniform(-0.4, 0.4) + (np.pi if rng.random() < 0.5 else 0.0)
            b = L * np.array([np.cos(ang), np.sin(ang)])
            c = np.array([100.0, 80.0]) + rng.uniform(-0.5, 0.5, 2)
            gray, truth = render_blurred([(3, 7, c, b, 0.0)], 200, 160, rng)
            raw += any(o.tag_id == 3 for q in (2.0, 1.0) for o in detect_frame(gray, det, quad_decimate=q))
            pred = Prediction(c[0], c[1], b[0] / EXPOSURE_S, b[1] / EXPOSURE_S, 1.0, 10.0, 49.0)
            for name, f in variants.items():
                out = restore_missing(gray, 3, replace(pred, vu=pred.vu * f, vv=pred.vv * f), EXPOSURE_S,
                                      ("deconv",), det)
                ok[name] += out.observation is not None
                if name == "exact v":
                    ms.append(1e3 * out.seconds / max(out.n_crops, 1))
                    if out.observation is not None:
                        errs.append(np.array([out.observation.u, out.observation.v]) - truth[0].mid)
        e = np.array(errs).reshape(-1, 2)
        err = f"({e[:, 0].mean():+.2f}, {e[:, 1].mean():+.2f}) / ({e[:, 0].std():.2f}, {e[:, 1].std():.2f})" \
            if len(e) else "-"
        print(f"| {L} | {raw / args.n:.0%} | " + " | ".join(f"{ok[k] / args.n:.0%}" for k in variants)
              + f" | {err} | {np.median(ms):.1f} |")
    crop_timing(det)


def crop_timing(det: DetectorConfig, n: int = 30) -> None:
    """One 128 x 128 crop of a 20 px streak: the Wiener filter alone, and linearise + Wiener +
    encode + detect (quad_decimate 2), ms each (was tests/test_restore.py, which asserted nothing)."""
    rng = np.random.default_rng(2)
    gray, _ = render_blurred([(3, 6, (64.0, 64.0), (20.0, 2.0), 0.0)], 128, 128, rng)
    lin, psf = linearize(gray), line_psf(20.1, 0.1)
    for _ in range(3):
        wiener_deconvolve(lin, psf, 0.01)
    t0 = time.perf_counter()
    for _ in range(n):
        wiener_deconvolve(lin, psf, 0.01)
    t_w = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        detect_frame(deconvolve_crop(gray, np.array([20.0, 2.0]), 0.01), det, quad_decimate=2.0)
    t_all = (time.perf_counter() - t0) / n
    print(f"\n128x128 crop: Wiener {1e3 * t_w:.2f} ms, linearise + Wiener + encode + detect (dec 2) {1e3 * t_all:.2f} ms")


if __name__ == "__main__":
    main()
