"""Where the demo's depth offset during motion comes from: the detector's bias at rest and in motion.

Usage (after ``make demo``; the third part alone without it)::

    .venv/bin/python bench/bench_detection_bias.py [--campaign demo] [--noise 0]
    .venv/bin/python bench/bench_detection_bias.py --synthetic-only [--noise 2]

For every camera and tracked tag, the raw detections' image centres minus the true image
position of the tag's centre (``shakecam.evaluate.true_image_positions``: truth/ scene,
motion, sync and cameras) are averaged over the rest window and over the moving part of
the record (from 0.2 s after the rest window). Displacement is a position minus the rest
position, so what reaches it is the *difference* of the two biases (``step``): a detector
whose error depends on where the tag's edges fall within a pixel has one error for a tag
that stands still, and the average over all sub-pixel positions for one that sweeps
across many pixels. Printed per camera and tag, px: mean error at rest, in motion, and
their difference. (docs/measurement.md, "Left: a depth offset during motion".)

Second, on each camera's own frames (tags 0-2, the rest window and every 6th frame in
motion), the same comparison for the detector's centres, for the template fit started at
its corners (the pipeline's ``DetectorConfig.subpixel = "template"``,
``shakecam.subpixel.refine_corners``: an inverse-compositional homography fit of the tag's
ideal image) and for the fit before issue 25 (``refine_corners_ecc``, ``cv2.findTransformECC``):
mean error at rest, in motion, the step, and the scatter in motion (takes about a minute).

Third (alone with ``--synthetic-only``, no campaign needed), a static synthetic tag
(``tests/synth_tags.py``: exact pixel coverage, no noise unless ``--noise``) placed at 20
sub-pixel offsets in u, found by the detector alone, by the same with ``quad_decimate`` 1,
with ``cv2.cornerSubPix`` on its corners, with the template fit, and with the fit before
issue 25 (OpenCV's ECC, ``refine_corners_ecc``), whose peak-to-peak it prints side by side: the centre's error against the offset, per tag size (mean and peak-to-peak,
px) and the time per tag. A bias that changes with where the edges fall within a pixel
("pixel locking") is the detector's, not the simulator's.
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
from shakecam.subpixel import (ECC_REFERENCE, TemplateFitSettings, projective_centre, refine_corners,  # noqa: E402
                               refine_corners_ecc)
from shakecam.video import iter_gray_frames  # noqa: E402


VARIANTS = ("detector", "quad_decimate 1", "cornerSubPix", "template fit", "ECC fit (before)")
#: the detector without the pipeline's template fit
DETECTOR_ONLY = dict(subpixel="none")


def template_centre(gray: np.ndarray, corners: np.ndarray, family: str, tag_id: int, ecc: bool = False) -> np.ndarray:
    """The pipeline's refined centre (``shakecam.subpixel.refine_corners``, then where the diagonals cross); NaN where it fails.

    ``ecc``: the fit before issue 25 instead (``refine_corners_ecc``, OpenCV's ECC, template blur 0.5 px).
    """
    c = (refine_corners_ecc(gray, corners, family, tag_id, ECC_REFERENCE) if ecc
         else refine_corners(gray, corners, family, tag_id, TemplateFitSettings()))
    return np.full(2, np.nan) if c is None else projective_centre(c)


def ecc_on_video(campaign, results: Path, camera: str, tags: list[int], motion, every: int = 6) -> None:
    """The detector's and the template fit's errors on a camera's real frames: rest, motion, step.

    The tags are found again (detector only) in a box around each raw detection, so the
    comparison does not depend on whether the stored detections were refined.
    """
    det = pd.read_parquet(results / f"{camera}.parquet")
    det = det[(det["source"] == "raw") & det["tag_id"].isin(tags)]
    r0, r1 = campaign.rest_window_s
    t_frame = det.groupby("frame")["time_s"].first()
    want = set(t_frame.index[((t_frame >= r0) & (t_frame <= r1)) | ((t_frame > r1 + 0.7) & (t_frame.index % every == 0))])
    by_frame = {int(f): g for f, g in det[det["frame"].isin(want)].groupby("frame")}
    cfg = DetectorConfig(family=campaign.tag_family, **DETECTOR_ONLY)
    rows = []
    for k, gray in iter_gray_frames(campaign.cameras[camera].video):
        for _, r in by_frame.get(k, pd.DataFrame()).iterrows():
            box = np.stack(r["corners"])
            half = np.ptp(box, axis=0).max()
            lo, hi = box.min(axis=0) - half, box.max(axis=0) + half
            found = [o for o in detect_frame(gray, cfg, region=(lo[0], lo[1], hi[0], hi[1]))
                     if o.tag_id == int(r["tag_id"])]
            if not found:
                continue
            o = found[0]
            c = template_centre(gray, o.corners, campaign.tag_family, o.tag_id)
            e = template_centre(gray, o.corners, campaign.tag_family, o.tag_id, ecc=True)
            rows.append((o.tag_id, r["time_s"], r["tau_s"], o.u, o.v, c[0], c[1], e[0], e[1]))
    df = pd.DataFrame(rows, columns=["tag_id", "t", "tau", "u", "v", "u_fit", "v_fit", "u_ecc", "v_ecc"])
    for tid, g in df.groupby("tag_id"):
        true = true_image_positions(campaign.truth_dir, camera, [tid], g["tau"].to_numpy(float), motion)[int(tid)]
        rest = ((g["t"] >= r0) & (g["t"] <= r1)).to_numpy()
        moving = (g["t"] > r1 + 0.7).to_numpy()
        for name, cols in (("detector", ["u", "v"]), ("template", ["u_fit", "v_fit"]), ("ECC", ["u_ecc", "v_ecc"])):
            e = g[cols].to_numpy(float) - true
            er, em = np.nanmean(e[rest], axis=0), np.nanmean(e[moving], axis=0)
            sd = np.sqrt(np.nanmean((e[moving] - em) ** 2, axis=0))
            print(f"{camera:6s} {tid:4d}  {name:8s}  {er[0]:+.3f} / {er[1]:+.3f}   {em[0]:+.3f} / {em[1]:+.3f}   "
                  f"{em[0] - er[0]:+.3f} / {em[1] - er[1]:+.3f}   {sd[0]:.3f} / {sd[1]:.3f}   "
                  f"({rest.sum()} / {moving.sum()}, {int(np.isnan(e[:, 0]).sum())} failed)")


def subpixel_sweep(cell_px: int, family: str, variant: str = "detector", n: int = 20,
                   noise: float = 0.0) -> np.ndarray:
    """Centre error (px, u) of the detector on a static synthetic tag at n sub-pixel offsets.

    ``variant``: the detector without refinement, the same with ``quad_decimate`` 1, its corners
    refined by ``cv2.cornerSubPix`` (centre = their mean, as the pipeline's), or a template
    fit started at its corners (:func:`template_centre`, the pipeline's default). ``noise``: Gaussian noise (8-bit levels).
    """
    from synth_tags import SynthTag, _render_tag, _tag_fine

    cfg = DetectorConfig(family=family, **DETECTOR_ONLY)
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
        elif variant in ("template fit", "ECC fit (before)"):
            u = float(template_centre(gray, obs[0].corners, family, 3, ecc=variant != "template fit")[0])
        err.append(u - tag.u0_px)
    return np.array(err)


def synthetic_sweep(noise: float) -> None:
    """Third part: the static synthetic tag at 20 sub-pixel offsets, every variant (no campaign needed)."""
    print(f"\nstatic synthetic tag (tests/synth_tags.py, tag25h9, noise {noise:g}), 20 sub-pixel offsets in u")
    print("edge (px)  detector           centre error u: mean   peak-to-peak (px)   ms per tag (render + detect + fit)")
    ptp = {}
    for cell in (4, 5, 6, 10):
        for variant in VARIANTS:
            t0 = time.perf_counter()
            e = subpixel_sweep(cell, "tag25h9", variant, noise=noise)
            ms = 1e3 * (time.perf_counter() - t0) / max(e.size, 1)
            ptp[cell, variant] = np.ptp(e)
            print(f"{7 * cell:9d}  {variant:17s}  {e.mean():+19.3f}  {np.ptp(e):8.3f}   {ms:8.1f}   ({e.size} detected)")
    print("\ntemplate fit peak-to-peak, now (inverse compositional, blur 0.9 px) vs before issue 25 (ECC, blur 0.5 px):")
    for cell in (4, 5, 6, 10):
        now, before = ptp[cell, "template fit"], ptp[cell, "ECC fit (before)"]
        print(f"  {7 * cell:3d} px tag: {now:.3f} vs {before:.3f} px ({100 * (now / before - 1):+.0f} %)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="demo")
    ap.add_argument("--noise", type=float, default=0.0, help="noise of the synthetic sweep (8-bit levels)")
    ap.add_argument("--synthetic-only", action="store_true", help="only the synthetic sweep (no campaign needed)")
    a = ap.parse_args(argv)
    if a.synthetic_only:
        synthetic_sweep(a.noise)
        return 0
    campaign = load_campaign(ROOT / "data" / "campaigns" / a.campaign)
    results = ROOT / "data" / "results" / a.campaign / "detections"
    if campaign.truth_dir is None or not results.is_dir():
        print(f"{a.campaign}: needs truth/ and {results} (run `make demo` first; --synthetic-only runs the rest)",
              file=sys.stderr)
        return 2
    motion = load_truth_motion(campaign.truth_dir)
    tags = sorted(t for t in campaign.tracked_tags if t in motion)
    r0, r1 = campaign.rest_window_s
    print(f"detection error vs the true projection (px, u / v), stored raw detections (as the pipeline refined them); rest {r0:g}-{r1:g} s, "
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
    print("\nthe detector and a template fit on the campaign's frames (rest, every 6th frame in motion), px u / v")
    print("camera  tag  centre    at rest           in motion         step              std in motion")
    for cam in sorted(campaign.cameras):
        ecc_on_video(campaign, results, cam, tags[:3], motion)
    synthetic_sweep(a.noise)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
