"""The complementary filter on synthetic signals: transfer functions, identity, ramps, offsets."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from fusionctl.core.filters.complementary import (
    cartesian_complementary, complementary, frequency_response, lowpass, replace_measured_components,
    transfer_functions,
)

FS = 500.0


def _t(duration=20.0, fs=FS):
    return np.arange(0.0, duration, 1.0 / fs)


def test_low_and_high_pass_sum_to_one_at_every_frequency():
    f = np.logspace(-3, 3, 200)
    L, H = frequency_response(0.7, f, damping=0.8)
    np.testing.assert_allclose(L + H, 1.0, atol=1e-12)
    # L -> 1 at DC and rolls off as 1/f above the crossover (2ζω/s); H -> 1 at high frequency
    assert abs(L[0] - 1) < 1e-5 and abs(H[-1] - 1) < 2e-3
    w, w_hi = 2 * np.pi * 0.7, 2 * np.pi * f[-1]
    assert abs(L[-1]) == pytest.approx(2 * 0.8 * w / w_hi, rel=1e-3)
    # |H| rises as (f/fc)^2 far below the crossover
    assert abs(H[0]) == pytest.approx((f[0] / 0.7) ** 2, rel=1e-3)


def test_discrete_lowpass_matches_scipy_bilinear_of_the_same_transfer_function():
    t = _t(10.0)
    rng = np.random.default_rng(3)
    e = rng.normal(size=t.shape[0])
    num, _, den = transfer_functions(1.5, 0.9)
    b, a = signal.bilinear(num, den, fs=FS)
    zi = signal.lfilter_zi(b, a) * e[0]          # start at rest at e[0], like ours
    ref, _ = signal.lfilter(b, a, e, zi=zi)
    np.testing.assert_allclose(lowpass(t, e, 1.5, 0.9), ref, atol=1e-10)


def test_sinusoid_through_lowpass_has_the_analytic_gain_and_phase():
    t = _t(40.0)
    for f in (0.1, 0.5, 2.0, 10.0):
        y = lowpass(t, np.sin(2 * np.pi * f * t), 0.5, 1.0)
        L, _ = frequency_response(0.5, np.array([f]), 1.0)
        tail = t > 20.0                               # after the transient
        expect = np.abs(L[0]) * np.sin(2 * np.pi * f * t + np.angle(L[0]))
        # bilinear warping at f << fs/2 is below 1e-3 relative
        assert np.abs(y[tail] - expect[tail]).max() < 2e-3 * max(abs(L[0]), 1e-2) + 1e-4


def test_consistent_signals_pass_exactly_whatever_the_crossover():
    t = _t(10.0)
    x = 0.02 * np.sin(2 * np.pi * 0.8 * t) + 0.005 * np.sin(2 * np.pi * 7 * t + 1)
    v = 0.02 * 2 * np.pi * 0.8 * np.cos(2 * np.pi * 0.8 * t) + 0.005 * 2 * np.pi * 7 * np.cos(2 * np.pi * 7 * t + 1)
    for fc in (0.05, 1.0, 30.0):
        out = complementary(t, x, v, fc)
        # the only error is the trapezoid integral of v: its gain at frequency f is
        # (ωh/2)/tan(ωh/2) ≈ 1 − (ωh)²/12, i.e. 3.2 µm of the 5 mm at 7 Hz at most
        bound = 0.02 * (2 * np.pi * 0.8 / FS) ** 2 / 12 + 0.005 * (2 * np.pi * 7 / FS) ** 2 / 12
        assert np.abs(out - x).max() < 1.1 * bound


def test_constant_velocity_ramp_has_zero_steady_state_error_even_with_a_velocity_bias():
    t = _t(30.0)
    speed, bias = 0.15, 0.002                      # m/s; the velocity sensor reads 2 mm/s high
    p_fk = speed * t + 0.3
    out = complementary(t, p_fk, np.full_like(t, speed + bias), crossover_hz=0.5)
    # a first-order complementary filter would keep bias/ω = 0.64 mm; this one goes to zero
    assert abs(out[-1] - p_fk[-1]) < 1e-9
    assert np.abs(out[t > 10] - p_fk[t > 10]).max() < 1e-7
    # without bias the ramp is exact from the first sample
    exact = complementary(t, p_fk, np.full_like(t, speed), crossover_hz=0.5)
    assert np.abs(exact - p_fk).max() < 1e-12


def test_position_offset_in_fk_passes_through_at_low_frequency():
    t = _t(20.0)
    x = 0.05 * np.sin(2 * np.pi * 0.3 * t)
    v = 0.05 * 2 * np.pi * 0.3 * np.cos(2 * np.pi * 0.3 * t)
    offset = np.where(t > 5.0, 1e-3, 0.0)           # FK jumps by 1 mm at t = 5 s
    out = complementary(t, x + offset, v, crossover_hz=0.5)
    err = out - x
    assert abs(err[t < 4.9]).max() < 1e-7           # before: nothing
    # right after the step the velocity path keeps the estimate where it was (H passes the
    # fast part of the step only to the extent L has not yet followed)
    assert abs(err[np.searchsorted(t, 5.01)]) < 0.1e-3
    assert abs(err[-1] - 1e-3) < 1e-7               # later: the offset is in the estimate


def test_fk_noise_above_the_crossover_is_removed():
    t = _t(20.0)
    rng = np.random.default_rng(7)
    x = 0.1 * np.sin(2 * np.pi * 0.2 * t)
    v = 0.1 * 2 * np.pi * 0.2 * np.cos(2 * np.pi * 0.2 * t)
    noise = rng.normal(0, 20e-6, t.shape[0])       # white FK noise, 20 µm
    out = complementary(t, x + noise, v, crossover_hz=0.5)
    # white noise (two-sided PSD σ²/fs) through L: variance σ²/fs · ∫|L(j2πf)|² df over all f,
    # and for L = (b1 s + b0)/(s² + a1 s + a0) that integral is (b1² a0 + b0²)/(2 a0 a1) = ω(1+4ζ²)/(4ζ)
    w, zeta = 2 * np.pi * 0.5, 1.0
    expect = 20e-6 * np.sqrt(w * (1 + 4 * zeta**2) / (4 * zeta) / FS)
    rms = np.sqrt(np.mean((out - x)[t > 4] ** 2))
    assert rms == pytest.approx(expect, rel=0.15)
    assert rms < 0.1 * 20e-6


def test_nonuniform_timestamps_keep_the_identity():
    rng = np.random.default_rng(11)
    t = np.cumsum(rng.uniform(0.0015, 0.0025, 8000))
    x = 0.03 * np.sin(2 * np.pi * 0.5 * t)
    v = 0.03 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)
    out = complementary(t, x + 2e-4, v, crossover_hz=1.0)
    # bounded by the trapezoid gain error at the longest step, 0.03 m · (ω h_max)² / 12
    assert np.abs(out - x - 2e-4).max() < 0.03 * (2 * np.pi * 0.5 * 0.0025) ** 2 / 12


def test_cartesian_chain_with_biased_imu_and_consistent_optical():
    t = _t(30.0)
    ph = 2 * np.pi * 0.25 * t
    p = np.column_stack([0.05 * np.sin(ph), 0.03 * (1 - np.cos(ph)), np.zeros_like(t)])
    v = np.column_stack([0.05 * 2 * np.pi * 0.25 * np.cos(ph), 0.03 * 2 * np.pi * 0.25 * np.sin(ph), 0 * t])
    a = np.column_stack([-0.05 * (2 * np.pi * 0.25) ** 2 * np.sin(ph),
                         0.03 * (2 * np.pi * 0.25) ** 2 * np.cos(ph), 0 * t])
    gravity_leak = np.array([0.01, -0.02, 0.005])  # m/s² from a 1-2 mrad orientation error
    p_hat, v_hat = cartesian_complementary(t, p, v, a + gravity_leak, crossover_hz_optical=0.5,
                                           crossover_hz_imu=5.0)
    late = t > 10
    # a constant acceleration bias leaves no steady-state velocity or position error
    assert np.abs(v_hat[late] - v[late]).max() < 1e-6
    assert np.abs(p_hat[late] - p[late]).max() < 1e-7
    p_none, v_none = cartesian_complementary(t, p, v, None, crossover_hz_optical=0.5, crossover_hz_imu=5.0)
    np.testing.assert_array_equal(v_none, v)
    assert np.abs(p_none - p).max() < 5e-8


def test_replace_measured_components_projects_on_sensor_axes():
    v = np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3], [0.1, 0.2, 0.3]])
    c, s = np.cos(0.3), np.sin(0.3)
    axes = np.array([[[c, s, 0.0], [-s, c, 0.0]]] * 3)            # rotated in the xy plane
    true = np.array([0.15, -0.05, 0.3])
    speeds = np.einsum("nkj,j->nk", axes, true)
    valid = np.array([[True, True], [True, False], [False, False]])
    out = replace_measured_components(v, axes, speeds, valid)
    np.testing.assert_allclose(out[0], true, atol=1e-15)           # both axes: xy replaced, z kept
    # only axis 1: the component along it is the measurement, the orthogonal ones are kept
    assert out[1] @ axes[1, 0] == pytest.approx(speeds[1, 0])
    assert out[1] @ axes[1, 1] == pytest.approx(v[1] @ axes[1, 1])
    np.testing.assert_array_equal(out[2], v[2])
    # non-orthogonal axes: least squares still reproduces both readings exactly
    skew = np.array([[[1.0, 0, 0], [np.cos(1.2), np.sin(1.2), 0]]])
    out = replace_measured_components(v[:1], skew, np.einsum("nkj,j->nk", skew, true), np.array([[True, True]]))
    np.testing.assert_allclose(out[0], [0.15, -0.05, 0.3], atol=1e-14)


def test_lowpass_refuses_bad_arguments():
    t = _t(1.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        lowpass(np.r_[t[:5], t[4:]], np.zeros(t.shape[0] + 1), 1.0)
    with pytest.raises(ValueError, match="positive"):
        lowpass(t, np.zeros_like(t), 0.0)
    with pytest.raises(ValueError, match="samples"):
        lowpass(t, np.zeros(3), 1.0)


def test_white_noise_std_ignores_the_smooth_signal():
    from fusionctl.core.filters.complementary import white_noise_std
    t = _t(10.0)
    rng = np.random.default_rng(4)
    x = np.column_stack([0.2 * np.sin(2 * np.pi * 0.5 * t), 0.1 * t])
    noisy = x + rng.normal(0, [1e-3, 3e-5], (t.shape[0], 2))
    np.testing.assert_allclose(white_noise_std(noisy), [1e-3, 3e-5], rtol=0.05)
    # a smooth signal leaks only its second difference, amplitude·(ωh)², far below the noise
    assert white_noise_std(x).max() < 0.2 * (2 * np.pi * 0.5 / FS) ** 2


def test_replace_measured_components_with_weights_blends_each_axis():
    v = np.array([[0.1, 0.2, 0.3]])
    axes = np.array([[[1.0, 0, 0], [0, 1.0, 0]]])
    out = replace_measured_components(v, axes, np.array([[0.5, -0.2]]), np.array([[True, True]]),
                                      weights=np.array([0.25, 0.0]))
    np.testing.assert_allclose(out[0], [0.75 * 0.1 + 0.25 * 0.5, 0.2, 0.3])
