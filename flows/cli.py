"""The `shakecam` command line. Parses arguments, validates input, calls flows.

Bad input is reported on one line naming the file and the field (exit code 2),
before any flow (and Prefect's temporary server) starts. Anything else that fails is one line
naming the step (exit code 1); ``-v`` prints the traceback too.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path


def _quiet_prefect_defaults(verbose: bool = False) -> None:
    if not verbose:
        # a failed task or flow is reported by main() in one line naming the step; Prefect's own
        # ERROR records of it carry the whole traceback (shown with -v)
        os.environ.setdefault("PREFECT_LOGGING_LOGGERS_PREFECT_TASK_RUNS_LEVEL", "CRITICAL")
        os.environ.setdefault("PREFECT_LOGGING_LOGGERS_PREFECT_FLOW_RUNS_LEVEL", "CRITICAL")
    # Measured on 2 cores: the ephemeral server can take > 20 s to start (docs/orchestration.md).
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("DO_NOT_TRACK", "1")
    os.environ.setdefault("PREFECT_LOGGING_TO_API_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def _reach_prefect_api(results_dir, command: str) -> None:
    """Reach the Prefect API before the flow, timed into stages/timing/orchestration-<command>.json.

    Without ``PREFECT_API_URL`` this starts the temporary server the flow would start anyway
    (12-35 s on 2 cores, measured; ``python -m flows.one_server`` shares one server between
    commands, as `make demo` does), so the run's timing shows it apart from the steps'.
    """
    import time

    from prefect.client.orchestration import get_client

    from shakecam.layout import ResultsLayout, write_timing

    t0 = time.perf_counter()
    with get_client(sync_client=True) as client:
        failure = client.api_healthcheck()
    if failure is not None:
        raise failure
    write_timing(ResultsLayout(results_dir), f"orchestration-{command}", time.perf_counter() - t0,
                 api="configured server" if os.environ.get("PREFECT_API_URL") else "temporary server")


def _params(path: str | None):
    from shakecam.params import load_params_file

    return load_params_file(path)


def _runner(args):
    from flows.campaign import task_runner_for

    return task_runner_for(getattr(args, "dask_address", None))


def cmd_simulate(args) -> int:
    from shakecam.simulate.calibration import SCENARIO_NAME as CALIBRATION_SCENARIO

    if args.scenario == CALIBRATION_SCENARIO:  # calibration clips (issue 22): no campaign, no flow
        from shakecam.simulate.calibration import simulate_calibration

        out = simulate_calibration(args.out, seed=args.seed, progress=not args.no_progress)
        print(f"calibration clips written to {out}")
        return 0

    from flows.campaign import simulate_flow
    from shakecam.simulate import SCENARIOS

    if args.scenario not in SCENARIOS:
        raise _usage(f"unknown scenario {args.scenario!r}; known: {', '.join(sorted([*SCENARIOS, CALIBRATION_SCENARIO]))}")
    out = simulate_flow(args.scenario, str(args.out), args.seed, not args.no_progress, not args.no_audio)
    print(f"campaign written to {out}")
    return 0


def _size_pair(text: str, option: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise _usage(f"{option}: expected COLSxROWS (e.g. 7x5), got {text!r}") from None
    return a, b


def cmd_calibrate(args) -> int:
    """Calibrate a camera from a board clip (shakecam.calibrate); no Prefect, no torch."""
    from shakecam.calibrate import (BoardSpec, calibrate_video, check_campaign_camera, intrinsics_yaml_text,
                                    write_intrinsics_yaml, write_into_campaign)

    if args.campaign is not None and args.camera is None:
        raise _usage("--campaign needs --camera NAME (the camera block to write into)")
    if args.campaign is not None:
        check_campaign_camera(args.campaign, args.camera)  # before minutes of calibration
    square = args.square_mm if args.square_mm is not None else (30.0 if args.board == "charuco" else 25.0)
    try:
        if args.board == "charuco":
            cols, rows = _size_pair(args.squares, "--squares")
            board = BoardSpec("charuco", cols, rows, square, args.marker_mm, args.dictionary)
        else:
            cols, rows = _size_pair(args.inner, "--inner")
            board = BoardSpec("checkerboard", cols, rows, square)
    except ValueError as exc:
        raise _usage(str(exc)) from None
    result = calibrate_video(args.video, board, args.model, max_views=args.max_views, progress=not args.no_progress)
    source = Path(args.video).name
    if args.out is not None:
        write_intrinsics_yaml(result, args.out, source)
    if args.campaign is not None:
        write_into_campaign(result, args.campaign, args.camera, source)
    if args.out is None and args.campaign is None:
        print(intrinsics_yaml_text(result, source), end="")
    std = result.std
    print(f"{source}: {result.model}, {result.image_size[0]}x{result.image_size[1]} px, fx {result.fx:.2f} "
          f"(+-{std['fx']:.2f}) fy {result.fy:.2f} cx {result.cx:.2f} (+-{std['cx']:.2f}) cy {result.cy:.2f} "
          f"(+-{std['cy']:.2f}), RMS {result.rms_px:.3f} px, board coverage {100 * result.coverage:.0f} %, "
          f"{len(result.frames_used)} views", file=sys.stderr)
    for dest in (args.out, args.campaign):
        if dest is not None:
            print(f"written to {dest}", file=sys.stderr)
    return 0


def cmd_init(args) -> int:
    """Scaffold campaign.yaml from a lab's videos (shakecam.scaffold); no Prefect, no torch."""
    from shakecam.scaffold import init_campaign

    file, p = init_campaign(args.videos, args.out, name=args.name, tag_family=args.tag_family, overwrite=args.force)
    for s in p.cameras:
        print(f"{s.name}: {s.video} ({s.info.width}x{s.info.height} px, {s.info.fps:.3f} fps, "
              f"audio {'yes' if s.info.has_audio else 'no'}), tags seen: {' '.join(map(str, s.ids_seen)) or 'none'}")
    print(f"tag family: {p.tag_family or 'unknown'}; reference tags (table): {p.reference_ids}; "
          f"tracked tags: {p.tracked_ids}" + (f"; not classified: {p.unclassified_ids}" if p.unclassified_ids else ""))
    print(f"rest window: {list(p.rest_window_s) if p.rest_window_s else 'not found'} s; sync: {p.sync_method}")
    for w in p.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"written to {file}: fill in every TODO (the comment beside each says how), then `shakecam validate "
          f"{args.out}`")
    return 0


