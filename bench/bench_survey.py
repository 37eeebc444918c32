"""Self-survey of the reference tags against the campaign's given coordinates (docs/survey.md).

Runs the whole pipeline on a synthetic campaign twice: as given, and with its reference tags'
coordinates (and its motion plane) removed, so that the sync step surveys them from the video.
Prints the surveyed centres against the given ones (the truth of a synthetic campaign), and
the base and roof displacement RMSE against truth/ of both runs.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_survey.py tests/data/tiny-independent --work /tmp/survey/bench
    PYTHONPATH=$PWD .venv/bin/python bench/bench_survey.py data/campaigns/demo --work /tmp/survey/demo \
        --detect-from data/results/demo
    (--reuse: keep results already in --work; --keep-plane: leave motion_plane in campaign.yaml;
    --detect-from RESULTS: reuse that results folder's detect stage for both runs)

Detection does not read the reference coordinates, so one detect stage serves both runs:
``--detect-from`` copies it and runs the steps after detection in this process, with the
restoration ablation and the virtual gaps left out (side experiments: they change neither the
survey nor the displacements compared here), which makes a 1080p campaign a few minutes' run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]


def _copy(src: Path, dst: Path, strip: bool, keep_plane: bool) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("videos"))
    (dst / "videos").mkdir()
    for v in (src / "videos").iterdir():
        (dst / "videos" / v.name).symlink_to(v.resolve())
    if strip:
        doc = yaml.safe_load((dst / "campaign.yaml").read_text())
        doc["reference_tags"] = sorted(int(k) for k in doc["reference_tags"])
        if not keep_plane:
            doc.pop("motion_plane", None)
        (dst / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return dst


def _bench_params(path: Path | None) -> dict:
    """The pipeline's parameters (the named params.yaml, else the repository's, as ``shakecam run``
    from the repository root), less the side experiments that do not touch the displacements."""
    from shakecam.params import load_params

    if path is None and (REPO / "params.yaml").is_file():
        path = REPO / "params.yaml"
    params = load_params(path)
    params["restore"] = {**params["restore"], "ablation": False}
    params["metrics"] = {**params["metrics"], "virtual_gaps": False}
    return params


def _run_after_detect(campaign: Path, out: Path, detect_from: Path, params: dict) -> None:
    """The detect stage copied from ``detect_from``, then every step after it, in this process."""
    from shakecam.layout import ResultsLayout, write_timing
    from shakecam.steps import MERGE_STEPS, STEPS

    layout = ResultsLayout(out)
    dst = layout.detect_dir
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(ResultsLayout(detect_from).detect_dir, dst)
    for name in MERGE_STEPS:
        t0 = time.perf_counter()
        STEPS[name].load()(campaign, out, params)
        write_timing(layout, name, time.perf_counter() - t0)  # as the Prefect tasks do (tasks/steps.py)
    STEPS["metrics"].load()(campaign, out, params, with_truth=True)


def _run(campaign: Path, out: Path, reuse: bool, detect_from: Path | None = None, params: dict | None = None) -> float:
    if reuse and (out / "metrics.json").is_file():
        return float("nan")
    t0 = time.perf_counter()
    if detect_from is not None:
        _run_after_detect(campaign, out, detect_from, params)
        return time.perf_counter() - t0
    subprocess.run([sys.executable, "-m", "flows.cli", "run", str(campaign), "--out", str(out), "--evaluate",
                    "--no-progress"], cwd=REPO, check=True, capture_output=True)
    return time.perf_counter() - t0


def _align(A: np.ndarray, B: np.ndarray, scale: bool) -> np.ndarray:
    """A mapped onto B by the best rigid (or similarity) transform (Umeyama)."""
    ca, cb = A.mean(0), B.mean(0)
    U, S, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    s = float(np.sum(S * np.diag(D)) / np.sum((A - ca) ** 2)) if scale else 1.0
    return s * (A - ca) @ R.T + cb


def _rotation(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The best rotation of (centred) A onto (centred) B."""
    U, _, Vt = np.linalg.svd((A - A.mean(0)).T @ (B - B.mean(0)))
    return (U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T


def _rms(E: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(E ** 2, axis=1))))


