"""Conditions of a campaign that shakecam cannot handle, or handles only by assumption: each
one a sentence for metrics.json's ``warnings`` and the top of the report, never a silent number.

A warning says what was assumed or left out and what the user can do about it.
"""

from __future__ import annotations

import math

from .campaign import Campaign

#: the audio and motion drifts disagree when they differ by more than this many standard
#: deviations of the difference (both estimates' stds in quadrature): 3 sigma, a chance of
#: 0.3 % for two right estimates of the same drift
DRIFT_DISAGREEMENT_SIGMAS = 3.0


def campaign_conditions(campaign: Campaign) -> list[str]:
    """What campaign.yaml leaves out that the measurement needs."""
    out = []
    for name, cam in campaign.cameras.items():
        if cam.exposure_s <= 0:
            out.append(f"camera {name}: exposure_s not given (0): the blur of a moving tag cannot be predicted, "
                       "so tags lost to motion blur are not restored by deconvolution; set the shutter time")
        if not cam.readout_given:
            out.append(f"camera {name}: rolling_shutter_readout_s not given: a global shutter is assumed; phones "
                       "and action cameras read out over 10-30 ms, which mistimes each row by up to that "
                       "(write 0 for a global shutter)")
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
    """Where the sync step's estimates disagree with each other (sync.json's details);
    ``spans_s``: each camera's record [start, end) on the reference clock."""
    out = []
    for name, s in sync.items():
        details = s.get("details") or {}
        audio, motion = details.get("audio"), details.get("motion")
        if not (audio and motion):
            continue
        diff = motion["drift_ppm"] - audio["drift_ppm"]
        std = math.hypot(motion.get("drift_std_ppm") or 0.0, audio.get("drift_std_ppm") or 0.0)
        if std > 0 and math.isfinite(std) and abs(diff) > DRIFT_DISAGREEMENT_SIGMAS * std:
            t0, t1 = spans_s.get(name, (0.0, 0.0))
            out.append(f"camera {name}: the clock drift from the table motion ({motion['drift_ppm']:.2f} ppm) "
                       f"and from the audio ({audio['drift_ppm']:.2f} ppm) differ by {abs(diff):.2f} ppm, "
                       f"{abs(diff) / std:.1f} times their combined std; the motion's was used: "
                       f"{abs(diff) * (t1 - t0) * 1e-3:.2f} ms apart by the end of the record if it is wrong")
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
