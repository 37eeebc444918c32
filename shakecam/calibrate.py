"""Camera calibration from a clip of a board moved in front of the camera.

A lab films a ChArUco board (OpenCV's ``cv2.aruco.CharucoBoard``) or a plain
checkerboard for 10-60 s, moving and tilting it across the whole image. Then
:func:`calibrate_video`:

1. decodes the clip (every frame, or every k-th for long clips, at most
   :data:`MAX_CANDIDATE_FRAMES` frames) and detects the board's corners
   (``CharucoDetector.detectBoard`` + ``matchImagePoints``; or
   ``findChessboardCorners`` + ``cornerSubPix``);
2. drops blurred views: :func:`sharpness` (the smallest, over four directions, of
   the ratio of second- to first-derivative energy on the board, ~ 1 / blur^2)
   must reach :data:`SHARPNESS_KEEP_SHARE` of the clip's sharp views, and the
   board must be still: its corners move <= :data:`STILL_MAX_PX` to the next (or
   previous) frame, also detected (for long clips read every k-th frame, the
   frame after each candidate is read too);
3. keeps a spread of poses and image positions: farthest-point sampling over
   (board centre, apparent size, board normal) up to ``max_views``;
4. calibrates: pinhole k1 k2 p1 p2 k3 with ``cv2.calibrateCameraExtended``
   (its standard deviations), or fisheye k1..k4 with ``cv2.fisheye.calibrate``
   (standard deviations from the Jacobian, the same definition); views whose
   RMS is far above the others are dropped once and the fit repeated.

The result (:class:`CalibrationResult`) holds the campaign's ``intrinsics``
block (docs/campaign-format.md), the image size it holds for, the RMS
reprojection error, each parameter's standard deviation, the share of the image
the board covered and the frames used. Traps found in OpenCV: docs/calibration.md.
"""

from __future__ import annotations

import io
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import CampaignError

log = logging.getLogger(__name__)

__all__ = [
    "BoardSpec",
    "BoardView",
    "CalibrationResult",
    "detect_board",
    "sharpness",
    "select_views",
    "calibrate_views",
    "calibrate_video",
    "intrinsics_yaml_text",
    "write_intrinsics_yaml",
    "write_into_campaign",
    "check_campaign_camera",
    "PINHOLE_PARAMETERS",
    "FISHEYE_PARAMETERS",
]

#: Names of the estimated parameters, in the order of OpenCV's standard deviations.
PINHOLE_PARAMETERS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
FISHEYE_PARAMETERS = ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")

#: Most frames decoded for detection: longer clips are read every k-th frame (a
#: hand-held board moves slowly; 300 candidates are plenty and detection dominates the time).
MAX_CANDIDATE_FRAMES = 300
#: Default cap on the views calibrated (calibration time grows with it; 40 well spread
#: views pin a 9-parameter model far below the corner noise).
DEFAULT_MAX_VIEWS = 40
#: Fewest ChArUco corners a view must show (6 non-collinear corners give a pose with margin).
MIN_CHARUCO_CORNERS = 6
#: A view is kept when its sharpness reaches this share of the clip's reference (its
#: SHARPNESS_REFERENCE_PERCENTILE): sharpness ~ 1 / blur^2, so 0.6 admits blur up to
#: ~1.3x that of the sharpest views (a still board), and rejects the moving board.
SHARPNESS_KEEP_SHARE = 0.6
#: Largest board motion between consecutive frames (px) for a view to count as still.
#: At 30 fps a hand holding a board drifts ~0.1-0.5 px a frame; a moving board, tens.
STILL_MAX_PX = 1.0
#: Percentile of the detected views' sharpness taken as the clip's sharp reference
#: (not the maximum: one lucky frame should not set the bar).
SHARPNESS_REFERENCE_PERCENTILE = 90.0
#: Gaussian pre-smoothing (px) before the sharpness derivatives: keeps sensor noise
#: and compression blocks from passing for sharp edges.
SHARPNESS_PRESMOOTH_PX = 1.0
#: Views with an RMS above this multiple of the median view (and above
#: OUTLIER_VIEW_MIN_PX) are dropped once and the calibration repeated (a misdetected
#: corner, a view blurred along one edge only).
OUTLIER_VIEW_FACTOR = 3.0
OUTLIER_VIEW_MIN_PX = 0.5
#: Fewest views a calibration accepts (fewer cannot separate focal length, distortion and pose).
MIN_VIEWS = 8
#: Coverage below this share of the image is warned about: distortion outside the
#: board's reach is extrapolated.
COVERAGE_WARN_SHARE = 0.5
#: Grid (cells across the longer image side) on which coverage is counted.
COVERAGE_GRID = 64
#: Termination of the calibration's Levenberg-Marquardt (OpenCV's default stops at 30
#: iterations, before the distortion terms settle on wide lenses).
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
#: Sub-pixel refinement of chessboard corners: cornerSubPix's half-window as a share of
#: the smallest square edge seen, and its cap. Measured on the simulated 640x480
#: clips (sharp views, corner RMS vs truth): share 0.25 -> 0.15 / 0.21 px (action /
#: fisheye lens), 0.33 -> 0.12 / 0.16, 0.5 -> 0.10 / 0.14.
SUBPIX_WINDOW_SHARE = 0.5
SUBPIX_WINDOW_MAX_PX = 15
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4)
#: Classic chessboard detection (+ cornerSubPix). Not findChessboardCornersSB: on the same
#: clips it took 0.6 s a frame (20x longer) and put corners of strongly tilted boards
#: with ~12 px squares 0.25-0.3 px off (cornerSubPix: 0.10), which biased the action
#: camera's focal length by +0.25 %.
_CHESSBOARD_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK


