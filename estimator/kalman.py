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

import math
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
    """The recursion of :class:`AxisFilter` for A axes at once, compiled (:func:`_make_kernel`),
    with its state in arrays that each :meth:`run` advances in place.

    ``designs``: one per axis, of one dimension n. State: x (A, n) from the designs' x₀, and
    P (A, n, n), set at the first sample: the steady-state covariance for that sample's Δt
    (:func:`steady_state_covariance`) for ``steady_start`` designs, else p₀ — as
    :class:`AxisFilter` does. Feeding a series in chunks gives the same numbers, bit for bit,
    as feeding it whole.

    Once the covariance recursion repeats itself bit for bit (a constant or periodic Δt), the
    kernel reuses its gains instead of recomputing them, which gives the same bits (see
    :func:`_make_kernel`); ``shortcut=False`` computes every step (the tests' reference). The
    shortcut's state (``ring``, ``ring_dt``, ``cycle_state``) is kept with x and P between runs.
    """

    def __init__(self, designs: list[FilterDesign], shortcut: bool = True) -> None:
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
        self.shortcut = shortcut
        axes, dim = self.x.shape
        self.ring = np.zeros((axes, _RING, dim + 1, dim))
        self.ring_dt = np.zeros((axes, _RING))
        self.cycle_state = np.zeros((axes, 6), dtype=np.int64)
        self.cycle_state[:, ST_DT_FREE] = [not d.q_rate.any() for d in designs]
        self._kernel = _KERNELS.get(dim, _kalman_kernel)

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
        self._kernel(self.f, self.h, self.out_row, self.r, self.q_const, self.q_rate, self.scale, self.x, self.p,
                     z, dt, rates, innov, self.ring, self.cycle_state, self.ring_dt, self.shortcut)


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


# The shortcut of the kernels: the covariance and gain sequence depends only on (P, Δt_k), so once a
# posterior P_j repeats bit for bit the posterior P_{j−q} of q ≤ _CYCLE_MAX steps before, the steps
# after it repeat steps j−q+1 … j (in turn, again and again) for as long as their Δt do. At a constant
# Δt a filter started in steady state gets there within tens of steps (the scipy solution is not the
# recursion's own fixed point to the last bit), mostly with q = 1, sometimes 2–8 (P alternating in its
# last bits); a periodic Δt (timestamps rounded to the millisecond at 400 Hz: 2, 3, 2, 3 ms …) gives a
# cycle of its period.
_CYCLE_MAX = 8
_RING = _CYCLE_MAX + 1  # posteriors P_{j−8} … P_j
# Per-axis integer state (BatchFilter.cycle_state): ring slot of the current posterior, number of
# recursion steps that led to it since the ring's last restart (at most _CYCLE_MAX counted), cycle
# period (0: no cycle, the recursion), position in the cycle, ring slot of the cycle's first step,
# and 1 if the axis has no rate-dependent process noise (Q_rate = 0; set once). Without it Δt enters
# P⁻ as (F P Fᵀ + Q_const) + 0·Δt, which for a finite Δt adds ±0 to a sum that is never −0 (sums
# start from +0.0): such an axis's cycle holds for any finite Δt.
ST_CUR, ST_CHAIN, ST_PERIOD, ST_POS, ST_BASE, ST_DT_FREE = range(6)


