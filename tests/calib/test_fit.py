"""AR(p) + white noise fit (calib.fit): eq. 17 consistency, Q/R recovery, order selection, tests.

Tolerances: an estimate is within 4.5 of its own standard errors (the delta-method errors
of :func:`calib.fit.bcls_stderr`) of the truth; ``test_standard_errors_match_the_spread``
checks that those errors describe the real spread.
"""

import numpy as np
import pytest
from scipy.signal import lfilter
from statsmodels.stats.diagnostic import acorr_ljungbox

from calib import fit
from estimator.ar_model import fit_least_squares

K = 4.5


def ar_plus_white(phi, q, r, n, seed):
    rng = np.random.default_rng(seed)
    e = lfilter([1.0], np.r_[1.0, -np.asarray(phi)], np.sqrt(q) * rng.standard_normal(n + 1000))[1000:]
    return e + np.sqrt(r) * rng.standard_normal(n)


def test_plain_least_squares_is_eq17_of_ar_model():
    e = ar_plus_white([0.185, 0.0798], 1.2e-7, 0.0, 5000, seed=1)
    max_order = 4
    gram = fit.lag_gram([e], 2 * max_order)
    for p in (1, 2, 3):
        phi, rss = fit.plain_least_squares(gram, p)
        ref = fit_least_squares(e, p, start=2 * max_order)
        np.testing.assert_allclose(phi, ref.coeffs, rtol=1e-10)
        np.testing.assert_allclose(rss * ref.n_obs / (ref.n_obs - p), ref.noise_var, rtol=1e-10)
    table = fit.fit_ar_white([e], max_order).table
    for row in table:
        ref = fit_least_squares(e, row.order, start=2 * max_order)
        np.testing.assert_allclose([row.ls_aic, row.ls_bic], [ref.aic, ref.bic], rtol=1e-12)


def test_without_white_noise_the_fit_is_eq17():
    e = ar_plus_white([0.9], 1.0, 0.0, 20000, seed=2)
    est = fit.bcls(fit.lag_gram([e], 2), 1)
    phi, _ = fit.plain_least_squares(fit.lag_gram([e], 2), 1)
    if est.meas_var == 0.0:
        assert est.status.startswith("no white noise")
        np.testing.assert_allclose(est.coeffs, phi)
    f = fit.fit_ar_white([e], 3)
    assert f.order == 1
    assert f.meas_var < K * max(f.meas_var_stderr, 1e-3)


@pytest.mark.parametrize(("phi", "q", "r"), [
    ((0.9,), 1.0, 0.25),
    ((1.2, -0.5), 1.0, 1.0),
    ((0.6, 0.2), 1e-6, 1e-7),          # the scale of a gyro in (rad/s)²
    ((0.5, 0.2, 0.15), 1.0, 0.04),
])
def test_q_and_r_are_recovered_from_ar_plus_white(phi, q, r):
    y = ar_plus_white(phi, q, r, 60000, seed=len(phi) * 10 + int(100 * phi[0]))
    f = fit.fit_ar_white([y[:25000], y[25000:]], 5)  # two segments
    assert f.order == len(phi)
    assert f.status == "compensated"
    assert np.all(np.abs(np.array(f.coeffs) - phi) <= K * np.array(f.coeffs_stderr))
    assert abs(f.noise_var - q) <= K * f.noise_var_stderr
    assert abs(f.meas_var - r) <= K * f.meas_var_stderr
    # The paper's eq. 17 alone is biased by the white noise: further off, beyond the compensated fit's error.
    ls_err = np.max(np.abs(np.array(f.row.ls_coeffs) - phi))
    assert ls_err > 2 * np.max(np.abs(np.array(f.coeffs) - phi))
    assert ls_err > np.max(f.coeffs_stderr)


def test_plain_least_squares_criteria_overfit_white_noise():
    y = ar_plus_white([0.9], 1.0, 0.25, 60000, seed=3)
    f = fit.fit_ar_white([y], 5)
    assert f.order == 1
    ls_best = min(f.table, key=lambda row: row.ls_bic).order
    assert ls_best > 1  # an AR(1) plus white noise is an ARMA(1, 1): AR alone needs more lags


