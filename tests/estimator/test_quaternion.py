"""Frames and quaternions, checked against scipy's Rotation (an independent implementation)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from estimator import quaternion as quat

angles = st.floats(-np.pi, np.pi, allow_nan=False)
# Euler angles are ill conditioned within ~1e-6 rad of gimbal lock (to_euler treats that as lock).
pitches = st.floats(-np.pi / 2 + 1e-5, np.pi / 2 - 1e-5, allow_nan=False)
vectors = st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 3)


def rot(roll, pitch, yaw):
    return Rotation.from_euler("ZYX", [yaw, pitch, roll])


@given(angles, pitches, angles)
def test_euler_matches_scipy_intrinsic_zyx(roll, pitch, yaw):
    q = quat.from_euler(roll, pitch, yaw)
    np.testing.assert_allclose(quat.to_dcm(q), rot(roll, pitch, yaw).as_matrix(), atol=1e-12)


@given(angles, pitches, angles)
def test_euler_round_trip(roll, pitch, yaw):
    r, p, y = quat.to_euler(quat.from_euler(roll, pitch, yaw))
    assert abs(float(quat.wrap_angle(r - roll))) < 1e-6
    assert abs(float(p - pitch)) < 1e-6
    assert abs(float(quat.wrap_angle(y - yaw))) < 1e-6


@given(angles, pitches, angles, vectors)
def test_rotate_is_hamilton_sandwich_and_body_to_ned(roll, pitch, yaw, v):
    q = quat.from_euler(roll, pitch, yaw)
    sandwich = quat.multiply(quat.multiply(q, np.r_[0.0, v]), quat.conjugate(q))[1:]
    np.testing.assert_allclose(quat.rotate(q, v), sandwich, atol=1e-9)
    np.testing.assert_allclose(quat.rotate(q, v), rot(roll, pitch, yaw).apply(v), atol=1e-9)


def test_yaw_90_turns_body_forward_to_east():
    q = quat.from_euler(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(quat.rotate(q, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-15)


def test_pitch_up_points_nose_up():
    # Positive pitch raises the nose: body x points against NED's down axis.
    q = quat.from_euler(0.0, np.deg2rad(30), 0.0)
    assert quat.rotate(q, [1.0, 0, 0])[2] < 0


@given(vectors)
def test_exp_matches_scipy_rotvec_and_log_inverts(v):
    q = quat.exp(v)
    expected = Rotation.from_rotvec(v).as_quat(scalar_first=True)
    assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-12
    if np.linalg.norm(v) < np.pi - 1e-6:
        np.testing.assert_allclose(quat.log(q), v, atol=1e-9)


def test_exp_small_angle_series_is_continuous():
    for a in (1e-9, 9.9e-7, 1.01e-6, 1e-4):
        v = np.array([a, -2 * a, 0.5 * a])
        expected = Rotation.from_rotvec(v).as_quat(scalar_first=True)
        np.testing.assert_allclose(quat.exp(v), expected, atol=1e-16)


@settings(max_examples=50)
@given(angles, pitches, angles)
def test_from_dcm_inverts_to_dcm(roll, pitch, yaw):
    q = quat.normalize(quat.from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(quat.from_dcm(quat.to_dcm(q)), q, atol=1e-12)


def test_gimbal_lock_puts_rotation_in_yaw():
    for sign in (1.0, -1.0):
        q = quat.from_euler(0.4, sign * np.pi / 2, 1.1)
        r, p, y = (float(a) for a in quat.to_euler(q))
        assert r == 0.0 and abs(abs(p) - np.pi / 2) < 1e-7
        assert quat.angle_between(quat.from_euler(r, p, y), q) < 1e-7


def test_angle_between_ignores_sign():
    q = quat.from_euler(0.1, 0.2, 0.3)
    assert quat.angle_between(q, -q) < 1e-7
    assert abs(quat.angle_between(q, quat.multiply(q, quat.exp([0, 0, 0.25]))) - 0.25) < 1e-12


def test_wrap_angle_range():
    a = quat.wrap_angle(np.array([-3 * np.pi, -np.pi, 0.0, np.pi, 3 * np.pi + 0.1]))
    np.testing.assert_allclose(a, [np.pi, np.pi, 0.0, np.pi, -np.pi + 0.1], atol=1e-12)


unit_quaternions = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(lambda q: np.linalg.norm(q) > 0.1)


@settings(max_examples=300, deadline=None)  # the first call loads the compiled function
@given(unit_quaternions)
def test_scalar_euler_equals_the_array_version(q):
    q = np.asarray(q) / np.linalg.norm(q)
    expected = quat.to_euler(q)
    got = quat.to_euler_scalar(*q)
    np.testing.assert_allclose(got, [float(a) for a in expected], rtol=0, atol=1e-12)


@settings(deadline=None)
@given(angles, st.sampled_from([-np.pi / 2, np.pi / 2]))
def test_scalar_euler_at_gimbal_lock(yaw, pitch):
    q = quat.from_euler(0.0, pitch, yaw)
    np.testing.assert_allclose(quat.to_euler_scalar(*q), [float(a) for a in quat.to_euler(q)], rtol=0, atol=1e-12)


@settings(deadline=None)
@given(st.floats(-50, 50, allow_nan=False))
def test_scalar_wrap_angle(a):
    assert quat.wrap_angle_scalar(a) == float(quat.wrap_angle(a))
