"""The gyro error model of one axis from its bias-, trend- and line-free rest data (paper §2).

Model. The rest residual z_k of one axis is an AR(p) error plus white measurement noise,
exactly the state-space model the paper-mode Kalman filter uses (``estimator.kalman``):

    e_k = φ1·e_{k−1} + … + φp·e_{k−p} + w_k,   Var w = Q   (``noise_var``, eq. 12)
    z_k = e_k + v_k,                          Var v = R   (``meas_var``)

**Coefficients: eq. 17, bias-compensated.** With X, Y the lag matrices of eq. 17
(``estimator.ar_model.lag_matrix``, stacked over segments), E[XᵀX]/n = Γ_e + R·I and
E[XᵀY]/n = γ_e, because v_k reaches the regressors but not the past of Y. The paper's
φ = (XᵀX)⁻¹XᵀY therefore shrinks toward zero by the white noise share (for AR(1) by
γ_e(0)/(γ_e(0) + R)). The fit removes that bias (bias-compensated least squares, Zheng,
"Autoregressive parameter estimation from noisy data", IEEE TCAS-II 47(1), 2000):

    φ(R) = (XᵀX − n·R·I)⁻¹ XᵀY                           (eq. 17 for R = 0)

and R is the fixed point R = R̂(φ(R)): at the true φ the residual ε_k = z_k − Σφ_i z_{k−i}
= w_k + v_k − Σφ_i v_{k−i} is MA(p) with lag-j covariances c_j = R·a_j, a_j = Σ_b φ̃_b φ̃_{b+j}
(φ̃ = [1, −φ1 … −φp]), j = 1…p, so R̂ = Σ a_j c_j / Σ a_j². The root is searched upward
from R = 0 while XᵀX − nRI stays positive definite and φ(R) stationary; when the
residual shows no MA structure (R̂(φ_LS) ≤ 0) R = 0 and φ is the paper's eq. 17 exactly.
Then Q = c_0 − R·Σφ̃_b². Every order uses the same sample (k ≥ 2·max_order in each
segment), as :func:`estimator.ar_model.select_order` does.

**Standard errors**: the estimator is a smooth function of the sample autocovariances
γ̂(0…2p); its covariance is J·C·Jᵀ with J the numerical Jacobian and C Bartlett's
covariance of γ̂ for a Gaussian process, n·Cov(γ̂_h, γ̂_k) = (1/π)∫_{−π}^{π} S(ω)² cos hω
cos kω dω, evaluated with the fitted model's spectrum S(ω) = Q/|1 − Σφ_i e^{−iωi}|² + R.
For R = 0 this is the usual least-squares standard error; when the AR part is close to
white noise, Q and R cannot be told apart and the errors say so.

**Order**: AIC/BIC of the AR(p)+white model (k = p + 2 parameters) from Whittle's
likelihood, −2 ln L ≈ 2 Σ_j [ln S(ω_j) + I(ω_j)/S(ω_j)] over the Fourier frequencies of
each segment, I the periodogram, maximized (as a criterion needs) by Fisher scoring from
the least-squares estimate; the estimate reported stays the least-squares one. The
paper's AR(p) criteria (eq. 17 without the white part, ``ar_model``'s convention) are in
the table too; they pick too high an order when
the data carry white noise (an AR(p) plus white noise is an ARMA(p, p)).

**Whiteness**: the innovations of the fitted model's steady-state Kalman filter (for
R = 0 exactly the AR residual) go through the Ljung–Box test (statistic computed from an
FFT autocorrelation: statsmodels' ``acorr_ljungbox`` takes minutes on 10⁶ samples).

**Stationarity**: ADF (H0 unit root) and KPSS (H0 level-stationary), statsmodels, on the
residual: stationary when ADF rejects and KPSS does not, at ``alpha``.

Low-pass note: an autopilot's gyro low-pass (ArduPilot INS_GYRO_FILTER, 20 Hz) colours
both the AR drift and the white noise. The data are then an ARMA process whose AR part
is mostly the filter's poles: the fit picks a higher order, coefficients near the
filter's denominator, and R ≈ the white part added after the filter (quantization). That
is the right model of the *reported* gyro — the filter in ``replay``/``serve`` sees the
same filtered data — but it is not the sensor's own AR drift.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import linalg, optimize, signal, stats
from statsmodels.tsa.stattools import acf, adfuller, kpss, levinson_durbin

from calib.errors import CalibrationError
from estimator.ar_model import companion, is_stationary, lag_matrix

ADF_MAX_SAMPLES = 20000
BARTLETT_GRID = 1 << 16


# --------------------------------------------------------------------------- moments
@dataclass(frozen=True, eq=False)
class LagGram:
    """G (L+1, L+1): mean of z_k z_kᵀ over the lag vectors z_k = [y_k, y_{k−1}, …, y_{k−L}], k ≥ L in
    each segment; ``n_obs`` the number of such k over all segments."""

    g: NDArray[np.float64]
    n_obs: int

    @property
    def max_lag(self) -> int:
        return self.g.shape[0] - 1

    def autocov(self) -> NDArray[np.float64]:
        """γ̂(0…L): the means of G's diagonals (a Toeplitz approximation)."""
        lags = self.max_lag + 1
        return np.array([np.mean(np.diag(self.g, h)) for h in range(lags)])


