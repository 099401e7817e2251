"""Aided mode (estimator.aided, estimator.aided_batch): the compiled engine against the numpy
reference, the physics it must get right on simulated flights, and bad receiver data."""

from __future__ import annotations

import dataclasses
import math
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.sim import simulation as simu
from estimator import aided, aided_batch, alignment, latency, uncertainty
from estimator import quaternion as quat
from estimator.attitude import AttitudeEstimator, EstimatorParams
from estimator.gnss import GnssFixes

RATE_HZ = 100.0


@dataclasses.dataclass(frozen=True)
class Flight:
    motion: simu.Motion
    meas: simu.ImuMeasurements
    fixes: GnssFixes
    declination_rad: float


@cache
def flight(duration_s: float = 90.0, seed: int = 3, circle_s: float = 25.0,
           warmup_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0), warmup_time_s: float = 300.0,
           field_turn_deg: float = 0.0) -> Flight:
    """A simulated multicopter flight with a sustained turn, its IMU (its gyro warming by
    ``warmup_deg_s`` over ``warmup_time_s``) and its receiver, in the WMM field at home (its
    declination ``field_turn_deg`` east of the model's; ``Flight.declination_rad`` the true one)."""
    field = simu.earth_field_at()
    field_n = quat.rotate(quat.exp(np.array([0.0, 0.0, math.radians(field_turn_deg)])), field.ned_gauss)
    motion = simu.flight(duration_s=duration_s, rate_hz=RATE_HZ, seed=seed, circle_s=circle_s,
                         field_ned_gauss=field_n)
    model = simu.ImuErrorModel.mpu9250()
    model = dataclasses.replace(model, gyro=dataclasses.replace(
        model.gyro, warmup_rad_s=tuple(np.radians(warmup_deg_s)), warmup_time_s=warmup_time_s))
    meas = simu.measure(motion, model, seed=seed)
    fixes = simu.measure_gnss(motion, simu.GnssReceiverParams(), seed=seed).fixes
    return Flight(motion, meas, fixes, math.radians(field.declination_deg + field_turn_deg))


def imu_delay_s(f: Flight) -> float:
    """How late the flight's state is against its stamps, as a replay would tell the estimator: the
    simulated autopilot's low-pass less half the interval of its point samples."""
    return latency.butterworth_delay_s(f.meas.lowpass_hz) - 0.5 / RATE_HZ


def params(f: Flight, **kw) -> EstimatorParams:
    return EstimatorParams(mode=kw.pop("mode", "aided"), declination_rad=kw.pop("declination_rad", f.declination_rad),
                           **kw)


def run(f: Flight, p: EstimatorParams, fixes: GnssFixes | None = None, engine: str = "compiled",
        imu_delay_s: float = 0.0):
    est = AttitudeEstimator(p, engine=engine)
    est.set_imu_delay(imu_delay_s)
    m = f.meas
    res = est.update_batch(m.t_usec, m.gyro_rad_s, m.accel_m_s2, m.mag_gauss, f.fixes if fixes is None else fixes)
    return est, res


def inclination_heading_rms_deg(f: Flight, q: np.ndarray, after_s: float = 15.0) -> tuple[float, float]:
    keep = f.meas.t_usec >= f.meas.t_usec[0] + after_s * 1e6
    e = quat.multiply(q[keep], quat.conjugate(f.motion.q_nb[keep]))
    w, z = e[:, 0], e[:, 3]
    heading = 2.0 * np.arctan2(np.abs(z), np.abs(w))
    inclination = 2.0 * np.arccos(np.clip(np.hypot(w, z), 0.0, 1.0))
    return (float(np.degrees(np.sqrt(np.mean(inclination**2)))), float(np.degrees(np.sqrt(np.mean(heading**2)))))


# --------------------------------------------------------------------------- two engines, one filter
def messy_receiver(f: Flight) -> GnssFixes:
    """The flight's fixes with every kind of trouble: an outage, a copy, a lost fix, a 50 m jump."""
    fx = f.fixes
    t = (fx.t_arrival_usec - fx.t_arrival_usec[0]) * 1e-6
    fx = fx.take(np.r_[np.arange(60), 59, np.arange(60, len(fx))])  # fix 59 sent twice
    later = fx.t_arrival_usec.copy()
    later[60] += 1_000
    fix_type, lat = fx.fix_type.copy(), fx.lat_deg.copy()
    fix_type[71] = 1
    lat[81] += 50.0 / 111_000.0
    fx = dataclasses.replace(fx, t_arrival_usec=later, fix_type=fix_type, lat_deg=lat)
    t = np.r_[t[:60], t[59], t[60:]]
    return fx.take(~((t > 20.0) & (t < 26.0)))


CLIPPED = {"accel_bias_clip_m_s2": 0.02, "gyro_bias_clip_deg_s": 0.02,  # below the flight's biases
           "gyro_bias_rate_clip_deg_s_min": 1e-3}  # and below the bias rate its noise makes it learn


STARTED = {"imu_noise_scale_start": 0.05, "gyro_bias_walk_scale_start": 0.1}  # an earlier flight's learned noise


def stale_compass(f: Flight) -> Flight:
    """The flight's field held over 10 samples (a 10 Hz compass in its 100 Hz stream), frozen for
    0.6 s (longer than ``MAG_HOLD_MAX_S``) and missing (zeros) for 0.3 s after that."""
    f = held_field(f, 10)
    mag = f.meas.mag_gauss.copy()
    t = (f.meas.t_usec - f.meas.t_usec[0]) * 1e-6
    mag[(t >= 20.0) & (t < 20.6)] = mag[np.searchsorted(t, 20.0)]
    mag[(t >= 20.6) & (t < 20.9)] = 0.0
    return dataclasses.replace(f, meas=dataclasses.replace(f.meas, mag_gauss=mag))


@pytest.mark.parametrize(("tuning", "compass", "model_declination_s"), [
    ({}, None, None), ({"gnss_lag_sigma_s": 0.0}, None, None), (CLIPPED, None, None), (STARTED, None, None),
    ({"mag_lag_sigma_s": 0.0}, None, None), ({}, stale_compass, None), ({}, None, 0.0), ({}, None, 12.0)],
    ids=["lags learned", "receiver lag held", "clipped", "noise started lower", "compass lag held",
         "compass held, frozen, missing", "model's declination in the alignment", "model's declination after it"])
