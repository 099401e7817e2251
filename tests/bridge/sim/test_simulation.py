"""Tests of bridge.sim.simulation: true motion of each scenario and the sensor error model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.logs.units import GRAVITY_M_S2
from bridge.sim import simulation as sim
from estimator import geomag, gnss, latency
from estimator import quaternion as quat

G = GRAVITY_M_S2
FIELD = np.array(sim.SITL_HOME_FIELD_NED_GAUSS)


def integrate(motion: sim.Motion) -> np.ndarray:
    """q_k = q_{k−1} ⊗ exp(ω_k Δt_k) from the first attitude, sample by sample."""
    dt_s = np.diff(motion.t_usec) * 1e-6
    steps = quat.exp(motion.omega_b_rad_s[1:] * dt_s[:, None])
    out = np.empty_like(motion.q_nb)
    out[0] = q = motion.q_nb[0]
    for k, step in enumerate(steps, start=1):
        out[k] = q = quat.multiply(q, step)
    return out


def only(**gyro: object) -> sim.ImuErrorModel:
    """The ideal model with some gyro parameters changed."""
    ideal = sim.ImuErrorModel.ideal()
    return dataclasses.replace(ideal, gyro=dataclasses.replace(ideal.gyro, **gyro))


def acf(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


# ----------------------------------------------------------------------------- field, time
def test_sitl_home_field_matches_the_published_elements() -> None:
    np.testing.assert_allclose(FIELD, [0.2322, 0.0527, -0.5289], atol=1e-4)
    assert np.linalg.norm(FIELD) == pytest.approx(0.58)
    assert np.degrees(np.arctan2(FIELD[1], FIELD[0])) == pytest.approx(12.797)


def test_timestamps_are_exact_multiples_without_drift() -> None:
    m = sim.stationary(duration_s=10.0, rate_hz=300.0, start_usec=123)
    assert m.t_usec.dtype == np.int64 and len(m) == 3000
    assert set(np.diff(m.t_usec).tolist()) == {3333, 3334}
    k = np.arange(len(m))
    np.testing.assert_array_equal(m.t_usec, 123 + np.round(k * 1e6 / 300.0).astype(np.int64))


@pytest.mark.parametrize("kwargs", [{"duration_s": -1.0}, {"duration_s": 0.0},
                                    {"rate_hz": 0.0}, {"duration_s": float("nan")}])
def test_bad_durations_and_rates_are_rejected(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        sim.stationary(**kwargs)


# ----------------------------------------------------------------------------- stationary
@settings(max_examples=50, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_stationary_senses_gravity_and_field_in_body(roll: float, pitch: float, yaw: float) -> None:
    m = sim.stationary(duration_s=0.02, rate_hz=100.0, attitude_rpy_rad=(roll, pitch, yaw))
    c_nb = quat.to_dcm(quat.from_euler(roll, pitch, yaw))
    for k in range(len(m)):
        np.testing.assert_allclose(m.accel_b_m_s2[k], -G * c_nb[2, :], atol=1e-12)
        np.testing.assert_allclose(m.mag_b_gauss[k], c_nb.T @ FIELD, atol=1e-12)
    assert np.all(m.omega_b_rad_s == 0.0)
    assert quat.angle_between(m.q_nb[0], quat.from_euler(roll, pitch, yaw)) < 1e-7


def test_stationary_level_reads_minus_g_on_z() -> None:
    m = sim.stationary(duration_s=1.0)
    np.testing.assert_allclose(m.accel_b_m_s2, np.tile([0.0, 0.0, -G], (len(m), 1)), atol=0)
    np.testing.assert_allclose(m.mag_b_gauss[0], FIELD, atol=1e-15)


# ----------------------------------------------------------------------------- turntable
@pytest.mark.parametrize("rate_deg_s", [-10.0, -7.0, 7.0])
def test_turntable_rotates_exactly_100_degrees_about_x(rate_deg_s: float) -> None:
    m = sim.turntable(rate_deg_s)
    dt_s = np.diff(m.t_usec) * 1e-6
    total_deg = np.degrees(np.sum(m.omega_b_rad_s[1:, 0] * dt_s))
    assert total_deg == pytest.approx(100.0 * np.sign(rate_deg_s), abs=1e-9)
    assert np.degrees(quat.angle_between(m.q_nb[0], m.q_nb[-1])) == pytest.approx(100.0, abs=1e-9)
    assert np.all(m.omega_b_rad_s[:, 1:] == 0.0)
    # Durations: 10 s rest, |100/rate| + 0.2 s rotating, 5 s rest.
    assert len(m) == np.ceil((10.0 + 100.0 / abs(rate_deg_s) + 0.2 + 5.0) * 200.0 - 1e-6)
    tau_s = (m.t_usec - m.t_usec[0]) * 1e-6 + 1.0 / 200.0  # the end of each sample's interval
    end_s = 10.0 + 100.0 / abs(rate_deg_s) + 0.2  # the rotation stops
    before, after = tau_s <= 10.0 + 1e-9, tau_s - 1.0 / 200.0 >= end_s - 1e-9
    assert np.all(m.omega_b_rad_s[before | after] == 0.0)
    assert np.all(m.omega_b_rad_s[~(before | after), 0] != 0.0)  # the rotation fills the rest
    assert np.sum(before) == 2000 and np.sum(after) >= 5 * 200
    steady = (tau_s > 10.25) & (tau_s < 10.0 + 100.0 / abs(rate_deg_s) - 0.05)
    np.testing.assert_allclose(np.degrees(m.omega_b_rad_s[steady, 0]), rate_deg_s, rtol=1e-9)
    # Smooth: the raised-cosine ramp spreads each rate step over 0.2 s (40 samples).
    assert np.max(np.abs(np.diff(m.omega_b_rad_s[:, 0]))) < np.radians(abs(rate_deg_s)) / 20.0


def test_turntable_about_y_with_an_explicit_angle_and_ideal_steps() -> None:
    m = sim.turntable(5.0, angle_deg=45.0, rest_before_s=1.0, rest_after_s=1.0, axis="y",
                      ramp_s=0.0, rate_hz=100.0)
    np.testing.assert_allclose(np.degrees(m.omega_b_rad_s[:, 1]).max(), 5.0, rtol=1e-9)
    assert np.all(m.omega_b_rad_s[:, [0, 2]] == 0.0)
    _, pitch, _ = quat.to_euler(m.q_nb[-1])
    assert np.degrees(pitch) == pytest.approx(45.0, abs=1e-9)


@pytest.mark.parametrize("kwargs", [{"rate_deg_s": 0.0}, {"rate_deg_s": 7.0, "angle_deg": -100.0},
                                    {"axis": "w"}, {"ramp_s": 20.0}])
def test_turntable_rejects_bad_parameters(kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        sim.turntable(**kwargs)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- flight
@pytest.fixture(scope="module")
def flight() -> sim.Motion:
    return sim.flight(duration_s=60.0, rate_hz=200.0, seed=3)


def test_flight_rates_integrate_exactly_back_to_the_attitude(flight: sim.Motion) -> None:
    q = integrate(flight)
    assert np.max(np.abs(q - flight.q_nb)) < 1e-9
    assert np.min(np.sum(flight.q_nb[1:] * flight.q_nb[:-1], axis=1)) > 0.0  # sign-continuous
    np.testing.assert_allclose(np.linalg.norm(flight.q_nb, axis=1), 1.0, atol=1e-15)


def test_flight_stays_within_its_documented_bounds(flight: sim.Motion) -> None:
    for name in ("q_nb", "omega_b_rad_s", "accel_b_m_s2", "mag_b_gauss", "vel_n_m_s", "pos_n_m"):
        assert np.all(np.isfinite(getattr(flight, name))), name
    down_b = quat.rotate(flight.q_nb, [0.0, 0.0, 1.0])
    tilt_deg = np.degrees(np.arccos(np.clip(down_b[:, 2], -1.0, 1.0)))
    assert 24.9 < tilt_deg.max() <= 25.0 + 1e-9
    roll, pitch, yaw = quat.to_euler(flight.q_nb)
    assert np.degrees(np.abs(roll)).max() <= 25.0 + 1e-9
    assert np.degrees(np.abs(pitch)).max() <= 25.0 + 1e-9
    assert np.degrees(np.ptp(np.unwrap(yaw))) > 90.0  # yaw turns
    assert np.degrees(np.abs(flight.omega_b_rad_s)).max() < 200.0  # realistic rates
    assert np.abs(flight.vel_n_m_s).max() < 20.0  # bounded velocity
    np.testing.assert_allclose(np.linalg.norm(flight.mag_b_gauss, axis=1), 0.58, rtol=1e-12)


def test_flight_hovers_level_at_start_and_end(flight: sim.Motion) -> None:
    tau_s = (flight.t_usec - flight.t_usec[0]) * 1e-6
    for hover in (tau_s < 10.0, tau_s > 55.0):
        np.testing.assert_allclose(flight.accel_b_m_s2[hover],
                                   np.tile([0.0, 0.0, -G], (hover.sum(), 1)), atol=1e-12)
        np.testing.assert_allclose(flight.omega_b_rad_s[hover], 0.0, atol=1e-12)
        np.testing.assert_allclose(flight.vel_n_m_s[hover], 0.0, atol=1e-12)
        roll, pitch, _ = quat.to_euler(flight.q_nb[hover])
        np.testing.assert_allclose(np.stack([roll, pitch]), 0.0, atol=1e-12)


def test_flight_specific_force_is_consistent_with_attitude_and_velocity(flight: sim.Motion) -> None:
    # Thrust along body −z only: the accelerometer's x and y read zero.
    np.testing.assert_allclose(flight.accel_b_m_s2[:, :2], 0.0, atol=1e-9)
    # a_n = C_nb f_b + g_n equals the derivative of the velocity.
    a_n = quat.rotate(flight.q_nb, flight.accel_b_m_s2) + [0.0, 0.0, G]
    dt_s = 1.0 / 200.0
    dv = (flight.vel_n_m_s[2:] - flight.vel_n_m_s[:-2]) / (2.0 * dt_s)
    np.testing.assert_allclose(dv, a_n[1:-1], atol=2e-3)
    # Position integrates velocity.
    dp = np.diff(flight.pos_n_m, axis=0) / dt_s
    np.testing.assert_allclose(dp, 0.5 * (flight.vel_n_m_s[1:] + flight.vel_n_m_s[:-1]), atol=1e-9)


def test_flight_circle_holds_a_sustained_centripetal_acceleration(flight: sim.Motion) -> None:
    # Default circle: 20 s centred in [10, 55] s, i.e. [22.5, 42.5] s, blends of 4 s.
    tau_s = (flight.t_usec - flight.t_usec[0]) * 1e-6
    inside = (tau_s > 27.0) & (tau_s < 38.0)
    a_n = quat.rotate(flight.q_nb[inside], flight.accel_b_m_s2[inside]) + [0.0, 0.0, G]
    np.testing.assert_allclose(np.hypot(a_n[:, 0], a_n[:, 1]), 2.5, rtol=1e-6)
    np.testing.assert_allclose(np.hypot(*flight.vel_n_m_s[inside, :2].T), 5.0, rtol=1e-9)
    np.testing.assert_allclose(flight.accel_b_m_s2[inside, 2], -np.hypot(G, 2.5), rtol=1e-6)
    # Coordinated: the nose points along the velocity, turning at a/v = 0.5 rad/s.
    _, _, yaw = quat.to_euler(flight.q_nb[inside])
    course = np.arctan2(flight.vel_n_m_s[inside, 1], flight.vel_n_m_s[inside, 0])
    np.testing.assert_allclose(quat.wrap_angle(yaw - course), 0.0, atol=1e-9)
    yaw_rate = quat.rotate(flight.q_nb[inside], flight.omega_b_rad_s[inside])[:, 2]
    np.testing.assert_allclose(yaw_rate, 0.5, rtol=1e-3)


def test_flight_is_reproducible_from_its_seed() -> None:
    a = sim.flight(duration_s=30.0, rate_hz=50.0, seed=1, circle_s=0.0)
    b = sim.flight(duration_s=30.0, rate_hz=50.0, seed=1, circle_s=0.0)
    c = sim.flight(duration_s=30.0, rate_hz=50.0, seed=2, circle_s=0.0)
    np.testing.assert_array_equal(a.q_nb, b.q_nb)
    assert np.max(np.abs(a.q_nb - c.q_nb)) > 0.01


def test_flight_rejects_a_circle_that_does_not_fit_or_tilts_too_much() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        sim.flight(duration_s=20.0)
    with pytest.raises(ValueError, match="tilts"):
        sim.flight(duration_s=60.0, circle_accel_m_s2=9.0, max_tilt_deg=25.0)


# ----------------------------------------------------------------------------- sensor model
@pytest.fixture(scope="module")
def short_flight() -> sim.Motion:
    return sim.flight(duration_s=20.0, rate_hz=100.0, seed=5, hover_s=2.0, hover_end_s=2.0,
                      circle_s=0.0)


def test_ideal_sensors_measure_the_truth(short_flight: sim.Motion) -> None:
    meas = sim.measure(short_flight, sim.ImuErrorModel.ideal(), seed=0)
    np.testing.assert_array_equal(meas.gyro_rad_s, short_flight.omega_b_rad_s)
    np.testing.assert_array_equal(meas.accel_m_s2, short_flight.accel_b_m_s2)
    np.testing.assert_array_equal(meas.mag_gauss, short_flight.mag_b_gauss)
    np.testing.assert_array_equal(meas.t_usec, short_flight.t_usec)


def test_bias_only_shifts_the_mean_by_the_bias(short_flight: sim.Motion) -> None:
    bias = (0.01, -0.02, 0.005)
    meas = sim.measure(short_flight, only(bias_rad_s=bias), seed=0)
    np.testing.assert_allclose(meas.gyro_rad_s - short_flight.omega_b_rad_s, [bias] * len(meas),
                               atol=1e-15)
    ideal = sim.ImuErrorModel.ideal()
    model = dataclasses.replace(ideal, accel=dataclasses.replace(ideal.accel, bias_m_s2=bias))
    meas = sim.measure(short_flight, model, seed=0)
    np.testing.assert_allclose((meas.accel_m_s2 - short_flight.accel_b_m_s2).mean(axis=0), bias,
                               atol=1e-14)


def test_the_bias_walk_grows_as_the_square_root_of_time() -> None:
    """A random walk of σ rad/s/√s: the change of the gyro's error over a lag L has the variance
    σ²·L, whatever L (independent steps), per axis; the default model's bias stays put."""
    motion = sim.stationary(duration_s=400.0, rate_hz=50.0)
    sigma = 1e-3
    err = sim.measure(motion, only(bias_walk_rad_s_sqrt_s=sigma), seed=4).gyro_rad_s - motion.omega_b_rad_s
    for lag_s in (1.0, 10.0):
        lag = int(lag_s * 50)
        step = err[lag:] - err[:-lag]
        assert np.mean(step**2) == pytest.approx(sigma**2 * lag_s, rel=0.15)
    still = sim.measure(motion, only(bias_rad_s=(0.01, 0.0, 0.0)), seed=4).gyro_rad_s
    assert np.all(np.ptp(still - motion.omega_b_rad_s, axis=0) == 0.0)


