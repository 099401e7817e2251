"""Drift-free fusion (SPEC §2.6, mode ``fused``): the paper's strapdown attitude, corrected.

Pure integration drifts without bound. This filter keeps the paper's pipeline
(alignment, bias-corrected rates, quaternion integration) and corrects it with
the accelerometer (inclination) and the magnetometer (heading), estimating the
gyro bias online. Its structure follows the decoupled design of VQF (Laidig &
Seel, Information Fusion 2023), written anew here:

    q_nb = q_z(δ) ⊗ q_acc ⊗ q_gyr

* ``q_gyr`` integrates the bias-corrected gyro: body → an almost-inertial frame I.
* The specific force is rotated into I and low-passed there (2nd-order
  Butterworth, time constant ``tau_acc_s``). In I, gravity is fixed up to the
  slow drift of ``q_gyr``, while linear accelerations average out. ``q_acc`` is
  then turned toward the rotation that makes that low-passed vector vertical:
  the inclination correction.
* Sustained accelerations do not average out: in a coordinated turn the
  specific force turns with the vehicle and the low-passed vector follows it,
  tilting every accelerometer-only filter by up to atan(a/g). What gives them
  away is speed: in I gravity can only appear to move as fast as the gyro's
  errors let it, ρ_max² = σ_d² + (k_s·|ω|)² + σ_b² (``gyro_drift_deg_s``; the
  scale-factor and misalignment error ``gyro_scale_error`` at the rate |ω|; the
  bias filter's current uncertainty across the vertical), all in rad/s. The
  low-passed vector's own turn rate ρ (its horizontal part, rad/s) measures the
  disturbance D = LP(ρ²/ρ_max²), a first-order low-pass of time constant
  ``accel_disturbance_tau_s`` (ρ = 0 at rest). The accelerometer's noise grows
  by (1 + D), and a complementary filter's best time constant with the square
  root of its noise ratio, so the inclination is corrected with the time
  constant τ = ``tau_acc_s``·√(1 + D): each sample applies the fraction
  κ = Δt / (Δt + ``tau_acc_s``·(√(1 + D) − 1)) of the correction (κ = 1, the
  whole correction, while undisturbed). During a sustained acceleration the
  attitude follows the gyro, and the tilt the acceleration puts into the
  low-passed vector is mostly not taken. The price: while disturbed, a gyro
  bias the filter is wrongly sure of (a start-up "rest" that was not) tilts the
  attitude longer before it is learned.
* δ turns the result about the vertical so the horizontal field points to
  magnetic north plus the declination, as a first-order filter of time
  constant ``tau_mag_s``. The field's norm and dip are checked against a
  reference learned while undisturbed: a disturbed field (a magnet, steel) is
  not used, and a new field is only accepted after it has stayed consistent
  for ``mag_new_time_s`` while the vehicle turned.
* Gyro bias: a 3-state Kalman filter. At rest (gyro and specific force steady
  for ``rest_min_s``) the low-passed gyro measures the bias directly. In motion
  the inclination correction measures it: with a bias error δb = b − b̂, vectors
  fixed in space turn in frame I at +R_Ib·δb, so the correction that holds them
  still turns at −R_nb·δb: −c/Δt (c the correction applied this sample) equals
  the horizontal rows of R_nb·δb — only the components the current attitude
  makes horizontal are observed, and the filter's covariance keeps track of
  which those were. A steady bias error is still fully measured while
  disturbed: the partial correction lags until it turns at the drift's rate.
  A sustained turn, whose tilt is fixed in body axes and so looks like a
  horizontal bias (ω_turn·a/g, several °/s), is not: its correction is mostly
  not applied, so it does not pull the bias. (The heading correction is not
  used for the bias: after a disturbance, or from a wrong start, its large
  transients would be read as a vertical bias.)

Everything here is pure computation on floats. :class:`FusionFilter` is the
online form (``update`` per sample); the estimator's batch path loops the same
step over arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

DEG = math.pi / 180.0


@dataclass(frozen=True)
class FusionParams:
    """Tuning of ``fused`` mode; one set for every vehicle and log. SI units unless named.

    tau_acc_s: time constant of the inclination correction while undisturbed (s).
    gyro_drift_deg_s: how fast gravity may appear to move in frame I from gyro errors other
        than scale (residual bias, noise, drift), besides the bias filter's own uncertainty;
        a faster turn of the low-passed specific force is taken for linear acceleration.
    gyro_scale_error: the gyro's relative scale-factor and misalignment error: at a rate |ω|
        gravity may also appear to move at this fraction of |ω|.
    accel_disturbance_tau_s: time constant of the disturbance estimate D (s).
    tau_mag_s: time constant of the heading correction (s).
    rest_tau_s: low-pass time constant of the rest detector (s).
    rest_gyro_deg_s, rest_accel_m_s2: rest thresholds on the deviation from the low-pass
        (and, for the gyro, of the low-passed rate from the bias estimate).
    rest_min_s: how long the thresholds must hold to declare rest (s). A rotation slower
        than ``rest_gyro_deg_s`` for that long is taken for rest (and its rate for bias).
    bias_sigma_init_deg_s: prior uncertainty of the gyro bias.
    bias_forgetting_s: time for an unobserved bias to regain its prior uncertainty (s).
    bias_sigma_motion_deg_s: noise of the motion measurement of the bias, per independent
        value (one per time constant of the inclination, ``tau_acc_s``·√(1 + D): consecutive
        corrections are correlated).
    bias_sigma_rest_deg_s: noise of the rest measurement of the bias, per ``rest_tau_s``.
    bias_clip_deg_s: largest bias the filter will estimate.
    bias_vertical_forgetting: in motion, the bias component along the vertical is not
        observed (the accelerometer sees no rotation about gravity); its uncertainty
        grows only by this fraction of the usual rate, so that horizontal measurements
        do not drag it along through correlations.
    mag_norm_th: relative change of the field's norm that counts as a disturbance.
    mag_dip_th_deg: change of the field's dip that counts as a disturbance.
    mag_ref_tau_s: time constant for learning the reference field while undisturbed (s).
    mag_new_time_s: a disturbed but consistent field becomes the new reference after this (s).
    mag_new_min_gyro_deg_s: ... provided the vehicle turned at least this fast meanwhile.
    mag_min_undisturbed_s: after a disturbance, the field must look undisturbed this long
        before it corrects the heading again (a disturbed field passes through the
        reference's norm and dip now and then).
    """

    tau_acc_s: float = 3.0
    gyro_drift_deg_s: float = 1.0
    gyro_scale_error: float = 0.02
    accel_disturbance_tau_s: float = 3.0
    tau_mag_s: float = 9.0
    rest_tau_s: float = 0.5
    rest_gyro_deg_s: float = 2.0
    rest_accel_m_s2: float = 0.5
    rest_min_s: float = 1.5
    bias_sigma_init_deg_s: float = 0.5
    bias_forgetting_s: float = 100.0
    bias_sigma_motion_deg_s: float = 1.0
    bias_sigma_rest_deg_s: float = 0.03
    bias_clip_deg_s: float = 2.0
    bias_vertical_forgetting: float = 1e-4
    mag_norm_th: float = 0.1
    mag_dip_th_deg: float = 10.0
    mag_ref_tau_s: float = 20.0
    mag_new_time_s: float = 20.0
    mag_new_min_gyro_deg_s: float = 20.0
    mag_min_undisturbed_s: float = 0.5


class Butter2:
    """2nd-order Butterworth low-pass on a 3-vector, direct form II transposed.

    Cutoff from a time constant as f_c = √2 / (2π τ); coefficients are derived
    once per Δt (bilinear transform) and reused while Δt stays the same.
    """

    __slots__ = ("tau", "dt", "b0", "b1", "b2", "a1", "a2", "s1", "s2", "y")

    def __init__(self, tau_s: float) -> None:
        self.tau = tau_s
        self.dt = -1.0
        self.s1: list[float] | None = None
        self.s2: list[float] = [0.0, 0.0, 0.0]
        self.y = [0.0, 0.0, 0.0]

    def _coefficients(self, dt: float) -> None:
        fc = math.sqrt(2.0) / (2.0 * math.pi * self.tau)
        k = math.tan(math.pi * min(fc * dt, 0.49))
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        self.b0 = k * k * norm
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (k * k - 1.0) * norm
        self.a2 = (1.0 - math.sqrt(2.0) * k + k * k) * norm
        self.dt = dt

    def step(self, x: list[float], dt: float) -> list[float]:
        if dt != self.dt:
            self._coefficients(dt)
        if self.s1 is None:  # start in steady state at the first input
            self.s1 = [v * (1.0 - self.b0) for v in x]
            self.s2 = [v * (self.b2 - self.a2) for v in x]
        b0, b1, b2, a1, a2 = self.b0, self.b1, self.b2, self.a1, self.a2
        s1, s2 = self.s1, self.s2
        y = [b0 * x[i] + s1[i] for i in range(3)]
        self.s1 = [b1 * x[i] - a1 * y[i] + s2[i] for i in range(3)]
        self.s2 = [b2 * x[i] - a2 * y[i] for i in range(3)]
        self.y = y
        return y


def _qmul(p: tuple, q: tuple) -> tuple:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _qnorm(q: tuple) -> tuple:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _rotate(q: tuple, v: list[float] | tuple) -> list[float]:
    """q ⊗ v ⊗ q* for a unit quaternion."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec × v ; v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return [
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    ]


