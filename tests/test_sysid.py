"""Modal identification (shakecam.sysid) on an analytic 3-storey shear frame.

The frame, its exact responses and its modal truth are built here (small M/K/C
assembly, matrix exponentials), independent of shakecam.simulate, so that the
identification is checked against numbers computed by hand.
"""

from __future__ import annotations

import importlib.util
import json
import warnings

import numpy as np
import pytest
from scipy import linalg

from shakecam import sysid

FS_HZ = 60.0
ZETA = 0.02
NOISE_MM = 0.05
LEVELS = [1, 2, 3]


# ----------------------------------------------------------------------------
# The analytic structure
# ----------------------------------------------------------------------------


def shear_frame(mass_kg=(100.0, 100.0, 100.0), f1_hz=5.5, zeta=ZETA):
    """3-DOF shear frame with equal storey stiffness tuned to f1_hz, modal damping.

    Returns
    -------
    m, k, c : (3, 3) arrays in kg, N/m, N s/m
    f_hz : (3,) natural frequencies
    phi : (3, 3) mode shapes, one per row, largest |entry| = +1
    """
    m = np.diag(mass_kg)
    k_unit = np.array([[2.0, -1.0, 0.0], [-1.0, 2.0, -1.0], [0.0, -1.0, 1.0]])
    w2, _ = linalg.eigh(k_unit, m)
    k = k_unit * (2 * np.pi * f1_hz) ** 2 / w2[0]
    w2, v = linalg.eigh(k, m)  # mass-normalised: v.T m v = I
    w = np.sqrt(w2)
    c = m @ v @ np.diag(2 * zeta * w) @ v.T @ m  # exactly zeta in every mode
    return m, k, c, w / (2 * np.pi), sysid.normalise_shapes(v.T)


def state_matrices(m, k, c):
    """Continuous state-space x = [u, v]: dx/dt = A x + B a_g (base acceleration)."""
    n = m.shape[0]
    minv = np.linalg.inv(m)
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-minv @ k, -minv @ c]])
    b = np.concatenate([np.zeros(n), -np.ones(n)])[:, None]
    return a, b


def white_noise_discretisation(a, b, q, dt_s):
    """Exact discrete (Ad, Qd) for white-noise input of spectral intensity q (Van Loan)."""
    n = a.shape[0]
    big = np.block([[-a, b @ b.T * q], [np.zeros((n, n)), a.T]]) * dt_s
    e = linalg.expm(big)
    ad = e[n:, n:].T
    return ad, ad @ e[:n, n:]


def free_vibration(duration_s=5.0, seed=1, top_rms_mm=10.0, tap_level1_m_s=0.3):
    """Free decay after broadband shaking stops and a hammer tap on level 1.

    The initial state is one draw from the stationary covariance of the
    white-noise base-excited frame (Lyapunov equation), scaled to a top-floor
    RMS of ``top_rms_mm``, plus a tap giving level 1 a velocity of
    ``tap_level1_m_s``. Broadband shaking alone leaves the third mode at
    ~0.07 mm, at the noise level: no method can find it; the tap (a 30 N s
    impulse on a 100 kg floor) brings it to ~0.9 mm while mode 1 stays ~9 mm.
    Exact propagation by expm(A dt); 0.05 mm Gaussian measurement noise.
    """
    m, k, c, f_hz, phi = shear_frame()
    a, b = state_matrices(m, k, c)
    p = linalg.solve_continuous_lyapunov(a, -b @ b.T)
    rng = np.random.default_rng(seed)
    x0 = np.linalg.cholesky(p + 1e-18 * np.eye(6)) @ rng.standard_normal(6)
    x0 *= top_rms_mm * 1e-3 / np.sqrt(p[2, 2])
    x0[3] += tap_level1_m_s
    ad = linalg.expm(a * (1 / FS_HZ))
    n = int(round(duration_s * FS_HZ))
    x = np.empty((n, 6))
    x[0] = x0
    for i in range(1, n):
        x[i] = ad @ x[i - 1]
    y_mm = x[:, :3] * 1e3 + NOISE_MM * rng.standard_normal((n, 3))
    t_s = np.arange(n) / FS_HZ
    return t_s, y_mm, f_hz, phi


