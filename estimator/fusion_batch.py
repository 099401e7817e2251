"""The fused filter (:mod:`estimator.fusion`) over arrays, compiled with numba.

:class:`estimator.fusion.FusionFilter` is the online form: one ``update`` per sample in pure
Python (~60 µs). :func:`run` is the same recursion, operation for operation, over N samples
in one compiled loop (well under 1 µs a sample), for ``replay`` and ``calib``. The state lives
in small arrays:

* ``quat`` (2, 4): q_gyr (body → almost-inertial frame I) and q_acc (inclination correction);
* ``scal`` (11,): δ (heading, rad), rest time (s), heading known, mag_ref (norm, dip, present),
  mag candidate (norm, dip, present), candidate time (s), candidate turn (rad/s);
* ``scal2`` (2,): time the field has looked undisturbed (s), samples so far;
* ``bias`` (3,) rad/s and its covariance ``p`` (3, 3) (rad/s)²;
* ``acc_dist`` (4,): the acceleration disturbance D and the last direction of the low-passed
  specific force in I (unit, zero before the first);
* the three 2nd-order Butterworth low-passes (rest gyro, rest accel, inclination): ``lp_coef``
  (3, 6) = Δt of the coefficients, b0, b1, b2, a1, a2; states ``lp_s1``, ``lp_s2`` (3, 3);
  ``lp_started`` (3,).

The equations are those of :mod:`estimator.fusion` (see its docstring): strapdown
q_gyr ← normalize(q_gyr ⊗ exp(½(ω − b̂)Δt)); inclination from the low-passed specific force
in I, the fraction κ = Δt / (Δt + τ_acc(√(1 + D) − 1)) of its correction applied; the 3-state
bias Kalman filter with sequential scalar updates; the heading filter
δ ← δ + (1 − e^(−Δt/τ_mag))·wrap(target − δ).

:class:`FusionState` holds those arrays, made once from a started :class:`FusionFilter`; each
:meth:`FusionState.run` advances them in place, so a series fed in chunks (down to one sample,
as the live estimator does) gives the same numbers, bit for bit, as fed whole. :func:`run` is the
one-shot form on a :class:`FusionFilter`: it reads the filter's state and writes the final state
back, so online and batch can take turns. A test holds batch and online to 1e-9 in every
quaternion component.
"""

from __future__ import annotations

import copy
import math

import numba
import numpy as np
from numpy.typing import NDArray

from estimator.fusion import DEG, Butter2, FusionDiagnostics, FusionFilter, FusionParams

_REST_GYR, _REST_ACC, _ACC = 0, 1, 2


