"""AprilTag detection with pupil-apriltags: full-frame scans plus tracking crops.

Conventions of everything this module returns (see docs/detection.md):

- Pixels in OpenCV's convention, the centre of the top-left pixel is (0, 0).
  pupil-apriltags reports +0.5 px from it; 0.5 is subtracted here.
- Corners in OpenCV aruco order [TL, TR, BR, BL] of the upright tag; pupil's order
  is [TR, TL, BL, BR] (``pupil[k] = aruco[(1 - k) % 4]``).
- With ``DetectorConfig.subpixel == "template"`` (the default) the corners are those of
  a homography fit of the tag's ideal image (:mod:`shakecam.subpixel`), which removes the
  detector's pixel-locking bias, and the tag centre is that homography's image of the
  tag's centre (where the diagonals cross; the mean of the corners is off it by the
  perspective, up to 0.1 px on the demo). Where the fit fails, or with
  ``subpixel == "none"``, the centre is the mean of the detector's 4 corners (not
  pupil's ``center``, the diagonal crossing of corners that are noisy under motion blur).

Detectors are created once per (family, parameters) and per process, and are never
freed: pupil-apriltags' ``Detector.__del__`` frees the tag family before the
detector and corrupts the heap ("malloc(): mismatching next->prev_size", segfaults
at interpreter exit).
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
import queue
import statistics
import threading
from collections import deque
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from pupil_apriltags import Detector
from pupil_apriltags.bindings import _ApriltagDetection, _ImageU8, _ZArray
from tqdm.auto import tqdm

from shakecam.blas import one_blas_thread, one_opencv_thread
from shakecam.errors import VideoError
from shakecam.params import DetectParams
from shakecam.subpixel import (ARUCO_DICTIONARIES, TemplateFitSettings, mean_side_px, projective_centre,
                               fit_tag, refine_corners)
from shakecam.video import iter_gray_frames, probe_video

log = logging.getLogger(__name__)

#: Families the bundled libapriltag knows.
KNOWN_FAMILIES = (
    "tag16h5", "tag25h9", "tag36h11", "tagCircle21h7", "tagCircle49h12",
    "tagCustom48h12", "tagStandard41h12", "tagStandard52h13",
)

#: pupil corner k -> aruco corner index: aruco[j] = pupil[_PUPIL_TO_ARUCO[j]]
_PUPIL_TO_ARUCO = np.array([1, 0, 3, 2])

DETECTION_COLUMNS = ["frame", "tag_id", "u", "v", "corners", "decision_margin", "hamming", "source"]


#: Row alignment of libapriltag's ``image_u8_create`` (its DEFAULT_ALIGNMENT_U8), the stride of the
#: image pupil-apriltags' own ``detect`` copies every input into: the persistent buffer below uses
#: the same stride, so libapriltag sees the same image layout and finds the same detections.
_IMAGE_U8_ALIGNMENT = 96


@functools.lru_cache(maxsize=None)
def _detection_pointers(n: int):
    """The ctypes type of libapriltag's array of n detection pointers (a zarray's data)."""
    return ctypes.POINTER(_ApriltagDetection) * n


class _PersistentDetector(Detector):
    """A pupil-apriltags Detector that is never freed, with a leaner detection call.

    The upstream ``__del__`` destroys the tag family before the detector, which
    corrupts the heap (pupil-apriltags issues #34, #39, #52). Detectors here live in
    a module-level cache for the life of the process; the OS reclaims the memory.

    :meth:`detect_raw` is pupil's ``detect`` without its per-call costs (a ``calloc``'d
    ``image_u8`` per call, three ctypes array types built per detection, the homography
    and centre copied): the image goes into one buffer kept per detector (detectors are
    per thread: :func:`get_detector`), and only what :func:`detect_frame` reads is returned.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._buffer = np.zeros(0, np.uint8)
        self._image = _ImageU8(0, 0, 0, None)  # describes the buffer; its size fields set per call
        self._detect_c = self.libc.apriltag_detector_detect
        self._detect_c.restype = ctypes.POINTER(_ZArray)
        self._destroy_c = self.libc.apriltag_detections_destroy
        self._destroy_c.restype = None

    def __del__(self):  # noqa: D401 - deliberately does not free the C objects
        pass

    def detect_raw(self, img: np.ndarray) -> list[tuple[int, int, float, np.ndarray]]:
        """(tag id, hamming, decision margin, (4, 2) corners in pupil's order and pixel convention) per detection.

        The same detections as ``detect(img)`` (same image layout, same C call), in the
        same order. ``img`` is (H, W) uint8, any row stride (a crop is a view of the frame).
        """
        h, w = img.shape
        stride = -(-w // _IMAGE_U8_ALIGNMENT) * _IMAGE_U8_ALIGNMENT
        if self._buffer.size < h * stride:
            self._buffer = np.zeros(h * stride, np.uint8)
            self._image.buf = self._buffer.ctypes.data_as(ctypes.POINTER(ctypes.c_uint8))
        self._buffer[: h * stride].reshape(h, stride)[:, :w] = img
        image = self._image
        image.width, image.height, image.stride = w, h, stride
        found = self._detect_c(self.tag_detector_ptr, ctypes.byref(image))
        try:
            n = found.contents.size
            if not n:
                return []
            dets = _detection_pointers(n).from_address(found.contents.data)
            return [(d.id, d.hamming, d.decision_margin, np.array(d.p, np.float64))
                    for d in (p.contents for p in dets)]
        finally:
            self._destroy_c(found)


class _DetectorSettings(ctypes.Structure):
    """The head of libapriltag 3's ``apriltag_detector_t`` up to its quad-threshold parameters
    (``qtp``), which the binding's own struct stops short of. Layout checked against the
    defaults libapriltag writes (tests/test_detect.py)."""

    _fields_ = [
        ("nthreads", ctypes.c_int),
        ("quad_decimate", ctypes.c_float),
        ("quad_sigma", ctypes.c_float),
        ("refine_edges", ctypes.c_int),
        ("decode_sharpening", ctypes.c_double),
        ("debug", ctypes.c_int),
        ("min_cluster_pixels", ctypes.c_int),
        ("max_nmaxima", ctypes.c_int),
        ("critical_rad", ctypes.c_float),
        ("cos_critical_rad", ctypes.c_float),
        ("max_line_fit_mse", ctypes.c_float),
        ("min_white_black_diff", ctypes.c_int),
        ("deglitch", ctypes.c_int),
    ]


def detector_settings(det: Detector) -> _DetectorSettings:
    """The detector's C settings, writable (``decode_sharpening``, ``min_white_black_diff``, ...)."""
    return ctypes.cast(det.tag_detector_ptr, ctypes.POINTER(_DetectorSettings)).contents


#: libapriltag's own ``min_white_black_diff`` (apriltag_detector_create)
LIBAPRILTAG_MIN_WHITE_BLACK_DIFF = 5

_DETECTORS: dict[tuple, Detector] = {}
_DETECTORS_LOCK = threading.Lock()


def get_detector(family: str = "tag25h9", quad_decimate: float = 2.0, quad_sigma: float = 0.0,
                 refine_edges: bool = True, decode_sharpening: float = 0.25,
                 nthreads: int = 1, min_white_black_diff: int = LIBAPRILTAG_MIN_WHITE_BLACK_DIFF) -> Detector:
    """This thread's Detector for these parameters (created on first use, never freed).

    Parameters
    ----------
    family : str
        AprilTag family, one of :data:`KNOWN_FAMILIES`.
    quad_decimate : float
        Decimation of the image for quad finding (edges are refined at full
        resolution when ``refine_edges``).
    quad_sigma : float
        Gaussian blur (px) of the segmentation image.
    refine_edges : bool
        Snap quad edges to strong gradients of the full-resolution image.
    decode_sharpening : float
        Sharpening of the sampled tag bits. The binding writes
        ``int(decode_sharpening)`` into the C struct, so its default 0.25 acts as 0;
        the value given here is written into the struct directly, unrounded.
    nthreads : int
        libapriltag worker threads.
    min_white_black_diff : int
        Image regions (3 x 3 tiles of 4 quad-image px) whose brightest and darkest pixels
        differ by less are not segmented (libapriltag's default 5); written into the C struct.

    Returns
    -------
    pupil_apriltags.Detector
    """
    if family not in KNOWN_FAMILIES:
        raise ValueError(f"unknown AprilTag family {family!r}; known: {', '.join(KNOWN_FAMILIES)}")
    # A Detector is not thread-safe (two camera tasks sharing one in a thread pool crashed
    # the process): one per thread, still never freed.
    key = (threading.get_ident(), family, float(quad_decimate), float(quad_sigma), bool(refine_edges),
           float(decode_sharpening), int(nthreads), int(min_white_black_diff))
    with _DETECTORS_LOCK:
        det = _DETECTORS.get(key)
    if det is None:
        det = _PersistentDetector(families=family, nthreads=int(nthreads),
                                  quad_decimate=float(quad_decimate), quad_sigma=float(quad_sigma),
                                  refine_edges=int(bool(refine_edges)), decode_sharpening=0.0)
        settings = detector_settings(det)
        settings.decode_sharpening = float(decode_sharpening)  # bypass the binding's int() truncation
        settings.min_white_black_diff = int(min_white_black_diff)
        with _DETECTORS_LOCK:
            _DETECTORS[key] = det
        log.debug("created pupil-apriltags Detector %s", key)
    return det


@dataclass
class DetectorConfig:
    """Parameters of detection and of the tracking strategy of :func:`detect_video`.

    The pipeline's detector is :meth:`from_params`: the campaign's family and params.yaml
    ``detect`` (:class:`shakecam.params.DetectParams`, the one home of the defaults of
    ``min_decision_margin`` and ``subpixel``); every other field is an internal setting at its default,
    varied only by tests and benches (``strategy="full"`` is the baseline of
    bench/bench_detect.py). Figures: docs/detection.md.

    Attributes
    ----------
    family : str
        AprilTag family.
    quad_decimate_full : float
        ``quad_decimate`` for full-frame scans (2.0: 4x faster than 1.0, same
        detections on sharp tags, more tolerant of motion blur; lowered per video to
        1.5 or 1.0 where 2.0 loses small tags: :func:`choose_full_frame_decimate`).
    quad_decimate_crop : float
        ``quad_decimate`` for crops around predicted positions (2.0: as the full scans,
        a crop with an even origin samples the full frame's grid).
    crop_retry_decimate : float or None
        When a tag predicted inside a crop is not found there, its own crop is
        scanned again with this ``quad_decimate`` (None: no retry; 1.0: the small tags
        decimation 2 loses, in the missing tag's own crop only: ~8 ms per 100k px at 1.0).
    quad_sigma : float
        Segmentation blur, px.
    refine_edges : bool
        Edge refinement at full resolution.
    decode_sharpening : float
        Bit sharpening, written unrounded into the C struct.
    nthreads : int
        libapriltag threads (no speed-up measured on 2 cores).
    min_decision_margin : float
        Reject detections with a smaller decision margin (sharp real tags ~100-200,
        background false positives 3-6); params.yaml ``detect.min_decision_margin``.
    max_hamming : int
        Reject detections with more corrected bits (1: the background's false positives
        decode with 2).
    min_side_px : float
        Reject quads with a side shorter than this, px.
    max_side_ratio : float
        Reject quads whose longest/shortest side exceeds this.
    size_tolerance : float
        Reject a detection whose mean side differs from its track's by more than
        this fraction.
    strategy : str
        "track": full frames where needed, crops elsewhere; "full": a full-frame
        scan of every frame (the baseline).
    full_frame_every : int
        Periodic full-frame scan interval, frames: finds tags that appear (30: half a
        second at 60 fps for a tag entering the view, at one full scan's cost per 30 frames).
        Skipped while every expected tag was found in the previous frame: it would have no
        tag to find (the id filter drops every other), and it was 20 % of the demo's
        detection time.
    coast_frames : int
        A tag missed for up to this many frames is searched around its
        extrapolated position; after that its prediction counts as unreliable.
    min_full_gap_frames : int
        Full scans triggered by lost tags are at least this many frames apart.
    lost_full_scans : int
        A lost tag triggers at most this many full scans (then it is searched in
        crops over the range of positions it has been seen at, and by the
        periodic scans).
    search_scans : int
        While expected tags have never been seen, every frame gets a full scan
        until this many in a row found no new tag (then only the periodic ones).
    lost_grow_max : float
        A lost tag's search box is its seen range grown by its fastest observed
        speed times the gap, at most this many tag half-extents.
    history_len : int
        Detections kept per track for extrapolation (3 = constant acceleration).
    crop_half_px : float
        Minimum half-size of a crop, px.
    crop_scale : float
        Crop half-size in units of the tag's half-extent (room for the quiet zone
        and for size changes).
    crop_pad_px : float
        Added to every crop half-size, px.
    max_crop_area_frac : float
        When the crops cover more than this fraction of the frame, scan the full
        frame instead.
    subpixel : str
        "template": refine the corners of the detection kept per tag and frame (of every
        accepted detection in :func:`detect_frame`) by a homography fit of the tag's ideal
        image (:func:`shakecam.subpixel.refine_corners`; families without
        an OpenCV dictionary stay as detected); "none": the detector's corners;
        params.yaml ``detect.subpixel``.
    template_min_correlation : float
        Template fits with a lower correlation keep the detector's corners.
    template_max_shift_px : float
        Template fits that move a corner further keep the detector's corners.
    """

    family: str = "tag25h9"
    quad_decimate_full: float = 2.0
    quad_decimate_crop: float = 2.0
    crop_retry_decimate: float | None = 1.0
    quad_sigma: float = 0.0
    refine_edges: bool = True
    decode_sharpening: float = 0.25
    nthreads: int = 1
    min_decision_margin: float = DetectParams.min_decision_margin
    max_hamming: int = 1
    min_side_px: float = 8.0
    max_side_ratio: float = 3.0
    size_tolerance: float = 0.35
    strategy: str = "track"
    full_frame_every: int = 30
    coast_frames: int = 3
    min_full_gap_frames: int = 6
    lost_full_scans: int = 3
    lost_grow_max: float = 6.0
    search_scans: int = 4
    history_len: int = 3
    crop_half_px: float = 24.0
    crop_scale: float = 1.7
    crop_pad_px: float = 6.0
    max_crop_area_frac: float = 0.5
    subpixel: str = DetectParams.subpixel
    template_min_correlation: float = 0.8
    template_max_shift_px: float = 1.5

    def __post_init__(self):
        if self.family not in KNOWN_FAMILIES:
            raise ValueError(f"unknown AprilTag family {self.family!r}")
        if self.strategy not in ("track", "full"):
            raise ValueError(f"strategy must be 'track' or 'full', got {self.strategy!r}")
        if self.full_frame_every < 1:
            raise ValueError("full_frame_every must be >= 1")
        if self.history_len < 1:
            raise ValueError("history_len must be >= 1")
        if self.subpixel not in ("template", "none"):
            raise ValueError(f"subpixel must be 'template' or 'none', got {self.subpixel!r}")
        if self.subpixel == "template" and self.family not in ARUCO_DICTIONARIES:
            log.warning("no template for tag family %s: its corners stay as detected", self.family)

    @classmethod
    def from_params(cls, family: str, params: DetectParams) -> "DetectorConfig":
        """The pipeline's detector: the campaign's tag family and params.yaml ``detect``."""
        return cls(family=family, **asdict(params))

    @property
    def template_fit(self) -> TemplateFitSettings | None:
        """Settings of the corner refinement, or None when it is off."""
        if self.subpixel != "template" or self.family not in ARUCO_DICTIONARIES:
            return None
        return TemplateFitSettings(min_correlation=self.template_min_correlation,
                                   max_corner_shift_px=self.template_max_shift_px)


@dataclass
class TagObservation:
    """One tag detected in one image.

    Attributes
    ----------
    tag_id : int
    u, v : float
        Centre, px, OpenCV convention, full-frame coordinates: the projective centre of
        template-refined corners, else the mean of the detector's corners.
    corners : np.ndarray
        (4, 2) float64 [u, v] px, aruco order [TL, TR, BR, BL].
    decision_margin : float
    hamming : int
    refined : bool
        Whether the corners come from the template fit.
    """

    tag_id: int
    u: float
    v: float
    corners: np.ndarray
    decision_margin: float
    hamming: int
    refined: bool = False

    @property
    def mean_side_px(self) -> float:
        """Mean side length of the quad, px."""
        return mean_side_px(self.corners)


def quad_is_plausible(corners: np.ndarray, min_side_px: float, max_side_ratio: float) -> bool:
    """Whether a quad is a convex, non-degenerate, not too elongated quadrilateral.

    Parameters
    ----------
    corners : np.ndarray
        (4, 2) px, in order around the quad.
    min_side_px : float
        Shortest acceptable side, px.
    max_side_ratio : float
        Largest acceptable longest/shortest side ratio.
    """
    # plain floats: on 4 points, numpy's per-call overhead is most of the cost (same arithmetic)
    (x0, y0), (x1, y1), (x2, y2), (x3, y3) = corners.tolist()
    ex, ey = (x1 - x0, x2 - x1, x3 - x2, x0 - x3), (y1 - y0, y2 - y1, y3 - y2, y0 - y3)
    sides = [math.sqrt(ex[i] * ex[i] + ey[i] * ey[i]) for i in range(4)]
    shortest = min(sides)
    if shortest < min_side_px or max(sides) > max_side_ratio * shortest:
        return False
    cross = [ex[i] * ey[(i + 1) % 4] - ey[i] * ex[(i + 1) % 4] for i in range(4)]
    return all(c > 0 for c in cross) or all(c < 0 for c in cross)


def refine_observation(gray: np.ndarray, obs: TagObservation, family: str, fit: TemplateFitSettings,
                       start: np.ndarray | None = None) -> TagObservation:
    """The observation with template-refined corners and their projective centre, or as it was where the fit fails.

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 image the tag was detected in (full frame).
    obs : TagObservation
        The detector's observation (``refined`` False).
    family : str
    fit : TemplateFitSettings
    start : np.ndarray, optional
        (4, 2) corners to start the fit from (see :func:`shakecam.subpixel.refine_corners`).
    """
    refined = refine_corners(gray, obs.corners, family, obs.tag_id, fit, start=start)
    if refined is None:
        return obs
    centre = projective_centre(refined)
    return TagObservation(obs.tag_id, float(centre[0]), float(centre[1]), refined, obs.decision_margin,
                          obs.hamming, True)


#: The contrast floor of segmentation per unit of ``min_decision_margin``. A tag's decision
#: margin is at most ~0.93 x its black-to-white contrast (exact renders, noise 2: contrast
#: 25 / 38 / 51 / 76 / 127 levels -> margins 25 / 35 / 47 / 70 / 116-120; motion blur lowers
#: the margin faster than the contrast: 49 px tags at 14 px of blur, margin 76 at 255 levels),
#: and a region's brightest-minus-darkest is at least the contrast, so a tag the margin test
#: keeps is never in a region this floor skips. Skipping the flat background's segmentation
#: cuts libapriltag's time (the demo's cam1, best of 5, one core: 1080p full scan at
#: decimation 1.5 56 -> 35 ms, a decimation-1 retry crop 0.26 -> 0.16 ms, the 100k px crop of
#: its 19-tag cluster 1.6 -> 1.4 ms) and changes no detection of the demo (frames 0-299 and
#: the blurred 900-1049, byte for byte; recall of bench_detect.py --blur-study unchanged).
_CONTRAST_PER_MARGIN = 0.8


def segmentation_contrast(min_decision_margin: float) -> int:
    """libapriltag's ``min_white_black_diff`` for detections that must reach this decision margin."""
    return max(LIBAPRILTAG_MIN_WHITE_BLACK_DIFF, int(_CONTRAST_PER_MARGIN * min_decision_margin))


def detect_frame(gray: np.ndarray, config: DetectorConfig, region: tuple[int, int, int, int] | None = None,
                 quad_decimate: float | None = None, refine: bool = True) -> list[TagObservation]:
    """Detect tags in a grayscale image or in a rectangular region of it.

    Detections failing ``config.max_hamming``, ``config.min_decision_margin`` or
    the quad plausibility test are dropped; ids are not filtered here. The corners
    of the others are refined as ``config.subpixel`` says.

    Parameters
    ----------
    gray : np.ndarray
        (H, W) uint8 image.
    config : DetectorConfig
    region : tuple of int, optional
        (x0, y0, x1, y1) px, the crop ``gray[y0:y1, x0:x1]`` (clipped to the image).
        Coordinates returned are full-image coordinates either way.
    quad_decimate : float, optional
        Override: default ``config.quad_decimate_crop`` for a region,
        ``config.quad_decimate_full`` for the full image.
    refine : bool
        Refine the corners as ``config.subpixel`` says; False returns the detector's
        (:func:`detect_video` refines only the one detection per tag and frame it keeps,
        with :func:`refine_observation`).

    Returns
    -------
    list of TagObservation
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"gray must be a (H, W) uint8 image, got {gray.shape} {gray.dtype}")
    x0 = y0 = 0
    img = gray
    if region is not None:
        h, w = gray.shape
        x0, y0 = max(int(region[0]), 0), max(int(region[1]), 0)
        x1, y1 = min(int(region[2]), w), min(int(region[3]), h)
        if x1 - x0 < 8 or y1 - y0 < 8:
            return []
        img = gray[y0:y1, x0:x1]
    if quad_decimate is None:
        quad_decimate = config.quad_decimate_crop if region is not None else config.quad_decimate_full
    det = get_detector(config.family, quad_decimate, config.quad_sigma, config.refine_edges,
                       config.decode_sharpening, config.nthreads, segmentation_contrast(config.min_decision_margin))
    fit = config.template_fit if refine else None
    out = []
    for tag_id, hamming, margin, pupil_corners in det.detect_raw(img):
        if hamming > config.max_hamming or margin < config.min_decision_margin:
            continue
        corners = pupil_corners[_PUPIL_TO_ARUCO] + (x0 - 0.5, y0 - 0.5)
        if not quad_is_plausible(corners, config.min_side_px, config.max_side_ratio):
            continue
        (u0, v0), (u1, v1), (u2, v2), (u3, v3) = corners.tolist()  # their mean, as np.mean sums: in order
        obs = TagObservation(int(tag_id), (u0 + u1 + u2 + u3) / 4, (v0 + v1 + v2 + v3) / 4, corners,
                             float(margin), int(hamming), False)
        out.append(obs if fit is None else refine_observation(gray, obs, config.family, fit))
    return out


#: Correlation with the tag's template above which a tag fitted in the previous frame and fitted
#: again from its predicted place needs no detector (issue 25: the detector's crops were ~40 % of
#: detection's time). Sharp tags correlate 0.965-0.988 on the demo (1080p, 20-36 px, noise and
#: H.264); at 0.95 the demo's detections (3 cameras, every frame, 95 % of them followed) are the
#: same (frame, tag) pairs as the detector's alone, at 0.90 cam1's frames 880-1099 around
#: resonance gain 6 the detector misses. Well above the fit's own acceptance
#: (``template_min_correlation``, 0.8), so that a tag is followed only where the detector finds
#: it too: the blur misses, which restoration works on, stay the detector's.
FOLLOW_MIN_CORRELATION = 0.95

#: ``hamming`` of a followed row: no code was decoded in that frame.
FOLLOWED_HAMMING = -1


@dataclass
class _Track:
    """Recent accepted detections of one tag.

    Positions, extents and speeds are plain (u, v) floats: the tracker updates them for
    every tag and frame, and on 2 values numpy's per-call overhead is most of the cost.
    """

    history_len: int
    frames: deque = field(init=False)
    centres: deque = field(init=False)  # (u, v) px
    half_extent_px: tuple[float, float] = (0.0, 0.0)  # last bbox half size
    sides_px: deque = field(default_factory=lambda: deque(maxlen=5))
    lo_px: tuple[float, float] = (math.inf, math.inf)  # min centre seen
    hi_px: tuple[float, float] = (-math.inf, -math.inf)  # max centre seen
    max_speed_px: tuple[float, float] = (0.0, 0.0)  # px/frame, u and v
    last_frame: int = -1
    full_scans_while_lost: int = 0  # full scans that missed the tag since it was lost
    detector_corners: np.ndarray | None = None  # (4, 2) the detector's corners at last_frame
    fit_corners: np.ndarray | None = None  # (4, 2) the template fit's corners there, None if not refined

    def __post_init__(self):
        self.frames = deque(maxlen=self.history_len)
        self.centres = deque(maxlen=self.history_len)

    def add(self, k: int, obs: TagObservation, detector_corners: np.ndarray) -> None:
        self.detector_corners = detector_corners
        self.fit_corners = obs.corners if obs.refined else None
        u, v = obs.u, obs.v
        if self.frames:
            (pu, pv), dk = self.centres[-1], k - self.frames[-1]
            self.max_speed_px = (max(self.max_speed_px[0], abs(u - pu) / dk),
                                 max(self.max_speed_px[1], abs(v - pv) / dk))
        self.frames.append(k)
        self.centres.append((u, v))
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = obs.corners.tolist()
        self.half_extent_px = ((max(x0, x1, x2, x3) - min(x0, x1, x2, x3)) / 2,
                               (max(y0, y1, y2, y3) - min(y0, y1, y2, y3)) / 2)
        self.sides_px.append(obs.mean_side_px)
        self.lo_px = (min(self.lo_px[0], u), min(self.lo_px[1], v))
        self.hi_px = (max(self.hi_px[0], u), max(self.hi_px[1], v))
        self.last_frame = k
        self.full_scans_while_lost = 0

    @property
    def side_px(self) -> float:
        return float(statistics.median(self.sides_px))  # of <= 5 floats: 10x np.median's speed

    def predict(self, k: int) -> tuple[tuple[float, float], tuple[float, float]]:
        """Extrapolated centre at frame k and its motion margin.

        Lagrange extrapolation through the last 1-3 detections (constant position,
        velocity or acceleration).

        Returns
        -------
        centre_px : tuple of float
            Predicted (u, v), px.
        margin_px : tuple of float
            Half-size (u, v) to add to the crop for the prediction's uncertainty, px.
        """
        t = self.frames
        n = len(t)
        weights = [1.0] * n
        for i in range(n):
            for j in range(n):
                if j != i:
                    weights[i] *= (k - t[j]) / (t[i] - t[j])
        # the weighted sum as numpy computes it (one BLAS product: the same bits as before)
        pu, pv = (np.array(weights) @ np.array(self.centres)).tolist()
        (lu, lv), gap = self.centres[-1], k - t[-1]
        mu, mv = 0.5 * abs(pu - lu) + 1.0 * gap, 0.5 * abs(pv - lv) + 1.0 * gap
        if n >= 2:  # velocity uncertainty grows with the gap
            (qu, qv), dt = self.centres[-2], t[-1] - t[-2]
            mu += 0.25 * (abs(lu - qu) / dt) * gap
            mv += 0.25 * (abs(lv - qv) / dt) * gap
        return (pu, pv), (mu, mv)


def _merge_rects(rects: list[list[float]]) -> list[list[float]]:
    """Union overlapping rectangles [x0, y0, x1, y1] until none overlap.

    Repeatedly merges the first overlapping pair (i < j, in order) into i. After a merge
    into rectangle g, every pair not involving g whose first index is below g is known
    not to overlap, so the next first pair is (x, g) with x < g, else (g, y), else a pair
    after g: the same merges as rescanning from the start after every merge (the demo's
    cluster of 19 crops: 18 rescans of up to 300 pairs), without those rescans (175 -> 88 us
    per call on the demo).
    """
    rects = [list(r) for r in rects]
    g = -1  # the rectangle grown by the last merge
    while True:
        n, pair = len(rects), None
        if g >= 0:
            r0, r1, r2, r3 = rects[g]
            for x in range(g):
                b = rects[x]
                if b[0] < r2 and r0 < b[2] and b[1] < r3 and r1 < b[3]:
                    pair = x, g
                    break
            else:
                for y in range(g + 1, n):
                    b = rects[y]
                    if r0 < b[2] and b[0] < r2 and r1 < b[3] and b[1] < r3:
                        pair = g, y
                        break
        if pair is None:
            for x in range(g + 1, n):
                a0, a1, a2, a3 = rects[x]
                for y in range(x + 1, n):
                    b = rects[y]
                    if a0 < b[2] and b[0] < a2 and a1 < b[3] and b[1] < a3:
                        pair = x, y
                        break
                if pair is not None:
                    break
        if pair is None:
            return rects
        x, y = pair
        a, b = rects[x], rects[y]
        rects[x] = [min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3])]
        del rects[y]
        g = x


class _TagTracker:
    """Per-video state of the tracking strategy."""

    def __init__(self, expected_ids: set[int], config: DetectorConfig, width: int, height: int):
        self.expected_ids = set(int(i) for i in expected_ids)
        self.config = config
        self.width, self.height = width, height
        self.tracks: dict[int, _Track] = {}
        self.last_full = None
        self.fruitless_full = 0  # consecutive full scans that found no new tag
        self.stats = {"frames": 0, "full_scans": 0, "followed": 0, "crops": 0, "crop_retries": 0,
                      "crop_px": 0, "rejected_size": 0, "not_refined": 0}
        self.fit = config.template_fit

    # ---- decisions -------------------------------------------------------------------
    def _needs_full(self, k: int) -> bool:
        cfg = self.config
        if cfg.strategy == "full" or self.last_full is None:
            return True
        since = k - self.last_full
        if since >= cfg.full_frame_every and not self._all_held(k):
            return True
        if self.fruitless_full < cfg.search_scans and not self.expected_ids <= self.tracks.keys():
            return True  # expected tags never seen yet: keep looking, a few frames in a row
        if since < cfg.min_full_gap_frames:
            return False
        for tr in self.tracks.values():
            if k - tr.last_frame > cfg.coast_frames and tr.full_scans_while_lost < cfg.lost_full_scans:
                return True  # lost: its prediction is unreliable
        return False

    def _all_held(self, k: int) -> bool:
        """Whether every expected tag was found in frame k - 1 (then a full scan of frame k has nothing to find)."""
        tracks = self.tracks
        return len(tracks) >= len(self.expected_ids) and all(
            tid in tracks and tracks[tid].last_frame == k - 1 for tid in self.expected_ids)

    def _crop_for(self, tr: _Track, k: int) -> list[float]:
        """Crop rectangle [x0, y0, x1, y1] for a tracked tag."""
        cfg = self.config
        ext = [max(h * cfg.crop_scale + cfg.crop_pad_px, cfg.crop_half_px) for h in tr.half_extent_px]
        gap = k - tr.last_frame
        if gap <= cfg.coast_frames:
            pred, margin = tr.predict(k)
            lo = [pred[i] - ext[i] - margin[i] for i in (0, 1)]
            hi = [pred[i] + ext[i] + margin[i] for i in (0, 1)]
        else:  # prediction unreliable: the range the tag has been seen in, grown by
            # how far its fastest observed motion takes it in the gap (capped)
            grow = [min(tr.max_speed_px[i] * gap, cfg.lost_grow_max * tr.half_extent_px[i]) for i in (0, 1)]
            lo = [tr.lo_px[i] - ext[i] - grow[i] for i in (0, 1)]
            hi = [tr.hi_px[i] + ext[i] + grow[i] for i in (0, 1)]
        return [lo[0], lo[1], hi[0] + 1, hi[1] + 1]

    # ---- acceptance -----------------------------------------------------------------
    def _accept(self, obs: TagObservation) -> bool:
        if obs.tag_id not in self.expected_ids:
            return False
        tr = self.tracks.get(obs.tag_id)
        if tr is not None and tr.sides_px:
            if abs(obs.mean_side_px / tr.side_px - 1.0) > self.config.size_tolerance:
                self.stats["rejected_size"] += 1
                return False
        return True

    @staticmethod
    def _keep_best(best: dict[int, TagObservation], observations: list[TagObservation]) -> None:
        for obs in observations:
            cur = best.get(obs.tag_id)
            if cur is None or obs.decision_margin > cur.decision_margin:
                best[obs.tag_id] = obs

    # ---- one frame -------------------------------------------------------------------
    def process(self, k: int, gray: np.ndarray) -> list[TagObservation]:
        cfg = self.config
        self.stats["frames"] += 1
        best: dict[int, TagObservation] = {}
        if self._needs_full(k):
            if self.last_full is None and cfg.strategy == "track" and cfg.quad_decimate_full > 1.0:
                # the video's first frame: its full scans' decimation is chosen here, and the
                # chosen decimation's scan is this frame's full scan
                self.config, scan = choose_full_frame_decimate(gray, self.expected_ids, cfg)
                cfg = self.config
            else:
                scan = detect_frame(gray, cfg, refine=False)
            self._keep_best(best, [o for o in scan if self._accept(o)])
            self.last_full = k
            self.stats["full_scans"] += 1
            for tid, tr in self.tracks.items():
                if tid not in best and k - tr.last_frame > cfg.coast_frames:
                    tr.full_scans_while_lost += 1
            new = best.keys() - self.tracks.keys()
            self.fruitless_full = 0 if new else self.fruitless_full + 1
        fit = self.fit
        followed: set[int] = set()
        if cfg.strategy == "track" and fit is not None:
            # a tag fitted in the previous frame is first fitted here from its predicted place;
            # only where that fit is not sharp and certain is it searched by the detector
            for tid, tr in self.tracks.items():
                if tid not in best and tr.fit_corners is not None and tr.last_frame == k - 1:
                    obs = self._follow(tid, tr, k, gray)
                    if obs is not None:
                        best[tid] = obs
                        followed.add(tid)
        if cfg.strategy == "track":
            # crops for tracked tags not found yet in this frame
            wanted = {tid: self._crop_for(tr, k) for tid, tr in self.tracks.items()
                      if tid not in best}
            if wanted:
                rects = self._scan_rects(list(wanted.values()))
                area = sum((r[2] - r[0]) * (r[3] - r[1]) for r in rects)
                if area > cfg.max_crop_area_frac * self.width * self.height and self.last_full != k:
                    self._keep_best(best, [o for o in detect_frame(gray, cfg, refine=False) if self._accept(o)])
                    self.last_full = k
                    self.stats["full_scans"] += 1
                else:
                    for rect in rects:
                        self.stats["crops"] += 1
                        self.stats["crop_px"] += (rect[2] - rect[0]) * (rect[3] - rect[1])
                        found = [o for o in detect_frame(gray, cfg, region=tuple(rect), refine=False)
                                 if self._accept(o)]
                        self._keep_best(best, found)
                    if cfg.crop_retry_decimate is not None and cfg.crop_retry_decimate != cfg.quad_decimate_crop:
                        # the retry scans only the missing tags' own crops, not the merged
                        # rectangles they were in (a cluster of small tags merges into one
                        # large crop, 4x dearer at decimate 1)
                        missing = [wanted[tid] for tid in wanted if tid not in best]
                        for rect in self._scan_rects(missing):
                            self.stats["crop_retries"] += 1
                            found = [o for o in detect_frame(gray, cfg, region=tuple(rect),
                                                             quad_decimate=cfg.crop_retry_decimate, refine=False)
                                     if self._accept(o)]
                            self._keep_best(best, found)
        for tid, obs in best.items():
            tr = self.tracks.get(tid)
            if tid in followed:
                self.stats["followed"] += 1
                tr.add(k, obs, None)
                continue
            detected = obs.corners
            if fit is not None:
                # only the one detection kept per tag is refined; a tag refined in the previous
                # frame starts from that fit translated by the detector's mean corner motion
                # since (closer than the detector's corners, whose noise the mean of 4 halves:
                # 2.8 instead of 3.8 iterations on the demo); one followed there (the detector takes
                # over as blur sets in) from that fit moved onto the detector's corners' mean (from the
                # track's prediction instead, as the follow, 2 blurred rows of the demo moved 0.2-0.45 px
                # off the track); else from the detector's corners
                start = None
                if tr is not None and tr.fit_corners is not None and tr.last_frame == k - 1:
                    if tr.detector_corners is None:  # followed there: its fit moved onto the detection
                        start = tr.fit_corners + (detected.sum(axis=0) - tr.fit_corners.sum(axis=0)) / 4
                    else:
                        start = tr.fit_corners + (detected - tr.detector_corners).sum(axis=0) / 4  # = .mean(axis=0)
                obs = refine_observation(gray, obs, cfg.family, fit, start)
                if not obs.refined and start is not None:
                    obs = refine_observation(gray, obs, cfg.family, fit)
                if not obs.refined:
                    self.stats["not_refined"] += 1
                best[tid] = obs
            if tr is None:
                tr = self.tracks[tid] = _Track(cfg.history_len)
            tr.add(k, obs, detected)
        return list(best.values())

    def _follow(self, tid: int, tr: _Track, k: int, gray: np.ndarray) -> TagObservation | None:
        """The tag fitted in frame k from its track's prediction, or None where that fit is not certain.

        The fit's correlation with the tag's own code is the identity check (a neighbour's code,
        or a tag blurred as the detector starts to miss it, correlates far less); the row has no
        decoder margin (NaN) and no corrected bits (hamming -1, :data:`FOLLOWED_HAMMING`).
        """
        (pu, pv), _ = tr.predict(k)
        lu, lv = tr.centres[-1]
        start = tr.fit_corners + (pu - lu, pv - lv)  # the last fit moved by the predicted motion
        found = fit_tag(gray, start, self.config.family, tid, self.fit, start=start)
        if found is None or found[1] < FOLLOW_MIN_CORRELATION:
            return None
        corners = found[0]
        centre = projective_centre(corners)
        return TagObservation(tid, float(centre[0]), float(centre[1]), corners, math.nan, FOLLOWED_HAMMING, True)

    def _scan_rects(self, rects: list[list[float]]) -> list[list[int]]:
        """Crop rectangles merged where they overlap, clipped to the frame, with even origins."""
        rects = [[max(r[0], 0), max(r[1], 0), min(r[2], self.width), min(r[3], self.height)]
                 for r in _merge_rects(rects)]
        # even origins: a quad_decimate 2 scan of a crop samples the same grid as one of the full frame
        return [[2 * int(r[0] // 2), 2 * int(r[1] // 2), math.ceil(r[2]), math.ceil(r[3])]
                for r in rects if r[2] > r[0] and r[3] > r[1]]


def observations_to_frame(rows: list[tuple[int, TagObservation]], source: str = "raw") -> pd.DataFrame:
    """Detections -> the detections table (see :func:`detect_video` for the columns)."""
    if not rows:
        df = pd.DataFrame({c: pd.Series(dtype=t) for c, t in [
            ("frame", "int64"), ("tag_id", "int64"), ("u", "float64"), ("v", "float64"),
            ("corners", "object"), ("decision_margin", "float64"), ("hamming", "int64"),
            ("source", "object")]})
        return df
    df = pd.DataFrame({
        "frame": np.array([k for k, _ in rows], dtype=np.int64),
        "tag_id": np.array([o.tag_id for _, o in rows], dtype=np.int64),
        "u": np.array([o.u for _, o in rows], dtype=np.float64),
        "v": np.array([o.v for _, o in rows], dtype=np.float64),
        "corners": [o.corners.tolist() for _, o in rows],
        "decision_margin": np.array([o.decision_margin for _, o in rows], dtype=np.float64),
        "hamming": np.array([o.hamming for _, o in rows], dtype=np.int64),
        "source": source,
    })
    return df.sort_values(["frame", "tag_id"], kind="stable").reset_index(drop=True)


#: Frames the decode thread may run ahead of detection (4 x 2 MB at 1080p): enough to
#: absorb the frames with a full scan (~4x a crop frame's work), little memory.
_DECODE_AHEAD_FRAMES = 4


def decoded_ahead(frames: Iterator[tuple[int, np.ndarray]],
                  depth: int = _DECODE_AHEAD_FRAMES) -> Iterator[tuple[int, np.ndarray]]:
    """The items of ``frames``, produced by a background thread while the caller works on earlier ones.

    PyAV decodes and converts to gray without the GIL, as pupil-apriltags and OpenCV
    detect and fit: on two cores decoding overlaps detection instead of adding to it.
    The thread owns the iterator (closes it at the end or when the caller stops early);
    an exception it raises is raised here, in the caller's thread.
    """
    items: queue.Queue = queue.Queue(maxsize=max(int(depth), 1))
    stop = threading.Event()
    end = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                items.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in frames:
                if not put(item):
                    return
            put(end)
        except BaseException as exc:  # handed to the caller, raised there
            put(exc)
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=produce, name="shakecam-decode", daemon=True)
    worker.start()
    try:
        while True:
            item = items.get()
            if item is end:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        worker.join()


def detect_video(path: str | Path, expected_ids: set[int], config: DetectorConfig | None = None,
                 progress: bool = True, desc: str | None = None, start_frame: int = 0,
                 stop_frame: int | None = None) -> pd.DataFrame:
    """Detect the expected tags in every frame of a video.

    With ``config.strategy == "track"``: a full-frame scan at the first frame,
    every ``config.full_frame_every`` frames, and when a tag has been missed for
    more than ``config.coast_frames`` frames (at most every
    ``config.min_full_gap_frames``); in the other frames, crops around each tracked
    tag's extrapolated position (or, once its prediction is unreliable, around the
    range of positions it has been seen at), merged where they overlap. On
    full-scan frames, tracked tags the full scan missed are searched in crops as
    well. A tag template-fitted in the previous frame is first fitted from its predicted place,
    and kept without a detector scan where that fit correlates with its template above
    :data:`FOLLOW_MIN_CORRELATION` (a sharp tag: the detector's crops are for the others).
    ``strategy == "full"`` scans every full frame (the baseline).

    Parameters
    ----------
    path : str or Path
        Video file.
    expected_ids : set of int
        Tag ids that may appear; any other id is a false positive.
    config : DetectorConfig, optional
    progress : bool
        Show a tqdm progress bar.
    desc : str, optional
        Progress bar label (default: the file name).
    start_frame, stop_frame : int
        Frame range (see :func:`shakecam.video.iter_gray_frames`).

    Returns
    -------
    pandas.DataFrame
        One row per (frame, tag) found, sorted by frame, tag_id:
        frame (int64), tag_id (int64), u, v (float64, px, the tag centre, see
        :class:`TagObservation`, OpenCV convention), corners (object: a list of 4 [u, v] lists,
        [TL, TR, BR, BL]; pyarrow writes list<list<double>>), decision_margin
        (float64; NaN where the tag was followed by its fit, not decoded), hamming (int64;
        :data:`FOLLOWED_HAMMING` there), source (str, "raw").
        ``df.attrs["detect_stats"]`` counts full scans, tags followed by their fit (``followed``),
        crops, rejections and detections the template fit left as detected (``not_refined``).

    Raises
    ------
    VideoError
        Unreadable video (see :mod:`shakecam.video`).
    """
    path = Path(path)
    config = config or DetectorConfig()
    if not expected_ids:
        raise VideoError(path, "expected_ids", "no tag ids to look for")
    info = probe_video(path)
    rows: list[tuple[int, TagObservation]] = []
    stop = info.n_frames if stop_frame is None else min(stop_frame, info.n_frames)
    # one BLAS and one OpenCV thread (shakecam.blas): the template fit's products and warps
    # otherwise change their last bits with the thread count, and DVC would rerun every stage
    # after detect; both are also the faster for the fit's small sizes
    with one_blas_thread(), one_opencv_thread():
        tracker = _TagTracker(set(expected_ids), config, info.width, info.height)
        with tqdm(total=max(stop - start_frame, 0), desc=desc or path.name, unit="frame",
                  disable=not progress, leave=False) as bar:
            for k, gray in decoded_ahead(iter_gray_frames(path, start_frame, stop_frame)):
                for obs in tracker.process(k, gray):
                    rows.append((k, obs))
                bar.update(1)
    if tracker.config.quad_decimate_full != config.quad_decimate_full:
        log.info("%s: quad_decimate %.1f misses tags on frame %d; full scans at %.1f",
                 path.name, config.quad_decimate_full, start_frame, tracker.config.quad_decimate_full)
    config = tracker.config
    df = observations_to_frame(rows)
    df.attrs["detect_stats"] = dict(tracker.stats)
    df.attrs["detect_config"] = asdict(config)
    log.info("%s: %d detections in %d frames (%s)", path.name, len(df), tracker.stats["frames"],
             ", ".join(f"{k}={v}" for k, v in tracker.stats.items()))
    return df


#: Decimations tried for full-frame scans, coarsest first, after the configured one:
#: libapriltag decimates by 1.5 with its own 3-to-2 filter (any other non-integer factor is
#: truncated), which keeps the ~20 px tags decimation 2 loses at ~1.1x its cost (1080p:
#: 2 -> 1.5 -> 1 measured 64 / 72 / 227 ms per frame, one core).
_FINER_FULL_DECIMATES = (1.5, 1.0)


def choose_full_frame_decimate(gray: np.ndarray, expected_ids: set[int],
                               config: DetectorConfig) -> tuple[DetectorConfig, list[TagObservation]]:
    """Full-frame decimation for this video: the coarsest that loses no tag, and that scan's detections.

    Decimation 2 is 4x faster than 1 and finds the same tags when they are large enough
    in the image; small tags (about < 25 px: the demo's smallest, 640x360 video) are lost
    by it. On the video's first frame ``gray``, the configured decimation, 1.5 and 1 are
    candidates, coarsest first; full scans of this video run at the first that misses no
    expected tag a finer candidate finds. Finer scans are made only as far as needed: a
    candidate that finds every expected tag needs none, and one that a finer scan shows
    missing a tag needs no further one (the demo: 2 misses 4 small tags, 1.5 finds them
    and every other; decimation 1, 227 ms a 1080p frame, is not scanned).

    Returns
    -------
    config : DetectorConfig
        ``config`` with the chosen ``quad_decimate_full``.
    detections : list of TagObservation
        The expected tags that full scan found on ``gray`` (not refined): the tracker's
        first full scan, not scanned twice.
    """
    from dataclasses import replace

    candidates = (config.quad_decimate_full,) + tuple(d for d in _FINER_FULL_DECIMATES
                                                      if d < config.quad_decimate_full)
    scans: dict[float, list[TagObservation]] = {}

    def found(dec: float) -> set[int]:
        if dec not in scans:
            scans[dec] = [o for o in detect_frame(gray, config, quad_decimate=dec, refine=False)
                          if o.tag_id in expected_ids]
        return {o.tag_id for o in scans[dec]}

    for i, dec in enumerate(candidates):
        missed = expected_ids - found(dec)
        if not missed or not any(missed & found(finer) for finer in candidates[i + 1:]):  # stops at the first
            return replace(config, quad_decimate_full=dec), scans[dec]
    return config, scans[config.quad_decimate_full]  # not reached: the finest candidate has no finer one
