"""AR(p) least squares (eqs. 12–17) against statsmodels, and the state-space form."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import lfilter
from statsmodels.tsa.ar_model import AutoReg, ar_select_order

from estimator.ar_model import (
    PAPER_AR_COEFFS,
    GyroAxisModel,
    fit_least_squares,
    is_stationary,
    lag_matrix,
    select_order,
    state_space,
    stationary_variance,
)


def simulate_ar(phi, sigma, n, seed):
    rng = np.random.default_rng(seed)
    return lfilter([1.0], np.r_[1.0, -np.asarray(phi)], rng.normal(0, sigma, n))


@pytest.mark.parametrize("order", [1, 2, 3])
def test_matches_statsmodels_autoreg(order):
    e = simulate_ar(PAPER_AR_COEFFS, 1e-3, 5000, seed=order)
    ours = fit_least_squares(e, order)
    ref = AutoReg(e, lags=order, trend="n").fit()
    np.testing.assert_allclose(ours.coeffs, ref.params, rtol=1e-10, atol=1e-14)
    # statsmodels scales its standard errors with the ML variance RSS/n; ours uses RSS/(n − p).
    np.testing.assert_allclose(ours.stderr * np.sqrt((ours.n_obs - order) / ours.n_obs), ref.bse, rtol=1e-8)
    np.testing.assert_allclose(ours.noise_var, ref.sigma2 * ref.nobs / (ref.nobs - order), rtol=1e-10)


def test_lag_matrix_rows():
    x, y = lag_matrix(np.arange(6.0), 2)
    np.testing.assert_array_equal(x, [[1, 0], [2, 1], [3, 2], [4, 3]])
    np.testing.assert_array_equal(y, [2, 3, 4, 5])


@settings(max_examples=25, deadline=None)
@given(
    st.floats(-0.6, 0.9),
    st.floats(-0.5, 0.3),
    st.sampled_from([1e-4, 1e-2, 1.0]),
    st.integers(0, 10_000),
)
def test_recovers_known_ar2_within_standard_errors(phi1, phi2, sigma, seed):
    phi = (phi1, phi2)
    if not is_stationary(phi):
        return
    e = simulate_ar(phi, sigma, 20_000, seed)
    fit = fit_least_squares(e, 2)
    assert np.all(np.abs(fit.coeffs - phi) < 5 * fit.stderr)
    assert abs(fit.noise_var / sigma**2 - 1) < 5 * np.sqrt(2 / 20_000)


def test_order_selection_agrees_with_statsmodels():
    for phi, seed in (((0.6,), 1), ((0.185, 0.0798), 2), ((0.5, -0.3, 0.2), 3)):
        e = simulate_ar(phi, 1.0, 8_000, seed)
        best, fits = select_order(e, 5, "bic")
        ref = ar_select_order(e, 5, ic="bic", trend="n")
        assert best.order == len(ref.ar_lags) == len(phi)
        assert [f.order for f in fits] == list(range(1, 6))


def test_paper_ar2_beats_ar1_on_ar2_data():
    e = simulate_ar(PAPER_AR_COEFFS, 1.0, 50_000, 11)
    _, fits = select_order(e, 2, "aic")
    assert fits[1].aic < fits[0].aic and fits[1].bic < fits[0].bic


def test_state_space_reproduces_recursion():
    phi = (0.5, -0.2, 0.1)
    f, g, h = state_space(phi)
    rng = np.random.default_rng(0)
    w = rng.normal(size=200)
    x = np.zeros(3)
    out = []
    for wk in w:
        x = f @ x + g[:, 0] * wk
        out.append(h[0] @ x)
    np.testing.assert_allclose(out, lfilter([1.0], np.r_[1.0, -np.array(phi)], w), atol=1e-12)


def test_stationary_variance_closed_forms():
    assert abs(stationary_variance((0.6,), 2.0) - 2.0 / (1 - 0.36)) < 1e-12
    p1, p2 = PAPER_AR_COEFFS
    # AR(2): γ0 = σ²(1 − φ2) / ((1 + φ2)((1 − φ2)² − φ1²))
    expected = (1 - p2) / ((1 + p2) * ((1 - p2) ** 2 - p1**2))
    assert abs(stationary_variance(PAPER_AR_COEFFS, 1.0) - expected) < 1e-12


def test_model_rejects_non_stationary_coefficients():
    with pytest.raises(ValueError):
        GyroAxisModel(ar=(1.2,))
    with pytest.raises(ValueError):
        GyroAxisModel(ar=(0.5, 0.6))