def test_compiled_engine_matches_the_reference(tuning: dict, compass, model_declination_s: float | None) -> None:
    """The compiled engine against the numpy reference, through every branch a receiver can take
    them down: aided, gated, repeated, no fix, the outage (unaided) and the restart; with the
    receiver's lag and the compass's learned (and the estimate's sensitivities to them carried),
    each held, and learned with the biases held at bounds they reach (which the sensitivities no
    longer move); the state told its IMU delay; and a compass whose field the stream holds over
    samples, freezes past the longest hold counted and drops; the declination the model's (its
    error learned), from a fix in the alignment or (the first fix ``model_declination_s`` in) after it."""
    f = flight(40.0, seed=1, circle_s=10.0)
    if compass is not None:
        f = compass(f)
    model = {} if model_declination_s is None else {"declination_rad": 0.0, "declination_known": False}
    p = params(f, aided=aided.AidedParams(**tuning), **model)
    fixes = messy_receiver(f)
    if model_declination_s is not None:
        fixes = fixes.take(fixes.t_arrival_usec >= f.meas.t_usec[0] + model_declination_s * 1e6)
    delay_s = imu_delay_s(f)
    est_c, res_c = run(f, p, fixes, imu_delay_s=delay_s)
    est_r, res_r = run(f, p, fixes, engine="reference", imu_delay_s=delay_s)
    c = est_c.gnss_counts
    assert (c.gnss_restarts, c.fixes_repeated, c.fixes_no_fix) == (2, 1, 1) and c.fixes_rejected >= 1
    assert est_r.gnss_counts == c
    np.testing.assert_allclose(res_c.q_nb, res_r.q_nb, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res_c.bias_per_sample_rad_s, res_r.bias_per_sample_rad_s, rtol=0, atol=1e-11)
    np.testing.assert_allclose(res_c.vel_n_m_s, res_r.vel_n_m_s, rtol=0, atol=1e-7)
    np.testing.assert_allclose(res_c.accel_bias_m_s2, res_r.accel_bias_m_s2, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(res_c.status, res_r.status)
    fused = np.isnan(res_r.attitude_cov[:, 0])
    np.testing.assert_array_equal(np.isnan(res_c.attitude_cov[:, 0]), fused)
    assert fused.any() and not fused.all()
    np.testing.assert_allclose(res_c.attitude_cov[~fused], res_r.attitude_cov[~fused], rtol=1e-9, atol=1e-15)
    ev_c, ev_r = res_c.gnss_events, res_r.gnss_events
    np.testing.assert_array_equal(ev_c.verdict, ev_r.verdict)
    np.testing.assert_allclose(ev_c.pos_innovation_m, ev_r.pos_innovation_m, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ev_c.vel_innovation_m_s, ev_r.vel_innovation_m_s, rtol=0, atol=1e-7)
    np.testing.assert_allclose(ev_c.vel_innovation_var, ev_r.vel_innovation_var, rtol=1e-9, atol=0)
    assert est_c.gnss_counts == est_r.gnss_counts
    assert est_c.gnss_counts.fixes_used > 100
    learned_c, learned_r = (dataclasses.astuple(e.gnss_learned_noise) for e in (est_c, est_r))
    assert learned_c == pytest.approx(learned_r, rel=1e-9, nan_ok=True)
    assert est_c.declination_correction_rad == pytest.approx(est_r.declination_correction_rad, rel=0, abs=1e-10)
    engine_c, engine_r = est_c._phase2._aided, est_r._phase2._aided
    assert engine_c.declination_sigma == engine_r.declination_sigma
    assert (engine_c.declination_sigma > 0.0) == (model_declination_s is not None)
    assert engine_c.P[aided.DECL, aided.DECL] == pytest.approx(engine_r.P[aided.DECL, aided.DECL], rel=1e-9, abs=0)
    assert (est_c.declination_correction_rad != 0.0) == (model_declination_s is not None)


def test_the_noise_learning_starts_where_it_is_told_within_its_bounds() -> None:
    """θ = (ln λ, ln μ) starts at the start values given, each held within its bounds."""
    p = aided.AidedParams(imu_noise_scale_start=0.2, gyro_bias_walk_scale_start=0.05)
    np.testing.assert_allclose(aided.start_log_scales(p), np.log([0.2, 0.05]))
    np.testing.assert_array_equal(aided.start_log_scales(aided.AidedParams()), [0.0, 0.0])  # the cautious ceiling
    out = aided.AidedParams(imu_noise_scale_start=1e-9, gyro_bias_walk_scale_start=3.0)
    np.testing.assert_allclose(aided.start_log_scales(out), [np.log(out.imu_noise_scale_min), 0.0])


def test_a_flight_started_from_an_earlier_flights_learned_noise_is_surer_and_still_honest() -> None:
    """The noise one flight learned (its summary's `learned` line, a calibration's [aided]) starts
    another flight of the same vehicle: over the second flight's first 45 s its tilt σ is at least
    10 % tighter than from the cautious ceiling (measured on seeds 4–7: 0.71–0.78 of it), and every
    error still lies within 2σ there."""
    from calib.model import NoiseStart

    first = flight(90.0, seed=3)
    learned = run(first, params(first))[0].gnss_learned_noise
    p0 = aided.AidedParams()
    started = NoiseStart(learned.imu_noise_scale, learned.gyro_bias_walk_rad_s_sqrt_s).aided_params(p0)
    second = flight(90.0, seed=5)
    t = (second.meas.t_usec - second.meas.t_usec[0]) * 1e-6
    sigma, inside = [], []
    for p in (p0, started):
        res = run(second, params(second, aided=p))[1]
        keep = np.isfinite(res.attitude_cov[:, 0]) & (t > 15.0) & (t < 45.0)
        s = uncertainty.euler_sigma(res.q_nb[keep], res.attitude_cov[keep])
        e = uncertainty.euler_errors(res.q_nb[keep], second.motion.q_nb[keep])
        sigma.append(np.median(s, axis=0))
        inside.append(np.mean(np.abs(e) <= 2.0 * s, axis=0))
    assert np.all(sigma[1][:2] < 0.9 * sigma[0][:2]) and sigma[1][2] < sigma[0][2]
    np.testing.assert_array_equal(inside[1], 1.0)


def test_a_warming_gyro_drifts_at_a_rate_the_filter_learns() -> None:
    """A gyro whose bias moves by Δ·(1 − exp(−t/τ)) as its board warms (0.4, −0.3, 0.3 °/s over
    τ = 5 min): after a 150 s flight the filter's bias rate is the drift's rate then, within 40 %
    on every axis (measured on seeds 3–6: 0.81–1.36 of it; seed 4 here, 0.87–1.07), and its
    heading (which only the gyro carries between compass updates) is better than with the rate
    held at zero (no prior, no walk), which follows the drift a step behind with the bias's
    random walk alone (0.70–0.78 of it on those seeds)."""
    delta, tau = (0.4, -0.3, 0.3), 300.0
    f = flight(150.0, seed=4, warmup_deg_s=delta, warmup_time_s=tau)
    est, res = run(f, params(f))
    t_end = (f.meas.t_usec[-1] - f.meas.t_usec[0]) * 1e-6
    np.testing.assert_allclose(est._phase2._aided.bias_rate_rad_s2, np.radians(delta) / tau * math.exp(-t_end / tau),
                               rtol=0.4)
    held = aided.AidedParams(gyro_bias_rate_sigma_deg_s_min=0.0, gyro_bias_rate_walk_rad_s2_sqrt_s=0.0)
    est_held, res_held = run(f, params(f, aided=held))
    assert not est_held._phase2._aided.bias_rate_rad_s2.any()
    heading, heading_held = (inclination_heading_rms_deg(f, r.q_nb, 30.0)[1] for r in (res, res_held))
    assert heading < 0.9 * heading_held


def test_the_engines_agree_while_they_learn_the_noise() -> None:
    """With the noise learning at work: a second receiver ten times noisier than the first, which
    reports no accuracy and whose fixes are stamped 60 ms before the first's; a fix with an
    infinite vertical velocity; an outage. The engines agree, each receiver learns its own R̂
    (the first's stays at the floor), and an outage teaches the noise nothing (the first fix
    after it has no interval)."""
    f = flight(60.0, seed=2, circle_s=12.0)
    first = f.fixes
    vel = first.vel_ned_m_s.copy()
    vel[80, 2] = np.inf
    first = dataclasses.replace(first, vel_ned_m_s=vel)
    noisy = simu.measure_gnss(f.motion, simu.GnssReceiverParams(horiz_vel_std_m_s=1.0, vert_vel_std_m_s=1.0),
                              seed=8).fixes
    n = len(noisy)
    noisy = dataclasses.replace(noisy, t_usec=noisy.t_usec - 60_000, t_arrival_usec=noisy.t_arrival_usec + 1_000,
                                speed_acc_m_s=np.full(n, np.nan), receiver=np.ones(n, np.int64))
    both = GnssFixes.concatenate([first, noisy])
    both = both.take(np.argsort(both.t_arrival_usec, kind="stable"))
    t = (both.t_arrival_usec - both.t_arrival_usec[0]) * 1e-6
    both = both.take(~((t > 30.0) & (t < 36.0)))
    p = params(f)
    est_c, res_c = run(f, p, both)
    est_r, res_r = run(f, p, both, engine="reference")
    assert est_c.gnss_counts == est_r.gnss_counts and est_c.gnss_counts.gnss_restarts == 2
    np.testing.assert_allclose(res_c.q_nb, res_r.q_nb, rtol=0, atol=1e-9)
    known = ~np.isnan(res_r.attitude_cov[:, 0])
    np.testing.assert_allclose(res_c.attitude_cov[known], res_r.attitude_cov[known], rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(res_c.gnss_events.vel_innovation_var, res_r.gnss_events.vel_innovation_var,
                               rtol=1e-9, atol=0)
    assert dataclasses.astuple(est_c.gnss_learned_noise) == pytest.approx(dataclasses.astuple(est_r.gnss_learned_noise),
                                                                          rel=1e-9, nan_ok=True)
    learned = est_r._phase2._aided.vel_noise_var  # the reference's per-receiver R̂
    floor = aided.AidedParams().gnss_vel_sigma_floor_m_s
    assert math.sqrt(learned[0, 0]) == pytest.approx(floor) and 0.7 < math.sqrt(learned[1, 0]) < 1.3


def test_the_engines_agree_through_resets_while_they_learn_the_noise() -> None:
    """A receiver whose position jumps by 50 m for good (a position reset after it has been
    rejected for 5 s) and a compass whose field turns by 40° about the body's vertical (its
    heading rejected, then taken afresh): the engines agree on the attitude, on what the filter
    learned and on what it did."""
    f = flight()
    m = f.meas
    t = (m.t_usec - m.t_usec[0]) * 1e-6
    turn = quat.from_euler(0.0, 0.0, math.radians(40.0))
    mag = np.where((t > 50.0)[:, None], quat.rotate(turn, m.mag_gauss), m.mag_gauss)
    jumped = (f.fixes.t_usec - m.t_usec[0]) * 1e-6 > 30.0
    fixes = dataclasses.replace(f.fixes, lat_deg=f.fixes.lat_deg + np.where(jumped, 50.0 / 111_000.0, 0.0))
    out = {}
    for engine in ("compiled", "reference"):
        est = AttitudeEstimator(params(f), engine=engine)
        out[engine] = est, est.update_batch(m.t_usec, m.gyro_rad_s, m.accel_m_s2, mag, fixes)
    (est_c, res_c), (est_r, res_r) = out["compiled"], out["reference"]
    assert est_c.gnss_counts == est_r.gnss_counts
    assert est_c.gnss_counts.position_resets == 1 and est_c.gnss_counts.mag_rejected > 0
    np.testing.assert_allclose(res_c.q_nb, res_r.q_nb, rtol=0, atol=1e-9)
    assert dataclasses.astuple(est_c.gnss_learned_noise) == pytest.approx(dataclasses.astuple(est_r.gnss_learned_noise),
                                                                          rel=1e-9, nan_ok=True)


@settings(max_examples=8, deadline=None)
@given(st.lists(st.integers(1, 900), min_size=1, max_size=12))
def test_any_split_gives_the_same_bits(cuts: list[int]) -> None:
    """Chunks (with the fixes that arrived by each chunk's end) and single samples give what the
    whole run gives, bit for bit."""
    f = flight(40.0, seed=1, circle_s=10.0)
    p = params(f)
    _, whole = run(f, p)
    m, fixes = f.meas, f.fixes
    est = AttitudeEstimator(p)
    bounds = np.unique(np.clip(np.cumsum(cuts), 0, len(m)))
    bounds = np.concatenate([[0], bounds, [len(m)]])
    q = []
    taken = 0
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if a == b:
            continue
        n = int(np.searchsorted(fixes.t_arrival_usec, m.t_usec[b - 1], side="right"))
        part = fixes.take(slice(taken, n))
        taken = n
        if b - a == 1:
            q.append(est.update(int(m.t_usec[a]), m.gyro_rad_s[a], m.accel_m_s2[a], m.mag_gauss[a], part).q_nb[None])
        else:
            q.append(est.update_batch(m.t_usec[a:b], m.gyro_rad_s[a:b], m.accel_m_s2[a:b], m.mag_gauss[a:b],
                                      part).q_nb)
    np.testing.assert_array_equal(np.concatenate(q), whole.q_nb)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans(), st.floats(1e-3, 0.2))
def test_structured_covariance_prediction_is_phi_p_phi_t(seed: int, is_aided: bool, T: float) -> None:
    """The compiled Φ·(Φ·P)ᵀ on the sparse blocks equals the dense Φ·P·Φᵀ of the reference."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(aided.N_STATES, aided.N_STATES))
    P = a @ a.T
    q = quat.normalize(rng.normal(size=4))
    dv = rng.normal(size=3)
    R = quat.to_dcm(q)
    F = aided.transition(R, dv, T, is_aided)
    M = P.copy()
    aided_batch.phi_left(M, R, dv, T, is_aided)
    W = np.ascontiguousarray(M.T)
    aided_batch.phi_left(W, R, dv, T, is_aided)
    np.testing.assert_allclose(W, F @ P @ F.T, rtol=1e-12, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-math.pi, math.pi),
       st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))
def test_a_start_at_rest_knows_its_tilt_error_is_the_accelerometer_bias(roll, pitch, yaw, bias) -> None:
    """At rest the tilt comes from the specific force, so an accelerometer bias b tilts it by
    δθ_xy = A·b (R_true = (I + [δθ]×)·R_est): the tilt an accelerometer-only alignment finds
    from −R_bn·g_n + b, against the truth, is A·b to first order (the rest within 2|A·b|²), A the rows the start's
    covariance is built with; and P starts as Cov([δθ; δb]) of δθ_xy = A·δb plus the rest's own
    tilt noise: positive definite over attitude and bias, the cross-covariance A·Σ_b."""
    p = aided.AidedParams()
    g = 9.80665
    q_true = quat.from_euler(roll, pitch, yaw)
    f_b = quat.rotate(quat.conjugate(q_true), [0.0, 0.0, -g]) + np.array(bias)
    r_est, p_est = alignment.roll_pitch_from_accel(f_b)
    q_est = quat.from_euler(float(r_est), float(p_est), yaw)
    dtheta = quat.log(quat.multiply(q_true, quat.conjugate(q_est)))
    R = quat.to_dcm(q_est)
    A = np.vstack([R[1], -R[0]]) / g
    first_order = A @ bias  # what is left is of second order in the tilt error
    np.testing.assert_allclose(dtheta[:2], first_order, rtol=0, atol=2.0 * first_order @ first_order + 1e-12)
    ref = aided.AidedFilter(p)
    ref.start(aided.Start(q_est, np.zeros(3), True, True, None, 0.0, True, at_rest=True), 0)
    sb = p.accel_bias_sigma_m_s2**2
    np.testing.assert_allclose(ref.P[0:2, aided.BA], A * sb, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ref.P[0:2, 0:2], A @ A.T * sb + np.eye(2) * (p.tilt_sigma_rest_deg * aided.DEG) ** 2,
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(ref.P, ref.P.T)
    tilt_and_bias = np.r_[0:3, 12:15]
    assert np.linalg.eigvalsh(ref.P[np.ix_(tilt_and_bias, tilt_and_bias)]).min() > 0.0


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_start_takes_the_accelerometer_tilt_only_at_rest(engine: str) -> None:
    """The flight hovers still for its first 10 s: its first fix comes then, and the aided filter
    starts with the tilt σ of the accelerometer's bias over g and its own 0.1°. With the fixes
    from 25 s on, it starts in the manoeuvres, where the specific force is no measure of the tilt:
    the 2° of any other start."""
    f = flight()
    p = aided.AidedParams()
    at_rest = math.hypot(math.degrees(p.accel_bias_sigma_m_s2 / 9.80665), p.tilt_sigma_rest_deg)
    late = f.fixes.t_usec >= f.meas.t_usec[0] + 25_000_000
    for fixes, start_deg in ((f.fixes, at_rest), (f.fixes.take(late), p.tilt_sigma_init_deg)):
        _, res = run(f, params(f), fixes, engine=engine)
        first = int(np.argmax(np.isfinite(res.attitude_cov[:, 0])))
        sigma = np.degrees(uncertainty.euler_sigma(res.q_nb[first], res.attitude_cov[first]))[0]
        assert sigma[:2] == pytest.approx([start_deg, start_deg], rel=0.02)


@pytest.mark.parametrize("declination_known", [True, False])
def test_covariance_stays_symmetric_and_positive(declination_known: bool) -> None:
    """Positive definite; with a given declination its error is exactly 0 (no variance, no correlation)."""
    f = flight()
    est, _ = run(f, params(f, declination_known=declination_known))
    P = est._phase2._aided.P
    np.testing.assert_array_equal(P, P.T)
    if declination_known:
        assert not P[aided.DECL].any()
        P = np.delete(np.delete(P, aided.DECL, 0), aided.DECL, 1)
    assert np.linalg.eigvalsh(P).min() > 0.0


# --------------------------------------------------------------------------- physics
def test_velocity_accel_bias_and_innovations_are_reported() -> None:
    """The aided outputs beside the attitude: velocity tracks the truth, innovations stay near
    the receiver's noise, every fix the filter took has a verdict."""
    f = flight()
    est, res = run(f, params(f))
    ok = np.isfinite(res.vel_n_m_s[:, 0])
    assert ok[-1] and not ok[0]  # NaN until aiding starts
    err = res.vel_n_m_s[ok] - f.motion.vel_n_m_s[ok]
    assert np.sqrt(np.mean(err[:, :2] ** 2)) < 0.1
    ev = res.gnss_events
    c = est.gnss_counts
    assert len(ev) == c.fixes_used + c.fixes_rejected + c.fixes_no_fix + c.fixes_stale
    used = ev.verdict == aided.FixVerdict.USED
    assert used.sum() == c.fixes_used - 1 and (ev.verdict == aided.FixVerdict.RESTART).sum() == 1
    assert np.sqrt(np.nanmean(ev.pos_innovation_m[used, :2] ** 2)) < 1.0
    assert np.sqrt(np.nanmean(ev.vel_innovation_m_s[used, :2] ** 2)) < 0.3


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_filter_learns_a_receiver_noisier_than_it_reports(engine: str) -> None:
    """A receiver whose velocity noise is 1 m/s (far above what the IMU adds between fixes) and
    reports 0.07: the learned R̂ finds the 1 m/s, and with it the mean ν²/S is about 1, as for
    χ²(1) terms, and hardly a fix is gated. Reported truthfully, the same. Learning off (the
    window so long that R̂ never leaves the configured 0.15 m/s floor), the overconfident filter
    gates most of the lying receiver's fixes. The mean is taken once R̂ has had two windows to
    learn: before, the lying receiver's fixes score 3–4 (R̂ still near its floor)."""
    f = flight()
    receiver = simu.GnssReceiverParams(horiz_vel_std_m_s=1.0, vert_vel_std_m_s=1.0)
    truthful = simu.measure_gnss(f.motion, receiver, seed=5).fixes
    lying = dataclasses.replace(truthful, speed_acc_m_s=np.full(len(truthful), 0.07))
    for fixes, window_s in ((truthful, 5.0), (lying, 5.0), (lying, 1e9)):
        p = params(f, aided=aided.AidedParams(gnss_vel_noise_window_s=window_s))
        est, res = run(f, p, fixes, engine=engine)
        gated = est.gnss_counts.fixes_rejected / len(fixes)
        if window_s > 1e6:
            assert gated > 0.3
            continue
        ev = res.gnss_events
        total, n = aided.velocity_nis(ev.select(ev.t_usec >= ev.t_usec[0] + 2 * window_s * 1e6))
        assert n > 1000 and gated < 0.03
        assert 0.8 < total / n < 1.25
        learned = est.gnss_learned_noise
        assert (learned.vel_sigma_m_s, learned.vel_d_sigma_m_s) == pytest.approx((1.0, 1.0), rel=0.25)


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_fix_that_reports_a_worse_accuracy_is_weighted_by_it(engine: str) -> None:
    """The learned R̂ is a mean over seconds; a receiver knows at once when its solution degrades:
    the fixes that report 2 m/s are weighted by it (S ≥ 4 m²/s²), the others by R̂. Without a
    reported accuracy the default (0.3 m/s) gives way to R̂, held at the floor by a good receiver."""
    f = flight()
    fixes = f.fixes
    acc = fixes.speed_acc_m_s.copy()
    acc[200:210] = 2.0
    _, res = run(f, params(f), dataclasses.replace(fixes, speed_acc_m_s=acc), engine=engine)
    ev = res.gnss_events
    degraded = np.isin(ev.t_usec, fixes.t_usec[200:210]) & (ev.verdict == aided.FixVerdict.USED)
    assert degraded.sum() == 10
    assert (ev.vel_innovation_var[degraded, :2] >= 4.0).all()
    later = (ev.t_usec > fixes.t_usec[220]) & (ev.verdict == aided.FixVerdict.USED)
    assert (ev.vel_innovation_var[later, :2] < 0.1).all()
    _, res = run(f, params(f), dataclasses.replace(fixes, speed_acc_m_s=np.full(len(fixes), np.nan)), engine=engine)
    ev = res.gnss_events
    used = ev.verdict == aided.FixVerdict.USED
    floor = aided.AidedParams().gnss_vel_sigma_floor_m_s
    assert np.median(ev.vel_innovation_var[used, 0][-100:]) == pytest.approx(floor**2, rel=0.2)


def state_difference(a: aided.AidedFilter, b: aided.AidedFilter) -> np.ndarray:
    """a's estimate less b's in error-state coordinates (N_STATES,): a global attitude error."""
    dtheta = quat.log(quat.multiply(a.q, quat.conjugate(b.q)))
    return np.concatenate([dtheta, a.v - b.v, a.pos - b.pos, a.bg - b.bg, a.ba - b.ba, a.bm - b.bm, a.rg - b.rg])


def frozen_run(monkeypatch, f: Flight, log_scales, lag_s: float = 0.0, rate: bool = False,
               compass_lag_s: float = 0.0) -> aided.AidedFilter:
    """The reference filter over ``f`` with its process noise scales held at ``log_scales``
    (θ = (ln λ, ln μ)), the receiver's lag correction at ``lag_s`` and the compass's lag at
    ``compass_lag_s`` from the start, and the
    other learners (the receiver's and the heading's noise) held at their starting values: what
    the derivatives it carries are derivatives of. Unless ``rate``, the gyro bias's rate is held
    at zero (no prior, no walk): it takes up the slow part of the bias's wander, and the walk's
    sensitivities, 20 times smaller with it, would be below the finite differences' own
    nonlinearity."""
    start = aided.AidedFilter.start

    def held_start(self, s, t_usec):
        start(self, s, t_usec)
        self.log_scales = np.array(log_scales, dtype=float)
        self.receiver_lag[:] = lag_s

    with monkeypatch.context() as m:
        m.setattr(aided.AidedFilter, "start", held_start)
        m.setattr(aided, "learned_scales", lambda theta, info, *_: (theta, info))
        held = aided.AidedParams(gnss_vel_noise_window_s=1e12, mag_noise_window_s=1e12, gnss_lag_sigma_s=0.0,
                                 mag_lag_s=compass_lag_s, mag_lag_sigma_s=0.0)
        if not rate:
            held = dataclasses.replace(held, gyro_bias_rate_sigma_deg_s_min=0.0, gyro_bias_rate_walk_rad_s2_sqrt_s=0.0)
        # each fix taken at its own sample time: the filter's ∂ν/∂θ is the current estimate's
        est, _ = run(f, params(f, aided=held), dataclasses.replace(f.fixes, t_arrival_usec=f.fixes.t_usec),
                     engine="reference")
    return est._phase2._aided


@pytest.mark.parametrize(("rate", "scales", "tol"), [(False, (0, 1), 0.05), (True, (0,), 0.08)],
                         ids=["bias rate held", "bias rate on"])
def test_the_sensitivities_are_the_derivatives_of_the_filter(monkeypatch, rate, scales, tol) -> None:
    """M_j and ξ_j, moved with the filter, equal the central differences of its covariance and
    its estimate (error-state coordinates: a global attitude error) between two runs with θ_j
    shifted by ±ε, at the end of a 40 s flight with turns, fixes, heading updates: block by block
    (attitude, velocity, gyro bias, and attitude against gyro bias; with the bias's rate on, its
    own blocks too), each to 5 % of its largest entry (the filter's own first-order steps, and
    the heading measurement's dependence on the state, are what is left). With the rate on, for
    the IMU noise scale (the walk's sensitivities are then too small to difference; see
    :func:`frozen_run`), to 8 % (measured on ξ: the attitude's 5.3 %, the rate's 6.9 %)."""
    f = flight(40.0)
    theta, eps = np.log([0.05, 0.2]), 1e-4
    base = frozen_run(monkeypatch, f, theta, rate=rate)
    blocks = (aided.TH, aided.VEL, aided.BG) + ((aided.RG,) if rate else ())
    for j in scales:
        hi, lo = (frozen_run(monkeypatch, f, theta + sign * eps * np.eye(2)[j], rate=rate) for sign in (1.0, -1.0))
        dP = (hi.P - lo.P) / (2 * eps)
        for a, b in [(blk, blk) for blk in blocks] + [(aided.TH, aided.BG)]:
            np.testing.assert_allclose(base.M[j][a, b], dP[a, b], rtol=0.0, atol=tol * np.abs(dP[a, b]).max())
        dx = state_difference(hi, lo) / (2 * eps)
        for blk in blocks:
            np.testing.assert_allclose(base.xi[j, blk], dx[blk], rtol=0.0, atol=tol * np.abs(dx[blk]).max() + 1e-12)


def test_the_lag_sensitivity_is_the_derivative_of_the_filter(monkeypatch) -> None:
    """ξ_δ, moved with the filter, is the central difference of its estimate between two runs with
    the receiver's lag correction δ shifted by ±ε: the tilt, the velocity and the accelerometer
    bias at the end of a 40 s flight with turns, each to 15 % of its largest entry (measured:
    9, 7, 13 %). What is left is the approximation the filter makes: a fix is compared with the
    state 4–6 ms before it, and the current estimate's sensitivity stands in for that state's
    (the position's is off by 30 %, and is not held here). A learner stepping on the
    acceleration alone takes ξ_δ = 0: everything here."""
    f = flight(40.0)
    theta, lag, eps = np.log([0.05, 0.2]), 0.005, 1e-3  # each fix against the state 4–6 ms before it
    base = frozen_run(monkeypatch, f, theta, lag)
    hi, lo = (frozen_run(monkeypatch, f, theta, lag + sign * eps) for sign in (1.0, -1.0))
    dx = state_difference(hi, lo) / (2 * eps)
    xi = base.xi[aided.N_SCALES]
    for blk in (slice(0, 2), aided.VEL, aided.BA):
        assert np.abs(dx[blk]).max() > 1e-3
        np.testing.assert_allclose(xi[blk], dx[blk], rtol=0.0, atol=0.15 * np.abs(dx[blk]).max())


def test_the_compass_lag_sensitivity_is_the_derivative_of_the_filter(monkeypatch) -> None:
    """ξ_τ, the estimate's sensitivity to the compass's lag, moved with the filter, is the central
    difference of its estimate between two runs with the lag shifted by ±ε: the attitude, the
    gyro bias and the compass offset at the end of a flight with a sustained turn, each to 5 % of
    its largest entry (measured: under 2 %). A
    heading the filter has already pulled toward a lagged field no longer reads as a lag: the
    learner steps on ω_h − hᵀξ_τ, not the field's heading rate alone."""
    f = flight(60.0)
    theta, eps = np.log([0.05, 0.2]), 2e-3
    base = frozen_run(monkeypatch, f, theta, compass_lag_s=0.02)
    hi, lo = (frozen_run(monkeypatch, f, theta, compass_lag_s=0.02 + sign * eps) for sign in (1.0, -1.0))
    dx = state_difference(hi, lo) / (2 * eps)
    xi = base.xi[aided.XI_COMPASS]
    for blk, least in ((aided.TH, 1e-2), (aided.BG, 1e-4), (aided.BM, 1e-3)):
        assert np.abs(dx[blk]).max() > least
        np.testing.assert_allclose(xi[blk], dx[blk], rtol=0.0, atol=0.05 * np.abs(dx[blk]).max())


def test_the_score_is_the_slope_of_the_likelihood(monkeypatch) -> None:
    """The score the filter sums over its velocity innovations equals the central difference of
    their log-likelihood Σ −½·(ln 2πs + ν²/s) in each θ_j."""
    f = flight(40.0)
    theta, eps = np.log([0.05, 0.2]), 1e-4
    scores = aided.scale_scores

    def likelihood(log_scales) -> tuple[float, np.ndarray]:
        total = [0.0, np.zeros(aided.N_SCALES)]

        def scoring(nu, s, hmh, d_nu, p):
            assert nu * nu / s < p.gnss_gate_sigmas**2  # no innovation clipped
            total[0] -= 0.5 * (math.log(2 * math.pi * s) + nu * nu / s)
            g, info = scores(nu, s, hmh, d_nu, p)
            total[1] = total[1] + g
            return g, info

        monkeypatch.setattr(aided, "scale_scores", scoring)
        frozen_run(monkeypatch, f, log_scales)
        monkeypatch.setattr(aided, "scale_scores", scores)
        return total[0], total[1]

    _, score = likelihood(theta)
    for j in range(aided.N_SCALES):
        (up, _), (down, _) = (likelihood(theta + sign * eps * np.eye(2)[j]) for sign in (1.0, -1.0))
        assert score[j] == pytest.approx((up - down) / (2 * eps), rel=0.02, abs=0.002)


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_filter_learns_how_fast_the_gyro_bias_wanders(engine: str) -> None:
    """Three minutes of flight. A gyro whose bias stays put: the learned walk falls far below the
    1.5·10⁻⁴ rad/s/√s ceiling it starts from. One whose bias wanders at the ceiling: it stays
    within a factor 3 of it."""
    learned = {}
    for walk in (0.0, aided.AidedParams().gyro_bias_walk_rad_s_sqrt_s):
        f = flight(180.0)
        model = simu.ImuErrorModel.mpu9250()
        model = dataclasses.replace(model, gyro=dataclasses.replace(model.gyro, bias_walk_rad_s_sqrt_s=walk))
        meas = simu.measure(f.motion, model, seed=3)
        est = AttitudeEstimator(params(f), engine=engine)
        est.update_batch(meas.t_usec, meas.gyro_rad_s, meas.accel_m_s2, meas.mag_gauss, f.fixes)
        learned[walk] = est.gnss_learned_noise.gyro_bias_walk_rad_s_sqrt_s
    still, wandering = learned.values()
    ceiling = aided.AidedParams().gyro_bias_walk_rad_s_sqrt_s
    assert still < 0.2 * ceiling
    assert wandering > ceiling / 3


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=2), st.lists(st.floats(-1e3, 1e3), min_size=4, max_size=4),
       st.lists(st.tuples(st.one_of(st.floats(-1e3, 1e3), st.sampled_from([np.inf, -np.inf, np.nan])),
                          st.floats(1e-6, 1e3), st.lists(st.floats(0.0, 1e3), min_size=2, max_size=2),
                          st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2)), min_size=1, max_size=6),
       st.floats(0.0, 1e3), st.one_of(st.just(math.nan), st.floats(1e-9, 1e3)),
       st.lists(st.floats(-np.inf, np.inf), min_size=1, max_size=2))
