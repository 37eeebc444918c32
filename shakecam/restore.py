"""Restoration of tags lost to motion blur (issue 3): prediction, deconvolution, validation.

A tag that the raw detector missed in a frame (``stages/detect/<camera>.parquet``)
is looked for again in a crop around where it must be:

1. **Prediction** (:func:`predict_missing`): its image position and velocity at the
   frame's mid-exposure, from its own detections before and after the gap (a local
   sinusoid + trend or cubic fit, chosen by leave-one-out error) and, where other
   cameras saw the tag at that instant, from them through the poses (triangulated,
   or intersected with the motion plane, then projected into this camera). Both come
   with a 1-sigma uncertainty; they are combined by inverse variance.
2. **Physics-informed restoration** ("deconv", :func:`deconvolve_crop`): the blur vector
   is the image velocity times the exposure time. The crop is linearised (inverse
   BT.709 transfer curve), deconvolved by a Wiener filter with an anti-aliased line PSF
   of that length and direction, re-encoded and detected with pupil-apriltags; a few
   lengths around the predicted one are tried and the best decision margin is kept.
   Deconvolution with a centred PSF puts the tag at the streak midpoint: the
   mid-exposure position for a constant velocity.
3. **Learned deblurring** ("ldd"): any ``deblur_fn(crop_uint8) -> crop_uint8`` (the GAN
   of shakecam/deblur) is tried on the same crop when listed in the methods (params.yaml
   ``restore.methods``); "gdd" (global deblurring, the paper's GDD) runs it in overlapping
   tiles over the region of the frame that holds the frame's missing tags and detects there
   again (:func:`restore_frame_gdd`, :func:`deblur_tiled`).
4. **Validation** (:func:`validate_detection`): only the expected id, within a
   position bound derived from the prediction's uncertainty (capped by the tag size),
   with a quad size consistent with the tag's neighbours in time. Every rejection is
   counted by reason.

With ``ablation`` (params.yaml ``restore.ablation``) every missing sample is also tried
with every method independently (the paper's ablation, Table 2): the restore step writes
the per-method outcomes to ``stages/restore/ablation.parquet`` while the restored
detections stay the pipeline's choice (``methods`` in order, the first validated one wins).

The settings that are not parameters (prediction, crops, deconvolution, validation, GDD
tiles) are the named constants below, each with why its value.

Pixels are in OpenCV's convention (centre of the top-left pixel = (0, 0)), times on
the camera's own clock (``tau_s``, mid-exposure of the tag's rows) unless a name says
otherwise. See docs/restoration.md for the measured figures.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd
import scipy.fft

from . import clocks
from .detect import DetectorConfig, TagObservation, detect_frame, observations_to_frame
from .geometry import CameraModel, project_points, ray_plane_intersection, triangulate_dlt
from .transfer import bt709_inverse_oetf

log = logging.getLogger(__name__)

__all__ = [
    "Prediction",
    "TrackModel",
    "OtherView",
    "RestoreOutcome",
    "RestoreStats",
    "linearize",
    "line_psf",
    "wiener_deconvolve",
    "deconvolve_crop",
    "find_missing",
    "predict_missing",
    "predict_from_views",
    "validate_detection",
    "restore_missing",
    "deblur_tiled",
    "gdd_region",
    "restore_frame_gdd",
    "restore_video",
    "RESTORED_COLUMNS",
    "ABLATION_COLUMNS",
    "ABLATION_TIME_COLUMN",
    "ablation_timing",
    "METHODS",
]

#: Columns of a restored-detections table (same as the raw detections, plus tau_s).
RESTORED_COLUMNS = ["frame", "tag_id", "u", "v", "corners", "decision_margin", "hamming", "source", "tau_s"]

#: Columns of stages/restore/ablation.parquet: one row per (camera, missing sample, method).
ABLATION_COLUMNS = ["camera", "frame", "tag_id", "method", "success", "chosen", "reason", "u", "v", "tau_s",
                    "decision_margin", "blur_px", "sigma_px", "ms", "n_crops", "rej_position", "rej_size",
                    "rej_wrong_id", "other_id_in_crop"]

#: Known restoration methods, in the order of the paper's ablation (Table 2) then ours.
METHODS = ("gdd", "ldd", "deconv")
#: Methods that need ``deblur_fn`` (the learned model).
LEARNED_METHODS = ("gdd", "ldd")
#: Outcome reasons that mean "this method could not be tried" (not a failed search).
SKIP_REASONS = ("no_exposure", "blur_too_small", "blur_too_large", "outside", "no_model")

DeblurFn = Callable[[np.ndarray], np.ndarray]


# ------------------------------------------------------------------------------------ settings
# The restoration's internal settings (params.yaml ``restore`` holds only what a lab user has a
# reason to change: shakecam.params.RestoreParams). Figures: docs/restoration.md.

# ---- which misses are looked for (find_missing)
#: gaps of at most this many frames in a tag's own track are restored: 0.25 s at 60 fps, inside the
#: track model's MAX_SPAN_S (a longer gap is the tag out of view, or a track not to trust across it)
MAX_GAP_FRAMES = 15

# ---- the track model (TrackModel.predict)
#: own detections used on each side of the gap by the sinusoid + trend fit (the cubic uses 3)
N_NEIGHBOURS = 8
#: neighbours farther than this from the missing instant are not used, s
MAX_SPAN_S = 0.3
#: the sinusoid's frequency grid, Hz: a shake-table structure's first modes lie in it; the top is
#: also capped at fps / 5 (at least 5 samples per cycle)
MIN_FREQ_HZ, MAX_FREQ_HZ, N_FREQS = 0.5, 15.0, 60

# ---- the other cameras' prediction (predict_from_views)
#: another camera counts only where it has detections of the tag within this time on each side of
#: the instant (it saw the tag nearly then): a frame and a bit at 60 fps
CROSS_MAX_GAP_S = 0.02
#: clock uncertainty between cameras after sync, s (turned into px by the tag's speed): about 3x the
#: demo's offset errors (0.07 ms)
SYNC_SIGMA_S = 2e-4

# ---- the crop around a prediction (crop_rect)
#: half-size in tag half-sides (room for rotation and the quiet zone) ...
CROP_SCALE = 1.6
#: ... plus half the streak, 2 sigma of the prediction and this padding, px ...
CROP_PAD_PX = 6.0
#: ... and at least this, px
MIN_CROP_HALF_PX = 24.0

# ---- deconvolution ("deconv", restore_missing)
#: predicted streaks shorter than this are not a blur problem (the miss has another cause), px
MIN_BLUR_PX = 2.0
#: longer streaks are not tried (a bound on the cost: 49 px tags are restored ~10 % at 35 px), px
MAX_BLUR_PX = 80.0
#: blur lengths tried, as factors of the predicted one, nearest-first (the first validated detection
#: is kept): +-4 % steps restore 10-20 points more at 25 px than +-10 % steps, and velocity errors
#: of a few % then cost little; trying every length and keeping the best margin restored no more
#: at 14 crops per attempt instead of 1-4 (that option is gone)
LENGTH_FACTORS = (1.0, 0.96, 1.04, 0.92, 1.08, 0.88, 1.12)
#: Wiener noise-to-signal ratios (linear light in [0, 1]) tried per length: 0.005-0.03 were best,
#: 0.1 and above lose the tag (edges too soft); the two restore more than either alone
WIENER_K = (0.01, 0.03)

# ---- detection in a restored crop or region (_detect_in, restore_frame_gdd)
#: ``quad_decimate`` tried in order until found: 2 first (cheap, blur tolerant), then 1 (small tags)
QUAD_DECIMATES = (2.0, 1.0)

# ---- validation (validate_detection)
#: a restored centre lies within N_SIGMA sigma of the prediction + POSITION_FLOOR_PX (the detector's
#: noise under residual blur), at most MAX_POSITION_ERROR_PX and MAX_POSITION_SIDE_FRAC of the tag's
#: side (another tag is at least a side away): none of the demo's restorations is of a wrong id
#: or misplaced against truth
N_SIGMA = 3.0
POSITION_FLOOR_PX = 2.0
MAX_POSITION_ERROR_PX = 15.0
MAX_POSITION_SIDE_FRAC = 0.5
#: accepted relative difference of the quad's mean side from the tag's nearest detections'
SIZE_TOLERANCE = 0.25

# ---- global deblurring ("gdd", restore_frame_gdd)
#: tiles of the learned model over the region, side and overlap (blended by linear ramps), px: a
#: few tiles per region (the demo's, 88 000 px on average, take 4.7)
GDD_TILE_PX = 192
GDD_OVERLAP_PX = 32
#: margin around the union of the missing tags' crops that forms the region, px
GDD_MARGIN_PX = 16.0


# ------------------------------------------------------------------------------ transfer curves
#: 8-bit code -> linear light in [0, 1], (256,) float32: the inverse BT.709 curve on full-range codes
#: (what ``iter_gray_frames`` returns: libswscale maps limited-range luma 16-235 to 0-255)
_TO_LINEAR = bt709_inverse_oetf(np.arange(256, dtype=np.float64) / 255.0).astype(np.float32)


def linearize(gray: np.ndarray) -> np.ndarray:
    """8-bit gamma-encoded luma (H, W) uint8 -> (H, W) float32 linear light in [0, 1]."""
    return _TO_LINEAR[gray]


# ------------------------------------------------------------------------------- deconvolution
def line_psf(length_px: float, angle_rad: float) -> np.ndarray:
    """Anti-aliased, normalised line (uniform-motion) PSF, centred.

    The streak of a point moving at constant velocity over the exposure: a segment of
    ``length_px`` through the kernel centre, sampled at 4 points per px and splatted
    bilinearly, so that sub-pixel lengths and any direction are represented.

    Parameters
    ----------
    length_px : float
        Streak length, px (< 0.5: a delta).
    angle_rad : float
        Direction of the streak, radians from the +u axis (towards +v).

    Returns
    -------
    np.ndarray
        (S, S) float64 kernel summing to 1, S odd; its centre pixel is the streak's midpoint.
    """
    L = float(abs(length_px))
    half = int(np.ceil(L / 2.0)) + 1
    S = 2 * half + 1
    k = np.zeros((S, S))
    if L < 0.5:
        k[half, half] = 1.0
        return k
    n = max(2, int(np.ceil(4 * L)))
    s = (np.arange(n) + 0.5) / n * L - L / 2.0
    x = half + s * np.cos(angle_rad)
    y = half + s * np.sin(angle_rad)
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    for dx, dy, w in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), w)
    return k / k.sum()


def wiener_deconvolve(img: np.ndarray, psf: np.ndarray, k: float, pad_px: int | None = None) -> np.ndarray:
    """Wiener deconvolution ``conj(H) G / (|H|^2 + k)`` of an image by a centred PSF.

    The image is padded by edge reflection (by the PSF size unless ``pad_px``) to
    limit wrap-around ringing; the result has the input's shape and grid (a PSF
    centred on its middle pixel does not shift the image).

    Parameters
    ----------
    img : np.ndarray
        (H, W) float, linear intensities.
    psf : np.ndarray
        (S, S) kernel, S odd, summing to 1.
    k : float
        Noise-to-signal power ratio (regularisation).
    pad_px : int, optional

    Returns
    -------
    np.ndarray
        (H, W) float32.
    """
    H, W = img.shape
    S = psf.shape[0]
    pad = int(pad_px if pad_px is not None else S)
    padded = np.pad(img.astype(np.float32), pad, mode="reflect" if min(H, W) > pad else "edge")
    ph, pw = scipy.fft.next_fast_len(padded.shape[0], real=True), scipy.fft.next_fast_len(padded.shape[1], real=True)
    big = np.zeros((ph, pw), np.float32)
    big[: padded.shape[0], : padded.shape[1]] = padded
    # fill the fast-length margin by edge replication (continuous wrap-around)
    big[padded.shape[0]:, : padded.shape[1]] = padded[-1:, :]
    big[:, padded.shape[1]:] = big[:, padded.shape[1] - 1: padded.shape[1]]
    kern = np.zeros((ph, pw), np.float32)
    c = S // 2
    kern[:S, :S] = psf
    kern = np.roll(kern, (-c, -c), axis=(0, 1))
    Hf = scipy.fft.rfft2(kern)
    G = scipy.fft.rfft2(big)
    F = G * np.conj(Hf) / (np.abs(Hf) ** 2 + np.float32(k))
    out = scipy.fft.irfft2(F, s=(ph, pw))
    return out[pad: pad + H, pad: pad + W].astype(np.float32)


def _white_level(lin: np.ndarray) -> float:
    """The crop's white (tag quiet zone / paper) in linear light: its 98th percentile."""
    return float(max(np.percentile(lin, 98.0), 0.05))


