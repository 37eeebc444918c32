"""One BLAS thread, one OpenCV thread: around the computations whose bits must not depend on the thread count.

OpenBLAS splits a product between its threads and sums the parts in an order set by how many
there are, so the last bits of a result move between a 2-core local run, a Dask worker (which
starts with ``OMP_NUM_THREADS=1``) and a larger machine. For the template fit's (10 x 10^4)
products one thread is also the faster (7.5 us against 9 us with two, measured on 2 cores).
OpenCV likewise splits a warp of the fit's 80-144 px templates between its threads, which
costs more than it saves (best of 30 x 200 warps of 99 x 99 px, 2 shared cores: 32 us at one
thread, 39 us at two) and moved 1 in 7500 of the demo's rows by 1e-14 px.

Both counts are process-wide. OpenBLAS's ``openblas_set_num_threads`` (which threadpoolctl
calls) sets one global count, whichever thread calls it (measured with numpy 2.4's OpenBLAS
0.3.31: a limit set and left by one thread changed the count another thread was working
under). So a block per caller that restores what it found is wrong when callers overlap: the
demo's three cameras detect in threads of one process, the first to finish restored two BLAS
threads under the two still running, and 2 of cam3's 36483 rows moved by 9e-8 px between
reruns (DVC then reran every stage after detect). The pins here are counted across threads:
the first block in sets one thread, the last one out restores the count found.

There are two OpenBLAS libraries in the process, NumPy's and SciPy's (loaded when scipy.linalg or
a module using it is first imported), each with its own count. Every block pins whatever BLAS
library is loaded when it starts and was not pinned yet: a block entered while another holds the
pin still pins SciPy's if it was loaded since (measured: the lab's local run identified the modes
with SciPy's OpenBLAS at two threads while a detection elsewhere held the pin, a Dask worker at one,
and modal.json's SSI modes differed in their last bits). So every pipeline step (shakecam/steps)
runs inside one block, whatever it computes: a step's bits then depend neither on what other
threads of the process are doing nor on the machine's core count, and match a Dask worker's.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

from threadpoolctl import ThreadpoolController

__all__ = ["one_blas_thread", "one_opencv_thread"]

_LOCK = threading.Lock()
_blas_users = 0
_blas_pinned: dict[str, tuple[object, int]] = {}  # library file -> (its controller, its count before the pin)
_opencv_users = 0
_opencv_threads_before = 0


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """One BLAS thread in the process while any such block runs; the count found comes back after the last."""
    global _blas_users
    with _LOCK:
        _blas_users += 1
        for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
            if lib.filepath not in _blas_pinned:
                _blas_pinned[lib.filepath] = (lib, lib.num_threads)
                lib.set_num_threads(1)
    try:
        yield
    finally:
        with _LOCK:
            _blas_users -= 1
            if _blas_users == 0:
                for lib, before in _blas_pinned.values():
                    lib.set_num_threads(before)
                _blas_pinned.clear()


@contextlib.contextmanager
def one_opencv_thread() -> Iterator[None]:
    """One OpenCV thread in the process while any such block runs; the count found comes back after the last."""
    import cv2  # here: identification pins BLAS only and never needs OpenCV

    global _opencv_users, _opencv_threads_before
    with _LOCK:
        if _opencv_users == 0:
            _opencv_threads_before = cv2.getNumThreads()
            cv2.setNumThreads(1)
        _opencv_users += 1
    try:
        yield
    finally:
        with _LOCK:
            _opencv_users -= 1
            if _opencv_users == 0:
                cv2.setNumThreads(_opencv_threads_before)
