"""The stateful estimator fed in pieces: chunked update_batch equals one call bit for bit, the
one-sample update equals update_batch, the compiled engine equals the reference one (filterpy's
AxisFilter, FusionFilter.update, integration.step), and the alignment window decides as a
vectorized reference written from its definition."""

from __future__ import annotations

import functools
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimator import alignment, integration
from estimator import quaternion as quat
from estimator.alignment import ideal_readings
from estimator.attitude import (
    MODES,
    AttitudeEstimator,
    BatchResult,
    EstimatorParams,
    estimate_batch,
    running_alignment,
)

G = 9.80665
FIELD = np.array([0.2381, 0.0, -0.5289])
N = 3000
ENDS = ("motion", "time")  # how the stream's alignment window ends


@functools.cache
def stream(end: str, seed: int = 0):
    """t (N,) µs, gyro, accel, mag (N, 3) at ≈ 200 Hz with jitter and a gap; the window ends by
    motion at 4 s (``motion``) or by time at 10 s (``time``, the turn starts at 12 s). The field
    drops out now and then (zeros, one NaN)."""
    rng = np.random.default_rng(seed)
    steps = 5000 + rng.integers(-800, 800, N)
    steps[2600] = 150_000  # a gap longer than max_dt_s
    t = 1_000_000 + np.cumsum(steps)
    start = 800 if end == "motion" else 2400
    omega = np.zeros((N, 3))
    omega[start:start + 150, 0] = np.deg2rad(-20.0)
    omega[start + 150:] = rng.normal(0, 0.4, 3)
    dt = np.r_[5000, np.diff(t)] * 1e-6
    q_true = integration.integrate(quat.from_euler(0.05, -0.02, 0.7), omega, dt)
    accel, mag = ideal_readings(q_true, FIELD, G)
    accel = accel + rng.normal(0, 0.02, accel.shape)
    mag = mag + rng.normal(0, 0.002, mag.shape)
    mag[rng.random(N) < 0.02] = 0.0
    mag[1234] = np.nan
    gyro = omega + np.array([0.004, -0.003, 0.002]) + rng.normal(0, 7e-4, (N, 3))
    for a in (t, gyro, accel, mag):
        a.flags.writeable = False
    return t, gyro, accel, mag


def inputs(end: str, with_mag: bool):
    t, gyro, accel, mag = stream(end)
    return t, gyro, accel, (mag if with_mag else None)


@functools.cache
def whole(mode: str, end: str, with_mag: bool) -> BatchResult:
    return AttitudeEstimator(EstimatorParams(mode=mode)).update_batch(*inputs(end, with_mag))


def concat(parts: list[BatchResult]) -> dict[str, np.ndarray]:
    return {name: np.concatenate([getattr(r, name) for r in parts])
            for name in ("q_nb", "rate_rad_s", "innovation_rad_s", "aligned", "bias_per_sample_rad_s")}


def assert_same_summary(a, b) -> None:
    assert (a.samples, a.ended_by_motion, a.bias_from_rest) == (b.samples, b.ended_by_motion, b.bias_from_rest)
    np.testing.assert_array_equal(a.bias_rad_s, b.bias_rad_s)
    np.testing.assert_array_equal(a.alignment.q_nb, b.alignment.q_nb)


def chunked(est: AttitudeEstimator, cuts, t, gyro, accel, mag) -> list[BatchResult]:
    bounds = [0, *sorted(cuts), t.size]
    return [est.update_batch(t[a:b], gyro[a:b], accel[a:b], None if mag is None else mag[a:b])
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def test_streams_end_the_window_as_intended():
    for mode in MODES:
        assert whole(mode, "motion", True).summary.samples == 800
        assert whole(mode, "motion", True).summary.ended_by_motion
        t = stream("time")[0]
        assert whole(mode, "time", True).summary.samples == np.sum(t - t[0] < 10e6) == 1992
        assert not whole(mode, "time", True).summary.ended_by_motion


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(MODES), st.sampled_from(ENDS), st.booleans(),
       st.lists(st.integers(0, N), max_size=8) | st.lists(st.integers(790, 810) | st.integers(1982, 2002), max_size=6))
