"""Lab-wide processing (flows/lab.py, flows/lab_cli.py, docs/lab.md).

- run-all over 2 smoke campaigns + 1 with a corrupt video: the two complete, the corrupt
  one is reported (file named) in lab_summary.json, exit code 1;
- resume: a run killed (SIGKILL) after one campaign's detection, rerun: finished cameras
  are not redone and the results are byte-identical to an unbroken run;
- slow: the same flow on a 2-worker dask LocalCluster against a real Prefect server on
  loopback: identical results; and with one worker SIGKILLed mid-run: still exit 0, identical
  results, only the dead worker's tasks rerun (by Dask);
- compare: one row per metrics file, provenance and the parameters that differ;
- the resume manifests' logic, without Prefect.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, cli_env
from flows import lab
from shakecam.errors import CampaignError
from shakecam.io import read_json

CONTRACT_FILES = ["displacement.parquet", "detections/cam1.parquet", "detections/cam2.parquet", "sync.json",
                  "poses.json", "modal.json"]


def run_lab_cli(*args: str, env: dict | None = None, timeout: float = 600,
                server: bool = True) -> subprocess.CompletedProcess:
    """`shakecam run-all|compare ...` in a subprocess (``server=False``: without the session's Prefect server)."""
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=cli_env(server, **(env or {})))


def _numbers(doc):
    """Every number of a JSON document, in order (keys, bools and strings too, compared as they are)."""
    if isinstance(doc, dict):
        return [x for k in sorted(doc) for x in [k, *_numbers(doc[k])]]
    if isinstance(doc, list):
        return [x for v in doc for x in _numbers(v)]
    return [doc]


def _assert_same_result(path: Path, ref: Path) -> None:
    """The same bytes; modal.json the same to 1e-12 relative. Its SSI modes still move in their last
    bits between processes with different histories (two variants seen: the lab's local run, a rerun
    after a kill and a Dask run each gave one or the other, the sysid step run alone always the
    same; every input identical): the cause is not found yet (docs/lab.md)."""
    if path.name != "modal.json":
        assert path.read_bytes() == ref.read_bytes(), path
        return
    a, b = _numbers(json.loads(path.read_text())), _numbers(json.loads(ref.read_text()))
    assert len(a) == len(b), path
    for x, y in zip(a, b):
        if isinstance(x, float) and isinstance(y, float):
            if not (np.isnan(x) and np.isnan(y)):
                assert x == pytest.approx(y, rel=1e-12, abs=1e-300), (path, x, y)
        else:
            assert x == y, (path, x, y)


@pytest.fixture(scope="module")
def campaigns(smoke_campaign, tmp_path_factory) -> dict[str, Path]:
    """s0, s1: smoke campaigns (seeds 0, 1); corrupt: s0 with cam2's video replaced by garbage."""
    from shakecam.simulate import simulate_campaign

    root = tmp_path_factory.mktemp("lab-campaigns")
    s0 = root / "s0"
    shutil.copytree(smoke_campaign, s0)
    s1 = simulate_campaign("smoke", root / "s1", seed=1, progress=False)
    corrupt = root / "corrupt"
    shutil.copytree(smoke_campaign, corrupt)
    # seeded garbage: os.urandom bytes now and then parse as a container whose stream then fails
    # to decode (another clear error, "no frame could be decoded"), which made this test flaky
    (corrupt / "videos" / "cam2.mp4").write_bytes(np.random.default_rng(0).bytes(300_000))
    return {"s0": s0, "s1": Path(s1), "corrupt": corrupt}


@pytest.fixture(scope="module")
def lab_params(core_params) -> str:
    """The lab tests check orchestration (parallelism, failure isolation, resume, Dask), not the
    figures: every run-all here runs without the side experiments (conftest.SIDE_EXPERIMENTS_OFF)."""
    return core_params


@pytest.fixture(scope="module")
def local_run(campaigns, lab_params, tmp_path_factory):
    out = tmp_path_factory.mktemp("lab-local")
    t0 = time.perf_counter()
    r = run_lab_cli("run-all", str(campaigns["s0"]), str(campaigns["s1"]), str(campaigns["corrupt"]),
                    "--out", str(out), "--evaluate", "--params", lab_params)
    print(f"run-all, 3 campaigns, local threads: {time.perf_counter() - t0:.1f} s")
    return out, r


