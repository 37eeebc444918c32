"""The base-excitation dynamics (shakecam/dynamics.py) against ODE solutions and known forced responses."""

from __future__ import annotations

import numpy as np
import pytest

from shakecam import dynamics as D

FPS = 59.94


def _table_chirp(t):
    """A table displacement (mm): a 3-8 Hz up-chirp of 5 mm with a 0.5 s ramp-in, stopping with a ramp-out."""
    return _table_chirp_at(t, t[-1])


def _table_chirp_at(t, t_end):
    """:func:`_table_chirp` of a record ending at ``t_end``, at any instants ``t``."""
    env = np.clip(t / 0.5, 0, 1) * np.clip((t_end - 0.3 - t) / 0.5, 0, 1)
    return 5.0 * env * np.sin(2 * np.pi * (3.0 * t + 0.25 * t ** 2))


@pytest.mark.slow
def test_base_unit_responses_follow_the_band_limited_table():
    """Against the exact response to a smooth table motion sampled at 30 fps: the samples'
    own second difference makes a 10.5 Hz mode 2.3x too small and 9 % off in shape; the
    4x finer splined grid 1.15x and 2.4 % (4 Hz: 10 % -> 1.4 %)."""
    from oscillator_truth import relative_response

    t = np.arange(240) / 30.0
    fr = np.linspace(2, 14, 25)
    ph = np.random.default_rng(0).uniform(0, 2 * np.pi, fr.size)

    def table(tt):
        tt = np.atleast_1d(tt)
        return 0.3 * np.clip(tt / 0.5, 0, 1) * np.sum(np.sin(2 * np.pi * fr[:, None] * tt + ph[:, None]), axis=0)

    for f, coarse_shape, fine_shape in ((4.0, 0.08, 0.02), (10.47, 0.07, 0.03)):
        truth = relative_response(t, table, f, 0.02)
        errs = []
        for up in (1, 4):
            x = D.base_unit_responses(t, table(t), np.array([f]), np.array([0.02]), upsample=up)[0]
            g = (x @ truth) / (x @ x)
            errs.append((g, np.sqrt(np.mean((g * x - truth) ** 2) / np.mean(truth ** 2))))
        assert errs[0][1] > coarse_shape and errs[1][1] < fine_shape
        assert abs(errs[1][0] - 1) < 0.2 and abs(errs[1][0] - 1) < abs(errs[0][0] - 1)


def test_forced_response_matches_an_ode_solution_on_irregular_steps():
    from scipy.integrate import solve_ivp

    rng = np.random.default_rng(0)
    t = np.cumsum(np.r_[0.0, 1 / FPS + 2e-4 * rng.standard_normal(599)])  # jittered clock
    acc = D.second_difference(t, _table_chirp(t))
    x = D.forced_response(t, acc, np.array([5.5, 14.0]), np.array([0.02, 0.05]))
    for g, (f, z) in enumerate([(5.5, 0.02), (14.0, 0.05)]):
        w = 2 * np.pi * f
        sol = solve_ivp(lambda tt, s: [s[1], -w * w * s[0] - 2 * z * w * s[1] - np.interp(tt, t, acc)],
                        (t[0], t[-1]), [0.0, 0.0], t_eval=t, rtol=1e-10, atol=1e-10, max_step=0.002)
        # the input is linear between samples in both; only the integrator's error remains
        assert np.abs(x[g] - sol.y[0]).max() < 1e-5 * np.abs(sol.y[0]).max()


@pytest.mark.slow
def test_fit_base_excitation_recovers_a_table_driven_mode():
    from oscillator_truth import relative_response

    t = np.arange(1200) / FPS
    base = _table_chirp(t)
    rng = np.random.default_rng(1)
    x1 = relative_response(t, lambda tt: _table_chirp_at(tt, t[-1]), 5.4, 0.025)
    y = base + 1.3 * x1 + 0.02 * rng.standard_normal(t.size)
    y[rng.random(t.size) < 0.2] = np.nan
    unrelated = 3.0 * np.sin(2 * np.pi * 1.1 * t) + 0.02 * rng.standard_normal(t.size)
    fits, mean = D.fit_base_excitation(t, np.stack([y, unrelated + base]), base, 5.0)
    f = fits[0]
    assert f.used and f.r2 > 0.999
    assert f.f_hz[0] == pytest.approx(5.4, rel=2e-3)
    assert f.zeta[0] == pytest.approx(0.025, rel=0.1)
    assert f.gamma[0] == pytest.approx(1.3, rel=0.02)
    obs = np.isfinite(y)
    assert np.sqrt(np.mean((y - mean[0])[obs] ** 2)) < 0.03  # the noise, not the motion (~30 mm)
    assert not fits[1].used and np.all(np.isnan(mean[1]))  # a motion the table does not explain


@pytest.mark.slow
def test_fit_base_excitation_keeps_only_modes_that_predict_unseen_blocks():
    """A second mode is kept only if it also predicts blocks of the record it was not fitted
    on: a real one is, and a burst near 15 Hz the table did not cause (a tap at the end) is
    not, though in-sample it lowers the residual by more than ``min_gain``."""
    from oscillator_truth import relative_response

    t = np.arange(1200) / FPS

    def table(tt):  # a 2-17 Hz up-chirp of 2 mm with a 1 s ramp-in
        return 2.0 * np.sin(2 * np.pi * (2.0 * tt + 7.5 * tt ** 2 / t[-1])) * np.minimum(1.0, tt)

    base = table(t)
    x1, x2 = relative_response(t, table, 5.5, 0.02), relative_response(t, table, 15.4, 0.02)
    rng = np.random.default_rng(0)
    noise = 0.05 * rng.standard_normal(t.size)
    burst = np.where(t > 16.0, 1.5 * np.sin(2 * np.pi * 15.4 * t), 0.0)
    two_modes = base + 1.3 * x1 - 0.3 * x2 + noise
    tapped = base + 1.3 * x1 + burst + noise
    fits, _ = D.fit_base_excitation(t, np.stack([two_modes, tapped]), base, 5.5, n_modes=3)
    np.testing.assert_allclose(fits[0].f_hz, [5.5, 15.4], rtol=2e-3)
    np.testing.assert_allclose(fits[0].gamma, [1.3, -0.3], rtol=0.05)  # measured 1.318, -0.313
    np.testing.assert_allclose(fits[1].f_hz, [5.5], rtol=2e-3)
    # without the cross-validation the burst is taken for a mode
    (in_sample,), _ = D.fit_base_excitation(t, tapped[None], base, 5.5, n_modes=3, cv_folds=0)
    assert in_sample.f_hz.size == 2
