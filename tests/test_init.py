"""`shakecam init` (shakecam.scaffold) and the placeholder check of campaign.yaml.

On tests/data/tiny-independent's two videos (640x360, 4 s): the proposed reference and tracked
ids are the scene's (truth/scene.json roles), the scaffold fails validation naming every
placeholder, and once filled from the real campaign.yaml it validates. About 10 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pytest
import yaml

from shakecam.campaign import PLACEHOLDER, load_campaign, placeholder_fields
from shakecam.errors import CampaignError
from shakecam.scaffold import (_container_facts, display_up_vector, init_campaign, parse_shutter_s,
                               split_planes)
from shakecam.steps.validate import validate_inputs

TINY = Path(__file__).parent / "data" / "tiny-independent"
VIDEOS = [TINY / "videos" / "cam1.mp4", TINY / "videos" / "cam2.mp4"]


@pytest.fixture(scope="module")
def scaffold(tmp_path_factory):
    out = tmp_path_factory.mktemp("init") / "lab-test"
    file, proposal = init_campaign(VIDEOS, out)
    return file, proposal


@pytest.fixture(scope="module")
def scene():
    return json.loads((TINY / "truth" / "scene.json").read_text())


def test_init_proposes_the_scenes_reference_and_tracked_ids(scaffold, scene):
    file, p = scaffold
    roles = {int(k): v["role"] for k, v in scene["tags"].items()}
    assert p.tag_family == scene["tag_family"]
    assert p.reference_ids == sorted(i for i, r in roles.items() if r == "reference")
    assert p.tracked_ids == sorted(i for i, r in roles.items() if r == "tracked")
    assert p.unclassified_ids == []
    for cam in p.cameras:
        assert cam.ids_seen == sorted(roles)  # every tag is in view of both cameras at the start
        assert cam.plane_separation_deg == pytest.approx(90.0, abs=5.0)  # table vs face: at right angles
    # the file says the same
    doc = yaml.safe_load(file.read_text())
    assert doc["reference_tags"] == p.reference_ids
    assert sorted(int(k) for k in doc["tracked_tags"]) == p.tracked_ids
    assert "motion_plane" not in doc
    assert doc["sync"] == {"reference": "cam1", "method": "audio"}  # both videos have audio
    assert doc["cameras"]["cam1"]["intrinsics"]["cx"] == pytest.approx(319.5)
    assert doc["cameras"]["cam2"]["intrinsics"]["image_size"] == [640, 360]
    assert (file.parent / doc["cameras"]["cam2"]["video"]).resolve() == VIDEOS[1].resolve()


def test_init_rest_window_lies_where_every_camera_sees_the_structure_at_rest(scaffold, scene):
    _, p = scaffold
    truth_sync = json.loads((TINY / "truth" / "sync.json").read_text())
    # the audio placed cam2's start on cam1's clock
    assert p.sync_offsets_s["cam2"] == pytest.approx(truth_sync["cam2"]["offset_s"], abs=0.005)
    lo, hi = p.rest_window_s
    last_start = max(s["offset_s"] for s in truth_sync.values())
    assert lo >= last_start  # every camera is recording
    assert hi <= scene["timeline_s"]["excitation_start"]  # before the table moves
    assert hi - lo >= 0.2  # truth's rest window is 0.36 s long


def test_scaffold_fails_validation_naming_every_placeholder(scaffold):
    file, _ = scaffold
    expected = ["tag_size_mm"]
    for cam in ("cam1", "cam2"):
        expected += [f"cameras.{cam}.intrinsics.fx", f"cameras.{cam}.intrinsics.fy",
                     f"cameras.{cam}.intrinsics.distortion", f"cameras.{cam}.exposure_s",
                     f"cameras.{cam}.rolling_shutter_readout_s"]
    expected += [f"tracked_tags.{i}.level" for i in range(6)]
    with pytest.raises(CampaignError) as exc:
        validate_inputs(file.parent)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(str(file))
    assert exc.value.field.split(", ") == expected
    assert f"{len(expected)} fields still marked {PLACEHOLDER}" in msg


def test_filled_scaffold_validates(scaffold):
    """Fill the placeholders from the real campaign.yaml: intrinsics through `shakecam calibrate`'s
    writer (the scaffold's comments must survive its round trip), the rest by hand."""
    from shakecam.calibrate import BoardSpec, CalibrationResult, write_into_campaign

    file, _ = scaffold
    # the videos' relative paths hold from any folder beside the scaffold's
    work = file.parent.parent / "filled"
    work.mkdir(exist_ok=True)
    target = work / "campaign.yaml"
    target.write_text(file.read_text())
    real = yaml.safe_load((TINY / "campaign.yaml").read_text())
    for cam, c in real["cameras"].items():
        i = c["intrinsics"]
        result = CalibrationResult("pinhole", (640, 360), i["fx"], i["fy"], i["cx"], i["cy"], tuple(i["distortion"]),
                                   0.1, {k: 0.01 for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")},
                                   0.8, (0, 1, 2), (0.1, 0.1, 0.1), BoardSpec("checkerboard", 9, 6, 25.0))
        write_into_campaign(result, work, cam, "board.mp4")
    text = target.read_text()
    assert "# Reference tags: the tags on the plane seen most from above" in text  # comments kept
    doc = yaml.safe_load(text)
    doc["tag_size_mm"] = real["tag_size_mm"]
    for cam, c in real["cameras"].items():
        doc["cameras"][cam]["exposure_s"] = c["exposure_s"]
        doc["cameras"][cam]["rolling_shutter_readout_s"] = c["rolling_shutter_readout_s"]
    for k, v in real["tracked_tags"].items():
        doc["tracked_tags"][k]["level"] = v["level"]
    assert placeholder_fields(doc) == []
    target.write_text(yaml.safe_dump(doc, sort_keys=False))
    c = validate_inputs(work)
    assert c.reference_survey and c.motion_plane_estimated
    assert sorted(c.reference_tags) == sorted(int(k) for k in real["reference_tags"])
    assert {t: tt.level for t, tt in c.tracked_tags.items()} == {int(k): v["level"] for k, v in
                                                                 real["tracked_tags"].items()}
    assert c.cameras["cam2"].K[0, 0] == pytest.approx(real["cameras"]["cam2"]["intrinsics"]["fx"])
    assert c.cameras["cam1"].image_size == (640, 360)


def test_placeholders_are_reported_all_at_once_before_any_other_check(tmp_path):
    doc = {"name": "bad name!", "tag_family": "tag25h9", "tag_size_mm": PLACEHOLDER,
           "cameras": {"cam1": {"video": "videos/missing.mp4", "intrinsics": {"fx": "TODO", "fy": 600.0}}},
           "rest_window_s": [0.0, PLACEHOLDER],
           "tracked_tags": {"3": {"label": "x", "level": " TODO "}}}
    (tmp_path / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(CampaignError) as exc:
        load_campaign(tmp_path)  # the bad name and the missing video come later
    fields = ["tag_size_mm", "cameras.cam1.intrinsics.fx", "rest_window_s[1]", "tracked_tags.3.level"]
    assert exc.value.field == ", ".join(fields)
    assert str(exc.value) == (f"{tmp_path / 'campaign.yaml'}: {', '.join(fields)}: 4 fields still marked TODO: "
                              "fill them in (the comment beside each in campaign.yaml says how; docs/filming.md)")
    assert placeholder_fields({"a": "TODO later", "b": ["todo"]}) == []  # only the exact marker


def test_init_refuses_to_replace_a_campaign(scaffold):
    file, _ = scaffold
    with pytest.raises(CampaignError, match="already exists"):
        init_campaign(VIDEOS, file.parent)


def test_display_rotation_from_the_container(tmp_path):
    """A phone held upright stores its frames sideways with a display matrix: init reads it."""
    path = tmp_path / "rot.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        s.set_display_rotation(-90)  # PyAV: counter-clockwise degrees; -90 = a quarter turn clockwise
        for i in range(3):
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.full((48, 64, 3), 40 * i, np.uint8), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    assert _container_facts(path) == (90, None)
    # turned a quarter clockwise for display: the stored frame's left edge is shown on top
    np.testing.assert_allclose(display_up_vector(90), [-1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(display_up_vector(0), [0.0, -1.0], atol=1e-12)


def test_shutter_time_parsing():
    assert parse_shutter_s("1/250") == pytest.approx(0.004)
    assert parse_shutter_s("0.002 s") == pytest.approx(0.002)
    assert parse_shutter_s("auto") is None
    assert parse_shutter_s("2") is None  # not a shutter time


def test_one_plane_gives_no_vote():
    rng = np.random.default_rng(0)
    n = {i: v / np.linalg.norm(v) for i, v in enumerate(np.array([0.0, -0.7, -0.7]) + 0.05 * rng.normal(size=(8, 3)))}
    scores, sep = split_planes(n, np.array([0.0, -1.0, 0.0]))
    assert scores == {} and sep < 25.0


def test_cli_init_then_validate_without_prefect_or_torch(tmp_path):
    import os
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "from-cli"
    code = (
        "import sys; from flows.cli import main; "
        f"rc = main(['init', {str(VIDEOS[0])!r}, {str(VIDEOS[1])!r}, '--out', {str(out)!r}]); "
        f"rc2 = main(['validate', {str(out)!r}]); "
        "heavy = [m for m in ('prefect', 'torch') if m in sys.modules]; "
        "print('RC', rc, rc2, 'HEAVY', heavy)"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(repo)})
    assert "RC 0 2 HEAVY []" in proc.stdout, proc.stdout + proc.stderr
    assert "reference tags (table): [10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21]" in proc.stdout
    assert "17 fields still marked TODO" in proc.stderr


def test_one_camera_needs_coordinates_and_a_motion_plane(tmp_path):
    """One camera cannot survey its reference tags: their coordinates and the motion plane are TODO."""
    file, p = init_campaign(VIDEOS[:1], tmp_path / "one")
    assert p.sync_method == "none" and p.reference_ids == list(range(10, 22)) and p.tracked_ids == list(range(6))
    doc = yaml.safe_load(file.read_text())
    assert doc["reference_tags"] == {str(i): PLACEHOLDER for i in range(10, 22)}
    fields = placeholder_fields(doc)
    assert "reference_tags.10" in fields and "motion_plane" in fields
    assert p.rest_window_s[1] <= 0.955  # truth: the excitation starts at 0.955 s on cam1's clock


def test_a_camera_without_audio_is_proposed_auto_sync(tmp_path):
    """cam2's video stream copied without its audio: sync.method auto (audio where there is some, the
    table motion for cam2), and the rest window flagged as assuming the cameras started together."""
    silent = tmp_path / "cam2.mp4"
    with av.open(str(VIDEOS[1])) as src, av.open(str(silent), "w") as dst:
        stream = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                dst.mux(packet)
    file, p = init_campaign([VIDEOS[0], silent], tmp_path / "camp")
    assert p.sync_method == "auto"
    doc = yaml.safe_load(file.read_text())
    assert doc["sync"] == {"reference": "cam1", "method": "auto"}
    assert any("no audio in cam2" in w and "started together" in w for w in p.warnings), p.warnings
