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

import numpy as np
from numpy.typing import NDArray

from estimator import quaternion as quat
from estimator.fusion_batch import FusionState

AGREE_DEG = 2.0


def reversed_state(state: FusionState) -> FusionState:
    """A copy of the forward filter's state that runs on time-reversed data (:meth:`FusionState.time_reversed`)."""
    return state.time_reversed()


def run_backward(state: FusionState, gyro: NDArray[np.float64], accel: NDArray[np.float64],
                 mag: NDArray[np.float64] | None, dt: NDArray[np.float64]) -> NDArray[np.float64]:
    """Samples a−1 … b−2 of a run from samples a … b−1 (forward order, M ≥ 1 rows each): the
    backward filter ``state`` (:func:`reversed_state`, advanced in place) steps from the attitude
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
    e = quat.multiply(q_backward, quat.conjugate(q_forward))
    e = e * np.where(e[:, :1] < 0.0, -1.0, 1.0)
    rv = quat.log(e)
    heading_deg = np.degrees(np.abs(rv[:, 2]))
    w_heading = 0.5 * np.clip(2.0 - heading_deg / agree_deg, 0.0, 1.0)
    half = rv * np.column_stack([np.full(len(rv), 0.5), np.full(len(rv), 0.5), w_heading])
    return quat.normalize(quat.multiply(quat.exp(half), q_forward))