def test_the_warm_up_drift_is_an_exponential_approach() -> None:
    """A board warming after power-on: the gyro's error is Δ·(1 − exp(−t/τ)) per axis from the
    first sample, its rate Δ/τ at the start; a warm-up time of 0 is refused."""
    motion = sim.stationary(duration_s=200.0, rate_hz=50.0)
    delta, tau = (0.004, -0.002, 0.0), 60.0
    err = sim.measure(motion, only(warmup_rad_s=delta, warmup_time_s=tau), seed=2).gyro_rad_s - motion.omega_b_rad_s
    t = (motion.t_usec - motion.t_usec[0]) * 1e-6
    np.testing.assert_allclose(err, np.outer(1.0 - np.exp(-t / tau), delta), atol=1e-12)
    np.testing.assert_allclose((err[1] - err[0]) / (t[1] - t[0]), np.array(delta) / tau, rtol=1e-3)
    with pytest.raises(ValueError, match="warm-up time"):
        sim.GyroErrorParams(warmup_time_s=0.0)


def test_scale_error_multiplies_the_rate(short_flight: sim.Motion) -> None:
    meas = sim.measure(short_flight, only(scale_error=(0.01, 0.0, -0.02)), seed=0)
    np.testing.assert_allclose(meas.gyro_rad_s, short_flight.omega_b_rad_s * [1.01, 1.0, 0.98],
                               atol=1e-15)


