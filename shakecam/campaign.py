"""Load and validate a campaign folder (docs/campaign-format.md).

Every problem is reported as a :class:`~shakecam.errors.CampaignError` that names
the file and the field, so the command line can print one clear line.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from .errors import CampaignError

log = logging.getLogger(__name__)

__all__ = [
    "check_intrinsics_fit_video",
    "CameraConfig",
    "Campaign",
    "TrackedTag",
    "load_campaign",
    "KNOWN_TAG_FAMILIES",
    "CampaignError",
    "PLACEHOLDER",
    "placeholder_fields",
]

#: Families pupil-apriltags (libapriltag 3.1) can decode.
KNOWN_TAG_FAMILIES = (
    "tag16h5",
    "tag25h9",
    "tag36h11",
    "tagCircle21h7",
    "tagCircle49h12",
    "tagCustom48h12",
    "tagStandard41h12",
    "tagStandard52h13",
)

#: The value `shakecam init` writes into every field the user must supply (tag size, focal length,
#: levels, ...), with a comment saying how; loading reports every field still holding it at once.
PLACEHOLDER = "TODO"

_NAME_RE = re.compile(r"^[A-Za-z0-9._-]+$")
#: Lens models a camera may declare (intrinsics.distortion_model) -> number of coefficients
#: (same table as shakecam.geometry.DISTORTION_MODELS, kept here so loading needs no cv2).
DISTORTION_MODELS = {"pinhole": 5, "fisheye": 4}
#: sync.method: audio (cross-correlation, refined by the table motion), motion (the table motion
#: alone, no audio needed), auto (audio where it is good, motion elsewhere), none (offset 0)
SYNC_METHODS = ("audio", "motion", "auto", "none")
#: A principal point farther than this share of the frame size from the image centre is
#: worth a warning: real lenses sit within a few percent; more suggests intrinsics
#: calibrated at another resolution or crop (the error proper needs image_size).
PRINCIPAL_POINT_WARN_SHARE = 0.15
#: What cameras.<name>.exposure_s / rolling_shutter_readout_s may say instead of seconds: estimate
#: it from the footage (the same as leaving it out; shakecam.camera_timing)
ESTIMATE = "estimate"
_VIDEO_EXTS = {".mp4", ".mov", ".m4v", ".mkv", ".avi"}


@dataclass(frozen=True)
class CameraConfig:
    """One camera of a campaign, as written in campaign.yaml."""

    name: str
    video: Path
    K: np.ndarray  # (3, 3) intrinsic matrix, px
    dist: np.ndarray  # (5,) OpenCV order k1 k2 p1 p2 k3; fisheye: (4,) k1 k2 k3 k4
    exposure_s: float = 0.0
    rolling_shutter_readout_s: float = 0.0
    distortion_model: str = "pinhole"  # "pinhole" | "fisheye"
    image_size: tuple[int, int] | None = None  # (width, height) px the intrinsics hold for, if given
    # campaign.yaml named a readout (0 included: a global shutter); left out (or ``estimate``) it is
    # estimated from the footage (shakecam.camera_timing), and 0 until then
    readout_given: bool = True
    # the same for the shutter time
    exposure_given: bool = True


@dataclass(frozen=True)
class TrackedTag:
    tag_id: int
    label: str
    level: int


@dataclass(frozen=True)
class Campaign:
    """A validated campaign folder."""

    root: Path
    name: str
    tag_family: str
    tag_size_mm: float
    cameras: dict[str, CameraConfig]
    sync_reference: str
    sync_method: str  # one of SYNC_METHODS
    rest_window_s: tuple[float, float]
    reference_tags: dict[int, np.ndarray]  # id -> (3,) world centre at rest, mm
    tracked_tags: dict[int, TrackedTag]
    motion_plane_point: np.ndarray  # (3,) mm
    motion_plane_normal: np.ndarray  # (3,) unit
    lvdt: Path | None = None
    extra: dict = field(default_factory=dict)
    # reference_tags given as a list of ids: their positions (NaN here) come from the survey of the
    # rest window (shakecam.survey) in the sync step
    reference_survey: bool = False
    # motion_plane left out (only with a survey): the survey estimates it; NaN here until then
    motion_plane_estimated: bool = False

    @property
    def camera_names(self) -> list[str]:
        return list(self.cameras)

    @property
    def expected_ids(self) -> set[int]:
        return set(self.reference_tags) | set(self.tracked_tags)

    @property
    def levels(self) -> list[int]:
        return sorted({t.level for t in self.tracked_tags.values()})

    @property
    def truth_dir(self) -> Path | None:
        p = self.root / "truth"
        return p if p.is_dir() else None


def _num(value, file, fld, *, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise CampaignError(file, fld, f"expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise CampaignError(file, fld, f"expected a finite number, got {value!r}")
    if positive and x <= 0:
        raise CampaignError(file, fld, f"must be > 0, got {x}")
    if nonneg and x < 0:
        raise CampaignError(file, fld, f"must be >= 0, got {x}")
    return x


def _vec(value, n, file, fld) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise CampaignError(file, fld, f"expected a list of {n} numbers, got {value!r}")
    return np.array([_num(v, file, f"{fld}[{i}]") for i, v in enumerate(value)], dtype=float)


def _mapping(value, file, fld) -> dict:
    if not isinstance(value, dict):
        raise CampaignError(file, fld, f"expected a mapping, got {type(value).__name__}")
    return value


def _require(doc: dict, key: str, file, prefix: str = ""):
    if key not in doc or doc[key] is None:
        raise CampaignError(file, f"{prefix}{key}", "required field is missing")
    return doc[key]


def _tag_id(key, file, fld) -> int:
    try:
        tid = int(str(key))
    except ValueError:
        raise CampaignError(file, fld, f"tag id {key!r} is not an integer") from None
    if tid < 0:
        raise CampaignError(file, fld, f"tag id {tid} is negative")
    return tid

#: Fewest reference tags a survey accepts: three non-collinear centres define the table plane.
MIN_SURVEYED_REFERENCE_TAGS = 3


def _reference_tags(value, file, n_cameras: int) -> tuple[dict[int, np.ndarray], bool]:
    """reference_tags: a mapping id -> world centre (mm), or a list of ids to survey from the video.

    Returns (id -> (3,) centre, NaN when surveyed; whether a survey is needed).
    """
    if isinstance(value, (list, tuple)):
        ids = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, int):
                raise CampaignError(file, f"reference_tags[{i}]", f"expected an integer tag id, got {v!r}")
            ids.append(_tag_id(v, file, f"reference_tags[{i}]"))
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            raise CampaignError(file, "reference_tags", f"tag ids listed twice: {dup}")
        if len(ids) < MIN_SURVEYED_REFERENCE_TAGS:
            raise CampaignError(file, "reference_tags", f"a survey needs at least {MIN_SURVEYED_REFERENCE_TAGS} "
                                f"reference tags, got {len(ids)}")
        if n_cameras < 2:
            raise CampaignError(file, "reference_tags", "reference tags without coordinates are surveyed from "
                                f">= 2 cameras; this campaign has {n_cameras}: give their coordinates")
        return {tid: np.full(3, np.nan) for tid in ids}, True
    ref_doc = _mapping(value, file, "reference_tags")
    reference_tags = {}
    for k, v in ref_doc.items():
        tid = _tag_id(k, file, f"reference_tags.{k}")
        reference_tags[tid] = _vec(v, 3, file, f"reference_tags.{k}")
    if len(reference_tags) < 4:
        raise CampaignError(file, "reference_tags", f"at least 4 reference tags are required, got {len(reference_tags)}")
    pts = np.array(list(reference_tags.values()))
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        raise CampaignError(file, "reference_tags", "reference tags are collinear; a camera pose needs >= 4 non-collinear tags")
    return reference_tags, False


def _camera(name: str, doc, root: Path, file) -> CameraConfig:
    p = f"cameras.{name}."
    doc = _mapping(doc, file, f"cameras.{name}")
    video_rel = _require(doc, "video", file, p)
    if not isinstance(video_rel, str):
        raise CampaignError(file, p + "video", f"expected a path, got {video_rel!r}")
    video = (root / video_rel).resolve()
    if not video.is_file():
        raise CampaignError(file, p + "video", f"file not found: {video_rel}")
    if video.suffix.lower() not in _VIDEO_EXTS:
        raise CampaignError(file, p + "video", f"not a video file extension: {video.suffix}")
    intr = _mapping(_require(doc, "intrinsics", file, p), file, p + "intrinsics")
    q = p + "intrinsics."
    fx = _num(_require(intr, "fx", file, q), file, q + "fx", positive=True)
    fy = _num(_require(intr, "fy", file, q), file, q + "fy", positive=True)
    cx = _num(_require(intr, "cx", file, q), file, q + "cx")
    cy = _num(_require(intr, "cy", file, q), file, q + "cy")
    model = intr.get("distortion_model", "pinhole") or "pinhole"
    if model not in DISTORTION_MODELS:
        raise CampaignError(file, q + "distortion_model", f"must be one of {', '.join(DISTORTION_MODELS)}, got {model!r}")
    n_coef = DISTORTION_MODELS[model]
    dist = intr.get("distortion", [0.0] * n_coef)
    if dist is None:
        dist = [0.0] * n_coef
    if model == "pinhole" and isinstance(dist, (list, tuple)) and len(dist) in (4, 5):
        dist = list(dist) + [0.0] * (5 - len(dist))
    if model == "fisheye" and isinstance(dist, (list, tuple)) and len(dist) != 4:
        raise CampaignError(file, q + "distortion", f"a fisheye lens has 4 coefficients (k1 k2 k3 k4), got {len(dist)}")
    dist = _vec(dist, n_coef, file, q + "distortion")
    image_size = None
    if intr.get("image_size") is not None:
        size = _vec(intr["image_size"], 2, file, q + "image_size")
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise CampaignError(file, q + "image_size", f"expected [width, height] in whole pixels > 0, got {intr['image_size']!r}")
        image_size = (int(size[0]), int(size[1]))
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    exposure, exposure_given = _timing(doc, "exposure_s", file, p, "a shutter time")
    readout, readout_given = _timing(doc, "rolling_shutter_readout_s", file, p, "a readout time")
    return CameraConfig(name, video, K, dist, exposure, readout, model, image_size,
                        readout_given=readout_given, exposure_given=exposure_given)


def _timing(doc: dict, key: str, file, prefix: str, what: str) -> tuple[float, bool]:
    """A camera's exposure_s or rolling_shutter_readout_s: (seconds, whether campaign.yaml gave it).

    Left out, or written :data:`ESTIMATE`, it is estimated from the footage (shakecam.camera_timing);
    until then it is 0 (the detect step's time stamps) and ``False`` says so. A number is used as
    written, never replaced by an estimate."""
    value = doc.get(key)
    if value is None or (isinstance(value, str) and value.strip() == ESTIMATE):
        return 0.0, False
    if isinstance(value, str):
        raise CampaignError(file, prefix + key, f"expected seconds or {ESTIMATE!r}, got {value!r}")
    x = _num(value, file, prefix + key, nonneg=True)
    if x > 1.0:
        raise CampaignError(file, prefix + key, f"{x} s is not {what} (seconds)")
    return x, True


def check_intrinsics_fit_video(campaign: "Campaign", camera: str, width: int, height: int) -> None:
    """Check a camera's intrinsics against its video's frame size (width x height px).

    Raises CampaignError (naming the camera and both sizes) when the campaign gives
    the calibration's ``image_size`` and it differs from the video's, and when the
    principal point (cx, cy) lies outside the frame. A principal point far from the
    image centre without ``image_size`` is only a warning: it may be right.
    """
    cam = campaign.cameras[camera]
    file = campaign.root / "campaign.yaml"
    q = f"cameras.{camera}.intrinsics."
    if cam.image_size is not None and tuple(cam.image_size) != (int(width), int(height)):
        w0, h0 = cam.image_size
        raise CampaignError(
            file, q + "image_size",
            f"camera {camera}: intrinsics are for {w0}x{h0} px but the video {cam.video.name} is {width}x{height} px "
            f"(calibrate at the resolution you film, or scale fx fy cx cy)",
        )
    cx, cy = float(cam.K[0, 2]), float(cam.K[1, 2])
    # OpenCV pixel centres: the frame spans -0.5 .. width - 0.5.
    for name, c, size in (("cx", cx, width), ("cy", cy, height)):
        if not -0.5 <= c <= size - 0.5:
            raise CampaignError(
                file, q + name,
                f"camera {camera}: {name} = {c:g} px lies outside the video's {width}x{height} px frame "
                f"(intrinsics of another resolution?)",
            )
    off = max(abs(cx - (width - 1) / 2) / width, abs(cy - (height - 1) / 2) / height)
    if off > PRINCIPAL_POINT_WARN_SHARE:
        log.warning(
            "camera %s: principal point (%.1f, %.1f) is %.0f %% of the frame from the centre of the %dx%d video; "
            "were the intrinsics calibrated at another resolution? (give intrinsics.image_size to check)",
            camera, cx, cy, 100 * off, width, height,
        )


def placeholder_fields(doc, prefix: str = "") -> list[str]:
    """Paths of every field of a parsed campaign.yaml whose value is :data:`PLACEHOLDER`, in file order.

    Mapping keys join with ``.``, list items as ``[i]`` (``cameras.cam1.intrinsics.fx``,
    ``tracked_tags.0.level``, ``reference_tags[2]``).
    """
    if isinstance(doc, str):
        return [prefix or "(top level)"] if doc.strip() == PLACEHOLDER else []
    out: list[str] = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += placeholder_fields(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(doc, (list, tuple)):
        for i, v in enumerate(doc):
            out += placeholder_fields(v, f"{prefix}[{i}]")
    return out


def _check_placeholders(doc, file) -> None:
    """CampaignError naming every field still marked :data:`PLACEHOLDER` (all at once, on one line)."""
    fields = placeholder_fields(doc)
    if fields:
        raise CampaignError(
            file, ", ".join(fields),
            f"{len(fields)} field{'s' if len(fields) > 1 else ''} still marked {PLACEHOLDER}: fill "
            f"{'them' if len(fields) > 1 else 'it'} in (the comment beside each in campaign.yaml says how; "
            "docs/filming.md)")


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate ``campaign.yaml`` in a campaign folder (or the yaml file itself).

    Raises
    ------
    CampaignError
        naming the file and field of the first problem found.
    """
    path = Path(path)
    file = path if path.suffix in (".yaml", ".yml") else path / "campaign.yaml"
    root = file.parent.resolve()
    if not root.is_dir():
        raise CampaignError(root, None, "campaign folder not found")
    if not file.is_file():
        raise CampaignError(file, None, "campaign.yaml not found")
    try:
        doc = yaml.safe_load(file.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark else "?"
        raise CampaignError(file, None, f"not valid YAML ({where})") from None
    doc = _mapping(doc, file, "(top level)")
    _check_placeholders(doc, file)  # a scaffolded file (`shakecam init`): everything left to fill, at once

    name = _require(doc, "name", file)
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise CampaignError(file, "name", f"must match [A-Za-z0-9._-]+, got {name!r}")
    family = _require(doc, "tag_family", file)
    if family not in KNOWN_TAG_FAMILIES:
        raise CampaignError(file, "tag_family", f"unknown tag family {family!r}; known: {', '.join(KNOWN_TAG_FAMILIES)}")
    tag_size = _num(_require(doc, "tag_size_mm", file), file, "tag_size_mm", positive=True)

    cams_doc = _mapping(_require(doc, "cameras", file), file, "cameras")
    if not cams_doc:
        raise CampaignError(file, "cameras", "at least one camera is required")
    cameras = {}
    for cname, cdoc in cams_doc.items():
        cname = str(cname)
        if not _NAME_RE.match(cname):
            raise CampaignError(file, f"cameras.{cname}", "camera names must match [A-Za-z0-9._-]+")
        cameras[cname] = _camera(cname, cdoc, root, file)

    sync = _mapping(doc.get("sync") or {"reference": next(iter(cameras)), "method": "none"}, file, "sync")
    ref = str(sync.get("reference", next(iter(cameras))))
    if ref not in cameras:
        raise CampaignError(file, "sync.reference", f"{ref!r} is not one of the cameras {list(cameras)}")
    method = sync.get("method", "audio")
    if method not in SYNC_METHODS:
        raise CampaignError(file, "sync.method", f"must be one of {', '.join(SYNC_METHODS)}, got {method!r}")

    rw = _vec(_require(doc, "rest_window_s", file), 2, file, "rest_window_s")
    if not rw[1] > rw[0]:
        raise CampaignError(file, "rest_window_s", f"end must be after start, got {rw.tolist()}")

    reference_tags, reference_survey = _reference_tags(_require(doc, "reference_tags", file), file, len(cameras))

    trk_doc = _mapping(_require(doc, "tracked_tags", file), file, "tracked_tags")
    if not trk_doc:
        raise CampaignError(file, "tracked_tags", "at least one tracked tag is required")
    tracked = {}
    for k, v in trk_doc.items():
        tid = _tag_id(k, file, f"tracked_tags.{k}")
        v = _mapping(v, file, f"tracked_tags.{k}")
        level = v.get("level")
        if isinstance(level, bool) or not isinstance(level, int) or level < 0:
            raise CampaignError(file, f"tracked_tags.{k}.level", f"expected an integer >= 0, got {level!r}")
        label = str(v.get("label", f"T{tid}"))
        if tid in reference_tags:
            raise CampaignError(file, f"tracked_tags.{k}", "the same id is also a reference tag")
        tracked[tid] = TrackedTag(tid, label, level)

    motion_plane_estimated = doc.get("motion_plane") is None and reference_survey
    if motion_plane_estimated:
        point, normal, nn = np.full(3, np.nan), np.full(3, np.nan), 1.0
    else:
        mp = _mapping(_require(doc, "motion_plane", file), file, "motion_plane")
        point = _vec(_require(mp, "point", file, "motion_plane."), 3, file, "motion_plane.point")
        normal = _vec(_require(mp, "normal", file, "motion_plane."), 3, file, "motion_plane.normal")
        nn = np.linalg.norm(normal)
        if nn < 1e-12:
            raise CampaignError(file, "motion_plane.normal", "normal has zero length")

    lvdt = None
    if doc.get("lvdt"):
        lvdt = (root / str(doc["lvdt"])).resolve()
        if not lvdt.is_file():
            raise CampaignError(file, "lvdt", f"file not found: {doc['lvdt']}")

    known = {"name", "tag_family", "tag_size_mm", "cameras", "sync", "rest_window_s", "reference_tags",
             "tracked_tags", "motion_plane", "lvdt"}
    extra = {k: v for k, v in doc.items() if k not in known}
    return Campaign(
        root=root,
        name=name,
        tag_family=family,
        tag_size_mm=tag_size,
        cameras=cameras,
        sync_reference=ref,
        sync_method=method,
        rest_window_s=(float(rw[0]), float(rw[1])),
        reference_tags=reference_tags,
        tracked_tags=tracked,
        motion_plane_point=point,
        motion_plane_normal=normal / nn,
        lvdt=lvdt,
        extra=extra,
        reference_survey=reference_survey,
        motion_plane_estimated=motion_plane_estimated,
    )


def read_lvdt(campaign: Campaign) -> tuple[np.ndarray, np.ndarray] | None:
    """The LVDT record (time_s on its own clock (N,), displacement_mm (N,)), or None."""
    if campaign.lvdt is None:
        return None
    import pandas as pd

    try:
        df = pd.read_csv(campaign.lvdt)
    except Exception as exc:  # pandas raises many types for bad CSVs
        raise CampaignError(campaign.lvdt, None, f"cannot read CSV: {exc}") from None
    for col in ("time_s", "displacement_mm"):
        if col not in df.columns:
            raise CampaignError(campaign.lvdt, col, "required column is missing")
        if not np.issubdtype(df[col].dtype, np.number):
            raise CampaignError(campaign.lvdt, col, "column is not numeric")
    t = df["time_s"].to_numpy(float)
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise CampaignError(campaign.lvdt, "time_s", "time stamps must be strictly increasing")
    return t, df["displacement_mm"].to_numpy(float)