# --------------------------------------------------------------------------- boards


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Attributes
    ----------
    kind : str
        "charuco" or "checkerboard".
    cols, rows : int
        ChArUco: squares across and down (``--squares 7x5``). Checkerboard: inner
        corners across and down (``--inner 9x6``, i.e. 10 x 7 squares).
    square_mm : float
        Edge of one square, mm (as printed: measure it).
    marker_mm : float or None
        ChArUco: edge of the ArUco markers, mm.
    dictionary : str or None
        ChArUco: OpenCV's dictionary name, e.g. "DICT_5X5_100".
    """

    kind: str
    cols: int
    rows: int
    square_mm: float
    marker_mm: float | None = None
    dictionary: str | None = None

    def __post_init__(self):
        if self.kind not in ("charuco", "checkerboard"):
            raise ValueError(f"board: kind must be 'charuco' or 'checkerboard', got {self.kind!r}")
        if self.cols < 2 or self.rows < 2:
            raise ValueError(f"board: need at least 2 x 2, got {self.cols}x{self.rows}")
        if not self.square_mm > 0:
            raise ValueError(f"board: square_mm must be > 0, got {self.square_mm}")
        if self.kind == "charuco":
            if self.marker_mm is None or not 0 < self.marker_mm < self.square_mm:
                raise ValueError(f"board: marker_mm must lie between 0 and square_mm, got {self.marker_mm}")
            if self.dictionary is None or not hasattr(cv2.aruco, self.dictionary):
                raise ValueError(f"board: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
            n_markers = (self.cols * self.rows) // 2
            size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
            if size is not None and size < n_markers:
                raise ValueError(f"board: {self.cols}x{self.rows} squares need {n_markers} markers, {self.dictionary} has {size}")

    @property
    def squares(self) -> tuple[int, int]:
        """Squares across and down."""
        return (self.cols, self.rows) if self.kind == "charuco" else (self.cols + 1, self.rows + 1)

    @property
    def size_mm(self) -> tuple[float, float]:
        """Width and height of the squared area, mm."""
        nx, ny = self.squares
        return nx * self.square_mm, ny * self.square_mm

    def describe(self) -> dict:
        """The board as plain values (what `shakecam calibrate` was told)."""
        d = {"board": self.kind, "square_mm": float(self.square_mm)}
        if self.kind == "charuco":
            d.update(squares=f"{self.cols}x{self.rows}", marker_mm=float(self.marker_mm), dictionary=self.dictionary)
        else:
            d.update(inner=f"{self.cols}x{self.rows}")
        return d

    def cv_board(self):
        """OpenCV's ``cv2.aruco.CharucoBoard`` (ChArUco only); lengths in mm."""
        if self.kind != "charuco":
            raise ValueError("cv_board: only a ChArUco board has an OpenCV board object")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), float(self.square_mm), float(self.marker_mm), dictionary)

    def corners_mm(self) -> np.ndarray:
        """Every inner corner on the board plane (N, 3) mm, origin at the squared area's top-left.

        ChArUco: OpenCV's corner ids order; checkerboard: row by row, the order of
        ``findChessboardCorners``.
        """
        if self.kind == "charuco":
            return np.asarray(self.cv_board().getChessboardCorners(), np.float64).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(1, self.cols + 1), np.arange(1, self.rows + 1))
        return np.column_stack([i.ravel() * self.square_mm, j.ravel() * self.square_mm, np.zeros(i.size)])

    def texture(self, px_per_square: int, margin_squares: float = 1.0) -> tuple[np.ndarray, float]:
        """The printed board as a reflectance image (white 1, black 0), with a white margin.

        Square edges fall on pixel edges: board mm (x, y) is at texture pixel
        ``(x + margin_mm) * px_per_mm - 0.5`` (pixel centres at integers).

        Returns
        -------
        (np.ndarray, float)
            (H, W) float32 image and the margin in mm.
        """
        nx, ny = self.squares
        m = int(round(margin_squares * px_per_square))
        if self.kind == "charuco":
            img = self.cv_board().generateImage((nx * px_per_square + 2 * m, ny * px_per_square + 2 * m), marginSize=m, borderBits=1)
        else:
            cells = (np.add.outer(np.arange(ny), np.arange(nx)) % 2 == 1).astype(np.uint8) * 255  # top-left black
            img = np.full((ny * px_per_square + 2 * m, nx * px_per_square + 2 * m), 255, np.uint8)
            img[m : m + ny * px_per_square, m : m + nx * px_per_square] = np.kron(cells, np.ones((px_per_square, px_per_square), np.uint8))
        return (img.astype(np.float32) / 255.0), m * self.square_mm / px_per_square


