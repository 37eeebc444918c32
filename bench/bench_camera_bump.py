"""A camera knocked during the test (docs/measurement.md, "A camera that moves").

Simulates the ``bump`` scenario (cam2 turned by 2 px and 0.1 deg at 4.0 s, during 6 s of random table
motion) and runs the whole pipeline on it twice: as shipped (the sync step watches each camera's pose
over the record and re-poses a moved one) and with ``sync.camera_motion: false`` (the rest pose
throughout). Prints when and how far the move was found against the truth, and the roof's x RMSE
against truth in matched windows before and after the move (1.5-4.0 s and 4.0-6.5 s, the table's
motion stationary), per view. ``--twin`` also simulates the same campaign without the knock (cam1's
video is the same, cam2's up to the knock) and runs it: the same windows without a move.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_camera_bump.py --work /tmp/bump-bench [--twin] [--reuse]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: the windows compared (reference clock, s): the motion's first stationary stretch up to the knock,
#: and as long after it
BEFORE_S = (1.5, 4.0)
AFTER_S = (4.0, 6.5)
ROOF_TAGS = (0, 1)
VIEWS = ("cam1", "cam2", "all", "fused:smoothed")


def _simulate(name: str, out: Path, reuse: bool) -> Path:
    from shakecam.simulate import simulate_campaign
    from shakecam.simulate.scenarios import SCENARIOS, bump

    if reuse and (out / "campaign.yaml").is_file():
        return out
    workers = None
    if name == "bump-twin":  # the bump scenario without the knock (rendered in this process: workers=1)
        def twin(seed: int = 0):
            sc = bump(seed)
            # the name the render workers rebuild the world from
            sc.name, sc.campaign_name = "bump-twin", sc.campaign_name.replace("bump", "bump-twin")
            for cam in sc.cameras:
                cam.bump_time_s = None
            return sc

        SCENARIOS["bump-twin"] = twin
        workers = 1
    simulate_campaign(name, out, seed=0, progress=False, workers=workers)
    return out


def _run(campaign: Path, out: Path, params: Path | None, reuse: bool) -> float:
    if reuse and (out / "metrics.json").is_file():
        return float("nan")
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "flows.cli", "run", str(campaign), "--out", str(out), "--evaluate", "--no-progress"]
    if params is not None:
        cmd += ["--params", str(params)]
    subprocess.run(cmd, cwd=REPO, check=True, capture_output=True)
    return time.perf_counter() - t0


def window_rmse(disp: pd.DataFrame, truth: dict, window: tuple[float, float]) -> dict:
    """{view: {tag: x RMSE (mm)}} of the roof tags' rows in ``window`` against truth."""
    from shakecam.evaluate import displacement_errors

    t = disp["time_s"].to_numpy()
    errs = displacement_errors(disp[(t >= window[0]) & (t < window[1])], truth)
    return {v: {int(k): errs[v][str(k)]["rmse_x_mm"] for k in ROOF_TAGS if str(k) in errs.get(v, {})}
            for v in VIEWS if v in errs}


def figures(campaign: Path, results: Path) -> dict:
    from shakecam.evaluate import load_truth_motion
    from shakecam.io import read_json

    truth = load_truth_motion(campaign / "truth")
    disp = pd.read_parquet(results / "displacement.parquet")
    m = read_json(results / "metrics.json")
    return {"before": window_rmse(disp, truth, BEFORE_S), "after": window_rmse(disp, truth, AFTER_S),
            "camera_motion": m.get("truth", {}).get("camera_motion", {}),
            "sync_error": m.get("truth", {}).get("sync_error", {}),
            "warnings": [w for w in m.get("warnings", []) if "moved" in w]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/shakecam-bump-bench"))
    ap.add_argument("--twin", action="store_true", help="also the same campaign without the knock")
    ap.add_argument("--reuse", action="store_true", help="keep campaigns and results already in --work")
    a = ap.parse_args()
    a.work.mkdir(parents=True, exist_ok=True)
    camp = _simulate("bump", a.work / "bump", a.reuse)
    off = a.work / "params-off.yaml"
    doc = yaml.safe_load((REPO / "params.yaml").read_text())
    doc.setdefault("sync", {})["camera_motion"] = False
    off.write_text(yaml.safe_dump(doc, sort_keys=False))
    runs = {"re-posed": (camp, a.work / "res-on", None), "rest pose throughout": (camp, a.work / "res-off", off)}
    if a.twin:
        runs["no knock (twin)"] = (_simulate("bump-twin", a.work / "bump-twin", a.reuse), a.work / "res-twin", None)
    out = {}
    for label, (c, res, params) in runs.items():
        wall = _run(c, res, params, a.reuse)
        out[label] = figures(c, res)
        out[label]["wall_s"] = wall
    for label, f in out.items():
        print(f"\n== {label} (pipeline {f['wall_s']:.0f} s)")
        for cam, e in f["camera_motion"].items():
            if e.get("found"):
                print(f"  {cam}: found at {e['time_s']:.4f} s (true {e['true_time_s']:.4f} s, error "
                      f"{1e3 * e['time_error_s']:+.1f} ms, first frame {e['frame_error']:+d}); shift "
                      f"{np.round(e['shift_px'], 3).tolist()} px (true {e['true_shift_px']}, error "
                      f"{e['shift_error_px']:.3f} px); roll {e['roll_deg']:.4f} deg (true {e['true_roll_deg']}, "
                      f"error {e['roll_error_deg']:+.4f})")
            else:
                print(f"  {cam}: {e}")
        for cam, e in f["sync_error"].items():
            print(f"  sync {cam}: offset error {e['offset_error_ms']:+.3f} ms, drift error {e['drift_error_ppm']:+.2f} ppm")
        print(f"  roof x RMSE (mm), {BEFORE_S} -> {AFTER_S}:")
        for v in VIEWS:
            b, af = f["before"].get(v, {}), f["after"].get(v, {})
            print(f"    {v:16s} " + "   ".join(f"tag {t}: {b.get(t, np.nan):.4f} -> {af.get(t, np.nan):.4f} "
                                                f"({af.get(t, np.nan) / b.get(t, np.nan) - 1:+.0%})" for t in ROOF_TAGS))
    (a.work / "figures.json").write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
