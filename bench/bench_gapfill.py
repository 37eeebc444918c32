"""The paper's virtual gap-filling experiment (section 5.3) on the simulator's top floor.

Usage::

    .venv/bin/python bench/bench_gapfill.py [--noise-mm 0.05] [--seed 0]
    .venv/bin/python bench/bench_gapfill.py --coverage-seeds 6   # calibration spread over noise seeds
    .venv/bin/python bench/bench_gapfill.py --coverage-seeds 6 --mask-by velocity   # gaps on the zero crossings
    .venv/bin/python bench/bench_gapfill.py --coverage-seeds 6 --impact   # + the demo's hammer tap at 17.25 s
    .venv/bin/python bench/bench_gapfill.py --coverage-seeds 6 --smooth base_input=false   # a params.yaml smooth key

The demo frame (``structure.aluminium_three_story()``, f1 = 5.5 Hz, 2 % damping) is
driven by the demo excitation (``structure.demo_excitation()``: 15 s velocity-limited
up-chirp from 2 s on the reference clock, 5 s free-vibration tail). The roof's absolute
X displacement (what a camera sees) is sampled at 59.94 fps mid-exposure (1/165 s
shutter) over the whole 22 s record and observed with 0.05 mm Gaussian noise. Inside
the last 3 s of the excitation (14-17 s on the reference clock, the demo's
mild/medium/severe blur windows, before the roof peaks at ~16.6 s) samples are masked:

* the paper's thresholds as written, ``|d| > 10 mm`` and ``|d| > 15 mm``: our roof moves
  up to ~60 mm, so these mask most of the window (not comparable with the paper);
* thresholds chosen so that the paper's fractions of the window are masked (12.22 %
  "medium", 38.89 % "severe"): the comparable test (/work/shared/notes/paper-replication.md).

For each mask, every model is fitted on the unmasked noisy samples only (no truth) and
its KF (causal) and RTS (smoothed) estimates are scored against the truth on the masked
samples (:func:`shakecam.fill_check.virtual_gap_scores`). Models: linear interpolation
(baseline), each kind fitted alone with its own band (:func:`shakecam.smooth.smooth_track`:
the paper's constant-velocity settings, WNA / WNJ with ML noise, the oscillator bank with
Lomb-Scargle frequencies refined by ML and with f1 given, as system identification would),
and the smooth step's own fill of the virtual gaps (:func:`shakecam.fill_check.fill_virtual_gaps`,
what metrics.json's virtual gaps run: the selection of :func:`shakecam.fill.select_and_fit`,
marginal held-out density on runs as long as the record's gaps, near them, Lomb-Scargle
frequency fixed, and the calibrated band), without and with the table's motion (observed with
the same noise) as the input (the base-excitation mean,
:func:`shakecam.fill.base_excitation_mean`; ``--coverage-seeds`` uses it unless
``--no-table-input``).
Prints one table (paper: KF 4.72 / 13.81 mm, RTS 0.727 / 1.640 mm).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam import smooth  # noqa: E402
from shakecam.fill import rest_noise_mm2  # noqa: E402
from shakecam.fill_check import (PAPER_MASK_FRACTIONS, PAPER_VIRTUAL_GAP_RMSE_MM, fill_virtual_gaps,  # noqa: E402
                                 peak_mask, virtual_gap_scores)
from shakecam.errors import CampaignError  # noqa: E402
from shakecam.params import SmoothParams, merge_params, section_params  # noqa: E402
from shakecam.simulate import structure  # noqa: E402

log = logging.getLogger("bench_gapfill")

FPS_HZ = 60000.0 / 1001.0
EXPOSURE_S = 1.0 / 165.0
PAPER_THRESHOLDS_MM = {"medium": 10.0, "severe": 15.0}


def roof_record(fps_hz: float = FPS_HZ, impact: bool = False
                ) -> tuple[np.ndarray, np.ndarray, tuple[float, float], float, np.ndarray]:
    """Demo frame, demo excitation: roof and table absolute X displacement on the camera clock.

    With ``impact``, the demo scenario's hammer tap too: level 1, 0.25 s after the table stops,
    600 mm/s (an input nobody measures).

    Returns
    -------
    t_s : (N,)
        Mid-exposure sample times (s), reference clock, 0-22 s.
    d_mm : (N,)
        Roof (level 3) absolute X displacement from rest (mm), exact.
    window_s : (2,)
        The last 3 s of the excitation (s).
    f1_hz : float
        The frame's first natural frequency (Hz), for the report only.
    base_mm : (N,)
        The table's (level 0) displacement (mm), exact: the smooth step's base input.
    """
    frame = structure.aluminium_three_story()
    base = structure.demo_excitation()
    motion = structure.simulate_response(frame, base)
    # the excitation: 2 s rest, 15 s chirp (demo_excitation defaults)
    start, dur = 2.0, 15.0
    if impact:
        motion = structure.add_impacts(frame, motion, [(start + dur + 0.25, 1, 600.0)])
    t_end = float(base.t_s[-1])
    t = np.arange(int(np.floor((t_end - EXPOSURE_S) * fps_hz))) / fps_hz + 0.5 * EXPOSURE_S
    levels = motion.displacement_mm(t)
    return (t, levels[:, frame.n_stories], (start + dur - 3.0, start + dur), float(frame.modes().frequencies_hz[0]),
            levels[:, 0])


def masks_for(t_s: np.ndarray, d_mm: np.ndarray, window_s) -> dict[str, tuple[np.ndarray, str]]:
    """Masks (N,) bool with a description: paper thresholds as written and paper fractions."""
    inside = (t_s >= window_s[0]) & (t_s < window_s[1])
    a = np.abs(d_mm)
    out = {}
    for sev, thr in PAPER_THRESHOLDS_MM.items():
        out[f"{sev} |d|>{thr:g} mm (as written)"] = (inside & (a > thr), f"|d| > {thr:g} mm")
    for sev, frac in PAPER_MASK_FRACTIONS.items():
        mask, thr = peak_mask(t_s, d_mm, window_s, frac)  # the pipeline's own virtual-gap mask
        out[f"{sev} {100 * frac:.2f} % (paper fraction)"] = (mask, f"|d| > {thr:.1f} mm")
    return out


def _row(label: str, fit, truth_mm: np.ndarray, mask: np.ndarray, std_mm: np.ndarray) -> dict:
    """One table row: a fit's KF and RTS estimates against truth on the masked samples, its band ``std_mm``."""
    sc = virtual_gap_scores(fit.mean_mm[mask] - truth_mm[mask], std_mm)
    return dict(model=label, fitted=fit.model_name, n_masked=int(mask.sum()), masked_fraction=float(mask.mean()),
                kf_rmse_mm=float(np.sqrt(np.mean((fit.filtered_mean_mm[mask] - truth_mm[mask]) ** 2))),
                rts_rmse_mm=sc["rmse_mm"], rts_max_abs_mm=sc["max_abs_mm"], coverage_2sigma=sc["coverage_2sigma"],
                mean_std_mm=sc["mean_std_mm"], loglik=fit.loglik)


