"""Comparison of results with a synthetic campaign's truth/ (only this module reads truth/)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from .io import read_json, read_parquet
from .layout import ResultsLayout

log = logging.getLogger(__name__)

__all__ = ["sync_errors", "displacement_errors", "load_truth_motion", "true_image_positions",
           "restoration_identity_check", "camera_motion_errors"]


def sync_errors(sync: dict, truth_sync: dict) -> dict:
    """Per camera: offset error (ms) and drift error (ppm) against truth/sync.json."""
    out = {}
    for cam, s in sync.items():
        if cam not in truth_sync:
            continue
        tr = truth_sync[cam]
        out[cam] = {"offset_error_ms": 1e3 * (s["offset_s"] - tr["offset_s"]),
                    "drift_error_ppm": s["drift_ppm"] - tr["drift_ppm"],
                    "offset_s": s["offset_s"], "truth_offset_s": tr["offset_s"],
                    "drift_ppm": s["drift_ppm"], "truth_drift_ppm": tr["drift_ppm"]}
    return out


def load_truth_motion(truth_dir: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """tag_id -> (time_s (N,), xyz_mm (N, 3)) from truth/motion.parquet."""
    df = read_parquet(Path(truth_dir) / "motion.parquet")
    out = {}
    for tid, g in df.groupby("tag_id"):
        g = g.sort_values("time_s")
        out[int(tid)] = (g["time_s"].to_numpy(float), g[["x_mm", "y_mm", "z_mm"]].to_numpy(float))
    return out


def displacement_errors(disp: pd.DataFrame, truth: dict[int, tuple[np.ndarray, np.ndarray]],
                        n_reference_frames: int | None = None) -> dict:
    """RMSE per tag and view against truth (x = excitation axis, and 3-D), and coverage.

    Returns {view: {tag_id: {"rmse_x_mm", "rmse_3d_mm", "max_abs_x_mm", "n", "coverage"}}}.
    coverage = n / n_reference_frames for multi-view rows (which lie on the reference frames).
    """
    out: dict = {}
    for (view, source, tid), g in disp.groupby(["view", "source", "tag_id"], sort=True):
        if int(tid) not in truth:
            continue
        tt, xyz = truth[int(tid)]
        t = g["time_s"].to_numpy(float)
        inside = (t >= tt[0]) & (t <= tt[-1])
        if not inside.any():
            continue
        true = np.column_stack([np.interp(t[inside], tt, xyz[:, k]) for k in range(3)])
        meas = g[["x_mm", "y_mm", "z_mm"]].to_numpy(float)[inside]
        e = meas - true
        ok = np.all(np.isfinite(e), axis=1)
        e = e[ok]
        rec = {"rmse_x_mm": float(np.sqrt(np.mean(e[:, 0] ** 2))),
               "rmse_3d_mm": float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))),
               "max_abs_x_mm": float(np.max(np.abs(e[:, 0]))), "n": int(ok.sum())}
        if n_reference_frames and ("+" in view or view == "all"):
            rec["coverage"] = float(ok.sum() / n_reference_frames)
        key = view if source == "measured" else f"{view}:{source}"
        out.setdefault(key, {})[str(int(tid))] = rec
        if source == "measured" and "detection_source" in g.columns:
            # single views: the error of restored detections apart from the raw ones
            ds = g["detection_source"].to_numpy()[inside][ok]
            for src in sorted(set(ds) - {"raw"}):
                es = e[ds == src]
                if len(es) == 0:
                    continue
                out.setdefault(f"{view}:{src}", {})[str(int(tid))] = {
                    "rmse_x_mm": float(np.sqrt(np.mean(es[:, 0] ** 2))),
                    "max_abs_x_mm": float(np.max(np.abs(es[:, 0]))), "n": int(len(es))}
    return out


def true_image_positions(truth_dir: Path, camera: str, tag_ids, tau_s: np.ndarray,
                         motion: dict | None = None) -> dict[int, np.ndarray]:
    """The true image position of each tag's centre at the camera's own instants ``tau_s``.

    The tag's centre (truth/scene.json ``centre_mm`` + truth/motion.parquet displacement at
    the instant on the reference clock, from truth/sync.json's offset and drift) projected
    with the true camera (truth/cameras.json). ``motion``: :func:`load_truth_motion`'s result, if
    already loaded. Returns tag_id -> (n, 2) px.
    """
    from .geometry import CameraModel, project_points

    truth_dir = Path(truth_dir)
    scene = read_json(truth_dir / "scene.json")
    cam = read_json(truth_dir / "cameras.json")[camera]
    s = read_json(truth_dir / "sync.json")[camera]
    motion = load_truth_motion(truth_dir) if motion is None else motion
    model = CameraModel(cam["K"], cam["dist"], cam["R"], cam["t"])
    t = s["offset_s"] + np.asarray(tau_s, float) * (1.0 + s["drift_ppm"] * 1e-6)
    # a camera knocked during the record (scene.json's bump): its pose from the bump's first frame on
    bump = (scene.get("cameras", {}).get(camera) or {}).get("bump")
    after = (t >= bump["first_frame_time_s"]) if bump else np.zeros(len(t), bool)
    bumped = CameraModel(cam["K"], cam["dist"], bump["R"], bump["t"]) if bump else None
    out = {}
    for tid in tag_ids:
        tt, xyz = motion[int(tid)]
        X = np.asarray(scene["tags"][str(int(tid))]["centre_mm"], float)[None, :] + np.column_stack(
            [np.interp(t, tt, xyz[:, k]) for k in range(3)])
        uv = project_points(X, model)
        if after.any():
            uv[after] = project_points(X[after], bumped)
        out[int(tid)] = uv
    return out


def camera_motion_errors(poses: dict, scene: dict) -> dict:
    """Per camera, the moves found (poses.json's camera_motion) against the simulator's bump
    (truth/scene.json ``cameras.<name>.bump``): when (the found change's time minus the bump's), how
    far (shift px, roll deg), and any change found where the camera never moved."""
    out = {}
    for name, p in poses.items():
        true = (scene.get("cameras", {}).get(name) or {}).get("bump")
        found = (p.get("camera_motion") or {}).get("changes") or []
        if true is None and not found:
            continue
        rec: dict = {"moved": true is not None, "n_found": len(found)}
        if true is not None:
            rec.update(true_time_s=float(true["time_s"]), true_shift_px=[float(x) for x in true["shift_px"]],
                       true_roll_deg=float(true["roll_deg"]), found=bool(found))
            if found:
                c = min(found, key=lambda c: abs(c["time_s"] - true["time_s"]))
                rec.update(time_s=c["time_s"], time_error_s=float(c["time_s"] - true["time_s"]),
                           frame_error=int(c["first_frame_after"] - true["first_frame"]),
                           shift_px=c["shift_px"],
                           shift_error_px=float(np.hypot(*(np.asarray(c["shift_px"]) - np.asarray(true["shift_px"])))),
                           roll_deg=c["roll_deg"], roll_error_deg=float(c["roll_deg"] - true["roll_deg"]))
        out[name] = rec
    return out


def restoration_identity_check(ablation: pd.DataFrame, truth_dir: Path) -> dict:
    """Every validated restoration of the ablation (stages/restore/ablation.parquet) against
    the true image positions of the tags: is the nearest true tag the labelled one?

    The true centre of each tag (truth/scene.json ``centre_mm`` + truth/motion.parquet
    displacement at the restoration's instant, the true clock of its camera) is projected
    with the true camera (truth/cameras.json). A restoration is a **wrong id** when another
    tag's true centre is nearer than the labelled tag's, and **misplaced** when it lies
    more than 10 px from the labelled tag's.

    Returns
    -------
    dict
        method -> {"n", "wrong_id", "misplaced", "err_px_median", "err_px_p95", "err_px_max"}.
    """
    truth_dir = Path(truth_dir)
    scene = read_json(truth_dir / "scene.json")
    motion = load_truth_motion(truth_dir)
    ids = sorted({int(t) for t in scene["tags"]} & set(motion))
    ok = ablation[ablation["success"].astype(bool)]
    err = np.full(len(ok), np.nan)
    wrong = np.zeros(len(ok), bool)
    for cam, g in ok.groupby("camera"):
        uv_true = true_image_positions(truth_dir, str(cam), ids, g["tau_s"].to_numpy(float), motion)  # (n, 2) each
        uv = g[["u", "v"]].to_numpy(float)
        d_all = np.stack([np.hypot(*(uv - uv_true[tid]).T) for tid in ids], axis=1)  # (n, n_ids)
        lab = np.array([ids.index(int(t)) if int(t) in ids else -1 for t in g["tag_id"]])
        pos = ok.index.get_indexer(g.index)
        e = np.where(lab >= 0, d_all[np.arange(len(g)), np.maximum(lab, 0)], np.nan)
        err[pos] = e
        wrong[pos] = (lab < 0) | (np.argmin(d_all, axis=1) != lab)
    out = {}
    for m in dict.fromkeys(ablation["method"]):
        sel = (ok["method"] == m).to_numpy()
        e = err[sel]
        out[str(m)] = {"n": int(sel.sum()), "wrong_id": int(wrong[sel].sum()),
                       "misplaced": int(np.sum(e > 10.0)),
                       "err_px_median": float(np.nanmedian(e)) if sel.any() else None,
                       "err_px_p95": float(np.nanpercentile(e, 95)) if sel.any() else None,
                       "err_px_max": float(np.nanmax(e)) if sel.any() else None}
    return out


def evaluate_results(campaign, results_dir: Path, disp: pd.DataFrame, n_reference_frames: int) -> dict:
    """Everything truth/ lets us check: sync, displacement RMSE per tag and view, coverage."""
    truth_dir = campaign.truth_dir
    if truth_dir is None:
        return {}
    layout = ResultsLayout(results_dir)
    out: dict = {}
    if (truth_dir / "sync.json").is_file():
        out["sync_error"] = sync_errors(read_json(layout.sync), read_json(truth_dir / "sync.json"))
    truth = load_truth_motion(truth_dir)
    errs = displacement_errors(disp, truth, n_reference_frames)
    out["displacement_error"] = errs
    if (truth_dir / "scene.json").is_file() and layout.poses.is_file():
        moves = camera_motion_errors(read_json(layout.poses), read_json(truth_dir / "scene.json"))
        if moves:
            out["camera_motion"] = moves
    ablation = layout.ablation
    if ablation.is_file() and (truth_dir / "scene.json").is_file() and (truth_dir / "cameras.json").is_file():
        abl = read_parquet(ablation)
        if len(abl):
            out["restoration"] = restoration_identity_check(abl, truth_dir)
    # headline: base level, multi-view
    base_ids = [str(t) for t, tag in campaign.tracked_tags.items() if tag.level == 0]
    allv = errs.get("all", {})
    if base_ids and allv:
        recs = [allv[i] for i in base_ids if i in allv]
        if recs:
            out["base_multiview"] = {
                "rmse_x_mm": float(np.sqrt(np.mean([r["rmse_x_mm"] ** 2 for r in recs]))),
                "rmse_3d_mm": float(np.sqrt(np.mean([r["rmse_3d_mm"] ** 2 for r in recs]))),
                "coverage_min": float(min(r.get("coverage", 0.0) for r in recs)),
            }
    return out
