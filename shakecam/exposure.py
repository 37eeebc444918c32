"""A camera's shutter time from its footage, where campaign.yaml leaves it out: the blur length of a
moving tag over its image speed (docs/camera-timing.md).

A frame integrates light over the exposure ``T``: a tag moving at image speed ``s`` px/s is smeared
along its motion over ``L = s T`` px (a line PSF, as the restoration deconvolves: shakecam.restore).
The same tag at rest, in a frame where it hardly moves, is the sharp picture: warped onto the moving
detection (the homography of their corners, refined by a shift) and smeared by a line of length
``L`` along the motion, it should match the moving tag pixel for pixel in linear light. ``L`` is
fitted by least squares on each of the fastest detections; each gives ``T = L / s`` with ``s`` from
the tag's own track (central difference of its neighbours), and their median is the estimate, its
std from their spread.

Run by the detect step (it needs the frames; the readout, which needs a second camera, is the sync
step's: shakecam.readout). The time stamps then use the estimate (mid-exposure, T / 2 after the
row's start), the restoration's blur prediction and the measure step's mid-exposure correction too.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
from scipy import ndimage, optimize

from .transfer import bt709_inverse_oetf
from .video import iter_gray_frames_at

log = logging.getLogger(__name__)

__all__ = ["ExposureEstimate", "image_speeds", "fit_blur_length", "estimate_exposure", "exposure_from_footage"]

#: Fastest detections measured: the median of a few dozen blur lengths is a few % of the exposure
#: (each is ~0.2 px off on a 2-15 px streak), and each costs a fit of ~5 ms
N_BLUR_SAMPLES = 40
#: ... at most this many of one tag (a tag's own errors, its texture and size, do not dominate)
MAX_SAMPLES_PER_TAG = 12
#: Fewest good fits for an estimate: a median and a spread
MIN_BLUR_SAMPLES = 5
#: A detection is measured only where even a whole-frame exposure would smear it over at least
#: this much, px: a shorter streak is below what the fit tells from the tag's own edge width
#: (about a pixel of the lens and the codec)
MIN_STREAK_AT_FRAME_INTERVAL_PX = 2.0
#: A rest picture is a detection of the same tag moving slower than this share of the measured
#: one's speed (its own blur then is at most that share of the streak)
MAX_REST_SPEED_SHARE = 0.05
#: Margin of the fitted crop around the moving tag's corners, in tag sides (the quiet zone: the
#: tag's outer edges are where the streak shows), plus half the longest streak and this many px
CROP_MARGIN_SIDES = 0.2
CROP_PAD_PX = 2.0
#: Spacing of the rest picture's samples along the motion, px (the restoration's line_psf
#: samples 4 per px)
PROFILE_STEP_PX = 0.25
#: The fitted shift along the motion stays within this, px (the corners of a blurred tag are
#: a fraction of a pixel off; the shift across the motion within 1 px)
MAX_SHIFT_PX = 3.0
#: ... and the shift across the motion is interpolated from pictures this far apart, px
ACROSS_STEP_PX = 0.5
#: The shortest streak fitted, px (0 would divide by it; shorter is no measurable blur)
MIN_LENGTH_PX = 0.05
#: A share of the estimate added in quadrature to its std: on the simulated smoke and rolling
#: campaigns' cameras (1/120 s, streaks of 2-4 px) the estimates ran 1.6-2.4 % long at stated stds
#: of 0.5-0.7 % from their spread: the video codec smooths a moving tag's edges more than a still
#: one's, and the 7-point speed reads 0.2 % low (docs/camera-timing.md)
SYSTEMATIC_SHARE = 0.02
#: A fit whose residual rms exceeds this share of the tag's contrast (its white minus black in
#: linear light) did not find the tag's picture (another tag, an occlusion, a wrong warp)
MAX_RESIDUAL_SHARE = 0.08


@dataclass
class ExposureEstimate:
    """A camera's exposure from the blur of its fastest tags.

    Attributes
    ----------
    exposure_s, std_s : float
        The exposure the time stamps use (the estimate clipped to [0, frame interval]) and its std, s.
    estimated_s : float
        The median of the detections' blur length / image speed, s.
    n_samples : int
        Detections whose blur was fitted.
    samples : list of dict
        Per detection: frame, tag_id, speed_px_s, blur_px, blur_std_px, exposure_s.
    """

    exposure_s: float
    std_s: float
    estimated_s: float
    n_samples: int
    samples: list = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The detect step's video facts' ``exposure_estimate``."""
        return {"exposure_s": float(self.exposure_s), "exposure_std_s": float(self.std_s),
                "estimated_s": float(self.estimated_s), "n_samples": int(self.n_samples),
                "method": "blur length / image speed of the fastest detections (median)",
                "samples": self.samples}


