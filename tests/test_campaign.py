"""campaign.yaml validation: every bad input names the file and the field."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from shakecam.campaign import load_campaign
from shakecam.errors import CampaignError

GOOD = {
    "name": "alu3f-chirp-01",
    "tag_family": "tag25h9",
    "tag_size_mm": 30.0,
    "cameras": {
        "cam1": {"video": "videos/cam1.mp4",
                 "intrinsics": {"fx": 1745.0, "fy": 1745.0, "cx": 960.0, "cy": 540.0,
                                "distortion": [0.01, 0.0, 0.0, 0.0, 0.0]},
                 "exposure_s": 0.00606, "rolling_shutter_readout_s": 0.0},
        "cam2": {"video": "videos/cam2.mp4", "intrinsics": {"fx": 1700, "fy": 1700, "cx": 950, "cy": 530}},
    },
    "sync": {"reference": "cam1", "method": "audio"},
    "rest_window_s": [0.0, 1.0],
    "reference_tags": {"10": [-150.0, -80.0, 0.0], "11": [-50.0, -80.0, 0.0], "12": [50.0, -80.0, 0.0],
                       "13": [150.0, -150.0, 0.0]},
    "tracked_tags": {"0": {"label": "F3-left", "level": 3}, "6": {"label": "base-left", "level": 0}},
    "motion_plane": {"point": [0.0, -101.0, 0.0], "normal": [0.0, 2.0, 0.0]},
}


def write(tmp_path, doc):
    (tmp_path / "videos").mkdir(exist_ok=True)
    for cam in ("cam1", "cam2"):
        (tmp_path / "videos" / f"{cam}.mp4").write_bytes(b"\0")
    (tmp_path / "campaign.yaml").write_text(yaml.safe_dump(doc))
    return tmp_path


def test_good_campaign_loads(tmp_path):
    c = load_campaign(write(tmp_path, GOOD))
    assert c.camera_names == ["cam1", "cam2"]
    assert c.cameras["cam1"].K[0, 0] == 1745.0 and c.cameras["cam1"].dist[0] == 0.01
    assert c.cameras["cam2"].exposure_s == 0.0 and np.all(c.cameras["cam2"].dist == 0)
    assert c.expected_ids == {0, 6, 10, 11, 12, 13}
    assert c.levels == [0, 3]
    np.testing.assert_allclose(c.motion_plane_normal, [0, 1, 0])
    assert c.sync_reference == "cam1" and c.sync_method == "audio"


@pytest.mark.parametrize("method", ["motion", "auto", "none"])
def test_sync_methods_beyond_audio_load(tmp_path, method):
    c = load_campaign(write(tmp_path, _mutate("sync.method", method)))
    assert c.sync_method == method


def test_unknown_sync_method_lists_the_known(tmp_path):
    with pytest.raises(CampaignError, match="must be one of audio, motion, auto, none, got 'clap'"):
        load_campaign(write(tmp_path, _mutate("sync.method", "clap")))


def _mutate(path, value):
    doc = copy.deepcopy(GOOD)
    node = doc
    keys = path.split(".")
    for k in keys[:-1]:
        node = node[k]
    if value is KeyError:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return doc


@pytest.mark.parametrize("path,value,field", [
    ("tag_family", "tag99h1", "tag_family"),
    ("cameras.cam1.video", "videos/missing.mp4", "cameras.cam1.video"),
    ("cameras.cam1.intrinsics.fx", "big", "cameras.cam1.intrinsics.fx"),
    ("cameras.cam2.intrinsics.cy", KeyError, "cameras.cam2.intrinsics.cy"),
    ("cameras.cam1.exposure_s", 6.06, "cameras.cam1.exposure_s"),
    ("sync.reference", "cam9", "sync.reference"),
    ("sync.method", "clap", "sync.method"),
    ("rest_window_s", [1.0, 0.5], "rest_window_s"),
    ("reference_tags", {"10": [0, 0, 0], "11": [1, 0, 0], "12": [2, 0, 0]}, "reference_tags"),
    ("reference_tags", {"10": [0, 0, 0], "11": [1, 0, 0], "12": [2, 0, 0], "13": [3, 0, 0]}, "reference_tags"),
    ("tracked_tags.0.level", "top", "tracked_tags.0.level"),
    ("motion_plane.normal", [0, 0, 0], "motion_plane.normal"),
    ("name", "bad name!", "name"),
    ("cameras", {}, "cameras"),
])
def test_bad_input_names_file_and_field(tmp_path, path, value, field):
    root = write(tmp_path, _mutate(path, value))
    with pytest.raises(CampaignError) as exc:
        load_campaign(root)
    msg = str(exc.value)
    assert str(root / "campaign.yaml") in msg
    assert exc.value.field == field, msg
    assert "\n" not in msg


def test_missing_campaign_yaml(tmp_path):
    with pytest.raises(CampaignError, match="campaign.yaml not found"):
        load_campaign(tmp_path)


def test_invalid_yaml(tmp_path):
    (tmp_path / "campaign.yaml").write_text("name: [unclosed\n")
    with pytest.raises(CampaignError, match="not valid YAML"):
        load_campaign(tmp_path)
