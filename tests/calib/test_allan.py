"""Allan deviation against closed forms, and the ARW / bias-instability read-off."""

import numpy as np

from calib.allan import FLICKER_FLOOR, allan_deviation, default_factors, read_off

RATE = 100.0


def test_white_noise_follows_n_over_sqrt_tau():
    rng = np.random.default_rng(20)
    sigma = 2e-3  # per-sample std, rad/s
    n = 400_000
    y = 0.01 + sigma * rng.standard_normal(n)
    curve = allan_deviation([y], RATE)
    arw = sigma / np.sqrt(RATE)  # N = σ/√fs (rad/√s)
    expected = arw / np.sqrt(curve.tau_s)
    m = curve.tau_s * RATE
    # Overlapping ADEV of white noise: relative std ≈ √(m / (3N)) for m ≪ N; 4 of those.
    tol = 4 * np.sqrt(m / (3 * n)) + 1e-3
    ok = m <= n / 50
    assert np.all(np.abs(curve.adev[ok] / expected[ok] - 1) < tol[ok])
    got = read_off(curve)
    assert abs(got.arw_rad_sqrt_s / arw - 1) < 0.02
    assert got.arw_tau_range_s[0] <= 0.02 and got.arw_tau_range_s[1] >= 100
    # White noise alone: the curve falls to its end, so the bias instability is only a bound.
    assert got.bias_instability_is_bound
    np.testing.assert_allclose(got.arw_deg_sqrt_h, got.arw_rad_sqrt_s * 180 / np.pi * 60)


def test_white_noise_plus_rate_ramp_minimum():
    """σ²(τ) = N²/τ + R²τ²/2 (white rate noise N, rate ramp R): minimum at τ* = (N²/R²)^(1/3)."""
    rng = np.random.default_rng(21)
    n = 200_000
    t = np.arange(n) / RATE
    sigma, ramp = 1e-3, 2e-6  # rad/s, rad/s²
    y = sigma * rng.standard_normal(n) + ramp * t
    curve = allan_deviation([y], RATE, factors=np.unique(np.round(np.logspace(0, np.log10(n // 4), 200))))
    big_n = sigma / np.sqrt(RATE)
    closed = np.sqrt(big_n**2 / curve.tau_s + ramp**2 * curve.tau_s**2 / 2)
    long = curve.tau_s >= 1.0
    np.testing.assert_allclose(curve.adev[long & (curve.tau_s < 300)], closed[long & (curve.tau_s < 300)], rtol=0.08)
    tau_star = (big_n**2 / ramp**2) ** (1 / 3)
    got = read_off(curve)
    assert not got.bias_instability_is_bound
    assert abs(np.log(got.bias_instability_tau_s / tau_star)) < np.log(1.5)
    sigma_min = np.sqrt(big_n**2 / tau_star + ramp**2 * tau_star**2 / 2)
    assert abs(got.bias_instability_rad_s * FLICKER_FLOOR / sigma_min - 1) < 0.1
    np.testing.assert_allclose(got.bias_instability_deg_h, got.bias_instability_rad_s * 180 / np.pi * 3600)


def test_segments_pool_without_spanning_the_join():
    rng = np.random.default_rng(22)
    a = 1e-3 * rng.standard_normal(50_000)
    b = 1.0 + 1e-3 * rng.standard_normal(50_000)  # a different level: must not make a step
    pooled = allan_deviation([a, b], RATE, factors=[1, 10, 100])
    joined = allan_deviation([np.concatenate((a, b))], RATE, factors=[1, 10, 100])
    assert np.all(pooled.adev < 1.2e-3 / np.sqrt(RATE * pooled.tau_s))
    assert joined.adev[-1] > 10 * pooled.adev[-1]  # the step a joined series would add
    np.testing.assert_array_equal(pooled.n_terms, [2 * (50_000 - 2 * m + 1) for m in (1, 10, 100)])


def test_default_factors():
    m = default_factors(10_000)
    assert m[0] == 1 and m[-1] == 2500 and np.all(np.diff(m) > 0)
