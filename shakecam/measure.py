"""From detections, poses and clocks to displacements (paper section 3.1, Eq. 6-8).

- camera pose from the reference tags in the rest window (PnP),
- the table's motion as each camera sees it (used to refine the sync),
- single-view displacement: the ray through the tag centre meets the motion plane,
- multi-view displacement: DLT triangulation for every camera pair and for all
  cameras, on the reference camera's time stamps (the other cameras' image tracks
  are interpolated in time to those instants; cameras are not frame-locked).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import clocks
from .campaign import Campaign
from .dynamics import second_difference
from .geometry import CameraModel, project_points, ray_plane_intersection, solve_pose, triangulate_dlt

log = logging.getLogger(__name__)

__all__ = [
    "PoseFit",
    "fit_pose",
    "table_motion",
    "single_view_displacement",
    "multi_view_displacement",
    "reference_grid",
    "exposure_corrected",
    "segment_offsets",
    "with_segment_offsets",
    "interpolate_track",
    "nearest_sample",
    "view_names",
]


@dataclass
class PoseFit:
    """A camera's pose from its reference tags in the rest window."""

    camera: CameraModel
    rms_px: float
    residuals_px: dict[int, float]
    n_tags: int
    n_frames: int


def fit_pose(det: pd.DataFrame, in_rest: np.ndarray, reference_tags: dict[int, np.ndarray], K, dist,
             *, camera_name: str = "?", model: str = "pinhole") -> PoseFit:
    """Solve one camera's pose from the median image position of each reference tag at rest.

    det: detections of one camera (tag_id, u, v, frame); in_rest: (len(det),) bool, the rows
    whose time lies in the rest window. model: the lens model of ``dist`` ("pinhole" | "fisheye").
    """
    rest = det[in_rest & det["tag_id"].isin(list(reference_tags)).to_numpy()]
    med = rest.groupby("tag_id")[["u", "v"]].median()
    ids = [int(i) for i in med.index]
    if len(ids) < 4:
        raise ValueError(
            f"camera {camera_name}: only {len(ids)} reference tags detected in the rest window "
            f"(need >= 4); check rest_window_s and the sync"
        )
    world = np.array([reference_tags[i] for i in ids], dtype=float)
    uv = med.to_numpy(float)
    res = solve_pose(world, uv, K, dist, model=model)
    residuals = {i: float(r) for i, r in zip(ids, np.asarray(res.residuals_px))}
    return PoseFit(res.camera, float(res.rms_px), residuals, len(ids), int(rest["frame"].nunique()))


