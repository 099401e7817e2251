"""The aided filter (:mod:`estimator.aided`) over arrays, compiled with numba.

:class:`estimator.aided.AidedFilter` is the reference: numpy, one sample at a time, dense
22×22 algebra. :class:`AidedState` runs the same recursion in one compiled loop over a chunk,
with the state in small arrays that each call advances in place (any split of a run gives
the same numbers), and the algebra written for the structure of the problem:

* the covariance prediction P ← Φ·P·Φᵀ + Q as two left-multiplications by the sparse
  Φ = I + F·T (its identity, −R·T, −[Δv_n]× and T·I blocks), P ← Φ·(Φ·P)ᵀ, about a sixth of the
  dense product's work;
* each scalar update in the expanded Joseph form P ← P − k·phᵀ − ph·kᵀ + s·k·kᵀ
  (ph = P·h, s = hᵀ·ph + r, k = ph/s), O(n²), with ph a column of P when h selects one state.

State: ``nom`` (23,) = q_nb (4), v_n (3), p_n (3), b_g (3), b_a (3), b_m (3), ḃ_g (3), d (1); ``P`` (22, 22);
the derivatives of P and of the estimate by the learned process noise scales, ``M`` (K, 22, 22) and
``xi`` (K + 3, 22) (K = ``aided.N_SCALES``; rows K, K + 1 by each receiver's lag, K + 2 by the
compass's); ``sc`` (the
scalars, layout ``_S_*``); ``counts`` (``aided.AidedCounts`` in field order); the state history
for late fixes, a ring of ``HISTORY`` rows (time, p_n, v_n).

Tests hold it to the reference to 1e-9 in every quaternion component, however it is fed.
"""

from __future__ import annotations

import dataclasses
import math

import numba
import numpy as np
from numpy.typing import NDArray

from estimator import aided, smoother
from estimator.gnss import WGS84_A_M, WGS84_E2, GnssFixes
from estimator.smoother import RN_CUT, RN_T, open_epoch, record_injection, record_update

HISTORY = aided.HISTORY_MAX
LEARN_STEP_MAX_S = aided.LEARN_STEP_MAX_S
N = aided.N_STATES
K = aided.N_SCALES
SCALE_STEP_MAX = aided.SCALE_STEP_MAX
PRIOR_INFO = aided.PRIOR_INFO
LAG_STEP_MAX_S = aided.LAG_STEP_MAX_S
XI_COMPASS = aided.XI_COMPASS
MAG_HOLD_MAX_S = aided.MAG_HOLD_MAX_S

# scalars
(_S_T, _S_AIDED, _S_EPOCH_DT, _S_DV, _S_LAST_ACCEPT, _S_POS_REJECT, _S_MAG_REJECT, _S_LAST_MAG, _S_DECL,
 _S_DECL_KNOWN, _S_DIP, _S_NORM_REF, _S_HEADING, _S_ORIGIN, _S_PLACE_DIP, _S_PLACE_DECL, _S_G, _S_FIELD_KNOWN,
 _S_LAST_FIX, _S_MAG_VERDICT) = (0, 1, 2, 3, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 18, 19, 20, 21, 22, 24)
_S_LAST_HEADING, _S_HORIZ = 25, 26  # the last heading update's time; the last epoch's horizontal specific force
_S_MAG_VAR = 27  # the learned heading noise (aided.learned_heading_noise)
# the learned process noise scales θ (K) and the information on them (K × K, row-major); per receiver
# (0, 1+): its velocity noise (horizontal, vertical), its last post-update velocity residual (3), its
# last learning fix's time (aided.AidedFilter._learn_noise)
_S_LOG_SCALES, _S_INFO, _S_VEL_VAR, _S_RESIDUAL, _S_LEARN_T = 28, 30, 34, 38, 44
_S_SCALE_T = 46  # the sample time of the last fix the process noise scales learned from
_S_LAG, _S_LAG_INFO = 47, 49  # per receiver (0, 1+): the learned lag correction (s), the information on it
_S_MAG_LAG, _S_MAG_LAG_INFO = 51, 52  # the compass's learned lag (s), the information on it
_S_IMU_DELAY = 53  # how late the IMU is against its stamps (s; aided.AidedFilter.set_imu_delay)
_S_MAG_LAST, _S_MAG_CHANGED = 54, 57  # the field as last given (3), and since when (µs): AidedFilter._note_field
_S_PLACE_DECL_VAR = 58  # the variance its error starts with, that declination (aided.declination_error_var)
_N_SCALARS = 59
# the scalar updates' scratch (``acc``): the summed score (K), the summed information (K × K), M_j·h (N),
# hᵀ·M_j·h (K), ∂ν_j (K)
_A_SCORE, _A_INFO, _A_MH = 0, K, K + K * K
_A_HMH = _A_MH + N
_A_DNU = _A_HMH + K
_A_SIZE = _A_DNU + K
MAG_USED, MAG_DISTURBED, MAG_REJECTED = (float(aided.MagVerdict.USED), float(aided.MagVerdict.DISTURBED),
                                         float(aided.MagVerdict.REJECTED))
STATUS_GNSS_AIDING, STATUS_MAG_SHIFT, STATUS_HEADING_BLIND = (aided.STATUS_GNSS_AIDING, aided.STATUS_MAG_SHIFT,
                                                              aided.STATUS_HEADING_BLIND)
_COV_ROW, _COV_COL = (np.array([i for i, _ in aided.ATTITUDE_COV], np.int64),
                      np.array([j for _, j in aided.ATTITUDE_COV], np.int64))
_PARAMS = tuple(f.name for f in dataclasses.fields(aided.AidedParams))
_P = {name: i for i, name in enumerate(_PARAMS)}
_COUNTS = tuple(f.name for f in dataclasses.fields(aided.AidedCounts))
_C = {name: i for i, name in enumerate(_COUNTS)}

# parameter indices, as compile-time constants
P_GYRO_NOISE, P_ACCEL_NOISE, P_BG_WALK, P_BA_WALK, P_EPOCH = (
    _P["gyro_noise_rad_s_sqrt_hz"], _P["accel_noise_m_s2_sqrt_hz"], _P["gyro_bias_walk_rad_s_sqrt_s"],
    _P["accel_bias_walk_m_s2_sqrt_s"], _P["cov_epoch_s"])
P_BG_CLIP, P_BA_CLIP = _P["gyro_bias_clip_deg_s"], _P["accel_bias_clip_m_s2"]
P_RG_WALK, P_RG_CLIP = _P["gyro_bias_rate_walk_rad_s2_sqrt_s"], _P["gyro_bias_rate_clip_deg_s_min"]
P_POS_FLOOR, P_POS_DEF, P_ALT_FLOOR, P_ALT_DEF = (_P["gnss_pos_sigma_floor_m"], _P["gnss_pos_sigma_default_m"],
                                                  _P["gnss_alt_sigma_floor_m"], _P["gnss_alt_sigma_default_m"])
P_VEL_FLOOR, P_VEL_DEF, P_VEL_D_EXTRA = (_P["gnss_vel_sigma_floor_m_s"], _P["gnss_vel_sigma_default_m_s"],
                                         _P["gnss_vel_d_extra_sigma_m_s"])
P_GATE, P_RESET, P_TIMEOUT, P_AGE = (_P["gnss_gate_sigmas"], _P["gnss_reset_s"], _P["gnss_timeout_s"],
                                     _P["max_fix_age_s"])
P_MAG_RATE, P_MAG_SIGMA, P_MAG_NORM, P_MAG_DIP, P_MAG_GATE, P_MAG_RESET = (
    _P["mag_rate_hz"], _P["mag_heading_sigma_deg"], _P["mag_norm_th"], _P["mag_dip_th_deg"], _P["mag_gate_sigmas"],
    _P["mag_reset_s"])
P_MAG_SIGMA_MIN, P_MAG_WINDOW = _P["mag_heading_sigma_min_deg"], _P["mag_noise_window_s"]
P_MAG_LAG_SIGMA, P_MAG_LAG_MAX = _P["mag_lag_sigma_s"], _P["mag_lag_max_s"]
P_TILT_SIGMA, P_TILT_CORR, P_MAG_AGE = _P["tilt_accel_sigma_m_s2"], _P["tilt_corr_s"], _P["mag_age_s"]
P_BM_WALK, P_BM_CLIP = _P["mag_offset_walk_sqrt_s"], _P["mag_offset_clip"]
P_DECL_CLIP = _P["declination_error_clip_deg"]
DECL = aided.DECL  # δd's index in the error state; the nominal d is nom[NOM_DECL]
NOM_DECL = 22
P_BLIND, P_HEADING_ACCEL = _P["heading_blind_s"], _P["heading_accel_m_s2"]
P_VEL_WINDOW, P_IMU_SCALE_MIN, P_WALK_SCALE_MIN, P_SCALE_WINDOW = (
    _P["gnss_vel_noise_window_s"], _P["imu_noise_scale_min"], _P["gyro_bias_walk_scale_min"],
    _P["process_noise_window_s"])
