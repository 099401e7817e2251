"""Bias, trend and periodic-line removal (calib.detrend)."""

import numpy as np
from scipy.signal import lfilter

from calib.detrend import DetrendParams, clean_axis

RATE = 200.0


def ar(phi, sigma, n, rng):
    return lfilter([1.0], np.r_[1.0, -np.asarray(phi)], sigma * rng.standard_normal(n + 500))[500:]


def test_bias_and_linear_trend_are_recovered():
    rng = np.random.default_rng(10)
    t = np.arange(int(120 * RATE)) / RATE
    e = ar([0.5], 1e-3, t.size, rng)
    y = 4e-3 + 2e-5 * (t - t.mean()) + e
    c = clean_axis([t], [y], RATE)
    # The noise's long-run std σ/(1 − φ) over n samples bounds the error of the level and slope.
    lr = 1e-3 / 0.5
    se_bias = lr / np.sqrt(t.size)
    se_slope = lr / np.sqrt(np.sum((t - t.mean()) ** 2))
    assert abs(c.bias - 4e-3) < 4 * se_bias
    assert abs(c.trend[0] - 2e-5) < 4 * se_slope
    assert c.lines == ()
    assert c.var_after_trend < c.var_raw
    np.testing.assert_allclose(np.concatenate(c.residual).mean(), 0.0, atol=1e-15)


def test_fan_and_motor_idle_lines_are_removed_across_segments():
    rng = np.random.default_rng(11)
    t_all = np.arange(int(200 * RATE)) / RATE
    parts = [(t_all >= 0) & (t_all < 60), (t_all >= 90) & (t_all < 200)]  # a 30 s gap between two rests
    lines = [(37.31, 3e-3, 0.4), (61.77, 1.5e-3, 2.0)]
    y_all = -2e-3 + ar([0.6, 0.2], 1e-3, t_all.size, rng)
    for f, a, ph in lines:
        y_all += a * np.cos(2 * np.pi * f * t_all + ph)
    c = clean_axis([t_all[m] for m in parts], [y_all[m] for m in parts], RATE)
    got = sorted(c.lines, key=lambda ln: ln.freq_hz)
    assert len(got) == 2, c.lines
    for ln, (f, a, ph) in zip(got, lines, strict=True):
        assert abs(ln.freq_hz - f) < 2e-4  # coherent over the 200 s span: far finer than Welch's bins
        assert abs(ln.amplitude - a) < 0.03 * a
        assert abs(np.angle(np.exp(1j * (ln.phase_rad - ph)))) < 0.05
        assert ln.peak_db > 10.0
    # The residual's PSD has no line left: no bin stands 10 dB over the background.
    assert np.max(c.psd_after / c.psd_background) < 10.0
    assert c.var_after_lines < 0.5 * c.var_after_trend


def test_a_narrow_random_resonance_is_not_a_line():
    """An AR(2) resonance (poles at radius 0.995) makes a sharp PSD peak, but has no phase that holds
    over the span: it belongs to the AR model, not to the periodic terms."""
    rng = np.random.default_rng(12)
    t = np.arange(int(120 * RATE)) / RATE
    r, f0 = 0.995, 25.0
    w0 = 2 * np.pi * f0 / RATE
    y = ar([2 * r * np.cos(w0), -r * r], 1e-4, t.size, rng)
    c = clean_axis([t], [y], RATE, DetrendParams(line_threshold_db=6.0))
    assert c.lines == ()
    assert c.rejected_lines, "the resonance should have been a candidate and rejected"
    assert "not coherent" in c.rejected_lines[0][1]
    assert abs(c.var_after_lines - c.var_after_trend) < 1e-3 * c.var_after_trend


def test_trend_degree_zero_removes_only_the_mean():
    rng = np.random.default_rng(13)
    t = np.arange(4000) / RATE
    y = 1.0 + 1e-3 * rng.standard_normal(t.size)
    c = clean_axis([t], [y], RATE, DetrendParams(trend_degree=0))
    assert c.trend == ()
    np.testing.assert_allclose(c.bias, y.mean(), rtol=1e-12)
