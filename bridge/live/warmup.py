"""The estimator run once on a made-up vehicle before ``serve`` opens a link.

The estimator's kernels compile at their first call (a machine's first run; about 10 s) or load
from numba's cache (later runs; a few hundred ms): either way on the first samples of a live
link, which would then wait. :func:`warm_up` makes both happen before: an estimator with the
service's parameters takes 2 s of rest (the alignment), then 4 s of a slow turn with a receiver
fix every 0.2 s, through the same per-sample path as a live vehicle's samples, and is dropped;
its last estimate is carried forward over an IMU delay as the service's output is.
"""

from __future__ import annotations

import math

import numpy as np

from estimator import latency
from estimator.attitude import AttitudeEstimator, EstimatorParams, GyroModel
from estimator.gnss import GnssFixes

RATE_HZ = 100.0
REST_S = 2.0
TURN_S = 4.0
TURN_RAD_S = math.radians(20.0)
FIX_EVERY = 20  # samples: 5 Hz
FIX_AGE_USEC = 100_000
GRAVITY_M_S2 = 9.80665
FIELD_NED_GAUSS = np.array([0.21, 0.01, 0.43])
PLACE = (47.4, 8.5, 400.0)  # lat°, lon°, alt m
DATE_UTC_USEC = 1_767_225_600_000_000  # 2026-01-01


def _fix(t_usec: int) -> GnssFixes:
    """One 3-D fix at rest, ``FIX_AGE_USEC`` old when it arrives at ``t_usec``."""
    i = lambda v: np.array([v], np.int64)  # noqa: E731
    f = lambda v: np.array([v], np.float64)  # noqa: E731
    lat, lon, alt = PLACE
    return GnssFixes(i(t_usec - FIX_AGE_USEC), i(t_usec), i(3), f(lat), f(lon), f(alt), np.zeros((1, 3)),
                     f(1.0), f(1.5), f(0.3), i(0), i(DATE_UTC_USEC + t_usec - FIX_AGE_USEC))


def warm_up(params: EstimatorParams, model: GyroModel | None = None) -> AttitudeEstimator:
    """Run an estimator with ``params`` over the made-up samples (see the module docstring) and
    return it (for tests; the service drops it)."""
    est = AttitudeEstimator(params, model)
    n_rest, n = int(REST_S * RATE_HZ), int((REST_S + TURN_S) * RATE_HZ)
    dt_usec = int(1e6 / RATE_HZ)
    accel = np.array([0.0, 0.0, -GRAVITY_M_S2])  # level, at rest: the specific force points up
    bias = np.array([0.004, -0.003, 0.002])
    for k in range(n):
        t_usec = 1_000_000 + k * dt_usec
        yaw = TURN_RAD_S * max(k - n_rest, 0) / RATE_HZ
        c, s = math.cos(yaw), math.sin(yaw)
        n_, e_, d_ = FIELD_NED_GAUSS
        mag = np.array([c * n_ + s * e_, -s * n_ + c * e_, d_])  # the field in the turned body frame
        gyro = bias + np.array([0.0, 0.0, TURN_RAD_S if k >= n_rest else 0.0])
        gnss = _fix(t_usec) if k % FIX_EVERY == FIX_EVERY - 1 else None
        out = est.update(t_usec, gyro, accel, mag if params.use_mag else None, gnss)
    latency.advance(out.q_nb, out.rate_rad_s, 0.01)
    return est