def lag_gram(segments: list[ArrayLike], max_lag: int) -> LagGram:
    """The moments of eq. 17 for every order up to ``max_lag // 2``, over all segments."""
    total = np.zeros((max_lag + 1, max_lag + 1))
    n = 0
    for s in segments:
        s = np.asarray(s, dtype=float)
        if s.size <= 2 * max_lag + 1:
            continue
        x, y = lag_matrix(s, max_lag)  # rows [e_{k−1} … e_{k−L}], Y = e_k
        z = np.column_stack((y, x))
        total += z.T @ z
        n += y.size
    if n == 0:
        raise CalibrationError(f"segments too short for lags up to {max_lag}")
    return LagGram(total / n, n)


def toeplitz_gram(gamma: ArrayLike) -> LagGram:
    """A :class:`LagGram` of a stationary process with autocovariances γ(0…L)."""
    g = np.asarray(gamma, dtype=float)
    return LagGram(linalg.toeplitz(g), 0)


# --------------------------------------------------------------------------- estimator
@dataclass(frozen=True)
class BclsEstimate:
    """φ (p,), Q, R of the AR(p)+white model; ``status`` tells how R was found."""

    coeffs: tuple[float, ...]
    noise_var: float
    meas_var: float
    status: str  # "compensated", "no white noise (R = 0)", "not separable (R = 0)"


def _residual_moments(g: NDArray[np.float64], phi: NDArray[np.float64]) -> tuple[NDArray, NDArray]:
    """(c_0…c_p, a_0…a_p): residual autocovariances and their R-coefficients (module docstring)."""
    p = phi.size
    t = np.concatenate(([1.0], -phi))
    c = np.array([t @ g[0:p + 1, j:j + p + 1] @ t for j in range(p + 1)])
    a = np.array([float(np.dot(t[:p + 1 - j], t[j:])) for j in range(p + 1)])
    return c, a


def plain_least_squares(gram: LagGram, order: int) -> tuple[NDArray[np.float64], float]:
    """The paper's eq. 17 from the moments: φ = (XᵀX)⁻¹XᵀY and RSS/n."""
    g = gram.g
    phi = np.linalg.solve(g[1:order + 1, 1:order + 1], g[1:order + 1, 0])
    return phi, float(g[0, 0] - phi @ g[1:order + 1, 0])