def test_the_learners_stay_in_their_bounds(where, a, innovations, dt_s, var, steps) -> None:
    """Whatever the innovations (infinite and NaN ones, variances down to 10⁻⁶ m²/s²), however far
    apart the fixes, from anywhere in the bounds: λ and μ stay within [min, 1] and finite, their
    information finite and positive semi-definite (up to rounding: a term 10¹⁶ times the prior
    swamps it in float64) with at least the prior on its diagonal; R̂ finite, at least its floor
    and at most gate² times where it was."""
    p = aided.AidedParams()
    low = np.log([p.imu_noise_scale_min, p.gyro_bias_walk_scale_min])
    theta = low * np.array(where)
    a = np.reshape(a, (2, 2))
    info = np.eye(2) * aided.PRIOR_INFO + a @ a.T
    score, fix_info = np.zeros(2), np.zeros((2, 2))
    for nu, s, hmh, d_nu in innovations:
        g, i = aided.scale_scores(nu, s, np.array(hmh), np.array(d_nu), p)
        score, fix_info = score + g, fix_info + i
    theta, info = aided.learned_scales(theta, info, score, fix_info, dt_s / p.process_noise_window_s, p)
    assert np.all(np.isfinite(theta)) and np.all(low <= theta) and np.all(theta <= 0.0)
    eig = np.linalg.eigvalsh(info)
    assert np.all(np.isfinite(info)) and eig.min() >= -1e-12 * eig.max()
    assert np.all(np.diag(info) >= aided.PRIOR_INFO * (1.0 - 1e-12))
    floor = p.gnss_vel_sigma_floor_m_s**2
    r = aided.learned_velocity_noise(var, steps, 0.09, floor, dt_s / p.gnss_vel_noise_window_s, p)
    assert math.isfinite(r) and r >= floor
    assert r <= max(0.09 if math.isnan(var) else var, floor) * p.gnss_gate_sigmas**2


