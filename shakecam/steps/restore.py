"""The restore step (after sync): tags the raw detector missed, restored in the video."""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from .. import clocks
from ..blas import one_blas_thread
from ..camera_motion import camera_motions, steady_detections
from ..detect import DetectorConfig
from ..errors import CampaignError
from ..io import read_json, write_json, write_parquet
from ..layout import ResultsLayout, read_poses
from ..params import section_params
from ..restore import (ABLATION_COLUMNS, ABLATION_TIME_COLUMN, LEARNED_METHODS, METHODS, DeblurFn, OtherView,
                       RestoreStats, TrackModel, ablation_timing, find_missing, predict_missing, restore_video)
from .common import load_campaign_as_measured, read_timed_detections

log = logging.getLogger(__name__)


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def restore_step(campaign_dir, results_dir, params: dict, deblur_fn: DeblurFn | None = None,
                 cameras: Sequence[str] | None = None) -> list[Path]:
    """The pipeline's "restore" step (after sync): stages/restore/<camera>.parquet + summary.json
    (+ ablation.parquet with ``restore.ablation``).

    Reads the raw detections, sync.json and poses.json; predicts every raw miss inside
    a tracked tag's track from its own track and from the other cameras with a pose; restores it
    in the video; writes the validated restorations (columns :data:`RESTORED_COLUMNS`)
    and ``stages/restore/summary.json`` (per camera: missing, attempts, restored by
    source, failures and rejections by reason, ms per crop; per method its own tries,
    restorations, rejections and ms per crop / frame; per level of the tracked tags:
    missing and restored). With ``restore.ablation`` every method is also tried on every
    sample and ``stages/restore/ablation.parquet`` (:data:`ABLATION_COLUMNS`) records
    each outcome; the learned methods need ``restore.deblur_model`` (left out with a
    warning when it is missing and no listed method needs it).

    Parameters
    ----------
    campaign_dir, results_dir : path
    params : dict
        Merged pipeline parameters (sections "detect" and "restore").
    deblur_fn : callable, optional
        Learned deblurring used by methods "ldd" and "gdd" (default: loaded from
        ``restore.deblur_model`` when a listed method or the ablation needs it).
    cameras : sequence of str, optional
        Restrict to these cameras (default all).

    Returns
    -------
    list of Path
        The written files (one parquet per camera, [ablation.parquet,] summary.json).
    """
    paths = ResultsLayout(results_dir)
    campaign = load_campaign_as_measured(campaign_dir, paths)
    cfg = section_params(params, "restore")
    learned = [m for m in cfg.methods if m in LEARNED_METHODS]
    model = Path(cfg.deblur_model)
    if (learned or cfg.ablation) and deblur_fn is None and cfg.enabled:
        # the project's own learned deblurring model (shakecam/deblur, docs/deblur.md)
        if model.is_file():
            from ..deblur.train import load_deblur_fn

            deblur_fn = load_deblur_fn(model)
        elif learned:
            raise CampaignError(model, "restore.deblur_model", "deblurring model not found")
        else:
            log.warning("restore.ablation: %s not found: the learned methods (gdd, ldd) are left out", model)
    det_config = DetectorConfig.from_params(campaign.tag_family, section_params(params, "detect"))
    sync = read_json(paths.sync)
    poses = read_poses(paths) if paths.poses.is_file() else {}
    names = list(cameras) if cameras is not None else list(campaign.cameras)
    raws, infos = read_timed_detections(campaign, paths)  # readouts estimated by the sync step applied
    tag_ids = sorted(campaign.tracked_tags)
    level_of = {tid: t.level for tid, t in campaign.tracked_tags.items()}
    # a camera that moved (poses.json's segments): the other cameras predict from its detections read
    # in its rest pose, and its own misses are predicted through the pose of their frames
    moved = camera_motions(paths.poses, campaign.cameras)
    tracks = {}
    for name in campaign.cameras:
        d = raws[name][raws[name]["tag_id"].isin(tag_ids)]
        if moved[name] is not None and name in poses:
            d = steady_detections(d, moved[name], poses[name])
        tracks[name] = {int(t): TrackModel.from_detections(g, infos[name]["fps"]) for t, g in d.groupby("tag_id")}
    written: list[Path] = []
    summary: dict = {"config": asdict(cfg), "cameras": {}}  # params.yaml restore, as run
    if cfg.ablation:
        summary["ablation"] = {"methods": [m for m in METHODS if deblur_fn is not None or m not in LEARNED_METHODS],
                               "deblur_model": str(model) if deblur_fn is not None else None}
    ablation_parts = []
    times: dict = {"cameras": {}}  # paths.restore_times: apart from the cached outputs
    for name in names:
        cam = campaign.cameras[name]
        info = infos[name]
        raw = raws[name]
        s = sync.get(name, {"offset_s": 0.0, "drift_ppm": 0.0})
        views = []
        if name in poses:
            for other in campaign.cameras:
                if other != name and other in poses and other in sync:
                    views.append(OtherView(other, poses[other], float(sync[other]["offset_s"]),
                                           float(sync[other]["drift_ppm"]), tracks[other]))
        missing = find_missing(raw, tag_ids, int(info["n_frames"]))
        if not cfg.enabled or len(missing) == 0:
            df = pd.DataFrame({c: pd.Series(dtype=t) for c, t in [
                ("frame", "int64"), ("tag_id", "int64"), ("u", "float64"), ("v", "float64"),
                ("corners", "object"), ("decision_margin", "float64"), ("hamming", "int64"),
                ("source", "object"), ("tau_s", "float64")]})
            stats = RestoreStats(missing=len(missing))
        else:
            preds = predict_missing(raw, missing, info["fps"], int(info["height"]), cam.exposure_s,
                                    cam.rolling_shutter_readout_s, camera=poses.get(name),
                                    offset_s=float(s["offset_s"]), drift_ppm=float(s["drift_ppm"]), views=views,
                                    plane_point=campaign.motion_plane_point,
                                    plane_normal=campaign.motion_plane_normal, clock=clocks.frame_clock(info),
                                    motion=moved[name])
            if cam.exposure_s <= 0 and "ldd" not in cfg.methods:
                log.warning("camera %s: exposure_s is 0, the blur cannot be predicted: no deconvolution", name)
            df = restore_video(cam.video, raw, tag_ids, cam.exposure_s, cam.rolling_shutter_readout_s, cfg.methods,
                               det_config, ablation=cfg.ablation, predictions=preds, fps=info["fps"],
                               height_px=int(info["height"]), n_frames=int(info["n_frames"]), deblur_fn=deblur_fn,
                               clock=clocks.frame_clock(info))
            stats = df.attrs["restore_stats"]
            stats.missing = len(missing)
            if "ablation" in df.attrs:
                ablation_parts.append(df.attrs["ablation"].assign(camera=name))
        entry = stats.to_json()
        times["cameras"][name] = stats.timing_json()
        per_level: dict = {}
        for tid, n_miss in missing.groupby("tag_id").size().items():
            lv = str(level_of.get(int(tid), "reference"))
            d = per_level.setdefault(lv, {"missing": 0, "restored": 0})
            d["missing"] += int(n_miss)
            d["restored"] += int(np.sum(df["tag_id"].to_numpy() == tid))
        for d in per_level.values():
            d["restored_share"] = d["restored"] / d["missing"] if d["missing"] else None
        entry["by_level"] = per_level
        entry["raw_detections"] = int(len(raw))
        summary["cameras"][name] = entry
        df.attrs = {}
        written.append(write_parquet(df.reset_index(drop=True), paths.restored_detections(name)))
        log.info("restore %s: restored %d of %d raw misses (%s)", name, entry["restored_total"], len(missing),
                 {k: v["restored_share"] for k, v in per_level.items()})
    abl_path = paths.ablation
    if cfg.ablation:
        abl = pd.concat(ablation_parts, ignore_index=True) if ablation_parts else pd.DataFrame(
            {c: pd.Series(dtype="object" if c in ("camera", "method", "reason") else "float64")
             for c in ABLATION_COLUMNS})
        abl = abl[ABLATION_COLUMNS].sort_values(["camera", "frame", "tag_id", "method"], kind="stable")
        times["ablation"] = ablation_timing(abl)
        # a try's time differs between identical runs: summed into stages/timing/, not cached
        written.append(write_parquet(abl.drop(columns=ABLATION_TIME_COLUMN).reset_index(drop=True), abl_path))
    elif abl_path.is_file():
        abl_path.unlink()  # a stale ablation of an earlier run would be read as this run's
    written.append(write_json(summary, paths.restore_summary))
    write_json(times, paths.restore_times)
    return written