P_LAG_SIGMA, P_LAG_MAX, P_LAG_SLOPE = _P["gnss_lag_sigma_s"], _P["gnss_lag_max_s"], _P["gnss_lag_slope_s"]
V_USED, V_PARTIAL, V_GATED, V_NO_FIX, V_STALE, V_RESTART, V_REPEATED = (
    int(aided.FixVerdict.USED), int(aided.FixVerdict.PARTIAL), int(aided.FixVerdict.GATED),
    int(aided.FixVerdict.NO_FIX), int(aided.FixVerdict.STALE), int(aided.FixVerdict.RESTART),
    int(aided.FixVerdict.REPEATED))
C_USED, C_REJECTED, C_NO_FIX, C_STALE, C_RESETS, C_RESTARTS, C_MAG_USED, C_MAG_DISTURBED, C_MAG_REJECTED = (
    _C["fixes_used"], _C["fixes_rejected"], _C["fixes_no_fix"], _C["fixes_stale"], _C["position_resets"],
    _C["gnss_restarts"], _C["mag_used"], _C["mag_disturbed"], _C["mag_rejected"])
C_REPEATED = _C["fixes_repeated"]
DEG = aided.DEG


@numba.njit(cache=True, nogil=True)
def _dcm(q, R):  # pragma: no cover - compiled
    """R (3, 3) ← the rotation matrix of the unit quaternion q (body → NED)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@numba.njit(cache=True, nogil=True)
def _rotate(q, v0, v1, v2):  # pragma: no cover - compiled
    """q ⊗ v ⊗ q* for a unit quaternion."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    tx = 2.0 * (y * v2 - z * v1)
    ty = 2.0 * (z * v0 - x * v2)
    tz = 2.0 * (x * v1 - y * v0)
    return v0 + w * tx + (y * tz - z * ty), v1 + w * ty + (z * tx - x * tz), v2 + w * tz + (x * ty - y * tx)


@numba.njit(cache=True, nogil=True)
def _left_rotate(q, a0, a1, a2):  # pragma: no cover - compiled
    """q ← normalize(exp(a) ⊗ q), with the sign of quaternion.normalize (w ≥ 0)."""
    angle = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    half = 0.5 * angle
    s = math.sin(half) / angle if angle > 0.0 else 0.5
    pw, px, py, pz = math.cos(half), s * a0, s * a1, s * a2
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    _set_normalized(q, pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                    pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw)


@numba.njit(cache=True, nogil=True)
def _set_normalized(q, w, x, y, z):  # pragma: no cover - compiled
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    q[0], q[1], q[2], q[3] = w / n, x / n, y / n, z / n


@numba.njit(cache=True, nogil=True)
def phi_left(M, R, dv, T, aided):  # pragma: no cover - compiled
    """M ← Φ·M in place, Φ = :func:`aided.transition`: rows of δθ get −R·T·M_bg, rows of δb_g
    T·M_ḃg; aided, rows of δv get −[Δv]×·M_θ − R·T·M_ba and rows of δp get T·M_v (old rows on
    the right)."""
    n = M.shape[1]
    for c in range(n):
        th0, th1, th2 = M[0, c], M[1, c], M[2, c]
        g0, g1, g2 = M[9, c], M[10, c], M[11, c]
        M[0, c] = th0 - T * (R[0, 0] * g0 + R[0, 1] * g1 + R[0, 2] * g2)
        M[1, c] = th1 - T * (R[1, 0] * g0 + R[1, 1] * g1 + R[1, 2] * g2)
        M[2, c] = th2 - T * (R[2, 0] * g0 + R[2, 1] * g1 + R[2, 2] * g2)
        M[9, c] = g0 + T * M[18, c]
        M[10, c] = g1 + T * M[19, c]
        M[11, c] = g2 + T * M[20, c]
        if aided:
            v0, v1, v2 = M[3, c], M[4, c], M[5, c]
            a0, a1, a2 = M[12, c], M[13, c], M[14, c]
            # −[Δv]×·θ = θ × Δv
            M[3, c] = v0 + (th1 * dv[2] - th2 * dv[1]) - T * (R[0, 0] * a0 + R[0, 1] * a1 + R[0, 2] * a2)
            M[4, c] = v1 + (th2 * dv[0] - th0 * dv[2]) - T * (R[1, 0] * a0 + R[1, 1] * a1 + R[1, 2] * a2)
            M[5, c] = v2 + (th0 * dv[1] - th1 * dv[0]) - T * (R[2, 0] * a0 + R[2, 1] * a1 + R[2, 2] * a2)
            M[6, c] += T * v0
            M[7, c] += T * v1
            M[8, c] += T * v2


@numba.njit(cache=True, nogil=True)
def _learning(prm):  # pragma: no cover - compiled
    """Whether any process noise scale is learned (else M and ξ_0..K−1 stay zero and are not moved)."""
    return prm[P_IMU_SCALE_MIN] < 1.0 or prm[P_WALK_SCALE_MIN] < 1.0


@numba.njit(cache=True, nogil=True)
def _learning_lag(prm):  # pragma: no cover - compiled
    """Whether the receivers' lags are learned (else ξ_K, ξ_K+1 stay zero and are not moved)."""
    return prm[P_LAG_SIGMA] > 0.0


@numba.njit(cache=True, nogil=True)
def _lag_row_moves(prm, jj):  # pragma: no cover - compiled
    """Whether ξ's row ``jj`` ≥ K, a lag's, is carried (its lag learned): the receivers', the compass's."""
    return _learning_lag(prm) if jj < XI_COMPASS else prm[P_MAG_LAG_SIGMA] > 0.0


@numba.njit(cache=True, nogil=True)
def _predict_covariance(C, R, dv, T, aided, work):  # pragma: no cover - compiled
    """C ← Φ·C·Φᵀ, symmetric."""
    phi_left(C, R, dv, T, aided)  # C ← Φ·C
    for i in range(N):
        for j in range(N):
            work[i, j] = C[j, i]
    phi_left(work, R, dv, T, aided)  # Φ·(Φ·C)ᵀ = Φ·C·Φᵀ
    for i in range(N):
        for j in range(N):
            C[i, j] = 0.5 * (work[i, j] + work[j, i])


@numba.njit(cache=True, nogil=True)
def _predict(nom, P, M, xi, sc, prm, R, work, ep, rn):  # pragma: no cover - compiled
    """Φ·P·Φᵀ + Q over the epoch since the last prediction (aided.AidedFilter._predict), and the
    derivatives M, ξ; recorded for the smoother when ``ep`` has rows (also without a prediction
    after a cut)."""
    T = sc[_S_EPOCH_DT]
    if ep.shape[0] > 0 and (T > 0.0 or rn[RN_CUT] != 0.0):
        _dcm(nom[0:4], R)
        open_epoch(ep, rn, max(T, 0.0), sc[_S_AIDED], R, sc[_S_DV:_S_DV + 3], P)
    if T <= 0.0:
        return
    aided = sc[_S_AIDED] != 0.0
    _dcm(nom[0:4], R)
    dv = sc[_S_DV:_S_DV + 3]
    _predict_covariance(P, R, dv, T, aided, work)
    imu = math.exp(sc[_S_LOG_SCALES])
    qg = imu * prm[P_GYRO_NOISE] ** 2 * T
    qbg = math.exp(sc[_S_LOG_SCALES + 1]) * prm[P_BG_WALK] ** 2 * T
    qba = prm[P_BA_WALK] ** 2 * T
    qv = imu * prm[P_ACCEL_NOISE] ** 2 * T if aided else 0.0
    qbm = prm[P_BM_WALK] ** 2 * T
    qrg = prm[P_RG_WALK] ** 2 * T
    if _learning(prm):  # ∂Q/∂θ: θ_0 scales the white noises, θ_1 the bias walk
        for jj in range(K):
            _predict_covariance(M[jj], R, dv, T, aided, work)
            phi_left(xi[jj].reshape((N, 1)), R, dv, T, aided)
        for i in range(3):
            M[0, i, i] += qg
            M[0, 3 + i, 3 + i] += qv
            M[1, 9 + i, 9 + i] += qbg
    for jj in range(K, XI_COMPASS + 1):  # ξ_δ moves with the state
        if _lag_row_moves(prm, jj):
            phi_left(xi[jj].reshape((N, 1)), R, dv, T, aided)
    for i in range(3):
        P[i, i] += qg
        P[3 + i, 3 + i] += qv
        P[9 + i, 9 + i] += qbg
        P[12 + i, 12 + i] += qba
        P[15 + i, 15 + i] += qbm
        P[18 + i, 18 + i] += qrg
    sc[_S_EPOCH_DT] = 0.0
    sc[_S_DV] = sc[_S_DV + 1] = sc[_S_DV + 2] = 0.0


