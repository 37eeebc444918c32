"""The demo with self-calibrated intrinsics: calibrate every camera from a board clip, rerun the pipeline, compare.

Usage::

    .venv/bin/python bench/bench_selfcal.py [--campaign data/campaigns/demo] [--results data/results/demo]
        [--work /tmp/shakecam-selfcal] [--board charuco|checkerboard] [--clip-s 30] [--clip-fps 6]
        [--clip CAMERA=VIDEO ...] [--full]

Issue 22's Done-when: "displacement on the demo with self-calibrated intrinsics within 10 % of
the run with the true ones". Per camera of the campaign:

1. a calibration clip: ``--clip CAMERA=VIDEO`` (a board filmed with that camera; ``--board``
   and its sizes say which board), else rendered by the simulator
   (shakecam.simulate.calibration.render_clip) through the camera's true lens
   (truth/cameras.json of a simulated campaign: K, distortion) at the campaign video's size,
   with the camera's exposure time; the clip is the only thing the calibration sees;
2. ``shakecam.calibrate.calibrate_video`` on it (what `shakecam calibrate` runs), scored
   against truth/cameras.json where there is one (focal length %, principal point px).

Then up to three copies of the campaign under ``--work`` (campaign.yaml rewritten, videos,
reference and truth linked), each run from the sync step on with the same detections, copied
from ``--results``/stages/detect (detection reads no intrinsics):

- ``true``: the true intrinsics (truth/cameras.json; the reference the Done-when names),
- ``campaign``: campaign.yaml's own (the demo's: the true ones with the simulator's small
  calibration error),
- ``selfcal``: the calibrated ones, written by ``shakecam.calibrate.write_into_campaign``
  (what ``shakecam calibrate --campaign C --camera NAME`` does).

Steps run: sync, restore, measure, smooth, sysid, metrics (shakecam.steps.STEPS; no report: it
changes nothing measured). By default the restore ablation (restore.ablation) and
the virtual gaps (metrics.virtual_gaps) are off: they add minutes and change neither the
restored detections nor the displacement; ``--full`` keeps params.yaml as it is.

Printed: per camera the calibration's errors, RMS, coverage, views and wall time; per run the
base (level 0) and roof (top level) displacement RMSE against truth (metrics.json
truth.displacement_error: multi-view rows "all", x and 3-D, the level's tags pooled; and the
fused, smoothed rows), pose reprojection RMS, and the ratios to the ``true`` run; beside them
the same figures from ``--results``/metrics.json (the run the detections came from: the
``campaign`` rerun should repeat them). PASS when
every selfcal/true ratio is <= 1.10. Without truth/ (a lab campaign with ``--clip``) the
comparison is against the campaign's own intrinsics and the LVDT (metrics.json lvdt.rmse_mm).
``--work``/summary.json holds the figures.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam.calibrate import BoardSpec, calibrate_video, write_into_campaign  # noqa: E402
from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.io import read_json, write_json  # noqa: E402
from shakecam.params import load_params  # noqa: E402
from shakecam.steps import STEPS  # noqa: E402

#: the steps after detection that produce the displacement and its errors (the report only shows
#: them; sysid is there for metrics.json's modes, 2 s)
RUN_STEPS = ("sync", "restore", "measure", "smooth", "sysid", "metrics")
#: the Done-when: the self-calibrated run's displacement RMSE at most 10 % above the reference run's
MAX_RATIO = 1.10


def _board(args) -> BoardSpec:
    if args.board == "charuco":
        cols, rows = (int(v) for v in args.squares.lower().split("x"))
        return BoardSpec("charuco", cols, rows, args.square_mm or 30.0, args.marker_mm, args.dictionary)
    cols, rows = (int(v) for v in args.inner.lower().split("x"))
    return BoardSpec("checkerboard", cols, rows, args.square_mm or 25.0)


def _video_size(results: Path, campaign, cam: str) -> tuple[int, int]:
    """(width, height) of the camera's video: the detect step's video facts, else a probe."""
    facts = results / "stages" / "detect" / f"{cam}.json"
    if facts.is_file():
        info = read_json(facts)
        if "width" in info and "height" in info:
            return int(info["width"]), int(info["height"])
    from shakecam.video import probe_video

    info = probe_video(campaign.cameras[cam].video)
    return int(info.width), int(info.height)


def render_calibration_clip(cam: str, truth: dict, model: str, size: tuple[int, int], exposure_s: float,
                            board: BoardSpec, args, clips_dir: Path) -> tuple[Path, float]:
    """The simulator's calibration clip through camera ``cam``'s true lens (rendered unless the
    same clip is already there). Returns (video, wall seconds spent rendering)."""
    from shakecam.simulate.calibration import CalibrationClip, Lens, render_clip

    W, H = size
    lens = Lens.from_intrinsics(cam, truth["K"], truth["dist"], W, H, model)
    # The camera's own shutter where campaign.yaml gives one (less blur than the scenario's 1/120 s)
    exposure = exposure_s if exposure_s > 0 else 1.0 / 120.0
    clip = CalibrationClip(f"{cam}-{board.kind}", lens, board, W, H, Fraction(args.clip_fps).limit_denominator(1000),
                           float(args.clip_s), exposure)
    video = clips_dir / f"{clip.name}.mp4"
    key = {"K": np.asarray(truth["K"]).tolist(), "dist": list(lens.dist), "model": model, "size": [W, H],
           "fps": float(clip.fps), "duration_s": clip.duration_s, "exposure_s": exposure, "board": board.describe(),
           "seed": args.seed}
    stamp = video.with_suffix(".json")
    if video.is_file() and stamp.is_file() and read_json(stamp) == json.loads(json.dumps(key)):
        return video, 0.0
    t0 = time.perf_counter()
    render_clip(clip, video, seed=args.seed, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    write_json(key, stamp)
    return video, wall


def calibration_errors(result, truth: dict | None) -> dict:
    """The calibration's figures, and its errors against the true lens where it is known."""
    out = {"fx": result.fx, "fy": result.fy, "cx": result.cx, "cy": result.cy, "distortion": list(result.distortion),
           "rms_px": result.rms_px, "std": result.std, "coverage": result.coverage, "views": len(result.frames_used),
           "counts": result.counts, "warnings": list(result.warnings)}
    if truth is not None:
        K = np.asarray(truth["K"], float)
        out.update(fx_error_pct=100 * (result.fx / K[0, 0] - 1), fy_error_pct=100 * (result.fy / K[1, 1] - 1),
                   cx_error_px=result.cx - K[0, 2], cy_error_px=result.cy - K[1, 2],
                   true_distortion=[float(d) for d in truth["dist"]])
    return out


