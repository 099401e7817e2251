"""Strapdown integration over arrays in one compiled loop (SPEC §2.5, §3).

The same recursion as :func:`estimator.integration.step`, sample after sample:

    q_k = normalize(q_{k−1} ⊗ exp(ω_k Δt_k))     (exp of the rotation vector: [cos(θ/2), sin(θ/2)·axis],
                                                   sin(θ/2)/θ ≈ 1/2 − θ²/48 below θ = 1e-6 rad)

so the batch path equals the online one to rounding, in O(N) work and no temporaries
(:func:`estimator.integration.integrate`, a parallel prefix product, makes log₂N passes over
(N, 4) arrays — 3 s for a million samples).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray


@numba.njit(cache=True, nogil=True)
def integrate_into(q0, omega, dt, out):  # pragma: no cover - compiled
    w, x, y, z = q0[0], q0[1], q0[2], q0[3]
    for k in range(dt.size):
        vx, vy, vz = omega[k, 0] * dt[k], omega[k, 1] * dt[k], omega[k, 2] * dt[k]
        angle = math.sqrt(vx * vx + vy * vy + vz * vz)
        half = 0.5 * angle
        s = 0.5 - angle * angle / 48.0 if angle < 1e-6 else math.sin(half) / angle
        dw, dx, dy, dz = math.cos(half), s * vx, s * vy, s * vz
        nw = w * dw - x * dx - y * dy - z * dz
        nx = w * dx + x * dw + y * dz - z * dy
        ny = w * dy - x * dz + y * dw + z * dx
        nz = w * dz + x * dy - y * dx + z * dw
        norm = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        w, x, y, z = nw / norm, nx / norm, ny / norm, nz / norm
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = w, x, y, z


def integrate(q0_nb: ArrayLike, omega_b_rad_s: ArrayLike, dt_s: ArrayLike) -> NDArray[np.float64]:
    """Attitudes q_nb (N, 4) after each of N samples from ``q0_nb`` (4,); ω (N, 3) rad/s body FRD, Δt (N,) s."""
    omega = np.ascontiguousarray(omega_b_rad_s, dtype=np.float64)
    dt = np.ascontiguousarray(dt_s, dtype=np.float64)
    if omega.shape != (dt.size, 3):
        raise ValueError("omega must be (N, 3) and dt (N,)")
    out = np.empty((dt.size, 4))
    integrate_into(np.asarray(q0_nb, dtype=np.float64), omega, dt, out)
    return out
