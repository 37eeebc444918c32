"""The sysid step: the tracked levels' displacement -> modal.json (docs/sysid.md)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from .. import sysid
from ..blas import one_blas_thread
from ..campaign import load_campaign
from ..errors import CampaignError
from ..io import write_json
from ..layout import ResultsLayout, read_displacement
from ..modal import choose_segment, level_record, record_noise
from ..params import section_params

log = logging.getLogger(__name__)


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def sysid_step(campaign_dir, results_dir, params: dict) -> Path:
    """Identify the modes from the tracked levels' displacement -> results/modal.json.

    Also writes stages/sysid/stabilisation.json (SSI diagram, FDD spectrum) and
    stages/sysid/input.json (record and segment provenance). A method that cannot run on
    the record (too short, ...) gets an ``error`` message and empty lists in modal.json;
    the step itself fails only when there is no record at all.
    """
    campaign = load_campaign(campaign_dir)
    paths = ResultsLayout(results_dir)
    sp = section_params(params, "sysid")
    disp, disp_path = read_displacement(paths)
    try:
        rec = level_record(disp, campaign)
    except ValueError as exc:
        raise CampaignError(disp_path, None, f"cannot build the level record for identification: {exc}") from None
    (t0, t1), seg_info = choose_segment(rec, sp.segment)
    filled, filled_per_level = rec.filled_fraction((t0, t1))
    sel = (rec.t_s >= t0) & (rec.t_s <= t1)
    n_modes = sp.n_modes
    if n_modes > len(rec.levels):
        log.info("sysid: %d modes asked, %d levels measured: identifying %d (a shear frame has one mode per level)",
                 n_modes, len(rec.levels), len(rec.levels))
        n_modes = len(rec.levels)
    if filled > 0:
        log.warning("sysid: %.1f %% of the segment's tag samples are filled, not measured (per level %s)",
                    100 * filled, {k: round(100 * v, 1) for k, v in filled_per_level.items()})
    log.info("sysid: %s rows (%s), levels %s%s, %d samples at %.3f Hz in %.2f..%.2f s", rec.view, rec.source,
             rec.levels, " relative to the base" if rec.relative else " (absolute: no base level)", int(sel.sum()),
             rec.fs_hz, t0, t1)

    # the record's measurement noise: a lower bound of the noise floor in sysid.assess_modes
    noise = record_noise(disp, campaign, rec, (t0, t1), campaign.rest_window_s)
    common = {"segment_s": [float(t0), float(t1)], "filled_fraction": filled, "n_samples": int(sel.sum()),
              "fs_hz": rec.fs_hz, "noise_floor": noise}
    modal: dict[str, Any] = {}
    stab: dict[str, Any] = {}
    f_range = sp.f_range_hz
    if f_range is None:
        # a mode needs >= 2 cycles in the segment to be identified; below that lie drift and
        # the residual of the table's motion, which FDD would otherwise pick as a peak
        f_range = (2.0 / max(t1 - t0, 1e-9), 0.95 * rec.fs_hz / 2.0)
    for m in sp.methods:
        try:
            res = sysid.identify(rec.t_s, rec.y_mm, rec.levels, methods=(m,), n_modes=n_modes,
                                 segment_s=sp.fdd_segment_s, f_range_hz=tuple(f_range),
                                 time_window_s=(t0, t1), noise_std_mm=noise["std_mm"])[m]
        except (ValueError, np.linalg.LinAlgError) as exc:
            log.warning("sysid %s failed: %s", m, exc)
            modal[m] = {"frequencies_hz": [], "damping_ratios": [], "mode_shapes": [], "levels": rec.levels,
                        **common, "error": str(exc)}
            continue
        modal[m] = {**res.to_json_dict(), **common}
        log.info("sysid %s: f = %s Hz, damping = %s %%", m, np.round(res.frequencies_hz, 3).tolist(),
                 np.round(100 * res.damping_ratios, 2).tolist())
        if m == "ssi" and "stabilisation" in res.extra:
            stab["ssi"] = {**res.extra["stabilisation"].to_json_dict(),
                           "selected_frequencies_hz": res.frequencies_hz.tolist(),
                           "cluster_sizes": np.asarray(res.extra.get("cluster_sizes", []), int).tolist(),
                           "max_order": int(res.extra.get("max_order", 0)),
                           "n_block_rows": int(res.extra.get("n_block_rows", 0))}
        if m == "fdd":
            f_grid = np.asarray(res.extra["frequency_grid_hz"], float)
            s = np.asarray(res.extra["singular_values"], float)
            s1 = s[:, 0] if s.ndim == 2 else s
            stab["fdd"] = {"frequency_hz": f_grid.tolist(), "first_singular_value": s1.tolist(),
                           "peak_frequencies_hz": res.frequencies_hz.tolist(),
                           "f_range_hz": list(res.extra.get("f_range_hz", (f_grid[0], f_grid[-1])))}
    write_json(stab, paths.stabilisation)
    write_json({"displacement_file": str(disp_path.relative_to(paths.root)), "view": rec.view, "source": rec.source,
                "levels": rec.levels, "relative_to_base": rec.relative,
                "tags_per_level": {str(k): v for k, v in rec.tags.items()}, "fs_hz": rec.fs_hz,
                "record_s": [float(rec.t_s[0]), float(rec.t_s[-1])], "segment": seg_info,
                "segment_s": [float(t0), float(t1)], "n_modes": n_modes, "methods": list(sp.methods),
                "filled_fraction": filled, "filled_fraction_per_level": {str(k): v for k, v in filled_per_level.items()}},
               paths.sysid_input)
    return write_json(modal, paths.modal)
