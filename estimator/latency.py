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

The two corrections (:mod:`bridge.logs.imu_delay` decides τ from the log): a receiver's fix, whose
sample time is the true one, is compared with the filter's state τ_accel later (the state that
saw the motion of the fix's instant); and the attitude of the sample stamped t is carried
forward to t with the body rate, q(t) = q(t − τ) ⊗ exp(ω·τ).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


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
    q = np.asarray(q_nb, dtype=np.float64)
    if delay_s == 0.0:
        return q.copy()
    w = np.asarray(rate_b_rad_s, dtype=np.float64)
    step = np.where(np.isfinite(w), w, 0.0) * delay_s
    return quat.multiply(q, quat.exp(step))