def ambient(duration_s=60.0, seed=2, top_rms_mm=5.0):
    """Stationary response to white-noise base acceleration (exact discretisation)."""
    m, k, c, f_hz, phi = shear_frame()
    a, b = state_matrices(m, k, c)
    dt = 1 / FS_HZ
    ad, qd = white_noise_discretisation(a, b, 1.0, dt)
    p = linalg.solve_continuous_lyapunov(a, -b @ b.T)
    rng = np.random.default_rng(seed)
    lq = np.linalg.cholesky(qd + 1e-18 * np.eye(6))
    n = int(round(duration_s * FS_HZ))
    x = np.empty((n, 6))
    x[0] = np.linalg.cholesky(p + 1e-18 * np.eye(6)) @ rng.standard_normal(6)
    w = rng.standard_normal((n, 6)) @ lq.T
    for i in range(1, n):
        x[i] = ad @ x[i - 1] + w[i]
    scale = top_rms_mm * 1e-3 / np.sqrt(p[2, 2])
    y_mm = x[:, :3] * scale * 1e3 + NOISE_MM * rng.standard_normal((n, 3))
    return np.arange(n) / FS_HZ, y_mm, f_hz, phi


def truth_dict(f_hz, phi):
    return {"frequencies_hz": list(f_hz), "damping_ratios": [ZETA] * 3, "mode_shapes": phi.tolist(), "levels": LEVELS}


@pytest.fixture(scope="module")
def free_case():
    t, y, f, phi = free_vibration()
    res = sysid.identify(t, y, LEVELS, n_modes=3)
    return t, y, f, phi, res


@pytest.fixture(scope="module")
def ambient_case():
    t, y, f, phi = ambient()
    res = sysid.identify(t, y, LEVELS, methods=("fdd", "ssi"), n_modes=3)
    return t, y, f, phi, res


# ----------------------------------------------------------------------------
# The structure itself (so the truth is what we think it is)
# ----------------------------------------------------------------------------


def test_analytic_frame_has_the_intended_modes():
    _, _, _, f_hz, phi = shear_frame()
    np.testing.assert_allclose(f_hz, [5.5, 15.41, 22.27], rtol=2e-3)
    assert np.all(phi[0] > 0)  # first mode: all levels in phase
    np.testing.assert_allclose(np.max(np.abs(phi), axis=1), 1.0)


# ----------------------------------------------------------------------------
# Free vibration, 5 s, 0.05 mm noise: the paper's Table 1 claim
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["fdd", "ssi"])
def test_free_vibration_fdd_and_ssi_frequencies_within_1pct_and_mac_095(free_case, method):
    _, _, f, phi, res = free_case
    cmp = sysid.compare_with_truth(res, truth_dict(f, phi))[method]
    assert all(abs(e) < 1.0 for e in cmp["frequency_error_pct"]), cmp
    assert all(m >= 0.95 for m in cmp["mac"]), cmp


def test_free_vibration_fdd_beats_its_own_grid(free_case):
    """The resolution trap: the plain bin pick is off by up to half a 0.2 Hz bin."""
    _, _, f, _, res = free_case
    r = res["fdd"]
    assert r.extra["nperseg"] == 300  # one 5 s segment: 0.2 Hz native bins
    err_refined = np.abs(r.frequencies_hz - f) / f
    err_grid = np.abs(r.extra["frequencies_bin_hz"] - f) / f
    assert np.max(err_refined) < 0.01
    assert np.max(err_grid) > np.max(err_refined)


