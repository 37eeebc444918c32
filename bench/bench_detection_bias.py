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

Then the same detector (also with ``quad_decimate`` 1, with ``cv2.cornerSubPix`` on its
corners, and refined by a homography fit of the tag's ideal image, ``cv2.findTransformECC``) on a static synthetic tag (``tests/synth_tags.py``: exact pixel
coverage, no noise unless ``--noise``) placed at 20 sub-pixel offsets in u: the centre's error against the
offset, per tag size (mean and peak-to-peak, px). A bias that changes with where the
edges fall within a pixel ("pixel locking") is the detector's, not the simulator's.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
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


VARIANTS = ("pipeline", "quad_decimate 1", "cornerSubPix", "ECC template fit")
TEMPLATE_PX_PER_CELL = 16


def ecc_centre(gray: np.ndarray, corners: np.ndarray, tag_id: int, cell_px: float) -> np.ndarray:
    """The tag's centre from a homography fit of its ideal image (``cv2.findTransformECC``), started
    at the detector's corners; the template is blurred by half an image pixel."""
    from synth_tags import SUPERSAMPLE, TAG_CELLS, _tag_fine

    c = TEMPLATE_PX_PER_CELL
    tmpl = cv2.GaussianBlur(_tag_fine(tag_id, c // SUPERSAMPLE, 2).astype(np.float32), (0, 0), 0.5 * c / cell_px)
    lo, hi = 2 * c - 0.5, (2 + TAG_CELLS) * c - 0.5  # the tag's outer corners in template pixels
    tc = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    H = cv2.getPerspectiveTransform(tc, corners.astype(np.float32))
    _, H = cv2.findTransformECC(tmpl, gray.astype(np.float32), H.astype(np.float32), cv2.MOTION_HOMOGRAPHY,
                                (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6), None, 1)
    m = H @ np.array([(lo + hi) / 2, (lo + hi) / 2, 1.0])
    return m[:2] / m[2]


def subpixel_sweep(cell_px: int, family: str, variant: str = "pipeline", n: int = 20,
                   noise: float = 0.0) -> np.ndarray:
    """Centre error (px, u) of the detector on a static synthetic tag at n sub-pixel offsets.

    ``variant``: the pipeline's detector, the same with ``quad_decimate`` 1, its corners
    refined by ``cv2.cornerSubPix`` (centre = their mean, as the pipeline's), or a template
    fit started at its corners (:func:`ecc_centre`). ``noise``: Gaussian noise (8-bit levels).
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
        frame += np.random.default_rng(len(err)).normal(0.0, noise, frame.shape).astype(np.float32)
        gray = np.clip(np.round(frame), 0, 255).astype(np.uint8)
        obs = [o for o in detect_frame(gray, cfg) if o.tag_id == 3]
        if not obs:
            continue
        u = obs[0].u
        if variant == "cornerSubPix":
            c = cv2.cornerSubPix(gray, obs[0].corners.astype(np.float32).reshape(-1, 1, 2), (2, 2), (-1, -1),
                                 (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-4))
            u = float(c[:, 0, 0].mean())
        elif variant == "ECC template fit":
            u = float(ecc_centre(gray, obs[0].corners, 3, cell_px)[0])
        err.append(u - tag.u0_px)
    return np.array(err)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="demo")
    ap.add_argument("--noise", type=float, default=0.0, help="noise of the synthetic sweep (8-bit levels)")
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
    print(f"\nstatic synthetic tag (tests/synth_tags.py, tag25h9, noise {a.noise:g}), 20 sub-pixel offsets in u")
    print("edge (px)  detector           centre error u: mean   peak-to-peak (px)   ms per tag (render + detect + fit)")
    for cell in (4, 5, 6):
        for variant in VARIANTS:
            t0 = time.perf_counter()
            e = subpixel_sweep(cell, "tag25h9", variant, noise=a.noise)
            ms = 1e3 * (time.perf_counter() - t0) / max(e.size, 1)
            print(f"{7 * cell:9d}  {variant:17s}  {e.mean():+19.3f}  {np.ptp(e):8.3f}   {ms:8.1f}   ({e.size} detected)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
