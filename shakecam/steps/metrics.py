"""The metrics step: metrics.json (detection table, sync, poses, LVDT, gap filling, restoration,
modes; with truth/ the errors against it) and the provenance it records."""

from __future__ import annotations

import logging
from pathlib import Path

from ..blas import one_blas_thread
from ..camera_timing import camera_timing_summary
from ..conditions import campaign_conditions, modal_conditions, pose_conditions, sync_conditions, video_conditions
from ..errors import CampaignError
from ..io import read_json, read_parquet, sha256_file, write_json
from ..layout import ResultsLayout, read_displacement, read_video_info
from ..params import section_params
from .common import load_campaign_as_measured

log = logging.getLogger(__name__)


@one_blas_thread()  # the step's bits must not depend on other threads or the core count (shakecam.blas)
def metrics_step(campaign_dir, results_dir, params: dict, with_truth: bool = False) -> tuple[Path, str]:
    """metrics.json: hit/miss table (paper Table 2 layout), poses, sync, LVDT RMSE, provenance;
    with ``with_truth`` and a truth/ folder, the errors against truth too.

    Returns (path, the hit/miss table as text for the console).
    """
    from ..campaign import read_lvdt
    from ..evaluate import evaluate_results
    from ..metrics import (auto_windows, base_displacement, format_hit_miss_table, hit_miss_table, lvdt_comparison,
                           multiview_frames, recording_spans)

    paths = ResultsLayout(results_dir)
    campaign = load_campaign_as_measured(campaign_dir, paths)
    infos = {c: read_video_info(paths, c) for c in campaign.cameras}  # the raw detections are not needed
    sync = read_json(paths.sync)
    poses = read_json(paths.poses)
    disp, _ = read_displacement(paths)
    dets = {c: read_parquet(paths.detections(c)) for c in campaign.cameras}

    levels = {t: tag.level for t, tag in campaign.tracked_tags.items()}
    spans = recording_spans(campaign, infos, sync)
    ref_span = spans[campaign.sync_reference]
    mp = section_params(params, "metrics")
    wp = mp.windows
    if wp == "auto":
        windows = auto_windows(disp, levels, ref_span)
    else:
        windows = {str(w[0]): [float(w[1]), float(w[2])] for w in wp}
        windows.setdefault("all", list(ref_span))
    table = hit_miss_table(campaign, dets, infos, sync, windows)
    text = format_hit_miss_table(table)

    metrics: dict = {
        "campaign": campaign.name,
        "provenance": provenance(params),
        "detection": table,
        # the readout estimate is camera_timing's (below)
        "sync": {c: {k: v for k, v in s.items() if k not in ("details", "readout_estimate")} for c, s in sync.items()},
        "poses": {c: {"reprojection_rms_px": p["reprojection_rms_px"], "n_reference_tags": p["n_reference_tags"],
                      # a camera that moved: when and how far (poses.json's camera_motion)
                      **({"moved": p["camera_motion"]["changes"]} if (p.get("camera_motion") or {}).get("moved")
                         else {})}
                  for c, p in poses.items()},
        "n_reference_frames": int(infos[campaign.sync_reference]["n_frames"]),
        "n_multiview_frames": multiview_frames(campaign, infos, spans),
        "recording_spans_s": spans,
    }
    # the exposure and readout used: campaign.yaml's, or estimated from the footage (with its std)
    metrics["camera_timing"] = camera_timing_summary(campaign, {c: i.get("exposure_estimate") for c, i in infos.items()},
                                                     {c: s.get("readout_estimate") for c, s in sync.items()})
    warnings = (campaign_conditions(campaign, metrics["camera_timing"]) + video_conditions(infos)
                + sync_conditions(sync, spans) + pose_conditions(poses))

    def side_check(name: str, check):
        """A check beside the measurement (LVDT, truth, the virtual gaps) fails alone: its error
        goes to metrics.json and the warnings, and the rest of the metrics are still written."""
        try:
            return check()
        except Exception as exc:  # noqa: BLE001 - any failure of a side check, bad input or not
            log.warning("metrics: the %s check failed: %s", name, exc)
            lines = str(exc).strip().splitlines()
            message = lines[0] if lines else type(exc).__name__
            if not isinstance(exc, CampaignError):
                message = f"{type(exc).__name__}: {message}"
            warnings.append(f"{name}: {message}")
            return {"error": message}

    base_ids = [t for t, lv in levels.items() if lv == 0]
    if campaign.lvdt is not None and base_ids:
        def lvdt_check():
            t_lvdt, x_lvdt = read_lvdt(campaign)
            tb, xb = base_displacement(disp, base_ids)
            return lvdt_comparison(tb, xb, t_lvdt, x_lvdt, campaign.rest_window_s)

        metrics["lvdt"] = side_check("lvdt", lvdt_check)
    from ..fill_check import fill_metrics, virtual_gap_metrics
    from ..metrics import restoration_metrics

    truth = None
    if with_truth and campaign.truth_dir is not None:
        from ..evaluate import load_truth_motion

        truth = side_check("truth", lambda: load_truth_motion(campaign.truth_dir))
        if isinstance(truth, dict) and "error" in truth:
            metrics["truth"], truth = truth, None
    if (disp["source"] != "measured").any():
        metrics["gap_filling"] = fill_metrics(disp, truth)
    # the restoration ablation (restore.ablation: stages/restore/ablation.parquet), when the restore step ran it
    restoration = restoration_metrics(campaign, paths.ablation, dets, infos, sync, windows)
    if restoration:
        metrics["restoration"] = restoration
    if mp.virtual_gaps and all(k in windows for k in ("mild", "severe")):
        vg = side_check("virtual gaps", lambda: virtual_gap_metrics(
            campaign, disp, [windows["mild"][0], windows["severe"][1]], section_params(params, "smooth"), truth))
        if vg:
            metrics.setdefault("gap_filling", {})["virtual_gaps"] = vg
    if paths.modal.is_file():
        from ..modal import modal_summary

        metrics["modal"] = modal_summary(paths.modal)  # identified modes only, the others named
        warnings += modal_conditions(metrics["modal"])
    if truth is not None:
        from ..modal import modal_truth_metrics

        def truth_check():
            out = evaluate_results(campaign, paths.root, disp, metrics["n_multiview_frames"])
            modal_truth = modal_truth_metrics(campaign, paths.root)
            if modal_truth:
                out["modal"] = modal_truth
            return out

        metrics["truth"] = side_check("truth", truth_check)
    metrics["warnings"] = warnings
    write_json(metrics, paths.metrics)
    return paths.metrics, text


