"""Quaternion integration: closed forms, and batch (prefix scan) against online."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import integration
from estimator import quaternion as quat


def test_constant_rate_about_fixed_axis_is_exact():
    omega = np.array([0.3, -0.2, 0.9])
    n, dt = 1000, 0.01
    q = integration.integrate(quat.IDENTITY, np.tile(omega, (n, 1)), np.full(n, dt))
    expected = quat.exp(omega * dt * np.arange(1, n + 1)[:, None])
    assert quat.angle_between(q, expected).max() < 1e-10


def test_body_rates_compose_on_the_right():
    # Yaw 90° then pitch 90° about the (new) body y axis: nose points down.
    q = integration.integrate(quat.IDENTITY, [[0, 0, np.pi / 2], [0, np.pi / 2, 0]], [1.0, 1.0])
    np.testing.assert_allclose(quat.rotate(q[-1], [1.0, 0, 0]), [0, 0, -1.0], atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(st.integers(1, 3000), st.integers(0, 10_000))
def test_batch_matches_online(n, seed):
    rng = np.random.default_rng(seed)
    omega = rng.normal(0, 2.0, (n, 3))
    dt = rng.uniform(1e-4, 0.02, n)
    q0 = quat.normalize(rng.normal(size=4))
    batch = integration.integrate(q0, omega, dt)
    q = q0
    for k in range(n):
        q = integration.step(q, omega[k], dt[k])
    assert np.abs(batch[-1] - q).max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(batch, axis=1), 1.0, atol=1e-12)


def test_round_trip_with_log():
    rng = np.random.default_rng(4)
    q = quat.normalize(rng.normal(size=(200, 4)))
    q_prev = np.vstack([quat.IDENTITY, q[:-1]])
    dt = rng.uniform(0.001, 0.01, 200)
    omega = quat.log(quat.multiply(quat.conjugate(q_prev), q)) / dt[:, None]
    assert quat.angle_between(integration.integrate(quat.IDENTITY, omega, dt), q).max() < 1e-9


def test_empty_input():
    assert integration.integrate(quat.IDENTITY, np.zeros((0, 3)), np.zeros(0)).shape == (0, 4)