def table_motion(det: pd.DataFrame, times_s: np.ndarray, in_rest: np.ndarray, camera: CameraModel,
                 reference_tags: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The table's X displacement per frame, from the reference tags on its top.

    Each tag's ray meets the horizontal plane through its rest centre; its rest position
    (median in the rest window) is removed; tags are averaged per frame.
    Returns (times_s (F,), x_mm (F,)), times = mean of the tags' time stamps in that frame.
    """
    det = det.assign(_t=np.asarray(times_s, float), _rest=np.asarray(in_rest, bool))
    parts = []
    for tid, world in reference_tags.items():
        d = det[det["tag_id"] == tid]
        if len(d) == 0:
            continue
        xyz = ray_plane_intersection(d[["u", "v"]].to_numpy(float), camera, np.asarray(world, float),
                                     np.array([0.0, 0.0, 1.0]))
        rest = d["_rest"].to_numpy()
        if rest.sum() == 0:
            continue
        x = xyz[:, 0] - np.median(xyz[rest, 0])
        parts.append(pd.DataFrame({"frame": d["frame"].to_numpy(), "t": d["_t"].to_numpy(), "x": x}))
    if not parts:
        return np.empty(0), np.empty(0)
    allp = pd.concat(parts)
    g = allp.groupby("frame").agg(t=("t", "mean"), x=("x", "mean"), n=("x", "size"))
    g = g[g["n"] >= 2]
    return g["t"].to_numpy(), g["x"].to_numpy()


def _rest_offsets(xyz: np.ndarray, t: np.ndarray, tag: np.ndarray, rest_window_s) -> np.ndarray:
    """Per-row rest position (median over that tag's samples in the rest window; NaN if none)."""
    out = np.full_like(xyz, np.nan)
    in_rest = (t >= rest_window_s[0]) & (t <= rest_window_s[1])
    for tid in np.unique(tag):
        m = tag == tid
        r = m & in_rest & np.all(np.isfinite(xyz), axis=1)
        if r.sum():
            out[m] = np.median(xyz[r], axis=0)
    return out


def exposure_corrected(det: pd.DataFrame, exposure_s: float) -> pd.DataFrame:
    """Image positions at mid-exposure from the exposure-averaged ones a frame records.

    A frame integrates light over the shutter time ``T``, so a tag's detected position
    is (to first order) its mean position over the exposure,
    ``u_bar = u + T^2 / 24 u'' + O(T^4)``: at a peak of a 5.5 Hz oscillation and a
    1/165 s shutter that is ``(omega T)^2 / 24`` = 0.18 % of the amplitude towards zero,
    0.1 mm at the roof of the demo, where the truth (and every other camera's time
    stamp) is the mid-exposure position. ``u''`` is the three-point second difference of
    the tag's own track on the reference clock, on runs of consecutive frames (a row
    with a missing neighbour frame is left as recorded); its noise gain is
    ``sqrt(6) T^2 / (24 dt^2)``, ~1 % at 60 fps, and it sees 97 % of the curvature of a
    5.5 Hz motion at 60 fps. Near a zero crossing, where blur is largest, ``u'' ~ 0``
    and nothing changes.

    det: one camera's detections (tag_id, frame, time_s, u, v). Returns a copy with u, v
    corrected (``T <= 0``: unchanged).
    """
    if not exposure_s > 0 or len(det) < 3:
        return det
    out = det.copy()
    u = out[["u", "v"]].to_numpy(float).copy()
    frame = out["frame"].to_numpy()
    t = out["time_s"].to_numpy(float)
    for _, idx in out.groupby("tag_id", sort=False).indices.items():
        idx = idx[np.argsort(frame[idx], kind="stable")]
        if idx.size < 3:
            continue
        f, ti = frame[idx], t[idx]
        ok = (np.diff(f)[:-1] == 1) & (np.diff(f)[1:] == 1) & (np.diff(ti)[:-1] > 0) & (np.diff(ti)[1:] > 0)
        if not ok.any():
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = second_difference(ti, u[idx].T).T[1:-1]
        m = idx[1:-1][ok]
        u[m] = u[m] - exposure_s ** 2 / 24.0 * curv[ok]
    out[["u", "v"]] = u
    return out


def single_view_displacement(det: pd.DataFrame, camera: CameraModel, view: str, plane_point, plane_normal,
                             rest_window_s) -> pd.DataFrame:
    """Displacement of each tracked tag seen by one camera, in the motion plane.

    det: one camera's detections of tracked tags with time_s on the reference clock.
    Returns rows time_s, tag_id, view, x_mm, y_mm, z_mm, source="measured".
    """
    if len(det) == 0:
        return _empty_displacement()
    xyz = ray_plane_intersection(det[["u", "v"]].to_numpy(float), camera, np.asarray(plane_point, float),
                                 np.asarray(plane_normal, float))
    t = det["time_s"].to_numpy(float)
    tag = det["tag_id"].to_numpy()
    d = xyz - _rest_offsets(xyz, t, tag, rest_window_s)
    out = pd.DataFrame({"time_s": t, "tag_id": tag.astype("int64"), "view": view,
                        "x_mm": d[:, 0], "y_mm": d[:, 1], "z_mm": d[:, 2], "source": "measured",
                        "n_views": np.int64(1)})
    if "source" in det.columns:  # which detection method found the tag (raw, deconv, ...)
        out["detection_source"] = det["source"].to_numpy()
    return out.dropna(subset=["x_mm"]).reset_index(drop=True)


#: a later segment's offset of a tag is a difference of two medians (that segment's and the rest
#: segment's), each over at least this many samples of the tag read by both cameras
MIN_ALIGN_SAMPLES = 20


def segment_offsets(tracks: dict[str, pd.DataFrame], cameras: dict[str, CameraModel], moved: dict,
                    plane_point, plane_normal, max_gap_frames: int = 1) -> dict[str, dict[int, dict[int, np.ndarray]]]:
    """Per tag, how far a moved camera's later segments, read in its rest pose, sit from where the
    cameras that never moved put the tag: camera -> {segment index: {tag: (du, dv) px}}.

    A later segment's pixels are read in the rest pose through a turn about the camera's centre
    (shakecam.camera_motion.in_rest_pose_pixels), and the turn maps through the campaign's
    intrinsics: their errors (a principal point 2 px off) move each tag's image by a few hundredths
    of a pixel, its own amount (the turn's lever arm from the reference tags to the roof), which is
    a constant offset of that tag's displacement through the rest of the record (the bump scenario's
    roof: +0.05 mm in cam2 after a 2 px knock). An unmoved camera sees the same tag: its pixels,
    read in time at the moved camera's instants (6-point, :func:`interpolate_track`) and put on the
    motion plane, project into the moved camera's rest pose; the residual's median over a later
    segment less its median over the rest segment is the offset the turn left (the static
    differences between the two cameras, their own poses', the plane's, cancel in the difference).
    tracks: camera -> tracked-tag detections (tag_id, frame, time_s, u, v) in each camera's rest
    pose; moved: camera -> shakecam.camera_motion.CameraMotion, None for a camera that never moved.
    Several unmoved cameras: the mean of their offsets. A tag with too few samples read by both in
    either segment (:data:`MIN_ALIGN_SAMPLES`), or no unmoved camera: no offset.
    """
    pp, pn = np.asarray(plane_point, float), np.asarray(plane_normal, float)
    still = [o for o in tracks if moved.get(o) is None]
    out: dict[str, dict[int, dict[int, np.ndarray]]] = {}
    for name, motion in moved.items():
        if motion is None or name not in tracks or not still:
            continue
        rest_seg = [i for i, s in enumerate(motion.segments) if not np.any(s.rotation)]
        if len(rest_seg) != 1:
            continue
        base = rest_seg[0]
        d = tracks[name]
        for tid, b in d.groupby("tag_id", sort=True):
            b = b.sort_values("time_s", kind="stable")
            seg = motion.frame_segment(b["frame"].to_numpy())
            uv_b = b[["u", "v"]].to_numpy(float)
            per_still = []
            for o in still:
                a = tracks[o]
                a = a[a["tag_id"] == tid].sort_values("time_s", kind="stable")
                if len(a) < 2:
                    continue
                uv_o, order, _ = interpolate_track(a["time_s"].to_numpy(float), a["frame"].to_numpy(),
                                                   a[["u", "v"]].to_numpy(float), b["time_s"].to_numpy(float),
                                                   max_gap_frames, return_order=True)
                pred = project_points(ray_plane_intersection(uv_o, cameras[o], pp, pn), cameras[name])
                r = uv_b - pred
                ok = (order >= 6) & np.all(np.isfinite(r), axis=1)
                at_base = ok & (seg == base)
                if at_base.sum() < MIN_ALIGN_SAMPLES:
                    continue
                r0 = np.median(r[at_base], axis=0)
                per_still.append({i: np.median(r[ok & (seg == i)], axis=0) - r0 for i in range(len(motion.segments))
                                  if i != base and (ok & (seg == i)).sum() >= MIN_ALIGN_SAMPLES})
            for i in sorted({i for p in per_still for i in p}):
                offs = [p[i] for p in per_still if i in p]
                out.setdefault(name, {}).setdefault(i, {})[int(tid)] = np.mean(offs, axis=0)
    return out


def with_segment_offsets(track: pd.DataFrame, motion, offsets: dict[int, dict[int, np.ndarray]]) -> pd.DataFrame:
    """One moved camera's tracked-tag detections with each later segment's offsets
    (:func:`segment_offsets`) taken off its tags' pixels; a copy."""
    out = track.copy()
    seg = motion.frame_segment(out["frame"].to_numpy())
    tag = out["tag_id"].to_numpy()
    uv = out[["u", "v"]].to_numpy(float).copy()
    for i, per_tag in offsets.items():
        for tid, off in per_tag.items():
            m = (seg == i) & (tag == tid)
            uv[m] -= off
    out[["u", "v"]] = uv
    return out


EXACT_ORDER = 99  # interpolate_track's order for a query on a sample (no interpolation)
# a tag centre's localisation noise (px), sharp to blurred (~0.05-0.15 px): the scale of the
# DLT row weights of interpolated coordinates
DETECTION_NOISE_PX = 0.1


def nearest_sample(t_s: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index (M,) of the nearest of the increasing times ``t_s`` (at least 2) to each of ``t`` (M,),
    and the distance ``|t - t_s[k]|`` (M,), s."""
    j = np.clip(np.searchsorted(t_s, t), 1, len(t_s) - 1)
    left = np.abs(t - t_s[j - 1]) <= np.abs(t_s[j] - t)
    k = np.where(left, j - 1, j)
    return k, np.abs(t - t_s[k])


def interpolate_track(t_s: np.ndarray, frame: np.ndarray, uv: np.ndarray, t_query: np.ndarray,
                      max_gap_frames: int = 1, return_order: bool = False):
    """Image positions of one tag at other instants, by 6-point (else 4-point, else linear) Lagrange interpolation.

    t_s (M,) increasing sample times on the reference clock, frame (M,) their frame numbers,
    uv (M, 2); t_query (Q,). A query is answered only between two samples at most
    ``max_gap_frames + 1`` frames apart (never extrapolated). The widest stencil whose
    samples exist on both sides, each within ``max_gap_frames + 1`` frames of the next, is
    used: 6 points, else 4, else the 2 neighbours (linear).

    Why 6 points: near resonance a view's track moves by ``omega dt`` ~ 0.6 rad per frame
    (5.5 Hz at 60 fps), where the 4-point rule attenuates a peak half-way between frames
    by 0.25 % (the 6-point rule by 0.02 %); the other cameras of a multi-view
    triangulation are read half-way between their frames, so the cubic rule's shrink
    was a -0.1..-0.25 % scale error of every multi-view displacement at the peaks.
    Returns (Q, 2) with NaN where no answer; with ``return_order`` also (Q,) the points of
    each answer's stencil (6, 4, 2: linear; :data:`EXACT_ORDER` on a sample; 0: none) and
    (Q, 2) the size of a 2- or 4-point answer's error, Lagrange's remainder with the derivative
    from the divided difference over the stencil and the next sample (for the linear rule the
    chord's sag ``(t - t_a)(t_b - t) |u''| / 2``; 0 for the other answers).
    """
    out = np.full((len(t_query), 2), np.nan)
    if len(t_s) < 2:
        if len(t_s) == 1:
            hit = np.isclose(t_query, t_s[0], atol=1e-9, rtol=0)
            out[hit] = uv[0]
        return (out, np.where(np.isfinite(out[:, 0]), EXACT_ORDER, 0), np.zeros_like(out)) if return_order else out
    M = len(t_s)
    i = np.searchsorted(t_s, t_query, side="right") - 1  # left neighbour
    ok = (i >= 0) & (i < M - 1)
    i0 = np.clip(i, 0, M - 2)
    i1 = i0 + 1
    step_ok = np.diff(frame) <= max_gap_frames + 1  # (M-1,): sample j to j+1 close enough
    ok &= step_ok[i0]
    ta, tb = t_s[i0], t_s[i1]
    w = np.where(tb > ta, (t_query - ta) / np.where(tb > ta, tb - ta, 1.0), 0.0)
    res = uv[i0] * (1 - w)[:, None] + uv[i1] * w[:, None]
    done = np.zeros(len(t_query), bool)
    stencil = np.full(len(t_query), 2, np.int64)
    for half in (3, 2):  # 6-point, then 4-point stencils around (i0, i1)
        nodes_i = i0[:, None] + np.arange(1 - half, half + 1)[None, :]  # (Q, 2 half)
        use = ~done & (nodes_i[:, 0] >= 0) & (nodes_i[:, -1] <= M - 1)
        ni = np.clip(nodes_i, 0, M - 1)
        use &= np.all(step_ok[np.clip(ni[:, :-1], 0, M - 2)], axis=1)
        nodes, vals = t_s[ni], uv[ni]  # (Q, P), (Q, P, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            L = np.ones(nodes.shape)
            for a in range(nodes.shape[1]):
                for b in range(nodes.shape[1]):
                    if a != b:
                        L[:, a] *= (t_query - nodes[:, b]) / (nodes[:, a] - nodes[:, b])
            val = np.einsum("qa,qac->qc", L, vals)
        use &= np.all(np.isfinite(val), axis=1)
        res = np.where(use[:, None], val, res)
        stencil[use] = 2 * half
        done |= use
    out[ok] = res[ok]
    # a query on a sample is that sample, whatever the gaps around it: the reference camera's own
    # detection on the frame before a gap (blur drops the next frames at resonance) was dropped from
    # every triangulation it belongs to, and a pair read the peak by another camera's linear chord
    # instead (1.3-1.5 mm off at the demo's roof without restoration)
    j, dist = nearest_sample(t_s, t_query)
    exact = dist < 1e-9
    out[exact] = uv[j[exact]]
    if not return_order:
        return out
    order = np.zeros(len(t_query), np.int64)
    order[ok] = stencil[ok]
    order[exact] = EXACT_ORDER
    # the error of a 2- or 4-point answer: Lagrange's remainder, prod(t - t_i) f^(P)(xi) / P!, with
    # f^(P) / P! the P-th divided difference over the stencil and its nearest other sample (for the
    # linear rule the chord's sag, (t - t_a)(t_b - t) |u''| / 2). The 6-point rule's is left at 0:
    # 0.02 % of the amplitude at 60 fps, 0.17 % at 30 fps (4 Hz), against 1.2 % for the 4-point rule
    err = np.zeros_like(out)
    for P, first in ((2, i0), (4, i0 - 1)):
        sel = order == P
        if not sel.any() or M < P + 1:
            continue
        lo = first[sel]
        # the extra node: the sample before the stencil, else the one after it
        lo = np.clip(np.where(lo >= 1, lo - 1, lo), 0, M - P - 1)
        nodes = lo[:, None] + np.arange(P + 1)[None, :]  # (S, P + 1), increasing
        tn, dd = t_s[nodes], uv[nodes].astype(float)  # (S, P + 1), (S, P + 1, 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(1, P + 1):  # Newton's divided differences, in place
                dd[:, :P + 1 - k] = (dd[:, 1:P + 2 - k] - dd[:, :P + 1 - k]) / (tn[:, k:] - tn[:, :P + 1 - k])[..., None]
            st = first[sel][:, None] + np.arange(P)[None, :]  # the stencil's own nodes
            w = np.abs(np.prod(t_query[sel][:, None] - t_s[st], axis=1))
            e = w[:, None] * np.abs(dd[:, 0])
        err[sel] = np.where(np.isfinite(e), e, 0.0)
    return out, order, err


def view_names(cameras: list[str]) -> list[tuple[str, tuple[str, ...]]]:
    """Multi-view combinations: every pair, and "all" when there are more than two cameras."""
    views = [("+".join(p), p) for p in itertools.combinations(cameras, 2)]
    if len(cameras) >= 2:
        views.append(("all", tuple(cameras)))  # with two cameras, "all" is the pair: kept so "all" always exists
    return views


def multi_view_displacement(tracks: dict[str, pd.DataFrame], cameras: dict[str, CameraModel],
                            grid: pd.DataFrame, rest_window_s, *, max_gap_frames: int = 1,
                            min_views: int = 2, max_interp_error_px: float | None = 0.2) -> pd.DataFrame:
    """DLT triangulation for every camera pair and for all cameras, on a common time grid.

    tracks: camera -> detections of tracked tags (tag_id, frame, time_s (reference clock), u, v).
    grid: rows (tag_id, time_s) at which to triangulate (the reference camera's time stamps).
    max_interp_error_px: a camera whose track is read at an instant by the 4-point or linear rule
    with an error estimate (:func:`interpolate_track`) above this (px) does not count in that
    instant's rows (None: every reading counts, weighted in views of 3+ cameras).
    Returns displacement rows (time_s, tag_id, view, x_mm, y_mm, z_mm, source, n_views,
    reprojection_px).
    """
    names = [c for c in cameras if c in tracks]
    if len(names) < 2:
        return _empty_displacement()
    rows = []
    for tid, g in grid.groupby("tag_id", sort=True):
        tq = g["time_s"].to_numpy(float)
        uv = np.full((len(names), len(tq), 2), np.nan)
        err_px = np.zeros((len(names), len(tq), 2))
        rest_px = np.full((len(names), 2), np.nan)  # each camera's median image position of the tag at rest
        for ci, cname in enumerate(names):
            d = tracks[cname]
            d = d[d["tag_id"] == tid].sort_values("time_s")
            if len(d) == 0:
                continue
            t_d, uv_d = d["time_s"].to_numpy(float), d[["u", "v"]].to_numpy(float)
            at_rest = (t_d >= rest_window_s[0]) & (t_d <= rest_window_s[1])
            if at_rest.any():
                rest_px[ci] = np.median(uv_d[at_rest], axis=0)
            uv[ci], _, err_px[ci] = interpolate_track(t_d, d["frame"].to_numpy(), uv_d, tq, max_gap_frames,
                                                      return_order=True)
            if max_interp_error_px is not None:
                # a chord across a peak (the track misses the frames on one side of the instant: blur at
                # resonance) is millimetres off, a cubic at a record's end at 30 fps a few tenths; in a
                # pair it is half the row, and in "all" beside one exact view it still sets the depth,
                # so such a reading does not count: the single views measure that instant at their own
                # stamps
                far = np.max(err_px[ci], axis=1) > float(max_interp_error_px)
                uv[ci][far] = np.nan
                err_px[ci][far] = 0.0
        for vname, members in view_names(names):
            idx = [names.index(m) for m in members]
            sub = uv[idx]
            seen = np.all(np.isfinite(sub), axis=2)  # (V, Q)
            need = len(idx) if vname != "all" else max(min_views, 2)
            keep = seen.sum(axis=0) >= need
            if not keep.any():
                continue
            # a coordinate read by linear interpolation (its track misses a frame next to the
            # instant) is off by up to A (omega dt)^2 / 8 at a peak (2.4 mm at the demo's roof),
            # along the image motion: with three views or more its DLT row weighs
            # 1 / sqrt(1 + (error / detection noise)^2). Not in a pair: there the row is the only
            # redundancy, and without it depth rests on the vertical parallax (the demo's cam1+cam2
            # went from 0.35 to 1.48 mm rms in 3D)
            wts = None
            if len(members) >= 3:
                wts = 1.0 / np.sqrt(1.0 + (err_px[idx][:, keep] / DETECTION_NOISE_PX) ** 2)
            xyz, nv, rms = triangulate_dlt(sub[:, keep], [cameras[m] for m in members], row_weights=wts)
            # The rest position under the same rays: the cameras' rest pixels triangulated with each
            # row's members and weights. With pose errors the rays do not meet, and where they cross
            # depends on which views see the tag and how much each weighs; during motion both change
            # (blur drops a view, interpolation reweighs one), and a rest point triangulated with
            # other weights left the crossing error in the displacement (the demo roof's "all" z:
            # 0.056 mm rms off the truth, 0.020 mm with this). Differenced under the same rays it
            # cancels to first order.
            rest = np.zeros_like(xyz)
            if np.all(np.isfinite(rest_px[idx])):
                rest_uv = np.where(seen[:, keep][..., None], rest_px[idx][:, None, :], np.nan)
                rest = triangulate_dlt(rest_uv, [cameras[m] for m in members], row_weights=wts)[0]
            xyz = xyz - rest
            rows.append(pd.DataFrame({"time_s": tq[keep], "tag_id": np.int64(tid), "view": vname,
                                      "X": xyz[:, 0], "Y": xyz[:, 1], "Z": xyz[:, 2],
                                      "n_views": np.asarray(nv, dtype="int64"), "reprojection_px": rms}))
    if not rows:
        return _empty_displacement()
    df = pd.concat(rows, ignore_index=True)
    out = []
    for vname, g in df.groupby("view", sort=False):
        xyz = g[["X", "Y", "Z"]].to_numpy()
        d = xyz - _rest_offsets(xyz, g["time_s"].to_numpy(), g["tag_id"].to_numpy(), rest_window_s)
        out.append(pd.DataFrame({"time_s": g["time_s"].to_numpy(), "tag_id": g["tag_id"].to_numpy(), "view": vname,
                                 "x_mm": d[:, 0], "y_mm": d[:, 1], "z_mm": d[:, 2], "source": "measured",
                                 "n_views": g["n_views"].to_numpy(), "reprojection_px": g["reprojection_px"].to_numpy()}))
    return pd.concat(out, ignore_index=True).dropna(subset=["x_mm"]).reset_index(drop=True)


def _empty_displacement() -> pd.DataFrame:
    return pd.DataFrame({"time_s": pd.Series(dtype=float), "tag_id": pd.Series(dtype="int64"),
                         "view": pd.Series(dtype=str), "x_mm": pd.Series(dtype=float),
                         "y_mm": pd.Series(dtype=float), "z_mm": pd.Series(dtype=float),
                         "source": pd.Series(dtype=str), "n_views": pd.Series(dtype="int64")})


def reference_grid(campaign: Campaign, tracks: dict[str, pd.DataFrame], infos: dict[str, dict]) -> pd.DataFrame:
    """(tag_id, frame, time_s): every frame of the reference camera, per tracked tag.

    The time is mid-exposure of the tag's row in the reference camera: its detected row
    where it was detected, else the row interpolated from its track (rolling shutter).
    """
    ref = campaign.sync_reference
    cam = campaign.cameras[ref]
    info = infos[ref]
    frames = np.arange(int(info["n_frames"]))
    tr = tracks[ref]
    rows = []
    for tid in campaign.tracked_tags:
        d = tr[tr["tag_id"] == tid]
        if len(d) >= 2:
            row = np.interp(frames, d["frame"].to_numpy(), d["v"].to_numpy())
        elif len(d) == 1:
            row = np.full(len(frames), float(d["v"].iloc[0]))
        else:
            row = np.full(len(frames), info["height"] / 2.0)
        tau = clocks.exposure_mid_tau_s(frames, row, clocks.frame_clock(info), cam.exposure_s, cam.rolling_shutter_readout_s,
                                        info["height"])
        rows.append(pd.DataFrame({"tag_id": np.int64(tid), "frame": frames, "time_s": tau}))
    return pd.concat(rows, ignore_index=True)