@dataclass
class BoardView:
    """The board seen in one frame.

    Attributes
    ----------
    frame : int
    object_mm : np.ndarray
        (N, 3) corners on the board plane, mm.
    image_px : np.ndarray
        (N, 2) their image positions, OpenCV pixel convention.
    sharpness : float
        :func:`sharpness` on the board (1 / px^2).
    motion_px : float
        Median image motion of the board's corners to the nearest detected neighbouring
        frame (px per frame; NaN when neither neighbour shows the board). The blur of a
        frame is at most this (the exposure is at most a frame interval).
    """

    frame: int
    object_mm: np.ndarray
    image_px: np.ndarray
    sharpness: float = float("nan")
    motion_px: float = float("nan")


def _board_motion_px(obj_a: np.ndarray, img_a: np.ndarray, obj_b: np.ndarray, img_b: np.ndarray) -> float:
    """Median motion (px) of the corners two detections share (matched on board coordinates).

    A checkerboard may come back in reverse corner order from one frame to the next
    (the board's 180 deg symmetry): the smaller of both readings is taken.
    """
    key_b = {tuple(np.round(o, 3)): i for i, o in enumerate(obj_b)}
    pairs = [(i, key_b[tuple(np.round(o, 3))]) for i, o in enumerate(obj_a) if tuple(np.round(o, 3)) in key_b]
    if len(pairs) < 4:
        return float("nan")
    ia, ib = np.array(pairs).T
    direct = float(np.median(np.linalg.norm(img_a[ia] - img_b[ib], axis=1)))
    if len(obj_a) == len(obj_b) and len(pairs) == len(obj_a):
        flipped = float(np.median(np.linalg.norm(img_a[ia] - img_b[ib][::-1], axis=1)))
        return min(direct, flipped)
    return direct


class _Detector:
    """Board detection with the OpenCV objects built once."""

    def __init__(self, board: BoardSpec):
        self.board = board
        if board.kind == "charuco":
            self._cv_board = board.cv_board()
            self._charuco = cv2.aruco.CharucoDetector(self._cv_board)
        self._all_corners = board.corners_mm()

    def __call__(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        if self.board.kind == "charuco":
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) < MIN_CHARUCO_CORNERS:
                return None
            if self._cv_board.checkCharucoCornersCollinear(ids):
                return None
            obj, img = self._cv_board.matchImagePoints(corners, ids)
            return np.asarray(obj, np.float64).reshape(-1, 3), np.asarray(img, np.float64).reshape(-1, 2)
        size = (self.board.cols, self.board.rows)
        found, corners = cv2.findChessboardCorners(gray, size, flags=_CHESSBOARD_FLAGS)
        if not found:
            return None
        # The window (half-size) follows the smallest square seen: the detector's corners are pixel-level.
        c = corners.reshape(self.board.rows, self.board.cols, 2)
        edge = min(np.linalg.norm(np.diff(c, axis=0), axis=2).min(), np.linalg.norm(np.diff(c, axis=1), axis=2).min())
        win = int(np.clip(SUBPIX_WINDOW_SHARE * edge, 2, SUBPIX_WINDOW_MAX_PX))
        corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), _SUBPIX_CRITERIA)
        return self._all_corners.copy(), np.asarray(corners, np.float64).reshape(-1, 2)