@numba.njit(cache=True, nogil=True)
def _scalar(P, M, xi, dx, h, idx, y, r, ph, k, ep, up, rn, prm, acc, scored, rcv=-1,
            direct=0.0):  # pragma: no cover - compiled
    """One scalar measurement of the sequence (aided.AidedFilter._update): h a row (N,), or the
    state ``idx`` ≥ 0 alone. Updates the error state dx, P (expanded Joseph form) and the
    derivatives M, ξ in place; ``scored``: adds its score and information on the process noise
    scales to ``acc`` (aided.scale_scores); ``rcv`` (−1: none) the receiver whose fix this is,
    ``direct`` how its innovation moves with that receiver's lag (ξ_K+rcv); recorded for the
    smoother when ``ep`` has rows."""
    n = N
    if idx >= 0:
        for i in range(n):
            ph[i] = P[i, idx]
        hdx = dx[idx]
        s = ph[idx] + r
    else:
        hdx = 0.0
        for i in range(n):
            total = 0.0
            for j in range(n):
                total += P[i, j] * h[j]
            ph[i] = total
            hdx += h[i] * dx[i]
        s = r
        for i in range(n):
            s += h[i] * ph[i]
    innovation = y - hdx
    for i in range(n):
        k[i] = ph[i] / s
    if ep.shape[0] > 0:
        record_update(ep, up, rn, P, idx, h, s, innovation, k)
    for i in range(n):
        dx[i] += k[i] * innovation
    for i in range(n):
        for j in range(i, n):
            v = P[i, j] - k[i] * ph[j] - ph[i] * k[j] + s * k[i] * k[j]
            P[i, j] = v
            P[j, i] = v
    if _learning(prm):
        _sensitivities(M, xi, h, idx, innovation, s, k, prm, acc, scored)
    for jj in range(K, XI_COMPASS + 1):
        if _lag_row_moves(prm, jj):
            d_nu = direct if jj == K + rcv else 0.0
            if idx >= 0:
                d_nu -= xi[jj, idx]
            else:
                for i in range(n):
                    d_nu -= h[i] * xi[jj, i]
            for i in range(n):
                xi[jj, i] += k[i] * d_nu


@numba.njit(cache=True, nogil=True)
def _sensitivities(M, xi, h, idx, innovation, s, k, prm, acc, scored):  # pragma: no cover - compiled
    """M_j, ξ_j through one scalar update of gain k, innovation ν and variance s (see
    aided.AidedFilter._update); ``scored``: its aided.scale_scores added to ``acc``."""
    mh = acc[_A_MH:_A_MH + N]
    hmh = acc[_A_HMH:_A_HMH + K]
    d_nu = acc[_A_DNU:_A_DNU + K]
    for jj in range(K):
        Mj = M[jj]
        if idx >= 0:
            for i in range(N):
                mh[i] = Mj[i, idx]
            hmh[jj] = mh[idx]
            d_nu[jj] = -xi[jj, idx]
        else:
            hm, dn = 0.0, 0.0
            for i in range(N):
                total = 0.0
                for c in range(N):
                    total += Mj[i, c] * h[c]
                mh[i] = total
            for i in range(N):
                hm += h[i] * mh[i]
                dn -= h[i] * xi[jj, i]
            hmh[jj], d_nu[jj] = hm, dn
        g = hmh[jj]
        for i in range(N):
            xi[jj, i] += (mh[i] - k[i] * g) / s * innovation + k[i] * d_nu[jj]
        for i in range(N):
            for j in range(i, N):
                v = Mj[i, j] - k[i] * mh[j] - mh[i] * k[j] + g * k[i] * k[j]
                Mj[i, j] = v
                Mj[j, i] = v
    if scored:
        nis = min(innovation * innovation / s, prm[P_GATE] ** 2)
        z = math.copysign(math.sqrt(nis), innovation) / math.sqrt(s)
        for a in range(K):
            ga = hmh[a] / s
            acc[_A_SCORE + a] += 0.5 * ga * (nis - 1.0) - z * d_nu[a]
            for b in range(K):
                acc[_A_INFO + K * a + b] += 0.5 * ga * hmh[b] / s + d_nu[a] * d_nu[b] / s


@numba.njit(cache=True, nogil=True)
def _inject(nom, xi, dx, prm, hist, hs, ep, rn):  # pragma: no cover - compiled
    """Fold the error state into the nominal state (aided.AidedFilter._inject), the history too; a
    bias held at its bound no longer depends on the noise scales (ξ)."""
    if ep.shape[0] > 0:
        record_injection(ep, rn, dx[0], dx[1], dx[2])
    _left_rotate(nom[0:4], dx[0], dx[1], dx[2])
    for i in range(3):
        nom[4 + i] += dx[3 + i]
        nom[7 + i] += dx[6 + i]
    clip_g = prm[P_BG_CLIP] * DEG
    clip_a = prm[P_BA_CLIP]
    clip_m = prm[P_BM_CLIP]
    clip_r = prm[P_RG_CLIP] * aided.DEG_S_PER_MIN
    clip_d = prm[P_DECL_CLIP] * DEG
    nom[NOM_DECL] = min(max(nom[NOM_DECL] + dx[DECL], -clip_d), clip_d)
    if abs(nom[NOM_DECL]) >= clip_d:
        for jj in range(xi.shape[0]):
            xi[jj, DECL] = 0.0
    for i in range(3):
        nom[10 + i] = min(max(nom[10 + i] + dx[9 + i], -clip_g), clip_g)
        nom[13 + i] = min(max(nom[13 + i] + dx[12 + i], -clip_a), clip_a)
        nom[16 + i] = min(max(nom[16 + i] + dx[15 + i], -clip_m), clip_m)
        nom[19 + i] = min(max(nom[19 + i] + dx[18 + i], -clip_r), clip_r)
        for first, clip in ((9, clip_g), (12, clip_a), (15, clip_m), (18, clip_r)):
            if abs(nom[first + 1 + i]) >= clip:
                for jj in range(xi.shape[0]):
                    xi[jj, first + i] = 0.0
    _shift_history(hist, hs, dx[6], dx[7], dx[8], dx[3], dx[4], dx[5])


@numba.njit(cache=True, nogil=True)
def _shift_history(hist, hs, p0, p1, p2, v0, v1, v2):  # pragma: no cover - compiled
    size = hist.shape[0]
    for m in range(hs[1]):
        r = (hs[0] + m) % size
        hist[r, 1] += p0
        hist[r, 2] += p1
        hist[r, 3] += p2
        hist[r, 4] += v0
        hist[r, 5] += v1
        hist[r, 6] += v2


@numba.njit(cache=True, nogil=True)
def _history_at(hist, hs, t, col, out):  # pragma: no cover - compiled
    """The history's columns col..col+2 at time ``t`` (aided.AidedFilter._state_at): interpolated
    between the rows about it, the newest row's from its time on, the oldest's before it."""
    size = hist.shape[0]
    newest = (hs[0] + hs[1] - 1) % size
    if t >= hist[newest, 0]:
        row_a, row_b, a = newest, newest, 0.0
    elif t < hist[hs[0], 0]:
        row_a, row_b, a = hs[0], hs[0], 0.0
    else:
        m = hs[1] - 1
        while m > 0 and hist[(hs[0] + m - 1) % size, 0] > t:
            m -= 1
        row_a, row_b = (hs[0] + m - 1) % size, (hs[0] + m) % size
        t0, t1 = hist[row_a, 0], hist[row_b, 0]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
    for i in range(3):
        out[i] = hist[row_a, col + i] + a * (hist[row_b, col + i] - hist[row_a, col + i])


@numba.njit(cache=True, nogil=True)
def _acceleration_at(hist, hs, t, prm, out):  # pragma: no cover - compiled
    """The nominal acceleration about ``t`` (aided.AidedFilter._acceleration_at)."""
    size = hist.shape[0]
    w = prm[P_LAG_SLOPE] * 1e6
    lo = max(t - w, hist[hs[0], 0])
    hi = min(t + w, hist[(hs[0] + hs[1] - 1) % size, 0])
    if not hi > lo:
        out[:] = 0.0
        return
    v_lo = np.empty(3)
    _history_at(hist, hs, lo, 4, v_lo)
    _history_at(hist, hs, hi, 4, out)
    for i in range(3):
        out[i] = (out[i] - v_lo[i]) / ((hi - lo) * 1e-6)


@numba.njit(cache=True, nogil=True)
def _decouple(P, first):  # pragma: no cover - compiled
    """Zero the rows and columns of states first..first+2 except their diagonal."""
    for i in range(first, first + 3):
        d = P[i, i]
        for j in range(N):
            P[i, j] = 0.0
            P[j, i] = 0.0
        P[i, i] = d


@numba.njit(cache=True, nogil=True)
def _clear(P, M, xi, first, count=3):  # pragma: no cover - compiled
    """Zero the rows and columns of states first..first+count−1 in P and each M_j, and those of each ξ_j."""
    for i in range(first, first + count):
        for c in range(N):
            P[i, c] = 0.0
            P[c, i] = 0.0
            for jj in range(K):
                M[jj, i, c] = 0.0
                M[jj, c, i] = 0.0
        for jj in range(xi.shape[0]):
            xi[jj, i] = 0.0


@numba.njit(cache=True, nogil=True)
def _ecef(lat_deg, lon_deg, alt):  # pragma: no cover - compiled
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    return (n + alt) * c * math.cos(lon), (n + alt) * c * math.sin(lon), (n * (1.0 - WGS84_E2) + alt) * s


