"""The smoother of fused mode: the fused filter run again backwards in time, and the two blended.

The fused filter (:mod:`estimator.fusion`) carries no covariance, so the Rauch–Tung–Striebel
pass of aided mode (:mod:`estimator.smoother`) has nothing to work with. What it does have is a
filter that runs as well on time-reversed data: the attitude at sample k−1 follows from the one
at k by the gyro of sample k negated over the same Δt, and the accelerometer and magnetometer
correct it as they do forwards. So the backward filter starts from the forward filter's final
state — its bias negated, as is everything it has low-passed of the gyro, since the reversed
gyro reads −ω − b — and runs to the first sample. Each then has seen one side of every sample.

The blend (a two-filter smoother with equal weights, Fraser & Potter 1969, for two estimates of
equal quality): the rotation from the forward to the backward estimate, in NED, split into its
tilt (x, y) and its turn about the vertical (z), and half of each applied to the forward one.
Half the tilt always: both directions correct it continuously from the same accelerometer.
Half the heading only where the two agree within ``agree_deg`` (tapering to none at twice it):
the filter's magnetometer checks are causal by design — it trusts a changed field only after it
stayed consistent for a while — and a disturbance met from its far end can mislead the backward
filter for as long; where the two headings part, the forward's (the causal estimate's) is kept.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from estimator.fusion_batch import FusionState

AGREE_DEG = 2.0


def run_backward(state: FusionState, gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64] | None, dt: NDArray[np.float64]) -> NDArray[np.float64]:
    """Samples a−1 … b−2 of a run from samples a … b−1 (forward order, M ≥ 1 rows each): the
    backward filter ``state`` (:meth:`FusionState.time_reversed`, advanced in place) steps from the attitude
    at sample i to the one at i−1 with the gyro and Δt of sample i and the specific force and field
    of sample i−1. ``gyro``, ``dt``: rows a … b−1; ``accel``, ``mag``: rows a−1 … b−2. Returns
    q_nb (M, 4) of samples a−1 … b−2, in forward order."""
    g = np.ascontiguousarray(-gyro[::-1])
    a = np.ascontiguousarray(accel[::-1])
    m = None if mag is None else np.ascontiguousarray(mag[::-1])
    d = np.ascontiguousarray(dt[::-1], dtype=np.float64)
    q = np.empty((d.size, 4))
    bias = np.empty((d.size, 3))
    state.run_into(g, a, m, d, q, bias)
    return q[::-1]


def blend(q_forward: NDArray[np.float64], q_backward: NDArray[np.float64],
          agree_deg: float = AGREE_DEG) -> NDArray[np.float64]:
    """The smoothed attitude (N, 4) of the forward and backward estimates (N, 4) (see the module docstring)."""
    qf = np.ascontiguousarray(q_forward, dtype=np.float64)
    qb = np.ascontiguousarray(q_backward, dtype=np.float64)
    out = np.empty_like(qf)
    _blend(qf, qb, math.radians(agree_deg), out)
    return out


@numba.njit(cache=True, nogil=True)
def _blend(qf, qb, agree_rad, out):  # pragma: no cover - compiled
    for k in range(qf.shape[0]):
        fw, fx, fy, fz = qf[k, 0], qf[k, 1], qf[k, 2], qf[k, 3]
        bw, bx, by, bz = qb[k, 0], qb[k, 1], qb[k, 2], qb[k, 3]
        # e = q_b ⊗ q_f*, w ≥ 0: the rotation from the forward to the backward estimate, NED
        ew = bw * fw + bx * fx + by * fy + bz * fz
        ex = -bw * fx + bx * fw - by * fz + bz * fy
        ey = -bw * fy + bx * fz + by * fw - bz * fx
        ez = -bw * fz - bx * fy + by * fx + bz * fw
        if ew < 0.0:
            ew, ex, ey, ez = -ew, -ex, -ey, -ez
        s = math.sqrt(ex * ex + ey * ey + ez * ez)
        scale = 2.0 * math.atan2(s, ew) / s if s > 1e-12 else 2.0
        rx, ry, rz = ex * scale, ey * scale, ez * scale  # its rotation vector
        w_heading = 0.5 * min(max(2.0 - abs(rz) / agree_rad, 0.0), 1.0)
        hx, hy, hz = 0.5 * rx, 0.5 * ry, w_heading * rz
        angle = math.sqrt(hx * hx + hy * hy + hz * hz)
        c = math.sin(0.5 * angle) / angle if angle > 0.0 else 0.5
        pw, px, py, pz = math.cos(0.5 * angle), c * hx, c * hy, c * hz
        # exp(half) ⊗ q_f, normalized
        rw = pw * fw - px * fx - py * fy - pz * fz
        rx2 = pw * fx + px * fw + py * fz - pz * fy
        ry2 = pw * fy - px * fz + py * fw + pz * fx
        rz2 = pw * fz + px * fy - py * fx + pz * fw
        n = math.sqrt(rw * rw + rx2 * rx2 + ry2 * ry2 + rz2 * rz2)
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = rw / n, rx2 / n, ry2 / n, rz2 / n
