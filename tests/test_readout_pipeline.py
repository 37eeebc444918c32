"""The readout and exposure a campaign leaves out, estimated by the pipeline (docs/camera-timing.md):
the figures measured there, asserted within ~2x. Slow: each runs a whole campaign."""

from __future__ import annotations

import re
import shutil

import pytest

from conftest import run_cli
from shakecam.io import read_json

pytestmark = pytest.mark.slow


def _left_out(campaign, pattern: str, camera: str | None = None) -> None:
    """Delete campaign.yaml's lines matching ``pattern`` (of ``camera`` only, when given)."""
    path = campaign / "campaign.yaml"
    lines, out, cam = path.read_text().splitlines(keepends=True), [], None
    for line in lines:
        m = re.match(r"^  (\w+):\s*$", line)
        if m:
            cam = m.group(1)
        if re.search(pattern, line) and (camera is None or cam == camera):
            continue
        out.append(line)
    path.write_text("".join(out))


def _run(campaign, out, params):
    r = run_cli("run", str(campaign), "--out", str(out), "--evaluate", "--no-progress", "--params", params)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    return read_json(out / "metrics.json"), read_json(out / "sync.json")


def test_rolling_shutter_readout_left_out_is_estimated(rolling_campaign, tmp_path, core_params):
    """The rolling campaign without cam2's rolling_shutter_readout_s (24 ms). Measured 2026-12-21
    (docs/camera-timing.md): 23.89 +- 0.13 ms; cam2 offset error -0.025 ms (-0.114 ms knowing it),
    roof fused x 0.027 / 0.028 mm (0.029 / 0.032 knowing it); with 0 assumed (before) the offset was
    19.9 ms and the roof 1.1-1.8 mm off. Bounds ~2x."""
    campaign = tmp_path / "rolling"
    shutil.copytree(rolling_campaign, campaign)
    _left_out(campaign, r"rolling_shutter_readout_s", "cam2")
    m, sync = _run(campaign, tmp_path / "res", core_params)
    est = sync["cam2"]["readout_estimate"]
    assert abs(est["rolling_shutter_readout_s"] - 0.024) < 0.00025, est  # 1 %; the issue asks 10 %
    assert 0.06e-3 < est["rolling_shutter_readout_std_s"] < 0.3e-3, est
    timing = m["camera_timing"]["cam2"]
    assert timing["readout_from"] == "estimated" and timing["exposure_from"] == "campaign"
    assert not [w for w in m["warnings"] if "readout" in w], m["warnings"]
    assert abs(m["truth"]["sync_error"]["cam2"]["offset_error_ms"]) < 0.25
    fused = m["truth"]["displacement_error"]["fused:smoothed"]
    for tag in ("0", "1"):  # the roof
        assert fused[tag]["rmse_x_mm"] < 0.06, (tag, fused[tag])


def test_every_exposure_and_readout_left_out_on_the_smoke_campaign(smoke_campaign, tmp_path, core_params):
    """The smoke campaign (global shutters, 1/120 s) with no exposure_s and no readout at all: the
    exposures from the blur, the readouts near 0 within their stds, the run's figures as with them.
    Measured 2026-12-21 (docs/camera-timing.md): exposures 8.48 +- 0.17 / 8.47 +- 0.18 ms (8.33),
    readouts -0.06 +- 0.34 / -0.26 +- 0.38 ms (used as 0), cam2 offset error -0.140 ms (-0.149 knowing
    them), fused rows x 0.038 mm, z 0.027 mm. Bounds ~2x (the exposure's: 5 %, twice its
    systematic share)."""
    campaign = tmp_path / "smoke"
    shutil.copytree(smoke_campaign, campaign)
    _left_out(campaign, r"(exposure_s|rolling_shutter_readout_s):")
    m, sync = _run(campaign, tmp_path / "res", core_params)
    for cam, t in m["camera_timing"].items():
        assert t["exposure_from"] == "estimated" and t["readout_from"] == "estimated", (cam, t)
        assert abs(t["exposure_s"] / (1 / 120) - 1) < 0.05, (cam, t)
        assert t["exposure_std_s"] < 0.05 / 120, (cam, t)
        est = t["readout_estimate"]
        assert abs(est["estimated_s"]) < max(3 * t["rolling_shutter_readout_std_s"], 0.3e-3), (cam, t)
    assert abs(m["truth"]["sync_error"]["cam2"]["offset_error_ms"]) < 0.3
    fused = m["gap_filling"]["all"]["smoothed"]
    assert fused["rmse_x_mm"] < 0.075 and fused["rmse_z_mm"] < 0.055, fused
