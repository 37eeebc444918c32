"""The simulator's 3D scene: shake table, frame, AprilTags, static lab, cameras.

World frame (docs/architecture.md): right-handed, Z up, X = the excitation
axis, millimetres; the origin is the centre of the table's top surface at rest
(z = 0 is the top of the moving table plate).

What is in the scene
--------------------
- The shake table: a static actuator housing standing on the lab floor and a
  moving top plate (default 460 x 460 x 20 mm, the paper's Quanser payload
  area) that carries the *reference tags* (>= 12, non-collinear, on its top
  surface, in front of and beside the frame). The plate is level 0.
- The frame: a base block bolted to the table (level 0), ``n`` floor plates
  (levels 1..n) each with a tag board on its front face, and four columns per
  story drawn as quads whose bottom edge moves with the level below and top
  edge with the level above (the shear deformation). The front faces of the
  base block and of every tag board lie in one vertical plane ``y = y_front``,
  the campaign's ``motion_plane``; each carries two *tracked tags*.
- The static lab (render.py draws it once per camera): floor, walls with
  posters and shelves, a cabinet and boxes, the actuator housing and motor.
- Pinhole cameras with OpenCV distortion (k1, k2, p1, p2, k3).

Every rigid moving part is a :class:`Face`: a textured rectangle (radiance
texture, lighting baked in) that translates along X with its level. Columns
are :class:`Column` quads. Tags are rasterised so that their cell edges fall
on texture-pixel edges; their exact centres are recorded in :class:`TagSpec`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from fractions import Fraction

import cv2
import numpy as np

from shakecam.subpixel import ARUCO_DICTIONARIES, code_cells

log = logging.getLogger(__name__)

__all__ = [
    "TAG_DICTIONARIES",
    "FrameGeometry",
    "TagSpec",
    "Face",
    "Column",
    "StaticRect",
    "CameraSpec",
    "CameraBump",
    "bump_rotation",
    "Scene",
    "look_at",
    "camera_from_orbit",
    "build_scene",
    "tag_image",
]

#: pupil-apriltags family name -> OpenCV aruco dictionary with the same codes (one home:
#: the detector's template fit draws the same codes).
TAG_DICTIONARIES = ARUCO_DICTIONARIES

#: Reflectances (linear albedo) of the scene's materials.
PAPER_WHITE = 0.85
INK_BLACK = 0.04
ALUMINIUM = 0.42
DARK_STEEL = 0.12

#: Directional light (unit vector towards the light) and ambient share.
_LIGHT_DIR = np.array([0.25, -0.75, 0.62]) / np.linalg.norm([0.25, -0.75, 0.62])
_AMBIENT = 0.35


def shade(normal) -> float:
    """Lambertian shading factor of a surface with unit ``normal`` (3,), in [ambient, 1]."""
    n = np.asarray(normal, dtype=float)
    return float(_AMBIENT + (1.0 - _AMBIENT) * max(0.0, float(n @ _LIGHT_DIR)))


# --------------------------------------------------------------------------- dataclasses


@dataclass
class FrameGeometry:
    """Dimensions of the table and the frame (mm).

    Defaults follow the paper (section 4): 460 x 460 mm payload, 230 mm stories,
    202 x 204 mm floors, columns 149.3 mm (X) x 178.2 mm (Y) centre to centre.
    """

    n_stories: int = 3
    story_height_mm: float = 230.0
    table_half_mm: float = 230.0
    table_thickness_mm: float = 20.0
    floor_lab_z_mm: float = -160.0
    base_half_x_mm: float = 110.0
    base_half_y_mm: float = 110.0
    base_height_mm: float = 50.0
    floor_half_x_mm: float = 101.0
    floor_half_y_mm: float = 102.0
    floor_thickness_mm: float = 6.0
    column_dx_mm: float = 149.3
    column_dy_mm: float = 178.2
    column_thick_x_mm: float = 3.2
    column_width_y_mm: float = 25.0
    board_thickness_mm: float = 8.0
    board_height_mm: float = 0.0  # 0: from the tag paper size
    tag_x_mm: float = 58.0  # |x| of the two tracked tags on each front face

    @property
    def y_front_mm(self) -> float:
        """Y of the motion plane: front faces of the base block and tag boards."""
        return -max(self.base_half_y_mm, self.floor_half_y_mm + self.board_thickness_mm)

    def level_top_z_mm(self, level: int) -> float:
        """Z of the top surface of level 0 (base block) or floor plate ``level``."""
        return self.base_height_mm + self.story_height_mm * level


@dataclass
class TagSpec:
    """One AprilTag at rest.

    Attributes
    ----------
    tag_id : int
    role : str
        "reference" (on the table top) or "tracked" (front faces).
    level : int
        Level it moves with (0 = table/base).
    label : str
    centre_mm : np.ndarray
        (3,) world position of the centre of the outer black square at rest.
    eu_mm, ev_mm : np.ndarray
        (3,) unit vectors of the tag image's right and down directions.
    normal : np.ndarray
        (3,) outward unit normal.
    face : str
        Name of the :class:`Face` it is printed on.
    """

    tag_id: int
    role: str
    level: int
    label: str
    centre_mm: np.ndarray
    eu_mm: np.ndarray
    ev_mm: np.ndarray
    normal: np.ndarray
    face: str

    def corners_mm(self, tag_size_mm: float) -> np.ndarray:
        """(4, 3) outer-black-square corners at rest, order TL, TR, BR, BL of the tag image."""
        h = 0.5 * tag_size_mm
        c, u, v = self.centre_mm, self.eu_mm, self.ev_mm
        return np.array([c - h * u - h * v, c + h * u - h * v, c + h * u + h * v, c - h * u + h * v])


@dataclass
class Face:
    """A rigid textured rectangle that translates along X with one level.

    Texture pixel (row a, column b) has its centre at plane coordinates
    ``((b + 0.5) / px_per_mm, (a + 0.5) / px_per_mm)`` (mm) from
    ``origin_mm`` along ``eu_mm`` and ``ev_mm``; world point
    ``origin_mm + u eu_mm + v ev_mm``.

    Attributes
    ----------
    name : str
    level : int
    origin_mm : np.ndarray
        (3,) world position of the texture's outer corner (u = v = 0) at rest.
    eu_mm, ev_mm : np.ndarray
        (3,) orthonormal in-plane directions (texture columns, rows).
    radiance : np.ndarray
        (Ht, Wt) float32 linear radiance (reflectance x shading), 0..1.
    px_per_mm : float
        Texture resolution (texture px per mm).
    priority : int
        Drawing class: 0 (the table, drawn before everything), 1 (the frame).
    has_tracked_tags : bool
        Whether tracked tags are printed on it (rendered with the finest anti-aliasing).
    """

    name: str
    level: int
    origin_mm: np.ndarray
    eu_mm: np.ndarray
    ev_mm: np.ndarray
    radiance: np.ndarray
    px_per_mm: float
    priority: int = 1
    has_tracked_tags: bool = False

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the rectangle (mm)."""
        h, w = self.radiance.shape
        return w / self.px_per_mm, h / self.px_per_mm

    @property
    def normal(self) -> np.ndarray:
        """(3,) outward unit normal ``ev x eu`` (towards a viewer who sees the texture unmirrored)."""
        return np.cross(self.ev_mm, self.eu_mm)

    def corners_mm(self) -> np.ndarray:
        """(4, 3) world corners at rest (u, v) = (0,0), (w,0), (w,h), (0,h)."""
        w, h = self.size_mm
        o, u, v = self.origin_mm, self.eu_mm, self.ev_mm
        return np.array([o, o + w * u, o + w * u + h * v, o + h * v])

    def texture_to_plane(self) -> np.ndarray:
        """(3, 3) homography texture px (col, row, 1) -> plane mm (u, v, 1)."""
        r = self.px_per_mm
        return np.array([[1.0 / r, 0.0, 0.5 / r], [0.0, 1.0 / r, 0.5 / r], [0.0, 0.0, 1.0]])