def encode_restored(rest_lin: np.ndarray, white: float) -> np.ndarray:
    """A deconvolved linear crop (H, W) -> (H, W) uint8 for the detector: ``255 * lin / white``
    (clipped), linearly. Going back through the camera's gamma curve instead re-expands the
    amplified noise in the dark cells: 37 / 17 % restored at 20 / 25 px of blur against 100 / 83 %
    (docs/restoration.md, column "gamma output"; that option is gone)."""
    return np.clip(np.rint(rest_lin * np.float32(255.0 / white)), 0, 255).astype(np.uint8)


def deconvolve_crop(crop: np.ndarray, blur_px: np.ndarray, k: float) -> np.ndarray:
    """Linearise, Wiener-deconvolve by the line PSF of ``blur_px``, re-encode (:func:`encode_restored`).

    Parameters
    ----------
    crop : np.ndarray
        (H, W) uint8 gamma-encoded crop.
    blur_px : np.ndarray
        (2,) blur vector (du, dv) over the exposure, px.
    k : float
        Wiener regularisation.

    Returns
    -------
    np.ndarray
        (H, W) uint8 restored crop, same grid as ``crop``.
    """
    b = np.asarray(blur_px, dtype=float)
    psf = line_psf(float(np.hypot(*b)), float(np.arctan2(b[1], b[0])))
    lin = linearize(crop)
    return encode_restored(wiener_deconvolve(lin, psf, k), _white_level(lin))


# ---------------------------------------------------------------------------------- prediction
@dataclass
class Prediction:
    """Where a missing tag must be in one frame, with 1-sigma uncertainties.

    Attributes
    ----------
    u, v : float
        Centre, px (mid-exposure of the tag's rows).
    vu, vv : float
        Image velocity, px/s (camera clock).
    sigma_px : float
        Position uncertainty (per axis, 1 sigma), px.
    sigma_v_px_s : float
        Velocity uncertainty (per axis), px/s.
    side_px : float
        The tag's mean quad side in its neighbouring detections, px.
    source : str
        "track", "views" or "track+views".
    """

    u: float
    v: float
    vu: float
    vv: float
    sigma_px: float
    sigma_v_px_s: float
    side_px: float
    source: str = "track"