def cmd_validate(args) -> int:
    from shakecam.steps.validate import validate_inputs

    c = validate_inputs(args.campaign)
    print(f"{c.name}: OK ({len(c.cameras)} cameras, {len(c.reference_tags)} reference tags, "
          f"{len(c.tracked_tags)} tracked tags)")
    return 0


def cmd_run(args) -> int:
    from shakecam.steps.validate import validate_inputs

    params = _params(args.params)
    validate_inputs(args.campaign)  # bad input: one line, before Prefect and torch are imported
    from flows.campaign import process_campaign

    _reach_prefect_api(args.out, "run")
    flow = process_campaign.with_options(task_runner=_runner(args))
    metrics_path, table = flow(str(args.campaign), str(args.out), params, args.evaluate, not args.no_progress)
    _report(args.out, metrics_path, table)
    return 0


def cmd_detect(args) -> int:
    from shakecam.steps.validate import validate_inputs

    params = _params(args.params)
    validate_inputs(args.campaign)
    from flows.campaign import detect_flow

    _reach_prefect_api(args.out, "detect")
    paths = detect_flow.with_options(task_runner=_runner(args))(str(args.campaign), str(args.out), params,
                                                                not args.no_progress)
    print("\n".join(paths))
    return 0


def cmd_step(args) -> int:
    from shakecam.steps.validate import validate_inputs

    params = _params(args.params)
    validate_inputs(args.campaign)
    from flows.campaign import step_flow

    _reach_prefect_api(args.out, args.command)
    out = step_flow(args.command, str(args.campaign), str(args.out), params)
    print("\n".join(out) if isinstance(out, list) else out)
    return 0


