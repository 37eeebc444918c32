"""The sync step: clock offsets and drifts (sync.json) and camera poses (poses.json)."""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from .. import clocks
from ..camera_motion import camera_motion, steady_detections, still_table_x
from ..camera_timing import detected_exposure_s, retimed
from ..campaign import load_campaign
from ..errors import CampaignError
from ..io import write_json
from ..layout import ResultsLayout, read_raw_detections
from ..measure import fit_pose, table_motion
from ..params import section_params
from ..readout import campaign_readouts
from ..survey import campaign_with_surveyed_reference

log = logging.getLogger(__name__)

#: fewer table-motion samples (frames with >= 2 reference tags) than this in a camera or the
#: reference: the motion cannot be fitted (a fit has 4 parameters, and the spline needs runs)
MIN_MOTION_SAMPLES = 50


def _finite_or_none(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def _rest_mask(det: pd.DataFrame, offset_s: float, drift_ppm: float, rest_window_s) -> np.ndarray:
    t = clocks.to_reference_s(det["tau_s"].to_numpy(), offset_s, drift_ppm)
    return (t >= rest_window_s[0]) & (t <= rest_window_s[1])


def _audio_details(est) -> dict:
    return {"offset_s": float(est.offset_s), "drift_ppm": float(est.drift_ppm), "confidence": float(est.confidence),
           # NaN (fewer than 3 windows): unknown
           "offset_std_s": _finite_or_none(est.offset_std_s), "drift_std_ppm": _finite_or_none(est.drift_std_ppm)}


def _motion_details(ms) -> dict:
    return {"offset_s": float(ms.offset_s), "drift_ppm": float(ms.drift_ppm), "rms_mm": float(ms.rms_mm),
            "n_samples": int(ms.n_samples), "shift_std_s": _finite_or_none(ms.shift_std_s),
            "drift_std_ppm": _finite_or_none(ms.drift_std_ppm), "timing_std_s": _finite_or_none(ms.timing_std_s),
            "white_shift_std_s": _finite_or_none(ms.white_shift_std_s),
            "timing_error_s": list(ms.timing_error_s), "scale": _finite_or_none(ms.scale),
            "n_outliers": int(ms.n_outliers)}


# ------------------------------------------------------------------------------------------- sync
def sync_step(campaign_dir, results_dir, params: dict) -> tuple[Path, Path]:
    """Clock offsets and drifts of every camera (sync.json) and camera poses (poses.json).

    sync.method (docs/sync.md):

    - ``audio``: audio cross-correlation against sync.reference (offset below one sample, drift
      from windows), then the sub-frame refinement from the table motion every camera sees
      (removes the acoustic path differences that audio alone cannot; sync.refine_with_motion);
    - ``motion``: no audio: the table motion's offset over the whole plausible range
      (image motion of the base tags, then the table's X once the poses are known), then the
      same refinement, drift included;
    - ``auto``: per camera, ``audio`` where the camera and the reference have audio with a
      confidence of at least sync.min_audio_confidence, else ``motion``;
    - ``none``: offset 0, drift 0.

    Per camera, sync.json says which gave the offset and the drift and why, both estimates with
    their stds where both exist, and whether they agree (shakecam.conditions turns a
    disagreement into a warning).

    A readout campaign.yaml leaves out is estimated on that sync from the tags' time shifts by image
    row (shakecam.readout; sync.json's ``readout_estimate``), the camera's rows retimed with it and
    the whole sync done again on them.
    """
    campaign = load_campaign(campaign_dir)
    layout = ResultsLayout(results_dir)
    dets, infos = read_raw_detections(campaign, layout)
    sync, poses, survey, motion = _synchronise(campaign, dets, infos, params)
    # readouts campaign.yaml leaves out: estimated on this sync, the time stamps redone, synced again
    readouts, not_estimable = campaign_readouts(campaign, dets, infos, sync)
    if readouts:
        exposure = detected_exposure_s(campaign, infos)
        dets = {name: retimed(d, infos[name], exposure[name], readouts[name].applied_s) if name in readouts else d
                for name, d in dets.items()}
        sync, poses, survey, motion = _synchronise(campaign, dets, infos, params)
        for name, est in readouts.items():
            sync[name]["readout_estimate"] = est.to_json()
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


def _synchronise(campaign, dets: dict[str, pd.DataFrame], infos: dict[str, dict], params: dict):
    """sync_step's work on the time stamps ``dets`` carry: (sync.json's dict, camera -> PoseFit, the survey,
    camera -> CameraMotion). ``dets`` is left as it is (the watch below steadies a copy)."""
    dets = dict(dets)
    from ..sync import (DISAGREEMENT_SIGMAS, acoustic_path_bound_s, choose_drift, estimate_audio_sync,
                        estimate_motion_offset, image_motion, motion_timing_error_s, refine_sync_with_motion)
    from ..video import probe_video, read_audio

    ref = campaign.sync_reference
    method = campaign.sync_method
    sp = section_params(params, "sync")
    others = [n for n in campaign.cameras if n != ref]
    file = campaign.root / "campaign.yaml"
    sync = {name: {"offset_s": 0.0, "drift_ppm": 0.0, "confidence": 1.0} for name in campaign.cameras}
    details: dict[str, dict] = {name: {} for name in campaign.cameras}
    sync[ref].update(method="reference", reason="the reference clock")
    for name in others:
        sync[name].update(method="none", reason="sync.method is none: offset 0, drift 0 assumed")
    active = method != "none" and bool(others)

    # ---- 1. audio
    audio: dict = {}
    no_audio: dict[str, str] = {}  # camera -> why it has no audio estimate (auto)
    if active and method in ("audio", "auto"):
        has_audio = {name: probe_video(cam.video).has_audio for name, cam in campaign.cameras.items()}
        missing = [n for n in campaign.cameras if not has_audio[n]]
        if method == "audio" and missing:
            # an explicit request for audio that cannot be met: an error that names the fix, not a
            # guess (auto would fall back to the motion for these cameras, and say so)
            raise CampaignError(campaign.cameras[missing[0]].video, "audio",
                                f"camera {missing[0]} has no audio track but sync.method is audio: write "
                                "sync.method: auto (audio where there is some, the table motion elsewhere) "
                                "or motion (the table motion alone)")
        if has_audio[ref]:
            ref_audio = read_audio(campaign.cameras[ref].video)
            for name in others:
                if not has_audio[name]:
                    no_audio[name] = "no audio track"
                    continue
                a = read_audio(campaign.cameras[name].video)
                # drift needs several windows: on a short record, shorter windows (>= 1 s)
                shortest_s = min(len(ref_audio.samples) / ref_audio.rate_hz, len(a.samples) / a.rate_hz)
                window_s = float(min(sp.audio_window_s, max(1.0, shortest_s / 6.0)))
                try:
                    audio[name] = estimate_audio_sync(ref_audio.samples, ref_audio.rate_hz, ref_audio.start_s,
                                                      a.samples, a.rate_hz, a.start_s,
                                                      max_offset_s=sp.max_offset_s, window_s=window_s)
                except ValueError as exc:
                    if method == "audio":
                        raise CampaignError(campaign.cameras[name].video, "audio", str(exc)) from None
                    no_audio[name] = f"audio not usable ({exc})"
                    continue
                est = audio[name]
                details[name]["audio"] = _audio_details(est)
                log.info("audio sync %s: offset %.6f s, drift %.1f ppm, confidence %.2f", name, est.offset_s,
                         est.drift_ppm, est.confidence)
        else:
            for name in others:
                no_audio[name] = f"the reference camera {ref} has no audio track"

    # ---- 2. where each camera starts: audio, or the base tags' image motion (no pose needed)
    start: dict[str, tuple[float, float, str]] = {}  # camera -> (offset, drift, "audio" | "motion")
    why_used: dict[str, str] = {}  # camera -> why its start was chosen, for sync.json's reason
    if active:
        base_tags = list(set(campaign.reference_tags) | {t for t, v in campaign.tracked_tags.items() if v.level == 0})

        def img(name):
            d = dets[name][dets[name]["tag_id"].isin(base_tags)]
            return image_motion(d["frame"], d["tag_id"], d["u"], d["v"], d["tau_s"])

        ref_img = img(ref) if method in ("motion", "auto") else None
        for name in others:
            est = audio.get(name)
            if method == "audio":
                start[name] = (est.offset_s, est.drift_ppm, "audio")
                sync[name].update(method="audio", confidence=float(est.confidence),
                                  reason="sync.method is audio: the audio's offset and drift")
                why_used[name] = "sync.method is audio"
                if est.confidence < sp.min_audio_confidence:  # a warning (shakecam.conditions)
                    sync[name]["low_audio_confidence"] = (f"audio confidence {est.confidence:.2f} < "
                                                          f"{sp.min_audio_confidence:g}")
                continue
            if method == "auto" and est is not None and est.confidence >= sp.min_audio_confidence:
                start[name] = (est.offset_s, est.drift_ppm, "audio")
                why_used[name] = f"audio confidence {est.confidence:.2f} >= {sp.min_audio_confidence:g}"
                sync[name].update(method="audio", confidence=float(est.confidence),
                                  reason=f"{why_used[name]}: the audio's offset and drift")
            if method == "motion":
                why = "sync.method is motion"
            elif name in start:
                continue  # good audio; the table's motion checks it below
            elif est is not None:
                why = f"audio confidence {est.confidence:.2f} < {sp.min_audio_confidence:g}"
            else:
                why = no_audio.get(name, "no audio estimate")
            try:
                coarse = estimate_motion_offset(*ref_img, *img(name), max_offset_s=sp.max_offset_s, signed=False)
            except ValueError as exc:
                if est is not None:  # auto, weak audio and no motion: the audio, said so
                    start[name] = (est.offset_s, est.drift_ppm, "audio")
                    why_used[name] = f"{why}, but the table motion gives no offset ({exc})"
                    sync[name].update(method="audio", confidence=float(est.confidence), motion_failed=str(exc),
                                      low_audio_confidence=why, reason=f"{why_used[name]}: the audio's anyway")
                    continue
                raise CampaignError(file, "sync.method", f"camera {name}: {why}, and the table motion gives no "
                                                         f"offset: {exc}") from None
            details[name]["motion_coarse"] = {"image": coarse.details_json_dict()}
            start[name] = (coarse.offset_s, 0.0, "motion")
            why_used[name] = why
            sync[name].update(method="motion", confidence=float(coarse.confidence),
                              reason=f"{why}: the table motion's offset and drift")
            if method == "auto":
                sync[name]["audio_fallback"] = why  # a warning (shakecam.conditions)

    # ---- 3. poses (reference tags listed without coordinates: surveyed from the rest window)
    def sync_now():
        out = {name: dict(sync[name]) for name in campaign.cameras}
        for name, (off, dr, _) in start.items():
            out[name]["offset_s"], out[name]["drift_ppm"] = off, dr
        return out

    def poses_for(s_all, names=None):
        out = {}
        for name in names or campaign.cameras:
            cam, s = campaign.cameras[name], s_all[name]
            rest = _rest_mask(dets[name], s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
            try:
                out[name] = fit_pose(dets[name], rest, campaign.reference_tags, cam.K, cam.dist, camera_name=name,
                                     model=cam.distortion_model)
            except ValueError as exc:
                raise CampaignError(file, "rest_window_s", str(exc)) from None
        return out

    campaign, survey = campaign_with_surveyed_reference(campaign, dets, sync_now())
    poses = poses_for(sync_now())

    # ---- 3b. each camera watched over the whole record: a camera knocked during the test steps to
    # another pose (shakecam/camera_motion.py). Its later frames are read in its rest pose from here on,
    # so the table motion of the refinement below does not step with it; a camera that never moved
    # keeps its detections as they are (the same object: nothing downstream changes)
    raw_dets = dict(dets)
    motion: dict = {}

    def watch(s_all, final=False):
        if not sp.camera_motion:  # the rest pose throughout, as asked
            return
        for name in campaign.cameras:
            d, s = raw_dets[name], s_all[name]
            rest = _rest_mask(d, s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
            motion[name] = camera_motion(d, rest, campaign.reference_tags, poses[name].camera, infos[name]["fps"],
                                         int(infos[name]["n_frames"]))
            dets[name] = steady_detections(d, motion[name], poses[name].camera)
        if not final:
            return
        # a moved camera's later poses again, with the table's X fixed where the other cameras see the
        # table still: free, the table's X and the turn that mimics it share the tags' errors (0.05 px
        # of the lab's 2 px bump); fixed, the turn is within 0.01 px (docs/measurement.md)
        moved = [n for n in campaign.cameras if motion[n].moved]
        if moved and len(campaign.cameras) > 1:
            still = {}
            for other in campaign.cameras:
                d, s = dets[other], s_all[other]
                t_ref = clocks.to_reference_s(d["tau_s"].to_numpy(), s["offset_s"], s["drift_ppm"])
                rest = (t_ref >= campaign.rest_window_s[0]) & (t_ref <= campaign.rest_window_s[1])
                tt, xx = table_motion(d, t_ref, rest, poses[other].camera, campaign.reference_tags)
                tt_rest = (tt >= campaign.rest_window_s[0]) & (tt <= campaign.rest_window_s[1])
                still[other] = still_table_x(tt, xx, tt_rest)
            for name in moved:
                s = s_all[name]

                def x_at(tau, name=name, s=s):
                    t = clocks.to_reference_s(np.asarray(tau, float), s["offset_s"], s["drift_ppm"])
                    xs = np.array([still[o](t) for o in campaign.cameras if o != name])
                    with np.errstate(invalid="ignore"), warnings.catch_warnings():
                        warnings.simplefilter("ignore", RuntimeWarning)  # no other camera sees it still: NaN
                        return np.nanmean(xs, axis=0)

                d = raw_dets[name]
                rest = _rest_mask(d, s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
                motion[name] = camera_motion(d, rest, campaign.reference_tags, poses[name].camera, infos[name]["fps"],
                                             int(infos[name]["n_frames"]), table_x_at=x_at)
                dets[name] = steady_detections(d, motion[name], poses[name].camera)
        for name in campaign.cameras:
            for c in motion[name].changes:
                log.warning("camera %s moved between frames %d and %d: %.2f px (shift %s px, roll %.3f deg)", name,
                            c.last_frame_before, c.first_frame_after, c.image_motion_px, np.round(c.shift_px, 2),
                            c.roll_deg)

    watch(sync_now())

    # what each camera has so far: kept where the refinement below cannot run
    for name, (off, dr, source) in start.items():
        sync[name]["offset_s"], sync[name]["drift_ppm"] = float(off), float(dr)
        est = audio.get(name)
        if source == "audio" and est is not None:
            sync[name].update(offset_std_s=_finite_or_none(est.offset_std_s),
                              drift_std_ppm=_finite_or_none(est.drift_std_ppm), offset_from="audio",
                              drift_from="audio")

    refine = active and (method != "audio" or sp.refine_with_motion)
    if refine:
        def motion_of(name, s):
            d = dets[name]
            return table_motion(d, d["tau_s"].to_numpy(), _rest_mask(d, s["offset_s"], s["drift_ppm"],
                                                                     campaign.rest_window_s),
                                poses[name].camera, campaign.reference_tags)

        rt, rx = motion_of(ref, sync[ref])
        centre = {name: -p.camera.R.T @ p.camera.t for name, p in poses.items()}
        for name in others:
            ct, cx = motion_of(name, sync_now()[name])
            offset0, drift0, source = start[name]
            if len(ct) < MIN_MOTION_SAMPLES or len(rt) < MIN_MOTION_SAMPLES:
                if source == "motion":
                    raise CampaignError(file, "sync.method", f"camera {name}: only {min(len(ct), len(rt))} frames "
                                        f"with >= 2 reference tags (need {MIN_MOTION_SAMPLES}) for the table motion")
                log.warning("camera %s: too few table-motion samples to refine the sync", name)
                sync[name]["motion_failed"] = f"only {min(len(ct), len(rt))} table-motion samples"
                continue
            # 3a. the table's X (one sign for every camera) over the whole offset range: the image
            # motion's sign is each camera's own, so its peak may be a half period off
            try:
                coarse = estimate_motion_offset(rt, rx, ct, cx, max_offset_s=sp.max_offset_s, signed=True)
            except ValueError as exc:
                coarse = None
                details[name].setdefault("motion_coarse", {})["table_error"] = str(exc)
            if coarse is not None:
                details[name].setdefault("motion_coarse", {})["table"] = coarse.details_json_dict()
                if source == "motion":
                    offset0 = coarse.offset_s
                    start[name] = (offset0, drift0, source)
                    sync[name]["confidence"] = float(coarse.confidence)
                    # the pose's rest window on the new offset
                    poses.update(poses_for(sync_now(), [name]))
                    ct, cx = motion_of(name, sync_now()[name])
            kw = dict(max_shift_s=sp.max_motion_shift_s,
                      timing_error_s=motion_timing_error_s(1.0 / infos[ref]["fps"], 1.0 / infos[name]["fps"]))
            try:
                ms = refine_sync_with_motion(rt, rx, ct, cx, offset0, drift0, **kw)
                if source == "audio" and coarse is not None and abs(coarse.offset_s - offset0) > sp.max_motion_shift_s:
                    # the audio and the motion lock on offsets further apart than the refinement
                    # reaches: fit from both, keep the one the table motions agree with best
                    alt = refine_sync_with_motion(rt, rx, ct, cx, coarse.offset_s, drift0, **kw)
                    details[name]["coarse_disagreement"] = {
                        "audio_offset_s": float(offset0), "motion_offset_s": float(coarse.offset_s),
                        "audio_start_rms_mm": float(ms.rms_mm), "motion_start_rms_mm": float(alt.rms_mm)}
                    if method == "auto" and alt.rms_mm < ms.rms_mm:
                        why_used[name] = (f"the audio's offset is {offset0 - coarse.offset_s:+.4f} s from the table "
                                          "motion's, which fits the reference camera's motion better (rms "
                                          f"{alt.rms_mm:.4f} vs {ms.rms_mm:.4f} mm)")
                        ms, source = alt, "motion"
                        start[name] = (coarse.offset_s, drift0, source)
                        sync[name].update(method="motion", confidence=float(coarse.confidence),
                                          audio_fallback=why_used[name])
            except ValueError as exc:
                if source == "motion":
                    raise CampaignError(file, "sync.method", f"camera {name}: the table motion cannot be fitted: "
                                                             f"{exc}") from None
                log.warning("camera %s: motion refinement failed (%s); audio sync kept", name, exc)
                sync[name]["motion_failed"] = str(exc)
                continue
            details[name]["motion"] = _motion_details(ms)
            est = audio.get(name)
            use_audio = source == "audio"
            if use_audio:
                choice = choose_drift(est.drift_ppm, est.drift_std_ppm, ms.drift_ppm, ms.drift_std_ppm,
                                      sp.max_drift_std_ppm)
            else:
                choice = choose_drift(None, None, ms.drift_ppm, ms.drift_std_ppm, sp.max_drift_std_ppm)
            final = ms
            if choice.drift_ppm != ms.drift_ppm:
                # the offset on the drift chosen: refitted with the drift fixed; its std adds the
                # drift's, carried from where the samples are (tau_mean) back to tau = 0
                final = refine_sync_with_motion(rt, rx, ct, cx, ms.offset_s, choice.drift_ppm, fit_drift=False, **kw)
            offset_std = (float(np.hypot(final.shift_std_s, final.tau_mean_s * choice.drift_std_ppm * 1e-6))
                          if final is not ms else float(ms.shift_std_s))
            sync[name].update(offset_s=float(final.offset_s), drift_ppm=float(choice.drift_ppm),
                              offset_std_s=_finite_or_none(offset_std),
                              drift_std_ppm=_finite_or_none(choice.drift_std_ppm),
                              offset_from="motion", drift_from=choice.source)
            sync[name]["method"] = "audio+motion" if use_audio else "motion"
            if use_audio:
                what = ("the audio's offset refined below a frame by the table motion (which removes the acoustic "
                        f"path); drift: {choice.reason}")
            else:
                what = (f"offset and drift from the table motion (correlated over +-{sp.max_offset_s:g} s, refined "
                        "below a frame)")
            sync[name]["reason"] = f"{why_used[name]}: {what}"
            if not use_audio and choice.drift_std_ppm > sp.max_drift_std_ppm:
                sync[name]["drift_undetermined"] = True  # a warning (shakecam.conditions)
            # ---- agreement of the two estimates, where both exist
            if est is not None:
                bound = acoustic_path_bound_s(float(np.linalg.norm(centre[name] - centre[ref])))
                agreement = {}
                a_std = est.offset_std_s if np.isfinite(est.offset_std_s) else 0.0
                std = float(np.hypot(a_std, offset_std))
                diff = float(est.offset_s - final.offset_s)
                allowed = bound + DISAGREEMENT_SIGMAS * std
                agreement["offset"] = {"difference_s": diff, "allowed_s": allowed, "acoustic_path_bound_s": bound,
                                       "std_s": std, "agree": bool(abs(diff) <= allowed)}
                if np.isfinite(choice.sigmas) or np.isfinite(choice.difference_ppm):
                    agreement["drift"] = {"difference_ppm": _finite_or_none(choice.difference_ppm),
                                          "std_ppm": _finite_or_none(np.hypot(est.drift_std_ppm, ms.drift_std_ppm)),
                                          "sigmas": _finite_or_none(choice.sigmas),
                                          "agree": choice.agree}
                details[name]["agreement"] = agreement
            log.info("sync %s (%s): offset %.6f s +- %.1e, drift %.2f +- %.2f ppm", name, sync[name]["method"],
                     final.offset_s, offset_std, choice.drift_ppm, choice.drift_std_ppm)
    elif active:
        for name in start:
            sync[name]["reason"] += " (sync.refine_with_motion is off)"
    if active:
        poses = poses_for(sync)
    watch(sync, final=True)  # on the final clocks and poses

    for name in sync:
        if details[name]:
            sync[name]["details"] = details[name]
    return sync, poses, survey, motion