def _lstsq_loo(X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Least squares ``X b = Y`` with leave-one-out error.

    X (n, p), Y (n, 2) -> (coefficients (p, 2), (X^T X)^-1 (p, p), residual rms per axis,
    leave-one-out rms per axis).
    """
    n, p = X.shape
    XtX_inv = np.linalg.pinv(X.T @ X)
    B = XtX_inv @ X.T @ Y
    r = Y - X @ B
    h = np.einsum("ij,jk,ik->i", X, XtX_inv, X)
    loo = r / np.maximum(1.0 - h, 1e-3)[:, None]
    dof = max(n - p, 1)
    rms = float(np.sqrt(np.sum(r ** 2) / (2 * dof)))
    loo_rms = float(np.sqrt(np.mean(loo ** 2))) if n > p else np.inf
    return B, XtX_inv, rms, loo_rms


class TrackModel:
    """One tag's image track in one camera, for interpolation across gaps.

    Parameters
    ----------
    tau_s : np.ndarray
        (N,) camera-clock times of the detections (mid-exposure), s.
    uv_px : np.ndarray
        (N, 2) centres, px.
    side_px : np.ndarray
        (N,) mean quad sides, px.
    fps : float
        The camera's frame rate (caps the sinusoid frequency).
    """

    def __init__(self, tau_s: np.ndarray, uv_px: np.ndarray, side_px: np.ndarray, fps: float):
        order = np.argsort(tau_s, kind="stable")
        self.tau = np.asarray(tau_s, float)[order]
        self.uv = np.asarray(uv_px, float)[order]
        self.side = np.asarray(side_px, float)[order]
        self.fps = float(fps)
        fmax = min(MAX_FREQ_HZ, self.fps / 5.0)
        self.omegas = 2 * np.pi * np.linspace(MIN_FREQ_HZ, max(fmax, MIN_FREQ_HZ), N_FREQS)
        self.noise_px = 0.1  # floor of the centre noise of a sharp detection

    @classmethod
    def from_detections(cls, det: pd.DataFrame, fps: float) -> "TrackModel":
        """From one tag's rows of a detections table (tau_s, u, v, corners)."""
        # lists of [u, v] lists, or (after a Parquet round trip) object arrays of arrays
        corners = np.array([np.stack([np.asarray(p, float) for p in c]) for c in det["corners"]],
                           dtype=float).reshape(-1, 4, 2)
        side = np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=1), axis=2), axis=1)
        return cls(det["tau_s"].to_numpy(float), det[["u", "v"]].to_numpy(float), side, fps)

    def __len__(self) -> int:
        return len(self.tau)

    def bracket(self, tau_q: float) -> tuple[float, float]:
        """Time from the last detection before ``tau_q`` and to the first after, s (inf if none)."""
        i = int(np.searchsorted(self.tau, tau_q))
        before = tau_q - self.tau[i - 1] if i > 0 else np.inf
        after = self.tau[i] - tau_q if i < len(self.tau) else np.inf
        return float(before), float(after)

    def side_near(self, tau_q: float, n: int = 6) -> float:
        """Median quad side of the ``n`` detections nearest in time, px."""
        if len(self.tau) == 0:
            return float("nan")
        idx = np.argsort(np.abs(self.tau - tau_q))[:n]
        return float(np.median(self.side[idx]))

    def _best_omega(self, t: np.ndarray, Y: np.ndarray) -> float:
        """Angular frequency (rad/s) of the grid whose sinusoid + trend fit of (t (n,), Y (n, 2))
        has the smallest leave-one-out error (all grid values solved at once)."""
        W = self.omegas[:, None] * t[None, :]  # (F, n)
        X = np.stack([np.ones_like(W), np.broadcast_to(t, W.shape), np.sin(W), np.cos(W)], axis=2)  # (F, n, 4)
        XtX = np.einsum("fni,fnj->fij", X, X) + 1e-12 * np.eye(4)
        cond_ok = np.linalg.cond(XtX) < 1e12
        Ci = np.linalg.pinv(XtX)  # (F, 4, 4)
        B = Ci @ np.einsum("fni,nk->fik", X, Y)  # (F, 4, 2)
        r = Y[None] - X @ B  # (F, n, 2)
        h = np.einsum("fni,fij,fnj->fn", X, Ci, X)
        loo = np.mean((r / np.maximum(1.0 - h, 1e-3)[..., None]) ** 2, axis=(1, 2))
        loo[~cond_ok] = np.inf
        return float(self.omegas[int(np.argmin(loo))])

    def predict(self, tau_q: float) -> Prediction | None:
        """Position and velocity at ``tau_q`` by interpolation across the gap.

        Two local models are fitted on the neighbours (times centred on ``tau_q``): a
        cubic on at most 3 detections per side, and ``a + b t + c sin(wt) + d cos(wt)``
        (w from a grid search, shared by u and v) on up to :data:`N_NEIGHBOURS` per side.
        The one with the smaller leave-one-out error is used; its predictive standard
        deviation (residual rms x leverage at ``tau_q``, floored) is the uncertainty.

        Returns None without at least one detection on each side within :data:`MAX_SPAN_S`.
        """
        i = int(np.searchsorted(self.tau, tau_q))
        lo = max(0, i - N_NEIGHBOURS)
        hi = min(len(self.tau), i + N_NEIGHBOURS)
        sel = np.arange(lo, hi)
        sel = sel[np.abs(self.tau[sel] - tau_q) <= MAX_SPAN_S]
        nb = int(np.sum(sel < i))
        na = int(np.sum(sel >= i))
        if nb < 1 or na < 1:
            return None
        t = self.tau[sel] - tau_q
        Y = self.uv[sel]
        side = self.side_near(tau_q)
        candidates = []
        # cubic (or lower) on the nearest 3 per side
        near = np.concatenate([np.where(sel < i)[0][-3:], np.where(sel >= i)[0][:3]])
        tn, Yn = t[near], Y[near]
        deg = min(3, len(tn) - 1)
        scale = max(float(np.max(np.abs(tn))), 1e-6)
        Xp = np.vander(tn / scale, deg + 1, increasing=True)
        B, Ci, rms, loo = _lstsq_loo(Xp, Yn)
        x0 = np.zeros(deg + 1)
        x0[0] = 1.0
        d0 = np.zeros(deg + 1)
        if deg >= 1:
            d0[1] = 1.0 / scale
        candidates.append(("poly", loo, rms, x0 @ B, d0 @ B, x0 @ Ci @ x0, d0 @ Ci @ d0, len(tn), deg + 1))
        # sinusoid + trend on all neighbours
        if len(t) >= 6 and nb >= 2 and na >= 2:
            w = self._best_omega(t, Y)
            Xs = np.column_stack([np.ones_like(t), t, np.sin(w * t), np.cos(w * t)])
            Bs, Cs, rs, ls = _lstsq_loo(Xs, Y)
            x0 = np.array([1.0, 0.0, 0.0, 1.0])
            d0 = np.array([0.0, 1.0, w, 0.0])
            candidates.append(("sine", ls, rs, x0 @ Bs, d0 @ Bs, x0 @ Cs @ x0, d0 @ Cs @ d0, len(t), 5))
        name, loo, rms, pos, vel, h0, hv, n, p = min(candidates, key=lambda c: c[1])
        s = max(rms, self.noise_px)
        # a gap of one frame between two detections is still an interpolation; the
        # leave-one-out error is the honest scale of the model's error across the gap
        s_pos = max(s * np.sqrt(1.0 + h0), min(loo, 1e3) if np.isfinite(loo) else s)
        s_v = max(s, min(loo, 1e3)) if np.isfinite(loo) else s
        sigma_v = s_v * np.sqrt(max(hv, 0.0))
        return Prediction(float(pos[0]), float(pos[1]), float(vel[0]), float(vel[1]), float(s_pos),
                          float(sigma_v), side, "track")


@dataclass
class OtherView:
    """Another camera of the campaign, for cross-camera prediction.

    Attributes
    ----------
    name : str
    camera : CameraModel
        Its pose and intrinsics.
    offset_s, drift_ppm : float
        Its clock (docs/campaign-format.md, Clocks).
    tracks : dict
        tag id -> :class:`TrackModel` of its raw detections (its own clock).
    """

    name: str
    camera: CameraModel
    offset_s: float
    drift_ppm: float
    tracks: dict[int, TrackModel] = field(default_factory=dict)