@pytest.mark.parametrize(("std", "expected"), [(0.5, 0.5), (0.02, 0.15)])
def test_the_receiver_velocity_noise_is_learned_from_successive_fixes(std: float, expected: float) -> None:
    """Half the mean square of ν_k − ε_{k−1} (white noise on two fixes: twice its variance) over a
    few windows: 0.5 m/s found, 0.02 m/s held at the floor (0.15 m/s); starting from the
    configured variance; a term far off the gate counts as gate² times R̂."""
    p = aided.AidedParams()
    rng = np.random.default_rng(4)
    noise = rng.normal(0.0, std, (1500, 2))  # 5 min at 5 Hz, two horizontal axes
    floor = p.gnss_vel_sigma_floor_m_s**2
    var = math.nan
    first = aided.learned_velocity_noise(var, [0.0], 0.3**2, floor, 0.0, p)
    assert first == pytest.approx(0.3**2)
    for k in range(1, noise.shape[0]):
        var = aided.learned_velocity_noise(var, list(noise[k] - noise[k - 1]), 0.3**2, floor, 0.2 / 5.0, p)
    assert math.sqrt(var) == pytest.approx(expected, rel=0.15)
    capped = aided.learned_velocity_noise(0.09, [1e6], 0.3**2, floor, 0.1, p)
    assert capped == pytest.approx(0.09 + 0.1 * (p.gnss_gate_sigmas**2 * 0.09 - 0.09))


