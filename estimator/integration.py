"""Strapdown attitude integration of body rates with quaternions (SPEC §2.5, §3).

A gyro sample stamped t_k is the body rate over (t_{k−1}, t_k], so

    q_k = q_{k−1} ⊗ exp(ω_k Δt_k / 2)     (exp of the half-angle quaternion; exact for
                                             a constant rate over the interval)

written here as ``q_{k−1} ⊗ quaternion.exp(ω_k Δt_k)`` with the rotation-vector
exponential. :func:`step` is the online form (normalized each sample);
:func:`integrate` the batch form, an associative prefix product (a parallel
scan: log₂N vectorized passes) that gives the same result to rounding.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


def step(q_nb: ArrayLike, omega_b_rad_s: ArrayLike, dt_s: float) -> NDArray[np.float64]:
    """One sample: ``normalize(q ⊗ exp(ω Δt))``; q (4,), ω (3,) rad/s in body FRD, Δt s."""
    q = quat.multiply(q_nb, quat.exp(np.asarray(omega_b_rad_s, dtype=float) * dt_s))
    return q / np.linalg.norm(q)


def prefix_product(increments: ArrayLike) -> NDArray[np.float64]:
    """Running Hamilton products d_1, d_1⊗d_2, …, d_1⊗…⊗d_N of (N, 4) quaternions."""
    acc = np.array(increments, dtype=float, copy=True)
    shift = 1
    n = acc.shape[0]
    while shift < n:
        acc[shift:] = quat.multiply(acc[:-shift], acc[shift:])
        shift *= 2
    return acc


def integrate(q0_nb: ArrayLike, omega_b_rad_s: ArrayLike, dt_s: ArrayLike) -> NDArray[np.float64]:
    """Attitudes (N, 4) after each of N samples, starting from ``q0_nb`` (4,).

    ``omega_b_rad_s`` (N, 3) rad/s, ``dt_s`` (N,) s. Each output is normalized.
    """
    omega = np.asarray(omega_b_rad_s, dtype=float)
    dt = np.asarray(dt_s, dtype=float)
    if omega.shape[0] == 0:
        return np.empty((0, 4))
    q = quat.multiply(np.asarray(q0_nb, dtype=float), prefix_product(quat.exp(omega * dt[:, None])))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
