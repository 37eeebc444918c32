"""The pipeline's steps, each from files to files (docs/architecture.md, "Results folder layout").

Each step reads what the previous ones wrote under the results folder and writes
its own outputs atomically, so any step can be rerun alone (DVC stages call them
through the flows). Prefect tasks in ``tasks/`` wrap these functions one to one;
a notebook can call them directly.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from . import clocks
from .campaign import Campaign, load_campaign
from .errors import CampaignError
from .geometry import CameraModel
from .io import read_json, read_parquet, sha256_file, write_json, write_parquet
from .survey import campaign_as_surveyed, campaign_with_surveyed_reference
from .measure import exposure_corrected, fit_pose, multi_view_displacement, single_view_displacement, table_motion

log = logging.getLogger(__name__)

__all__ = [
    "detect_step",
    "sync_step",
    "measure_step",
    "stage_paths",
    "validate_inputs",
]


class StagePaths:
    """Where each step writes, under one campaign's results folder."""

    def __init__(self, results_dir: str | Path):
        self.root = Path(results_dir)
        self.detect_dir = self.root / "stages" / "detect"
        self.sync = self.root / "sync.json"
        self.poses = self.root / "poses.json"
        self.restore_dir = self.root / "stages" / "restore"
        self.detections_dir = self.root / "detections"
        # measure writes the measured rows here; smooth adds smoothed/filled rows -> displacement
        self.measured = self.root / "stages" / "measure" / "displacement.parquet"
        self.displacement = self.root / "displacement.parquet"
        self.modal = self.root / "modal.json"
        self.metrics = self.root / "metrics.json"
        self.report = self.root / "report.html"

    def raw_detections(self, camera: str) -> Path:
        return self.detect_dir / f"{camera}.parquet"

    def video_info(self, camera: str) -> Path:
        return self.detect_dir / f"{camera}.json"

    def restored_detections(self, camera: str) -> Path:
        return self.restore_dir / f"{camera}.parquet"


def stage_paths(results_dir) -> StagePaths:
    return StagePaths(results_dir)


def read_displacement(results_dir) -> tuple[pd.DataFrame, Path]:
    """The results' displacement table: displacement.parquet (after smoothing), else the measured
    rows of stages/measure/ (a step run before smoothing); and the file it came from."""
    paths = StagePaths(results_dir)
    for path in (paths.displacement, paths.measured):
        if path.is_file():
            return read_parquet(path), path
    raise CampaignError(paths.root, "displacement.parquet",
                        "no displacement table (displacement.parquet or stages/measure/): run the measure step first")


def validate_inputs(campaign_dir: str | Path) -> Campaign:
    """Validate campaign.yaml and every video (streams present, audio when sync.method is audio)."""
    from .video import probe_video

    campaign = load_campaign(campaign_dir)
    for name, cam in campaign.cameras.items():
        info = probe_video(cam.video)
        if info.n_frames < 2:
            raise CampaignError(cam.video, "video", f"only {info.n_frames} frames")
        if campaign.sync_method == "audio" and not info.has_audio:
            raise CampaignError(cam.video, "audio", f"camera {name} has no audio track but sync.method is audio")
    return campaign


# ----------------------------------------------------------------------------------------- detect
def detect_step(campaign_dir, results_dir, camera: str, params: dict, progress: bool = True) -> Path:
    """Detect every expected tag on every frame of one camera -> stages/detect/<camera>.parquet.

    Time stamps are on the camera's own clock (``tau_s``, mid-exposure of the tag's rows);
    the sync step maps them onto the reference clock.
    """
    from .detect import DetectorConfig, detect_video
    from .video import probe_video

    campaign = load_campaign(campaign_dir)
    if camera not in campaign.cameras:
        raise CampaignError(campaign.root / "campaign.yaml", f"cameras.{camera}", "no such camera")
    cam = campaign.cameras[camera]
    info = probe_video(cam.video)
    config = DetectorConfig(family=campaign.tag_family, **params["detect"])
    t0 = time.perf_counter()
    df = detect_video(cam.video, campaign.expected_ids, config, progress=progress, desc=f"detect {camera}")
    wall_s = time.perf_counter() - t0
    df["tau_s"] = clocks.exposure_mid_tau_s(df["frame"].to_numpy(), df["v"].to_numpy(), info.fps,
                                            cam.exposure_s, cam.rolling_shutter_readout_s, info.height)
    paths = StagePaths(results_dir)
    write_json({"camera": camera, "fps": info.fps, "fps_fraction": str(info.fps_fraction),
                "n_frames": info.n_frames, "width": info.width, "height": info.height,
                "duration_s": info.duration_s}, paths.video_info(camera))
    # timing apart from the results, which must be identical for identical inputs
    write_json({"wall_s": wall_s, "n_frames": info.n_frames, "frames_per_s": info.n_frames / max(wall_s, 1e-9),
                "stats": df.attrs.get("detect_stats", {})}, paths.detect_dir / f"{camera}.timing.json")
    return write_parquet(df, paths.raw_detections(camera))


