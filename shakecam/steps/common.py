"""What every step after sync loads the same way."""

from __future__ import annotations

import pandas as pd

from ..camera_timing import campaign_with_camera_timing, retimed
from ..campaign import Campaign, load_campaign
from ..io import read_json
from ..layout import ResultsLayout, read_raw_detections, read_video_info
from ..survey import campaign_as_surveyed


def load_campaign_as_measured(campaign_dir, layout: ResultsLayout) -> Campaign:
    """The campaign, with reference tags listed without coordinates (and a motion plane left
    out) completed by what the sync step surveyed (poses.json; shakecam/survey.py), and the
    exposures and readouts campaign.yaml leaves out by what the footage gave (the detect step's
    video facts, sync.json; shakecam/camera_timing.py)."""
    campaign = campaign_as_surveyed(load_campaign(campaign_dir), layout.poses)
    exposure, readout = footage_timing(campaign, layout)
    return campaign_with_camera_timing(campaign, exposure, readout) if exposure or readout else campaign


def footage_timing(campaign: Campaign, layout: ResultsLayout) -> tuple[dict[str, float], dict[str, float]]:
    """camera -> exposure_s, camera -> rolling_shutter_readout_s estimated from the footage, for the
    cameras whose campaign.yaml leaves them out and whose footage gave one ({} for the others)."""
    exposure, readout = {}, {}
    sync = read_json(layout.sync) if layout.sync.is_file() else {}
    for name, cam in campaign.cameras.items():
        if not cam.exposure_given and layout.video_info(name).is_file():
            est = read_video_info(layout, name).get("exposure_estimate") or {}
            if est.get("exposure_s") is not None:
                exposure[name] = float(est["exposure_s"])
        est = (sync.get(name) or {}).get("readout_estimate") or {}
        if not cam.readout_given and est.get("rolling_shutter_readout_s") is not None:
            readout[name] = float(est["rolling_shutter_readout_s"])
    return exposure, readout


def read_timed_detections(campaign: Campaign, layout: ResultsLayout) -> tuple[dict[str, pd.DataFrame], dict[str, dict]]:
    """The raw detections and video facts (layout.read_raw_detections), tau_s redone for a camera
    whose readout the sync step estimated (the detect step timed its rows as campaign.yaml said,
    0 when left out); ``campaign``: :func:`load_campaign_as_measured`'s. Cameras with their timing
    in campaign.yaml are read as they are."""
    dets, infos = read_raw_detections(campaign, layout)
    _, readout = footage_timing(campaign, layout)
    for name in readout:
        cam = campaign.cameras[name]
        dets[name] = retimed(dets[name], infos[name], cam.exposure_s, cam.rolling_shutter_readout_s)
    return dets, infos
