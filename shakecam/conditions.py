"""Conditions of a campaign that shakecam cannot handle, or handles only by assumption: each
one a sentence for metrics.json's ``warnings`` and the top of the report, never a silent number.

A warning says what was assumed or left out and what the user can do about it.
"""

from __future__ import annotations

import math

from .campaign import Campaign

#: the audio and motion drifts disagree when they differ by more than this many standard
#: deviations of the difference (both estimates' stds in quadrature): 3 sigma, a chance of
#: 0.3 % for two right estimates of the same drift (the sync step's own verdict, sync.json's
#: details.agreement, is read where there is one: shakecam.sync.DISAGREEMENT_SIGMAS, the same)
DRIFT_DISAGREEMENT_SIGMAS = 3.0
#: a camera synchronised by the table motion whose correlation peak has less confidence than
#: this (shakecam.sync.MotionOffset.confidence: a second lobe above 3/4 of the peak) may be a
#: period of a steady motion off
MIN_MOTION_CONFIDENCE = 0.5


def campaign_conditions(campaign: Campaign, camera_timing: dict | None = None) -> list[str]:
    """What campaign.yaml leaves out that the measurement needs and the footage did not give.

    ``camera_timing``: metrics.json's block of that name (shakecam.camera_timing.camera_timing_summary:
    per camera the exposure and readout used and where each came from); left out, whatever
    campaign.yaml leaves out counts as assumed."""
    from .camera_timing import MAX_READOUT_STD_S, camera_timing_summary

    timing = camera_timing if camera_timing is not None else camera_timing_summary(campaign, {}, {})
    out = []
    for name, cam in campaign.cameras.items():
        t = timing.get(name) or {}
        if cam.exposure_given and cam.exposure_s <= 0:
            out.append(f"camera {name}: exposure_s is 0: the blur of a moving tag cannot be predicted, so tags lost "
                       "to motion blur are not restored by deconvolution; set the shutter time")
        elif not cam.exposure_given and t.get("exposure_from") != "estimated":
            why = (t.get("exposure_estimate") or {}).get("not_estimable")
            out.append(f"camera {name}: exposure_s not given" + (f" and not estimable from the footage ({why})"
                                                                  if why else "") +
                       ": the blur of a moving tag cannot be predicted, so tags lost to motion blur are not "
                       "restored by deconvolution, and positions are not corrected to mid-exposure; set the "
                       "shutter time")
        if not cam.readout_given:
            est = t.get("readout_estimate") or {}
            std = t.get("rolling_shutter_readout_std_s")
            if t.get("readout_from") != "estimated":
                why = est.get("not_estimable")
                out.append(f"camera {name}: rolling_shutter_readout_s not given" +
                           (f" and not estimable from the footage ({why})" if why else "") +
                           ": a global shutter is assumed; phones and action cameras read out over 10-30 ms, which "
                           "mistimes each row by up to that (write 0 for a global shutter)")
            elif std is not None and std > MAX_READOUT_STD_S:
                out.append(f"camera {name}: rolling_shutter_readout_s not given; the footage gives "
                           f"{1e3 * t['rolling_shutter_readout_s']:.1f} +- {1e3 * std:.1f} ms only, so rows are "
                           f"mistimed by up to ~{1e3 * std:.1f} ms (more tags at other heights of the image, "
                           "or the readout written in campaign.yaml, would pin it down)")
    if len(campaign.cameras) > 1 and campaign.sync_method == "none":
        out.append("sync.method is none: the cameras are taken to have started together with equal clocks "
                   "(offset 0, drift 0); their records are misaligned by however far apart they started")
    return out


def video_conditions(infos: dict[str, dict]) -> list[str]:
    """What the videos' time stamps say (the detect step's frame_times facts)."""
    out = []
    for name, info in infos.items():
        f = info.get("frame_times") or {}
        what = [f"{f['n_dropped_frames']} dropped frames (after frames {f['dropped_after_frames'][:5]}"
                f"{', ...' if len(f['dropped_after_frames']) > 5 else ''})"] if f.get("n_dropped_frames") else []
        if f.get("variable_frame_rate"):
            what.append(f"a variable frame rate (intervals {1e3 * f['frame_interval_min_s']:.1f}-"
                        f"{1e3 * f['frame_interval_max_s']:.1f} ms)")
        if what:
            out.append(f"camera {name}: {' and '.join(what)}: every frame is timed by the file's time stamps "
                       f"(resolution {1e6 * f['time_base_s']:.0f} us), not by its index")
    return out


