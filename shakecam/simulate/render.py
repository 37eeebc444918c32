"""Physically honest image formation of the simulated cameras.

Per camera (:class:`CameraRenderer`):

1. The static lab (floor, walls, clutter, the actuator housing) is ray cast
   once at ``background_supersample`` x resolution and area-downsampled: the
   *background*, linear radiance (H, W).
2. Per frame, every moving part (rigid :class:`~shakecam.simulate.scene.Face`
   or deforming :class:`~shakecam.simulate.scene.Column`) is drawn only inside
   its own bounding box (the box swept during the exposure): its texture is
   warped through its plane homography (``cv2.warpPerspective``; with lens
   distortion ``cv2.remap`` through the exact undistortion map) into a
   ``supersample`` x canvas at each of ``n`` sub-frame times, with ``n`` set
   from that part's image speed so that consecutive sub-frames move it
   < ``max_subframe_step_px`` (paper Eq. 2: the exposure integrates the moving
   image); a part at rest needs 1 sub-frame. The canvases hold premultiplied
   radiance and coverage; their exposure average is area-downsampled and
   composited back to front (painter's order, the table first) over the
   background. The composite is exact wherever a moving part lies over static
   surroundings (all tags do); where two moving parts overlap (a column behind
   a tag board) it composites their exposure averages, a sub-pixel effect at
   their edges.
3. Rolling shutter: rows are exposed ``rolling_shutter_readout_s * r / H``
   later; each part is rendered in row bands thin enough (< 0.25 px of motion
   across a band) at their own times.
4. Sensor: linear signal = ``exposure_gain`` x radiance; shot noise (Poisson,
   Gaussian approximated, ``full_well_e`` electrons at signal 1) and read
   noise, added in linear light before the camera's BT.709 transfer curve;
   8-bit limited-range luma ``Y' = 16 + 219 V``. Frames are monochrome (the
   chroma planes are neutral): the pipeline works on luma.

Conventions: OpenCV pixel centres (the centre of the top-left pixel is
(0, 0)); supersampled canvas pixel ``q`` of a box starting at image column
``x0`` has its centre at image ``x = x0 - 0.5 + (q + 0.5) / ss``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.special

from ..transfer import bt709_oetf
from .scene import CameraSpec, Face, Scene, StaticRect

log = logging.getLogger(__name__)

__all__ = ["RenderSettings", "CameraRenderer", "undistortion_map", "undistort_normalised"]


@dataclass
class RenderSettings:
    """Image-formation settings.

    Attributes
    ----------
    supersample : int
        Anti-aliasing factor of the moving faces that carry tracked tags
        (canvas px per image px).
    supersample_plain : int
        The same for every other moving part (table top, plates, columns).
    background_supersample : int
        Anti-aliasing factor of the static background.
    max_subframe_step_px : float
        Largest image motion of a part between two sub-frames (px).
    max_subframes : int
        Cap on the sub-frames of one part in one frame.
    column_subframe_step_px : float
        The same step for the columns (thin untextured quads, never measured).
    rolling_band_step_px : float
        Largest motion difference between the rows of one rolling-shutter band (px).
    rolling_band_max_s : float
        Longest readout time spanned by one rolling-shutter band (s).
    """

    supersample: int = 3
    supersample_plain: int = 2
    background_supersample: int = 2
    max_subframe_step_px: float = 0.5
    max_subframes: int = 128
    rolling_band_step_px: float = 0.05
    rolling_band_max_s: float = 0.0002
    column_subframe_step_px: float = 1.5


_LUT_BITS = 16
_N_LUT = 1 << _LUT_BITS
#: Linear signal quantised to 16 bits -> 8-bit limited-range luma.
_LUMA_LUT = np.clip(np.round(16.0 + 219.0 * bt709_oetf((np.arange(_N_LUT) + 0.5) / _N_LUT)), 0, 255).astype(np.uint8)
#: 65536 equiprobable standard-normal quantiles: Gaussian noise from 16 random bits.
_GAUSS_LUT = (np.sqrt(2.0) * scipy.special.erfinv(2.0 * (np.arange(_N_LUT) + 0.5) / _N_LUT - 1.0)).astype(np.float32)


# --------------------------------------------------------------------------- geometry helpers


def undistortion_map(cam: CameraSpec, pad_px: int = 2) -> np.ndarray:
    """Normalised undistorted coordinates of every pixel (plus a margin).

    Parameters
    ----------
    cam : CameraSpec
    pad_px : int
        Margin around the image (px).

    Returns
    -------
    np.ndarray
        (H + 2 pad, W + 2 pad, 2) float32: entry ``[r + pad, c + pad]`` holds the
        normalised pinhole coordinates (x/z, y/z) of the ray that pixel (c, r)
        of the recorded (distorted) image sees.
    """
    H, W = cam.height_px, cam.width_px
    xs = np.arange(-pad_px, W + pad_px, dtype=np.float64)
    ys = np.arange(-pad_px, H + pad_px, dtype=np.float64)
    uu, vv = np.meshgrid(xs, ys)
    if not cam.has_distortion:
        K = cam.K
        xn = (uu - K[0, 2] - K[0, 1] * (vv - K[1, 2]) / K[1, 1]) / K[0, 0]
        yn = (vv - K[1, 2]) / K[1, 1]
        return np.dstack([xn, yn]).astype(np.float32)
    K = cam.K
    yd = (vv - K[1, 2]) / K[1, 1]
    xd = (uu - K[0, 2] - K[0, 1] * yd) / K[0, 0]
    x, y = undistort_normalised(xd, yd, cam.dist)
    return np.dstack([x, y]).astype(np.float32)


def undistort_normalised(xd: np.ndarray, yd: np.ndarray, dist, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Invert OpenCV's (k1, k2, p1, p2, k3) lens model by fixed-point iteration.

    Parameters
    ----------
    xd, yd : np.ndarray
        (...) distorted normalised coordinates.
    dist : array_like
        (5,) k1, k2, p1, p2, k3.
    iterations : int
        Fixed-point iterations (mild distortion converges to < 1e-12 in ~10).

    Returns
    -------
    (np.ndarray, np.ndarray)
        (...) undistorted normalised coordinates x/z, y/z.
    """
    k1, k2, p1, p2, k3 = (float(v) for v in dist)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (xd - dx) / radial
        y = (yd - dy) / radial
    return x, y


