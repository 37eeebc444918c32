"""Tests of shakecam.smooth: KF/RTS against filterpy, exact discretisation, gaps, ML, coverage."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from filterpy.kalman import KalmanFilter, rts_smoother

from shakecam import smooth as S

FPS = 59.94


def _prior(model, y):
    yb = np.asarray(y, float).reshape(1, len(y), -1)
    c, s = S._data_scale(yb)
    m0, P0 = S._prior_batch(model.kind, model.offset, S._batch_params(model, 1), c, s)
    return m0[0], P0[0]


def _filterpy_run(model, t, y):
    """Reference: filterpy stepping, predict-only on gaps, subset update on partial gaps."""
    y = np.asarray(y, float).reshape(len(t), -1)
    dts, idx = S._prepare_time(t)
    A, Q = S.discretize(model, dts)
    V = y.shape[1]
    H = np.tile(model.h_row(), (V, 1))
    R = np.diag(model.params["r_mm2"])
    m0, P0 = _prior(model, y)
    kf = KalmanFilter(dim_x=model.n_state, dim_z=V)
    kf.x, kf.P, kf.H, kf.R = m0.copy(), P0.copy(), H, R
    xs, Ps, ll = [], [], 0.0
    Fs, Qs = [], []
    for k in range(len(t)):
        if k > 0:
            kf.F, kf.Q = A[idx[k]], Q[idx[k]]
            kf.predict()
        o = ~np.isnan(y[k])
        if o.all():
            kf.update(y[k])
            ll += kf.log_likelihood
        elif o.any():
            kf.update(y[k, o], R=R[np.ix_(o, o)], H=H[o])
            ll += kf.log_likelihood
        else:
            kf.update(None)
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
        nxt = idx[k + 1] if k + 1 < len(t) else 0
        Fs.append(A[nxt])
        Qs.append(Q[nxt])
    xs, Ps = np.array(xs), np.array(Ps)
    xsm, Psm, _, _ = rts_smoother(xs, Ps, np.array(Fs), np.array(Qs))
    return xs, Ps, xsm, Psm, ll


def _close(a, b, rtol=1e-9):
    scale = max(np.abs(b).max(), 1e-300)
    assert np.abs(a - b).max() <= rtol * scale, np.abs(a - b).max() / scale


def _sim_model(model, t, seed, n_views=1, q_weight=None):
    """Simulate states and observations (N, V) from a model (exact discretisation); ``q_weight``
    (N,): step k's process noise is ``q_weight[k] Q_k`` (a model without an offset state)."""
    rng = np.random.default_rng(seed)
    dts, idx = S._prepare_time(t)
    A, Q = S.discretize(model, dts)
    m0, P0 = _prior(model, np.zeros((len(t), 1)))
    L0 = np.linalg.cholesky(P0 + 1e-300 * np.eye(len(m0)))
    Lq = [np.linalg.cholesky(Qi) for Qi in Q]
    x = m0 + L0 @ rng.standard_normal(len(m0))
    xs = [x]
    for k in range(1, len(t)):
        g = 1.0 if q_weight is None else np.sqrt(q_weight[k])
        x = A[idx[k]] @ x + g * (Lq[idx[k]] @ rng.standard_normal(len(m0)))
        xs.append(x)
    xs = np.array(xs)
    d = xs @ model.h_row()
    r = model.params["r_mm2"]
    y = d[:, None] + np.sqrt(r)[None, :] * rng.standard_normal((len(t), len(r)))
    return d, y


def _gap_runs(n, runs, start, spacing):
    """Mask of gaps: lengths cycling through ``runs`` separated by ``spacing`` samples."""
    mask = np.zeros(n, bool)
    k, i = start, 0
    while k + runs[i % len(runs)] < n - spacing:
        mask[k:k + runs[i % len(runs)]] = True
        k += runs[i % len(runs)] + spacing
        i += 1
    return mask


def _chirp_oscillator(f_n_hz=5.5, zeta=0.02, duration_s=16.0, f0_hz=3.0, f1_hz=6.0, a0_mm_s2=2000.0):
    """Relative displacement (mm) of a damped oscillator under a linear up-chirp base acceleration."""
    fs_fine = FPS * 10
    tf = np.arange(int(duration_s * fs_fine)) / fs_fine
    ag = a0_mm_s2 * scipy.signal.chirp(tf, f0_hz, duration_s, f1_hz, method="linear")
    w = 2 * np.pi * f_n_hz
    sys = scipy.signal.StateSpace([[0, 1], [-w * w, -2 * zeta * w]], [[0], [-1]], [[1, 0]], [[0]])
    _, d, _ = scipy.signal.lsim(sys, ag, tf)
    return tf[::10], d[::10]


