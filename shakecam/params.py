"""Pipeline parameters: defaults, and merging with a params.yaml.

params.yaml has one section per pipeline step (detect, sync, measure, metrics);
a section may hold only the keys that differ from the defaults below. Unknown
keys are an error (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

from .errors import CampaignError

DEFAULT_PARAMS: dict = {
    "detect": {
        # full-frame scans use quad_decimate 2 (4x faster, and more blur tolerant: docs/detection.md)
        # (lowered to 1.0 per video when 2.0 loses small tags: detect.choose_full_frame_decimate)
        "quad_decimate_full": 2.0,
        # crops: decimate 2 first, retried at 1 where a predicted tag was not found
        "quad_decimate_crop": 2.0,
        "crop_retry_decimate": 1.0,
        "min_decision_margin": 25.0,
        "max_hamming": 1,
        "full_frame_every": 30,
    },
    "sync": {
        "max_offset_s": 60.0,
        "audio_window_s": 4.0,
        # sub-frame refinement from the table motion every camera sees (removes acoustic path delays)
        "refine_with_motion": True,
        "max_motion_shift_s": 0.02,
        # above this uncertainty the drift is taken from audio and only the offset is refined
        "max_drift_std_ppm": 5.0,
    },
    "measure": {
        # multi-view: another camera's track is interpolated to the reference camera's time stamps
        # only across gaps up to this many frames
        "max_interp_gap_frames": 1,
        "min_views": 2,
    },
    "metrics": {
        # "auto": three 1-s windows before the peak response of the uppermost level (the paper's
        # mild / medium / severe seconds before resonance), or a list of [name, start_s, end_s]
        "windows": "auto",
    },
}


def merge_params(overrides: dict | None, source: str = "params") -> dict:
    """Defaults updated with ``overrides`` (section -> key -> value); unknown keys raise CampaignError."""
    params = copy.deepcopy(DEFAULT_PARAMS)
    for section, values in (overrides or {}).items():
        if section not in params:
            continue  # other stages' sections (simulate, ...) are not ours to check
        if not isinstance(values, dict):
            raise CampaignError(source, section, "expected a mapping")
        for key, value in values.items():
            if key not in params[section]:
                raise CampaignError(source, f"{section}.{key}", f"unknown parameter; known: {sorted(params[section])}")
            params[section][key] = value
    return params


def load_params(path: str | Path | None) -> dict:
    """Read a params.yaml (or None for defaults) and merge it over the defaults."""
    if path is None:
        return merge_params(None)
    path = Path(path)
    if not path.is_file():
        raise CampaignError(path, None, "parameters file not found")
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError:
        raise CampaignError(path, None, "not valid YAML") from None
    return merge_params(doc, str(path))
