"""Calibration clips: a board moved by hand in front of a camera (``shakecam simulate --scenario calibration``).

Each clip (:class:`CalibrationClip`) is one lens (:data:`LENSES`) filming one
board (:class:`shakecam.calibrate.BoardSpec`) held by a hand that moves it
between poses spread over the image (a new pose every ``hold_s + move_s``:
held still for ``hold_s`` with a slight tremor, then carried to the next in
``move_s`` along a minimum-jerk path, all six degrees of freedom). Image
formation, per frame:

- every supersampled pixel's ray from the true lens (pinhole k1 k2 p1 p2 k3 or
  fisheye k1..k4; inverted exactly, shakecam.geometry.undistort_points), cut
  with the board's plane (one homography per sub-frame, as render.py draws tag
  faces) and the board texture sampled bilinearly; square edges fall on
  texture-pixel edges so the corners are where the geometry puts them;
- motion blur: the exposure integrates sub-frames spaced < 1 px of board motion;
- the board on a white card (a quiet zone) in front of a smooth lab background;
- sensor noise and BT.709 8-bit luma as the campaign cameras
  (render.CameraRenderer.sensor), H.264 by writer.CameraVideoWriter.

Output folder::

    videos/<clip>.mp4          H.264 (+ a silent AAC track, as a phone records)
    truth/cameras.json         {clip: {model, K, dist, width, height}}: the true intrinsics
    truth/clips.json           {clip: {lens, board (the `shakecam calibrate` arguments), fps,
                                n_frames, exposure_s, hold_s, move_s}}
    truth/board_poses.parquet  clip, frame, rvec_x..z, tvec_x..z_mm (board -> camera, mid-exposure)
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pandas as pd

from ..calibrate import BoardSpec
from ..geometry import undistort_points
from ..io import atomic_path, write_json, write_parquet
from .render import CameraRenderer
from .writer import CameraVideoWriter

log = logging.getLogger(__name__)

__all__ = ["Lens", "CalibrationClip", "LENSES", "BOARDS", "calibration_clips", "simulate_calibration", "board_pose",
           "render_clip"]

#: Name of the scenario in `shakecam simulate --scenario`.
SCENARIO_NAME = "calibration"
#: Radiance of the card's white and the board's black (linear albedo under the lab light).
_WHITE, _BLACK = 0.80, 0.05
#: Largest board motion (px) between two sub-frames of the exposure integral.
_SUBFRAME_STEP_PX = 0.75
#: Cap on sub-frames per frame (a fast swing is a smear either way).
_MAX_SUBFRAMES = 32
#: Board motion during the exposure (px) below which the frame is drawn supersampled.
_FINE_MOTION_PX = 1.5
#: Rejection sampling of the held poses: tries per pose before the constraints loosen.
_POSE_TRIES = 400


@dataclass(frozen=True)
class Lens:
    """A camera's true optics.

    Attributes
    ----------
    name, model : str
        model "pinhole" (k1 k2 p1 p2 k3) or "fisheye" (k1..k4).
    f_per_width : float
        fx / image width (fy = fx * aspect).
    dist : tuple
    principal_offset_px : tuple
        (cx, cy) minus the image centre ((W - 1) / 2, (H - 1) / 2) at 1280 px width (scaled with the width).
    aspect : float
    """

    name: str
    model: str
    f_per_width: float
    dist: tuple
    principal_offset_px: tuple = (0.0, 0.0)
    aspect: float = 1.0

    @classmethod
    def from_intrinsics(cls, name: str, K, dist, width: int, height: int, model: str = "pinhole") -> "Lens":
        """The lens of a camera whose intrinsics are given (a campaign camera's ``K`` and ``dist``
        at ``width`` x ``height`` px): ``lens.K(width, height)`` gives ``K`` back.

        For filming a calibration clip through a particular camera's optics (bench/bench_selfcal.py);
        skew is not modelled (K[0, 1] must be 0).
        """
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or K[0, 1] != 0.0:
            raise ValueError(f"{name}: expected a (3, 3) intrinsic matrix without skew, got {K.tolist()}")
        n_coef = 4 if model == "fisheye" else 5
        dist = tuple(float(d) for d in np.asarray(dist, np.float64).ravel())
        if len(dist) != n_coef:
            raise ValueError(f"{name}: a {model} lens has {n_coef} distortion coefficients, got {len(dist)}")
        s = width / 1280.0  # principal_offset_px is stated at 1280 px width
        return cls(name, model, float(K[0, 0]) / width, dist,
                   ((float(K[0, 2]) - (width - 1) / 2) / s, (float(K[1, 2]) - (height - 1) / 2) / s),
                   float(K[1, 1]) / float(K[0, 0]))

    def K(self, width: int, height: int) -> np.ndarray:
        """(3, 3) true intrinsic matrix for a ``width`` x ``height`` image."""
        s = width / 1280.0
        fx = self.f_per_width * width
        return np.array([
            [fx, 0.0, (width - 1) / 2 + self.principal_offset_px[0] * s],
            [0.0, fx * self.aspect, (height - 1) / 2 + self.principal_offset_px[1] * s],
            [0.0, 0.0, 1.0],
        ])


#: Lenses: a phone's main camera (mild barrel), an action camera in its linear-ish
#: wide mode (strong barrel, ~ 105 deg across), and a fisheye (~ 150 deg across).
LENSES = {
    "phone": Lens("phone", "pinhole", 0.85, (0.08, -0.20, 0.0006, -0.0004, 0.12), (7.0, -5.0)),
    "action": Lens("action", "pinhole", 0.50, (-0.25, 0.07, 0.0009, -0.0006, -0.006), (-9.0, 6.0), 1.002),
    "fisheye": Lens("fisheye", "fisheye", 0.36, (0.045, -0.012, 0.006, -0.0015), (5.0, 4.0)),
}

#: The boards of `shakecam calibrate`'s documentation (issue 22).
BOARDS = {
    "charuco": BoardSpec("charuco", 7, 5, 30.0, 22.0, "DICT_5X5_100"),
    "checkerboard": BoardSpec("checkerboard", 9, 6, 25.0),
}


@dataclass(frozen=True)
class CalibrationClip:
    """One simulated calibration clip.

    Attributes
    ----------
    name : str
    lens : Lens
    board : BoardSpec
    width_px, height_px : int
    fps : Fraction
    duration_s : float
    exposure_s : float
    hold_s, move_s : float
        The hand holds each pose this long, then moves to the next in ``move_s``.
    tilt_deg : float
        Largest tilt of the board about its horizontal and vertical axes.
    size_range : tuple
        Board diagonal / image diagonal of the held poses (min, max).
    supersample : int
        Rays per image pixel along each axis.
    sensor : dict
        exposure_gain, full_well_e, read_noise_e (render.CameraRenderer.sensor).
    """

    name: str
    lens: Lens
    board: BoardSpec
    width_px: int = 640
    height_px: int = 480
    fps: Fraction = Fraction(5)
    duration_s: float = 16.0
    exposure_s: float = 1.0 / 120.0
    hold_s: float = 0.6
    move_s: float = 0.6
    tilt_deg: float = 40.0
    size_range: tuple = (0.45, 0.8)
    supersample: int = 3
    sensor: dict = field(default_factory=lambda: {"exposure_gain": 0.9, "full_well_e": 3500.0, "read_noise_e": 5.0})

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * float(self.fps)))

    @property
    def K(self) -> np.ndarray:
        return self.lens.K(self.width_px, self.height_px)

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.lens.dist, np.float64)


def calibration_clips(preset: str = "test") -> list[CalibrationClip]:
    """The clips of the scenario: "test" (640x480, 12 s at 5 fps) or "bench" (1280x720, 20 s at 6 fps).

    Four clips: phone + ChArUco, action + checkerboard, fisheye + ChArUco, fisheye + checkerboard.
    """
    pairs = [("phone", "charuco"), ("action", "checkerboard"), ("fisheye", "charuco"), ("fisheye", "checkerboard")]
    if preset == "test":
        size = dict(width_px=640, height_px=480, fps=Fraction(5), duration_s=12.0)
    elif preset == "bench":
        size = dict(width_px=1280, height_px=720, fps=Fraction(6), duration_s=20.0)
    else:
        raise ValueError(f"preset: expected 'test' or 'bench', got {preset!r}")
    return [CalibrationClip(f"{lens}-{board}", LENSES[lens], BOARDS[board], **size) for lens, board in pairs]


# --------------------------------------------------------------------------- the hand


def _rot(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([0.0, 0.0, rz]))[0] @ cv2.Rodrigues(np.array([0.0, ry, 0.0]))[0] @ cv2.Rodrigues(np.array([rx, 0.0, 0.0]))[0]


def _card_outline_mm(board: BoardSpec, margin_mm: float) -> np.ndarray:
    w, h = board.size_mm
    return np.array([[-margin_mm, -margin_mm, 0], [w + margin_mm, -margin_mm, 0], [w + margin_mm, h + margin_mm, 0], [-margin_mm, h + margin_mm, 0]], float)


def _project(clip: CalibrationClip, X_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> distorted px (N, 2) with the true lens."""
    pts = X_cam.reshape(-1, 1, 3).astype(np.float64)
    if clip.lens.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(pts, np.zeros((3, 1)), np.zeros((3, 1)), clip.K, clip.dist.reshape(4, 1))
    else:
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), clip.K, clip.dist)
    return uv.reshape(-1, 2)