# --------------------------------------------------------------------------- exactness vs filterpy


@pytest.mark.parametrize("kind", ["paper_cv", "wna", "wnj", "oscillators"])
def test_kf_rts_equal_filterpy_complete(kind):
    rng = np.random.default_rng(0)
    N = 300
    t = np.arange(N) / FPS
    truth = 10 * np.sin(2 * np.pi * 5.5 * t) + 3 * np.sin(2 * np.pi * 17 * t)
    y = truth[:, None] + np.array([0.1, 0.2]) * rng.standard_normal((N, 2))
    model = {"paper_cv": S.paper_constant_velocity(r_mm2=[0.1, 0.3]),
             "wna": S.white_noise_acceleration(5e5, r_mm2=[0.01, 0.04]),
             "wnj": S.constant_acceleration(1e8, r_mm2=[0.01, 0.04]),
             "oscillators": S.oscillator_bank([5.4, 17.0], [0.03, 0.02], [2e4, 5e4], r_mm2=[0.01, 0.04],
                                              offset_q_mm2_s=0.1)}[kind]
    res = S.filter_smooth(model, t, y)
    xs, Ps, xsm, Psm, ll = _filterpy_run(model, t, y)
    _close(res.m_filt[0], xs)
    _close(res.P_filt[0], Ps)
    _close(res.m_smooth[0], xsm)
    _close(res.P_smooth[0], Psm)
    assert res.loglik[0] == pytest.approx(ll, rel=1e-9)


def test_missing_equal_filterpy_predict_only():
    rng = np.random.default_rng(1)
    N = 400
    t = np.arange(N) / FPS
    y = 10 * np.sin(2 * np.pi * 5.5 * t)[:, None] + 0.1 * rng.standard_normal((N, 2))
    y[50:58] = np.nan                      # both views missing: predict only
    y[100:130, 0] = np.nan                 # one view missing: subset update
    y[rng.random((N, 2)) < 0.15] = np.nan  # scattered misses
    for model in (S.oscillator_bank([5.5], 0.02, 3e4, r_mm2=[0.01, 0.05]),
                  S.paper_constant_velocity(n_views=2)):
        res = S.filter_smooth(model, t, y)
        xs, Ps, xsm, Psm, ll = _filterpy_run(model, t, y)
        _close(res.m_filt[0], xs)
        _close(res.P_filt[0], Ps)
        _close(res.m_smooth[0], xsm)
        _close(res.P_smooth[0], Psm)
        assert res.loglik[0] == pytest.approx(ll, rel=1e-9)


def test_oscillator_discretisation_matches_van_loan_and_composes():
    f = np.array([1.2, 5.5, 17.0])
    z = np.array([0.01, 0.02, 0.05])
    q = np.array([1e3, 1e4, 1e5])
    dts = np.array([1e-3, 1 / FPS, 0.05, 0.3])
    A, Q = S._osc_discretize(f[None], z[None], q[None], dts)
    Lq = np.zeros((3, 2, 2))
    Lq[:, 1, 1] = q
    Av, Qv = S.discretize_van_loan(S._osc_cont(f, z), Lq, dts)  # (M, K, 2, 2)
    for i in range(3):
        _close(A[0, :, i], Av[i], 1e-10)
        _close(Q[0, :, i], Qv[i], 1e-8)
    # exact discretisation composes: A(a+b) = A(b) A(a), Q(a+b) = A(b) Q(a) A(b)^T + Q(b)
    m = S.oscillator_bank(f, z, q, offset_q_mm2_s=0.5)
    Aab, Qab = S.discretize(m, [0.007, 0.011, 0.018])
    _close(Aab[2], Aab[1] @ Aab[0], 1e-10)
    _close(Qab[2], Aab[1] @ Qab[0] @ Aab[1].T + Qab[1], 1e-9)
    w = S.white_noise_acceleration(3.0)
    Aw, Qw = S.discretize(w, [0.007, 0.011, 0.018])
    _close(Qw[2], Aw[1] @ Qw[0] @ Aw[1].T + Qw[1], 1e-12)


def test_small_damping_falls_back_to_van_loan():
    A, Q = S._osc_discretize(np.array([[0.5]]), np.array([[1e-4]]), np.array([[1.0]]), np.array([1e-3]))
    Lq = np.array([[[0.0, 0.0], [0.0, 1.0]]])
    Av, Qv = S.discretize_van_loan(S._osc_cont(np.array([0.5]), np.array([1e-4])), Lq, np.array([1e-3]))
    _close(Q[0, :, 0], Qv[0], 1e-9)


