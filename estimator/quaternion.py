"""Frames, quaternions and Euler angles — the one place that states the convention.

Convention (MAVLink's, used everywhere in mavatt):

* World frame NED (x north, y east, z down); body frame FRD (x forward, y right,
  z down).
* A quaternion ``q_nb = [w, x, y, z]`` (Hamilton product, scalar first) rotates a
  vector from body to NED coordinates: ``v_n = q_nb ⊗ v_b ⊗ q_nb*``. This is
  exactly ATTITUDE_QUATERNION's ``q1..q4``.
* Euler angles are ZYX (yaw ψ, then pitch θ, then roll φ) as MAVLink ATTITUDE:
  ``q_nb = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ)``, equivalently ``C_nb = R_z(ψ) R_y(θ) R_x(φ)``.

All functions accept a single quaternion of shape (4,) or a stack of shape
(..., 4) and broadcast like numpy. Angles are radians.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def multiply(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Hamilton product ``p ⊗ q``; shapes (..., 4)."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ),
        axis=-1,
    )


def conjugate(q: ArrayLike) -> FloatArray:
    """``q*``: the inverse rotation of a unit quaternion; shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternion with non-negative scalar part (a canonical sign); shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotate(q_ab: ArrayLike, v_b: ArrayLike) -> FloatArray:
    """Coordinates in frame a of a vector given in frame b: ``q_ab ⊗ v_b ⊗ q_ab*``.

    ``q_ab`` (..., 4) unit; ``v_b`` (..., 3). Uses the matrix form for speed.
    """
    return np.einsum("...ij,...j->...i", to_dcm(q_ab), np.asarray(v_b, dtype=float))


def to_dcm(q_ab: ArrayLike) -> FloatArray:
    """Direction cosine matrix ``C_ab`` (..., 3, 3) with ``v_a = C_ab v_b``."""
    q = np.asarray(q_ab, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=-2,
    )


def from_dcm(c_ab: ArrayLike) -> FloatArray:
    """Unit quaternion (w ≥ 0) of a rotation matrix (..., 3, 3); Shepperd's method."""
    c = np.asarray(c_ab, dtype=float)
    trace = c[..., 0, 0] + c[..., 1, 1] + c[..., 2, 2]
    # Four candidate formulas; use, per matrix, the one with the largest pivot.
    cand = np.stack(
        (
            np.stack((1 + trace, c[..., 2, 1] - c[..., 1, 2], c[..., 0, 2] - c[..., 2, 0],
                      c[..., 1, 0] - c[..., 0, 1]), -1),
            np.stack((c[..., 2, 1] - c[..., 1, 2], 1 + 2 * c[..., 0, 0] - trace,
                      c[..., 0, 1] + c[..., 1, 0], c[..., 0, 2] + c[..., 2, 0]), -1),
            np.stack((c[..., 0, 2] - c[..., 2, 0], c[..., 0, 1] + c[..., 1, 0],
                      1 + 2 * c[..., 1, 1] - trace, c[..., 1, 2] + c[..., 2, 1]), -1),
            np.stack((c[..., 1, 0] - c[..., 0, 1], c[..., 0, 2] + c[..., 2, 0],
                      c[..., 1, 2] + c[..., 2, 1], 1 + 2 * c[..., 2, 2] - trace), -1),
        ),
        axis=-2,
    )
    pivots = np.stack((trace, c[..., 0, 0], c[..., 1, 1], c[..., 2, 2]), -1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    return normalize(q)


def from_euler(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """``q_nb`` from ZYX Euler angles (rad): ``q_z(yaw) ⊗ q_y(pitch) ⊗ q_x(roll)``."""
    hr, hp, hy = (np.asarray(a, dtype=float) / 2.0 for a in (roll, pitch, yaw))
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ),
        axis=-1,
    )


def to_euler(q_nb: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
    """ZYX Euler angles ``(roll, pitch, yaw)`` in rad of ``q_nb`` (..., 4).

    Roll and yaw are in (-π, π], pitch in [-π/2, π/2]. At gimbal lock (pitch
    exactly ±90°) roll and yaw are not separable; the formulas below then give
    roll = atan2(0, 0) = 0 and put the whole rotation about the vertical in yaw.
    """
    q = np.asarray(q_nb, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    sin_pitch = np.clip(2.0 * (w * y - x * z), -1.0, 1.0)
    pitch = np.arcsin(sin_pitch)
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    # At exact lock the two atan2 above degenerate; recover the combined angle.
    lock = np.abs(sin_pitch) >= 1.0 - 1e-12
    if np.any(lock):
        locked_yaw = -2.0 * np.sign(sin_pitch) * np.arctan2(x, w)
        roll = np.where(lock, 0.0, roll)
        yaw = np.where(lock, wrap_angle(locked_yaw), yaw)
    return roll, pitch, yaw


@numba.njit(cache=True, nogil=True)
def wrap_angle_scalar(a: float) -> float:  # pragma: no cover - compiled
    """:func:`wrap_angle` of one angle (Python's float % is floored like np.mod)."""
    return math.pi - (math.pi - a) % (2.0 * math.pi)


@numba.njit(cache=True, nogil=True)
def to_euler_scalar(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:  # pragma: no cover
    """:func:`to_euler` of one quaternion (w, x, y, z), gimbal lock included; compiled, so the
    compiled loops and the live path (one sample at a time, where numpy's per-call cost
    dominates) share it. Equal to :func:`to_euler` within an ulp or two (libm, not numpy)."""
    sin_pitch = min(1.0, max(-1.0, 2.0 * (w * y - x * z)))
    pitch = math.asin(sin_pitch)
    if abs(sin_pitch) >= 1.0 - 1e-12:
        return 0.0, pitch, wrap_angle_scalar(-2.0 * (1.0 if sin_pitch > 0 else -1.0) * math.atan2(x, w))
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def exp(rotvec: ArrayLike) -> FloatArray:
    """Quaternion of the rotation vector ``rotvec`` (..., 3) in rad: ``[cos(θ/2), sin(θ/2)·axis]``.

    Exact for every angle; uses the series sin(θ/2)/θ ≈ 1/2 − θ²/48 near zero.
    """
    v = np.asarray(rotvec, dtype=float)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / safe)
    return np.concatenate((np.cos(half), scale * v), axis=-1)


def log(q: ArrayLike) -> FloatArray:
    """Rotation vector (..., 3) in rad of a unit quaternion (inverse of :func:`exp`), angle ≤ π."""
    q = normalize(q)
    vec = q[..., 1:]
    s = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    return np.where(small, 2.0 * vec, vec * angle / np.where(small, 1.0, s))


def angle_between(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Rotation angle (rad, in [0, π]) of ``p ⊗ q*``: the attitude difference of two unit quaternions."""
    d = multiply(normalize(p), conjugate(normalize(q)))
    # atan2 of the vector and scalar parts keeps full precision near zero (acos does not).
    return 2.0 * np.arctan2(np.linalg.norm(d[..., 1:], axis=-1), np.abs(d[..., 0]))


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angle wrapped to (-π, π]."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)
