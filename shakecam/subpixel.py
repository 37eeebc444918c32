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
blurred by 0.9 image px (the optics' and sensor's spread, with margin: see
``TemplateFitSettings.blur_px``), and aligned with the image by an inverse-compositional
Gauss-Newton homography fit (Baker & Matthews 2004; brightness and contrast invariant),
started at the detector's corners or at the tag's previous fit. The refined corners are
the homography's images of the template's corners. ``refine_corners_ecc`` is the same fit
by ``cv2.findTransformECC`` (the pipeline's until issue 25), the reference it is tested
against.

Families without an OpenCV dictionary (tagStandard41h12, tagCircle21h7, ...) have their
border inside the code; they are left as detected.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["ARUCO_DICTIONARIES", "TemplateFitSettings", "code_cells", "fit_tag", "mean_side_px", "projective_centre",
           "refine_corners",
           "refine_corners_ecc", "tag_template", "ECC_REFERENCE"]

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
        Gaussian blur of the template, image px (the optics' and sensor's spread). The
        inverse-compositional fit weighs the residual by the template's gradients, so a
        template sharper than the image locks to the pixel grid: on exact renders of 28 px
        tags 0.5 px gives 0.088 px peak-to-peak, 0.9 px 0.040 (ECC at 0.5: 0.040; ECC,
        which weighs by the image's gradients, hardly depends on it).
    max_iterations : int
        Iterations at most (the Gauss-Newton fit converges in 2-4 from the detector's
        corners, ECC in about 5).
    converged_px : float
        The fit stops when an iteration moves no corner by more than this, px (steps
        shrink ~5x per iteration: what is left is ~0.001 px, 1/40 of the centre's
        pixel locking; 0.002 costs 0.5 iteration more for no change measurable).
    epsilon : float
        ECC (:func:`refine_corners_ecc`) stops when the correlation gains less than this.
    min_correlation : float
        Fits whose correlation with the image is lower are rejected.
    max_corner_shift_px : float
        Fits that move a corner further from the detector's are rejected.
    """

    oversample: float = 3.0
    min_px_per_cell: int = 8
    max_px_per_cell: int = 24
    margin_cells: float = 1.0
    blur_px: float = 0.9
    max_iterations: int = 10
    converged_px: float = 0.005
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
    key = _template_key(family, tag_id, side_px, settings)
    tmpl = _blurred(*key)
    c, margin, cells = key[2], key[3], code_cells(family)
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
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = np.asarray(corners, np.float64).tolist()
    # c0 + s d1 = c1 + t d2, by Cramer's rule (np.linalg.solve costs 10x on a 2 x 2; plain
    # floats another 3x: the same arithmetic)
    d1u, d1v, d2u, d2v, ru, rv = x2 - x0, y2 - y0, x3 - x1, y3 - y1, x1 - x0, y1 - y0
    det = d2u * d1v - d1u * d2v
    if det == 0.0:
        raise np.linalg.LinAlgError("degenerate quad: its diagonals are parallel")
    s = (d2u * rv - ru * d2v) / det
    return np.array([x0 + s * d1u, y0 + s * d1v])


#: consecutive steps with a larger ratio are not extrapolated (no geometric convergence yet)
_MAX_STEP_RATIO = 0.7


@dataclass(frozen=True)
class _Alignment:
    """What the inverse-compositional fit precomputes once per template.

    Attributes
    ----------
    size : int
        The template is (size, size) px.
    corners : np.ndarray
        (4, 2) float32 outer corners of the black border, template px.
    corners_norm : np.ndarray
        (3, 4) the same in normalised coordinates (centre 0, half-size 1), homogeneous.
    project : np.ndarray
        (10, size * size) float32: rows 0-7 the steepest-descent images of the 8
        homography parameters (normalised coordinates) with the span of {1, template}
        projected out (the fit is invariant to brightness and contrast), row 8 the
        template minus its mean, row 9 ones. One product with the warped image gives
        the Gauss-Newton right-hand side, the contrast and the sum.
    hessian_inv : np.ndarray
        (8, 8) float64 inverse of the Gauss-Newton Hessian.
    centred_norm2 : float
        Squared norm of the template minus its mean.
    to_norm, from_norm : np.ndarray
        (3, 3) template px -> normalised coordinates, and back.
    """

    size: int
    corners: np.ndarray
    corners_norm: np.ndarray
    project: np.ndarray
    hessian_inv: np.ndarray
    centred_norm2: float
    to_norm: np.ndarray
    from_norm: np.ndarray


#: Quantum of the template's blur, 0.01 template px: 0.1 template px (~0.03 image px of a
#: 0.9 px blur, no measurable change of the centre) keeps a tag whose side changes by a
#: pixel on 1-2 templates; at 0.01 px the demo's 25 tags needed 91 in 150 frames, each
#: ~5 ms to precompute.
_BLUR_STEP_CENTI = 10

#: Precomputed alignments kept: one per (tag, template size, blur) in use. A tag's blur in
#: template px follows its side in the image (quantised to 0.01 px), so a tag that moves
#: uses a few; 256 hold ~10 variants of 25 tags (0.2-0.8 MB each for 20-35 px tags).
_ALIGNMENT_CACHE_SIZE = 256


@functools.lru_cache(maxsize=_ALIGNMENT_CACHE_SIZE)
def _alignment(family: str, tag_id: int, px_per_cell: int, margin_px: int, sigma_centi: int) -> _Alignment:
    """Template gradients and Hessian, once per template (Baker & Matthews 2004, inverse compositional)."""
    return _alignment_of(_blurred(family, tag_id, px_per_cell, margin_px, sigma_centi), family, px_per_cell, margin_px)


def _alignment_of(tmpl: np.ndarray, family: str, px_per_cell: int, margin_px: int) -> _Alignment:
    """:class:`_Alignment` of a blurred template (the code drawn with ``px_per_cell``, ``margin_px``)."""
    size = tmpl.shape[0]
    cells = code_cells(family)
    lo, hi = margin_px - 0.5, margin_px + cells * px_per_cell - 0.5
    corners = np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float64)
    half = (size - 1) / 2.0
    # normalised coordinates keep the 8 parameters on one scale (a well-conditioned Hessian)
    to_norm = np.array([[1 / half, 0, -1.0], [0, 1 / half, -1.0], [0, 0, 1]])
    corners_norm = np.vstack([((corners - half) / half).T, np.ones((1, 4))])
    t = tmpl.astype(np.float64)
    gy, gx = np.gradient(t)
    gx, gy = gx * half, gy * half  # d/d(normalised coordinate)
    yn, xn = np.mgrid[0:size, 0:size] / half - 1.0
    radial = gx * xn + gy * yn
    # d(warp)/d(p) at the identity, p = the 8 entries of H - I (row-major, H[2, 2] = 1)
    sd = np.stack([gx * xn, gx * yn, gx, gy * xn, gy * yn, gy, -radial * xn, -radial * yn]).reshape(8, -1)
    centred = t.ravel() - t.mean()
    basis = np.stack([np.full(centred.size, 1 / np.sqrt(centred.size)), centred / np.linalg.norm(centred)])
    sd = sd - (sd @ basis.T) @ basis  # project out brightness and contrast
    project = np.ascontiguousarray(np.vstack([sd, centred, np.ones(centred.size)]), np.float32)
    out = _Alignment(size, corners.astype(np.float32), corners_norm, project, np.linalg.inv(sd @ sd.T),
                     float(centred @ centred), to_norm, np.linalg.inv(to_norm))
    for arr in (out.corners, out.corners_norm, out.project, out.hessian_inv, out.to_norm, out.from_norm):
        arr.setflags(write=False)
    return out


#: Quantum of the PSF-mapped template's blur covariance, template px^2: ~1 % of the variance of
#: a 0.8 px blur at 3 template px per image px (a 0.5 % change of its width), so a tag at rest
#: keeps its template from frame to frame.
_PSF_COV_STEP = 0.05
#: The anisotropic kernel spans this many standard deviations of its wider axis each side.
_PSF_KERNEL_SIGMAS = 4.0


def _gaussian_kernel(cov: np.ndarray) -> np.ndarray:
    """Normalised 2-D Gaussian kernel of covariance ``cov`` (2, 2) [[xx, xy], [xy, yy]], px."""
    r = int(math.ceil(_PSF_KERNEL_SIGMAS * math.sqrt(float(np.linalg.eigvalsh(cov).max()))))
    y, x = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    inv = np.linalg.inv(cov)
    k = np.exp(-0.5 * (inv[0, 0] * x * x + 2 * inv[0, 1] * x * y + inv[1, 1] * y * y))
    return (k / k.sum()).astype(np.float32)


@functools.lru_cache(maxsize=_ALIGNMENT_CACHE_SIZE)
def _psf_alignment(family: str, tag_id: int, px_per_cell: int, margin_px: int, cov_q: tuple[int, int, int]) -> _Alignment:
    """The alignment of a template blurred by an anisotropic Gaussian (covariance in template px^2,
    quantised by :data:`_PSF_COV_STEP`): the image's PSF seen through the tag's perspective."""
    cov = np.array([[cov_q[0], cov_q[1]], [cov_q[1], cov_q[2]]], np.float64) * _PSF_COV_STEP
    # drawn with a cell of white beyond the window, so that the blur sees the white around the
    # tag, then cut to the window (a negative margin: a window inside the black border)
    drawn = max(margin_px, 0) + px_per_cell
    tmpl = cv2.filter2D(_code_image(family, tag_id, px_per_cell, drawn), -1, _gaussian_kernel(cov),
                        borderType=cv2.BORDER_REFLECT_101)  # GaussianBlur's border: the white margin goes on
    cut = drawn - margin_px
    tmpl = np.ascontiguousarray(tmpl[cut:tmpl.shape[0] - cut, cut:tmpl.shape[1] - cut])
    tmpl.setflags(write=False)
    return _alignment_of(tmpl, family, px_per_cell, margin_px)


def _template_corners(family: str, px_per_cell: int, margin_px: int) -> np.ndarray:
    """(4, 2) outer corners of the black border in template px (OpenCV convention), TL TR BR BL."""
    lo, hi = margin_px - 0.5, margin_px + code_cells(family) * px_per_cell - 0.5
    return np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float64)


def _psf_in_template(H: np.ndarray, point: np.ndarray, psf_px: float) -> np.ndarray:
    """An isotropic image PSF (std ``psf_px``) as a covariance in template px (2, 2), through the
    local affine of the homography ``H`` (template px -> image px) at the template ``point``."""
    p = np.array([point[0], point[1], 1.0])
    w = float(H[2] @ p)
    x = (H[:2] @ p) / w
    A = (H[:2, :2] - np.outer(x, H[2, :2])) / w  # d(image) / d(template)
    Ai = np.linalg.inv(A)
    return psf_px ** 2 * (Ai @ Ai.T)


def psf_alignment_key(family: str, tag_id: int, corners: np.ndarray, psf_px: float,
                      settings: TemplateFitSettings) -> tuple:
    """Which PSF-mapped template fits a tag at ``corners`` (4, 2) image px (:func:`refine_corners`'s
    ``psf_px``): the isotropic template's size and margin, the PSF's covariance in its px."""
    family, tag_id, c, margin, _ = _template_key(family, tag_id, mean_side_px(corners), settings)
    tc = _template_corners(family, c, margin)
    H = cv2.getPerspectiveTransform(tc.astype(np.float32), np.asarray(corners, np.float32)).astype(np.float64)
    cov = _psf_in_template(H, tc.mean(axis=0), psf_px)
    q = np.rint(cov / _PSF_COV_STEP).astype(int)
    return family, tag_id, c, margin, (int(q[0, 0]), int(q[0, 1]), int(q[1, 1]))


def _inverse_step(dp) -> np.ndarray:
    """inv([[1 + p0, p1, p2], [p3, 1 + p4, p5], [p6, p7, 1]]) (closed form: ~10x np.linalg.inv on 3x3).

    On plain floats (``dp.tolist()``: numpy's scalars cost 5x for the same arithmetic)."""
    p0, p1, p2, p3, p4, p5, p6, p7 = dp.tolist() if isinstance(dp, np.ndarray) else dp
    a, b, c = 1.0 + p0, p1, p2
    d, e, f = p3, 1.0 + p4, p5
    g, h, i = p6, p7, 1.0
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    return np.array([[A, c * h - b * i, b * f - c * e],
                     [B, a * i - c * g, c * d - a * f],
                     [C, b * g - a * h, a * e - b * d]]) / det


def _template_key(family: str, tag_id: int, side_px: float, settings: TemplateFitSettings) -> tuple:
    """(family, id, px per cell, margin px, blur in 0.01 template px): which template fits a tag of this side.

    The image is resampled onto the template's grid by bilinear interpolation, whose
    smoothing depends on the sub-pixel phase: a template finer than the image by
    ``oversample`` averages that out (at 1.6x the centre still locks by 0.09 px
    peak-to-peak, at 3x by 0.035 px; bench/bench_detection_bias.py). The blur is quantised
    (:data:`_BLUR_STEP_CENTI`) so that a tag whose side changes a little keeps its template.
    """
    cells = code_cells(family)
    c = min(max(math.ceil(settings.oversample * side_px / cells), settings.min_px_per_cell), settings.max_px_per_cell)
    margin = int(round(settings.margin_cells * c))
    sigma = settings.blur_px * cells * c / max(side_px, 1.0)
    return family, int(tag_id), int(c), margin, _BLUR_STEP_CENTI * int(round(100 * sigma / _BLUR_STEP_CENTI))


def mean_side_px(corners: np.ndarray) -> float:
    """Mean side length of a quad, px.

    Plain floats (numpy's per-call overhead is most of the cost on 4 points), summed in
    order as ``np.sqrt(...).mean()`` sums: the same bits.

    Parameters
    ----------
    corners : np.ndarray
        (4, 2) px, in order around the quad.
    """
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = np.asarray(corners, np.float64).tolist()
    return (math.sqrt((x1 - x0) * (x1 - x0) + (y1 - y0) * (y1 - y0))
            + math.sqrt((x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1))
            + math.sqrt((x3 - x2) * (x3 - x2) + (y3 - y2) * (y3 - y2))
            + math.sqrt((x0 - x3) * (x0 - x3) + (y0 - y3) * (y0 - y3))) / 4


def _fit_patch(gray: np.ndarray, corners: np.ndarray, side_px: float, family: str, pad_cells: float):
    """(x0, y0, float32 patch) around the quad, or None when it is too small.

    Only the tag's neighbourhood: ECC computes gradients over its whole input image, and
    both fits resample from it.
    """
    pad = side_px / code_cells(family) * pad_cells + 3.0
    h, w = gray.shape
    (ax, ay), (bx, by), (cx, cy), (dx, dy) = corners.tolist()
    x0 = max(math.floor(min(ax, bx, cx, dx) - pad), 0)
    y0 = max(math.floor(min(ay, by, cy, dy) - pad), 0)
    x1 = min(math.ceil(max(ax, bx, cx, dx) + pad) + 1, w)
    y1 = min(math.ceil(max(ay, by, cy, dy) + pad) + 1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return x0, y0, gray[y0:y1, x0:x1].astype(np.float32)


def refine_corners(gray: np.ndarray, corners: np.ndarray, family: str, tag_id: int,
                   settings: TemplateFitSettings | None = None, start: np.ndarray | None = None,
                   psf_px: float | None = None) -> np.ndarray | None:
    """The tag's corners from a homography fit of its ideal image, or None where it fails.

    An inverse-compositional Gauss-Newton alignment (Baker & Matthews 2004) of the
    template to the image, invariant to brightness and contrast: the template's
    steepest-descent images and Hessian are computed once per template
    (:func:`_alignment`), so an iteration is one bilinear warp of the image patch onto
    the template grid and one 8 x N product. It maximises the same fit as
    :func:`refine_corners_ecc` (OpenCV's ECC, forward additive, which recomputes image
    gradients and the Hessian at every iteration) and agrees with it within ~0.003 px
    (tests/test_subpixel.py).

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 image the tag was detected in.
    corners : np.ndarray
        (4, 2) the detector's corners [TL, TR, BR, BL], px, OpenCV convention.
    family, tag_id : str, int
        Tag family (a key of :data:`ARUCO_DICTIONARIES`) and id.
    settings : TemplateFitSettings, optional
    start : np.ndarray, optional
        (4, 2) corners to start the fit from instead of the detector's (e.g. the tag's
        refined corners in the previous frame, moved by the detector's motion since):
        a closer start needs fewer iterations. The corner shift bound is then taken from
        ``start``: a previous fit is a better reference than a detector corner that blur
        or a coarse scan put 1.5-2 px off (a wrong place fails the correlation test).
    psf_px : float, optional
        The image's blur as an isotropic Gaussian std, image px: the template is then blurred
        by it as the tag's perspective maps it (anisotropic in the tag's frame: a tag seen
        obliquely is blurred more across its foreshortened axis, in cells), instead of by
        ``settings.blur_px`` scaled by the tag's mean side (:func:`fit_tag`).

    Returns
    -------
    np.ndarray or None
        (4, 2) float64 refined corners; None when the family has no template, the fit
        does not converge, its correlation is below ``min_correlation`` or a corner
        moves more than ``max_corner_shift_px`` from where it started (the detector's
        corners are then kept).
    """
    fit = fit_tag(gray, corners, family, tag_id, settings, start, psf_px)
    return None if fit is None else fit[0]


def fit_tag(gray: np.ndarray, corners: np.ndarray, family: str, tag_id: int,
            settings: TemplateFitSettings | None = None, start: np.ndarray | None = None,
            psf_px: float | None = None) -> tuple[np.ndarray, float] | None:
    """:func:`refine_corners` with the fit's correlation: ((4, 2) corners, correlation) or None.

    The correlation of the image with the template is what tells a template blur that
    matches the image from one that does not (``shakecam.survey`` picks each camera's
    ``psf_px`` by it).
    """
    if family not in ARUCO_DICTIONARIES:
        return None
    s = settings or TemplateFitSettings()
    corners = np.asarray(corners, np.float64)
    side = mean_side_px(corners)
    if psf_px is None:
        al = _alignment(*_template_key(family, tag_id, side, s))
    else:
        al = _psf_alignment(*psf_alignment_key(family, tag_id, corners if start is None else start, psf_px, s))
    found = _fit_patch(gray, corners, side, family, s.margin_cells + 1.0)
    if found is None:
        return None
    x0, y0, patch = found
    begin = corners if start is None else np.asarray(start, np.float64)
    # Hn: normalised template coordinates -> patch px
    Hn = cv2.getPerspectiveTransform(al.corners, (begin - (x0, y0)).astype(np.float32)) @ al.from_norm
    q = Hn @ al.corners_norm
    cur = q[:2] / q[2]
    warped = np.empty((al.size, al.size), np.float32)
    flat = warped.reshape(-1)
    n_px = flat.size
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    # locals: attribute look-ups are a measurable share of an iteration's Python
    project, hessian_inv, corners_norm, to_norm, shape = al.project, al.hessian_inv, al.corners_norm, al.to_norm, \
        (al.size, al.size)
    centred_norm2, converged_px, diverged_px = al.centred_norm2, s.converged_px, 4 * s.max_corner_shift_px
    rho, converged, prev_dp = -1.0, False, None
    for _ in range(s.max_iterations):
        # the image on the template's grid: the same bilinear resampling as ECC's
        cv2.warpPerspective(patch, Hn @ to_norm, shape, dst=warped, flags=flags, borderMode=cv2.BORDER_REPLICATE)
        proj = project @ flat
        dot = float(proj[8])
        if dot <= 0.0:
            return None  # no tag-like contrast under the template
        dp = hessian_inv @ proj[:8].astype(np.float64) * (centred_norm2 / dot)  # / contrast gain
        ratio = None
        if prev_dp is not None:
            # The template's gradients differ from the image's (its blur is the larger),
            # so the steps overshoot and shrink geometrically (ratio ~ -0.2 on sharp
            # renders) instead of quadratically: Aitken's sum of the rest of the series
            # (steps along the previous one, |ratio| < 0.7) saves ~1 of 4 iterations.
            ratio = float(dp @ prev_dp) / float(prev_dp @ prev_dp)
            if abs(ratio) < _MAX_STEP_RATIO:
                dp = dp / (1.0 - ratio)
            else:
                ratio = None
        prev_dp = dp
        Hn = Hn @ _inverse_step(dp)  # inverse compositional: W <- W o W(dp)^-1
        q = Hn @ corners_norm
        nxt = q[:2] / q[2]
        step = (nxt - cur).ravel().tolist()
        moved = max(map(abs, step))  # = np.abs(nxt - cur).max() where finite, at a third of the cost
        cur = nxt
        # a NaN or inf anywhere makes the sum so (Python's max would skip a NaN after the first)
        if not math.isfinite(sum(step)) or moved > diverged_px:
            return None  # diverging
        # converged: this step was small, or it summed a geometric tail whose next term
        # (|ratio| x this step, the error of that sum at most) is
        if moved < converged_px or (ratio is not None and abs(ratio) * moved < converged_px):
            converged = True
            break
    if converged:  # correlation of the last warped image (within converged_px of the result)
        total = float(proj[9])
        spread2 = float(flat @ flat) - total * total / n_px
        rho = dot / np.sqrt(centred_norm2 * spread2) if spread2 > 0.0 else -1.0
    if not converged or rho < s.min_correlation:
        return None
    refined = cur.T + (x0, y0)
    if any(math.sqrt(du * du + dv * dv) > s.max_corner_shift_px for du, dv in (refined - begin).tolist()):
        return None  # a corner moved further (np.linalg.norm's arithmetic, without its overhead)
    return refined, float(rho)


#: The template fit before issue 25: ECC with a template blurred by 0.5 px (the reference
#: :func:`refine_corners` is measured against).
ECC_REFERENCE = TemplateFitSettings(blur_px=0.5)


def refine_corners_ecc(gray: np.ndarray, corners: np.ndarray, family: str, tag_id: int,
                       settings: TemplateFitSettings | None = None) -> np.ndarray | None:
    """The fit by ``cv2.findTransformECC`` (forward additive): the reference for :func:`refine_corners`.

    The pipeline's fit until issue 25, 2-4x slower than :func:`refine_corners` (image
    gradients, Jacobian and Hessian recomputed every iteration); kept for the tests and
    ``bench/bench_detection_bias.py``, which compare the two. Same parameters (default
    :data:`ECC_REFERENCE`), same failure rules, no ``start``.
    """
    if family not in ARUCO_DICTIONARIES:
        return None
    s = settings or ECC_REFERENCE
    corners = np.asarray(corners, np.float64)
    side = mean_side_px(corners)
    tmpl, tc = tag_template(family, tag_id, side, s)
    found = _fit_patch(gray, corners, side, family, s.margin_cells + 1.0)
    if found is None:
        return None
    x0, y0, patch = found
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
