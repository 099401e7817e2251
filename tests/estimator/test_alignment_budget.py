"""The alignment error budget against closed forms and brute force."""

import numpy as np

from estimator import quaternion as quat
from estimator.alignment_budget import (
    MPU9250_ACCEL_BIAS_G,
    STANDARD_GRAVITY_M_S2,
    alignment_errors,
    attitude_grid,
    box_surface_points,
    budget_table,
    field_from_inclination,
    worst_case,
)

G = STANDARD_GRAVITY_M_S2
BOX = np.asarray(MPU9250_ACCEL_BIAS_G) * G


def test_level_roll_and_pitch_have_closed_forms():
    # Level: the worst roll error tilts (b_y, b_z) = (0.06 g, +0.08 g): atan(0.06 / 0.92).
    row = budget_table(pitch_limits_deg=(0.0,), inclination_deg=60.0, step_deg=30.0)[0]
    expected = np.rad2deg(np.arctan(0.06 / 0.92))
    assert abs(row.roll_deg - expected) < 1e-9
    assert abs(row.pitch_deg - expected) < 1e-9


def test_surface_contains_corners():
    pts = box_surface_points(BOX, surface_n=3)
    corners = {tuple(np.sign(p)) for p in pts if np.all(np.abs(np.abs(p) - BOX) < 1e-12)}
    assert len(corners) == 8
    assert np.all(np.isclose(np.abs(pts), BOX).any(axis=1))


def test_worst_case_beats_brute_force_over_the_interior():
    rng = np.random.default_rng(7)
    q = attitude_grid(60.0, step_deg=30.0)
    field = field_from_inclination(60.0)
    worst = worst_case(q, BOX, field, surface_n=9)
    interior = rng.uniform(-1, 1, size=(4000, 3)) * BOX
    brute = np.abs(alignment_errors(q, interior, field)).max(axis=1)
    # The surface grid bounds every interior point (up to grid resolution).
    assert np.all(brute <= worst + 1e-3 * np.maximum(worst, 1e-3))
    # And it is tight: a denser grid finds almost nothing more.
    denser = worst_case(q, BOX, field, surface_n=21)
    assert np.all(denser - worst < 0.01 * worst + 1e-9)


def test_yaw_error_grows_with_inclination():
    rows = [
        budget_table(pitch_limits_deg=(0.0,), inclination_deg=inc, step_deg=30.0)[0] for inc in (0, 30, 60)
    ]
    yaw = [r.yaw_deg for r in rows]
    assert yaw[0] < yaw[1] < yaw[2]


def test_zero_bias_gives_zero_error():
    q = quat.from_euler(np.array([0.3, -2.0]), np.array([0.5, -1.2]), np.array([1.0, 3.0]))
    err = alignment_errors(q, np.zeros((1, 3)), field_from_inclination(50.0))
    assert np.abs(err).max() < 1e-12
