"""Synthetic AprilTag videos with exact truth, for detection tests and benchmarks.

Tags come from ``cv2.aruco.getPredefinedDictionary(DICT_APRILTAG_25h9)`` (the
same ids pupil-apriltags decodes), get a white quiet zone, and are pasted on a
textured background. Sub-pixel placement: the tag is drawn 8x supersampled,
shifted by ``cv2.warpAffine`` and area-averaged down (exact pixel coverage up to
the linear interpolation of the fine grid). Motion blur: the average of renders
at sub-exposure instants, truth = the mid-exposure position. Light Gaussian noise,
then H.264 (libx264, yuv420p) through PyAV.

Truth is in OpenCV's pixel convention (the centre of the top-left pixel is (0, 0)),
corners in aruco order [TL, TR, BR, BL] for an upright tag.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pandas as pd

log = logging.getLogger(__name__)

SUPERSAMPLE = 8
TAG_CELLS = 7  # 25h9: 5x5 data cells + a 1-cell black border on each side


@dataclass
class SynthTag:
    """One tag: rest centre (px, OpenCV convention), size and sinusoidal x/y motion."""

    tag_id: int
    u0_px: float
    v0_px: float
    cell_px: int = 6  # tag edge = 7 * cell_px
    amp_u_px: float = 0.0
    amp_v_px: float = 0.0
    freq_hz: float = 1.0
    phase_rad: float = 0.0

    @property
    def edge_px(self) -> float:
        return float(TAG_CELLS * self.cell_px)

    def position_px(self, t_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Centre (u, v), px, at times ``t_s``."""
        arg = 2 * np.pi * self.freq_hz * np.asarray(t_s) + self.phase_rad
        return self.u0_px + self.amp_u_px * np.sin(arg), self.v0_px + self.amp_v_px * np.sin(arg)


@dataclass
class SynthScene:
    width: int = 640
    height: int = 360
    fps: Fraction = Fraction(60)
    n_frames: int = 60
    tags: list[SynthTag] = field(default_factory=list)
    exposure_s: float = 0.0  # > 0: motion blur over the exposure
    n_sub: int = 16  # sub-exposure renders when blurred
    noise_sigma: float = 2.0
    quiet_cells: int = 2
    seed: int = 0