def sync_conditions(sync: dict, spans_s: dict[str, list[float]]) -> list[str]:
    """What the sync step could not settle or only assumed, per camera (sync.json): audio and table
    motion that disagree, a camera synchronised by the motion because its audio is missing or weak,
    a drift the record does not pin down, a refinement that failed; ``spans_s``: each camera's record
    [start, end) on the reference clock."""
    out = []
    for name, s in sync.items():
        details = s.get("details") or {}
        audio, motion = details.get("audio"), details.get("motion")
        t0, t1 = spans_s.get(name, (0.0, 0.0))
        if s.get("audio_fallback"):
            out.append(f"camera {name}: {s['audio_fallback']}: synchronised by the table motion alone "
                       f"(offset {s['offset_s']:.6f} s, drift {s['drift_ppm']:.2f} ppm)")
        if s.get("low_audio_confidence"):
            out.append(f"camera {name}: {s['low_audio_confidence']} and the audio's offset was used"
                       + (" (the table motion gave none)" if s.get("motion_failed") else
                          "; sync.method auto would use the table motion instead"))
        if s.get("motion_failed"):
            out.append(f"camera {name}: the table-motion refinement failed ({s['motion_failed']}): the audio's "
                       "offset is kept, off by the difference of the acoustic paths (~2.9 ms per metre)")
        if s.get("method") == "motion" and s.get("confidence", 1.0) < MIN_MOTION_CONFIDENCE:
            out.append(f"camera {name}: the table motion's correlation peak is ambiguous (confidence "
                       f"{s['confidence']:.2f} < {MIN_MOTION_CONFIDENCE:g}): the offset may be a period of the "
                       "motion off; record a motion that does not repeat (a chirp, a tap) or use the audio")
        if s.get("drift_undetermined"):
            std = s.get("drift_std_ppm") or float("nan")
            out.append(f"camera {name}: the table motion pins the clock drift down only to +-{std:.1f} ppm "
                       f"(+-{std * (t1 - t0) * 1e-3:.2f} ms over the record): a longer motion, or audio "
                       "(sync.method auto), would")
        cd = details.get("coarse_disagreement")
        if cd:
            out.append(f"camera {name}: the audio ({cd['audio_offset_s']:.4f} s) and the table motion "
                       f"({cd['motion_offset_s']:.4f} s) lock on offsets further apart than the refinement reaches; "
                       f"the fit from the {'motion' if s.get('method') == 'motion' else 'audio'} was used "
                       f"(rms {cd['motion_start_rms_mm'] if s.get('method') == 'motion' else cd['audio_start_rms_mm']:.4f}"
                       " mm)")
        agreement = details.get("agreement")
        if agreement is not None:
            off = agreement.get("offset") or {}
            if off.get("agree") is False:
                out.append(f"camera {name}: the audio offset and the table motion's differ by "
                           f"{1e3 * abs(off['difference_s']):.2f} ms, more than the acoustic paths can explain "
                           f"({1e3 * off['acoustic_path_bound_s']:.2f} ms: the cameras' distance / the speed of "
                           f"sound) plus {DRIFT_DISAGREEMENT_SIGMAS:g} stds ({1e3 * off['std_s']:.3f} ms): one "
                           "locked on a wrong peak (an echo, a repeated motion); the table motion's was used")
            dr = agreement.get("drift") or {}
            if dr.get("agree") is False:
                diff = abs(dr["difference_ppm"])
                out.append(f"camera {name}: the clock drift from the table motion ({motion['drift_ppm']:.2f} +- "
                           f"{motion['drift_std_ppm']:.2f} ppm) and from the audio ({audio['drift_ppm']:.2f} +- "
                           f"{audio['drift_std_ppm']:.2f} ppm) differ by {diff:.2f} ppm, {dr['sigmas']:.1f} times "
                           f"their combined std; the {s.get('drift_from', 'audio')}'s was used: "
                           f"{diff * (t1 - t0) * 1e-3:.2f} ms apart by the end of the record if it is wrong")
            continue
        if not (audio and motion):
            continue
        # a sync.json written before the step compared the two itself
        diff = motion["drift_ppm"] - audio["drift_ppm"]
        std = math.hypot(motion.get("drift_std_ppm") or 0.0, audio.get("drift_std_ppm") or 0.0)
        if std > 0 and math.isfinite(std) and abs(diff) > DRIFT_DISAGREEMENT_SIGMAS * std:
            out.append(f"camera {name}: the clock drift from the table motion ({motion['drift_ppm']:.2f} ppm) "
                       f"and from the audio ({audio['drift_ppm']:.2f} ppm) differ by {abs(diff):.2f} ppm, "
                       f"{abs(diff) / std:.1f} times their combined std; the motion's was used: "
                       f"{abs(diff) * (t1 - t0) * 1e-3:.2f} ms apart by the end of the record if it is wrong")
    return out