def test_free_vibration_with_a_dominant_first_mode_fdd_still_finds_weak_modes():
    """Mode 1 at ~50x mode 3 (a frame stopped at resonance, then tapped).

    On the one-segment spectrum mode 1's 1/f tail hides mode 3: its rank-one
    singular vector gives mode 3 a MAC near 0. FDD reads peaks and shapes off a
    Hann Welch CSD of short segments, frequencies off the fine spectrum.
    """
    t, y, f, phi = free_vibration(top_rms_mm=50.0, tap_level1_m_s=0.3)
    r = sysid.fdd(y, FS_HZ, n_modes=3)
    cmp = sysid.compare_with_truth({"fdd": r}, truth_dict(f, phi))["fdd"]
    assert np.max(np.abs(cmp["frequency_error_pct"])) < 1.0, cmp
    assert min(cmp["mac"]) >= 0.95, cmp
    single = sysid.ModalResult("fdd", r.frequencies_hz, r.damping_ratios,
                               r.extra["mode_shapes_single_segment"], LEVELS)
    assert sysid.compare_with_truth({"s": single}, truth_dict(f, phi))["s"]["mac"][2] < 0.5


def test_free_vibration_sobi_reported_within_a_few_pct(free_case):
    _, _, f, phi, res = free_case
    r = res["sobi"]
    assert r.n_modes == 3
    cmp = sysid.compare_with_truth(res, truth_dict(f, phi))["sobi"]
    assert all(abs(e) < 3.0 for e in cmp["frequency_error_pct"]), cmp
    assert cmp["mac"][0] >= 0.95, cmp


def test_free_vibration_damping_is_reported(free_case):
    _, _, _, _, res = free_case
    z = res["ssi"].damping_ratios
    assert np.all((z > 0.01) & (z < 0.03)), z
    assert np.isfinite(res["fdd"].damping_ratios[0])


def test_modal_json_entries_follow_the_contract(free_case):
    _, _, _, _, res = free_case
    for name, r in res.items():
        d = r.to_json_dict()
        assert set(d) == {"frequencies_hz", "damping_ratios", "mode_shapes", "levels", "identified", "reason",
                          "frequency_std_hz"}
        assert d["levels"] == LEVELS
        # the tapped free vibration shows all three modes: identified, no reason, a finite std
        assert d["identified"] == [True, True, True] and d["reason"] == [None, None, None]
        assert all(0 < s < 0.01 * f for s, f in zip(d["frequency_std_hz"], d["frequencies_hz"]))
        assert len(d["mode_shapes"]) == len(d["frequencies_hz"]) == 3
        for row in d["mode_shapes"]:
            assert max(abs(v) for v in row) == pytest.approx(1.0)
            assert max(row, key=abs) == pytest.approx(1.0)
        json.dumps(r.to_json_dict(include_extra=True))


def test_stabilisation_diagram_is_returned_for_plotting(free_case):
    _, _, f, _, res = free_case
    diag = res["ssi"].extra["stabilisation"]
    assert diag.orders.shape == diag.frequencies_hz.shape == diag.stable.shape
    assert diag.stable.sum() >= 3 * 5
    for c in range(3):
        members = diag.frequencies_hz[diag.cluster == c]
        assert members.size >= 5
        assert np.all(np.abs(members - f[c]) / f[c] < 0.02)


def test_modal_assurance_table_has_table1_layout(free_case):
    _, _, f, phi, res = free_case
    table = sysid.modal_assurance_table(res, truth_dict(f, phi))
    assert list(table.index) == [1, 2, 3]
    assert ("ssi", "frequency_hz") in table.columns and ("fdd", "mac") in table.columns
    assert table[("reference", "mac")].tolist() == pytest.approx([1.0, 1.0, 1.0])
    between = sysid.modal_assurance_table(res, "ssi")
    assert np.all(between[("fdd", "mac")] > 0.95)


# ----------------------------------------------------------------------------
# Ambient vibration, 60 s
# ----------------------------------------------------------------------------


