"""A camera's rolling-shutter readout from its footage, where campaign.yaml leaves it out
(docs/camera-timing.md).

A phone reads its rows out over 10-30 ms; timed as a global shutter's, a tag at the top of the
image is stamped up to that much late against one at the bottom, and at the 0.1-2 m/s of a
structure near resonance that is 1-60 mm.

The time shift of each tag's track against the same tag in another camera (every tag both see:
the table's, each floor's) is ``c + readout * row / height`` when the camera's rows were timed as a
global shutter's: a straight line in the tag's row, whose slope is the readout the time stamps left
out (the intercept, the clock offset the sync step fitted on the table's rows, is a nuisance). A
weighted least-squares line through the tags' shifts gives it and its std
(shakecam.camera_timing.fit_readouts). Against a camera whose readout is not known either, both
slopes are fitted at once (each tag's row in each camera); where no camera's readout is known, the
table's tags, which move as one, are also compared within each camera (the rows of the table's
front and back).
"""

from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from . import clocks
from .camera_timing import ReadoutEstimate, fit_readouts
from .sync import motion_timing_error_s, refine_sync_with_motion

log = logging.getLogger(__name__)

__all__ = ["tag_time_shifts", "within_camera_shifts", "tag_timing_error_s", "estimate_readouts", "campaign_readouts"]

#: A tag's time shift is searched within this many frame intervals of the sync's offset: a sensor
#: reads a frame out before the next one starts (readout <= frame interval), so no row's shift
#: exceeds one interval, plus the offset the sync step fitted on the table's rows (inside it too)
MAX_SHIFT_FRAME_INTERVALS = 1.0
#: Fewest detections of a tag, in each camera, for its time shift: the shift's fit has an offset,
#: a scale and a bias, and its correlated-residual std needs a few dozen samples
MIN_TAG_SAMPLES = 30
#: Fewest tags with a shift for a readout: a line (slope and intercept) and one degree of freedom
#: to see the tags' scatter
MIN_TAGS = 3
#: The tags' rows must span at least this share of the image height: the slope's std is the
#: shifts' divided by the rows' spread, and a narrower band of rows leaves the readout to the
#: intercept (the clock offset)
MIN_ROW_SPAN = 0.15


def _principal(uv: np.ndarray) -> np.ndarray:
    """A track's displacement along its main direction of motion (its first principal axis), px (N,)."""
    d = uv - np.median(uv, axis=0)
    _, _, vt = np.linalg.svd(d - d.mean(axis=0), full_matrices=False)
    return d @ vt[0]


def _row_share(v_px: np.ndarray, height_px: int) -> float:
    """A track's image row as the readout weighs it (clocks.exposure_mid_tau_s: clipped, / height)."""
    return float(np.median(np.clip(np.asarray(v_px, float), 0.0, height_px - 1.0)) / height_px)


def _shift(ref_t, ref_x, tau, x, offset_s, drift_ppm, max_shift_s, timing_error_s):
    """(shift, std) of a camera track against a reference track, s; None where it cannot be fitted.
    The std: the fit's (its residuals' correlation allowed for) and ``timing_error_s`` in quadrature."""
    try:
        ms = refine_sync_with_motion(ref_t, ref_x, tau, x, offset_s, drift_ppm, max_shift_s=max_shift_s,
                                     fit_drift=False)
    except ValueError as exc:
        log.debug("tag time shift not fitted: %s", exc)
        return None
    if not (np.isfinite(ms.shift_std_s) and ms.shift_std_s > 0):
        return None
    return float(ms.offset_s - offset_s), float(np.hypot(ms.shift_std_s, timing_error_s))


