"""shakecam.parallel: jobs in worker processes give what they give in this one, in the jobs' order."""

from __future__ import annotations

import operator

from shakecam.parallel import available_cores, map_processes


def test_results_in_the_order_of_the_jobs_whatever_the_workers():
    jobs = [(i, 3) for i in range(7)]
    expected = [operator.pow(*j) for j in jobs]
    assert map_processes(operator.pow, jobs, max_workers=1) == expected
    assert map_processes(operator.pow, jobs, max_workers=2) == expected  # two spawned workers
    assert map_processes(operator.pow, [], max_workers=2) == []
    assert available_cores() >= 1