@numba.njit(cache=True, nogil=True)
def _local_ned(lat, lon, alt, o_lat, o_lon, o_alt):  # pragma: no cover - compiled
    """gnss.to_local_ned for one point."""
    x, y, z = _ecef(lat, lon, alt)
    x0, y0, z0 = _ecef(o_lat, o_lon, o_alt)
    dx, dy, dz = x - x0, y - y0, z - z0
    la, lo = math.radians(o_lat), math.radians(o_lon)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    return (-sl * co * dx - sl * so * dy + cl * dz, -so * dx + co * dy, -cl * co * dx - cl * so * dy - sl * dz)


@numba.njit(cache=True, nogil=True)
def _sigma(reported, floor, default):  # pragma: no cover - compiled
    return max(reported, floor) if (math.isfinite(reported) and reported > 0.0) else default


@numba.njit(cache=True, nogil=True)
def _set_declination(nom, sc, declination, rn):  # pragma: no cover - compiled
    rn[RN_CUT] = 1.0  # the heading jumps: the smoother does not reach across
    _left_rotate(nom[0:4], 0.0, 0.0, declination - sc[_S_DECL])
    sc[_S_DECL] = declination
    sc[_S_DECL_KNOWN] = 1.0


@numba.njit(cache=True, nogil=True)
def _apply_field(nom, P, M, xi, sc, prm, rn):  # pragma: no cover - compiled
    """The earth field looked up for the placing fix (aided.AidedFilter.place): expected dip and,
    unless given, the declination, and its error's variance afresh."""
    sc[_S_FIELD_KNOWN] = 1.0
    if sc[_S_PLACE_DIP] == sc[_S_PLACE_DIP]:
        sc[_S_DIP] = sc[_S_PLACE_DIP]
    if sc[_S_DECL_KNOWN] == 0.0 and sc[_S_PLACE_DECL] == sc[_S_PLACE_DECL]:
        _set_declination(nom, sc, sc[_S_PLACE_DECL], rn)
        _clear(P, M, xi, DECL, 1)
        nom[NOM_DECL] = 0.0
        P[DECL, DECL] = sc[_S_PLACE_DECL_VAR]


@numba.njit(cache=True, nogil=True)
def _fix(nom, P, M, xi, sc, counts, prm, hist, hs, f_t, f_usable, f_rcv, f_lat, f_lon, f_alt, f_vel, f_hacc, f_vacc,
         f_sacc, j, field_at, rec, R, work, dx, h, ph, kk, acc, ep, up, rn):  # pragma: no cover - compiled
    """Receiver fix j (aided.AidedFilter.fix); ``field_at`` is the placing fix's index (−1: none here);
    its record (aided.FIX_RECORD, NaN-filled) goes to ``rec``."""
    if not f_usable[j]:
        counts[C_NO_FIX] += 1
        rec[0] = V_NO_FIX
        return
    rcv = min(f_rcv[j], 1)
    slot = _S_LAST_FIX + rcv
    if float(f_t[j]) == sc[slot]:
        counts[C_REPEATED] += 1
        rec[0] = V_REPEATED
        return
    sc[slot] = float(f_t[j])
    lat, lon, alt = f_lat[j], f_lon[j], f_alt[j]
    if sc[_S_ORIGIN] != sc[_S_ORIGIN]:  # the first usable fix is the origin of the local position
        sc[_S_ORIGIN], sc[_S_ORIGIN + 1], sc[_S_ORIGIN + 2] = lat, lon, alt
    if j == field_at:
        _apply_field(nom, P, M, xi, sc, prm, rn)
    # the state at the fix's own time (its stamp less the learned lag), from the history; unaided,
    # velocity and position stand still: any time will do
    size = hist.shape[0]
    t_fix = float(f_t[j])
    t_then = t_fix - sc[_S_LAG + rcv] * 1e6
    if t_then < hist[hs[0], 0] and sc[_S_AIDED] != 0.0:
        counts[C_STALE] += 1
        rec[0] = V_STALE
        return
    pos_then = np.empty(3)
    vel_then = np.empty(3)
    _history_at(hist, hs, t_then, 1, pos_then)
    _history_at(hist, hs, t_then, 4, vel_then)
    z0, z1, z2 = _local_ned(lat, lon, alt, sc[_S_ORIGIN], sc[_S_ORIGIN + 1], sc[_S_ORIGIN + 2])
    y_pos = np.array([z0 - pos_then[0], z1 - pos_then[1], z2 - pos_then[2]])
    sig_h = _sigma(f_hacc[j], prm[P_POS_FLOOR], prm[P_POS_DEF])
    sig_v = _sigma(f_vacc[j], prm[P_ALT_FLOOR], prm[P_ALT_DEF])
    sig_vel = _sigma(f_sacc[j], prm[P_VEL_FLOOR], prm[P_VEL_DEF])
    now = sc[_S_T]
    _predict(nom, P, M, xi, sc, prm, R, work, ep, rn)
    r_pos = np.array([sig_h * sig_h, sig_h * sig_h, sig_v * sig_v])
    if sc[_S_AIDED] == 0.0:  # restart: velocity and position from the fix
        rec[0] = V_RESTART
        for i in range(3):
            rec[1 + i] = y_pos[i]
            rec[4 + i] = f_vel[j, i] - vel_then[i]
            dvel = f_vel[j, i] - vel_then[i] if math.isfinite(f_vel[j, i]) else 0.0
            nom[7 + i] += y_pos[i]
            nom[4 + i] += dvel
            for mm in range(hs[1]):
                r = (hs[0] + mm) % size
                hist[r, 1 + i] += y_pos[i]
                hist[r, 4 + i] += dvel
        for first in (3, 6):
            _clear(P, M, xi, first)
        for i in range(3):
            sv = sig_vel if math.isfinite(f_vel[j, i]) else 3.0 * prm[P_VEL_DEF]
            P[3 + i, 3 + i] = sv * sv
            P[6 + i, 6 + i] = r_pos[i]
        sc[_S_RESIDUAL:_S_RESIDUAL + 6] = np.nan
        sc[_S_LEARN_T:_S_LEARN_T + 2] = np.nan  # an outage is no interval to learn over
        sc[_S_SCALE_T] = np.nan
        sc[_S_AIDED] = 1.0
        rn[RN_CUT] = 1.0
        counts[C_RESTARTS] += 1
        sc[_S_LAST_ACCEPT] = now
        counts[C_USED] += 1
        return
    gate2 = prm[P_GATE] ** 2
    pos_ok = True
    for i in range(3):
        if not y_pos[i] ** 2 <= gate2 * (P[6 + i, 6 + i] + r_pos[i]):
            pos_ok = False
    y_vel = np.empty(3)
    r_cfg = np.empty(3)
    r_vel = np.empty(3)
    s_vel = np.empty(3)
    vel_ok = True
    for i in range(3):
        y_vel[i] = f_vel[j, i] - vel_then[i]
        r_cfg[i] = sig_vel * sig_vel + (prm[P_VEL_D_EXTRA] ** 2 if i == 2 else 0.0)
        learned = sc[_S_VEL_VAR + 2 * rcv + (1 if i == 2 else 0)]
        if learned != learned:
            r_vel[i] = r_cfg[i]
        elif math.isfinite(f_sacc[j]) and f_sacc[j] > 0.0:  # reported: never below this fix's own accuracy
            r_vel[i] = max(learned, r_cfg[i])
        else:
            r_vel[i] = learned
        s_vel[i] = P[3 + i, 3 + i] + r_vel[i]
        if math.isfinite(y_vel[i]) and not y_vel[i] ** 2 <= gate2 * s_vel[i]:
            vel_ok = False
    dt_learn = _learn_step_s(sc[_S_LEARN_T + rcv], t_fix)
    sc[_S_LEARN_T + rcv] = t_fix
    _learn_noise(sc, prm, rcv, dt_learn, y_vel, r_cfg, vel_ok)
    a_then = np.zeros(3)  # the velocity innovations' direct sensitivity to the lag
    if _learning_lag(prm):  # a gated fix teaches nothing, but its interval counts
        _acceleration_at(hist, hs, t_then, prm, a_then)
        d_nu = np.empty(3)
        for i in range(3):
            d_nu[i] = a_then[i] - xi[K + rcv, 3 + i]
        _learn_lag(sc, prm, rcv, y_vel, s_vel, d_nu, dt_learn / prm[P_SCALE_WINDOW], vel_ok)
    rec[0] = V_USED
    for i in range(3):
        rec[1 + i] = y_pos[i]
        rec[4 + i] = y_vel[i]
        rec[7 + i] = s_vel[i]
    if pos_ok:
        sc[_S_POS_REJECT] = np.nan
    elif sc[_S_POS_REJECT] != sc[_S_POS_REJECT]:
        sc[_S_POS_REJECT] = now
    if not pos_ok and now - sc[_S_POS_REJECT] >= prm[P_RESET] * 1e6:
        for i in range(3):
            nom[7 + i] += y_pos[i]
        _shift_history(hist, hs, y_pos[0], y_pos[1], y_pos[2], 0.0, 0.0, 0.0)
        _clear(P, M, xi, 6)
        if _learning_lag(prm):  # the fix's p − p̂(t − δ) moves with δ by v(t − δ)
            for i in range(3):
                xi[K + rcv, 6 + i] = vel_then[i]
        for i in range(3):
            P[6 + i, 6 + i] = r_pos[i]
            y_pos[i] = 0.0
        sc[_S_POS_REJECT] = np.nan
        rn[RN_CUT] = 1.0
        counts[C_RESETS] += 1
        pos_ok = True
    if not (pos_ok and vel_ok):
        counts[C_REJECTED] += 1
        rec[0] = V_PARTIAL if (pos_ok or vel_ok) else V_GATED
        if not vel_ok and not pos_ok:
            return
    dx[:] = 0.0
    acc[:] = 0.0
    if vel_ok:
        for i in range(3):
            if math.isfinite(y_vel[i]):
                _scalar(P, M, xi, dx, h, 3 + i, y_vel[i], r_vel[i], ph, kk, ep, up, rn, prm, acc, True, rcv,
                        a_then[i])
    if pos_ok:
        for i in range(3):
            _scalar(P, M, xi, dx, h, 6 + i, y_pos[i], r_pos[i], ph, kk, ep, up, rn, prm, acc, False, rcv,
                    vel_then[i])
    _inject(nom, xi, dx, prm, hist, hs, ep, rn)
    if vel_ok:
        for i in range(3):
            sc[_S_RESIDUAL + 3 * rcv + i] = y_vel[i] - dx[3 + i]
        dt_s = _learn_step_s(sc[_S_SCALE_T], t_fix)
        sc[_S_SCALE_T] = t_fix
        _learn_scales(sc, prm, acc, dt_s / prm[P_SCALE_WINDOW])
    sc[_S_LAST_ACCEPT] = now
    if pos_ok and vel_ok:
        counts[C_USED] += 1


@numba.njit(cache=True, nogil=True)
def _learn_step_s(last, t):  # pragma: no cover - compiled
    """aided.learn_step_s (``last`` NaN: no fix since the start or an outage)."""
    return 0.0 if last != last else min(max(t - last, 0.0) * 1e-6, LEARN_STEP_MAX_S)


@numba.njit(cache=True, nogil=True)
def _learn_noise(sc, prm, rcv, dt_s, y_vel, r_cfg, vel_ok):  # pragma: no cover - compiled
    """The receiver's velocity noise after one more fix, ``dt_s`` after the last it learned from
    (aided.AidedFilter._learn_noise, aided.learned_velocity_noise)."""
    gate2 = prm[P_GATE] ** 2
    if vel_ok:
        for group in range(2):
            lo, hi = (0, 2) if group == 0 else (2, 3)  # the components: horizontal, vertical
            total, n = 0.0, 0
            var = sc[_S_VEL_VAR + 2 * rcv + group]
            base = var if var == var else r_cfg[lo]
            cap = gate2 * base
            for i in range(lo, hi):
                prev = sc[_S_RESIDUAL + 3 * rcv + i]
                if math.isfinite(y_vel[i]) and math.isfinite(prev):
                    d = y_vel[i] - prev
                    total += min(0.5 * d * d, cap)
                    n += 1
            if n > 0:
                a = min(dt_s / prm[P_VEL_WINDOW], 1.0)
                floor = prm[P_VEL_FLOOR] ** 2 + (prm[P_VEL_D_EXTRA] ** 2 if group == 1 else 0.0)
                sc[_S_VEL_VAR + 2 * rcv + group] = max(base + a * (total / n - base), floor)
    for i in range(3):
        sc[_S_RESIDUAL + 3 * rcv + i] = np.nan


@numba.njit(cache=True, nogil=True)
def _learn_lag(sc, prm, rcv, nu, s, d_nu, alpha, used):  # pragma: no cover - compiled
    """The receiver's lag correction after one more fix (aided.learned_lag; ``d_nu`` = ∂ν/∂δ);
    ``used``: its velocity passed the gate (else it only fades the information)."""
    score, fix_info = 0.0, 0.0
    for i in range(3):
        if used:
            term, info = _lag_term(nu[i], s[i], d_nu[i], prm[P_GATE])
            score += term
            fix_info += info
    _lag_move(sc, _S_LAG + rcv, _S_LAG_INFO + rcv, prm[P_LAG_SIGMA] ** -2, prm[P_LAG_MAX], score, fix_info, alpha)


@numba.njit(cache=True, nogil=True)
def _lag_term(nu, s, d_nu, gate_sigmas):  # pragma: no cover - compiled
    """One innovation's score and information on a lag (aided.lag_step): none unless finite."""
    if math.isfinite(nu) and math.isfinite(d_nu) and s > 0.0:
        nis = min(nu * nu / s, gate_sigmas**2)
        return -math.copysign(math.sqrt(nis), nu) * d_nu / math.sqrt(s), d_nu * d_nu / s
    return 0.0, 0.0


@numba.njit(cache=True, nogil=True)
def _lag_move(sc, lag, lag_info, prior, lag_max, score, new_info, alpha):  # pragma: no cover - compiled
    """The lag in ``sc[lag]`` and its information in ``sc[lag_info]`` after a measurement's score and
    information (aided.lag_step)."""
    if not (math.isfinite(score) and math.isfinite(new_info)):
        score, new_info = 0.0, 0.0
    info = (1.0 - min(alpha, 1.0)) * (sc[lag_info] - prior) + prior + new_info
    sc[lag_info] = info
    step = min(max(score / info, -LAG_STEP_MAX_S), LAG_STEP_MAX_S) if info > 0.0 else 0.0
    sc[lag] = min(max(sc[lag] + step, -lag_max), lag_max)


@numba.njit(cache=True, nogil=True)
def _learn_scales(sc, prm, acc, alpha):  # pragma: no cover - compiled
    """The process noise scales after one more fix (aided.learned_scales, K = 2): the information
    gathered fades by ``alpha`` and gains the fix's, then a Gauss–Newton step on the scales not
    held at a bound."""
    finite = True
    for m in range(K + K * K):
        finite = finite and math.isfinite(acc[m])
    keep = 1.0 - min(alpha, 1.0)
    for m in range(K * K):
        prior = PRIOR_INFO if m % (K + 1) == 0 else 0.0
        sc[_S_INFO + m] = keep * (sc[_S_INFO + m] - prior) + prior + (acc[_A_INFO + m] if finite else 0.0)
    if not finite:
        return
    a, b, c, d = sc[_S_INFO], sc[_S_INFO + 1], sc[_S_INFO + 2], sc[_S_INFO + 3]
    g0, g1 = acc[_A_SCORE], acc[_A_SCORE + 1]
    t0, t1 = sc[_S_LOG_SCALES], sc[_S_LOG_SCALES + 1]
    lows = (math.log(prm[P_IMU_SCALE_MIN]), math.log(prm[P_WALK_SCALE_MIN]))
    free0 = not ((t0 >= 0.0 and g0 > 0.0) or (t0 <= lows[0] and g0 < 0.0))
    free1 = not ((t1 >= 0.0 and g1 > 0.0) or (t1 <= lows[1] and g1 < 0.0))
    if free0 and free1:
        det = a * d - b * c
        steps = ((d * g0 - b * g1) / det, (a * g1 - c * g0) / det) if det > 0.0 else (0.0, 0.0)
    else:
        steps = (g0 / a if free0 else 0.0, g1 / d if free1 else 0.0)
    for m in range(K):
        step = min(max(steps[m], -SCALE_STEP_MAX), SCALE_STEP_MAX) if math.isfinite(steps[m]) else 0.0
        sc[_S_LOG_SCALES + m] = min(max(sc[_S_LOG_SCALES + m] + step, lows[m]), 0.0)


@numba.njit(cache=True, nogil=True)
def _usable_field(m0, m1, m2):  # pragma: no cover - compiled
    """Whether a magnetometer sample is a field (aided.usable_field)."""
    return math.isfinite(m0) and math.isfinite(m1) and math.isfinite(m2) and not (m0 == 0.0 and m1 == 0.0 and m2 == 0.0)


@numba.njit(cache=True, nogil=True)
def _note_field(sc, m0, m1, m2):  # pragma: no cover - compiled
    """Note when the field changes (aided.AidedFilter._note_field); NaN held: none yet."""
    if not _usable_field(m0, m1, m2):
        return
    if not (m0 == sc[_S_MAG_LAST] and m1 == sc[_S_MAG_LAST + 1] and m2 == sc[_S_MAG_LAST + 2]):
        sc[_S_MAG_LAST], sc[_S_MAG_LAST + 1], sc[_S_MAG_LAST + 2] = m0, m1, m2
        sc[_S_MAG_CHANGED] = sc[_S_T]


