"""The sync step: clock offsets and drifts (sync.json) and camera poses (poses.json)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from .. import clocks
from ..campaign import load_campaign
from ..errors import CampaignError
from ..io import write_json
from ..layout import ResultsLayout, read_raw_detections
from ..measure import fit_pose, table_motion
from ..params import section_params
from ..survey import campaign_with_surveyed_reference

log = logging.getLogger(__name__)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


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
    from ..sync import estimate_audio_sync, refine_sync_with_motion
    from ..video import read_audio

    campaign = load_campaign(campaign_dir)
    layout = ResultsLayout(results_dir)
    dets, _ = read_raw_detections(campaign, layout)
    ref = campaign.sync_reference
    sp = section_params(params, "sync")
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
            window_s = float(min(sp.audio_window_s, max(1.0, shortest_s / 6.0)))
            est = estimate_audio_sync(ref_audio.samples, ref_audio.rate_hz, ref_audio.start_s,
                                      audio.samples, audio.rate_hz, audio.start_s,
                                      max_offset_s=sp.max_offset_s, window_s=window_s)
            sync[name] = {"offset_s": float(est.offset_s), "drift_ppm": float(est.drift_ppm),
                          "confidence": float(est.confidence)}
            details[name]["audio"] = {"offset_s": float(est.offset_s), "drift_ppm": float(est.drift_ppm),
                                      "confidence": float(est.confidence),
                                      # NaN (fewer than 3 windows): unknown
                                      "offset_std_s": _finite_or_none(est.offset_std_s),
                                      "drift_std_ppm": _finite_or_none(est.drift_std_ppm)}
            log.info("audio sync %s: offset %.6f s, drift %.1f ppm, confidence %.2f", name, est.offset_s,
                     est.drift_ppm, est.confidence)

    def poses_for(sync_now):
        out = {}
        for name, cam in campaign.cameras.items():
            s = sync_now[name]
            rest = _rest_mask(dets[name], s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
            try:
                out[name] = fit_pose(dets[name], rest, campaign.reference_tags, cam.K, cam.dist, camera_name=name,
                                     model=cam.distortion_model)
            except ValueError as exc:
                raise CampaignError(campaign.root / "campaign.yaml", "rest_window_s", str(exc)) from None
        return out

    # reference tags listed without coordinates: surveyed from the rest window (shakecam/survey.py)
    campaign, survey = campaign_with_surveyed_reference(campaign, dets, sync)
    poses = poses_for(sync)

    if campaign.sync_method == "audio" and sp.refine_with_motion and len(campaign.cameras) > 1:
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
                                         max_shift_s=sp.max_motion_shift_s)
            if ms.drift_std_ppm > sp.max_drift_std_ppm:
                # a short record cannot tell drift from noise: keep the audio drift, refine the offset
                log.info("camera %s: motion drift undetermined (+-%.1f ppm); offset only", name, ms.drift_std_ppm)
                ms = refine_sync_with_motion(rt, rx, ct, cx, s["offset_s"], s["drift_ppm"],
                                             max_shift_s=sp.max_motion_shift_s, fit_drift=False)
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
    write_json(sync, layout.sync)
    write_json({name: {**p.camera.to_json_dict(), "reprojection_rms_px": p.rms_px,
                       "residuals_px": {str(k): v for k, v in p.residuals_px.items()},
                       "n_reference_tags": p.n_tags, "n_rest_frames": p.n_frames,
                       **({"survey": survey} if survey else {})}
                for name, p in poses.items()}, layout.poses)
    return layout.sync, layout.poses
