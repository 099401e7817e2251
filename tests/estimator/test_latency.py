"""The IMU low-pass's delay and the attitude carried forward over it: against scipy's digital
filters (an independent computation) and against exact constant-rate rotations."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from estimator import latency
from estimator import quaternion as quat

unit = st.floats(-1.0, 1.0, allow_nan=False)
rates = st.lists(st.floats(-6.0, 6.0, allow_nan=False), min_size=3, max_size=3)


def test_closed_forms():
    assert latency.butterworth_delay_s(20.0, 1) == pytest.approx(1.0 / (2 * math.pi * 20.0), rel=1e-12)
    assert latency.butterworth_delay_s(20.0, 2) == pytest.approx(math.sqrt(2) / (2 * math.pi * 20.0), rel=1e-12)
    assert latency.butterworth_delay_s(0.0) == 0.0


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("cutoff_hz", [5.0, 20.0, 42.0])
def test_delay_is_the_group_delay_of_the_filter_an_autopilot_runs(order, cutoff_hz):
    fs = 2000.0  # a sensor rate well above the cutoff, as ArduPilot filters
    b, a = signal.butter(order, cutoff_hz / (fs / 2))
    _, gd = signal.group_delay((b, a), w=[2 * math.pi * 0.1 / fs])  # at 0.1 Hz
    assert latency.butterworth_delay_s(cutoff_hz, order) == pytest.approx(gd[0] / fs, rel=2e-3)


def test_a_turn_through_the_filter_comes_out_late_by_the_delay():
    fs, rate = 1000.0, math.radians(30.0)
    t = np.arange(0.0, 2.0, 1.0 / fs)
    b, a = signal.butter(2, 20.0 / (fs / 2))
    angle = signal.lfilter(b, a, rate * t)  # the ramp the filtered rate integrates to
    tau = latency.butterworth_delay_s(20.0)
    late = t > 0.5
    np.testing.assert_allclose(angle[late], rate * (t[late] - tau), atol=rate * tau * 0.05)


@settings(max_examples=100, deadline=None)
@given(st.lists(unit, min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1), rates,
       st.floats(0.0, 0.05))
def test_advance_follows_a_constant_rate_exactly(q0, w, t0):
    q0, w = quat.normalize(np.array(q0)), np.array(w)
    at = lambda s: quat.multiply(q0, quat.exp(w * s))  # noqa: E731 - the exact rotation
    tau = 0.0113
    got = latency.advance(at(t0)[None], w[None], tau)[0]
    assert float(quat.angle_between(got, at(t0 + tau))) < 1e-9


def test_advance_keeps_rows_without_a_rate_and_a_zero_delay_changes_nothing():
    q = quat.from_euler(np.array([0.1, 0.2]), np.array([0.0, -0.3]), np.array([1.0, 2.0]))
    w = np.array([[np.nan, 0.0, 0.0], [0.5, 0.0, 0.0]])
    out = latency.advance(q, w, 0.01)
    np.testing.assert_array_equal(out[0], q[0])
    assert float(quat.angle_between(out[1], q[1])) == pytest.approx(0.005, rel=1e-9)
    np.testing.assert_array_equal(latency.advance(q, w, 0.0), q)


def test_bad_filters_are_refused():
    for cutoff, order in ((-1.0, 2), (math.nan, 2), (20.0, 0)):
        with pytest.raises(ValueError):
            latency.butterworth_delay_s(cutoff, order)