def _held_poses(clip: CalibrationClip, n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` board poses (R, t: board -> camera, mm) spread over the image, sizes and tilts.

    Target image positions cycle through a shuffled 3 x 3 grid of cells (corners
    and edges as often as the centre); each pose is drawn until the whole board
    pattern lies inside the image (4 px margin) with the lens it is filmed with.
    """
    W, H = clip.width_px, clip.height_px
    K, dist, model = clip.K, clip.dist, clip.lens.model
    board = clip.board
    w_mm, h_mm = board.size_mm
    centre_local = np.array([w_mm / 2, h_mm / 2, 0.0])
    pattern = np.array([[0, 0, 0], [w_mm, 0, 0], [w_mm, h_mm, 0], [0, h_mm, 0]], float)
    edge = np.linspace(0, 1, 9)
    outline = np.concatenate([pattern[i] + np.outer(edge, pattern[(i + 1) % 4] - pattern[i]) for i in range(4)])
    diag_img = float(np.hypot(W, H))
    diag_mm = float(np.hypot(w_mm, h_mm))
    cells = [(i, j) for i in range(3) for j in range(3)]
    poses = []
    order: list = []
    tilt = np.deg2rad(clip.tilt_deg)
    while len(poses) < n:
        if not order:
            order = [cells[k] for k in rng.permutation(len(cells))]
        ci, cj = order.pop()
        for attempt in range(_POSE_TRIES):
            loosen = attempt / _POSE_TRIES  # later tries may drift towards the centre
            u = (ci + rng.uniform(0.1, 0.9)) / 3.0
            v = (cj + rng.uniform(0.1, 0.9)) / 3.0
            u = 0.5 + (u - 0.5) * (1 - 0.5 * loosen)
            v = 0.5 + (v - 0.5) * (1 - 0.5 * loosen)
            size = rng.uniform(*clip.size_range) * (1 - 0.3 * loosen)
            R = _rot(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-0.35, 0.35))
            ray = undistort_points(np.array([[u * (W - 1), v * (H - 1)]]), K, dist, model)[0]
            if not np.all(np.isfinite(ray)):
                continue
            xn = np.linalg.solve(K, np.append(ray, 1.0))
            # Distance from the apparent size at that place in the image (the lens's local scale).
            local = _local_scale(clip, ray)
            z = K[0, 0] * diag_mm / (size * diag_img) * local
            centre = xn / xn[2] * z
            t = centre - R @ centre_local
            Xc = outline @ R.T + t
            if np.any(Xc[:, 2] < 50.0):
                continue
            if R[2, 2] <= 0.2:  # the printed side must face the camera
                continue
            uv = _project(clip, Xc)
            if np.all((uv[:, 0] >= 4) & (uv[:, 0] <= W - 5) & (uv[:, 1] >= 4) & (uv[:, 1] <= H - 5)):
                poses.append((R, t))
                break
        else:
            raise RuntimeError(f"{clip.name}: no board pose fits the image (board too big for the lens?)")
    return poses


def _local_scale(clip: CalibrationClip, und_px: np.ndarray) -> float:
    """Distorted / undistorted image scale near an undistorted point (1 for no distortion)."""
    K = clip.K
    xn = np.linalg.solve(K, np.append(und_px, 1.0))
    p = np.array([xn, xn + [1e-3 * (1 + abs(xn[0])), 0, 0]])
    uv = _project(clip, p)
    und = (p[:, :2] / p[:, 2:3]) @ K[:2, :2].T
    return float(np.linalg.norm(uv[1] - uv[0]) / max(np.linalg.norm(und[1] - und[0]), 1e-12))


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class _HandPath:
    """Board pose as a function of time: hold, move (minimum jerk), hold, ... plus tremor."""

    def __init__(self, clip: CalibrationClip, rng: np.random.Generator):
        period = clip.hold_s + clip.move_s
        n = int(np.ceil(clip.duration_s / period)) + 2
        self.clip = clip
        self.period = period
        self.poses = _held_poses(clip, n, rng)
        self.rvecs = [cv2.Rodrigues(R)[0].ravel() for R, _ in self.poses]
        # Tremor: a few incoherent sinusoids at 3-9 Hz, ~0.15 mm and ~0.05 deg.
        self.trem_f = rng.uniform(3.0, 9.0, size=(3, 6))
        self.trem_p = rng.uniform(0, 2 * np.pi, size=(3, 6))
        self.trem_a = np.array([0.15, 0.15, 0.15, 1e-3, 1e-3, 1e-3])

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) board -> camera at time t (s)."""
        i = int(t // self.period)
        tau = t - i * self.period
        R0, t0 = self.poses[i]
        trem = np.sum(np.sin(2 * np.pi * self.trem_f * t + self.trem_p), axis=0) / 3.0 * self.trem_a
        if tau < self.clip.hold_s:
            R, tt = R0, t0
        else:
            s = float(_min_jerk(np.array((tau - self.clip.hold_s) / self.clip.move_s)))
            R1, t1 = self.poses[i + 1]
            rel = cv2.Rodrigues(R1 @ R0.T)[0].ravel()
            R = cv2.Rodrigues(rel * s)[0] @ R0
            tt = (1 - s) * t0 + s * t1
        return cv2.Rodrigues(trem[3:])[0] @ R, tt + trem[:3]


def board_pose(clip: CalibrationClip, seed: int = 0):
    """The clip's hand path: a callable t -> (R, t) board -> camera (mm)."""
    return _HandPath(clip, np.random.default_rng(np.random.SeedSequence([seed, 7, _clip_key(clip.name)])))


def _clip_key(name: str) -> int:
    return int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little")


# --------------------------------------------------------------------------- image formation


class _ClipRenderer:
    """Per-clip constant data: the rays of the (supersampled) pixels, texture, background.

    A frame is drawn only inside the card's box (swept over the exposure); a board
    still enough for its edges to matter (< _FINE_MOTION_PX during the exposure)
    is drawn at ``supersample`` rays per pixel, a moving one at 1 ray per pixel
    (its smear hides the aliasing) with as many sub-frames as its motion needs.
    """

    def __init__(self, clip: CalibrationClip, seed: int):
        self.clip = clip
        W, H = clip.width_px, clip.height_px
        self.grids = {ss: self._rays(ss) for ss in sorted({1, clip.supersample})}
        # Texture: ~ 1.5 texels per canvas sample at the closest board, so minification stays mild.
        w_mm, h_mm = clip.board.size_mm
        closest_px = clip.size_range[1] * np.hypot(W, H) * clip.supersample / np.hypot(w_mm, h_mm) * clip.board.square_mm
        self.px_per_square = int(np.clip(np.ceil(1.5 * closest_px), 24, 400))
        tex, self.margin_mm = clip.board.texture(self.px_per_square, margin_squares=0.8)
        self.texture = (_BLACK + (_WHITE - _BLACK) * tex).astype(np.float32)
        self.px_per_mm = self.px_per_square / clip.board.square_mm
        # Background: smooth random lab clutter (large blobs), static.
        rng = np.random.default_rng(np.random.SeedSequence([seed, 11, _clip_key(clip.name)]))
        small = rng.uniform(0.08, 0.45, size=(max(H // 40, 3), max(W // 40, 3))).astype(np.float32)
        self.background = cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)
        self.outline = _card_outline_mm(clip.board, self.margin_mm)

    def _rays(self, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Normalised undistorted (x, y) of every sample's ray, (H ss, W ss) float32 each, and validity.

        Exact (shakecam.geometry.undistort_points) at every pixel centre (and a 1 px
        border), bilinear in between: the lens map is smooth, its curvature over one
        pixel is ~1e-4 px.
        """
        clip = self.clip
        W, H = clip.width_px, clip.height_px
        xs = np.arange(-1, W + 1, dtype=np.float64)
        ys = np.arange(-1, H + 1, dtype=np.float64)
        uu, vv = np.meshgrid(xs, ys)
        und = undistort_points(np.column_stack([uu.ravel(), vv.ravel()]), clip.K, clip.dist, clip.lens.model)
        xn = (und - clip.K[:2, 2]) / np.diag(clip.K)[:2]  # no skew
        valid = np.all(np.isfinite(xn), axis=1).reshape(H + 2, W + 2).astype(np.float32)
        xn = np.nan_to_num(xn, nan=0.0).astype(np.float32)
        X1, Y1 = xn[:, 0].reshape(H + 2, W + 2), xn[:, 1].reshape(H + 2, W + 2)
        # Sample q's centre is at image x = (q + 0.5) / ss - 0.5, i.e. padded-grid column x + 1.
        mx = ((np.arange(W * ss) + 0.5) / ss + 0.5).astype(np.float32)
        my = ((np.arange(H * ss) + 0.5) / ss + 0.5).astype(np.float32)
        MX, MY = np.meshgrid(mx, my)
        X = cv2.remap(X1, MX, MY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        Y = cv2.remap(Y1, MX, MY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ok = cv2.remap(valid, MX, MY, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) >= 1.0 - 1e-6
        return X, Y, ok

    def board_to_texture(self) -> np.ndarray:
        """(3, 3) board mm (x, y, 1) -> texture px."""
        s, m = self.px_per_mm, self.margin_mm
        return np.array([[s, 0, m * s - 0.5], [0, s, m * s - 0.5], [0, 0, 1.0]])

    def _card_px(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        edge = np.linspace(0, 1, 9)
        o = self.outline
        pts = np.concatenate([o[i] + np.outer(edge, o[(i + 1) % 4] - o[i]) for i in range(4)])
        return _project(self.clip, pts @ R.T + t)

    def _draw(self, acc: np.ndarray, grid, box, R: np.ndarray, t: np.ndarray) -> None:
        """Add the radiance of the board at pose (R, t) to the box's canvas ``acc``."""
        X, Y, valid = grid
        r0, r1, c0, c1 = box
        X, Y, valid = X[r0:r1, c0:c1], Y[r0:r1, c0:c1], valid[r0:r1, c0:c1]
        Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))  # ray (x, y, 1) -> board (x, y, 1) / s
        M = (self.board_to_texture() @ Hinv).astype(np.float32)
        w = Hinv[2, 0] * X + Hinv[2, 1] * Y + np.float32(Hinv[2, 2])  # > 0: the plane is in front
        den = M[2, 0] * X + M[2, 1] * Y + M[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the board: off the texture
            mx = (M[0, 0] * X + M[0, 1] * Y + M[0, 2]) / den
            my = (M[1, 0] * X + M[1, 1] * Y + M[1, 2]) / den
        bad = ~(np.isfinite(mx) & np.isfinite(my))
        mx[bad] = -1.0
        my[bad] = -1.0
        th, tw = self.texture.shape
        inside = (mx >= -0.5) & (mx <= tw - 0.5) & (my >= -0.5) & (my <= th - 0.5) & (w > 0) & valid
        sample = cv2.remap(self.texture, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        acc += np.where(inside, sample, self._bg_canvas)

    def frame(self, path, k: int) -> np.ndarray:
        """Linear radiance (H, W) of frame k: the exposure's sub-frames averaged, area-downsampled."""
        clip = self.clip
        W, H = clip.width_px, clip.height_px
        t0 = k / float(clip.fps)
        probe = [path(t0 + f * clip.exposure_s) for f in (0.0, 0.5, 1.0)]
        uvs = [self._card_px(R, t) for R, t in probe]
        motion = float(max(np.max(np.linalg.norm(uvs[i + 1] - uvs[i], axis=1)) for i in range(2)))
        ss = clip.supersample if motion < _FINE_MOTION_PX else 1
        n = int(np.clip(np.ceil(motion / _SUBFRAME_STEP_PX), 1, _MAX_SUBFRAMES))
        allp = np.concatenate(uvs)
        x0 = int(np.clip(np.floor(allp[:, 0].min()) - 2, 0, W))
        x1 = int(np.clip(np.ceil(allp[:, 0].max()) + 3, 0, W))
        y0 = int(np.clip(np.floor(allp[:, 1].min()) - 2, 0, H))
        y1 = int(np.clip(np.ceil(allp[:, 1].max()) + 3, 0, H))
        out = self.background.copy()
        if x1 <= x0 or y1 <= y0:
            return out
        box = (y0 * ss, y1 * ss, x0 * ss, x1 * ss)
        bg = self.background[y0:y1, x0:x1]
        self._bg_canvas = cv2.resize(bg, ((x1 - x0) * ss, (y1 - y0) * ss), interpolation=cv2.INTER_NEAREST) if ss > 1 else bg
        acc = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss), np.float32)
        for j in range(n):
            R, t = path(t0 + (j + 0.5) / n * clip.exposure_s)
            self._draw(acc, self.grids[ss], box, R, t)
        acc /= n
        out[y0:y1, x0:x1] = cv2.resize(acc, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA) if ss > 1 else acc
        return out


def _pose_table(clip: CalibrationClip, path) -> pd.DataFrame:
    """The board pose (board -> camera) at every frame's mid-exposure."""
    rows = []
    for k in range(clip.n_frames):
        R, t = path(k / float(clip.fps) + 0.5 * clip.exposure_s)
        rows.append((clip.name, k, *cv2.Rodrigues(R)[0].ravel(), *t))
    return pd.DataFrame(rows, columns=["clip", "frame", "rvec_x", "rvec_y", "rvec_z", "tvec_x_mm", "tvec_y_mm", "tvec_z_mm"])


def _render_clip(clip: CalibrationClip, path, out_path: Path, seed: int, progress: bool) -> None:
    """Render and encode one clip along its hand path."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    renderer = _ClipRenderer(clip, seed)
    sensor_self = SimpleNamespace(cam=SimpleNamespace(**clip.sensor))  # CameraRenderer.sensor reads self.cam only
    n_audio = int(round(clip.n_frames / float(clip.fps) * 48000))
    audio = np.zeros(n_audio, np.float32)
    luma = np.empty((clip.height_px, clip.width_px), np.uint8)
    with atomic_path(out_path, suffix=".mp4") as tmp:
        with CameraVideoWriter(tmp, clip.width_px, clip.height_px, clip.fps, audio) as w:
            for k in tqdm(range(clip.n_frames), desc=clip.name, disable=not progress, mininterval=1.0):
                rad = renderer.frame(path, k)
                rng = np.random.default_rng(np.random.SeedSequence([seed, 13, _clip_key(clip.name), k]))
                CameraRenderer.sensor(sensor_self, rad, rng, out=luma)
                w.write(luma)
        os.chmod(tmp, 0o644)
    log.info("%s: %d frames in %.1f s", clip.name, clip.n_frames, time.perf_counter() - t_start)


def render_clip(clip: CalibrationClip, out_path, seed: int = 0, progress: bool = False) -> Path:
    """Render one clip of any lens and board (e.g. a campaign camera's: :meth:`Lens.from_intrinsics`)
    to ``out_path`` (MP4); the hand's path is :func:`board_pose` (clip, seed), as in the scenario."""
    n_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # identical bytes on reruns
    try:
        _render_clip(clip, board_pose(clip, seed), Path(out_path), seed, progress)
    finally:
        cv2.setNumThreads(n_threads)
    return Path(out_path)


def simulate_calibration(out_dir, seed: int = 0, preset: str = "test", clips: list[str] | None = None,
                         progress: bool = True) -> Path:
    """Render the calibration clips of ``preset`` (or the named subset) with their truth.

    Parameters
    ----------
    out_dir : str or Path
        Folder to write (module docstring).
    seed : int
        Seed of the hand's path, the background and the sensor noise.
    preset : str
        "test" (small, fast) or "bench".
    clips : list of str or None
        Names (e.g. "phone-charuco") of the videos to render; None: all. The truth
        always covers every clip of the preset (it costs nothing to compute).
    progress : bool
        tqdm bar per clip.
    """
    cv2.setNumThreads(1)  # identical bytes on reruns; the clips are small
    out = Path(out_dir)
    (out / "videos").mkdir(parents=True, exist_ok=True)
    every = calibration_clips(preset)
    todo = every
    if clips is not None:
        known = {c.name for c in every}
        unknown = set(clips) - known
        if unknown:
            raise ValueError(f"unknown clips {sorted(unknown)}; known: {sorted(known)}")
        todo = [c for c in every if c.name in clips]
    paths = {c.name: board_pose(c, seed) for c in every}
    for clip in todo:
        _render_clip(clip, paths[clip.name], out / "videos" / f"{clip.name}.mp4", seed, progress)
    write_json({c.name: {"model": c.lens.model, "K": c.K, "dist": c.dist, "width": c.width_px, "height": c.height_px}
                for c in every}, out / "truth" / "cameras.json")
    write_json({c.name: {"lens": c.lens.name, "board": c.board.describe(), "fps": float(c.fps), "n_frames": c.n_frames,
                         "exposure_s": c.exposure_s, "hold_s": c.hold_s, "move_s": c.move_s, "supersample": c.supersample,
                         "seed": seed, "preset": preset}
                for c in every}, out / "truth" / "clips.json")
    write_parquet(pd.concat([_pose_table(c, paths[c.name]) for c in every], ignore_index=True),
                  out / "truth" / "board_poses.parquet")
    for f in (out / "truth").iterdir():
        os.chmod(f, 0o644)
    return out