def detect_board(gray: np.ndarray, board: BoardSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """The board's corners in one 8-bit image: ((N, 3) board mm, (N, 2) px), or None if not found."""
    return _Detector(board)(gray)


def sharpness(gray: np.ndarray, image_px: np.ndarray) -> float:
    """How sharp the board is: min over 4 directions of E[I_dd^2] / E[I_d^2] on the board (1/px^2).

    For an edge blurred to a width sigma, the second directional derivative scales
    as 1/sigma^2 and the first as 1/sigma, so the ratio ~ 1/sigma^2 whatever the
    board's size or contrast; the minimum over directions catches motion blur,
    which smears only the edges across the motion.
    """
    pts = np.asarray(image_px, np.float32).reshape(-1, 2)
    x0, y0 = np.floor(pts.min(axis=0)).astype(int) - 4
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int) + 5
    H, W = gray.shape
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return float("nan")
    roi = cv2.GaussianBlur(gray[y0:y1, x0:x1].astype(np.float32), (0, 0), SHARPNESS_PRESMOOTH_PX)
    mask = np.zeros(roi.shape, np.uint8)
    hull = cv2.convexHull((pts - [x0, y0]).astype(np.float32)).astype(np.int32)
    cv2.fillConvexPoly(mask, hull, 1)
    sel = mask.astype(bool)
    if sel.sum() < 64:
        return float("nan")
    d = {}
    for name, (ox, oy) in {"x": (1, 0), "y": (0, 1), "xx": (2, 0), "yy": (0, 2), "xy": (1, 1)}.items():
        d[name] = cv2.Sobel(roi, cv2.CV_32F, ox, oy, ksize=3)[sel].astype(np.float64)
    # Energies along direction (c, s) are quadratic forms in these sums: no per-direction pass.
    # (elementwise sums, not BLAS dot: a threaded ddot on a busy machine took 10 ms a call)
    S = {a + "," + b: float(np.sum(d[a] * d[b])) for a, b in (("x", "x"), ("x", "y"), ("y", "y"), ("xx", "xx"), ("yy", "yy"),
                                                        ("xy", "xy"), ("xx", "yy"), ("xx", "xy"), ("yy", "xy"))}
    ratios = []
    for ang in (0.0, 0.25 * np.pi, 0.5 * np.pi, 0.75 * np.pi):
        c, s_ = np.cos(ang), np.sin(ang)
        e1 = c * c * S["x,x"] + 2 * c * s_ * S["x,y"] + s_ * s_ * S["y,y"]
        a, b, e = c * c, 2 * c * s_, s_ * s_  # second = a gxx + b gxy + e gyy
        e2 = (a * a * S["xx,xx"] + b * b * S["xy,xy"] + e * e * S["yy,yy"]
              + 2 * a * b * S["xx,xy"] + 2 * a * e * S["xx,yy"] + 2 * b * e * S["yy,xy"])
        if e1 <= 0:
            return float("nan")
        ratios.append(e2 / e1)
    return min(ratios)


# --------------------------------------------------------------------------- view selection


def _view_features(view: BoardView, image_size: tuple[int, int]) -> np.ndarray:
    """(u, v, size, n_x, n_y): where the board is, how big, how tilted (all ~ 0..1)."""
    W, H = image_size
    img = view.image_px
    centre = img.mean(axis=0)
    hull = cv2.convexHull(img.astype(np.float32))
    size = math.sqrt(max(cv2.contourArea(hull), 0.0) / (W * H))
    # Tilt from the plane homography with a rough pinhole guess (f ~ the image's long side):
    # enough to tell a frontal board from a tilted one; no calibration is needed for that.
    normal = np.zeros(2)
    if len(img) >= 4:
        Hm, _ = cv2.findHomography(view.object_mm[:, :2], img, 0)
        if Hm is not None:
            f0 = float(max(W, H))
            K0inv = np.array([[1 / f0, 0, -(W - 1) / 2 / f0], [0, 1 / f0, -(H - 1) / 2 / f0], [0, 0, 1]])
            M = K0inv @ Hm
            n = np.cross(M[:, 0], M[:, 1])
            if np.linalg.norm(n) > 0:
                n = n / np.linalg.norm(n)
                normal = n[:2] * np.sign(n[2] if n[2] != 0 else 1.0)
    return np.array([centre[0] / W, centre[1] / H, size, normal[0], normal[1]])