def _level_rmse(metrics: dict, tags: list[int], view: str) -> float:
    err = metrics["truth"]["displacement_error"].get(view, {})
    vals = [err[str(t)]["rmse_x_mm"] for t in tags if str(t) in err]
    return float(np.sqrt(np.mean(np.square(vals)))) if vals else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("campaign", type=Path)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_survey"))
    ap.add_argument("--reuse", action="store_true")
    ap.add_argument("--keep-plane", action="store_true")
    ap.add_argument("--detect-from", type=Path, default=None,
                    help="results folder of this campaign whose detect stage both runs reuse")
    ap.add_argument("--params", type=Path, default=None, help="params.yaml (with --detect-from; default: the "
                    "repository's)")
    a = ap.parse_args()
    src = a.campaign.resolve()
    doc = yaml.safe_load((src / "campaign.yaml").read_text())
    given = _copy(src, a.work / "given", False, a.keep_plane)
    surveyed = _copy(src, a.work / "surveyed", True, a.keep_plane)
    detect_from = a.detect_from.resolve() if a.detect_from else None
    params = _bench_params(a.params) if detect_from else None
    wall = {"given": _run(given, a.work / "res_given", a.reuse, detect_from, params),
            "surveyed": _run(surveyed, a.work / "res_surveyed", a.reuse, detect_from, params)}

    poses = json.loads((a.work / "res_surveyed" / "poses.json").read_text())
    survey = next(iter(poses.values()))["survey"]
    ids = sorted(int(k) for k in survey["reference_tags_mm"])
    A = np.array([survey["reference_tags_mm"][str(i)] for i in ids])
    B = np.array([doc["reference_tags"][str(i)] if str(i) in doc["reference_tags"] else doc["reference_tags"][i]
                  for i in ids], float)
    std = np.array([survey["reference_tags_std_mm"][str(i)] for i in ids])
    print(f"campaign {src.name}: {len(ids)} reference tags, survey residual {survey['residual_rms_px']:.3f} px rms "
          f"over {survey['n_corners']} corners; warnings: {survey['warnings'] or 'none'}")
    print(f"  x: {survey['frame']['x']}; motion {survey['frame']['motion']}")
    corners = survey["frame"].get("corners", {})
    print(f"  rest corners: PSF {corners.get('psf_px')} px, template margin {corners.get('template_margin_cells')} cell")
    lenses = survey["frame"].get("lenses")
    if lenses:
        print(f"  lenses adjusted: used {lenses['used']}, tags left out predicted {lenses['cross_validation']}")
    print("surveyed centres vs the given coordinates (rms over tags, mm):")
    print(f"  in the survey's own frame (given ones centred): {_rms(A - (B - B.mean(0))):.3f}")
    print(f"  after the best rigid transform:                 {_rms(_align(A, B, False) - B):.3f}")
    print(f"  after the best similarity (shape only):          {_rms(_align(A, B, True) - B):.3f}")
    scale = float(np.sqrt(np.sum((B - B.mean(0)) ** 2) / np.sum((A - A.mean(0)) ** 2)))
    print(f"  scale given/surveyed: {scale:.5f} ({(1 / scale - 1) * 100:+.2f} % surveyed)")
    R = _rotation(A, B)
    print(f"  frame rotation vs the given (best rigid): {np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))):.3f} deg")
    scene = src / "truth" / "scene.json"
    if scene.is_file():
        truth = json.loads(scene.read_text())["tags"]
        trk = sorted(int(k) for k in survey["tracked_tags_rest_mm"] if k in truth)
        if trk:
            P = np.array([survey["tracked_tags_rest_mm"][str(i)] for i in trk])
            Q = np.array([truth[str(i)]["centre_mm"] for i in trk]) - B.mean(0)
            E = P - Q
            print(f"  tracked tags at rest vs truth, own frame (mm): rms {_rms(E):.3f}; per axis "
                  f"{np.round(np.sqrt(np.mean(E ** 2, axis=0)), 3).tolist()}; worst tag "
                  f"{trk[int(np.argmax(np.linalg.norm(E, axis=1)))]} {np.round(E[np.argmax(np.linalg.norm(E, axis=1))], 3).tolist()}")
    print(f"  stated std (median per axis, mm): {np.round(np.median(std, axis=0), 3).tolist()}")
    if "motion_plane" in survey:
        print(f"  motion plane estimated: {survey['motion_plane']}; given: {doc.get('motion_plane')}")

    levels = {int(k): v["level"] for k, v in doc["tracked_tags"].items()}
    base = [t for t, lv in levels.items() if lv == 0]
    roof = [t for t, lv in levels.items() if lv == max(levels.values())]
    m = {k: json.loads((a.work / f"res_{k}" / "metrics.json").read_text()) for k in ("given", "surveyed")}
    print("displacement x RMSE vs truth (mm; rms over the level's tags):")
    print(f"  {'view':<16} {'level':<6} {'given':>8} {'surveyed':>9} {'ratio':>7}")
    for view in ("all", "fused:smoothed"):
        for name, tags in (("base", base), ("roof", roof)):
            g, s = _level_rmse(m["given"], tags, view), _level_rmse(m["surveyed"], tags, view)
            print(f"  {view:<16} {name:<6} {g:8.4f} {s:9.4f} {s / g:7.2f}")
    sync_s = {k: json.loads(p.read_text())["wall_s"] if (p := a.work / f"res_{k}" / "stages" / "timing" / "sync.json").is_file()
              else float("nan") for k in ("given", "surveyed")}
    print(f"wall: {wall} s; the sync step (the survey in it): {sync_s} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
