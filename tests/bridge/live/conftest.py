"""Fixtures of the live-service tests."""

from __future__ import annotations

import pytest

from bridge.live import warmup
from estimator.attitude import MODES, EstimatorParams


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """The estimator's kernels, compiled (a fresh clone's first run) or loaded once before any of
    these tests starts a service under a time-out. The service compiles them before its links
    open too, but the one-time compile takes tens of seconds on a loaded machine: the tests'
    time-outs bound what a service does with its links, not that."""
    for mode in MODES:
        warmup.warm_up(EstimatorParams(mode=mode))