def _qexp(wx: float, wy: float, wz: float) -> tuple:
    angle = math.sqrt(wx * wx + wy * wy + wz * wz)
    if angle < 1e-6:
        s = 0.5 - angle * angle / 48.0
        return (math.cos(0.5 * angle), s * wx, s * wy, s * wz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * wx, s * wy, s * wz)


@dataclass
class FusionDiagnostics:
    """What one update saw, for logs and plots."""

    rest: bool = False
    mag_disturbed: bool = False
    bias_sigma_rad_s: float = 0.0
    inclination_correction_rad: float = 0.0  # applied this sample
    accel_disturbance: float = 0.0  # D (dimensionless)
    inclination_tau_s: float = 0.0  # the inclination's time constant, tau_acc_s·√(1 + D)
    heading_correction_rad: float = 0.0


@dataclass
class FusionFilter:
    """Online fused attitude; start it from an alignment and a bias (see :meth:`start`)."""

    params: FusionParams = field(default_factory=FusionParams)
    declination_rad: float = 0.0
    use_mag: bool = True

    def start(self, q_nb0: np.ndarray, bias_rad_s: np.ndarray, has_heading: bool,
              bias_sigma_rad_s: float | None = None, mag_ref_gauss: np.ndarray | None = None) -> None:
        """Initial state: attitude (4,), gyro bias (3,) and its uncertainty, reference field (body, (3,))."""
        p = self.params
        w, x, y, z = (float(v) for v in q_nb0)
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        # Split q_nb0 = q_z(yaw) ⊗ q_tilt: the tilt starts in q_gyr, the heading in δ.
        q_z_inv = (math.cos(0.5 * yaw), 0.0, 0.0, -math.sin(0.5 * yaw))
        self.q_gyr = _qnorm(_qmul(q_z_inv, (w, x, y, z)))
        self.q_acc = (1.0, 0.0, 0.0, 0.0)
        self.delta = yaw
        self.bias = [float(b) for b in bias_rad_s]
        sigma = p.bias_sigma_init_deg_s * DEG if bias_sigma_rad_s is None else bias_sigma_rad_s
        self.bias_p = [[sigma * sigma if i == j else 0.0 for j in range(3)] for i in range(3)]
        self.acc_lp = Butter2(p.tau_acc_s)
        self.acc_lp_prev = [0.0, 0.0, 0.0]  # direction of the low-passed specific force in I, last sample
        self.acc_disturbance = 0.0
        self.rest_gyr_lp = Butter2(p.rest_tau_s)
        self.rest_acc_lp = Butter2(p.rest_tau_s)
        self.rest_time = 0.0
        self.heading_known = has_heading
        self.mag_ref: tuple[float, float] | None = None
        if mag_ref_gauss is not None and np.any(mag_ref_gauss):
            m_n = _rotate(_qnorm((w, x, y, z)), [float(v) for v in mag_ref_gauss])
            self.mag_ref = self._norm_dip(m_n)
        self.mag_candidate: tuple[float, float] | None = None
        self.mag_candidate_time = 0.0
        self.mag_candidate_turn = 0.0
        self.mag_undisturbed_time = p.mag_min_undisturbed_s
        self.samples = 0
        self.diag = FusionDiagnostics()

    @staticmethod
    def _norm_dip(m_e: list[float]) -> tuple[float, float]:
        norm = math.sqrt(m_e[0] ** 2 + m_e[1] ** 2 + m_e[2] ** 2)
        return norm, math.asin(max(-1.0, min(1.0, m_e[2] / norm))) if norm > 0 else 0.0

    def _differs(self, field: tuple[float, float], ref: tuple[float, float]) -> bool:
        """True when a (norm, dip) field is not the reference one, by the thresholds."""
        p = self.params
        return abs(field[0] - ref[0]) > p.mag_norm_th * ref[0] or abs(field[1] - ref[1]) > p.mag_dip_th_deg * DEG

    @property
    def q_nb(self) -> np.ndarray:
        half = 0.5 * self.delta
        q = _qmul((math.cos(half), 0.0, 0.0, math.sin(half)), _qmul(self.q_acc, self.q_gyr))
        return np.array(_qnorm(q))

    # ------------------------------------------------------------------ one sample
    def update(self, gyro_rad_s, accel_m_s2, mag_gauss, dt_s: float) -> None:
        """One sample: body FRD gyro (rad/s, raw: this filter subtracts its bias), specific
        force (m/s²), field (any unit; None or zeros for none), Δt (s)."""
        p = self.params
        d = self.diag
        g = [float(v) for v in gyro_rad_s]
        a = [float(v) for v in accel_m_s2]

        # Rest detection: gyro and specific force close to their own low-pass for a while.
        g_lp = self.rest_gyr_lp.step(g, dt_s)
        a_lp_rest = self.rest_acc_lp.step(a, dt_s)
        dev_g = sum((g[i] - g_lp[i]) ** 2 for i in range(3))
        dev_a = sum((a[i] - a_lp_rest[i]) ** 2 for i in range(3))
        # Steady is not enough: a constant-rate turn is steady too. At rest the low-passed
        # rate is the bias, so it must also be close to the current bias estimate.
        turn = sum((g_lp[i] - self.bias[i]) ** 2 for i in range(3))
        th_g = (p.rest_gyro_deg_s * DEG) ** 2
        if dev_g < th_g and turn < th_g and dev_a < p.rest_accel_m_s2**2:
            self.rest_time += dt_s
        else:
            self.rest_time = 0.0
        d.rest = self.rest_time >= p.rest_min_s

        # Strapdown integration of the bias-corrected rate.
        b = self.bias
        wx, wy, wz = g[0] - b[0], g[1] - b[1], g[2] - b[2]
        self.q_gyr = _qnorm(_qmul(self.q_gyr, _qexp(wx * dt_s, wy * dt_s, wz * dt_s)))

        # Inclination: low-pass the specific force in frame I, then turn it toward vertical.
        acc_i = self.acc_lp.step(_rotate(self.q_gyr, a), dt_s)
        kappa, tau_incl = self._inclination_fraction(acc_i, wx * wx + wy * wy + wz * wz, dt_s)
        v = _rotate(self.q_acc, acc_i)
        n = math.sqrt(acc_i[0] ** 2 + acc_i[1] ** 2 + acc_i[2] ** 2)  # = |v|
        corr_x = corr_y = 0.0
        if n > 0.0:
            vx, vy, vz = v[0] / n, v[1] / n, v[2] / n
            # Smallest rotation taking v onto "up" (0, 0, −1) in NED: axis v × up, cos = −v_z:
            # normalize(1 − v_z, −v_y, v_x, 0). Its vector part scaled by κ turns about the same
            # axis by 2·atan(κ·tan(θ/2)) = κθ (1 + O(θ²)), θ being a small angle each sample.
            if 1.0 - vz > 1e-9:
                qc = _qnorm((1.0 - vz, -kappa * vy, kappa * vx, 0.0))
                s = math.hypot(qc[1], qc[2])
                angle = 2.0 * math.atan2(s, qc[0])
                corr_x, corr_y = (angle * qc[1] / s, angle * qc[2] / s) if s > 0 else (0.0, 0.0)
                self.q_acc = _qnorm(_qmul(qc, self.q_acc))
        d.inclination_correction_rad = math.hypot(corr_x, corr_y)

        # The first correction levels the start (the low-pass starts at the first sample):
        # that is initialization, not drift, so it says nothing about the bias.
        self.samples += 1
        if self.samples > 1:
            self._update_bias(g_lp, corr_x, corr_y, tau_incl, dt_s)

        # Heading from the magnetometer.
        d.heading_correction_rad = 0.0
        if self.use_mag and mag_gauss is not None:
            m = [float(x) for x in mag_gauss]
            if any(m) and all(math.isfinite(x) for x in m):
                self._update_heading(m, math.sqrt(wx * wx + wy * wy + wz * wz), dt_s)

    def _inclination_fraction(self, acc_i: list[float], omega2: float, dt_s: float) -> tuple[float, float]:
        """The fraction κ of this sample's inclination correction to apply and the inclination's
        time constant tau_acc_s·√(1 + D) (s), see the module docstring; from the low-passed
        specific force in I (3,), |ω|² (rad/s)², Δt (s)."""
        p = self.params
        prev = self.acc_lp_prev  # last direction (unit, or zero before the first)
        n = math.sqrt(acc_i[0] ** 2 + acc_i[1] ** 2 + acc_i[2] ** 2)
        rho2 = 0.0
        if n > 0.0:
            if dt_s > 0.0 and not self.diag.rest:
                # Turn rate of the low-passed vector (prev × now / (|now| Δt), rad/s); its
                # horizontal part in the navigation frame.
                k = 1.0 / (n * dt_s)
                rate_i = ((prev[1] * acc_i[2] - prev[2] * acc_i[1]) * k, (prev[2] * acc_i[0] - prev[0] * acc_i[2]) * k,
                          (prev[0] * acc_i[1] - prev[1] * acc_i[0]) * k)
                rate_n = _rotate(self.q_acc, rate_i)
                # What gyro errors can explain: drift, scale at this rate, and the bias uncertainty
                # across the vertical (mean over the horizontal rows of R_nb: (tr P − uᵀPu) / 2).
                q_nb = _qmul(self.q_acc, self.q_gyr)
                u = _rotate((q_nb[0], -q_nb[1], -q_nb[2], -q_nb[3]), (0.0, 0.0, 1.0))
                P = self.bias_p
                upu = 0.0
                for i in range(3):
                    for j in range(3):
                        upu += u[i] * P[i][j] * u[j]
                plausible2 = ((p.gyro_drift_deg_s * DEG) ** 2 + p.gyro_scale_error ** 2 * omega2
                              + 0.5 * (P[0][0] + P[1][1] + P[2][2] - upu))
                rho2 = (rate_n[0] ** 2 + rate_n[1] ** 2) / plausible2
            self.acc_lp_prev = [acc_i[0] / n, acc_i[1] / n, acc_i[2] / n]
        self.acc_disturbance += dt_s / (p.accel_disturbance_tau_s + dt_s) * (rho2 - self.acc_disturbance)
        tau_incl = p.tau_acc_s * math.sqrt(1.0 + self.acc_disturbance)
        self.diag.accel_disturbance = self.acc_disturbance
        self.diag.inclination_tau_s = tau_incl
        lag = tau_incl - p.tau_acc_s
        return (dt_s / (dt_s + lag) if lag > 0.0 else 1.0), tau_incl

    def _update_bias(self, g_lp: list[float], corr_x: float, corr_y: float, tau_incl: float, dt_s: float) -> None:
        p = self.params
        P = self.bias_p
        q_growth = (p.bias_sigma_init_deg_s * DEG) ** 2 / p.bias_forgetting_s * dt_s
        q_nb = _qmul(self.q_acc, self.q_gyr)
        if self.diag.rest:
            for i in range(3):
                P[i][i] += q_growth
        else:
            # Q = q·(I − (1 − f)·u uᵀ) with u the vertical in body axes.
            u = _rotate((q_nb[0], -q_nb[1], -q_nb[2], -q_nb[3]), (0.0, 0.0, 1.0))
            shrink = 1.0 - p.bias_vertical_forgetting
            for i in range(3):
                for j in range(3):
                    P[i][j] += q_growth * ((1.0 if i == j else 0.0) - shrink * u[i] * u[j])
        if self.diag.rest:
            # At rest the low-passed gyro is the bias: H = I.
            # Consecutive low-passed samples are not independent: weigh the measurement as
            # one independent value per filter time constant.
            r = (p.bias_sigma_rest_deg_s * DEG) ** 2 * p.rest_tau_s / dt_s
            rows = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
            z = [g_lp[i] - self.bias[i] for i in range(3)]
        else:
            # In motion the inclination correction rate is minus the horizontal part of R_nb·δb.
            # One independent value per time constant of the inclination, tau_acc_s·√(1 + D).
            r = (p.bias_sigma_motion_deg_s * DEG) ** 2 * tau_incl / dt_s
            c = _rotate(q_nb, (1.0, 0.0, 0.0))
            c2 = _rotate(q_nb, (0.0, 1.0, 0.0))
            c3 = _rotate(q_nb, (0.0, 0.0, 1.0))
            # Rows of R_nb: row k = (R e_x)_k, (R e_y)_k, (R e_z)_k.
            rows = [[c[0], c2[0], c3[0]], [c[1], c2[1], c3[1]]]
            z = [-corr_x / dt_s, -corr_y / dt_s]
        self._kalman_update(rows, z, r)
        clip = p.bias_clip_deg_s * DEG
        self.bias = [max(-clip, min(clip, v)) for v in self.bias]
        self.diag.bias_sigma_rad_s = math.sqrt(max(P[0][0], P[1][1], P[2][2]))

    def _kalman_update(self, rows: list[list[float]], z: list[float], r: float) -> None:
        """Sequential scalar updates (uncorrelated measurement noise).

        Each z_i measures row_i·(b − b̂) with b̂ the estimate before this sample, so after
        earlier rows moved the estimate by Δb its innovation is z_i − row_i·Δb.
        """
        P = self.bias_p
        b = self.bias
        start = list(b)
        for row, zi in zip(rows, z, strict=True):
            ph = [P[i][0] * row[0] + P[i][1] * row[1] + P[i][2] * row[2] for i in range(3)]
            s = row[0] * ph[0] + row[1] * ph[1] + row[2] * ph[2] + r
            innovation = zi - sum(row[i] * (b[i] - start[i]) for i in range(3))
            for i in range(3):
                b[i] += ph[i] / s * innovation
            for i in range(3):
                for j in range(3):
                    P[i][j] -= ph[i] * ph[j] / s

    def _update_heading(self, m: list[float], turn_rate: float, dt_s: float) -> None:
        p = self.params
        d = self.diag
        m_e = _rotate(_qmul(self.q_acc, self.q_gyr), m)
        norm, dip = self._norm_dip(m_e)
        if norm == 0.0:
            return
        if self.mag_ref is None:
            self.mag_ref = (norm, dip)
        ref_norm, ref_dip = self.mag_ref
        disturbed = self._differs((norm, dip), self.mag_ref)
        d.mag_disturbed = disturbed
        if disturbed:
            self.mag_undisturbed_time = 0.0
            cand = self.mag_candidate
            if cand is None or self._differs((norm, dip), cand):
                self.mag_candidate = (norm, dip)
                self.mag_candidate_time = 0.0
                self.mag_candidate_turn = 0.0
            else:
                k = dt_s / max(p.mag_ref_tau_s, dt_s)
                self.mag_candidate = (cand[0] + k * (norm - cand[0]), cand[1] + k * (dip - cand[1]))
                self.mag_candidate_time += dt_s
                self.mag_candidate_turn = max(self.mag_candidate_turn, turn_rate)
                if (self.mag_candidate_time >= p.mag_new_time_s
                        and self.mag_candidate_turn >= p.mag_new_min_gyro_deg_s * DEG):
                    self.mag_ref = self.mag_candidate
                    self.mag_candidate = None
            return
        self.mag_candidate = None
        self.mag_undisturbed_time += dt_s
        if self.mag_undisturbed_time < p.mag_min_undisturbed_s:
            d.mag_disturbed = True
            return
        k_ref = dt_s / max(p.mag_ref_tau_s, dt_s)
        self.mag_ref = (ref_norm + k_ref * (norm - ref_norm), ref_dip + k_ref * (dip - ref_dip))
        target = self.declination_rad - math.atan2(m_e[1], m_e[0])
        error = math.atan2(math.sin(target - self.delta), math.cos(target - self.delta))
        if not self.heading_known:
            # The first usable field sets the heading at once.
            self.delta = target
            self.heading_known = True
            d.heading_correction_rad = abs(error)
            return
        k = 1.0 - math.exp(-dt_s / p.tau_mag_s)
        self.delta += k * error
        d.heading_correction_rad = abs(k * error)
