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


def test_a_blas_library_loaded_while_pinned_is_pinned_by_the_next_block():
    # NumPy and SciPy each bring an OpenBLAS with its own count. A block entered while another
    # holds the pin must still pin SciPy's where it was loaded in between (the lab's local run
    # identified modes with SciPy's at two threads, a Dask worker at one: modal.json differed).
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import numpy\n"
        "from threadpoolctl import threadpool_info\n"
        "from shakecam.blas import one_blas_thread\n"
        "with one_blas_thread():\n"
        "    import scipy.linalg\n"
        "    with one_blas_thread():\n"
        "        counts = sorted((i['filepath'].rsplit('/', 1)[-1], i['num_threads']) for i in threadpool_info()\n"
        "                        if i['user_api'] == 'blas')\n"
        "print('IN', counts)\n"
        "print('AFTER', sorted(i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'))\n")
    repo = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, timeout=120,
                       env={"PYTHONPATH": str(repo), "PATH": "/usr/bin:/bin", "OPENBLAS_NUM_THREADS": "2"})
    assert r.returncode == 0, r.stderr
    inside = eval(r.stdout.split("IN ", 1)[1].splitlines()[0])
    assert len(inside) == 2 and all(n == 1 for _, n in inside), inside  # NumPy's and SciPy's
    assert r.stdout.split("AFTER ", 1)[1].strip() == "[2, 2]", r.stdout  # both restored
