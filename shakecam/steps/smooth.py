"""The smooth step: measured rows + fused, gap-filled rows with std columns -> displacement.parquet."""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from ..blas import one_blas_thread
from ..campaign import Campaign
from ..errors import CampaignError
from ..fill import fuse_and_fill
from ..io import read_parquet, write_json, write_parquet
from ..layout import ResultsLayout, read_video_info
from ..measure import reference_grid
from ..params import section_params
from .common import load_campaign_as_measured

log = logging.getLogger(__name__)


def _reference_tracks(campaign: Campaign, layout: ResultsLayout) -> tuple[pd.DataFrame, dict]:
    """The reference camera's detections (tag_id, frame, v) and video info (stages/detect/<ref>.json)."""
    ref = campaign.sync_reference
    info = read_video_info(layout, ref)
    for p in (layout.detections(ref), layout.raw_detections(ref)):
        if p.is_file():
            d = read_parquet(p)
            return d[d["tag_id"].isin(list(campaign.tracked_tags))][["tag_id", "frame", "v"]], info
    log.warning("smooth: no detections of %s found; grid times use the image's middle row", ref)
    return pd.DataFrame({"tag_id": pd.Series(dtype="int64"), "frame": pd.Series(dtype="int64"),
                         "v": pd.Series(dtype=float)}), info


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def smooth_step(campaign_dir, results_dir, params: dict) -> Path:
    """The pipeline's smooth step: measured rows + fused, gap-filled rows -> displacement.parquet.

    Reads ``results/stages/measure/displacement.parquet`` (the measure step),
    ``results/stages/detect/<reference>.json`` (frame count, fps, height) and the
    reference camera's detections (for the rolling-shutter row of each tag), writes
    ``results/displacement.parquet`` (the measured rows unchanged, then one
    ``view = "fused"`` row per tracked tag and reference frame with ``source``
    "smoothed" / "filled" and ``x_std_mm``, ``y_std_mm``, ``z_std_mm``) and
    ``results/stages/smooth/summary.json``, both atomically.

    Parameters
    ----------
    campaign_dir : path
        The campaign folder (campaign.yaml).
    results_dir : path
        The campaign's results folder.
    params : dict
        Pipeline parameters (shakecam.params.merge_params); uses the ``smooth`` section.

    Returns
    -------
    Path
        results/displacement.parquet.
    """
    paths = ResultsLayout(results_dir)
    campaign = load_campaign_as_measured(campaign_dir, paths)
    sp = section_params(params, "smooth")
    if not paths.measured.is_file():
        raise CampaignError(paths.measured, None, "measured displacements not found: run the measure step first")
    measured = read_parquet(paths.measured)
    tracks, info = _reference_tracks(campaign, paths)
    ref = campaign.sync_reference
    grid = reference_grid(campaign, {ref: tracks}, {ref: info})
    fused, summary = fuse_and_fill(campaign, measured, grid, float(info["fps"]), sp)
    std_cols = ["x_std_mm", "y_std_mm", "z_std_mm"]
    cols = list(measured.columns) + [c for c in std_cols if c not in measured.columns]
    out = pd.concat([measured, fused], ignore_index=True)[cols]
    if "n_views" in out:
        out["n_views"] = out["n_views"].fillna(0).astype("int64")
    write_json(summary, paths.smooth_summary)
    return write_parquet(out, paths.displacement)
