"""The sync step: clock offsets and drifts (sync.json) and camera poses (poses.json)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import clocks
from ..blas import one_blas_thread
from ..camera_timing import detected_exposure_s, retimed
from ..campaign import load_campaign
from ..campaign_sync import synchronise_campaign
from ..io import write_json
from ..layout import ResultsLayout, read_raw_detections
from ..readout import campaign_readouts

# ------------------------------------------------------------------------------------------- sync
@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def sync_step(campaign_dir, results_dir, params: dict) -> tuple[Path, Path]:
    """Clock offsets and drifts of every camera (sync.json) and camera poses (poses.json).

    The decisions (which estimate each camera gets, and why: sync.method audio, motion, auto or
    none) are :func:`shakecam.campaign_sync.synchronise_campaign`'s, on the raw detections' time
    stamps. Per camera, sync.json says which gave the offset and the drift and why, both
    estimates with their stds where both exist, and whether they agree.

    A readout campaign.yaml leaves out is estimated on that sync from the tags' time shifts by image
    row (shakecam.readout; sync.json's ``readout_estimate``), the camera's rows retimed with it and
    the whole sync done again on them.
    """
    campaign = load_campaign(campaign_dir)
    layout = ResultsLayout(results_dir)
    dets, infos = read_raw_detections(campaign, layout)
    result = synchronise_campaign(campaign, dets, infos, params)
    # readouts campaign.yaml leaves out: estimated on this sync, the time stamps redone, synced again
    readouts, not_estimable = campaign_readouts(campaign, dets, infos, result.sync)
    if readouts:
        exposure = detected_exposure_s(campaign, infos)
        dets = {name: retimed(d, infos[name], exposure[name], readouts[name].applied_s) if name in readouts else d
                for name, d in dets.items()}
        result = synchronise_campaign(campaign, dets, infos, params)
        for name, est in readouts.items():
            result.sync[name]["readout_estimate"] = est.to_json()
    sync, poses, survey, motion = result.sync, result.poses, result.survey, result.motion
    for name, why in not_estimable.items():  # a warning (shakecam.conditions)
        sync[name]["readout_estimate"] = {"rolling_shutter_readout_s": None, "not_estimable": why}
    write_json(sync, layout.sync)

    def to_ref(name):
        return lambda tau: float(clocks.to_reference_s(np.asarray(tau, float), sync[name]["offset_s"],
                                                       sync[name]["drift_ppm"]))

    # the contract's pose of a camera is its rest pose (the first segment's where it never moved in the
    # rest window); "segments" the poses over its record, "camera_motion" what moved, when, how far
    write_json({name: {**p.camera.to_json_dict(), "reprojection_rms_px": p.rms_px,
                       "residuals_px": {str(k): v for k, v in p.residuals_px.items()},
                       "n_reference_tags": p.n_tags, "n_rest_frames": p.n_frames,
                       **({"segments": [sg.to_json_dict() for sg in motion[name].segments],
                           "camera_motion": motion[name].to_json_dict(to_ref(name))} if name in motion else {}),
                       **({"survey": survey} if survey else {})}
                for name, p in poses.items()}, layout.poses)
    return layout.sync, layout.poses
