"""Campaigns no lab campaign resembles: simulate variants of the scenarios, run them, print the figures.

    .venv/bin/python bench/bench_variants.py [--variant late-camera|three-camera-25fps|demo-720p50 ...]
                                             [--out /tmp/shakecam-variants] [--keep]

The Done-when figures are also measured on campaigns the project never saw. These variants
change what the lab campaigns keep fixed: tag family, frame rate, resolution, camera count
and layout, clock offsets (a camera that starts after the table), damping. Each is a
``dataclasses.replace`` of ``simulate.scenarios.smoke`` or ``demo``, rendered in this process
(``simulate_campaign(..., workers=1)``: the workers rebuild a world from a scenario *name*), then
``shakecam run --evaluate``. Printed per variant: detection and restoration, sync errors, the
virtual gaps per roof tag and pooled, the fused rows against truth, and the modes.

- ``late-camera``: 2 cameras 960x540 at 50 fps, tag36h11 40 mm, cam2 starts 0.8 s late
  (-60 ppm, rolling shutter 15 ms), cam1 with barrel distortion, f1 = 3.2 Hz, zeta 3 %
  (2.5 min to simulate and run).
- ``three-camera-25fps``: 3 cameras 1280x720 at 25 fps, tag16h5 35 mm, cam2 starts 1.5 s
  early (+100 ppm), f1 = 2.5 Hz, zeta 1 % (2.5 min).
- ``demo-720p50``: the demo's frame and chirp with f1 = 4.5 Hz, 2 cameras 1280x720 at 50 fps,
  tag36h11, cam2 1.1 s behind at -70 ppm (10 min: near resonance both cameras lose the roof).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from fractions import Fraction
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_demo import run  # noqa: E402  (the shakecam command line, exits on failure)
from shakecam.simulate import scenarios, simulate_campaign, structure  # noqa: E402


def _small_variant(seed: int, fam: str, fps: Fraction, W: int, H: int, f1: float, zeta: float, tag_mm: float,
                   cam2: dict, f_end: float, third: bool):
    sc = scenarios.smoke(seed)
    f_px = 600.0 * W / 640
    cams = [dataclasses.replace(c, width_px=W, height_px=H, fps=fps, f_px=f_px, exposure_s=1 / 150.0)
            for c in sc.cameras]
    cams[0] = dataclasses.replace(cams[0], dist=(-0.05, 0.02, 0.0, 0.0, 0.0))
    cams[1] = dataclasses.replace(cams[1], **cam2)
    if third:
        cams.append(dataclasses.replace(cams[0], name="cam3", azimuth_deg=2.0, elevation_deg=35.0, distance_mm=1400.0,
                                        roll_deg=1.2, offset_s=-0.6, drift_ppm=45.0, dist=(0.03, -0.01, 0.0, 0.0, 0.0),
                                        audio_gain=0.9))
    dur = 2.4
    return dataclasses.replace(
        sc, name="variant", campaign_name=f"variant-s{seed}", tag_family=fam, tag_size_mm=tag_mm, cameras=cams,
        frame=lambda: structure.uniform_frame(2, structure.PLATE_MASS_KG + structure.FLOOR_SELF_MASS_KG, f1, zeta),
        excitation=lambda: structure.upchirp(dur, 1.0, f_end, 8.0, max_velocity_mm_s=120.0, start_s=1.0, end_s=4.3,
                                             taper_s=0.3),
        excitation_info={**sc.excitation_info, "f_end_hz": f_end, "f1_design_hz": f1},
        resonance_s=1.0 + (f1 - 1.0) / (f_end - 1.0) * dur)


def _demo_variant(seed: int = 7, f1: float = 4.5):
    sc = scenarios.demo(seed)
    W, H, fps = 1280, 720, Fraction(50)
    cams = [dataclasses.replace(c, width_px=W, height_px=H, fps=fps, f_px=1300.0 * W / 1920,
                                principal_offset_px=tuple(p * W / 1920 for p in c.principal_offset_px))
            for c in sc.cameras][:2]
    cams[1] = dataclasses.replace(cams[1], offset_s=-1.1, drift_ppm=-70.0)
    start_s, dur_s, tail_s, res_at_s = 2.0, 15.0, 5.0, 13.5
    return dataclasses.replace(
        sc, name="variant", campaign_name=f"variant-demo-s{seed}", tag_family="tag36h11", cameras=cams,
        frame=lambda: structure.aluminium_three_story(f1_hz=f1, damping_ratio=0.02),
        excitation=lambda: structure.demo_excitation(f1_hz=f1, start_s=start_s, duration_s=dur_s, tail_s=tail_s,
                                                     resonance_at_s=res_at_s),
        excitation_info={**sc.excitation_info, "f1_design_hz": f1, "f_end_hz": 0.5 + (f1 - 0.5) * dur_s / res_at_s})


VARIANTS = {
    "late-camera": lambda: _small_variant(3, "tag36h11", Fraction(50), 960, 540, 3.2, 0.03, 40.0,
                                          dict(drift_ppm=-60.0, offset_s=0.8, rolling_shutter_readout_s=0.015),
                                          4.0, False),
    "three-camera-25fps": lambda: _small_variant(5, "tag16h5", Fraction(25), 1280, 720, 2.5, 0.01, 35.0,
                                                 dict(drift_ppm=100.0, offset_s=-1.5, rolling_shutter_readout_s=0.015),
                                                 3.2, True),
    "demo-720p50": _demo_variant,
}


def simulate(name: str, out: Path) -> None:
    sc = VARIANTS[name]()
    scenarios.SCENARIOS["variant"] = lambda seed: sc  # the renderer looks the scenario up by name
    try:
        simulate_campaign("variant", out, seed=sc.seed, progress=False, workers=1)
    finally:
        scenarios.SCENARIOS.pop("variant", None)


def report(results: Path) -> None:
    m = json.loads((results / "metrics.json").read_text())
    vg = m["gap_filling"].get("virtual_gaps") or {}
    print(f"  virtual gaps, window {vg.get('window_s')} s (mask: n, RTS RMSE mm, mean std mm, coverage, model)")
    for tid, rec in (vg.get("tags") or {}).items():
        cells = [f"{k} {r['n']} {r['rmse_mm']:.3f} {r['mean_std_mm']:.3f} {r['coverage_2sigma']:.3f} {r['model']}"
                 for k in ("medium", "severe") if (r := rec.get(k) or {}).get("n")]
        print(f"    tag {tid} {rec.get('axis')} ({rec.get('view')}): " + " | ".join(cells))
    lv = vg.get("level") or {}
    print("    pooled: " + " | ".join(f"{k} {lv[k]['n']} {lv[k]['rmse_mm']:.3f} {lv[k]['coverage_2sigma']:.3f}"
                                      for k in ("medium", "severe") if (lv.get(k) or {}).get("n")))
    s = m["gap_filling"]["all"]["smoothed"]
    print(f"  fused rows vs truth: RMSE x/y/z {s['rmse_x_mm']:.3f}/{s['rmse_y_mm']:.3f}/{s['rmse_z_mm']:.3f} mm, "
          f"+-2 std coverage {s['coverage_2sigma']:.3f} (x {s['coverage_2sigma_x']:.3f}); "
          f"filled frames {m['gap_filling']['all']['n_filled']}")
    for cam, e in (m["truth"].get("sync_error") or {}).items():
        print(f"  sync {cam}: offset error {e['offset_error_ms']:+.3f} ms, drift error {e['drift_error_ppm']:+.2f} ppm")
    def r(values, digits):  # a truth mode with no identified match is None
        return [None if x is None else round(x, digits) for x in values]

    for meth, v in (m["truth"].get("modal") or {}).items():
        print(f"  modes {meth}: f {r(v['frequencies_hz'], 3)} Hz, error {r(v['frequency_error_pct'], 1)} %, "
              f"MAC {r(v['mac'], 3)}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", action="append", choices=sorted(VARIANTS), help="repeatable (default: all)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/shakecam-variants"))
    ap.add_argument("--keep", action="store_true", help="reuse simulated campaigns and finished runs")
    a = ap.parse_args()
    for name in a.variant or list(VARIANTS):
        camp, res = a.out / "campaigns" / name, a.out / "results" / name
        if not (a.keep and (camp / "campaign.yaml").exists()):
            simulate(name, camp)
        if not (a.keep and (res / "metrics.json").exists()):
            run("run", str(camp), "--out", str(res), "--no-progress", "--evaluate")
        print(f"\n== {name}")
        report(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
