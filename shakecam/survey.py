"""Reference tags surveyed from the video itself (docs/survey.md).

A campaign may list its reference tags without coordinates (``reference_tags: [10, 11, ...]``).
Their world positions then come from the rest window of the videos:

1. every tag's 4 corners at rest, per camera: refitted on linear-light rest frames with a
   template blurred by the camera's own blur (found from the tags: best correlation) as each
   tag's perspective maps it, its window ending at the black border (median over the frames);
2. initial poses: each tag's pose in a camera from its own 4 corners (IPPE square, the known
   tag size fixes the scale); cameras chained through the tags they share (PnP on the shared
   tags' corners), starting from the sync reference camera;
3. bundle adjustment of every tag pose and every camera pose but the first (which fixes the
   gauge) on all corners, robust loss, sparse analytic Jacobian (scipy.optimize.least_squares);
   then with every camera's fx, fy, cx, cy too, against a calibration prior, kept where it
   predicts tags left out of the bundle clearly better (the poses and the measurement keep
   the campaign's lenses);
4. the world frame, fixed without a ruler: z normal to the plane of the reference tags (the
   table), pointing to the structure standing on it; x along the direction the table tags
   (reference tags and level-0 tracked tags) move once the excitation starts, its sign that of
   their first large excursion; origin at the reference tags' centroid (on the table plane);
5. the motion plane, when the campaign leaves it out: the plane through the tracked tags' rest
   centres that contains x and z (normal y).

Standard deviations come from the Jacobian's covariance scaled by the residual variance,
carried through the frame definition (plane fit and centroid), so they are the uncertainty of
each tag relative to the surveyed frame.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.spatial.transform import Rotation

from . import clocks
from .errors import CampaignError
from .geometry import CameraModel, project_points, ray_plane_intersection, solve_pose, undistort_points

log = logging.getLogger(__name__)

__all__ = [
    "SurveyResult",
    "rest_corners",
    "linear_light_rest_corners",
    "survey_tags",
    "campaign_with_surveyed_reference",
    "campaign_as_surveyed",
]

#: Robust loss scale (px): corner noise at rest is ~0.1-0.3 px; a corner further than ~1 px
#: from the model (a partly occluded or mis-refined tag) is down-weighted, not trusted.
ROBUST_SCALE_PX = 1.0
#: Bundle adjustment tolerances (relative change of cost and parameters): 1e-10 stops at
#: ~1e-6 px on the corners, far below their noise; tighter ones only spin in round-off.
BA_TOL = 1e-10
BA_MAX_NFEV = 200
#: Intrinsics adjusted per camera with ``refine_intrinsics``: fx, fy, cx, cy (px).
N_INTRINSICS = 4
#: The bundle adjusts the lenses too (fx, fy, cx, cy of every camera), against a prior of a
#: calibration's typical error: the survey's shape follows the lens model, and a lens
#: calibrated 0.26 % off in focal length and 2 px in its principal point (the demo's
#: simulated calibration errors) puts the demo's roof tags 4.4 mm off in depth, its surveyed
#: reference tags 0.34 mm rms, although the corners are right (docs/survey.md). The corrected
#: lenses serve the survey only: the poses and the measurement keep the campaign's lenses,
#: which the surveyed coordinates then suit as the true ones would.
REFINE_INTRINSICS = True
#: The prior: a calibration's focal length within ~0.3 % and principal point within ~2 px
#: (docs/calibration.md: 0.02-0.17 % and 0.0-0.8 px on its clips; a lab's calibration of a
#: phone or action camera is rarely better than its own clips).
INTRINSICS_PRIOR_FOCAL_SHARE = 0.003
INTRINSICS_PRIOR_CENTRE_PX = 2.0
#: The lens correction is used only where it predicts the corners of tags left out of the
#: bundle better than the lenses as given, over this many folds of the tags: a geometry that
#: pins the lens barely (two 640x360 cameras, 17-25 px tags) lets the corners' own errors,
#: correlated over each tag's four corners and so not in the correction's std, move it
#: instead (on tiny-independent cam2's cx moved 3.6 px, away from the truth, and the survey
#: got worse).
LENS_CV_FOLDS = 4
#: ... by at least this share of the held-out rms: a correction must explain a real part of
#: what the lenses as given leave (the demo: 57 %, the synthetic scene of tests/test_survey.py
#: 63 %), not a rounding of it (tiny-independent: 0.2 %, with cam2's cx 3.6 px off the truth).
LENS_CV_MIN_GAIN = 0.1
#: The cross-validation's bundles stop earlier: it compares held-out rms to a few %.
LENS_CV_TOL = 1e-6
#: A used lens correction is named in the warnings when it exceeds 3 of its std and half the
#: prior's: a calibration that the rest geometry contradicts.
LENS_WARN_STD = 3.0
LENS_WARN_PRIOR_SHARE = 0.5
#: Tolerance of the bundle with the lenses: the lens and the poses trade slowly (the
#: evaluations after 1e-8 moved no corrected parameter by 0.01 px on tiny-independent).
LENS_TOL = 1e-8
#: Evaluations the bundle with the lenses may take: a focal length and its camera's distance
#: trade along a shallow valley (the synthetic scene of tests/test_survey.py takes ~270, the
#: demo ~40).
LENS_MAX_NFEV = 1000
#: Fewest rest frames a tag needs in a camera for its median corners to count.
MIN_REST_FRAMES = 3
#: The x direction needs table motion well above the rest noise: a sample counts as moving
#: when its displacement exceeds this many robust standard deviations of the rest noise ...
MOTION_NOISE_FACTOR = 10.0
#: ... and this share of the record's large excursions (99th percentile), so the sign comes
#: from the first real swing, not from a noise spike at the start.
MOTION_PEAK_SHARE = 0.25
#: Fewest moving samples (camera frames) for a direction.
MIN_MOVING_SAMPLES = 10
#: Above this ratio of the second to the first singular value the table moves in two axes:
#: the x direction is then ill-defined (warned).
MAX_CROSS_MOTION_RATIO = 0.3
#: Tracked tags further than this share of the tag size from their common plane (normal y)
#: do not define a motion plane well (warned).
MAX_PLANE_SPREAD_SHARE = 0.5


#: The camera's transfer curve, undone before the survey refits the rest corners. A blurred
#: edge encoded by a non-linear curve has its mid level on the dark side: the template fit then
#: finds every black square ~0.1 px small on each side, and since the tag size is the survey's
#: only length, a 20 px tag makes the whole survey ~1 % large (docs/survey.md). "bt709": the
#: BT.709 OETF of video cameras (decoded gray = 255 V); "linear": the recorded values as they are.
TRANSFER_CURVE = "bt709"
#: Rest frames per camera whose corners are refitted on linear light (their median is used):
#: enough to average the fit noise, few enough to decode in a second.
MAX_REFIT_FRAMES = 15
#: White margin of the refit's window, cells: none, the window ends at the black border's
#: outside (the template is still blurred with the white beyond it). The detector's one cell
#: reaches the paper's edge where the quiet zone is narrow: tiny-independent prints 1.25
#: cells, and its table tags, foreshortened to ~0.6, have ~2 px of white across their short
#: axis, within 2.5 blur std of the paper's darker surround, which pulls the fit (renders of
#: such tags: -0.12 px across with the detector's template; with the PSF-mapped template
#: 0.75 / 0.5 / 0.25 / 0 cell of margin: +0.03 / +0.03 / +0.01 / 0.00 px down the short axis;
#: with 2 cells of quiet zone every margin is within 0.003 px; tests/test_survey.py).
REFIT_MARGIN_CELLS = 0.0
#: The camera blur searched (Gaussian std, image px; optics, sensor area, compression and the
#: fit's own resampling together): the demo's cameras come out at 0.51-0.52, tiny-independent's
#: at 0.74. Why search: a template blurred unlike the image puts the squares off (tiny-
#: independent, the detector's isotropic template with 0.5 cell of margin, blur 0.6 / 0.9 /
#: 1.2 px: -0.04 / +0.01 / +0.07 px on each side).
PSF_SEARCH_PX = (0.3, 1.6)
#: Grid step of the search (the peak is refined by a parabola through its neighbours).
PSF_SEARCH_STEP_PX = 0.1
#: Rest frames per camera the blur is estimated on (every tag in them): the blur is the
#: camera's, and 14 candidates x tags x frames fits is the survey's largest cost.
PSF_FRAMES = 3


@functools.lru_cache(maxsize=None)
def _linear_table(curve: str) -> np.ndarray:
    """Linear light (0-255, float32) of each 8-bit gray level under ``curve``."""
    if curve == "linear":
        return np.arange(256, dtype=np.float32)
    if curve == "bt709":
        from .transfer import bt709_inverse_oetf

        return (255.0 * bt709_inverse_oetf(np.arange(256) / 255.0)).astype(np.float32)
    raise ValueError(f"unknown transfer curve {curve!r} (known: bt709, linear)")


def _to_linear(gray: np.ndarray, curve: str) -> np.ndarray:
    """An 8-bit frame in linear light (float32, 0-255): a table of its 256 levels (a 1080p frame's
    power function costs ~0.3 s, the table ~5 ms)."""
    if gray.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit frame, got {gray.dtype}")
    return _linear_table(curve)[gray]


@dataclass
class SurveyResult:
    """Surveyed tag centres in the surveyed world frame (mm) and how well they fit."""

    reference_mm: dict[int, np.ndarray]  # reference tag centre at rest, (3,)
    reference_std_mm: dict[int, np.ndarray]  # (3,) std of x, y, z
    tracked_mm: dict[int, np.ndarray]  # tracked tags' centres at rest (those seen), (3,)
    tracked_std_mm: dict[int, np.ndarray]
    cameras: dict[str, CameraModel]  # bundle-adjusted poses, world -> camera
    residual_rms_px: float  # over every corner coordinate
    camera_rms_px: dict[str, float]
    tag_rms_px: dict[str, dict[int, float]]  # camera -> tag -> corner residual rms
    n_corners: int
    frame: dict  # how the world frame was fixed (directions, sources, checks)
    motion_plane_point: np.ndarray | None = None
    motion_plane_normal: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    def to_json_dict(self) -> dict:
        def r(v, nd=4):
            return [round(float(x), nd) for x in v]

        out = {
            "reference_tags_mm": {str(k): r(v) for k, v in sorted(self.reference_mm.items())},
            "reference_tags_std_mm": {str(k): r(v, 5) for k, v in sorted(self.reference_std_mm.items())},
            "tracked_tags_rest_mm": {str(k): r(v) for k, v in sorted(self.tracked_mm.items())},
            "tracked_tags_rest_std_mm": {str(k): r(v, 5) for k, v in sorted(self.tracked_std_mm.items())},
            "camera_centres_mm": {c: r(m.centre_mm(), 2) for c, m in self.cameras.items()},
            "camera_intrinsics_px": {c: {"fx": round(float(m.K[0, 0]), 3), "fy": round(float(m.K[1, 1]), 3),
                                         "cx": round(float(m.K[0, 2]), 3), "cy": round(float(m.K[1, 2]), 3)}
                                     for c, m in self.cameras.items()},
            "residual_rms_px": round(float(self.residual_rms_px), 5),
            "camera_rms_px": {c: round(float(v), 5) for c, v in self.camera_rms_px.items()},
            "tag_rms_px": {c: {str(t): round(float(v), 4) for t, v in sorted(d.items())}
                           for c, d in self.tag_rms_px.items()},
            "n_corners": int(self.n_corners),
            "frame": self.frame,
            "warnings": list(self.warnings),
        }
        if self.motion_plane_point is not None:
            out["motion_plane"] = {"point": r(self.motion_plane_point),
                                   "normal": r(self.motion_plane_normal, 6)}
        return out


def _corner_array(corners) -> np.ndarray:
    return np.array([np.stack([np.asarray(p, float) for p in c]) for c in corners], dtype=float).reshape(-1, 4, 2)


def rest_corners(det: pd.DataFrame, in_rest: np.ndarray, ids) -> dict[int, np.ndarray]:
    """Median image corners (4, 2) of each tag in ``ids`` over one camera's rest-window rows.

    det: one camera's detections (tag_id, corners); in_rest: (len(det),) bool. Tags with fewer
    than MIN_REST_FRAMES rest detections are left out.
    """
    rest = det[np.asarray(in_rest, bool) & det["tag_id"].isin(list(ids)).to_numpy()]
    out = {}
    for tid, g in rest.groupby("tag_id"):
        if len(g) < MIN_REST_FRAMES:
            continue
        out[int(tid)] = np.median(_corner_array(g["corners"]), axis=0)
    return out


def _psf_peak(grid: np.ndarray, score: np.ndarray) -> float:
    """Where ``score`` (over the regular ``grid``) peaks, refined by the parabola through the peak's neighbours."""
    i = int(np.argmax(score))
    if 0 < i < len(grid) - 1:
        y0, y1, y2 = score[i - 1:i + 2]
        curv = y0 - 2 * y1 + y2
        if curv < 0:
            return float(grid[i] + (grid[1] - grid[0]) * 0.5 * (y0 - y2) / curv)
    return float(grid[i])


