"""Conditions shakecam cannot handle become warnings (shakecam.conditions)."""

from __future__ import annotations

import shutil

import yaml

from conftest import DATA
from shakecam.campaign import load_campaign
from shakecam.conditions import campaign_conditions, modal_conditions, sync_conditions, video_conditions


def test_unknown_readout_exposure_and_no_sync_are_warned(tmp_path):
    camp = tmp_path / "tiny"
    shutil.copytree(DATA / "tiny-independent", camp)
    assert campaign_conditions(load_campaign(camp)) == []  # readout 0 written: a global shutter
    doc = yaml.safe_load((camp / "campaign.yaml").read_text())
    del doc["cameras"]["cam1"]["rolling_shutter_readout_s"]
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc))
    w = campaign_conditions(load_campaign(camp))
    assert len(w) == 1 and w[0].startswith("camera cam1: rolling_shutter_readout_s not given"), w
    doc["cameras"]["cam1"]["rolling_shutter_readout_s"] = 0.012
    doc["cameras"]["cam2"]["exposure_s"] = 0.0
    doc["sync"]["method"] = "none"
    (camp / "campaign.yaml").write_text(yaml.safe_dump(doc))
    w = campaign_conditions(load_campaign(camp))
    assert len(w) == 2 and "cam2: exposure_s" in w[0] and w[1].startswith("sync.method is none"), w


def test_audio_and_motion_drift_disagreeing_beyond_their_stds_is_warned():
    # the case: audio 67.19 ppm, motion 17.05 +- 3.65 ppm over a 40 s record
    sync = {"cam1": {"offset_s": 0.0, "drift_ppm": 0.0},
            "cam2": {"offset_s": 0.1, "drift_ppm": 17.05, "details": {
                "audio": {"drift_ppm": 67.19, "drift_std_ppm": 0.3},
                "motion": {"drift_ppm": 17.05, "drift_std_ppm": 3.65}}}}
    w = sync_conditions(sync, {"cam1": [0.0, 40.0], "cam2": [0.1, 40.1]})
    assert len(w) == 1 and "50.14 ppm" in w[0] and "2.01 ms" in w[0], w
    sync["cam2"]["details"]["motion"]["drift_ppm"] = 66.0  # within 3 std: agree
    assert sync_conditions(sync, {"cam2": [0.0, 40.0]}) == []
    del sync["cam2"]["details"]["audio"]["drift_std_ppm"]  # unknown audio std: the motion's alone
    sync["cam2"]["details"]["motion"]["drift_ppm"] = 17.05
    assert len(sync_conditions(sync, {"cam2": [0.0, 40.0]})) == 1


def test_dropped_frames_and_a_variable_frame_rate_are_warned():
    facts = {"time_base_s": 1 / 90000, "n_dropped_frames": 3, "dropped_after_frames": [19, 59],
             "frame_interval_min_s": 0.0262, "frame_interval_max_s": 0.0982, "variable_frame_rate": True}
    w = video_conditions({"cam1": {"frame_times": {**facts, "n_dropped_frames": 0, "variable_frame_rate": False}},
                          "cam2": {"frame_times": facts}, "cam3": {}})
    assert len(w) == 1 and w[0].startswith("camera cam2: 3 dropped frames (after frames [19, 59]) and a variable"), w
    assert "11 us" in w[0]


def test_modes_not_identified_are_warned():
    summary = {"fdd": {"frequencies_hz": [5.6], "not_identified": [
                   {"mode": 2, "frequency_hz": 16.2, "reason": "below the noise floor"}]},
               "sobi": {"frequencies_hz": [], "not_identified": [], "error": "record too short"}}
    assert modal_conditions(summary) == ["sysid fdd: mode 2 not identified (picked at 16.200 Hz): below the noise floor",
                                         "sysid sobi: could not run: record too short"]


def test_sync_fallbacks_and_disagreements_are_warned():
    """sync.json's own verdicts (details.agreement, the fallback flags) become one sentence each."""
    motion = {"drift_ppm": 12.0, "drift_std_ppm": 2.0}
    audio = {"drift_ppm": 30.0, "drift_std_ppm": 0.5, "offset_s": 0.3}
    sync = {
        "cam1": {"offset_s": 0.0, "drift_ppm": 0.0, "method": "reference"},
        "cam2": {"offset_s": 0.31, "drift_ppm": 30.0, "method": "audio+motion", "drift_from": "audio", "details": {
            "audio": audio, "motion": motion,
            "agreement": {"offset": {"difference_s": -0.01, "acoustic_path_bound_s": 0.002, "std_s": 1e-4,
                                     "allowed_s": 0.0023, "agree": False},
                          "drift": {"difference_ppm": -18.0, "std_ppm": 2.06, "sigmas": 8.7, "agree": False}}}},
        "cam3": {"offset_s": 1.2, "drift_ppm": -40.0, "drift_std_ppm": 60.0, "method": "motion", "confidence": 0.3,
                 "audio_fallback": "audio confidence 0.31 < 0.5", "drift_undetermined": True},
        "cam4": {"offset_s": 0.5, "drift_ppm": 3.0, "method": "audio", "confidence": 0.2,
                 "low_audio_confidence": "audio confidence 0.20 < 0.5"},
    }
    w = sync_conditions(sync, {"cam2": [0.0, 10.0], "cam3": [0.0, 4.0]})
    assert len(w) == 6, w
    assert w[0].startswith("camera cam2: the audio offset and the table motion's differ by 10.00 ms, more than")
    assert "the clock drift from the table motion (12.00 +- 2.00 ppm)" in w[1] and "the audio's was used" in w[1]
    assert w[2] == ("camera cam3: audio confidence 0.31 < 0.5: synchronised by the table motion alone "
                    "(offset 1.200000 s, drift -40.00 ppm)")
    assert w[3].startswith("camera cam3: the table motion's correlation peak is ambiguous (confidence 0.30")
    assert w[4].startswith("camera cam3: the table motion pins the clock drift down only to +-60.0 ppm (+-0.24 ms")
    assert w[5] == ("camera cam4: audio confidence 0.20 < 0.5 and the audio's offset was used; sync.method auto "
                    "would use the table motion instead")


def test_a_camera_that_moved_is_warned_with_when_and_how_far():
    from shakecam.conditions import pose_conditions

    seg = {"n_frames": 121, "n_frames_table_still": 16, "reprojection_rms_px": 0.07}
    poses = {"cam1": {"camera_motion": {"moved": False, "changes": []}, "segments": [seg]},
             "cam2": {"camera_motion": {"moved": True, "change_in_rest_window": False, "changes": [
                 {"time_s": 4.0042, "last_frame_before": 109, "first_frame_after": 112, "shift_px": [1.59, -1.2],
                  "roll_deg": 0.098, "image_motion_px": 1.95, "sigmas": 155.0}]}, "segments": [seg, seg]},
             "cam3": {}}  # a poses.json written before the segments
    w = pose_conditions(poses)
    assert len(w) == 1, w
    assert w[0].startswith("camera cam2 moved at 4.004 s (between frames 109 and 112): its image shifted by 1.99 px "
                           "(+1.59, -1.20) and turned +0.098 deg"), w
    assert "16 frames with the table still" in w[0] and "2 frames of the transition are left out" in w[0], w
    poses["cam2"]["segments"][1] = {**seg, "n_frames_table_still": 0, "reprojection_rms_px": 0.9}
    poses["cam2"]["camera_motion"]["change_in_rest_window"] = True
    w = pose_conditions(poses)
    assert len(w) == 3 and "during the motion" in w[0] and "0.90 px rms" in w[1] and "inside the rest window" in w[2], w