def _set_intrinsics(campaign_yaml: Path, cam: str, K, dist) -> None:
    """Replace cameras.<cam>.intrinsics' fx fy cx cy distortion in place (the rest kept)."""
    from ruamel.yaml import YAML
    from ruamel.yaml.comments import CommentedSeq

    ry = YAML()
    ry.width = 120
    doc = ry.load(campaign_yaml.read_text())
    intr = doc["cameras"][cam]["intrinsics"]
    K = np.asarray(K, float)
    for name, v in (("fx", K[0, 0]), ("fy", K[1, 1]), ("cx", K[0, 2]), ("cy", K[1, 2])):
        intr[name] = float(v)
    seq = CommentedSeq([float(d) for d in dist])
    seq.fa.set_flow_style()
    intr["distortion"] = seq
    with campaign_yaml.open("w") as f:
        ry.dump(doc, f)


def campaign_copy(src: Path, dst: Path) -> Path:
    """campaign.yaml copied, everything else beside it linked (the videos are hundreds of MB)."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for entry in src.iterdir():
        if entry.name == "campaign.yaml":
            shutil.copy2(entry, dst / entry.name)
            os.chmod(dst / entry.name, 0o644)
        else:
            (dst / entry.name).symlink_to(entry.resolve())
    return dst


def run_pipeline(campaign_dir: Path, detect_dir: Path, results: Path, params: dict) -> dict:
    """The steps after detection on ``campaign_dir``, from the given detections. Returns wall s per step."""
    if results.exists():
        shutil.rmtree(results)
    shutil.copytree(detect_dir, results / "stages" / "detect")
    walls = {}
    for name in RUN_STEPS:
        fn = STEPS[name].load()
        t0 = time.perf_counter()
        if name == "metrics":
            fn(str(campaign_dir), str(results), params, True)
        else:
            fn(str(campaign_dir), str(results), params)
        walls[name] = time.perf_counter() - t0
        print(f"  {name}: {walls[name]:.0f} s", flush=True)
    return walls


def _pooled(recs: list[dict], key: str) -> float:
    vals = [r[key] for r in recs if r.get(key) is not None]
    return float(np.sqrt(np.mean(np.square(vals)))) if vals else float("nan")


def displacement_figures(metrics: dict, campaign) -> dict:
    """Base (level 0) and roof (top level) RMSE vs truth, mm: multi-view rows and fused rows, the
    level's tags pooled as metrics.json's truth.base_multiview pools the base tags; LVDT RMSE."""
    levels = {str(t): tag.level for t, tag in campaign.tracked_tags.items()}
    out = {"pose_rms_px": {c: p["reprojection_rms_px"] for c, p in metrics.get("poses", {}).items()}}
    lvdt = metrics.get("lvdt") or {}
    if "rmse_mm" in lvdt:
        out["base_vs_lvdt_rmse_mm"] = lvdt["rmse_mm"]
    modal = ((metrics.get("truth") or {}).get("modal") or {}).get("ssi") or {}
    if modal.get("frequency_error_pct"):
        out["ssi_frequency_error_pct"] = modal["frequency_error_pct"]
    errs = (metrics.get("truth") or {}).get("displacement_error")
    if not errs or not levels:
        return out
    for part, lv in (("base", 0), ("roof", max(levels.values()))):
        ids = [t for t, lvl in levels.items() if lvl == lv]
        for view, label in (("all", "multiview"), ("fused:smoothed", "fused")):
            recs = [errs[view][t] for t in ids if t in errs.get(view, {})]
            if recs:
                out[f"{part}_{label}_x_mm"] = _pooled(recs, "rmse_x_mm")
                out[f"{part}_{label}_3d_mm"] = _pooled(recs, "rmse_3d_mm")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", type=Path, default=REPO / "data" / "campaigns" / "demo")
    ap.add_argument("--results", type=Path, default=None, help="results folder with stages/detect (default: "
                    "../../results/NAME of --campaign's data/campaigns/NAME)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/shakecam-selfcal"))
    ap.add_argument("--params", type=Path, default=REPO / "params.yaml")
    ap.add_argument("--full", action="store_true", help="keep params.yaml's restore ablation and virtual gaps")
    ap.add_argument("--runs", default="true,campaign,selfcal", help="comma-separated: true, campaign, selfcal")
    ap.add_argument("--clip", action="append", default=[], metavar="CAMERA=VIDEO",
                    help="a calibration clip filmed with CAMERA (repeatable); cameras without one get a rendered clip")
    ap.add_argument("--board", default="charuco", choices=("charuco", "checkerboard"))
    ap.add_argument("--squares", default="7x5", help="ChArUco squares COLSxROWS")
    ap.add_argument("--inner", default="9x6", help="checkerboard inner corners COLSxROWS")
    ap.add_argument("--square-mm", type=float, default=None, help="default 30 (charuco) / 25 (checkerboard)")
    ap.add_argument("--marker-mm", type=float, default=22.0)
    ap.add_argument("--dictionary", default="DICT_5X5_100")
    ap.add_argument("--clip-s", type=float, default=30.0, help="rendered clip length, s")
    ap.add_argument("--clip-fps", type=float, default=6.0, help="rendered clip frame rate")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rendered clips (hand path, noise)")
    ap.add_argument("--max-views", type=int, default=40)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    campaign_dir = args.campaign.resolve()
    # data/campaigns/NAME's results are data/results/NAME (the repository's layout)
    results_src = (args.results or campaign_dir.parents[1] / "results" / campaign_dir.name).resolve()
    detect_dir = results_src / "stages" / "detect"
    if not detect_dir.is_dir():
        print(f"{detect_dir}: not found (run the pipeline's detect step on {campaign_dir} first)", file=sys.stderr)
        return 2
    campaign = load_campaign(campaign_dir)
    truth_file = campaign.truth_dir / "cameras.json" if campaign.truth_dir is not None else None
    truth = read_json(truth_file) if truth_file is not None and truth_file.is_file() else {}
    given = dict(kv.split("=", 1) for kv in args.clip)
    unknown = set(given) - set(campaign.cameras)
    if unknown:
        ap.error(f"--clip: no camera {sorted(unknown)} in {campaign_dir} (known: {sorted(campaign.cameras)})")
    runs = [r for r in args.runs.split(",") if r]
    if "true" in runs and not all(c in truth for c in campaign.cameras):
        print("no truth/cameras.json for every camera: no `true` run; comparing with the campaign's intrinsics")
        runs = [r for r in runs if r != "true"]
    reference_run = "true" if "true" in runs else "campaign"
    board = _board(args)
    work = args.work.resolve()
    (work / "clips").mkdir(parents=True, exist_ok=True)
    summary: dict = {"campaign": str(campaign_dir), "board": board.describe(), "clip_s": args.clip_s,
                     "clip_fps": args.clip_fps, "seed": args.seed, "calibration": {}, "runs": {}}

    # 1. calibrate every camera from its clip
    calibrated = {}
    print(f"calibration ({board.kind}), clips {args.clip_s:g} s at {args.clip_fps:g} fps unless given")
    for cam, cfg in campaign.cameras.items():
        model = cfg.distortion_model
        render_s = 0.0
        if cam in given:
            video = Path(given[cam])
        elif cam in truth:
            size = _video_size(results_src, campaign, cam)
            video, render_s = render_calibration_clip(cam, truth[cam], model, size, cfg.exposure_s, board, args,
                                                      work / "clips")
        else:
            print(f"{cam}: no --clip and no true lens to render one with", file=sys.stderr)
            return 2
        t0 = time.perf_counter()
        result = calibrate_video(video, board, model, max_views=args.max_views, progress=not args.no_progress)
        calib_s = time.perf_counter() - t0
        calibrated[cam] = (result, video)
        rec = calibration_errors(result, truth.get(cam))
        rec.update(video=str(video), render_s=render_s, calibrate_s=calib_s)
        summary["calibration"][cam] = rec
        line = (f"{cam}: {result.image_size[0]}x{result.image_size[1]} {model}, RMS {result.rms_px:.3f} px, "
                f"coverage {result.coverage:.2f}, {len(result.frames_used)} views, render {render_s:.0f} s, "
                f"calibrate {calib_s:.0f} s")
        if "fx_error_pct" in rec:
            line += (f"\n   fx {rec['fx_error_pct']:+.3f} % fy {rec['fy_error_pct']:+.3f} % (std fx "
                     f"{result.std['fx']:.2f} px)  cx {rec['cx_error_px']:+.2f} px cy {rec['cy_error_px']:+.2f} px "
                     f"(std cx {result.std['cx']:.2f})\n   distortion {np.round(result.distortion, 4).tolist()} "
                     f"truth {np.round(rec['true_distortion'], 4).tolist()}")
        print(line, flush=True)
        c_err = campaign.cameras[cam]
        if cam in truth:
            K = np.asarray(truth[cam]["K"], float)
            summary["calibration"][cam]["campaign_yaml_error"] = {
                "fx_error_pct": 100 * (c_err.K[0, 0] / K[0, 0] - 1), "fy_error_pct": 100 * (c_err.K[1, 1] / K[1, 1] - 1),
                "cx_error_px": c_err.K[0, 2] - K[0, 2], "cy_error_px": c_err.K[1, 2] - K[1, 2]}

    # 2. the pipeline from sync on, once per set of intrinsics, from the same detections
    params = load_params(args.params)
    if not args.full:
        params = {**params, "restore": {**params["restore"], "ablation": False},
                  "metrics": {**params["metrics"], "virtual_gaps": False}}
    for run in runs:
        cdir = campaign_copy(campaign_dir, work / "campaigns" / run)
        if run == "true":
            for cam in campaign.cameras:
                _set_intrinsics(cdir / "campaign.yaml", cam, truth[cam]["K"], truth[cam]["dist"])
        elif run == "selfcal":
            for cam, (result, video) in calibrated.items():
                write_into_campaign(result, cdir, cam, Path(video).name)
        print(f"run {run}: {cdir}", flush=True)
        t0 = time.perf_counter()
        walls = run_pipeline(cdir, detect_dir, work / "results" / run, params)
        metrics = read_json(work / "results" / run / "metrics.json")
        summary["runs"][run] = {"wall_s": walls, "total_s": time.perf_counter() - t0,
                                **displacement_figures(metrics, load_campaign(cdir))}

    # 3. the comparison
    if not runs:  # --runs "": the calibration alone
        write_json(summary, work / "summary.json")
        return 0
    figs = [k for k in summary["runs"][runs[0]] if k.endswith("_mm")]
    ref = summary["runs"].get(reference_run, {})
    print(f"\ndisplacement RMSE, mm (ratio to the `{reference_run}` run)")
    recorded_file = results_src / "metrics.json"
    recorded = displacement_figures(read_json(recorded_file), campaign) if recorded_file.is_file() else {}
    summary["recorded"] = recorded
    print(f"{'':24s}" + "".join(f"{r:>20s}" for r in runs) + f"{'recorded':>12s}")
    ok = True
    for k in figs:
        cells = []
        for r in runs:
            v = summary["runs"][r].get(k, float("nan"))
            ratio = v / ref[k] if ref.get(k) else float("nan")
            cells.append(f"{v:9.4f} ({ratio:5.3f})" if r != reference_run else f"{v:9.4f}        ")
            if r == "selfcal" and not ratio <= MAX_RATIO:
                ok = False
        print(f"{k:24s}" + "".join(f"{c:>20s}" for c in cells) + f"{recorded.get(k, float('nan')):12.4f}")
    for r in runs:
        p = summary["runs"][r]["pose_rms_px"]
        f = summary["runs"][r].get("ssi_frequency_error_pct")
        print(f"pose rms px {r:12s}" + " ".join(f"{c} {v:.3f}" for c, v in p.items())
              + (f"   SSI frequency errors {' / '.join(f'{e:+.3f}' for e in f)} %" if f else "")
              + f"   wall {summary['runs'][r]['total_s']:.0f} s")
    verdict = None
    if "selfcal" in runs and reference_run != "selfcal":
        verdict = "PASS" if ok else "FAIL"
        print(f"self-calibrated within {100 * (MAX_RATIO - 1):.0f} % of `{reference_run}` on every figure: {verdict}")
    summary["reference_run"], summary["verdict"] = reference_run, verdict
    write_json(summary, work / "summary.json")
    print(f"figures: {work / 'summary.json'}")
    return 0 if verdict != "FAIL" else 1


if __name__ == "__main__":
    raise SystemExit(main())
