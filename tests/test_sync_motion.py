"""The sync step without audio (sync.method motion), with audio where it is good (auto), and
what it says where audio and motion disagree, on the simulator's smoke campaign against its truth.

Figures of docs/sync.md ("Measured"), smoke seed 0: motion alone offset +0.044 ms, drift -98 ppm
(stated +-0.20 ms, +-71 ppm: 2.4 s of chirp do not pin a drift down); auto -0.149 ms, -0.6 ppm
(stated +-0.14 ms, +-0.9 ppm). The bounds below are about twice those.
"""

from __future__ import annotations

import json
import shutil

import pytest
import yaml

from shakecam.conditions import sync_conditions
from shakecam.errors import CampaignError
from shakecam.params import load_params_file
from shakecam.steps import STEPS

from conftest import REPO

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke_detections(smoke_campaign, tmp_path_factory):
    """The smoke campaign's raw detections (the detect step, both cameras)."""
    res = tmp_path_factory.mktemp("sync-motion") / "detect"
    params = load_params_file(str(REPO / "params.yaml"))
    for cam in ("cam1", "cam2"):
        STEPS["detect"].load()(smoke_campaign, res, cam, params, progress=False)
    return res / "stages" / "detect"


def _campaign_copy(smoke_campaign, tmp_path, method, strip_audio=()):
    """campaign.yaml with sync.method ``method`` beside the smoke campaign's files; the cameras in
    ``strip_audio`` get a copy of their video without its audio track."""
    from shakecam.simulate.writer import copy_without_audio

    camp = tmp_path / "camp"
    camp.mkdir()
    for sub in ("truth", "reference"):
        (camp / sub).symlink_to(smoke_campaign / sub)
    (camp / "videos").mkdir()
    for video in (smoke_campaign / "videos").iterdir():
        if video.stem in strip_audio:
            copy_without_audio(video, camp / "videos" / video.name)
        else:
            (camp / "videos" / video.name).symlink_to(video)
    doc = yaml.safe_load((smoke_campaign / "campaign.yaml").read_text())
    doc["sync"]["method"] = method
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return camp


def _run_sync(camp, detections, tmp_path):
    res = tmp_path / "res"
    (res / "stages").mkdir(parents=True)
    (res / "stages" / "detect").symlink_to(detections)
    STEPS["sync"].load()(camp, res, load_params_file(str(REPO / "params.yaml")))
    return json.loads((res / "sync.json").read_text())


def _errors(sync, camp):
    truth = json.loads((camp / "truth" / "sync.json").read_text())["cam2"]
    s = sync["cam2"]
    return s["offset_s"] - truth["offset_s"], s["drift_ppm"] - truth["drift_ppm"]


def test_motion_alone_without_audio(smoke_campaign, smoke_detections, tmp_path):
    """No audio track at all (both videos remuxed without it): the table motion finds the 0.35 s
    offset over the whole +-60 s range and refines it below a frame; its stated stds cover the
    errors; the short chirp leaves the drift undetermined, and the warnings say so."""
    camp = _campaign_copy(smoke_campaign, tmp_path, "motion", strip_audio=("cam1", "cam2"))
    sync = _run_sync(camp, smoke_detections, tmp_path)
    s = sync["cam2"]
    assert s["method"] == "motion" and s["offset_from"] == "motion" and s["drift_from"] == "motion"
    assert s["reason"].startswith("sync.method is motion: offset and drift from the table motion")
    assert sync["cam1"]["method"] == "reference"
    e_off, e_drift = _errors(sync, camp)
    assert abs(e_off) < 0.2e-3, e_off  # the bound; measured +0.044 ms
    assert abs(e_drift) < 200.0, e_drift  # measured -98 ppm
    assert abs(e_off) < 2.5 * s["offset_std_s"] and abs(e_drift) < 2.5 * s["drift_std_ppm"]
    coarse = s["details"]["motion_coarse"]
    assert abs(coarse["image"]["offset_s"] - 0.35) < 0.02 and abs(coarse["table"]["offset_s"] - 0.35) < 0.01
    assert "audio" not in s["details"] and "agreement" not in s["details"]
    assert s.get("drift_undetermined") is True
    w = sync_conditions(sync, {"cam1": [0.0, 4.3], "cam2": [0.35, 4.3]})
    assert len(w) == 1 and w[0].startswith("camera cam2: the table motion pins the clock drift down only"), w


