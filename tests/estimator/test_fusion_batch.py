"""The compiled fused filter (estimator.fusion_batch) against the online FusionFilter, and the
vectorized start-up alignment against alignment.align, on motion like a BROAD trial: rest,
rotations with linear acceleration, a mid-trial rest, magnetic disturbances (a short one that
is rejected and a lasting one that becomes the new reference), samples without a field,
jittered Δt and a gap."""

from __future__ import annotations

import numpy as np
import pytest

from estimator import alignment, fusion_batch, integration
from estimator import quaternion as quat
from estimator.alignment import ideal_readings
from estimator.attitude import running_alignment
from estimator.fusion import FusionFilter, FusionParams
from tests.estimator.test_fusion import coordinated_turn

G = 9.80665
FIELD = np.array([0.2, 0.03, 0.45])  # gauss, NED
FS = 200.0


def random_rates(rng: np.random.Generator, t: np.ndarray, terms: int, max_hz: float, amplitude: float) -> np.ndarray:
    """Body rates (N, 3) rad/s: per axis a sum of ``terms`` sinusoids of random frequency (0.05 Hz
    to ``max_hz``) and phase."""
    omega = np.zeros((t.size, 3))
    for axis in range(3):
        for _ in range(terms):
            f, ph = rng.uniform(0.05, max_hz), rng.uniform(0, 2 * np.pi)
            omega[:, axis] += amplitude * np.sin(2 * np.pi * f * t + ph)
    return omega


def broad_like(seed: int, duration_s: float = 90.0):
    """Raw gyro (with bias and noise), specific force, field (N, 3) and Δt (N,), and what happened."""
    rng = np.random.default_rng(seed)
    dt = np.full(int(duration_s * FS), 1.0 / FS) * rng.uniform(0.97, 1.03, int(duration_s * FS))
    dt[int(0.55 * dt.size)] = 0.08  # a gap
    t = np.cumsum(dt)
    omega = random_rates(rng, t, terms=4, max_hz=0.8, amplitude=0.5)
    moving = ((t > 5.0) & (t < 30.0)) | (t > 36.0)  # rest at the start and from 30 to 36 s
    omega[~moving] = 0.0
    q = integration.integrate(quat.from_euler(0.1, -0.05, 0.3), omega, dt)
    accel, mag = ideal_readings(q, FIELD, G)
    accel = accel + np.where(moving[:, None], rng.normal(0, 1.5, (t.size, 3)), 0.0)  # linear acceleration
    accel += rng.normal(0, 0.05, accel.shape)
    mag = mag + rng.normal(0, 0.003, mag.shape)
    mag[(t > 12.0) & (t < 18.0)] += np.array([0.3, -0.2, 0.1])  # a magnet passes: rejected
    mag[t > 55.0] *= 1.4  # a lasting new field: accepted after mag_new_time_s of turning
    mag[rng.random(t.size) < 0.01] = 0.0  # samples without a field
    mag[int(0.45 * dt.size)] = np.nan
    gyro = omega + np.array([0.01, -0.02, 0.015]) + rng.normal(0, 0.004, omega.shape)
    return gyro, accel, mag, dt


def started(use_mag: bool, has_heading: bool, declination_rad: float = 0.2) -> FusionFilter:
    f = FusionFilter(FusionParams(), declination_rad=declination_rad, use_mag=use_mag)
    f.start(quat.from_euler(0.12, -0.04, 0.0 if not has_heading else 0.35), np.array([0.005, -0.01, 0.0]),
            has_heading, bias_sigma_rad_s=np.deg2rad(0.1), mag_ref_gauss=None)
    return f


def online(f: FusionFilter, gyro, accel, mag, dt):
    q = np.empty((dt.size, 4))
    bias = np.empty((dt.size, 3))
    seen = {"rest": False, "disturbed": False}
    refs = set()
    for k in range(dt.size):
        f.update(gyro[k], accel[k], None if mag is None else mag[k], float(dt[k]))
        q[k], bias[k] = f.q_nb, f.bias
        seen["rest"] |= f.diag.rest
        seen["disturbed"] |= f.diag.mag_disturbed
        if f.mag_ref is not None:
            refs.add(round(f.mag_ref[0], 1))
    return q, bias, seen, refs


STATE = ("q_gyr", "q_acc", "delta", "rest_time", "heading_known", "mag_ref", "mag_candidate",
         "mag_candidate_time", "mag_candidate_turn", "mag_undisturbed_time", "samples", "bias", "bias_p",
         "acc_disturbance", "acc_lp_prev")


def assert_same_state(a: FusionFilter, b: FusionFilter) -> None:
    for name in STATE:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
        else:
            np.testing.assert_allclose(np.asarray(x, dtype=float), np.asarray(y, dtype=float), rtol=0, atol=1e-9,
                                       err_msg=name)


