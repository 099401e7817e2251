"""The diagnostics bench/sigma_coverage.py reads the σ's coverage with: they are measurements
too, and a wrong one would excuse a wrong σ (or condemn a right one)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import sigma_coverage  # noqa: E402


def test_the_time_offset_is_found_beside_a_constant_error() -> None:
    """Errors made of a 2 ms lead on the truth's rates, a constant and white noise: the
    regression gives back the 2 ms, and what is left is the constant and the noise."""
    rng = np.random.default_rng(4)
    t = np.arange(20000) * 0.005
    rate = np.column_stack([np.sin(0.7 * t), np.cos(1.3 * t), 0.5 * np.sin(0.2 * t + 1.0)])
    noise = rng.normal(0.0, 1e-4, rate.shape)
    err = 0.002 * rate + np.array([1e-3, -2e-3, 0.0]) + noise
    tau, rest = sigma_coverage.time_offset(err, rate)
    np.testing.assert_allclose(tau, 0.002, atol=2e-5)
    np.testing.assert_allclose(rest - rest.mean(axis=0), noise - noise.mean(axis=0), atol=2e-5)


def test_independent_errors_count_the_values_not_the_samples() -> None:
    """White noise: every sample is one. An AR(1) series with ρ = 0.95 has an integrated
    autocorrelation time (1 + ρ)/(1 − ρ) = 39 samples, so 20 000 samples are about 510 values."""
    rng = np.random.default_rng(7)
    white = rng.standard_normal(20000)
    assert sigma_coverage.independent_errors(white) > 0.8 * white.size
    ar = np.zeros(20000)
    drive = rng.standard_normal(ar.size)
    for k in range(1, ar.size):
        ar[k] = 0.95 * ar[k - 1] + drive[k]
    assert sigma_coverage.independent_errors(ar) == pytest.approx(20000 / 39, rel=0.35)