def _param_vector(p: FusionParams, declination_rad: float) -> NDArray[np.float64]:
    """The tuning as one float array, in the order :func:`_kernel` reads it."""
    return np.array([
        p.tau_acc_s, p.tau_mag_s, p.rest_tau_s, p.rest_gyro_deg_s, p.rest_accel_m_s2, p.rest_min_s,
        p.bias_sigma_init_deg_s, p.bias_forgetting_s, p.bias_sigma_motion_deg_s, p.bias_sigma_rest_deg_s,
        p.bias_clip_deg_s, p.bias_vertical_forgetting, p.mag_norm_th, p.mag_dip_th_deg, p.mag_ref_tau_s,
        p.mag_new_time_s, p.mag_new_min_gyro_deg_s, p.mag_min_undisturbed_s, declination_rad, DEG,
        p.gyro_drift_deg_s, p.gyro_scale_error, p.accel_disturbance_tau_s,
    ], dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def _qmul(p0, p1, p2, p3, q0, q1, q2, q3):  # pragma: no cover - compiled
    return (p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
            p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0)


@numba.njit(cache=True, nogil=True)
def _qnorm(q0, q1, q2, q3):  # pragma: no cover - compiled
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    return q0 / n, q1 / n, q2 / n, q3 / n


@numba.njit(cache=True, nogil=True)
def _rotate(w, x, y, z, vx, vy, vz):  # pragma: no cover - compiled
    """q ⊗ v ⊗ q* for a unit quaternion: t = 2 q_vec × v; v' = v + w t + q_vec × t."""
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


@numba.njit(cache=True, nogil=True)
def _lowpass(j, x0, x1, x2, dt, tau, coef, s1, s2, started):  # pragma: no cover - compiled
    """One step of low-pass ``j`` (fusion.Butter2.step): f_c = √2/(2πτ), bilinear transform."""
    if dt != coef[j, 0]:
        fc = math.sqrt(2.0) / (2.0 * math.pi * tau)
        k = math.tan(math.pi * min(fc * dt, 0.49))
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        coef[j, 1] = k * k * norm
        coef[j, 2] = 2.0 * coef[j, 1]
        coef[j, 3] = coef[j, 1]
        coef[j, 4] = 2.0 * (k * k - 1.0) * norm
        coef[j, 5] = (1.0 - math.sqrt(2.0) * k + k * k) * norm
        coef[j, 0] = dt
    b0, b1, b2, a1, a2 = coef[j, 1], coef[j, 2], coef[j, 3], coef[j, 4], coef[j, 5]
    if not started[j]:  # start in steady state at the first input
        s1[j, 0], s1[j, 1], s1[j, 2] = x0 * (1.0 - b0), x1 * (1.0 - b0), x2 * (1.0 - b0)
        s2[j, 0], s2[j, 1], s2[j, 2] = x0 * (b2 - a2), x1 * (b2 - a2), x2 * (b2 - a2)
        started[j] = True
    y0 = b0 * x0 + s1[j, 0]
    y1 = b0 * x1 + s1[j, 1]
    y2 = b0 * x2 + s1[j, 2]
    s1[j, 0] = b1 * x0 - a1 * y0 + s2[j, 0]
    s1[j, 1] = b1 * x1 - a1 * y1 + s2[j, 1]
    s1[j, 2] = b1 * x2 - a1 * y2 + s2[j, 2]
    s2[j, 0] = b2 * x0 - a2 * y0
    s2[j, 1] = b2 * x1 - a2 * y1
    s2[j, 2] = b2 * x2 - a2 * y2
    return y0, y1, y2


@numba.njit(cache=True, nogil=True)
def _scalar_update(p, b, start, r0, r1, r2, zi, r):  # pragma: no cover - compiled
    """One scalar measurement zi of row·(b − b̂_start) with variance r (fusion._kalman_update)."""
    ph0 = p[0, 0] * r0 + p[0, 1] * r1 + p[0, 2] * r2
    ph1 = p[1, 0] * r0 + p[1, 1] * r1 + p[1, 2] * r2
    ph2 = p[2, 0] * r0 + p[2, 1] * r1 + p[2, 2] * r2
    s = r0 * ph0 + r1 * ph1 + r2 * ph2 + r
    innovation = zi - (r0 * (b[0] - start[0]) + r1 * (b[1] - start[1]) + r2 * (b[2] - start[2]))
    b[0] += ph0 / s * innovation
    b[1] += ph1 / s * innovation
    b[2] += ph2 / s * innovation
    ph = (ph0, ph1, ph2)
    for i in range(3):
        for j in range(3):
            p[i, j] -= ph[i] * ph[j] / s


@numba.njit(cache=True, nogil=True)
def _differs(n, d, ref_n, ref_d, norm_th, dip_th_rad):  # pragma: no cover - compiled
    return abs(n - ref_n) > norm_th * ref_n or abs(d - ref_d) > dip_th_rad


@numba.njit(cache=True, nogil=True)
def _kernel(gyro, accel, mag, use_mag, dt, prm, quat, scal, scal2, bias, p, lp_coef, lp_s1, lp_s2, lp_started,
            acc_dist, q_out, bias_out):  # pragma: no cover - compiled
    """The FusionFilter.update recursion over N samples (see the module docstring for the state)."""
    tau_acc, tau_mag, rest_tau, rest_gyro_deg, rest_accel, rest_min = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    sig_init_deg, forgetting, sig_motion_deg, sig_rest_deg = prm[6], prm[7], prm[8], prm[9]
    clip_deg, vert_forgetting, norm_th, dip_th_deg, ref_tau = prm[10], prm[11], prm[12], prm[13], prm[14]
    new_time, new_min_gyro_deg, min_undisturbed, declination, deg = prm[15], prm[16], prm[17], prm[18], prm[19]
    drift2 = (prm[20] * prm[19]) ** 2
    scale2, dist_tau = prm[21] ** 2, prm[22]
    taus = np.array([rest_tau, rest_tau, tau_acc])
    start = np.empty(3)
    for k in range(dt.size):
        dt_s = dt[k]
        g0, g1, g2 = gyro[k, 0], gyro[k, 1], gyro[k, 2]
        a0, a1, a2 = accel[k, 0], accel[k, 1], accel[k, 2]
        # Rest detection.
        gl0, gl1, gl2 = _lowpass(_REST_GYR, g0, g1, g2, dt_s, taus[0], lp_coef, lp_s1, lp_s2, lp_started)
        al0, al1, al2 = _lowpass(_REST_ACC, a0, a1, a2, dt_s, taus[1], lp_coef, lp_s1, lp_s2, lp_started)
        dev_g = (g0 - gl0) ** 2 + (g1 - gl1) ** 2 + (g2 - gl2) ** 2
        dev_a = (a0 - al0) ** 2 + (a1 - al1) ** 2 + (a2 - al2) ** 2
        turn = (gl0 - bias[0]) ** 2 + (gl1 - bias[1]) ** 2 + (gl2 - bias[2]) ** 2
        th_g = (rest_gyro_deg * deg) ** 2
        if dev_g < th_g and turn < th_g and dev_a < rest_accel ** 2:
            scal[1] += dt_s
        else:
            scal[1] = 0.0
        rest = scal[1] >= rest_min

        # Strapdown integration of the bias-corrected rate.
        wx, wy, wz = g0 - bias[0], g1 - bias[1], g2 - bias[2]
        ex, ey, ez = wx * dt_s, wy * dt_s, wz * dt_s
        angle = math.sqrt(ex * ex + ey * ey + ez * ez)
        if angle < 1e-6:
            s = 0.5 - angle * angle / 48.0
        else:
            s = math.sin(0.5 * angle) / angle
        c = math.cos(0.5 * angle)
        qg = _qnorm(*_qmul(quat[0, 0], quat[0, 1], quat[0, 2], quat[0, 3], c, s * ex, s * ey, s * ez))
        quat[0, 0], quat[0, 1], quat[0, 2], quat[0, 3] = qg

        # Inclination: the disturbance D from the low-passed vector's turn rate, then the
        # fraction κ of the correction that makes it vertical.
        ri = _rotate(qg[0], qg[1], qg[2], qg[3], a0, a1, a2)
        ai0, ai1, ai2 = _lowpass(_ACC, ri[0], ri[1], ri[2], dt_s, taus[2], lp_coef, lp_s1, lp_s2, lp_started)
        pv0, pv1, pv2 = acc_dist[1], acc_dist[2], acc_dist[3]  # last direction (unit, or zero)
        n = math.sqrt(ai0 ** 2 + ai1 ** 2 + ai2 ** 2)
        rho2 = 0.0
        if n > 0.0:
            if dt_s > 0.0 and not rest:
                kr = 1.0 / (n * dt_s)
                rn = _rotate(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], (pv1 * ai2 - pv2 * ai1) * kr,
                             (pv2 * ai0 - pv0 * ai2) * kr, (pv0 * ai1 - pv1 * ai0) * kr)
                qn = _qmul(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], qg[0], qg[1], qg[2], qg[3])
                u = _rotate(qn[0], -qn[1], -qn[2], -qn[3], 0.0, 0.0, 1.0)
                upu = 0.0
                for i in range(3):
                    for j in range(3):
                        upu += u[i] * p[i, j] * u[j]
                plausible2 = drift2 + scale2 * (wx * wx + wy * wy + wz * wz) + 0.5 * (p[0, 0] + p[1, 1] + p[2, 2] - upu)
                rho2 = (rn[0] ** 2 + rn[1] ** 2) / plausible2
            acc_dist[1], acc_dist[2], acc_dist[3] = ai0 / n, ai1 / n, ai2 / n
        acc_dist[0] += dt_s / (dist_tau + dt_s) * (rho2 - acc_dist[0])
        tau_incl = tau_acc * math.sqrt(1.0 + acc_dist[0])
        lag = tau_incl - tau_acc
        kappa = dt_s / (dt_s + lag) if lag > 0.0 else 1.0
        v = _rotate(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], ai0, ai1, ai2)  # |v| = n
        corr_x = 0.0
        corr_y = 0.0
        if n > 0.0:
            vx, vy, vz = v[0] / n, v[1] / n, v[2] / n
            if 1.0 - vz > 1e-9:
                # The whole correction is normalize(1 − v_z, −v_y, v_x, 0); its vector part scaled
                # by κ turns about the same axis by 2·atan(κ·tan(θ/2)) = κθ (1 + O(θ²)).
                qc = _qnorm(1.0 - vz, -kappa * vy, kappa * vx, 0.0)
                hyp = math.hypot(qc[1], qc[2])
                if hyp > 0.0:
                    ang = 2.0 * math.atan2(hyp, qc[0])
                    corr_x = ang * qc[1] / hyp
                    corr_y = ang * qc[2] / hyp
                qa = _qnorm(*_qmul(qc[0], qc[1], qc[2], qc[3], quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3]))
                quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3] = qa

        scal2[1] += 1.0
        if scal2[1] > 1.0:
            # Bias: process noise, then the rest or the motion measurement.
            q_growth = (sig_init_deg * deg) ** 2 / forgetting * dt_s
            qn = _qmul(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], quat[0, 0], quat[0, 1], quat[0, 2], quat[0, 3])
            if rest:
                for i in range(3):
                    p[i, i] += q_growth
            else:
                u = _rotate(qn[0], -qn[1], -qn[2], -qn[3], 0.0, 0.0, 1.0)
                shrink = 1.0 - vert_forgetting
                for i in range(3):
                    for j in range(3):
                        p[i, j] += q_growth * ((1.0 if i == j else 0.0) - shrink * u[i] * u[j])
            start[0], start[1], start[2] = bias[0], bias[1], bias[2]
            if rest:
                r = (sig_rest_deg * deg) ** 2 * rest_tau / dt_s
                z0, z1, z2 = gl0 - bias[0], gl1 - bias[1], gl2 - bias[2]
                _scalar_update(p, bias, start, 1.0, 0.0, 0.0, z0, r)
                _scalar_update(p, bias, start, 0.0, 1.0, 0.0, z1, r)
                _scalar_update(p, bias, start, 0.0, 0.0, 1.0, z2, r)
            else:
                r = (sig_motion_deg * deg) ** 2 * tau_incl / dt_s
                cx = _rotate(qn[0], qn[1], qn[2], qn[3], 1.0, 0.0, 0.0)
                cy = _rotate(qn[0], qn[1], qn[2], qn[3], 0.0, 1.0, 0.0)
                cz = _rotate(qn[0], qn[1], qn[2], qn[3], 0.0, 0.0, 1.0)
                _scalar_update(p, bias, start, cx[0], cy[0], cz[0], -corr_x / dt_s, r)
                _scalar_update(p, bias, start, cx[1], cy[1], cz[1], -corr_y / dt_s, r)
            clip = clip_deg * deg
            for i in range(3):
                bias[i] = max(-clip, min(clip, bias[i]))

        # Heading from the magnetometer.
        if use_mag:
            m0, m1, m2 = mag[k, 0], mag[k, 1], mag[k, 2]
            present = m0 != 0.0 or m1 != 0.0 or m2 != 0.0 or m0 != m0 or m1 != m1 or m2 != m2
            if present and math.isfinite(m0) and math.isfinite(m1) and math.isfinite(m2):
                turn_rate = math.sqrt(wx * wx + wy * wy + wz * wz)
                qn = _qmul(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], quat[0, 0], quat[0, 1], quat[0, 2],
                           quat[0, 3])
                me = _rotate(qn[0], qn[1], qn[2], qn[3], m0, m1, m2)
                norm = math.sqrt(me[0] ** 2 + me[1] ** 2 + me[2] ** 2)
                dip = math.asin(max(-1.0, min(1.0, me[2] / norm))) if norm > 0 else 0.0
                if norm != 0.0:
                    if scal[5] == 0.0:
                        scal[3], scal[4], scal[5] = norm, dip, 1.0
                    ref_n, ref_d = scal[3], scal[4]
                    if _differs(norm, dip, ref_n, ref_d, norm_th, dip_th_deg * deg):
                        scal2[0] = 0.0
                        if scal[8] == 0.0 or _differs(norm, dip, scal[6], scal[7], norm_th, dip_th_deg * deg):
                            scal[6], scal[7], scal[8] = norm, dip, 1.0
                            scal[9] = 0.0
                            scal[10] = 0.0
                        else:
                            kk = dt_s / max(ref_tau, dt_s)
                            scal[6], scal[7] = scal[6] + kk * (norm - scal[6]), scal[7] + kk * (dip - scal[7])
                            scal[9] += dt_s
                            scal[10] = max(scal[10], turn_rate)
                            if scal[9] >= new_time and scal[10] >= new_min_gyro_deg * deg:
                                scal[3], scal[4], scal[5] = scal[6], scal[7], 1.0
                                scal[8] = 0.0
                    else:
                        scal[8] = 0.0
                        scal2[0] += dt_s
                        if scal2[0] >= min_undisturbed:
                            k_ref = dt_s / max(ref_tau, dt_s)
                            scal[3], scal[4] = ref_n + k_ref * (norm - ref_n), ref_d + k_ref * (dip - ref_d)
                            target = declination - math.atan2(me[1], me[0])
                            error = math.atan2(math.sin(target - scal[0]), math.cos(target - scal[0]))
                            if scal[2] == 0.0:
                                scal[0] = target
                                scal[2] = 1.0
                            else:
                                scal[0] += (1.0 - math.exp(-dt_s / tau_mag)) * error

        half = 0.5 * scal[0]
        qa = _qmul(quat[1, 0], quat[1, 1], quat[1, 2], quat[1, 3], quat[0, 0], quat[0, 1], quat[0, 2], quat[0, 3])
        qo = _qnorm(*_qmul(math.cos(half), 0.0, 0.0, math.sin(half), qa[0], qa[1], qa[2], qa[3]))
        q_out[k, 0], q_out[k, 1], q_out[k, 2], q_out[k, 3] = qo
        bias_out[k, 0], bias_out[k, 1], bias_out[k, 2] = bias[0], bias[1], bias[2]