def test_ar_drift_has_the_ar2_autocorrelation() -> None:
    phi1, phi2 = 0.1850, 0.0798
    n = 400_000
    d = sim.ar_drift((phi1, phi2), 1e-3, n, np.random.default_rng(11), n_axes=1)[:, 0]
    rho1 = phi1 / (1.0 - phi2)
    rho2 = phi1 * rho1 + phi2
    rho = [1.0, rho1, rho2] + [0.0] * 30
    for k in range(3, len(rho)):
        rho[k] = phi1 * rho[k - 1] + phi2 * rho[k - 2]
    for lag, expected in ((1, rho1), (2, rho2)):
        # Bartlett's standard error of the sample ACF at this lag.
        se = np.sqrt((1.0 + 2.0 * sum(r * r for r in rho[1:lag])) / n)
        assert abs(acf(d, lag) - expected) < 3.0 * se, lag
    gamma0 = sim.ar_stationary_cov((phi1, phi2), 1e-3)[0, 0]
    assert gamma0 == pytest.approx(1e-6 * (1 - phi2) / ((1 + phi2) * ((1 - phi2) ** 2 - phi1**2)))
    assert np.var(d) == pytest.approx(gamma0, rel=0.02)


def test_ar_drift_starts_stationary() -> None:
    # Many independent short series: the first sample already has the stationary variance.
    ar = (0.9, -0.2)
    d = sim.ar_drift(ar, 1.0, 2, np.random.default_rng(3), n_axes=20_000)
    gamma0 = sim.ar_stationary_cov(ar, 1.0)[0, 0]
    se = gamma0 * np.sqrt(2.0 / d.shape[1])
    assert abs(np.var(d[0]) - gamma0) < 3.0 * se


