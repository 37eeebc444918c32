"""Where detect_video's time goes, per frame: decoding, pupil-apriltags, the template fit, the rest.

Usage::

    .venv/bin/python bench/bench_detect_parts.py [VIDEO] [--frames 300] [--ids 0-7,10-26] [--repeats 3]

Runs ``detect_video``'s default on the video's first frames with decoding in the caller's
thread (not ``decoded_ahead``'s background thread), so that the parts add up to the total,
and times each part around its calls (a profiler's per-call overhead would inflate the many
small Python calls of the tracker): decoding to gray (``iter_gray_frames``), the
pupil-apriltags detector (every full scan, crop and retry), the template fit
(``refine_corners``) and the rest (tracker, crops, checks: the total minus the others).
Per round, CPU time per frame (on a shared machine less sensitive to the load than wall
time, which is printed too): the main thread's (``time.thread_time``) for pupil-apriltags,
the fit and the rest, and for decoding the main thread's share plus all the other threads'
(FFmpeg decodes ahead in its own threads, whatever the main thread is doing); the medians over ``repeats`` rounds at the end. ``--compare TREE`` runs each
round also with the shakecam package of another checkout (e.g. a ``git worktree`` of the
commit before), interleaved, in a subprocess. Without VIDEO:
data/campaigns/demo/videos/cam1.mp4.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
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
    """``fn`` with this thread's CPU time and the wall time added to ``acc[0]``, ``acc[1]`` at every call."""
    def wrapper(*args, **kwargs):
        c0, t0 = time.thread_time(), time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[0] += time.thread_time() - c0
            acc[1] += time.perf_counter() - t0
    return wrapper


def one_round(path: Path, ids: set[int], stop: int) -> dict[str, float]:
    """CPU and wall seconds per part, ``{part: (cpu, wall)}``, for one sequential detect_video run over frames 0..stop-1."""
    acc = {p: [0.0, 0.0] for p in PARTS}
    saved = (detect.decoded_ahead, detect.iter_gray_frames, detect.refine_corners,
             getattr(detect._PersistentDetector, _DETECT_CALL))

    def frames(p, start=0, stop_frame=None):
        it = saved[1](p, start, stop_frame)
        timed_next = _timed(next, acc["decode"])
        while True:
            try:
                item = timed_next(it)
            except StopIteration:
                return
            yield item

    detect.decoded_ahead = lambda it, depth=0: it  # decode in this thread: parts add up
    detect.iter_gray_frames = frames
    detect.refine_corners = _timed(saved[2], acc["template fit"])
    setattr(detect._PersistentDetector, _DETECT_CALL, _timed(saved[3], acc["pupil-apriltags"]))
    try:
        p0, c0, t0 = time.process_time(), time.thread_time(), time.perf_counter()
        detect.detect_video(path, ids, detect.DetectorConfig(), progress=False, stop_frame=stop)
        process, main, wall = time.process_time() - p0, time.thread_time() - c0, time.perf_counter() - t0
    finally:
        detect.decoded_ahead, detect.iter_gray_frames, detect.refine_corners = saved[:3]
        setattr(detect._PersistentDetector, _DETECT_CALL, saved[3])
    out = {p: tuple(a) for p, a in acc.items()}
    out[PARTS[-1]] = (main - sum(out[p][0] for p in PARTS[:-1]), wall - sum(out[p][1] for p in PARTS[:-1]))
    out["decode"] = (out["decode"][0] + process - main, out["decode"][1])  # + the other threads' CPU
    out["total"] = (process, wall)
    return out


def _round_elsewhere(tree: Path, video: Path, ids: str, stop: int) -> dict[str, tuple[float, float]]:
    """:func:`one_round` with the shakecam package of checkout ``tree`` (a subprocess)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    out = subprocess.run([sys.executable, __file__, str(video), "--frames", str(stop), "--ids", ids, "--json"],
                         env=env, check=True, capture_output=True, text=True).stdout
    return {k: tuple(v) for k, v in json.loads(out.splitlines()[-1]).items()}


def _line(label: str, res: dict[str, tuple[float, float]], n: int) -> str:
    return (f"{label}: CPU " + ", ".join(f"{k} {1e3 * v[0] / n:.1f}" for k, v in res.items())
            + f" ms/frame (wall total {1e3 * res['total'][1] / n:.1f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("video", nargs="?", type=Path, default=REPO / "data/campaigns/demo/videos/cam1.mp4")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--ids", default="0-7,10-26", help="expected tag ids (default: the demo campaign's 25)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", type=Path, default=None, metavar="TREE",
                    help="also time the shakecam package of this checkout, interleaved round by round")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one round, for --compare
    a = ap.parse_args(argv)
    ids = _parse_ids(a.ids)
    if a.json:
        print(json.dumps(one_round(a.video, ids, a.frames)))
        return 0
    runs: dict[str, list] = {"this checkout": []}
    if a.compare is not None:
        runs[str(a.compare)] = []
    for r in range(a.repeats):
        for label, rounds in runs.items():
            res = (one_round(a.video, ids, a.frames) if label == "this checkout"
                   else _round_elsewhere(a.compare, a.video, a.ids, a.frames))
            rounds.append(res)
            print(_line(f"round {r + 1}, {label}", res, a.frames), flush=True)
    for label, rounds in runs.items():
        print(f"\n{label}: median of {a.repeats} rounds, ms per frame ({a.video.name}, frames 0-{a.frames - 1}, "
              f"decoding not in a thread), CPU / wall:")
        for k in (*PARTS, "total"):
            cpu, wall = (float(np.median([r[k][i] for r in rounds])) / a.frames * 1e3 for i in (0, 1))
            print(f"  {k:32s} {cpu:6.2f} / {wall:6.2f}")
    if a.compare is not None:
        print("\nratios this checkout / the other, median over rounds of the per-round ratio (CPU):")
        mine, other = runs["this checkout"], runs[str(a.compare)]
        for k in (*PARTS, "total"):
            print(f"  {k:32s} {np.median([m[k][0] / o[k][0] for m, o in zip(mine, other)]):5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
