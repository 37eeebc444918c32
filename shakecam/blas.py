"""One BLAS thread around the computations whose bits must not depend on the caller's thread count.

OpenBLAS splits a product between its threads and sums the parts in an order set by how many
there are, so the last bits of a result move between a 2-core local run, a Dask worker (which
starts with ``OMP_NUM_THREADS=1``) and a larger machine. For the template fit's (10 x 10^4)
products one thread is also the faster (7.5 us against 9 us with two, measured on 2 cores).

Pin and restore in the same thread: with numpy 2.4's OpenBLAS 0.3.31, a count set from a
worker thread (a Prefect task's) holds for that thread only (measured: a restore from another
thread left the main thread at one), so a limit shared and counted across threads would
restore the wrong one. Each caller's ``with`` block is its own.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from threadpoolctl import threadpool_limits


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with one BLAS thread in this thread; the caller's limits come back after."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield
