"""A plain textbook GNSS-aided error-state Kalman filter: the baseline aided mode must beat.

Solà (2017), *Quaternion kinematics for the error-state Kalman filter*, §5–7, as written
there and nothing more: nominal state p, v (NED), q (body FRD → NED), accelerometer and gyro
biases; the 15-state error (δp, δv, δθ in the body frame, δa_b, δω_b) predicted at every
IMU sample with Φ = I + F·Δt and Solà's Q_i; GNSS position and velocity (the components
the receiver gives) and the magnetometer's direction against the World Magnetic Model's
field, each a full vector update with the Joseph form. No delay compensation, gating,
disturbance rejection or covariance epochs: what ``estimator.aided`` adds to this is what
the comparison measures.

``fix_time="arrival"`` applies a fix at the first IMU sample after it reached the log, as a
live filter would. ``fix_time="sample"`` applies it at its own sample time instead, which no
live filter can (the receiver's latency is skipped): the textbook filter's best case.

It lives in bench/, not estimator/: a yardstick, not a mode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import bridge  # noqa: F401  (before any kernel is defined: where they are cached, bridge.kernel_cache)
from estimator import quaternion as quat
from estimator.aided import earth_field_at
from estimator.gnss import GnssFixes, to_local_ned


@dataclass(frozen=True)
class TextbookParams:
    """Noise figures as a datasheet gives them (the MPU-9250 class of sensor), SI units."""

    gyro_noise_rad_s_sqrt_hz: float = 3e-4
    accel_noise_m_s2_sqrt_hz: float = 3e-3
    gyro_bias_walk_rad_s_sqrt_s: float = 1e-5
    accel_bias_walk_m_s2_sqrt_s: float = 1e-4
    mag_direction_sigma: float = 0.05  # on the unit vector (about 3°)
    mag_rate_hz: float = 10.0
    pos_sigma_m: float = 1.0  # when the receiver reports no accuracy
    vel_sigma_m_s: float = 0.2


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw])


def _exp(v: np.ndarray) -> np.ndarray:
    angle = math.sqrt(v @ v)
    scale = 0.5 - angle * angle / 48.0 if angle < 1e-6 else math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), scale * v[0], scale * v[1], scale * v[2]])


def _dcm(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _triad(accel: np.ndarray, mag: np.ndarray, field_n: np.ndarray) -> np.ndarray:
    """q_nb from the mean specific force (−gravity at rest) and field, body FRD."""
    down_b = -accel / np.linalg.norm(accel)
    east_b = np.cross(down_b, mag)
    east_b /= np.linalg.norm(east_b)
    north_b = np.cross(east_b, down_b)
    c_bn = np.column_stack([north_b, east_b, down_b])  # magnetic NED axes in the body frame
    dec = math.atan2(field_n[1], field_n[0])
    return quat.multiply(quat.exp(np.array([0.0, 0.0, dec])), quat.from_dcm(c_bn.T))


def run(t_usec: np.ndarray, gyro: np.ndarray, accel: np.ndarray, mag: np.ndarray, fixes: GnssFixes,
        start: int, fix_time: str = "arrival",
        params: TextbookParams = TextbookParams()) -> np.ndarray | None:
    """q_nb (N, 4) from sample ``start`` on (NaN before), or None without a usable, dated fix.

    The filter starts at ``start`` from the samples before it (at most 2 s, the vehicle at
    rest): TRIAD attitude, mean gyro as its bias; position and velocity from the first fix.
    """
    fixes = fixes.take(fixes.usable())
    if not len(fixes) or start < 1:
        return None
    origin = (float(fixes.lat_deg[0]), float(fixes.lon_deg[0]), float(fixes.alt_m[0]))
    dated = np.flatnonzero(fixes.utc_usec > 0)
    ef = earth_field_at((*origin, int(fixes.utc_usec[dated[0]])), None) if dated.size else None
    if ef is None:
        return None
    h_n = np.asarray(ef.ned_gauss) / np.linalg.norm(ef.ned_gauss)
    p_fix = to_local_ned(fixes.lat_deg, fixes.lon_deg, fixes.alt_m, origin)
    key = fixes.t_arrival_usec if fix_time == "arrival" else fixes.t_usec
    order = np.argsort(key, kind="stable")

    rest = slice(max(0, int(np.searchsorted(t_usec, t_usec[start] - 2_000_000))), start)
    have_mag = np.all(np.isfinite(mag[rest])) and np.any(mag[rest])
    q = _triad(accel[rest].mean(0), mag[rest].mean(0) if have_mag else np.array([1.0, 0.0, 0.0]), h_n)
    bg, ba = gyro[rest].mean(0), np.zeros(3)
    p, v = p_fix[0].copy(), np.nan_to_num(fixes.vel_ned_m_s[0])
    g_n = np.array([0.0, 0.0, 9.80665])
    deg = math.pi / 180.0
    P = np.diag(np.r_[[5.0] * 3, [1.0] * 3, [2 * deg, 2 * deg, 10 * deg], [0.1] * 3, [0.05 * deg] * 3] ** 2)
    out = np.full((t_usec.size, 4), np.nan)
    k_fix, last_mag = 0, -np.inf
    eye = np.eye(15)

    def update(h: np.ndarray, r: np.ndarray, z: np.ndarray) -> None:
        nonlocal P, p, v, q, ba, bg
        s = h @ P @ h.T + np.diag(r)
        k = np.linalg.solve(s, h @ P).T
        dx = k @ z
        a = eye - k @ h
        P = a @ P @ a.T + k @ np.diag(r) @ k.T
        p, v = p + dx[0:3], v + dx[3:6]
        q = _multiply(q, _exp(dx[6:9]))
        q /= math.sqrt(q @ q)
        ba, bg = ba + dx[9:12], bg + dx[12:15]

    pr = params
    q_rate = np.diag(np.r_[[0.0] * 3, [pr.accel_noise_m_s2_sqrt_hz**2] * 3, [pr.gyro_noise_rad_s_sqrt_hz**2] * 3,
                           [pr.accel_bias_walk_m_s2_sqrt_s**2] * 3, [pr.gyro_bias_walk_rad_s_sqrt_s**2] * 3])
    f = eye.copy()
    for n in range(start, t_usec.size):
        dt = (t_usec[n] - t_usec[n - 1]) * 1e-6
        if not 0.0 < dt < 0.1:
            out[n] = q
            continue
        w, a_b = gyro[n] - bg, accel[n] - ba
        r_nb = _dcm(q)
        acc_n = r_nb @ a_b + g_n
        p = p + v * dt + 0.5 * acc_n * dt * dt
        v = v + acc_n * dt
        dq = _exp(w * dt)
        q = _multiply(q, dq)
        q /= math.sqrt(q @ q)
        f[0:3, 3:6] = eye[0:3, 0:3] * dt
        f[3:6, 6:9] = -r_nb @ _skew(a_b) * dt
        f[3:6, 9:12] = -r_nb * dt
        f[6:9, 6:9] = _dcm(dq).T
        f[6:9, 12:15] = -eye[0:3, 0:3] * dt
        P = f @ P @ f.T + q_rate * dt
        while k_fix < order.size and key[order[k_fix]] < t_usec[n]:
            i = order[k_fix]
            k_fix += 1
            vel = fixes.vel_ned_m_s[i]
            given = np.r_[[True] * 3, np.isfinite(vel)]
            h = np.zeros((6, 15))
            h[0:3, 0:3] = np.eye(3)
            h[3:6, 3:6] = np.eye(3)
            hs = [fixes.h_acc_m[i]] * 2 + [fixes.v_acc_m[i]]
            r = np.r_[[(x if np.isfinite(x) and x > 0 else pr.pos_sigma_m) ** 2 for x in hs],
                      [(fixes.speed_acc_m_s[i] if np.isfinite(fixes.speed_acc_m_s[i]) and fixes.speed_acc_m_s[i] > 0
                        else pr.vel_sigma_m_s) ** 2] * 3]
            z = np.r_[p_fix[i] - p, np.nan_to_num(vel) - v]
            update(h[given], r[given], z[given])
        m = mag[n]
        if have_mag and (t_usec[n] - last_mag) * 1e-6 >= 1.0 / pr.mag_rate_hz and np.all(np.isfinite(m)) and np.any(m):
            last_mag = t_usec[n]
            m_pred = _dcm(q).T @ h_n
            h = np.zeros((3, 15))
            h[:, 6:9] = _skew(m_pred)
            update(h, np.full(3, pr.mag_direction_sigma**2), m / np.linalg.norm(m) - m_pred)
        out[n] = q
    return out
