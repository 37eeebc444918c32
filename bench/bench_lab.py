"""Many campaigns: `shakecam run-all` wall time with threads, a 1-worker and a 2-worker Dask LocalCluster.

    .venv/bin/python bench/bench_lab.py [--n 6] [--out /tmp/shakecam-bench-lab]

Simulates N `smoke` campaigns (seeds 0..N-1; reused when already there), starts a real
Prefect server on loopback (Dask workers report to it through PREFECT_API_URL), then runs
`run-all --evaluate` on all of them three times into fresh results folders: the default
local task runner, `--dask-address` of a LocalCluster with 1 worker x 1 thread, and with
2 workers x 1 thread. Prints the wall time of each and whether every campaign's
displacement.parquet is byte-identical to the local run's.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}


def cli(*args: str, env: dict | None = None) -> float:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=REPO, env=env or ENV,
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if r.returncode != 0:
        sys.exit(f"failed: shakecam {' '.join(args)}\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0


def prefect_server(home: Path) -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {**ENV, "PREFECT_HOME": str(home)}
    env.pop("PREFECT_API_URL", None)
    proc = subprocess.Popen([str(Path(sys.executable).parent / "prefect"), "server", "start", "--host", "127.0.0.1",
                             "--port", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}/api"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 180:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                if resp.status == 200:
                    return proc, url
        except OSError:
            time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)
    sys.exit("prefect server did not come up")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--out", type=Path, default=Path("/tmp/shakecam-bench-lab"))
    args = ap.parse_args()
    camps = []
    t_sim = 0.0
    for seed in range(args.n):
        c = args.out / "campaigns" / f"smoke-s{seed}"
        if not (c / "campaign.yaml").is_file():
            t_sim += cli("simulate", "--scenario", "smoke", "--seed", str(seed), "--out", str(c), "--no-progress")
        camps.append(str(c))
    print(f"{args.n} smoke campaigns: simulated in {t_sim:.0f} s (0 = reused)")
    home = args.out / "prefect-home"
    home.mkdir(parents=True, exist_ok=True)
    server, url = prefect_server(home)
    env = {**ENV, "PREFECT_API_URL": url}
    times = {}
    try:
        from distributed import LocalCluster

        runs = [("local (threads)", None), ("dask, 1 worker x 1 thread", 1), ("dask, 2 workers x 1 thread", 2)]
        for label, n_workers in runs:
            res = args.out / "results" / label.split(",")[0].split(" ")[0] / str(n_workers or 0)
            shutil.rmtree(res, ignore_errors=True)
            if n_workers is None:
                times[label] = (cli("run-all", *camps, "--out", str(res), "--evaluate", env=env), res)
                continue
            with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None, env={"PREFECT_API_URL": url, "PYTHONPATH": str(REPO)}) as cl:
                times[label] = (cli("run-all", *camps, "--out", str(res), "--evaluate", "--dask-address",
                                    cl.scheduler_address, env=env), res)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
    ref = times["local (threads)"][1]
    load = os.getloadavg()[0]
    print(f"run-all --evaluate on {args.n} campaigns, 2 cores (load average now {load:.1f}):")
    for label, (sec, res) in times.items():
        same = all((res / Path(c).name / "displacement.parquet").read_bytes()
                   == (ref / Path(c).name / "displacement.parquet").read_bytes() for c in camps)
        print(f"  {label:<28} {sec:7.1f} s   displacement.parquet identical to local: {same}")


if __name__ == "__main__":
    main()
