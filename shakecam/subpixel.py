"""Sub-pixel refinement of detected tags: a homography fit of the tag's ideal image.

Why: libapriltag's corners come from straight lines fitted to edge pixels. Their error
depends on where the tag's edges fall within a pixel ("pixel locking", 0.11-0.13 px
peak-to-peak in the centre on an exact render; ``bench/bench_detection_bias.py``). A tag
standing still keeps the error of its one sub-pixel position while a moving tag averages
over many, so every displacement measured against a rest position carries a step of up
to ~0.1 px when motion starts (the demo's 0.1 mm depth offset, docs/measurement.md).
Neither ``quad_decimate`` 1 nor ``cv2.cornerSubPix`` removes it.

A template fit uses every pixel of the tag, not only its edges: the family's code
(OpenCV's aruco dictionaries hold the same AprilTag codes) is drawn with a white margin,
blurred by half an image pixel (the optics' and sensor's spread), and warped onto the
image by the homography that maximises the enhanced correlation coefficient
(``cv2.findTransformECC``, brightness and contrast invariant), started at the detector's
corners. The refined corners are the homography's images of the template's corners.

Families without an OpenCV dictionary (tagStandard41h12, tagCircle21h7, ...) have their
border inside the code; they are left as detected.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ARUCO_DICTIONARIES", "TemplateFitSettings", "code_cells", "projective_centre", "refine_corners",
           "tag_template"]

#: pupil-apriltags family name -> OpenCV aruco dictionary with the same codes.
ARUCO_DICTIONARIES = {
    "tag25h9": cv2.aruco.DICT_APRILTAG_25h9,
    "tag36h11": cv2.aruco.DICT_APRILTAG_36h11,
    "tag36h10": cv2.aruco.DICT_APRILTAG_36h10,
    "tag16h5": cv2.aruco.DICT_APRILTAG_16h5,
}


@dataclass(frozen=True)
class TemplateFitSettings:
    """Settings of :func:`refine_corners` (set from :class:`shakecam.detect.DetectorConfig`).

    Attributes
    ----------
    oversample : float
        Template pixels per image pixel.
    min_px_per_cell, max_px_per_cell : int
        Bounds of the template's pixels per code cell (the upper one bounds the cost on
        large tags: about 5 ms per 35 px tag, 20 ms per 70 px tag, one core).
    margin_cells : float
        White margin drawn around the tag's black border, cells (printed tags have at
        least one cell of quiet zone).
    blur_px : float
        Gaussian blur of the template, image px (the optics' and sensor's spread).
    max_iterations : int
        ECC iterations (it converges in about 5 from the detector's corners).
    epsilon : float
        ECC stops when the correlation gains less than this.
    min_correlation : float
        Fits whose correlation with the image is lower are rejected.
    max_corner_shift_px : float
        Fits that move a corner further from the detector's are rejected.
    """

    oversample: float = 3.0
    min_px_per_cell: int = 8
    max_px_per_cell: int = 24
    margin_cells: float = 1.0
    blur_px: float = 0.5
    max_iterations: int = 10
    epsilon: float = 1e-4
    min_correlation: float = 0.8
    max_corner_shift_px: float = 1.5


@functools.lru_cache(maxsize=None)
def code_cells(family: str) -> int:
    """Cells across the tag's black border: the code's bits plus the border on each side."""
    return cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[family]).markerSize + 2


@functools.lru_cache(maxsize=256)
def _code_image(family: str, tag_id: int, px_per_cell: int, margin_px: int) -> np.ndarray:
    """The tag's code with its white margin, float32 0-255 (cached: the same for every frame)."""
    d = cv2.aruco.getPredefinedDictionary(ARUCO_DICTIONARIES[family])
    marker = cv2.aruco.generateImageMarker(d, int(tag_id), code_cells(family) * px_per_cell, borderBits=1)
    img = cv2.copyMakeBorder(marker, margin_px, margin_px, margin_px, margin_px, cv2.BORDER_CONSTANT, value=255)
    img = img.astype(np.float32)
    img.setflags(write=False)
    return img


@functools.lru_cache(maxsize=1024)
def _blurred(family: str, tag_id: int, px_per_cell: int, margin_px: int, sigma_centi: int) -> np.ndarray:
    img = _code_image(family, tag_id, px_per_cell, margin_px)
    out = cv2.GaussianBlur(img, (0, 0), sigma_centi / 100.0) if sigma_centi > 0 else img.copy()
    out.setflags(write=False)
    return out


def tag_template(family: str, tag_id: int, side_px: float, settings: TemplateFitSettings) -> tuple[np.ndarray, np.ndarray]:
    """The tag's ideal image and its outer corners in template pixels.

    Parameters
    ----------
    family, tag_id : str, int
    side_px : float
        The tag's side in the image, px (sets the blur in template pixels).
    settings : TemplateFitSettings

    Returns
    -------
    template : np.ndarray
        (S, S) float32, read-only; ``oversample`` template pixels per image pixel (within
        ``min_px_per_cell``-``max_px_per_cell`` per code cell).
    corners : np.ndarray
        (4, 2) float32 [TL, TR, BR, BL] of the black border's outside, OpenCV pixel
        convention.
    """
    cells = code_cells(family)
    # The image is resampled onto the template's grid by bilinear interpolation, whose
    # smoothing depends on the sub-pixel phase: a template finer than the image by
    # ``oversample`` averages that out (at 1.6x the centre still locks by 0.09 px
    # peak-to-peak, at 3x by 0.035 px; bench/bench_detection_bias.py).
    c = int(np.clip(np.ceil(settings.oversample * side_px / cells), settings.min_px_per_cell,
                    settings.max_px_per_cell))
    margin = int(round(settings.margin_cells * c))
    # sigma in template px, quantised to 0.01 px so that the cache stays small
    sigma = settings.blur_px * cells * c / max(side_px, 1.0)
    tmpl = _blurred(family, int(tag_id), c, margin, int(round(100 * sigma)))
    lo, hi = margin - 0.5, margin + cells * c - 0.5
    corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float32)
    return tmpl, corners