def predict_from_views(tag_id: int, t_ref_s: float, camera: CameraModel, views: Sequence[OtherView],
                       plane_point=None, plane_normal=None, dt_s: float = 1e-3) -> Prediction | None:
    """Predict a tag in ``camera`` at reference time ``t_ref_s`` from other cameras' tracks.

    Each other camera whose own track has detections within :data:`CROSS_MAX_GAP_S`
    on both sides of the instant gives the tag's image position at ``t_ref_s - dt_s``,
    ``t_ref_s``, ``t_ref_s + dt_s`` (its :meth:`TrackModel.predict`); with two or more
    such views the world points are triangulated (DLT), with one the ray meets the
    motion plane (when given). They are projected into ``camera``; the velocity is the
    central difference.

    Parameters
    ----------
    tag_id : int
    t_ref_s : float
        Reference-clock time.
    camera : CameraModel
        The camera to predict in.
    views : sequence of OtherView
    plane_point, plane_normal : array_like (3,), optional
        Motion plane (world mm), for the single-view case.
    dt_s : float
        Half step of the velocity's finite difference, s.

    Returns
    -------
    Prediction or None
        Velocity in px per second of the reference clock (equal to the camera clock's
        within the drift, ppm). ``side_px`` is NaN (the caller knows its own track).
    """
    used, uvs, sig_px = [], [], []
    times = t_ref_s + np.array([-dt_s, 0.0, dt_s])
    for view in views:
        tr = view.tracks.get(int(tag_id))
        if tr is None or len(tr) < 2:
            continue
        tau_o = clocks.to_camera_s(times, view.offset_s, view.drift_ppm)
        before, after = tr.bracket(float(tau_o[1]))
        if before > CROSS_MAX_GAP_S or after > CROSS_MAX_GAP_S:
            continue
        preds = [tr.predict(float(x)) for x in tau_o]
        if any(p is None for p in preds):
            continue
        used.append(view)
        uvs.append(np.array([[p.u, p.v] for p in preds]))  # (3, 2)
        speed = float(np.hypot(preds[1].vu, preds[1].vv))
        sig_px.append(float(np.hypot(preds[1].sigma_px, speed * SYNC_SIGMA_S)))
    if not used:
        return None
    if len(used) >= 2:
        xyz, _, rms = triangulate_dlt(np.stack(uvs), [v.camera for v in used])  # (3, 3)
        extra_px = float(np.nanmax(rms)) if np.any(np.isfinite(rms)) else 0.0
    elif plane_point is not None and plane_normal is not None:
        xyz = ray_plane_intersection(uvs[0], used[0].camera, plane_point, plane_normal)
        extra_px = 0.0
    else:
        return None
    if not np.all(np.isfinite(xyz)):
        return None
    uv = project_points(xyz, camera)  # (3, 2)
    if not np.all(np.isfinite(uv)):
        return None
    # px-per-mm ratio between this camera and the others (depth and focal length)
    def px_per_mm(cam: CameraModel, X: np.ndarray) -> float:
        z = float((cam.R @ X + cam.t)[2])
        return 0.5 * (cam.K[0, 0] + cam.K[1, 1]) / max(z, 1e-6)

    scale = px_per_mm(camera, xyz[1]) / np.mean([px_per_mm(v.camera, xyz[1]) for v in used])
    # DLT from several views averages their errors; a single view's error passes through
    sig_o = float(np.sqrt(np.mean(np.square(sig_px)) / len(used)))
    sigma = float(np.hypot(scale * sig_o, extra_px))
    vel = (uv[2] - uv[0]) / (2 * dt_s)
    speed = float(np.hypot(*vel))
    sigma = float(np.hypot(sigma, speed * SYNC_SIGMA_S))
    sigma_v = float(scale * sig_o / dt_s * 0.05 + 0.05 * speed)
    return Prediction(float(uv[1, 0]), float(uv[1, 1]), float(vel[0]), float(vel[1]), sigma, sigma_v,
                      float("nan"), "views")


def _combine(a: Prediction | None, b: Prediction | None) -> Prediction | None:
    """Inverse-variance combination of two predictions; a disagreement beyond 3 sigma
    keeps the more certain one with its uncertainty grown to cover the other."""
    if a is None or b is None:
        return a if a is not None else b
    pa, pb = np.array([a.u, a.v]), np.array([b.u, b.v])
    va, vb = np.array([a.vu, a.vv]), np.array([b.vu, b.vv])
    side = a.side_px if np.isfinite(a.side_px) else b.side_px
    d = float(np.linalg.norm(pa - pb))
    if d > 3.0 * np.hypot(a.sigma_px, b.sigma_px):
        best = a if a.sigma_px <= b.sigma_px else b
        return replace(best, sigma_px=float(np.hypot(best.sigma_px, d / 3.0)), side_px=side,
                       source=f"{best.source} (disagree {d:.1f} px)")
    wa, wb = 1 / a.sigma_px ** 2, 1 / b.sigma_px ** 2
    p = (wa * pa + wb * pb) / (wa + wb)
    wva, wvb = 1 / max(a.sigma_v_px_s, 1e-6) ** 2, 1 / max(b.sigma_v_px_s, 1e-6) ** 2
    v = (wva * va + wvb * vb) / (wva + wvb)
    return Prediction(float(p[0]), float(p[1]), float(v[0]), float(v[1]), float(1 / np.sqrt(wa + wb)),
                      float(1 / np.sqrt(wva + wvb)), side, "track+views")


def find_missing(raw: pd.DataFrame, tag_ids: Sequence[int], n_frames: int,
                 max_gap_frames: int = MAX_GAP_FRAMES) -> pd.DataFrame:
    """(frame, tag_id, gap_frames) of every frame inside a tag's track where it was not detected.

    Only frames between the tag's first and last detection, in gaps of at most
    ``max_gap_frames`` frames, are listed (longer gaps: the tag left the view, or the
    track cannot be trusted across them).

    Parameters
    ----------
    raw : pd.DataFrame
        Raw detections (frame, tag_id, ...).
    tag_ids : sequence of int
    n_frames : int
        Frames in the video.
    max_gap_frames : int
        Longest gap listed, frames (the pipeline's: :data:`MAX_GAP_FRAMES`).
    """
    rows = []
    for tid in tag_ids:
        frames = np.unique(raw.loc[raw["tag_id"] == tid, "frame"].to_numpy(np.int64))
        frames = frames[(frames >= 0) & (frames < n_frames)]
        if len(frames) < 2:
            continue
        gaps = np.diff(frames) - 1
        for f0, g in zip(frames[:-1], gaps):
            if 0 < g <= max_gap_frames:
                for k in range(f0 + 1, f0 + 1 + g):
                    rows.append((int(k), int(tid), int(g)))
    return pd.DataFrame(rows, columns=["frame", "tag_id", "gap_frames"]).astype("int64")


def predict_missing(raw: pd.DataFrame, missing: pd.DataFrame, fps: float, height_px: int, exposure_s: float,
                    readout_s: float, camera: CameraModel | None = None,
                    offset_s: float = 0.0, drift_ppm: float = 0.0, views: Sequence[OtherView] = (),
                    plane_point=None, plane_normal=None, clock=None, motion=None) -> pd.DataFrame:
    """Predictions of every missing (frame, tag) of one camera.

    Parameters
    ----------
    raw : pd.DataFrame
        This camera's raw detections (frame, tag_id, u, v, corners, tau_s).
    missing : pd.DataFrame
        (frame, tag_id) to predict (:func:`find_missing`).
    fps, height_px, exposure_s, readout_s : float
        The camera (time stamps: docs/campaign-format.md, Clocks).
    camera : CameraModel, optional
        This camera's pose; with ``views``, cross-camera prediction.
    offset_s, drift_ppm : float
        This camera's clock.
    views : sequence of OtherView
        The other cameras.
    plane_point, plane_normal : array_like (3,), optional
        Motion plane of the tracked tags (single other view).
    clock : optional
        The camera's frame clock (:func:`shakecam.clocks.frame_clock`; default ``fps``).
    motion : optional
        This camera's poses over its record (:class:`shakecam.camera_motion.CameraMotion`, a camera
        that moved): a miss is predicted from the other views through the pose of its frame's
        segment (``camera`` is the rest pose), not from them in a transition. ``views`` hold the
        other cameras' tracks read in their rest poses.

    Returns
    -------
    pd.DataFrame
        frame, tag_id, tau_s, u, v, vu_px_s, vv_px_s, sigma_px, sigma_v_px_s, side_px,
        pred_source; rows without any prediction are dropped (counted in ``attrs["n_unpredicted"]``).
    """
    out = []
    n_none = 0
    clock = fps if clock is None else clock
    tracks = {int(tid): TrackModel.from_detections(d, fps) for tid, d in raw.groupby("tag_id")}
    for tid, group in missing.groupby("tag_id"):
        tr = tracks.get(int(tid))
        if tr is None or len(tr) < 2:
            n_none += len(group)
            continue
        for k in group["frame"].to_numpy(np.int64):
            # the row of the tag (rolling shutter) from the neighbours, then from the prediction
            row = np.interp(clocks.frame_start_s(k, clock), tr.tau, tr.uv[:, 1])
            tau0 = float(clocks.exposure_mid_tau_s(k, row, clock, exposure_s, readout_s, height_px))
            p = tr.predict(tau0)
            if p is not None:
                tau0 = float(clocks.exposure_mid_tau_s(k, p.v, clock, exposure_s, readout_s, height_px))
                p = tr.predict(tau0)
            pv = None
            cam_k = camera
            if camera is not None and motion is not None:  # the pose of the miss's frame (None: moving)
                i = int(motion.frame_segment(np.array([k]))[0])
                cam_k = motion.segments[i].camera if i >= 0 else None
            if cam_k is not None and views:
                t_ref = float(clocks.to_reference_s(tau0, offset_s, drift_ppm))
                pv = predict_from_views(int(tid), t_ref, cam_k, views, plane_point, plane_normal)
                if pv is not None:
                    pv = replace(pv, side_px=tr.side_near(tau0))
            p = _combine(p, pv)
            if p is None:
                n_none += 1
                continue
            out.append({"frame": int(k), "tag_id": int(tid), "tau_s": tau0, "u": p.u, "v": p.v,
                        "vu_px_s": p.vu, "vv_px_s": p.vv, "sigma_px": p.sigma_px,
                        "sigma_v_px_s": p.sigma_v_px_s, "side_px": p.side_px, "pred_source": p.source})
    cols = ["frame", "tag_id", "tau_s", "u", "v", "vu_px_s", "vv_px_s", "sigma_px", "sigma_v_px_s", "side_px",
            "pred_source"]
    df = pd.DataFrame(out, columns=cols)
    df.attrs["n_unpredicted"] = n_none
    return df


