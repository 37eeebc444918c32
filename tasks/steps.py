"""One Prefect task per pipeline step; each calls exactly one shakecam function.

The step functions come from the registry (shakecam.steps.STEPS), imported when the task runs,
so that importing this module stays cheap (no torch, no OpenCV until a step needs them).
"""

from __future__ import annotations

import time

from prefect import get_run_logger, task

from shakecam.errors import CampaignError, StepError
from shakecam.layout import ResultsLayout, write_timing
from shakecam.steps import STEPS


def _run(step: str, results_dir: str, *args, **kwargs):
    """The registry's step function called with ``args``; an error that is not bad input names the
    step. The step's wall time goes to <results_dir>/stages/timing/<step>.json (detection times
    each camera itself, with its frame rate)."""
    t0 = time.perf_counter()
    try:
        out = STEPS[step].load()(*args, **kwargs)
    except CampaignError:
        raise
    except Exception as exc:
        raise StepError(step, exc) from exc
    if step != "detect":
        write_timing(ResultsLayout(results_dir), step, time.perf_counter() - t0)
    return out


@task(name="simulate-campaign", retries=0)
def simulate(scenario: str, out_dir: str, seed: int, progress: bool = True, audio: bool = True) -> str:
    from shakecam.simulate import simulate_campaign

    get_run_logger().info("simulating scenario %s (seed %d) into %s", scenario, seed, out_dir)
    return str(simulate_campaign(scenario, out_dir, seed=seed, progress=progress, with_audio=audio))


@task(name="validate-campaign")
def validate(campaign_dir: str) -> list[str]:
    from shakecam.steps.validate import validate_inputs

    return validate_inputs(campaign_dir).camera_names


# Decoding a video is the usual transient failure (a network share hiccup): retry once.
@task(name="detect-camera", task_run_name="detect-{camera}", retries=1, retry_delay_seconds=5)
def detect_camera(campaign_dir: str, results_dir: str, camera: str, params: dict, progress: bool = True) -> str:
    path = _run("detect", results_dir, campaign_dir, results_dir, camera, params, progress=progress)
    get_run_logger().info("camera %s: detections written to %s", camera, path)
    return str(path)


@task(name="synchronise")
def synchronise(campaign_dir: str, results_dir: str, params: dict) -> str:
    sync_path, _ = _run("sync", results_dir, campaign_dir, results_dir, params)
    return str(sync_path)


@task(name="restore-detections")
def restore(campaign_dir: str, results_dir: str, params: dict) -> list[str]:
    return [str(p) for p in _run("restore", results_dir, campaign_dir, results_dir, params)]


@task(name="measure-displacement")
def measure(campaign_dir: str, results_dir: str, params: dict) -> str:
    return str(_run("measure", results_dir, campaign_dir, results_dir, params))


@task(name="smooth-displacement")
def smooth(campaign_dir: str, results_dir: str, params: dict) -> str:
    return str(_run("smooth", results_dir, campaign_dir, results_dir, params))


@task(name="identify-modes")
def identify(campaign_dir: str, results_dir: str, params: dict) -> str:
    return str(_run("sysid", results_dir, campaign_dir, results_dir, params))


@task(name="build-report")
def report(results_dir: str, campaign_dir: str | None = None) -> str:
    return str(_run("report", results_dir, results_dir, campaign_dir))


@task(name="compute-metrics")
def metrics(campaign_dir: str, results_dir: str, params: dict, with_truth: bool) -> tuple[str, str]:
    path, text = _run("metrics", results_dir, campaign_dir, results_dir, params, with_truth=with_truth)
    return str(path), text


#: the merge steps' tasks, by registry name (flows.campaign runs them in shakecam.steps.MERGE_STEPS order)
MERGE_TASKS = {"sync": synchronise, "restore": restore, "measure": measure, "smooth": smooth, "sysid": identify}


@task(name="make-dataset")
def make_dataset(name: str, out_root: str, seed: int, n_train: int, n_val: int, n_test: int) -> str:
    from shakecam.deblur.dataset import make_dataset as make

    return str(make(name, out_root, n_train=n_train, n_val=n_val, n_test=n_test, seed=seed))


@task(name="train-deblur")
def train_deblur(dataset_dir: str, out_path: str, minutes: float, seed: int, max_steps: int | None) -> dict:
    from shakecam.deblur.train import train

    return train(dataset_dir, out_path, minutes=minutes, seed=seed, max_steps=max_steps)
