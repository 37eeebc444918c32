"""Independent pieces of work spread over the machine's cores, results in the order of the jobs.

Processes, not threads: the work is NumPy/SciPy loops over small arrays that hold the GIL.
"spawn", not fork: a step may run in a Prefect worker thread, and forking a process that has
threads can deadlock the child. Each worker imports what it needs (~1-2 s), so this pays only
for jobs of several seconds each (the simulator's camera videos, the virtual-gap fills).
Results do not depend on the number of workers: every job is computed alone, the same way.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context

log = logging.getLogger(__name__)


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity: a container's or a Dask worker's share)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def map_processes(fn: Callable, jobs: Sequence[tuple], max_workers: int | None = None) -> list:
    """``[fn(*job) for job in jobs]``, in up to ``max_workers`` processes (default: the cores).

    ``fn`` must be a module-level function and every argument picklable. One job or one core:
    in this process. A script that calls this outside ``if __name__ == "__main__":`` cannot
    spawn workers (each would rerun the script): the jobs then run here, with a warning.
    """
    jobs = list(jobs)
    n = min(len(jobs), max_workers or available_cores())
    if n > 1:
        try:
            with ProcessPoolExecutor(max_workers=n, mp_context=get_context("spawn")) as pool:
                return list(pool.map(fn, *zip(*jobs)))
        except BrokenProcessPool:
            log.warning("%s: worker processes failed to start (a script without an `if __name__ == "
                        "\"__main__\":` guard?): running the %d jobs in this process", fn.__name__, len(jobs))
    return [fn(*job) for job in jobs]
