"""A campaign's cameras on one clock: which estimate each camera gets, and why (the sync step's decisions).

:mod:`shakecam.sync` holds the estimators (the audio's cross-correlation, the table motion's
offset and its sub-frame refinement, the drift's choice); this module decides, per camera, which
of them run and which result is kept (docs/sync.md), in four phases on one pass over the record:

1. **audio** (``sync.method`` audio or auto): each camera's soundtrack against the reference's;
2. **start**: where each camera's clock starts: the audio's, or the base tags' image motion
   (no pose needed) where the method is motion, or auto finds no usable audio;
3. **poses**: the reference tags surveyed where campaign.yaml lists them without coordinates, each
   camera's rest pose, and each camera watched over the whole record (a knocked camera's later
   frames are read in its rest pose, :mod:`shakecam.camera_motion`);
4. **refinement** by the table motion every camera sees (below a frame, drift included), the
   drift chosen between the audio's and the motion's, and the two compared where both exist.

The poses and the watch are then redone on the final clocks. :func:`synchronise_campaign` is one
such pass on the time stamps the detections carry; the sync step runs it again after a readout
campaign.yaml leaves out has been estimated and the rows retimed.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import clocks
from .camera_motion import CameraMotion, camera_motion, steady_detections, still_table_x
from .campaign import Campaign
from .errors import CampaignError
from .measure import PoseFit, fit_pose, table_motion
from .params import section_params
from .survey import campaign_with_surveyed_reference

log = logging.getLogger(__name__)

__all__ = ["MIN_MOTION_SAMPLES", "CampaignSync", "synchronise_campaign"]

#: fewer table-motion samples (frames with >= 2 reference tags) than this in a camera or the
#: reference: the motion cannot be fitted (a fit has 4 parameters, and the spline needs runs)
MIN_MOTION_SAMPLES = 50


@dataclass
class CampaignSync:
    """One pass's result: sync.json's dict, camera -> rest pose, the survey (or None), camera -> its watch."""

    sync: dict[str, dict]
    poses: dict[str, PoseFit]
    survey: dict | None
    motion: dict[str, CameraMotion]


def _finite_or_none(x) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def rest_mask(det: pd.DataFrame, offset_s: float, drift_ppm: float, rest_window_s) -> np.ndarray:
    """The rows of ``det`` in the rest window, on the clock (offset, drift) given."""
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


def synchronise_campaign(campaign: Campaign, dets: dict[str, pd.DataFrame], infos: dict[str, dict],
                         params: dict) -> CampaignSync:
    """Clock offsets and drifts, rest poses and camera watches of every camera, on the time stamps ``dets`` carry.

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

    Per camera, the sync dict says which gave the offset and the drift and why, both estimates with
    their stds where both exist, and whether they agree (shakecam.conditions turns a
    disagreement into a warning). ``dets`` is left as it is (the watch steadies copies).

    Raises
    ------
    CampaignError
        What the campaign asks cannot be done (audio asked of a camera without any; no table motion
        where the motion is the only estimate; a rest window without a pose), naming campaign.yaml's field.
    """
    p = _Pass(campaign, dets, infos, section_params(params, "sync"))
    if p.active:
        if p.method in ("audio", "auto"):
            p.estimate_audio()
        p.choose_starts()
    p.campaign, p.survey = campaign_with_surveyed_reference(p.campaign, p.dets, p.sync_now())
    p.poses = p.poses_for(p.sync_now())
    p.watch(p.sync_now())
    p.keep_starts()
    if p.active and (p.method != "audio" or p.sp.refine_with_motion):
        p.refine_by_table_motion()
    elif p.active:
        for name in p.start:
            p.sync[name]["reason"] += " (sync.refine_with_motion is off)"
    if p.active:
        p.poses = p.poses_for(p.sync)
    p.watch(p.sync, final=True)  # on the final clocks and poses
    for name in p.sync:
        if p.details[name]:
            p.sync[name]["details"] = p.details[name]
    return CampaignSync(p.sync, p.poses, p.survey, p.motion)


class _Pass:
    """The state of one synchronisation pass, built up phase by phase (see the module's docstring)."""

    def __init__(self, campaign: Campaign, dets: dict[str, pd.DataFrame], infos: dict[str, dict], sp):
        self.campaign, self.infos, self.sp = campaign, infos, sp
        self.dets = dict(dets)  # steadied per camera by the watch; the caller's dict is left as it is
        self.raw_dets = dict(dets)  # what the watch reads, pass after pass
        self.ref = campaign.sync_reference
        self.method = campaign.sync_method
        self.others = [n for n in campaign.cameras if n != self.ref]
        self.file = campaign.root / "campaign.yaml"
        self.sync = {name: {"offset_s": 0.0, "drift_ppm": 0.0, "confidence": 1.0} for name in campaign.cameras}
        self.details: dict[str, dict] = {name: {} for name in campaign.cameras}
        self.sync[self.ref].update(method="reference", reason="the reference clock")
        for name in self.others:
            self.sync[name].update(method="none", reason="sync.method is none: offset 0, drift 0 assumed")
        self.active = self.method != "none" and bool(self.others)
        self.audio: dict = {}
        self.no_audio: dict[str, str] = {}  # camera -> why it has no audio estimate (auto)
        self.start: dict[str, tuple[float, float, str]] = {}  # camera -> (offset, drift, "audio" | "motion")
        self.why_used: dict[str, str] = {}  # camera -> why its start was chosen, for sync.json's reason
        self.poses: dict[str, PoseFit] = {}
        self.survey = None
        self.motion: dict[str, CameraMotion] = {}

    # ---- 1. audio
    def estimate_audio(self) -> None:
        from .sync import estimate_audio_sync
        from .video import probe_video, read_audio

        campaign, sp, ref = self.campaign, self.sp, self.ref
        has_audio = {name: probe_video(cam.video).has_audio for name, cam in campaign.cameras.items()}
        missing = [n for n in campaign.cameras if not has_audio[n]]
        if self.method == "audio" and missing:
            # an explicit request for audio that cannot be met: an error that names the fix, not a
            # guess (auto would fall back to the motion for these cameras, and say so)
            raise CampaignError(campaign.cameras[missing[0]].video, "audio",
                                f"camera {missing[0]} has no audio track but sync.method is audio: write "
                                "sync.method: auto (audio where there is some, the table motion elsewhere) "
                                "or motion (the table motion alone)")
        if not has_audio[ref]:
            for name in self.others:
                self.no_audio[name] = f"the reference camera {ref} has no audio track"
            return
        ref_audio = read_audio(campaign.cameras[ref].video)
        for name in self.others:
            if not has_audio[name]:
                self.no_audio[name] = "no audio track"
                continue
            a = read_audio(campaign.cameras[name].video)
            # drift needs several windows: on a short record, shorter windows (>= 1 s)
            shortest_s = min(len(ref_audio.samples) / ref_audio.rate_hz, len(a.samples) / a.rate_hz)
            window_s = float(min(sp.audio_window_s, max(1.0, shortest_s / 6.0)))
            try:
                est = estimate_audio_sync(ref_audio.samples, ref_audio.rate_hz, ref_audio.start_s,
                                          a.samples, a.rate_hz, a.start_s,
                                          max_offset_s=sp.max_offset_s, window_s=window_s)
            except ValueError as exc:
                if self.method == "audio":
                    raise CampaignError(campaign.cameras[name].video, "audio", str(exc)) from None
                self.no_audio[name] = f"audio not usable ({exc})"
                continue
            self.audio[name] = est
            self.details[name]["audio"] = _audio_details(est)
            log.info("audio sync %s: offset %.6f s, drift %.1f ppm, confidence %.2f", name, est.offset_s,
                     est.drift_ppm, est.confidence)

    # ---- 2. where each camera starts: audio, or the base tags' image motion (no pose needed)
    def choose_starts(self) -> None:
        from .sync import estimate_motion_offset, image_motion

        campaign, sp, method, sync = self.campaign, self.sp, self.method, self.sync
        base_tags = list(set(campaign.reference_tags) | {t for t, v in campaign.tracked_tags.items() if v.level == 0})

        def img(name):
            d = self.dets[name][self.dets[name]["tag_id"].isin(base_tags)]
            return image_motion(d["frame"], d["tag_id"], d["u"], d["v"], d["tau_s"])

        ref_img = img(self.ref) if method in ("motion", "auto") else None
        for name in self.others:
            est = self.audio.get(name)
            if method == "audio":
                self.start[name] = (est.offset_s, est.drift_ppm, "audio")
                sync[name].update(method="audio", confidence=float(est.confidence),
                                  reason="sync.method is audio: the audio's offset and drift")
                self.why_used[name] = "sync.method is audio"
                if est.confidence < sp.min_audio_confidence:  # a warning (shakecam.conditions)
                    sync[name]["low_audio_confidence"] = (f"audio confidence {est.confidence:.2f} < "
                                                          f"{sp.min_audio_confidence:g}")
                continue
            if method == "auto" and est is not None and est.confidence >= sp.min_audio_confidence:
                self.start[name] = (est.offset_s, est.drift_ppm, "audio")
                self.why_used[name] = f"audio confidence {est.confidence:.2f} >= {sp.min_audio_confidence:g}"
                sync[name].update(method="audio", confidence=float(est.confidence),
                                  reason=f"{self.why_used[name]}: the audio's offset and drift")
            if method == "motion":
                why = "sync.method is motion"
            elif name in self.start:
                continue  # good audio; the table's motion checks it in the refinement
            elif est is not None:
                why = f"audio confidence {est.confidence:.2f} < {sp.min_audio_confidence:g}"
            else:
                why = self.no_audio.get(name, "no audio estimate")
            try:
                coarse = estimate_motion_offset(*ref_img, *img(name), max_offset_s=sp.max_offset_s, signed=False)
            except ValueError as exc:
                if est is not None:  # auto, weak audio and no motion: the audio, said so
                    self.start[name] = (est.offset_s, est.drift_ppm, "audio")
                    self.why_used[name] = f"{why}, but the table motion gives no offset ({exc})"
                    sync[name].update(method="audio", confidence=float(est.confidence), motion_failed=str(exc),
                                      low_audio_confidence=why, reason=f"{self.why_used[name]}: the audio's anyway")
                    continue
                raise CampaignError(self.file, "sync.method", f"camera {name}: {why}, and the table motion gives "
                                                              f"no offset: {exc}") from None
            self.details[name]["motion_coarse"] = {"image": coarse.details_json_dict()}
            self.start[name] = (coarse.offset_s, 0.0, "motion")
            self.why_used[name] = why
            sync[name].update(method="motion", confidence=float(coarse.confidence),
                              reason=f"{why}: the table motion's offset and drift")
            if method == "auto":
                sync[name]["audio_fallback"] = why  # a warning (shakecam.conditions)

    # ---- 3. poses (reference tags listed without coordinates: surveyed from the rest window)
    def sync_now(self) -> dict[str, dict]:
        """sync's dicts with each camera's start so far."""
        out = {name: dict(self.sync[name]) for name in self.campaign.cameras}
        for name, (off, dr, _) in self.start.items():
            out[name]["offset_s"], out[name]["drift_ppm"] = off, dr
        return out

    def poses_for(self, s_all: dict[str, dict], names=None) -> dict[str, PoseFit]:
        """Rest poses of ``names`` (every camera by default), their rest windows on the clocks ``s_all``."""
        out = {}
        for name in names or self.campaign.cameras:
            cam, s = self.campaign.cameras[name], s_all[name]
            rest = rest_mask(self.dets[name], s["offset_s"], s["drift_ppm"], self.campaign.rest_window_s)
            try:
                out[name] = fit_pose(self.dets[name], rest, self.campaign.reference_tags, cam.K, cam.dist,
                                     camera_name=name, model=cam.distortion_model)
            except ValueError as exc:
                raise CampaignError(self.file, "rest_window_s", str(exc)) from None
        return out

    # ---- 3b. each camera watched over the whole record: a camera knocked during the test steps to
    # another pose (shakecam/camera_motion.py). Its later frames are read in its rest pose from here on,
    # so the table motion of the refinement does not step with it; a camera that never moved keeps
    # its detections as they are (the same object: nothing downstream changes)
    def watch(self, s_all: dict[str, dict], final: bool = False) -> None:
        campaign, dets, raw_dets, poses, motion = self.campaign, self.dets, self.raw_dets, self.poses, self.motion
        if not self.sp.camera_motion:  # the rest pose throughout, as asked
            return
        for name in campaign.cameras:
            d, s = raw_dets[name], s_all[name]
            rest = rest_mask(d, s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
            motion[name] = camera_motion(d, rest, campaign.reference_tags, poses[name].camera,
                                         self.infos[name]["fps"], int(self.infos[name]["n_frames"]))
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
                rest = rest_mask(d, s["offset_s"], s["drift_ppm"], campaign.rest_window_s)
                motion[name] = camera_motion(d, rest, campaign.reference_tags, poses[name].camera,
                                             self.infos[name]["fps"], int(self.infos[name]["n_frames"]),
                                             table_x_at=x_at)
                dets[name] = steady_detections(d, motion[name], poses[name].camera)
        for name in campaign.cameras:
            for c in motion[name].changes:
                log.warning("camera %s moved between frames %d and %d: %.2f px (shift %s px, roll %.3f deg)", name,
                            c.last_frame_before, c.first_frame_after, c.image_motion_px, np.round(c.shift_px, 2),
                            c.roll_deg)

    def keep_starts(self) -> None:
        """What each camera has so far: kept where the refinement cannot run."""
        for name, (off, dr, source) in self.start.items():
            self.sync[name]["offset_s"], self.sync[name]["drift_ppm"] = float(off), float(dr)
            est = self.audio.get(name)
            if source == "audio" and est is not None:
                self.sync[name].update(offset_std_s=_finite_or_none(est.offset_std_s),
                                       drift_std_ppm=_finite_or_none(est.drift_std_ppm), offset_from="audio",
                                       drift_from="audio")

    # ---- 4. the refinement by the table motion, the drift's choice, the agreement
    def motion_of(self, name: str, s: dict) -> tuple[np.ndarray, np.ndarray]:
        """The table's X as camera ``name`` sees it (its own clock), its rest window on the clock ``s``."""
        d = self.dets[name]
        return table_motion(d, d["tau_s"].to_numpy(), rest_mask(d, s["offset_s"], s["drift_ppm"],
                                                                self.campaign.rest_window_s),
                            self.poses[name].camera, self.campaign.reference_tags)

    def refine_by_table_motion(self) -> None:
        rt, rx = self.motion_of(self.ref, self.sync[self.ref])
        centre = {name: -p.camera.R.T @ p.camera.t for name, p in self.poses.items()}
        for name in self.others:
            self._refine_camera(name, rt, rx, float(np.linalg.norm(centre[name] - centre[self.ref])))

    def _refine_camera(self, name: str, rt: np.ndarray, rx: np.ndarray, distance_mm: float) -> None:
        from .sync import (choose_drift, estimate_motion_offset, motion_timing_error_s, refine_sync_with_motion,
                           structure_offset)

        sp, sync, details, file = self.sp, self.sync, self.details, self.file
        ct, cx = self.motion_of(name, self.sync_now()[name])
        offset0, drift0, source = self.start[name]
        if len(ct) < MIN_MOTION_SAMPLES or len(rt) < MIN_MOTION_SAMPLES:
            if source == "motion":
                raise CampaignError(file, "sync.method", f"camera {name}: only {min(len(ct), len(rt))} frames "
                                    f"with >= 2 reference tags (need {MIN_MOTION_SAMPLES}) for the table motion")
            log.warning("camera %s: too few table-motion samples to refine the sync", name)
            sync[name]["motion_failed"] = f"only {min(len(ct), len(rt))} table-motion samples"
            return
        # the table's X (one sign for every camera) over the whole offset range: the image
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
                self.start[name] = (offset0, drift0, source)
                sync[name]["confidence"] = float(coarse.confidence)
                # the pose's rest window on the new offset
                self.poses.update(self.poses_for(self.sync_now(), [name]))
                ct, cx = self.motion_of(name, self.sync_now()[name])
        kw = dict(max_shift_s=sp.max_motion_shift_s,
                  timing_error_s=motion_timing_error_s(1.0 / self.infos[self.ref]["fps"],
                                                       1.0 / self.infos[name]["fps"]))
        try:
            ms = refine_sync_with_motion(rt, rx, ct, cx, offset0, drift0, **kw)
            if source == "audio" and coarse is not None and abs(coarse.offset_s - offset0) > sp.max_motion_shift_s:
                # the audio and the motion lock on offsets further apart than the refinement
                # reaches: fit from both, keep the one the table motions agree with best
                alt = refine_sync_with_motion(rt, rx, ct, cx, coarse.offset_s, drift0, **kw)
                details[name]["coarse_disagreement"] = {
                    "audio_offset_s": float(offset0), "motion_offset_s": float(coarse.offset_s),
                    "audio_start_rms_mm": float(ms.rms_mm), "motion_start_rms_mm": float(alt.rms_mm)}
                if self.method == "auto" and alt.rms_mm < ms.rms_mm:
                    self.why_used[name] = (f"the audio's offset is {offset0 - coarse.offset_s:+.4f} s from the "
                                           "table motion's, which fits the reference camera's motion better (rms "
                                           f"{alt.rms_mm:.4f} vs {ms.rms_mm:.4f} mm)")
                    ms, source = alt, "motion"
                    self.start[name] = (coarse.offset_s, drift0, source)
                    sync[name].update(method="motion", confidence=float(coarse.confidence),
                                      audio_fallback=self.why_used[name])
        except ValueError as exc:
            if source == "motion":
                raise CampaignError(file, "sync.method", f"camera {name}: the table motion cannot be fitted: "
                                                         f"{exc}") from None
            log.warning("camera %s: motion refinement failed (%s); audio sync kept", name, exc)
            sync[name]["motion_failed"] = str(exc)
            return
        details[name]["motion"] = _motion_details(ms)
        est = self.audio.get(name)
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
        offset_s = float(final.offset_s)
        offset_std = (float(np.hypot(final.shift_std_s, final.tau_mean_s * choice.drift_std_ppm * 1e-6))
                      if final is not ms else float(ms.shift_std_s))
        # the offset from the structure's tags, which move faster than the table (sync.structure_offset),
        # where its std is the smaller: it is pinned where the tags move fastest, and the drift's
        # error carried from there back to tau = 0 is in its std; with an undetermined drift (a short
        # motion, no audio) the table's joint fit of offset and drift, whose errors cancel at its
        # own samples, is the better (the vfr campaign's structure offset was 0.43 ms off)
        struct = structure_offset(self.tag_motions(self.ref), self.tag_motions(name), offset_s, choice.drift_ppm,
                                  min_samples=MIN_MOTION_SAMPLES)
        by_structure = False
        if struct is not None:
            s_std = float(np.hypot(struct.offset_std_s, struct.tau_mean_s * choice.drift_std_ppm * 1e-6))
            by_structure = s_std < offset_std
            details[name]["structure"] = {**struct.to_json_dict(), "offset_std_s": s_std, "used": by_structure}
            if by_structure:
                offset_s, offset_std = struct.offset_s, s_std
        sync[name].update(offset_s=offset_s, drift_ppm=float(choice.drift_ppm),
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
        if by_structure:
            n_used = sum(t["used"] for t in struct.tags.values())
            what += f"; the offset from the image motion of {n_used} tracked tag{'s' if n_used != 1 else ''}"
        sync[name]["reason"] = f"{self.why_used[name]}: {what}"
        if not use_audio and choice.drift_std_ppm > sp.max_drift_std_ppm:
            sync[name]["drift_undetermined"] = True  # a warning (shakecam.conditions)
        if est is not None:
            details[name]["agreement"] = _agreement(est, offset_s, offset_std, ms, choice, distance_mm)
        log.info("sync %s (%s): offset %.6f s +- %.1e, drift %.2f +- %.2f ppm", name, sync[name]["method"],
                 offset_s, offset_std, choice.drift_ppm, choice.drift_std_ppm)

    def tag_motions(self, name: str) -> dict:
        """Tracked tag id -> its image motion in camera ``name`` (own clock; sync.image_motion)."""
        from .sync import image_motion

        d = self.dets[name]
        d = d[d["tag_id"].isin(list(self.campaign.tracked_tags))]
        return {int(t): image_motion(g["frame"], g["tag_id"], g["u"], g["v"], g["tau_s"])
                for t, g in d.groupby("tag_id", sort=True)}


def _agreement(est, offset_s: float, offset_std: float, ms, choice, distance_mm: float) -> dict:
    """The audio's and the motion's estimates compared: the offsets within the acoustic path and 3 stds, the drifts."""
    from .sync import DISAGREEMENT_SIGMAS, acoustic_path_bound_s

    bound = acoustic_path_bound_s(distance_mm)
    a_std = est.offset_std_s if np.isfinite(est.offset_std_s) else 0.0
    std = float(np.hypot(a_std, offset_std))
    diff = float(est.offset_s - offset_s)
    allowed = bound + DISAGREEMENT_SIGMAS * std
    agreement = {"offset": {"difference_s": diff, "allowed_s": allowed, "acoustic_path_bound_s": bound,
                            "std_s": std, "agree": bool(abs(diff) <= allowed)}}
    if np.isfinite(choice.sigmas) or np.isfinite(choice.difference_ppm):
        agreement["drift"] = {"difference_ppm": _finite_or_none(choice.difference_ppm),
                              "std_ppm": _finite_or_none(np.hypot(est.drift_std_ppm, ms.drift_std_ppm)),
                              "sigmas": _finite_or_none(choice.sigmas),
                              "agree": choice.agree}
    return agreement