def _tag_fine(tag_id: int, cell_px: int, quiet_cells: int) -> np.ndarray:
    """Supersampled tag with white quiet zone, float32 in [0, 255]."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_25h9)
    cell_fine = cell_px * SUPERSAMPLE
    marker = cv2.aruco.generateImageMarker(dictionary, tag_id, TAG_CELLS * cell_fine, borderBits=1)
    q = quiet_cells * cell_fine
    return cv2.copyMakeBorder(marker, q, q, q, q, cv2.BORDER_CONSTANT, value=255).astype(np.float32)


def background(width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    """Textured background (H, W) float32: smooth noise, random boxes, a checkerboard."""
    bg = cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), 4)
    bg = 128 + 45 * bg / (bg.std() + 1e-9)
    for _ in range(max(4, width * height // 20000)):
        x0, y0 = rng.integers(0, width - 10), rng.integers(0, height - 10)
        w, h = rng.integers(5, 60), rng.integers(5, 60)
        bg[y0 : y0 + h, x0 : x0 + w] = rng.uniform(20, 235)
    # a checkerboard patch: square edges everywhere, a classic quad-finder trap
    cs = 9
    yy, xx = np.mgrid[0 : 6 * cs, 0 : 6 * cs]
    board = np.where(((yy // cs) + (xx // cs)) % 2 == 0, 30.0, 220.0)
    bx, by = width // 2 - 3 * cs, height - 7 * cs
    bg[by : by + 6 * cs, bx : bx + 6 * cs] = board
    return np.clip(bg, 0, 255).astype(np.float32)


def _render_tag(frame: np.ndarray, fine: np.ndarray, tag: SynthTag, u_px: np.ndarray,
                v_px: np.ndarray, quiet_cells: int) -> None:
    """Composite the tag (averaged over positions ``u_px``, ``v_px``) into ``frame`` in place."""
    S = SUPERSAMPLE
    half_outer = tag.edge_px / 2 + quiet_cells * tag.cell_px
    pad = 3
    x0 = int(np.floor(np.min(u_px) - half_outer)) - pad
    y0 = int(np.floor(np.min(v_px) - half_outer)) - pad
    x1 = int(np.ceil(np.max(u_px) + half_outer)) + pad + 1
    y1 = int(np.ceil(np.max(v_px) + half_outer)) + pad + 1
    wp, hp = x1 - x0, y1 - y0
    acc_img = np.zeros((hp, wp), np.float32)
    acc_mask = np.zeros((hp, wp), np.float32)
    n_fine_y, n_fine_x = fine.shape
    edges_x = np.arange(wp + 1, dtype=np.float64)  # coarse pixel edges (patch edge coordinates)
    edges_y = np.arange(hp + 1, dtype=np.float64)
    for u, v in zip(np.atleast_1d(u_px), np.atleast_1d(v_px)):
        # OpenCV coordinate x -> patch edge coordinate x - x0 + 0.5 -> fine units * S
        tx = (u - half_outer - x0 + 0.5) * S
        ty = (v - half_outer - y0 + 0.5) * S
        # warpAffine samples dst(x) = src(x - t): fine pixel j's square moves to
        # [j + t, j + t + 1) in fine edge coordinates, the image to [t, t + N)
        M = np.array([[1, 0, tx], [0, 1, ty]], np.float64)
        img = cv2.warpAffine(fine, M, (wp * S, hp * S), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        acc_img += cv2.resize(img, (wp, hp), interpolation=cv2.INTER_AREA)
        # exact coverage of the (white-bordered) tag box per coarse pixel, separable
        cov_x = np.clip(np.minimum(edges_x[1:], (tx + n_fine_x) / S) - np.maximum(edges_x[:-1], tx / S), 0, 1)
        cov_y = np.clip(np.minimum(edges_y[1:], (ty + n_fine_y) / S) - np.maximum(edges_y[:-1], ty / S), 0, 1)
        acc_mask += np.outer(cov_y, cov_x).astype(np.float32)
    n = len(np.atleast_1d(u_px))
    acc_img /= n
    acc_mask /= n
    # clip the patch to the frame
    fx0, fy0 = max(x0, 0), max(y0, 0)
    fx1, fy1 = min(x1, frame.shape[1]), min(y1, frame.shape[0])
    if fx1 <= fx0 or fy1 <= fy0:
        return
    sub = frame[fy0:fy1, fx0:fx1]
    pi = acc_img[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]
    pm = acc_mask[fy0 - y0 : fy1 - y0, fx0 - x0 : fx1 - x0]
    # acc_img is premultiplied by coverage (border value 0)
    sub[:] = pi + (1.0 - pm) * sub


def render_frames(scene: SynthScene):
    """Yield (k, gray (H, W) uint8, truth rows) for every frame of ``scene``."""
    rng = np.random.default_rng(scene.seed)
    bg = background(scene.width, scene.height, rng)
    fines = {t.tag_id: _tag_fine(t.tag_id, t.cell_px, scene.quiet_cells) for t in scene.tags}
    fps = float(scene.fps)
    for k in range(scene.n_frames):
        t_start = k / fps
        frame = bg.copy()
        rows = []
        for tag in scene.tags:
            if scene.exposure_s > 0:
                ts = t_start + (np.arange(scene.n_sub) + 0.5) / scene.n_sub * scene.exposure_s
            else:
                ts = np.array([t_start])
            u, v = tag.position_px(ts)
            _render_tag(frame, fines[tag.tag_id], tag, u, v, scene.quiet_cells)
            uc, vc = tag.position_px(t_start + scene.exposure_s / 2)
            h = tag.edge_px / 2
            corners = [[uc - h, vc - h], [uc + h, vc - h], [uc + h, vc + h], [uc - h, vc + h]]
            rows.append({"frame": k, "tag_id": tag.tag_id, "u": float(uc), "v": float(vc),
                         "corners": corners, "blur_px": float(np.ptp(u) + np.ptp(v))})
        if scene.noise_sigma > 0:
            frame = frame + rng.normal(0, scene.noise_sigma, frame.shape).astype(np.float32)
        yield k, np.clip(np.rint(frame), 0, 255).astype(np.uint8), rows


def write_video(scene: SynthScene, path: str | Path, crf: int = 12) -> pd.DataFrame:
    """Render ``scene`` to an H.264 MP4 at ``path``; return the truth table.

    Returns
    -------
    pandas.DataFrame
        frame, tag_id, u, v (px, OpenCV convention, mid-exposure), corners
        (4 [u, v] pairs, [TL, TR, BR, BL]), blur_px (streak length in the exposure).
    """
    path = Path(path)
    out = av.open(str(path), "w")
    try:
        vs = out.add_stream("libx264", rate=scene.fps)
        vs.width, vs.height, vs.pix_fmt = scene.width, scene.height, "yuv420p"
        vs.options = {"crf": str(crf), "preset": "ultrafast", "tune": "grain"}
        vs.codec_context.time_base = 1 / scene.fps
        rows = []
        for k, gray, truth in render_frames(scene):
            frame = av.VideoFrame.from_ndarray(gray, format="gray").reformat(format="yuv420p")
            frame.pts = k
            for packet in vs.encode(frame):
                out.mux(packet)
            rows.extend(truth)
        for packet in vs.encode():
            out.mux(packet)
    finally:
        out.close()
    return pd.DataFrame(rows)


def grid_scene(width: int, height: int, n_tags: int, n_frames: int, seed: int = 0,
               amp_px: float = 6.0, freq_hz: float = 1.5, cell_px_range=(6, 10),
               exposure_s: float = 0.0, ids=None) -> SynthScene:
    """Tags on a jittered grid, each moving sinusoidally along x (and a little y)."""
    rng = np.random.default_rng(seed)
    n_cols = int(np.ceil(np.sqrt(n_tags * width / height)))
    n_rows = int(np.ceil(n_tags / n_cols))
    ids = list(ids) if ids is not None else list(range(n_tags))
    tags = []
    for i in range(n_tags):
        r, c = divmod(i, n_cols)
        u0 = (c + 0.5) * width / n_cols + rng.uniform(-0.1, 0.1) * width / n_cols
        v0 = (r + 0.5) * height / n_rows + rng.uniform(-0.1, 0.1) * height / n_rows
        tags.append(SynthTag(
            tag_id=ids[i], u0_px=float(u0), v0_px=float(v0),
            cell_px=int(rng.integers(cell_px_range[0], cell_px_range[1] + 1)),
            amp_u_px=amp_px * rng.uniform(0.5, 1.0), amp_v_px=amp_px * rng.uniform(0, 0.2),
            freq_hz=freq_hz, phase_rad=float(rng.uniform(0, 2 * np.pi)),
        ))
    return SynthScene(width=width, height=height, n_frames=n_frames, tags=tags,
                      exposure_s=exposure_s, seed=seed)