def projective_centre(corners: np.ndarray) -> np.ndarray:
    """Where the quad's diagonals cross: the image of the tag's centre under any homography.

    The mean of the corners differs from it by the perspective (up to ~0.1 px on the
    demo's 35 px tags), and that difference changes as the tag moves.

    Parameters
    ----------
    corners : np.ndarray
        (4, 2) [TL, TR, BR, BL] px.

    Returns
    -------
    np.ndarray
        (2,) px.
    """
    c = np.asarray(corners, np.float64)
    d1, d2 = c[2] - c[0], c[3] - c[1]
    # c0 + s d1 = c1 + t d2
    s, _ = np.linalg.solve(np.column_stack([d1, -d2]), c[1] - c[0])
    return c[0] + s * d1


def refine_corners(gray: np.ndarray, corners: np.ndarray, family: str, tag_id: int,
                       settings: TemplateFitSettings | None = None) -> np.ndarray | None:
    """The tag's corners from a homography fit of its ideal image, or None where it fails.

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 image the tag was detected in.
    corners : np.ndarray
        (4, 2) the detector's corners [TL, TR, BR, BL], px, OpenCV convention.
    family, tag_id : str, int
        Tag family (a key of :data:`ARUCO_DICTIONARIES`) and id.
    settings : TemplateFitSettings, optional

    Returns
    -------
    np.ndarray or None
        (4, 2) float64 refined corners; None when the family has no template, the fit
        does not converge, its correlation is below ``min_correlation`` or a corner
        moves more than ``max_corner_shift_px`` (the detector's corners are then kept).
    """
    if family not in ARUCO_DICTIONARIES:
        return None
    s = settings or TemplateFitSettings()
    corners = np.asarray(corners, np.float64)
    side = float(np.mean(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1)))
    tmpl, tc = tag_template(family, tag_id, side, s)
    # only the tag's neighbourhood: ECC computes gradients over its whole input image
    cells = code_cells(family)
    pad = side / cells * (s.margin_cells + 1.0) + 3.0
    h, w = gray.shape
    x0 = max(int(np.floor(corners[:, 0].min() - pad)), 0)
    y0 = max(int(np.floor(corners[:, 1].min() - pad)), 0)
    x1 = min(int(np.ceil(corners[:, 0].max() + pad)) + 1, w)
    y1 = min(int(np.ceil(corners[:, 1].max() + pad)) + 1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    patch = gray[y0:y1, x0:x1].astype(np.float32)
    local = (corners - [x0, y0]).astype(np.float32)
    H0 = cv2.getPerspectiveTransform(tc, local)
    try:
        # gaussFiltSize 1: the template carries the blur; the image is not smoothed again
        rho, H = cv2.findTransformECC(tmpl, patch, H0.astype(np.float32), cv2.MOTION_HOMOGRAPHY,
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, s.max_iterations,
                                       s.epsilon), None, 1)
    except cv2.error:  # "The algorithm stopped before its convergence" or a singular warp
        return None
    if not np.isfinite(rho) or rho < s.min_correlation or not np.all(np.isfinite(H)):
        return None
    p = cv2.perspectiveTransform(tc.reshape(-1, 1, 2).astype(np.float64), H.astype(np.float64)).reshape(4, 2)
    refined = p + [x0, y0]
    if np.max(np.linalg.norm(refined - corners, axis=1)) > s.max_corner_shift_px:
        return None
    return refined