def _lp_state(lp: Butter2) -> tuple[list[float], list[float], list[float], bool]:
    coef = [lp.dt, *(getattr(lp, name, 0.0) for name in ("b0", "b1", "b2", "a1", "a2"))]
    s1 = lp.s1 if lp.s1 is not None else [0.0, 0.0, 0.0]
    return coef, list(s1), list(lp.s2), lp.s1 is not None


def _set_lp_state(lp: Butter2, coef: NDArray[np.float64], s1: NDArray[np.float64], s2: NDArray[np.float64],
                  started: bool) -> None:
    if coef[0] != lp.dt:
        lp.dt = float(coef[0])
        lp.b0, lp.b1, lp.b2, lp.a1, lp.a2 = (float(v) for v in coef[1:])
    if started:
        lp.s1 = [float(v) for v in s1]
        lp.s2 = [float(v) for v in s2]


_NO_MAG = np.zeros((1, 3))  # what the kernel gets for the field when it does not read it


class FusionState:
    """The state of a started :class:`FusionFilter` in arrays (see the module docstring), advanced
    in place by the compiled kernel. Made once; :meth:`run` costs a few µs plus ≈ 0.3 µs a sample.
    """

    __slots__ = ("use_mag", "prm", "quat", "scal", "scal2", "bias", "p", "lp_coef", "lp_s1", "lp_s2", "lp_started",
                 "acc_dist")

    def __init__(self, f: FusionFilter) -> None:
        self.use_mag = bool(f.use_mag)
        self.prm = _param_vector(f.params, f.declination_rad)
        self.quat = np.array([f.q_gyr, f.q_acc], dtype=np.float64)
        ref, cand = f.mag_ref, f.mag_candidate
        self.scal = np.array([f.delta, f.rest_time, float(f.heading_known),
                              *(ref if ref is not None else (0.0, 0.0)), float(ref is not None),
                              *(cand if cand is not None else (0.0, 0.0)), float(cand is not None),
                              f.mag_candidate_time, f.mag_candidate_turn], dtype=np.float64)
        self.scal2 = np.array([f.mag_undisturbed_time, float(f.samples)], dtype=np.float64)
        self.bias = np.array(f.bias, dtype=np.float64)
        self.p = np.array(f.bias_p, dtype=np.float64)
        states = [_lp_state(lp) for lp in (f.rest_gyr_lp, f.rest_acc_lp, f.acc_lp)]
        self.lp_coef = np.array([s[0] for s in states], dtype=np.float64)
        self.lp_s1 = np.array([s[1] for s in states], dtype=np.float64)
        self.lp_s2 = np.array([s[2] for s in states], dtype=np.float64)
        self.lp_started = np.array([s[3] for s in states], dtype=np.bool_)
        self.acc_dist = np.array([f.acc_disturbance, *f.acc_lp_prev], dtype=np.float64)

    def write_to(self, f: FusionFilter) -> None:
        """Copy this state into ``f`` (its diagnostics are reset: the kernel does not keep them)."""
        quat, scal, scal2 = self.quat, self.scal, self.scal2
        f.q_gyr = tuple(float(v) for v in quat[0])
        f.q_acc = tuple(float(v) for v in quat[1])
        f.delta, f.rest_time, f.heading_known = float(scal[0]), float(scal[1]), bool(scal[2])
        f.mag_ref = (float(scal[3]), float(scal[4])) if scal[5] else None
        f.mag_candidate = (float(scal[6]), float(scal[7])) if scal[8] else None
        f.mag_candidate_time, f.mag_candidate_turn = float(scal[9]), float(scal[10])
        f.mag_undisturbed_time, f.samples = float(scal2[0]), int(scal2[1])
        f.bias = [float(v) for v in self.bias]
        f.bias_p = [[float(v) for v in row] for row in self.p]
        for lp, coef, s1, s2, started in zip((f.rest_gyr_lp, f.rest_acc_lp, f.acc_lp), self.lp_coef, self.lp_s1,
                                             self.lp_s2, self.lp_started, strict=True):
            _set_lp_state(lp, coef, s1, s2, bool(started))
        f.acc_disturbance = float(self.acc_dist[0])
        f.acc_lp_prev = [float(v) for v in self.acc_dist[1:]]
        f.diag = FusionDiagnostics()

    def run(self, gyro_rad_s: NDArray[np.float64], accel_m_s2: NDArray[np.float64],
            mag_gauss: NDArray[np.float64] | None, dt_s: NDArray[np.float64]
            ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``FusionFilter.update`` over the next N samples: gyro (N, 3) rad/s raw, specific force
        (N, 3) m/s², field (N, 3) or None, Δt (N,) s. Returns (q_nb (N, 4), bias (N, 3) rad/s)
        after each sample."""
        gyro = np.ascontiguousarray(gyro_rad_s, dtype=np.float64)
        accel = np.ascontiguousarray(accel_m_s2, dtype=np.float64)
        dt = np.ascontiguousarray(dt_s, dtype=np.float64)
        n = dt.size
        if gyro.shape != (n, 3) or accel.shape != (n, 3):
            raise ValueError("gyro and accel must be (N, 3) and dt (N,)")
        mag = None
        if self.use_mag and mag_gauss is not None:
            mag = np.ascontiguousarray(mag_gauss, dtype=np.float64)
            if mag.shape != (n, 3):
                raise ValueError("mag must be (N, 3)")
        q_out = np.empty((n, 4))
        bias_out = np.empty((n, 3))
        self.run_into(gyro, accel, mag, dt, q_out, bias_out)
        return q_out, bias_out

    def run_into(self, gyro: NDArray[np.float64], accel: NDArray[np.float64], mag: NDArray[np.float64] | None,
                 dt: NDArray[np.float64], q_out: NDArray[np.float64], bias_out: NDArray[np.float64]) -> None:
        """:meth:`run` writing into ``q_out`` (N, 4) and ``bias_out`` (N, 3); no checks: every
        array C-contiguous float64 of the right shape (the estimator's per-sample path). A field
        of zeros is no field."""
        use_mag = self.use_mag and mag is not None
        _kernel(gyro, accel, mag if use_mag else _NO_MAG, use_mag, dt, self.prm, self.quat, self.scal, self.scal2,
                self.bias, self.p, self.lp_coef, self.lp_s1, self.lp_s2, self.lp_started, self.acc_dist, q_out,
                bias_out)

    def time_reversed(self) -> FusionState:
        """A copy that runs on the same data backwards in time (gyro negated, samples reversed): the
        reversed gyro reads −ω − b, so the bias and the rest detector's low-passed gyro change sign."""
        back = copy.deepcopy(self)
        back.bias[:] = -back.bias
        back.lp_s1[_REST_GYR] = -back.lp_s1[_REST_GYR]
        back.lp_s2[_REST_GYR] = -back.lp_s2[_REST_GYR]
        return back


def run(f: FusionFilter, gyro_rad_s: NDArray[np.float64], accel_m_s2: NDArray[np.float64],
        mag_gauss: NDArray[np.float64] | None, dt_s: NDArray[np.float64]
        ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``f.update`` over N samples: gyro (N, 3) rad/s raw, specific force (N, 3) m/s², field
    (N, 3) or None, Δt (N,) s. Returns (q_nb (N, 4), bias (N, 3) rad/s) after each sample and
    leaves ``f`` in the state after the last one (its diagnostics are not kept up to date).
    Converts ``f`` to a :class:`FusionState` and back (tens of µs): to feed a stream, keep a
    :class:`FusionState` instead."""
    state = FusionState(f)
    out = state.run(gyro_rad_s, accel_m_s2, mag_gauss, dt_s)
    state.write_to(f)
    return out
