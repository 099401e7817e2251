"""Attitude error between an estimate and a reference, split as orientation benchmarks do.

Following BROAD (Laidig et al., Data 2021): the error quaternion in the earth
frame, ``q_err = q_est ⊗ q_ref*``, has

* total error       2·acos|w|                 (its rotation angle),
* heading error     2·atan|z / w|             (its rotation about the vertical),
* inclination error 2·acos √(w² + z²)         (the tilt that remains).

The vertical is the earth frame's z axis (NED: down; ENU: up), so the split is
the same in either. A 6-D estimate (no magnetometer) has an arbitrary heading:
:func:`remove_heading_offset` takes out one constant heading rotation first (the
circular mean of the signed heading error 2·atan2(z, w)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat


def error_quaternion(q_est: ArrayLike, q_ref: ArrayLike) -> NDArray[np.float64]:
    """``q_est ⊗ q_ref*`` (N, 4) of normalized inputs, with w ≥ 0."""
    return quat.normalize(quat.multiply(quat.normalize(q_est), quat.conjugate(quat.normalize(q_ref))))


def split_errors(q_err: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(total, heading, inclination) error angles in rad of error quaternions (N, 4)."""
    e = np.asarray(q_err, dtype=float)
    w, z = np.abs(e[..., 0]), e[..., 3]
    total = 2.0 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2.0 * np.arctan(np.abs(z) / np.maximum(w, 1e-300))
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return total, heading, inclination


def remove_heading_offset(q_est: ArrayLike, q_ref: ArrayLike) -> NDArray[np.float64]:
    """``q_est`` turned about the vertical by the constant that best matches ``q_ref``'s heading."""
    e = error_quaternion(q_est, q_ref)
    signed = 2.0 * np.arctan2(e[:, 3], e[:, 0])
    offset = np.arctan2(np.mean(np.sin(signed)), np.mean(np.cos(signed)))
    return quat.multiply(quat.exp(np.array([0.0, 0.0, -offset])), quat.normalize(q_est))


@dataclass(frozen=True)
class ErrorRms:
    """RMS errors in degrees over the scored samples."""

    total_deg: float
    heading_deg: float
    inclination_deg: float
    samples: int


def rms_errors(q_est: ArrayLike, q_ref: ArrayLike, heading_aligned: bool = False) -> ErrorRms:
    """RMS of the three errors; ``heading_aligned`` removes one constant heading offset first."""
    q_est = np.asarray(q_est, dtype=float)
    if heading_aligned:
        q_est = remove_heading_offset(q_est, q_ref)
    total, heading, inclination = split_errors(error_quaternion(q_est, q_ref))

    def rms(a: NDArray[np.float64]) -> float:
        return float(np.degrees(np.sqrt(np.mean(a * a))))

    return ErrorRms(rms(total), rms(heading), rms(inclination), int(total.size))