def cmd_report(args) -> int:
    from flows.campaign import report_flow

    print(report_flow(str(args.results), str(args.campaign) if args.campaign else None))
    return 0


def cmd_evaluate(args) -> int:
    from shakecam.steps.validate import validate_inputs

    params = _params(args.params)
    validate_inputs(args.campaign)
    from flows.campaign import evaluate_flow

    _reach_prefect_api(args.results, "evaluate")
    metrics_path, table = evaluate_flow(str(args.campaign), str(args.results), params, True)
    _report(args.results, metrics_path, table)
    return 0


def cmd_dataset(args) -> int:
    from flows.campaign import dataset_flow

    print(dataset_flow(args.name, args.out_root, args.seed, args.n_train, args.n_val, args.n_test))
    return 0


def cmd_train_deblur(args) -> int:
    from flows.campaign import train_flow

    if not (Path(args.dataset) / "manifest.json").is_file():
        raise _usage(f"{args.dataset}: no manifest.json (run `shakecam dataset` first)")
    card = train_flow(args.dataset, args.out, args.minutes, args.seed, args.max_steps)
    print(f"model written to {args.out}; test metrics: {card.get('test_metrics', card.get('metrics', {}))}")
    return 0


def _report(results_dir, metrics_path, table: str) -> None:
    from shakecam.metrics import summary_lines

    print("\nDetection hits / misses of the tracked tags (paper Table 2 layout):")
    print(table)
    for line in summary_lines(metrics_path):
        print(line)
    print(f"\nresults: {Path(results_dir).resolve()}")


class _UsageError(Exception):
    pass