@pytest.mark.parametrize(("use_mag", "has_heading"), [(True, True), (True, False), (False, False)])
def test_batch_equals_online(use_mag: bool, has_heading: bool) -> None:
    gyro, accel, mag, dt = broad_like(seed=11)
    mag_in = mag if use_mag else None
    f_on = started(use_mag, has_heading)
    q_on, b_on, seen, refs = online(f_on, gyro, accel, mag_in, dt)
    f_b = started(use_mag, has_heading)
    q_b, b_b = fusion_batch.run(f_b, gyro, accel, mag_in, dt)
    assert np.abs(q_b - q_on).max() < 1e-9
    assert np.abs(b_b - b_on).max() < 1e-9
    assert_same_state(f_b, f_on)
    # The motion exercised the branches: rest, rejected disturbance, a new reference field.
    assert seen["rest"]
    if use_mag:
        assert seen["disturbed"] and len(refs) >= 2


def test_batch_equals_online_in_a_sustained_turn() -> None:
    """The disturbance estimate far from zero: each correction applied in part (κ ≪ 1)."""
    t, _, omega, accel, mag = coordinated_turn(rest_s=2.0, turn_s=20.0, after_s=5.0)
    dt = np.full(t.size, 1.0 / FS)
    gyro = omega + np.array([0.005, -0.003, 0.002])
    f_on = started(True, True)
    q_on, b_on = np.empty((t.size, 4)), np.empty((t.size, 3))
    most = 0.0
    for k in range(t.size):
        f_on.update(gyro[k], accel[k], mag[k], float(dt[k]))
        q_on[k], b_on[k] = f_on.q_nb, f_on.bias
        most = max(most, f_on.diag.accel_disturbance)
    assert most > 10.0
    f_b = started(True, True)
    q_b, b_b = fusion_batch.run(f_b, gyro, accel, mag, dt)
    assert np.abs(q_b - q_on).max() < 1e-9
    assert np.abs(b_b - b_on).max() < 1e-9
    assert_same_state(f_b, f_on)


def test_batch_and_online_take_turns() -> None:
    """Batch, then online, then batch again continues exactly like one online run."""
    gyro, accel, mag, dt = broad_like(seed=12, duration_s=40.0)
    f_on = started(True, True)
    q_on, _, _, _ = online(f_on, gyro, accel, mag, dt)
    f = started(True, True)
    a, b = 3000, 3500
    q1, _ = fusion_batch.run(f, gyro[:a], accel[:a], mag[:a], dt[:a])
    q2, _, _, _ = online(f, gyro[a:b], accel[a:b], mag[a:b], dt[a:b])
    q3, _ = fusion_batch.run(f, gyro[b:], accel[b:], mag[b:], dt[b:])
    assert np.abs(np.concatenate([q1, q2, q3]) - q_on).max() < 1e-9
    assert_same_state(f, f_on)


def test_batch_rejects_bad_shapes() -> None:
    f = started(True, True)
    with pytest.raises(ValueError, match="must be"):
        fusion_batch.run(f, np.zeros((5, 3)), np.zeros((4, 3)), None, np.full(5, 0.01))


def test_running_alignment_equals_align_per_sample() -> None:
    rng = np.random.default_rng(3)
    n = 400
    accel = np.array([0.3, -0.2, -G]) + rng.normal(0, 0.5, (n, 3))
    accel[50] = [G, 0.0, 0.0]  # pitch 90°: roll set to 0
    mag = np.array([0.2, 0.05, 0.4]) + rng.normal(0, 0.05, (n, 3))
    mag[60] = [0.0, 0.0, 0.5]  # field along gravity: no heading
    has_mag = rng.random(n) < 0.8
    q = running_alignment(accel, mag, has_mag, 0.3)
    for k in range(n):
        expected = alignment.align(accel[k], mag[k] if has_mag[k] else None, 0.3).q_nb
        assert np.abs(q[k] - expected).max() < 1e-12
    with pytest.raises(ValueError, match="finite, nonzero"):
        running_alignment(np.vstack([accel[:3], [0.0, 0.0, 0.0]]), mag[:4], has_mag[:4], 0.0)


@pytest.mark.parametrize("use_mag", [True, False])
def test_state_in_chunks_equals_one_run(use_mag: bool) -> None:
    """FusionState keeps its arrays between calls: chunks of any length (one sample, empty)
    continue bit for bit, and write_to gives the FusionFilter that run() leaves."""
    gyro, accel, mag, dt = broad_like(seed=13, duration_s=40.0)
    mag_in = mag if use_mag else None
    f_whole = started(use_mag, True)
    q_whole, b_whole = fusion_batch.run(f_whole, gyro, accel, mag_in, dt)
    state = fusion_batch.FusionState(started(use_mag, True))
    bounds = [0, 1, 2, 2, 500, 501, 3000, 6999, dt.size]
    parts = [state.run(gyro[a:b], accel[a:b], None if mag_in is None else mag_in[a:b], dt[a:b])
             for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    np.testing.assert_array_equal(np.concatenate([q for q, _ in parts]), q_whole)
    np.testing.assert_array_equal(np.concatenate([b for _, b in parts]), b_whole)
    f = started(use_mag, True)
    state.write_to(f)
    assert_same_state(f, f_whole)