def select_views(views: list[BoardView], image_size: tuple[int, int], max_views: int = DEFAULT_MAX_VIEWS,
                 keep_share: float = SHARPNESS_KEEP_SHARE) -> tuple[list[BoardView], dict]:
    """Drop blurred views, then keep up to ``max_views`` spread over positions, sizes and tilts.

    Returns
    -------
    (list[BoardView], dict)
        The selected views (in frame order) and counts: detected, sharp, selected,
        and the sharpness reference.
    """
    finite = [v for v in views if np.isfinite(v.sharpness)]
    if not finite:
        return [], {"detected": len(views), "sharp": 0, "selected": 0, "sharpness_reference": float("nan")}
    ref = float(np.percentile([v.sharpness for v in finite], SHARPNESS_REFERENCE_PERCENTILE))
    sharp = [v for v in finite if v.sharpness >= keep_share * ref]
    # Stillness: a board that moved > STILL_MAX_PX between frames may be smeared by up to
    # that much, whatever the sharpness says (a partly detected moving board shows its
    # least blurred corners). Views without a detected neighbour count as moving unless
    # too few views would be left.
    still = [v for v in sharp if v.motion_px <= STILL_MAX_PX]
    if len(still) >= MIN_VIEWS or not any(np.isfinite(v.motion_px) for v in sharp):
        sharp = still if still else sharp
    else:
        log.warning("calibration: only %d views of a still board (<= %.1f px between frames); using %d sharp views "
                    "that may be slightly smeared", len(still), STILL_MAX_PX, len(sharp))
    if len(sharp) <= max_views:
        chosen = sharp
    else:
        feats = np.array([_view_features(v, image_size) for v in sharp])
        # Farthest-point sampling from the sharpest view: each next view is the one
        # farthest (in position, size and tilt) from all views already chosen.
        first = int(np.argmax([v.sharpness for v in sharp]))
        idx = [first]
        d = np.linalg.norm(feats - feats[first], axis=1)
        while len(idx) < max_views:
            nxt = int(np.argmax(d))
            idx.append(nxt)
            d = np.minimum(d, np.linalg.norm(feats - feats[nxt], axis=1))
        chosen = [sharp[i] for i in sorted(idx)]
    info = {"detected": len(views), "sharp": len(sharp), "selected": len(chosen), "sharpness_reference": ref}
    return chosen, info


def _coverage(views: list[BoardView], image_size: tuple[int, int]) -> float:
    """Share of the image inside the board's outline in at least one view."""
    W, H = image_size
    scale = COVERAGE_GRID / max(W, H)
    gw, gh = max(1, int(round(W * scale))), max(1, int(round(H * scale)))
    grid = np.zeros((gh, gw), np.uint8)
    for v in views:
        hull = cv2.convexHull((v.image_px * scale).astype(np.float32))
        cv2.fillConvexPoly(grid, np.round(hull).astype(np.int32), 1)
    return float(grid.mean())


# --------------------------------------------------------------------------- calibration


@dataclass(frozen=True)
class CalibrationResult:
    """A camera's calibration.

    Attributes
    ----------
    model : str
        "pinhole" (k1 k2 p1 p2 k3) or "fisheye" (k1 k2 k3 k4).
    image_size : tuple[int, int]
        (width, height) px the intrinsics hold for.
    fx, fy, cx, cy : float
        Intrinsics, px (OpenCV pixel convention).
    distortion : tuple[float, ...]
        5 (pinhole) or 4 (fisheye) coefficients.
    rms_px : float
        RMS reprojection error over every corner of the views used, px.
    std : dict
        Standard deviation of each estimated parameter (names: PINHOLE_PARAMETERS or
        FISHEYE_PARAMETERS), px or dimensionless.
    coverage : float
        Share of the image the board covered in the views used (0..1).
    frames_used : tuple[int, ...]
        Frame indices of the views used.
    per_view_rms_px : tuple[float, ...]
        RMS of each view used, px.
    board : BoardSpec
    counts : dict
        frames_read, detected, sharp, selected, dropped_outliers.
    warnings : tuple[str, ...]
        Conditions worth a look (low coverage, few views), also logged.
    """

    model: str
    image_size: tuple[int, int]
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...]
    rms_px: float
    std: dict
    coverage: float
    frames_used: tuple[int, ...]
    per_view_rms_px: tuple[float, ...]
    board: BoardSpec
    counts: dict = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix, px."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion, np.float64)

    def intrinsics_block(self) -> dict:
        """The campaign's ``cameras.<name>.intrinsics`` block (docs/campaign-format.md)."""
        return {
            "fx": round(float(self.fx), 4),
            "fy": round(float(self.fy), 4),
            "cx": round(float(self.cx), 4),
            "cy": round(float(self.cy), 4),
            "distortion": [float(f"{d:.8g}") for d in self.distortion],
            "distortion_model": self.model,
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
        }

    def quality_block(self) -> dict:
        """RMS, standard deviations, coverage and frames: how far to trust the intrinsics."""
        return {
            "rms_px": round(float(self.rms_px), 4),
            "std": {k: float(f"{v:.3g}") for k, v in self.std.items()},
            "board_coverage": round(float(self.coverage), 3),
            "frames_used": len(self.frames_used),
            "frame_indices": [int(f) for f in self.frames_used],
            "counts": {k: int(v) for k, v in self.counts.items()},
            "board": self.board.describe(),
            "warnings": list(self.warnings),
        }