# --------------------------------------------------------------------------- irregular time stamps


def test_irregular_dt_equals_fine_grid_with_missing_samples():
    """Jittered stamps on a fine grid: filtering them directly equals filtering the fine grid
    with every non-stamped step missing (Markov property + exact discretisation)."""
    rng = np.random.default_rng(2)
    sub = 8
    n = 200
    fine_t = np.arange(n * sub) / (FPS * sub)
    jitter = rng.integers(-3, 4, n)
    jitter[0] = 0
    k_obs = np.arange(n) * sub + 3 + jitter
    t_obs = fine_t[k_obs]
    y_obs = 8 * np.sin(2 * np.pi * 5.5 * t_obs) + 0.05 * rng.standard_normal(n)
    y_obs[60:66] = np.nan
    y_fine = np.full(fine_t.size, np.nan)
    y_fine[k_obs] = y_obs
    model = S.oscillator_bank([5.5, 16.0], [0.02, 0.02], [1e4, 1e4], r_mm2=0.0025)
    # same prior at the first stamp: start the fine grid there
    res_irr = S.filter_smooth(model, t_obs, y_obs)
    res_fine = S.filter_smooth(model, fine_t[k_obs[0]:], y_fine[k_obs[0]:])
    sel = k_obs - k_obs[0]
    _close(res_irr.m_smooth[0], res_fine.m_smooth[0][sel], 1e-8)
    _close(res_irr.P_smooth[0], res_fine.P_smooth[0][sel], 1e-8)
    assert res_irr.loglik[0] == pytest.approx(res_fine.loglik[0], rel=1e-9)


def test_jittered_stamps_as_good_as_regular_grid():
    """Known jitter, handled by per-step dt, recovers the regular-grid accuracy; ignoring it does not."""
    rng = np.random.default_rng(3)
    n = 600
    t_reg = np.arange(n) / FPS
    t_jit = t_reg + rng.uniform(-0.3, 0.3, n) / FPS
    t_jit[0] = 0.0
    mask = _gap_runs(n, [3, 8], 40, 25)
    out = {}
    for name, t_true, t_used in (("regular", t_reg, t_reg), ("jitter", t_jit, t_jit), ("ignored", t_jit, t_reg)):
        truth = 20 * np.sin(2 * np.pi * 5.5 * t_true)
        y = truth + 0.05 * np.random.default_rng(4).standard_normal(n)
        y[mask] = np.nan
        r = S.smooth_track(t_used, y, model="oscillators", modal_frequencies_hz=[5.5], fit_modal=False)
        out[name] = np.sqrt(np.mean((r.mean_mm[mask] - truth[mask]) ** 2))
    assert out["jitter"] < 1.5 * out["regular"] + 0.02
    assert out["ignored"] > 3 * out["jitter"]


# --------------------------------------------------------------------------- analytic gap case


def test_sinusoid_with_gaps_rmse_bound_and_better_than_paper():
    """20 mm, 5.5 Hz sinusoid at 59.94 fps with 3- and 8-sample gaps, 0.05 mm noise.

    Bound: an 8-sample gap is 0.73 of a period. With the frequency, amplitude and phase
    pinned by ~1000 samples at 0.05 mm noise, the ideal interpolation error is ~0.01 mm;
    the white-noise-driven oscillator adds its own (fitted) process spread across a gap,
    which for the fitted q is of order 0.1 mm. 0.5 mm (2.5 % of the amplitude) leaves a
    factor of a few for the frequency found by Lomb-Scargle and refined by ML.
    """
    rng = np.random.default_rng(5)
    n = 1200
    t = np.arange(n) / FPS
    truth = 20 * np.sin(2 * np.pi * 5.5 * t + 0.3)
    y = truth + 0.05 * rng.standard_normal(n)
    mask = _gap_runs(n, [3, 8], 30, 20)
    y[mask] = np.nan
    osc = S.smooth_track(t, y, model="oscillators")
    cv = S.smooth_track(t, y, model="paper_cv")
    rmse_osc = np.sqrt(np.mean((osc.mean_mm[mask] - truth[mask]) ** 2))
    rmse_cv = np.sqrt(np.mean((cv.mean_mm[mask] - truth[mask]) ** 2))
    assert osc.params["f_hz"][0] == pytest.approx(5.5, rel=2e-3)
    assert rmse_osc < 0.5
    assert rmse_osc < 0.2 * rmse_cv
    assert np.all(np.isfinite(osc.mean_mm)) and np.all(osc.std_mm > 0)
    assert osc.observed.sum() == n - mask.sum()