def bcls(gram: LagGram, order: int, grid: int = 64, allow_negative: bool = False) -> BclsEstimate:
    """Bias-compensated eq. 17 (module docstring) at ``order`` (needs gram.max_lag ≥ 2·order).

    ``allow_negative``: when the residual shows no white noise, follow the fixed point to a
    negative R instead of stopping at 0 — not a model, but the smooth continuation of the
    estimator through R = 0 that its standard errors are derived from.
    """
    p = order
    if gram.max_lag < 2 * p:
        raise ValueError("the lag Gram matrix must reach lag 2·order")
    g = gram.g
    g11 = g[1:p + 1, 1:p + 1]
    g10 = g[1:p + 1, 0]
    eye = np.eye(p)

    def phi_of(r: float) -> NDArray[np.float64]:
        return np.linalg.solve(g11 - r * eye, g10)

    def valid(phi: NDArray[np.float64], r: float) -> bool:
        c, a = _residual_moments(g, phi)
        return bool(np.all(np.isfinite(phi))) and is_stationary(phi) and c[0] - r * a[0] > 0

    def excess(r: float) -> float:
        c, a = _residual_moments(g, phi_of(r))
        return float(a[1:] @ c[1:] / (a[1:] @ a[1:])) - r

    def estimate(r: float, status: str) -> BclsEstimate:
        phi = phi_of(r)
        c, a = _residual_moments(g, phi)
        return BclsEstimate(tuple(float(v) for v in phi), float(c[0] - r * a[0]), float(r), status)

    phi0 = phi_of(0.0)
    if not valid(phi0, 0.0):
        raise CalibrationError(f"the least-squares AR({p}) fit is not stationary")
    lam = float(np.linalg.eigvalsh(g11)[0])
    if excess(0.0) <= 0.0:
        if allow_negative:
            rs = -lam * np.arange(1, grid + 1) / grid
            prev = 0.0
            for r in rs.tolist():
                if excess(r) > 0.0:
                    root = optimize.brentq(excess, r, prev, xtol=1e-14 * lam, rtol=1e-12)
                    return estimate(root, "no white noise (R = 0)")
                prev = r
        return estimate(0.0, "no white noise (R = 0)")
    rs = lam * 0.999 * np.arange(1, grid + 1) / grid
    prev = 0.0
    for r in rs.tolist():
        if not valid(phi_of(r), r):
            break
        if excess(r) <= 0.0:
            root = optimize.brentq(excess, prev, r, xtol=1e-14 * lam, rtol=1e-12)
            if valid(phi_of(root), root):
                return estimate(root, "compensated")
            break
        prev = r
    return estimate(0.0, "not separable (R = 0)")


def model_spectrum(coeffs: ArrayLike, noise_var: float, meas_var: float, omega: ArrayLike) -> NDArray[np.float64]:
    """S(ω) = Q/|1 − Σφ_i e^{−iωi}|² + R at ω (rad/sample), so that γ(0) = (1/2π)∫S over (−π, π]."""
    phi = np.atleast_1d(np.asarray(coeffs, dtype=float))
    w = np.asarray(omega, dtype=float)
    a = 1.0 - np.exp(-1j * np.outer(w, np.arange(1, phi.size + 1))) @ phi
    return noise_var / np.abs(a) ** 2 + meas_var


def bartlett_cov(coeffs: ArrayLike, noise_var: float, meas_var: float, max_lag: int, n: int,
                 grid: int = BARTLETT_GRID) -> NDArray[np.float64]:
    """Covariance (L+1, L+1) of the sample autocovariances γ̂(0…L) of n samples (module docstring)."""
    w = np.pi * (np.arange(grid) + 0.5) / grid
    s2 = model_spectrum(coeffs, noise_var, meas_var, w) ** 2
    cos = np.cos(np.outer(np.arange(max_lag + 1), w))
    return 2.0 * (cos * s2) @ cos.T / grid / n