def test_non_stationary_ar_is_rejected() -> None:
    with pytest.raises(ValueError, match="stationary"):
        sim.ar_drift((1.05,), 1.0, 10, np.random.default_rng(0))


def test_measured_ar_drift_is_the_realized_term() -> None:
    m = sim.stationary(duration_s=20.0, rate_hz=200.0)
    meas = sim.measure(m, only(ar=(0.1850, 0.0798), ar_noise_std_rad_s=1e-3), seed=4)
    np.testing.assert_array_equal(meas.gyro_rad_s, meas.gyro_ar_drift_rad_s)
    assert 0.1 < acf(meas.gyro_rad_s[:, 0], 1) < 0.3


@pytest.mark.parametrize("rate_hz", [100.0, 400.0])
def test_white_noise_std_follows_density_times_sqrt_half_rate(rate_hz: float) -> None:
    density = np.radians(0.01)
    m = sim.stationary(duration_s=100.0, rate_hz=rate_hz)
    meas = sim.measure(m, only(white_noise_density_rad_s_sqrt_hz=density), seed=2)
    expected = density * np.sqrt(rate_hz / 2.0)
    assert sim.white_noise_std(density, rate_hz) == expected
    n = len(meas) * 3
    assert abs(np.std(meas.gyro_rad_s) - expected) < 3.0 * expected / np.sqrt(2.0 * n)
    np.testing.assert_array_equal(meas.gyro_rad_s, meas.gyro_white_rad_s)


def test_quantization_step_is_visible() -> None:
    m = sim.stationary(duration_s=5.0)
    # The sensor's own steps, before the autopilot's low-pass smooths them.
    model = dataclasses.replace(sim.ImuErrorModel.mpu9250(), lowpass_hz=0.0)
    meas = sim.measure(m, model, seed=0)
    for values, lsb in ((meas.gyro_rad_s, model.gyro.lsb_rad_s),
                        (meas.accel_m_s2, model.accel.lsb_m_s2),
                        (meas.mag_gauss, model.mag.lsb_gauss)):
        counts = values / lsb
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
        steps = np.diff(np.unique(values[:, 0]))
        assert steps.min() == pytest.approx(lsb)


