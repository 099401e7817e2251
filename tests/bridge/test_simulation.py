"""Tests of bridge.simulation: true motion of each scenario and the sensor error model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import simulation as sim
from bridge.units import GRAVITY_M_S2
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