def bcls_stderr(gram: LagGram, order: int, est: BclsEstimate) -> tuple[NDArray[np.float64], float, float]:
    """Standard errors of (φ, Q, R) by the delta method on γ̂(0…2p) (module docstring).

    At R = 0 the Jacobian is that of the estimator continued through 0 (``allow_negative``),
    so that R's error says how much white noise could hide there."""
    lags = 2 * order
    gamma = gram.autocov()[: lags + 1]

    def theta(gm: NDArray[np.float64]) -> NDArray[np.float64]:
        e = bcls(toeplitz_gram(gm), order, allow_negative=True)
        return np.array(e.coeffs + (e.noise_var, e.meas_var))

    step = 1e-5 * gamma[0]
    jac = np.empty((order + 2, lags + 1))
    for h in range(lags + 1):
        d = np.zeros(lags + 1)
        d[h] = step
        try:
            jac[:, h] = (theta(gamma + d) - theta(gamma - d)) / (2.0 * step)
        except (CalibrationError, np.linalg.LinAlgError, ValueError):
            jac[:, h] = np.nan
    cov = jac @ bartlett_cov(est.coeffs, est.noise_var, max(est.meas_var, 0.0), lags, gram.n_obs) @ jac.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    se_r = float(se[order + 1])
    if est.meas_var == 0.0 and theta(gamma)[-1] == 0.0:
        se_r = float("nan")  # the fixed point has no continuation below 0 here: no error to give
    return se[:order], float(se[order]), se_r