def tag_time_shifts(cam: pd.DataFrame, other: pd.DataFrame, clock_cam: tuple[float, float],
                    clock_other: tuple[float, float], height_cam: int, height_other: int,
                    max_shift_s: float, timing_error_s: float = 0.0, tag_ids=None) -> pd.DataFrame:
    """Each tag's time shift in one camera against the same tag in another.

    Per tag both cameras detected (at least MIN_TAG_SAMPLES times each), the camera's track along
    its main direction of motion is fitted to the other's (interpolated on the reference clock) by
    `shakecam.sync.refine_sync_with_motion`, the drift fixed: the offset that fits it best minus the
    sync's is the tag's shift, with its std (residuals' correlation allowed for).

    Parameters
    ----------
    cam, other : DataFrame
        Detections (tag_id, u, v, tau_s) of the two cameras, each on its own clock.
    clock_cam, clock_other : (offset_s, drift_ppm)
        Each camera's clock on the reference clock (sync.json).
    height_cam, height_other : int
        The images' heights, px.
    max_shift_s : float
        Largest |shift| searched, s.
    timing_error_s : float
        Std of a tag's own timing error in the pair (each tag's detections run early or late by a
        time of their own: the video codec's, docs/sync.md "Honest stds"), added to each shift's
        std in quadrature, s.
    tag_ids : iterable of int, optional
        The tags to use (default: every tag both detected).

    Returns
    -------
    DataFrame
        tag_id, row (the camera's row / height), other_row, shift_s, shift_std_s, n_samples.
    """
    ids = sorted(set(cam["tag_id"]) & set(other["tag_id"]))
    if tag_ids is not None:
        ids = [t for t in ids if t in set(tag_ids)]
    rows = []
    for tid in ids:
        a = other[other["tag_id"] == tid]
        b = cam[cam["tag_id"] == tid]
        a = a[np.isfinite(a["u"]) & np.isfinite(a["v"]) & np.isfinite(a["tau_s"])]
        b = b[np.isfinite(b["u"]) & np.isfinite(b["v"]) & np.isfinite(b["tau_s"])]
        if len(a) < MIN_TAG_SAMPLES or len(b) < MIN_TAG_SAMPLES:
            continue
        a = a.sort_values("tau_s", kind="stable").drop_duplicates("tau_s")
        ref_t = clocks.to_reference_s(a["tau_s"].to_numpy(float), *clock_other)
        got = _shift(ref_t, _principal(a[["u", "v"]].to_numpy(float)), b["tau_s"].to_numpy(float),
                     _principal(b[["u", "v"]].to_numpy(float)), clock_cam[0], clock_cam[1], max_shift_s,
                     timing_error_s)
        if got is None:
            continue
        rows.append((int(tid), _row_share(b["v"], height_cam), _row_share(a["v"], height_other), got[0], got[1],
                     len(b)))
    return pd.DataFrame(rows, columns=["tag_id", "row", "other_row", "shift_s", "shift_std_s", "n_samples"])


def within_camera_shifts(cam: pd.DataFrame, base_tags, height: int, max_shift_s: float,
                         timing_error_s: float = 0.0) -> pd.DataFrame:
    """Each table tag's time shift against the camera's other table tags (which move as one rigid
    table): per tag, its track along the tags' common main direction against the per-frame mean of
    the others' (at their mean time stamp); columns as :func:`tag_time_shifts` (other_row: the
    others' mean row; a tag's shift is ``c + readout * (row - other_row)``)."""
    d = cam[cam["tag_id"].isin(list(base_tags))]
    d = d[np.isfinite(d["u"]) & np.isfinite(d["v"]) & np.isfinite(d["tau_s"])]
    counts = d["tag_id"].value_counts()
    ids = sorted(int(t) for t, n in counts.items() if n >= MIN_TAG_SAMPLES)
    if len(ids) < MIN_TAGS:
        return pd.DataFrame(columns=["tag_id", "row", "other_row", "shift_s", "shift_std_s", "n_samples"])
    d = d[d["tag_id"].isin(ids)]
    disp = np.empty((len(d), 2))
    tag = d["tag_id"].to_numpy()
    uv = d[["u", "v"]].to_numpy(float)
    for t in ids:
        m = tag == t
        disp[m] = uv[m] - np.median(uv[m], axis=0)
    _, _, vt = np.linalg.svd(disp - disp.mean(axis=0), full_matrices=False)
    s = disp @ vt[0]
    frame, tau = d["frame"].to_numpy(), d["tau_s"].to_numpy(float)
    row_of = {t: _row_share(d["v"].to_numpy()[tag == t], height) for t in ids}
    rows = []
    for t in ids:
        mine = tag == t
        others = pd.DataFrame({"frame": frame[~mine], "tau": tau[~mine], "s": s[~mine]}).groupby("frame").mean()
        got = _shift(others["tau"].to_numpy(), others["s"].to_numpy(), tau[mine], s[mine], 0.0, 0.0, max_shift_s,
                     timing_error_s)
        if got is None:
            continue
        # the others' mean row, as their per-frame mean weighs them (the tag left out of it: its shift
        # is against the others' mean row, not the camera's)
        other_rows = [row_of[o] for o in ids if o != t]
        rows.append((t, row_of[t], float(np.mean(other_rows)), got[0], got[1], int(mine.sum())))
    return pd.DataFrame(rows, columns=["tag_id", "row", "other_row", "shift_s", "shift_std_s", "n_samples"])


