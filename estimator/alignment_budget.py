"""Alignment error budget: worst-case attitude error from accelerometer bias (SPEC §2.2).

The paper bounds the initial-alignment error caused by the MPU-9250's zero-g
offset (datasheet: ±60 mg on x and y, ±80 mg on z) and reports Δroll ≤ 3.14°,
Δpitch ≤ 0.34°, Δyaw ≤ 3.14°. Here the bound is computed, not estimated: for
each attitude, the ideal specific force is offset by every bias in the box, the
alignment of :mod:`estimator.alignment` is applied, and the largest error is
kept; then the worst over a grid of attitudes.

Where the extremes lie. Each error is a smooth function of the bias b with no
stationary point inside the box (its gradient is the nonzero sensitivity of an
angle to the force vector), so the extremes lie on the box's surface. Roll
depends only on (b_y, b_z), and the direction of a 2-D point over a rectangle
that excludes the origin is extreme at a corner; pitch and yaw have no such
corner property in general, so the surface is sampled on a grid (``surface_n``
points per edge) that includes the corners. A test checks the result against a
brute-force search over the box's interior.

Yaw error depends on the field's inclination: the error of the tilt-compensated
heading grows as the field gets steeper (tan of the inclination multiplies the
tilt error), so the budget takes the local field as a parameter.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from estimator import quaternion as quat
from estimator.alignment import ideal_readings, roll_pitch_from_accel, yaw_from_mag

STANDARD_GRAVITY_M_S2 = 9.80665
# MPU-9250 datasheet (PS-MPU-9250A-01 rev 1.1, table 3): zero-g initial tolerance.
MPU9250_ACCEL_BIAS_G = (0.06, 0.06, 0.08)


def field_from_inclination(inclination_deg: float, intensity_gauss: float = 0.5) -> NDArray[np.float64]:
    """NED field (gauss) pointing to magnetic north with the given inclination (down positive)."""
    inc = np.deg2rad(inclination_deg)
    return intensity_gauss * np.array([np.cos(inc), 0.0, np.sin(inc)])


def box_surface_points(half_widths: ArrayLike, surface_n: int = 9) -> NDArray[np.float64]:
    """Points (M, 3) on the surface of the box ``|b_i| ≤ half_widths[i]``, corners included."""
    h = np.asarray(half_widths, dtype=float)
    s = np.linspace(-1.0, 1.0, surface_n)
    u, v = np.meshgrid(s, s, indexing="ij")
    u, v = u.ravel(), v.ravel()
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for side in (-1.0, 1.0):
            p = np.empty((u.size, 3))
            p[:, axis] = side
            p[:, others[0]] = u
            p[:, others[1]] = v
            faces.append(p)
    return np.unique(np.concatenate(faces), axis=0) * h


def alignment_errors(
    q_nb: ArrayLike,
    bias_m_s2: ArrayLike,
    field_ned_gauss: ArrayLike,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> NDArray[np.float64]:
    """Signed alignment errors (roll, pitch, yaw) in rad, shape (N, M, 3).

    ``q_nb`` (N, 4) true attitudes; ``bias_m_s2`` (M, 3) accelerometer biases. The
    magnetometer is ideal; its heading suffers only from the wrong tilt.
    """
    q = np.atleast_2d(np.asarray(q_nb, dtype=float))
    b = np.atleast_2d(np.asarray(bias_m_s2, dtype=float))
    accel, mag = ideal_readings(q, field_ned_gauss, gravity_m_s2)
    roll_true, pitch_true, yaw_true = quat.to_euler(q)
    f = accel[:, None, :] + b[None, :, :]
    roll, pitch = roll_pitch_from_accel(f)
    yaw = yaw_from_mag(mag[:, None, :], roll, pitch)
    return np.stack(
        (
            quat.wrap_angle(roll - roll_true[:, None]),
            pitch - pitch_true[:, None],
            quat.wrap_angle(yaw - yaw_true[:, None]),
        ),
        axis=-1,
    )


@dataclass(frozen=True)
class BudgetRow:
    """Worst-case alignment errors (deg) over the bias box and attitudes with |pitch| ≤ a limit."""

    max_abs_pitch_deg: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float


def attitude_grid(max_abs_pitch_deg: float, step_deg: float = 10.0) -> NDArray[np.float64]:
    """Quaternions (N, 4) of a roll × pitch × yaw grid with |pitch| ≤ the limit."""
    roll = np.deg2rad(np.arange(-180.0, 180.0, step_deg))
    n_pitch = max(2, int(round(2 * max_abs_pitch_deg / step_deg)) + 1)
    pitch = np.deg2rad(np.linspace(-max_abs_pitch_deg, max_abs_pitch_deg, n_pitch))
    yaw = np.deg2rad(np.arange(-180.0, 180.0, step_deg))
    r, p, y = np.meshgrid(roll, pitch, yaw, indexing="ij")
    return quat.from_euler(r.ravel(), p.ravel(), y.ravel())


def worst_case(
    q_nb: ArrayLike,
    bias_box_m_s2: ArrayLike,
    field_ned_gauss: ArrayLike,
    surface_n: int = 9,
    gravity_m_s2: float = STANDARD_GRAVITY_M_S2,
) -> NDArray[np.float64]:
    """Largest |error| (roll, pitch, yaw) in rad over the bias box for each attitude, shape (N, 3)."""
    biases = box_surface_points(bias_box_m_s2, surface_n)
    q = np.atleast_2d(np.asarray(q_nb, dtype=float))
    out = np.empty((q.shape[0], 3))
    chunk = max(1, 200_000 // biases.shape[0])
    for start in range(0, q.shape[0], chunk):
        err = alignment_errors(q[start : start + chunk], biases, field_ned_gauss, gravity_m_s2)
        out[start : start + chunk] = np.abs(err).max(axis=1)
    return out


def budget_table(
    pitch_limits_deg: tuple[float, ...] = (0.0, 10.0, 30.0, 60.0, 80.0),
    bias_box_g: tuple[float, float, float] = MPU9250_ACCEL_BIAS_G,
    inclination_deg: float = 60.0,
    step_deg: float = 10.0,
    surface_n: int = 9,
) -> list[BudgetRow]:
    """The budget for several attitude ranges; a pitch limit of 0 means level (roll = pitch = 0)."""
    box = np.asarray(bias_box_g) * STANDARD_GRAVITY_M_S2
    field = field_from_inclination(inclination_deg)
    rows = []
    for limit in pitch_limits_deg:
        if limit == 0.0:
            yaw = np.deg2rad(np.arange(-180.0, 180.0, step_deg))
            q = quat.from_euler(np.zeros_like(yaw), np.zeros_like(yaw), yaw)
        else:
            q = attitude_grid(limit, step_deg)
        worst = np.rad2deg(worst_case(q, box, field, surface_n).max(axis=0))
        rows.append(BudgetRow(limit, float(worst[0]), float(worst[1]), float(worst[2])))
    return rows