def test_any_split_gives_the_same_numbers_bit_for_bit(mode, end, with_mag, cuts):
    """Chunks of any length (empty ones too, and cuts around the window's end) give the same
    outputs as one call; the summary and latest bias come out once the window has ended."""
    ref = whole(mode, end, with_mag)
    est = AttitudeEstimator(EstimatorParams(mode=mode))
    parts = chunked(est, cuts, *inputs(end, with_mag))
    for name, value in concat(parts).items():
        np.testing.assert_array_equal(value, getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(parts[-1].bias_rad_s, ref.bias_rad_s)
    assert_same_summary(parts[-1].summary, ref.summary)
    ended = False  # the summary comes with the first sample after the window, and stays
    for r in parts:
        ended |= bool(r.aligned.any())
        assert r.summary is (est.summary if ended else None)


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(ENDS), st.booleans(), st.lists(st.integers(0, N), max_size=6))
def test_given_fused_outputs_stand_in_for_the_fused_filter(end, with_mag, cuts):
    """A smoother's second pass: the fused filter's earlier outputs, given in any split, give every
    output as running it does (the rate filter runs on the given bias), and they are taken, not
    recomputed: a given attitude turned by 90° comes out turned."""
    ref = whole("fused", end, with_mag)
    t, gyro, accel, mag = inputs(end, with_mag)
    bounds = [0, *sorted(cuts), t.size]
    est = AttitudeEstimator(EstimatorParams(mode="fused"))
    parts = [est.update_batch(t[a:b], gyro[a:b], accel[a:b], None if mag is None else mag[a:b],
                              fused=(ref.q_nb[a:b], ref.bias_per_sample_rad_s[a:b]))
             for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    for name, value in concat(parts).items():
        np.testing.assert_array_equal(value, getattr(ref, name), err_msg=name)
    np.testing.assert_array_equal(parts[-1].bias_rad_s, ref.bias_rad_s)
    turned = quat.multiply(ref.q_nb, quat.from_euler(np.pi / 2, 0.0, 0.0))
    out = AttitudeEstimator(EstimatorParams(mode="fused")).update_batch(
        *inputs(end, with_mag), fused=(turned, ref.bias_per_sample_rad_s))
    np.testing.assert_array_equal(out.q_nb[ref.aligned], turned[ref.aligned])
    np.testing.assert_array_equal(out.q_nb[~ref.aligned], ref.q_nb[~ref.aligned])


@pytest.mark.parametrize("mode", ["paper", "aided"])
def test_fused_outputs_are_given_to_fused_mode_only(mode):
    t, gyro, accel, mag = inputs("motion", True)
    ref = whole("fused", "motion", True)
    with pytest.raises(ValueError, match="fused mode"):
        AttitudeEstimator(EstimatorParams(mode=mode)).update_batch(t, gyro, accel, mag,
                                                                   fused=(ref.q_nb, ref.bias_per_sample_rad_s))


def test_once_fused_outputs_are_given_they_must_be_given_on():
    """Wrong shapes are refused before anything moves; after given outputs the fused filter has not
    moved, so running it (a chunk or a sample without them) is an error, not a wrong attitude."""
    t, gyro, accel, mag = inputs("motion", True)
    ref = whole("fused", "motion", True)
    est = AttitudeEstimator(EstimatorParams(mode="fused"))
    with pytest.raises(ValueError, match="attitude"):
        est.update_batch(t, gyro, accel, mag, fused=(ref.q_nb[:-1], ref.bias_per_sample_rad_s))
    assert est.summary is None
    est.update_batch(t[:2000], gyro[:2000], accel[:2000], mag[:2000],
                     fused=(ref.q_nb[:2000], ref.bias_per_sample_rad_s[:2000]))
    with pytest.raises(ValueError, match="given before"):
        est.update_batch(t[2000:], gyro[2000:], accel[2000:], mag[2000:])
    with pytest.raises(ValueError, match="given before"):
        est.update(int(t[2000]), gyro[2000], accel[2000], mag[2000])


@pytest.mark.parametrize("mode", MODES)
def test_one_sample_chunks_give_the_same_numbers_bit_for_bit(mode):
    ref = whole(mode, "motion", True)
    t, gyro, accel, mag = inputs("motion", True)
    est = AttitudeEstimator(EstimatorParams(mode=mode))
    parts = chunked(est, range(1, 1200), t, gyro, accel, mag)  # one by one through the window and past it
    for name, value in concat(parts).items():
        np.testing.assert_array_equal(value, getattr(ref, name), err_msg=name)


@pytest.mark.parametrize("with_mag", [True, False])
@pytest.mark.parametrize("end", ENDS)
@pytest.mark.parametrize("mode", MODES)
def test_update_per_sample_equals_update_batch(mode, end, with_mag):
    """The live path (preallocated one-row arrays, straight to the kernels) is update_batch on
    one-sample chunks: the same numbers, bit for bit (the brief asked for 1e-9)."""
    ref = whole(mode, end, with_mag)
    t, gyro, accel, mag = inputs(end, with_mag)
    est = AttitudeEstimator(EstimatorParams(mode=mode))
    out = [est.update(int(t[k]), gyro[k], accel[k], None if mag is None else mag[k]) for k in range(t.size)]
    assert [o.t_usec for o in out] == t.tolist()
    np.testing.assert_array_equal([o.aligned for o in out], ref.aligned)
    for field, name in (("q_nb", "q_nb"), ("rate_rad_s", "rate_rad_s"), ("innovation_rad_s", "innovation_rad_s"),
                        ("bias_rad_s", "bias_per_sample_rad_s")):
        np.testing.assert_array_equal(np.array([getattr(o, field) for o in out]), getattr(ref, name), err_msg=field)
    assert_same_summary(est.summary, ref.summary)
    # Each Estimate owns its arrays (the one-row buffers are reused).
    assert not np.shares_memory(out[-1].q_nb, out[-2].q_nb)


@pytest.mark.parametrize("with_mag", [True, False])
@pytest.mark.parametrize("end", ENDS)
@pytest.mark.parametrize("mode", MODES)
def test_compiled_engine_equals_the_reference_engine(mode, end, with_mag):
    """The reference engine is filterpy's AxisFilter per axis, FusionFilter.update and
    integration.step, sample by sample (fed here through update, as the live service does)."""
    ref = whole(mode, end, with_mag)
    t, gyro, accel, mag = inputs(end, with_mag)
    est = AttitudeEstimator(EstimatorParams(mode=mode), engine="reference")
    out = [est.update(int(t[k]), gyro[k], accel[k], None if mag is None else mag[k]) for k in range(t.size)]
    np.testing.assert_array_equal([o.aligned for o in out], ref.aligned)
    for field, name in (("q_nb", "q_nb"), ("rate_rad_s", "rate_rad_s"), ("innovation_rad_s", "innovation_rad_s"),
                        ("bias_rad_s", "bias_per_sample_rad_s")):
        diff = np.abs(np.array([getattr(o, field) for o in out]) - getattr(ref, name)).max()
        assert diff < 1e-9, (field, diff)
    assert_same_summary(est.summary, ref.summary)
    if mode == "fused":  # the fused bias moves: the comparison is not of constants
        assert np.ptp(ref.bias_per_sample_rad_s[ref.aligned], axis=0).max() > 1e-5


def test_reference_engine_in_chunks():
    t, gyro, accel, mag = inputs("motion", True)
    ref = whole("fused", "motion", True)
    parts = chunked(AttitudeEstimator(engine="reference"), [500, 1500, 1501], t, gyro, accel, mag)
    assert np.abs(concat(parts)["q_nb"] - ref.q_nb).max() < 1e-9


def window_end_reference(t, gyro, accel, p: EstimatorParams) -> tuple[int, bool]:
    """Where the alignment window ends, vectorized from its definition (EstimatorParams)."""
    n = t.size
    counts = np.arange(1, n + 1)[:, None]
    sums, sums_sq = np.cumsum(gyro, axis=0), np.cumsum(gyro * gyro, axis=0)
    mean = sums / counts
    var = np.maximum(sums_sq / counts - mean * mean, 0.0)
    adaptive = np.minimum(p.rest_gyro_rad_s, np.maximum(p.rest_gyro_floor_rad_s, p.rest_sigmas * np.sqrt(var)))
    threshold = np.where(counts >= p.min_rest_samples, adaptive, p.rest_gyro_rad_s)
    moving = np.zeros(n, dtype=bool)
    moving[1:] = np.any(np.abs(gyro[1:] - mean[:-1]) > threshold[:-1], axis=1)
    moving |= np.abs(np.linalg.norm(accel, axis=1) - p.gravity_m_s2) > p.rest_accel_m_s2
    in_time = (t - t[0]) < p.align_window_s * 1e6
    stop = ~in_time | moving
    stop[0] = False
    end = int(np.argmax(stop)) if stop.any() else n
    return end, bool(end < n and moving[end] and in_time[end])


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 3.0), st.integers(1, 40), st.integers(5, 600) | st.integers(-2, 2),
       st.floats(1e-4, 3e-2), st.sampled_from([0.0, 0.01, 0.03, 0.2, 1.0]), st.booleans(), st.integers(1, 4))
def test_window_decides_as_its_definition(seed, window_s, min_rest, onset, noise, bump, spike, pieces):
    """Random rests (noise, a slow drift, an onset of motion, perhaps a specific-force spike),
    fed in a few chunks: the window ends where the vectorized definition says, and its outputs
    are the alignment and the mean rate of the samples so far. ``onset`` ≤ 2 puts the onset
    next to ``min_rest_samples``, where the threshold switches."""
    rng = np.random.default_rng(seed)
    n = 700
    if onset <= 2:
        onset = min_rest + onset
    t = 10**6 + np.cumsum(5000 + rng.integers(-500, 500, n))
    gyro = rng.normal(0, noise, (n, 3)) + np.linspace(0, 1e-3, n)[:, None]
    gyro[onset:, rng.integers(3)] += bump
    accel = np.tile([0.3, -0.2, -G], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    if spike:
        accel[rng.integers(1, n), 2] -= 2.0
    mag = np.tile([0.2, 0.05, 0.4], (n, 1)) + rng.normal(0, 0.01, (n, 3))
    mag[rng.random(n) < 0.05] = 0.0  # no field
    mag[rng.integers(n)] = np.nan
    gyro[0, 0] = -0.0
    p = EstimatorParams(mode="paper", align_window_s=window_s, min_rest_samples=min_rest)
    end, by_motion = window_end_reference(t, gyro, accel, p)
    est = AttitudeEstimator(p)
    cuts = sorted(rng.integers(0, n, pieces - 1))
    parts = chunked(est, cuts, t, gyro, accel, mag)
    out = concat(parts)
    if end == n:
        assert est.summary is None and not out["aligned"].any()
    else:
        assert (est.summary.samples, est.summary.ended_by_motion) == (end, by_motion)
        assert est.summary.bias_from_rest == (end >= min_rest)
    np.testing.assert_array_equal(out["aligned"], np.arange(n) >= end)
    # The outputs: as the batch path has always computed them (cumulative sums from row 0), bit for
    # bit, signs of zero included; and the alignment of the means so far.
    counts = np.arange(1, end + 1)[:, None]
    gyro_mean = np.cumsum(gyro[:end], axis=0) / counts
    for name, expected in (("bias_per_sample_rad_s", gyro_mean), ("rate_rad_s", gyro[:end] - gyro_mean)):
        np.testing.assert_array_equal(out[name][:end], expected)
        np.testing.assert_array_equal(np.signbit(out[name][:end]), np.signbit(expected))
    has_mag = np.all(np.isfinite(mag[:end]), axis=1) & np.any(mag[:end] != 0.0, axis=1)
    n_mag = np.cumsum(has_mag)
    accel_mean = np.cumsum(accel[:end], axis=0) / counts
    mag_mean = np.cumsum(np.where(has_mag[:, None], mag[:end], 0.0), axis=0) / np.maximum(n_mag, 1)[:, None]
    np.testing.assert_array_equal(out["q_nb"][:end], running_alignment(accel_mean, mag_mean, n_mag > 0, 0.0))
    for k in range(0, end, 37):
        expected = alignment.align(accel_mean[k], mag_mean[k] if n_mag[k] else None).q_nb
        assert np.abs(out["q_nb"][k] - expected).max() < 1e-12


def test_chunk_inside_the_window_then_empty_chunks():
    t, gyro, accel, mag = inputs("motion", True)
    est = AttitudeEstimator()
    first = est.update_batch(t[:300], gyro[:300], accel[:300], mag[:300])
    assert first.summary is None and not first.aligned.any() and not est.aligned
    np.testing.assert_array_equal(first.bias_rad_s, first.bias_per_sample_rad_s[-1])
    empty = est.update_batch(t[:0], gyro[:0], accel[:0], None)
    assert empty.q_nb.shape == (0, 4) and empty.summary is None
    np.testing.assert_array_equal(empty.bias_rad_s, first.bias_rad_s)
    rest = est.update_batch(t[300:], gyro[300:], accel[300:], mag[300:])
    assert rest.summary is est.summary and rest.summary.samples == 800
    after = est.update_batch(t[:0], gyro[:0], accel[:0], mag[:0])
    assert after.summary is est.summary
    np.testing.assert_array_equal(after.bias_rad_s, rest.bias_rad_s)
    np.testing.assert_array_equal(rest.bias_rad_s, whole("fused", "motion", True).bias_rad_s)


def test_zero_length_window_in_pieces():
    t = np.array([0, 5000, 10000, 2_010_000, 2_015_000]) + 10**6
    gyro = np.zeros((5, 3))
    gyro[3:, 2] = 1.0
    accel = np.tile([0, 0, -G], (5, 1))
    params = EstimatorParams(mode="paper", align_window_s=0.0, min_rest_samples=1, rate_walk_rad_s_sqrt_s=1e4)
    ref = estimate_batch(t, gyro, accel, None, params)
    assert ref.summary.samples == 1 and not ref.summary.ended_by_motion
    for cuts in ([1], [1, 2], [2, 3, 4]):
        parts = chunked(AttitudeEstimator(params), cuts, t, gyro, accel, None)
        np.testing.assert_array_equal(concat(parts)["q_nb"], ref.q_nb)


def test_argument_checks():
    with pytest.raises(ValueError, match="engine"):
        AttitudeEstimator(engine="fast")
    with pytest.raises(ValueError, match="must be"):
        AttitudeEstimator().update_batch(np.arange(5), np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="must be"):
        AttitudeEstimator().update_batch(np.arange(5), np.zeros((5, 3)), np.zeros((5, 3)), np.zeros((5, 2)))


def test_importing_the_estimator_does_not_import_filterpy_or_scipy_stats():
    code = ("import sys, estimator.attitude; "
            "print(sorted(m for m in ('filterpy', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