# --------------------------------------------------------------------------- likelihood
@dataclass(frozen=True, eq=False)
class Periodograms:
    """Per segment: Fourier frequencies ω_j (rad/sample, 0 < ω < π) and the periodogram I(ω_j) with
    E[I] = S(ω) (|DFT|²/n)."""

    omega: tuple[NDArray[np.float64], ...]
    value: tuple[NDArray[np.float64], ...]
    basis: tuple[NDArray[np.complex128], ...]  # e^{−iωk}, k = 1…max_order, (n_freq_i, max_order)
    weight: tuple[int, ...]  # Fourier frequencies per entry (1, or B when binned)

    @classmethod
    def of(cls, segments: list[ArrayLike], max_order: int = 1, max_entries: int = 1 << 15) -> Periodograms:
        """Periodograms of the segments. Long segments are binned: B adjacent Fourier frequencies
        (B chosen so that all segments together keep about ``max_entries`` entries) are averaged
        and weighted by B — Whittle's sum with S taken constant over a bin, which is exact for a
        spectrum smooth at the scale B·fs/n (10⁻² Hz for 10 minutes at 1 kHz)."""
        segs = [np.asarray(s, dtype=float) for s in segments]
        total = sum((s.size - 1) // 2 for s in segs)
        b = max(1, total // max_entries)
        om, val, bas, wt = [], [], [], []
        for s in segs:
            n = s.size
            j = np.arange(1, (n - 1) // 2 + 1)
            w = 2.0 * np.pi * j / n
            i = np.abs(np.fft.rfft(s)[j]) ** 2 / n
            if b > 1:
                k = (j.size // b) * b
                w = w[:k].reshape(-1, b).mean(axis=1)
                i = i[:k].reshape(-1, b).mean(axis=1)
            om.append(w)
            val.append(i)
            bas.append(np.exp(-1j * np.outer(w, np.arange(1, max_order + 1))))
            wt.append(b)
        return cls(tuple(om), tuple(val), tuple(bas), tuple(wt))

    @property
    def n_freq(self) -> int:
        """Fourier frequencies represented (so 2·n_freq ≈ the number of samples)."""
        return int(sum(o.size * b for o, b in zip(self.omega, self.weight, strict=True)))


def _whittle_terms(pg: Periodograms, phi: NDArray[np.float64], q: float, r: float, gradient: bool):
    """−2 ln L, and with ``gradient`` its gradient and Fisher information in θ = (φ, Q, R)."""
    p = phi.size
    total = 0.0
    grad = np.zeros(p + 2)
    info = np.zeros((p + 2, p + 2))
    for i, e, b in zip(pg.value, pg.basis, pg.weight, strict=True):
        a = 1.0 - e[:, :p] @ phi
        a2 = (a * a.conj()).real
        s = q / a2 + r
        total += b * float(np.sum(np.log(s) + i / s))
        if gradient:
            # ∂S/∂φ_k = 2Q·Re(conj(A)·e^{−iωk})/|A|⁴, ∂S/∂Q = 1/|A|², ∂S/∂R = 1; d ln S = dS/S.
            d = np.empty((a.size, p + 2))
            d[:, :p] = 2.0 * q * (a.conj()[:, None] * e[:, :p]).real / (a2 * a2)[:, None]
            d[:, p] = 1.0 / a2
            d[:, p + 1] = 1.0
            d /= s[:, None]
            grad += 2.0 * b * (1.0 - i / s) @ d
            info += 2.0 * b * d.T @ d
    return 2.0 * total, grad, info


def whittle_m2loglik(pg: Periodograms, coeffs: ArrayLike, noise_var: float, meas_var: float) -> float:
    """−2 ln L of the AR(p)+white model by Whittle's approximation (constants dropped)."""
    return _whittle_terms(pg, np.atleast_1d(np.asarray(coeffs, dtype=float)), noise_var, meas_var, False)[0]


def whittle_maximize(pg: Periodograms, coeffs: ArrayLike, noise_var: float, meas_var: float,
                     iterations: int = 10, tol: float = 0.01) -> tuple[float, tuple[float, ...], float, float]:
    """The Whittle likelihood maximized over (φ, Q ≥ 0, R ≥ 0, φ stationary) by Fisher scoring from a
    start (the least-squares estimate), until a step gains less than ``tol`` in −2 ln L.
    Returns (−2 ln L, φ, Q, R) at the maximum found."""
    theta = np.concatenate((np.atleast_1d(np.asarray(coeffs, dtype=float)), [noise_var, max(meas_var, 0.0)]))
    p = theta.size - 2
    best, grad, info = _whittle_terms(pg, theta[:p], theta[p], theta[p + 1], True)
    for _ in range(iterations):
        try:
            step = np.linalg.solve(info, -grad)
        except np.linalg.LinAlgError:
            break
        if -0.5 * float(grad @ step) < tol:  # the gain a full step promises: below what a criterion notices
            break
        improved = False
        for _ in range(8):
            trial = theta + step
            trial[p + 1] = max(trial[p + 1], 0.0)
            if trial[p] > 0 and is_stationary(trial[:p]):
                m2 = _whittle_terms(pg, trial[:p], trial[p], trial[p + 1], False)[0]
                if m2 < best:
                    improved = True
                    break
            step *= 0.5
        if not improved:
            break
        gain = best - m2
        theta = trial
        best, grad, info = _whittle_terms(pg, theta[:p], theta[p], theta[p + 1], True)
        if gain < tol:
            break
    return best, tuple(float(v) for v in theta[:p]), float(theta[p]), float(theta[p + 1])


# --------------------------------------------------------------------------- order selection
@dataclass(frozen=True)
class OrderRow:
    """One order of the criteria table (AR(p)+white, and the paper's plain AR(p) by eq. 17)."""

    order: int
    coeffs: tuple[float, ...]
    noise_var: float
    meas_var: float
    status: str
    aic: float
    bic: float
    ls_coeffs: tuple[float, ...]
    ls_noise_var: float
    ls_aic: float
    ls_bic: float


@dataclass(frozen=True)
class AxisFit:
    """The chosen AR(p)+white model with standard errors, and the whole criteria table."""

    order: int
    coeffs: tuple[float, ...]
    coeffs_stderr: tuple[float, ...]
    noise_var: float
    noise_var_stderr: float
    meas_var: float
    meas_var_stderr: float
    status: str
    n_obs: int
    criterion: str
    order_forced: bool
    table: tuple[OrderRow, ...] = field(repr=False)

    @property
    def row(self) -> OrderRow:
        return self.table[self.order - 1]


def fit_ar_white(segments: list[ArrayLike], max_order: int, criterion: str = "bic",
                 order: int | None = None) -> AxisFit:
    """Fit AR(p)+white for p = 1…max_order, choose p by ``criterion`` (or take ``order``)."""
    if criterion not in ("aic", "bic"):
        raise ValueError("criterion must be 'aic' or 'bic'")
    if max_order < 1 or (order is not None and not 1 <= order <= max_order):
        raise ValueError("need 1 ≤ order ≤ max_order")
    segs = [np.asarray(s, dtype=float) for s in segments]
    gram = lag_gram(segs, 2 * max_order)
    pg = Periodograms.of([s for s in segs if s.size > 2 * (2 * max_order + 1)], max_order)
    n, nf = gram.n_obs, pg.n_freq
    rows = []
    for p in range(1, max_order + 1):
        est = bcls(gram, p)
        m2, *_ = whittle_maximize(pg, est.coeffs, est.noise_var, est.meas_var)
        k = p + 2
        ls_phi, rss = plain_least_squares(gram, p)
        ls_m2 = n * np.log(rss)
        rows.append(OrderRow(
            order=p, coeffs=est.coeffs, noise_var=est.noise_var, meas_var=est.meas_var, status=est.status,
            aic=m2 + 2 * k, bic=m2 + k * np.log(2 * nf),
            ls_coeffs=tuple(float(v) for v in ls_phi), ls_noise_var=rss * n / (n - p),
            ls_aic=float(ls_m2 + 2 * p), ls_bic=float(ls_m2 + p * np.log(n)),
        ))
    chosen = order if order is not None else min(rows, key=lambda r: getattr(r, criterion)).order
    row = rows[chosen - 1]
    est = BclsEstimate(row.coeffs, row.noise_var, row.meas_var, row.status)
    se_phi, se_q, se_r = bcls_stderr(gram, chosen, est)
    return AxisFit(
        order=chosen, coeffs=row.coeffs, coeffs_stderr=tuple(float(v) for v in se_phi),
        noise_var=row.noise_var, noise_var_stderr=se_q, meas_var=row.meas_var, meas_var_stderr=se_r,
        status=row.status, n_obs=n, criterion=criterion, order_forced=order is not None, table=tuple(rows),
    )


# --------------------------------------------------------------------------- diagnostics
def innovations(segment: ArrayLike, coeffs: ArrayLike, noise_var: float, meas_var: float,
                burn_in: int | None = None) -> NDArray[np.float64]:
    """Normalized innovations of the model's steady-state Kalman filter over one segment.

    x_k = F x_{k−1} + G w_k, z_k = H x_k + v_k (F the companion matrix of φ). With R = 0 the
    innovation is the AR residual z_k − Σφ_i z_{k−i}. The first ``burn_in`` values (default
    10·p + 50) are dropped.
    """
    z = np.asarray(segment, dtype=float)
    phi = np.atleast_1d(np.asarray(coeffs, dtype=float))
    p = phi.size
    burn = 10 * p + 50 if burn_in is None else burn_in
    if meas_var <= 1e-9 * noise_var:
        nu = signal.lfilter(np.concatenate(([1.0], -phi)), [1.0], z)
        return nu[max(burn, p):] / np.sqrt(noise_var)
    f = companion(phi)
    q = np.zeros((p, p))
    q[0, 0] = noise_var
    h = np.zeros((1, p))
    h[0, 0] = 1.0
    prior = linalg.solve_discrete_are(f.T, h.T, q, np.array([[meas_var]]))
    s = float(prior[0, 0] + meas_var)
    k = prior[:, :1] / s
    a = f - f @ k @ h
    num, den = signal.ss2tf(a, f @ k, -h, np.array([[1.0]]))
    nu = signal.lfilter(num[0], den, z)
    return nu[burn:] / np.sqrt(s)


@dataclass(frozen=True)
class Whiteness:
    """Ljung–Box test of the innovations: statistic, degrees of freedom, p-value, largest |ACF|."""

    lags: int
    statistic: float
    dof: int
    p_value: float
    max_abs_acf: float
    white: bool


def pooled_acf(segments: list[ArrayLike], nlags: int) -> tuple[NDArray[np.float64], int]:
    """ACF (nlags+1,) pooled over segments (autocovariances weighted by length), and the sample count."""
    total = np.zeros(nlags + 1)
    n = 0
    for s in segments:
        s = np.asarray(s, dtype=float)
        if s.size <= nlags + 1:
            continue
        total += acf(s, nlags=nlags, fft=True, adjusted=False) * np.var(s) * s.size
        n += s.size
    if n == 0:
        raise CalibrationError("segments too short for the autocorrelation")
    return total / total[0], n


def ljung_box(segments: list[ArrayLike], lags: int, model_df: int, alpha: float = 0.05) -> Whiteness:
    """Ljung–Box Q = n(n+2) Σ_{k=1..lags} ρ_k²/(n−k), χ² with lags − model_df degrees of freedom."""
    rho, n = pooled_acf(segments, lags)
    k = np.arange(1, lags + 1)
    q = float(n * (n + 2) * np.sum(rho[1:] ** 2 / (n - k)))
    dof = max(1, lags - model_df)
    pv = float(stats.chi2.sf(q, dof))
    return Whiteness(lags, q, dof, pv, float(np.max(np.abs(rho[1:]))), pv >= alpha)


@dataclass(frozen=True)
class Stationarity:
    """ADF (H0: unit root) and KPSS (H0: level-stationary) on the residual, and the verdict."""

    adf_statistic: float
    adf_p_value: float
    adf_lags: int
    adf_stride: int
    kpss_statistic: float
    kpss_p_value: float  # statsmodels' table: clipped to [0.01, 0.1]
    kpss_lags: int
    stationary: bool
    verdict: str


def stationarity(segments: list[ArrayLike], alpha: float = 0.05, adf_max_samples: int = ADF_MAX_SAMPLES,
                 adf_max_lag: int = 12) -> Stationarity:
    """ADF and KPSS (statsmodels) on the concatenated segments.

    ADF runs on every ``stride``-th sample when the data are longer than ``adf_max_samples``
    (its lag search is slow on 10⁶ samples): sub-sampling keeps a unit root a unit root and a
    stationary process stationary. KPSS uses all samples.
    """
    x = np.concatenate([np.asarray(s, dtype=float) for s in segments])
    stride = max(1, int(np.ceil(x.size / adf_max_samples)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # statsmodels' FutureWarning and KPSS's table-range warning
        adf = adfuller(x[::stride], maxlag=adf_max_lag, autolag="AIC", regression="c")
        kp = kpss(x, regression="c", nlags="auto")
    adf_p, kpss_p = float(adf[1]), float(kp[1])
    unit_root = adf_p >= alpha
    kpss_rejects = kpss_p < alpha
    if unit_root and kpss_rejects:
        verdict = "non-stationary: ADF finds a unit root and KPSS rejects stationarity"
    elif unit_root:
        verdict = "non-stationary: ADF cannot reject a unit root"
    elif kpss_rejects:
        verdict = "non-stationary: KPSS rejects level stationarity (slow wander or drift left)"
    else:
        verdict = "stationary (ADF rejects a unit root, KPSS does not reject stationarity)"
    return Stationarity(float(adf[0]), adf_p, int(adf[2]), stride, float(kp[0]), kpss_p, int(kp[2]),
                        not unit_root and not kpss_rejects, verdict)


def pacf_from_acf(rho: ArrayLike) -> NDArray[np.float64]:
    """Partial autocorrelations (nlags+1,) from an ACF by Levinson–Durbin (statsmodels)."""
    r = np.asarray(rho, dtype=float)
    _, _, pacf, _, _ = levinson_durbin(r, nlags=r.size - 1, isacov=True)
    return np.asarray(pacf, dtype=float)  # pacf[0] = 1
