"""Camera geometry: undistortion, projection, PnP, ray/plane intersection, DLT triangulation.

Conventions (see docs/architecture.md):

- World frame: right-handed, Z up, X = excitation axis, millimetres.
- A camera maps world to camera coordinates by ``x_cam = R @ x_world + t`` (OpenCV).
- Pixels follow OpenCV's convention: the centre of the top-left pixel is (0, 0).
- "Distorted" pixel coordinates are those of the recorded image; "undistorted" pixel
  coordinates are those of an ideal pinhole camera with the same intrinsic matrix K.
- Two lens models (``model``): "pinhole", OpenCV's Brown-Conrady k1 k2 p1 p2 k3
  (the default), and "fisheye", OpenCV's equidistant model k1..k4
  (``cv2.fisheye``: theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)).
- Missing values are NaN: a NaN input row gives a NaN output row.

Everything here is pure numpy / OpenCV and vectorised over points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from shakecam.errors import CampaignError

logger = logging.getLogger(__name__)

__all__ = [
    "DISTORTION_MODELS",
    "CameraModel",
    "PoseResult",
    "undistort_points",
    "project_points",
    "solve_pose",
    "ray_plane_intersection",
    "triangulate_dlt",
]

#: Termination criteria of OpenCV's iterative undistortion: iterate to convergence
#: (the default is a fixed 5 iterations, visibly wrong in the image corners).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
#: Termination criteria of the Levenberg-Marquardt pose refinement.
_LM_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
#: Number of Newton polishing steps after OpenCV's undistortion (see `undistort_points`).
_UNDISTORT_NEWTON_STEPS = 1
#: Lens models and their number of distortion coefficients.
DISTORTION_MODELS = {"pinhole": 5, "fisheye": 4}
#: Newton steps on theta after cv2.fisheye.undistortPoints (its own iteration stops at
#: ~1e-8 rad and does not flag non-converged points); 1-D Newton converges in 2-3.
_FISHEYE_NEWTON_STEPS = 4
#: Gauss-Newton iterations of the fisheye pose refinement (OpenCV has no fisheye LM refine).
_FISHEYE_REFINE_ITERATIONS = 30


def _as_matrix(value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Convert ``value`` to a float64 array of ``shape`` or raise ValueError naming ``name``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def _as_model(model: Any) -> str:
    """The lens model name, checked against `DISTORTION_MODELS`."""
    if model not in DISTORTION_MODELS:
        raise ValueError(f"model: expected one of {', '.join(DISTORTION_MODELS)}, got {model!r}")
    return str(model)


def _as_dist(dist: Any, model: str = "pinhole") -> np.ndarray:
    """Distortion coefficients: pinhole (5,) (k1, k2, p1, p2, k3), fisheye (4,) (k1..k4); None means none."""
    if model == "fisheye":
        if dist is None:
            return np.zeros(4)
        arr = np.asarray(dist, dtype=np.float64).ravel()
        if arr.size != 4:
            raise ValueError(f"dist: expected 4 fisheye coefficients (k1, k2, k3, k4), got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("dist: coefficients must be finite")
        return arr
    if dist is None:
        return np.zeros(5)
    arr = np.asarray(dist, dtype=np.float64).ravel()
    if arr.size == 4:
        arr = np.concatenate([arr, [0.0]])
    if arr.size != 5:
        raise ValueError(f"dist: expected 5 coefficients (k1, k2, p1, p2, k3), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("dist: coefficients must be finite")
    return arr


def _as_points(value: Any, ncols: int, name: str) -> np.ndarray:
    """Convert ``value`` to a float64 (N, ncols) array or raise ValueError."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and arr.size == ncols:
        arr = arr.reshape(1, ncols)
    if arr.ndim != 2 or arr.shape[1] != ncols:
        raise ValueError(f"{name}: expected shape (N, {ncols}), got {arr.shape}")
    return arr


