"""The diagnostics bench/sigma_coverage.py reads the σ's coverage with: they are measurements
too, and a wrong one would excuse a wrong σ (or condemn a right one)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.conftest import REPO

sys.path.insert(0, str(REPO / "bench"))
import sigma_coverage  # noqa: E402


def test_the_time_offset_is_found_beside_a_constant_error() -> None:
    """Errors made of a 2 ms lead on the truth's rates, a constant and white noise: the
    regression gives back the 2 ms, and what is left is the constant and the noise."""
    rng = np.random.default_rng(4)
    t = np.arange(20000) * 0.005
    rate = np.column_stack([np.sin(0.7 * t), np.cos(1.3 * t), 0.5 * np.sin(0.2 * t + 1.0)])
    noise = rng.normal(0.0, 1e-4, rate.shape)
    err = 0.002 * rate + np.array([1e-3, -2e-3, 0.0]) + noise
    tau, rest = sigma_coverage.time_offset(err, rate)
    np.testing.assert_allclose(tau, 0.002, atol=2e-5)
    np.testing.assert_allclose(rest - rest.mean(axis=0), noise - noise.mean(axis=0), atol=2e-5)


def test_independent_errors_count_the_values_not_the_samples() -> None:
    """White noise: every sample is one. An AR(1) series with ρ = 0.95 has an integrated
    autocorrelation time (1 + ρ)/(1 − ρ) = 39 samples, so 20 000 samples are about 510 values."""
    rng = np.random.default_rng(7)
    white = rng.standard_normal(20000)
    assert sigma_coverage.independent_errors(white) > 0.8 * white.size
    ar = np.zeros(20000)
    drive = rng.standard_normal(ar.size)
    for k in range(1, ar.size):
        ar[k] = 0.95 * ar[k - 1] + drive[k]
    assert sigma_coverage.independent_errors(ar) == pytest.approx(20000 / 39, rel=0.35)


def test_a_constant_error_is_one_draw() -> None:
    """A flight's constant error (the tilt its accelerometer bias makes) is one value however many
    samples carry it: 1.5σ of offset under 0.3σ of white noise holds a few values, not the
    thousands the noise alone would."""
    noise = 0.3 * np.random.default_rng(5).standard_normal(2000)
    assert sigma_coverage.independent_errors(noise) > 1500
    assert sigma_coverage.independent_errors(1.5 + noise) < 5


@pytest.mark.parametrize(("successes", "n"), [(95, 100), (30, 30), (0, 12), (7, 9)])
def test_the_coverage_interval_is_wilsons(successes: int, n: int) -> None:
    """The interval on a share of independent values is the Wilson score interval, as scipy
    computes it; 30 of 30 within 2σ still allows a true 89 %."""
    from scipy.stats import binomtest

    expected = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = sigma_coverage.wilson_interval(successes / n, n)
    assert lo == pytest.approx(expected.low, abs=1e-3)
    assert hi == pytest.approx(expected.high, abs=1e-3)
    if successes == n == 30:
        assert lo < 0.9


def test_flights_pool_into_one_ensemble() -> None:
    """Pooling takes every sample of every flight and adds their independent values: a flight of
    1000 samples all inside 2σ and one of 3000 with half inside give 5/8 (not the mean of the
    two shares, 3/4); the RMS of error/σ is that of all samples together."""
    inside = np.full((1000, 3), 0.5)
    half = np.where(np.arange(3000)[:, None] % 2 == 0, 0.5, 3.0) * np.ones((1, 3))
    flights_ = []
    for err in (inside, half):
        sig = np.ones_like(err)
        flights_.append({name: sigma_coverage.shares(err, sig, err, [40.0, 20.0, 10.0])
                         for name in ("causal", "smoothed")})
    pool = sigma_coverage.pooled(flights_)["causal"]
    np.testing.assert_allclose(pool["inside"], 2500 / 4000)
    np.testing.assert_allclose(pool["independent"], [80.0, 40.0, 20.0])
    np.testing.assert_allclose(pool["z_rms"], np.sqrt((0.25 * 2500 + 9.0 * 1500) / 4000))
    assert pool["samples"] == 4000
    assert pool["interval"][0][0] < 2500 / 4000 < pool["interval"][0][1]


@pytest.mark.parametrize("drawn", ["accel bias", "compass offset"])
def test_each_simulated_flight_draws_its_accelerometer_bias_and_compass_offset_from_the_prior(drawn) -> None:
    """The same seed gives the same draw; over many seeds the draws scatter as the aided filter's
    prior says (1σ per axis: the accelerometer bias's; the compass offset's fraction of the
    simulated home's field), centred on zero, and the two are independent."""
    from bridge.sim import simulation
    from estimator.aided import AidedParams

    p = AidedParams()
    draw, sigma = {"accel bias": (sigma_coverage.drawn_accel_bias, p.accel_bias_sigma_m_s2),
                   "compass offset": (sigma_coverage.drawn_mag_offset, p.mag_offset_sigma * float(
                       np.linalg.norm(simulation.earth_field_at().ned_gauss)))}[drawn]
    assert draw(3) == draw(3)
    draws = np.array([draw(seed) for seed in range(2000)])
    np.testing.assert_allclose(draws.std(axis=0), sigma, rtol=0.06)
    np.testing.assert_allclose(draws.mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(2000))
    other = np.array([sigma_coverage.drawn_mag_offset(seed) if drawn == "accel bias" else
                      sigma_coverage.drawn_accel_bias(seed) for seed in range(2000)])
    assert abs(np.corrcoef(draws[:, 0], other[:, 0])[0, 1]) < 0.1


def test_each_simulated_flight_draws_its_gyro_warm_up_rate_from_the_prior() -> None:
    """The warm-up's rate at power-on (total drift over its time constant) scatters per axis as the
    aided filter's prior on the bias's rate says, centred on zero; the same seed, the same draw."""
    from estimator.aided import DEG_S_PER_MIN, AidedParams

    assert sigma_coverage.drawn_gyro_warmup(5) == sigma_coverage.drawn_gyro_warmup(5)
    draws = [sigma_coverage.drawn_gyro_warmup(seed) for seed in range(2000)]
    rates = np.array([drift for drift, _ in draws]) / np.array([[tau] for _, tau in draws])
    sigma = AidedParams().gyro_bias_rate_sigma_deg_s_min * DEG_S_PER_MIN
    np.testing.assert_allclose(rates.std(axis=0), sigma, rtol=0.06)
    np.testing.assert_allclose(rates.mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(2000))
    # not the accelerometer's draw scaled: the two are independent
    accel = np.array([sigma_coverage.drawn_accel_bias(seed) for seed in range(2000)])
    assert abs(np.corrcoef(accel[:, 0], rates[:, 0])[0, 1]) < 0.1


def test_a_simulated_flight_warms_its_gyro_and_offsets_its_compass_as_asked(tmp_path) -> None:
    """``flights.sim_flight_log``'s warm-up and compass offset reach the logged IMU: against the same
    flight without them, every RAW_IMU gyro reading differs by Δ·(1 − exp(−t/T)) within its two
    milliradian/s roundings, every field reading by the offset's change from the simulated
    AK8963's within its roundings (the sensor's 1.5 mG and RAW_IMU's 1 mG), 0.1 mG on the mean."""
    import flights
    from pymavlink import mavutil

    from bridge.sim import simulation

    drift, tau, offset = (0.05, -0.1, 0.2), 10.0, (0.004, -0.006, 0.002)
    plain = flights.sim_flight_log(tmp_path, 1, 1.5, duration_s=60.0)
    changed = flights.sim_flight_log(tmp_path, 1, 1.5, duration_s=60.0, gyro_warmup=(drift, tau),
                                     mag_offset_gauss=offset)

    def imu(path):
        log, rows = mavutil.mavlink_connection(str(path)), []
        while (msg := log.recv_match(type="RAW_IMU")) is not None:
            rows.append((msg.time_usec, msg.xgyro, msg.ygyro, msg.zgyro, msg.xmag, msg.ymag, msg.zmag))
        return np.array(rows, dtype=float)

    a, b = imu(plain), imu(changed)
    assert a.shape == b.shape and a.shape[0] > 10000
    np.testing.assert_array_equal(a[:, 0], b[:, 0])
    t = (a[:, 0] - a[0, 0]) * 1e-6
    expected = np.array(drift) * -np.expm1(-t[:, None] / tau)
    np.testing.assert_allclose((b[:, 1:4] - a[:, 1:4]) * 1e-3, expected, atol=2.5e-3)
    field = b[:, 4:] - a[:, 4:]  # mG, in place of the simulated AK8963's own offset
    moved = (np.array(offset) - simulation.MagErrorParams().offset_gauss) * 1e3
    np.testing.assert_allclose(field, np.broadcast_to(moved, field.shape), atol=2.5)
    np.testing.assert_allclose(field.mean(axis=0), moved, atol=0.1)


def test_the_declination_error_is_drawn_from_the_models_own():
    sigma = simulation_home_declination_sigma()
    draws = np.array([sigma_coverage.drawn_declination_error(seed) for seed in range(2000)])
    assert 0.3 < sigma < 0.4
    assert draws.std() == pytest.approx(sigma, rel=0.06) and abs(draws.mean()) < 4 * sigma / np.sqrt(2000)
    assert draws[0] == sigma_coverage.drawn_declination_error(0)  # the same flight every run


def simulation_home_declination_sigma() -> float:
    from bridge.sim import simulation

    return simulation.earth_field_at().declination_sigma_deg


def test_a_simulated_flight_off_the_models_declination_logs_none_and_reads_its_field_turned(tmp_path) -> None:
    """A field whose declination is δ east of the model's: the replay takes the model's (the log has
    no declination, as an autopilot that learns its own logs none), so the compass reads the heading
    δ low until the filter learns the difference from the receiver's accelerations. On this minute's
    flight it learns a quarter of δ causally (0.39° of 1.5°); the smoothed heading sits a sixth of
    δ low (−0.26°), where the same flight in the model's field, its declination given, is within a
    few hundredths of a degree."""
    import flights

    def replayed(delta: float) -> tuple[float, float | None]:
        log = flights.sim_flight_log(tmp_path, 2, 0.5, duration_s=60.0, declination_error_deg=delta)
        assert ("_decl" in log.name) == bool(delta)
        res = flights.replay_run(log, "aided")
        yaw_errors = sigma_coverage.coverage(log, True)["smoothed"]["errors"][0][:, 2]
        return float(np.degrees(np.median(yaw_errors))), res.summary["gnss"]["declination_correction_deg"]

    (plain, none), (off, learned) = replayed(0.0), replayed(1.5)
    assert abs(plain) < 0.1 and none is None
    assert -0.45 < off < -0.1 and 0.25 < learned < 0.6  # measured −0.26 and 0.39