@dataclass
class Column:
    """One flat face of a column of story ``level_above`` (a deforming quad).

    Attributes
    ----------
    name : str
    level_below, level_above : int
        Levels its bottom and top edges move with.
    corners_mm : np.ndarray
        (4, 3) rest corners: bottom-a, bottom-b, top-b, top-a.
    radiance : float
        Uniform linear radiance of the face.
    """

    name: str
    level_below: int
    level_above: int
    corners_mm: np.ndarray
    radiance: float

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal (from the corner order, right-handed)."""
        c = self.corners_mm
        n = np.cross(c[1] - c[0], c[3] - c[0])
        return n / np.linalg.norm(n)


@dataclass
class StaticRect:
    """A static textured rectangle of the lab (drawn into the background once).

    Same texture convention as :class:`Face`. ``radiance`` (Ht, Wt) float32.
    """

    name: str
    origin_mm: np.ndarray
    eu_mm: np.ndarray
    ev_mm: np.ndarray
    radiance: np.ndarray
    px_per_mm: float

    @property
    def size_mm(self) -> tuple[float, float]:
        h, w = self.radiance.shape
        return w / self.px_per_mm, h / self.px_per_mm


@dataclass
class CameraBump:
    """A camera knocked during the record: from frame ``first_frame`` on it looks along another
    direction, rotated about its own centre (a tripod's head turned by a touch).

    Attributes
    ----------
    time_s : float
        When it happened, reference clock (s): frame ``first_frame`` is the first whose exposure
        starts at or after it (the pose changes between two frames, never within one).
    first_frame : int
    shift_px : np.ndarray
        (2,) how far the image of the principal point's ray moved (px): the pan and tilt.
    roll_deg : float
        Rotation about the optical axis (deg).
    R : np.ndarray
        (3, 3) world -> camera rotation after the bump.
    t_mm : np.ndarray
        (3,) translation after the bump (the centre is unchanged).
    """

    time_s: float
    first_frame: int
    shift_px: np.ndarray
    roll_deg: float
    R: np.ndarray
    t_mm: np.ndarray


def bump_rotation(K: np.ndarray, shift_px, roll_deg: float) -> np.ndarray:
    """(3, 3) camera-frame rotation ``dR`` (``x_cam' = dR x_cam``) of a camera turned about its centre:
    a roll of ``roll_deg`` about its optical axis, then the turn that moves the image of the principal
    point's ray by exactly ``shift_px`` (2,) px (the shortest rotation between the two rays)."""
    a = np.deg2rad(roll_deg)
    roll = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    du, dv = (float(x) for x in shift_px)
    # the ray that lands on principal point + shift: (du / fx, dv / fy, 1) for a skew-free K
    ray = np.array([du / K[0, 0], dv / K[1, 1], 1.0])
    ray /= np.linalg.norm(ray)
    axis = np.cross([0.0, 0.0, 1.0], ray)
    s, c = np.linalg.norm(axis), ray[2]
    if s < 1e-15:
        return roll
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    turn = np.eye(3) + s * kx + (1.0 - c) * kx @ kx  # Rodrigues
    return turn @ roll


@dataclass
class CameraSpec:
    """One camera: true optics, pose, clock, sensor and microphone.

    Attributes
    ----------
    name : str
    width_px, height_px : int
    fps : Fraction
        Exact frame rate (e.g. 60000/1001).
    K : np.ndarray
        (3, 3) true intrinsic matrix (px), OpenCV pixel-centre convention.
    dist : np.ndarray
        (5,) true distortion k1, k2, p1, p2, k3.
    R : np.ndarray
        (3, 3) world -> camera rotation.
    t_mm : np.ndarray
        (3,) world -> camera translation (mm): ``x_cam = R X + t``.
    exposure_s : float
        Shutter time (s).
    rolling_shutter_readout_s : float
        Top-to-bottom readout (s); 0 for a global shutter.
    offset_s, drift_ppm : float
        Clock: reference time of camera time tau is ``offset_s + tau (1 + drift_ppm 1e-6)``.
    n_frames : int
    full_well_e : float
        Electrons at linear signal 1.0 (sets the shot noise).
    read_noise_e : float
        Read noise (electrons RMS).
    exposure_gain : float
        Scene radiance -> linear sensor signal factor.
    audio_gain, audio_noise_std : float
        Microphone gain and own noise (full scale 1).
    mic_offset_mm : np.ndarray
        (3,) microphone position relative to the camera centre (world axes).
    intrinsics_error : dict
        The (small) errors of the nominal intrinsics written to campaign.yaml:
        fx, fy relative, cx, cy in px.
    """

    name: str
    width_px: int
    height_px: int
    fps: Fraction
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    exposure_s: float
    rolling_shutter_readout_s: float
    offset_s: float
    drift_ppm: float
    n_frames: int
    full_well_e: float = 4000.0
    read_noise_e: float = 6.0
    exposure_gain: float = 0.85
    audio_gain: float = 0.8
    audio_noise_std: float = 0.002
    mic_offset_mm: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 40.0]))
    intrinsics_error: dict = field(default_factory=dict)
    # (n_frames,) camera-clock exposure start of each written frame where it is not k / fps (a
    # variable frame rate, dropped frames); None: k / fps
    frame_times_s: np.ndarray | None = None
    # a camera bumped during the record: its pose from this frame on (None: never bumped)
    bump: "CameraBump | None" = None

    def pose_at_frame(self, k: int) -> "CameraSpec":
        """This camera with the pose it has in frame ``k``: after a bump, the bumped pose."""
        if self.bump is None or k < self.bump.first_frame:
            return self
        return replace(self, R=self.bump.R, t_mm=self.bump.t_mm, bump=None)

    @property
    def centre_mm(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (mm)."""
        return -self.R.T @ self.t_mm

    @property
    def mic_mm(self) -> np.ndarray:
        """(3,) microphone position (mm)."""
        return self.centre_mm + self.mic_offset_mm

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def frame_start_tau_s(self, k) -> np.ndarray:
        """Camera-clock start of exposure of frame(s) ``k`` (N,) -> (N,) s."""
        if self.frame_times_s is not None:
            return self.frame_times_s[np.asarray(k, dtype=np.int64)]
        return np.asarray(k, dtype=float) / float(self.fps)

    def record_end_tau_s(self) -> float:
        """Camera-clock end of the last written frame's interval, s."""
        if self.frame_times_s is not None:
            return float(self.frame_times_s[-1]) + 1.0 / float(self.fps)
        return self.n_frames / float(self.fps)

    def to_reference_s(self, tau_s) -> np.ndarray:
        """Camera-clock times (N,) -> reference-clock times (N,) s."""
        return self.offset_s + np.asarray(tau_s, dtype=float) * (1.0 + self.drift_ppm * 1e-6)

    def project(self, points_mm) -> np.ndarray:
        """Project world points (N, 3) mm -> (N, 2) px (with distortion)."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(pts, rvec, self.t_mm.astype(np.float64), self.K, self.dist)
        return uv.reshape(-1, 2)

    def nominal_intrinsics(self) -> dict:
        """campaign.yaml intrinsics: the true ones with the small calibration error."""
        e = self.intrinsics_error
        return {
            "fx": round(float(self.K[0, 0] * (1.0 + e.get("fx_rel", 0.0))), 2),
            "fy": round(float(self.K[1, 1] * (1.0 + e.get("fy_rel", 0.0))), 2),
            "cx": round(float(self.K[0, 2] + e.get("cx_px", 0.0)), 2),
            "cy": round(float(self.K[1, 2] + e.get("cy_px", 0.0)), 2),
            "distortion": [round(float(d), 5) for d in self.dist],
        }


@dataclass
class Scene:
    """Everything the renderer draws, plus the tags' truth.

    Attributes
    ----------
    geometry : FrameGeometry
    tag_family : str
    tag_size_mm : float
    tags : dict[int, TagSpec]
    faces : list[Face]
    columns : list[Column]
    static : list[StaticRect]
    cameras : list[CameraSpec]
    source_mm : np.ndarray
        (3,) position of the lab's sound source (the actuator).
    """

    geometry: FrameGeometry
    tag_family: str
    tag_size_mm: float
    tags: dict
    faces: list
    columns: list
    static: list
    cameras: list
    source_mm: np.ndarray

    @property
    def n_levels(self) -> int:
        """Levels including the base: n_stories + 1."""
        return self.geometry.n_stories + 1

    @property
    def motion_plane(self) -> dict:
        """campaign.yaml ``motion_plane``: {point: [3], normal: [3]}."""
        return {"point": [0.0, float(self.geometry.y_front_mm), 0.0], "normal": [0.0, 1.0, 0.0]}

    def reference_tags(self) -> dict[int, TagSpec]:
        return {i: t for i, t in self.tags.items() if t.role == "reference"}

    def tracked_tags(self) -> dict[int, TagSpec]:
        return {i: t for i, t in self.tags.items() if t.role == "tracked"}


# --------------------------------------------------------------------------- cameras


def look_at(position_mm, target_mm, roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera rotation and translation of a camera looking at a point.

    Camera axes (OpenCV): x right, y down, z forward. "Up" in the image is
    world +Z (before the roll about the optical axis).

    Parameters
    ----------
    position_mm, target_mm : array_like
        (3,) camera centre and the point it looks at (mm).
    roll_deg : float
        Rotation of the camera about its optical axis (deg).

    Returns
    -------
    R : np.ndarray
        (3, 3) world -> camera rotation.
    t_mm : np.ndarray
        (3,) translation (mm), ``x_cam = R X + t``.
    """
    c = np.asarray(position_mm, dtype=float)
    z = np.asarray(target_mm, dtype=float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    a = np.deg2rad(roll_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    R = Rz @ R
    return R, -R @ c


def camera_from_orbit(target_mm, distance_mm: float, azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Camera position (3,) mm on a sphere around ``target_mm``.

    Azimuth 0 looks along +Y (camera in front of the frame, at -Y); positive
    azimuth moves the camera towards +X. Elevation is above the horizontal.
    """
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    d = np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
    return np.asarray(target_mm, dtype=float) + distance_mm * d


# --------------------------------------------------------------------------- textures


def tag_image(family: str, tag_id: int, px_per_cell: int) -> np.ndarray:
    """Binary tag image of the outer black square: (7 px_per_cell, ...) for 25h9.

    Returns
    -------
    np.ndarray
        (S, S) float32, 1 = white, 0 = black, S = (marker bits + 2) * px_per_cell.
    """
    d = cv2.aruco.getPredefinedDictionary(TAG_DICTIONARIES[family])
    n_cells = code_cells(family)
    img = cv2.aruco.generateImageMarker(d, int(tag_id), n_cells * px_per_cell, borderBits=1)
    return (img.astype(np.float32) / 255.0).round()


def _material(shape, base: float, rng: np.random.Generator, grain: float = 0.03, smooth_px: float = 1.5) -> np.ndarray:
    """A (H, W) float32 material reflectance: ``base`` with a little smooth grain."""
    n = rng.standard_normal(shape).astype(np.float32)
    if smooth_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), smooth_px)
        n /= max(float(n.std()), 1e-6)
    return np.clip(base * (1.0 + grain * n), 0.0, 1.0).astype(np.float32)


class _FaceBuilder:
    """Build a :class:`Face` texture with tags placed on exact texture-pixel edges."""

    def __init__(self, name, level, origin, eu, ev, size_mm, px_per_mm, base, rng, priority=1, grain=0.03):
        self.name, self.level, self.priority = name, level, priority
        self.origin = np.asarray(origin, float)
        self.eu, self.ev = np.asarray(eu, float), np.asarray(ev, float)
        self.r = float(px_per_mm)
        w_px = max(2, int(round(size_mm[0] * self.r)))
        h_px = max(2, int(round(size_mm[1] * self.r)))
        self.refl = _material((h_px, w_px), base, rng, grain=grain)
        self.has_tracked_tags = False

    def add_tag(self, family, tag_id, centre_uv_mm, tag_size_mm, px_per_cell, quiet_cells: float) -> np.ndarray:
        """Print tag ``tag_id`` centred near plane point ``centre_uv_mm``; return the exact centre (u, v) mm."""
        n_cells = code_cells(family)
        side_px = n_cells * px_per_cell
        b0 = int(round(centre_uv_mm[0] * self.r - 0.5 * side_px))
        a0 = int(round(centre_uv_mm[1] * self.r - 0.5 * side_px))
        q = int(round(quiet_cells * px_per_cell))
        h, w = self.refl.shape
        if a0 - q < 0 or b0 - q < 0 or a0 + side_px + q > h or b0 + side_px + q > w:
            raise ValueError(f"tag {tag_id} does not fit on face {self.name}")
        self.refl[a0 - q : a0 + side_px + q, b0 - q : b0 + side_px + q] = PAPER_WHITE
        img = tag_image(family, tag_id, px_per_cell)
        self.refl[a0 : a0 + side_px, b0 : b0 + side_px] = INK_BLACK + (PAPER_WHITE - INK_BLACK) * img
        return np.array([(b0 + 0.5 * side_px) / self.r, (a0 + 0.5 * side_px) / self.r])

    def add_disc(self, centre_uv_mm, radius_mm, value) -> None:
        """Draw a filled disc (bolt hole) into the texture."""
        c = (int(round(centre_uv_mm[0] * self.r * 16)), int(round(centre_uv_mm[1] * self.r * 16)))
        cv2.circle(self.refl, c, int(round(radius_mm * self.r * 16)), float(value), -1, cv2.LINE_AA, shift=4)

    def world(self, uv_mm) -> np.ndarray:
        return self.origin + uv_mm[0] * self.eu + uv_mm[1] * self.ev

    def build(self, rng) -> Face:
        n = np.cross(self.ev, self.eu)  # outward normal
        rad = (self.refl * shade(n)).astype(np.float32)
        return Face(self.name, self.level, self.origin, self.eu, self.ev, rad, self.r, self.priority, self.has_tracked_tags)


def _box_faces(name, level, lo, hi, px_per_mm, base, rng, skip=(), priority=1) -> list[Face]:
    """The 6 faces of an axis-aligned box (lo, hi corners, mm) as untextured faces (minus ``skip``)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    ex, ey, ez = np.eye(3)
    specs = {
        # name: origin, eu, ev, (w, h) ; ev x eu = outward normal
        "front": ((x0, y0, z1), ex, -ez, (x1 - x0, z1 - z0)),
        "back": ((x1, y1, z1), -ex, -ez, (x1 - x0, z1 - z0)),
        "left": ((x0, y1, z1), -ey, -ez, (y1 - y0, z1 - z0)),
        "right": ((x1, y0, z1), ey, -ez, (y1 - y0, z1 - z0)),
        "top": ((x0, y1, z1), ex, -ey, (x1 - x0, y1 - y0)),
        "bottom": ((x0, y0, z0), ex, ey, (x1 - x0, y1 - y0)),
    }
    out = []
    for key, (o, eu, ev, size) in specs.items():
        if key in skip:
            continue
        fb = _FaceBuilder(f"{name}.{key}", level, o, eu, ev, size, px_per_mm, base, rng, priority)
        out.append(fb.build(rng))
    return out


# --------------------------------------------------------------------------- scene


def build_scene(
    geometry: FrameGeometry,
    tag_family: str,
    tag_size_mm: float,
    cameras: list[CameraSpec],
    seed: int,
    texture_px_per_cell: int = 12,
    quiet_cells: float = 2.0,
    source_mm=(400.0, 0.0, -90.0),
    max_reference_tags: int = 17,
) -> Scene:
    """Build the table, the frame, the tags and the static lab.

    Tag ids: the tracked tags are numbered from the top floor down, two per
    level (left, right), as in the paper (T0/T1 on the 3rd floor ... T6/T7 on
    the base); the reference tags follow from ``2 (n + 1) + 2``.

    Parameters
    ----------
    geometry : FrameGeometry
    tag_family : str
        pupil-apriltags family name with an OpenCV dictionary (:data:`TAG_DICTIONARIES`).
    tag_size_mm : float
        Edge of the outer black square (mm).
    cameras : list of CameraSpec
    seed : int
        Texture randomness.
    texture_px_per_cell : int
        Texture resolution of tag cells (sets every textured face's px/mm).
    quiet_cells : float
        White margin around every tag, in cells.
    source_mm : array_like
        (3,) sound source (actuator) position.
    max_reference_tags : int
        At most this many reference tags (the paper used 17).

    Returns
    -------
    Scene
    """
    if tag_family not in TAG_DICTIONARIES:
        raise ValueError(f"tag family {tag_family!r} has no OpenCV dictionary")
    rng = np.random.default_rng(seed)
    g = geometry
    n_cells = code_cells(tag_family)
    cell_mm = tag_size_mm / n_cells
    r = texture_px_per_cell / cell_mm  # texture px per mm
    paper_mm = tag_size_mm + 2 * quiet_cells * cell_mm
    ex, ey, ez = np.eye(3)
    faces: list[Face] = []
    tags: dict[int, TagSpec] = {}
    n_levels = g.n_stories + 1
    yf = g.y_front_mm

    def tracked_id(level: int, side: int) -> int:
        return 2 * (g.n_stories - level) + side

    # ---- the table top plate (level 0) with the reference tags
    T = g.table_half_mm
    top = _FaceBuilder("table.top", 0, (-T, T, 0.0), ex, -ey, (2 * T, 2 * T), r, ALUMINIUM, rng, priority=0)
    # bolt-hole grid (M6 on a 50 mm pitch) where nothing else sits
    for hx in np.arange(-T + 30.0, T - 10.0, 50.0):
        for hy in np.arange(-T + 30.0, T - 10.0, 50.0):
            if abs(hx) < g.base_half_x_mm + 8 and abs(hy) < g.base_half_y_mm + 8:
                continue
            top.add_disc((hx + T, T - hy), 3.2, 0.08)
    # reference tags: rows in front of the frame + two columns beside it (non-collinear)
    gap = 0.2 * paper_mm + 4.0
    ref_xy = []
    y_rows = [-T + 0.5 * paper_mm + 6.0]
    y_row2 = -g.base_half_y_mm - 0.5 * paper_mm - 6.0
    if y_row2 - y_rows[0] >= paper_mm + gap:
        y_rows.append(y_row2)
    n_front = max(3, int((2 * T - 12.0) // (paper_mm + gap)))
    xs = np.linspace(-T + 0.5 * paper_mm + 6.0, T - 0.5 * paper_mm - 6.0, n_front)
    for j, yrow in enumerate(y_rows):
        for x in xs if j == 0 else xs[1:-1]:
            ref_xy.append((x, yrow))
    side_x = 0.5 * (g.base_half_x_mm + T)
    if side_x - 0.5 * paper_mm > g.base_half_x_mm + 4.0 and side_x + 0.5 * paper_mm < T:
        y_lo = max(y_rows[-1] + paper_mm + gap, -g.base_half_y_mm + 0.5 * paper_mm)
        ys = np.arange(y_lo, T - 0.5 * paper_mm - 6.0, paper_mm + 3 * gap)
        for ys_ in ys:
            ref_xy.append((-side_x, ys_))
            ref_xy.append((side_x, ys_))
    ref_xy = ref_xy[:max_reference_tags]
    top_r = texture_px_per_cell / cell_mm
    next_id = 2 * n_levels + 2
    n_ids = cv2.aruco.getPredefinedDictionary(TAG_DICTIONARIES[tag_family]).bytesList.shape[0]
    if next_id + len(ref_xy) > n_ids:
        raise ValueError(f"{tag_family} has {n_ids} ids, the scene needs {next_id + len(ref_xy)}")
    for x, y in ref_xy:
        c_uv = top.add_tag(tag_family, next_id, (x + T, T - y), tag_size_mm, texture_px_per_cell, quiet_cells)
        tags[next_id] = TagSpec(next_id, "reference", 0, f"ref-{next_id}", top.world(c_uv), ex.copy(), -ey, ez.copy(), top.name)
        next_id += 1
    assert top.r == top_r
    faces.append(top.build(rng))
    # table edges (front, sides, back) move with the table
    th = g.table_thickness_mm
    faces += _box_faces("table", 0, (-T, -T, -th), (T, T, 0.0), r * 0.25, DARK_STEEL * 2.2, rng, skip=("top", "bottom"), priority=0)

    # ---- base block (level 0) with the two base tags on its front face
    bx, by, bh = g.base_half_x_mm, g.base_half_y_mm, g.base_height_mm
    base_front = _FaceBuilder("base.front", 0, (-bx, yf, bh), ex, -ez, (2 * bx, bh), r, ALUMINIUM * 0.9, rng)
    tag_z = {0: 0.5 * bh}
    for side, sx in enumerate((-g.tag_x_mm, g.tag_x_mm)):
        tid = tracked_id(0, side)
        c_uv = base_front.add_tag(tag_family, tid, (sx + bx, bh - tag_z[0]), tag_size_mm, texture_px_per_cell, quiet_cells)
        tags[tid] = TagSpec(tid, "tracked", 0, f"base-{'left' if side == 0 else 'right'}", base_front.world(c_uv), ex.copy(), -ez, -ey, base_front.name)
    base_front.has_tracked_tags = True
    faces.append(base_front.build(rng))
    faces += _box_faces("base", 0, (-bx, yf, 0.0), (bx, by, bh), r * 0.25, ALUMINIUM, rng, skip=("front", "bottom"))

    # ---- floors 1..n: plate + tag board on the front
    board_h = g.board_height_mm or (paper_mm + 6.0)
    fx_, fy_ = g.floor_half_x_mm, g.floor_half_y_mm
    for lev in range(1, n_levels):
        ztop = g.level_top_z_mm(lev)
        faces += _box_faces(f"floor{lev}", lev, (-fx_, -fy_, ztop - g.floor_thickness_mm), (fx_, fy_, ztop), r * 0.25, ALUMINIUM, rng, skip=("front",))
        zb0, zb1 = ztop - board_h + 2.0, ztop + 2.0
        board = _FaceBuilder(f"board{lev}.front", lev, (-fx_, yf, zb1), ex, -ez, (2 * fx_, board_h), r, ALUMINIUM * 0.9, rng)
        for side, sx in enumerate((-g.tag_x_mm, g.tag_x_mm)):
            tid = tracked_id(lev, side)
            c_uv = board.add_tag(tag_family, tid, (sx + fx_, 0.5 * board_h), tag_size_mm, texture_px_per_cell, quiet_cells)
            tags[tid] = TagSpec(tid, "tracked", lev, f"F{lev}-{'left' if side == 0 else 'right'}", board.world(c_uv), ex.copy(), -ez, -ey, board.name)
        board.has_tracked_tags = True
        faces.append(board.build(rng))
        faces += _box_faces(f"board{lev}", lev, (-fx_, yf, zb0), (fx_, -fy_, zb1), r * 0.25, ALUMINIUM * 0.9, rng, skip=("front", "back"))

    # ---- columns: 4 per story, faces towards -Y (front/back) and +-X (sides)
    columns: list[Column] = []
    hx_, hy_ = 0.5 * g.column_dx_mm, 0.5 * g.column_dy_mm
    tx, wy = 0.5 * g.column_thick_x_mm, 0.5 * g.column_width_y_mm
    col_rad = ALUMINIUM * 1.1
    for lev in range(1, n_levels):
        z0 = g.level_top_z_mm(lev - 1)
        z1 = g.level_top_z_mm(lev) - g.floor_thickness_mm
        for cx in (-hx_, hx_):
            for cy in (-hy_, hy_):
                quads = {
                    "front": ([cx - tx, cy - wy], [cx + tx, cy - wy], -ey),
                    "back": ([cx + tx, cy + wy], [cx - tx, cy + wy], ey),
                    "left": ([cx - tx, cy + wy], [cx - tx, cy - wy], -ex),
                    "right": ([cx + tx, cy - wy], [cx + tx, cy + wy], ex),
                }
                for key, (a, b, nrm) in quads.items():
                    corners = np.array([[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]])
                    columns.append(Column(f"col{lev}.{cx:+.0f}{cy:+.0f}.{key}", lev - 1, lev, corners, col_rad * shade(nrm)))

    static = _static_lab(g, rng, source_mm)
    log.info(
        "scene: %d levels, %d tags (%d reference), %d faces, %d column faces, %d static rects, tag %.1f mm",
        n_levels, len(tags), sum(t.role == "reference" for t in tags.values()), len(faces), len(columns), len(static), tag_size_mm,
    )
    return Scene(g, tag_family, float(tag_size_mm), dict(sorted(tags.items())), faces, columns, static, list(cameras), np.asarray(source_mm, float))


def _static_rect(name, origin, eu, ev, size_mm, px_per_mm, refl) -> StaticRect:
    eu, ev = np.asarray(eu, float), np.asarray(ev, float)
    rad = (refl * shade(np.cross(ev, eu))).astype(np.float32)
    return StaticRect(name, np.asarray(origin, float), eu, ev, rad, px_per_mm)


def _posters(refl: np.ndarray, rng: np.random.Generator, n: int, px_per_mm: float) -> None:
    """Draw posters / notices / shelves (lab clutter) into a wall texture in place."""
    h, w = refl.shape
    for _ in range(n):
        pw = int(rng.uniform(250, 900) * px_per_mm)
        ph = int(rng.uniform(200, 700) * px_per_mm)
        x0, y0 = int(rng.uniform(0, max(1, w - pw))), int(rng.uniform(0, max(1, h * 0.7 - ph)))
        kind = rng.integers(3)
        if kind == 0:  # poster: light page with dark text lines and a figure
            refl[y0 : y0 + ph, x0 : x0 + pw] = rng.uniform(0.55, 0.8)
            for yy in range(y0 + 6, y0 + ph - 4, max(3, int(14 * px_per_mm))):
                ln = int(rng.uniform(0.3, 0.9) * pw)
                refl[yy : yy + max(1, int(5 * px_per_mm)), x0 + 4 : x0 + 4 + ln] = rng.uniform(0.1, 0.3)
        elif kind == 1:  # shelf with boxes
            refl[y0 + ph - 6 : y0 + ph, x0 : x0 + pw] = 0.15
            xb = x0
            while xb < x0 + pw - 10:
                bw = int(rng.uniform(40, 160) * px_per_mm)
                bh = int(rng.uniform(60, 250) * px_per_mm)
                refl[max(0, y0 + ph - 6 - bh) : y0 + ph - 6, xb : min(x0 + pw, xb + bw)] = rng.uniform(0.1, 0.7)
                xb += bw + int(rng.uniform(5, 40) * px_per_mm)
        else:  # a dark panel (electrical cabinet, whiteboard frame)
            refl[y0 : y0 + ph, x0 : x0 + pw] = rng.uniform(0.08, 0.3)
            refl[y0 + 4 : y0 + ph - 4, x0 + 4 : x0 + pw - 4] *= rng.uniform(0.8, 1.3)


def _static_lab(g: FrameGeometry, rng: np.random.Generator, source_mm) -> list[StaticRect]:
    """Floor, walls, the actuator housing and motor, and some boxes: the static background."""
    ex, ey, ez = np.eye(3)
    zf = g.floor_lab_z_mm
    out: list[StaticRect] = []
    # lab floor: concrete with tape lines, 8 x 8 m
    r_floor = 0.2
    F = 4000.0
    fl = _material((int(2 * F * r_floor), int(2 * F * r_floor)), 0.32, rng, grain=0.18, smooth_px=2.0)
    fl += _material(fl.shape, 1.0, rng, grain=0.05, smooth_px=0.6) - 1.0
    for k in range(4):  # yellow-ish tape lines (grey here)
        y = int(rng.uniform(0.2, 0.8) * fl.shape[0])
        fl[y : y + int(50 * r_floor), :] = 0.6
    out.append(_static_rect("lab.floor", (-F, F, zf), ex, -ey, (2 * F, 2 * F), r_floor, np.clip(fl, 0, 1)))
    # walls: back (y = +1800), left (x = -2600), right (x = +2600), 3 m high
    r_wall = 0.25
    Hw = 3000.0
    for name, origin, eu, width in (
        ("lab.wall.back", (-2600.0, 1800.0, zf + Hw), ex, 5200.0),
        ("lab.wall.left", (-2600.0, -3000.0, zf + Hw), ey, 4800.0),
        ("lab.wall.right", (2600.0, 1800.0, zf + Hw), -ey, 4800.0),
    ):
        wall = _material((int(Hw * r_wall), int(width * r_wall)), 0.55, rng, grain=0.06, smooth_px=3.0)
        _posters(wall, rng, 9, r_wall)
        wall[int(0.93 * wall.shape[0]) :, :] = 0.2  # skirting
        out.append(_static_rect(name, origin, eu, -ez, (width, Hw), r_wall, np.clip(wall, 0, 1)))
    # actuator housing under the table (static), and the motor box beside it
    def box(name, lo, hi, refl, r_box=0.5):
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        for key, o, eu, ev, size in (
            ("front", (x0, y0, z1), ex, -ez, (x1 - x0, z1 - z0)),
            ("left", (x0, y1, z1), -ey, -ez, (y1 - y0, z1 - z0)),
            ("right", (x1, y0, z1), ey, -ez, (y1 - y0, z1 - z0)),
            ("top", (x0, y1, z1), ex, -ey, (x1 - x0, y1 - y0)),
            ("back", (x1, y1, z1), -ex, -ez, (x1 - x0, z1 - z0)),
        ):
            tex = _material((max(2, int(size[1] * r_box)), max(2, int(size[0] * r_box))), refl, rng, grain=0.08)
            out.append(_static_rect(f"{name}.{key}", o, eu, ev, size, r_box, tex))

    T = g.table_half_mm
    box("housing", (-T + 40, -T + 40, zf), (T - 40, T - 40, -g.table_thickness_mm - 2.0), 0.1)
    s = np.asarray(source_mm, float)
    box("motor", (T - 30, s[1] - 70, zf), (T + 170, s[1] + 70, s[2] + 60), 0.06)
    # clutter: a cabinet and boxes behind the table
    box("cabinet", (-1900.0, 900.0, zf), (-1200.0, 1500.0, zf + 1400.0), 0.35, 0.2)
    box("crate", (800.0, 700.0, zf), (1300.0, 1100.0, zf + 450.0), 0.5, 0.2)
    box("toolbox", (-900.0, 500.0, zf), (-500.0, 750.0, zf + 250.0), 0.2, 0.3)
    return out