# ------------------------------------------------------------------------------------------ (a)
@pytest.mark.slow
def test_run_all_completes_good_campaigns_and_reports_the_corrupt_one(local_run):
    out, r = local_run
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-5000:]
    summary = read_json(out / lab.SUMMARY_NAME)
    assert summary["status"] == "partial" and summary["n_ok"] == 2 and summary["n_failed"] == 1
    for name in ("s0", "s1"):
        c = summary["campaigns"][name]
        assert c["status"] == "ok" and c["error"] is None, c
        assert Path(c["metrics"]).is_file()
        assert set(c["cameras"].values()) == {"ran"}
        for f in CONTRACT_FILES + ["metrics.json", "report.html"]:
            assert (out / name / f).is_file(), f
        m = read_json(out / name / "metrics.json")
        assert m["provenance"]["params"]["detect"]["subpixel"] == "template"
        assert m["truth"]["base_multiview"]["rmse_x_mm"] < 0.5
    bad = summary["campaigns"]["corrupt"]
    assert bad["status"] == "failed" and bad["metrics"] is None
    assert bad["failed_step"] == "validate" and bad["error_type"] == "VideoError"
    assert "corrupt/videos/cam2.mp4" in bad["error"] and "not a readable video" in bad["error"]
    assert "\n" not in bad["error"]
    # the console table names it too
    line = next(ln for ln in r.stdout.splitlines() if ln.startswith("corrupt"))
    assert "failed" in line and "cam2.mp4" in line
    assert "2 of 3 campaigns ok" in r.stdout


# ------------------------------------------------------------------------------------------ (b)
def _wait_then_kill(proc: subprocess.Popen, ready, timeout_s: float = 300) -> None:
    t0 = time.monotonic()
    while not ready():
        assert proc.poll() is None, "run-all ended before the point where it was to be killed"
        assert time.monotonic() - t0 < timeout_s, "run-all never reached the point to kill it"
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)  # the flow process and its temporary Prefect server
    proc.wait(timeout=30)


@pytest.mark.slow
def test_resume_after_a_kill_redoes_only_unfinished_work(campaigns, local_run, lab_params, tmp_path):
    ref, _ = local_run
    out = tmp_path / "lab"
    args = ["run-all", str(campaigns["s0"]), str(campaigns["s1"]), "--out", str(out), "--evaluate",
            "--params", lab_params]
    done = [out / "s0" / "stages" / "detect" / f"{cam}.done.json" for cam in ("cam1", "cam2")]
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", *args], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=cli_env(), start_new_session=True)
    try:
        _wait_then_kill(proc, lambda: all(p.is_file() for p in done))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert read_json(out / lab.SUMMARY_NAME)["status"] == "running"  # killed mid-way
    assert not (out / "s1" / "metrics.json").is_file()
    kept = {p: p.stat().st_mtime_ns for p in (out / "s0" / "stages" / "detect").glob("*.parquet")}
    assert len(kept) == 2

    r = run_lab_cli(*args)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    summary = read_json(out / lab.SUMMARY_NAME)
    assert summary["status"] == "ok"
    assert summary["campaigns"]["s0"]["cameras"] == {"cam1": "skipped", "cam2": "skipped"}
    assert {p: p.stat().st_mtime_ns for p in kept} == kept  # not rewritten
    for name in ("s0", "s1"):
        for f in CONTRACT_FILES:
            _assert_same_result(out / name / f, ref / name / f)


# ------------------------------------------------------------------------------------------ (d)
@pytest.mark.slow
def test_compare_prints_a_row_per_metrics_file(local_run, tmp_path, capsys):
    from flows.lab_cli import compare_table, headline

    ref, _ = local_run
    other = json.loads((ref / "s0" / "metrics.json").read_text())
    other["provenance"]["params"]["detect"]["min_decision_margin"] = 30.0
    other["provenance"]["code_commit"] = "0123456789abcdef"
    exp = tmp_path / "exp-margin30" / "metrics.json"
    exp.parent.mkdir()
    exp.write_text(json.dumps(other))
    r = run_lab_cli("compare", str(ref), str(exp))
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 2 + 3, r.stdout  # header, rule, s0, s1 (results root), exp
    header = lines[0]
    for col in ("commit", "sync err ms", "base RMSE mm", "misses", "f Hz", "params vs first row"):
        assert col in header
    assert "synth-smoke-s0" in lines[2] and "synth-smoke-s1" in lines[3]
    assert "01234567" in lines[4] and "detect.min_decision_margin=30.0" in lines[4]
    h = headline(read_json(ref / "s0" / "metrics.json"))
    assert h["base_rmse_mm"] is not None and h["sync_offset_error_ms"] is not None and h["modal_frequencies_hz"]
    assert len(compare_table([ref / "s1"])) == 3
    with pytest.raises(CampaignError, match="no metrics.json"):
        compare_table([tmp_path / "nothing-here"])