def test_aided_holds_the_vertical_through_a_sustained_turn_where_fused_cannot() -> None:
    f = flight()
    _, aided_res = run(f, params(f))
    _, fused_res = run(f, params(f, mode="fused"))
    incl_aided, head_aided = inclination_heading_rms_deg(f, aided_res.q_nb)
    incl_fused, _ = inclination_heading_rms_deg(f, fused_res.q_nb)
    assert incl_aided < 0.3
    assert head_aided < 1.0
    assert incl_aided < incl_fused / 3


def test_a_late_fix_is_applied_at_its_own_time() -> None:
    """The receiver's data is 0.2 s old on arrival: taken as current, every acceleration reads as
    tilt (the lag held at the stamps', not learned)."""
    f = flight()
    held = params(f, aided=aided.AidedParams(gnss_lag_sigma_s=0.0))
    as_current = dataclasses.replace(f.fixes, t_usec=f.fixes.t_arrival_usec.copy())
    _, right = run(f, held)
    _, wrong = run(f, held, as_current)
    assert inclination_heading_rms_deg(f, wrong.q_nb)[0] > 1.5 * inclination_heading_rms_deg(f, right.q_nb)[0]


@pytest.mark.parametrize(("engine", "stamp_error_ms"), [("compiled", 50.0), ("compiled", -50.0), ("reference", 50.0)])
def test_the_filter_learns_a_receiver_lag_the_log_gets_wrong(engine: str, stamp_error_ms: float) -> None:
    """Fixes stamped 50 ms after or before their sample time (a log that misstates the
    receiver's lag): the filter learns the correction to within 10 ms — the stamps' error less the
    simulated IMU's own low-pass delay (11 ms at 20 Hz, which these estimator-level runs do
    not take off) — and its heading is better for it than with the lag held at the stamps' (by
    over 30 %), its inclination too (stamped early: 0.185° against 0.329°), or no worse (stamped
    late, where it hardly depends on the lag: 0.188° learned, 0.187° held)."""
    f = flight()
    fixes = dataclasses.replace(f.fixes, t_usec=f.fixes.t_usec + int(stamp_error_ms * 1e3))
    est, learning = run(f, params(f), fixes, engine=engine)
    imu_delay_ms = latency.butterworth_delay_s(f.meas.lowpass_hz) * 1e3
    learned_ms = est.gnss_learned_noise.receiver_lag_correction_s * 1e3
    assert learned_ms == pytest.approx(stamp_error_ms - imu_delay_ms, abs=10.0)
    if engine == "compiled":
        _, held = run(f, params(f, aided=aided.AidedParams(gnss_lag_sigma_s=0.0)), fixes)
        better, worse = (inclination_heading_rms_deg(f, r.q_nb) for r in (learning, held))
        assert better[0] < (1.02 if stamp_error_ms > 0 else 1.0) * worse[0] and better[1] < 0.7 * worse[1]


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.15, 0.15), st.floats(0.0, 1e9),
       st.lists(st.tuples(st.one_of(st.floats(-1e3, 1e3), st.sampled_from([np.inf, -np.inf, np.nan])),
                          st.floats(1e-6, 1e3), st.one_of(st.floats(-1e3, 1e3), st.just(np.nan))),
                min_size=3, max_size=3),
       st.floats(0.0, 1e3))
def test_the_lag_learner_stays_in_its_bounds(lag_s, extra_info, terms, dt_s) -> None:
    """Whatever the innovations and accelerations (infinite and NaN ones), from anywhere in the
    bound: the lag stays finite within ±gnss_lag_max_s, moves by at most LAG_STEP_MAX_S, and its
    information stays finite and at least the prior's."""
    p = aided.AidedParams()
    nu, s, accel = (np.array(v) for v in zip(*terms, strict=True))
    prior = aided.lag_prior_info(p)
    lag, info = aided.learned_lag(lag_s, prior + extra_info, nu, s, accel, dt_s / p.process_noise_window_s, p)
    assert math.isfinite(lag) and abs(lag) <= p.gnss_lag_max_s and abs(lag - lag_s) <= aided.LAG_STEP_MAX_S + 1e-15
    assert math.isfinite(info) and info >= prior * (1 - 1e-12)