def _pinhole_fit(obj: list, img: list, image_size) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, list, list, np.ndarray]:
    """cv2.calibrateCameraExtended, single-threaded (its parallel sums are not repeatable)."""
    n_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        rms, K, dist, rvecs, tvecs, std_i, _, per_view = cv2.calibrateCameraExtended(
            [o.astype(np.float32) for o in obj], [i.astype(np.float32) for i in img], tuple(image_size), None, None,
            flags=0, criteria=_CALIB_CRITERIA,
        )
    finally:
        cv2.setNumThreads(n_threads)
    return float(rms), K, dist.ravel()[:5], std_i.ravel()[:9], list(rvecs), list(tvecs), per_view.ravel()


def _fisheye_fit(obj: list, img: list, image_size) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, list, list, np.ndarray]:
    """cv2.fisheye.calibrate, with RMS, per-view RMS and standard deviations computed here."""
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    # cv2.fisheye wants (N, 1, 3) / (N, 1, 2) float64 arrays per view, else it asserts.
    o64 = [o.reshape(-1, 1, 3).astype(np.float64) for o in obj]
    i64 = [i.reshape(-1, 1, 2).astype(np.float64) for i in img]
    n_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        _, K, D, rvecs, tvecs = cv2.fisheye.calibrate(o64, i64, tuple(image_size), None, None, flags=flags,
                                                     criteria=_CALIB_CRITERIA)
    finally:
        cv2.setNumThreads(n_threads)
    D = D.reshape(4, 1)
    # Standard deviations as calibrateCameraExtended defines them: sigma^2 (J^T J)^-1 over
    # intrinsics and every view's pose, sigma^2 = SSE / (2N - P), the poses eliminated by
    # the Schur complement. cv2.fisheye.projectPoints' Jacobian columns: f(2) c(2) k(4) om(3) T(3) alpha.
    A = np.zeros((8, 8))
    sse, n_pts, per_view = 0.0, 0, []
    for o, i, rv, tv in zip(o64, i64, rvecs, tvecs):
        uv, jac = cv2.fisheye.projectPoints(o, rv.reshape(3, 1), tv.reshape(3, 1), K, D)
        r = (uv.reshape(-1, 2) - i.reshape(-1, 2))
        sse += float(np.sum(r * r))
        n_pts += len(r)
        per_view.append(math.sqrt(float(np.sum(r * r)) / len(r)))
        Ji, Je = jac[:, :8], jac[:, 8:14]
        B = Ji.T @ Je
        C = Je.T @ Je
        A += Ji.T @ Ji - B @ np.linalg.solve(C, B.T)
    dof = 2 * n_pts - (8 + 6 * len(o64))
    sigma2 = sse / max(dof, 1)
    try:
        std = np.sqrt(np.clip(np.diag(np.linalg.inv(A)) * sigma2, 0.0, None))
    except np.linalg.LinAlgError:
        std = np.full(8, np.nan)
    rms = math.sqrt(sse / max(n_pts, 1))
    return rms, K, D.ravel(), std, list(rvecs), list(tvecs), np.array(per_view)


