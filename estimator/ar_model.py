"""Time-series model of the gyro error: AR(p) by least squares and its state-space form.

Paper §2 (eqs. 12–17): with the bias and trend removed, the gyro error e_k of one
axis is modelled as

    e_k = φ1·e_{k−1} + … + φp·e_{k−p} + w_k,      w_k white, variance σ_w²   (eq. 12)

Stacking k = p … N−1 gives Y = Xφ + W with rows X_k = [e_{k−1} … e_{k−p}], and
the least-squares estimate is

    φ = (XᵀX)⁻¹ XᵀY                                                         (eq. 17)

The order is chosen by an information criterion over p = 1 … p_max, every order
fitted on the same sample (k ≥ p_max) so that the criteria are comparable.

State-space form (eqs. 20–26): x_k = [e_k, e_{k−1}, …, e_{k−p+1}]ᵀ,
x_k = F x_{k−1} + G w_k, z_k = H x_k + v_k with F the companion matrix of φ,
G = [1, 0, …]ᵀ and H = [1, 0, …].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

# The paper's MPU-9250 roll axis (section 2): AR(2), bias −0.0186 °/s.
PAPER_AR_COEFFS = (0.1850, 0.0798)
PAPER_BIAS_RAD_S = float(np.deg2rad(-0.0186))


@dataclass(frozen=True)
class GyroAxisModel:
    """Error model of one gyro axis, the calibration file's ``[gyro.x|y|z]``.

    bias_rad_s: constant offset (rad/s); only a prior, re-estimated at start-up rest.
    ar: φ1 … φp of the AR error process (dimensionless, at the calibration's sample rate).
    noise_var: variance of the AR driving noise w_k, (rad/s)².
    meas_var: variance of the white measurement noise v_k, (rad/s)².
    """

    bias_rad_s: float = 0.0
    ar: tuple[float, ...] = PAPER_AR_COEFFS
    # Defaults: an MPU-9250-class gyro behind a ~20 Hz filter at 100–400 Hz (σ ≈ 0.04 °/s).
    noise_var: float = 1.2e-7
    meas_var: float = 3.4e-7

    def __post_init__(self) -> None:
        if len(self.ar) < 1:
            raise ValueError("an AR model needs at least one coefficient")
        if not is_stationary(self.ar):
            raise ValueError(
                f"AR coefficients {self.ar} are not stationary (a root on or outside the unit circle)"
            )
        if self.noise_var < 0 or self.meas_var < 0:
            raise ValueError("noise variances must be non-negative")


@dataclass(frozen=True)
class ArFit:
    """A least-squares AR(p) fit. ``coeffs`` φ1…φp; ``noise_var`` σ̂_w² = RSS/(n − p)."""

    coeffs: NDArray[np.float64]
    stderr: NDArray[np.float64]
    noise_var: float
    n_obs: int
    aic: float
    bic: float
    residuals: NDArray[np.float64] = field(repr=False)

    @property
    def order(self) -> int:
        return int(self.coeffs.size)


def lag_matrix(
    e: ArrayLike, order: int, start: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(X, Y) of eq. 17: rows X_k = [e_{k−1} … e_{k−p}], Y_k = e_k for k = start … N−1 (start ≥ p)."""
    e = np.asarray(e, dtype=float)
    start = order if start is None else start
    if start < order:
        raise ValueError("start must be at least the order")
    n = e.size - start
    if n <= order:
        raise ValueError(f"{e.size} samples are too few for AR({order})")
    x = np.column_stack([e[start - i : start - i + n] for i in range(1, order + 1)])
    return x, e[start:]


def fit_least_squares(e: ArrayLike, order: int, start: int | None = None) -> ArFit:
    """AR(``order``) of a zero-mean series (N,) by the paper's least squares, eq. 17.

    The information criteria use the Gaussian log-likelihood of the n = N − start
    residuals: AIC = n·ln σ̂² + 2p, BIC = n·ln σ̂² + p·ln n (σ̂² = RSS/n here).
    """
    x, y = lag_matrix(e, order, start)
    xtx = x.T @ x
    phi = np.linalg.solve(xtx, x.T @ y)  # eq. 17: φ = (XᵀX)⁻¹XᵀY
    resid = y - x @ phi
    n = y.size
    rss = float(resid @ resid)
    sigma2 = rss / (n - order)
    stderr = np.sqrt(sigma2 * np.diag(np.linalg.inv(xtx)))
    mle_var = rss / n
    return ArFit(
        coeffs=phi,
        stderr=stderr,
        noise_var=sigma2,
        n_obs=n,
        aic=n * np.log(mle_var) + 2 * order,
        bic=n * np.log(mle_var) + order * np.log(n),
        residuals=resid,
    )


def select_order(e: ArrayLike, max_order: int, criterion: str = "bic") -> tuple[ArFit, list[ArFit]]:
    """Fit AR(1) … AR(max_order) on the same sample and return (the best by ``criterion``, all fits)."""
    if criterion not in ("aic", "bic"):
        raise ValueError(f"criterion must be 'aic' or 'bic', not {criterion!r}")
    fits = [fit_least_squares(e, p, start=max_order) for p in range(1, max_order + 1)]
    best = min(fits, key=lambda f: getattr(f, criterion))
    return fit_least_squares(e, best.order), fits


def companion(coeffs: ArrayLike) -> NDArray[np.float64]:
    """Transition matrix F (p, p) of the state-space form (eqs. 20–22)."""
    phi = np.atleast_1d(np.asarray(coeffs, dtype=float))
    p = phi.size
    f = np.zeros((p, p))
    f[0, :] = phi
    f[1:, :-1] = np.eye(p - 1)
    return f


def state_space(coeffs: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(F, G, H) of eqs. 20–26: x_k = F x_{k−1} + G w_k, z_k = H x_k + v_k."""
    f = companion(coeffs)
    p = f.shape[0]
    g = np.zeros((p, 1))
    g[0, 0] = 1.0
    h = np.zeros((1, p))
    h[0, 0] = 1.0
    return f, g, h


def is_stationary(coeffs: ArrayLike) -> bool:
    """True when every eigenvalue of the companion matrix lies strictly inside the unit circle."""
    return bool(np.all(np.abs(np.linalg.eigvals(companion(coeffs))) < 1.0))


def stationary_covariance(coeffs: ArrayLike, noise_var: float) -> NDArray[np.float64]:
    """Covariance (p, p) of the stationary state x_k: solves P = F P Fᵀ + G σ² Gᵀ (discrete Lyapunov)."""
    f, g, _ = state_space(coeffs)
    from scipy.linalg import solve_discrete_lyapunov  # lazy: scipy.linalg costs ≈ 0.1–0.2 s to import

    return solve_discrete_lyapunov(f, noise_var * (g @ g.T))


def stationary_variance(coeffs: ArrayLike, noise_var: float) -> float:
    """Variance of the stationary AR process e_k."""
    return float(stationary_covariance(coeffs, noise_var)[0, 0])
