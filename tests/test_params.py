"""Parameters: typed sections checked once, when loaded (shakecam.params)."""

from __future__ import annotations

import pytest

from shakecam.errors import CampaignError
from shakecam.params import DEFAULT_PARAMS, SECTIONS, load_params, merge_params, section_params


@pytest.mark.parametrize("overrides, field", [
    ({"sync": {"max_offset_s": "60"}}, "sync.max_offset_s"),
    ({"sync": {"refine_with_motion": 1}}, "sync.refine_with_motion"),
    ({"sync": {"audio_window_s": 0.0}}, "sync.audio_window_s"),
    ({"measure": {"min_views": 1}}, "measure.min_views"),
    ({"measure": {"max_interp_gap_frames": 1.5}}, "measure.max_interp_gap_frames"),
    ({"metrics": {"windows": [["mild", 3.0, 2.0]]}}, "metrics.windows"),
    ({"metrics": {"windowz": "auto"}}, "metrics.windowz"),
    ({"sysid": {"segment": "quiet"}}, "sysid.segment"),
    ({"sysid": {"segment": [5.0, 2.0]}}, "sysid.segment"),
    ({"sysid": {"methods": ["fft"]}}, "sysid.methods"),
    ({"sysid": {"n_modes": 0}}, "sysid.n_modes"),
    ({"sysid": {"f_range_hz": [30.0, 1.0]}}, "sysid.f_range_hz"),
    ({"sysid": {"free_threshold": 0.1}}, "sysid.free_threshold"),  # a constant now, not a parameter
])
def test_a_bad_parameter_names_the_file_and_key(overrides, field):
    with pytest.raises(CampaignError) as e:
        merge_params(overrides, "params.yaml")
    assert str(e.value).startswith(f"params.yaml: {field}: "), str(e.value)


def test_defaults_come_from_the_sections_and_values_pass_through():
    for name, cls in SECTIONS.items():
        assert section_params(merge_params(None), name) == cls()
    p = merge_params({"measure": {"max_interp_error_px": None, "min_views": 3},
                      "metrics": {"windows": [["mild", 1, 2.5]]}})
    assert section_params(p, "measure").max_interp_error_px is None and section_params(p, "measure").min_views == 3
    assert section_params(p, "metrics").windows == [["mild", 1, 2.5]]
    assert DEFAULT_PARAMS["sync"]["max_offset_s"] == 60.0


def test_the_projects_params_yaml_loads():
    from pathlib import Path

    p = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    for name in SECTIONS:
        section_params(p, name)


def test_the_methods_the_parameters_know_are_the_library_s():
    from shakecam import sysid
    from shakecam.params import SYSID_METHODS

    assert SYSID_METHODS == sysid.METHODS


def test_the_detect_and_restore_defaults_agree_with_their_configs():
    """DEFAULT_PARAMS' detect and restore sections repeat DetectorConfig's and RestoreConfig's
    defaults (params.py stays free of the detector's imports): they must not drift apart."""
    from dataclasses import asdict

    from shakecam.detect import DetectorConfig
    from shakecam.restore import RestoreConfig

    for section, config in (("detect", DetectorConfig()), ("restore", RestoreConfig())):
        fields = asdict(config)
        for key, value in DEFAULT_PARAMS[section].items():
            if key in fields:
                got = list(fields[key]) if isinstance(fields[key], tuple) else fields[key]
                assert got == value, (section, key, value, got)