def test_the_lag_step_is_the_innovations_regression_on_the_acceleration() -> None:
    """One fix whose velocity innovations are ν = −a·e (a fix e older than assumed, no noise), the
    information before it I₀: the lag moves by e·Σ(a²/s) / (I₀ + Σ(a²/s)), toward e; with no
    acceleration, not at all."""
    p = aided.AidedParams()
    a, s, e = np.array([1.5, -0.5, 0.2]), np.array([0.03, 0.03, 0.08]), 0.004
    gain = float(np.sum(a * a / s))
    lag, info = aided.learned_lag(0.0, 500.0, -a * e, s, a, 0.0, p)
    assert info == pytest.approx(500.0 + gain)
    assert lag == pytest.approx(e * gain / (500.0 + gain), rel=1e-12)
    assert aided.learned_lag(0.0, 500.0, np.array([0.1, 0.1, 0.1]), s, np.zeros(3), 0.0, p)[0] == 0.0


def test_declination_comes_from_the_world_magnetic_model_at_the_first_fix() -> None:
    f = flight()
    est, res = run(f, params(f, declination_rad=0.0, declination_known=False))
    assert est.current_declination_rad == pytest.approx(f.declination_rad, abs=1e-5)  # the fix vs home, its date
    assert inclination_heading_rms_deg(f, res.q_nb)[1] < 1.0


@pytest.mark.parametrize("engine", ["compiled", "reference"])
@pytest.mark.parametrize("first_fix_s", [0.0, 20.0])  # during the alignment; after it, in the aided filter
def test_a_declination_from_the_model_carries_the_models_error(engine: str, first_fix_s: float) -> None:
    f = flight()
    fixes = f.fixes.take(f.fixes.t_usec >= f.meas.t_usec[0] + first_fix_s * 1e6)
    est, _ = run(f, params(f, declination_rad=0.0, declination_known=False), fixes, engine=engine)
    ef = aided.earth_field_at((float(fixes.lat_deg[0]), float(fixes.lon_deg[0]), float(fixes.alt_m[0]),
                               int(fixes.utc_usec[0])), None)
    assert est.declination_sigma_rad == pytest.approx(math.radians(ef.declination_sigma_deg), rel=1e-3)
    given, _ = run(f, params(f), fixes, engine=engine)
    assert given.declination_sigma_rad == 0.0


def test_the_declination_s_error_is_learned_from_the_receiver() -> None:
    """A field 0.7° east of the model's (2σ of the model's error there): from the model's
    declination the filter learns most of the difference as the vehicle turns and accelerates, and
    its heading is better than when the model's declination is taken as exact."""
    f = flight(field_turn_deg=0.7)
    model = {"declination_rad": 0.0, "declination_known": False}
    est, res = run(f, params(f, **model))
    exact, res_exact = run(f, params(f, aided=aided.AidedParams(declination_sigma_scale=0.0), **model))
    assert exact.declination_correction_rad == 0.0
    assert 0.3 < math.degrees(est.declination_correction_rad) < 1.0
    heading, heading_exact = (inclination_heading_rms_deg(f, r.q_nb, 45.0)[1] for r in (res, res_exact))
    assert heading < 0.7 * heading_exact


# --------------------------------------------------------------------------- bad receiver data
def with_fixes(f: Flight, **changes) -> GnssFixes:
    return dataclasses.replace(f.fixes, **{k: v.copy() for k, v in changes.items()})


def test_a_position_jump_is_gated_and_counted() -> None:
    f = flight()
    lat = f.fixes.lat_deg.copy()
    t = (f.fixes.t_usec - f.fixes.t_usec[0]) * 1e-6
    jump = (t > 40.0) & (t < 42.0)
    lat[jump] += 50.0 / 111_000.0  # 50 m north
    est, res = run(f, params(f), with_fixes(f, lat_deg=lat))
    _, clean = run(f, params(f))
    assert est.gnss_counts.fixes_rejected >= jump.sum() - 1
    assert inclination_heading_rms_deg(f, res.q_nb)[0] < 1.2 * inclination_heading_rms_deg(f, clean.q_nb)[0] + 0.02