@numba.njit(cache=True, nogil=True)
def _magnetometer(nom, P, M, xi, sc, counts, prm, m0, m1, m2, w0, w1, w2, R, hist, hs, dx, h, ph, kk, acc, ep, up,
                  rn):  # pragma: no cover - compiled
    """A heading update from the field, the vehicle rotating at (w0, w1, w2) (NED) (aided.AidedFilter._magnetometer)."""
    if not _usable_field(m0, m1, m2):
        return
    t = sc[_S_T]
    if sc[_S_LAST_MAG] == sc[_S_LAST_MAG] and t - sc[_S_LAST_MAG] < 1e6 / prm[P_MAG_RATE] - 1.0:
        return
    learn_s = _learn_step_s(sc[_S_LAST_MAG], t)
    sc[_S_LAST_MAG] = t
    if sc[_S_NORM_REF] != sc[_S_NORM_REF]:
        sc[_S_NORM_REF] = math.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
    ref = sc[_S_NORM_REF]
    n0, n1, n2 = _rotate(nom[0:4], m0 - ref * nom[16], m1 - ref * nom[17], m2 - ref * nom[18])
    norm = math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    dip = math.asin(max(-1.0, min(1.0, n2 / norm))) if norm > 0.0 else 0.0
    dip_ref = sc[_S_DIP] if sc[_S_DIP] == sc[_S_DIP] else dip
    disturbed = (abs(norm - sc[_S_NORM_REF]) > prm[P_MAG_NORM] * sc[_S_NORM_REF]
                 or abs(dip - dip_ref) > prm[P_MAG_DIP] * DEG)
    if disturbed or math.hypot(n0, n1) < 0.05 * norm:
        counts[C_MAG_DISTURBED] += 1
        sc[_S_MAG_VERDICT] = MAG_DISTURBED
        return
    h2 = n0 * n0 + n1 * n1
    tilt0, tilt1 = -n2 * n0 / h2, -n2 * n1 / h2  # H's tilt share (aided.heading_row)
    rate_h = tilt0 * w0 + tilt1 * w1 + w2  # the field's heading rate
    hold_s = min((t - sc[_S_MAG_CHANGED]) * 1e-6, MAG_HOLD_MAX_S)  # the field given this long ago, unchanged
    y = (sc[_S_DECL] + nom[NOM_DECL] - math.atan2(n1, n0)
         + rate_h * (sc[_S_MAG_LAG] + hold_s - sc[_S_IMU_DELAY]))  # the heading then
    y = math.atan2(math.sin(y), math.cos(y))
    if sc[_S_HEADING] == 0.0:
        _left_rotate(nom[0:4], 0.0, 0.0, y)
        rn[RN_CUT] = 1.0
        for jj in range(xi.shape[0]):
            xi[jj, 2] = 0.0  # the heading is the field's now
        sc[_S_HEADING] = 1.0
        sc[_S_LAST_HEADING] = t
        sc[_S_MAG_VERDICT] = MAG_USED
        return
    lag_var = 1.0 / sc[_S_MAG_LAG_INFO] if sc[_S_MAG_LAG_INFO] > 0.0 else 0.0
    age_var = rate_h * rate_h * (prm[P_MAG_AGE] ** 2 + lag_var)
    r = sc[_S_MAG_VAR] + age_var
    # H: on δθ the tilt's share through the field's dip, and e_z; on δb_m the heading's change with the offset
    _dcm(nom[0:4], R)
    h[:] = 0.0
    h[0] = tilt0
    h[1] = tilt1
    h[2] = 1.0
    for j in range(3):
        h[15 + j] = -ref * (n0 * R[1, j] - n1 * R[0, j]) / h2
    h[DECL] = -1.0
    hph = 0.0
    for i in range(N):
        if h[i] != 0.0:
            for j in range(N):
                hph += h[i] * P[i, j] * h[j]
    s = hph + r
    # the learned heading noise (aided.learned_heading_noise)
    top = (prm[P_MAG_SIGMA] * DEG) ** 2
    excess = min(y * y, prm[P_MAG_GATE] ** 2 * top) - (hph + age_var)
    var = sc[_S_MAG_VAR] + (excess - sc[_S_MAG_VAR]) / max(prm[P_MAG_WINDOW] * prm[P_MAG_RATE], 1.0)
    sc[_S_MAG_VAR] = min(max(var, (prm[P_MAG_SIGMA_MIN] * DEG) ** 2), top)
    gated = y * y > prm[P_MAG_GATE] ** 2 * s
    if prm[P_MAG_LAG_SIGMA] > 0.0:  # a gated heading teaches nothing, but its interval counts
        d_nu = rate_h  # less what the state already took of the lag
        for i in range(N):
            d_nu -= h[i] * xi[XI_COMPASS, i]
        score, info = (0.0, 0.0) if gated else _lag_term(y, s, d_nu, prm[P_MAG_GATE])
        _lag_move(sc, _S_MAG_LAG, _S_MAG_LAG_INFO, prm[P_MAG_LAG_SIGMA] ** -2, prm[P_MAG_LAG_MAX], score, info,
                  learn_s / prm[P_SCALE_WINDOW])
    if gated:
        if sc[_S_MAG_REJECT] != sc[_S_MAG_REJECT]:
            sc[_S_MAG_REJECT] = t
        if t - sc[_S_MAG_REJECT] < prm[P_MAG_RESET] * 1e6:
            counts[C_MAG_REJECTED] += 1
            sc[_S_MAG_VERDICT] = MAG_REJECTED
            return
        if y * y > P[2, 2]:
            P[2, 2] = y * y
            for jj in range(K):
                M[jj, 2, 2] = 0.0
    sc[_S_MAG_REJECT] = np.nan
    dx[:] = 0.0
    _scalar(P, M, xi, dx, h, -1, y, r, ph, kk, ep, up, rn, prm, acc, False, XI_COMPASS - K, rate_h)
    _inject(nom, xi, dx, prm, hist, hs, ep, rn)
    sc[_S_LAST_HEADING] = t
    counts[C_MAG_USED] += 1
    sc[_S_MAG_VERDICT] = MAG_USED


@numba.njit(cache=True, nogil=True)
def _tilt(nom, P, M, xi, sc, prm, f0, f1, f2, T, R, hist, hs, dx, h, ph, kk, acc, ep, up,
          rn):  # pragma: no cover - compiled
    """The unaided tilt measurement from the epoch's mean specific force (aided.AidedFilter._tilt)."""
    g = sc[_S_G]
    z0, z1 = -f0, -f1
    excess = abs(math.sqrt(f0 * f0 + f1 * f1 + f2 * f2) - g)
    r = (prm[P_TILT_SIGMA] ** 2 + excess * excess) * max(prm[P_TILT_CORR] / T, 1.0)
    _dcm(nom[0:4], R)
    dx[:] = 0.0
    # rows x, y of −[f]× and of −R
    h[:] = 0.0
    h[1], h[2] = f2, -f1
    h[12], h[13], h[14] = -R[0, 0], -R[0, 1], -R[0, 2]
    _scalar(P, M, xi, dx, h, -1, z0, r, ph, kk, ep, up, rn, prm, acc, False)
    h[:] = 0.0
    h[0], h[2] = -f2, f0
    h[12], h[13], h[14] = -R[1, 0], -R[1, 1], -R[1, 2]
    _scalar(P, M, xi, dx, h, -1, z1, r, ph, kk, ep, up, rn, prm, acc, False)
    _inject(nom, xi, dx, prm, hist, hs, ep, rn)


