"""Test isolation: Prefect in a private home without telemetry; helpers shared by tests."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

_PREFECT_HOME = tempfile.mkdtemp(prefix="shakecam-prefect-")
os.environ["PREFECT_HOME"] = _PREFECT_HOME
os.environ.pop("PREFECT_API_URL", None)
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["DO_NOT_TRACK"] = "1"
os.environ["PREFECT_LOGGING_TO_API_ENABLED"] = "false"
os.environ["PREFECT_LOGGING_LEVEL"] = "WARNING"
os.environ["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"] = "180"
os.environ.setdefault("DVC_NO_ANALYTICS", "1")

REPO = Path(__file__).resolve().parents[1]


def look_at(centre_mm, target_mm, K, dist, up=(0.0, 0.0, 1.0)):
    """A camera (shakecam.geometry.CameraModel) at centre_mm looking at target_mm, image y
    pointing down (world -Z)."""
    import numpy as np

    from shakecam.geometry import CameraModel

    centre = np.asarray(centre_mm, float)
    z = np.asarray(target_mm, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])
    return CameraModel(K=K, dist=dist, R=R, t=-R @ centre)
DATA = Path(__file__).resolve().parent / "data"


_SHARED_SERVER = None


def cli_env(server: bool = True, **extra: str) -> dict:
    """The environment of a `shakecam` subprocess: this repository on the path, and one temporary
    Prefect server for the whole session (started on first use, in this private PREFECT_HOME).
    Without it every command would start its own (12-35 s each on 2 cores: stages/timing/
    orchestration-*.json); the in-process flows of the tests reuse the same one (Prefect keeps one
    temporary server per process)."""
    global _SHARED_SERVER
    if not server:  # a command that must fail before it reaches Prefect: no server to start
        return {**os.environ, "PYTHONPATH": str(REPO), **extra}
    if _SHARED_SERVER is None:
        from prefect.server.api.server import SubprocessASGIServer

        _SHARED_SERVER = SubprocessASGIServer()
        _SHARED_SERVER.start()  # stopped at exit (atexit, by Prefect)
    return {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_API_URL": _SHARED_SERVER.api_url, **extra}


def run_cli(*args: str, cwd: Path | None = None, timeout: float = 1200) -> subprocess.CompletedProcess:
    """Run `shakecam ARGS` in a subprocess (as a user would), capturing its output."""
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=cwd or REPO, capture_output=True,
                          text=True, timeout=timeout, env=cli_env())


@pytest.fixture(scope="session")
def smoke_campaign(tmp_path_factory) -> Path:
    """The simulator's smoke campaign, made once per test session."""
    from shakecam.simulate import simulate_campaign

    out = tmp_path_factory.mktemp("campaigns") / "smoke"
    simulate_campaign("smoke", out, seed=0, progress=False)
    return out


@pytest.fixture(scope="session")
def rolling_campaign(tmp_path_factory) -> Path:
    """The simulator's rolling-shutter campaign, made once per test session (tests copy it to change it)."""
    from shakecam.simulate import simulate_campaign

    return Path(simulate_campaign("rolling", tmp_path_factory.mktemp("campaigns") / "rolling", seed=0,
                                  progress=False))


#: The two side experiments that cost the most per campaign: the virtual gaps (metrics) and the
#: restoration ablation (restore). Off in the runs whose tests check neither (lab orchestration,
#: rolling shutter, readout, the independent campaign); the smoke run keeps the project's
#: params.yaml as a user runs it, and the blur run keeps its ablation.
SIDE_EXPERIMENTS_OFF = {"metrics": {"virtual_gaps": False}, "restore": {"ablation": False}}


def params_file(path: Path, overrides: dict) -> str:
    """The project's params.yaml with ``overrides`` ({section: {key: value}}) written to ``path``."""
    import yaml

    doc = yaml.safe_load((REPO / "params.yaml").read_text())
    for section, values in overrides.items():
        doc[section].update(values)
    path.write_text(yaml.safe_dump(doc))
    return str(path)


@pytest.fixture(scope="session")
def core_params(tmp_path_factory) -> str:
    """params.yaml without the side experiments (SIDE_EXPERIMENTS_OFF), for ``--params``."""
    return params_file(tmp_path_factory.mktemp("params") / "params.yaml", SIDE_EXPERIMENTS_OFF)