def _load_raw(campaign: Campaign, paths: StagePaths) -> tuple[dict[str, pd.DataFrame], dict[str, dict]]:
    dets, infos = {}, {}
    for name in campaign.cameras:
        p = paths.raw_detections(name)
        if not p.is_file():
            raise CampaignError(p, None, f"detections of camera {name} not found: run the detect step first")
        dets[name] = read_parquet(p)
        infos[name] = read_json(paths.video_info(name))
    return dets, infos


def _rest_mask(det: pd.DataFrame, offset_s: float, drift_ppm: float, rest_window_s) -> np.ndarray:
    t = clocks.to_reference_s(det["tau_s"].to_numpy(), offset_s, drift_ppm)
    return (t >= rest_window_s[0]) & (t <= rest_window_s[1])


# ------------------------------------------------------------------------------------------- sync
def sync_step(campaign_dir, results_dir, params: dict) -> tuple[Path, Path]:
    """Clock offsets and drifts of every camera (sync.json) and camera poses (poses.json).

    1. audio cross-correlation against sync.reference (offset below one sample, drift from windows);
    2. camera poses from the reference tags in the rest window (PnP);
    3. sub-frame refinement from the table motion that every camera sees: removes the
       acoustic path differences that audio alone cannot (docs/sync.md).
    """
    from .sync import estimate_audio_sync, refine_sync_with_motion
    from .video import read_audio

    campaign = load_campaign(campaign_dir)
    paths = StagePaths(results_dir)
    dets, infos = _load_raw(campaign, paths)
    ref = campaign.sync_reference
    sp = params["sync"]
    sync = {name: {"offset_s": 0.0, "drift_ppm": 0.0, "confidence": 1.0} for name in campaign.cameras}
    details: dict[str, dict] = {name: {} for name in campaign.cameras}

    if campaign.sync_method == "audio" and len(campaign.cameras) > 1:
        ref_audio = read_audio(campaign.cameras[ref].video)
        for name, cam in campaign.cameras.items():
            if name == ref:
                continue
            audio = read_audio(cam.video)
            # drift needs several windows: on a short record, shorter windows (>= 1 s)
            shortest_s = min(len(ref_audio.samples) / ref_audio.rate_hz, len(audio.samples) / audio.rate_hz)
            window_s = float(min(sp["audio_window_s"], max(1.0, shortest_s / 6.0)))
            est = estimate_audio_sync(ref_audio.samples, ref_audio.rate_hz, ref_audio.start_s,
                                      audio.samples, audio.rate_hz, audio.start_s,
                                      max_offset_s=sp["max_offset_s"], window_s=window_s)
            sync[name] = {"offset_s": float(est.offset_s), "drift_ppm": float(est.drift_ppm),
                          "confidence": float(est.confidence)}
            details[name]["audio"] = {"offset_s": float(est.offset_s), "drift_ppm": float(est.drift_ppm),
                                      "confidence": float(est.confidence)}
            log.info("audio sync %s: offset %.6f s, drift %.1f ppm, confidence %.2f", name, est.offset_s,
                     est.drift_ppm, est.confidence)

    def poses_for(sync_now):
        out = {}
        for name, cam in campaign.cameras.items():
            s = sync_now[name]
            rest = _rest_mask(dets[name], s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
            try:
                out[name] = fit_pose(dets[name], rest, campaign.reference_tags, cam.K, cam.dist, camera_name=name)
            except ValueError as exc:
                raise CampaignError(campaign.root / "campaign.yaml", "rest_window_s", str(exc)) from None
        return out

    # reference tags listed without coordinates: surveyed from the rest window (shakecam/survey.py)
    campaign, survey = campaign_with_surveyed_reference(campaign, dets, sync)
    poses = poses_for(sync)

    if campaign.sync_method == "audio" and sp["refine_with_motion"] and len(campaign.cameras) > 1:
        s_ref = sync[ref]
        d_ref = dets[ref]
        t_ref = clocks.to_reference_s(d_ref["tau_s"].to_numpy(), s_ref["offset_s"], s_ref["drift_ppm"])
        rt, rx = table_motion(d_ref, t_ref, _rest_mask(d_ref, 0.0, 0.0, campaign.rest_window_s),
                              poses[ref].camera, campaign.reference_tags)
        for name in campaign.cameras:
            if name == ref:
                continue
            d = dets[name]
            s = sync[name]
            ct, cx = table_motion(d, d["tau_s"].to_numpy(), _rest_mask(d, s["offset_s"], s["drift_ppm"],
                                                                      campaign.rest_window_s),
                                  poses[name].camera, campaign.reference_tags)
            if len(ct) < 50 or len(rt) < 50:
                log.warning("camera %s: too few table-motion samples to refine the sync", name)
                continue
            ms = refine_sync_with_motion(rt, rx, ct, cx, s["offset_s"], s["drift_ppm"],
                                         max_shift_s=sp["max_motion_shift_s"])
            if ms.drift_std_ppm > sp["max_drift_std_ppm"]:
                # a short record cannot tell drift from noise: keep the audio drift, refine the offset
                log.info("camera %s: motion drift undetermined (+-%.1f ppm); offset only", name, ms.drift_std_ppm)
                ms = refine_sync_with_motion(rt, rx, ct, cx, s["offset_s"], s["drift_ppm"],
                                             max_shift_s=sp["max_motion_shift_s"], fit_drift=False)
            details[name]["motion"] = {"offset_s": float(ms.offset_s), "drift_ppm": float(ms.drift_ppm),
                                       "rms_mm": float(ms.rms_mm), "n_samples": int(ms.n_samples),
                                       "shift_std_s": float(ms.shift_std_s),
                                       "drift_std_ppm": float(ms.drift_std_ppm)}
            sync[name]["offset_s"] = float(ms.offset_s)
            sync[name]["drift_ppm"] = float(ms.drift_ppm)
            log.info("motion refinement %s: offset %.6f s, drift %.1f ppm (shift std %.1e s)", name,
                     ms.offset_s, ms.drift_ppm, ms.shift_std_s)
        poses = poses_for(sync)

    for name in sync:
        if details[name]:
            sync[name]["details"] = details[name]
    write_json(sync, paths.sync)
    write_json({name: {**p.camera.to_json_dict(), "reprojection_rms_px": p.rms_px,
                       "residuals_px": {str(k): v for k, v in p.residuals_px.items()},
                       "n_reference_tags": p.n_tags, "n_rest_frames": p.n_frames,
                       **({"survey": survey} if survey else {})}
                for name, p in poses.items()}, paths.poses)
    return paths.sync, paths.poses


def load_poses(paths: StagePaths) -> dict[str, CameraModel]:
    return {name: CameraModel.from_json_dict(d) for name, d in read_json(paths.poses).items()}


# ---------------------------------------------------------------------------------------- measure
DETECTION_COLUMNS = ["frame", "time_s", "tag_id", "u", "v", "corners", "decision_margin", "hamming", "source", "tau_s"]


def measure_step(campaign_dir, results_dir, params: dict) -> Path:
    """Contract detections (time on the reference clock, raw + restored) and the measured
    displacements (stages/measure/displacement.parquet; the smooth step completes them into
    displacement.parquet)."""
    campaign = load_campaign(campaign_dir)
    paths = StagePaths(results_dir)
    campaign = campaign_as_surveyed(campaign, paths.poses)  # surveyed reference tags / motion plane
    dets, infos = _load_raw(campaign, paths)
    sync = read_json(paths.sync)
    cameras = load_poses(paths)
    mp = params["measure"]
    tracked = list(campaign.tracked_tags)

    tracks: dict[str, pd.DataFrame] = {}
    parts = []
    for name in campaign.cameras:
        d = dets[name].copy()
        restored = paths.restored_detections(name)
        if restored.is_file():  # restoration of tags lost to blur (stage "restore"), when it ran
            d = pd.concat([d, read_parquet(restored)], ignore_index=True)
        s = sync[name]
        d["time_s"] = clocks.to_reference_s(d["tau_s"].to_numpy(), s["offset_s"], s["drift_ppm"])
        d = d.sort_values(["frame", "tag_id"], kind="stable").reset_index(drop=True)
        write_parquet(d[[c for c in DETECTION_COLUMNS if c in d.columns]], paths.detections_dir / f"{name}.parquet")
        tr = d[d["tag_id"].isin(tracked)]
        if mp.get("exposure_correction", True):  # mid-exposure positions (measure.exposure_corrected)
            tr = exposure_corrected(tr, campaign.cameras[name].exposure_s)
        tracks[name] = tr
        parts.append(single_view_displacement(tr, cameras[name], name, campaign.motion_plane_point,
                                              campaign.motion_plane_normal, campaign.rest_window_s))

    grid = reference_grid(campaign, tracks, infos)
    parts.append(multi_view_displacement(tracks, cameras, grid, campaign.rest_window_s,
                                         max_gap_frames=mp["max_interp_gap_frames"], min_views=mp["min_views"],
                                         max_interp_error_px=mp["max_interp_error_px"]))
    disp = pd.concat([p for p in parts if len(p)], ignore_index=True)
    disp = disp.sort_values(["view", "tag_id", "time_s"], kind="stable").reset_index(drop=True)
    return write_parquet(disp, paths.measured)


def reference_grid(campaign: Campaign, tracks: dict[str, pd.DataFrame], infos: dict[str, dict]) -> pd.DataFrame:
    """(tag_id, frame, time_s): every frame of the reference camera, per tracked tag.

    The time is mid-exposure of the tag's row in the reference camera: its detected row
    where it was detected, else the row interpolated from its track (rolling shutter).
    """
    ref = campaign.sync_reference
    cam = campaign.cameras[ref]
    info = infos[ref]
    frames = np.arange(int(info["n_frames"]))
    tr = tracks[ref]
    rows = []
    for tid in campaign.tracked_tags:
        d = tr[tr["tag_id"] == tid]
        if len(d) >= 2:
            row = np.interp(frames, d["frame"].to_numpy(), d["v"].to_numpy())
        elif len(d) == 1:
            row = np.full(len(frames), float(d["v"].iloc[0]))
        else:
            row = np.full(len(frames), info["height"] / 2.0)
        tau = clocks.exposure_mid_tau_s(frames, row, info["fps"], cam.exposure_s, cam.rolling_shutter_readout_s,
                                        info["height"])
        rows.append(pd.DataFrame({"tag_id": np.int64(tid), "frame": frames, "time_s": tau}))
    return pd.concat(rows, ignore_index=True)


# ---------------------------------------------------------------------------------------- metrics
def metrics_step(campaign_dir, results_dir, params: dict, with_truth: bool = False) -> tuple[Path, str]:
    """metrics.json: hit/miss table (paper Table 2 layout), poses, sync, LVDT RMSE, provenance;
    with ``with_truth`` and a truth/ folder, the errors against truth too.

    Returns (path, the hit/miss table as text for the console).
    """
    from . import __version__
    from .campaign import read_lvdt
    from .evaluate import evaluate_results
    from .metrics import auto_windows, base_displacement, format_hit_miss_table, hit_miss_table, lvdt_comparison

    campaign = load_campaign(campaign_dir)
    paths = StagePaths(results_dir)
    campaign = campaign_as_surveyed(campaign, paths.poses)  # surveyed reference tags / motion plane
    _, infos = _load_raw(campaign, paths)
    sync = read_json(paths.sync)
    poses = read_json(paths.poses)
    disp, _ = read_displacement(paths.root)
    dets = {c: read_parquet(paths.detections_dir / f"{c}.parquet") for c in campaign.cameras}

    levels = {t: tag.level for t, tag in campaign.tracked_tags.items()}
    spans = recording_spans(campaign, infos, sync)
    ref_span = spans[campaign.sync_reference]
    wp = params["metrics"]["windows"]
    if wp == "auto":
        windows = auto_windows(disp, levels, ref_span)
    else:
        windows = {str(w[0]): [float(w[1]), float(w[2])] for w in wp}
        windows.setdefault("all", list(ref_span))
    table = hit_miss_table(campaign, dets, infos, sync, windows)
    text = format_hit_miss_table(table)

    metrics: dict = {
        "campaign": campaign.name,
        "provenance": provenance(params),
        "detection": table,
        "sync": {c: {k: v for k, v in s.items() if k != "details"} for c, s in sync.items()},
        "poses": {c: {"reprojection_rms_px": p["reprojection_rms_px"], "n_reference_tags": p["n_reference_tags"]}
                  for c, p in poses.items()},
        "n_reference_frames": int(infos[campaign.sync_reference]["n_frames"]),
        "n_multiview_frames": multiview_frames(campaign, infos, spans),
        "recording_spans_s": spans,
    }
    base_ids = [t for t, lv in levels.items() if lv == 0]
    lv = read_lvdt(campaign)
    if lv is not None and base_ids:
        tb, xb = base_displacement(disp, base_ids)
        metrics["lvdt"] = lvdt_comparison(tb, xb, lv[0], lv[1], campaign.rest_window_s)
    from .fill import fill_metrics, virtual_gap_metrics
    from .metrics import restoration_metrics
    from .params import DEFAULT_PARAMS

    truth = None
    if with_truth and campaign.truth_dir is not None:
        from .evaluate import load_truth_motion

        truth = load_truth_motion(campaign.truth_dir)
    if (disp["source"] != "measured").any():
        metrics["gap_filling"] = fill_metrics(disp, truth)
    # the restoration ablation (restore.ablation: stages/restore/ablation.parquet), when the restore step ran it
    restoration = restoration_metrics(campaign, paths.restore_dir, dets, infos, sync, windows)
    if restoration:
        metrics["restoration"] = restoration
    if params["metrics"].get("virtual_gaps", True) and all(k in windows for k in ("mild", "severe")):
        sp = {**DEFAULT_PARAMS["smooth"], **params.get("smooth", {})}
        vg = virtual_gap_metrics(campaign, disp, [windows["mild"][0], windows["severe"][1]], sp, truth)
        if vg:
            metrics.setdefault("gap_filling", {})["virtual_gaps"] = vg
    if paths.modal.is_file():
        metrics["modal"] = {m: {"frequencies_hz": r.get("frequencies_hz"), "damping_ratios": r.get("damping_ratios")}
                            for m, r in read_json(paths.modal).items()}
    if with_truth and campaign.truth_dir is not None:
        from .modal import modal_truth_metrics

        metrics["truth"] = evaluate_results(campaign, paths.root, disp, metrics["n_multiview_frames"])
        modal_truth = modal_truth_metrics(campaign, paths.root)
        if modal_truth:
            metrics["truth"]["modal"] = modal_truth
    write_json(metrics, paths.metrics)
    return paths.metrics, text


def provenance(params: dict) -> dict:
    """Code version (git commit when available), shakecam version and the parameters used."""
    import subprocess

    from . import __version__

    commit = None
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        pass
    out = {"shakecam_version": __version__, "git_commit": commit, "params": params}
    # the deblurring model and the dataset it was trained on (versions of the learned parts)
    from .params import DEFAULT_PARAMS

    model = Path(params.get("restore", {}).get("deblur_model") or DEFAULT_PARAMS["restore"]["deblur_model"])
    card = model.with_suffix(".json")
    if model.is_file():
        out["deblur_model"] = {"path": str(model), "sha256": sha256_file(model),
                               "used": "ldd" in params.get("restore", {}).get("methods", [])}
        if card.is_file():
            c = read_json(card)
            out["deblur_model"]["dataset"] = c.get("dataset")
    return out


def recording_spans(campaign: Campaign, infos: dict[str, dict], sync: dict) -> dict[str, list[float]]:
    """Per camera, [start, end) of its record on the reference clock (exposure start of the
    first frame to the end of the last frame's interval)."""
    out = {}
    for name in campaign.cameras:
        n, fps = infos[name]["n_frames"], infos[name]["fps"]
        s = sync[name]
        t = clocks.to_reference_s(np.array([0.0, n / fps]), s["offset_s"], s["drift_ppm"])
        out[name] = [float(t[0]), float(t[1])]
    return out


def multiview_frames(campaign: Campaign, infos: dict[str, dict], spans: dict[str, list[float]]) -> int:
    """Reference-camera frames during which at least two cameras were recording."""
    ref = campaign.sync_reference
    info = infos[ref]
    t = np.arange(int(info["n_frames"])) / info["fps"] + 0.5 / info["fps"]
    n_rec = sum(((t >= a) & (t < b)).astype(int) for a, b in spans.values())
    return int(np.sum(n_rec >= 2))