@numba.njit(cache=True, nogil=True)
def _kernel(t, gyro, accel, mag, use_mag, dt, prm, nom, P, M, xi, sc, counts, hist, hs, f_t, f_arr, f_usable, f_rcv,
            f_lat, f_lon, f_alt, f_vel, f_hacc, f_vacc, f_sacc, field_at, q_out, bias_out, vel_out, ba_out,
            status_out, cov_out, rec_out, ep, up, rn):  # pragma: no cover - compiled
    """AidedFilter.update + fix over N samples; returns how many fixes were taken (their records
    in ``rec_out``'s first rows); q_nb, gyro bias, velocity, accelerometer bias, status
    (aided.status) and the attitude error's covariance (aided.ATTITUDE_COV layout) after each sample;
    the smoother's records into ``ep``, ``up`` (when they have rows; :mod:`estimator.smoother`)."""
    R = np.empty((3, 3))
    work = np.empty((N, N))
    dx = np.empty(N)
    h = np.empty(N)
    ph = np.empty(N)
    kk = np.empty(N)
    acc = np.zeros(_A_SIZE)
    size = hist.shape[0]
    j = 0
    n_fix = f_t.size
    clip_g = prm[P_BG_CLIP] * DEG
    for k in range(t.size):
        d = dt[k]
        # strapdown: q ← normalize(q ⊗ exp((ω − b_g)Δt)); f_n the mean of the rotated specific force
        q = nom[0:4]
        q0w, q0x, q0y, q0z = q[0], q[1], q[2], q[3]
        b0, b1, b2 = accel[k, 0] - nom[13], accel[k, 1] - nom[14], accel[k, 2] - nom[15]
        a0, a1, a2 = (gyro[k, 0] - nom[10]) * d, (gyro[k, 1] - nom[11]) * d, (gyro[k, 2] - nom[12]) * d
        angle = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        half = 0.5 * angle
        s = math.sin(half) / angle if angle > 0.0 else 0.5
        ew, ex, ey, ez = math.cos(half), s * a0, s * a1, s * a2
        _set_normalized(q, q0w * ew - q0x * ex - q0y * ey - q0z * ez, q0w * ex + q0x * ew + q0y * ez - q0z * ey,
                        q0w * ey - q0x * ez + q0y * ew + q0z * ex, q0w * ez + q0x * ey - q0y * ex + q0z * ew)
        for i in range(3):  # the drift, after this sample's rate
            nom[10 + i] = min(max(nom[10 + i] + nom[19 + i] * d, -clip_g), clip_g)
        u0, u1, u2 = _rotate(np.array([q0w, q0x, q0y, q0z]), b0, b1, b2)
        w0, w1, w2 = _rotate(q, b0, b1, b2)
        fn0, fn1, fn2 = 0.5 * (u0 + w0), 0.5 * (u1 + w1), 0.5 * (u2 + w2)
        if sc[_S_AIDED] != 0.0:
            v0, v1, v2 = nom[4], nom[5], nom[6]
            nom[4] = v0 + fn0 * d
            nom[5] = v1 + fn1 * d
            nom[6] = v2 + (fn2 + sc[_S_G]) * d
            nom[7] += 0.5 * (v0 + nom[4]) * d
            nom[8] += 0.5 * (v1 + nom[5]) * d
            nom[9] += 0.5 * (v2 + nom[6]) * d
        sc[_S_EPOCH_DT] += d
        sc[_S_DV] += fn0 * d
        sc[_S_DV + 1] += fn1 * d
        sc[_S_DV + 2] += fn2 * d
        sc[_S_T] = float(t[k])
        rn[RN_T] = sc[_S_T]
        # history: append, then drop the oldest while the next is past the horizon (or the ring is full)
        if hs[1] == size:
            hs[0] = (hs[0] + 1) % size
            hs[1] -= 1
        r = (hs[0] + hs[1]) % size
        hist[r, 0] = float(t[k])
        for i in range(3):
            hist[r, 1 + i] = nom[7 + i]
            hist[r, 4 + i] = nom[4 + i]
        hs[1] += 1
        horizon = float(t[k]) - prm[P_AGE] * 1e6
        while hs[1] > 2 and hist[(hs[0] + 1) % size, 0] <= horizon:
            hs[0] = (hs[0] + 1) % size
            hs[1] -= 1
        if sc[_S_AIDED] != 0.0 and sc[_S_T] - sc[_S_LAST_ACCEPT] > prm[P_TIMEOUT] * 1e6:
            _predict(nom, P, M, xi, sc, prm, R, work, ep, rn)
            sc[_S_AIDED] = 0.0
            rn[RN_CUT] = 1.0
            nom[4] = nom[5] = nom[6] = 0.0
            for m in range(hs[1]):  # frozen all along, as far as a restarting fix can look back
                r = (hs[0] + m) % size
                for i in range(3):
                    hist[r, 1 + i] = nom[7 + i]
                    hist[r, 4 + i] = 0.0
            for C in (P, M[0], M[1]):
                _decouple(C, 3)
                _decouple(C, 6)
            for jj in range(xi.shape[0]):
                xi[jj, 3] = xi[jj, 4] = xi[jj, 5] = 0.0
        if use_mag:
            _note_field(sc, mag[k, 0], mag[k, 1], mag[k, 2])
        if sc[_S_EPOCH_DT] >= prm[P_EPOCH]:
            T = sc[_S_EPOCH_DT]
            f0, f1, f2 = sc[_S_DV] / T, sc[_S_DV + 1] / T, sc[_S_DV + 2] / T
            sc[_S_HORIZ] = math.hypot(f0, f1)
            _predict(nom, P, M, xi, sc, prm, R, work, ep, rn)
            if sc[_S_AIDED] == 0.0:
                _tilt(nom, P, M, xi, sc, prm, f0, f1, f2, T, R, hist, hs, dx, h, ph, kk, acc, ep, up, rn)
            if use_mag:
                w0, w1, w2 = _rotate(q, gyro[k, 0] - nom[10], gyro[k, 1] - nom[11], gyro[k, 2] - nom[12])
                _magnetometer(nom, P, M, xi, sc, counts, prm, mag[k, 0], mag[k, 1], mag[k, 2], w0, w1, w2, R, hist, hs,
                              dx, h, ph, kk, acc, ep, up, rn)
        while j < n_fix and f_arr[j] < t[k]:
            _fix(nom, P, M, xi, sc, counts, prm, hist, hs, f_t, f_usable, f_rcv, f_lat, f_lon, f_alt, f_vel, f_hacc,
                 f_vacc, f_sacc, j, field_at, rec_out[j], R, work, dx, h, ph, kk, acc, ep, up, rn)
            j += 1
        for i in range(4):
            q_out[k, i] = nom[i]
        for i in range(3):
            bias_out[k, i] = nom[10 + i]
            vel_out[k, i] = nom[4 + i]
            ba_out[k, i] = nom[13 + i]
        aiding = STATUS_GNSS_AIDING if sc[_S_AIDED] != 0.0 else 0
        last = sc[_S_LAST_HEADING]
        observed = ((last == last and sc[_S_T] - last <= prm[P_BLIND] * 1e6)
                    or (aiding != 0 and sc[_S_HORIZ] >= prm[P_HEADING_ACCEL]))
        status_out[k] = (aiding | (int(sc[_S_MAG_VERDICT]) << STATUS_MAG_SHIFT)
                         | (0 if observed else STATUS_HEADING_BLIND))
        for i in range(6):
            cov_out[k, i] = P[_COV_ROW[i], _COV_COL[i]]
    return j