@dataclass
class CameraModel:
    """A calibrated, posed camera: pinhole with Brown-Conrady distortion, or fisheye.

    Parameters
    ----------
    K : ndarray, shape (3, 3)
        Intrinsic matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], pixels.
    dist : ndarray, shape (5,) or (4,)
        OpenCV distortion coefficients: pinhole (k1, k2, p1, p2, k3), fisheye (k1, k2, k3, k4).
    R : ndarray, shape (3, 3)
        Rotation world -> camera.
    t : ndarray, shape (3,)
        Translation world -> camera, mm: ``x_cam_mm = R @ x_world_mm + t``.
    model : str
        "pinhole" (default) or "fisheye" (`DISTORTION_MODELS`).
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    model: str = "pinhole"

    def __post_init__(self) -> None:
        self.model = _as_model(self.model)
        self.K = _as_matrix(self.K, (3, 3), "K")
        self.dist = _as_dist(self.dist, self.model)
        self.R = _as_matrix(self.R, (3, 3), "R")
        self.t = _as_matrix(np.asarray(self.t, dtype=np.float64).ravel(), (3,), "t")
        for name in ("K", "R", "t"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ValueError(f"{name}: entries must be finite")
        if abs(self.K[2, 2] - 1.0) > 1e-12 or np.any(self.K[2, :2] != 0) or self.K[1, 0] != 0:
            raise ValueError("K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
        if abs(np.linalg.det(self.R) - 1.0) > 1e-6 or not np.allclose(
            self.R @ self.R.T, np.eye(3), atol=1e-6
        ):
            raise ValueError("R: not a rotation matrix (R R^T = I, det R = 1)")

    @property
    def rvec(self) -> np.ndarray:
        """Rodrigues rotation vector of ``R``, shape (3,), radians."""
        return cv2.Rodrigues(self.R)[0].ravel()

    @classmethod
    def from_rvec_tvec(cls, K: Any, dist: Any, rvec: Any, tvec: Any, model: str = "pinhole") -> "CameraModel":
        """Build from an OpenCV rotation vector (3,) rad and translation vector (3,) mm."""
        R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
        return cls(K=K, dist=dist, R=R, t=np.asarray(tvec, dtype=np.float64).ravel(), model=model)

    def projection_matrix(self) -> np.ndarray:
        """Projection matrix ``K [R | t]``, shape (3, 4), for undistorted pixel coordinates."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def centre_mm(self) -> np.ndarray:
        """Camera centre (optical centre) in world coordinates, shape (3,), mm."""
        return -self.R.T @ self.t

    def to_json_dict(self) -> dict[str, Any]:
        """Plain lists for JSON: {"K": 3x3, "dist": 5, "R": 3x3, "t": 3} (mm, px).

        A fisheye camera adds "model": "fisheye" (and its 4 coefficients); a pinhole
        camera writes no "model" key, so poses.json of pinhole campaigns is unchanged.
        """
        out = {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
        }
        if self.model != "pinhole":
            out["model"] = self.model
        return out

    @classmethod
    def from_json_dict(
        cls, data: dict[str, Any], file: str | Path | None = None, field_prefix: str = ""
    ) -> "CameraModel":
        """Inverse of `to_json_dict`.

        Parameters
        ----------
        data : dict
            Mapping with keys "K" (3x3), "dist" (5, or 4 for a fisheye), "R" (3x3), "t" (3),
            and optionally "model" ("pinhole" when absent).
        file : str or Path, optional
            The file the dict came from; when given, bad input raises
            `CampaignError(file, field, problem)` instead of ValueError.
        field_prefix : str
            Prefix of the field names in error messages (e.g. "cam1.").
        """
        if not isinstance(data, dict):
            problem = f"expected a mapping with K, dist, R, t, got {type(data).__name__}"
            if file is not None:
                raise CampaignError(file, field_prefix.rstrip(".") or None, problem)
            raise ValueError(problem)
        values = {}
        for key in ("K", "dist", "R", "t"):
            if key not in data:
                if file is not None:
                    raise CampaignError(file, f"{field_prefix}{key}", "missing")
                raise ValueError(f"{field_prefix}{key}: missing")
            values[key] = data[key]
        if "model" in data:
            values["model"] = data["model"]
        try:
            return cls(**values)
        except (ValueError, TypeError) as exc:
            msg = str(exc)
            key, _, problem = msg.partition(": ")
            if file is not None:
                if key in values:
                    raise CampaignError(file, f"{field_prefix}{key}", problem or msg) from exc
                raise CampaignError(file, field_prefix.rstrip(".") or None, msg) from exc
            raise ValueError(f"{field_prefix}{msg}") from exc