def test_saturation_clamps_at_full_scale() -> None:
    model = dataclasses.replace(sim.ImuErrorModel.mpu9250(), lowpass_hz=0.0)
    spin = sim.turntable(3000.0, angle_deg=3000.0, rest_before_s=0.1, rest_after_s=0.1,
                         ramp_s=0.1, rate_hz=1000.0)
    meas = sim.measure(spin, model, seed=0)
    assert meas.gyro_rad_s[:, 0].max() == pytest.approx(model.gyro.full_scale_rad_s)
    assert np.sum(meas.gyro_rad_s[:, 0] >= model.gyro.full_scale_rad_s) > 500
    hard = dataclasses.replace(spin, accel_b_m_s2=np.tile([0.0, 0.0, -20.0 * G], (len(spin), 1)))
    meas = sim.measure(hard, model, seed=0)
    np.testing.assert_allclose(meas.accel_m_s2[:, 2], -model.accel.full_scale_m_s2)


def test_mpu9250_defaults_are_the_documented_numbers() -> None:
    model = sim.ImuErrorModel.mpu9250()
    np.testing.assert_allclose(np.degrees(model.gyro.bias_rad_s), [0.29, -0.31, 0.22])
    assert model.gyro.ar == (0.1850, 0.0798)
    assert np.degrees(model.gyro.full_scale_rad_s) == pytest.approx(2000.0)
    assert np.degrees(model.gyro.lsb_rad_s) == pytest.approx(2000.0 / 32768.0)
    assert model.accel.full_scale_m_s2 == pytest.approx(16.0 * G)
    assert model.mag.lsb_gauss == pytest.approx(0.0015)
    # The drift's std is comparable to the white noise at 200 Hz.
    drift_std = np.sqrt(sim.ar_stationary_cov(model.gyro.ar, model.gyro.ar_noise_std_rad_s)[0, 0])
    white_std = sim.white_noise_std(model.gyro.white_noise_density_rad_s_sqrt_hz, 200.0)
    assert 0.5 < drift_std / white_std < 2.0
    assert sim.GyroErrorParams() == model.gyro


def test_measurements_are_reproducible_and_depend_on_the_seed() -> None:
    m = sim.stationary(duration_s=2.0)
    model = sim.ImuErrorModel.mpu9250()
    a, b, c = (sim.measure(m, model, seed=s) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.gyro_rad_s, b.gyro_rad_s)
    np.testing.assert_array_equal(a.mag_gauss, b.mag_gauss)
    assert np.any(a.gyro_rad_s != c.gyro_rad_s)
    # The mean of a stationary gyro estimates the bias (the paper's constant term).
    long = sim.measure(sim.stationary(duration_s=60.0), model, seed=1)
    np.testing.assert_allclose(long.gyro_rad_s.mean(axis=0), model.gyro.bias_rad_s, atol=1e-4)


def test_autopilot_lowpass_keeps_dc_and_removes_high_frequencies() -> None:
    m = sim.stationary(duration_s=20.0, rate_hz=200.0)
    raw = sim.measure(m, dataclasses.replace(sim.ImuErrorModel.mpu9250(), lowpass_hz=0.0), seed=3)
    filtered = sim.measure(m, sim.ImuErrorModel.mpu9250(), seed=3)
    np.testing.assert_allclose(filtered.gyro_rad_s.mean(axis=0), raw.gyro_rad_s.mean(axis=0), atol=2e-5)
    assert np.all(filtered.gyro_rad_s.std(axis=0) < 0.7 * raw.gyro_rad_s.std(axis=0))


# ----------------------------------------------------------------------------- place, field
def test_earth_field_at_home_is_the_wmm_with_a_declination_far_from_zero() -> None:
    f = sim.earth_field_at()
    assert (f.model, f.extrapolated, f.decimal_year) == ("WMM2025", False, 2026.0)
    assert f.declination_deg == pytest.approx(12.67, abs=0.05)  # NOAA's calculator: 12.67° E
    assert f.inclination_deg == pytest.approx(-66.05, abs=0.05)
    direct = geomag.earth_field(*sim.SITL_HOME.as_tuple(), geomag.decimal_year_from_unix(sim.SIM_DATE_UNIX_S))
    np.testing.assert_array_equal(f.ned_gauss, direct.ned_gauss)
    # Within 0.13° and 0.3 % of the constant the scenarios default to (ArduPilot SITL's own field there).
    assert np.degrees(np.arccos(f.ned_gauss @ FIELD / np.linalg.norm(f.ned_gauss) / np.linalg.norm(FIELD))) < 0.4
    # Elsewhere, elsewhen: another field.
    other = sim.earth_field_at(sim.Place(47.4, 8.5, 400.0), sim.SIM_DATE_UNIX_S)
    assert other.declination_deg == pytest.approx(3.6, abs=0.5) and other.inclination_deg > 60.0


def test_a_scenario_senses_the_field_it_is_given() -> None:
    f = sim.earth_field_at(sim.Place(60.0, -150.0, 0.0))
    m = sim.stationary(1.0, 50.0, (0.1, -0.2, 1.0), field_ned_gauss=f.ned_gauss)
    np.testing.assert_allclose(quat.rotate(m.q_nb, m.mag_b_gauss), np.broadcast_to(f.ned_gauss, (50, 3)),
                               atol=1e-15)


@pytest.mark.parametrize("bad", [{"lat_deg": 91.0}, {"lon_deg": -181.0}, {"alt_m": float("nan")},
                                 {"alt_m": -2000.0}])
