"""`shakecam init`: a campaign.yaml scaffolded from a lab's own videos (docs/filming.md).

What the videos can tell is filled in: each video's facts (size, frame rate, frames, audio,
rotation metadata, dropped frames / a variable frame rate from the time stamps), the tag family,
the ids each camera sees in the first seconds, which of them are reference tags (on the table)
and which are tracked (on the structure's face), the sync method and a rest window. What they
cannot tell (focal length, lens distortion, the printed tag size, shutter and readout times,
the tracked tags' levels) is written as the placeholder :data:`shakecam.campaign.PLACEHOLDER`
with a comment saying how to get it; `shakecam validate` lists every such field until filled.

Reference vs tracked, by geometry: at rest every tag is static, so motion cannot tell them
apart. The reference tags lie flat on the table, the tracked ones on the structure's face; each
tag's plane normal comes from its 4 corners (IPPE, with an approximate camera matrix: only
directions matter), the normals fall into two clusters, and the table is the cluster whose
normal points most nearly to the image's "up" (after the container's rotation metadata).
ASSUMPTION: every camera looks at the structure from the side and somewhat from above, so the
table is seen from above and the structure's face more or less face on. A camera looking
straight down, or from below the table, breaks it (the result is then a proposal to correct).

Videos are referenced by their path relative to the campaign folder, not copied: a lab's
footage is gigabytes, often on another drive, and a copy doubles it; links break when the
folder is copied to another machine and are not portable. Moving the campaign folder without
the videos breaks the paths (`shakecam validate` says which file it cannot find).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .campaign import MIN_SURVEYED_REFERENCE_TAGS, PLACEHOLDER
from .detect import KNOWN_FAMILIES, DetectorConfig, detect_frame
from .errors import CampaignError
from .video import VideoInfo, frame_start_times_s, frame_timing_facts, iter_gray_frames, probe_video

log = logging.getLogger(__name__)

__all__ = ["CameraScan", "InitProposal", "propose_campaign", "campaign_yaml_text", "init_campaign",
           "choose_tag_family", "split_planes", "tag_normal", "display_up_vector", "parse_shutter_s"]

#: The first seconds of each video that are scanned: a test starts with the structure at rest
#: (docs/filming.md asks for >= 1-2 s), and a few seconds keep `init` quick on 1080p files.
SCAN_SECONDS = 3.0
#: Every k-th frame of them is detected: tags do not move at rest, and 6 samples a second at
#: 30 fps bound the end of the rest window to 1/6 s.
SCAN_EVERY_FRAMES = 5
#: Frames (of the scanned ones, from each camera) on which every tag family is tried.
FAMILY_TRIAL_FRAMES = 2
#: Families whose detector takes 25-36 s to build (their decode tables; measured on this
#: project's 2-core machine): tried only when none of the others decodes a single tag.
SLOW_FAMILIES = ("tagCircle49h12", "tagCustom48h12", "tagStandard52h13")
#: Full-resolution quad finding: on the few frames scanned speed does not matter, and small
#: tags (20 px on a 640x360 video) are missed at decimate 2 (9 of 18 tags found, 18 of 18 at 1).
INIT_QUAD_DECIMATE = 1.0
#: A tag centre farther than this from its first position has moved: the rest is over.
#: Centres of a static tag scatter ~0.05 px (template fit, H.264); 0.3 px catches the excitation's
#: first swing early while staying far above that.
STATIC_MAX_PX = 0.3
#: The rest window starts this long after the last camera started (its first frames may still
#: settle exposure) and ends one scan interval before the last still sample: the excitation starts
#: somewhere before the first moving sample and its ramp may stay under STATIC_MAX_PX for a while
#: (the demo: still to 0.3 px up to 85 ms after the excitation started; its window ends 2 ms after).
REST_START_MARGIN_S = 0.1
#: Fewest still samples for a rest window to be proposed at all.
MIN_REST_SAMPLES = 2
#: Two plane clusters closer than this (deg between their mean normals) are one plane: the
#: camera cannot tell table from face (the table seen face on, or all tags on one plane).
MIN_PLANE_SEPARATION_DEG = 25.0
#: A tag whose second IPPE solution reprojects within this factor of the best is ambiguous (a
#: small tag seen nearly face on: the two normals mirror about the line of sight) and gets no
#: vote from that camera. On tests/data/tiny-independent (17-24 px tags, template-refined corners)
#: the right solution fit 0.003-0.07 px, the other 3-20 times worse.
IPPE_AMBIGUOUS_FACTOR = 1.5
#: Audio offsets below this confidence are not used to place the rest window on the
#: reference clock (the cameras are then assumed to start together, with a warning).
MIN_SYNC_CONFIDENCE = 0.5

# the tag's corners in its own frame (size 1: only directions are used), OpenCV's IPPE-square order
_TAG_MODEL = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])
_NAME_RE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class CameraScan:
    """What one video tells at init."""

    name: str
    video: Path
    info: VideoInfo
    timing: dict  # frame_timing_facts
    rotation_deg: int  # clockwise rotation the player applies for display (container metadata)
    exposure_s: float | None  # from the container's metadata, where it carries one
    ids_seen: list[int] = field(default_factory=list)
    rest_samples: int = 0  # scanned frames before the first tag moved
    rest_end_tau_s: float | None = None  # last still sample, camera clock, s
    moved: bool = False  # a tag moved within the scanned seconds
    table_score: dict[int, float] = field(default_factory=dict)  # > 0: table, < 0: face (deg)
    plane_separation_deg: float | None = None


@dataclass
class InitProposal:
    """Everything `init` proposes for a campaign."""

    cameras: list[CameraScan]
    tag_family: str | None
    family_scores: dict[str, tuple[int, float]]
    reference_ids: list[int]
    tracked_ids: list[int]
    unclassified_ids: list[int]
    sync_method: str
    sync_offsets_s: dict[str, float]
    rest_window_s: tuple[float, float] | None
    warnings: list[str]


def parse_shutter_s(text) -> float | None:
    """A shutter time from a metadata value: ``"1/250"``, ``"0.004"``, ``"0.004 s"``; None if not one."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*/\s*(\d+(?:\.\d+)?)\s*s?\s*", str(text))
    if m:
        den = float(m.group(2))
        x = float(m.group(1)) / den if den > 0 else float("nan")
    else:
        m = re.fullmatch(r"\s*(\d+(?:\.\d+)?(?:[eE]-?\d+)?)\s*s?\s*", str(text))
        x = float(m.group(1)) if m else float("nan")
    return x if math.isfinite(x) and 0 < x < 1.0 else None