def estimate_psf(crops: list[tuple[np.ndarray, np.ndarray, int]], family: str,
                 settings=None) -> tuple[float | None, float]:
    """The image blur (Gaussian std, image px) whose PSF-mapped template correlates best with the tags.

    crops: (linear-light image, its tag's (4, 2) corners in it, tag id), one camera's. The mean
    correlation over the crops every candidate fits is maximised over :data:`PSF_SEARCH_PX`.
    Returns (std px, its mean correlation), or (None, nan) when no crop fits every candidate.
    """
    from .subpixel import fit_tag

    grid = np.arange(PSF_SEARCH_PX[0], PSF_SEARCH_PX[1] + 1e-9, PSF_SEARCH_STEP_PX)
    rho = np.full((len(crops), grid.size), np.nan)
    for i, (img, cor, tid) in enumerate(crops):
        for j, sg in enumerate(grid):
            fit = fit_tag(img, cor, family, tid, settings, psf_px=float(sg))
            if fit is not None:
                rho[i, j] = fit[1]
    ok = np.all(np.isfinite(rho), axis=1)
    if not ok.any():
        return None, float("nan")
    score = rho[ok].mean(axis=0)
    return _psf_peak(grid, score), float(score.max())


def _crop(img: np.ndarray, corners: np.ndarray, pad_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The neighbourhood of a tag (its corners' box + ``pad_px``), the corners in it, its origin (2,)."""
    h, w = img.shape
    lo = np.maximum(np.floor(corners.min(axis=0) - pad_px).astype(int), 0)
    hi = np.minimum(np.ceil(corners.max(axis=0) + pad_px).astype(int) + 1, [w, h])
    return np.ascontiguousarray(img[lo[1]:hi[1], lo[0]:hi[0]]), corners - lo, lo.astype(float)


def linear_light_rest_corners(video, det: pd.DataFrame, in_rest: np.ndarray, ids, family: str,
                              curve: str = TRANSFER_CURVE,
                              max_frames: int = MAX_REFIT_FRAMES) -> tuple[dict[int, np.ndarray], dict]:
    """Like :func:`rest_corners`, with each tag's corners refitted on rest frames converted to
    linear light by ``curve``: the template blurred by the camera's own PSF as each tag's
    perspective maps it (:func:`estimate_psf`; ``subpixel.fit_tag``), with a white margin of
    :data:`REFIT_MARGIN_CELLS`, started at the detected corners.

    Tags whose refit fails on every chosen frame keep their detected median corners.
    Returns (tag id -> (4, 2) px, {"tags_refitted": n, "psf_px": std or None, "psf_correlation": ...}).
    """
    from .subpixel import ARUCO_DICTIONARIES, TemplateFitSettings, code_cells, fit_tag
    from .video import iter_gray_frames

    detected = rest_corners(det, in_rest, ids)
    info = {"tags_refitted": 0, "psf_px": None}
    if curve == "linear" or family not in ARUCO_DICTIONARIES or not detected:
        return detected, info
    settings = TemplateFitSettings(margin_cells=REFIT_MARGIN_CELLS)
    rest = det[np.asarray(in_rest, bool) & det["tag_id"].isin(list(detected)).to_numpy()]
    frames = np.unique(rest["frame"].to_numpy())
    if frames.size > max_frames:
        frames = frames[np.round(np.linspace(0, frames.size - 1, max_frames)).astype(int)]
    by_frame = {int(f): g for f, g in rest[rest["frame"].isin(frames)].groupby("frame")}
    crops: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray]] = []  # frame, tag, image, corners, origin
    for k, gray in iter_gray_frames(video, int(frames[0]), int(frames[-1]) + 1):
        if k not in by_frame:
            continue
        img = _to_linear(gray, curve)
        for tid, cor in zip(by_frame[k]["tag_id"].to_numpy(), _corner_array(by_frame[k]["corners"])):
            side = float(np.mean(np.linalg.norm(cor - cor[[1, 2, 3, 0]], axis=1)))
            # the fit's own patch (subpixel._fit_patch) and the corner shift it allows fit inside
            pad = side / code_cells(family) * (REFIT_MARGIN_CELLS + 1.0) + 3.0 + 2 * settings.max_corner_shift_px
            crops.append((k, int(tid), *_crop(img, cor, pad)))
    # the blur on a few frames' tags (it is the camera's, not the frame's)
    est_frames = set(frames[np.round(np.linspace(0, frames.size - 1, min(PSF_FRAMES, frames.size))).astype(int)])
    psf, rho = estimate_psf([(im, c, t) for k, t, im, c, _ in crops if k in est_frames], family, settings)
    info.update(psf_px=None if psf is None else round(psf, 4),
                psf_correlation=None if psf is None else round(rho, 5))
    if psf is None:
        return detected, info
    fits: dict[int, list[np.ndarray]] = {}
    for _, tid, im, c, origin in crops:
        fit = fit_tag(im, c, family, tid, settings, psf_px=psf)
        if fit is not None:
            fits.setdefault(tid, []).append(fit[0] + origin)
    out = dict(detected)
    for tid, f in fits.items():
        if len(f) >= min(MIN_REST_FRAMES, len(frames)):
            out[tid] = np.median(np.array(f), axis=0)
    info["tags_refitted"] = sum(1 for t in fits if out[t] is not detected[t])
    return out, info


