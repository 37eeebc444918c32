"""Three diagnostics of the gap-filling model on the demo's measured roof (run ``make demo`` first).

Usage::

    .venv/bin/python bench/bench_gap_model.py [--campaign demo] [--seed 0] [--kind wna]
    .venv/bin/python bench/bench_gap_model.py --smooth base_input=false   # a params.yaml smooth key

1. **Measurement noise against speed.** The white part of each tracked tag's multi-view
   x error against the simulator's truth (second differences of ``measured - truth`` on
   consecutive frames, divided by sqrt(6); robust std ``1.4826 MAD``), per bin of the
   tag's true speed. Blur and timing make a moving tag noisier; the smooth step's ``r``
   is the noise at rest.
2. **The forcing level the smoother infers where the gaps are dense.** The roof tag's
   truth plus white noise (0.02 mm, ``--seed``) in place of its measurement, the paper's
   masks (none / medium / severe) on the peaks of the virtual-gap window, the table's
   measured motion as the input (``fill.base_excitation_mean``, fitted on the masked
   series, or on the whole series: rows ``whole series``), and a ``--kind`` residual model
   with the forcing's time profile and ``r`` fixed at the true noise. Printed: ``q w``
   (mm^2/s^3) averaged over the last second of the window, the RTS RMSE and the mean
   model std on the masked samples, and the +-2 std coverage of truth there.
   The same motion, sampled with gaps, gets a forcing level several times higher than
   without them: the model's own band at dense gaps is wider than its error
   (docs/smoothing.md, "Why the demo's severe band is conservative").
3. **The virtual gaps on every tag of the uppermost level** (``metrics.json`` scores the
   first one): the smooth step's selection and calibration on each tag's measured x
   (``fill_check.virtual_gap_check``), scored against truth.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shakecam import fill, fill_check, smooth  # noqa: E402
from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.evaluate import load_truth_motion  # noqa: E402
from shakecam.errors import CampaignError  # noqa: E402
from shakecam.params import load_params, merge_params, section_params  # noqa: E402
from shakecam.layout import ResultsLayout, read_displacement  # noqa: E402

SPEED_BINS_MM_S = [0, 50, 200, 500, 1000, 1500, 2500, np.inf]


def tag_series(disp, truth, tag_id: int):
    d = disp[(disp["tag_id"] == tag_id) & (disp["source"] == "measured") & (disp["view"] == "all")]
    d = d.sort_values("time_s", kind="stable")
    t = d["time_s"].to_numpy(float)
    tt, xyz = truth[tag_id]
    return t, d["x_mm"].to_numpy(float), np.interp(t, tt, xyz[:, 0])


def noise_against_speed(campaign, disp, truth) -> None:
    print("white part of the measurement error (mm) per true speed bin (mm/s), view 'all', x")
    head = "  ".join(f"{lo:g}-{hi:g}" for lo, hi in zip(SPEED_BINS_MM_S[:-1], SPEED_BINS_MM_S[1:]))
    print(f"tag level  {head}")
    for tid in sorted(campaign.tracked_tags):
        if tid not in truth:
            continue
        t, y, true = tag_series(disp, truth, tid)
        e = y - true
        speed = np.abs(np.gradient(true, t))[1:-1]
        d2 = (e[2:] - 2 * e[1:-1] + e[:-2]) / np.sqrt(6.0)
        dt = np.median(np.diff(t))
        ok = np.isfinite(d2) & (np.abs(t[2:] - t[:-2] - 2 * dt) < 0.25 * dt)  # consecutive frames
        cells = []
        for lo, hi in zip(SPEED_BINS_MM_S[:-1], SPEED_BINS_MM_S[1:]):
            s = ok & (speed >= lo) & (speed < hi)
            cells.append(f"{1.4826 * np.median(np.abs(d2[s])):.3f} ({s.sum()})" if s.sum() >= 10 else "-")
        print(f"{tid:3d} {campaign.tracked_tags[tid].level:5d}  " + "  ".join(cells))


def forcing_at_dense_gaps(campaign, disp, truth, window_s, sp, kind: str, seed: int, noise_mm: float = 0.02) -> None:
    top = max(tag.level for tag in campaign.tracked_tags.values())
    tid = min(t for t, tag in campaign.tracked_tags.items() if tag.level == top)
    t, y_meas, true = tag_series(disp, truth, tid)
    y = np.where(np.isfinite(y_meas), true + np.random.default_rng(seed).normal(0.0, noise_mm, t.size), np.nan)
    base = fill_check.base_motion(campaign, disp, "all", 0, t)
    rest = float(np.nanmedian(y[t < t[0] + 1.0]))
    dt = float(np.median(np.diff(t)))
    last = (t >= window_s[1] - 1.0) & (t < window_s[1])
    f0 = fill.lowest_frequency(smooth.find_modal_frequencies(t, y, n_modes=1))
    unit = "mm^2/s^5" if kind == "wnj" else "mm^2/s^3"
    print(f"\ntag {tid} x: truth + {noise_mm} mm white noise (seed {seed}), residual model {kind} with the "
          f"forcing profile, r fixed; q w averaged over {window_s[1] - 1.0:.2f}-{window_s[1]:.2f} s")
    print(f"mean model   mask     n   q w ({unit})  RMSE (mm)  mean std (mm)  +-2 std coverage")
    for fixed in (False, True):
        for name, frac in (("none", 0.0), *fill_check.PAPER_MASK_FRACTIONS.items()):
            mask = fill_check.peak_mask(t, y - rest, window_s, frac)[0] if frac else np.zeros(t.size, bool)
            ym = np.where(mask, np.nan, y)
            mean, _ = fill.base_excitation_mean(t, (y if fixed else ym)[None], base if sp.base_input else None, f0)
            yv = ym - mean[0]
            f_res = smooth.find_modal_frequencies(t, yv, n_modes=1)
            (res,) = smooth.smooth_tracks(t, yv[None], model=kind, modal_frequencies_hz=f_res, fit_modal=False,
                                          r_floor_mm2=[noise_mm ** 2], r_ceiling_mm2=[noise_mm ** 2],
                                          q_window_steps=fill._motion_window(f_res, dt),
                                          q_iterations=fill.PROCESS_NOISE_ITERATIONS)
            q = float(np.sum(res.model.params["q_mm2_s5" if kind == "wnj" else "q_mm2_s3"]))
            at = mask if mask.any() else last
            e = res.mean_mm[at] + mean[0][at] - true[at]
            sd = res.std_mm[at]
            print(f"{'whole series' if fixed else 'masked':12s} {name:7s} {int(mask.sum()):3d}   "
                  f"{q * float(np.mean(res.q_weight[last])):13.0f}  {np.sqrt(np.mean(e ** 2)):9.3f}  "
                  f"{np.mean(sd):13.3f}  {np.mean(np.abs(e) <= 2 * sd):16.3f}")


def virtual_gaps_per_roof_tag(campaign, disp, truth, window_s, sp) -> None:
    vg = fill_check.virtual_gap_metrics(campaign, disp, window_s, sp, truth)
    if not vg:
        print("\nno multi-view series of the uppermost level: no virtual gaps")
        return
    level = vg["level"]
    print(f"\nvirtual gaps on the tags of level {level['level']} (the axis that moves most, view 'all', against truth)")
    print("tag  mask     n  model                  RMSE (mm)  max (mm)  mean std (mm)  coverage  c")
    for tid, rec in vg["tags"].items():
        for name in fill_check.PAPER_MASK_FRACTIONS:
            r = rec.get(name, {})
            if r.get("n"):
                print(f"{tid:>3s}  {name:7s} {r['n']:3d}  {r['model']:22s} {r['rmse_mm']:9.3f} {r['max_abs_mm']:9.3f} "
                      f"{r['mean_std_mm']:14.3f} {r['coverage_2sigma']:9.3f}  {r['gap_std_scale']:.2f}")
    for name in fill_check.PAPER_MASK_FRACTIONS:
        r = level.get(name, {})
        if r.get("n"):
            print(f"all  {name:7s} {r['n']:3d}  {'(pooled, ' + str(r['n_tags']) + ' tags)':22s} {r['rmse_mm']:9.3f} "
                  f"{r['max_abs_mm']:9.3f} {r['mean_std_mm']:14.3f} {r['coverage_2sigma']:9.3f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--campaign", default="demo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kind", default="wna", choices=["wna", "wnj", "oscillators"])
    ap.add_argument("--smooth", action="append", default=[], metavar="KEY=VALUE",
                    help="override a smooth parameter of params.yaml (YAML value), repeatable")
    a = ap.parse_args(argv)
    results = ROOT / "data" / "results" / a.campaign
    metrics = results / "metrics.json"
    if not metrics.is_file():
        print(f"{metrics}: not found; run `make demo` (or the pipeline on --campaign) first", file=sys.stderr)
        return 2
    campaign = load_campaign(ROOT / "data" / "campaigns" / a.campaign)
    if campaign.truth_dir is None:
        print(f"{campaign.name}: no truth/ folder", file=sys.stderr)
        return 2
    disp, _ = read_displacement(ResultsLayout(results))
    truth = load_truth_motion(campaign.truth_dir)
    if not (disp["view"] == "all").any():
        print(f"{results}: no multi-view ('all') rows; these diagnostics need 2+ cameras", file=sys.stderr)
        return 2
    window_s = json.loads(metrics.read_text())["gap_filling"]["virtual_gaps"]["window_s"]
    overrides = {**load_params(ROOT / "params.yaml")["smooth"]}
    for kv in a.smooth:
        key, _, value = kv.partition("=")
        overrides[key] = yaml.safe_load(value)
    try:
        sp = section_params(merge_params({"smooth": overrides}, "--smooth"), "smooth")
    except CampaignError as exc:  # names the key
        ap.error(str(exc))
    noise_against_speed(campaign, disp, truth)
    forcing_at_dense_gaps(campaign, disp, truth, window_s, sp, a.kind, a.seed)
    virtual_gaps_per_roof_tag(campaign, disp, truth, window_s, sp)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
