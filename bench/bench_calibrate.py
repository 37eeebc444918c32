"""Benchmark shakecam.calibrate on simulated calibration clips: errors vs the true lens, per clip.

Usage::

    .venv/bin/python bench/bench_calibrate.py [--preset bench|test] [--clips-dir DIR] [--seed 0] [--max-views 40]

Renders the preset's clips (shakecam.simulate.calibration; "bench": 1280x720, 20 s
at 6 fps, several minutes on 2 cores) into ``--clips-dir`` unless they are already
there, calibrates each with the lens's model and prints, per clip: focal length
and principal point errors against truth/cameras.json, RMS reprojection error,
the standard deviations OpenCV reports, board coverage, views and wall time.
Done-when of issue 22: |fx|, |fy| error <= 0.3 %, |cx|, |cy| error <= 2 px, RMS <= 0.3 px.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from shakecam.calibrate import calibrate_video
from shakecam.simulate.calibration import calibration_clips, simulate_calibration


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="bench", choices=("bench", "test"))
    ap.add_argument("--clips-dir", type=Path, default=None, help="where the clips are (rendered if missing)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-views", type=int, default=40)
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = args.clips_dir or Path(f"/tmp/shakecam-calibration-{args.preset}-s{args.seed}")
    clips = calibration_clips(args.preset)
    missing = [c.name for c in clips if not (out / "videos" / f"{c.name}.mp4").is_file()]
    if missing or not (out / "truth" / "cameras.json").is_file():
        t0 = time.perf_counter()
        simulate_calibration(out, seed=args.seed, preset=args.preset, clips=missing, progress=False)
        print(f"rendered {len(missing)} clips into {out} in {time.perf_counter() - t0:.0f} s")
    truth = json.loads((out / "truth" / "cameras.json").read_text())
    print(f"preset {args.preset}, seed {args.seed}, max views {args.max_views}")
    print(f"{'clip':24s} {'size':>9s} {'model':>7s} {'fx %':>7s} {'fy %':>7s} {'cx px':>6s} {'cy px':>6s} "
          f"{'RMS px':>6s} {'std fx':>6s} {'std cx':>6s} {'cover':>5s} {'views':>5s} {'wall s':>6s}")
    worst = {"f": 0.0, "c": 0.0, "rms": 0.0}
    for c in clips:
        t = truth[c.name]
        K = np.array(t["K"])
        t0 = time.perf_counter()
        r = calibrate_video(out / "videos" / f"{c.name}.mp4", c.board, t["model"], max_views=args.max_views)
        wall = time.perf_counter() - t0
        efx, efy = 100 * (r.fx / K[0, 0] - 1), 100 * (r.fy / K[1, 1] - 1)
        ecx, ecy = r.cx - K[0, 2], r.cy - K[1, 2]
        worst["f"] = max(worst["f"], abs(efx), abs(efy))
        worst["c"] = max(worst["c"], abs(ecx), abs(ecy))
        worst["rms"] = max(worst["rms"], r.rms_px)
        print(f"{c.name:24s} {c.width_px:4d}x{c.height_px:<4d} {r.model:>7s} {efx:+7.3f} {efy:+7.3f} {ecx:+6.2f} {ecy:+6.2f} "
              f"{r.rms_px:6.3f} {r.std['fx']:6.3f} {r.std['cx']:6.3f} {r.coverage:5.2f} {len(r.frames_used):5d} {wall:6.1f}")
        print(f"{'':24s} distortion {np.round(r.distortion, 4).tolist()}  truth {np.round(t['dist'], 4).tolist()}")
    ok = worst["f"] <= 0.3 and worst["c"] <= 2.0 and worst["rms"] <= 0.3
    print(f"worst: focal {worst['f']:.3f} % (<= 0.3), principal point {worst['c']:.2f} px (<= 2), "
          f"RMS {worst['rms']:.3f} px (<= 0.3): {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