def display_up_vector(rotation_cw_deg: float) -> np.ndarray:
    """The displayed image's up direction in the stored frame's pixel axes (x right, y down), (2,).

    A player rotates the stored frame clockwise by ``rotation_cw_deg`` for display (a phone
    held upright stores 90); shakecam works on stored frames, so "up" is rotated back.
    """
    a = math.radians(rotation_cw_deg)
    return np.array([-math.sin(a), -math.cos(a)])


def _container_facts(path: Path) -> tuple[int, float | None]:
    """(clockwise display rotation, deg; shutter time from the metadata, s, or None)."""
    import av

    rotation = 0
    exposure = None
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        meta = {**dict(container.metadata), **dict(stream.metadata)}
        for frame in container.decode(stream):
            # PyAV >= 14: the display matrix's counter-clockwise rotation, on every decoded frame
            ccw = getattr(frame, "rotation", None)
            if ccw:
                rotation = int(-ccw) % 360
            break
        if not rotation and "rotate" in meta:  # older FFmpeg: the MOV "rotate" tag, clockwise
            try:
                rotation = int(float(meta["rotate"])) % 360
            except ValueError:
                pass
        for key, value in sorted(meta.items()):
            if any(w in key.lower() for w in ("exposure", "shutter")):
                exposure = parse_shutter_s(value)
                if exposure is not None:
                    break
    return rotation, exposure


