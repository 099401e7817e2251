"""The compiled strapdown loop (estimator.integration_batch) against integration.step and integrate."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import integration, integration_batch
from estimator import quaternion as quat


def test_equals_online_steps_and_prefix_product() -> None:
    rng = np.random.default_rng(2)
    n = 3000
    omega = rng.normal(0, 1.5, (n, 3))
    omega[100:200] = 1e-9  # the small-angle series
    dt = rng.uniform(0.004, 0.006, n)
    q0 = quat.from_euler(0.3, -0.2, 1.0)
    out = integration_batch.integrate(q0, omega, dt)
    q = q0
    for k in range(n):
        q = integration.step(q, omega[k], dt[k])
        assert np.abs(out[k] - q).max() < 1e-12
    assert np.abs(out - integration.integrate(q0, omega, dt)).max() < 1e-9


def test_shapes() -> None:
    assert integration_batch.integrate([1, 0, 0, 0], np.zeros((0, 3)), np.zeros(0)).shape == (0, 4)
    with pytest.raises(ValueError, match="must be"):
        integration_batch.integrate([1, 0, 0, 0], np.zeros((3, 3)), np.zeros(2))
