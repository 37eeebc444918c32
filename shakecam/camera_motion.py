"""A camera that moves during the record: found from its reference tags, re-posed, flagged.

A camera's pose is solved from the reference tags at rest (the rest window, shakecam.measure.fit_pose).
A tripod touched during the test turns the camera a little: every later pixel is read through the
wrong pose (2 px are millimetres at the roof). So the reference tags are watched over the whole
record, not only at rest.

They ride on the table, though: during the excitation their images move with the table's X motion
as well as with the camera. Both move every reference tag's image at once, but not alike. The table
moves rigidly along X only, so it moves each tag's image by that tag's own pixels per millimetre
(perspective: a nearer tag moves more); a turn of the camera about its centre moves them nearly
alike (a shift and a roll of the whole image). So each frame is solved for four unknowns, the
table's X translation and the camera's small rotation about its centre, from the reference tags'
image positions against their rest positions (their medians in the rest window). The rotation's
series is flat at rest and during the excitation alike, and steps where the camera was moved.

A step (:func:`find_pose_changes`) is a median of the frames after a candidate boundary that differs
from the median of the frames before by more than :data:`CHANGE_SIGMAS` stds of that difference: the
frames' noise, averaged down by the windows, plus what a systematic error of :data:`DETECTION_BIAS_PX`
in every tag could fake through this camera's geometry (the turn that mimics the table's X is the
least determined). Between steps the camera holds a pose (a :class:`PoseSegment`): the rest pose
turned about the camera's centre by the segment's median rotation, solved again with the table's X
fixed where the other cameras see the table still (the rest before and after the excitation: "the
rest windows bound it"). Frames between two poses (a camera still swinging after the knock) are a
transition and measure nothing.

A rotation about the centre maps every ray of one segment onto a ray of the rest pose exactly, so a
later segment's pixels can be read in the rest pose's image (:func:`in_rest_pose_pixels`): the
measure step's geometry, the rest positions and the interpolation across cameras stay as they are.
A camera that is also displaced (its centre moves) is only approximately a rotation: the segment's
rms says how well it fits (:data:`MAX_SEGMENT_RMS_PX`, a warning above it).

Not handled: a move inside the rest window (the rest positions mix two poses: a warning,
shakecam.conditions.pose_conditions), a slow drift (no step to find), a shift of the camera along the
table's X axis (the same image motion as the table's; a tag fixed to the floor or a wall would tell
them apart, the campaign format has none yet), a move smaller than the thresholds (docs/measurement.md:
about 0.3 px across the table's X for a camera facing the table square-on, less otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .geometry import CameraModel, project_points, undistort_points
from .io import read_json

__all__ = [
    "PoseSeries",
    "PoseChange",
    "PoseSegment",
    "CameraMotion",
    "reference_pose_series",
    "find_pose_changes",
    "camera_motion",
    "rotation_shift_roll",
    "in_rest_pose_pixels",
    "segments_from_json",
    "camera_motions",
    "steady_detections",
    "still_table_x",
]

#: a frame is solved only with at least this many reference tags (4 unknowns, 2 equations a tag:
#: three would leave two redundant equations, too few to reject a bad corner)
MIN_TAGS_PER_FRAME = 4
#: Gauss-Newton iterations of the per-frame solve: the model is nearly linear (a few px of image
#: motion per frame against ~1000 px of focal length); the third changes nothing measurable
GAUSS_NEWTON_ITERATIONS = 3
#: a tag whose residual in a frame is above this many times the frame's median residual, and above
#: OUTLIER_MIN_PX, is left out of that frame (a corner the detector got wrong)
OUTLIER_FACTOR = 6.0
OUTLIER_MIN_PX = 0.3
#: the two windows compared at a candidate boundary: this long each (s; at least
#: MIN_WINDOW_FRAMES frames): long enough for the median to average the table's oscillation's leak
#: (a few cycles of 1-6 Hz), short enough that the found boundary is within a fraction of it
CHANGE_WINDOW_S = 0.5
MIN_WINDOW_FRAMES = 5
#: a step is a camera move when the two windows' medians differ by more than this many stds of
#: their difference. The unmoved cameras of the demo and the lab campaigns reach 0.7-1.8 somewhere
#: in their records (the excitation's start, where the detector's bias steps); a 2 px move of the
#: lab's cameras is 130-160 (docs/measurement.md)
CHANGE_SIGMAS = 6.0
#: a systematic error of every reference tag's detected centre that the windows do not average away:
#: the detector's rest-to-motion step (docs/measurement.md: at most 0.031 px over the demo's 24
#: camera-tags after the template fit), px
DETECTION_BIAS_PX = 0.03
#: the table is still around an instant when its X (as another camera sees it) stays within this many
#: stds of its X at rest over the window of CHANGE_WINDOW_S around it
TABLE_STILL_SIGMAS = 5.0
#: a frame near a change whose rotation is more than this many stds (of one frame) from its
#: segment's median is a transition: the camera still moving
TRANSITION_SIGMAS = 5.0
#: a segment shorter than this (frames) is not re-posed: its frames are a transition
MIN_SEGMENT_FRAMES = 5
#: at most this many changes per camera (a camera that keeps moving is not measured by segments)
MAX_CHANGES = 10
#: a later segment whose reference tags fit its pose (a rotation of the rest pose about the
#: centre, the table's X per frame) worse than this rms (px) was not only turned: a warning
MAX_SEGMENT_RMS_PX = 0.5
#: the median's std over n samples of white noise is sqrt(pi / 2) sigma / sqrt(n)
MEDIAN_STD_FACTOR = float(np.sqrt(np.pi / 2.0))
#: MAD -> std of a normal distribution
MAD_TO_STD = 1.4826


@dataclass
class PoseSeries:
    """Per frame with >= :data:`MIN_TAGS_PER_FRAME` reference tags: the table's X and the camera's
    rotation from its rest pose.

    frame (F,), tau_s (F,) mean time stamp of the frame's reference tags (camera clock), table_x_mm
    (F,), rotation (F, 3) rad (camera-frame rotation vector: ``x_cam' = exp([w]) x_cam``), n_tags (F,),
    rms_px (F,) the frame's residual; ``rest`` (F,) the frames in the rest window;
    ``tags`` the reference tags used, ``rest_uv`` (T, 2) their rest pixels.
    """

    frame: np.ndarray
    tau_s: np.ndarray
    table_x_mm: np.ndarray
    rotation: np.ndarray
    n_tags: np.ndarray
    rms_px: np.ndarray
    rest: np.ndarray
    tags: list
    rest_uv: np.ndarray
    #: (3, 3) px^2 / rad^2: a rotation w moves the reference tags' images by sqrt(w^T G w) px rms
    image_metric: np.ndarray = field(default_factory=lambda: np.eye(3))
    #: (F, 3, 3) the rotation's covariance per px^2 of each tag's pixel error (rad^2 / px^2): large
    #: along the turn that mimics the table's X (the two are told apart by perspective alone)
    rotation_cov: np.ndarray | None = None
    #: (F, 3) rad: the rotation solved with the table's X fixed where it is known from elsewhere
    #: (reference_pose_series's ``table_x_at``), NaN where it is not
    rotation_known_x: np.ndarray | None = None

    def image_motion_px(self, w: np.ndarray) -> np.ndarray:
        """(...,) how far rotations ``w`` (..., 3) rad move the reference tags' images, px rms."""
        w = np.asarray(w, float)
        return np.sqrt(np.einsum("...i,ij,...j->...", w, self.image_metric, w))


@dataclass
class PoseChange:
    """A step of a camera's pose between frame ``last_frame_before`` and ``first_frame_after``
    (frames between them, when any, are the transition)."""

    last_frame_before: int
    first_frame_after: int
    tau_s: float  # camera clock, half-way between the two frames' time stamps
    image_motion_px: float  # rms over the reference tags of the image motion of the step
    shift_px: np.ndarray  # (2,) of the principal point's image
    roll_deg: float
    sigmas: float  # the step in stds of its noise


@dataclass
class PoseSegment:
    """Frames ``first_frame`` .. ``last_frame`` (camera frame indices) with one pose."""

    first_frame: int
    last_frame: int
    camera: CameraModel
    rotation: np.ndarray  # (3,) rad, from the rest pose (0: the rest pose itself)
    shift_px: np.ndarray  # (2,)
    roll_deg: float
    n_frames: int  # frames with reference tags in it
    rms_px: float  # the reference tags' residual under this pose (and the table's X per frame)
    n_still: int = 0  # of them with the table's X known (the pose is their median where there are enough)

    def to_json_dict(self) -> dict:
        return {"first_frame": int(self.first_frame), "last_frame": int(self.last_frame),
               **self.camera.to_json_dict(), "shift_px": [float(x) for x in self.shift_px],
               "rotation": [float(x) for x in self.rotation], "roll_deg": float(self.roll_deg),
               "n_frames": int(self.n_frames), "n_frames_table_still": int(self.n_still),
               "reprojection_rms_px": float(self.rms_px)}


@dataclass
class CameraMotion:
    """One camera's pose over its record: segments (the first holds the rest window) and the
    changes between them."""

    segments: list
    changes: list
    transition_frames: np.ndarray  # frames between two poses: left out of the measurement
    noise_px: float  # one frame's rotation noise as image motion (rms over the three axes), px
    series: PoseSeries | None = None
    #: the rest window holds a change: its rest positions mix two poses
    change_in_rest: bool = False

    @property
    def moved(self) -> bool:
        return bool(self.changes)

    def frame_segment(self, frames: np.ndarray) -> np.ndarray:
        """(N,) index of the segment of each frame, -1 between two segments (a transition)."""
        frames = np.asarray(frames)
        out = np.full(frames.shape, -1, np.int64)
        for i, s in enumerate(self.segments):
            out[(frames >= s.first_frame) & (frames <= s.last_frame)] = i
        return out

    def to_json_dict(self, to_reference_s) -> dict:
        """poses.json's ``camera_motion`` of one camera; ``to_reference_s``: camera clock -> reference (s)."""
        return {"moved": self.moved,
                "changes": [{"time_s": float(to_reference_s(c.tau_s)), "last_frame_before": int(c.last_frame_before),
                             "first_frame_after": int(c.first_frame_after), "image_motion_px": float(c.image_motion_px),
                             "shift_px": [float(x) for x in c.shift_px], "roll_deg": float(c.roll_deg),
                             "sigmas": float(c.sigmas) if np.isfinite(c.sigmas) else None} for c in self.changes],
                "transition_frames": [int(f) for f in self.transition_frames],
                "noise_px": float(self.noise_px) if np.isfinite(self.noise_px) else None,
                "n_frames_solved": int(len(self.series.frame)) if self.series is not None else None,
                "change_in_rest_window": bool(self.change_in_rest),
                "change_sigmas": CHANGE_SIGMAS, "detection_bias_px": DETECTION_BIAS_PX}


# ------------------------------------------------------------------------------ rotations
def _rodrigues(w: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices."""
    w = np.asarray(w, float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    kx = np.zeros(w.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    kx[..., 1, 0], kx[..., 2, 0], kx[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(theta > 1e-12, np.sin(theta) / theta, 1.0 - theta ** 2 / 6.0)
        b = np.where(theta > 1e-12, (1.0 - np.cos(theta)) / theta ** 2, 0.5 - theta ** 2 / 24.0)
    return np.eye(3) + a * kx + b * kx @ kx


def rotation_shift_roll(dR: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, float]:
    """A camera-frame rotation ``dR`` (3, 3) as the simulator's bump describes one
    (shakecam.simulate.scene.bump_rotation): the shift of the principal point's image (2,) px and
    the roll about the optical axis, deg (``dR = turn @ roll``, turn the shortest rotation moving
    the optical axis)."""
    z = dR[:, 2]
    shift = np.array([K[0, 0] * z[0] / z[2], K[1, 1] * z[1] / z[2]])
    axis = np.cross([0.0, 0.0, 1.0], z)
    s, c = np.linalg.norm(axis), z[2]
    turn = np.eye(3)
    if s > 1e-15:
        k = axis / s
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        turn = np.eye(3) + s * kx + (1.0 - c) * kx @ kx
    roll = turn.T @ dR
    return shift, float(np.degrees(np.arctan2(roll[1, 0], roll[0, 0])))


def _rotated_camera(camera: CameraModel, w: np.ndarray) -> CameraModel:
    """The camera turned about its centre by the camera-frame rotation vector ``w``."""
    dR = _rodrigues(np.asarray(w, float))
    return CameraModel(K=camera.K, dist=camera.dist, R=dR @ camera.R, t=dR @ camera.t, model=camera.model)


# ------------------------------------------------------------------------------ the series
def _project_cam(xc: np.ndarray, camera: CameraModel) -> np.ndarray:
    """Camera-frame points (N, 3) -> recorded pixels (N, 2), the camera's lens."""
    return project_points(xc, CameraModel(K=camera.K, dist=camera.dist, R=np.eye(3), t=np.zeros(3),
                                          model=camera.model))


def reference_pose_series(det: pd.DataFrame, in_rest: np.ndarray, reference_tags: dict, camera: CameraModel,
                          table_x_at=None) -> PoseSeries:
    """Per frame, the table's X translation and the camera's rotation about its centre from the rest pose.

    det: one camera's detections (frame, tag_id, u, v, tau_s); in_rest (len(det),) bool: the rows in
    the rest window; reference_tags: id -> (3,) world centre at rest, mm; camera: the rest pose.

    Each reference tag's predicted pixel in frame k is its rest pixel plus the change the model
    makes: ``pi(dR_k (R (X + x_k e_X) + t)) - pi(R X + t)``, with ``x_k`` the table's X at the tag's
    own time stamp (rolling shutter: ``x_k`` plus the table's speed, from the neighbouring frames,
    times the tag's time from the frame's mean) and ``dR_k`` the camera's rotation. The rest pixel is
    observed, so the pose's own misfit at rest (intrinsics, the tags' surveyed positions) cancels.

    ``table_x_at``: camera-clock times (F,) -> the table's X measured elsewhere (mm; NaN where not
    known), e.g. by the other cameras where the table is still: where it is known, the rotation is
    solved again with it fixed (``rotation_known_x``). Free, the table's X and the turn that mimics it
    share a few hundredths of a pixel of the tags' errors between them; fixed, the turn has them alone.
    """
    in_rest = np.asarray(in_rest, bool)
    is_ref = det["tag_id"].isin(list(reference_tags)).to_numpy()
    ref, rest_rows = det[is_ref], in_rest[is_ref]
    rest_uv = ref[rest_rows].groupby("tag_id")[["u", "v"]].median()
    tags = [int(t) for t in rest_uv.index]
    empty = PoseSeries(np.empty(0, np.int64), np.empty(0), np.empty(0), np.empty((0, 3)), np.empty(0, np.int64),
                       np.empty(0), np.empty(0, bool), tags, rest_uv.to_numpy(float))
    if len(tags) < MIN_TAGS_PER_FRAME:
        return empty
    sel = ref["tag_id"].isin(tags).to_numpy()
    ref, rest_rows = ref[sel], rest_rows[sel]
    frames, fi = np.unique(ref["frame"].to_numpy(), return_inverse=True)
    ti = np.searchsorted(np.array(tags), ref["tag_id"].to_numpy())
    F, T = len(frames), len(tags)
    uv = np.full((F, T, 2), np.nan)
    uv[fi, ti] = ref[["u", "v"]].to_numpy(float)
    tau = np.full((F, T), np.nan)
    tau[fi, ti] = ref["tau_s"].to_numpy(float)
    frame_rest = np.zeros(F, bool)
    frame_rest[fi[rest_rows]] = True
    seen = np.all(np.isfinite(uv), axis=2)
    keep = seen.sum(axis=1) >= MIN_TAGS_PER_FRAME
    frames, uv, tau, seen, frame_rest = frames[keep], uv[keep], tau[keep], seen[keep], frame_rest[keep]
    F = len(frames)
    if F == 0:
        return empty
    uv0 = rest_uv.to_numpy(float)  # (T, 2)
    X = np.array([reference_tags[t] for t in tags], float)  # (T, 3)
    xc = X @ camera.R.T + camera.t  # (T, 3) camera-frame rest points
    ex_c = camera.R[:, 0]  # (3,) the table's X axis in the camera frame
    pi0 = _project_cam(xc, camera)  # (T, 2)
    with np.errstate(invalid="ignore"):
        tau_mean = np.nanmean(np.where(seen, tau, np.nan), axis=1)  # (F,)
    dt = np.where(seen, tau - tau_mean[:, None], 0.0)  # (F, T) each tag's time from the frame's mean

    def predict(p: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """(F, 4) parameters (x_mm, w (3,)) and (F,) table speed -> (F, T, 2) predicted pixels."""
        x = p[:, 0][:, None] + speed[:, None] * dt  # (F, T)
        pts = xc[None, :, :] + x[..., None] * ex_c[None, None, :]  # (F, T, 3)
        dR = _rodrigues(p[:, 1:])  # (F, 3, 3)
        pts = np.einsum("fij,ftj->fti", dR, pts)
        return uv0[None] + _project_cam(pts.reshape(-1, 3), camera).reshape(F, T, 2) - pi0[None]

    # steps of the numerical Jacobian: 1 um of table, 1 urad of turn (~1e-3 px): far above the
    # rounding of ~1e3 px coordinates, far below the model's curvature
    steps = np.array([1e-3, 1e-6, 1e-6, 1e-6])
    w_obs = seen.astype(float)  # (F, T)
    p = np.zeros((F, 4))
    speed = np.zeros(F)
    for it in range(2 * GAUSS_NEWTON_ITERATIONS):
        if it == GAUSS_NEWTON_ITERATIONS and np.any(dt != 0):
            # rolling shutter: the table's speed from the neighbouring frames' X, then solve again
            speed = np.gradient(p[:, 0], tau_mean) if F > 2 else np.zeros(F)
        elif it >= GAUSS_NEWTON_ITERATIONS and not np.any(dt != 0):
            break
        pred = predict(p, speed)
        r = np.where(seen[..., None], uv - pred, 0.0)  # (F, T, 2)
        J = np.empty((F, T, 2, 4))
        for j in range(4):
            dp = np.zeros(4)
            dp[j] = steps[j]
            J[..., j] = (predict(p + dp, speed) - predict(p - dp, speed)) / (2 * steps[j])
        J = np.where(seen[..., None, None], J, 0.0)
        A = np.einsum("ft,ftki,ftkj->fij", w_obs, J, J)
        b = np.einsum("ft,ftki,ftk->fi", w_obs, J, r)
        p = p + np.linalg.solve(A + 1e-12 * np.eye(4), b[..., None])[..., 0]
        if it == GAUSS_NEWTON_ITERATIONS - 2:
            # a corner the detector got wrong: out of its frame before the last iterations
            res = np.hypot(*np.moveaxis(np.where(seen[..., None], uv - predict(p, speed), np.nan), -1, 0))
            med = np.nanmedian(res, axis=1, keepdims=True)
            bad = seen & (res > np.maximum(OUTLIER_FACTOR * med, OUTLIER_MIN_PX))
            if bad.any():
                keep_f = (seen & ~bad).sum(axis=1) >= MIN_TAGS_PER_FRAME
                w_obs = np.where(bad & keep_f[:, None], 0.0, w_obs)
    rot_known = np.full((F, 3), np.nan)
    x_known = np.asarray(table_x_at(tau_mean), float) if table_x_at is not None else np.full(F, np.nan)
    if np.isfinite(x_known).any():
        q = p.copy()
        q[:, 0] = np.where(np.isfinite(x_known), x_known, p[:, 0])
        for _ in range(GAUSS_NEWTON_ITERATIONS):
            r = np.where(seen[..., None], uv - predict(q, speed), 0.0)
            Jk = np.empty((F, T, 2, 3))
            for j in range(1, 4):
                dp = np.zeros(4)
                dp[j] = steps[j]
                Jk[..., j - 1] = (predict(q + dp, speed) - predict(q - dp, speed)) / (2 * steps[j])
            Jk = np.where(seen[..., None, None], Jk, 0.0)
            A3 = np.einsum("ft,ftki,ftkj->fij", w_obs, Jk, Jk)
            b3 = np.einsum("ft,ftki,ftk->fi", w_obs, Jk, r)
            q[:, 1:] += np.linalg.solve(A3 + 1e-12 * np.eye(3), b3[..., None])[..., 0]
        rot_known = np.where(np.isfinite(x_known)[:, None], q[:, 1:], np.nan)
    res = np.where(w_obs[..., None] > 0, uv - predict(p, speed), np.nan)
    n = (w_obs > 0).sum(axis=1)
    rms = np.sqrt(np.nansum(res ** 2, axis=(1, 2)) / np.maximum(n, 1))
    # the image motion of a rotation, px^2 / rad^2 per tag, over every tag seen
    Jw = J[..., 1:][seen]  # (N, 2, 3)
    metric = np.einsum("nki,nkj->ij", Jw, Jw) / max(len(Jw), 1)
    # the rotation's part of the inverse normal matrix: its covariance for unit pixel errors (the
    # table's X eliminated, so the turn that mimics the table's X carries the most)
    cov = np.linalg.inv(A + 1e-12 * np.eye(4))[:, 1:, 1:]
    return PoseSeries(frames, tau_mean, p[:, 0], p[:, 1:], n.astype(np.int64), rms, frame_rest, tags, uv0,
                      image_metric=metric, rotation_cov=cov, rotation_known_x=rot_known)


# ------------------------------------------------------------------------------ the changes
def _noise_std(y: np.ndarray) -> np.ndarray:
    """(C,) one sample's noise per column of ``y`` (N, C), from the frame-to-frame differences' MAD:
    a step is one difference among hundreds and moves it little."""
    d = np.diff(y, axis=0)
    if len(d) == 0:
        return np.full(y.shape[1], np.nan)
    return MAD_TO_STD * np.median(np.abs(d - np.median(d, axis=0)), axis=0) / np.sqrt(2.0)


def _sigmas(step: np.ndarray, cov: np.ndarray) -> float:
    """sqrt(step^T cov^-1 step): how many stds a rotation difference (3,) is, under covariance (3, 3)."""
    return float(np.sqrt(max(step @ np.linalg.solve(cov, step), 0.0)))


def _best_step(w: np.ndarray, cov: np.ndarray, white: np.ndarray, window: int) -> tuple[int, float, np.ndarray]:
    """The boundary j (samples < j before, >= j after) of the rotations ``w`` (N, 3) whose windows'
    medians differ most in stds: (j, sigmas, step (3,)), j = -1 where none fits. ``cov`` (N, 3, 3)
    each frame's geometric covariance times the detections' systematic error squared, ``white`` (3,)
    one frame's noise."""
    n = len(w)
    best = (-1, 0.0, np.zeros(3))
    for j in range(MIN_WINDOW_FRAMES, n - MIN_WINDOW_FRAMES + 1):
        lo, hi = max(0, j - window), min(n, j + window)
        step = np.median(w[j:hi], axis=0) - np.median(w[lo:j], axis=0)
        white_var = MEDIAN_STD_FACTOR ** 2 * white ** 2 * (1.0 / (j - lo) + 1.0 / (hi - j))
        var = np.mean(cov[lo:hi], axis=0) + np.diag(white_var)
        z = _sigmas(step, var)
        if z > best[1]:
            best = (j, z, step)
    return best


def _split_point(y: np.ndarray, lo: int, hi: int) -> int:
    """The boundary in [lo, hi] that best splits ``y`` (N, C) into two constant parts (least absolute
    deviations from each part's median): the step's own frame."""
    costs = []
    for j in range(lo, hi + 1):
        a, b = y[:j], y[j:]
        costs.append(np.sum(np.abs(a - np.median(a, axis=0))) + np.sum(np.abs(b - np.median(b, axis=0))))
    return lo + int(np.argmin(costs))


def find_pose_changes(series: PoseSeries, fps: float, camera: CameraModel) -> CameraMotion:
    """Where a camera's rotation from its rest pose steps, and the pose of each stretch between steps.

    Binary segmentation of the rotation series: in a stretch, the boundary whose two windows of
    :data:`CHANGE_WINDOW_S` have medians furthest apart in stds of their difference; a change where
    that is above :data:`CHANGE_SIGMAS`; its frame is the best split near it; then the same in the
    stretches on either side. The difference's covariance adds two parts:

    - the frames' noise (from the frame-to-frame differences, at rest and in motion alike), which
      the windows' medians average down;
    - what a systematic error of :data:`DETECTION_BIAS_PX` in every reference tag (the detector's
      rest-to-motion step) makes of the rotation through this camera's geometry (the per-frame
      solve's covariance), which they do not. It is the larger part along the turn that mimics the
      table's X: a camera facing the table square-on tells the two apart by the depth of its
      reference tags alone.

    A segment's pose is the rest pose turned by its median rotation: over its frames where the table's
    X is known from elsewhere (``series.rotation_known_x``: the other cameras, where the table is still)
    when it has :data:`MIN_SEGMENT_FRAMES` of them, else over all its frames (the table's X free); the
    segment holding the rest window keeps the rest pose itself. Frames next to a change further than
    :data:`TRANSITION_SIGMAS` from their segment's pose are a transition.
    """
    w = series.rotation
    n = len(w)
    frames = series.frame
    if n == 0:  # no frame with enough reference tags: the rest pose, nothing watched
        return CameraMotion([PoseSegment(0, 0, camera, np.zeros(3), np.zeros(2), 0.0, 0, float("nan"))], [],
                            np.empty(0, np.int64), float("nan"), series)
    white = _noise_std(w) if n > 1 else np.full(3, np.nan)
    window = max(MIN_WINDOW_FRAMES, int(round(CHANGE_WINDOW_S * fps)))
    cov = (DETECTION_BIAS_PX ** 2 * series.rotation_cov if series.rotation_cov is not None
           else np.zeros((n, 3, 3)))
    noise_px = float(series.image_motion_px(white) / np.sqrt(3.0)) if np.all(np.isfinite(white)) else float("nan")
    bounds: list[tuple[int, float]] = []
    if n >= 2 * MIN_WINDOW_FRAMES and np.all(np.isfinite(white)) and np.all(white > 0):
        todo = [(0, n)]
        while todo and len(bounds) < MAX_CHANGES:
            a, b = todo.pop()
            if b - a < 2 * MIN_WINDOW_FRAMES:
                continue
            j, z, _ = _best_step(w[a:b], cov[a:b], white, window)
            if j < 0 or z < CHANGE_SIGMAS:
                continue
            # the step's own frame: the best split of the stretch around it, in image motion
            lo, hi = max(a + 1, a + j - window), min(b - 1, a + j + window)
            w0, w1 = max(a, lo - window), min(b, hi + window)
            y = w[w0:w1] @ np.linalg.cholesky(series.image_metric)  # px: every axis alike
            k = w0 + _split_point(y, lo - w0, hi - w0)
            bounds.append((k, z))
            todo += [(a, k), (k, b)]
    bounds.sort()
    edges = [0] + [k for k, _ in bounds] + [n]
    parts = [(edges[i], edges[i + 1]) for i in range(len(edges) - 1)]
    rest_part = int(np.argmax([series.rest[a:b].sum() for a, b in parts])) if n else 0
    known = (np.all(np.isfinite(series.rotation_known_x), axis=1) if series.rotation_known_x is not None
             else np.zeros(n, bool))
    frame_var = cov + np.diag(white ** 2)[None] if np.all(np.isfinite(white)) else None
    transition = np.zeros(n, bool)
    for i, (a, b) in enumerate(parts):
        if frame_var is None or len(parts) == 1:
            break
        med = np.median(w[a:b], axis=0)
        far = np.array([_sigmas(w[k] - med, frame_var[k]) > TRANSITION_SIGMAS for k in range(a, b)])
        # from a change into the segment, while the frames are still far from its pose: the camera settling
        if i > 0:
            for k in range(a, b):
                if not far[k - a]:
                    break
                transition[k] = True
        if i < len(parts) - 1:
            for k in range(b - 1, a - 1, -1):
                if not far[k - a]:
                    break
                transition[k] = True
    segments, changes = [], []
    for i, (a, b) in enumerate(parts):
        steady = np.flatnonzero(~transition[a:b]) + a
        if len(steady) < MIN_SEGMENT_FRAMES and i != rest_part:
            transition[a:b] = True
            continue
        # its pose from the frames where the table's X is known (still, seen by the other cameras),
        # else from all its frames
        quiet = steady[known[steady]]
        if i == rest_part:
            rot = np.zeros(3)
        elif len(quiet) >= MIN_SEGMENT_FRAMES:
            rot = np.median(series.rotation_known_x[quiet], axis=0)
        else:
            rot = np.median(w[steady], axis=0)
        cam = camera if i == rest_part else _rotated_camera(camera, rot)
        shift, roll = rotation_shift_roll(_rodrigues(rot), camera.K)
        # the segment's fit: its frames' residuals under the segment's rotation, not their own
        rms = float(np.sqrt(np.mean(series.rms_px[steady] ** 2 + series.image_motion_px(w[steady] - rot) ** 2)))
        segments.append(PoseSegment(int(frames[steady[0]]), int(frames[steady[-1]]), cam, rot, shift, roll,
                                    int(len(steady)), rms, n_still=int(len(quiet))))
    for s0, s1 in zip(segments[:-1], segments[1:]):
        dR = _rodrigues(s1.rotation) @ _rodrigues(s0.rotation).T
        shift, roll = rotation_shift_roll(dR, camera.K)
        i0, i1 = np.searchsorted(frames, s0.last_frame), np.searchsorted(frames, s1.first_frame)
        z = max((zz for k, zz in bounds if i0 < k <= i1), default=float("nan"))
        changes.append(PoseChange(s0.last_frame, s1.first_frame, float(0.5 * (series.tau_s[i0] + series.tau_s[i1])),
                                  float(series.image_motion_px(s1.rotation - s0.rotation)), shift, roll, float(z)))
    in_rest = any(series.rest[max(0, k - 1)] and series.rest[min(n - 1, k)] for k, _ in bounds)
    return CameraMotion(segments, changes, frames[transition], noise_px, series, change_in_rest=bool(in_rest))


def camera_motion(det: pd.DataFrame, in_rest: np.ndarray, reference_tags: dict, camera: CameraModel,
                  fps: float, n_frames: int, table_x_at=None) -> CameraMotion:
    """One camera's pose segments over its whole record (:func:`reference_pose_series`, then
    :func:`find_pose_changes`). det: its detections (frame, tag_id, u, v, tau_s); in_rest: the rows in
    the rest window; camera: its rest pose; fps: its frame rate; n_frames: its record's frames;
    table_x_at: the table's X known from elsewhere (:func:`reference_pose_series`), or None.

    The segments cover the record: the first from frame 0, the last to frame ``n_frames - 1``; the
    frames between two segments are the transition (the camera moving), none where it never moved.
    """
    motion = find_pose_changes(reference_pose_series(det, in_rest, reference_tags, camera, table_x_at), fps, camera)
    if motion.segments:
        motion.segments[0].first_frame = 0
        motion.segments[-1].last_frame = max(int(n_frames) - 1, motion.segments[-1].last_frame)
    gaps = [np.arange(a.last_frame + 1, b.first_frame) for a, b in zip(motion.segments[:-1], motion.segments[1:])]
    motion.transition_frames = np.concatenate(gaps).astype(np.int64) if gaps else np.empty(0, np.int64)
    return motion


# ------------------------------------------------------------------------------ the pixels
def in_rest_pose_pixels(uv: np.ndarray, segment_camera: CameraModel, rest_camera: CameraModel) -> np.ndarray:
    """Pixels (N, 2) recorded in a segment's pose, where the rest pose would have recorded them.

    A segment's pose is the rest pose turned about the camera's centre, so each pixel's ray is the
    same world ray in both: undistorted and lifted to a ray in the segment's camera frame, turned
    into the rest pose's frame (``R_rest R_segment^T``), projected through the lens."""
    und = undistort_points(uv, segment_camera.K, segment_camera.dist, segment_camera.model)
    rays = np.column_stack([und, np.ones(len(und))]) @ np.linalg.inv(segment_camera.K).T
    rays = rays @ (rest_camera.R @ segment_camera.R.T).T
    return _project_cam(rays, rest_camera)


def steady_detections(det: pd.DataFrame, motion: CameraMotion, rest_camera: CameraModel) -> pd.DataFrame:
    """One camera's detections read in its rest pose: rows of a later segment mapped by
    :func:`in_rest_pose_pixels`, rows in a transition (or outside every segment) left out. Unchanged
    (the same object) when the camera never moved."""
    if not motion.moved:
        return det
    seg = motion.frame_segment(det["frame"].to_numpy())
    out = det[seg >= 0].copy()
    seg = seg[seg >= 0]
    uv = out[["u", "v"]].to_numpy(float).copy()
    for i, s in enumerate(motion.segments):
        m = seg == i
        if m.any() and np.any(s.rotation != 0):  # the rest segment's pixels are the rest pose's
            uv[m] = in_rest_pose_pixels(uv[m], s.camera, rest_camera)
    out[["u", "v"]] = uv
    return out.reset_index(drop=True)


def segments_from_json(doc: dict) -> CameraMotion | None:
    """poses.json's entry of one camera -> its :class:`CameraMotion` (segments and transition frames;
    no series); None where it has no segments (a poses.json written before segments, or one pose)."""
    segs = doc.get("segments") or []
    if len(segs) < 2:
        return None
    segments = []
    for s in segs:
        cam = CameraModel.from_json_dict(s)
        segments.append(PoseSegment(int(s["first_frame"]), int(s["last_frame"]), cam,
                                    np.asarray(s.get("rotation", [0.0, 0.0, 0.0]), float),
                                    np.asarray(s["shift_px"], float), float(s["roll_deg"]), int(s["n_frames"]),
                                    float(s["reprojection_rms_px"]), int(s.get("n_frames_table_still", 0))))
    cm = doc.get("camera_motion") or {}
    changes = [PoseChange(int(c["last_frame_before"]), int(c["first_frame_after"]), float("nan"),
                          float(c["image_motion_px"]), np.asarray(c["shift_px"], float), float(c["roll_deg"]),
                          float(c["sigmas"]) if c.get("sigmas") is not None else float("nan"))
               for c in cm.get("changes", [])]
    return CameraMotion(segments, changes, np.asarray(cm.get("transition_frames", []), np.int64),
                        float(cm.get("noise_px") or float("nan")))


def camera_motions(poses_path, names) -> dict:
    """Each camera's poses over its record from poses.json (:func:`segments_from_json`): name ->
    :class:`CameraMotion`, None for a camera that never moved, that poses.json does not list, or
    where there is no poses.json."""
    doc = read_json(poses_path) if Path(poses_path).is_file() else {}
    return {name: segments_from_json(doc[name]) if name in doc else None for name in names}


def still_table_x(t_s: np.ndarray, x_mm: np.ndarray, in_rest: np.ndarray, window_s: float = CHANGE_WINDOW_S):
    """The table's X where it is still, as a function of time: for another camera's table motion
    (shakecam.measure.table_motion: times (M,) s, X (M,) mm, which of them lie in the rest window (M,)),
    a callable times (F,) -> X (F,) mm, NaN where the table moves (its X over ``window_s`` around the
    instant spans more than :data:`TABLE_STILL_SIGMAS` stds of its rest noise) or is not recorded."""
    t_s, x_mm, in_rest = np.asarray(t_s, float), np.asarray(x_mm, float), np.asarray(in_rest, bool)
    o = np.argsort(t_s)
    t_s, x_mm, in_rest = t_s[o], x_mm[o], in_rest[o]
    rx = x_mm[in_rest]
    sx = MAD_TO_STD * np.median(np.abs(rx - np.median(rx))) if len(rx) >= MIN_WINDOW_FRAMES else np.nan

    def at(t):
        t = np.asarray(t, float)
        out = np.full(t.shape, np.nan)
        if not np.isfinite(sx) or sx <= 0 or len(t_s) < 2:
            return out
        lo = np.searchsorted(t_s, t - 0.5 * window_s, side="left")
        hi = np.searchsorted(t_s, t + 0.5 * window_s, side="right")
        for k in range(len(t)):
            seg = x_mm[lo[k]:hi[k]]
            # recorded over the whole window (no gap at the record's ends) and still through it
            if len(seg) >= MIN_WINDOW_FRAMES and t_s[0] <= t[k] - 0.5 * window_s and t[k] + 0.5 * window_s <= t_s[-1] \
                    and np.ptp(seg) <= TABLE_STILL_SIGMAS * sx:
                out[k] = np.interp(t[k], t_s, x_mm)
        return out

    return at