class AidedState:
    """The aided filter's state in arrays, started like :meth:`aided.AidedFilter.start`; each
    :meth:`run_into` advances it in place over the next samples and the fixes that arrived."""

    def __init__(self, params: aided.AidedParams, use_mag: bool, gravity_m_s2: float,
                 decimal_year: float | None, start: aided.Start, t_usec: int) -> None:
        ref = aided.AidedFilter(params, use_mag, gravity_m_s2, decimal_year)
        ref.start(start, t_usec)
        self.use_mag = use_mag
        self.prm = np.array([float(getattr(params, name)) for name in _PARAMS])
        self.nom = np.concatenate([ref.q, ref.v, ref.pos, ref.bg, ref.ba, ref.bm, ref.rg, [ref.decl_error]])
        self.P = ref.P.copy()
        self.M = ref.M.copy()
        self.xi = ref.xi.copy()
        self.params = params
        self._start_sigma, self._place_sigma = ref.declination_sigma, 0.0  # the model's error in its declination
        self._declination_from_start = ref.declination_known
        nan = math.nan
        sc = np.full(_N_SCALARS, nan)
        sc[_S_T] = float(t_usec)
        sc[_S_AIDED] = 0.0
        sc[_S_EPOCH_DT] = 0.0
        sc[_S_DV:_S_DV + 3] = 0.0
        sc[_S_LAST_ACCEPT] = float(t_usec)
        sc[_S_DECL] = ref.declination
        sc[_S_DECL_KNOWN] = float(ref.declination_known)
        sc[_S_DIP] = nan if ref.expected_dip is None else ref.expected_dip
        sc[_S_NORM_REF] = nan if ref.mag_norm_ref is None else ref.mag_norm_ref
        sc[_S_HEADING] = float(ref.heading_known)
        sc[_S_G] = gravity_m_s2
        sc[_S_FIELD_KNOWN] = 0.0
        sc[_S_LAST_FIX:_S_LAST_FIX + 2] = -1.0
        sc[_S_MAG_VERDICT] = float(aided.MagVerdict.NONE)
        sc[_S_LAST_HEADING] = nan if ref.last_heading_usec is None else float(ref.last_heading_usec)
        sc[_S_HORIZ] = 0.0
        sc[_S_MAG_VAR] = ref.mag_noise_var
        sc[_S_LOG_SCALES:_S_LOG_SCALES + K] = ref.log_scales
        sc[_S_INFO:_S_INFO + K * K] = ref.scale_info.ravel()
        sc[_S_LAG:_S_LAG + 2] = ref.receiver_lag
        sc[_S_LAG_INFO:_S_LAG_INFO + 2] = ref.lag_info
        sc[_S_MAG_LAG] = ref.compass_lag
        sc[_S_MAG_LAG_INFO] = ref.compass_lag_info
        sc[_S_IMU_DELAY] = ref.imu_delay_s
        sc[_S_MAG_CHANGED] = float(ref.mag_changed_usec)
        self.sc = sc
        self.counts_array = np.zeros(len(_COUNTS), np.int64)
        self.hist = np.zeros((HISTORY, 7))
        self.hist[0, 0] = float(t_usec)
        self.hs = np.array([0, 1], np.int64)
        self._queue = _EMPTY_QUEUE  # the fixes not yet taken, as the kernel's arrays, and as received
        self._queued = GnssFixes.empty()
        self._field_at = -1  # index in the queue of the fix whose earth field was looked up, −1 none
        self._decimal_year = decimal_year
        # The smoother's recording (estimator.smoother), off until :meth:`record`: buffers for one
        # piece of at most RECORD_PIECE samples, and the records taken so far.
        self.ep, self.up, self.rn = smoother.recorder(0, 0)
        self.recording = False
        self._epochs: list[NDArray[np.float64]] = []
        self._updates: list[NDArray[np.float64]] = []

    def record(self) -> None:
        """Record, from now on, what the smoother's backward pass needs (:meth:`take_records`)."""
        self.recording = True

    def take_records(self, final: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The epochs and updates recorded since the last call (estimator.smoother layouts);
        ``final``: the run ends here, and a last epoch without a prediction holds the final P⁺."""
        if final:
            row = np.zeros((1, smoother.EPOCH_WIDTH))
            row[0, smoother.EP_T] = self.sc[_S_T]
            row[0, smoother.EP_CUT] = self.rn[RN_CUT]
            row[0, smoother.EP_P:smoother.EP_P + 3 * N] = self.P[0:3].ravel()
            self._epochs.append(row)
        epochs = np.concatenate(self._epochs) if self._epochs else np.zeros((0, smoother.EPOCH_WIDTH))
        updates = np.concatenate(self._updates) if self._updates else np.zeros((0, smoother.UPDATE_WIDTH))
        self._epochs, self._updates = [], []
        return epochs, updates

    @property
    def counts(self) -> aided.AidedCounts:
        return aided.AidedCounts(*(int(v) for v in self.counts_array))

    @property
    def learned_noise(self) -> aided.LearnedNoise:
        return aided.LearnedNoise.of(self.sc[_S_LOG_SCALES:_S_LOG_SCALES + K], self.sc[_S_VEL_VAR:_S_VEL_VAR + 2],
                                     float(self.sc[_S_LAG]), float(self.sc[_S_MAG_LAG]),
                                     self.params)  # receiver 0's

    @property
    def bias_rad_s(self) -> NDArray[np.float64]:
        return self.nom[10:13].copy()

    @property
    def bias_rate_rad_s2(self) -> NDArray[np.float64]:
        return self.nom[19:22].copy()

    @property
    def q_nb(self) -> NDArray[np.float64]:
        return self.nom[0:4].copy()

    @property
    def declination_rad(self) -> float:
        return float(self.sc[_S_DECL])

    @property
    def declination_correction(self) -> float:
        """As :attr:`aided.AidedFilter.declination_correction`."""
        return float(self.nom[NOM_DECL])

    @property
    def declination_sigma(self) -> float:
        """As :attr:`aided.AidedFilter.declination_sigma`: the start's, or the placing fix's once the
        kernel has taken its declination."""
        if self._declination_from_start:
            return self._start_sigma
        return self._place_sigma if self.sc[_S_DECL_KNOWN] else 0.0

    def set_imu_delay(self, delay_s: float) -> None:
        """As :meth:`aided.AidedFilter.set_imu_delay`."""
        self.sc[_S_IMU_DELAY] = float(delay_s)

    def place(self, lat_deg: float, lon_deg: float, alt_m: float, utc_usec: int) -> None:
        """The earth field now (as :meth:`aided.AidedFilter.place`)."""
        self._look_up_field((lat_deg, lon_deg, alt_m, utc_usec))
        _apply_field(self.nom, self.P, self.M, self.xi, self.sc, self.prm, self.rn)

    def _look_up_field(self, place: tuple[float, float, float, int]) -> None:
        ef = aided.earth_field_at(place, self._decimal_year)
        if ef is not None:
            self.sc[_S_PLACE_DIP] = math.radians(ef.inclination_deg)
            self.sc[_S_PLACE_DECL] = math.radians(ef.declination_deg)
            self._place_sigma = math.radians(ef.declination_sigma_deg)
            self.sc[_S_PLACE_DECL_VAR] = aided.declination_error_var(self._place_sigma, self.params)

    def receive(self, gnss: GnssFixes) -> None:
        """Queue fixes (arrival order), as the kernel's arrays (made once here, not per call). While
        the earth field is unknown, the first usable fix that can be dated has it looked up now
        (Python), for the kernel to apply when it takes that fix."""
        if not len(gnss):
            return
        start = len(self._queue[0])
        usable = gnss.usable()
        if self.sc[_S_FIELD_KNOWN] == 0.0 and self._field_at < 0:
            first = np.flatnonzero(usable & ((gnss.utc_usec > 0) | (self._decimal_year is not None)))
            if first.size:
                i = int(first[0])
                self._look_up_field((float(gnss.lat_deg[i]), float(gnss.lon_deg[i]), float(gnss.alt_m[i]),
                                     int(gnss.utc_usec[i])))
                self._field_at = start + i
        new = _kernel_arrays(gnss, usable)
        self._queue = new if not start else tuple(np.concatenate([a, b]) for a, b in zip(self._queue, new,
                                                                                        strict=True))
        self._queued = gnss if not start else GnssFixes.concatenate([self._queued, gnss])

    def run_into(self, t: NDArray[np.int64], gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64], dt: NDArray[np.float64], q_out: NDArray[np.float64],
                 bias_out: NDArray[np.float64], vel_out: NDArray[np.float64],
                 accel_bias_out: NDArray[np.float64], status_out: NDArray[np.int8],
                 cov_out: NDArray[np.float64]) -> aided.GnssEvents:
        """M samples (C-contiguous rows) → q_nb (M, 4), the gyro bias, velocity and accelerometer
        bias (M, 3), the status (M,) (:func:`aided.status`) and the attitude covariance (M, 6)
        (:data:`aided.ATTITUDE_COV`), in place; returns what became of the fixes taken."""
        if not self.recording or t.size <= RECORD_PIECE:
            return self._run(t, gyro, accel, mag, dt, q_out, bias_out, vel_out, accel_bias_out, status_out, cov_out)
        parts = [self._run(*(a[i:i + RECORD_PIECE] for a in (t, gyro, accel, mag, dt, q_out, bias_out, vel_out,
                                                             accel_bias_out, status_out, cov_out)))
                 for i in range(0, t.size, RECORD_PIECE)]
        return aided.GnssEvents.concatenate(parts)

    def _run(self, t, gyro, accel, mag, dt, q_out, bias_out, vel_out, accel_bias_out, status_out,
             cov_out) -> aided.GnssEvents:
        queue = self._queue
        n = len(queue[0])
        records = np.full((n, aided.FIX_RECORD), np.nan) if n else _NO_RECORDS
        if self.recording:
            self._make_room(t.size, n)
        taken = _kernel(t, gyro, accel, mag, self.use_mag, dt, self.prm, self.nom, self.P, self.M, self.xi, self.sc,
                        self.counts_array,
                        self.hist, self.hs, *queue, self._field_at, q_out, bias_out, vel_out, accel_bias_out,
                        status_out, cov_out, records, self.ep, self.up, self.rn)
        if self.recording:
            self._keep_records()
        if not taken:
            return _NO_EVENTS
        events = aided.GnssEvents.of(self._queued.take(slice(0, taken)), records[:taken])
        self._queue = tuple(a[taken:] for a in queue)
        self._queued = self._queued.take(slice(taken, None))
        self._field_at = self._field_at - taken if self._field_at >= taken else -1
        return events


    def _make_room(self, samples: int, fixes: int) -> None:
        """Buffers for the records of ``samples`` samples and ``fixes`` fixes at most: an epoch per
        prediction and per cut (a sample predicts once; aiding lost is one cut, each fix up to two),
        up to three updates per sample (tilt, heading) and six per fix."""
        epochs, updates = 2 * samples + 2 * fixes + 4, 3 * samples + 6 * fixes
        if self.ep.shape[0] < epochs or self.up.shape[0] < updates:
            self.ep = np.zeros((epochs, smoother.EPOCH_WIDTH))
            self.up = np.zeros((updates, smoother.UPDATE_WIDTH))

    def _keep_records(self) -> None:
        rn = self.rn
        e, u = int(rn[smoother.RN_EPOCHS]), int(rn[smoother.RN_UPDATES])
        if e:
            self._epochs.append(self.ep[:e].copy())
        if u:
            self._updates.append(self.up[:u].copy())
        rn[smoother.RN_EPOCHS] = rn[smoother.RN_UPDATES] = 0.0
        rn[smoother.RN_CURRENT] = -1.0


RECORD_PIECE = 4096  # samples per kernel call while recording (bounds the buffers)


def _kernel_arrays(f: GnssFixes, usable: NDArray[np.bool_]) -> tuple[NDArray, ...]:
    """The kernel's fix arguments (f_t … f_sacc), contiguous and typed."""
    i8, f8 = np.int64, np.float64
    return (np.ascontiguousarray(f.t_usec, i8), np.ascontiguousarray(f.t_arrival_usec, i8), usable,
            np.ascontiguousarray(f.receiver, i8), np.ascontiguousarray(f.lat_deg, f8),
            np.ascontiguousarray(f.lon_deg, f8), np.ascontiguousarray(f.alt_m, f8),
            np.ascontiguousarray(f.vel_ned_m_s, f8).reshape(-1, 3), np.ascontiguousarray(f.h_acc_m, f8),
            np.ascontiguousarray(f.v_acc_m, f8), np.ascontiguousarray(f.speed_acc_m_s, f8))


_NO_RECORDS = np.zeros((0, aided.FIX_RECORD))
_NO_EVENTS = aided.GnssEvents.concatenate([])
_EMPTY_QUEUE = _kernel_arrays(GnssFixes.empty(), np.zeros(0, np.bool_))