#: the folders whose files are the pipeline's code (the repository's; params and models are recorded apart)
CODE_PATHS = ("shakecam", "flows", "tasks")


def code_commit() -> str | None:
    """The last git commit that changed the code (CODE_PATHS), when it runs from a git checkout.

    Not HEAD: a commit of results alone (dvc.lock) changes HEAD, not the code, and metrics.json,
    a cached output, would then differ between two runs of the same code, so that a fresh clone's
    `make demo` could never leave dvc.lock as committed."""
    import subprocess

    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "-C", str(root), "log", "-1", "--format=%H", "--", *CODE_PATHS],
                              capture_output=True, text=True, timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def provenance(params: dict) -> dict:
    """Code version (the code's last git commit when available), shakecam version and the parameters used."""
    from .. import __version__

    out = {"shakecam_version": __version__, "code_commit": code_commit(), "params": params}
    # the deblurring model and the dataset it was trained on (versions of the learned parts)
    rp = section_params(params, "restore")
    model = Path(rp.deblur_model)
    card = model.with_suffix(".json")
    if model.is_file():
        out["deblur_model"] = {"path": str(model), "sha256": sha256_file(model), "used": "ldd" in rp.methods}
        if card.is_file():
            c = read_json(card)
            out["deblur_model"]["dataset"] = c.get("dataset")
    return out
