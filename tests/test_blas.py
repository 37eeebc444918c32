"""The one-thread pins hold across threads: a block that ends does not unpin another still running."""

from __future__ import annotations

import threading

import numpy as np
from threadpoolctl import threadpool_info, threadpool_limits

from shakecam.blas import one_blas_thread


def _blas_threads() -> int | None:
    counts = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    return counts[0] if counts else None


def test_overlapping_blas_pins_across_threads():
    # Cameras detect in threads of one process. OpenBLAS's thread count is process-wide, so
    # with a block per caller that restores what it found, the first camera to finish put
    # two threads back under the others (measured: 2 of the demo's cam3 rows moved by 9e-8
    # px between reruns). A product whose bits differ between one and two threads shows
    # which count a computation ran under.
    rng = np.random.default_rng(0)
    a = rng.standard_normal((300, 300))
    b = rng.standard_normal((300, 300))
    with threadpool_limits(limits=1, user_api="blas"):
        one = (a @ b).tobytes()
    with threadpool_limits(limits=2, user_api="blas"):
        two = (a @ b).tobytes()
    before = _blas_threads()
    first_in, second_in, first_out = threading.Event(), threading.Event(), threading.Event()
    seen = {}

    def first():
        with one_blas_thread():
            first_in.set()
            second_in.wait(10)
        first_out.set()

    def second():
        first_in.wait(10)
        with one_blas_thread():
            second_in.set()
            first_out.wait(10)
            seen["threads"] = _blas_threads()
            seen["bits"] = (a @ b).tobytes()

    threads = [threading.Thread(target=first), threading.Thread(target=second)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(20)
    assert seen["threads"] in (1, None)
    assert seen["bits"] == one
    assert _blas_threads() == before  # the count found comes back after the last block
    if before == 2 and one != two:  # the control: the bits do tell the counts apart here
        assert (a @ b).tobytes() == two
