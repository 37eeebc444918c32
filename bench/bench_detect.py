"""Benchmark detect_video: tracking strategy vs full-frame baseline, in the same run.

Usage::

    .venv/bin/python bench/bench_detect.py [VIDEO ...] [--frames N] [--ids 0-29]
    .venv/bin/python bench/bench_detect.py --blur-study

Without VIDEO: every data/campaigns/demo/videos/*.mp4 if present, else a generated
1920x1080 clip of 24 tags (tests/synth_tags.py) whose truth is also scored.
``--blur-study`` measures recall against horizontal motion blur for full-frame
scans (quad_decimate 2) and crops (quad_decimate 1, 2, 1 with a 2 retry).
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from shakecam.detect import DetectorConfig, detect_frame, detect_video  # noqa: E402
from shakecam.video import probe_video  # noqa: E402

log = logging.getLogger("bench_detect")


def _parse_ids(text: str) -> set[int]:
    ids: set[int] = set()
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            ids.update(range(int(a), int(b) + 1))
        elif part:
            ids.add(int(part))
    return ids


def generate_clip(out_dir: Path, n_frames: int, seed: int = 0) -> tuple[Path, pd.DataFrame]:
    """A 1920x1080 60 fps clip of 24 tags (40-70 px), moving up to 40 px at 3 Hz, 1/165 s exposure."""
    from synth_tags import grid_scene, write_video

    scene = grid_scene(1920, 1080, 24, n_frames, seed=seed, amp_px=40.0, freq_hz=3.0,
                       cell_px_range=(6, 10), exposure_s=1 / 165, ids=range(24))
    scene.n_sub = 8
    path = out_dir / "bench_1080p_24tags.mp4"
    t0 = time.perf_counter()
    truth = write_video(scene, path)
    log.info("generated %s (%d frames) in %.1f s", path, n_frames, time.perf_counter() - t0)
    return path, truth


def _score(df: pd.DataFrame, truth: pd.DataFrame) -> str:
    m = truth.merge(df, on=["frame", "tag_id"], how="left", suffixes=("_true", ""))
    found = m["u"].notna()
    du, dv = (m["u"] - m["u_true"])[found], (m["v"] - m["v_true"])[found]
    extra = len(df) - int(found.sum())
    return (f"recall {found.mean():.4f}  bias u/v {du.mean():+.3f}/{dv.mean():+.3f} px  "
            f"std u/v {du.std():.3f}/{dv.std():.3f} px  false/extra {extra}")


def bench_video(path: Path, ids: set[int], n_frames: int | None, truth: pd.DataFrame | None) -> None:
    info = probe_video(path)
    stop = info.n_frames if n_frames is None else min(n_frames, info.n_frames)
    print(f"\n{path.name}: {info.width}x{info.height} @ {info.fps:.3f} fps, frames 0-{stop - 1}")
    t0 = time.perf_counter()
    from shakecam.video import iter_gray_frames

    for _ in iter_gray_frames(path, 0, stop):
        pass
    decode_s = time.perf_counter() - t0
    print(f"  decode only          {stop / decode_s:7.1f} frames/s ({decode_s / stop * 1e3:.1f} ms/frame)")
    results = {}
    for name, cfg in [("full-frame baseline", DetectorConfig(strategy="full")),
                      ("tracking + crops", DetectorConfig(strategy="track"))]:
        t0 = time.perf_counter()
        df = detect_video(path, ids, cfg, progress=False, stop_frame=stop)
        dt = time.perf_counter() - t0
        results[name] = df
        st = df.attrs["detect_stats"]
        line = (f"  {name:20s} {stop / dt:7.1f} frames/s  ({dt:.1f} s, {len(df)} detections, "
                f"{st['full_scans']} full scans, {st['crops']} crops, {st['crop_retries']} retries)")
        print(line)
        det_ms = max(dt - decode_s, 1e-9) / stop * 1e3
        print(f"  {'':20s} detection alone ~{det_ms:.1f} ms/frame ({1e3 / det_ms:.1f} frames/s; total minus decode)")
        if truth is not None:
            print(f"  {'':20s} {_score(df, truth[truth.frame < stop])}")
    a, b = (results[k][["frame", "tag_id"]] for k in results)
    both = a.merge(b, how="outer", indicator=True)["_merge"].value_counts()
    print(f"  (frame, tag) pairs: both {both.get('both', 0)}, only full {both.get('left_only', 0)}, "
          f"only tracking {both.get('right_only', 0)}")


def blur_study(n_place: int = 60, seed: int = 0) -> None:
    """Recall vs horizontal box blur length for the detection modes used by detect_video."""
    from synth_tags import SynthTag, _render_tag, _tag_fine, background

    rng = np.random.default_rng(seed)
    cell = 7  # 49 px tags
    modes = {
        "full dec2": dict(region=False, dec=2.0, retry=None),
        "full dec1": dict(region=False, dec=1.0, retry=None),
        "crop dec1": dict(region=True, dec=1.0, retry=None),
        "crop dec2": dict(region=True, dec=2.0, retry=None),
        "crop dec1+2": dict(region=True, dec=1.0, retry=2.0),
    }
    cfg = DetectorConfig()
    bg_full = background(480, 270, rng)
    print(f"\nblur study: 49 px tag25h9 tags, noise 2, {n_place} placements per L (no codec)")
    print("  L px  " + "  ".join(f"{m:>11s}" for m in modes) + "   margin(crop dec1)")
    for blur_px in [0, 4, 8, 10, 12, 14, 16]:
        hits = {m: 0 for m in modes}
        margins = []
        for i in range(n_place):
            u0, v0 = 240 + rng.uniform(-30, 30), 135 + rng.uniform(-20, 20)
            tid = int(rng.integers(0, 35))
            tag = SynthTag(tid, u0, v0, cell_px=cell)
            n_sub = max(1, 4 * blur_px)
            us = u0 + (np.arange(n_sub) + 0.5) / n_sub * blur_px - blur_px / 2
            frame = bg_full.copy()
            _render_tag(frame, _tag_fine(tid, cell, 2), tag, us, np.full(n_sub, v0), 2)
            frame += rng.normal(0, 2, frame.shape)
            gray = np.clip(np.rint(frame), 0, 255).astype(np.uint8)
            half = 49 * 0.85 + 6 + blur_px / 2
            region = (int(u0 - half - 8), int(v0 - half), int(u0 + half + 8), int(v0 + half))
            for m, spec in modes.items():
                obs = detect_frame(gray, cfg, region=region if spec["region"] else None,
                                   quad_decimate=spec["dec"])
                ok = [o for o in obs if o.tag_id == tid]
                if not ok and spec["retry"] is not None:
                    obs = detect_frame(gray, cfg, region=region, quad_decimate=spec["retry"])
                    ok = [o for o in obs if o.tag_id == tid]
                if ok:
                    hits[m] += 1
                    if m == "crop dec1":
                        margins.append(ok[0].decision_margin)
        med = f"{np.median(margins):6.0f}" if margins else "     -"
        print(f"  {blur_px:4d}  " + "  ".join(f"{hits[m] / n_place:11.0%}" for m in modes) + f"   {med}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("videos", nargs="*", type=Path)
    ap.add_argument("--frames", type=int, default=120, help="frames per video (default 120)")
    ap.add_argument("--ids", default="0-63", help="expected tag ids for real videos, e.g. 0-29,40")
    ap.add_argument("--blur-study", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="write the generated clip here and keep it")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.blur_study:
        blur_study()
        return 0
    videos = list(args.videos) or sorted((REPO / "data/campaigns/demo/videos").glob("*.mp4"))
    if videos:
        for path in videos:
            bench_video(path, _parse_ids(args.ids), args.frames, None)
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = args.keep or Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        path, truth = generate_clip(out_dir, args.frames)
        bench_video(path, set(range(24)) | {40, 41}, args.frames, truth)
    return 0


if __name__ == "__main__":
    sys.exit(main())
