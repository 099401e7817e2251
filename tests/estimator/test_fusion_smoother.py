"""The fused smoother (estimator.fusion_smoother): the backward filter on time-reversed data,
block splits, and the blend's rules."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import fusion_smoother as fsm
from estimator import integration
from estimator import quaternion as quat
from estimator.alignment import ideal_readings
from estimator.attitude import AttitudeEstimator, EstimatorParams
from tests.estimator.test_fusion_batch import FIELD, FS, G, random_rates

DEG = math.pi / 180.0


def motion(seed: int, duration_s: float = 60.0):
    """Rest, then smooth rotations about every axis: gyro with a bias, ideal specific force and
    field (N, 3), Δt (N,), and the true q_nb (N, 4)."""
    rng = np.random.default_rng(seed)
    dt = np.full(int(duration_s * FS), 1.0 / FS)
    t = np.cumsum(dt)
    omega = random_rates(rng, t, terms=3, max_hz=0.5, amplitude=0.4)
    omega[t < 5.0] = 0.0
    q = integration.integrate(quat.from_euler(0.1, -0.05, 0.3), omega, dt)
    accel, mag = ideal_readings(q, FIELD, G)
    return omega + np.array([0.004, -0.003, 0.002]), accel, mag, dt, q


def forward(seed: int):
    gyro, accel, mag, dt, truth = motion(seed)
    t = 1_000_000 + np.round(np.cumsum(dt) * 1e6).astype(np.int64)
    # magnetic north is where the field's horizontal part points: its declination
    est = AttitudeEstimator(EstimatorParams(mode="fused", declination_rad=math.atan2(FIELD[1], FIELD[0])))
    res = est.update_batch(t, gyro, accel, mag)
    return t, gyro, accel, mag, res, est, truth


def backward(est, t, gyro, accel, mag, res, blocks=(None,)):
    """The backward filter's attitude per sample, run over the blocks given (sample indices,
    last block first; None: all at once)."""
    state = est.fused_state.time_reversed()
    dt = np.r_[0.0, np.minimum(np.diff(t) * 1e-6, est.params.max_dt_s)]
    q = np.empty((t.size, 4))
    q[-1] = res.q_nb[-1]
    edges = [t.size] + [b for b in blocks if b is not None] + [1]
    for end, start in zip(edges[:-1], edges[1:], strict=True):
        q[start - 1:end - 1] = fsm.run_backward(state, gyro[start:end], accel[start - 1:end - 1],
                                                mag[start - 1:end - 1], dt[start:end])
    return q


def test_the_reversed_state_runs_the_same_filter_backwards_and_leaves_the_forward_one() -> None:
    t, gyro, accel, mag, res, est, _ = forward(1)
    before = est.fused_state.bias.copy()
    back = est.fused_state.time_reversed()
    np.testing.assert_array_equal(back.bias, -before)
    np.testing.assert_array_equal(est.fused_state.bias, before)  # a copy, not the forward filter's own
    np.testing.assert_array_equal(back.quat, est.fused_state.quat)


def test_backwards_the_filter_finds_the_attitude_it_had_forwards() -> None:
    """Noise-free sensors and a constant gyro bias: the backward filter from the forward's last
    state retraces the truth, as the forward filter does."""
    t, gyro, accel, mag, res, est, truth = forward(2)
    q_b = backward(est, t, gyro, accel, mag, res)
    err_f = np.degrees(quat.angle_between(res.q_nb, truth))
    err_b = np.degrees(quat.angle_between(q_b, truth))
    scored = np.arange(t.size) > t.size // 10
    # (a gyro one sample off, or the bias not negated, leaves 0.3° and 2.7° here)
    assert np.sqrt(np.mean(err_f[scored] ** 2)) < 1e-6 and np.sqrt(np.mean(err_b[scored] ** 2)) < 1e-6


@pytest.mark.parametrize("blocks", [(7,), (5000, 4999), (12_000, 3000, 2)])
def test_blocks_do_not_change_the_backward_attitude(blocks) -> None:
    t, gyro, accel, mag, res, est, _ = forward(3)
    whole = backward(est, t, gyro, accel, mag, res)
    split = backward(est, t, gyro, accel, mag, res, blocks)
    np.testing.assert_array_equal(split, whole)


@settings(max_examples=60, deadline=None)
@given(st.floats(-170, 170), st.floats(-60, 60), st.floats(-60, 60), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0),
       st.floats(-10.0, 10.0))
def test_blend_takes_half_the_tilt_and_half_the_heading_only_where_they_agree(yaw, pitch, roll, tx, ty, dpsi) -> None:
    q_f = quat.from_euler(roll * DEG, pitch * DEG, yaw * DEG)[None]
    rv = np.array([[tx, ty, dpsi]]) * DEG  # forward → backward, NED
    q_b = quat.multiply(quat.exp(rv), q_f)
    q_s = fsm.blend(q_f, q_b)
    w = 0.5 * min(max(2.0 - abs(dpsi) / fsm.AGREE_DEG, 0.0), 1.0)
    want = quat.multiply(quat.exp(rv * np.array([0.5, 0.5, w])), q_f)
    np.testing.assert_allclose(quat.angle_between(q_s, want), 0.0, atol=1e-9)
    assert np.allclose(fsm.blend(q_f, q_f), q_f, atol=1e-12) or np.allclose(fsm.blend(q_f, q_f), -q_f, atol=1e-12)