def model_rows(t_s: np.ndarray, truth_mm: np.ndarray, y_obs: np.ndarray, mask: np.ndarray, models: dict) -> list[dict]:
    """Linear interpolation (the baseline), then each of ``models`` (label -> smooth_track keyword
    arguments, ``model`` the kind) fitted alone on the unmasked samples, scored with its own band."""
    e = np.interp(t_s, t_s[~mask], y_obs[~mask])[mask] - truth_mm[mask]
    rows = [dict(model="linear_interp", fitted="linear_interp", n_masked=int(mask.sum()),
                 masked_fraction=float(mask.mean()), kf_rmse_mm=np.nan, rts_rmse_mm=float(np.sqrt(np.mean(e ** 2))),
                 rts_max_abs_mm=float(np.max(np.abs(e))), coverage_2sigma=np.nan, mean_std_mm=np.nan, loglik=np.nan)]
    for label, kw in models.items():
        r = smooth.smooth_track(t_s, y_obs, **kw)
        rows.append(_row(label, r, truth_mm, mask, r.std_mm[mask]))
    return rows


def pipeline_row(t_s: np.ndarray, truth_mm: np.ndarray, y_obs: np.ndarray, mask: np.ndarray,
                 base_obs: np.ndarray | None = None, sp: SmoothParams | None = None) -> dict:
    """The smooth step's own fill of the masked samples (:func:`shakecam.fill_check.fill_virtual_gaps`,
    default parameters: held-out marginal predictive density on gap-like runs, Lomb-Scargle frequency
    fixed, the calibrated band; with ``base_obs``, the table's measured motion as the input), scored
    like :func:`model_rows`' rows. ``sp``: the smooth parameters (default: the defaults)."""
    sp = SmoothParams() if sp is None else sp
    floor = rest_noise_mm2(y_obs[t_s < 1.0])  # the first second is at rest, like the smooth step's
    r, _ = fill_virtual_gaps(t_s, y_obs, mask, sp, floor, base_mm=base_obs)
    log.info("pipeline selection: %s", r.model_name)
    row = _row("pipeline selection (fill.py)" + (" + table input" if base_obs is not None else ""), r, truth_mm,
               mask, r.gap_std_scale * r.std_mm[mask])
    # an oracle band for reference: the model's std rescaled so that its RMS is the true RMSE
    s = r.std_mm[mask]
    oracle = s * row["rts_rmse_mm"] / max(float(np.sqrt(np.mean(s ** 2))), 1e-300)
    e = r.mean_mm[mask] - truth_mm[mask]
    return dict(row, gap_std_scale=r.gap_std_scale, coverage_oracle=float(np.mean(np.abs(e) <= 2 * oracle)))


