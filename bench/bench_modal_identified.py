"""Which modes the record shows: the paper's chirp with and without a hammer tap (no video).

    PYTHONPATH=$PWD .venv/bin/python bench/bench_modal_identified.py --seeds 6 --noise-mm 0.02

The demo's frame (shakecam.simulate.structure.aluminium_three_story, f1 = 5.5 Hz, 2 %
Rayleigh) driven by the demo's velocity-limited chirp (2-17 s), exact state-space response,
relative to the base, sampled at 60 Hz, Gaussian noise of --noise-mm on every level; with
--tap also a 0.6 m/s tap on level 1 at 17.25 s (the demo's). The free vibration 17.05-22 s
is identified by every method (sysid.identify, the sysid step's band) and assessed
(sysid.assess_modes). Prints per seed and method the frequencies, identified flags, the
error against the frame's modes (%) and the error in units of frequency_std_hz; then the
counts: modes 2-3 identified without the tap (should be 0), all three identified with it,
the largest |error| of identified modes, and the share of |error| < 3 std.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from shakecam import sysid
from shakecam.simulate import structure as st

FREE_S = (17.05, 22.0)


def records():
    frame = st.aluminium_three_story(f1_hz=5.5, damping_ratio=0.02)
    base = st.demo_excitation(f1_hz=5.5, start_s=2.0, duration_s=15.0, tail_s=5.0, resonance_at_s=13.5,
                              fs_hz=600.0)
    motion = st.simulate_response(frame, base)
    out = {}
    for name, mo in (("chirp", motion), ("chirp+tap", st.add_impacts(frame, motion, [(17.25, 1, 600.0)]))):
        rel = mo.levels_mm[:, 1:] - mo.levels_mm[:, :1]
        out[name] = (mo.t_s[::10], rel[::10])
    return out, np.asarray(frame.modes().frequencies_hz, float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--noise-mm", type=float, default=0.02)
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    recs, f_true = records()
    f_range = (2.0 / (FREE_S[1] - FREE_S[0]), 0.95 * 30.0)
    for name, (t, y0) in recs.items():
        spurious = ident_all = n_runs = 0
        worst, z_all = 0.0, []
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            y = y0 + args.noise_mm * rng.standard_normal(y0.shape)
            res = sysid.identify(t, y, [1, 2, 3], n_modes=3, f_range_hz=f_range, time_window_s=FREE_S)
            for m, r in res.items():
                n_runs += 1
                near = [int(np.argmin(np.abs(f_true - f))) for f in r.frequencies_hz]
                err = np.array([100 * (f - f_true[k]) / f_true[k] for f, k in zip(r.frequencies_hz, near)])
                z = np.array([(f - f_true[k]) / s for f, k, s in zip(r.frequencies_hz, near, r.frequency_std_hz)])
                ok = r.identified
                print(f"{name:10s} seed {seed} {m:4s} f {np.round(r.frequencies_hz, 3).tolist()} identified "
                      f"{ok.astype(int).tolist()} err % {np.round(err, 3).tolist()} err/std "
                      f"{[round(float(v), 1) if o else None for v, o in zip(z, ok)]}")
                spurious += int(sum(o and abs(e) > 1.0 for o, e in zip(ok, err)))
                ident_all += int(ok.all() and sorted(near) == [0, 1, 2])
                if ok.any():
                    worst = max(worst, float(np.max(np.abs(err[ok]))))
                    z_all += np.abs(z[ok]).tolist()
        z_all = np.asarray(z_all)
        print(f"== {name}: {n_runs} method-runs; identified modes more than 1 % off: {spurious}; all three "
              f"identified: {ident_all}; largest |error| of an identified mode {worst:.3f} %; |error| < 3 std: "
              f"{np.mean(z_all < 3):.2f} (max {z_all.max():.1f} std)")


if __name__ == "__main__":
    main()