def test_find_modal_frequencies_on_gappy_series():
    rng = np.random.default_rng(6)
    t = np.arange(900) / FPS
    y = 10 * np.sin(2 * np.pi * 5.3 * t) + 2 * np.sin(2 * np.pi * 15.1 * t) + 0.1 * rng.standard_normal(t.size)
    y[rng.random(t.size) < 0.3] = np.nan
    f = S.find_modal_frequencies(t, y, n_modes=2)
    np.testing.assert_allclose(f, [5.3, 15.1], rtol=3e-3)


# --------------------------------------------------------------------------- estimation


def test_ml_recovers_oscillator_q_and_r():
    t = np.arange(4000) / FPS
    true = S.oscillator_bank([5.5], 0.02, 2e4, r_mm2=0.04)
    d, y = _sim_model(true, t, seed=7)
    y[np.random.default_rng(8).random(t.size) < 0.1] = np.nan
    start = S.oscillator_bank([5.5], 0.02, 1.0, r_mm2=1.0)
    fit, ll = S.fit_ml(start, t, y)
    assert fit.params["q_mm2_s3"][0] == pytest.approx(2e4, rel=0.1)
    assert fit.params["r_mm2"][0] == pytest.approx(0.04, rel=0.1)
    assert ll >= S.log_likelihood(true, t, y) - 1e-6


def test_ml_recovers_wna_q_and_two_view_r():
    t = np.arange(3000) / FPS
    true = S.white_noise_acceleration(2e4, r_mm2=[0.01, 0.09])
    d, y = _sim_model(true, t, seed=9)
    y[np.random.default_rng(10).random(y.shape) < 0.2] = np.nan
    fit, ll = S.fit_ml(S.white_noise_acceleration(1.0, r_mm2=[1.0, 1.0]), t, y)
    assert fit.params["q_mm2_s3"][0] == pytest.approx(2e4, rel=0.1)
    np.testing.assert_allclose(fit.params["r_mm2"], [0.01, 0.09], rtol=0.1)


@pytest.mark.slow
def test_em_for_r_is_monotone_and_reaches_the_ml_fixed_point():
    t = np.arange(1500) / FPS
    true = S.oscillator_bank([5.5], 0.02, 2e4, r_mm2=[0.02, 0.08])
    d, y = _sim_model(true, t, seed=11)
    y[np.random.default_rng(12).random(y.shape) < 0.2] = np.nan
    start = true.with_params(r_mm2=[1.0, 0.001])
    _, _, r, hist = S.em_view_noise([start], [t], [y], np.array([[1.0, 0.001]]), 60, np.full((1, 2), 1e-8))
    assert np.all(np.diff(hist[0]) >= -1e-8)
    ml, _ = S.fit_ml(start, t, y, free=("r_mm2",), init=False)
    np.testing.assert_allclose(r[0], ml.params["r_mm2"], rtol=0.01)


def test_coverage_on_masked_samples_from_the_model():
    t = np.arange(3000) / FPS
    true = S.oscillator_bank([5.5], 0.03, 2e4, r_mm2=0.0025)
    d, y = _sim_model(true, t, seed=13)
    mask = _gap_runs(t.size, [3, 8, 5], 20, 12)
    y[mask] = np.nan
    r = S.smooth_track(t, y, model="oscillators", modal_frequencies_hz=[5.5], damping_ratios=0.03,
                       fit_modal=False)
    inside = np.abs(r.mean_mm[mask] - d[mask]) <= 2 * r.std_mm[mask]
    assert 0.90 <= inside.mean() <= 0.98


def test_process_noise_weight_is_a_factor_on_q_and_spares_the_offset():
    t = np.arange(400) / FPS
    m = S.oscillator_bank([5.5], 0.03, 2e3, r_mm2=0.01, offset_q_mm2_s=0.5)
    d, y = _sim_model(m.with_params(q_offset_mm2_s=[1e-9]), t, seed=21)
    y[100:115] = np.nan
    w = np.full((1, t.size), 3.0)
    a = S._run_batch("oscillators", True, S._batch_params(m, 1), t, y[None], q_weight=w)
    b = S.filter_smooth(m.with_params(q_mm2_s3=[6e3]), t, y)
    np.testing.assert_allclose(a.m_smooth, b.m_smooth, rtol=1e-10, atol=1e-12)
    # atol at the covariance's scale (entries up to ~1e2): a cross term of ~0 differs by round-off
    # between the two paths (1.1e-14 on one machine, within 1e-14 on another)
    np.testing.assert_allclose(a.P_smooth, b.P_smooth, rtol=1e-10, atol=1e-13 * np.abs(b.P_smooth).max())
    assert a.loglik[0] == pytest.approx(b.loglik[0], rel=1e-12)