def test_ambient_ssi_damping_within_30pct_of_2pct(ambient_case):
    _, _, f, phi, res = ambient_case
    r = res["ssi"]
    cmp = sysid.compare_with_truth(res, truth_dict(f, phi))["ssi"]
    assert all(abs(e) < 1.0 for e in cmp["frequency_error_pct"]), cmp
    assert all(abs(e) < 30.0 for e in cmp["damping_error_pct"]), cmp
    assert np.all(np.abs(r.damping_ratios - ZETA) < 0.3 * ZETA), r.damping_ratios


def test_ambient_fdd_frequencies_and_shapes(ambient_case):
    """60 s of ambient response: Welch averaging, errors are random (~0.7 % rms over seeds)."""
    _, _, f, phi, res = ambient_case
    cmp = sysid.compare_with_truth(res, truth_dict(f, phi))["fdd"]
    assert res["fdd"].extra["nperseg"] < len(ambient_case[0])  # averaged Welch segments
    assert all(abs(e) < 1.5 for e in cmp["frequency_error_pct"]), cmp
    assert all(m >= 0.95 for m in cmp["mac"]), cmp


# ----------------------------------------------------------------------------
# MAC and input checks
# ----------------------------------------------------------------------------


def test_mac_identical_is_one_orthogonal_is_zero_scale_free():
    a = np.array([1.0, 2.0, 3.0])
    assert sysid.mac(a, a)[0, 0] == pytest.approx(1.0)
    assert sysid.mac(a, -2.5 * a)[0, 0] == pytest.approx(1.0)
    assert sysid.mac(a, np.array([1.0, 1.0, -1.0]))[0, 0] == pytest.approx(0.0, abs=1e-15)
    assert sysid.mac(a * (1 + 1j), a)[0, 0] == pytest.approx(1.0)
    _, _, _, _, phi = shear_frame()
    # equal masses: mass-orthogonal shapes are orthogonal, so MAC matrix = I
    np.testing.assert_allclose(sysid.mac(phi, phi), np.eye(3), atol=1e-12)
    assert sysid.mac(phi[:2], phi).shape == (2, 3)


def test_nan_input_raises_and_says_how_many():
    t, y, _, _ = free_vibration(duration_s=2.0)
    y[10:13, 2] = np.nan
    with pytest.raises(ValueError, match=r"3 NaN"):
        sysid.identify(t, y, LEVELS)
    for func in (sysid.fdd, sysid.sobi, sysid.ssi_cov):
        with pytest.raises(ValueError, match="NaN"):
            func(y, FS_HZ)


def test_non_uniform_time_grid_raises():
    t, y, _, _ = free_vibration(duration_s=2.0)
    t = t.copy()
    t[50:] += 0.004
    with pytest.raises(ValueError, match="uniform"):
        sysid.identify(t, y, LEVELS)


def test_time_window_selects_the_segment():
    t, y, f, _ = free_vibration(duration_s=5.0)
    res = sysid.identify(t, y, LEVELS, methods=("ssi",), time_window_s=(1.0, 5.0))
    assert res["ssi"].extra["t_range_s"][0] >= 1.0
    assert abs(res["ssi"].frequencies_hz[0] - f[0]) / f[0] < 0.01


# ----------------------------------------------------------------------------
# Cross-check with pyOMA2 (test-only peer library)
# ----------------------------------------------------------------------------

HAVE_PYOMA2 = importlib.util.find_spec("pyoma2") is not None


