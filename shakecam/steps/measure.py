"""The measure step: contract detections (reference clock) and the measured displacements."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from .. import clocks
from ..blas import one_blas_thread
from ..camera_motion import camera_motions, steady_detections
from ..io import read_json, read_parquet, write_parquet
from ..layout import ResultsLayout, read_poses
from ..measure import (exposure_corrected, multi_view_displacement, reference_grid, segment_offsets,
                       single_view_displacement, with_segment_offsets)
from ..params import section_params
from .common import load_campaign_as_measured, read_timed_detections

log = logging.getLogger(__name__)

DETECTION_COLUMNS = ["frame", "time_s", "tag_id", "u", "v", "corners", "decision_margin", "hamming", "source", "tau_s"]


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def measure_step(campaign_dir, results_dir, params: dict) -> Path:
    """Contract detections (time on the reference clock, raw + restored) and the measured
    displacements (stages/measure/displacement.parquet; the smooth step completes them into
    displacement.parquet)."""
    layout = ResultsLayout(results_dir)
    campaign = load_campaign_as_measured(campaign_dir, layout)
    dets, infos = read_timed_detections(campaign, layout)  # readouts estimated by the sync step applied
    sync = read_json(layout.sync)
    cameras = read_poses(layout)
    # a camera that moved during the record: its later segments' pixels read in its rest pose, its
    # transition frames left out (shakecam/camera_motion.py); None for a camera that never moved
    moved = camera_motions(layout.poses, campaign.cameras)
    mp = section_params(params, "measure")
    tracked = list(campaign.tracked_tags)

    tracks: dict[str, pd.DataFrame] = {}
    parts = []
    for name in campaign.cameras:
        d = dets[name].copy()
        restored = layout.restored_detections(name)
        if restored.is_file():  # restoration of tags lost to blur (stage "restore"), when it ran
            d = pd.concat([d, read_parquet(restored)], ignore_index=True)
        s = sync[name]
        d["time_s"] = clocks.to_reference_s(d["tau_s"].to_numpy(), s["offset_s"], s["drift_ppm"])
        d = d.sort_values(["frame", "tag_id"], kind="stable").reset_index(drop=True)
        write_parquet(d[[c for c in DETECTION_COLUMNS if c in d.columns]], layout.detections(name))
        if moved[name] is not None:  # the contract's detections stay as recorded; the geometry reads these
            d = steady_detections(d, moved[name], cameras[name])
        tr = d[d["tag_id"].isin(tracked)]
        if mp.exposure_correction:  # mid-exposure positions (measure.exposure_corrected)
            tr = exposure_corrected(tr, campaign.cameras[name].exposure_s)
        tracks[name] = tr
    # a moved camera's later segments: each tag's offset left by the turn, against the unmoved cameras
    offsets = segment_offsets(tracks, cameras, moved, campaign.motion_plane_point, campaign.motion_plane_normal,
                              max_gap_frames=mp.max_interp_gap_frames)
    for name, per_segment in offsets.items():
        tracks[name] = with_segment_offsets(tracks[name], moved[name], per_segment)
        for i, per_tag in per_segment.items():
            log.info("%s: segment %d's tags aligned on the unmoved cameras by %s px", name, i,
                     ", ".join(f"{t}: ({o[0]:+.3f}, {o[1]:+.3f})" for t, o in sorted(per_tag.items())))
    for name in campaign.cameras:
        parts.append(single_view_displacement(tracks[name], cameras[name], name, campaign.motion_plane_point,
                                              campaign.motion_plane_normal, campaign.rest_window_s))

    grid = reference_grid(campaign, tracks, infos)
    parts.append(multi_view_displacement(tracks, cameras, grid, campaign.rest_window_s,
                                         max_gap_frames=mp.max_interp_gap_frames, min_views=mp.min_views,
                                         max_interp_error_px=mp.max_interp_error_px))
    disp = pd.concat([p for p in parts if len(p)], ignore_index=True)
    disp = disp.sort_values(["view", "tag_id", "time_s"], kind="stable").reset_index(drop=True)
    return write_parquet(disp, layout.measured)