def tag_timing_error_s(info_a: dict, info_b: dict) -> float:
    """The std of one tag's timing error in a pair of cameras, s: the part of the detections' timing
    error that is constant over the record (shakecam.sync.motion_timing_error_s, 0.25 % of each
    camera's frame interval, in quadrature), taken as each tag's own. Without it the slope's std
    came out 3 times too small on the smoke campaign's global shutters (-0.10 +- 0.036 ms and
    +0.11 +- 0.032 ms: the tags' shifts scatter no more than their fits say, but they share an
    error by row that the fits cannot see); with it the stated stds cover the errors (docs/camera-timing.md)."""
    return motion_timing_error_s(1.0 / float(info_a["fps"]), 1.0 / float(info_b["fps"]))[0]


def estimate_readouts(dets: dict[str, pd.DataFrame], infos: dict[str, dict], sync: dict[str, dict],
                      assumed_s: dict[str, float], unknown: list[str],
                      base_tags) -> tuple[dict[str, ReadoutEstimate], dict[str, str]]:
    """The readout of each camera in ``unknown`` from the tags' time shifts by image row.

    Parameters
    ----------
    dets : camera -> detections (tag_id, frame, u, v, tau_s) on the camera's clock, timed with
        ``assumed_s`` (the readouts campaign.yaml gave, 0 for those it left out).
    infos : camera -> video facts (fps, height).
    sync : camera -> offset_s, drift_ppm (a first sync on these time stamps).
    assumed_s : camera -> the readout the time stamps used, s.
    unknown : the cameras whose readout is estimated.
    base_tags : the tags fixed to the table (compared within a camera where no camera's readout is known).

    Returns
    -------
    (camera -> ReadoutEstimate for the cameras the footage determines, camera -> why not for the
    others in ``unknown``: too few tags with a shift, or rows spanning less than MIN_ROW_SPAN of
    the image)
    """
    names = list(dets)
    parts = []
    for u in unknown:
        fps = float(infos[u]["fps"])
        max_shift = MAX_SHIFT_FRAME_INTERVALS / fps
        for v in names:
            if v == u or (v in unknown and names.index(v) < names.index(u)):
                continue  # a pair of two unknown cameras once
            sh = tag_time_shifts(dets[u], dets[v], (sync[u]["offset_s"], sync[u]["drift_ppm"]),
                                 (sync[v]["offset_s"], sync[v]["drift_ppm"]), int(infos[u]["height"]),
                                 int(infos[v]["height"]), max_shift_s=max_shift + 1.0 / float(infos[v]["fps"]),
                                 timing_error_s=tag_timing_error_s(infos[v], infos[u]))
            parts.append(sh.assign(camera=u, other=v))
    if all(n in unknown for n in names):
        # no camera's readout is known: the table's tags at the front and back of the table (rows
        # apart) within each camera give each camera's readout on its own, the pairs its difference
        for u in unknown:
            sh = within_camera_shifts(dets[u], base_tags, int(infos[u]["height"]),
                                      MAX_SHIFT_FRAME_INTERVALS / float(infos[u]["fps"]),
                                      timing_error_s=tag_timing_error_s(infos[u], infos[u]))
            parts.append(sh.assign(camera=u, other=u))
    parts = [p for p in parts if len(p)]
    obs = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(
        columns=["tag_id", "row", "other_row", "shift_s", "shift_std_s", "n_samples", "camera", "other"])
    # cameras whose rows do not span enough of the image cannot give a slope
    ok, why = [], {}
    for u in unknown:
        rows = np.r_[obs.loc[obs["camera"] == u, "row"], obs.loc[(obs["other"] == u) & (obs["camera"] != u), "other_row"]]
        if rows.size >= MIN_TAGS and np.ptp(rows) >= MIN_ROW_SPAN:
            ok.append(u)
        else:
            span = float(np.ptp(rows)) if rows.size else 0.0
            why[u] = (f"{rows.size} tags with a time shift (each detected >= {MIN_TAG_SAMPLES} times in both cameras"
                      f" and moving) over rows spanning {span:.2f} of the image; a readout needs >= {MIN_TAGS} "
                      f"over >= {MIN_ROW_SPAN:g}")
            log.warning("camera %s: readout not estimable: %s", u, why[u])
    obs = obs[obs["camera"].isin(ok) | obs["other"].isin(ok)]
    fitted = fit_readouts(obs, ok) if ok else {}
    for u in ok:
        if u not in fitted:
            why[u] = f"the tags' {int(np.sum((obs['camera'] == u) | (obs['other'] == u)))} time shifts do not determine it"
    out = {}
    for u, (dr, std, chi2, n) in fitted.items():
        mine = obs[(obs["camera"] == u) | (obs["other"] == u)]
        rows = np.r_[mine.loc[mine["camera"] == u, "row"], mine.loc[(mine["other"] == u) & (mine["camera"] != u),
                                                                     "other_row"]]
        est = assumed_s[u] + dr
        tags = [{"tag_id": int(r.tag_id), "against": str(r.other if r.camera == u else r.camera),
                 "row": float(r.row if r.camera == u else r.other_row), "shift_s": float(r.shift_s),
                 "shift_std_s": float(r.shift_std_s)} for r in mine.itertuples()]
        against = list(dict.fromkeys(t["against"] for t in tags))
        out[u] = ReadoutEstimate(readout_s=float(est), std_s=std, applied_s=float(max(est, 0.0)),
                                 assumed_s=float(assumed_s[u]), n_tags=len(mine), row_span=float(np.ptp(rows)),
                                 chi2_dof=chi2, against=against, tags=tags)
        log.info("camera %s: readout %.2f +- %.2f ms from %d tag shifts (rows over %.2f of the image, chi2/dof %.2f)",
                 u, 1e3 * est, 1e3 * std, len(mine), float(np.ptp(rows)), chi2)
    return out, why




def campaign_readouts(campaign, dets: dict[str, pd.DataFrame], infos: dict[str, dict],
                      sync: dict) -> tuple[dict[str, ReadoutEstimate], dict[str, str]]:
    """:func:`estimate_readouts` for the cameras whose readout campaign.yaml leaves out (both {} when
    it gives them all), on the detect step's time stamps and a first sync of them; the table's tags:
    the reference tags and the tracked tags of level 0."""
    unknown = [n for n, c in campaign.cameras.items() if not c.readout_given]
    if not unknown:
        return {}, {}
    base = set(campaign.reference_tags) | {t for t, v in campaign.tracked_tags.items() if v.level == 0}
    return estimate_readouts(dets, infos, sync, {n: c.rolling_shutter_readout_s for n, c in campaign.cameras.items()},
                             unknown, base)