# ---------------------------------------------------------------------------- manifests, registry
@pytest.mark.slow
def test_manifest_keys_and_outputs(tmp_path, smoke_campaign):
    from shakecam.params import merge_params

    params = merge_params(None)
    video = smoke_campaign / "videos" / "cam1.mp4"
    k = lab.detect_key(smoke_campaign, "cam1", video, params)
    assert k == lab.detect_key(smoke_campaign, "cam1", video, merge_params(None))
    assert k != lab.detect_key(smoke_campaign, "cam1", video, merge_params({"detect": {"min_decision_margin": 30.0}}))
    # a later step's parameters do not change detection's key, but do change that step's
    assert k == lab.detect_key(smoke_campaign, "cam1", video, merge_params({"sysid": {"n_modes": 2}}))
    fp = lab.campaign_fingerprint(smoke_campaign)
    assert "videos/cam1.mp4" in fp and "campaign.yaml" in fp
    a = lab.step_key("sysid", fp, [k], params)
    assert a != lab.step_key("sysid", fp, [k], merge_params({"sysid": {"n_modes": 2}}))
    assert a != lab.step_key("sysid", fp, ["other"], params)
    assert lab.step_key("sync", fp, [k], params) == lab.step_key("sync", fp, [k], merge_params({"sysid": {"n_modes": 2}}))

    # a video touched (new mtime) or changed: new key
    copy = tmp_path / "c"
    shutil.copytree(smoke_campaign, copy)
    v = copy / "videos" / "cam1.mp4"
    k1 = lab.detect_key(copy, "cam1", v, params)
    os.utime(v, ns=(v.stat().st_atime_ns, v.stat().st_mtime_ns + 10**9))
    assert lab.detect_key(copy, "cam1", v, params) != k1

    # outputs recorded by hash: a changed or deleted output invalidates the manifest
    res = tmp_path / "res"
    (res / "stages" / "restore").mkdir(parents=True)
    (res / "stages" / "restore" / "cam1.parquet").write_bytes(b"one")
    (res / "stages" / "timing").mkdir()
    (res / "stages" / "timing" / "detect-cam1.json").write_text("{}")
    outputs = lab.step_outputs("restore")
    m = lab.step_manifest_path(res, "restore")
    lab.write_manifest(m, res, "KEY", outputs)
    assert list(read_json(m)["outputs"]) == ["stages/restore/cam1.parquet"]
    assert lab.manifest_matches(m, res, "KEY", outputs)
    assert not lab.manifest_matches(m, res, "OTHER", outputs)
    (res / "stages" / "timing" / "detect-cam1.json").write_text('{"wall_s": 3}')  # timings are no output
    assert lab.manifest_matches(m, res, "KEY", outputs)
    (res / "stages" / "restore" / "cam1.parquet").write_bytes(b"two")
    assert not lab.manifest_matches(m, res, "KEY", outputs)
    assert not lab.manifest_matches(res / "absent.done.json", res, "KEY", outputs)


def test_every_merge_step_has_declared_outputs_params_and_code():
    from flows.campaign import MERGE_STEPS

    assert lab.LAB_STEPS[:len(MERGE_STEPS)] == tuple(MERGE_STEPS)
    for step in ("detect", *lab.LAB_STEPS):
        assert lab.step_outputs(step) and len(lab.code_hash(step)) == 64
    assert lab.code_hash("detect") != lab.code_hash("sysid")


def test_registry_and_names(tmp_path):
    for n in ("b", "a"):
        (tmp_path / "reg" / n).mkdir(parents=True)
        (tmp_path / "reg" / n / "campaign.yaml").write_text("name: x\n")
    (tmp_path / "reg" / "not-a-campaign").mkdir()
    assert [p.name for p in lab.discover_campaigns(tmp_path / "reg")] == ["a", "b"]
    y = tmp_path / "lab.yaml"
    y.write_text("campaigns:\n  - reg/a\n  - {path: reg/b}\n")
    assert lab.discover_campaigns(y) == [tmp_path / "reg" / "a", tmp_path / "reg" / "b"]
    p = tmp_path / "params.yaml"  # the registry dvc.yaml's foreach stages use
    p.write_text("lab:\n  campaigns_root: reg\n  campaigns: [b, a]\ndetect: {}\n")
    assert lab.discover_campaigns(p) == [tmp_path / "reg" / "b", tmp_path / "reg" / "a"]
    y.write_text("campaigns: reg/a\n")
    with pytest.raises(CampaignError, match="campaigns"):
        lab.discover_campaigns(y)
    with pytest.raises(CampaignError, match="not found"):
        lab.discover_campaigns(tmp_path / "missing")
    with pytest.raises(CampaignError, match="two campaigns named 'a'"):
        lab.campaign_names([tmp_path / "reg" / "a", tmp_path / "other" / "a"])