def _table_measurement(base_mm: np.ndarray, noise_mm: float, seed: int) -> np.ndarray:
    """The table's motion as the cameras measure it: + noise of its own draw."""
    return base_mm + noise_mm * np.random.default_rng(seed + 10_000).standard_normal(base_mm.size)


def run(noise_mm: float, seed: int) -> pd.DataFrame:
    t, d, window, f1, base = roof_record()
    base_obs = _table_measurement(base, noise_mm, seed)
    log.info("roof: %d samples at %.2f fps, peak |d| %.1f mm, window %.1f-%.1f s, f1 %.3f Hz", t.size, FPS_HZ,
             np.max(np.abs(d)), window[0], window[1], f1)
    rows = []
    for label, (mask, rule) in masks_for(t, d, window).items():
        rng = np.random.default_rng(seed)
        y_obs = d + noise_mm * rng.standard_normal(t.size)
        y_obs[mask] = np.nan
        f_ls = smooth.find_modal_frequencies(t, y_obs, n_modes=1)
        models = {
            "paper_cv": {"model": "paper_cv"},
            "wna (ML)": {"model": "wna"},
            "wnj (ML)": {"model": "wnj"},
            "oscillator (LS f, ML f/zeta/q/r)": {"model": "oscillators", "fit_modal": True},
            "oscillator (f1 given, ML q/r)": {"model": "oscillators", "modal_frequencies_hz": [f1],
                                              "fit_modal": False},
        }
        t0 = time.perf_counter()
        tab = pd.DataFrame(model_rows(t, d, y_obs, mask, models)
                           + [pipeline_row(t, d, y_obs, mask), pipeline_row(t, d, y_obs, mask, base_obs)])
        log.info("%s: %d masked samples, %.1f s", label, int(mask.sum()), time.perf_counter() - t0)
        inside = (t >= window[0]) & (t < window[1])
        tab.insert(0, "mask", label)
        tab.insert(1, "rule", rule)
        tab["window_fraction"] = float(mask.sum() / inside.sum())
        tab["ls_f_hz"] = float(f_ls[0])
        rows.append(tab)
    return pd.concat(rows, ignore_index=True)


def coverage_over_seeds(noise_mm: float, n_seeds: int, mask_by: str = "displacement",
                        with_base: bool = True, impact: bool = False, sp: SmoothParams | None = None) -> pd.DataFrame:
    """The smooth step's own selection and calibration on the paper-fraction masks, noise seeds 0..n-1:
    RTS RMSE, +-2 std coverage and the std scale per seed (the calibration's spread), and the coverage
    of an oracle band (the model's std scaled to the true RMSE: what a perfect scale factor gives on
    these few, correlated samples)."""
    t, d, window, _, base = roof_record(impact=impact)
    # "velocity": the fastest samples masked instead, where blur makes real detections fail
    # (the gaps then sit on the zero crossings, not the peaks)
    rank = np.gradient(d, t) if mask_by == "velocity" else d
    rows = []
    for seed in range(n_seeds):
        rng = np.random.default_rng(seed)
        y = d + noise_mm * rng.standard_normal(t.size)
        for sev, frac in PAPER_MASK_FRACTIONS.items():
            mask, _ = peak_mask(t, rank, window, frac)
            y_obs = np.where(mask, np.nan, y)
            row = pipeline_row(t, d, y_obs, mask, _table_measurement(base, noise_mm, seed) if with_base else None, sp)
            rows.append(dict(seed=seed, mask=sev, n=row["n_masked"], model=row["fitted"],
                             rts_rmse_mm=row["rts_rmse_mm"], coverage_2sigma=row["coverage_2sigma"],
                             mean_std_mm=row["mean_std_mm"], gap_std_scale=row["gap_std_scale"],
                             coverage_oracle=row["coverage_oracle"]))
            log.info("seed %d %s: %s", seed, sev, rows[-1])
    return pd.DataFrame(rows)


