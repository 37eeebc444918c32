"""The lab server's Prefect deployment (prefect.yaml; docs/lab.md, "Lab server: Prefect deployment"),
once end to end with the commands a lab types: a real `prefect server start` on loopback (own
PREFECT_HOME and database), `prefect work-pool create --type process`, `prefect --no-prompt
deploy --all` from the repository, `prefect deployment run run-campaign/shakecam` on
tests/data/tiny-independent, picked up by `prefect worker start --run-once`; the flow run is
COMPLETED and its results folder holds metrics.json and displacement.parquet.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from conftest import DATA, REPO
from test_lab import prefect_server  # noqa: F401 - the fixture: a real server on loopback

pytestmark = pytest.mark.slow

PREFECT = str(Path(sys.executable).parent / "prefect")
POOL = "shakecam-lab"
UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")


def _env(api_url: str) -> dict:
    return {**os.environ, "PREFECT_API_URL": api_url, "PYTHONPATH": str(REPO), "PREFECT_SERVER_ANALYTICS_ENABLED":
            "false", "DO_NOT_TRACK": "1", "PREFECT_WORKER_QUERY_SECONDS": "2"}


def _prefect(*args: str, env: dict, timeout: float = 120) -> str:
    r = subprocess.run([PREFECT, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"prefect {' '.join(args)}: exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def _kill_tree(proc: subprocess.Popen) -> None:
    """The worker and the flow-run processes it started (those run in sessions of their own)."""
    import psutil

    try:
        children = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        children = []
    for child in children:
        try:
            child.kill()
        except psutil.NoSuchProcess:
            pass
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as resp:
        return json.loads(resp.read())


def test_deployment_run_on_a_process_worker(prefect_server, tmp_path):  # noqa: F811
    env = _env(prefect_server)
    campaign = tmp_path / "tiny"
    shutil.copytree(DATA / "tiny-independent", campaign)
    results = tmp_path / "res"

    t0 = time.perf_counter()
    _prefect("work-pool", "create", POOL, "--type", "process", env=env)
    _prefect("--no-prompt", "deploy", "--all", env=env, timeout=300)
    t_deployed = time.perf_counter()
    dep = _get(f"{prefect_server}/deployments/name/run-campaign/shakecam")
    assert dep["work_pool_name"] == POOL and dep["schedules"] == []
    assert dep["pull_steps"] == [{"prefect.deployments.steps.set_working_directory": {"directory": str(REPO)}}]
    assert _get(f"{prefect_server}/deployments/name/run-lab/shakecam")["work_pool_name"] == POOL

    # params_file keeps its default, params.yaml relative to the checkout: found only because the
    # pull step made the repository the flow run's working directory
    out = _prefect("deployment", "run", "run-campaign/shakecam", "--params",
                   json.dumps({"campaign_dir": str(campaign), "results_dir": str(results), "evaluate": True}),
                   env=env)
    flow_run_id = UUID.search(out).group(0)

    log_path = tmp_path / "worker.log"
    with open(log_path, "w") as log:
        worker = subprocess.Popen([PREFECT, "worker", "start", "--pool", POOL, "--run-once"], cwd=tmp_path,
                                  env={**env, "PREFECT_LOGGING_LEVEL": "INFO"}, stdout=log,
                                  stderr=subprocess.STDOUT, start_new_session=True)
        try:
            rc = worker.wait(timeout=300)
        finally:
            if worker.poll() is None:
                _kill_tree(worker)
    t_done = time.perf_counter()
    worker_log = log_path.read_text()

    run = _get(f"{prefect_server}/flow_runs/{flow_run_id}")
    assert rc == 0 and run["state"]["type"] == "COMPLETED", f"{run['state']}\n{worker_log[-6000:]}"
    metrics = json.loads((results / "metrics.json").read_text())
    assert "truth" in metrics and (results / "displacement.parquet").stat().st_size > 0
    print(f"\ndeployment test: pool + deploy {t_deployed - t0:.1f} s; deployment run -> worker done "
          f"{t_done - t_deployed:.1f} s; flow run {run['total_run_time']:.1f} s "
          f"(start {run['start_time']}, end {run['end_time']})")