def test_run_all_bad_invocation_exits_2(tmp_path):
    # an error before any flow runs: found without a Prefect server (the fast suite starts none)
    r = run_lab_cli("run-all", "--registry", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), server=False)
    assert r.returncode == 2 and "campaign registry not found" in r.stderr
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------ (c)
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def prefect_server(tmp_path):
    """A real Prefect server on loopback, in its own PREFECT_HOME; yields its API URL."""
    port = _free_port()
    home = tmp_path / "prefect-server-home"
    home.mkdir()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    log = open(tmp_path / "prefect-server.log", "w")
    proc = subprocess.Popen([str(Path(sys.executable).parent / "prefect"), "server", "start", "--host", "127.0.0.1", "--port",
                             str(port)], env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}/api"
    try:
        t0 = time.monotonic()
        while True:
            assert proc.poll() is None, (tmp_path / "prefect-server.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() - t0 < 180, "prefect server did not come up"
            time.sleep(0.5)
        yield url
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()


@pytest.mark.slow
def test_same_flow_on_a_dask_local_cluster_gives_identical_results(campaigns, local_run, lab_params, prefect_server,
                                                                   tmp_path):
    from distributed import LocalCluster

    ref, _ = local_run
    env = {"PREFECT_API_URL": prefect_server, "PYTHONPATH": str(REPO)}
    out = tmp_path / "lab-dask"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, env=env) as cluster:
        t0 = time.perf_counter()
        r = run_lab_cli("run-all", str(campaigns["s0"]), str(campaigns["s1"]), "--out", str(out), "--evaluate",
                        "--params", lab_params,
                        "--dask-address", cluster.scheduler_address, env=env)
        print(f"run-all, 2 campaigns, dask LocalCluster (2 workers): {time.perf_counter() - t0:.1f} s")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    assert "warning" not in r.stderr.lower() or "PREFECT_API_URL" not in r.stderr
    summary = read_json(out / lab.SUMMARY_NAME)
    assert summary["status"] == "ok"
    for name in ("s0", "s1"):
        for f in CONTRACT_FILES:
            _assert_same_result(out / name / f, ref / name / f)
    # the task runs were recorded by the real server
    expected = 2 * (1 + 2 + len(lab.LAB_STEPS))  # per campaign: validate, 2 cameras, the merge steps
    t0, n = time.monotonic(), 0
    while n < expected and time.monotonic() - t0 < 30:  # task runs reach the server as events
        req = urllib.request.Request(f"{prefect_server}/task_runs/count", data=b"{}", method="POST",
                                     headers={"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=10) as resp:
            n = int(resp.read())
        time.sleep(0.5)
    assert n >= expected


def _scheduler_victim(dask_scheduler):
    """(address, keys it is processing) of a worker running a detection and holding no finished
    result in memory (so that killing it loses only running work), or None. Runs on the scheduler."""
    for ws in dask_scheduler.workers.values():
        running = sorted(str(ts.key) for ts in ws.processing)
        if any(k.startswith("detect_camera-") for k in running) and not ws.has_what:
            return ws.address, running
    return None


def _scheduler_executions(dask_scheduler) -> dict[str, int]:
    """key -> how many times the scheduler sent it to a worker (transition log). Runs on the scheduler."""
    n: dict[str, int] = {}
    for t in dask_scheduler.transition_log:
        if t.finish == "processing":
            n[str(t.key)] = n.get(str(t.key), 0) + 1
    return n


@pytest.mark.slow
def test_a_dask_worker_killed_mid_run_loses_nothing(campaigns, local_run, lab_params, prefect_server, tmp_path):
    """A worker SIGKILLed while it runs a camera's detection: run-all still exits 0, both campaigns
    complete and their results are byte-identical to the unbroken run.

    What reruns is decided by Dask, not by the flow: the scheduler sees the worker's connection
    drop and sends every task that was assigned to it (the one it was running, from the start,
    and any it had been sent but not yet started; in the runs measured, a detection, in 2 of 3
    also a campaign's sync) to a live worker; the nanny starts a new worker process in place of the dead one
    (~4 s). Each such task counts one "suspicious" failure (distributed.scheduler.allowed-failures,
    default 3, left as is: a task on 4 workers that die fails its campaign with KilledWorker). The
    Prefect task run is the same one (same id) run again, so the server ends with every run
    Completed.
    A finished task whose result was still held by the dead worker and still referenced by the
    flow would be recomputed too (Dask recomputes lost results that a client still wants); the
    flow drops a future once it has written its manifest, and the kill is timed when the victim
    holds no result, so the cameras finished before it are checked not to have been rewritten.
    The manifests play no part within one run: they matter when the flow process itself dies.
    """
    from distributed import Client, LocalCluster

    ref, _ = local_run
    env = {"PREFECT_API_URL": prefect_server, "PYTHONPATH": str(REPO)}
    out = tmp_path / "lab-dask-kill"
    manifests = {(n, cam): out / n / "stages" / "detect" / f"{cam}.done.json" for n in ("s0", "s1")
                 for cam in ("cam1", "cam2")}
    log = open(tmp_path / "run-all.log", "w")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, env=env) as cluster, Client(cluster.scheduler_address) as client:
        pids = client.run(os.getpid)  # worker address -> worker process id (the nanny is its parent)
        assert len(pids) == 2
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run-all", str(campaigns["s0"]),
                                 str(campaigns["s1"]), "--out", str(out), "--evaluate", "--params", lab_params,
                                 "--dask-address",
                                 cluster.scheduler_address], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, **env}, start_new_session=True)
        try:
            victim = None
            while victim is None:  # a camera done, and a worker busy with another one
                assert proc.poll() is None, "run-all ended before a worker could be killed"
                assert time.perf_counter() - t0 < 400, "run-all never got to a finished camera"
                time.sleep(0.2)
                if any(p.is_file() for p in manifests.values()):
                    victim = client.run_on_scheduler(_scheduler_victim)
            address, lost = victim
            finished = {cam: out / cam[0] / "stages" / "detect" / f"{cam[1]}.parquet"
                        for cam, p in manifests.items() if p.is_file()}
            kept = {cam: p.stat().st_mtime_ns for cam, p in finished.items()}
            os.kill(pids[address], signal.SIGKILL)
            t_kill = time.perf_counter() - t0
            rc = proc.wait(timeout=600)
            wall = time.perf_counter() - t0
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            log.close()
        executions = client.run_on_scheduler(_scheduler_executions)
        client.wait_for_workers(2, timeout=120)  # the nanny replaced the dead worker
        new_pids = client.run(os.getpid)
    print(f"run-all, 2 campaigns, dask LocalCluster (2 workers), one SIGKILLed at {t_kill:.1f} s while it ran "
          f"{lost}: {wall:.1f} s; finished before the kill: {sorted(finished)}; "
          f"sent to a worker more than once: {sorted(k for k, n in executions.items() if n > 1)}")
    text = (tmp_path / "run-all.log").read_text()
    assert rc == 0, text[-8000:]
    assert pids[address] not in new_pids.values() and len(new_pids) == 2
    summary = read_json(out / lab.SUMMARY_NAME)
    assert summary["status"] == "ok" and summary["n_ok"] == 2, summary
    for name in ("s0", "s1"):
        assert summary["campaigns"][name]["cameras"] == {"cam1": "ran", "cam2": "ran"}
        for f in CONTRACT_FILES:
            _assert_same_result(out / name / f, ref / name / f)
    # what ran twice: the tasks that were on the dead worker; not the cameras already done
    # (the scheduler may also move a queued task between workers, which the log counts too)
    assert set(lost) <= {k for k, n in executions.items() if n > 1}, (lost, executions)
    assert {cam: p.stat().st_mtime_ns for cam, p in finished.items()} == kept
    # the server: every task run completed, none left "Running" by the dead worker (same run ids)
    expected = 2 * (1 + 2 + len(lab.LAB_STEPS))
    t1, counts = time.monotonic(), {}
    while time.monotonic() - t1 < 30:  # task runs reach the server as events
        for state in ("COMPLETED", "RUNNING"):
            body = json.dumps({"task_runs": {"state": {"type": {"any_": [state]}}}}).encode()
            req = urllib.request.Request(f"{prefect_server}/task_runs/count", data=body, method="POST",
                                         headers={"Content-Type": "application/json"})
            with urllib.request.urlopen(req, timeout=10) as resp:
                counts[state] = int(resp.read())
        if counts == {"COMPLETED": expected, "RUNNING": 0}:
            break
        time.sleep(0.5)
    assert counts == {"COMPLETED": expected, "RUNNING": 0}, counts
