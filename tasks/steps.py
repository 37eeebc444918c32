"""One Prefect task per pipeline step; each calls exactly one shakecam function."""

from __future__ import annotations

from prefect import get_run_logger, task

from shakecam import pipeline


@task(name="simulate-campaign", retries=0)
def simulate(scenario: str, out_dir: str, seed: int, progress: bool = True) -> str:
    from shakecam.simulate import simulate_campaign

    get_run_logger().info("simulating scenario %s (seed %d) into %s", scenario, seed, out_dir)
    return str(simulate_campaign(scenario, out_dir, seed=seed, progress=progress))


@task(name="validate-campaign")
def validate(campaign_dir: str) -> list[str]:
    campaign = pipeline.validate_inputs(campaign_dir)
    return campaign.camera_names


# Decoding a video is the usual transient failure (a network share hiccup): retry once.
@task(name="detect-camera", task_run_name="detect-{camera}", retries=1, retry_delay_seconds=5)
def detect_camera(campaign_dir: str, results_dir: str, camera: str, params: dict, progress: bool = True) -> str:
    path = pipeline.detect_step(campaign_dir, results_dir, camera, params, progress=progress)
    get_run_logger().info("camera %s: detections written to %s", camera, path)
    return str(path)


@task(name="synchronise")
def synchronise(campaign_dir: str, results_dir: str, params: dict) -> str:
    sync_path, _ = pipeline.sync_step(campaign_dir, results_dir, params)
    return str(sync_path)


@task(name="restore-detections")
def restore(campaign_dir: str, results_dir: str, params: dict) -> list[str]:
    from shakecam.restore import restore_step

    return [str(p) for p in restore_step(campaign_dir, results_dir, params)]


@task(name="measure-displacement")
def measure(campaign_dir: str, results_dir: str, params: dict) -> str:
    return str(pipeline.measure_step(campaign_dir, results_dir, params))


@task(name="smooth-displacement")
def smooth(campaign_dir: str, results_dir: str, params: dict) -> str:
    from shakecam.fill import smooth_step

    return str(smooth_step(campaign_dir, results_dir, params))


@task(name="identify-modes")
def identify(campaign_dir: str, results_dir: str, params: dict) -> str:
    from shakecam.modal import sysid_step

    return str(sysid_step(campaign_dir, results_dir, params))


@task(name="build-report")
def report(results_dir: str, campaign_dir: str | None = None) -> str:
    from shakecam.report import build_report

    return str(build_report(results_dir, campaign_dir))


@task(name="compute-metrics")
def metrics(campaign_dir: str, results_dir: str, params: dict, with_truth: bool) -> tuple[str, str]:
    path, text = pipeline.metrics_step(campaign_dir, results_dir, params, with_truth=with_truth)
    return str(path), text


@task(name="make-dataset")
def make_dataset(name: str, out_root: str, seed: int, n_train: int, n_val: int, n_test: int) -> str:
    from shakecam.deblur.dataset import make_dataset as make

    return str(make(name, out_root, n_train=n_train, n_val=n_val, n_test=n_test, seed=seed))


@task(name="train-deblur")
def train_deblur(dataset_dir: str, out_path: str, minutes: float, seed: int, max_steps: int | None) -> dict:
    from shakecam.deblur.train import train

    return train(dataset_dir, out_path, minutes=minutes, seed=seed, max_steps=max_steps)