def _tag_model(tag_size_mm: float) -> np.ndarray:
    """The tag's corners in its own frame (OpenCV's IPPE-square order), (4, 3) mm."""
    h = tag_size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _ippe(corners_px: np.ndarray, K, dist, model: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A tag's pose in a camera from its 4 corners (rvec, tvec), on undistorted points."""
    und = undistort_points(corners_px, K, dist)
    ok, rvec, tvec = cv2.solvePnP(model.reshape(-1, 1, 3), und.reshape(-1, 1, 2), np.asarray(K, float), None,
                                  flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok:
        raise ValueError("IPPE failed")
    return rvec.ravel(), tvec.ravel()


def _compose(r_a, t_a, r_b, t_b):
    """(A o B): x -> R_a (R_b x + t_b) + t_a, as rvec, tvec."""
    Ra, Rb = Rotation.from_rotvec(r_a), Rotation.from_rotvec(r_b)
    return (Ra * Rb).as_rotvec(), Ra.apply(t_b) + t_a


def _invert(r, t):
    R = Rotation.from_rotvec(r).inv()
    return R.as_rotvec(), -R.apply(t)


def _initial_poses(names, intr, obs, tag_ids, model):
    """Camera poses (world-init = first camera's frame) and tag poses, by chaining cameras."""
    cam_pose = {names[0]: (np.zeros(3), np.zeros(3))}
    tag_pose: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def place_tags(c):
        K, dist = intr[c]
        rc_inv, tc_inv = _invert(*cam_pose[c])
        for tid, cor in obs[c].items():
            if tid in tag_pose:
                continue
            r, t = _ippe(cor, K, dist, model)
            tag_pose[tid] = _compose(rc_inv, tc_inv, r, t)

    place_tags(names[0])
    todo = [c for c in names[1:]]
    while todo:
        # the camera sharing most placed tags next
        shared = {c: [t for t in obs[c] if t in tag_pose] for c in todo}
        c = max(todo, key=lambda n: (len(shared[n]), -todo.index(n)))
        if not shared[c]:
            raise ValueError(f"cameras {todo} share no tag at rest with camera {names[0]} (directly or through "
                             "other cameras): their poses cannot be chained")
        world = np.concatenate([Rotation.from_rotvec(tag_pose[t][0]).apply(model) + tag_pose[t][1]
                                for t in shared[c]])
        uv = np.concatenate([obs[c][t] for t in shared[c]])
        res = solve_pose(world, uv, *intr[c])
        cam_pose[c] = (res.camera.rvec, res.camera.t.copy())
        place_tags(c)
        todo.remove(c)
    missing = [t for t in tag_ids if t not in tag_pose]
    return cam_pose, tag_pose, missing


def _first_swing_sign(t: np.ndarray, proj: np.ndarray, threshold: float) -> float:
    order = np.argsort(t, kind="stable")
    big = np.flatnonzero(np.abs(proj[order]) > threshold)
    return float(np.sign(proj[order][big[0]])) if big.size else 0.0


def _motion_direction(normal, cams_init, motion, rest_centres):
    """Direction (3,) in the first camera's frame along which the table tags move, or None.

    motion: camera -> DataFrame (tag_id, u, v, time_s on the reference clock, frame, rest (bool)).
    rest_centres: tag id -> rest centre (3,) in the same frame.
    Each detection's ray meets the table-parallel plane through its tag's rest centre; the
    displacement from that tag's rest median is averaged per camera frame.
    """
    parts, first_signs = [], {}
    for c, d in motion.items():
        cam = cams_init[c]
        rows = []
        for tid, g in d.groupby("tag_id"):
            tid = int(tid)
            if tid not in rest_centres:
                continue
            xyz = ray_plane_intersection(g[["u", "v"]].to_numpy(float), cam, rest_centres[tid], normal)
            rest = g["rest"].to_numpy(bool)
            if rest.sum() < MIN_REST_FRAMES:
                continue
            disp = xyz - np.median(xyz[rest], axis=0)
            disp -= np.outer(disp @ normal, normal)  # the table moves in its plane
            rows.append(pd.DataFrame({"frame": g["frame"].to_numpy(), "t": g["time_s"].to_numpy(float),
                                      "rest": rest, "dx": disp[:, 0], "dy": disp[:, 1], "dz": disp[:, 2]}))
        if not rows:
            continue
        a = pd.concat(rows).groupby("frame").agg(t=("t", "mean"), rest=("rest", "all"), dx=("dx", "mean"),
                                                 dy=("dy", "mean"), dz=("dz", "mean"))
        a["camera"] = c
        parts.append(a)
    if not parts:
        return None, {"x_source": "none", "reason": "no table tag detections"}
    a = pd.concat(parts)
    D = a[["dx", "dy", "dz"]].to_numpy(float)
    ok = np.all(np.isfinite(D), axis=1)
    rest = a["rest"].to_numpy(bool) & ok
    after = ~a["rest"].to_numpy(bool) & ok
    rest_end = float(a["t"][rest].max()) if rest.any() else -np.inf
    after &= a["t"].to_numpy(float) > rest_end
    if rest.sum() < MIN_REST_FRAMES or after.sum() < MIN_MOVING_SAMPLES:
        return None, {"x_source": "none", "reason": f"{int(after.sum())} table samples after the rest window"}
    mag = np.linalg.norm(D, axis=1)
    sigma = 1.4826 * np.median(mag[rest]) + 1e-9
    threshold = max(MOTION_NOISE_FACTOR * sigma, MOTION_PEAK_SHARE * float(np.percentile(mag[after], 99)))
    moving = after & (mag > threshold)
    if moving.sum() < MIN_MOVING_SAMPLES:
        return None, {"x_source": "none",
                      "reason": f"table motion after the rest window below {threshold:.3f} mm "
                                f"({int(moving.sum())} samples above)"}
    _, sv, vt = np.linalg.svd(D[moving], full_matrices=False)
    axis = vt[0] - (vt[0] @ normal) * normal
    axis /= np.linalg.norm(axis)
    proj = D @ axis
    t = a["t"].to_numpy(float)
    sign = _first_swing_sign(t[after], proj[after], threshold)
    cams = a["camera"].to_numpy()
    for c in motion:
        m = after & (cams == c)
        if m.any():
            first_signs[c] = _first_swing_sign(t[m], proj[m], threshold)
    # the direction's azimuth error: the across-axis scatter over the along-axis lever
    across = D[moving] - np.outer(D[moving] @ axis, axis)
    azimuth_std = float(np.sqrt(np.mean(np.sum(across ** 2, axis=1)) / np.sum(proj[moving] ** 2)))
    info = {"x_source": "table motion after the rest window",
            "azimuth_std_deg": round(float(np.degrees(azimuth_std)), 5),
            "n_moving_samples": int(moving.sum()),
            "threshold_mm": round(float(threshold), 4),
            "rest_noise_mm": round(float(sigma), 5),
            "peak_mm": round(float(np.max(np.abs(proj[after]))), 3),
            "cross_motion_ratio": round(float(sv[1] / sv[0]), 5) if len(sv) > 1 else 0.0,
            "first_swing_sign_per_camera": {c: int(s * (sign or 1.0)) for c, s in first_signs.items()}}
    return axis * (sign if sign != 0 else 1.0), info


def _frame(ref_centres: np.ndarray, up_hint: np.ndarray):
    """Table plane normal (3,) oriented towards ``up_hint``, and the centroid, of (N, 3) centres."""
    c = ref_centres.mean(axis=0)
    _, sv, vt = np.linalg.svd(ref_centres - c)
    n = vt[2]
    if n @ (up_hint - c) < 0:
        n = -n
    return n, c, sv


def _held_out_sse(res: "SurveyResult", obs: dict[str, dict[int, np.ndarray]], tags, model) -> tuple[float, int]:
    """Squared corner residuals (px^2) and their count of ``tags`` left out of the survey ``res``:
    each tag's pose alone fitted to its corners in every camera, the cameras as surveyed."""
    sse, n = 0.0, 0
    for t in tags:
        seen = [c for c in res.cameras if t in obs[c]]
        if not seen:
            continue
        cam = res.cameras[seen[0]]
        r, tv = _ippe(obs[seen[0]][t], cam.K, cam.dist, model)
        R0 = Rotation.from_rotvec(r)
        # the tag's pose in the survey's frame: x_w = R^T (x_c - t)
        x0 = np.concatenate([(Rotation.from_matrix(cam.R.T) * R0).as_rotvec(), cam.R.T @ (tv - cam.t)])

        def res_t(x, seen=seen, t=t):
            W = Rotation.from_rotvec(x[:3]).apply(model) + x[3:]
            return np.concatenate([(project_points(W, res.cameras[c]) - obs[c][t]).ravel() for c in seen])

        sol = least_squares(res_t, x0, loss="soft_l1", f_scale=ROBUST_SCALE_PX, method="trf", xtol=BA_TOL,
                            ftol=BA_TOL, gtol=BA_TOL)
        e = res_t(sol.x)
        sse += float(np.sum(e ** 2))
        n += e.size
    return sse, n


def _lenses_cross_validated(intrinsics, corners, tag_size_mm, reference_ids, tracked_levels) -> dict:
    """Do adjusted lenses predict tags left out of the bundle better than the lenses as given?

    The tags are split into :data:`LENS_CV_FOLDS` folds; each fold is left out in turn, the rest
    surveyed with the lenses as given and with them adjusted, and the left-out tags' corners
    predicted by each (a pose of their own, the cameras as surveyed). A correction that
    follows the geometry predicts better; one that absorbs the corners' own errors (which
    its std does not show: they are correlated over a tag's four corners) predicts worse.
    """
    ids = sorted({int(t) for c in corners for t in corners[c]} & ({*reference_ids} | set(tracked_levels)))
    model = _tag_model(tag_size_mm)
    obs = {c: {int(t): np.asarray(v, float) for t, v in corners[c].items()} for c in corners}
    sse = {False: 0.0, True: 0.0}
    count = 0
    for k in range(LENS_CV_FOLDS):
        out = ids[k::LENS_CV_FOLDS]
        keep = {c: {t: v for t, v in corners[c].items() if int(t) not in out} for c in corners}
        for lenses in (False, True):
            try:
                res = survey_tags(intrinsics, keep, tag_size_mm, [t for t in reference_ids if t not in out],
                                  {t: v for t, v in tracked_levels.items() if t not in out}, None,
                                  refine_intrinsics=lenses, _check_lenses=False)
            except ValueError as exc:
                return {"lenses_better": False, "reason": f"fold {k}: {exc}"}
            e, n = _held_out_sse(res, obs, out, model)
            sse[lenses] += e
        count += n
    if count == 0:
        return {"lenses_better": False, "reason": "no tag left out"}
    given, adjusted = (float(np.sqrt(sse[m] / count)) for m in (False, True))
    return {"lenses_better": adjusted < (1.0 - LENS_CV_MIN_GAIN) * given,
            "held_out_rms_px": {"given": round(given, 5), "adjusted": round(adjusted, 5)}}


def survey_tags(intrinsics: dict[str, tuple[np.ndarray, np.ndarray]],
                corners: dict[str, dict[int, np.ndarray]],
                tag_size_mm: float,
                reference_ids,
                tracked_levels: dict[int, int] | None = None,
                motion: dict[str, pd.DataFrame] | None = None,
                refine_intrinsics: bool = False, _check_lenses: bool = True) -> SurveyResult:
    """Survey tag positions by bundle adjustment over all cameras; fix the world frame.

    intrinsics: camera -> (K (3, 3), dist); the first camera fixes the gauge while adjusting.
    corners: camera -> tag id -> median rest corners (4, 2) px (:func:`rest_corners`).
    reference_ids: the reference tags (on the table plane); tracked_levels: tracked tag id ->
    level (level 0 = the table base). motion: camera -> detections of the table tags
    (reference and level-0 tracked) with columns tag_id, u, v, frame, time_s (reference clock)
    and rest (bool, in the rest window), for the x direction; None or no motion: x is the
    first camera's image x axis projected on the table (warned). refine_intrinsics: adjust
    every camera's fx, fy, cx, cy too, against a calibration prior, and keep the correction
    where it predicts tags left out of the bundle better than the lenses as given
    (:func:`_lenses_cross_validated`; ``_check_lenses`` False: keep it unchecked, that test's own fits).

    Raises ValueError when the geometry does not allow a survey.
    """
    tracked_levels = dict(tracked_levels or {})
    names = list(intrinsics)
    if len(names) < 2:
        raise ValueError(f"a survey needs >= 2 cameras, got {len(names)}")
    reference_ids = [int(t) for t in reference_ids]
    ids_all = reference_ids + [t for t in tracked_levels if t not in reference_ids]
    obs = {c: {t: np.asarray(v, float) for t, v in corners[c].items() if t in ids_all} for c in names}
    model = _tag_model(tag_size_mm)
    warnings: list[str] = []

    cam_pose, tag_pose, missing = _initial_poses(names, intrinsics, obs, ids_all, model)
    missing_ref = [t for t in missing if t in reference_ids]
    if missing_ref:
        warnings.append(f"reference tags {missing_ref} not seen at rest by any camera: not surveyed")
    tags = [t for t in ids_all if t in tag_pose]
    ref_tags = [t for t in reference_ids if t in tag_pose]
    if len(ref_tags) < 3:
        raise ValueError(f"only {len(ref_tags)} reference tags seen at rest (need >= 3 for the table plane)")
    multi = [t for t in ref_tags if sum(t in obs[c] for c in names) >= 2]
    if not multi:
        raise ValueError("no reference tag is seen at rest by two cameras")

    # parameters: cameras but the first (6 each: rvec, tvec), then tags (6 each), then (with
    # refine_intrinsics) every camera's fx, fy, cx, cy corrections (px)
    free_cams = names[1:]
    ci = {c: k for k, c in enumerate(free_cams)}
    ti = {t: k for k, t in enumerate(tags)}
    n_cam = 6 * len(free_cams)
    x_pose0 = np.concatenate([np.concatenate(cam_pose[c]) for c in free_cams]
                             + [np.concatenate(tag_pose[t]) for t in tags])
    n_pose = x_pose0.size
    obs_list = [(c, t) for c in names for t in tags if t in obs[c]]
    uv_obs = np.concatenate([obs[c][t] for c, t in obs_list])  # (4 * n_obs, 2)

    def unpack(x):
        cams = {names[0]: (np.zeros(3), np.zeros(3))}
        for c in free_cams:
            k = 6 * ci[c]
            cams[c] = (x[k:k + 3], x[k + 3:k + 6])
        T = x[n_cam:n_pose].reshape(-1, 6)
        return cams, T

    def lens(x, c):
        """Camera c's K with the adjusted focal lengths and principal point (px), its distortion."""
        K, dist = intrinsics[c]
        if x.size == n_pose:
            return np.asarray(K, float), dist
        d = x[n_pose + N_INTRINSICS * names.index(c):][:N_INTRINSICS]
        K = np.array(K, float).copy()
        K[0, 0] += d[0]
        K[1, 1] += d[1]
        K[0, 2] += d[2]
        K[1, 2] += d[3]
        return K, dist

    def corners_world(T):
        R = Rotation.from_rotvec(T[:, :3]).as_matrix()  # (n_tags, 3, 3)
        return np.einsum("nij,kj->nki", R, model) + T[:, None, 3:]  # (n_tags, 4, 3)

    cam_tags = {c: [t for t in tags if t in obs[c]] for c in names}

    def project_all(x, with_jacobian=False):
        """Every observed corner projected (4 * n_obs, 2), and (with_jacobian) per camera the
        points' world coordinates and cv2.projectPoints' Jacobian (rvec, tvec, f, c, dist)."""
        cams, T = unpack(x)
        W = corners_world(T)
        out = np.empty_like(uv_obs)
        parts = {}
        row = 0
        for c in names:
            tl = cam_tags[c]
            if not tl:
                continue
            K, dist = lens(x, c)
            pts = W[[ti[t] for t in tl]].reshape(-1, 1, 3)
            uv, jac = cv2.projectPoints(pts, np.asarray(cams[c][0], float), np.asarray(cams[c][1], float), K, dist)
            out[row:row + len(pts)] = uv.reshape(-1, 2)
            parts[c] = (row, jac)
            row += len(pts)
        return (out, parts, T) if with_jacobian else out

    def fun(x):
        return (project_all(x) - uv_obs).ravel()

    def jacobian(x, prior_weights=None):
        """The corners' analytic Jacobian (sparse: a corner depends on its camera's pose and lens
        and its tag's pose), plus the lens prior's diagonal rows; the bundle's cost is in it."""
        _, parts, T = project_all(x, with_jacobian=True)
        cams = unpack(x)[0]
        with_lens = x.size > n_pose
        # d(R m)/d rvec of each tag's corners: (n_tags, 4 corners, 3 xyz, 3 rvec)
        dRm = np.empty((len(tags), 4, 3, 3))
        for k in range(len(tags)):
            dR = cv2.Rodrigues(T[k, :3])[1].reshape(3, 3, 3)  # [j, a, b] = d R_ab / d rvec_j
            dRm[k] = np.einsum("jab,ib->iaj", dR, model)
        rows, cols, vals = [], [], []
        for c, (row0, J) in parts.items():
            n_pts = J.shape[0] // 2
            r_idx = row0 * 2 + np.arange(2 * n_pts)
            Rc = cv2.Rodrigues(np.asarray(cams[c][0], float))[0]
            dX = (J[:, 3:6] @ Rc).reshape(n_pts, 2, 3)  # d uv / d world point
            tag_of = np.repeat([ti[t] for t in cam_tags[c]], 4)
            d_rot = np.einsum("pax,pxj->paj", dX, dRm[tag_of, np.tile(np.arange(4), len(cam_tags[c]))])
            blk = np.concatenate([d_rot, dX], axis=2).reshape(2 * n_pts, 6)
            tag_cols = n_cam + 6 * np.repeat(tag_of, 2)[:, None] + np.arange(6)
            rows.append(np.repeat(r_idx, 6))
            cols.append(tag_cols.ravel())
            vals.append(blk.ravel())
            if c in ci:
                rows.append(np.repeat(r_idx, 6))
                cols.append(np.tile(6 * ci[c] + np.arange(6), 2 * n_pts))
                vals.append(J[:, 0:6].ravel())
            if with_lens:
                rows.append(np.repeat(r_idx, N_INTRINSICS))
                cols.append(np.tile(n_pose + N_INTRINSICS * names.index(c) + np.arange(N_INTRINSICS), 2 * n_pts))
                vals.append(J[:, 6:6 + N_INTRINSICS].ravel())
        n_rows = m
        if prior_weights is not None:
            k = np.arange(prior_weights.size)
            rows.append(m + k)
            cols.append(n_pose + k)
            vals.append(prior_weights)
            n_rows += prior_weights.size
        return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(n_rows, x.size)).tocsr()

    m = uv_obs.size
    if m <= n_pose:
        raise ValueError(f"{m} corner coordinates for {n_pose} unknowns: too few observations")

    def adjust(f, jac, x_start, tol, max_nfev=BA_MAX_NFEV):
        return least_squares(f, x_start, jac=jac, loss="soft_l1", f_scale=ROBUST_SCALE_PX, x_scale="jac",
                             method="trf", xtol=tol, ftol=tol, gtol=tol, max_nfev=max_nfev)

    def covariance(sol):
        r = fun(sol.x)
        s2 = float(np.sum(r ** 2) / (m - n_pose))
        J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else np.asarray(sol.jac)
        # least_squares returns the Jacobian weighted by the robust loss (~1 for inliers, less
        # for down-weighted corners): the covariance of the robust estimate (with the lenses' prior)
        return r, s2 * np.linalg.pinv(J.T @ J)

    sol = adjust(fun, jacobian, x_pose0, BA_TOL)
    n_evaluations = int(sol.nfev)
    r, cov = covariance(sol)
    lens_info = None
    if refine_intrinsics:
        # Then the lenses too, each correction weighed against a calibration's typical error
        # (a prior): the corners' noise (the fixed-lens bundle's residual) over the prior std,
        # so a geometry that pins the lens moves it and one that does not leaves it as given.
        noise_px = float(np.sqrt(np.sum(r ** 2) / (m - n_pose)))
        prior_std = np.concatenate([[INTRINSICS_PRIOR_FOCAL_SHARE * intrinsics[c][0][0, 0],
                                     INTRINSICS_PRIOR_FOCAL_SHARE * intrinsics[c][0][1, 1],
                                     INTRINSICS_PRIOR_CENTRE_PX, INTRINSICS_PRIOR_CENTRE_PX] for c in names])

        def fun_lens(x):
            return np.concatenate([fun(x), noise_px * x[n_pose:] / prior_std])

        sol_lens = adjust(fun_lens, lambda x: jacobian(x, noise_px / prior_std),
                          np.concatenate([sol.x, np.zeros(prior_std.size)]),
                          LENS_TOL if _check_lenses else LENS_CV_TOL, LENS_MAX_NFEV)
        n_evaluations += int(sol_lens.nfev)
        r_lens, cov_lens = covariance(sol_lens)
        lens_std = np.sqrt(np.clip(np.diag(cov_lens)[n_pose:], 0, None))
        if _check_lenses:
            check = _lenses_cross_validated(intrinsics, corners, tag_size_mm, reference_ids, tracked_levels)
            kept = bool(check.get("lenses_better", False))
        else:
            check, kept = {}, True
        lens_info = {"used": kept,
                     "rule": f"used where it predicts tags left out of the bundle >= {LENS_CV_MIN_GAIN:.0%} better "
                             f"({LENS_CV_FOLDS} folds); "
                             f"prior {INTRINSICS_PRIOR_FOCAL_SHARE * 100:.1f} % focal, {INTRINSICS_PRIOR_CENTRE_PX} px centre",
                     "cross_validation": check,
                     "residual_rms_px": round(float(np.sqrt(np.mean(r_lens ** 2))), 5),
                     **{c: {"change_px": {k: round(float(v), 3) for k, v in
                                          zip(("fx", "fy", "cx", "cy"), sol_lens.x[n_pose + N_INTRINSICS * i:][:N_INTRINSICS])},
                            "std_px": {k: round(float(v), 3) for k, v in
                                       zip(("fx", "fy", "cx", "cy"), lens_std[N_INTRINSICS * i:][:N_INTRINSICS])}}
                        for i, c in enumerate(names)}}
        if kept:
            sol, r, cov = sol_lens, r_lens, cov_lens
            big = [f"{c} {k} {v:+.2f} px" for c in names for k, v in lens_info[c]["change_px"].items()
                   if abs(v) > LENS_WARN_STD * lens_info[c]["std_px"][k] and abs(v) > LENS_WARN_PRIOR_SHARE * prior_std[
                       N_INTRINSICS * names.index(c) + ("fx", "fy", "cx", "cy").index(k)]]
            if big:
                warnings.append("the rest geometry finds the campaign's intrinsics off (" + ", ".join(big) +
                                "): the survey used its own; the poses and measurement keep the campaign's")
    if sol.status == 0:
        warnings.append(f"bundle adjustment stopped after {sol.nfev} evaluations before converging")
    rms = float(np.sqrt(np.mean(r ** 2)))
    per_corner = np.hypot(r[0::2], r[1::2]).reshape(-1, 4)
    cam_rms = {}
    for c in names:
        sel = [k for k, (cc, _) in enumerate(obs_list) if cc == c]
        cam_rms[c] = float(np.sqrt(np.mean(r.reshape(-1, 8)[sel] ** 2))) if sel else float("nan")
    tag_rms: dict[str, dict[int, float]] = {c: {} for c in names}
    for k, (c, t) in enumerate(obs_list):
        tag_rms[c][t] = float(np.sqrt(np.mean(r[8 * k:8 * k + 8] ** 2)))
    worst = float(per_corner.max())
    if worst > 3 * ROBUST_SCALE_PX:
        bad = sorted({obs_list[k] for k in np.flatnonzero(per_corner.max(axis=1) > 3 * ROBUST_SCALE_PX)})
        warnings.append(f"corners off the bundle by up to {worst:.2f} px (camera, tag: {bad}): down-weighted")

    cams, T = unpack(sol.x)
    centres = {t: T[ti[t], 3:].copy() for t in tags}
    lenses = {c: lens(sol.x, c) for c in names}
    cams_init = {c: CameraModel(K=lenses[c][0], dist=lenses[c][1],
                                R=Rotation.from_rotvec(cams[c][0]).as_matrix(), t=cams[c][1]) for c in names}

    # the frame: z from the reference tags' plane, up towards the structure (else the cameras)
    tracked_seen = [t for t in tags if t not in ref_tags]
    ref_xyz = np.array([centres[t] for t in ref_tags])
    if tracked_seen:
        up_hint, up_source = np.mean([centres[t] for t in tracked_seen], axis=0), "tracked tags (structure) above"
    else:
        up_hint, up_source = np.mean([m.centre_mm() for m in cams_init.values()], axis=0), "cameras above"
    normal, origin, sv = _frame(ref_xyz, up_hint)
    if sv[1] < 1e-3 * max(sv[0], 1e-12):
        raise ValueError("the surveyed reference tags are collinear: they do not define the table plane")
    flatness = float(np.sqrt(np.mean(((ref_xyz - origin) @ normal) ** 2)))

    table_ids = set(ref_tags) | {t for t in tracked_seen if tracked_levels.get(t) == 0}
    axis, motion_info = (None, {"x_source": "none", "reason": "no detections after the rest window given"})
    if motion:
        mot = {c: d[d["tag_id"].isin(list(table_ids))] for c, d in motion.items() if c in cams_init}
        axis, motion_info = _motion_direction(normal, cams_init, mot, {t: centres[t] for t in table_ids})
    if axis is None:
        img_x = cams_init[names[0]].R[0]
        axis = img_x - (img_x @ normal) * normal
        axis /= np.linalg.norm(axis)
        motion_info["x_source"] = f"camera {names[0]}'s image x axis on the table plane (no table motion found)"
        warnings.append(f"x direction: {motion_info.get('reason', 'no motion')}; x is {names[0]}'s image x axis "
                        "projected on the table plane, not the excitation axis")
    else:
        if motion_info["cross_motion_ratio"] > MAX_CROSS_MOTION_RATIO:
            warnings.append(f"the table moves in two axes (cross-motion ratio "
                            f"{motion_info['cross_motion_ratio']:.2f}): x, the principal direction, "
                            "is not a single excitation axis")
        signs = set(motion_info["first_swing_sign_per_camera"].values()) - {0}
        if len(signs) > 1:
            warnings.append("the cameras disagree on the sign of the table's first swing: the sign of x is uncertain")

    def to_world(P, normal=normal, origin=origin):
        z = normal
        x = axis - (axis @ z) * z
        x /= np.linalg.norm(x)
        Rw = np.vstack([x, np.cross(z, x), z])
        return (np.asarray(P) - origin) @ Rw.T, Rw

    world, Rw = to_world(np.array([centres[t] for t in tags]))
    # covariance through the frame definition (plane normal, centroid), x direction held fixed
    sel = np.concatenate([n_cam + 6 * ti[t] + np.arange(3, 6) for t in tags])
    cov_t = cov[np.ix_(sel, sel)]
    p0 = np.concatenate([centres[t] for t in tags])
    ref_rows = [tags.index(t) for t in ref_tags]

    def world_of(p):
        P = p.reshape(-1, 3)
        n, o, _ = _frame(P[ref_rows], up_hint)
        return to_world(P, n, o)[0].ravel()

    h = 1e-4  # mm: the frame is smooth in the centres; central differences are exact to ~1e-9
    Jf = np.empty((p0.size, p0.size))
    for k in range(p0.size):
        e = np.zeros_like(p0)
        e[k] = h
        Jf[:, k] = (world_of(p0 + e) - world_of(p0 - e)) / (2 * h)
    cov_w = Jf @ cov_t @ Jf.T
    # and through the x direction's azimuth (a rotation about z moves p by dtheta * z x p)
    az = np.radians(motion_info.get("azimuth_std_deg", 0.0))
    zxp = np.column_stack([-world[:, 1], world[:, 0], np.zeros(len(world))]).ravel()
    cov_w = cov_w + az ** 2 * np.outer(zxp, zxp)
    std = np.sqrt(np.clip(np.diag(cov_w), 0, None)).reshape(-1, 3)

    # cameras in the world frame: x_c = R_c x_init + t_c, x_init = Rw^T x_w + origin
    cams_world = {c: CameraModel(K=m_.K, dist=m_.dist, R=m_.R @ Rw.T, t=m_.R @ origin + m_.t)
                  for c, m_ in cams_init.items()}
    ref_mm = {t: world[tags.index(t)] for t in ref_tags}
    ref_std = {t: std[tags.index(t)] for t in ref_tags}
    trk_mm = {t: world[tags.index(t)] for t in tracked_seen}
    trk_std = {t: std[tags.index(t)] for t in tracked_seen}

    plane_point = plane_normal = None
    if trk_mm:
        P = np.array(list(trk_mm.values()))
        plane_point = P.mean(axis=0)
        plane_normal = np.array([0.0, 1.0, 0.0])
        spread = float(np.max(np.abs(P[:, 1] - plane_point[1])))
        if spread > MAX_PLANE_SPREAD_SHARE * tag_size_mm:
            warnings.append(f"the tracked tags lie up to {spread:.1f} mm off their common x-z plane: "
                            "the estimated motion plane does not hold them all")
    frame = {"z": f"normal to the reference tags' plane, towards the {up_source}",
             "x": motion_info["x_source"], "y": "z cross x",
             "origin": "centroid of the reference tags (on the table plane)",
             "scale": f"tag size {tag_size_mm} mm",
             "table_flatness_rms_mm": round(flatness, 4),
             "bundle_evaluations": n_evaluations,
             **({"lenses": lens_info} if lens_info else {}),
             "motion": {k: v for k, v in motion_info.items() if k != "x_source"}}
    for w in warnings if _check_lenses else []:  # the cross-validation's own fits are not the survey
        log.warning("survey: %s", w)
    return SurveyResult(ref_mm, ref_std, trk_mm, trk_std, cams_world, rms, cam_rms, tag_rms, m // 2, frame,
                        plane_point, plane_normal, warnings)


def campaign_with_surveyed_reference(campaign, dets: dict[str, pd.DataFrame], sync: dict[str, dict]):
    """The campaign with its reference tags' (and motion plane's) surveyed positions, and the survey's
    JSON for poses.json; ``(campaign, None)`` unchanged when campaign.yaml gives the coordinates.

    dets: camera -> detections on the camera clock (tag_id, frame, u, v, corners, tau_s);
    sync: camera -> {offset_s, drift_ppm} (the audio sync suffices: the rest window is long
    against its error).
    """
    if not campaign.reference_survey:
        return campaign, None
    file = campaign.root / "campaign.yaml"
    rw = campaign.rest_window_s
    ids = set(campaign.reference_tags) | set(campaign.tracked_tags)
    intr, corners, motion, refitted = {}, {}, {}, {}
    table = set(campaign.reference_tags) | {t for t, v in campaign.tracked_tags.items() if v.level == 0}
    names = [campaign.sync_reference] + [c for c in campaign.cameras if c != campaign.sync_reference]
    for name in names:
        cam, d, s = campaign.cameras[name], dets[name], sync[name]
        t = clocks.to_reference_s(d["tau_s"].to_numpy(), s["offset_s"], s["drift_ppm"])
        rest = (t >= rw[0]) & (t <= rw[1])
        intr[name] = (cam.K, cam.dist)
        corners[name], refitted[name] = linear_light_rest_corners(cam.video, d, rest, ids, campaign.tag_family)
        m = d["tag_id"].isin(list(table)).to_numpy() & ((t > rw[1]) | rest)
        motion[name] = pd.DataFrame({"tag_id": d["tag_id"].to_numpy()[m], "frame": d["frame"].to_numpy()[m],
                                     "u": d["u"].to_numpy(float)[m], "v": d["v"].to_numpy(float)[m],
                                     "time_s": t[m], "rest": rest[m]})
    levels = {t: v.level for t, v in campaign.tracked_tags.items()}
    try:
        res = survey_tags(intr, corners, campaign.tag_size_mm, sorted(campaign.reference_tags), levels, motion,
                          refine_intrinsics=REFINE_INTRINSICS)
    except ValueError as exc:
        raise CampaignError(file, "reference_tags", f"survey from the rest window failed: {exc}") from None
    if not any(r["tags_refitted"] for r in refitted.values()):
        res.warnings.append(f"rest corners not refitted on linear light (family {campaign.tag_family}, curve "
                            f"{TRANSFER_CURVE}): the survey's scale may be ~1 % large on small tags")
    res.frame["corners"] = {"transfer_curve": TRANSFER_CURVE, "template_margin_cells": REFIT_MARGIN_CELLS,
                            "tags_refitted": {c: r["tags_refitted"] for c, r in refitted.items()},
                            "psf_px": {c: r["psf_px"] for c, r in refitted.items()},
                            "psf_correlation": {c: r.get("psf_correlation") for c, r in refitted.items()}}
    changes = {"reference_tags": res.reference_mm}
    if campaign.motion_plane_estimated:
        if res.motion_plane_point is None:
            raise CampaignError(file, "motion_plane", "left out, but no tracked tag was seen at rest to estimate it")
        changes.update(motion_plane_point=res.motion_plane_point, motion_plane_normal=res.motion_plane_normal)
    log.info("survey: %d reference tags, %.3f px rms over %d corners", len(res.reference_mm), res.residual_rms_px,
             res.n_corners)
    return dataclasses.replace(campaign, **changes), res.to_json_dict()


def campaign_as_surveyed(campaign, poses_path):
    """The campaign with the reference tags and motion plane the sync step surveyed (poses.json);
    unchanged when campaign.yaml gives them. The steps after sync call this after loading the
    campaign, so that a left-out motion plane never reaches them as NaN."""
    if not campaign.reference_survey:
        return campaign
    from .io import read_json

    poses = read_json(poses_path) if poses_path.is_file() else {}
    survey = next((p["survey"] for p in poses.values() if isinstance(p, dict) and "survey" in p), None)
    if survey is None:
        raise CampaignError(campaign.root / "campaign.yaml", "reference_tags",
                            f"listed without coordinates, but {poses_path} holds no survey: run the sync step first")
    changes = {"reference_tags": {int(k): np.asarray(v, float) for k, v in survey["reference_tags_mm"].items()}}
    if campaign.motion_plane_estimated:
        mp = survey.get("motion_plane")
        if mp is None:
            raise CampaignError(campaign.root / "campaign.yaml", "motion_plane",
                                "left out, but the survey could not estimate it (no tracked tag at rest)")
        n = np.asarray(mp["normal"], float)
        changes.update(motion_plane_point=np.asarray(mp["point"], float), motion_plane_normal=n / np.linalg.norm(n))
    return dataclasses.replace(campaign, **changes)
