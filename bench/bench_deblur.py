"""ms per crop of the deblurring generator on ONE CPU thread (issue 3: LDD <= 5 ms per 128 px crop).

    OMP_NUM_THREADS=1 python bench/bench_deblur.py [MODEL.pt ...] [--runs 200] [--config '{"fpn": 16}']

For each model (default: models/deblur/ghost-v2.pt and ghost-v1.pt when present) and
crop size (96, 128 px): the generator as ``load_deblur_fn`` runs it (eval, channels-last
weights, ``torch.inference_mode``), one (1, 1, s, s) crop per call, ``--warmup`` calls,
then ``--runs`` timed calls; models and sizes are interleaved round by round so that
load from other processes on a shared machine hits them alike. Prints wall-clock
median / min / p90 ms per crop, the median of the thread's CPU time (less sensitive to
other processes taking the core, not to their cache pressure), n_params, and the
end-to-end ``deblur_fn`` (uint8 in/out, padding) at 128 px. On a loaded machine compare
models within one run and read the minimum as the unloaded figure. ``--config JSON`` adds an untrained ghost-v2 with these GeneratorConfig
overrides (architecture search without training).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam.deblur.model import GeneratorConfig, GhostDeblurGenerator, count_params  # noqa: E402
from shakecam.deblur.train import _prepare_inference, load_deblur_fn, load_generator  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", type=Path)
    ap.add_argument("--sizes", type=int, nargs="+", default=[96, 128])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--config", action="append", default=[], help="JSON GeneratorConfig overrides (untrained v2)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    models = a.models or [p for p in (REPO / "models/deblur/ghost-v2.pt", REPO / "models/deblur/ghost-v1.pt")
                          if p.exists()]
    nets = {}
    for p in models:
        g, _ = load_generator(p)
        nets[p.stem] = (g, load_deblur_fn(p, num_threads=a.threads))
    for k, c in enumerate(a.config):
        g = _prepare_inference(GhostDeblurGenerator(GeneratorConfig(**json.loads(c))))
        nets[f"untrained{k} {c}"] = (g, None)
    rng = np.random.default_rng(0)
    xs = {s: torch.from_numpy(rng.uniform(-1, 1, (1, 1, s, s)).astype(np.float32)) for s in a.sizes}
    crop = rng.integers(0, 256, (128, 128), dtype=np.uint8)
    ts = {(n, s): [] for n in nets for s in a.sizes}
    tc = {(n, s): [] for n in nets for s in a.sizes}
    tf = {n: [] for n in nets if nets[n][1] is not None}
    with torch.inference_mode():
        for n, (g, _) in nets.items():
            for s in a.sizes:
                for _ in range(a.warmup):
                    g(xs[s])
        for _ in range(a.runs):
            for n, (g, fn) in nets.items():
                for s in a.sizes:
                    c = time.thread_time()
                    t = time.perf_counter()
                    g(xs[s])
                    ts[(n, s)].append(time.perf_counter() - t)
                    tc[(n, s)].append(time.thread_time() - c)
                if fn is not None:
                    t = time.perf_counter()
                    fn(crop)
                    tf[n].append(time.perf_counter() - t)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, OMP_NUM_THREADS="
          f"{os.environ.get('OMP_NUM_THREADS')}, runs {a.runs} after {a.warmup} warm-up, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print(f"{'model':40s} {'params':>7s} {'px':>4s} {'median ms':>10s} {'min ms':>7s} {'p90 ms':>7s}"
          f" {'cpu median ms':>14s}")
    for n, (g, _) in nets.items():
        for s in a.sizes:
            v = np.array(ts[(n, s)]) * 1e3
            c = np.array(tc[(n, s)]) * 1e3
            print(f"{n:40s} {count_params(g):7d} {s:4d} {np.median(v):10.2f} {v.min():7.2f} {np.percentile(v, 90):7.2f}"
                  f" {np.median(c):14.2f}")
        if n in tf:
            v = np.array(tf[n]) * 1e3
            print(f"{n + ' deblur_fn uint8':40s} {'':7s} {128:4d} {np.median(v):10.2f} {v.min():7.2f} "
                  f"{np.percentile(v, 90):7.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