@pytest.mark.skipif(not HAVE_PYOMA2, reason="pyOMA2 not installed (pip install 'pyoma-2==1.4.3')")
def test_fdd_and_ssi_agree_with_pyoma2_within_half_pct(free_case, ambient_case):
    """Same data through pyOMA2 1.4.3 (FDD with Welch 'per', SSI-cov, br=20, orders to 40).

    pyOMA2's mpe wants the peaks chosen by a person; we give it the true
    frequencies as that person's picks. Its FDD reads the frequency off the
    Welch grid (fs / nxseg) with a Hann window: on the 5 s free vibration that is
    0.2 Hz and pyOMA2 is itself 1-2 % off the truth, so there our FDD must be the
    closer of the two; on the ambient record with nxseg=2048 (0.029 Hz grid) the
    two FDDs agree within 0.5 %. SSI agrees within 0.5 % on both records.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from pyoma2.algorithms import FDD, SSI
        from pyoma2.setup import SingleSetup

    def run_pyoma(y_mm, nxseg, sel_freq):
        setup = SingleSetup(y_mm, fs=FS_HZ)
        fdd_alg = FDD(name="FDD", nxseg=nxseg, method_SD="per")
        ssi_alg = SSI(name="SSI", br=20, ordmax=40, method="cov")
        setup.add_algorithms(fdd_alg, ssi_alg)
        setup.run_all()
        setup.mpe("FDD", sel_freq=list(sel_freq), DF=0.3)
        setup.mpe("SSI", sel_freq=list(sel_freq), order_in="find_min", rtol=0.05)
        return np.asarray(fdd_alg.result.Fn), np.asarray(ssi_alg.result.Fn)

    # free vibration, 5 s: one 300-sample segment in both
    _, y, f, _, res = free_case
    p_fdd, p_ssi = run_pyoma(y, 300, f)
    np.testing.assert_allclose(res["ssi"].frequencies_hz, p_ssi, rtol=5e-3)
    # pyOMA2's grid pick is 1-2 % off here (5.4 / 15.6 / 22.0 Hz: the resolution trap);
    # ours is the same peak refined, so it must be the closer one to the truth
    assert np.max(np.abs(res["fdd"].frequencies_hz - f) / f) < np.max(np.abs(p_fdd - f) / f)

    # ambient, 60 s: same Welch segment (2048 samples, Hann, 50 %) in both
    _, y, f, _, res = ambient_case
    p_fdd, p_ssi = run_pyoma(y, 2048, f)
    ours_fdd = sysid.fdd(y, FS_HZ, n_modes=3, segment_s=2048 / FS_HZ)
    np.testing.assert_allclose(ours_fdd.frequencies_hz, p_fdd, rtol=5e-3)
    np.testing.assert_allclose(res["ssi"].frequencies_hz, p_ssi, rtol=5e-3)


def test_identify_gives_the_same_bits_whatever_the_callers_blas_threads():
    # A Dask worker runs with one BLAS thread, a local run with one per core: OpenBLAS splits
    # SSI's products differently, and the modes' last bits moved (modal.json differed between
    # the two on numpy 2.4.6). identify pins one thread itself.
    from threadpoolctl import threadpool_limits

    rng = np.random.default_rng(3)
    t = np.arange(1800) / FS_HZ
    free = np.column_stack([np.sin(2 * np.pi * f * t) * np.exp(-0.02 * 2 * np.pi * f * t) for f in (5.5, 15.4, 22.3)])
    y = free @ rng.normal(size=(3, 3)) + 0.01 * rng.normal(size=(t.size, 3))
    runs = []
    for n_threads in (1, 2):
        with threadpool_limits(limits=n_threads, user_api="blas"):
            runs.append(sysid.identify(t, y, [1, 2, 3], n_modes=3))
    for m in sysid.METHODS:
        a, b = runs[0][m], runs[1][m]
        assert a.frequencies_hz.tobytes() == b.frequencies_hz.tobytes(), m
        assert a.damping_ratios.tobytes() == b.damping_ratios.tobytes(), m
        assert a.mode_shapes.tobytes() == b.mode_shapes.tobytes(), m


# ----------------------------------------------------------------------------
# Identified or not (sysid.assess_modes): the paper's chirp with and without a hammer tap
# ----------------------------------------------------------------------------

CHIRP_FREE_S = (17.05, 22.0)  # the free vibration after the demo chirp (excitation 2-17 s)
CHIRP_NOISE_MM = 0.02  # about the fused record's error on the demo (docs/smoothing.md)


@pytest.fixture(scope="module")
def chirp_records():
    """The demo's paper chirp through mode 1 of the aluminium frame: exact relative responses at
    60 Hz without and with a hammer tap on level 1 at 17.25 s (0.6 m/s), and the frame's truth.

    Without the tap modes 2 and 3 carry ~2e-4 and ~6e-6 mm in the free vibration, far below the
    noise; with it they ring at tenths of a millimetre.
    """
    from shakecam.simulate import structure as st

    frame = st.aluminium_three_story(f1_hz=5.5, damping_ratio=0.02)
    base = st.demo_excitation(f1_hz=5.5, start_s=2.0, duration_s=15.0, tail_s=5.0, resonance_at_s=13.5,
                              fs_hz=600.0)
    motion = st.simulate_response(frame, base)
    tapped = st.add_impacts(frame, motion, [(17.25, 1, 600.0)])
    out = {}
    for name, mo in (("chirp", motion), ("tap", tapped)):
        rel = mo.levels_mm[:, 1:] - mo.levels_mm[:, :1]
        out[name] = (mo.t_s[::10], rel[::10])  # 600 Hz -> 60 Hz
    return out, np.asarray(frame.modes().frequencies_hz, float)


def _identify_chirp(t, y_true, seed):
    rng = np.random.default_rng(seed)
    y = y_true + CHIRP_NOISE_MM * rng.standard_normal(y_true.shape)
    f_range = (2.0 / (CHIRP_FREE_S[1] - CHIRP_FREE_S[0]), 0.95 * 30.0)  # as the sysid step sets it
    return sysid.identify(t, y, LEVELS, n_modes=3, f_range_hz=f_range, time_window_s=CHIRP_FREE_S)


def test_chirp_without_tap_modes_2_and_3_are_not_identified(chirp_records):
    """Mode 1 exact and identified; whatever a method picks for modes 2-3 is flagged, with a reason."""
    (recs, f_true) = chirp_records
    t, y = recs["chirp"]
    for seed in range(3):
        for name, r in _identify_chirp(t, y, seed).items():
            near1 = np.abs(r.frequencies_hz - f_true[0]) < 0.01 * f_true[0]
            assert near1.sum() == 1 and r.identified[near1].all(), (seed, name, r.frequencies_hz, r.reasons)
            assert abs(r.frequencies_hz[near1][0] - f_true[0]) < 1e-3 * f_true[0]
            others = ~near1
            assert not r.identified[others].any(), (seed, name, r.frequencies_hz, r.reasons)
            assert all(why for why in np.asarray(r.reasons, object)[others])
            d = r.to_json_dict()
            assert d["identified"].count(True) == 1 and d["reason"].count(None) == 1


def test_chirp_with_tap_all_three_identified_and_std_consistent(chirp_records):
    """All three modes identified by every method; SSI within 0.5 %; errors within 3 std (most)."""
    (recs, f_true) = chirp_records
    t, y = recs["tap"]
    z = []
    for seed in range(4):
        res = _identify_chirp(t, y, seed)
        for name, r in res.items():
            assert r.identified.all(), (seed, name, r.frequencies_hz, r.reasons)
            err = r.frequencies_hz - f_true
            assert np.all(np.abs(err) < (0.005 if name == "ssi" else 0.01) * f_true), (seed, name, err / f_true)
            assert np.all((r.frequency_std_hz > 0) & (r.frequency_std_hz < 0.01 * f_true))
            z.extend((err / r.frequency_std_hz).tolist())
        cmp = sysid.compare_with_truth(res, {"frequencies_hz": f_true, "mode_shapes": np.eye(3), "levels": LEVELS})
        assert all(c["identified"] == [True, True, True] and not c["not_identified"] for c in cmp.values())
    z = np.abs(np.asarray(z))
    # frequency_std_hz is a std, not a bound: most errors within 3 of it, none wildly outside
    assert np.mean(z < 3.0) >= 0.9 and z.max() < 6.0, np.round(z, 1)
    # and not inflated: most errors are not far inside it either
    assert np.median(z) > 0.1, np.round(z, 1)


def test_pure_noise_identifies_nothing():
    """White and coloured noise without any mode: the false-alarm control holds (0 of 45 modes)."""
    from scipy.signal import lfilter

    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        y = NOISE_MM * rng.standard_normal((300, 3))
        if seed % 2:
            y = lfilter([0.3], [1.0, -0.7], y, axis=0)  # low-passed, like a smoother's output
        res = sysid.identify(np.arange(300) / FS_HZ, y, LEVELS, n_modes=3)
        for name, r in res.items():
            assert not r.identified.any(), (seed, name, r.frequencies_hz, r.extra["assessment"]["modes"])


def test_compare_with_truth_skips_modes_not_identified(free_case):
    _, _, f, phi, res = free_case
    r = res["ssi"]
    flagged = sysid.ModalResult("ssi", r.frequencies_hz, r.damping_ratios, r.mode_shapes, r.levels,
                                identified=np.array([True, False, True]),
                                reasons=[None, "below the noise floor", None], frequency_std_hz=r.frequency_std_hz)
    cmp = sysid.compare_with_truth({"ssi": flagged}, truth_dict(f, phi))["ssi"]
    assert cmp["identified"] == [True, False, True]
    assert cmp["frequency_error_pct"][1] is None and cmp["mac"][1] is None
    assert cmp["not_identified"] == [{"mode": 2, "frequency_hz": float(r.frequencies_hz[1]),
                                      "reason": "below the noise floor"}]
    table = sysid.modal_assurance_table({"ssi": flagged}, truth_dict(f, phi))
    assert np.isnan(table[("ssi", "frequency_hz")].iloc[1]) and np.isfinite(table[("ssi", "frequency_hz")].iloc[2])


def test_a_noise_floor_from_the_record_raises_the_floor():
    """noise_std_mm (the smoother's std / the rest window) bounds the floor from below: a weak mode
    stands above its own spectrum's floor but not above a declared measurement noise 10x larger."""
    t, y, f, phi = free_vibration()
    quiet = sysid.identify(t, y, LEVELS, methods=("ssi",), n_modes=3)["ssi"]
    loud = sysid.identify(t, y, LEVELS, methods=("ssi",), n_modes=3, noise_std_mm=10 * NOISE_MM)["ssi"]
    assert quiet.identified.all()
    assert loud.identified[0] and not loud.identified[2]
    assert "below the noise floor" in loud.reasons[2]


def test_ssi_cluster_shape_does_not_depend_on_last_bits():
    """An even cluster's two middle poles are equally close to its median frequency by construction;
    its shape must not flip between them when a frequency moves by one ulp (it once moved a lab
    run's mode shape entry by 1e-3 between processes)."""
    f = np.array([1.0, 1.25, 1.75, 2.0])  # median 1.5: the middle two exactly 0.25 Hz away each
    shapes = np.array([[0.5, 1.0], [0.6, 1.0], [0.7, 1.0], [0.8, 1.0]])
    picked = set()
    for k in (1, 2):
        for direction in (-np.inf, np.inf):
            fk = f.copy()
            fk[k] = np.nextafter(fk[k], direction)
            diag = sysid.StabilisationDiagram(
                orders=np.arange(2, 10, 2), frequencies_hz=fk, damping_ratios=np.full(4, 0.02),
                mode_shapes=shapes, stable=np.ones(4, bool), stable_frequency=np.ones(4, bool),
                cluster=np.full(4, -1))
            freqs, _, chosen, sizes = sysid._select_stable_poles(diag, 1, 0.5)
            assert sizes == [4] and freqs[0] == pytest.approx(1.5)
            picked.add(tuple(chosen[0]))
    assert picked == {(0.6, 1.0)}  # the lower middle member, whatever the last bits