def test_auto_with_audio_and_with_a_camera_without(smoke_campaign, smoke_detections, tmp_path):
    """auto with audio: the audio's drift (the motion's agrees with it), the offset from the table
    motion; auto where cam2 has no audio track: the motion alone, said in sync.json and the
    warnings; audio where cam2 has none: an error that names auto and motion."""
    camp = _campaign_copy(smoke_campaign, tmp_path, "auto")
    sync = _run_sync(camp, smoke_detections, tmp_path)
    s = sync["cam2"]
    assert s["method"] == "audio+motion" and s["drift_from"] == "audio+motion" and s["offset_from"] == "motion"
    assert s["reason"].startswith("audio confidence 1.00 >= 0.5: the audio's offset refined")
    e_off, e_drift = _errors(sync, camp)
    # the offset from the structure's tags (the table's alone: -0.149 ms); measured +0.5 us, -0.6 ppm
    assert abs(e_off) < 0.05e-3 and abs(e_drift) < 2.0, (e_off, e_drift)
    assert abs(e_off) < 2.5 * s["offset_std_s"] and abs(e_drift) < 2.5 * s["drift_std_ppm"]
    st = s["details"]["structure"]
    assert st["used"] and s["reason"].endswith("tracked tags"), s["reason"]
    assert sum(t["used"] for t in st["tags"].values()) >= 4 and abs(st["offset_s"] - s["offset_s"]) < 1e-12
    agreement = s["details"]["agreement"]
    assert agreement["offset"]["agree"] and agreement["drift"]["agree"]
    # the audio's offset is off by the acoustic paths (~0.3 ms here), within their bound
    assert 0.1e-3 < abs(agreement["offset"]["difference_s"]) < agreement["offset"]["acoustic_path_bound_s"]
    assert sync_conditions(sync, {"cam2": [0.35, 4.3]}) == []

    no_audio = tmp_path / "no-audio"
    no_audio.mkdir()
    camp = _campaign_copy(smoke_campaign, no_audio, "auto", strip_audio=("cam2",))
    sync = _run_sync(camp, smoke_detections, no_audio)
    s = sync["cam2"]
    assert s["method"] == "motion" and s["audio_fallback"] == "no audio track"
    assert s["reason"].startswith("no audio track: offset and drift from the table motion")
    e_off, _ = _errors(sync, camp)
    assert abs(e_off) < 0.2e-3
    w = sync_conditions(sync, {"cam2": [0.35, 4.3]})
    assert any(x.startswith("camera cam2: no audio track: synchronised by the table motion alone") for x in w), w

    camp.joinpath("campaign.yaml").write_text(camp.joinpath("campaign.yaml").read_text().replace("auto", "audio"))
    shutil.rmtree(no_audio / "res")
    with pytest.raises(CampaignError, match="has no audio track but sync.method is audio.*auto.*motion"):
        _run_sync(camp, smoke_detections, no_audio)


def test_audio_and_motion_disagreeing_is_said(smoke_campaign, smoke_detections, tmp_path, monkeypatch):
    """An audio estimate 8 ms and 500 ppm off (an echo, a wrong sample rate), with its small stds:
    sync.json flags both disagreements, the warnings say which estimate was used (the table
    motion's drift on this 4 s record is only good to ~+-70 ppm: 40 ppm would agree)."""
    import shakecam.sync as sync_mod

    real = sync_mod.estimate_audio_sync

    def wrong(*args, **kwargs):
        est = real(*args, **kwargs)
        est.offset_s += 8e-3
        est.drift_ppm += 500.0
        return est

    monkeypatch.setattr(sync_mod, "estimate_audio_sync", wrong)
    camp = _campaign_copy(smoke_campaign, tmp_path, "auto")
    sync = _run_sync(camp, smoke_detections, tmp_path)
    s = sync["cam2"]
    agreement = s["details"]["agreement"]
    assert agreement["offset"]["agree"] is False and agreement["drift"]["agree"] is False
    assert s["drift_from"] == "audio" and "disagree" in s["reason"] and s["offset_from"] == "motion"
    w = sync_conditions(sync, {"cam2": [0.35, 4.3]})
    assert len(w) == 2, w
    assert "the audio offset and the table motion's differ by" in w[0]
    assert "the clock drift from the table motion" in w[1] and "the audio's was used" in w[1]


def test_a_failed_refinement_keeps_the_audio_and_says_so(smoke_campaign, smoke_detections, tmp_path, monkeypatch):
    """The table-motion fit failing under audio: the audio's offset and drift, with their stds,
    and a warning that the offset is off by the acoustic paths."""
    import shakecam.sync as sync_mod

    def fails(*args, **kwargs):
        raise ValueError("the camera signal does not follow the reference")

    monkeypatch.setattr(sync_mod, "refine_sync_with_motion", fails)
    camp = _campaign_copy(smoke_campaign, tmp_path, "audio")
    sync = _run_sync(camp, smoke_detections, tmp_path)
    s = sync["cam2"]
    assert s["method"] == "audio" and s["offset_from"] == "audio" and s["offset_s"] == s["details"]["audio"]["offset_s"]
    assert s["offset_std_s"] > 0 and "motion_failed" in s
    e_off, e_drift = _errors(sync, camp)
    assert 0.1e-3 < abs(e_off) < 3e-3 and abs(e_drift) < 3.0  # the acoustic path's error
    w = sync_conditions(sync, {"cam2": [0.35, 4.3]})
    assert len(w) == 1 and "the table-motion refinement failed" in w[0], w