def _scan_frames(path: Path, times_s: np.ndarray, tau0_s: float) -> list[tuple[int, float, np.ndarray]]:
    """(frame index, tau s, gray) of every SCAN_EVERY_FRAMES-th frame of the SCAN_SECONDS from tau0_s."""
    k0 = int(np.searchsorted(times_s, tau0_s - 1e-9, side="left"))
    k1 = int(np.searchsorted(times_s, tau0_s + SCAN_SECONDS, side="left"))
    if k1 <= k0:
        return []
    return [(k, float(times_s[k]), g) for k, g in iter_gray_frames(path, k0, k1) if (k - k0) % SCAN_EVERY_FRAMES == 0]


def choose_tag_family(frames: list[np.ndarray], families=KNOWN_FAMILIES) -> tuple[str | None, dict]:
    """The family that decodes the most tags (then the largest total decision margin) on ``frames``.

    Detections are the ones :func:`shakecam.detect.detect_frame` keeps (its hamming, margin and
    quad checks: false decodes of a wrong family rarely pass them). Families in
    :data:`SLOW_FAMILIES` are tried only when the others find nothing. Returns (family or None,
    {family: (detections, summed margin)}).
    """
    scores: dict[str, tuple[int, float]] = {}

    def score(fams):
        for fam in fams:
            cfg = DetectorConfig(family=fam, subpixel="none")
            obs = [o for g in frames for o in detect_frame(g, cfg, quad_decimate=INIT_QUAD_DECIMATE)]
            scores[fam] = (len(obs), float(sum(o.decision_margin for o in obs)))

    score([f for f in families if f not in SLOW_FAMILIES])
    if not any(n for n, _ in scores.values()):
        score([f for f in families if f in SLOW_FAMILIES])
    best = max(scores, key=lambda f: (scores[f][0], scores[f][1], -list(families).index(f)), default=None)
    if best is None or scores[best][0] == 0:
        return None, scores
    return best, scores