def calibrate_views(views: list[BoardView], image_size: tuple[int, int], board: BoardSpec, model: str = "pinhole",
                    counts: dict | None = None) -> CalibrationResult:
    """Calibrate from board views already selected (see :func:`select_views`).

    Raises
    ------
    ValueError
        Fewer than MIN_VIEWS views, an unknown model, or OpenCV failing to converge.
    """
    if model not in ("pinhole", "fisheye"):
        raise ValueError(f"model: expected 'pinhole' or 'fisheye', got {model!r}")
    if len(views) < MIN_VIEWS:
        raise ValueError(f"only {len(views)} usable board views (need >= {MIN_VIEWS}): film the board longer, "
                         f"hold it still now and then, keep it in focus")
    fit = _pinhole_fit if model == "pinhole" else _fisheye_fit
    names = PINHOLE_PARAMETERS if model == "pinhole" else FISHEYE_PARAMETERS
    counts = dict(counts or {})
    use = list(views)
    try:
        rms, K, dist, std, _, _, per_view = fit([v.object_mm for v in use], [v.image_px for v in use], image_size)
        med = float(np.median(per_view))
        bad = (per_view > OUTLIER_VIEW_FACTOR * med) & (per_view > OUTLIER_VIEW_MIN_PX)
        counts["dropped_outliers"] = int(bad.sum())
        if bad.any() and len(use) - bad.sum() >= MIN_VIEWS:
            log.info("calibration: dropping %d of %d views with RMS > %.2f px", int(bad.sum()), len(use),
                     OUTLIER_VIEW_FACTOR * med)
            use = [v for v, b in zip(use, bad) if not b]
            rms, K, dist, std, _, _, per_view = fit([v.object_mm for v in use], [v.image_px for v in use], image_size)
    except cv2.error as exc:
        raise ValueError(f"OpenCV calibration failed ({str(exc).strip().splitlines()[-1]}); "
                         f"the views may be too few or too alike (tilt the board more)") from None
    coverage = _coverage(use, image_size)
    warnings = []
    if coverage < COVERAGE_WARN_SHARE:
        warnings.append(f"the board covered only {100 * coverage:.0f} % of the image: the distortion near the "
                        f"edges and corners is extrapolated (move the board into the corners)")
    for w in warnings:
        log.warning("calibration: %s", w)
    return CalibrationResult(
        model=model,
        image_size=(int(image_size[0]), int(image_size[1])),
        fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
        distortion=tuple(float(d) for d in dist),
        rms_px=float(rms),
        std={n: float(s) for n, s in zip(names, std)},
        coverage=coverage,
        frames_used=tuple(int(v.frame) for v in use),
        per_view_rms_px=tuple(float(e) for e in per_view),
        board=board,
        counts=counts,
        warnings=tuple(warnings),
    )


def calibrate_video(path: str | Path, board: BoardSpec, model: str = "pinhole", max_views: int = DEFAULT_MAX_VIEWS,
                    progress: bool = False) -> CalibrationResult:
    """Calibrate a camera from a clip of ``board`` moved in front of it (module docstring).

    Raises
    ------
    CampaignError
        The video cannot be read, or too few sharp views of the board were found.
    """
    from tqdm import tqdm

    from .video import VideoError, iter_gray_frames, probe_video

    path = Path(path)
    try:
        info = probe_video(path)
    except VideoError as exc:
        raise CampaignError(path, None, str(exc)) from None
    image_size = (info.width, info.height)
    stride = max(1, math.ceil(info.n_frames / MAX_CANDIDATE_FRAMES))
    detect = _Detector(board)
    found: dict[int, tuple] = {}  # frame -> (object mm, image px, sharpness) of candidates and their successors
    n_read = 0
    frames = iter_gray_frames(path)
    for k, gray in tqdm(frames, total=info.n_frames, desc=f"calibrate {path.name}", disable=not progress, mininterval=1.0):
        candidate = k % stride == 0
        successor = stride > 1 and k % stride == 1 and (k - 1) in found  # the next frame tells the motion
        if not (candidate or successor):
            continue
        n_read += 1
        hit = detect(gray)
        if hit is not None:
            found[k] = (hit[0], hit[1], sharpness(gray, hit[1]) if candidate else float("nan"))
    views = []
    for k in sorted(found):
        if k % stride:
            continue
        obj, img, sharp = found[k]
        moves = [_board_motion_px(obj, img, *found[j][:2]) for j in (k - 1, k + 1) if j in found]
        views.append(BoardView(k, obj, img, sharp, min(moves) if moves else float("nan")))
    chosen, counts = select_views(views, image_size, max_views)
    counts = {"frames_read": n_read, **{k: v for k, v in counts.items() if k != "sharpness_reference"}}
    log.info("calibrate %s: %d frames read (every %d), board in %d, %d sharp, %d selected", path.name, n_read, stride,
             counts["detected"], counts["sharp"], counts["selected"])
    try:
        return calibrate_views(chosen, image_size, board, model, counts)
    except ValueError as exc:
        raise CampaignError(path, None, f"{board.kind} board found in {counts['detected']} of {n_read} frames read, "
                                        f"{counts['sharp']} sharp: {exc}") from None


