"""Alignment round trips over the sphere: attitude → ideal readings → alignment → attitude."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimator import quaternion as quat
from estimator.alignment import align, ideal_readings, roll_pitch_from_accel

G = 9.80665
FIELD = np.array([0.2322, 0.0527, -0.5289])  # ArduPilot SITL home, gauss (NED, true north)
MAG_NORTH_FIELD = np.array([0.2381, 0.0, -0.5289])  # the same field in a magnetic-north frame
DECLINATION = np.arctan2(0.0527, 0.2322)

unit_quats = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(
    lambda q: 0.1 < np.linalg.norm(q)
)


@given(unit_quats)
def test_quaternion_round_trip_over_whole_sphere(q):
    """Holds everywhere, the gimbal-lock band included."""
    q = quat.normalize(q)
    accel, mag = ideal_readings(q, MAG_NORTH_FIELD, G)
    al = align(accel, mag)
    assert al.has_heading
    assert quat.angle_between(al.q_nb, q) < 1e-7


@given(st.floats(-np.pi, np.pi), st.floats(-np.pi / 2 + 0.02, np.pi / 2 - 0.02), st.floats(-np.pi, np.pi))
def test_euler_round_trip_outside_band_with_declination(roll, pitch, yaw):
    q_true = quat.from_euler(roll, pitch, yaw)
    # The field in true-north NED: its magnetic north lies DECLINATION east of true north.
    accel, mag = ideal_readings(q_true, FIELD, G)
    al = align(accel, mag, declination_rad=DECLINATION)
    assert abs(quat.wrap_angle(al.roll_rad - roll)) < 1e-9
    assert abs(al.pitch_rad - pitch) < 1e-9
    assert abs(quat.wrap_angle(al.yaw_rad - yaw)) < 1e-9
    assert not al.near_gimbal_lock


def test_level_and_upside_down():
    assert align([0, 0, -G]).roll_rad == 0.0
    assert abs(abs(align([0, 0, G]).roll_rad) - np.pi) < 1e-15
    assert align([0, 0, -G]).pitch_rad == 0.0


def test_nose_up_gives_positive_pitch():
    # Nose up 30°: the accelerometer's x axis sees +g·sin(30°).
    al = align([G * 0.5, 0.0, -G * np.sqrt(3) / 2])
    assert abs(al.pitch_rad - np.deg2rad(30)) < 1e-12


def test_right_wing_down_gives_positive_roll():
    # Roll right 20°: gravity reaction has a negative y component in body axes.
    al = align([0.0, -G * np.sin(0.35), -G * np.cos(0.35)])
    assert abs(al.roll_rad - 0.35) < 1e-12


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_exact_gimbal_lock_is_defined(sign):
    q_true = quat.from_euler(0.7, sign * np.pi / 2, -0.4)
    accel, mag = ideal_readings(q_true, MAG_NORTH_FIELD, G)
    accel[1:] = 0.0  # exactly vertical nose
    al = align(accel, mag)
    assert al.near_gimbal_lock and al.roll_rad == 0.0
    assert quat.angle_between(al.q_nb, q_true) < 1e-6


def test_band_flag():
    for pitch_deg, flagged in ((88.5, False), (89.5, True), (-89.5, True)):
        accel, _ = ideal_readings(quat.from_euler(0.0, np.deg2rad(pitch_deg), 0.0), FIELD, G)
        assert align(accel).near_gimbal_lock is flagged


def test_no_magnetometer_gives_no_heading():
    accel, _ = ideal_readings(quat.from_euler(0.1, 0.2, 1.0), FIELD, G)
    for mag in (None, np.zeros(3), np.array([np.nan, 0, 0])):
        al = align(accel, mag)
        assert not al.has_heading and al.yaw_rad == 0.0
        assert abs(al.roll_rad - 0.1) < 1e-12


def test_field_along_gravity_gives_no_heading():
    accel, mag = ideal_readings(quat.from_euler(0.1, 0.2, 1.0), [0.0, 0.0, 0.6], G)
    assert not align(accel, mag).has_heading


def test_vectorized_roll_pitch_matches_scalar():
    rng = np.random.default_rng(3)
    f = rng.normal(size=(50, 3))
    roll, pitch = roll_pitch_from_accel(f)
    for k in range(50):
        r, p = roll_pitch_from_accel(f[k])
        assert roll[k] == r and pitch[k] == p


def test_rejects_bad_specific_force():
    with pytest.raises(ValueError):
        align([0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        align([np.inf, 0.0, 1.0])
