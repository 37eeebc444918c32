"""End to end through the command line, as a lab user runs it.

- the simulator's smoke campaign: sync against truth, base RMSE, Table-2 metrics;
- an independent simulator's campaign (tests/data/tiny-independent, made by a simulator
  that is not ours): catches misreadings of the contract that our simulator would share;
- bad input: one line naming the file and the field, exit code 2, nothing written.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from conftest import DATA, REPO, params_file, run_cli
from shakecam.io import read_json

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def smoke_results(smoke_campaign, tmp_path_factory):
    out = tmp_path_factory.mktemp("results") / "smoke"
    r = run_cli("run", str(smoke_campaign), "--out", str(out), "--evaluate", "--no-progress")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    return out, r.stdout


def test_smoke_run_writes_the_contract(smoke_results, smoke_campaign):
    out, stdout = smoke_results
    cams = yaml.safe_load((smoke_campaign / "campaign.yaml").read_text())["cameras"]
    for cam in cams:
        det = pd.read_parquet(out / "detections" / f"{cam}.parquet")
        assert {"frame", "time_s", "tag_id", "u", "v", "corners", "decision_margin", "source"} <= set(det.columns)
        assert set(det["source"]) == {"raw"}
        assert np.all(np.diff(det["frame"].to_numpy()) >= 0)
    sync = read_json(out / "sync.json")
    assert set(sync) == set(cams)
    for s in sync.values():
        assert {"offset_s", "drift_ppm", "confidence"} <= set(s)
    disp = pd.read_parquet(out / "displacement.parquet")
    assert {"time_s", "tag_id", "view", "x_mm", "y_mm", "z_mm", "source"} <= set(disp.columns)
    assert {"all", *cams} <= set(disp["view"])
    assert "Table 2" in stdout and "mis" in stdout
    # timings apart from the cached outputs: a rerun with identical results changes no hash DVC sees
    timing = {p.stem for p in (out / "stages" / "timing").glob("*.json")}
    assert timing == {*(f"detect-{c}" for c in cams), "sync", "restore", "restore-methods", "measure", "smooth",
                      "sysid", "metrics", "report", "orchestration-run"}, timing
    assert read_json(out / "stages" / "timing" / "smooth.json")["wall_s"] > 0
    # the session's shared Prefect server (tests/conftest.py): reached, not started, by the command
    assert read_json(out / "stages" / "timing" / "orchestration-run.json")["api"] == "configured server"
    assert not [p for p in (out / "stages" / "detect").iterdir() if "timing" in p.name]


def test_smoke_sync_and_displacement_against_truth(smoke_results):
    out, _ = smoke_results
    m = read_json(out / "metrics.json")
    _assert_small_campaign_figures(m)


def _assert_small_campaign_figures(m: dict) -> None:
    """The smoke and rolling campaigns' figures (2 x 640x360, 30 fps, 4.3 s), bounds ~2x of what
    they measured (2026-12-21): cam2 offset -0.149 / -0.114 ms and drift -0.58 ppm of its 30;
    base x 0.040 / 0.039 mm; reprojection 0.022-0.035 px; fused rows x 0.038 / 0.037 mm, z 0.027
    / 0.025 mm, +-2 std coverage 0.93."""
    for cam, e in m["truth"]["sync_error"].items():
        assert abs(e["offset_error_ms"]) < 0.3, (cam, e)
        assert abs(e["drift_error_ppm"]) < 1.5, (cam, e)
    base = m["truth"]["base_multiview"]
    assert base["rmse_x_mm"] < 0.08 and base["rmse_3d_mm"] < 0.35, base
    assert base["coverage_min"] > 0.95, base
    for cam, p in m["poses"].items():
        assert p["reprojection_rms_px"] < 0.07, (cam, p)
    fused = m["gap_filling"]["all"]["smoothed"]
    assert fused["rmse_x_mm"] < 0.075 and fused["rmse_z_mm"] < 0.055, fused
    assert 0.85 < fused["coverage_2sigma"] < 0.99, fused
    # 4.3 s of record, 0.94 Hz resolution: whatever a method calls identified must be right, and
    # a mode it cannot resolve carries its reason instead of a frequency
    for method, cmp in m["truth"]["modal"].items():
        for ok, err in zip(cmp["identified"], cmp["frequency_error_pct"]):
            assert not ok or abs(err) < 1.0, (method, cmp)
        assert all(x["reason"] for x in cmp["not_identified"]), (method, cmp)
        assert len(cmp["not_identified"]) + sum(cmp["identified"]) == len(cmp["identified"]), (method, cmp)


def test_smoke_rerun_of_a_step_is_byte_identical(smoke_results, smoke_campaign, tmp_path):
    """The measure step rerun alone (in-process: the command line's path is the smoke run's)."""
    from shakecam.params import load_params_file
    from shakecam.steps.measure import measure_step

    out, _ = smoke_results
    res = tmp_path / "res"
    shutil.copytree(out, res)
    measure_step(smoke_campaign, res, load_params_file(str(REPO / "params.yaml")))
    for rel in ("stages/measure/displacement.parquet", *(f"detections/{c}.parquet" for c in ("cam1", "cam2"))):
        assert (res / rel).read_bytes() == (out / rel).read_bytes(), rel


def test_independent_campaign(tmp_path, core_params):
    """A campaign from a simulator that is not ours: clocks, signs, units and conventions."""
    campaign = tmp_path / "tiny"
    shutil.copytree(DATA / "tiny-independent", campaign)
    out = tmp_path / "res"
    r = run_cli("run", str(campaign), "--out", str(out), "--evaluate", "--no-progress", "--params", core_params)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    m = read_json(out / "metrics.json")
    # bounds ~2x of what it measured (2026-12-21): cam2 offset +0.003 ms, drift -1.14 ppm of 30;
    # reprojection 0.034 / 0.035 px; base x 0.036 mm; LVDT 0.031 mm; fused rows 0.078 mm 3-D,
    # x 0.030, z 0.014 mm (0.69 mm 3-D when the record's last frames, seen by one camera only,
    # had y extrapolated from the last pair rows: 13 mm off)
    err = m["truth"]["sync_error"]["cam2"]
    assert abs(err["offset_error_ms"]) < 0.01 and abs(err["drift_error_ppm"]) < 2.5, err
    for cam, p in m["poses"].items():
        assert p["reprojection_rms_px"] < 0.07, (cam, p)
    base = m["truth"]["base_multiview"]
    assert base["rmse_x_mm"] < 0.075, base
    assert m["lvdt"]["rmse_mm"] < 0.065, m["lvdt"]
    assert abs(m["lvdt"]["offset_s"] - (-0.2)) < 0.005, m["lvdt"]
    fused = m["gap_filling"]["all"]["smoothed"]
    assert fused["rmse_3d_mm"] < 0.16 and fused["rmse_x_mm"] < 0.06 and fused["rmse_z_mm"] < 0.03, fused


def test_bad_input_is_one_line_naming_file_and_field(tmp_path):
    campaign = tmp_path / "tiny"
    shutil.copytree(DATA / "tiny-independent", campaign)
    doc = yaml.safe_load((campaign / "campaign.yaml").read_text())
    doc["tag_family"] = "tag99h1"
    (campaign / "campaign.yaml").write_text(yaml.safe_dump(doc))
    out = tmp_path / "res"
    r = run_cli("run", str(campaign), "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "campaign.yaml: tag_family" in lines[0], r.stderr
    assert not out.exists()

    doc["tag_family"] = "tag25h9"
    (campaign / "campaign.yaml").write_text(yaml.safe_dump(doc))
    (campaign / "videos" / "cam2.mp4").write_bytes(b"not a video at all")
    r = run_cli("run", str(campaign), "--out", str(out))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cam2.mp4" in lines[0], r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_rolling_shutter_and_distortion_campaign(rolling_campaign, tmp_path, core_params):
    """cam2 with a 24 ms rolling shutter and lens distortion: row-time stamps keep the sync
    sub-frame (ignoring the readout puts it ~20 ms off) and the base measurement sub-mm."""
    out = tmp_path / "res"
    r = run_cli("run", str(rolling_campaign), "--out", str(out), "--evaluate", "--no-progress", "--params",
                core_params)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    m = read_json(out / "metrics.json")
    _assert_small_campaign_figures(m)


def test_blur_campaign_restores_its_misses_without_wrong_ids(tmp_path):
    """The smoke campaign at a 1/30 s exposure: the roof smears near resonance and 61 / 68 of the
    severe window's tracked-tag detections are missed (cam1 / cam2). Measured 2026-12-21: the
    pipeline's deconvolution restores 85 / 72 % of them (88 % of the multi-view misses), GDD 33 /
    26 %, GLDD 34 / 31 %, with no wrong id and no misplaced tag against truth (median error
    0.07-0.10 px); the sync and the base as on the smoke. Bounds ~2x of those figures."""
    from shakecam.simulate import simulate_campaign

    campaign = simulate_campaign("blur", tmp_path / "blur", seed=0, progress=False)
    out = tmp_path / "res"
    # the ablation is this test's subject; the virtual gaps are not (conftest.SIDE_EXPERIMENTS_OFF)
    params = params_file(tmp_path / "params.yaml", {"metrics": {"virtual_gaps": False}})
    r = run_cli("run", str(campaign), "--out", str(out), "--evaluate", "--no-progress", "--params", params)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    m = read_json(out / "metrics.json")
    raw = m["detection"]["table"]["raw"]["severe"]
    assert all(raw[c]["mis"] >= 30 for c in ("cam1", "cam2")), raw  # the scenario does blur
    ablation = m["restoration"]["ablation"]
    share, left = ablation["restored_share"], ablation["misses_left"]
    for view, low in (("cam1", 0.6), ("cam2", 0.5), ("multi", 0.7)):
        assert share["+deconv"]["severe"][view] >= low, (view, share["+deconv"])
        assert left["+deconv"]["severe"][view] <= 2 * {"cam1": 9, "cam2": 19, "multi": 6}[view], left["+deconv"]
        for method in ("GDD", "GLDD"):
            assert share[method]["severe"][view] >= 0.12, (method, view, share[method])
        assert left["GLDD"]["severe"][view] <= left["GDD"]["severe"][view], left  # local after global: no loss
    for method, t in m["truth"]["restoration"].items():
        assert t["n"] > 0 and t["wrong_id"] == 0 and t["misplaced"] == 0, (method, t)
        assert t["err_px_median"] < 0.2, (method, t)
    err = m["truth"]["sync_error"]["cam2"]
    assert abs(err["offset_error_ms"]) < 0.3 and abs(err["drift_error_ppm"]) < 1.5, err
    assert m["truth"]["base_multiview"]["rmse_x_mm"] < 0.08, m["truth"]["base_multiview"]
    # the fused rows fill what is still missed (0.22 mm x RMSE, +-2 std coverage 0.96)
    fused = m["gap_filling"]["all"]["smoothed"]
    assert fused["rmse_x_mm"] < 0.45 and fused["coverage_2sigma"] > 0.85, fused


def test_true_image_positions_land_on_the_raw_detections(smoke_results, smoke_campaign):
    """truth/'s scene, motion, sync and cameras put each tracked tag where the detector found it:
    median 0.1-0.2 px (the detector's own bias, docs/measurement.md), against tens of px for a
    wrong clock or camera."""
    from shakecam.evaluate import load_truth_motion, true_image_positions

    out, _ = smoke_results
    motion = load_truth_motion(smoke_campaign / "truth")
    for path in sorted((out / "detections").glob("*.parquet")):
        det = pd.read_parquet(path)
        det = det[(det["source"] == "raw") & det["tag_id"].isin(list(motion))]
        assert len(det) > 100, path
        err = []
        for tid, g in det.groupby("tag_id"):
            true = true_image_positions(smoke_campaign / "truth", path.stem, [tid], g["tau_s"].to_numpy(float),
                                        motion)[int(tid)]
            err.append(np.hypot(*(g[["u", "v"]].to_numpy(float) - true).T))
        err = np.concatenate(err)
        assert np.median(err) < 0.3 and np.quantile(err, 0.95) < 1.5, (path.stem, np.median(err))


def _campaign_beside(src: Path, dst: Path) -> Path:
    """A copy of a campaign's yaml and reference files, its videos linked (not copied)."""
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.name == "videos":
            (dst / "videos").symlink_to(p.resolve(), target_is_directory=True)
        elif p.is_dir():
            shutil.copytree(p, dst / p.name)
        else:
            shutil.copy2(p, dst / p.name)
    return dst


def test_a_failing_side_check_fails_alone(smoke_results, smoke_campaign, tmp_path):
    """An LVDT record with a wrong column: metrics.json and report.html are still written, the
    LVDT's error named in both and in the warnings; every other figure is as before."""
    from shakecam.metrics import summary_lines
    from shakecam.params import load_params_file
    from shakecam.report import build_report
    from shakecam.steps.metrics import metrics_step

    out, _ = smoke_results
    camp = _campaign_beside(smoke_campaign, tmp_path / "camp")
    lvdt = camp / "reference" / "lvdt.csv"
    lvdt.write_text(lvdt.read_text().replace("displacement_mm", "disp_mm", 1))
    res = tmp_path / "res"
    shutil.copytree(out, res)
    params = load_params_file(str(REPO / "params.yaml"))
    params["metrics"]["virtual_gaps"] = False  # the smoke run's; not this test's subject
    path, _ = metrics_step(camp, res, params, with_truth=True)
    build_report(res, camp)
    m, before = read_json(path), read_json(out / "metrics.json")
    assert "displacement_mm" in m["lvdt"]["error"] and "lvdt.csv" in m["lvdt"]["error"], m["lvdt"]
    assert any(w.startswith("lvdt: ") and "displacement_mm" in w for w in m["warnings"]), m["warnings"]
    assert m["truth"]["base_multiview"] == before["truth"]["base_multiview"]
    html = (res / "report.html").read_text()
    assert 'id="warnings"' in html and "disp_mm" not in html and "displacement_mm: required column" in html
    assert any(line.startswith("Warnings (") for line in summary_lines(path))


def test_an_unexpected_error_is_one_line_naming_the_step(smoke_results, smoke_campaign, tmp_path):
    out, _ = smoke_results
    res = tmp_path / "res"
    shutil.copytree(out, res)
    (res / "displacement.parquet").write_bytes(b"PAR1 not really a parquet file")
    r = run_cli("sysid", str(smoke_campaign), "--out", str(res))
    assert r.returncode == 1, r.stderr[-3000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: step sysid failed: "), r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    r = run_cli("-v", "sysid", str(smoke_campaign), "--out", str(res))
    assert r.returncode == 1 and "Traceback" in r.stderr
