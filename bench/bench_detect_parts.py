"""Where detect_video's time goes, per frame: decoding, pupil-apriltags, the template fit, the rest.

Usage::

    .venv/bin/python bench/bench_detect_parts.py [VIDEO] [--frames 300] [--ids 0-7,10-26] [--repeats 3]

Runs ``detect_video``'s default on the video's first frames with decoding in the caller's
thread (not ``decoded_ahead``'s background thread), so that the parts add up to the total,
and times each part with ``time.perf_counter`` around its calls (a profiler's per-call
overhead would inflate the many small Python calls of the tracker): decoding to gray
(``iter_gray_frames``), the pupil-apriltags detector (every full scan, crop and retry), the
template fit (``refine_corners``) and the rest (tracker, crops, checks: the total minus the
others). Per round, ms per frame; the medians over ``repeats`` rounds at the end. Without
VIDEO: data/campaigns/demo/videos/cam1.mp4.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

import shakecam.detect as detect  # noqa: E402
from bench_detect import _parse_ids  # noqa: E402

#: the detector's method detect_frame calls (pupil-apriltags' own ``detect`` before issue 25's buffer reuse)
_DETECT_CALL = "detect_raw" if hasattr(detect._PersistentDetector, "detect_raw") else "detect"

PARTS = ("decode", "pupil-apriltags", "template fit", "rest (tracker, crops, checks)")


def _timed(fn, acc: list[float]):
    """``fn`` with its wall time added to ``acc[0]`` at every call."""
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.perf_counter() - t0
    return wrapper


def one_round(path: Path, ids: set[int], stop: int) -> dict[str, float]:
    """Seconds per part for one sequential detect_video run over frames 0..stop-1."""
    acc = {p: [0.0] for p in PARTS}
    saved = (detect.decoded_ahead, detect.iter_gray_frames, detect.refine_corners,
             getattr(detect._PersistentDetector, _DETECT_CALL))

    def frames(p, start=0, stop_frame=None):
        it = saved[1](p, start, stop_frame)
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                acc["decode"][0] += time.perf_counter() - t0
                return
            acc["decode"][0] += time.perf_counter() - t0
            yield item

    detect.decoded_ahead = lambda it, depth=0: it  # decode in this thread: parts add up
    detect.iter_gray_frames = frames
    detect.refine_corners = _timed(saved[2], acc["template fit"])
    setattr(detect._PersistentDetector, _DETECT_CALL, _timed(saved[3], acc["pupil-apriltags"]))
    try:
        t0 = time.perf_counter()
        detect.detect_video(path, ids, detect.DetectorConfig(), progress=False, stop_frame=stop)
        total = time.perf_counter() - t0
    finally:
        detect.decoded_ahead, detect.iter_gray_frames, detect.refine_corners = saved[:3]
        setattr(detect._PersistentDetector, _DETECT_CALL, saved[3])
    out = {p: a[0] for p, a in acc.items()}
    out[PARTS[-1]] = total - sum(out[p] for p in PARTS[:-1])
    out["total"] = total
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("video", nargs="?", type=Path, default=REPO / "data/campaigns/demo/videos/cam1.mp4")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--ids", default="0-7,10-26", help="expected tag ids (default: the demo campaign's 25)")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    ids = _parse_ids(a.ids)
    rounds = []
    for r in range(a.repeats):
        res = one_round(a.video, ids, a.frames)
        rounds.append(res)
        print(f"round {r + 1}: " + ", ".join(f"{k} {1e3 * v / a.frames:.1f}" for k, v in res.items()) + " ms/frame")
    print(f"\nmedian of {a.repeats} rounds, ms per frame ({a.video.name}, frames 0-{a.frames - 1}, decoding not in a thread):")
    for k in (*PARTS, "total"):
        v = float(np.median([r[k] for r in rounds])) / a.frames * 1e3
        print(f"  {k:32s} {v:6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
