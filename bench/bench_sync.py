"""Sync by the table motion alone and by auto, against the simulator's truth: errors and stated stds.

    .venv/bin/python bench/bench_sync.py [--cases demo rolling:0 smoke:0 blur:0 ...] [--seeds 0-4]
                                         [--out /tmp/shakecam-sync] [--x264 KEY=VALUE ...] [--json FILE]

Per case (``scenario:seed``, or ``demo`` for data/campaigns/demo with its detections in
data/results/demo: run ``make demo`` first), the campaign is simulated and its cameras detected
once (kept under --out; the demo's under --data), then the sync step runs twice on a copy of campaign.yaml: with
``sync.method: motion`` (the audio ignored) and ``auto``. Printed per camera: the offset and drift
errors against truth/sync.json, the stds sync.json states and their ratio z = error / std;
then, per scenario and method, the rms of z and the share of errors within 2 stds (the check
that the stds are honest, docs/sync.md "Honest stds"). ``--x264`` renders the simulated cases with
these x264 options over the scenario's (crf 22, tune grain, preset ultrafast): ``crf=0`` lossless
(the detections' timing error is the codec's), ``preset=medium`` a sub-pixel motion search and
B-frames, as a camera's encoder has.

docs/sync.md's figures: ``--cases demo --seeds 0-4`` over smoke, rolling and blur (~12 min on
2 cores: 40-60 s to simulate and detect each small campaign, ~5 s per sync run); the drift from the
motion over a test's length with a rolling shutter: ``--cases rolling-long:0 ... rolling-long:4``
(~1.5 min each).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shakecam.campaign import load_campaign  # noqa: E402
from shakecam.params import load_params_file  # noqa: E402
from shakecam.simulate import scenarios, simulate_campaign  # noqa: E402
from shakecam.steps import STEPS  # noqa: E402

METHODS = ("motion", "auto")
def _prepared(case: str, out: Path, x264: dict, data: Path) -> tuple[Path, Path]:
    """(campaign, results with stages/detect) of a case, simulated and detected where not yet."""
    if case == "demo":
        return data / "campaigns" / "demo", data / "results" / "demo"
    name, seed = case.split(":")
    base = out / (f"{name}-s{seed}" + "".join(f"-{k}{v}" for k, v in sorted(x264.items())))
    camp, res = base / "camp", base / "res"
    if not (camp / "campaign.yaml").is_file():
        if x264:  # rendered in this process: the workers rebuild a world from a scenario name
            factory = scenarios.SCENARIOS[name]
            scenarios.SCENARIOS[name] = lambda s: dataclasses.replace(factory(s), x264_options={**factory(s).x264_options,
                                                                                              **x264})
            try:
                simulate_campaign(name, camp, seed=int(seed), progress=False, workers=1)
            finally:
                scenarios.SCENARIOS[name] = factory
        else:
            simulate_campaign(name, camp, seed=int(seed), progress=False)
    params = load_params_file(str(REPO / "params.yaml"))
    for cam in load_campaign(camp).cameras:
        if not (res / "stages" / "detect" / f"{cam}.parquet").is_file():
            STEPS["detect"].load()(camp, res, cam, params, progress=False)
    return camp, res


def sync_errors(camp: Path, res: Path, method: str, work: Path) -> list[dict]:
    """The sync step with sync.method ``method`` on a copy of the campaign (its files linked) and
    the case's detections; per camera but the reference: errors, stated stds, what was used."""
    if work.exists():
        shutil.rmtree(work)
    c2, r2 = work / "camp", work / "res"
    c2.mkdir(parents=True)
    for sub in ("videos", "truth", "reference"):
        if (camp / sub).exists():
            (c2 / sub).symlink_to((camp / sub).resolve())
    doc = yaml.safe_load((camp / "campaign.yaml").read_text())
    doc["sync"]["method"] = method
    (c2 / "campaign.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    (r2 / "stages").mkdir(parents=True)
    (r2 / "stages" / "detect").symlink_to((res / "stages" / "detect").resolve())
    STEPS["sync"].load()(c2, r2, load_params_file(str(REPO / "params.yaml")))
    sync = json.loads((r2 / "sync.json").read_text())
    truth = json.loads((camp / "truth" / "sync.json").read_text())
    rows = []
    for name, s in sync.items():
        if s.get("method") == "reference":
            continue
        agreement = (s.get("details") or {}).get("agreement") or {}
        rows.append({"camera": name, "used": s["method"],
                     "offset_error_us": 1e6 * (s["offset_s"] - truth[name]["offset_s"]),
                     "offset_std_us": 1e6 * (s.get("offset_std_s") or np.nan),
                     "drift_error_ppm": s["drift_ppm"] - truth[name]["drift_ppm"],
                     "drift_std_ppm": s.get("drift_std_ppm") or np.nan,
                     "agree": {k: v.get("agree") for k, v in agreement.items()}, "reason": s.get("reason")})
    return rows


def _summary(rows: list[dict]) -> None:
    print("\nper scenario and method: rms of error / stated std, share within 2 stds, largest |error|")
    groups = sorted({(r["case"].split(":")[0], r["method"]) for r in rows})
    for scen, method in groups:
        g = [r for r in rows if r["case"].split(":")[0] == scen and r["method"] == method]
        parts = []
        for err, std, unit in (("offset_error_us", "offset_std_us", "us"), ("drift_error_ppm", "drift_std_ppm", "ppm")):
            e = np.array([r[err] for r in g])
            z = e / np.array([r[std] for r in g])
            parts.append(f"{err.split('_')[0]} rms z {np.sqrt(np.mean(z**2)):.2f}, {np.mean(np.abs(z) <= 2):.0%} "
                         f"within 2 std, max |error| {np.max(np.abs(e)):.1f} {unit}")
        print(f"  {scen:8s} {method:6s} n={len(g):2d}: " + "; ".join(parts))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", nargs="*", default=[], help="demo and/or scenario:seed")
    p.add_argument("--seeds", default=None, help="e.g. 0-4: smoke, rolling and blur with these seeds")
    p.add_argument("--out", type=Path, default=Path("/tmp/shakecam-sync"))
    p.add_argument("--x264", nargs="*", default=[], metavar="KEY=VALUE",
                   help="x264 options for the simulated cases over the scenario's (crf=0: lossless)")
    p.add_argument("--json", type=Path, default=None, help="write every row here")
    p.add_argument("--data", type=Path, default=REPO / "data", help="where the demo's campaigns/ and results/ are")
    a = p.parse_args(argv)
    cases = list(a.cases)
    if a.seeds:
        lo, _, hi = a.seeds.partition("-")
        cases += [f"{s}:{k}" for s in ("smoke", "rolling", "blur") for k in range(int(lo), int(hi or lo) + 1)]
    if not cases:
        cases = ["demo", "rolling:0"]
    rows = []
    for case in cases:
        camp, res = _prepared(case, a.out, dict(kv.split("=", 1) for kv in a.x264), a.data)
        for method in METHODS:
            for r in sync_errors(camp, res, method, a.out / "work" / f"{case.replace(':', '-s')}-{method}"):
                r.update(case=case, method=method)
                rows.append(r)
                print(f"{case:10s} {method:6s} {r['camera']} [{r['used']:12s}] offset {r['offset_error_us']:+7.1f} us "
                      f"(std {r['offset_std_us']:6.1f}) drift {r['drift_error_ppm']:+7.2f} ppm (std "
                      f"{r['drift_std_ppm']:6.2f}) agree {r['agree']}", flush=True)
    _summary(rows)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