@dataclass
class PoseResult:
    """Result of `solve_pose`.

    Attributes
    ----------
    camera : CameraModel
        The posed camera (K and dist as given).
    rms_px : float
        RMS reprojection error over the inliers, px.
    residuals_px : ndarray, shape (N,)
        Reprojection error of every input point, px (NaN where the input was NaN).
    n_points : int
        Number of inliers used in the final refinement.
    inliers : ndarray of bool, shape (N,)
        True for the points used in the final refinement.
    """

    camera: CameraModel
    rms_px: float
    residuals_px: np.ndarray
    n_points: int
    inliers: np.ndarray = field(repr=False)


def _distort_normalised(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Brown-Conrady distortion of normalised coordinates (N, 2) -> (N, 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.column_stack([xd, yd])


def _distort_jacobian(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Jacobian of `_distort_normalised`, shape (N, 2, 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dradial_dr2 = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)
    jac = np.empty((xy.shape[0], 2, 2))
    jac[:, 0, 0] = radial + 2.0 * x * x * dradial_dr2 + 2.0 * p1 * y + 6.0 * p2 * x
    jac[:, 0, 1] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    jac[:, 1, 0] = 2.0 * x * y * dradial_dr2 + 2.0 * p1 * x + 2.0 * p2 * y
    jac[:, 1, 1] = radial + 2.0 * y * y * dradial_dr2 + 6.0 * p1 * y + 2.0 * p2 * x
    return jac


def _fisheye_theta_d(theta: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's fisheye radial map theta -> theta_d and its derivative (same shapes)."""
    k1, k2, k3, k4 = dist
    t2 = theta * theta
    theta_d = theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    deriv = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    return theta_d, deriv


def _undistort_fisheye(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Fisheye branch of `undistort_points` on finite rows (N, 2) -> (N, 2) undistorted px.

    cv2.fisheye.undistortPoints for the start, then Newton on the radial map
    theta_d(theta) = |distorted normalised point|; rays at >= 90 deg from the axis
    (no pinhole image) and points where the map is not invertible give NaN.
    """
    xy0 = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), K, dist.reshape(4, 1)).reshape(-1, 2)
    Kinv = np.linalg.inv(K)
    target = (np.column_stack([uv, np.ones(len(uv))]) @ Kinv.T)[:, :2]  # distorted normalised
    rd = np.hypot(target[:, 0], target[:, 1])
    theta = np.arctan(np.hypot(xy0[:, 0], xy0[:, 1]))
    theta = np.where(np.isfinite(theta), theta, rd)
    for _ in range(_FISHEYE_NEWTON_STEPS):
        f, deriv = _fisheye_theta_d(theta, dist)
        theta = theta - (f - rd) / np.where(deriv > 0, deriv, 1.0)
    f, deriv = _fisheye_theta_d(theta, dist)
    bad = (deriv <= 0) | (theta >= 0.5 * np.pi) | (theta < 0) | (np.abs(f - rd) > 1e-9 * np.maximum(rd, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = np.where(rd > 1e-15, np.tan(theta) / rd, 1.0)
    xy = target * scale[:, None]
    xy[bad] = np.nan
    hom = np.column_stack([xy, np.ones(len(xy))]) @ K.T
    return hom[:, :2]


def undistort_points(uv_px: Any, K: Any, dist: Any, model: str = "pinhole") -> np.ndarray:
    """Undistorted pixel coordinates of recorded (distorted) image points.

    Pinhole: OpenCV's iterative undistortion run to convergence, then polished by a
    few Newton steps on the exact distortion model, so the result reprojects (with
    distortion) onto the input to ~1e-9 px for realistic lenses. Fisheye:
    cv2.fisheye.undistortPoints polished by Newton steps on the radial map.

    Parameters
    ----------
    uv_px : array_like, shape (N, 2)
        Distorted pixel coordinates (OpenCV convention), px. NaN rows allowed.
    K : array_like, shape (3, 3)
        Intrinsic matrix, px.
    dist : array_like, shape (5,) or (4,)
        Distortion coefficients: pinhole (k1, k2, p1, p2, k3), fisheye (k1, k2, k3, k4).
    model : str
        "pinhole" or "fisheye".

    Returns
    -------
    ndarray, shape (N, 2)
        Undistorted pixel coordinates with the same K, px; NaN where the input was NaN
        (and, fisheye, where the ray is >= 90 deg off the axis: no pinhole image).
    """
    uv = _as_points(uv_px, 2, "uv_px")
    K = _as_matrix(K, (3, 3), "K")
    model = _as_model(model)
    dist = _as_dist(dist, model)
    out = np.full(uv.shape, np.nan)
    ok = np.all(np.isfinite(uv), axis=1)
    if not np.any(ok):
        return out
    if not np.any(dist):
        out[ok] = uv[ok]
        return out
    if model == "fisheye":
        out[ok] = _undistort_fisheye(uv[ok], K, dist)
        return out
    src = uv[ok].reshape(-1, 1, 2)
    # Normalised undistorted coordinates (no P), then Newton on the forward model.
    xy = cv2.undistortPoints(src, K, dist, criteria=_UNDISTORT_CRITERIA).reshape(-1, 2)
    Kinv = np.linalg.inv(K)
    target = (np.column_stack([uv[ok], np.ones(int(ok.sum()))]) @ Kinv.T)[:, :2]
    for _ in range(_UNDISTORT_NEWTON_STEPS):
        resid = _distort_normalised(xy, dist) - target
        jac = _distort_jacobian(xy, dist)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        usable = np.abs(det) > 1e-12
        safe = np.where(usable, det, 1.0)
        step_x = (jac[:, 1, 1] * resid[:, 0] - jac[:, 0, 1] * resid[:, 1]) / safe
        step_y = (jac[:, 0, 0] * resid[:, 1] - jac[:, 1, 0] * resid[:, 0]) / safe
        xy = xy - np.where(usable[:, None], np.column_stack([step_x, step_y]), 0.0)
    hom = np.column_stack([xy, np.ones(xy.shape[0])]) @ K.T
    out[ok] = hom[:, :2]
    return out


def project_points(xyz_mm: Any, camera: CameraModel) -> np.ndarray:
    """Project world points into the recorded (distorted) image.

    Parameters
    ----------
    xyz_mm : array_like, shape (N, 3)
        World points, mm. NaN rows allowed.
    camera : CameraModel

    Returns
    -------
    ndarray, shape (N, 2)
        Distorted pixel coordinates, px; NaN where the input was NaN.
    """
    xyz = _as_points(xyz_mm, 3, "xyz_mm")
    out = np.full((xyz.shape[0], 2), np.nan)
    ok = np.all(np.isfinite(xyz), axis=1)
    if np.any(ok):
        uv = _project(xyz[ok], camera.rvec, camera.t, camera.K, camera.dist, camera.model)
        out[ok] = uv
    return out


def _project(obj: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray, dist: np.ndarray,
             model: str) -> np.ndarray:
    """cv2.projectPoints or cv2.fisheye.projectPoints of finite points (N, 3) -> (N, 2) px."""
    if model == "fisheye":
        # cv2.fisheye wants (N, 1, 3) float64 points and (3, 1) vectors; the skew enters as alpha.
        uv, _ = cv2.fisheye.projectPoints(
            obj.reshape(-1, 1, 3), np.asarray(rvec, np.float64).reshape(3, 1),
            np.asarray(tvec, np.float64).reshape(3, 1), K, dist.reshape(4, 1), alpha=K[0, 1] / K[0, 0]
        )
        return uv.reshape(-1, 2)
    uv, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)
    return uv.reshape(-1, 2)


def _refine_pose_fisheye(obj: np.ndarray, img: np.ndarray, K: np.ndarray, dist: np.ndarray,
                         rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on the fisheye reprojection error (distorted px) over (rvec, tvec).

    The counterpart of cv2.solvePnPRefineLM, which only knows the pinhole model;
    cv2.fisheye.projectPoints' Jacobian has om in columns 8:11 and T in 11:14.
    """
    rv = np.asarray(rvec, np.float64).reshape(3, 1).copy()
    tv = np.asarray(tvec, np.float64).reshape(3, 1).copy()
    D = dist.reshape(4, 1)
    alpha = K[0, 1] / K[0, 0]
    prev = np.inf
    for _ in range(_FISHEYE_REFINE_ITERATIONS):
        uv, jac = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rv, tv, K, D, alpha=alpha)
        r = (uv.reshape(-1, 2) - img).ravel()
        J = jac[:, 8:14]
        cost = float(r @ r)
        step, *_ = np.linalg.lstsq(J, -r, rcond=None)
        rv += step[:3, None]
        tv += step[3:, None]
        if not np.all(np.isfinite(step)) or abs(prev - cost) <= 1e-14 * max(cost, 1e-300):
            break
        prev = cost
    return rv, tv


def _check_non_collinear(xyz: np.ndarray, rel_tol: float = 1e-6) -> None:
    """Raise ValueError if the points (N, 3) are (nearly) collinear or coincident."""
    centred = xyz - xyz.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] == 0 or s[1] < rel_tol * s[0]:
        raise ValueError(
            "solve_pose: the world points are collinear (or coincident); "
            "need >= 4 points spanning a plane or a volume"
        )


def solve_pose(
    world_xyz_mm: Any,
    uv_px: Any,
    K: Any,
    dist: Any,
    ransac_threshold_px: float = 4.0,
    model: str = "pinhole",
) -> PoseResult:
    """Camera pose from known world points and their recorded image positions.

    SQPNP (inside RANSAC when there are > 4 points) for a robust initial pose,
    then Levenberg-Marquardt refinement (cv2.solvePnPRefineLM) of the reprojection
    error on all inliers; inliers are re-selected with the refined pose and the
    refinement repeated until the inlier set is stable.

    Parameters
    ----------
    world_xyz_mm : array_like, shape (N, 3)
        World coordinates of the points, mm. Rows with NaN are ignored.
    uv_px : array_like, shape (N, 2)
        Their positions in the recorded (distorted) image, OpenCV pixel convention.
    K : array_like, shape (3, 3)
        Intrinsic matrix, px.
    dist : array_like, shape (5,) or (4,)
        Distortion coefficients (of ``model``).
    ransac_threshold_px : float
        Reprojection error above which a point is an outlier, px.
    model : str
        "pinhole" or "fisheye". A fisheye pose starts from SQPNP on the undistorted
        (ideal pinhole) pixels and is refined by Gauss-Newton on the recorded pixels.

    Returns
    -------
    PoseResult

    Raises
    ------
    ValueError
        Fewer than 4 usable points, collinear points, or no pose found.
    """
    xyz = _as_points(world_xyz_mm, 3, "world_xyz_mm")
    uv = _as_points(uv_px, 2, "uv_px")
    if xyz.shape[0] != uv.shape[0]:
        raise ValueError(
            f"solve_pose: {xyz.shape[0]} world points but {uv.shape[0]} image points"
        )
    K = _as_matrix(K, (3, 3), "K")
    model = _as_model(model)
    dist = _as_dist(dist, model)
    if not ransac_threshold_px > 0:
        raise ValueError("ransac_threshold_px: must be > 0")
    ok = np.all(np.isfinite(xyz), axis=1) & np.all(np.isfinite(uv), axis=1)
    if model == "fisheye":
        # The initial pose works on ideal pinhole pixels (rays >= 90 deg off the axis have none).
        uv_init = undistort_points(uv, K, dist, "fisheye")
        ok &= np.all(np.isfinite(uv_init), axis=1)
    n_ok = int(ok.sum())
    if n_ok < 4:
        raise ValueError(f"solve_pose: need >= 4 points with finite coordinates, got {n_ok}")
    obj = xyz[ok]
    img = uv[ok]
    _check_non_collinear(obj)
    if model == "fisheye":
        img_init, dist_init = uv_init[ok], np.zeros(5)
    else:
        img_init, dist_init = img, dist

    rvec = tvec = None
    if n_ok > 4:
        try:
            found, rvec, tvec, inl = cv2.solvePnPRansac(
                obj.reshape(-1, 1, 3),
                img_init.reshape(-1, 1, 2),
                K,
                dist_init,
                iterationsCount=500,
                reprojectionError=float(ransac_threshold_px),
                confidence=0.999,
                flags=cv2.SOLVEPNP_SQPNP,
            )
        except cv2.error as exc:  # degenerate minimal sets
            logger.debug("solvePnPRansac failed: %s", exc)
            found = False
        if not found or inl is None or len(inl) < 4:
            rvec = tvec = None
    if rvec is None:
        found, rvec, tvec = cv2.solvePnP(
            obj.reshape(-1, 1, 3), img_init.reshape(-1, 1, 2), K, dist_init, flags=cv2.SOLVEPNP_SQPNP
        )
        if not found:
            raise ValueError("solve_pose: no pose found (SQPNP failed)")

    def residuals(rv: np.ndarray, tv: np.ndarray) -> np.ndarray:
        return np.linalg.norm(_project(obj, rv, tv, K, dist, model) - img, axis=1)

    def refine(rv: np.ndarray, tv: np.ndarray, use: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if model == "fisheye":
            return _refine_pose_fisheye(obj[use], img[use], K, dist, rv, tv)
        return cv2.solvePnPRefineLM(
            obj[use].reshape(-1, 1, 3),
            img[use].reshape(-1, 1, 2),
            K,
            dist,
            rv.copy(),
            tv.copy(),
            criteria=_LM_CRITERIA,
        )

    inl_mask = residuals(rvec, tvec) <= ransac_threshold_px
    if inl_mask.sum() < 4:
        inl_mask = np.ones(n_ok, dtype=bool)
        logger.warning(
            "solve_pose: fewer than 4 points within %.2f px of the initial pose; refining on all %d",
            ransac_threshold_px,
            n_ok,
        )
    for _ in range(5):
        rvec, tvec = refine(rvec, tvec, inl_mask)
        res = residuals(rvec, tvec)
        new_mask = res <= ransac_threshold_px
        if new_mask.sum() < 4 or np.array_equal(new_mask, inl_mask):
            break
        inl_mask = new_mask

    res = residuals(rvec, tvec)
    residuals_px = np.full(xyz.shape[0], np.nan)
    residuals_px[ok] = res
    inliers = np.zeros(xyz.shape[0], dtype=bool)
    inliers[np.flatnonzero(ok)[inl_mask]] = True
    rms = float(np.sqrt(np.mean(res[inl_mask] ** 2)))
    camera = CameraModel.from_rvec_tvec(K, dist, rvec, tvec, model)
    n_out = int(n_ok - inl_mask.sum())
    if n_out:
        logger.info("solve_pose: %d of %d points rejected as outliers", n_out, n_ok)
    return PoseResult(
        camera=camera,
        rms_px=rms,
        residuals_px=residuals_px,
        n_points=int(inl_mask.sum()),
        inliers=inliers,
    )


def ray_plane_intersection(
    uv_px: Any, camera: CameraModel, plane_point: Any, plane_normal: Any
) -> np.ndarray:
    """World points where the viewing rays of image points meet a plane.

    Single-view measurement on a known motion plane.

    Parameters
    ----------
    uv_px : array_like, shape (N, 2)
        Recorded (distorted) pixel coordinates, px. NaN rows allowed.
    camera : CameraModel
    plane_point : array_like, shape (3,)
        A point on the plane, world mm.
    plane_normal : array_like, shape (3,)
        The plane's normal (any length > 0), world.

    Returns
    -------
    ndarray, shape (N, 3)
        Intersection points, world mm. NaN where the input is NaN, the ray is
        parallel to the plane, or the intersection lies behind the camera.
    """
    p0 = _as_matrix(np.asarray(plane_point, dtype=np.float64).ravel(), (3,), "plane_point")
    n = _as_matrix(np.asarray(plane_normal, dtype=np.float64).ravel(), (3,), "plane_normal")
    norm = np.linalg.norm(n)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError("plane_normal: must be a finite, non-zero vector")
    n = n / norm
    und = undistort_points(uv_px, camera.K, camera.dist, camera.model)
    hom = np.column_stack([und, np.ones(und.shape[0])])
    d_cam = hom @ np.linalg.inv(camera.K).T  # (N, 3) ray directions, camera frame
    d_world = d_cam @ camera.R  # R^T d for each row
    c = camera.centre_mm()
    denom = d_world @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((p0 - c) @ n) / denom
    bad = ~np.isfinite(s) | (np.abs(denom) < 1e-12) | (s <= 0)
    pts = c + s[:, None] * d_world
    pts[bad] = np.nan
    return pts


def triangulate_dlt(
    uv_views: Any, cameras: Sequence[CameraModel], row_weights: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Multi-view DLT triangulation (paper Eq. 6-8, generalised to V >= 2 views).

    For each point and each view v that sees it, the undistorted pixel (u, v) gives
    the two rows ``u * P3 - P1`` and ``v * P3 - P2`` of a homogeneous system
    ``A X = 0`` (Eq. 7-8). Conditioning (Hartley): each view's pixels are mapped by a
    similarity to zero mean and unit scale (and its P with them), the world is
    centred and scaled likewise (on the camera centres), and every row of A is
    scaled to unit norm. X is the right singular vector of the smallest singular
    value (batched SVD over all points). Views with NaN contribute zero rows.

    Parameters
    ----------
    uv_views : array_like, shape (V, N, 2)
        Recorded (distorted) pixel coordinates of N points in V views, px; NaN where
        a view does not see the point.
    cameras : sequence of CameraModel, length V
    row_weights : array_like, shape (V, N, 2), optional
        Weight of each view's u and v rows after normalisation (1: all alike), e.g. the
        inverse of a coordinate's error when it was interpolated in time (weighted LS).

    Returns
    -------
    xyz_mm : ndarray, shape (N, 3)
        Triangulated world points, mm; NaN where fewer than 2 views see the point
        (or the solution is at infinity).
    n_views : ndarray of int, shape (N,)
        Number of views used per point.
    reprojection_rms_px : ndarray, shape (N,)
        RMS over the used views of the distance between the observed pixel and the
        reprojected (distorted) point, px; NaN where xyz is NaN.
    """
    uv = np.asarray(uv_views, dtype=np.float64)
    if uv.ndim != 3 or uv.shape[2] != 2:
        raise ValueError(f"uv_views: expected shape (V, N, 2), got {uv.shape}")
    V, N = uv.shape[:2]
    if len(cameras) != V:
        raise ValueError(f"cameras: {len(cameras)} cameras for {V} views")
    if V < 2:
        raise ValueError("triangulate_dlt: need >= 2 views")

    # World conditioning: X_world = centre + scale * X_n.
    centres = np.array([cam.centre_mm() for cam in cameras])
    w_centre = centres.mean(axis=0)
    w_scale = float(np.mean(np.linalg.norm(centres - w_centre, axis=1)))
    if not w_scale > 0:
        w_scale = 1.0
    S = np.eye(4)
    S[:3, :3] *= w_scale
    S[:3, 3] = w_centre

    A = np.zeros((N, 2 * V, 4))
    seen = np.zeros((V, N), dtype=bool)
    und_views = np.full((V, N, 2), np.nan)
    for v, cam in enumerate(cameras):
        und = undistort_points(uv[v], cam.K, cam.dist, cam.model)
        und_views[v] = und
        ok = np.all(np.isfinite(und), axis=1)
        seen[v] = ok
        if not np.any(ok):
            continue
        # Image conditioning from the camera's intrinsics (same for all points):
        # pixel -> (u - cx) / f, so all views have coordinates ~ 1.
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        T = np.array([[1 / f, 0, -cam.K[0, 2] / f], [0, 1 / f, -cam.K[1, 2] / f], [0, 0, 1]])
        P = T @ cam.projection_matrix() @ S
        P = P / np.linalg.norm(P)
        xn = und[ok] @ T[:2, :2].T + T[:2, 2]
        rows_u = xn[:, 0:1] * P[2] - P[0]
        rows_v = xn[:, 1:2] * P[2] - P[1]
        A[ok, 2 * v] = rows_u
        A[ok, 2 * v + 1] = rows_v
    n_views = seen.sum(axis=0).astype(int)
    # Row normalisation (zero rows stay zero).
    row_norm = np.linalg.norm(A, axis=2, keepdims=True)
    np.divide(A, row_norm, out=A, where=row_norm > 0)
    if row_weights is not None:
        wts = np.asarray(row_weights, dtype=np.float64)
        if wts.shape != (V, N, 2):
            raise ValueError(f"row_weights: expected shape {(V, N, 2)}, got {wts.shape}")
        A *= np.nan_to_num(np.transpose(wts, (1, 0, 2)).reshape(N, 2 * V), nan=0.0)[:, :, None]

    xyz = np.full((N, 3), np.nan)
    good = n_views >= 2
    if np.any(good):
        _, _, vh = np.linalg.svd(A[good], full_matrices=False)
        X = vh[:, -1, :]  # (n_good, 4) normalised homogeneous
        Xw = X @ S.T
        w = Xw[:, 3]
        scale = np.linalg.norm(Xw[:, :3], axis=1)
        finite = np.abs(w) > 1e-12 * np.maximum(scale, 1e-300)
        pts = np.full((X.shape[0], 3), np.nan)
        pts[finite] = Xw[finite, :3] / w[finite, None]
        xyz[good] = pts

    sq = np.zeros(N)
    for v, cam in enumerate(cameras):
        use = seen[v] & np.all(np.isfinite(xyz), axis=1)
        if np.any(use):
            proj = project_points(xyz[use], cam)
            sq[use] += np.sum((proj - uv[v, use]) ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq / n_views)
    rms[~np.all(np.isfinite(xyz), axis=1)] = np.nan
    return xyz, n_views, rms
