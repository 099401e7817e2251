"""Accelerometer bias identifiability and magnetic field figures (calib.sensors)."""

import numpy as np
import pytest

from calib.sensors import GRAVITY_M_S2, accel_bias, mag_field
from estimator import quaternion as quat

FIELD_NED = np.array([0.2322, 0.0527, -0.5289])  # SITL home, |B| = 0.58 G, inclination −65.77°


def readings(rpy_list, bias):
    """Mean specific force and field at rest in each attitude (ZYX roll, pitch, yaw in rad)."""
    f, m = [], []
    for rpy in rpy_list:
        q = quat.from_euler(*rpy)
        q_bn = quat.conjugate(q)
        f.append(quat.rotate(q_bn, np.array([0.0, 0.0, -GRAVITY_M_S2])) + bias)
        m.append(quat.rotate(q_bn, FIELD_NED))
    return np.array(f), np.array(m)


SIX_FACES = [(0, 0, 0), (np.pi, 0, 0), (np.pi / 2, 0, 0), (-np.pi / 2, 0, 0), (0, np.pi / 2 - 1e-6, 0),
             (0, -np.pi / 2 + 1e-6, 0)]


@pytest.mark.parametrize("attitudes", [SIX_FACES, SIX_FACES[::2], [(0.1, 0.2, 0.3), (1.2, -0.4, 2.0),
                                                                      (-1.0, 0.7, -1.0), (2.5, 0.1, 0.4)]])
def test_bias_is_recovered_from_orientations_spanning_3d(attitudes):
    bias = np.array([0.03, -0.05, 0.08])
    f, _ = readings(attitudes, bias)
    got = accel_bias(f, np.ones(len(f)))
    assert got.identifiable and got.orientations == len(attitudes)
    np.testing.assert_allclose(got.bias_m_s2, bias, atol=1e-9)
    assert got.residual_rms_m_s2 < 1e-9


def test_one_orientation_is_not_identifiable():
    bias = np.array([0.03, -0.05, 0.08])
    f, _ = readings([(0.05, -0.02, 1.0)] * 3, bias)  # three segments, one orientation
    got = accel_bias(f + np.array([[0, 0, 0], [1e-4, 0, 0], [0, -1e-4, 0]]), [100, 200, 300])
    assert not got.identifiable and got.bias_m_s2 is None and got.orientations == 1
    assert "not identifiable: one orientation" in got.note
    assert abs(got.along_gravity_m_s2 - (np.linalg.norm(f[0]) - GRAVITY_M_S2)) < 1e-4


def test_orientations_in_one_plane_are_not_identifiable():
    f, _ = readings([(0, 0, 0), (np.pi / 2, 0, 0), (np.pi, 0, 0), (-np.pi / 2, 0, 0)], np.zeros(3))
    got = accel_bias(f, np.ones(4))  # all gravity directions in the body y–z plane
    assert not got.identifiable and got.orientations == 4 and got.spread < 1e-6
    assert "do not span 3-D" in got.note


def test_field_norm_and_inclination_in_any_attitude():
    rng = np.random.default_rng(30)
    attitudes = [tuple(rng.uniform(-1.2, 1.2, 3)) for _ in range(5)]
    f, m = readings(attitudes, np.zeros(3))
    got = mag_field(f, m, np.ones(5))
    np.testing.assert_allclose(got.norm_gauss, np.linalg.norm(FIELD_NED), rtol=1e-12)
    expected = np.rad2deg(np.arcsin(FIELD_NED[2] / np.linalg.norm(FIELD_NED)))
    np.testing.assert_allclose(got.inclination_deg, expected, atol=1e-9)
    assert got.inclination_spread_deg < 1e-9 and len(got.per_segment) == 5