def tag_normal(corners_px: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Unit normal (3,) of a tag's plane in camera axes, pointing to the camera, from its 4 corners (4, 2) px.

    IPPE (tag size 1: only the direction is used). None where the two IPPE solutions fit about
    equally well (:data:`IPPE_AMBIGUOUS_FACTOR`): then the corners cannot tell the tilt's sign.
    """
    ok, rvecs, tvecs, errs = cv2.solvePnPGeneric(
        _TAG_MODEL.reshape(-1, 1, 3), np.asarray(corners_px, float).reshape(-1, 1, 2), K, None,
        flags=cv2.SOLVEPNP_IPPE_SQUARE)
    if not ok or not len(rvecs):
        return None
    errs = np.asarray(errs, float).ravel()
    order = np.argsort(errs)
    if len(errs) > 1 and errs[order[1]] <= IPPE_AMBIGUOUS_FACTOR * errs[order[0]]:
        return None
    r, t = rvecs[order[0]], tvecs[order[0]]
    n = cv2.Rodrigues(r)[0][:, 2]
    if float(n @ np.ravel(t)) > 0:  # point it towards the camera (the camera sits at the origin)
        n = -n
    return n / np.linalg.norm(n)


def split_planes(normals: dict[int, np.ndarray], up_cam: np.ndarray) -> tuple[dict[int, float], float | None]:
    """Two plane clusters of tag normals; the table is the one facing most nearly up.

    2-means on the unit normals (started from the most and the least upward one). Returns
    ({tag id: score deg, > 0 table, < 0 face: the angle to the face cluster's mean normal
    minus that to the table's}, the angle between the two clusters' means, deg), or ({}, sep)
    when the clusters are closer than :data:`MIN_PLANE_SEPARATION_DEG` (one plane seen).
    """
    ids = sorted(normals)
    if len(ids) < 2:
        return {}, None
    N = np.array([normals[i] for i in ids])
    up = N @ up_cam
    means = np.array([N[int(np.argmax(up))], N[int(np.argmin(up))]])
    labels = None
    for _ in range(20):
        new = np.argmax(N @ means.T, axis=1)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        for j in (0, 1):
            if np.any(labels == j):
                m = N[labels == j].sum(axis=0)
                means[j] = m / np.linalg.norm(m)
    sep = math.degrees(math.acos(float(np.clip(means[0] @ means[1], -1.0, 1.0))))
    if sep < MIN_PLANE_SEPARATION_DEG or len(set(labels.tolist())) < 2:
        return {}, sep
    table, face = (0, 1) if means[0] @ up_cam >= means[1] @ up_cam else (1, 0)
    ang = np.degrees(np.arccos(np.clip(N @ means.T, -1.0, 1.0)))  # (n, 2)
    return {i: float(ang[k, face] - ang[k, table]) for k, i in enumerate(ids)}, sep


def _scan_camera(scan: CameraScan, frames, family: str) -> None:
    """Detect the tags of the scanned frames: ids seen, the still span, each tag's plane vote."""
    cfg = DetectorConfig(family=family)
    per_frame = [(tau, {o.tag_id: o for o in detect_frame(g, cfg, quad_decimate=INIT_QUAD_DECIMATE)})
                 for _, tau, g in frames]
    scan.ids_seen = sorted({i for _, obs in per_frame for i in obs})
    first: dict[int, np.ndarray] = {}
    still = []
    for tau, obs in per_frame:
        moved = False
        for i, o in obs.items():
            c = np.array([o.u, o.v])
            if i not in first:
                first[i] = c
            elif np.hypot(*(c - first[i])) > STATIC_MAX_PX:
                moved = True
        if moved:
            scan.moved = True
            break
        still.append((tau, obs))
    scan.rest_samples = len(still)
    scan.rest_end_tau_s = still[-1][0] if still else None
    # each tag's corners averaged over the still samples: one normal per tag
    corners: dict[int, list[np.ndarray]] = {}
    for _, obs in still:
        for i, o in obs.items():
            corners.setdefault(i, []).append(o.corners)
    w, h = scan.info.width, scan.info.height
    # approximate camera: focal length ~ the image width (a 53 deg horizontal view), centre of the
    # image; the plane normals only need to be right to a few degrees
    f = float(max(w, h) if scan.rotation_deg % 180 else w)
    K = np.array([[f, 0.0, (w - 1) / 2], [0.0, f, (h - 1) / 2], [0.0, 0.0, 1.0]])
    up2 = display_up_vector(scan.rotation_deg)
    up_cam = np.array([up2[0], up2[1], 0.0])
    normals = {}
    for i, cs in corners.items():
        n = tag_normal(np.mean(cs, axis=0), K)
        if n is not None:
            normals[i] = n
    scan.table_score, scan.plane_separation_deg = split_planes(normals, up_cam)


def _audio_offsets(scans: list[CameraScan], warnings: list[str]) -> dict[str, float]:
    """Each camera's start on the reference (first) camera's clock from the audio, s (0 for the reference)."""
    from .params import SyncParams
    from .sync import estimate_audio_sync
    from .video import read_audio

    sp = SyncParams()
    ref = scans[0]
    offsets = {ref.name: 0.0}
    ref_audio = read_audio(ref.video)
    shortest = min(s.info.n_frames / s.info.fps for s in scans)
    window_s = float(min(sp.audio_window_s, max(1.0, shortest / 6.0)))  # as the sync step does
    for s in scans[1:]:
        try:
            audio = read_audio(s.video)
            est = estimate_audio_sync(ref_audio.samples, ref_audio.rate_hz, ref_audio.start_s, audio.samples,
                                      audio.rate_hz, audio.start_s, max_offset_s=sp.max_offset_s, window_s=window_s)
        except (CampaignError, ValueError) as exc:  # an undecodable or too short soundtrack: no offset
            warnings.append(f"camera {s.name}: no audio offset ({exc}); its rest span is taken as if it started "
                            f"with {ref.name}")
            offsets[s.name] = 0.0
            continue
        if est.confidence < MIN_SYNC_CONFIDENCE:
            warnings.append(f"camera {s.name}: the audio does not place it on {ref.name}'s clock (confidence "
                            f"{est.confidence:.2f}); its rest span is taken as if it started with {ref.name}")
            offsets[s.name] = 0.0
        else:
            offsets[s.name] = float(est.offset_s)
    return offsets


def propose_campaign(videos: list[str | Path], tag_family: str | None = None) -> InitProposal:
    """Probe and scan the videos (cameras cam1, cam2, ... in this order) and propose a campaign."""
    if not videos:
        raise CampaignError("(command line)", "VIDEO", "at least one video is required")
    warnings: list[str] = []
    scans, frames, times_of = [], {}, {}
    for j, v in enumerate(videos, start=1):
        path = Path(v)
        info = probe_video(path)
        times, _ = frame_start_times_s(path)
        timing = frame_timing_facts(times, info.fps)
        rotation, exposure = _container_facts(path)
        scan = CameraScan(f"cam{j}", path, info, timing, rotation, exposure)
        if timing["n_dropped_frames"]:
            warnings.append(f"camera {scan.name}: {timing['n_dropped_frames']} dropped frames (shakecam uses the "
                            "container's frame times)")
        if timing["variable_frame_rate"]:
            warnings.append(f"camera {scan.name}: variable frame rate (frame intervals "
                            f"{timing['frame_interval_min_s']:.4f}-{timing['frame_interval_max_s']:.4f} s): lock "
                            "the frame rate where the camera allows it")
        if rotation:
            warnings.append(f"camera {scan.name}: the file asks players to rotate it by {rotation} deg; shakecam "
                            "works on the stored frames (calibrate from a clip filmed the same way)")
        scans.append(scan)
        times_of[scan.name] = times
    # several cameras, some without audio: auto (audio where both have it, the table motion elsewhere)
    sync_method = ("none" if len(scans) < 2 else "audio" if all(s.info.has_audio for s in scans) else "auto")
    offsets = {s.name: 0.0 for s in scans}
    if sync_method == "audio":
        offsets = _audio_offsets(scans, warnings)
    elif sync_method == "auto":
        warnings.append(f"no audio in {', '.join(s.name for s in scans if not s.info.has_audio)}: the rest window "
                        "is proposed as if every camera started together; check it against each video")
    # the scanned seconds start when the last camera has started (on the reference clock)
    all_start = max(offsets.values())
    for s in scans:
        frames[s.name] = _scan_frames(s.video, times_of[s.name], all_start - offsets[s.name])
        if not frames[s.name]:
            warnings.append(f"camera {s.name}: the video ends before the other cameras have started")
    if tag_family is None:
        trial = [g for s in scans for _, _, g in frames[s.name][:FAMILY_TRIAL_FRAMES]]
        tag_family, family_scores = choose_tag_family(trial)
    else:
        if tag_family not in KNOWN_FAMILIES:
            raise CampaignError("(command line)", "--tag-family", f"unknown tag family {tag_family!r}; known: "
                                f"{', '.join(KNOWN_FAMILIES)}")
        family_scores = {}
    if tag_family is None:
        warnings.append(f"no tag of any family was decoded in the first {FAMILY_TRIAL_FRAMES} scanned frames")
        return InitProposal(scans, None, family_scores, [], [], [], sync_method, offsets, None, warnings)
    for s in scans:
        _scan_camera(s, frames[s.name], tag_family)
        if s.plane_separation_deg is not None and not s.table_score:
            warnings.append(f"camera {s.name}: its tags lie on one plane (clusters {s.plane_separation_deg:.0f} deg "
                            "apart): it does not tell reference from tracked tags")
        if not s.moved:
            warnings.append(f"camera {s.name}: no tag moved in the {SCAN_SECONDS:g} s scanned; the rest window may "
                            "extend further")
    del frames

    # votes of every camera, summed: > 0 table (reference), < 0 face (tracked)
    seen = sorted({i for s in scans for i in s.ids_seen})
    total = {i: sum(s.table_score.get(i, 0.0) for s in scans) for i in seen}
    voted = {i for s in scans for i in s.table_score}
    reference = [i for i in seen if i in voted and total[i] > 0]
    tracked = [i for i in seen if i in voted and total[i] < 0]
    unclassified = [i for i in seen if i not in reference and i not in tracked]

    rest = None
    if all(s.rest_samples >= MIN_REST_SAMPLES for s in scans):  # all cameras still at the scan's start
        step = {s.name: SCAN_EVERY_FRAMES / s.info.fps for s in scans}
        lo = all_start + REST_START_MARGIN_S
        hi = min(offsets[s.name] + s.rest_end_tau_s - (step[s.name] if s.moved else 0.0) for s in scans)
        if hi > lo:
            rest = (round(lo, 3), round(hi, 3))
        else:
            warnings.append("the cameras' still spans do not overlap on the reference clock")
    else:
        warnings.append("tags moved within the first scanned frames: no rest window at the start")
    return InitProposal(scans, tag_family, family_scores, reference, tracked, unclassified, sync_method, offsets,
                        rest, warnings)


def _q(text: str) -> str:
    """A YAML double-quoted scalar (JSON's escaping is valid YAML)."""
    return json.dumps(str(text))


def _ids(ids) -> str:
    return "[" + ", ".join(str(i) for i in ids) + "]"


def campaign_yaml_text(p: InitProposal, campaign_dir: str | Path, name: str) -> str:
    """campaign.yaml for the proposal: every field filled or PLACEHOLDER with a comment saying how."""
    campaign_dir = Path(campaign_dir)
    T = PLACEHOLDER
    L = ["# Scaffolded by `shakecam init` from the videos below (docs/filming.md).",
         f"# Every {T} must be replaced before `shakecam validate` accepts this file (it lists them all);",
         "# the comment beside each says what to give and how. Proposals (ids, rest window) are worth a check.",
         f"name: {name}"]
    if p.tag_family:
        n, m = p.family_scores.get(p.tag_family, (None, None))
        why = f" (decoded {n} tags, the most of any family, in the first frames)" if n else ""
        L.append(f"tag_family: {p.tag_family}  # guessed{why}")
    else:
        L.append(f"tag_family: {T}  # no tag decoded in the first frames: one of the families pupil-apriltags knows")
    L.append(f"tag_size_mm: {T}  # edge of the tag's outer black square, mm: measure the printed tag with a rule "
             "(the only length scale of a surveyed reference)")
    L.append("cameras:")
    for s in p.cameras:
        i = s.info
        rel = os.path.relpath(Path(s.video).resolve(), campaign_dir.resolve())
        t = s.timing
        timing = ("constant frame rate" if not t["variable_frame_rate"] and not t["n_dropped_frames"] else
                  f"{t['n_dropped_frames']} dropped frames, variable frame rate: {t['variable_frame_rate']}")
        L += [f"  {s.name}:",
              f"    # {i.width}x{i.height} px, {i.fps:.3f} fps, {i.n_frames} frames, {timing}, "
              f"audio: {'yes' if i.has_audio else 'no'}, display rotation: {s.rotation_deg} deg",
              f"    # tags seen in the {SCAN_SECONDS:g} s scanned: {' '.join(map(str, s.ids_seen)) or 'none'}",
              f"    video: {_q(rel)}  # relative to this folder (not copied)",
              f"    intrinsics:  # run `shakecam calibrate BOARD_CLIP --board charuco|checkerboard ... "
              f"--campaign {_q(str(campaign_dir))} --camera {s.name}` (docs/calibration.md): it writes this block",
              f"      fx: {T}  # focal length, px (unknown from the video)",
              f"      fy: {T}",
              f"      cx: {(i.width - 1) / 2:g}  # the image centre until calibrated",
              f"      cy: {(i.height - 1) / 2:g}",
              f"      distortion: {T}  # [k1, k2, p1, p2, k3] from the calibration; [0, 0, 0, 0, 0] only for a "
              "lens without distortion",
              f"      image_size: [{i.width}, {i.height}]  # the video's: intrinsics must hold for it"]
        if s.exposure_s is not None:
            L.append(f"    exposure_s: {s.exposure_s:g}  # from the container's metadata")
        else:
            L.append(f"    exposure_s: {T}  # shutter time, s (the camera's setting, e.g. 1/500 -> 0.002; not in "
                     "the container); write estimate (or delete the line) if unknown: the blur of the fastest tags gives it "
                     "(docs/camera-timing.md)")
        L.append(f"    rolling_shutter_readout_s: {T}  # top-to-bottom readout, s (0 for a global shutter; phones "
                 "~0.01-0.03); write estimate (or delete the line) if unknown: the tags' timing by image row against "
                 "another camera gives it (docs/camera-timing.md)")
    ref = p.cameras[0].name
    L.append("sync:")
    L.append(f"  reference: {ref}  # the clock every result is expressed on")
    if p.sync_method == "audio":
        L.append("  method: audio  # every video has its own audio track")
    elif len(p.cameras) == 1:
        L.append("  method: none  # one camera: nothing to synchronise")
    else:
        no_audio = [s.name for s in p.cameras if not s.info.has_audio]
        L.append(f"  method: auto  # no audio in {', '.join(no_audio)}: those cameras are synchronised from the "
                 "table motion they see (docs/sync.md; better still: film with audio and a clap)")
    if p.rest_window_s is not None:
        L.append(f"rest_window_s: [{p.rest_window_s[0]:g}, {p.rest_window_s[1]:g}]  # on {ref}'s clock: every "
                 f"tag still in every camera (the first {SCAN_SECONDS:g} s all cameras record, every {SCAN_EVERY_FRAMES}th "
                 "frame)")
    else:
        L.append(f"rest_window_s: {T}  # [start, end] s on {ref}'s clock while the structure is at rest "
                 "(none found at the start of the videos)")
    votes = "; ".join(f"{s.name} " + (f"planes {s.plane_separation_deg:.0f} deg apart" if s.table_score
                                      else "no vote") for s in p.cameras)
    L.append("# Reference tags: the tags on the plane seen most from above (the table), assuming cameras look at")
    L.append(f"# the structure from the side and above ({votes}).")
    if p.unclassified_ids:
        L.append(f"# Not classified (not seen at rest, or no camera could tell): {_ids(p.unclassified_ids)}")
    if len(p.cameras) >= 2 and len(p.reference_ids) >= MIN_SURVEYED_REFERENCE_TAGS:
        L.append(f"reference_tags: {_ids(p.reference_ids)}  # ids only: surveyed from the video (docs/survey.md)")
    elif p.reference_ids:
        L.append("reference_tags:  # one camera (or < 3 tags) cannot survey: world centre [x, y, z] mm of each at rest")
        L += [f"  \"{i}\": {T}" for i in p.reference_ids]
    else:
        L.append(f"reference_tags: {T}  # the ids of the tags fixed to the table (none proposed)")
    L.append("# Tracked tags: levels unknown from a structure at rest: give each its storey (0 = the base on the "
             "table)")
    if p.tracked_ids:
        L.append("tracked_tags:")
        L += [f"  \"{i}\": {{label: T{i}, level: {T}}}" for i in p.tracked_ids]
    else:
        L.append(f"tracked_tags: {T}  # id: {{label: ..., level: N}} of the tags on the structure (none proposed)")
    if not (len(p.cameras) >= 2 and len(p.reference_ids) >= MIN_SURVEYED_REFERENCE_TAGS):
        L.append(f"motion_plane: {T}  # {{point: [x, y, z], normal: [nx, ny, nz]}} mm: the plane the tracked tags "
                 "move in")
    else:
        L.append("# motion_plane: left out: estimated from the tracked tags at rest (docs/survey.md)")
    for w in p.warnings:
        L.append(f"# warning: {w}")
    return "\n".join(L) + "\n"


def init_campaign(videos: list[str | Path], out_dir: str | Path, name: str | None = None,
                  tag_family: str | None = None, overwrite: bool = False) -> tuple[Path, InitProposal]:
    """Write ``out_dir/campaign.yaml`` (atomically) scaffolded from ``videos``; returns (its path, the proposal)."""
    from .io import atomic_path

    out_dir = Path(out_dir)
    file = out_dir / "campaign.yaml"
    if file.exists() and not overwrite:
        raise CampaignError(file, None, "already exists (pass --force to replace it)")
    name = name or _NAME_RE.sub("-", out_dir.resolve().name).strip("-") or "campaign"
    if _NAME_RE.search(name):
        raise CampaignError("(command line)", "--name", f"must match [A-Za-z0-9._-]+, got {name!r}")
    proposal = propose_campaign(videos, tag_family)
    text = campaign_yaml_text(proposal, out_dir, name)
    with atomic_path(file) as tmp:
        tmp.write_text(text)
    return file, proposal