@pytest.mark.slow
def test_process_noise_profile_recovers_a_change_of_forcing_level():
    # quiet, then driven 25x harder (a test's ramp-up): EM recovers both levels, and the band on
    # gaps covers 90-98 % where one stationary q is too wide in the quiet part and too narrow in
    # the driven part
    t = np.arange(4000) / FPS
    w_true = np.where(np.arange(t.size) < 2000, 1.0, 25.0)
    true = S.oscillator_bank([5.5], 0.03, 2e3, r_mm2=0.0025)
    d, y = _sim_model(true, t, seed=23, q_weight=w_true)
    mask = _gap_runs(t.size, [3, 8, 5], 20, 12)
    y[mask] = np.nan
    kw = dict(model="oscillators", modal_frequencies_hz=[5.5], damping_ratios=0.03, fit_modal=False)
    tv = S.smooth_track(t, y, q_window_steps=22, **kw)
    st = S.smooth_track(t, y, **kw)
    q = tv.model.params["q_mm2_s3"][0] * tv.q_weight
    quiet, driven = np.arange(t.size) < 1900, np.arange(t.size) >= 2100
    assert np.median(q[quiet]) == pytest.approx(2e3, rel=0.3)
    assert np.median(q[driven]) == pytest.approx(5e4, rel=0.3)
    assert tv.loglik > st.loglik + 100

    def cover(r, part):
        m = mask & part
        return np.mean(np.abs(r.mean_mm[m] - d[m]) <= 2 * r.std_mm[m])

    assert 0.90 <= cover(tv, quiet) <= 0.98 and 0.90 <= cover(tv, driven) <= 0.98
    assert cover(st, quiet) > 0.99 and cover(st, driven) < cover(tv, driven) - 0.05


# --------------------------------------------------------------------------- selection and experiment


def test_virtual_gaps_on_chirp_resonance():
    """The paper's virtual experiment (the smooth step's fill, fill_check.fill_virtual_gaps) on a
    resonant chirp response with the paper's severe fraction masked: the oscillator fills the peaks
    10x better than the paper's constant-velocity model and than linear interpolation, and its
    causal filter (KF) is the better too."""
    from shakecam.fill import MIN_R_MM2
    from shakecam.fill_check import PAPER_MASK_FRACTIONS, fill_virtual_gaps, peak_mask
    from shakecam.params import SmoothParams

    t, d = _chirp_oscillator()
    mask, _ = peak_mask(t, d, (10.0, 13.0), PAPER_MASK_FRACTIONS["severe"])  # the 3 s before the response peaks
    y = d + 0.05 * np.random.default_rng(0).standard_normal(t.size)

    def rmse(est):
        return float(np.sqrt(np.mean((est[mask] - d[mask]) ** 2)))

    fits = {kind: fill_virtual_gaps(t, y, mask, SmoothParams(model=kind), MIN_R_MM2)[0]
            for kind in ("paper_cv", "oscillators")}
    osc, cv = fits["oscillators"], fits["paper_cv"]
    assert osc.model_name.startswith("oscillators[") and cv.model_name == "paper_cv"
    linear = np.interp(t, t[~mask], y[~mask])
    assert rmse(osc.mean_mm) < 0.1 * rmse(cv.mean_mm)
    assert rmse(osc.mean_mm) < 0.1 * rmse(linear)
    assert rmse(osc.mean_mm) < 0.5
    assert rmse(osc.filtered_mean_mm) < rmse(cv.filtered_mean_mm)


def test_input_validation():
    t = np.arange(20) / FPS
    with pytest.raises(ValueError, match="strictly increasing"):
        S.filter_smooth(S.paper_constant_velocity(), t[::-1], np.zeros(20))
    with pytest.raises(ValueError, match="8 observed"):
        S.smooth_track(t, np.full(20, np.nan), model="wna")
    with pytest.raises(ValueError, match="model"):
        S.smooth_track(t, np.zeros(20), model="kalman")


def test_library_does_not_import_prefect_or_dvc():
    src = open(S.__file__).read()
    assert "prefect" not in src.lower()
    assert "dvc" not in src.lower()