# ---------------------------------------------------------------------------------- validation
def position_bound_px(pred: Prediction) -> float:
    """Largest accepted distance between a restored centre and its prediction, px."""
    b = N_SIGMA * pred.sigma_px + POSITION_FLOOR_PX
    cap = MAX_POSITION_ERROR_PX
    if np.isfinite(pred.side_px):
        cap = min(cap, MAX_POSITION_SIDE_FRAC * pred.side_px)
    return float(min(b, cap))


def validate_detection(obs: TagObservation, expected_id: int, pred: Prediction) -> str | None:
    """Why a restored detection is not a true one, or None when it is accepted.

    Reasons: "wrong_id" (not the expected id), "position" (farther from the prediction
    than :func:`position_bound_px`), "size" (mean side off the neighbours' by more than
    :data:`SIZE_TOLERANCE`).
    """
    if obs.tag_id != expected_id:
        return "wrong_id"
    if np.hypot(obs.u - pred.u, obs.v - pred.v) > position_bound_px(pred):
        return "position"
    if np.isfinite(pred.side_px) and abs(obs.mean_side_px / pred.side_px - 1.0) > SIZE_TOLERANCE:
        return "size"
    return None


# --------------------------------------------------------------------------------- restoration
@dataclass
class RestoreOutcome:
    """The result of restoring one missing tag in one frame.

    Attributes
    ----------
    observation : TagObservation or None
        Accepted detection (full-frame coordinates).
    source : str or None
        Method that restored it ("deconv", "ldd", "gdd").
    reason : str or None
        Why nothing was accepted: "no_exposure", "blur_too_small", "blur_too_large",
        "outside", "no_model" (a learned method without ``deblur_fn``), "not_found", or
        "rejected" (candidates of the expected id, all refused by the validation).
    rejections : Counter
        Validation rejections by reason over all tries.
    n_crops : int
        Crops processed (deconvolutions / deblurs; for "gdd" the tiles of the frame's region).
    seconds : float
        Wall time of the processing.
    blur_px : float
        Predicted streak length, px.
    """

    observation: TagObservation | None = None
    source: str | None = None
    reason: str | None = None
    rejections: Counter = field(default_factory=Counter)
    n_crops: int = 0
    seconds: float = 0.0
    blur_px: float = float("nan")


