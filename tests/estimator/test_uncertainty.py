"""Roll/pitch/yaw σ from the global attitude covariance: against a numerical Jacobian of the
Euler angles (an independent derivation) and against sampled errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import aided, uncertainty
from estimator import quaternion as quat

angles = st.floats(-np.pi, np.pi, allow_nan=False)
pitches = st.floats(-1.4, 1.4, allow_nan=False)  # up to 80°: away from gimbal lock
factors = st.lists(st.floats(-0.05, 0.05, allow_nan=False), min_size=9, max_size=9)


def numerical_jacobian(q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d(roll, pitch, yaw)/dδθ at q for R_true = exp(δθ)·R (central differences)."""
    J = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        hi = np.array(quat.to_euler(quat.multiply(quat.exp(d), q)))
        lo = np.array(quat.to_euler(quat.multiply(quat.exp(-d), q)))
        J[:, i] = quat.wrap_angle(hi - lo) / (2 * eps)
    return J


def cov6(S: np.ndarray) -> np.ndarray:
    return np.array([S[i, j] for i, j in aided.ATTITUDE_COV])


@settings(max_examples=200, deadline=None)
@given(angles, pitches, angles, factors)
def test_sigma_is_the_covariance_through_the_euler_jacobian(roll, pitch, yaw, a):
    q = quat.from_euler(roll, pitch, yaw)
    A = np.array(a).reshape(3, 3)
    S = A @ A.T + 1e-8 * np.eye(3)
    J = numerical_jacobian(q)
    expected = np.sqrt(np.diag(J @ S @ J.T))
    got = uncertainty.euler_sigma(q[None], cov6(S)[None])[0]
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-9)


def test_sigma_matches_the_spread_of_sampled_errors():
    rng = np.random.default_rng(3)
    q = quat.from_euler(0.3, -0.6, 2.0)
    A = np.deg2rad([[0.5, 0.0, 0.0], [0.2, 0.4, 0.0], [0.1, -0.3, 3.0]])
    S = A @ A.T
    d = rng.multivariate_normal(np.zeros(3), S, size=20000)
    q_true = quat.multiply(quat.exp(d), q)  # R_true = exp(δθ)·R_est
    err = uncertainty.euler_errors(np.broadcast_to(q, q_true.shape), q_true)
    sigma = uncertainty.euler_sigma(q[None], cov6(S)[None])[0]
    np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.03)


def test_level_attitude_reads_the_ned_variances_in_the_heading_frame():
    # level, heading 90°: the body's x axis points east, so roll reads the east variance, pitch the north's
    S = np.diag([1e-4, 4e-4, 9e-4])
    q = quat.from_euler(0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(uncertainty.euler_sigma(q[None], cov6(S)[None])[0], [0.02, 0.01, 0.03], rtol=1e-9)


def test_unknown_covariance_gives_nan_and_rows_must_match():
    q = np.tile(quat.from_euler(0.1, 0.2, 0.3), (2, 1))
    c = np.vstack([np.full(6, np.nan), cov6(np.eye(3) * 1e-4)])
    out = uncertainty.euler_sigma(q, c)
    assert np.isnan(out[0]).all() and np.isfinite(out[1]).all()
    with pytest.raises(ValueError, match="same number of rows"):
        uncertainty.euler_sigma(q, c[:1])
