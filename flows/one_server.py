"""`python -m flows.one_server COMMAND...`: one temporary Prefect server for every step of a command.

Each `shakecam` command that runs a flow needs a Prefect API. Without ``PREFECT_API_URL`` each
starts its own temporary server (a uvicorn subprocess: 12-35 s on 2 cores, measured by
stages/timing/orchestration-<command>.json), and `dvc repro` of the demo runs 8 such commands,
one per stage. This wrapper starts one server (Prefect's own ``SubprocessASGIServer``, the
same the commands would start), exports its ``PREFECT_API_URL`` to the command it runs (e.g.
``dvc repro evaluate``), and stops it when the command ends. The flow runs are then visible in
one server for as long as it lives. A configured ``PREFECT_API_URL`` is left as it is.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

from flows.cli import _quiet_prefect_defaults


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print("usage: python -m flows.one_server COMMAND [ARG...]", file=sys.stderr)
        return 2
    if os.environ.get("PREFECT_API_URL"):
        return subprocess.call(argv)
    _quiet_prefect_defaults()
    from prefect.server.api.server import SubprocessASGIServer

    t0 = time.perf_counter()
    server = SubprocessASGIServer()
    server.start()  # waits up to PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS (120: flows/cli.py)
    print(f"Prefect server for this run: {server.api_url} (started in {time.perf_counter() - t0:.1f} s)",
          file=sys.stderr)
    try:
        return subprocess.call(argv, env={**os.environ, "PREFECT_API_URL": server.api_url})
    except KeyboardInterrupt:
        return 130
    finally:
        server.stop()


if __name__ == "__main__":
    sys.exit(main())