def crop_rect(pred: Prediction, blur_px: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the crop around a prediction, clipped to the image; None if it
    lies outside. Half-sizes: :data:`CROP_SCALE` tag half-sides + half the streak + 2 sigma +
    :data:`CROP_PAD_PX` per axis (at least :data:`MIN_CROP_HALF_PX`)."""
    side = pred.side_px if np.isfinite(pred.side_px) else 2 * MIN_CROP_HALF_PX / CROP_SCALE
    base = CROP_SCALE * side / 2 + 2 * pred.sigma_px + CROP_PAD_PX
    hx = max(base + abs(blur_px[0]) / 2, MIN_CROP_HALF_PX)
    hy = max(base + abs(blur_px[1]) / 2, MIN_CROP_HALF_PX)
    H, W = shape
    x0, x1 = int(np.floor(pred.u - hx)), int(np.ceil(pred.u + hx)) + 1
    y0, y1 = int(np.floor(pred.v - hy)), int(np.ceil(pred.v + hy)) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 - x0 < 16 or y1 - y0 < 16 or not (0 <= pred.u < W and 0 <= pred.v < H):
        return None
    return x0, y0, x1, y1


def _detect_in(img: np.ndarray, origin: tuple[int, int], expected_id: int, pred: Prediction,
               det_config: DetectorConfig, rejections: Counter) -> TagObservation | None:
    """Detect in a restored crop; map to full-frame coordinates; validate; best margin wins."""
    best = None
    for q in QUAD_DECIMATES:
        for obs in detect_frame(img, det_config, region=None, quad_decimate=q):
            obs.corners = obs.corners + np.array(origin, float)
            obs.u += origin[0]
            obs.v += origin[1]
            if obs.tag_id != expected_id:
                # another tag in the crop is not a candidate for this one; a decode of the
                # expected id at the wrong place is caught by the position check
                rejections["other_id_in_crop"] += 1
                continue
            why = validate_detection(obs, expected_id, pred)
            if why is not None:
                rejections[why] += 1
                continue
            if best is None or obs.decision_margin > best.decision_margin:
                best = obs
        if best is not None:
            break
    return best


def restore_missing(gray: np.ndarray, expected_id: int, pred: Prediction, exposure_s: float,
                    methods: Sequence[str], det_config: DetectorConfig,
                    deblur_fn: DeblurFn | None = None) -> RestoreOutcome:
    """Try to restore one missing tag in one frame with the crop methods, in order.

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 frame.
    expected_id : int
        The tag looked for.
    pred : Prediction
        Its predicted position/velocity (px, px/s) and uncertainty.
    exposure_s : float
        Shutter time, s (0: the blur cannot be predicted; "deconv" is skipped).
    methods : sequence of str
        "deconv" and / or "ldd", tried in this order; the first validated detection wins
        ("gdd" works on the frame: :func:`restore_frame_gdd`).
    det_config : DetectorConfig
        Detector parameters (family, margins).
    deblur_fn : callable, optional
        ``(h, w) uint8 -> (h, w) uint8`` learned deblurring, used for method "ldd".

    Returns
    -------
    RestoreOutcome
    """
    t0 = time.perf_counter()
    out = RestoreOutcome()
    vel = np.array([pred.vu, pred.vv])
    blur = vel * exposure_s
    L = float(np.hypot(*blur))
    out.blur_px = L if exposure_s > 0 else float("nan")
    rect = crop_rect(pred, blur if exposure_s > 0 else np.zeros(2), gray.shape)
    if rect is None:
        out.reason = "outside"
        return out
    x0, y0, x1, y1 = rect
    crop = gray[y0:y1, x0:x1]
    for method in methods:
        if method == "deconv":
            if exposure_s <= 0:
                out.reason = "no_exposure"
                continue
            if L < MIN_BLUR_PX:
                out.reason = "blur_too_small"
                continue
            if L > MAX_BLUR_PX:
                out.reason = "blur_too_large"
                continue
            lin = linearize(crop)
            white = _white_level(lin)
            angle = float(np.arctan2(blur[1], blur[0]))
            best = None
            for f in LENGTH_FACTORS:
                psf = line_psf(L * f, angle)
                for kw in WIENER_K:
                    rest = wiener_deconvolve(lin, psf, kw)
                    img = encode_restored(rest, white)
                    out.n_crops += 1
                    best = _detect_in(img, (x0, y0), expected_id, pred, det_config, out.rejections)
                    if best is not None:
                        break
                if best is not None:
                    break  # lengths are tried nearest-first: the first validated one is kept
            if best is not None:
                out.observation, out.source, out.reason = best, "deconv", None
                break
        elif method == "ldd":
            if deblur_fn is None:
                continue
            img = np.asarray(deblur_fn(np.ascontiguousarray(crop)))
            if img.shape != crop.shape or img.dtype != np.uint8:
                raise ValueError(f"deblur_fn must return a {crop.shape} uint8 crop, got {img.shape} {img.dtype}")
            out.n_crops += 1
            obs = _detect_in(img, (x0, y0), expected_id, pred, det_config, out.rejections)
            if obs is not None:
                out.observation, out.source, out.reason = obs, "ldd", None
                break
    if out.observation is None and out.reason is None:
        out.reason = "not_found"
        rej = [r for r in out.rejections if r != "other_id_in_crop"]
        if rej:
            out.reason = "rejected"
    out.seconds = time.perf_counter() - t0
    return out


def _chain(outcomes: Sequence[RestoreOutcome]) -> RestoreOutcome:
    """Methods' outcomes tried in order -> the pipeline's outcome: the first validated one
    wins; counts and times add up to the winner; without one, the reason is the last
    skip reason, else "rejected" (candidates of the expected id refused) or "not_found"
    (as :func:`restore_missing` with several methods)."""
    c = RestoreOutcome()
    if outcomes:
        c.blur_px = outcomes[0].blur_px
    for o in outcomes:
        c.rejections.update(o.rejections)
        c.n_crops += o.n_crops
        c.seconds += o.seconds
        if o.observation is not None:
            c.observation, c.source, c.reason = o.observation, o.source, None
            return c
        if o.reason in SKIP_REASONS:
            c.reason = o.reason
    if c.reason is None:
        c.reason = "rejected" if any(r != "other_id_in_crop" for r in c.rejections) else "not_found"
    return c


# ------------------------------------------------------------------- global deblurring ("gdd")
def _tile_starts(n: int, tile: int, step: int) -> list[int]:
    """Starts of tiles of ``tile`` px covering [0, n) with a stride of ``step`` (the last
    one flush with the end)."""
    if n <= tile:
        return [0]
    return sorted(set(range(0, n - tile, step)) | {n - tile})


def _ramp(n: int, overlap: int, first: bool, last: bool) -> np.ndarray:
    """(n,) blending weight of a tile: 1 inside, a linear ramp over the overlap at the
    sides shared with a neighbour (never 0, so every pixel has weight)."""
    w = np.ones(n, np.float32)
    m = min(overlap, n // 2)
    if m > 0:
        r = ((np.arange(m, dtype=np.float32) + 0.5) / m).astype(np.float32)
        if not first:
            w[:m] = np.minimum(w[:m], r)
        if not last:
            w[n - m:] = np.minimum(w[n - m:], r[::-1])
    return w


def deblur_tiled(img: np.ndarray, deblur_fn: DeblurFn, tile_px: int = GDD_TILE_PX, overlap_px: int = GDD_OVERLAP_PX
                 ) -> tuple[np.ndarray, int]:
    """Run ``deblur_fn`` over an image in overlapping tiles and blend them.

    Tiles of ``tile_px`` (smaller where the image is) at a stride of
    ``tile_px - overlap_px``, the last row/column flush with the border; each tile's
    output is weighted by linear ramps over the overlaps and the weighted sum is
    normalised, so an identity ``deblur_fn`` returns the image unchanged and the output
    is on the input's pixel grid (no shift: corners found in it are image coordinates).

    Parameters
    ----------
    img : np.ndarray
        (H, W) uint8.
    deblur_fn : callable
        ``(h, w) uint8 -> (h, w) uint8``.
    tile_px, overlap_px : int

    Returns
    -------
    (np.ndarray, int)
        (H, W) uint8 deblurred image, number of tiles run.
    """
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ValueError(f"deblur_tiled needs a (H, W) uint8 image, got {img.shape} {img.dtype}")
    if tile_px < 32 or not 0 <= 2 * overlap_px < tile_px:
        raise ValueError(f"deblur_tiled needs tile_px >= 32 and overlap_px in [0, tile_px / 2), "
                         f"got {tile_px}, {overlap_px}")
    H, W = img.shape
    step = max(1, tile_px - overlap_px)
    ys, xs = _tile_starts(H, tile_px, step), _tile_starts(W, tile_px, step)
    acc = np.zeros((H, W), np.float32)
    wsum = np.zeros((H, W), np.float32)
    n = 0
    for y in ys:
        th = min(tile_px, H - y)
        wy = _ramp(th, overlap_px, y == ys[0], y == ys[-1])
        for x in xs:
            tw = min(tile_px, W - x)
            tile = np.ascontiguousarray(img[y: y + th, x: x + tw])
            out = np.asarray(deblur_fn(tile))
            if out.shape != tile.shape or out.dtype != np.uint8:
                raise ValueError(f"deblur_fn must return a {tile.shape} uint8 tile, got {out.shape} {out.dtype}")
            w = wy[:, None] * _ramp(tw, overlap_px, x == xs[0], x == xs[-1])[None, :]
            acc[y: y + th, x: x + tw] += w * out
            wsum[y: y + th, x: x + tw] += w
            n += 1
    return np.clip(np.rint(acc / wsum), 0, 255).astype(np.uint8), n


def gdd_region(rects: Sequence[tuple[int, int, int, int]], shape: tuple[int, int], margin_px: float
               ) -> tuple[int, int, int, int] | None:
    """The GDD region: the bounding box of the missing tags' crops (:func:`crop_rect`)
    grown by ``margin_px`` and clipped to the image, (x0, y0, x1, y1); None without crops."""
    if not rects:
        return None
    r = np.array(rects, float)
    m = float(margin_px)
    H, W = shape
    x0, y0 = max(int(np.floor(r[:, 0].min() - m)), 0), max(int(np.floor(r[:, 1].min() - m)), 0)
    x1, y1 = min(int(np.ceil(r[:, 2].max() + m)), W), min(int(np.ceil(r[:, 3].max() + m)), H)
    return x0, y0, x1, y1


def restore_frame_gdd(gray: np.ndarray, targets: Sequence[tuple[int, Prediction]], exposure_s: float,
                      det_config: DetectorConfig, deblur_fn: DeblurFn | None, tile_px: int = GDD_TILE_PX,
                      overlap_px: int = GDD_OVERLAP_PX) -> tuple[dict[int, RestoreOutcome], dict]:
    """Global deblurring ("gdd", the paper's GDD) of one frame for its missing tags.

    The region of the frame holding the missing tags (:func:`gdd_region`: the bounding
    box of their crops plus :data:`GDD_MARGIN_PX`; the paper deblurs the whole frame, but
    outside this box there is no missing tag to find) is deblurred by ``deblur_fn`` in
    overlapping tiles (:func:`deblur_tiled`) and detected (:data:`QUAD_DECIMATES` in order,
    until every target is found). A detection is a candidate only for a target of its
    own id and is accepted through :func:`validate_detection` against that target's
    prediction (position bound, size); the best decision margin wins. Detections of
    other ids (tags seen raw, reference tags) are counted, never relabelled.

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 frame.
    targets : sequence of (tag_id, Prediction)
        The frame's missing tags.
    exposure_s : float
        Shutter time, s (sizes the crops by the predicted streak; 0: no streak).
    det_config : DetectorConfig
    deblur_fn : callable or None
        ``(h, w) uint8 -> (h, w) uint8``; None: every target fails with "no_model".
    tile_px, overlap_px : int
        The tiles (:func:`deblur_tiled`; the pipeline's: :data:`GDD_TILE_PX`, :data:`GDD_OVERLAP_PX`).

    Returns
    -------
    (dict, dict)
        tag_id -> :class:`RestoreOutcome` (source "gdd"; ``seconds`` the frame's time
        shared equally, ``n_crops`` 0; the region's detections of other ids are counted
        as ``rejections["other_id_in_crop"]`` of the first target), and the frame's
        record: ``ms`` (deblur + detect), ``n_tiles``, ``region`` (x0, y0, x1, y1),
        ``region_px`` (its area), ``other_id_in_crop``.
    """
    t0 = time.perf_counter()
    outs: dict[int, RestoreOutcome] = {}
    preds: dict[int, Prediction] = {}
    rects = []
    for tid, pred in targets:
        o = outs[int(tid)] = RestoreOutcome()
        blur = np.array([pred.vu, pred.vv]) * exposure_s if exposure_s > 0 else np.zeros(2)
        o.blur_px = float(np.hypot(*blur)) if exposure_s > 0 else float("nan")
        rect = crop_rect(pred, blur, gray.shape)
        if rect is None:
            o.reason = "outside"
            continue
        if deblur_fn is None:
            o.reason = "no_model"
            continue
        preds[int(tid)] = pred
        rects.append(rect)
    info = {"ms": 0.0, "n_tiles": 0, "region": None, "region_px": 0, "other_id_in_crop": 0}
    region = gdd_region(rects, gray.shape, GDD_MARGIN_PX)
    if region is not None:
        x0, y0, x1, y1 = region
        img, n_tiles = deblur_tiled(np.ascontiguousarray(gray[y0:y1, x0:x1]), deblur_fn, tile_px, overlap_px)
        info.update(n_tiles=n_tiles, region=[x0, y0, x1, y1], region_px=int((x1 - x0) * (y1 - y0)))
        best: dict[int, TagObservation] = {}
        for q in QUAD_DECIMATES:
            todo = set(preds) - set(best)
            if not todo:
                break
            for obs in detect_frame(img, det_config, region=None, quad_decimate=q):
                tid = int(obs.tag_id)
                if tid not in todo:
                    if tid not in best:
                        info["other_id_in_crop"] += 1
                    continue
                obs.corners = obs.corners + np.array([x0, y0], float)
                obs.u += x0
                obs.v += y0
                why = validate_detection(obs, tid, preds[tid])
                if why is not None:
                    outs[tid].rejections[why] += 1
                    continue
                if tid not in best or obs.decision_margin > best[tid].decision_margin:
                    best[tid] = obs
            # a target found at this decimation is not looked for again at the next
        for tid in preds:
            o = outs[tid]
            if tid in best:
                o.observation, o.source = best[tid], "gdd"
            else:
                o.reason = "rejected" if o.rejections else "not_found"
        # the region's detections of other ids, counted once per frame (on its first target)
        if info["other_id_in_crop"]:
            outs[next(iter(preds))].rejections["other_id_in_crop"] += info["other_id_in_crop"]
    seconds = time.perf_counter() - t0
    info["ms"] = 1e3 * seconds
    for o in outs.values():
        o.seconds = seconds / max(len(outs), 1)
    return outs, info


@dataclass
class RestoreStats:
    """Counts and timings of one camera's restoration (summary.json).

    ``restored`` / ``failed`` / ``rejections`` / ``n_crops`` / ``chosen_seconds`` are those
    of the pipeline's choice (``methods`` in order); ``method_*`` count every method's
    own tries (with ``ablation``, every method on every sample); ``gdd_*`` the frames
    deblurred globally.
    """

    missing: int = 0
    unpredicted: int = 0
    attempts: int = 0
    restored: Counter = field(default_factory=Counter)
    failed: Counter = field(default_factory=Counter)
    rejections: Counter = field(default_factory=Counter)
    n_crops: int = 0
    seconds: float = 0.0
    chosen_seconds: float = 0.0
    decode_seconds: float = 0.0
    by_tag: dict = field(default_factory=dict)
    ablation: bool = False
    method_attempts: Counter = field(default_factory=Counter)
    method_restored: Counter = field(default_factory=Counter)
    method_crops: Counter = field(default_factory=Counter)
    method_seconds: Counter = field(default_factory=Counter)
    method_rejections: dict = field(default_factory=dict)
    gdd_frames: int = 0
    gdd_tiles: int = 0
    gdd_region_px: int = 0
    gdd_other_ids: int = 0

    def methods_json(self) -> dict:
        """Per method: tries, restorations, rejections; gdd's frames, tiles and regions (no times)."""
        out = {}
        for m in [m for m in METHODS if self.method_attempts.get(m)]:
            d = {"attempts": int(self.method_attempts[m]), "restored": int(self.method_restored[m]),
                 "rejected": dict(self.method_rejections.get(m, {}))}
            if m == "gdd":
                d.update(frames=self.gdd_frames, tiles=self.gdd_tiles,
                         mean_region_px=self.gdd_region_px / self.gdd_frames if self.gdd_frames else None,
                         other_id_in_region=self.gdd_other_ids)
            else:
                d.update(crops=int(self.method_crops[m]))
            out[m] = d
        return out

    def timing_json(self) -> dict:
        """The times: ms per try and per crop of the chosen methods, the restore and decode seconds, and per
        method ms per try / per crop (deconv, ldd) / per frame (gdd). Apart from :meth:`to_json`: a
        time differs between identical runs, so it goes to stages/timing/, not into a cached output."""
        methods = {}
        for m in [m for m in METHODS if self.method_attempts.get(m)]:
            n, sec = self.method_attempts[m], self.method_seconds[m]
            d = {"ms_per_attempt": 1e3 * sec / n}
            if m == "gdd":
                d["ms_per_frame"] = 1e3 * sec / self.gdd_frames if self.gdd_frames else None
            else:
                c = self.method_crops[m]
                d["ms_per_crop"] = 1e3 * sec / c if c else None
            methods[m] = d
        return {"ms_per_crop": 1e3 * self.chosen_seconds / self.n_crops if self.n_crops else None,
                "ms_per_attempt": 1e3 * self.chosen_seconds / self.attempts if self.attempts else None,
                "restore_seconds": self.seconds, "decode_seconds": self.decode_seconds, "methods": methods}

    def to_json(self) -> dict:
        """The counts (stages/restore/summary.json); the times are :meth:`timing_json`'s."""
        return {
            "missing": self.missing, "unpredicted": self.unpredicted, "attempts": self.attempts,
            "restored": dict(self.restored), "restored_total": int(sum(self.restored.values())),
            "failed": dict(self.failed), "rejected": dict(self.rejections),
            "rejected_total": int(sum(v for k, v in self.rejections.items() if k != "other_id_in_crop")),
            "n_crops": self.n_crops,
            "by_tag": {str(k): v for k, v in sorted(self.by_tag.items())},
            "ablation": self.ablation, "methods": self.methods_json(),
        }


#: the ablation table's column that is a time (ms of a sample's try): left out of the cached
#: stages/restore/ablation.parquet, summed into stages/timing/ by :func:`ablation_timing`
ABLATION_TIME_COLUMN = "ms"


def ablation_timing(ablation: pd.DataFrame) -> dict:
    """ms per frame (gdd: deblur of the region's tiles + detection) and per crop (ldd,
    deconv), from the per-method outcomes (``ms``, ``n_crops``); samples a method could not
    try (no streak, outside, no model) left out."""
    out = {}
    skip = ["no_exposure", "blur_too_small", "blur_too_large", "outside", "no_model"]
    for m, a in ablation.groupby("method", sort=False):
        tried = a[~a["reason"].isin(skip) | a["success"].astype(bool)]
        if not len(tried):
            continue
        d = {"ms_per_attempt": float(tried["ms"].mean()), "attempts": int(len(tried))}
        if m == "gdd":
            per_frame = a.groupby(["camera", "frame"])["ms"].sum()  # a frame's time is shared by its rows
            keys = set(zip(tried["camera"], tried["frame"]))
            per_frame = per_frame[[k in keys for k in per_frame.index]]
            d.update(ms_per_frame=float(per_frame.mean()), ms_per_frame_median=float(per_frame.median()),
                     frames=int(len(per_frame)))
        else:
            n = int(tried["n_crops"].sum())
            d.update(ms_per_crop=float(tried["ms"].sum() / n) if n else None, crops=n)
        out[str(m)] = d
    return out


def _pred_of(row) -> Prediction:
    return Prediction(float(row.u), float(row.v), float(row.vu_px_s), float(row.vv_px_s), float(row.sigma_px),
                      float(row.sigma_v_px_s), float(row.side_px), str(row.pred_source))


def restore_video(video_path: str | Path, raw: pd.DataFrame, tag_ids: Sequence[int], exposure_s: float,
                  readout_s: float, methods: Sequence[str], det_config: DetectorConfig, ablation: bool = False,
                  predictions: pd.DataFrame | None = None, fps: float | None = None,
                  height_px: int | None = None, n_frames: int | None = None,
                  deblur_fn: DeblurFn | None = None, clock=None) -> pd.DataFrame:
    """Restore the raw misses of one camera's video.

    Parameters
    ----------
    video_path : str or Path
    raw : pd.DataFrame
        Raw detections on the camera's clock (frame, tag_id, u, v, corners, tau_s, ...).
    tag_ids : sequence of int
        Tags to restore.
    exposure_s, readout_s : float
        Shutter and rolling-shutter readout times, s.
    methods : sequence of str
        Of :data:`METHODS`, tried in this order per missing tag; the first validated one wins.
    det_config : DetectorConfig
    ablation : bool
        Also try every method of :data:`METHODS` independently on every missing sample
        (the learned ones only with ``deblur_fn``) and record each outcome (the paper's
        ablation); the restored detections are the same as without it.
    predictions : pd.DataFrame, optional
        From :func:`predict_missing` (frame, tag_id, u, v, vu_px_s, vv_px_s, sigma_px,
        sigma_v_px_s, side_px, pred_source); default: own-track predictions of
        :func:`find_missing`'s frames.
    fps, height_px, n_frames : optional
        Video properties (probed when not given).
    deblur_fn : callable, optional
        Learned deblurring for methods "ldd" and "gdd".
    clock : optional
        The camera's frame clock (:func:`shakecam.clocks.frame_clock`; default ``fps``).

    Returns
    -------
    pd.DataFrame
        Restored detections, columns :data:`RESTORED_COLUMNS` (source "deconv" / "ldd",
        tau_s mid-exposure of the detected row); ``attrs["restore_stats"]`` holds a
        :class:`RestoreStats` and ``attrs["outcomes"]`` a per-attempt table
        (frame, tag_id, source, reason, blur_px, sigma_px, ms) of the pipeline's choice;
        with ``ablation``, ``attrs["ablation"]`` one row per (sample, method)
        (:data:`ABLATION_COLUMNS` without "camera").
    """
    from .video import iter_gray_frames_at, probe_video

    unknown = [m for m in methods if m not in METHODS]
    if unknown or len(set(methods)) != len(methods):
        raise ValueError(f"restoration methods {list(methods)}: expected distinct methods of {list(METHODS)}")
    if fps is None or height_px is None or n_frames is None:
        info = probe_video(video_path)
        fps, height_px, n_frames = info.fps, info.height, info.n_frames
    clock = fps if clock is None else clock
    stats = RestoreStats()
    if predictions is None:
        missing = find_missing(raw, tag_ids, n_frames)
        stats.missing = len(missing)
        predictions = predict_missing(raw, missing, fps, height_px, exposure_s, readout_s, clock=clock)
        stats.unpredicted = int(predictions.attrs.get("n_unpredicted", 0))
    else:
        stats.missing = len(predictions) + int(predictions.attrs.get("n_unpredicted", 0))
        stats.unpredicted = int(predictions.attrs.get("n_unpredicted", 0))
    predictions = predictions[predictions["tag_id"].isin(list(tag_ids))]
    by_frame = {int(k): g for k, g in predictions.groupby("frame")}
    # methods run: the pipeline's, then (ablation) every other known one that can run
    run = list(methods)
    if ablation:
        run += [m for m in METHODS if m not in run and (deblur_fn is not None or m not in LEARNED_METHODS)]
    stats.ablation = bool(ablation)
    rows: list[tuple[int, TagObservation]] = []
    sources: list[str] = []
    outcomes = []
    abl_rows = []
    t_dec = time.perf_counter()
    t_restore = 0.0
    for k, gray in iter_gray_frames_at(video_path, set(by_frame)):
        t1 = time.perf_counter()
        preds = {int(row.tag_id): _pred_of(row) for row in by_frame[k].itertuples(index=False)}
        tried: dict[int, dict[str, RestoreOutcome]] = {t: {} for t in preds}
        for m in run:
            pending = [t for t in preds
                       if ablation or not any(o.observation is not None for o in tried[t].values())]
            if not pending:
                continue
            if m == "gdd":
                outs, info = restore_frame_gdd(gray, [(t, preds[t]) for t in pending], exposure_s, det_config,
                                               deblur_fn)
                if info["n_tiles"]:
                    stats.gdd_frames += 1
                    stats.gdd_tiles += info["n_tiles"]
                    stats.gdd_region_px += info["region_px"]
                    stats.gdd_other_ids += info["other_id_in_crop"]
            else:
                outs = {t: restore_missing(gray, t, preds[t], exposure_s, (m,), det_config, deblur_fn)
                        for t in pending}
            for t, o in outs.items():
                tried[t][m] = o
                if o.reason in SKIP_REASONS:
                    continue  # not tried (no streak to undo, outside, no model)
                stats.method_attempts[m] += 1
                stats.method_seconds[m] += o.seconds
                stats.method_crops[m] += o.n_crops
                stats.method_restored[m] += o.observation is not None
                stats.method_rejections.setdefault(m, Counter()).update(o.rejections)
        for tid, pred in preds.items():
            res = _chain([tried[tid][m] for m in methods if m in tried[tid]])
            stats.attempts += 1
            stats.n_crops += res.n_crops
            stats.chosen_seconds += res.seconds
            stats.rejections.update(res.rejections)
            tag_stat = stats.by_tag.setdefault(tid, {"attempts": 0, "restored": 0})
            tag_stat["attempts"] += 1
            if res.observation is not None:
                stats.restored[res.source] += 1
                tag_stat["restored"] += 1
                rows.append((k, res.observation))
                sources.append(res.source)
            else:
                stats.failed[res.reason] += 1
            outcomes.append((k, tid, res.source, res.reason, res.blur_px, pred.sigma_px,
                             1e3 * res.seconds, res.n_crops))
            if ablation:
                for m, o in tried[tid].items():
                    ob = o.observation
                    abl_rows.append((k, tid, m, ob is not None, ob is not None and m == res.source, o.reason,
                                     ob.u if ob else np.nan, ob.v if ob else np.nan, np.nan,
                                     ob.decision_margin if ob else np.nan, o.blur_px, pred.sigma_px,
                                     1e3 * o.seconds, o.n_crops, o.rejections["position"], o.rejections["size"],
                                     o.rejections["wrong_id"], o.rejections["other_id_in_crop"]))
        t_restore += time.perf_counter() - t1
    stats.seconds = t_restore
    stats.decode_seconds = time.perf_counter() - t_dec - t_restore
    df = observations_to_frame(rows)
    if len(df):
        # observations_to_frame sorts by (frame, tag_id): carry the source along the same order
        src = pd.Series(sources, index=pd.MultiIndex.from_tuples([(k, o.tag_id) for k, o in rows]))
        df["source"] = [src.loc[(f, t)] for f, t in zip(df["frame"], df["tag_id"])]
    df["tau_s"] = clocks.exposure_mid_tau_s(df["frame"].to_numpy(), df["v"].to_numpy(), clock, exposure_s,
                                            readout_s, height_px) if len(df) else pd.Series(dtype="float64")
    df = df[RESTORED_COLUMNS]
    df.attrs["restore_stats"] = stats
    df.attrs["outcomes"] = pd.DataFrame(outcomes, columns=["frame", "tag_id", "source", "reason", "blur_px",
                                                           "sigma_px", "ms", "n_crops"])
    if ablation:
        abl = pd.DataFrame(abl_rows, columns=ABLATION_COLUMNS[1:])
        ok = abl["success"].to_numpy(bool)
        if ok.any():  # mid-exposure of the restored row, as for the restored detections
            abl.loc[ok, "tau_s"] = clocks.exposure_mid_tau_s(abl.loc[ok, "frame"].to_numpy(), abl.loc[ok, "v"].to_numpy(),
                                                             clock, exposure_s, readout_s, height_px)
        df.attrs["ablation"] = abl
    log.info("restore %s: %d missing, %d attempts, restored %s, failed %s, rejected %s, %.2f ms/crop",
             Path(video_path).name, stats.missing, stats.attempts, dict(stats.restored), dict(stats.failed),
             dict(stats.rejections), 1e3 * stats.chosen_seconds / max(stats.n_crops, 1))
    return df
