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
    ({"detect": {"subpixel": "ecc"}}, "detect.subpixel"),
    ({"detect": {"min_decision_margin": -1.0}}, "detect.min_decision_margin"),
    ({"detect": {"full_frame_every": 30}}, "detect.full_frame_every"),  # DetectorConfig's own now
    ({"restore": {"methods": ["gan"]}}, "restore.methods"),
    ({"restore": {"methods": ["deconv", "deconv"]}}, "restore.methods"),
    ({"restore": {"ablation": "yes"}}, "restore.ablation"),
    ({"restore": {"deblur_model": ""}}, "restore.deblur_model"),
    ({"restore": {"wiener_k": [0.01]}}, "restore.wiener_k"),  # a constant of shakecam/restore.py now
    ({"restore": {"all_lengths": True}}, "restore.all_lengths"),  # deleted: measured no better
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


def test_the_detect_and_restore_sections_are_the_library_s():
    """The pipeline's detector is DetectorConfig's defaults but for params.yaml detect, whose
    defaults DetectorConfig takes from DetectParams (one home); the restoration methods the
    parameters know are shakecam.restore's."""
    from shakecam import restore
    from shakecam.detect import DetectorConfig
    from shakecam.params import RESTORE_METHODS, DetectParams

    assert DetectorConfig.from_params("tag25h9", DetectParams()) == DetectorConfig(family="tag25h9")
    c = DetectorConfig.from_params("tag36h11", DetectParams(min_decision_margin=40.0, subpixel="none"))
    assert (c.family, c.min_decision_margin, c.subpixel) == ("tag36h11", 40.0, "none")
    assert RESTORE_METHODS == restore.METHODS
