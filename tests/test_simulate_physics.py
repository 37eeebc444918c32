"""Simulator physics core: structure, base motions, exact response, lab sound, recording.

Every number is checked against analytic truth (closed-form eigenvalues,
frequency response, analytic signals), not against the code's own output.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal

from shakecam.simulate.audio import SourceSound, acoustic_delay_s, lab_sound, record, sinc_interpolate
from shakecam.simulate.structure import (
    BaseMotion,
    Motion,
    ShearFrame,
    aluminium_three_story,
    band_limited_random,
    demo_excitation,
    foh_discretise,
    simulate_response,
    sine,
    state_space,
    uniform_frame,
    upchirp,
)

# --------------------------------------------------------------------------- structure


def test_two_dof_modes_match_closed_form():
    m1, m2, k1, k2 = 2.0, 1.3, 5000.0, 3000.0
    frame = ShearFrame([m1, m2], [k1, k2], damping_ratio=0.03)
    # det(K - w^2 M) = m1 m2 w^4 - (m1 k2 + m2 (k1 + k2)) w^2 + k1 k2 = 0
    b = m1 * k2 + m2 * (k1 + k2)
    disc = np.sqrt(b * b - 4 * m1 * m2 * k1 * k2)
    w2 = np.array([(b - disc), (b + disc)]) / (2 * m1 * m2)
    f_true = np.sqrt(w2) / (2 * np.pi)
    modal = frame.modes()
    np.testing.assert_allclose(modal.frequencies_hz, f_true, rtol=1e-12)
    for r in range(2):
        ratio = (k1 + k2 - w2[r] * m1) / k2  # phi2 / phi1 from the first row of (K - w^2 M) phi = 0
        shape = np.array([1.0, ratio])
        shape /= shape[np.argmax(np.abs(shape))]
        np.testing.assert_allclose(modal.mode_shapes[r], shape, atol=1e-12)
        assert np.max(np.abs(modal.mode_shapes[r])) == pytest.approx(1.0)
        assert modal.mode_shapes[r][np.argmax(np.abs(modal.mode_shapes[r]))] == 1.0


def test_matrices():
    frame = ShearFrame([1.0, 2.0, 3.0], [10.0, 20.0, 30.0])
    np.testing.assert_array_equal(frame.mass_matrix(), np.diag([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(
        frame.stiffness_matrix(), [[30.0, -20.0, 0.0], [-20.0, 50.0, -30.0], [0.0, -30.0, 30.0]]
    )
    C = frame.damping_matrix()
    np.testing.assert_allclose(C, C.T)


def test_uniform_frame_closed_form_frequencies():
    n, f1 = 3, 5.5
    frame = uniform_frame(n, 1.08, f1, 0.02)
    r = np.arange(1, n + 1)
    f_true = f1 * np.sin((2 * r - 1) * np.pi / (2 * (2 * n + 1))) / np.sin(np.pi / (2 * (2 * n + 1)))
    np.testing.assert_allclose(frame.modes().frequencies_hz, f_true, rtol=1e-12)


def test_aluminium_frame_is_paper_like():
    frame = aluminium_three_story()
    modal = frame.modes()
    assert frame.n_stories == 3
    assert 5.2 <= modal.frequencies_hz[0] <= 5.7
    # paper FE: 5.68 / 16.06 / 23.18 Hz -> ratios 2.83 and 4.08
    assert modal.frequencies_hz[1] / modal.frequencies_hz[0] == pytest.approx(16.06 / 5.68, rel=0.02)
    assert modal.frequencies_hz[2] / modal.frequencies_hz[0] == pytest.approx(23.18 / 5.68, rel=0.02)
    np.testing.assert_allclose(frame.masses_kg, 0.66 + 0.42)
    d = modal.to_json_dict()
    assert set(d) == {"frequencies_hz", "damping_ratios", "mode_shapes", "levels"}
    assert d["levels"] == [1, 2, 3]
    assert len(d["mode_shapes"]) == 3 and all(len(s) == 3 for s in d["mode_shapes"])
    json.dumps(d)  # plain floats
    # first mode: all floors in phase, roof largest
    # uniform shear frame: mode r has shape sin(j (2 r - 1) pi / (2 n + 1)) over levels j = 1..n
    j = np.arange(1, 4)
    for r in (1, 2, 3):
        shape = np.sin(j * (2 * r - 1) * np.pi / 7)
        shape /= shape[np.argmax(np.abs(shape))]
        np.testing.assert_allclose(d["mode_shapes"][r - 1], shape, atol=1e-12)


@pytest.mark.parametrize("zeta", [0.02, 0.05])
def test_rayleigh_damping_ratios(zeta):
    frame = ShearFrame([1.0, 0.8, 0.9, 0.7], [9000.0, 8000.0, 7000.0, 5000.0], damping_ratio=zeta)
    modal = frame.modes()
    np.testing.assert_allclose(modal.damping_ratios[:2], zeta, rtol=1e-12)
    # independent check: the damped eigenvalues of the state matrix, zeta = -Re(s) / |s|
    A, _ = state_space(frame)
    s = np.linalg.eigvals(A)
    s = s[np.imag(s) > 0]
    s = s[np.argsort(np.abs(s))]
    np.testing.assert_allclose(-s.real / np.abs(s), modal.damping_ratios, rtol=1e-9)
    np.testing.assert_allclose(np.abs(s) / (2 * np.pi), modal.frequencies_hz, rtol=1e-9)
    # stiffness-proportional part makes higher modes more damped
    assert np.all(modal.damping_ratios[2:] > zeta)


def test_single_story_mass_proportional_damping():
    frame = ShearFrame([2.0], [8000.0], damping_ratio=0.04)
    a, b = frame.rayleigh_coefficients()
    assert b == 0.0
    assert frame.modes().damping_ratios[0] == pytest.approx(0.04, rel=1e-12)
    assert frame.modes().frequencies_hz[0] == pytest.approx(np.sqrt(4000.0) / (2 * np.pi), rel=1e-12)


# --------------------------------------------------------------------------- base motions


def _fd_check(motion: BaseMotion, rtol: float):
    """Analytic velocity / acceleration against central differences of a fine grid."""
    for x, dx in ((motion.displacement_mm, motion.velocity_mm_s), (motion.velocity_mm_s, motion.acceleration_mm_s2)):
        fd = np.gradient(x, motion.t_s)
        assert np.max(np.abs(fd[1:-1] - dx[1:-1])) < rtol * np.max(np.abs(dx))


def test_upchirp_velocity_limit_and_exact_derivatives():
    b = upchirp(15.0, 0.5, 6.0, 10.0, max_velocity_mm_s=100.0, start_s=1.0, end_s=18.0, fs_hz=2000)
    v = np.abs(b.velocity_mm_s)
    assert v.max() <= 100.0 + 1e-9
    assert v.max() > 95.0  # the limit is actually reached, not just respected
    tau = b.t_s - 1.0
    lowf = (tau > 0.6) & (tau < 3.0)  # f < 1.4 Hz, below the corner 1.59 Hz
    assert np.abs(b.displacement_mm[lowf]).max() > 9.0
    # above the corner the displacement amplitude is ~ vmax / (2 pi f)
    late = (tau > 13.0) & (tau < 13.2)  # one period at f = 5.27..5.31 Hz
    f_late = 0.5 + 5.5 * 13.1 / 15.0
    assert np.abs(b.displacement_mm[late]).max() == pytest.approx(100.0 / (2 * np.pi * f_late), rel=0.01)
    # at rest before the start and during the tail, zero at both ends
    rest = (tau <= 0) | (tau >= 15.0)
    for x in (b.displacement_mm, b.velocity_mm_s, b.acceleration_mm_s2):
        assert np.all(x[rest] == 0.0)
    fine = upchirp(3.0, 0.5, 6.0, 10.0, max_velocity_mm_s=100.0, start_s=0.1, end_s=3.2, fs_hz=20000, taper_s=0.5)
    _fd_check(fine, 1e-5)


def test_constant_amplitude_chirp():
    b = upchirp(4.0, 1.0, 3.0, 10.0, fs_hz=1000, taper_s=0.5)
    mid = (b.t_s > 0.6) & (b.t_s < 3.4)
    assert np.abs(b.displacement_mm[mid]).max() == pytest.approx(10.0, rel=1e-3)
    # instantaneous frequency: zero crossings of sin(2 pi (f0 t + r t^2 / 2)) at f0 t + r t^2 / 2 = k / 2
    sgn = np.signbit(b.displacement_mm[mid])
    assert np.count_nonzero(sgn[1:] != sgn[:-1]) == pytest.approx(2 * ((1 * 3.4 + 0.25 * 3.4**2) - (1 * 0.6 + 0.25 * 0.6**2)), abs=1.01)


def test_sine_and_random_derivatives_and_rms():
    s = sine(2.0, 3.0, 5.0, start_s=0.2, end_s=2.5, fs_hz=20000, taper_s=0.3)
    _fd_check(s, 5e-5)  # O(h) at the taper joints, where the jerk (not the acceleration) jumps
    mid = (s.t_s > 0.6) & (s.t_s < 1.8)
    np.testing.assert_allclose(s.displacement_mm[mid], 5.0 * np.sin(2 * np.pi * 3.0 * (s.t_s[mid] - 0.2)), atol=1e-12)
    r = band_limited_random(4.0, 1.0, 8.0, 3.0, seed=7, fs_hz=10000, taper_s=0.0)
    assert np.sqrt(np.mean(r.displacement_mm**2)) == pytest.approx(3.0, rel=1e-3)
    spec = np.abs(np.fft.rfft(r.displacement_mm[:-1]))
    f = np.fft.rfftfreq(len(r.t_s) - 1, r.dt_s)
    assert np.sum(spec[(f < 0.9) | (f > 8.1)] ** 2) < 1e-6 * np.sum(spec**2)
    r2 = band_limited_random(2.0, 1.0, 8.0, 3.0, seed=7, fs_hz=20000, taper_s=0.5)
    _fd_check(r2, 1e-5)
    np.testing.assert_array_equal(r2.displacement_mm, band_limited_random(2.0, 1.0, 8.0, 3.0, seed=7, fs_hz=20000).displacement_mm)
    assert not np.array_equal(r2.displacement_mm, band_limited_random(2.0, 1.0, 8.0, 3.0, seed=8, fs_hz=20000).displacement_mm)
    lim = band_limited_random(2.0, 1.0, 8.0, 3.0, seed=7, max_velocity_mm_s=20.0)
    assert np.abs(lim.velocity_mm_s).max() == pytest.approx(20.0, rel=1e-12)


# --------------------------------------------------------------------------- response


def test_sine_steady_state_matches_frequency_response():
    frame = ShearFrame([1.0, 1.2, 0.9], [7000.0, 6000.0, 5000.0], damping_ratio=0.05)
    f_hz, amp_mm = 4.0, 2.0
    base = sine(12.0, f_hz, amp_mm, start_s=0.0, fs_hz=2000, taper_s=0.5)
    motion = simulate_response(frame, base)
    w = 2 * np.pi * f_hz
    M, K, C = frame.mass_matrix(), frame.stiffness_matrix(), frame.damping_matrix()
    # complex amplitude: base = amp e^{iwt} -> u = -(K - w^2 M + i w C)^-1 M 1 (-w^2 amp)
    u = np.linalg.solve(K - w**2 * M + 1j * w * C, M @ np.ones(3) * (w**2 * amp_mm))
    x_abs = np.concatenate([[amp_mm], amp_mm + u])  # complex amplitude of sin component
    win = (motion.t_s > 7.0) & (motion.t_s < 11.0)  # transients decayed (exp(-zeta w1 7 s) < 1e-4)
    tt = motion.t_s[win]
    X = np.column_stack([np.sin(w * tt), np.cos(w * tt)])
    for lv in range(4):
        (a, b), *_ = np.linalg.lstsq(X, motion.levels_mm[win, lv], rcond=None)
        # x = Im(z e^{iwt}) = Re(z) sin + Im(z) cos
        assert abs(complex(a, b)) == pytest.approx(abs(x_abs[lv]), rel=5e-3)
        assert abs(complex(a, b) - x_abs[lv]) < 1e-3 * abs(x_abs[lv])
    assert abs(x_abs[3]) > 2 * amp_mm  # a real amplification, not a trivial check


def test_exact_discretisation_agrees_with_lsim():
    frame = aluminium_three_story()
    base = band_limited_random(3.0, 0.5, 30.0, 2.0, seed=1, start_s=0.1, end_s=3.5, fs_hz=2000)
    motion = simulate_response(frame, base)
    A, B = state_space(frame)
    n = frame.n_stories
    Cout = np.hstack([np.eye(n), np.zeros((n, n))])
    _, y, _ = scipy.signal.lsim((A, B[:, None], Cout, np.zeros((n, 1))), base.acceleration_mm_s2, base.t_s, interp=True)
    rel = motion.levels_mm[:, 1:] - base.displacement_mm[:, None]
    assert np.max(np.abs(rel - y)) < 1e-8 * np.max(np.abs(y))
    # relative velocity too (state derivative)
    Cv = np.hstack([np.zeros((n, n)), np.eye(n)])
    _, yv, _ = scipy.signal.lsim((A, B[:, None], Cv, np.zeros((n, 1))), base.acceleration_mm_s2, base.t_s, interp=True)
    relv = motion.velocities_mm_s[:, 1:] - base.velocity_mm_s[:, None]
    assert np.max(np.abs(relv - yv)) < 1e-8 * np.max(np.abs(yv))
    # the first-order hold on a 2 kHz grid vs a 20 kHz grid of the same analytic motion
    fine = band_limited_random(3.0, 0.5, 30.0, 2.0, seed=1, start_s=0.1, end_s=3.5, fs_hz=20000)
    mf = simulate_response(frame, fine)
    # (the only approximation: a_g linear between samples, ~h^2 w^2 / 8 = 1e-3 relative at 30 Hz)
    assert np.max(np.abs(mf.levels_mm[::10] - motion.levels_mm)) < 1e-3 * np.max(np.abs(motion.levels_mm))
    # absolute acceleration from the equation of motion = derivative of velocity
    fd = np.gradient(mf.velocities_mm_s[:, 3], mf.t_s)
    assert np.max(np.abs(fd[1:-1] - mf.accelerations_mm_s2[1:-1, 3])) < 1e-4 * np.max(np.abs(fd))


def test_heavily_damped_frame_agrees_with_lsim():
    # damping ratio 0.6 at modes 1-2 makes mode 3 ~0.75: still exact (modal recursion path)
    frame = ShearFrame([1.0, 1.0, 1.0], [5000.0, 5000.0, 5000.0], damping_ratio=0.6)
    base = band_limited_random(1.0, 1.0, 20.0, 1.0, seed=3, end_s=1.5, fs_hz=2000, taper_s=0.2)
    motion = simulate_response(frame, base)
    A, B = state_space(frame)
    Cout = np.hstack([np.eye(3), np.zeros((3, 3))])
    _, y, _ = scipy.signal.lsim((A, B[:, None], Cout, np.zeros((3, 1))), base.acceleration_mm_s2, base.t_s)
    rel = motion.levels_mm[:, 1:] - base.displacement_mm[:, None]
    assert np.max(np.abs(rel - y)) < 1e-8 * np.max(np.abs(y))


def test_foh_exact_for_linear_input_sdof():
    # SDOF, input a ramp: u'' + 2 z w u' + w^2 u = -c t has the exact particular solution
    # u_p = -c (t / w^2 - 2 z / w^3); from rest the homogeneous part fixes u(0) = u'(0) = 0.
    w, z, c, h = 2 * np.pi * 3.0, 0.1, 50.0, 0.01
    A = np.array([[0.0, 1.0], [-(w**2), -2 * z * w]])
    B = np.array([0.0, -1.0])
    Phi, G0, G1 = foh_discretise(A, B, h)
    x = np.zeros(2)
    t = np.arange(101) * h
    for k in range(100):
        x = Phi @ x + G0 * c * t[k] + G1 * c * t[k + 1]
    wd = w * np.sqrt(1 - z * z)
    T = t[-1]
    up0, dup0 = 2 * z * c / w**3, -c / w**2  # u_p(0), u_p'(0)
    a1 = -up0
    b1 = (z * w * a1 - dup0) / wd
    u_true = -c * (T / w**2 - 2 * z / w**3) + np.exp(-z * w * T) * (a1 * np.cos(wd * T) + b1 * np.sin(wd * T))
    assert x[0] == pytest.approx(u_true, rel=1e-10)


def test_motion_interpolation():
    frame = aluminium_three_story()
    base = sine(2.0, 4.0, 3.0, start_s=0.2, end_s=2.5, fs_hz=2000, taper_s=0.3)
    motion = simulate_response(frame, base)
    # at grid times: the grid values
    idx = np.arange(0, len(base.t_s), 37)
    np.testing.assert_allclose(motion.displacement_mm(base.t_s[idx]), motion.levels_mm[idx], atol=1e-12)
    np.testing.assert_allclose(motion.velocity_mm_s(base.t_s[idx]), motion.velocities_mm_s[idx], atol=1e-9)
    # between grid samples the base level is the analytic sine
    tq = np.linspace(0.8, 1.6, 10001) + 0.1234e-3
    dq = motion.displacement_mm(tq)
    vq = motion.velocity_mm_s(tq)
    w = 2 * np.pi * 4.0
    np.testing.assert_allclose(dq[:, 0], 3.0 * np.sin(w * (tq - 0.2)), atol=1e-7)
    np.testing.assert_allclose(vq[:, 0], 3.0 * w * np.cos(w * (tq - 0.2)), atol=1e-3)
    # upper levels: interpolating every 10th sample of a 20 kHz response reproduces the others
    fine = simulate_response(frame, sine(2.0, 4.0, 3.0, start_s=0.2, end_s=2.5, fs_hz=20000, taper_s=0.3))
    coarse = Motion(fine.t_s[::10], fine.levels_mm[::10], fine.velocities_mm_s[::10])
    k = np.arange(16005, 32000, 7)  # fine samples that fall between coarse ones
    np.testing.assert_allclose(coarse.displacement_mm(fine.t_s[k]), fine.levels_mm[k], atol=1e-7)
    np.testing.assert_allclose(coarse.velocity_mm_s(fine.t_s[k]), fine.velocities_mm_s[k], atol=1e-3)
    # outside: hold end values, zero velocity; a scalar counts as (1,)
    out = motion.displacement_mm([-1.0, 99.0])
    np.testing.assert_allclose(out, motion.levels_mm[[0, -1]])
    np.testing.assert_array_equal(motion.velocity_mm_s([-1.0, 99.0]), 0.0)
    assert motion.displacement_mm(1.0).shape == (1, 4)


def test_demo_excitation_paper_regime():
    frame = aluminium_three_story()
    base = demo_excitation(f1_hz=frame.modes().frequencies_hz[0], start_s=2.0)
    assert base.t_s[-1] == pytest.approx(22.0)
    assert np.abs(base.velocity_mm_s).max() <= 100.0 + 1e-9
    motion = simulate_response(frame, base)
    peak_mm, peak_mm_s = motion.peak(3)
    assert 50.0 < peak_mm < 70.0  # ~60 mm, not the ~200 mm of a constant-amplitude chirp
    assert 1500.0 < peak_mm_s < 2500.0  # ~2 m/s
    assert 14.0 < motion.time_of_peak_response(3) - 2.0 < 15.0  # in the paper's "severe" window
    # speeds grow towards resonance and up the frame
    speeds = [[motion.peak(lv, 2.0 + a, 3.0 + a)[1] for a in (12, 13, 14)] for lv in (1, 2, 3)]
    assert np.all(np.diff(speeds, axis=1) > 0) and np.all(np.diff(speeds, axis=0) > 0)
    unlimited = simulate_response(frame, upchirp(15.0, 0.5, base_f_end(), 10.0, start_s=2.0, end_s=22.0))
    assert unlimited.peak(3)[0] > 150.0


def base_f_end() -> float:
    return 0.5 + (5.5 - 0.5) * 15.0 / 13.5


# --------------------------------------------------------------------------- audio


def _chirp(t, T=2.0, f0=100.0, f1=15000.0):
    """Band-limited analytic test sound (up to 15 kHz, smooth envelope)."""
    tc = np.clip(t, 0.0, T)
    return np.sin(np.pi * tc / T) ** 2 * np.sin(2 * np.pi * (f0 * tc + (f1 - f0) * tc**2 / (2 * T)))


@pytest.mark.parametrize("cam_rate_hz", [48000.0, 44100.0])
def test_record_reproduces_analytic_source(cam_rate_hz):
    fs = 48000.0
    src = SourceSound(0.0, fs, _chirp(np.arange(int(2.0 * fs)) / fs))
    offset_s, drift_ppm, delay_s, gain = 0.0123456789, 43.0, 0.00271, 0.7
    n = int(1.9 * cam_rate_hz)
    y = record(src, offset_s, drift_ppm, delay_s, gain, 0.0, n, cam_rate_hz, seed=0)
    assert y.dtype == np.float32 and y.shape == (n,)
    tau = np.arange(n) / cam_rate_hz
    truth = gain * _chirp(offset_s + tau * (1 + drift_ppm * 1e-6) - delay_s)
    # 1e-3 relative at 15 kHz is a timing error below 1e-3 / (2 pi 15 kHz) = 11 ns
    assert np.max(np.abs(y - truth)) < 1e-3 * gain
    # the drift matters: ignoring it (43 ppm over 1.9 s = 82 us) is a large error
    wrong = gain * _chirp(offset_s + tau - delay_s)
    assert np.max(np.abs(y - wrong)) > 0.1


def test_record_integer_shift_is_exact_and_noise_deterministic():
    fs = 8000.0
    rng = np.random.default_rng(0)
    src = SourceSound(1.0, fs, rng.standard_normal(4000))
    y = record(src, 1.0 + 100 / fs, 0.0, 0.0, 1.0, 0.0, 500, fs, seed=0)
    np.testing.assert_allclose(y, np.clip(src.samples[100:600], -1, 1).astype(np.float32), atol=1e-6)
    # silent outside the source
    assert np.all(record(src, -5.0, 0.0, 0.0, 1.0, 0.0, 100, fs, seed=0) == 0.0)
    a = record(src, 1.1, 20.0, 0.001, 0.5, 0.01, 1000, fs, seed=5)
    np.testing.assert_array_equal(a, record(src, 1.1, 20.0, 0.001, 0.5, 0.01, 1000, fs, seed=5))
    assert not np.array_equal(a, record(src, 1.1, 20.0, 0.001, 0.5, 0.01, 1000, fs, seed=6))
    clean = record(src, 1.1, 20.0, 0.001, 0.5, 0.0, 1000, fs, seed=5)
    assert np.std(a - clean) == pytest.approx(0.01, rel=0.1)


def test_sinc_interpolate_sub_sample_shift():
    fs = 1000.0
    t = np.arange(2000) / fs
    f = 0.37 * fs
    x = np.sin(2 * np.pi * f * t) * np.exp(-(((t - 1.0) / 0.3) ** 2))
    q = np.linspace(500, 1500, 7777) + 0.3141
    truth = np.sin(2 * np.pi * f * q / fs) * np.exp(-(((q / fs - 1.0) / 0.3) ** 2))
    assert np.max(np.abs(sinc_interpolate(x, q) - truth)) < 1e-4


def test_acoustic_delay():
    assert acoustic_delay_s([0.0, 0.0, 0.0], [3430.0, 0.0, 0.0]) == pytest.approx(0.01)
    d = acoustic_delay_s(np.zeros(3), np.array([[0.0, 3000.0, 4000.0], [1000.0, 0.0, 0.0]]), speed_m_s=340.0)
    np.testing.assert_allclose(d, [5.0 / 340.0, 1.0 / 340.0])


def test_lab_sound_deterministic_band_limited_and_correlates_sharply():
    base = sine(2.0, 3.0, 5.0, start_s=1.0, end_s=3.5, fs_hz=1000)
    fs = 16000.0
    s1 = lab_sound(0.0, 4.0, fs, base, seed=11, clap_times_s=[0.4])
    s2 = lab_sound(0.0, 4.0, fs, base, seed=11, clap_times_s=[0.4])
    assert s1.samples.dtype == np.float64 and len(s1.samples) == int(4.0 * fs)
    np.testing.assert_array_equal(s1.samples, s2.samples)
    assert not np.array_equal(s1.samples, lab_sound(0.0, 4.0, fs, base, seed=12, clap_times_s=[0.4]).samples)
    # the clap is the loudest thing, right where it was asked for
    assert abs(np.argmax(np.abs(s1.samples)) / fs - 0.4) < 0.005
    # band limited: nothing above 0.42 * 1.1 of the rate (the raised-cosine edge)
    seg = s1.samples[int(1.0 * fs) : int(3.0 * fs)] * np.hanning(int(2.0 * fs))  # no truncation leakage
    spec = np.abs(np.fft.rfft(seg)) ** 2
    f = np.fft.rfftfreq(len(seg), 1 / fs)
    assert spec[f > 0.47 * fs].sum() < 1e-10 * spec.sum()
    # the servo component follows the table: louder while the table moves
    e = s1.samples**2
    quiet = e[int(0.6 * fs) : int(0.95 * fs)].mean()
    loud = e[int(1.8 * fs) : int(2.7 * fs)].mean()
    assert loud > 5 * quiet
    # two cameras: the lag of the cross-correlation peak is their offset difference
    n = int(3.0 * fs)
    dt = 0.0734  # cam2 starts 73.4 ms later (1174.4 samples)
    a = record(s1, 0.2, 0.0, 0.0, 1.0, 0.002, n, fs, seed=1).astype(float)
    b = record(s1, 0.2 + dt, 0.0, 0.0, 0.6, 0.002, n, fs, seed=2).astype(float)
    xc = scipy.signal.correlate(a, b, mode="full", method="fft")
    lag = np.argmax(xc) - (n - 1)
    assert abs(lag - dt * fs) <= 1.0
    # sharp: the peak stands well above the rest of the correlation
    side = np.abs(np.delete(xc, np.arange(np.argmax(xc) - 20, np.argmax(xc) + 21)))
    assert xc.max() > 3 * side.max()


def test_impact_free_response_matches_lsim_from_initial_velocity():
    """A tap = a velocity jump of one level; afterwards the frame rings freely (exact expm)."""
    import scipy.signal

    from shakecam.simulate import structure as S

    fr = S.uniform_frame(2, 1.0, 4.0, 0.02)
    base = S.sine(2.0, 1.0, 0.0, start_s=0.0, end_s=3.0)  # zero motion: the tap alone
    m0 = S.simulate_response(fr, base)
    m = S.add_impacts(fr, m0, [(1.0, 2, 250.0)])
    A, B = S.state_space(fr)
    B = np.asarray(B, float).reshape(4, -1)
    k0 = int(np.searchsorted(m.t_s, 1.0))
    t = m.t_s[k0:] - m.t_s[k0]
    x0 = np.zeros(4)
    x0[2 + 1] = 250.0
    sys = scipy.signal.StateSpace(A, B, np.eye(4), np.zeros((4, B.shape[1])))
    _, y, _ = scipy.signal.lsim(sys, np.zeros((len(t), B.shape[1])), t, X0=x0)
    np.testing.assert_allclose(m.levels_mm[k0:, 1:], y[:, :2], atol=1e-6 * 250)
    np.testing.assert_allclose(m.velocities_mm_s[k0:, 1:], y[:, 2:], atol=1e-5 * 250)
    assert np.all(m.levels_mm[:k0] == m0.levels_mm[:k0])
