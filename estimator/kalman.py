"""Per-axis Kalman filters on the AR gyro-error model (paper eqs. 20–32), built on filterpy.

Two designs share one shape: state x (n,), transition F (n, n), measurement row
H (1, n), process noise Q_k = Q_const + Q_rate·Δt_k, measurement variance R,
start X₀, P₀, and the row ``out`` that turns the state into the filtered rate.
The equations are the paper's (eqs. 27–32), which are filterpy's::

    x⁻ = F x,   P⁻ = F P Fᵀ + Q_k                                (eqs. 27–28)
    K  = P⁻Hᵀ (H P⁻ Hᵀ + R)⁻¹                                      (eq. 29)
    x  = x⁻ + K (z − H x⁻),   P = (I − KH) P⁻ (Joseph form)       (eqs. 30–32)

* :func:`paper_literal` — exactly the paper: x = [e_k, e_{k−1}, …], z = the
  bias-corrected gyro, output H x̂. Its tunings are unitless numbers that the
  paper applied to rates in °/s, so this filter runs in °/s. For a turning
  gyro its gain for a constant rate is far below one (the AR dynamics pull the
  estimate toward zero): :func:`dc_gain` quantifies it.
* :func:`rate_augmented` — mavatt's ``paper`` mode: x = [ω, e_k, …, e_{k−p+1}],
  ω a random walk (the true rate), z = ω + e_k + v_k. In steady state a constant
  rate passes with gain exactly one (the innovation must vanish, so ê → 0 and
  ω̂ → z), while the AR error and the white noise are filtered out.

:class:`AxisFilter` is the online (sample-by-sample) filter on filterpy, the reference;
:class:`BatchFilter` is the same recursion for all axes at once, compiled, with its state
(x (A, n), P (A, n, n)) kept in arrays so that it can be fed chunk after chunk (one sample or a
whole log); :func:`run_batch` runs one such filter over a whole series. filterpy and scipy are
imported only where used (their import costs ≈ 1 s of start-up that the compiled path does not need).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator.ar_model import GyroAxisModel, companion, stationary_covariance, stationary_variance

RAD_S_TO_DEG_S = float(np.rad2deg(1.0))


@dataclass(frozen=True)
class PaperTuning:
    """The paper's filter tuning (section 3): Q = diag(q_first, q_rest, …), R = r, unitless, in °/s."""

    name: str
    q_first: float
    q_rest: float
    r: float


STATIC_TUNING = PaperTuning("static", q_first=1.0, q_rest=0.0, r=1.0)
DYNAMIC_TUNING = PaperTuning("dynamic", q_first=1.0, q_rest=1.0, r=20.0)
PAPER_TUNINGS = {t.name: t for t in (STATIC_TUNING, DYNAMIC_TUNING)}


@dataclass(frozen=True)
class FilterDesign:
    """A linear Kalman filter for one axis; units: z is rad/s × ``scale``."""

    f: NDArray[np.float64]
    h: NDArray[np.float64]
    q_const: NDArray[np.float64]
    q_rate: NDArray[np.float64]
    r: float
    x0: NDArray[np.float64]
    p0: NDArray[np.float64]
    out: NDArray[np.float64]
    scale: float = 1.0
    # Start from the steady-state covariance for the first sample's Δt instead of p0, so the
    # filter is time-invariant from its first sample (see :func:`steady_state_covariance`).
    steady_start: bool = False

    @property
    def dim(self) -> int:
        return self.f.shape[0]

    def q(self, dt_s: float) -> NDArray[np.float64]:
        return self.q_const + self.q_rate * dt_s


def paper_literal(coeffs: ArrayLike, tuning: PaperTuning = DYNAMIC_TUNING) -> FilterDesign:
    """The paper's filter (eqs. 20–32) with X₀ = 0, P₀ = I, in °/s."""
    f = companion(coeffs)
    n = f.shape[0]
    h = np.zeros((1, n))
    h[0, 0] = 1.0
    q = np.diag([tuning.q_first] + [tuning.q_rest] * (n - 1))
    return FilterDesign(
        f=f, h=h, q_const=q, q_rate=np.zeros((n, n)), r=tuning.r,
        x0=np.zeros(n), p0=np.eye(n), out=h[0].copy(), scale=RAD_S_TO_DEG_S,
    )


