"""The attitude's uncertainty in the angles people read: roll, pitch and yaw (ZYX Euler).

The aided filter carries the covariance Σ of a *global* attitude error δθ (NED, rad):
R_true = (I + [δθ]×)·R_nb. A small change of the Euler angles (φ roll, θ pitch, ψ yaw),
R = R_z(ψ)·R_y(θ)·R_x(φ), turns the attitude by

    δθ = e_z·δψ + R_z(ψ)·e_y·δθ_pitch + R_z(ψ)·R_y(θ)·e_x·δφ,

so, with u = R_z(ψ)ᵀ·δθ (the error in the heading-aligned frame),

    δφ = u_x / cos θ,   δθ_pitch = u_y,   δψ = u_z + tan θ · u_x,

i.e. δe = J·δθ with J = M·R_z(ψ)ᵀ, M = [[1/cθ, 0, 0], [0, 1, 0], [tθ, 0, 1]], and the Euler
covariance is J·Σ·Jᵀ. (At θ = ±90° roll and yaw are one axis and their σ grows without bound,
as it should.)
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


def euler_sigma(q_nb: ArrayLike, cov6: ArrayLike) -> NDArray[np.float64]:
    """1σ of roll, pitch and yaw (N, 3) rad at the attitudes q_nb (N, 4) whose global error has
    the covariance ``cov6`` (N, 6) (:data:`aided.ATTITUDE_COV`, rad²); NaN where it is NaN."""
    q = np.ascontiguousarray(q_nb, dtype=np.float64).reshape(-1, 4)
    c = np.ascontiguousarray(cov6, dtype=np.float64).reshape(-1, 6)
    if q.shape[0] != c.shape[0]:
        raise ValueError("q_nb and cov6 must have the same number of rows")
    out = np.empty((q.shape[0], 3))
    _euler_sigma(q, c, out)
    return out


@numba.njit(cache=True, nogil=True)
def _euler_sigma(q, c, out):  # pragma: no cover - compiled
    """out[k] ← √diag(J·Σ·Jᵀ) (see the module's docstring), Σ from c[k] in the ATTITUDE_COV order."""
    for k in range(q.shape[0]):
        w, x, y, z = q[k, 0], q[k, 1], q[k, 2], q[k, 3]
        sp = min(max(2.0 * (w * y - x * z), -1.0), 1.0)
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        cy, sy = math.cos(yaw), math.sin(yaw)
        cp = math.sqrt(max(1.0 - sp * sp, 0.0))
        s00, s11, s22, s01, s02, s12 = c[k, 0], c[k, 1], c[k, 2], c[k, 3], c[k, 4], c[k, 5]
        # u = R_z(ψ)ᵀ·δθ: var(u_x), var(u_y), cov(u_x, u_z)
        vux = cy * cy * s00 + 2.0 * cy * sy * s01 + sy * sy * s11
        vuy = sy * sy * s00 - 2.0 * cy * sy * s01 + cy * cy * s11
        cuxz = cy * s02 + sy * s12
        v_roll = vux / (cp * cp) if cp > 0.0 else math.inf
        # δψ = u_z + tan θ·u_x
        tp = sp / cp if cp > 0.0 else math.inf
        v_yaw = s22 + 2.0 * tp * cuxz + tp * tp * vux if cp > 0.0 else math.inf
        out[k, 0] = math.sqrt(max(v_roll, 0.0))
        out[k, 1] = math.sqrt(max(vuy, 0.0))
        out[k, 2] = math.sqrt(max(v_yaw, 0.0))


def euler_errors(q_est: ArrayLike, q_ref: ArrayLike) -> NDArray[np.float64]:
    """Roll, pitch and yaw of the estimate minus the reference's (N, 3) rad, each wrapped to ±π."""
    e = np.stack(quat.to_euler(q_est), axis=-1) - np.stack(quat.to_euler(q_ref), axis=-1)
    return quat.wrap_angle(e)