# --------------------------------------------------------------------------- output


def intrinsics_yaml_text(result: CalibrationResult, source: str = "") -> str:
    """intrinsics.yaml: the campaign's intrinsics block, then the calibration's quality figures."""
    import yaml

    head = "# shakecam calibrate" + (f": {source}" if source else "") + "\n"
    head += "# paste `intrinsics` into campaign.yaml under cameras.<camera> (or use --campaign C --camera NAME)\n"
    doc = {"intrinsics": result.intrinsics_block(), "calibration": result.quality_block()}
    return head + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None, width=120)


def write_intrinsics_yaml(result: CalibrationResult, path: str | Path, source: str = "") -> Path:
    """Write :func:`intrinsics_yaml_text` atomically."""
    from .io import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(intrinsics_yaml_text(result, source))
    return path


def check_campaign_camera(campaign: str | Path, camera: str) -> Path:
    """campaign.yaml (of a folder, or the file) if it lists ``camera``; CampaignError otherwise.

    Cheap: lets the command line refuse a wrong --campaign/--camera before calibrating.
    """
    import yaml

    campaign = Path(campaign)
    file = campaign if campaign.suffix in (".yaml", ".yml") else campaign / "campaign.yaml"
    if not file.is_file():
        raise CampaignError(file, None, "campaign.yaml not found")
    try:
        doc = yaml.safe_load(file.read_text())
    except yaml.YAMLError:
        raise CampaignError(file, None, "not valid YAML") from None
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    if not isinstance(cams, dict):
        raise CampaignError(file, "cameras", "required field is missing")
    if camera not in cams or not isinstance(cams[camera], dict):
        raise CampaignError(file, f"cameras.{camera}", f"no such camera (known: {', '.join(map(str, cams))})")
    return file


def write_into_campaign(result: CalibrationResult, campaign: str | Path, camera: str, source: str = "") -> Path:
    """Replace ``cameras.<camera>.intrinsics`` in campaign.yaml, keeping the rest of the file.

    Comments, key order and formatting elsewhere survive (ruamel.yaml's round trip);
    the write is atomic. The camera must already be listed (with its video).
    """
    from ruamel.yaml import YAML
    from ruamel.yaml.comments import CommentedMap, CommentedSeq

    from .io import atomic_path

    file = check_campaign_camera(campaign, camera)
    ry = YAML()  # round trip
    ry.preserve_quotes = True
    ry.width = 120
    try:
        doc = ry.load(file.read_text())
    except Exception as exc:  # ruamel raises many parser error types
        raise CampaignError(file, None, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    if not isinstance(cams, dict):
        raise CampaignError(file, "cameras", "required field is missing")
    if camera not in cams or not isinstance(cams[camera], dict):
        raise CampaignError(file, f"cameras.{camera}", f"no such camera (known: {', '.join(map(str, cams))})")
    block = CommentedMap()
    for k, v in result.intrinsics_block().items():
        if isinstance(v, list):
            seq = CommentedSeq(v)
            seq.fa.set_flow_style()
            block[k] = seq
        else:
            block[k] = v
    cam = cams[camera]
    cam["intrinsics"] = block
    # What the intrinsics are worth, beside them (informational: the loader ignores it; a
    # rerun replaces it).
    quality = CommentedMap()
    quality["source"] = source or "shakecam calibrate"
    quality["rms_px"] = round(float(result.rms_px), 4)
    quality["board_coverage"] = round(float(result.coverage), 3)
    quality["views"] = len(result.frames_used)
    std = CommentedMap((k, float(f"{v:.3g}")) for k, v in result.std.items())
    std.fa.set_flow_style()
    quality["std"] = std
    if "calibration" in cam:
        cam["calibration"] = quality
    else:
        cam.insert(list(cam).index("intrinsics") + 1, "calibration", quality)
    buf = io.StringIO()
    ry.dump(doc, buf)
    with atomic_path(file) as tmp:
        tmp.write_text(buf.getvalue())
    return file