#: Central-difference stencils of the first derivative (weights of samples k - m .. k + m, over the
#: sample interval): the 3-point rule reads a 4 Hz sinusoid's speed at 30 fps 11 % low (its
#: sin(x) / x at x = omega dt = 0.84), which made the exposure 13-15 % long on the smoke campaign;
#: the 5-point rule 1.5 %, the 7-point rule 0.2 % low. The longest the track allows is used.
_STENCILS = {3: np.array([-1.0, 9.0, -45.0, 0.0, 45.0, -9.0, 1.0]) / 60.0,
             2: np.array([1.0, -8.0, 0.0, 8.0, -1.0]) / 12.0}


def image_speeds(det: pd.DataFrame) -> pd.DataFrame:
    """Each detection's image velocity from its tag's track: the 7-point central difference where
    frames k - 3 .. k + 3 are all detected, else the 5-point one (k - 2 .. k + 2), else none;
    (frame, tag_id, speed_px_s, dir_u, dir_v), the direction a unit vector."""
    rows = []
    for tid, g in det.groupby("tag_id", sort=True):
        g = g.sort_values("frame", kind="stable").drop_duplicates("frame")
        f = g["frame"].to_numpy()
        uv = g[["u", "v"]].to_numpy(float)
        tau = g["tau_s"].to_numpy(float)
        done = np.zeros(f.size, bool)
        vel = np.full((f.size, 2), np.nan)
        for m, w in _STENCILS.items():
            if f.size < 2 * m + 1:
                continue
            idx = np.arange(m, f.size - m)
            ok = (f[idx + m] - f[idx - m] == 2 * m) & ~done[idx]
            idx = idx[ok]
            dt = (tau[idx + m] - tau[idx - m]) / (2 * m)
            v = sum(w[j] * uv[idx - m + j] for j in range(2 * m + 1)) / dt[:, None]
            vel[idx], done[idx] = v, True
        speed = np.hypot(vel[:, 0], vel[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            d = vel / speed[:, None]
        rows.append(pd.DataFrame({"frame": f[done], "tag_id": int(tid), "speed_px_s": speed[done],
                                  "dir_u": d[done, 0], "dir_v": d[done, 1]}))
    rows = [r for r in rows if len(r)]
    if not rows:
        return pd.DataFrame(columns=["frame", "tag_id", "speed_px_s", "dir_u", "dir_v"])
    return pd.concat(rows, ignore_index=True)


def _linear(gray: np.ndarray) -> np.ndarray:
    """8-bit luma -> linear light in [0, 1] (the BT.709 curve, as the restoration's)."""
    return _TO_LINEAR[gray]


_TO_LINEAR = bt709_inverse_oetf(np.arange(256, dtype=np.float64) / 255.0).astype(np.float64)


def fit_blur_length(rest: np.ndarray, rest_corners: np.ndarray, moving: np.ndarray, moving_corners: np.ndarray,
                    direction: np.ndarray, max_length_px: float) -> tuple[float, float, float] | None:
    """The streak length of a moving tag, px: (length, its std, residual rms / contrast), None where
    the fit fails.

    ``rest`` and ``moving`` are whole frames in linear light (H, W); the corners (4, 2) px of the
    tag in each; ``direction`` (2,) the unit image velocity in the moving frame. The rest picture,
    warped by the corners' homography and a fitted shift, smeared by a line of the fitted length
    along ``direction`` and scaled by a fitted gain and bias, is matched to the moving crop.

    The rest picture is resampled once on a stack of lines along the motion (every crop pixel,
    ``PROFILE_STEP_PX`` apart over the lengths and shifts the fit may reach, at three shifts across
    the motion); a streak of any length and shift is then the mean of that stack over an interval
    (cumulative sums), so a fit costs a few ms.
    """
    Hm = cv2.getPerspectiveTransform(np.asarray(moving_corners, np.float32), np.asarray(rest_corners, np.float32))
    side = float(np.mean(np.linalg.norm(np.roll(moving_corners, -1, axis=0) - moving_corners, axis=1)))
    pad = CROP_MARGIN_SIDES * side + 0.5 * max_length_px + CROP_PAD_PX
    lo = np.floor(moving_corners.min(axis=0) - pad).astype(int)
    hi = np.ceil(moving_corners.max(axis=0) + pad).astype(int)
    h, w = moving.shape
    if lo[0] < 0 or lo[1] < 0 or hi[0] >= w or hi[1] >= h:
        return None  # the streak's edges outside the frame
    xs, ys = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    X = np.column_stack([xs.ravel(), ys.ravel()]).astype(float)
    target = moving[ys.ravel(), xs.ravel()]
    contrast = float(np.percentile(target, 98) - np.percentile(target, 2))
    if not contrast > 0:
        return None
    d = np.asarray(direction, float)
    n = np.array([-d[1], d[0]])
    reach = 0.75 * max_length_px + MAX_SHIFT_PX
    t = np.arange(-reach, reach + 0.5 * PROFILE_STEP_PX, PROFILE_STEP_PX)
    # the rest frame's region the warp reaches, prefiltered once for cubic interpolation
    back = cv2.perspectiveTransform(X[None].astype(np.float64), Hm)[0]
    r_lo = np.maximum(np.floor(back.min(axis=0) - reach - 8).astype(int), 0)
    r_hi = np.minimum(np.ceil(back.max(axis=0) + reach + 8).astype(int), np.array(rest.shape[::-1]) - 1)
    coeffs = ndimage.spline_filter(rest[r_lo[1]:r_hi[1] + 1, r_lo[0]:r_hi[0] + 1], order=3)

    def stack(e):
        """The rest picture at X - t d - e n, (N, T)."""
        Y = (X[:, None, :] - t[None, :, None] * d - e * n).reshape(-1, 2)
        R = cv2.perspectiveTransform(Y[None], Hm)[0] - r_lo
        vals = ndimage.map_coordinates(coeffs, [R[:, 1], R[:, 0]], order=3, mode="nearest", prefilter=False)
        return vals.reshape(len(X), len(t))

    h_e = ACROSS_STEP_PX
    S0, Sp, Sm = stack(0.0), stack(h_e), stack(-h_e)

    def cumulative(S):
        """Trapezoid cumulative sums along the stack's lines, (N, T)."""
        return np.concatenate([np.zeros((len(X), 1)), np.cumsum(0.5 * (S[:, 1:] + S[:, :-1]) * PROFILE_STEP_PX,
                                                                 axis=1)], axis=1)

    # the picture at a shift e across the motion, to second order in e: S0 + e S1 + e^2 / 2 S2,
    # and so its cumulative sums (linear in S)
    S = (S0, (Sp - Sm) / (2 * h_e), (Sp - 2 * S0 + Sm) / h_e**2)
    C = tuple(cumulative(x) for x in S)

    def picture(p):
        """The mean of the stack over t in [along - L / 2, along + L / 2]: the integral of the stack
        read linearly between its lines (a quadratic within a cell; a linear reading of the
        cumulative sums would add a triangle blur of one line spacing, 0.3 px at L = 0)."""
        length, along, across = p[0], p[1], p[2]
        w = (1.0, across, 0.5 * across**2)

        def at(x):
            j0 = int(np.clip((x - t[0]) // PROFILE_STEP_PX, 0, len(t) - 2))
            dx = x - t[j0]
            return sum(wk * (Ck[:, j0] + Sk[:, j0] * dx + (Sk[:, j0 + 1] - Sk[:, j0]) * dx**2 / (2 * PROFILE_STEP_PX))
                       for wk, Ck, Sk in zip(w, C, S))

        return (at(along + 0.5 * length) - at(along - 0.5 * length)) / length

    def resid(p):
        return p[3] * picture(p) + p[4] - target

    p0 = np.array([0.5 * max_length_px, 0.0, 0.0, 1.0, 0.0])
    lb = np.array([MIN_LENGTH_PX, -MAX_SHIFT_PX, -1.0, 0.2, -1.0])
    ub = np.array([1.5 * max_length_px, MAX_SHIFT_PX, 1.0, 5.0, 1.0])
    try:
        sol = optimize.least_squares(resid, p0, bounds=(lb, ub), x_scale=np.array([1.0, 0.3, 0.3, 0.1, 0.02]),
                                     diff_step=1e-4, max_nfev=100)
    except (ValueError, np.linalg.LinAlgError):
        return None
    r = sol.fun
    dof = max(r.size - sol.x.size, 1)
    rms = float(np.sqrt(np.sum(r * r) / dof))
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * rms**2
    except np.linalg.LinAlgError:
        return None
    length = float(sol.x[0])
    at_bound = length <= lb[0] * 1.001 or length >= ub[0] * 0.999
    if not sol.success or at_bound or rms > MAX_RESIDUAL_SHARE * contrast:
        return None
    return length, float(np.sqrt(max(cov[0, 0], 0.0))), rms / contrast


def estimate_exposure(video: str | Path, det: pd.DataFrame, fps: float) -> tuple[ExposureEstimate | None, str]:
    """A camera's exposure from the blur of its fastest detections.

    Parameters
    ----------
    video : path
        The camera's video.
    det : DataFrame
        Its detections (frame, tag_id, u, v, corners, tau_s); tau_s on any consistent clock (only
        differences are used: the image speeds).
    fps : float
        Its frame rate (the longest exposure is one frame interval).

    Returns
    -------
    (ExposureEstimate, "") or (None, why not: no tag moves enough, or too few fits succeed)
    """
    sp = image_speeds(det)
    sp = sp[np.isfinite(sp["speed_px_s"])]
    frame_s = 1.0 / float(fps)
    fast = sp[sp["speed_px_s"] * frame_s >= MIN_STREAK_AT_FRAME_INTERVAL_PX]
    if fast.empty:
        top = float(sp["speed_px_s"].max() * frame_s) if len(sp) else 0.0
        return None, (f"no tag moves fast enough: the fastest would smear over {top:.1f} px even with a "
                      f"whole-frame exposure (< {MIN_STREAK_AT_FRAME_INTERVAL_PX:g} px)")
    fast = fast.sort_values("speed_px_s", ascending=False, kind="stable")
    fast = fast.groupby("tag_id", sort=False).head(MAX_SAMPLES_PER_TAG).head(N_BLUR_SAMPLES)
    # each tag's rest picture: its slowest detection
    rest = {}
    for tid in fast["tag_id"].unique():
        s = sp[sp["tag_id"] == tid].sort_values("speed_px_s", kind="stable").iloc[0]
        rest[int(tid)] = (int(s["frame"]), float(s["speed_px_s"]))
    by_key = det.set_index(["frame", "tag_id"])["corners"]
    wanted = set(fast["frame"].astype(int)) | {f for f, _ in rest.values()}
    frames = {k: _linear(g) for k, g in iter_gray_frames_at(video, wanted)}
    samples = []
    for r in fast.itertuples():
        tid, k = int(r.tag_id), int(r.frame)
        f_rest, rest_speed = rest[tid]
        if rest_speed > MAX_REST_SPEED_SHARE * r.speed_px_s or k not in frames or f_rest not in frames:
            continue
        got = fit_blur_length(frames[f_rest], np.asarray(list(by_key[(f_rest, tid)]), float), frames[k],
                              np.asarray(list(by_key[(k, tid)]), float), np.array([r.dir_u, r.dir_v]),
                              float(r.speed_px_s) * frame_s)
        if got is None:
            continue
        length, std, _ = got
        samples.append({"frame": k, "tag_id": tid, "speed_px_s": float(r.speed_px_s), "blur_px": length,
                        "blur_std_px": std, "exposure_s": length / float(r.speed_px_s)})
    if len(samples) < MIN_BLUR_SAMPLES:
        return None, (f"{len(samples)} of {len(fast)} fast detections gave a blur length (need "
                      f"{MIN_BLUR_SAMPLES})")
    t = np.array([s["exposure_s"] for s in samples])
    med = float(np.median(t))
    # the median's std from the samples' robust spread (1.2533: the median's efficiency)
    spread = 1.4826 * float(np.median(np.abs(t - med)))
    std = float(np.hypot(1.2533 * spread / np.sqrt(t.size), SYSTEMATIC_SHARE * med))
    applied = float(np.clip(med, 0.0, frame_s))
    log.info("exposure %.2f +- %.2f ms from the blur of %d detections (%.1f-%.1f px)", 1e3 * med, 1e3 * std,
             t.size, min(s["blur_px"] for s in samples), max(s["blur_px"] for s in samples))
    return ExposureEstimate(exposure_s=applied, std_s=float(std), estimated_s=med, n_samples=int(t.size),
                            samples=samples), ""


def exposure_from_footage(video: str | Path, det: pd.DataFrame, fps: float) -> tuple[float, dict]:
    """The detect step's estimate for a camera whose campaign.yaml leaves exposure_s out: (the
    exposure its time stamps use, s: the estimate, or 0 where the footage gives none; the video
    facts' entry ``{"exposure_estimate": ...}``, with ``not_estimable`` and why in the latter case,
    a warning: shakecam.conditions)."""
    est, why = estimate_exposure(video, det, fps)
    if est is None:
        log.warning("exposure not estimable from the footage: %s", why)
        return 0.0, {"exposure_estimate": {"exposure_s": None, "not_estimable": why}}
    return est.exposure_s, {"exposure_estimate": est.to_json()}
