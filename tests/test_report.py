"""report.html: built from a synthetic results folder, opened in a real headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from synth_results import make_results

CHROMIUM = Path("/usr/bin/chromium")

EXPECTED_FIGURES = {
    "fig-detection-timeline-cam1", "fig-detection-timeline-cam2",
    "fig-displacement-level-0", "fig-displacement-level-1", "fig-displacement-level-2", "fig-displacement-level-3",
    "fig-truth-rmse", "fig-poses", "fig-sysid-record", "fig-stabilisation", "fig-mode-shapes",
}


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from shakecam.steps.sysid import sysid_step
    from shakecam.params import load_params
    from shakecam.report import build_report

    tmp = tmp_path_factory.mktemp("report")
    campaign, results = make_results(tmp)
    sysid_step(campaign, results, load_params(None))
    return build_report(results, campaign), campaign, results


def test_report_is_self_contained_with_every_section(report):
    from shakecam.report import figure_ids

    path, _, _ = report
    text = path.read_text()
    assert set(figure_ids(text)) == EXPECTED_FIGURES
    assert "<script" not in text.lower()
    # no external resources: every src/href is inline data or an in-page anchor
    for ref in re.findall(r'(?:src|href)="([^"]*)"', text):
        assert ref.startswith("data:image/png;base64,") or ref.startswith("#"), ref
    for sid in ("summary", "detection-timeline", "hit-miss", "displacement", "errors", "gap-filling", "sync", "poses",
                "modal"):
        assert f'<section id="{sid}">' in text
    # the gap-filling tables: per tag, and the virtual gaps against the paper's RTS RMSE
    gap = text[text.index('<section id="gap-filling">'):text.index('<section id="sync">')]
    assert "paper RTS RMSE (mm)" in gap and "<td>0.727</td>" in gap and "<td>1.640</td>" in gap
    assert "smoothed coverage" in gap and "oscillators[5.2Hz]+base" in gap
    # every tag of the uppermost level, and the level's samples pooled
    assert "wnj+base" in gap and "<td>0.871</td>" in gap
    assert "level 1, pooled" in gap and "<td>0.914</td>" in gap and "<td>0.955</td>" in gap
    assert 'class="error"' not in text  # no section failed
    assert "MAC vs truth" in text and "GDD" in text  # Table 1 vs truth; Table 2 with the restored method


def test_report_sections_say_what_is_missing(tmp_path):
    from shakecam.report import build_report, figure_ids

    _, results = make_results(tmp_path, fused=False, metrics=False)  # no modal.json, no metrics.json
    text = build_report(results).read_text()  # results alone: no campaign folder
    assert "No modal.json yet" in text and "No metrics.json yet" in text
    assert "No gap-filling figures yet" in text
    assert 'class="error"' not in text
    assert "fig-detection-timeline-cam1" in figure_ids(text) and "fig-poses" in figure_ids(text)


@pytest.mark.skipif(not CHROMIUM.exists(), reason="Debian's chromium is not installed (/usr/bin/chromium): "
                    "apt-get install -y chromium")
def test_report_renders_in_headless_chromium(report, tmp_path):
    path, _, results = report
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--disable-dev-shm-usage", f"--user-data-dir={tmp_path / 'profile'}", "--enable-logging=stderr", "--v=0"]
    url = path.resolve().as_uri()
    png = tmp_path / "report.png"
    shot = subprocess.run([str(CHROMIUM), *flags, f"--screenshot={png}", "--window-size=1400,4000",
                           "--hide-scrollbars", url], capture_output=True, text=True, timeout=120)
    assert png.is_file(), shot.stderr[-2000:]
    assert png.stat().st_size > 50_000  # a blank page is a few kB
    dom = subprocess.run([str(CHROMIUM), *flags, "--dump-dom", url], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    for out in (shot.stderr, dom.stderr):
        assert "Uncaught" not in out and "ERROR:CONSOLE" not in out, out[-2000:]
    imgs = re.findall(r"<img [^>]*>", dom.stdout)
    ids = {m for tag in imgs for m in re.findall(r'id="([^"]+)"', tag)}
    assert EXPECTED_FIGURES <= ids
    for tag in imgs:
        m = re.search(r'src="data:image/png;base64,([^"]+)"', tag)
        assert m and len(m.group(1)) > 1000, tag[:200]
    # keep the screenshot beside the report for a person to look at
    shutil.copy(png, results / "report-screenshot.png")


def test_report_modal_section_shows_modes_not_identified_as_such(report):
    """The synthetic fused record's mode 3 is within its noise (13 % filled at 0.3 mm): named with
    its reason, never as a result in Table 1; the identified modes carry their std."""
    from shakecam.io import read_json

    path, _, results = report
    text = path.read_text()
    sec = text[text.index('<section id="modal">'):]
    modal = read_json(results / "modal.json")
    assert modal["ssi"]["identified"] == [True, True, False]
    assert "are not identified" in sec and "below the noise floor" in sec
    assert "not identified</td>" in sec  # Table 1's cell for mode 3
    assert "f &plusmn; std (Hz)" in sec and "&plusmn; " in sec
    # Table 1 never prints the unidentified frequency as a result
    table1 = sec[sec.index("MAC vs truth"):]
    table1 = table1[:table1.index("</table>")]
    assert f"{modal['ssi']['frequencies_hz'][2]:.3f}" not in table1
