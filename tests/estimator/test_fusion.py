"""Fused mode: bias, inclination and heading converge; disturbances are rejected."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimator import integration
from estimator import quaternion as quat
from estimator.alignment import ideal_readings
from estimator.attitude import EstimatorParams, estimate_batch
from estimator.attitude_error import error_quaternion, rms_errors, split_errors
from estimator.fusion import FusionFilter, FusionParams

G = 9.80665
FIELD = np.array([0.2322, 0.0527, -0.5289])
FS = 200.0
DT = 1.0 / FS
DEG = np.pi / 180


Q_START = quat.from_euler(0.1, -0.05, 0.3)


def rotation_motion(duration_s: float, seed: int, amplitude_rad_s: float = 0.8):
    """Smooth random rotations about a fixed point (no linear acceleration), from Q_START.

    q[k] is the attitude after sample k (the rate over (t_{k−1}, t_k]).
    """
    rng = np.random.default_rng(seed)
    n = int(duration_s * FS)
    t = np.arange(n) * DT
    omega = np.zeros((n, 3))
    for axis in range(3):
        for _ in range(4):
            f, ph = rng.uniform(0.05, 0.6), rng.uniform(0, 2 * np.pi)
            omega[:, axis] += amplitude_rad_s / 4 * np.sin(2 * np.pi * f * t + ph)
    q = integration.integrate(Q_START, omega, np.full(n, DT))
    accel, mag = ideal_readings(q, FIELD, G)
    return omega, q, accel, mag


def coordinated_turn(rest_s: float = 5.0, turn_s: float = 30.0, after_s: float = 20.0, speed_m_s: float = 5.0,
                     accel_m_s2: float = 2.5, ramp_s: float = 2.0):
    """A multicopter's sustained level turn: after ``rest_s`` at rest, the centripetal acceleration
    ramps (cosine, ``ramp_s``) to ``accel_m_s2`` at ``speed_m_s`` for ``turn_s``, then back to a
    level straight flight. The thrust, along body −z, supplies it: bank atan(a/g), yaw rate a/v,
    specific force (0, 0, −√(g² + a²)) in body axes — fixed in the body, turning in space.

    Returns t (N,) s, the truth q_nb (N, 4), body rate (N, 3) rad/s, specific force (N, 3) m/s²,
    field (N, 3); q[k] is the attitude after sample k (the rate over (t_{k−1}, t_k]).
    """
    n = int((rest_s + turn_s + after_s) * FS)
    t = np.arange(1, n + 1) * DT
    ramp = np.clip((t - rest_s) / ramp_s, 0.0, 1.0) * np.clip((rest_s + turn_s - t) / ramp_s, 0.0, 1.0)
    a = accel_m_s2 * (0.5 - 0.5 * np.cos(np.pi * ramp))
    q = quat.from_euler(np.arctan2(a, G), np.zeros(n), np.cumsum(a / speed_m_s) * DT)
    q_prev = np.vstack([quat.IDENTITY, q[:-1]])
    omega = quat.log(quat.multiply(quat.conjugate(q_prev), q)) / DT
    accel = np.zeros((n, 3))
    accel[:, 2] = -np.hypot(G, a)
    _, mag = ideal_readings(q, FIELD, G)
    return t, q, omega, accel, mag


# Rest detection off, for random motions whose slow stretches would pass for rest (a
# rotation slower than rest_gyro_deg_s for rest_min_s is indistinguishable from a bias).
NO_REST = FusionParams(rest_min_s=1e9)


def run(f: FusionFilter, gyro, accel, mag):
    q = np.empty((len(gyro), 4))
    for k in range(len(gyro)):
        f.update(gyro[k], accel[k], None if mag is None else mag[k], DT)
        q[k] = f.q_nb
    return q


def started(q0, bias0=(0.0, 0.0, 0.0), params=None, use_mag=True, has_heading=True, mag_ref=None):
    f = FusionFilter(params or FusionParams(), use_mag=use_mag)
    f.start(np.asarray(q0), np.asarray(bias0), has_heading, mag_ref_gauss=mag_ref)
    return f


def test_bias_converges_at_rest():
    n = int(20 * FS)
    bias = np.array([0.01, -0.008, 0.005])
    rng = np.random.default_rng(0)
    gyro = bias + rng.normal(0, 1e-3, (n, 3))
    accel, mag = ideal_readings(np.tile(quat.IDENTITY, (n, 1)), FIELD, G)
    f = started(quat.IDENTITY)
    run(f, gyro, accel, mag)
    assert f.diag.rest
    np.testing.assert_allclose(f.bias, bias, atol=2e-4)


def test_bias_is_learned_in_motion_without_rest():
    omega, q_true, accel, mag = rotation_motion(240.0, seed=1)
    bias = np.array([0.5, -0.4, 0.3]) * DEG
    f = started(Q_START, params=FusionParams(rest_min_s=1e9))  # rest never declared
    q = run(f, omega + bias, accel, None)
    assert not f.diag.rest
    assert np.linalg.norm(np.array(f.bias) - bias) < 0.1 * DEG
    _, _, incl = split_errors(error_quaternion(q[-int(30 * FS):], q_true[-int(30 * FS):]))
    assert np.degrees(incl).max() < 0.5


def test_a_wrong_tilt_is_levelled_by_the_first_specific_force():
    # The low-pass starts at the first sample, so the first correction is complete.
    omega, q_true, accel, mag = rotation_motion(30.0, seed=2)
    q0 = quat.multiply(quat.exp([5 * DEG, -3 * DEG, 0.0]), Q_START)
    # (rest detection off: this random motion has slow stretches below the rest thresholds)
    q = run(started(q0, use_mag=False, params=NO_REST), omega, accel, None)
    _, _, incl = split_errors(error_quaternion(q, q_true))
    assert np.degrees(incl).max() < 0.01


def test_inclination_follows_a_tilt_with_the_accelerometer_time_constant():
    """A sudden tilt the gyro does not see (a 2° step in the truth) decays as the 2nd-order
    low-pass of time constant tau_acc_s: half done after about one tau, nearly all after 4."""
    n = int(20 * FS)
    omega = np.zeros((n, 3))
    q_true = np.tile(quat.IDENTITY, (n, 1))
    q_true[int(2 * FS):] = quat.exp([2 * DEG, 0.0, 0.0])
    accel, _ = ideal_readings(q_true, FIELD, G)
    # Without bias learning (which would read part of the unseen tilt as a bias).
    params = FusionParams(rest_min_s=1e9, bias_sigma_motion_deg_s=1e9)
    q = run(started(quat.IDENTITY, use_mag=False, params=params), omega, accel, None)
    roll = np.degrees(quat.to_euler(q)[0])
    tau = FusionParams().tau_acc_s
    assert 0.5 < roll[int((2 + tau) * FS)] < 1.9
    assert abs(roll[-1] - 2.0) < 0.05


def test_heading_converges_with_the_magnetometer():
    omega, q_true, accel, mag = rotation_motion(90.0, seed=3)
    q0 = quat.multiply(quat.exp([0.0, 0.0, 20 * DEG]), Q_START)
    decl = np.arctan2(FIELD[1], FIELD[0])
    f = FusionFilter(NO_REST, declination_rad=decl, use_mag=True)
    f.start(q0, np.zeros(3), True, mag_ref_gauss=mag[0])
    q = run(f, omega, accel, mag)
    _, heading, _ = split_errors(error_quaternion(q, q_true))
    assert np.degrees(heading[0]) > 19.0
    assert np.degrees(heading[-int(10 * FS):]).max() < 0.2


def test_magnetic_disturbance_is_rejected():
    omega, q_true, accel, mag = rotation_motion(120.0, seed=4)
    decl = np.arctan2(FIELD[1], FIELD[0])
    # A magnet near the IMU for 40 s: a constant body-frame offset of 60 % of the field.
    disturbed = mag.copy()
    window = slice(int(40 * FS), int(80 * FS))
    disturbed[window] += np.array([0.3, -0.2, 0.1])

    def heading_rms(params: FusionParams) -> float:
        f = FusionFilter(params, declination_rad=decl, use_mag=True)
        f.start(Q_START, np.zeros(3), True, mag_ref_gauss=mag[0])
        q = run(f, omega, accel, disturbed)
        _, heading, _ = split_errors(error_quaternion(q[window], q_true[window]))
        return float(np.degrees(np.sqrt(np.mean(heading**2))))

    rejecting = heading_rms(NO_REST)
    trusting = heading_rms(dataclasses.replace(NO_REST, mag_norm_th=1e9, mag_dip_th_deg=1e9))
    assert rejecting < 0.5
    assert trusting > 5.0


def test_without_magnetometer_heading_follows_the_gyro():
    omega, q_true, accel, _ = rotation_motion(60.0, seed=5)
    f = started(Q_START, use_mag=False, params=NO_REST)
    q = run(f, omega, accel, None)
    # No bias and ideal readings: the gyro alone keeps the heading.
    _, heading, _ = split_errors(error_quaternion(q, q_true))
    assert np.degrees(heading).max() < 0.1


def test_a_constant_rate_turn_is_not_rest():
    n = int(15 * FS)
    omega = np.zeros((n, 3))
    omega[:, 2] = 45 * DEG
    q_true = integration.integrate(quat.IDENTITY, omega, np.full(n, DT))
    accel, mag = ideal_readings(q_true, FIELD, G)
    f = started(quat.IDENTITY, use_mag=False)
    q = run(f, omega, accel, None)
    assert not f.diag.rest
    assert np.linalg.norm(f.bias) < 0.01 * DEG
    assert quat.angle_between(q[-1], q_true[-1]) < 0.01 * DEG


def test_a_sustained_turn_neither_tilts_the_attitude_nor_pulls_the_bias():
    """In a 30 s turn at 2.5 m/s² the low-passed specific force turns with the vehicle, 14° off the
    vertical. Taken whole, the correction tilts the attitude toward it and, fixed in body axes, it
    reads as a horizontal bias of ω·a/g ≈ 7 °/s (clipped to 2). The disturbance estimate lengthens
    the inclination's time constant instead: the attitude follows the gyro and the bias stays.
    Measured: inclination RMS 3.3° in the turn against 10.0° with every correction whole; bias off by
    0.10 against 1.53 °/s; 1.7° against 4.7° in the 20 s after the turn."""
    t, q_true, omega, accel, mag = coordinated_turn()
    bias = np.array([0.3, -0.2, 0.1]) * DEG
    turn, after = (t > 5.0) & (t < 35.0), t > 35.0
    decl = float(np.arctan2(FIELD[1], FIELD[0]))

    def fly(params: FusionParams):
        f = FusionFilter(params, declination_rad=decl, use_mag=True)
        f.start(quat.IDENTITY, bias, True, bias_sigma_rad_s=0.03 * DEG, mag_ref_gauss=mag[0])
        q = np.empty((t.size, 4))
        pulled = 0.0
        for k in range(t.size):
            f.update(omega[k] + bias, accel[k], mag[k], DT)
            q[k] = f.q_nb
            pulled = max(pulled, float(np.abs(np.array(f.bias) - bias).max()))
        _, _, incl = split_errors(error_quaternion(q, q_true))
        rms = lambda sel: float(np.degrees(np.sqrt(np.mean(incl[sel] ** 2))))  # noqa: E731
        return rms(turn), rms(after), np.degrees(pulled), f

    turn_rms, after_rms, pulled, f = fly(FusionParams())
    # A drift allowance so large that nothing counts as disturbed: every correction whole.
    whole_turn, whole_after, whole_pulled, _ = fly(FusionParams(gyro_drift_deg_s=1e9))
    assert turn_rms < 4.0 and turn_rms < 0.4 * whole_turn
    assert after_rms < 2.5 and after_rms < 0.5 * whole_after
    assert pulled < 0.2 and whole_pulled > 1.0
    assert f.diag.accel_disturbance < 0.5  # 20 s of straight flight after the turn: undisturbed again


def test_fast_rotation_with_a_gyro_scale_error_is_not_taken_for_acceleration():
    """Rotations up to 270 °/s and a gyro 1 % off in scale: gravity turns in frame I by 1 % of the
    rate, which gyro_scale_error allows for, so the accelerometer keeps correcting it about as it
    would without the disturbance estimate (measured: inclination RMS 1.71° against 1.69°)."""
    omega, q_true, accel, _ = rotation_motion(120.0, seed=7, amplitude_rad_s=4.0)

    def incl_rms(params: FusionParams) -> float:
        q = run(started(Q_START, params=params, use_mag=False), omega * 1.01, accel, None)
        _, _, incl = split_errors(error_quaternion(q, q_true))
        return float(np.degrees(np.sqrt(np.mean(incl**2))))

    assert incl_rms(NO_REST) < 1.05 * incl_rms(dataclasses.replace(NO_REST, gyro_drift_deg_s=1e9))


def test_at_rest_the_inclination_is_corrected_whole():
    n = int(5 * FS)
    accel, mag = ideal_readings(np.tile(quat.IDENTITY, (n, 1)), FIELD, G)
    f = started(quat.IDENTITY)
    run(f, np.zeros((n, 3)), accel, mag)
    assert f.diag.rest
    assert f.diag.accel_disturbance == 0.0 and f.diag.inclination_tau_s == FusionParams().tau_acc_s


@pytest.mark.parametrize("mode", ["fused"])
def test_fused_beats_pure_integration_with_a_drifting_bias(mode):
    """A bias that changes after start-up: paper mode drifts, fused follows it."""
    omega, q_true, accel, mag = rotation_motion(180.0, seed=6)
    n = omega.shape[0]
    rest = int(12 * FS)
    omega[:rest] = 0.0
    q_true = integration.integrate(Q_START, omega, np.full(n, DT))
    accel, mag = ideal_readings(q_true, FIELD, G)
    # The drift ArduPilot SITL simulates: 0.05 °/s per minute on every axis.
    ramp = (np.arange(n) * DT / 60.0 * 0.05)[:, None] * np.ones(3) * DEG
    gyro = omega + np.array([0.3, 0.2, -0.1]) * DEG + ramp
    t = (1_000_000 + np.arange(n) * 5000).astype(np.int64)
    decl = float(np.arctan2(FIELD[1], FIELD[0]))
    score = {}
    for m in (mode, "paper"):
        out = estimate_batch(t, gyro, accel, mag, EstimatorParams(mode=m, declination_rad=decl))
        score[m] = rms_errors(out.q_nb[rest:], q_true[rest:]).total_deg
    assert score[mode] < 0.6
    assert score["paper"] > 3 * score[mode]


def test_params_are_a_frozen_dataclass_with_defaults():
    p = FusionParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.tau_acc_s = 1.0  # type: ignore[misc]
    assert p.tau_acc_s == 3.0 and p.tau_mag_s == 9.0
