"""Flows for one campaign: simulate, detect (cameras in parallel), sync, measure, metrics.

The same flow runs on the default local task runner (threads) or on a Dask cluster:
``task_runner_for(dask_address)`` picks the runner; nothing else changes.
"""

from __future__ import annotations

from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from tasks import steps


def task_runner_for(dask_address: str | None, max_workers: int | None = None):
    """Local threads by default; a DaskTaskRunner on an existing cluster when an address is given."""
    if dask_address:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(address=dask_address)
    return ThreadPoolTaskRunner(max_workers=max_workers)


@flow(name="simulate-campaign", log_prints=False)
def simulate_flow(scenario: str, out_dir: str, seed: int = 0, progress: bool = True) -> str:
    return steps.simulate(scenario, out_dir, seed, progress)


@flow(name="detect-campaign")
def detect_flow(campaign_dir: str, results_dir: str, params: dict, progress: bool = True) -> list[str]:
    """Per camera, in parallel: decode, detect every tag on every frame -> stages/detect/<camera>.parquet."""
    cameras = steps.validate(campaign_dir)
    futures = [steps.detect_camera.submit(campaign_dir, results_dir, cam, params, progress) for cam in cameras]
    return [f.result() for f in futures]


@flow(name="sync-campaign")
def sync_flow(campaign_dir: str, results_dir: str, params: dict) -> str:
    return steps.synchronise(campaign_dir, results_dir, params)


@flow(name="measure-campaign")
def measure_flow(campaign_dir: str, results_dir: str, params: dict) -> str:
    return steps.measure(campaign_dir, results_dir, params)


@flow(name="evaluate-campaign")
def evaluate_flow(campaign_dir: str, results_dir: str, params: dict, with_truth: bool = True) -> tuple[str, str]:
    return steps.metrics(campaign_dir, results_dir, params, with_truth)


@flow(name="process-campaign")
def process_campaign(campaign_dir: str, results_dir: str, params: dict, evaluate: bool = False,
                     progress: bool = True) -> tuple[str, str]:
    """The whole campaign: detect (parallel per camera) -> sync -> measure -> metrics."""
    cameras = steps.validate(campaign_dir)
    futures = [steps.detect_camera.submit(campaign_dir, results_dir, cam, params, progress) for cam in cameras]
    [f.result() for f in futures]
    steps.synchronise(campaign_dir, results_dir, params)
    steps.measure(campaign_dir, results_dir, params)
    return steps.metrics(campaign_dir, results_dir, params, evaluate)
