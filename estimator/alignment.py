"""Initial alignment: attitude from mean accelerometer and magnetometer at rest (SPEC §2.1).

Derivation (NED world, FRD body, ZYX Euler as MAVLink; see :mod:`estimator.quaternion`).

At rest the accelerometer measures the specific force, the reaction to gravity:
``f_b = C_bn (a_n − g_n) = −C_nbᵀ [0, 0, g]``. With ``C_nb = R_z(ψ) R_y(θ) R_x(φ)``
the third row of ``C_nb`` is ``[−sin θ, sin φ cos θ, cos φ cos θ]``, so ::

    f_x =  g sin θ
    f_y = −g sin φ cos θ
    f_z = −g cos φ cos θ

and, using atan2 so that every quadrant comes out right (roll over ±180°),

    φ = atan2(−f_y, −f_z)                        (the paper's eq. 2, corrected)
    θ = atan2(f_x, √(f_y² + f_z²))               (the paper's eq. 3, corrected)

The magnetometer measures ``m_b = C_nbᵀ m_n`` with ``m_n = [B_h, 0, B_v]`` in a
frame whose x axis points to magnetic north. Undoing roll and pitch,
``m_h = R_y(θ) R_x(φ) m_b = R_z(ψ)ᵀ m_n = [B_h cos ψ, −B_h sin ψ, B_v]``, i.e. ::

    m_hx = m_x cos θ + (m_y sin φ + m_z cos φ) sin θ
    m_hy = m_y cos φ − m_z sin φ
    ψ_mag = atan2(−m_hy, m_hx)                   (the paper's eqs. 8–9, corrected)
    ψ = ψ_mag + D                                (D: magnetic declination, east positive)

The paper prints these in another axis convention with sign and index typos
(SPEC §2); the forms above follow from the conventions alone, and the tests
prove them by round trip (attitude → ideal readings → alignment → attitude).

Gimbal-lock band. As |θ| → 90°, f_y and f_z vanish and roll becomes ill
conditioned (noise on f_y, f_z turns it freely), while ψ ∓ φ stays well
determined. Behaviour there is defined as follows: the quaternion is still the
one of the equations above (which remains the exact attitude for ideal
readings), ``near_gimbal_lock`` is set when |θ| > 90° − ``gimbal_band_rad``, and
when √(f_y² + f_z²) is below 1e-9·|f| roll is set to 0, so the rotation about the
vertical goes to yaw, as :func:`estimator.quaternion.to_euler` does at lock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat

DEFAULT_GIMBAL_BAND_RAD = np.deg2rad(1.0)
# Below this fraction of the field's norm, the field's horizontal part gives no usable heading.
MIN_HORIZONTAL_FIELD_FRACTION = 0.02


@dataclass(frozen=True)
class Alignment:
    """An initial attitude. Angles in rad; ``q_nb`` body FRD → NED."""

    q_nb: NDArray[np.float64]
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    has_heading: bool
    near_gimbal_lock: bool


def roll_pitch_from_accel(accel_m_s2: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Roll and pitch (rad) from the specific force at rest (..., 3) in body FRD (corrected eqs. 2–3)."""
    f = np.asarray(accel_m_s2, dtype=float)
    fx, fy, fz = f[..., 0], f[..., 1], f[..., 2]
    across = np.hypot(fy, fz)
    degenerate = across <= 1e-9 * np.linalg.norm(f, axis=-1)
    roll = np.where(degenerate, 0.0, np.arctan2(-fy, -fz))
    pitch = np.arctan2(fx, across)
    return roll, pitch


def horizontal_field(
    mag_gauss: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tilt-compensated field (m_hx, m_hy): the body field with roll and pitch undone."""
    m = np.asarray(mag_gauss, dtype=float)
    mx, my, mz = m[..., 0], m[..., 1], m[..., 2]
    sr, cr = np.sin(roll_rad), np.cos(roll_rad)
    sp, cp = np.sin(pitch_rad), np.cos(pitch_rad)
    m_hx = mx * cp + (my * sr + mz * cr) * sp
    m_hy = my * cr - mz * sr
    return m_hx, m_hy


def yaw_from_mag(
    mag_gauss: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike, declination_rad: float = 0.0
) -> NDArray[np.float64]:
    """Heading (rad, true if the declination is given) from the body field (corrected eqs. 8–9)."""
    m_hx, m_hy = horizontal_field(mag_gauss, roll_rad, pitch_rad)
    return quat.wrap_angle(np.arctan2(-m_hy, m_hx) + declination_rad)


def align(
    accel_m_s2: ArrayLike,
    mag_gauss: ArrayLike | None = None,
    declination_rad: float = 0.0,
    gimbal_band_rad: float = DEFAULT_GIMBAL_BAND_RAD,
) -> Alignment:
    """Attitude from a mean specific force (3,) and optionally a mean body field (3,).

    Without a usable field (None, zeros, or a field nearly parallel to gravity)
    yaw is 0 and ``has_heading`` is False: the attitude then has no absolute
    heading.
    """
    f = np.asarray(accel_m_s2, dtype=float)
    if f.shape != (3,) or not np.all(np.isfinite(f)) or np.linalg.norm(f) == 0.0:
        raise ValueError(f"alignment needs a finite, nonzero specific force, got {f!r}")
    roll, pitch = (float(a) for a in roll_pitch_from_accel(f))
    yaw = 0.0
    has_heading = False
    if mag_gauss is not None:
        m = np.asarray(mag_gauss, dtype=float)
        norm = float(np.linalg.norm(m))
        if np.all(np.isfinite(m)) and norm > 0.0:
            m_hx, m_hy = horizontal_field(m, roll, pitch)
            if np.hypot(m_hx, m_hy) > MIN_HORIZONTAL_FIELD_FRACTION * norm:
                yaw = float(yaw_from_mag(m, roll, pitch, declination_rad))
                has_heading = True
    q_nb = quat.normalize(quat.from_euler(roll, pitch, yaw))
    return Alignment(
        q_nb=q_nb,
        roll_rad=roll,
        pitch_rad=pitch,
        yaw_rad=yaw,
        has_heading=has_heading,
        near_gimbal_lock=bool(abs(pitch) > np.pi / 2 - gimbal_band_rad),
    )


def ideal_readings(
    q_nb: ArrayLike, field_ned_gauss: ArrayLike, gravity_m_s2: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Noise-free specific force and body field (..., 3) at rest for attitude ``q_nb`` (..., 4)."""
    c_bn = np.swapaxes(quat.to_dcm(q_nb), -1, -2)
    accel = np.einsum("...ij,j->...i", c_bn, np.array([0.0, 0.0, -gravity_m_s2]))
    mag = np.einsum("...ij,j->...i", c_bn, np.asarray(field_ned_gauss, dtype=float))
    return accel, mag