def _sample_texture(tex: np.ndarray, col: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Bilinear samples (P,) of a (Ht, Wt) texture at texture-pixel coordinates (P,), edges replicated."""
    n = len(col)
    width = 4096
    m = -(-n // width) * width
    mx = np.zeros(m, np.float32)
    my = np.zeros(m, np.float32)
    mx[:n], my[:n] = col, row
    out = cv2.remap(tex, mx.reshape(-1, width), my.reshape(-1, width), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.ravel()[:n]


def _supersample_matrix(x0: int, y0: int, ss: int) -> np.ndarray:
    """(3, 3) image px -> canvas px of a box whose top-left image pixel is (x0, y0)."""
    return np.array([[ss, 0.0, (0.5 - x0) * ss - 0.5], [0.0, ss, (0.5 - y0) * ss - 0.5], [0.0, 0.0, 1.0]])


@dataclass
class _FacePlan:
    face: Face
    radiance: np.ndarray  # (Ht, Wt) float32 radiance (0 outside: premultiplied after warping)
    A_mm: np.ndarray  # (3, 3) [R eu, R ev, R o + t] @ T_tex: texture px -> camera (x, y, z), at rest
    shift_cam: np.ndarray  # (3,) R ex: camera-frame shift per mm of X displacement
    outline_mm: np.ndarray  # (M, 3) points on the outline (for bounding boxes)
    px_per_mm: float  # largest image motion per mm of X displacement
    ss: int  # supersampling factor


@dataclass
class _ColumnPlan:
    name: str
    level_below: int
    level_above: int
    points_mm: np.ndarray  # (P, 3) the visible faces' polygons, concatenated (edge a up, edge b down)
    frac: np.ndarray  # (P,) height fraction 0 (level below) .. 1 (level above)
    polygons: list  # [(i0, i1)] slices of points_mm, far face first
    radiances: list  # radiance per polygon
    px_per_mm: float


# --------------------------------------------------------------------------- renderer


class CameraRenderer:
    """Render one camera's frames (linear radiance) and turn them into 8-bit luma.

    Parameters
    ----------
    scene : Scene
    cam : CameraSpec
    motion : object
        ``shakecam.simulate.structure.Motion``: ``displacement_mm(t)`` (M,) ->
        (M, n_levels) and ``velocity_mm_s(t)`` on the reference clock.
    settings : RenderSettings
    """

    def __init__(self, scene: Scene, cam: CameraSpec, motion, settings: RenderSettings | None = None):
        self.scene = scene
        self.cam = cam
        self.motion = motion
        self.settings = settings or RenderSettings()
        self.H, self.W = cam.height_px, cam.width_px
        self._pad = 2
        self._umap = undistortion_map(cam, self._pad) if cam.has_distortion else None
        self._umap_full = self._umap if self._umap is not None else undistortion_map(cam, self._pad)
        self.background = self._render_background()
        self._plans = self._plan_drawables()
        self._cache_key: bytes | None = None
        self._cache_img: np.ndarray | None = None
        self._probe_t, self._probe_d, self._probe_v = self._probe_all_frames()
        self.stats = {"subframes": 0, "frames": 0, "cached": 0}

    # ------------------------------------------------------------------ projection

    def _project_cam(self, Xc: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> image px (N, 2), with the lens distortion."""
        if not self.cam.has_distortion:
            uvw = Xc @ self.cam.K.T
            return uvw[:, :2] / uvw[:, 2:3]
        pts = Xc.reshape(-1, 1, 3).astype(np.float64)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.cam.K, self.cam.dist)
        return uv.reshape(-1, 2)

    def _to_cam(self, X_mm: np.ndarray) -> np.ndarray:
        return X_mm @ self.cam.R.T + self.cam.t_mm

    # ------------------------------------------------------------------ background

    def _render_background(self) -> np.ndarray:
        """Ray cast the static lab: (H, W) float32 linear radiance (exposure gain not applied).

        Each ray of the ``background_supersample`` x grid takes the nearest
        static rectangle it hits (bilinear texture sample); rectangles wholly in
        front of the camera are only tested inside their projected box.
        """
        ss = self.settings.background_supersample
        H, W = self.H, self.W
        C = self.cam.centre_mm
        out = np.empty((H, W), np.float32)
        umap = self._umap_full
        p = self._pad
        rects: list[StaticRect] = self.scene.static
        # image box (supersampled columns / rows) of each rectangle, or None = everywhere
        boxes = []
        for rect in rects:
            w_mm, h_mm = rect.size_mm
            s_ = np.linspace(0.0, 1.0, 9)
            pts = np.concatenate(
                [rect.origin_mm + np.outer(s_ * w_mm, rect.eu_mm) + hh * h_mm * rect.ev_mm for hh in s_]
            )
            Xc = self._to_cam(pts)
            if np.any(Xc[:, 2] <= 10.0):
                boxes.append(None)
                continue
            uv = self._project_cam(Xc)
            span = np.ptp(uv, axis=0)
            lo = (uv.min(axis=0) - 0.03 * span - 3) * ss
            hi = (uv.max(axis=0) + 0.03 * span + 3) * ss
            boxes.append((int(max(lo[0], 0)), int(min(hi[0], W * ss)), int(max(lo[1], 0)), int(min(hi[1], H * ss))))
        rows_per_chunk = max(1, 262144 // (W * ss * ss))
        for r0 in range(0, H, rows_per_chunk):
            r1 = min(H, r0 + rows_per_chunk)
            win = umap[r0 - 1 + p : r1 + 1 + p, p - 1 : W + 1 + p]
            big = cv2.resize(win, ((W + 2) * ss, (r1 - r0 + 2) * ss), interpolation=cv2.INTER_LINEAR)[ss:-ss, ss:-ss]
            nr, nc = big.shape[:2]
            d_all = np.concatenate([big.astype(np.float64), np.ones((nr, nc, 1))], axis=2) @ self.cam.R  # world rays
            best_t = np.full((nr, nc), np.inf)
            value = np.full((nr, nc), 0.04, np.float32)
            for rect, box in zip(rects, boxes):
                if box is None:
                    ca, cb, ra, rb = 0, nc, 0, nr
                else:
                    ca, cb = box[0], box[1]
                    ra, rb = max(box[2] - r0 * ss, 0), min(box[3] - r0 * ss, nr)
                if cb <= ca or rb <= ra:
                    continue
                d = d_all[ra:rb, ca:cb]
                n = np.cross(rect.ev_mm, rect.eu_mm)
                denom = d @ n
                with np.errstate(divide="ignore", invalid="ignore"):
                    t = ((rect.origin_mm - C) @ n) / denom
                ok = (t > 1.0) & (t < best_t[ra:rb, ca:cb]) & (denom < 0)
                if not np.any(ok):
                    continue
                ii, jj = np.nonzero(ok)
                tt = t[ii, jj]
                P = C + tt[:, None] * d[ii, jj] - rect.origin_mm
                u, v = P @ rect.eu_mm, P @ rect.ev_mm
                w_mm, h_mm = rect.size_mm
                inside = (u >= 0) & (u <= w_mm) & (v >= 0) & (v <= h_mm)
                ii, jj, tt, u, v = ii[inside] + ra, jj[inside] + ca, tt[inside], u[inside], v[inside]
                if len(ii) == 0:
                    continue
                best_t[ii, jj] = tt
                value[ii, jj] = _sample_texture(rect.radiance, u * rect.px_per_mm - 0.5, v * rect.px_per_mm - 0.5)
            out[r0:r1] = cv2.resize(value, (W, r1 - r0), interpolation=cv2.INTER_AREA)
        return out

    # ------------------------------------------------------------------ planning

    def _plan_drawables(self) -> list:
        """Visible faces and columns, in painter's order, with their projection data."""
        R, t = self.cam.R, self.cam.t_mm
        C = self.cam.centre_mm
        ex = np.array([1.0, 0.0, 0.0])
        plans = []
        for f in self.scene.faces:
            centre = f.corners_mm().mean(axis=0)
            if (C - centre) @ f.normal <= 0:  # back face
                continue
            A = np.column_stack([R @ f.eu_mm, R @ f.ev_mm, R @ f.origin_mm + t]) @ f.texture_to_plane()
            w, h = f.size_mm
            s = np.linspace(0.0, 1.0, 5)
            outline = np.concatenate(
                [
                    f.origin_mm + np.outer(s * w, f.eu_mm),
                    f.origin_mm + w * f.eu_mm + np.outer(s * h, f.ev_mm),
                    f.origin_mm + np.outer(s[::-1] * w, f.eu_mm) + h * f.ev_mm,
                    f.origin_mm + np.outer(s[::-1] * h, f.ev_mm),
                ]
            )
            uv0 = self._project_cam(self._to_cam(outline))
            uv1 = self._project_cam(self._to_cam(outline + ex))
            rad = np.ascontiguousarray(f.radiance, dtype=np.float32)
            pxmm = float(np.max(np.linalg.norm(uv1 - uv0, axis=1)))
            ss = self.settings.supersample if f.has_tracked_tags else self.settings.supersample_plain
            plan = _FacePlan(f, rad, A, R @ ex, outline, pxmm, ss)
            plans.append((f.priority, float(np.linalg.norm(C - centre)), plan))
        # columns: the visible faces of one physical column share a canvas
        m = 6
        s = np.linspace(0.0, 1.0, m)
        groups: dict[str, list] = {}
        for col in self.scene.columns:
            centre = col.corners_mm.mean(axis=0)
            if (C - centre) @ col.normal <= 0:
                continue
            groups.setdefault(col.name.rsplit(".", 1)[0], []).append((float(np.linalg.norm(C - centre)), col))
        for name, faces in groups.items():
            faces.sort(key=lambda x: -x[0])
            pts, frac, polys, rads = [], [], [], []
            for _, col in faces:
                c = col.corners_mm
                edge_a = c[0] + np.outer(s, c[3] - c[0])
                edge_b = c[1] + np.outer(s, c[2] - c[1])
                i0 = sum(len(p) for p in pts)
                pts.append(np.concatenate([edge_a, edge_b[::-1]]))
                frac.append(np.concatenate([s, s[::-1]]))
                polys.append((i0, i0 + 2 * m))
                rads.append(col.radiance)
            P = np.concatenate(pts)
            uv0 = self._project_cam(self._to_cam(P))
            uv1 = self._project_cam(self._to_cam(P + ex))
            pxmm = float(np.max(np.linalg.norm(uv1 - uv0, axis=1)))
            col0 = faces[0][1]
            dist = float(np.mean([d for d, _ in faces]))
            plans.append((1, dist, _ColumnPlan(name, col0.level_below, col0.level_above, P, np.concatenate(frac), polys, rads, pxmm)))
        plans.sort(key=lambda p: (p[0], -p[1]))
        return [p[2] for p in plans]

    def _frame_windows_tau(self, k) -> tuple[np.ndarray, float]:
        """Exposure start (camera clock) of frame(s) k and the span covered incl. readout."""
        tau0 = self.cam.frame_start_tau_s(k)
        return tau0, self.cam.exposure_s + self.cam.rolling_shutter_readout_s

    def _probe_all_frames(self, m: int = 9):
        """Motion probes of every frame: times (N, m), displacement and velocity (N, m, L)."""
        tau0, span = self._frame_windows_tau(np.arange(self.cam.n_frames))
        tau = tau0[:, None] + np.linspace(0.0, span, m)[None, :]
        t = self.cam.to_reference_s(tau)
        d = self.motion.displacement_mm(t.ravel()).reshape(t.shape + (-1,))
        v = self.motion.velocity_mm_s(t.ravel()).reshape(t.shape + (-1,))
        return t, d, v

    # ------------------------------------------------------------------ per frame

    def _n_sub(self, speed_px_s: float, step_px: float) -> int:
        """Sub-frames for a part moving at ``speed_px_s`` so that consecutive ones move < ``step_px``."""
        blur_px = speed_px_s * self.cam.exposure_s
        n = int(np.ceil(blur_px / step_px))
        return int(np.clip(n, 1, self.settings.max_subframes))

    def _bbox(self, uv: np.ndarray, margin: float = 2.0):
        """Integer image box [x0, x1) x [y0, y1) covering points (N, 2), clipped; None if empty."""
        x0 = int(np.floor(uv[:, 0].min() - margin))
        x1 = int(np.ceil(uv[:, 0].max() + margin)) + 1
        y0 = int(np.floor(uv[:, 1].min() - margin))
        y1 = int(np.ceil(uv[:, 1].max() + margin)) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, self.W), min(y1, self.H)
        if x1 <= x0 or y1 <= y0:
            return None
        return x0, x1, y0, y1

    def _bands(self, y0: int, y1: int, speed_px_s: float) -> list[tuple[int, int]]:
        """Row bands of a box for the rolling shutter (one band for a global shutter)."""
        ro = self.cam.rolling_shutter_readout_s
        if ro <= 0 or speed_px_s <= 0:
            return [(y0, y1)]
        per_row_px = speed_px_s * ro / self.H
        # a band is rendered at its centre row's time (rows b0 .. b1 - 1: centre (b0 + b1 - 1) / 2,
        # pixel centres at integers; (b0 + b1) / 2 rendered every row half a row late, 33 us at
        # 24 ms over 360 rows, which the sub-frame sync measured): bound both the motion across it
        # and its duration (a tag inside takes the band's time: +-half a band of timing error;
        # 0.25 px bands gave a 0.23 ms bias over 24 ms of readout)
        h_time = self.settings.rolling_band_max_s * self.H / ro
        h = max(1, int(min(self.settings.rolling_band_step_px / per_row_px, h_time)))
        return [(a, min(y1, a + h)) for a in range(y0, y1, h)]

    def _sub_times(self, k: int, n: int, row: float) -> np.ndarray:
        """Reference-clock times (n,) of the sub-frames of frame k for image row ``row``."""
        tau0 = float(self.cam.frame_start_tau_s(k)) + self.cam.rolling_shutter_readout_s * row / self.H
        tau = tau0 + (np.arange(n) + 0.5) / n * self.cam.exposure_s
        return self.cam.to_reference_s(tau)

    def render_linear(self, k: int) -> np.ndarray:
        """Frame k as linear radiance (H, W) float32, exposure-integrated, before noise.

        Parameters
        ----------
        k : int
            Frame index (0-based) on the camera's clock.

        Returns
        -------
        np.ndarray
            (H, W) float32 radiance (multiply by ``exposure_gain`` for the sensor signal).
            The same array object may be returned for consecutive frames at rest:
            do not modify it.
        """
        d_probe = self._probe_d[k]  # (m, L)
        v_max = np.max(np.abs(self._probe_v[k]), axis=0)  # (L,)
        d_lo, d_hi = d_probe.min(axis=0), d_probe.max(axis=0)
        # slack: displacement extremes between probes
        dt_probe = (self._probe_t[k, 1] - self._probe_t[k, 0]) if d_probe.shape[0] > 1 else 0.0
        d_lo, d_hi = d_lo - 0.5 * v_max * dt_probe, d_hi + 0.5 * v_max * dt_probe
        key = np.concatenate([d_probe.ravel(), v_max]).round(9).tobytes()
        if key == self._cache_key and self._cache_img is not None:
            self.stats["cached"] += 1
            self.stats["frames"] += 1
            return self._cache_img
        img = self.background.copy()
        disp_cache: dict = {}

        def displacements(n: int, row: float) -> np.ndarray:
            ck = (n, round(row, 3))
            if ck not in disp_cache:
                disp_cache[ck] = self.motion.displacement_mm(self._sub_times(k, n, row))  # (n, L)
            return disp_cache[ck]

        for plan in self._plans:
            if isinstance(plan, _FacePlan):
                self._draw_face(img, plan, k, v_max, d_lo, d_hi, displacements, plan.ss)
            else:
                self._draw_column(img, plan, k, v_max, d_lo, d_hi, displacements, self.settings.supersample_plain)
        self._cache_key, self._cache_img = key, img
        self.stats["frames"] += 1
        return img

    def _composite(self, img: np.ndarray, acc_p: np.ndarray, acc_a: np.ndarray, n: int, box, ss: int) -> None:
        """Exposure average of a part's canvases, area-downsampled, composited over ``img``."""
        x0, x1, y0, y1 = box
        size = (x1 - x0, y1 - y0)
        scale = np.float32(1.0 / n)
        P = cv2.resize(acc_p, size, interpolation=cv2.INTER_AREA) if ss > 1 else acc_p
        A = cv2.resize(acc_a, size, interpolation=cv2.INTER_AREA) if ss > 1 else acc_a
        roi = img[y0:y1, x0:x1]
        roi *= 1.0 - A * scale
        roi += P * scale

    def _draw_face(self, img, plan: _FacePlan, k, v_max, d_lo, d_hi, displacements, ss) -> None:
        """Exposure-integrate one rigid face into its box and composite it over ``img``.

        Radiance: the texture warped through the face's homography at every
        sub-frame (bilinear; the texture's zero border gives anti-aliased
        edges). Coverage: the face's projected outline filled at the canvas
        resolution.
        """
        L = plan.face.level
        speed = float(v_max[L]) * plan.px_per_mm
        n = self._n_sub(speed, self.settings.max_subframe_step_px)
        ex = np.array([1.0, 0.0, 0.0])
        uv = np.concatenate(
            [
                self._project_cam(self._to_cam(plan.outline_mm + d_lo[L] * ex)),
                self._project_cam(self._to_cam(plan.outline_mm + d_hi[L] * ex)),
            ]
        )
        box = self._bbox(uv)
        if box is None:
            return
        x0, x1, y0, y1 = box
        acc_p = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss), np.float32)
        acc_a = np.zeros_like(acc_p)
        tmp_a = np.zeros_like(acc_p)
        n_out = len(plan.outline_mm)
        for b0, b1 in self._bands(y0, y1, speed):
            d = displacements(n, 0.5 * (b0 + b1 - 1))[:, L]  # the band's centre row: rows b0 .. b1 - 1
            rows = slice((b0 - y0) * ss, (b1 - y0) * ss)
            band_p = acc_p[rows]
            size = (band_p.shape[1], band_p.shape[0])
            X = np.broadcast_to(plan.outline_mm, (len(d), n_out, 3)).copy()
            X[:, :, 0] += d[:, None]
            q_all = self._project_cam(self._to_cam(X.reshape(-1, 3))).reshape(len(d), n_out, 2)
            q_all = np.round(((q_all - [x0 - 0.5, y0 - 0.5]) * ss - 0.5) * 16).astype(np.int32)
            base = self._canvas_rays(x0, x1, b0, b1, ss) if self._umap is not None else None
            for j, dj in enumerate(d):
                A = plan.A_mm.copy()
                A[:, 2] += dj * plan.shift_cam
                if base is None:
                    M = _supersample_matrix(x0, b0, ss) @ self.cam.K @ A
                    band_p += cv2.warpPerspective(plan.radiance, M, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                else:
                    mp = cv2.perspectiveTransform(base, np.linalg.inv(A)).reshape(size[1], size[0], 2)
                    band_p += cv2.remap(plan.radiance, mp, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                tmp_a[rows] = 0.0
                cv2.fillPoly(tmp_a, [q_all[j].reshape(-1, 1, 2)], 1.0, lineType=cv2.LINE_8, shift=4)
                acc_a[rows] += tmp_a[rows]
            self.stats["subframes"] += len(d)
        self._composite(img, acc_p, acc_a, n, box, ss)

    def _canvas_rays(self, x0, x1, y0, y1, ss) -> np.ndarray:
        """Normalised undistorted coordinates of the canvas pixels of box rows y0..y1: (h ss * w ss, 1, 2) float32."""
        p = self._pad
        win = self._umap[y0 - 1 + p : y1 + 1 + p, x0 - 1 + p : x1 + 1 + p]
        big = cv2.resize(win, ((x1 - x0 + 2) * ss, (y1 - y0 + 2) * ss), interpolation=cv2.INTER_LINEAR)[ss:-ss, ss:-ss]
        return np.ascontiguousarray(big).reshape(-1, 1, 2)

    def _draw_column(self, img, plan: _ColumnPlan, k, v_max, d_lo, d_hi, displacements, ss) -> None:
        La, Lb = plan.level_below, plan.level_above
        speed = float(max(v_max[La], v_max[Lb])) * plan.px_per_mm
        n = self._n_sub(speed, self.settings.column_subframe_step_px)
        f = plan.frac[:, None]
        pts0 = plan.points_mm
        lo = pts0.copy()
        lo[:, 0] += ((1 - f) * d_lo[La] + f * d_lo[Lb])[:, 0]
        hi = pts0.copy()
        hi[:, 0] += ((1 - f) * d_hi[La] + f * d_hi[Lb])[:, 0]
        box = self._bbox(np.concatenate([self._project_cam(self._to_cam(lo)), self._project_cam(self._to_cam(hi))]))
        if box is None:
            return
        x0, x1, y0, y1 = box
        acc = np.zeros(((y1 - y0) * ss, (x1 - x0) * ss, 2), np.float32)
        tmp = np.zeros_like(acc)
        npts = len(pts0)
        for b0, b1 in self._bands(y0, y1, speed):
            d = displacements(n, 0.5 * (b0 + b1 - 1))  # (n, L) at the centre row of rows b0 .. b1 - 1
            rows = slice((b0 - y0) * ss, (b1 - y0) * ss)
            # all sub-frame polygons projected at once: (n, P, 3) -> (n, P, 2)
            X = np.broadcast_to(pts0, (len(d),) + pts0.shape).copy()
            X[:, :, 0] += (1 - plan.frac)[None, :] * d[:, La : La + 1] + plan.frac[None, :] * d[:, Lb : Lb + 1]
            uv = self._project_cam(self._to_cam(X.reshape(-1, 3))).reshape(len(d), npts, 2)
            q = np.round(((uv - [x0 - 0.5, y0 - 0.5]) * ss - 0.5) * 16).astype(np.int32)
            for j in range(len(d)):
                tmp[rows] = 0.0
                for (i0, i1), rad in zip(plan.polygons, plan.radiances):
                    cv2.fillPoly(tmp, [q[j, i0:i1].reshape(-1, 1, 2)], (float(rad), 1.0), lineType=cv2.LINE_8, shift=4)
                acc[rows] += tmp[rows]
            self.stats["subframes"] += len(d)
        acc_p, acc_a = acc[..., 0].copy(), acc[..., 1].copy()
        self._composite(img, acc_p, acc_a, n, box, ss)

    # ------------------------------------------------------------------ sensor

    def sensor(self, radiance: np.ndarray, rng: np.random.Generator, out: np.ndarray | None = None) -> np.ndarray:
        """Linear radiance -> noisy 8-bit limited-range luma.

        Parameters
        ----------
        radiance : np.ndarray
            (H, W) float32 linear radiance.
        rng : numpy.random.Generator
            The camera's noise generator (advanced by one frame).
        out : np.ndarray or None
            (H, W) uint8 destination.

        Returns
        -------
        np.ndarray
            (H, W) uint8 luma ``Y' = 16 + 219 BT709(signal + noise)``.
        """
        cam = self.cam
        lin = radiance * np.float32(cam.exposure_gain)
        np.maximum(lin, 0.0, out=lin)
        var = lin * np.float32(1.0 / cam.full_well_e)
        var += np.float32((cam.read_noise_e / cam.full_well_e) ** 2)
        np.sqrt(var, out=var)
        z = _GAUSS_LUT[rng.integers(0, _N_LUT, size=lin.shape, dtype=np.uint16)]
        var *= z
        lin += var
        lin *= np.float32(_N_LUT)
        np.clip(lin, 0.0, _N_LUT - 1, out=lin)
        idx = lin.astype(np.uint16)
        if out is None:
            return _LUMA_LUT[idx]
        np.take(_LUMA_LUT, idx, out=out)
        return out