def test_zero_nan_and_absurd_fixes_do_not_hurt() -> None:
    f = flight()
    n = len(f.fixes)
    lat, lon, vel = f.fixes.lat_deg.copy(), f.fixes.lon_deg.copy(), f.fixes.vel_ned_m_s.copy()
    lat[10::7] = 0.0
    lon[10::7] = 0.0  # "no fix" reported as a fix at 0, 0
    lat[11::7] = np.nan
    vel[12::7] = 1e6  # absurd speed
    est, res = run(f, params(f), with_fixes(f, lat_deg=lat, lon_deg=lon, vel_ned_m_s=vel))
    c = est.gnss_counts
    before = est.gnss_fixes_during_alignment  # counted apart: the filter was not running yet
    assert c.fixes_no_fix >= 2 * (n // 7) - before - 2
    assert c.fixes_rejected >= n // 7 - before - 2
    assert np.isfinite(res.q_nb).all()
    _, clean = run(f, params(f))
    assert inclination_heading_rms_deg(f, res.q_nb)[0] < 1.3 * inclination_heading_rms_deg(f, clean.q_nb)[0] + 0.02


def test_without_a_fix_aided_is_fused_bit_for_bit() -> None:
    f = flight(40.0, seed=1, circle_s=10.0)
    _, no_fix = run(f, params(f), GnssFixes.empty())
    _, fused = run(f, params(f, mode="fused"))
    np.testing.assert_array_equal(no_fix.q_nb, fused.q_nb)
    late = f.fixes.take(f.fixes.t_arrival_usec > f.meas.t_usec[0] + 25e6)  # the receiver comes up at 25 s
    _, res = run(f, params(f), late)
    first = int(np.searchsorted(f.meas.t_usec, late.t_arrival_usec[0], side="right"))
    np.testing.assert_array_equal(res.q_nb[: first + 1], fused.q_nb[: first + 1])
    assert not np.array_equal(res.q_nb[first + 1 :], fused.q_nb[first + 1 :])


def test_an_outage_goes_unaided_and_aiding_restarts() -> None:
    f = flight()
    t = (f.fixes.t_arrival_usec - f.fixes.t_arrival_usec[0]) * 1e-6
    kept = f.fixes.take(~((t > 30.0) & (t < 50.0)))
    est, res = run(f, params(f), kept)
    assert est.gnss_counts.gnss_restarts == 2
    _, fused = run(f, params(f, mode="fused"))
    # never worse than unaided over the flight
    assert inclination_heading_rms_deg(f, res.q_nb)[0] < inclination_heading_rms_deg(f, fused.q_nb)[0]


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_restart_just_after_the_timeout_takes_the_fix_velocity(engine: str) -> None:
    """An outage just over the 2.5 s timeout: the first fix after it was measured before the
    filter went unaided, so the state it is compared with comes from the history before the
    velocity was frozen. That history must read as frozen too (zero velocity), else the restart
    keeps a near-zero velocity while the vehicle flies and the next fixes are gated (it did:
    12 gated, inclination 0.30° against 0.18°)."""
    f = flight()
    t = (f.fixes.t_arrival_usec - f.fixes.t_arrival_usec[0]) * 1e-6
    est, res = run(f, params(f), f.fixes.take(~((t > 30.0) & (t < 32.5))), engine=engine)
    _, whole = run(f, params(f))
    assert est.gnss_counts.gnss_restarts == 2 and est.gnss_counts.fixes_rejected == 0
    assert inclination_heading_rms_deg(f, res.q_nb)[0] < 1.1 * inclination_heading_rms_deg(f, whole.q_nb)[0]


def test_the_status_says_when_the_receiver_aids_and_what_the_magnetometer_check_found() -> None:
    f = flight()
    t_fix = (f.fixes.t_arrival_usec - f.fixes.t_arrival_usec[0]) * 1e-6
    kept = f.fixes.take(~((t_fix > 30.0) & (t_fix < 50.0)))
    est, res = run(f, params(f), kept)
    t = (f.meas.t_usec - f.fixes.t_arrival_usec[0]) * 1e-6
    aiding, verdict = aided.split_status(res.status)
    t_aligned = t[np.argmax(res.aligned)]  # the fixes come from the start, the aiding once aligned
    assert not aiding[~res.aligned].any() and (verdict[~res.aligned] == aided.MagVerdict.NONE).all()
    assert aiding[(t > t_aligned + 0.5) & (t < 30.0)].all() and aiding[t > 52.0].all()
    lost = ~aiding[(t > 30.0) & (t < 50.0)]
    assert 0.6 < lost.mean() < 0.95  # the timeout after the last fix, then unaided until the next
    after = t > t_aligned + 0.5
    assert set(np.unique(verdict[after])) <= {aided.MagVerdict.USED, aided.MagVerdict.DISTURBED,
                                               aided.MagVerdict.REJECTED}
    assert (verdict[after] == aided.MagVerdict.USED).mean() > 0.9
    # a magnet near the compass for 5 s: the check says disturbed, then used again
    mag = f.meas.mag_gauss.copy()
    near = (t > 15.0) & (t < 20.0)
    mag[near] *= 1.6
    _, res = run(dataclasses.replace(f, meas=dataclasses.replace(f.meas, mag_gauss=mag)), params(f), kept)
    verdict = aided.split_status(res.status)[1]
    assert (verdict[(t > 15.5) & (t < 20.0)] == aided.MagVerdict.DISTURBED).mean() > 0.9
    assert (verdict[(t > 21.0) & (t < 30.0)] == aided.MagVerdict.USED).mean() > 0.9


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_the_heading_is_flagged_unobservable_without_compass_or_acceleration(engine: str) -> None:
    """Without the magnetometer only the receiver's accelerations measure the heading: flagged
    unobservable while the vehicle moves steadily, not through the sustained turn; with it, never."""
    f = flight()
    _, res = run(f, params(f, use_mag=False), engine=engine)
    blind = aided.heading_blind(res.status)
    aiding = aided.split_status(res.status)[0]
    t = (f.meas.t_usec - f.meas.t_usec[0]) * 1e-6
    circle = (t > 40.0) & (t < 55.0)  # inside the 25 s circle, centred in the manoeuvres
    assert not blind[circle & aiding].any()
    hover = t > t[-1] - 3.0  # the flight ends hovering
    assert blind[hover].all() and 0.05 < blind[aiding].mean() < 0.5
    # while blind, the yaw's σ grows by the gyro's drift, and faster than through the turn
    yaw_sigma = np.degrees(np.sqrt(res.attitude_cov[:, 2]))
    rate = lambda on: (yaw_sigma[on][-1] - yaw_sigma[on][0]) / (t[on][-1] - t[on][0])  # noqa: E731
    assert rate(hover) > 0.0 and rate(hover) > rate(circle)
    _, with_mag = run(f, params(f), engine=engine)
    after = t > t[np.argmax(with_mag.aligned)] + 1.0
    assert not aided.heading_blind(with_mag.status)[after].any()


def test_fixes_from_the_past_are_stale() -> None:
    f = flight(40.0, seed=1, circle_s=10.0)
    t = f.fixes.t_usec.copy()
    t[50:60] -= 5_000_000  # a receiver whose clock went back 5 s
    est, res = run(f, params(f), with_fixes(f, t_usec=t))
    assert est.gnss_counts.fixes_stale >= 10
    assert np.isfinite(res.q_nb).all()


def test_a_repeated_fix_is_taken_once() -> None:
    """ArduPilot resends its latest fix when the stream is faster than the receiver: the copy, one
    message later, changes nothing and is counted."""
    f = flight(40.0, seed=1, circle_s=10.0)
    fx = f.fixes
    twice = np.repeat(np.arange(len(fx)), 2)
    repeated = fx.take(twice)
    later = repeated.t_arrival_usec.copy()
    later[1::2] += 10_000  # the copy arrives 10 ms later
    repeated = dataclasses.replace(repeated, t_arrival_usec=later)
    est, res = run(f, params(f), repeated)
    _, once = run(f, params(f))
    np.testing.assert_array_equal(res.q_nb, once.q_nb)
    assert est.gnss_counts.fixes_repeated >= len(fx) - est.gnss_fixes_during_alignment - 2


def test_a_receiver_without_fix_costs_nothing_while_fused() -> None:
    f = flight(40.0, seed=1, circle_s=10.0)
    no_fix = dataclasses.replace(f.fixes, fix_type=np.ones(len(f.fixes), np.int64))
    est, res = run(f, params(f), no_fix)
    _, fused = run(f, params(f, mode="fused"))
    np.testing.assert_array_equal(res.q_nb, fused.q_nb)
    assert est._phase2._pending == []  # nothing kept
    assert est.gnss_counts.fixes_no_fix + est.gnss_fixes_during_alignment == len(no_fix)


@pytest.mark.parametrize(("roll_deg", "gyro_body", "turn_deg_s"), [
    (0.0, (0.0, 0.0, 50.0), 50.0),  # level, turning about the vertical
    (90.0, (0.0, 50.0, 0.0), 50.0),  # on its side: body y points down, so a pitch rate is a turn
    (90.0, (0.0, 0.0, 50.0), 0.0),  # on its side: body z points west, across a field with no east part
    (0.0, (50.0, 0.0, 0.0), 100.0),  # level, rolling about north: the tilt's share, tan(dip) = 2 times it
])
def test_the_heading_measurement_is_noisier_while_the_vehicle_turns(roll_deg, gyro_body, turn_deg_s) -> None:
    """The heading update's variance is σ² + (the field's heading rate ω_h × mag_age_s)² (σ held:
    its lower bound at the upper, nothing to learn; ω_h the turn rate about the vertical, and a
    roll or pitch rate through the tilt's share of H); the lag not learned. Learning it, ω_h ×
    the lag's 1σ in quadrature too (at the first update, its prior's)."""
    def variances(p: aided.AidedParams) -> list[float]:
        q0 = quat.from_euler(math.radians(roll_deg), 0.0, 0.0)
        f = aided.AidedFilter(p)
        f.start(aided.Start(q0, np.zeros(3), True, True, None, 0.0, True), 0)
        out = []
        update = f._update
        f._update = lambda rows, **kw: (out.extend(r for h, _, r in rows if is_heading_row(h)), update(rows, **kw))
        field_n = np.array([0.2, 0.0, 0.4])
        gyro = np.radians(gyro_body)
        g_b = quat.rotate(quat.conjugate(q0), [0.0, 0.0, -9.80665])
        for k in range(1, 30):
            f.update(k * 10_000, gyro, g_b, quat.rotate(quat.conjugate(f.q), field_n), 0.01)
        assert out
        return out

    held = aided.AidedParams(mag_heading_sigma_min_deg=aided.AidedParams().mag_heading_sigma_deg, mag_lag_sigma_s=0.0)
    sigma2, turn2 = math.radians(held.mag_heading_sigma_deg) ** 2, math.radians(turn_deg_s) ** 2
    # rolling, to 10⁻³: the field is fed for the attitude before each sample, a step's roll from the filter's after it
    tol = 1e-3 if gyro_body[0] else 1e-6
    np.testing.assert_allclose(variances(held), sigma2 + turn2 * held.mag_age_s**2, rtol=tol, atol=1e-12)
    learning = dataclasses.replace(held, mag_lag_sigma_s=0.1)  # the first update: the lag known to its prior's σ
    first = variances(learning)[0]
    assert first == pytest.approx(sigma2 + turn2 * (learning.mag_age_s**2 + learning.mag_lag_sigma_s**2), rel=tol)


def is_heading_row(h) -> bool:
    """Whether an update's row is a heading's (1 on δθ_z, the offset's columns set)."""
    return not isinstance(h, int) and h[2] == 1.0 and bool(h[aided.BM].any())


def heading_innovation(q_nb, bm, field_b, norm: float = 0.5, declination: float = 0.2, rate_n=(0.0, 0.0, 0.0),
                       lag_s: float = 0.0, imu_delay_s: float = 0.0,
                       decl_error: float = 0.0) -> tuple[float, np.ndarray]:
    """The heading update's innovation and row for the field ``field_b``, the estimate at ``q_nb``
    with the offset ``bm`` (a fraction of the reference ``norm``) and the declination's error
    ``decl_error``, rotating at ``rate_n`` (NED), the compass ``lag_s`` and the IMU ``imu_delay_s``
    late against their stamps."""
    f = aided.AidedFilter(aided.AidedParams(mag_norm_th=1.0, mag_dip_th_deg=90.0, mag_lag_s=lag_s))
    f.start(aided.Start(q_nb, np.zeros(3), True, True, None, declination, True), 0)
    f.set_imu_delay(imu_delay_s)
    f.bm = np.asarray(bm, dtype=float)
    f.decl_error = decl_error
    f.mag_norm_ref = norm
    rows = []
    f._update = lambda r, **_: rows.extend(r)
    f._magnetometer(np.asarray(field_b, dtype=float), np.asarray(rate_n, dtype=float))
    (h, y, _), = rows
    return y, h


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi), st.floats(-1.3, 1.3),
       st.lists(st.floats(-0.03, 0.03), min_size=3, max_size=3))
def test_the_heading_row_is_the_innovation_s_derivative(roll, pitch, yaw, dip, bm) -> None:
    """Injecting an error δx into the estimate lowers the heading innovation by H·δx: H is the
    derivative of the innovation (central differences) on the attitude, the offset and the
    declination's error, zero on everything else. The tilt's share is the dipping field's: a
    vertical part n_z, seen through a tilt about the horizontal, turns the heading by
    −n_z·(n_x·δθ_x + n_y·δθ_y)/(n_x² + n_y²)."""
    q = quat.from_euler(roll, pitch, yaw)
    field_n = 0.5 * np.array([math.cos(dip) * math.cos(0.2), math.cos(dip) * math.sin(0.2), math.sin(dip)])
    field_b = quat.rotate(quat.conjugate(q), field_n) + 0.5 * np.array(bm)  # the offset in the field
    y0, h = heading_innovation(q, bm, field_b)
    eps = 1e-6
    numeric = np.zeros(aided.N_STATES)
    for i in range(3):
        step = np.eye(3)[i] * eps
        plus = heading_innovation(quat.multiply(quat.exp(step), q), bm, field_b)[0]
        minus = heading_innovation(quat.multiply(quat.exp(-step), q), bm, field_b)[0]
        numeric[i] = -(plus - minus) / (2 * eps)
        plus = heading_innovation(q, np.array(bm) + step, field_b)[0]
        minus = heading_innovation(q, np.array(bm) - step, field_b)[0]
        numeric[aided.BM][i] = -(plus - minus) / (2 * eps)
    plus = heading_innovation(q, bm, field_b, decl_error=eps)[0]
    minus = heading_innovation(q, bm, field_b, decl_error=-eps)[0]
    numeric[aided.DECL] = -(plus - minus) / (2 * eps)
    np.testing.assert_allclose(h, numeric, rtol=1e-5, atol=1e-6)
    assert abs(y0) < 1e-12  # the estimate is the truth


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi), st.floats(-1.2, 1.2),
       st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), st.floats(-5e-4, 5e-4), st.floats(-3e-4, 3e-4))