def _make_kernel(dim: int):
    """The compiled recursion of :class:`BatchFilter` for state dimension n = ``dim`` (any n for
    ``dim`` = 0), per axis ``a`` and sample ``k`` (eqs. 27–32), on the measurement in the filter's
    units z_k·scale_a; outputs are divided by scale_a back to rad/s::

        x⁻ = F x;  P⁻ = F P Fᵀ + Q_const + Q_rate·Δt_k;  s = h·P⁻h + r;  K = P⁻h / s
        y = z_k − h·x⁻;  x = x⁻ + K y;  P = (I − K hᵀ) P⁻ (I − K hᵀ)ᵀ + K Kᵀ r   (Joseph form,
        expanded: P⁻ − K(P⁻h)ᵀ − (P⁻h)Kᵀ + s K Kᵀ with s = hᵀP⁻h + r, P⁻ symmetric)

    ``x`` (A, n) and ``p`` (A, n, n) are updated in place; outputs ``out_row``·x and y.

    ``ring`` (A, _RING, n + 1, n) holds the last steps' posteriors (ring[a, j, :n]) and the gains
    that made them (ring[a, j, n]), ``ring_dt`` (A, _RING) their Δt; with ``cycle_state`` (A, 6)
    (layout ``_ST_*``) they carry the shortcut across calls, and ``p`` is the current posterior on
    return. With ``shortcut``, once a step's posterior equals (np.array_equal) the one q ≤
    _CYCLE_MAX steps before, step j+1 is step j−q+1 again if it has the same Δt: it takes that
    step's gain and posterior instead of computing them (the same inputs to the same arithmetic,
    so the same bits), and so on around the cycle. The first step whose Δt differs resumes the
    recursion from the current posterior. ``shortcut=False`` runs the recursion at every step
    (the tests' reference).

    ``dim`` is a constant of the closure: numba drops the branches for other n and the compiler
    unrolls the loops on n; for n = 3 and 2 the recursion is written out in scalars, the loops'
    operations in their order (sums from 0.0, left to right), so the same bits. The axes are the
    inner loop: their recursions are independent chains that the CPU overlaps. Each kernel
    compiles (and is cached) on its first call.
    """

    @numba.njit(cache=True, nogil=True)
    def kernel(f, h, out_row, r, q_const, q_rate, scale, x, p, z, dt, rates, innov, ring, cycle_state, ring_dt,
               shortcut):  # pragma: no cover
        n = x.shape[1] if dim == 0 else dim
        n_axes = x.shape[0]
        if dim != 2 and dim != 3:  # scratch of the loops
            xp = np.empty(n)
            fp = np.empty((n, n))
            pp = np.empty((n, n))
            ph = np.empty(n)
        for a in range(n_axes):
            # The ring's current posterior is p unless p was set from outside: then restart from p.
            cur = cycle_state[a, ST_CUR]
            same = True
            for i in range(n):
                for j in range(n):
                    if ring[a, cur, i, j] != p[a, i, j]:
                        same = False
            if not same:
                for i in range(n):
                    for j in range(n):
                        ring[a, 0, i, j] = p[a, i, j]
                cycle_state[a, ST_CUR] = 0
                cycle_state[a, ST_CHAIN] = 0
                cycle_state[a, ST_PERIOD] = 0
            if not shortcut:
                cycle_state[a, ST_PERIOD] = 0
        for k in range(dt.size):
            dtk = dt[k]
            for a in range(n_axes):
                slot = -1
                period = cycle_state[a, ST_PERIOD]
                if period != 0:
                    # In a cycle: this step is the one in ring slot `slot` again if its Δt is.
                    pos = cycle_state[a, ST_POS]
                    slot = cycle_state[a, ST_BASE] + pos
                    if slot >= _RING:
                        slot -= _RING
                    if dtk == ring_dt[a, slot] or (cycle_state[a, ST_DT_FREE] != 0 and math.isfinite(dtk)):
                        pos += 1
                        cycle_state[a, ST_POS] = 0 if pos == period else pos
                        cycle_state[a, ST_CUR] = slot
                    else:
                        # Another Δt: the recursion again from the current posterior, whose ring slot
                        # is now the end of the chain (the slots after it no longer follow from it).
                        slot = -1
                        cycle_state[a, ST_PERIOD] = 0
                        cycle_state[a, ST_CHAIN] = 0
                if slot >= 0:
                    # The state update of the full step below, with the gain of `slot`.
                    if dim == 3:
                        x0, x1, x2 = x[a, 0], x[a, 1], x[a, 2]
                        xp0 = ((0.0 + f[a, 0, 0] * x0) + f[a, 0, 1] * x1) + f[a, 0, 2] * x2
                        xp1 = ((0.0 + f[a, 1, 0] * x0) + f[a, 1, 1] * x1) + f[a, 1, 2] * x2
                        xp2 = ((0.0 + f[a, 2, 0] * x0) + f[a, 2, 1] * x1) + f[a, 2, 2] * x2
                        hx = ((0.0 + h[a, 0] * xp0) + h[a, 1] * xp1) + h[a, 2] * xp2
                        y = z[k, a] * scale[a] - hx
                        x0 = xp0 + ring[a, slot, 3, 0] * y
                        x[a, 0] = x0
                        x1 = xp1 + ring[a, slot, 3, 1] * y
                        x[a, 1] = x1
                        x2 = xp2 + ring[a, slot, 3, 2] * y
                        x[a, 2] = x2
                        out = ((0.0 + out_row[a, 0] * x0) + out_row[a, 1] * x1) + out_row[a, 2] * x2
                        rates[k, a] = out / scale[a]
                        innov[k, a] = y / scale[a]
                    elif dim == 2:
                        x0, x1 = x[a, 0], x[a, 1]
                        xp0 = (0.0 + f[a, 0, 0] * x0) + f[a, 0, 1] * x1
                        xp1 = (0.0 + f[a, 1, 0] * x0) + f[a, 1, 1] * x1
                        hx = (0.0 + h[a, 0] * xp0) + h[a, 1] * xp1
                        y = z[k, a] * scale[a] - hx
                        x0 = xp0 + ring[a, slot, 2, 0] * y
                        x[a, 0] = x0
                        x1 = xp1 + ring[a, slot, 2, 1] * y
                        x[a, 1] = x1
                        out = (0.0 + out_row[a, 0] * x0) + out_row[a, 1] * x1
                        rates[k, a] = out / scale[a]
                        innov[k, a] = y / scale[a]
                    else:
                        hx = 0.0
                        for i in range(n):
                            acc = 0.0
                            for j in range(n):
                                acc += f[a, i, j] * x[a, j]
                            xp[i] = acc
                            hx += h[a, i] * xp[i]
                        y = z[k, a] * scale[a] - hx
                        out = 0.0
                        for i in range(n):
                            x[a, i] = xp[i] + ring[a, slot, n, i] * y
                            out += out_row[a, i] * x[a, i]
                        rates[k, a] = out / scale[a]
                        innov[k, a] = y / scale[a]
                    continue
                chain = cycle_state[a, ST_CHAIN]
                if chain < _CYCLE_MAX:
                    chain += 1
                    cycle_state[a, ST_CHAIN] = chain
                cur = cycle_state[a, ST_CUR]
                nxt = cur + 1 if cur + 1 < _RING else 0
                cycle_state[a, ST_CUR] = nxt
                ring_dt[a, nxt] = dtk
                # The full step: from the posterior in ring slot `cur` to slot `nxt`, its gain to
                # ring[a, nxt, n].
                if dim == 3:
                    f00, f01, f02 = f[a, 0, 0], f[a, 0, 1], f[a, 0, 2]
                    f10, f11, f12 = f[a, 1, 0], f[a, 1, 1], f[a, 1, 2]
                    f20, f21, f22 = f[a, 2, 0], f[a, 2, 1], f[a, 2, 2]
                    h0, h1, h2 = h[a, 0], h[a, 1], h[a, 2]
                    x0, x1, x2 = x[a, 0], x[a, 1], x[a, 2]
                    p00, p01, p02 = ring[a, cur, 0, 0], ring[a, cur, 0, 1], ring[a, cur, 0, 2]
                    p10, p11, p12 = ring[a, cur, 1, 0], ring[a, cur, 1, 1], ring[a, cur, 1, 2]
                    p20, p21, p22 = ring[a, cur, 2, 0], ring[a, cur, 2, 1], ring[a, cur, 2, 2]
                    xp0 = ((0.0 + f00 * x0) + f01 * x1) + f02 * x2
                    xp1 = ((0.0 + f10 * x0) + f11 * x1) + f12 * x2
                    xp2 = ((0.0 + f20 * x0) + f21 * x1) + f22 * x2
                    fp00 = ((0.0 + f00 * p00) + f01 * p10) + f02 * p20
                    fp01 = ((0.0 + f00 * p01) + f01 * p11) + f02 * p21
                    fp02 = ((0.0 + f00 * p02) + f01 * p12) + f02 * p22
                    fp10 = ((0.0 + f10 * p00) + f11 * p10) + f12 * p20
                    fp11 = ((0.0 + f10 * p01) + f11 * p11) + f12 * p21
                    fp12 = ((0.0 + f10 * p02) + f11 * p12) + f12 * p22
                    fp20 = ((0.0 + f20 * p00) + f21 * p10) + f22 * p20
                    fp21 = ((0.0 + f20 * p01) + f21 * p11) + f22 * p21
                    fp22 = ((0.0 + f20 * p02) + f21 * p12) + f22 * p22
                    pp00 = (((0.0 + fp00 * f00) + fp01 * f01) + fp02 * f02) + q_const[a, 0, 0] + q_rate[a, 0, 0] * dtk
                    pp01 = (((0.0 + fp00 * f10) + fp01 * f11) + fp02 * f12) + q_const[a, 0, 1] + q_rate[a, 0, 1] * dtk
                    pp02 = (((0.0 + fp00 * f20) + fp01 * f21) + fp02 * f22) + q_const[a, 0, 2] + q_rate[a, 0, 2] * dtk
                    pp10 = (((0.0 + fp10 * f00) + fp11 * f01) + fp12 * f02) + q_const[a, 1, 0] + q_rate[a, 1, 0] * dtk
                    pp11 = (((0.0 + fp10 * f10) + fp11 * f11) + fp12 * f12) + q_const[a, 1, 1] + q_rate[a, 1, 1] * dtk
                    pp12 = (((0.0 + fp10 * f20) + fp11 * f21) + fp12 * f22) + q_const[a, 1, 2] + q_rate[a, 1, 2] * dtk
                    pp20 = (((0.0 + fp20 * f00) + fp21 * f01) + fp22 * f02) + q_const[a, 2, 0] + q_rate[a, 2, 0] * dtk
                    pp21 = (((0.0 + fp20 * f10) + fp21 * f11) + fp22 * f12) + q_const[a, 2, 1] + q_rate[a, 2, 1] * dtk
                    pp22 = (((0.0 + fp20 * f20) + fp21 * f21) + fp22 * f22) + q_const[a, 2, 2] + q_rate[a, 2, 2] * dtk
                    ph0 = ((0.0 + pp00 * h0) + pp01 * h1) + pp02 * h2
                    ph1 = ((0.0 + pp10 * h0) + pp11 * h1) + pp12 * h2
                    ph2 = ((0.0 + pp20 * h0) + pp21 * h1) + pp22 * h2
                    hx = ((0.0 + h0 * xp0) + h1 * xp1) + h2 * xp2
                    s = (((0.0 + h0 * ph0) + h1 * ph1) + h2 * ph2) + r[a]
                    y = z[k, a] * scale[a] - hx
                    g0 = ph0 / s
                    ring[a, nxt, 3, 0] = g0
                    g1 = ph1 / s
                    ring[a, nxt, 3, 1] = g1
                    g2 = ph2 / s
                    ring[a, nxt, 3, 2] = g2
                    x0 = xp0 + g0 * y
                    x[a, 0] = x0
                    x1 = xp1 + g1 * y
                    x[a, 1] = x1
                    x2 = xp2 + g2 * y
                    x[a, 2] = x2
                    ring[a, nxt, 0, 0] = pp00 - g0 * ph0 - ph0 * g0 + s * g0 * g0
                    ring[a, nxt, 0, 1] = pp01 - g0 * ph1 - ph0 * g1 + s * g0 * g1
                    ring[a, nxt, 0, 2] = pp02 - g0 * ph2 - ph0 * g2 + s * g0 * g2
                    ring[a, nxt, 1, 0] = pp10 - g1 * ph0 - ph1 * g0 + s * g1 * g0
                    ring[a, nxt, 1, 1] = pp11 - g1 * ph1 - ph1 * g1 + s * g1 * g1
                    ring[a, nxt, 1, 2] = pp12 - g1 * ph2 - ph1 * g2 + s * g1 * g2
                    ring[a, nxt, 2, 0] = pp20 - g2 * ph0 - ph2 * g0 + s * g2 * g0
                    ring[a, nxt, 2, 1] = pp21 - g2 * ph1 - ph2 * g1 + s * g2 * g1
                    ring[a, nxt, 2, 2] = pp22 - g2 * ph2 - ph2 * g2 + s * g2 * g2
                    rates[k, a] = (((0.0 + out_row[a, 0] * x0) + out_row[a, 1] * x1) + out_row[a, 2] * x2) / scale[a]
                    innov[k, a] = y / scale[a]
                elif dim == 2:
                    f00, f01 = f[a, 0, 0], f[a, 0, 1]
                    f10, f11 = f[a, 1, 0], f[a, 1, 1]
                    h0, h1 = h[a, 0], h[a, 1]
                    x0, x1 = x[a, 0], x[a, 1]
                    p00, p01 = ring[a, cur, 0, 0], ring[a, cur, 0, 1]
                    p10, p11 = ring[a, cur, 1, 0], ring[a, cur, 1, 1]
                    xp0 = (0.0 + f00 * x0) + f01 * x1
                    xp1 = (0.0 + f10 * x0) + f11 * x1
                    fp00 = (0.0 + f00 * p00) + f01 * p10
                    fp01 = (0.0 + f00 * p01) + f01 * p11
                    fp10 = (0.0 + f10 * p00) + f11 * p10
                    fp11 = (0.0 + f10 * p01) + f11 * p11
                    pp00 = ((0.0 + fp00 * f00) + fp01 * f01) + q_const[a, 0, 0] + q_rate[a, 0, 0] * dtk
                    pp01 = ((0.0 + fp00 * f10) + fp01 * f11) + q_const[a, 0, 1] + q_rate[a, 0, 1] * dtk
                    pp10 = ((0.0 + fp10 * f00) + fp11 * f01) + q_const[a, 1, 0] + q_rate[a, 1, 0] * dtk
                    pp11 = ((0.0 + fp10 * f10) + fp11 * f11) + q_const[a, 1, 1] + q_rate[a, 1, 1] * dtk
                    ph0 = (0.0 + pp00 * h0) + pp01 * h1
                    ph1 = (0.0 + pp10 * h0) + pp11 * h1
                    hx = (0.0 + h0 * xp0) + h1 * xp1
                    s = ((0.0 + h0 * ph0) + h1 * ph1) + r[a]
                    y = z[k, a] * scale[a] - hx
                    g0 = ph0 / s
                    ring[a, nxt, 2, 0] = g0
                    g1 = ph1 / s
                    ring[a, nxt, 2, 1] = g1
                    x0 = xp0 + g0 * y
                    x[a, 0] = x0
                    x1 = xp1 + g1 * y
                    x[a, 1] = x1
                    ring[a, nxt, 0, 0] = pp00 - g0 * ph0 - ph0 * g0 + s * g0 * g0
                    ring[a, nxt, 0, 1] = pp01 - g0 * ph1 - ph0 * g1 + s * g0 * g1
                    ring[a, nxt, 1, 0] = pp10 - g1 * ph0 - ph1 * g0 + s * g1 * g0
                    ring[a, nxt, 1, 1] = pp11 - g1 * ph1 - ph1 * g1 + s * g1 * g1
                    rates[k, a] = ((0.0 + out_row[a, 0] * x0) + out_row[a, 1] * x1) / scale[a]
                    innov[k, a] = y / scale[a]
                else:
                    for i in range(n):
                        acc = 0.0
                        for j in range(n):
                            acc += f[a, i, j] * x[a, j]
                        xp[i] = acc
                    for i in range(n):
                        for j in range(n):
                            acc = 0.0
                            for m in range(n):
                                acc += f[a, i, m] * ring[a, cur, m, j]
                            fp[i, j] = acc
                    for i in range(n):
                        for j in range(n):
                            acc = 0.0
                            for m in range(n):
                                acc += fp[i, m] * f[a, j, m]
                            pp[i, j] = acc + q_const[a, i, j] + q_rate[a, i, j] * dtk
                    hx = 0.0
                    for i in range(n):
                        acc = 0.0
                        for j in range(n):
                            acc += pp[i, j] * h[a, j]
                        ph[i] = acc
                        hx += h[a, i] * xp[i]
                    hph = 0.0
                    for i in range(n):
                        hph += h[a, i] * ph[i]
                    s = hph + r[a]
                    y = z[k, a] * scale[a] - hx
                    for i in range(n):
                        g = ph[i] / s
                        ring[a, nxt, n, i] = g
                        x[a, i] = xp[i] + g * y
                    # Joseph form (I − K hᵀ) P⁻ (I − K hᵀ)ᵀ + K Kᵀ r expanded for the symmetric P⁻:
                    # P⁻ − K (P⁻h)ᵀ − (P⁻h) Kᵀ + (hᵀP⁻h + r) K Kᵀ, O(n²) instead of O(n³).
                    for i in range(n):
                        gi = ring[a, nxt, n, i]
                        for j in range(n):
                            gj = ring[a, nxt, n, j]
                            ring[a, nxt, i, j] = pp[i, j] - gi * ph[j] - ph[i] * gj + s * gi * gj
                    out = 0.0
                    for i in range(n):
                        out += out_row[a, i] * x[a, i]
                    rates[k, a] = out / scale[a]
                    innov[k, a] = y / scale[a]
                if shortcut and k & 7 == 0:
                    # Does the new posterior repeat one of the last `chain` ones? (Checked at every 8th
                    # sample of a call: a cycle, once there, stays.)
                    for q in range(1, chain + 1):
                        old = nxt - q if nxt >= q else nxt - q + _RING
                        same = True
                        for i in range(n):
                            for j in range(n):
                                if ring[a, nxt, i, j] != ring[a, old, i, j]:
                                    same = False
                                    break
                            if not same:
                                break
                        if same:
                            cycle_state[a, ST_PERIOD] = q
                            cycle_state[a, ST_POS] = 0
                            cycle_state[a, ST_BASE] = old + 1 if old + 1 < _RING else 0
                            break
        for a in range(n_axes):
            cur = cycle_state[a, ST_CUR]
            for i in range(n):
                for j in range(n):
                    p[a, i, j] = ring[a, cur, i, j]

    return kernel


_kalman_kernel = _make_kernel(0)  # any n
_KERNELS = {n: _make_kernel(n) for n in (2, 3, 4)}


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
