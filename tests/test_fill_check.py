"""Tests of shakecam.fill_check: the paper's virtual gap experiment on a series and its pooling.

The checks on a smoothed results folder (fill_metrics, the virtual gaps' record of a tag) are in
tests/test_fill.py, beside the smooth step they score; the experiment on a resonant chirp against
the paper's model is in tests/test_smooth.py (test_virtual_gaps_on_chirp_resonance).
"""

from __future__ import annotations

import numpy as np
import pytest

from shakecam.fill_check import PAPER_MASK_FRACTIONS, pool_virtual_gaps, virtual_gap_check
from shakecam.params import SmoothParams


@pytest.mark.slow
def test_virtual_gap_check_splits_the_error_against_truth():
    """A measurement 1 % too large: at the masked peaks its own error is ~1 % of |d| (known), the fill
    follows the measurements (small error against them), and the error against truth holds both."""
    t = np.arange(1200) / 60.0
    truth = np.where(t > 2.0, 20.0 * np.sin(2 * np.pi * 2.0 * t), 0.0)
    rng = np.random.default_rng(4)
    y = 1.01 * truth + 0.02 * rng.standard_normal(t.size)
    sp = SmoothParams()
    out = virtual_gap_check(t, y, (12.0, 15.0), sp, truth_mm=truth)
    for name, frac in PAPER_MASK_FRACTIONS.items():
        v = out[name]
        assert v["n"] == pytest.approx(frac * 180, abs=2)
        masked = np.abs(truth[(t >= 12.0) & (t < 15.0)])
        peak_err = 0.01 * np.sqrt(np.mean(np.sort(masked)[-v["n"]:] ** 2))
        assert v["measurement_rmse_mm"] == pytest.approx(peak_err, rel=0.2)
        assert v["rmse_vs_measured_mm"] < 0.5 * v["measurement_rmse_mm"]
        assert v["rmse_mm"] == pytest.approx(v["measurement_rmse_mm"], abs=v["rmse_vs_measured_mm"] + 0.02)
        assert v["reference"] == "truth" and 0.0 <= v["coverage_2sigma"] <= 1.0


@pytest.mark.slow
def test_virtual_gap_check_takes_rest_from_the_rest_window():
    """A view that starts as the table starts (its first second is motion): rest and the noise
    floor come from the campaign's rest window, not the series' first second. With the first
    second the floor was the motion's (r ~ 25 mm^2 here), and the fills smoothed over the peaks."""
    t = 0.9 + np.arange(480) / 60.0  # the view starts at 0.9 s, the table at 1.0 s
    truth = np.clip((t - 1.0) / 2.0, 0.0, 1.0) * 20.0 * np.sin(2 * np.pi * 2.0 * (t - 1.0))
    y = truth + 0.02 * np.random.default_rng(4).standard_normal(t.size)
    sp = SmoothParams()
    first_second = virtual_gap_check(t, y, (5.0, 8.0), sp, truth_mm=truth)
    windowed = virtual_gap_check(t, y, (5.0, 8.0), sp, truth_mm=truth, rest_window_s=(0.3, 0.95))
    for name in ("medium", "severe"):
        w, f = windowed[name], first_second[name]
        assert w["rmse_mm"] < 0.05 and w["coverage_2sigma"] >= 0.9
        assert w["mean_std_mm"] < 0.1  # not the motion's noise floor
        assert f["mean_std_mm"] > 0.5 and f["rmse_mm"] > 1.3 * w["rmse_mm"]


def test_pool_virtual_gaps_weights_each_tag_by_its_samples():
    """Two tags' records pooled equal the statistics over their samples taken together."""
    rng = np.random.default_rng(2)
    recs, e_all, s_all = [], [], []
    for n in (22, 70):
        e, sd = 0.1 * rng.standard_normal(n), 0.05 + 0.1 * rng.random(n)
        recs.append({"n": n, "rmse_mm": float(np.sqrt(np.mean(e ** 2))), "max_abs_mm": float(np.max(np.abs(e))),
                     "coverage_2sigma": float(np.mean(np.abs(e) <= 2 * sd)), "mean_std_mm": float(np.mean(sd))})
        e_all.append(e), s_all.append(sd)
    e, sd = np.concatenate(e_all), np.concatenate(s_all)
    p = pool_virtual_gaps(recs + [{"n": 0}])
    assert p["n"] == 92 and p["n_tags"] == 2
    assert p["rmse_mm"] == pytest.approx(np.sqrt(np.mean(e ** 2)), rel=1e-12)
    assert p["max_abs_mm"] == pytest.approx(np.max(np.abs(e)), rel=1e-12)
    assert p["coverage_2sigma"] == pytest.approx(np.mean(np.abs(e) <= 2 * sd), rel=1e-12)
    assert p["mean_std_mm"] == pytest.approx(np.mean(sd), rel=1e-12)
    assert pool_virtual_gaps([{"n": 0}]) == {"n": 0}


def test_the_fusion_does_not_import_its_checks():
    """The smooth step's code (fill.py and all it imports, lazily too) holds no fill_check: a change
    to the checks leaves the smooth step, and its DVC stage, as they are."""
    from shakecam.steps import PACKAGE, STEPS

    assert PACKAGE / "fill_check.py" not in STEPS["smooth"].code_files()
    assert PACKAGE / "fill_check.py" in STEPS["metrics"].code_files()