def pose_conditions(poses: dict) -> list[str]:
    """A camera that moved during the record (poses.json's ``camera_motion``, shakecam/camera_motion.py):
    when, how far, how it was handled, and what the re-posing could not settle."""
    from .camera_motion import MAX_SEGMENT_RMS_PX, MIN_SEGMENT_FRAMES

    out = []
    for name, p in poses.items():
        cm = p.get("camera_motion") or {}
        segments = p.get("segments") or []
        for i, c in enumerate(cm.get("changes", [])):
            after = segments[i + 1] if i + 1 < len(segments) else {}
            gap = c["first_frame_after"] - c["last_frame_before"] - 1
            still = after.get("n_frames_table_still", 0)
            how = (f"from its {still} frames with the table still" if still >= MIN_SEGMENT_FRAMES else
                   f"from its {after.get('n_frames', '?')} frames during the motion (the table's X told apart from "
                   "the camera's turn by the reference tags' perspective)")
            out.append(f"camera {name} moved at {c['time_s']:.3f} s (between frames {c['last_frame_before']} and "
                       f"{c['first_frame_after']}): its image shifted by {math.hypot(*c['shift_px']):.2f} px "
                       f"({c['shift_px'][0]:+.2f}, {c['shift_px'][1]:+.2f}) and turned {c['roll_deg']:+.3f} deg; "
                       f"the frames after it are measured in a pose re-solved {how}"
                       + (f"; {gap} frames of the transition are left out" if gap > 0 else "")
                       + ". Fix the camera's mount; a tag fixed to the floor or a wall would measure such a move "
                         "directly")
            rms = after.get("reprojection_rms_px")
            if isinstance(rms, (int, float)) and rms > MAX_SEGMENT_RMS_PX:
                out.append(f"camera {name}: after its move at {c['time_s']:.3f} s the reference tags fit a turn of "
                           f"the camera about its centre only to {rms:.2f} px rms (> {MAX_SEGMENT_RMS_PX:g}): it was "
                           "displaced too, and its measurement after the move is less accurate than before")
        if cm.get("change_in_rest_window"):
            out.append(f"camera {name} moved inside the rest window: its rest positions mix two poses, so its "
                       "pose and every displacement it measures are off by part of the move; choose a rest window "
                       "the camera held still through")
    return out


def modal_conditions(modal_summary: dict) -> list[str]:
    """Modes a method picked that the record cannot show (metrics.json's ``modal`` entry,
    shakecam.modal.modal_summary): named with their reason, never given as results."""
    out = []
    for method, r in modal_summary.items():
        if r.get("error"):
            out.append(f"sysid {method}: could not run: {r['error']}")
        for m in r.get("not_identified", []):
            f = m.get("frequency_hz")
            at = f" (picked at {f:.3f} Hz)" if isinstance(f, (int, float)) else ""
            out.append(f"sysid {method}: mode {m['mode']} not identified{at}: {m.get('reason')}")
    return out
