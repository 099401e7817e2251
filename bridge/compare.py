"""Differences between our attitude and a reference (the vehicle's own estimate, or truth)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


@dataclass(frozen=True)
class Difference:
    """RMS and max of ours − reference, in degrees, over ``samples`` paired samples."""

    reference: str
    samples: int
    roll_rms_deg: float
    roll_max_deg: float
    pitch_rms_deg: float
    pitch_max_deg: float
    yaw_rms_deg: float | None  # None when our attitude has no absolute heading
    yaw_max_deg: float | None
    total_rms_deg: float | None
    total_max_deg: float | None

    def as_dict(self) -> dict:
        return asdict(self)


def pair_by_time(
    est_t_usec: ArrayLike, ref_t_usec: ArrayLike, tolerance_usec: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Indices (i_est, i_ref) pairing each reference time with the nearest estimate within tolerance.

    ``est_t_usec`` must be increasing.
    """
    est = np.asarray(est_t_usec, dtype=np.int64)
    ref = np.asarray(ref_t_usec, dtype=np.int64)
    if est.size == 0 or ref.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    right = np.clip(np.searchsorted(est, ref), 0, est.size - 1)
    left = np.clip(right - 1, 0, est.size - 1)
    nearest = np.where(np.abs(est[left] - ref) <= np.abs(est[right] - ref), left, right)
    ok = np.abs(est[nearest] - ref) <= tolerance_usec
    return nearest[ok], np.flatnonzero(ok)


def _rms_max(err_rad: NDArray[np.float64]) -> tuple[float, float]:
    deg = np.rad2deg(np.abs(err_rad))
    return float(np.sqrt(np.mean(deg**2))), float(deg.max())


def difference(reference: str, q_est: ArrayLike, q_ref: ArrayLike, has_heading: bool) -> Difference | None:
    """Euler-angle and total differences between paired attitudes (N, 4); None when N = 0."""
    q_est = np.asarray(q_est, dtype=float)
    q_ref = np.asarray(q_ref, dtype=float)
    if q_est.shape[0] == 0:
        return None
    r1, p1, y1 = quat.to_euler(q_est)
    r2, p2, y2 = quat.to_euler(q_ref)
    roll = _rms_max(quat.wrap_angle(r1 - r2))
    pitch = _rms_max(p1 - p2)
    yaw = _rms_max(quat.wrap_angle(y1 - y2)) if has_heading else (None, None)
    total = _rms_max(quat.angle_between(q_est, q_ref)) if has_heading else (None, None)
    return Difference(reference, int(q_est.shape[0]), *roll, *pitch, *yaw, *total)
