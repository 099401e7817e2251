"""The IMU's own lag: an autopilot low-passes its gyro and accelerometer before it logs them.

ArduPilot filters both (INS_GYRO_FILTER, INS_ACCEL_FILTER, 20 Hz on a multicopter) with a
2nd-order Butterworth, and its logged IMU, RAW_IMU, SCALED_IMU and HIGHRES_IMU are the filtered
values. Below the cutoff a low-pass is a pure delay: its output at t is its input at t − τ, τ the
group delay at DC. For an analog Butterworth of order n and cutoff ω_c = 2π·f_c, whose poles lie
at ω_c·exp(iπ(2k + n − 1)/(2n)), k = 1..n,

    τ = Σ_k −Re(1/p_k) = (1/ω_c)·Σ_k sin((2k − 1)π/(2n))     (n = 1: 1/ω_c; n = 2: √2/ω_c),

11.3 ms at 20 Hz. A filter run at a sample rate well above the cutoff (ArduPilot runs it at the
sensor's 1–8 kHz) has the same τ. Every estimate built on such samples describes the vehicle τ
earlier than the samples' stamps: a 30 °/s turn puts it 0.34° behind the truth, more than the
rest of an aided filter's error.

The corrections (:mod:`bridge.logs.delays` decides τ from the log): a receiver's fix, whose
sample time is the true one, is compared with the filter's state τ_accel later (the state that
saw the motion of the fix's instant); the compass's field, which the low-pass does not delay,
with the heading the vehicle had τ_gyro before the state's stamp
(:meth:`estimator.aided.AidedFilter.set_imu_delay`); and the attitude of the sample stamped t is
carried forward to t with the body rate, q(t) = q(t − τ) ⊗ exp(ω·τ). τ there is the filter's delay less
half the sample interval for an ArduPilot's samples, which are points (the filtered value at the
stamp) while the integration takes each for the mean over the interval before it: taken so, a
point sample runs half an interval ahead (:mod:`bridge.logs.delays`).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray


def butterworth_delay_s(cutoff_hz: float, order: int = 2) -> float:
    """Group delay at DC (s) of an analog Butterworth low-pass of ``order`` and ``cutoff_hz``;
    0 for a cutoff of 0 (no filter)."""
    if order < 1:
        raise ValueError(f"filter order must be >= 1, got {order}")
    if not (math.isfinite(cutoff_hz) and cutoff_hz >= 0.0):
        raise ValueError(f"cutoff must be a frequency >= 0 Hz, got {cutoff_hz}")
    if cutoff_hz == 0.0:
        return 0.0
    poles = sum(math.sin((2 * k - 1) * math.pi / (2 * order)) for k in range(1, order + 1))
    return poles / (2.0 * math.pi * cutoff_hz)


def advance(q_nb: ArrayLike, rate_b_rad_s: ArrayLike, delay_s: float) -> NDArray[np.float64]:
    """Attitudes (N, 4) carried ``delay_s`` forward at the body rates (N, 3) rad/s:
    q ⊗ exp(ω·τ) (exact for a constant rate). Rows with a non-finite rate keep their attitude."""
    q = np.ascontiguousarray(q_nb, dtype=np.float64)
    if delay_s == 0.0:
        return q.copy()
    w = np.ascontiguousarray(rate_b_rad_s, dtype=np.float64)
    out = np.empty_like(q)
    _advance(q.reshape(-1, 4), w.reshape(-1, 3), float(delay_s), out.reshape(-1, 4))
    return out


@numba.njit(cache=True, nogil=True)
def _advance(q, w, tau, out):  # pragma: no cover - compiled
    """out[k] ← q[k] ⊗ exp(w[k]·τ), the rotation vector's quaternion (cos |θ|/2, sin |θ|/2 · θ/|θ|)."""
    for k in range(q.shape[0]):
        a, b, c, d = q[k, 0], q[k, 1], q[k, 2], q[k, 3]
        x, y, z = w[k, 0] * tau, w[k, 1] * tau, w[k, 2] * tau
        angle = math.sqrt(x * x + y * y + z * z)
        if not math.isfinite(angle) or angle == 0.0:
            out[k, 0], out[k, 1], out[k, 2], out[k, 3] = a, b, c, d
            continue
        s = math.sin(0.5 * angle) / angle
        e0, e1, e2, e3 = math.cos(0.5 * angle), s * x, s * y, s * z
        out[k, 0] = a * e0 - b * e1 - c * e2 - d * e3
        out[k, 1] = a * e1 + b * e0 + c * e3 - d * e2
        out[k, 2] = a * e2 - b * e3 + c * e0 + d * e1
        out[k, 3] = a * e3 + b * e2 - c * e1 + d * e0