def format_table(tab: pd.DataFrame) -> str:
    """Markdown table: mask, model (fitted), KF / RTS RMSE over masked samples, coverage, mean std."""
    lines = ["| mask (fraction of window) | model -> fitted | KF RMSE (mm) | RTS RMSE (mm) | RTS max (mm) "
             "| +-2 std coverage | mean std (mm) |", "|---|---|---|---|---|---|---|"]
    for mask, g in tab.groupby("mask", sort=False):
        first = True
        best = g.loc[g["model"] != "linear_interp", "rts_rmse_mm"].min()
        for _, r in g.iterrows():
            head = f"{mask}: {r['rule']}, {100 * r['window_fraction']:.2f} %, n={r['n_masked']}" if first else ""
            first = False
            kf = "-" if not np.isfinite(r["kf_rmse_mm"]) else f"{r['kf_rmse_mm']:.3f}"
            rts = f"{r['rts_rmse_mm']:.3f}"
            if r["model"] != "linear_interp" and r["rts_rmse_mm"] == best:
                rts = f"**{rts}**"
            cov = "-" if not np.isfinite(r["coverage_2sigma"]) else f"{r['coverage_2sigma']:.3f}"
            ms = "-" if not np.isfinite(r["mean_std_mm"]) else f"{r['mean_std_mm']:.3f}"
            fitted = r["model"] if r["fitted"] == r["model"] else f"{r['model']} -> {r['fitted']}"
            lines.append(f"| {head} | {fitted} | {kf} | {rts} | {r['rts_max_abs_mm']:.3f} | {cov} | {ms} |")
    p = PAPER_VIRTUAL_GAP_RMSE_MM
    lines.append(f"| paper (FE model) medium 12.22 % / severe 38.89 % | paper CV | {p['medium']['kf']:.2f} / "
                 f"{p['severe']['kf']:.2f} | {p['medium']['rts']:.3f} / {p['severe']['rts']:.3f} | - | - | - |")
    return "\n".join(lines)


def _has_tabulate() -> bool:
    try:
        import tabulate  # noqa: F401
    except ImportError:
        return False
    return True


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise-mm", type=float, default=0.05, help="measurement noise std (mm)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--csv", type=Path, default=None, help="also write the full table as CSV")
    ap.add_argument("--coverage-seeds", type=int, default=0, metavar="N",
                    help="instead: the pipeline selection's RMSE and coverage over noise seeds 0..N-1")
    ap.add_argument("--mask-by", choices=["displacement", "velocity"], default="displacement",
                    help="with --coverage-seeds: mask the largest |d| (the paper) or the largest |v| (blur-like)")
    ap.add_argument("--no-table-input", action="store_true",
                    help="with --coverage-seeds: without the table's measured motion as the input")
    ap.add_argument("--impact", action="store_true",
                    help="with --coverage-seeds: the demo's hammer tap on level 1 after the table stops")
    ap.add_argument("--smooth", action="append", default=[], metavar="KEY=VALUE",
                    help="with --coverage-seeds: override a params.yaml smooth parameter (YAML value), repeatable")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("shakecam.smooth").setLevel(logging.WARNING)
    logging.getLogger("shakecam.fill").setLevel(logging.WARNING)
    t0 = time.perf_counter()
    if args.coverage_seeds:
        overrides = {}
        for kv in args.smooth:
            key, _, value = kv.partition("=")
            overrides[key] = yaml.safe_load(value)
        try:
            sp = section_params(merge_params({"smooth": overrides}, "--smooth"), "smooth")
        except CampaignError as exc:  # names the key
            ap.error(str(exc))
        tab = coverage_over_seeds(args.noise_mm, args.coverage_seeds, args.mask_by, not args.no_table_input,
                                  args.impact, sp)
        print(tab.to_markdown(index=False, floatfmt=".3f") if _has_tabulate() else tab.to_string(index=False))
        for sev, g in tab.groupby("mask", sort=False):
            print(f"{sev}: RMSE mean {g['rts_rmse_mm'].mean():.3f} mm, coverage mean {g['coverage_2sigma'].mean():.3f} "
                  f"(min {g['coverage_2sigma'].min():.3f}, max {g['coverage_2sigma'].max():.3f})")
        print(f"\n({time.perf_counter() - t0:.0f} s; noise {args.noise_mm} mm)")
        return 0
    tab = run(args.noise_mm, args.seed)
    print(format_table(tab))
    if args.csv:
        tab.to_csv(args.csv, index=False)
    print(f"\n({time.perf_counter() - t0:.0f} s; noise {args.noise_mm} mm, seed {args.seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
