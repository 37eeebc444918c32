"""A camera's rolling-shutter readout and exposure as the pipeline uses them: campaign.yaml's, or
where it leaves them out, the footage's estimates (docs/camera-timing.md).

Every time stamp is mid-exposure of a tag's row (shakecam.clocks.exposure_mid_tau_s): row r of
frame k is exposed from ``k / fps + readout * r / height`` for ``exposure`` seconds. The detect
step times the rows with campaign.yaml's values (0 where it leaves them out, or an exposure the
detect step estimated, shakecam.exposure); the sync step estimates a left-out readout
(shakecam.readout) and writes it to sync.json; the steps after it read the campaign and the raw
detections through these functions, so that every step uses the same values. A value campaign.yaml
gives is never replaced.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from . import clocks
from .campaign import Campaign

log = logging.getLogger(__name__)

__all__ = [
    "ReadoutEstimate",
    "fit_readouts",
    "retimed",
    "detected_exposure_s",
    "campaign_with_camera_timing",
    "camera_timing_summary",
    "MAX_READOUT_STD_S",
]

#: A readout estimate stated with a larger std than this is not pinned down (a warning, shakecam.
#: conditions): rows are then mistimed by up to that; 1 ms is 1 mm at a 1 m/s tag, ten times the
#: sync's timing error
MAX_READOUT_STD_S = 1e-3


@dataclass
class ReadoutEstimate:
    """One camera's rolling-shutter readout from the footage.

    Attributes
    ----------
    readout_s, std_s : float
        The readout (row 0 to the last row's start of exposure) and its std, s; ``std_s`` includes
        the tags' scatter beyond their own stds (the fit's chi2 per degree of freedom, when > 1).
    applied_s : float
        What the time stamps use: ``readout_s`` clipped at 0 (a negative readout is no camera's;
        a global shutter's estimate scatters around 0 by its std).
    assumed_s : float
        The readout the time stamps had before (campaign.yaml's, 0 when left out).
    n_tags : int
        Tag shifts used (all pairs of cameras and comparisons).
    row_span : float
        Spread of this camera's tag rows used, share of the image height (max - min).
    chi2_dof : float
        Weighted residual sum of squares per degree of freedom of the whole fit.
    against : list of str
        The cameras compared with (this camera's own name: within the camera, the table's tags).
    tags : list of dict
        Per tag and comparison: tag_id, against, row (share of the height), shift_s, shift_std_s.
    """

    readout_s: float
    std_s: float
    applied_s: float
    assumed_s: float
    n_tags: int
    row_span: float
    chi2_dof: float
    against: list = field(default_factory=list)
    tags: list = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """sync.json's ``readout_estimate`` of a camera (non-finite -> None)."""
        def f(x):
            return float(x) if x is not None and np.isfinite(x) else None

        return {"rolling_shutter_readout_s": f(self.applied_s), "rolling_shutter_readout_std_s": f(self.std_s),
                "estimated_s": f(self.readout_s), "assumed_s": f(self.assumed_s),
                "method": "tag time shifts against " + ", ".join(self.against) + " by image row",
                "n_tags": int(self.n_tags), "row_span": f(self.row_span), "chi2_dof": f(self.chi2_dof),
                "against": list(self.against),
                "tags": [{k: (f(v) if isinstance(v, float) else v) for k, v in t.items()} for t in self.tags]}


def fit_readouts(observations: pd.DataFrame, unknown: list[str]) -> dict[str, tuple[float, float, float, int]]:
    """The readouts the time stamps left out, by weighted least squares over every tag shift.

    Each observation (a tag's shift of camera ``camera`` against ``other``) is
    ``shift = c_group + dR_camera * row - dR_other * other_row``, where dR is the readout a camera's
    time stamps lack (0 for a camera not in ``unknown``) and ``c_group`` one offset per pair of
    cameras (within a camera, ``other == camera``, and other_row the other tags' mean row, so
    ``shift = c + dR * (row - other_row)``).

    Parameters
    ----------
    observations : DataFrame
        camera, other, tag_id, row, other_row, shift_s, shift_std_s.
    unknown : list of str
        The cameras whose readout is fitted.

    Returns
    -------
    dict
        camera -> (dR_s, std_s, chi2_dof, n_observations of that camera), only cameras the
        observations determine.
    """
    obs = observations.reset_index(drop=True)
    groups = list(dict.fromkeys(zip(obs["camera"], obs["other"])))
    cols = list(unknown)
    n_p = len(cols) + len(groups)
    X = np.zeros((len(obs), n_p))
    for i, r in obs.iterrows():
        if r["camera"] in cols:
            X[i, cols.index(r["camera"])] += r["row"]
        if r["other"] in cols:  # within a camera: against the other tags' mean row
            X[i, cols.index(r["other"])] -= r["other_row"]
        X[i, len(cols) + groups.index((r["camera"], r["other"]))] = 1.0
    y = obs["shift_s"].to_numpy(float)
    w = 1.0 / obs["shift_std_s"].to_numpy(float) ** 2
    used = np.flatnonzero(np.any(X[:, :len(cols)] != 0, axis=0))
    keep = np.r_[used, len(cols) + np.arange(len(groups))]
    Xk = X[:, keep]
    dof = len(obs) - Xk.shape[1]
    if dof < 1:
        return {}
    A = Xk.T @ (Xk * w[:, None])
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return {}
    beta = cov @ (Xk.T @ (w * y))
    r = y - Xk @ beta
    chi2_dof = float(np.sum(w * r * r) / dof)
    # the tags scatter beyond their own stds (their tracks' 3-D motion seen along two image
    # directions, the codec's timing): the stds scaled by it, never below the stated ones
    cov = cov * max(1.0, chi2_dof)
    out = {}
    for j, c in enumerate(keep[:len(used)]):
        name = cols[c]
        n = int(np.sum((obs["camera"] == name) | (obs["other"] == name)))
        out[name] = (float(beta[j]), float(np.sqrt(cov[j, j])), chi2_dof, n)
    return out


def retimed(det: pd.DataFrame, info: dict, exposure_s: float, readout_s: float) -> pd.DataFrame:
    """A camera's detections (frame, v) with tau_s recomputed for an exposure and readout (the
    detect step's formula, shakecam.clocks.exposure_mid_tau_s, on the video's frame clock)."""
    tau = clocks.exposure_mid_tau_s(det["frame"].to_numpy(), det["v"].to_numpy(), clocks.frame_clock(info),
                                    exposure_s, readout_s, int(info["height"]))
    return det.assign(tau_s=tau)


def detected_exposure_s(campaign: Campaign, infos: dict[str, dict]) -> dict[str, float]:
    """camera -> the exposure the detect step's time stamps used, s: campaign.yaml's, or where it
    leaves it out the footage's estimate (the video facts' ``exposure_estimate``), else 0."""
    out = {}
    for name, cam in campaign.cameras.items():
        est = (infos.get(name) or {}).get("exposure_estimate") or {}
        given = cam.exposure_given or est.get("exposure_s") is None
        out[name] = float(cam.exposure_s if given else est["exposure_s"])
    return out


def campaign_with_camera_timing(campaign: Campaign, exposure_s: dict[str, float],
                                readout_s: dict[str, float]) -> Campaign:
    """The campaign with the exposures and readouts estimated from the footage in place of those
    campaign.yaml left out (camera -> s; a camera missing from a mapping keeps campaign.yaml's).
    A value campaign.yaml gives is never replaced."""
    cams = dict(campaign.cameras)
    for name, cam in campaign.cameras.items():
        kw = {}
        if name in exposure_s and not cam.exposure_given:
            kw["exposure_s"] = float(exposure_s[name])
        if name in readout_s and not cam.readout_given:
            kw["rolling_shutter_readout_s"] = float(readout_s[name])
        if kw:
            cams[name] = replace(cam, **kw)
    return replace(campaign, cameras=cams)


def camera_timing_summary(campaign: Campaign, exposure_estimates: dict[str, dict],
                          readout_estimates: dict[str, dict]) -> dict[str, dict]:
    """metrics.json's ``camera_timing``: per camera, the exposure and readout used, where each came
    from (``campaign``: campaign.yaml; ``estimated``: the footage, with its std; ``assumed``: left out
    and not estimable, the value a warning names) and the estimate's details (without its per-tag or
    per-detection lists: those stay in sync.json and the detect step's video facts)."""
    out = {}
    for name, cam in campaign.cameras.items():
        e, r = exposure_estimates.get(name), readout_estimates.get(name)
        entry: dict[str, Any] = {}
        if cam.exposure_given:
            entry.update(exposure_s=cam.exposure_s, exposure_std_s=None, exposure_from="campaign")
        elif e and e.get("exposure_s") is not None:
            entry.update(exposure_s=e["exposure_s"], exposure_std_s=e.get("exposure_std_s"), exposure_from="estimated",
                         exposure_estimate={k: v for k, v in e.items() if k != "samples"})
        else:
            entry.update(exposure_s=cam.exposure_s, exposure_std_s=None, exposure_from="assumed",
                         **({"exposure_estimate": e} if e else {}))
        if cam.readout_given:
            entry.update(rolling_shutter_readout_s=cam.rolling_shutter_readout_s,
                         rolling_shutter_readout_std_s=None, readout_from="campaign")
        elif r and r.get("rolling_shutter_readout_s") is not None:
            entry.update(rolling_shutter_readout_s=r["rolling_shutter_readout_s"],
                         rolling_shutter_readout_std_s=r.get("rolling_shutter_readout_std_s"), readout_from="estimated",
                         readout_estimate={k: v for k, v in r.items() if k != "tags"})
        else:
            entry.update(rolling_shutter_readout_s=cam.rolling_shutter_readout_s,
                         rolling_shutter_readout_std_s=None, readout_from="assumed",
                         **({"readout_estimate": r} if r else {}))
        out[name] = entry
    return out
