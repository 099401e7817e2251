"""The estimator end to end: online and batch agree; bias re-estimation; the alignment window."""

import numpy as np
import pytest

from estimator import integration
from estimator import quaternion as quat
from estimator.alignment import ideal_readings
from estimator.ar_model import GyroAxisModel
from estimator.attitude import AttitudeEstimator, EstimatorParams, GyroModel, estimate_batch

G = 9.80665
FIELD = np.array([0.2381, 0.0, -0.5289])


def scenario(n=3000, dt_us=5000, seed=0, bias=(0.004, -0.003, 0.002), noise=7e-4, jitter=True):
    rng = np.random.default_rng(seed)
    steps = np.full(n, dt_us)
    if jitter:
        steps = steps + rng.integers(-800, 800, n)
    t = 1_000_000 + np.cumsum(steps)
    omega = np.zeros((n, 3))
    omega[800:1800, 0] = np.deg2rad(-10.0)
    omega[1900:2400] = rng.normal(0, 0.5, 3)
    dt = np.r_[dt_us, np.diff(t)] * 1e-6
    q_true = integration.integrate(quat.from_euler(0.05, -0.02, 0.7), omega, dt)
    accel, mag = ideal_readings(q_true, FIELD, G)
    gyro = omega + np.asarray(bias) + rng.normal(0, noise, (n, 3))
    return t, gyro, accel, mag, q_true


@pytest.mark.parametrize("mode", ["fused", "paper", "paper-literal"])
def test_online_equals_batch(mode):
    t, gyro, accel, mag, _ = scenario()
    params = EstimatorParams(mode=mode)
    batch = estimate_batch(t, gyro, accel, mag, params)
    est = AttitudeEstimator(params)
    for k in range(t.size):
        out = est.update(int(t[k]), gyro[k], accel[k], mag[k])
        assert np.abs(out.q_nb - batch.q_nb[k]).max() < 1e-9
        assert np.abs(out.rate_rad_s - batch.rate_rad_s[k]).max() < 1e-9
        assert out.aligned == batch.aligned[k]
    assert est.summary.samples == batch.summary.samples


def test_noise_free_rotation_is_exact_after_rest():
    t, gyro, accel, mag, q_true = scenario(noise=0.0, bias=(0, 0, 0), jitter=False)
    out = estimate_batch(t, gyro, accel, mag, EstimatorParams(mode="paper"))
    assert quat.angle_between(out.q_nb[-1], q_true[-1]) < 1e-9


def test_bias_is_re_estimated_at_rest_even_with_a_calibration():
    t, gyro, accel, mag, _ = scenario(bias=(0.01, 0.02, -0.03))
    prior = GyroModel(*(GyroAxisModel(bias_rad_s=b) for b in (-0.05, 0.05, 0.0)))
    out = estimate_batch(t, gyro, accel, mag, model=prior)
    assert out.summary.bias_from_rest
    np.testing.assert_allclose(out.summary.bias_rad_s, [0.01, 0.02, -0.03], atol=2e-4)


def test_motion_during_the_window_ends_it_and_keeps_the_prior_bias():
    t, gyro, accel, mag, _ = scenario()
    gyro[5:] += 0.2  # the vehicle starts turning almost at once
    prior = GyroModel(*(GyroAxisModel(bias_rad_s=b) for b in (0.004, -0.003, 0.002)))
    out = estimate_batch(t, gyro, accel, mag, model=prior)
    assert out.summary.samples == 5 and out.summary.ended_by_motion and not out.summary.bias_from_rest
    np.testing.assert_allclose(out.summary.bias_rad_s, prior.bias_rad_s)


def test_window_outputs_are_causal_alignments():
    t, gyro, accel, mag, q_true = scenario(noise=0.0)
    out = estimate_batch(t, gyro, accel, mag)
    n_window = out.summary.samples
    # The turn starts at sample 800 (4 s, inside the 10 s window): motion ends the window there.
    assert n_window == 800 and out.summary.ended_by_motion
    assert not out.aligned[:n_window].any() and out.aligned[n_window:].all()
    # The attitude during the window is the alignment of the samples so far (here: the truth at rest).
    assert quat.angle_between(out.q_nb[:n_window], q_true[:n_window]).max() < 1e-9
    # Changing a later sample does not change an earlier output.
    gyro2 = gyro.copy()
    gyro2[2000:] += 1.0
    out2 = estimate_batch(t, gyro2, accel, mag)
    np.testing.assert_array_equal(out.q_nb[:2000], out2.q_nb[:2000])


def test_without_magnetometer_heading_starts_at_zero():
    t, gyro, accel, mag, q_true = scenario()
    for params, m in ((EstimatorParams(), None), (EstimatorParams(use_mag=False), mag)):
        out = estimate_batch(t, gyro, accel, m, params)
        assert not out.summary.alignment.has_heading
        assert out.summary.alignment.yaw_rad == 0.0


def test_declination_rotates_heading():
    t, gyro, accel, mag, _ = scenario(noise=0.0)
    a = estimate_batch(t, gyro, accel, mag)
    b = estimate_batch(t, gyro, accel, mag, EstimatorParams(declination_rad=0.2))
    assert abs(quat.wrap_angle(b.summary.alignment.yaw_rad - a.summary.alignment.yaw_rad) - 0.2) < 1e-12


def test_gap_integrates_at_most_max_dt():
    t = np.array([0, 5000, 10000, 2_010_000, 2_015_000]) + 10**6
    gyro = np.zeros((5, 3))
    gyro[3:, 2] = 1.0
    accel = np.tile([0, 0, -G], (5, 1))
    # A very agile rate model makes the filter pass the rate through, so only Δt matters here.
    params = EstimatorParams(mode="paper", align_window_s=0.0, min_rest_samples=1, rate_walk_rad_s_sqrt_s=1e4)
    out = estimate_batch(t, gyro, accel, None, params)
    yaw = quat.to_euler(out.q_nb[-1])[2]
    assert abs(yaw - (0.1 + 0.005)) < 1e-6  # 0.1 s for the gap sample, 5 ms for the last


def test_empty_and_window_only_runs():
    assert estimate_batch(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))).q_nb.shape == (0, 4)
    t, gyro, accel, mag, _ = scenario(n=100)
    out = estimate_batch(t, gyro, accel, mag)
    assert out.summary is None and not out.aligned.any()


def test_params_validation():
    with pytest.raises(ValueError):
        EstimatorParams(mode="fancy")
    with pytest.raises(ValueError):
        EstimatorParams(literal_tuning="windy")