def test_place_rejects_impossible_coordinates(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        sim.Place(**bad)


# ----------------------------------------------------------------------------- GNSS receiver
DEFAULT_GNSS = sim.GnssReceiverParams()


@pytest.fixture(scope="module")
def flight_gnss(flight: sim.Motion) -> sim.GnssMeasurements:
    return sim.measure_gnss(flight, DEFAULT_GNSS, seed=3)


@pytest.fixture(scope="module")
def long_rest() -> sim.Motion:
    """4000 s at rest, IMU at 10 Hz: 20 000 fixes."""
    return sim.stationary(4000.0, 10.0)


def test_gnss_defaults_are_the_documented_numbers() -> None:
    p = DEFAULT_GNSS
    assert (p.rate_hz, p.delay_s, p.delay_jitter_s) == (5.0, 0.2, 0.02)
    assert (p.horiz_markov_std_m, p.vert_markov_std_m, p.markov_time_constant_s) == (0.6, 1.2, 100.0)
    assert (p.horiz_white_std_m, p.vert_white_std_m, p.horiz_vel_std_m_s, p.vert_vel_std_m_s) == (0.1, 0.2, 0.07, 0.1)
    assert p.fix_type == 3 and p.satellites == 16 and (p.hdop, p.vdop) == (0.8, 1.3)
    assert p.h_acc_m() == pytest.approx(np.hypot(0.6, 0.1)) and p.v_acc_m() == pytest.approx(np.hypot(1.2, 0.2))
    assert p.vel_acc_m_s() == 0.07
    ideal = sim.GnssReceiverParams.ideal()
    assert (ideal.h_acc_m(), ideal.v_acc_m(), ideal.vel_acc_m_s()) == (1e-3, 1e-3, 1e-3)  # never "unknown"


def test_gnss_fixes_come_at_the_rate_and_arrive_late_by_the_delay(flight: sim.Motion,
                                                                  flight_gnss: sim.GnssMeasurements) -> None:
    g, f = flight_gnss, flight_gnss.fixes
    t_imu = flight.t_usec
    assert set(np.diff(f.t_usec).tolist()) == {200_000} and np.all(f.t_usec % 1000 == 0)  # whole ms
    span_s = (t_imu[-1] - t_imu[0]) * 1e-6
    assert abs(len(g) - 5.0 * span_s) <= 3.0  # the first comes within a period, the last arrives by the end
    assert t_imu[0] < f.t_usec[0] <= t_imu[0] + 201_000
    assert t_imu[-1] - 200_000 - 220_000 <= g.arrival_usec[-1] <= t_imu[-1]
    lag_s = (g.arrival_usec - f.t_usec) * 1e-6
    assert lag_s.min() >= 0.18 - 1e-6 and lag_s.max() <= 0.22 + 1e-6
    # Uniform jitter ±20 ms: std 11.5 ms; the mean of ~300 lags is within 4 ms of 0.2 s (6σ), the spread fills it.
    assert abs(lag_s.mean() - 0.2) < 0.004 and lag_s.max() - lag_s.min() > 0.03
    assert np.all(np.diff(g.arrival_usec) > 0)
    # In the stream: after the latest IMU sample at or before the arrival.
    np.testing.assert_array_equal(f.t_arrival_usec, t_imu[g.after_sample])
    assert np.all(f.t_arrival_usec <= g.arrival_usec)
    assert np.all(g.arrival_usec < t_imu[np.minimum(g.after_sample + 1, len(t_imu) - 1)])
    np.testing.assert_array_equal(f.utc_usec, sim.SIM_DATE_UNIX_S * 1_000_000 + f.t_usec)
    assert np.all(f.usable()) and np.all(f.fix_type == 3) and np.all(f.receiver == 0)


@pytest.mark.parametrize("rate_hz", [1.0, 3.0, 10.0])
def test_gnss_rate_and_delay_are_parameters(short_flight: sim.Motion, rate_hz: float) -> None:
    p = sim.GnssReceiverParams(rate_hz=rate_hz, delay_s=0.1, delay_jitter_s=0.0)
    g = sim.measure_gnss(short_flight, p, seed=1)
    span_s = (short_flight.t_usec[-1] - short_flight.t_usec[0]) * 1e-6
    assert abs(len(g) - rate_hz * span_s) <= 1.0 + 0.1 * rate_hz
    assert np.all(np.abs(np.diff(g.fixes.t_usec) - 1e6 / rate_hz) <= 1000)  # whole ms, no drift
    np.testing.assert_array_equal(g.arrival_usec - g.fixes.t_usec, 100_000)


def test_gnss_track_round_trips_to_the_truth_within_the_error_model(flight: sim.Motion,
                                                                   flight_gnss: sim.GnssMeasurements) -> None:
    g, f = flight_gnss, flight_gnss.fixes
    home = sim.SITL_HOME.as_tuple()
    reported_ned = gnss.to_local_ned(f.lat_deg, f.lon_deg, f.alt_m, home)
    # The reported point is exactly truth + the realized errors.
    np.testing.assert_allclose(reported_ned, g.true_pos_n_m + g.pos_markov_n_m + g.pos_white_n_m, atol=1e-6)
    np.testing.assert_allclose(f.vel_ned_m_s, g.true_vel_n_m_s + g.vel_error_n_m_s, atol=1e-12)
    # The truth is the flight's own track where a fix falls on an IMU sample (whole ms on a 5 ms grid).
    on_grid = np.isin(f.t_usec, flight.t_usec)
    assert on_grid.sum() >= len(g) // 6
    k = np.searchsorted(flight.t_usec, f.t_usec[on_grid])
    np.testing.assert_allclose(g.true_pos_n_m[on_grid], flight.pos_n_m[k], atol=1e-9)
    np.testing.assert_allclose(g.true_vel_n_m_s[on_grid], flight.vel_n_m_s[k], atol=1e-9)
    # The errors stay within the model: 6σ (σ per axis 0.61 m horizontal, 1.22 m vertical, 0.07 m/s).
    err = reported_ned - g.true_pos_n_m
    assert np.max(np.abs(err[:, :2])) < 6 * DEFAULT_GNSS.h_acc_m()
    assert np.max(np.abs(err[:, 2])) < 6 * DEFAULT_GNSS.v_acc_m()
    assert np.max(np.abs(g.vel_error_n_m_s[:, :2])) < 6 * 0.07
    assert f.alt_m[0] == pytest.approx(sim.SITL_HOME_ALT_M + 10.0, abs=6 * DEFAULT_GNSS.v_acc_m())  # 10 m hover
    np.testing.assert_array_equal(f.h_acc_m, DEFAULT_GNSS.h_acc_m())


def test_ideal_gnss_reports_the_true_track(flight: sim.Motion) -> None:
    g = sim.measure_gnss(flight, sim.GnssReceiverParams.ideal(), seed=3, home=sim.Place(47.4, 8.5, 400.0))
    f = g.fixes
    np.testing.assert_allclose(gnss.to_local_ned(f.lat_deg, f.lon_deg, f.alt_m, (47.4, 8.5, 400.0)),
                               g.true_pos_n_m, atol=1e-6)
    np.testing.assert_array_equal(f.vel_ned_m_s, g.true_vel_n_m_s)
    np.testing.assert_array_equal(g.arrival_usec - f.t_usec, 200_000)
    # Between IMU samples the truth is interpolated: within a few mm of the nearest sample's track
    # (|v| < 8 m/s, at most 2.5 ms away).
    k = np.clip(np.searchsorted(flight.t_usec, f.t_usec), 0, len(flight) - 1)
    assert np.max(np.abs(g.true_pos_n_m - flight.pos_n_m[k])) < 0.04


def test_gnss_at_rest_without_a_track_is_at_home() -> None:
    m = sim.stationary(10.0, 50.0)
    bare = dataclasses.replace(m, pos_n_m=None, vel_n_m_s=None)
    g = sim.measure_gnss(bare, sim.GnssReceiverParams.ideal(), seed=0)
    assert len(g) >= 45
    np.testing.assert_allclose(g.fixes.lat_deg, sim.SITL_HOME_LAT_DEG, atol=1e-12)
    np.testing.assert_allclose(g.fixes.lon_deg, sim.SITL_HOME_LON_DEG, atol=1e-12)
    np.testing.assert_allclose(g.fixes.alt_m, sim.SITL_HOME_ALT_M, atol=1e-6)
    np.testing.assert_array_equal(g.fixes.vel_ned_m_s, 0.0)


def test_gnss_noise_statistics_match_the_params(long_rest: sim.Motion) -> None:
    """20 000 fixes with τ = 2 s (so ~1000 independent stretches): stds within 12 % (≈5σ of their
    estimates), white noise and velocity within 4 % (≈5σ), correlations within 5σ."""
    p = sim.GnssReceiverParams(markov_time_constant_s=2.0)
    g = sim.measure_gnss(long_rest, p, seed=11)
    assert len(g) > 19_900
    markov, white, vel = g.pos_markov_n_m, g.pos_white_n_m, g.vel_error_n_m_s
    np.testing.assert_allclose(markov.std(axis=0), [0.6, 0.6, 1.2], rtol=0.12)
    np.testing.assert_allclose(white.std(axis=0), [0.1, 0.1, 0.2], rtol=0.04)
    np.testing.assert_allclose(vel.std(axis=0), [0.07, 0.07, 0.1], rtol=0.04)
    for j in range(3):
        assert acf(markov[:, j], 1) == pytest.approx(np.exp(-0.2 / 2.0), abs=0.02)  # σ of the estimate ≈ 0.003
        assert abs(acf(white[:, j], 1)) < 0.04 and abs(acf(vel[:, j], 1)) < 0.04  # σ ≈ 0.007
    # The reported accuracies describe the total error.
    err = gnss.to_local_ned(g.fixes.lat_deg, g.fixes.lon_deg, g.fixes.alt_m, sim.SITL_HOME.as_tuple())
    np.testing.assert_allclose(err.std(axis=0), [p.h_acc_m(), p.h_acc_m(), p.v_acc_m()], rtol=0.12)
    # Independent axes.
    assert abs(np.corrcoef(markov[:, 0], markov[:, 1])[0, 1]) < 0.15


def test_gnss_default_time_constant_shows_in_the_increments(long_rest: sim.Motion) -> None:
    """τ = 100 s cannot be estimated from its std on 4000 s, but the increments of a Gauss–Markov
    process have variance 2σ²(1 − φ) whatever the mean: 20 000 nearly independent ones, within 6 %."""
    g = sim.measure_gnss(long_rest, DEFAULT_GNSS, seed=12)
    phi = np.exp(-0.2 / 100.0)
    inc = np.diff(g.pos_markov_n_m, axis=0)
    np.testing.assert_allclose(inc.var(axis=0), 2.0 * np.array([0.6, 0.6, 1.2]) ** 2 * (1.0 - phi), rtol=0.06)


def test_gnss_is_reproducible_prefix_stable_and_independent_of_the_imu_noise(short_flight: sim.Motion) -> None:
    a = sim.measure_gnss(short_flight, DEFAULT_GNSS, seed=4)
    b = sim.measure_gnss(short_flight, DEFAULT_GNSS, seed=4)
    c = sim.measure_gnss(short_flight, DEFAULT_GNSS, seed=5)
    for name in ("arrival_usec", "pos_markov_n_m", "pos_white_n_m", "vel_error_n_m_s"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.fixes.lat_deg, b.fixes.lat_deg)
    assert not np.array_equal(a.pos_white_n_m[:5], c.pos_white_n_m[:5])
    # A shorter run of the same seed has the same first fixes.
    head = dataclasses.replace(short_flight, **{name: getattr(short_flight, name)[:1000]
                                                for name in ("t_usec", "q_nb", "omega_b_rad_s", "accel_b_m_s2",
                                                             "mag_b_gauss", "vel_n_m_s", "pos_n_m")})
    h = sim.measure_gnss(head, DEFAULT_GNSS, seed=4)
    assert 0 < len(h) < len(a)
    np.testing.assert_array_equal(h.fixes.lat_deg, a.fixes.lat_deg[:len(h)])
    np.testing.assert_array_equal(h.arrival_usec, a.arrival_usec[:len(h)])
    # Not the IMU's noise with the same seed (measure's streams are children of the plain seed).
    imu = sim.measure(short_flight, sim.ImuErrorModel.mpu9250(), seed=4)
    n = len(a)  # ~90: a correlation of independent series has σ ≈ 0.1
    for x in (imu.gyro_white_rad_s, imu.accel_white_m_s2, imu.mag_noise_gauss):
        for j in range(3):
            assert abs(np.corrcoef(x[:n, j], a.pos_white_n_m[:, j])[0, 1]) < 0.5


@pytest.mark.parametrize("bad", [
    {"rate_hz": 0.0}, {"rate_hz": float("nan")}, {"delay_s": -0.1},
    {"delay_s": 0.01, "delay_jitter_s": 0.02},  # would arrive before it was measured
    {"rate_hz": 20.0, "delay_jitter_s": 0.03},  # would overtake the next fix
    {"horiz_white_std_m": -1.0}, {"markov_time_constant_s": 0.0}, {"fix_type": 2},
])
def test_gnss_params_are_validated(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        sim.GnssReceiverParams(**bad)


def test_gauss_markov_is_stationary_from_the_start() -> None:
    rng = np.random.default_rng(0)
    x = sim.gauss_markov(2.0, 10.0, 1.0, 50, rng, n_axes=4000)
    np.testing.assert_allclose(x[0].std(), 2.0, rtol=0.06)  # 4000 draws: σ of the estimate 1.1 %
    np.testing.assert_allclose(x[-1].std(), 2.0, rtol=0.06)
    assert np.mean(x[0] * x[1]) / 4.0 == pytest.approx(np.exp(-0.1), abs=0.05)


@pytest.mark.parametrize("means", [True, False], ids=["rates, interval means", "specific force, instants"])
@pytest.mark.parametrize("rate_hz", [50.0, 200.0, 400.0])
def test_autopilot_lowpass_delays_by_the_filters_own_delay_at_any_output_rate(rate_hz: float, means: bool) -> None:
    """A ramp, given as the value at each sample's instant (the motion's specific force) or as its
    mean over the interval before it (the motion's rates), comes out as the filtered value at the
    sample's instant — a point sample, as ArduPilot reports it: late by the 20 Hz filter's delay
    (11.3 ms) on the value at t_k, as from an autopilot that filters at its sensor rate and
    reports at ``rate_hz``; not 4.6 ms (the same filter run at a 50 Hz output rate), nor, for the
    means, the delay plus half an interval (the mean taken for the value at the interval's end)."""
    t = np.arange(1, 3 * int(rate_hz) + 1) / rate_hz
    given = t - 0.5 / rate_hz if means else t  # the interval means of a ramp t, or its values
    out = sim.autopilot_lowpass(np.column_stack([0.5 * given, -0.2 * given, np.zeros_like(t)]), 20.0, rate_hz,
                                interval_means=means)
    assert out.shape == (t.size, 3)
    late = (t > 1.0) & (t < t[-1])  # the last: the input beyond its last value is held
    delay = (0.5 * t[late] - out[late, 0]) / 0.5
    np.testing.assert_allclose(delay, latency.butterworth_delay_s(20.0), rtol=0.04)
    np.testing.assert_allclose(np.mean(delay), latency.butterworth_delay_s(20.0), rtol=0.005)
    np.testing.assert_allclose(out[late, 1] / out[late, 0], -0.4)