def test_standard_errors_match_the_spread():
    phi, q, r = (0.8,), 1.0, 0.3
    est = []
    se = []
    for seed in range(40):
        f = fit.fit_ar_white([ar_plus_white(phi, q, r, 10000, seed=100 + seed)], 2, order=1)
        est.append(f.coeffs + (f.noise_var, f.meas_var))
        se.append(f.coeffs_stderr + (f.noise_var_stderr, f.meas_var_stderr))
    ratio = np.std(est, axis=0) / np.median(se, axis=0)
    assert np.all((ratio > 0.65) & (ratio < 1.5)), ratio


def test_order_can_be_forced():
    y = ar_plus_white([1.2, -0.5], 1.0, 0.5, 20000, seed=4)
    f = fit.fit_ar_white([y], 4, order=3)
    assert f.order == 3 and f.order_forced and len(f.coeffs) == 3 and len(f.table) == 4


def test_stationarity_reports_a_random_walk():
    rng = np.random.default_rng(5)
    walk = np.cumsum(1e-4 * rng.standard_normal(30000))
    st = fit.stationarity([walk - walk.mean()])
    assert not st.stationary
    assert st.verdict.startswith("non-stationary")
    assert st.adf_p_value > 0.05 and st.kpss_p_value < 0.05
    st2 = fit.stationarity([ar_plus_white([0.9], 1.0, 0.2, 30000, seed=6)])
    assert st2.stationary and st2.verdict.startswith("stationary")
    assert st2.adf_stride == 2  # 30000 samples: ADF on every 2nd


def test_innovations_are_white_for_the_right_model_only():
    y = ar_plus_white([1.2, -0.5], 1.0, 1.0, 40000, seed=7)
    f = fit.fit_ar_white([y], 3)
    nu = fit.innovations(y, f.coeffs, f.noise_var, f.meas_var)
    assert abs(np.var(nu) - 1.0) < 0.03
    assert fit.ljung_box([nu], 20, 2).white
    wrong = fit.innovations(y, [0.6], 1.0, 0.0)
    lb = fit.ljung_box([wrong], 20, 1)
    assert not lb.white and lb.p_value < 1e-6


def test_ljung_box_matches_statsmodels():
    x = ar_plus_white([0.3], 1.0, 0.5, 3000, seed=8)
    ours = fit.ljung_box([x], 15, 0)
    ref = acorr_ljungbox(x, lags=[15])
    np.testing.assert_allclose(ours.statistic, ref["lb_stat"].iloc[0], rtol=1e-10)
    np.testing.assert_allclose(ours.p_value, ref["lb_pvalue"].iloc[0], rtol=1e-8)


def test_pacf_of_an_ar2_cuts_off():
    y = ar_plus_white([0.6, 0.2], 1.0, 0.0, 50000, seed=9)
    rho, _ = fit.pooled_acf([y], 10)
    pacf = fit.pacf_from_acf(rho)
    assert pacf[0] == 1.0
    assert abs(pacf[2] - 0.2) < 0.02
    assert np.all(np.abs(pacf[3:]) < 4 / np.sqrt(y.size))


def test_binned_whittle_keeps_likelihood_differences():
    y = ar_plus_white([1.2, -0.5], 1.0, 0.5, 200_000, seed=11)
    full = fit.Periodograms.of([y], 3, max_entries=1 << 30)
    binned = fit.Periodograms.of([y], 3)
    assert binned.weight[0] == 3 and abs(binned.n_freq - full.n_freq) <= 3
    right = ((1.2, -0.5), 1.0, 0.5)
    wrong = ((0.7,), 2.0, 0.3)
    d_full = fit.whittle_m2loglik(full, *wrong) - fit.whittle_m2loglik(full, *right)
    d_binned = fit.whittle_m2loglik(binned, *wrong) - fit.whittle_m2loglik(binned, *right)
    assert d_full > 1000 and abs(d_binned / d_full - 1) < 0.01