# Rate random walk of the true rate in paper mode: the turn-rate change the filter
# expects, as a density (rad/s per √s). With the default gyro model at 200 Hz it
# gives a steady-state rate gain ≈ 0.3 (a ≈ 15 ms time constant).
DEFAULT_RATE_WALK_RAD_S_SQRT_S = 0.003
# Initial rate uncertainty: the paper's P₀ = I in (°/s)².
DEFAULT_RATE_P0 = float(np.deg2rad(1.0) ** 2)


def rate_augmented(
    model: GyroAxisModel,
    rate_walk_rad_s_sqrt_s: float = DEFAULT_RATE_WALK_RAD_S_SQRT_S,
    rate_p0: float = DEFAULT_RATE_P0,
) -> FilterDesign:
    """Paper mode's filter: state [ω, e_k … e_{k−p+1}], in rad/s.

    It starts in steady state (``steady_start``): a linear time-invariant filter
    with unit DC gain passes the *integral* of its input unchanged (∫ω̂ = H(0)·∫z),
    so the angle turned between two rests is kept exactly even when the turn
    begins at the first filtered sample; a transient gain sequence from P₀ would
    lose part of it. ``p0`` (the AR part at its stationary covariance, ω at
    ``rate_p0``) is the fallback when no steady state exists.
    """
    ar = companion(model.ar)
    p = ar.shape[0]
    n = p + 1
    f = np.zeros((n, n))
    f[0, 0] = 1.0
    f[1:, 1:] = ar
    h = np.zeros((1, n))
    h[0, 0] = h[0, 1] = 1.0
    q_const = np.zeros((n, n))
    q_const[1, 1] = model.noise_var
    q_rate = np.zeros((n, n))
    q_rate[0, 0] = rate_walk_rad_s_sqrt_s**2
    p0 = np.zeros((n, n))
    p0[0, 0] = rate_p0
    p0[1:, 1:] = stationary_covariance(model.ar, model.noise_var)
    out = np.zeros(n)
    out[0] = 1.0
    return FilterDesign(
        f=f, h=h, q_const=q_const, q_rate=q_rate, r=model.meas_var,
        x0=np.zeros(n), p0=p0, out=out, steady_start=True,
    )


class AxisFilter:
    """Online filter of one gyro axis on filterpy's :class:`KalmanFilter`."""

    def __init__(self, design: FilterDesign) -> None:
        from filterpy.kalman import KalmanFilter  # lazy: filterpy pulls in scipy.stats (≈ 1 s)

        self.design = design
        self._started = False
        kf = KalmanFilter(dim_x=design.dim, dim_z=1)
        kf.F = design.f.copy()
        kf.H = design.h.copy()
        kf.R = np.array([[design.r]])
        kf.x = design.x0.reshape(-1, 1).copy()
        kf.P = design.p0.copy()
        self._kf = kf
        self.innovation = 0.0

    def step(self, z_rad_s: float, dt_s: float) -> float:
        """Filter one measurement (rad/s) taken Δt after the previous; returns the filtered rate."""
        d = self.design
        if not self._started:
            self._started = True
            if d.steady_start:
                self._kf.P = steady_state_covariance(d, dt_s)
        self._kf.predict(Q=d.q(dt_s))
        self._kf.update(np.array([[z_rad_s * d.scale]]))
        self.innovation = float(self._kf.y[0, 0]) / d.scale
        return float(d.out @ self._kf.x[:, 0]) / d.scale

    @property
    def state(self) -> NDArray[np.float64]:
        return self._kf.x[:, 0].copy()


