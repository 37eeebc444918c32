"""The lab's campaign registry in dvc.yaml (foreach stages) against the demo stages and params.yaml."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
STEPS = ["detect", "sync", "restore", "measure", "smooth", "sysid", "evaluate"]


def _load():
    return (yaml.safe_load((REPO / "dvc.yaml").read_text()), yaml.safe_load((REPO / "params.yaml").read_text()))


def _as_lab(value):
    """A demo stage's field with the demo's paths written as the registry's."""
    if isinstance(value, str):
        return (value.replace("${campaign}", "data/campaigns/${item}").replace("${results}", "data/results/${item}"))
    if isinstance(value, list):
        return [_as_lab(v) for v in value]
    if isinstance(value, dict):
        return {_as_lab(k): _as_lab(v) for k, v in value.items()}
    return value


def test_lab_stages_mirror_the_demo_stages():
    """Same command, deps, params and outputs per step, so a campaign of the registry is processed
    exactly like the demo (one definition of a step's inputs would be better still; DVC has none)."""
    dvc, _ = _load()
    stages = dvc["stages"]
    for step in STEPS:
        demo, lab = stages[step], stages[f"lab-{step}"]
        assert lab["foreach"] == "${lab.campaigns}"
        body = lab["do"]
        for field in ("cmd", "deps", "params", "outs", "metrics"):
            want = _as_lab(demo.get(field))
            got = body.get(field)
            if field == "cmd":
                want, got = " ".join(want.split()), " ".join(got.split())
            assert got == want, (step, field)


def test_registry_lists_campaigns_the_stages_can_find():
    _, params = _load()
    lab = params["lab"]
    assert "demo" not in lab["campaigns"] and "demo" not in lab["simulated"]
    from shakecam.simulate.scenarios import SCENARIOS

    for name, spec in lab["simulated"].items():
        assert spec["scenario"] in SCENARIOS, name
    for name, src in lab.get("imported", {}).items():
        assert (REPO / src / "campaign.yaml").is_file(), name  # copied in from git
    for name in lab["campaigns"]:
        # simulated here, imported from git, or a campaign added to DVC by hand (data/campaigns/NAME.dvc)
        assert (name in lab["simulated"] or name in lab.get("imported", {})
                or (REPO / "data" / "campaigns" / f"{name}.dvc").is_file()), name


def test_pipeline_params_ignore_the_registry_section():
    from shakecam.params import load_params

    p = load_params(REPO / "params.yaml")
    assert "lab" not in p and "detect" in p


@pytest.mark.skipif(shutil.which("dvc") is None and not (REPO / ".venv" / "bin" / "dvc").is_file(),
                    reason="dvc not installed")
def test_dvc_expands_one_stage_per_campaign_and_step():
    _, params = _load()
    dvc = shutil.which("dvc") or str(REPO / ".venv" / "bin" / "dvc")
    out = subprocess.run([dvc, "stage", "list", "--name-only"], cwd=REPO, capture_output=True, text=True,
                         timeout=120, env={"DVC_NO_ANALYTICS": "1", "PATH": str(Path(dvc).parent) + ":/usr/bin:/bin"})
    assert out.returncode == 0, out.stderr
    names = set(out.stdout.split())
    for c in params["lab"]["campaigns"]:
        for step in STEPS:
            assert f"lab-{step}@{c}" in names
    for c in params["lab"]["simulated"]:
        assert f"lab-simulate@{c}" in names
    for c in params["lab"].get("imported", {}):
        assert f"lab-import@{c}" in names
