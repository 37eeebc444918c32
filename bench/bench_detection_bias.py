"""Where the demo's depth offset during motion comes from: the detector's bias at rest and in motion.

Usage (after ``make demo``)::

    .venv/bin/python bench/bench_detection_bias.py [--campaign demo]

For every camera and tracked tag, the raw detections' image centres minus the true image
position of the tag's centre (``shakecam.evaluate.true_image_positions``: truth/ scene,
motion, sync and cameras) are averaged over the rest window and over the moving part of
the record (from 0.2 s after the rest window). Displacement is a position minus the rest
position, so what reaches it is the *difference* of the two biases (``step``): a detector
whose error depends on where the tag's edges fall within a pixel has one error for a tag
that stands still, and the average over all sub-pixel positions for one that sweeps
across many pixels. Printed per camera and tag, px: mean error at rest, in motion, and
their difference. (docs/measurement.md, "Left: a depth offset during motion".)

Then the same detector (also with ``quad_decimate`` 1, and with ``cv2.cornerSubPix`` on its
corners) on a static synthetic tag (``tests/synth_tags.py``: exact pixel
coverage, no noise) placed at 20 sub-pixel offsets in u: the centre's error against the
offset, per tag size (mean and peak-to-peak, px). A bias that changes with where the
edges fall within a pixel ("pixel locking") is the detector's, not the simulator's.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.detect import DetectorConfig, detect_frame  # noqa: E402
from shakecam.evaluate import load_truth_motion, true_image_positions  # noqa: E402


VARIANTS = ("pipeline", "quad_decimate 1", "cornerSubPix")


def subpixel_sweep(cell_px: int, family: str, variant: str = "pipeline", n: int = 20) -> np.ndarray:
    """Centre error (px, u) of the detector on a static synthetic tag at n sub-pixel offsets.

    ``variant``: the pipeline's detector, the same with ``quad_decimate`` 1, or its corners
    refined by ``cv2.cornerSubPix`` (centre = their mean, as the pipeline's).
    """
    from synth_tags import SynthTag, _render_tag, _tag_fine

    cfg = DetectorConfig(family=family)
    if variant == "quad_decimate 1":
        cfg = dataclasses.replace(cfg, quad_decimate_full=1.0, quad_decimate_crop=1.0)
    fine = _tag_fine(3, cell_px, 2)
    err = []
    for du in np.arange(n) / n:
        frame = np.full((160, 200), 128.0, np.float32)
        tag = SynthTag(tag_id=3, u0_px=100.0 + du, v0_px=80.0, cell_px=cell_px)
        _render_tag(frame, fine, tag, np.array([tag.u0_px]), np.array([tag.v0_px]), 2)
        gray = np.clip(np.round(frame), 0, 255).astype(np.uint8)
        obs = [o for o in detect_frame(gray, cfg) if o.tag_id == 3]
        if not obs:
            continue
        u = obs[0].u
        if variant == "cornerSubPix":
            c = cv2.cornerSubPix(gray, obs[0].corners.astype(np.float32).reshape(-1, 1, 2), (2, 2), (-1, -1),
                                 (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-4))
            u = float(c[:, 0, 0].mean())
        err.append(u - tag.u0_px)
    return np.array(err)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="demo")
    a = ap.parse_args(argv)
    campaign = load_campaign(ROOT / "data" / "campaigns" / a.campaign)
    results = ROOT / "data" / "results" / a.campaign / "detections"
    if campaign.truth_dir is None or not results.is_dir():
        print(f"{a.campaign}: needs truth/ and {results} (run `make demo` first)", file=sys.stderr)
        return 2
    motion = load_truth_motion(campaign.truth_dir)
    tags = sorted(t for t in campaign.tracked_tags if t in motion)
    r0, r1 = campaign.rest_window_s
    print(f"detection error vs the true projection (px, u / v), raw detections; rest {r0:g}-{r1:g} s, "
          f"motion from {r1 + 0.2:g} s")
    print("camera  tag    at rest (n)             in motion (n)            step (motion - rest)")
    steps = []
    for path in sorted(results.glob("*.parquet")):
        cam = path.stem
        det = pd.read_parquet(path)
        det = det[(det["source"] == "raw") & det["tag_id"].isin(tags)]
        for tid, g in det.groupby("tag_id", sort=True):
            true = true_image_positions(campaign.truth_dir, cam, [tid], g["tau_s"].to_numpy(float), motion)[int(tid)]
            e = g[["u", "v"]].to_numpy(float) - true
            t = g["time_s"].to_numpy(float)
            rest, moving = (t >= r0) & (t <= r1), t > r1 + 0.2
            if rest.sum() < 5 or moving.sum() < 5:
                continue
            er, em = e[rest].mean(axis=0), e[moving].mean(axis=0)
            steps.append(em - er)
            print(f"{cam:6s} {int(tid):4d}  {er[0]:+.3f} / {er[1]:+.3f} ({rest.sum():4d})   "
                  f"{em[0]:+.3f} / {em[1]:+.3f} ({moving.sum():5d})   {em[0] - er[0]:+.3f} / {em[1] - er[1]:+.3f}")
    if steps:
        s = np.abs(np.array(steps))
        print(f"\n|step| over cameras and tags: median {np.median(s):.3f} px, max {s.max():.3f} px")
    print("\nstatic synthetic tag (tests/synth_tags.py, tag25h9, no noise), 20 sub-pixel offsets in u")
    print("edge (px)  detector          centre error u: mean   peak-to-peak (px)")
    for cell in (4, 5, 6):
        for variant in VARIANTS:
            e = subpixel_sweep(cell, "tag25h9", variant)
            print(f"{7 * cell:9d}  {variant:16s}  {e.mean():+19.3f}  {np.ptp(e):8.3f}   ({e.size} detected)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
