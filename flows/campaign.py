"""Flows for one campaign: simulate, detect (cameras in parallel), then the merge steps.

The same flows run on the default local task runner (threads) or on a Dask cluster:
``task_runner_for(dask_address)`` picks the runner; nothing else changes.
"""

from __future__ import annotations

from prefect import flow
from prefect.task_runners import ThreadPoolTaskRunner

from shakecam.steps import MERGE_STEPS as MERGE_STEP_NAMES
from tasks import steps

#: the merge steps after detection, in pipeline order (each one reads the previous ones' files)
MERGE_STEPS = {name: steps.MERGE_TASKS[name] for name in MERGE_STEP_NAMES}


def task_runner_for(dask_address: str | None, max_workers: int | None = None):
    """Local threads by default; a DaskTaskRunner on an existing cluster when an address is given."""
    if dask_address:
        from prefect_dask import DaskTaskRunner

        return DaskTaskRunner(address=dask_address)
    return ThreadPoolTaskRunner(max_workers=max_workers)


@flow(name="simulate-campaign")
def simulate_flow(scenario: str, out_dir: str, seed: int = 0, progress: bool = True, audio: bool = True) -> str:
    return steps.simulate(scenario, out_dir, seed, progress, audio)


def _detect_cameras(campaign_dir: str, results_dir: str, params: dict, progress: bool) -> list[str]:
    """Validate, then detect every camera in parallel on the flow's task runner."""
    cameras = steps.validate(campaign_dir)
    futures = [steps.detect_camera.submit(campaign_dir, results_dir, cam, params, progress) for cam in cameras]
    return [f.result() for f in futures]


@flow(name="detect-campaign")
def detect_flow(campaign_dir: str, results_dir: str, params: dict, progress: bool = True) -> list[str]:
    """Per camera, in parallel: decode, detect every tag on every frame -> stages/detect/<camera>.parquet."""
    return _detect_cameras(campaign_dir, results_dir, params, progress)


@flow(name="campaign-step", flow_run_name="{step}")
def step_flow(step: str, campaign_dir: str, results_dir: str, params: dict):
    """One merge step alone (what a dvc.yaml stage runs)."""
    return MERGE_STEPS[step](campaign_dir, results_dir, params)


@flow(name="evaluate-campaign")
def evaluate_flow(campaign_dir: str, results_dir: str, params: dict, with_truth: bool = True) -> tuple[str, str]:
    """metrics.json (with the errors against truth/ when present) and report.html."""
    out = steps.metrics(campaign_dir, results_dir, params, with_truth)
    steps.report(results_dir, campaign_dir)
    return out


@flow(name="process-campaign")
def process_campaign(campaign_dir: str, results_dir: str, params: dict, evaluate: bool = False,
                     progress: bool = True) -> tuple[str, str]:
    """The whole campaign: detect (parallel per camera) -> sync -> restore -> measure -> smooth
    -> sysid -> metrics -> report."""
    _detect_cameras(campaign_dir, results_dir, params, progress)
    for task in MERGE_STEPS.values():
        task(campaign_dir, results_dir, params)
    out = steps.metrics(campaign_dir, results_dir, params, evaluate)
    steps.report(results_dir, campaign_dir)
    return out


@flow(name="build-report")
def report_flow(results_dir: str, campaign_dir: str | None = None) -> str:
    return steps.report(results_dir, campaign_dir)


@flow(name="make-dataset")
def dataset_flow(name: str, out_root: str, seed: int, n_train: int, n_val: int, n_test: int) -> str:
    """Paired blurry/sharp tag crops for the deblurring model (versioned by DVC)."""
    return steps.make_dataset(name, out_root, seed, n_train, n_val, n_test)


@flow(name="train-deblur")
def train_flow(dataset_dir: str, out_path: str, minutes: float, seed: int = 0, max_steps: int | None = None) -> dict:
    """Train the Ghost-DeblurGAN-style generator; writes the model and its model card."""
    return steps.train_deblur(dataset_dir, out_path, minutes, seed, max_steps)


# ------------------------------------------------------------ deployment entrypoints (prefect.yaml)
#: where a deployment run writes when no results folder is given (relative to the repository,
#: which prefect.yaml's pull step makes the working directory; not data/results/demo, DVC's)
DEPLOYMENT_RESULTS_ROOT = "data/results/lab"


@flow(name="run-campaign")
def run_campaign(campaign_dir: str, results_dir: str | None = None, params_file: str | None = "params.yaml",
                 evaluate: bool = False, dask_address: str | None = None) -> str:
    """`shakecam run` as a Prefect deployment (prefect.yaml, docs/lab.md): a deployment run gets
    JSON parameters, so it names a params.yaml (None: the defaults) instead of the merged dict
    ``process_campaign`` takes; ``results_dir`` defaults to ``data/results/lab/<campaign folder>``.
    Runs ``process_campaign`` as a subflow; returns the metrics.json path."""
    from pathlib import Path

    from prefect import get_run_logger

    from shakecam.params import load_params

    params = load_params(params_file)
    results_dir = results_dir or str(Path(DEPLOYMENT_RESULTS_ROOT) / Path(campaign_dir).resolve().name)
    metrics_path, table = process_campaign.with_options(task_runner=task_runner_for(dask_address))(
        campaign_dir, results_dir, params, evaluate, False)
    get_run_logger().info("results: %s\n%s", Path(results_dir).resolve(), table)
    return metrics_path