class BatchFilter:
    """The recursion of :class:`AxisFilter` for A axes at once, compiled (:func:`_kalman_kernel`),
    with its state in arrays that each :meth:`run` advances in place.

    ``designs``: one per axis, of one dimension n. State: x (A, n) from the designs' x₀, and
    P (A, n, n), set at the first sample: the steady-state covariance for that sample's Δt
    (:func:`steady_state_covariance`) for ``steady_start`` designs, else p₀ — as
    :class:`AxisFilter` does. Feeding a series in chunks gives the same numbers, bit for bit,
    as feeding it whole.
    """

    def __init__(self, designs: list[FilterDesign]) -> None:
        if len({d.dim for d in designs}) > 1:
            raise ValueError("all axes need filters of one dimension")
        self.designs = list(designs)
        self.f = np.ascontiguousarray(np.stack([d.f for d in designs]), dtype=np.float64)
        self.h = np.ascontiguousarray(np.stack([d.h[0] for d in designs]), dtype=np.float64)
        self.out_row = np.ascontiguousarray(np.stack([d.out for d in designs]), dtype=np.float64)
        self.r = np.array([d.r for d in designs], dtype=np.float64)
        self.q_const = np.ascontiguousarray(np.stack([d.q_const for d in designs]), dtype=np.float64)
        self.q_rate = np.ascontiguousarray(np.stack([d.q_rate for d in designs]), dtype=np.float64)
        self.scale = np.array([d.scale for d in designs], dtype=np.float64)
        self.x = np.ascontiguousarray(np.stack([d.x0 for d in designs]), dtype=np.float64)
        self.p: NDArray[np.float64] | None = None  # set at the first sample

    @property
    def axes(self) -> int:
        return len(self.designs)

    def run(self, z_rad_s: ArrayLike, dt_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Filter the next N measurements ``z_rad_s`` (N, A) taken ``dt_s`` (N,) after their
        previous ones. Returns (filtered rates (N, A), innovations (N, A)) in rad/s."""
        z = np.ascontiguousarray(z_rad_s, dtype=np.float64)
        dt = np.ascontiguousarray(dt_s, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != self.axes or dt.shape != (z.shape[0],):
            raise ValueError("z must be (N, axes) and dt (N,)")
        rates = np.empty_like(z)
        innov = np.empty_like(z)
        self.run_into(z, dt, rates, innov)
        return rates, innov

    def run_into(self, z: NDArray[np.float64], dt: NDArray[np.float64], rates: NDArray[np.float64],
                 innov: NDArray[np.float64]) -> None:
        """:meth:`run` writing into ``rates`` and ``innov`` (N, A); no checks: every array
        C-contiguous float64 of the right shape (the estimator's per-sample path)."""
        if self.p is None:
            if dt.size == 0:
                return
            self.p = np.ascontiguousarray(np.stack(
                [steady_state_covariance(d, dt[0]) if d.steady_start else d.p0 for d in self.designs]),
                dtype=np.float64)
        _kalman_kernel(self.f, self.h, self.out_row, self.r, self.q_const, self.q_rate, self.scale, self.x, self.p,
                       z, dt, rates, innov)


def run_batch(
    designs: list[FilterDesign], z_rad_s: ArrayLike, dt_s: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The recursion of :class:`AxisFilter` for all axes over arrays, in one compiled loop
    (a new :class:`BatchFilter`; the online filter is filterpy's, and a test holds the two
    to 1e-12).

    ``designs``: one per axis (same dimension); ``z_rad_s`` (N, A); ``dt_s`` (N,).
    Returns (filtered rates (N, A), innovations (N, A)) in rad/s.
    """
    return BatchFilter(designs).run(z_rad_s, dt_s)


@numba.njit(cache=True, nogil=True)
def _kalman_kernel(f, h, out_row, r, q_const, q_rate, scale, x, p, z, dt, rates, innov):  # pragma: no cover
    """The recursion of :class:`BatchFilter` per axis ``a`` and sample ``k`` (eqs. 27–32), on the
    measurement in the filter's units z_k·scale_a; outputs are divided by scale_a back to rad/s::

        x⁻ = F x;  P⁻ = F P Fᵀ + Q_const + Q_rate·Δt_k;  s = h·P⁻h + r;  K = P⁻h / s
        y = z_k − h·x⁻;  x = x⁻ + K y;  P = (I − K hᵀ) P⁻ (I − K hᵀ)ᵀ + K Kᵀ r   (Joseph form,
        expanded: P⁻ − K(P⁻h)ᵀ − (P⁻h)Kᵀ + s K Kᵀ with s = hᵀP⁻h + r, P⁻ symmetric)

    ``x`` (A, n) and ``p`` (A, n, n) are updated in place; outputs ``out_row``·x and y.
    """
    n_axes, dim = x.shape
    fp = np.empty((dim, dim))
    pp = np.empty((dim, dim))
    xp = np.empty(dim)
    ph = np.empty(dim)
    gain = np.empty(dim)
    for a in range(n_axes):
        fa = f[a]
        ha = h[a]
        pa = p[a]
        xa = x[a]
        for k in range(dt.size):
            for i in range(dim):
                acc = 0.0
                for j in range(dim):
                    acc += fa[i, j] * xa[j]
                xp[i] = acc
            for i in range(dim):
                for j in range(dim):
                    acc = 0.0
                    for m in range(dim):
                        acc += fa[i, m] * pa[m, j]
                    fp[i, j] = acc
            for i in range(dim):
                for j in range(dim):
                    acc = 0.0
                    for m in range(dim):
                        acc += fp[i, m] * fa[j, m]
                    pp[i, j] = acc + q_const[a, i, j] + q_rate[a, i, j] * dt[k]
            hx = 0.0
            for i in range(dim):
                acc = 0.0
                for j in range(dim):
                    acc += pp[i, j] * ha[j]
                ph[i] = acc
                hx += ha[i] * xp[i]
            hph = 0.0
            for i in range(dim):
                hph += ha[i] * ph[i]
            s = hph + r[a]
            y = z[k, a] * scale[a] - hx
            for i in range(dim):
                gain[i] = ph[i] / s
                xa[i] = xp[i] + gain[i] * y
            # Joseph form (I − K hᵀ) P⁻ (I − K hᵀ)ᵀ + K Kᵀ r expanded for the symmetric P⁻:
            # P⁻ − K (P⁻h)ᵀ − (P⁻h) Kᵀ + (hᵀP⁻h + r) K Kᵀ, O(n²) instead of O(n³).
            for i in range(dim):
                for j in range(dim):
                    pa[i, j] = pp[i, j] - gain[i] * ph[j] - ph[i] * gain[j] + s * gain[i] * gain[j]
            out = 0.0
            for i in range(dim):
                out += out_row[a, i] * xa[i]
            rates[k, a] = out / scale[a]
            innov[k, a] = y / scale[a]


def steady_state_covariance(design: FilterDesign, dt_s: float) -> NDArray[np.float64]:
    """Posterior covariance (n, n) the filter converges to at a constant Δt.

    Solves the discrete algebraic Riccati equation for the prior covariance P⁻ and
    applies one measurement update; falls back to ``p0`` when it has no solution
    (e.g. no process noise on the rate).
    """
    from scipy.linalg import solve_discrete_are  # lazy: scipy.linalg costs ≈ 0.2 s to import

    h = design.h
    try:
        prior = solve_discrete_are(design.f.T, h.T, design.q(dt_s), np.array([[design.r]]))
    except (np.linalg.LinAlgError, ValueError):
        return design.p0.copy()
    gain = prior @ h.T / float((h @ prior @ h.T)[0, 0] + design.r)
    post = (np.eye(design.dim) - gain @ h) @ prior
    return 0.5 * (post + post.T)


def steady_state_gain(design: FilterDesign, dt_s: float, iterations: int = 20000) -> NDArray[np.float64]:
    """The Kalman gain (n,) the filter converges to at a constant Δt (iterated Riccati recursion)."""
    p = design.p0.copy()
    h = design.h
    gain = np.zeros(design.dim)
    for _ in range(iterations):
        p_pred = design.f @ p @ design.f.T + design.q(dt_s)
        s = float((h @ p_pred @ h.T)[0, 0]) + design.r
        new_gain = (p_pred @ h.T)[:, 0] / s
        p = (np.eye(design.dim) - np.outer(new_gain, h[0])) @ p_pred
        if np.allclose(new_gain, gain, rtol=0, atol=1e-15):
            return new_gain
        gain = new_gain
    return gain


def dc_gain(design: FilterDesign, dt_s: float) -> float:
    """Steady-state gain of the filter from a constant measurement to its output.

    The steady-state filter is x_k = A x_{k−1} + K z_k with A = (I − K H) F; for a
    constant z its fixed point is x = (I − A)⁻¹ K z, and the output is ``out``·x.
    """
    gain = steady_state_gain(design, dt_s)
    a = (np.eye(design.dim) - np.outer(gain, design.h[0])) @ design.f
    x = np.linalg.solve(np.eye(design.dim) - a, gain)
    return float(design.out @ x)


def stationary_error_variance(model: GyroAxisModel) -> float:
    """Variance of the raw gyro error at rest: the AR process plus the white measurement noise."""
    return stationary_variance(model.ar, model.noise_var) + model.meas_var