def test_a_late_field_is_compared_with_the_heading_it_was_measured_at(roll, pitch, yaw, dip, rate_b, lag_s,
                                                                      imu_delay_s) -> None:
    """The vehicle rotates at ``rate_b`` (rad/s, body); its field is measured ``lag_s`` before its
    stamp and its state ``imu_delay_s`` before its stamp, so the field is as the body read it
    lag − delay before the state's instant. Without a correction the innovation of a true state
    is ω_h·(lag − delay) to first order, ω_h the field's heading rate (H's attitude part times the
    rate, NED): a roll or a pitch moves a dipping field's heading too. Compared with the heading
    it had then, the innovation is zero to second order in the rotation between them (here under
    1.5 mrad, so the first-order terms, up to 4 mrad, stand well above the bound)."""
    q = quat.from_euler(roll, pitch, yaw)
    field_n = 0.5 * np.array([math.cos(dip) * math.cos(0.2), math.cos(dip) * math.sin(0.2), math.sin(dip)])
    rate_b = np.array(rate_b)
    age = lag_s - imu_delay_s
    q_then = quat.multiply(q, quat.exp(-rate_b * age))  # the body's attitude when its field was read
    field_b = quat.rotate(quat.conjugate(q_then), field_n)
    rate_n = quat.rotate(q, rate_b)
    second_order = 20.0 * (np.linalg.norm(rate_b) * age) ** 2 + 1e-12  # tan(dip) ≤ 2.6 and its derivatives
    y, _ = heading_innovation(q, np.zeros(3), field_b, rate_n=rate_n, lag_s=lag_s, imu_delay_s=imu_delay_s)
    assert abs(y) <= second_order
    uncorrected, _ = heading_innovation(q, np.zeros(3), field_b, rate_n=rate_n)
    rate_h = aided.heading_row(quat.rotate(q, field_b)) @ rate_n
    assert uncorrected == pytest.approx(-rate_h * age, abs=second_order)


def delayed_field(f: Flight, lag_s: float) -> Flight:
    """The flight with its magnetometer ``lag_s`` older than its samples (the first repeated)."""
    n = round(lag_s * RATE_HZ)
    mag = np.concatenate([np.repeat(f.meas.mag_gauss[:1], n, axis=0), f.meas.mag_gauss[:f.meas.mag_gauss.shape[0] - n]])
    return dataclasses.replace(f, meas=dataclasses.replace(f.meas, mag_gauss=mag))


@pytest.mark.parametrize(("engine", "lag_ms"), [("compiled", 0.0), ("compiled", 80.0), ("reference", 80.0)])
def test_the_filter_learns_how_old_the_compass_is(engine: str, lag_ms: float) -> None:
    """A compass whose field is 80 ms older than its stamp (a slow sensor, a telemetry stream that
    holds it), or on time, beside a state 6.25 ms late (the 20 Hz low-pass's 11.25 ms less half
    the interval of these 100 Hz point samples; the filter told so, as a replay tells it): the
    filter learns the compass's lag to within 10 ms (80 ms: 81.5, 0 ms: 0.4; the information on
    the lag over this flight's one sustained turn makes its 1σ about 12 ms, and the correction,
    the rate now × lag, errs for a lag's length where a turn starts or stops), and its heading is
    better for it than with the lag held at 0 (0.16° against 0.90° RMS)."""
    f = delayed_field(flight(), lag_ms * 1e-3)
    delay_s = imu_delay_s(f)
    est, learning = run(f, params(f), engine=engine, imu_delay_s=delay_s)
    assert est.gnss_learned_noise.compass_lag_s * 1e3 == pytest.approx(lag_ms, abs=10.0)
    if engine == "compiled" and lag_ms > 0.0:
        _, held = run(f, params(f, aided=aided.AidedParams(mag_lag_sigma_s=0.0)), imu_delay_s=delay_s)
        learned_deg, held_deg = (inclination_heading_rms_deg(f, r.q_nb)[1] for r in (learning, held))
        assert learned_deg < 0.5 * held_deg


def held_field(f: Flight, n: int) -> Flight:
    """The flight with each n-th field repeated over the n samples from it (a slower compass in a
    faster stream, each field given when it is read)."""
    mag = f.meas.mag_gauss
    return dataclasses.replace(f, meas=dataclasses.replace(f.meas, mag_gauss=mag[(np.arange(len(mag)) // n) * n]))


@pytest.mark.parametrize("engine", ["compiled", "reference"])
def test_a_field_held_over_samples_is_as_old_as_its_hold(engine: str) -> None:
    """A stream that carries a slower compass repeats its last field (a 10 Hz compass in a 100 Hz
    stream: each field over 10 samples, its last 90 ms after the first, 120 ms after the compass
    read it): the filter counts the repetition into the field's age, and learns the compass's own
    30 ms lag as from a field given fresh at every sample (32.2 against 31.7 ms, within 2 ms;
    taken as new at every sample, the held field would read as half its hold, 45 ms, older)."""
    f = delayed_field(flight(), 0.03)
    delay_s = imu_delay_s(f)
    fresh, _ = run(f, params(f), engine=engine, imu_delay_s=delay_s)
    held, _ = run(held_field(f, 10), params(f), engine=engine, imu_delay_s=delay_s)
    assert held.gnss_learned_noise.compass_lag_s == pytest.approx(fresh.gnss_learned_noise.compass_lag_s, abs=0.002)
    assert fresh.gnss_learned_noise.compass_lag_s == pytest.approx(0.03, abs=0.005)


@settings(max_examples=200, deadline=None)
@given(st.floats(-0.25, 0.25), st.floats(0.0, 1e9), st.one_of(st.floats(-10.0, 10.0), st.just(np.nan)),
       st.floats(1e-8, 10.0), st.one_of(st.floats(-10.0, 10.0), st.just(np.inf)), st.floats(0.0, 2.0))
def test_the_compass_lag_learner_stays_in_its_bounds(lag_s, extra_info, nu, s, turn, alpha) -> None:
    """Whatever the innovation and turn rate, from anywhere in the bound: the lag stays within
    ±mag_lag_max_s and moves by at most LAG_STEP_MAX_S; its information stays at least the prior's."""
    p = aided.AidedParams()
    prior = aided.compass_lag_prior_info(p)
    lag, info = aided.lag_step(lag_s, prior + extra_info, [nu], [s], [turn], alpha, prior, p.mag_lag_max_s,
                               p.mag_gate_sigmas)
    assert math.isfinite(lag) and abs(lag) <= p.mag_lag_max_s and abs(lag - lag_s) <= aided.LAG_STEP_MAX_S + 1e-15
    assert math.isfinite(info) and info >= prior * (1 - 1e-12)


@pytest.mark.parametrize(("noise_deg", "expected_deg"), [(0.2, 2.0), (5.0, 5.0), (40.0, 10.0)])
def test_the_heading_noise_is_learned_from_the_innovations(noise_deg, expected_deg) -> None:
    """Covariance matching: innovations of a compass good to 0.2° bring R̂ down to its floor (2°),
    of one good to 5° to 5°; a disturbed one (40°, most of it gated) keeps the cautious 10°."""
    p = aided.AidedParams()
    rng = np.random.default_rng(1)
    predicted = math.radians(0.5) ** 2  # H·P·Hᵀ of a filter that knows its heading to 0.5°
    var = math.radians(p.mag_heading_sigma_deg) ** 2
    for nu in rng.normal(0.0, math.sqrt(math.radians(noise_deg) ** 2 + predicted), 6000):  # 10 min at 10 Hz
        var = aided.learned_heading_noise(var, float(nu), predicted, p)
    assert math.degrees(math.sqrt(var)) == pytest.approx(expected_deg, rel=0.15)


def test_a_clean_compass_earns_its_weight_in_the_filter() -> None:
    """Level, at rest, a field that matches the attitude: the filter's own R̂ falls to the floor."""
    p = aided.AidedParams()
    f = aided.AidedFilter(p)
    f.start(aided.Start(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), True, True, None, 0.0, True), 0)
    field_b = np.array([0.2, 0.0, 0.4])
    for k in range(1, 12001):  # 120 s at 100 Hz: 1200 heading updates, six windows
        f.update(k * 10_000, np.zeros(3), np.array([0.0, 0.0, -9.80665]), field_b, 0.01)
    assert math.degrees(math.sqrt(f.mag_noise_var)) == pytest.approx(p.mag_heading_sigma_min_deg, rel=1e-6)