def _usage(msg: str) -> _UsageError:
    return _UsageError(msg)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shakecam", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="log progress of each step")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="write a synthetic campaign (with truth/) for a named scenario")
    s.add_argument("--scenario", default="demo")
    s.add_argument("--out", required=True, type=Path)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--no-progress", action="store_true")
    s.add_argument("--no-audio", action="store_true",
                   help="videos without audio tracks, campaign.yaml sync.method motion (the sync from the table motion)")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("calibrate", help="camera intrinsics from a clip of a ChArUco board or checkerboard")
    s.add_argument("video", type=Path)
    s.add_argument("--board", choices=("charuco", "checkerboard"), required=True)
    s.add_argument("--squares", default="7x5", help="ChArUco: squares across x down (default 7x5)")
    s.add_argument("--inner", default="9x6", help="checkerboard: inner corners across x down (default 9x6)")
    s.add_argument("--square-mm", type=float, default=None, help="square edge, mm (default 30 ChArUco, 25 checkerboard)")
    s.add_argument("--marker-mm", type=float, default=22.0, help="ChArUco: marker edge, mm (default 22)")
    s.add_argument("--dictionary", default="DICT_5X5_100", help="ChArUco: OpenCV dictionary (default DICT_5X5_100)")
    s.add_argument("--model", choices=("pinhole", "fisheye"), default="pinhole",
                   help="pinhole: k1 k2 p1 p2 k3; fisheye: k1..k4 (OpenCV's fisheye model)")
    s.add_argument("--max-views", type=int, default=40, help="cap on the board views calibrated (default 40)")
    s.add_argument("--out", type=Path, default=None, help="write intrinsics.yaml here")
    s.add_argument("--campaign", type=Path, default=None, help="write into this campaign.yaml (folder or file)")
    s.add_argument("--camera", default=None, help="with --campaign: the camera whose intrinsics to replace")
    s.add_argument("--no-progress", action="store_true")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("init", help="scaffold a campaign.yaml from a lab's videos (docs/filming.md)")
    s.add_argument("videos", nargs="+", type=Path, help="one video per camera: cam1, cam2, ... in this order")
    s.add_argument("--out", required=True, type=Path, help="campaign folder (campaign.yaml is written there)")
    s.add_argument("--name", default=None, help="campaign name (default: the folder's name)")
    s.add_argument("--tag-family", default=None, help="skip guessing the family from the first frames")
    s.add_argument("--force", action="store_true", help="replace an existing campaign.yaml")
    s.set_defaults(func=cmd_init)

    s = sub.add_parser("validate", help="check a campaign folder against the contract")
    s.add_argument("campaign", type=Path)
    s.set_defaults(func=cmd_validate)

    for name, func, helptext in (("run", cmd_run, "the whole pipeline for one campaign"),
                                 ("detect", cmd_detect, "detect tags in every camera (parallel)"),
                                 ("sync", cmd_step, "audio + motion sync and camera poses"),
                                 ("restore", cmd_step, "restore tags lost to motion blur"),
                                 ("measure", cmd_step, "displacements (single view, pairs, all)"),
                                 ("smooth", cmd_step, "Kalman/RTS smoothing and gap filling"),
                                 ("sysid", cmd_step, "modal identification (FDD, SOBI, SSI)")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("campaign", type=Path)
        s.add_argument("--out", required=True, type=Path, help="results folder of this campaign")
        s.add_argument("--params", default=None, help="params.yaml (default: ./params.yaml if present)")
        if name in ("run", "detect"):
            s.add_argument("--dask-address", default=None, help="run tasks on this Dask scheduler (tcp://...)")
            s.add_argument("--no-progress", action="store_true")
        if name == "run":
            s.add_argument("--evaluate", action="store_true", help="also compare with truth/ when present")
        s.set_defaults(func=func)

    s = sub.add_parser("report", help="rebuild report.html from a results folder")
    s.add_argument("results", type=Path)
    s.add_argument("--campaign", type=Path, default=None, help="campaign folder (labels, truth)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("evaluate", help="metrics.json incl. errors against a synthetic campaign's truth/")
    s.add_argument("campaign", type=Path)
    s.add_argument("results", type=Path)
    s.add_argument("--params", default=None)
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("dataset", help="render the deblurring training dataset (paired blurry/sharp crops)")
    s.add_argument("--name", default="tags-v1")
    s.add_argument("--out-root", default="data/datasets")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--n-train", type=int, default=16000)
    s.add_argument("--n-val", type=int, default=500)
    s.add_argument("--n-test", type=int, default=1500)
    s.set_defaults(func=cmd_dataset)

    s = sub.add_parser("train-deblur", help="train the deblurring model on CPU (or GPU when present)")
    s.add_argument("--dataset", default="data/datasets/tags-v1")
    s.add_argument("--out", default="models/deblur/ghost-v2.pt")
    s.add_argument("--minutes", type=float, default=0.0,
                   help="wall-clock cap (0: none); a run it stops is not repeatable")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--max-steps", type=int, default=2800, help="step budget (repeatable runs: params.yaml deblur)")
    s.set_defaults(func=cmd_train_deblur)

    from flows import lab_cli  # run-all (many campaigns, Dask, resume) and compare

    lab_cli.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    _quiet_prefect_defaults(args.verbose)
    from shakecam.errors import CampaignError, StepError

    try:
        return args.func(args)
    except (CampaignError, _UsageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - a bug or a lost file: one line naming the step, not a traceback
        if args.verbose:
            import traceback

            traceback.print_exc()
        what = str(exc) if isinstance(exc, StepError) else f"{args.command} failed: {type(exc).__name__}: {exc}"
        print(f"error: {what.splitlines()[0] if what else type(exc).__name__} (rerun with -v for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
