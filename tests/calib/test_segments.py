"""Rest detection on synthetic IMU arrays: pick-up, motor-idle vibration, slow turns, gaps."""

import numpy as np
import pytest

from calib.errors import CalibrationError
from calib.segments import RestParams, blocks, find_rest, given_segments

G = 9.80665
RATE = 200.0


def rest_accel(n: int, tilt_rad: float = 0.0) -> np.ndarray:
    """Specific force at rest, tilted about x by ``tilt_rad``."""
    f = np.array([0.0, G * np.sin(tilt_rad), -G * np.cos(tilt_rad)])
    return np.broadcast_to(f, (n, 3)).copy()


def recording(seed: int = 0):
    """120 s at 200 Hz: rest 0–40 s, picked up and turned 40–50 s, rest (tilted 30°) 50–85 s,
    motors idling 85–105 s (vibration at 73 Hz plus broadband), rest 105–112 s (too short)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(120 * RATE)) / RATE
    n = t.size
    gyro = 0.002 * rng.standard_normal((n, 3)) + np.array([0.005, -0.004, 0.003])
    accel = rest_accel(n) + 0.02 * rng.standard_normal((n, 3))
    up = (t >= 40) & (t < 50)
    # Picked up by hand: slow swings of ~0.5 rad/s plus tremor, accelerations of ~1 m/s².
    gyro[up] += 0.5 * np.sin(2 * np.pi * 0.3 * t[up])[:, None] + 0.05 * rng.standard_normal((up.sum(), 3))
    accel[up] += 1.0 * np.sin(2 * np.pi * 0.7 * t[up])[:, None] + 0.3 * rng.standard_normal((up.sum(), 3))
    tilted = (t >= 50) & (t < 85)
    accel[tilted] = rest_accel(tilted.sum(), np.deg2rad(30)) + 0.02 * rng.standard_normal((tilted.sum(), 3))
    idle = (t >= 85) & (t < 105)
    accel[idle] = rest_accel(idle.sum(), np.deg2rad(30)) + 2.0 * np.sin(2 * np.pi * 73 * t[idle])[:, None] \
        + 0.5 * rng.standard_normal((idle.sum(), 3))
    gyro[idle] += 0.03 * np.sin(2 * np.pi * 73 * t[idle] + 1.0)[:, None] + 0.01 * rng.standard_normal((idle.sum(), 3))
    moving = t >= 112
    gyro[moving] += 0.3
    accel[moving] = rest_accel(moving.sum()) + 0.5 * rng.standard_normal((moving.sum(), 3))
    return t, gyro, accel


def test_pick_up_and_motor_idle_are_not_rest():
    t, gyro, accel = recording()
    found = find_rest(t, gyro, accel, RestParams(window_s=1.0, min_segment_s=10.0, trim_s=1.0))
    spans = [(s.t_start_s, s.t_end_s) for s in found.segments]
    assert len(spans) == 2, spans
    (a0, a1), (b0, b1) = spans
    # Each rest, less at most one window at each transition and the 1 s trim.
    assert 1.0 <= a0 <= 1.01 and 37.9 <= a1 <= 39.0
    assert 51.0 <= b0 <= 52.01 and 82.9 <= b1 <= 84.0
    assert all(s.source == "detected" for s in found.segments)
    # The 7 s rest after the motors stop is too short and is listed as skipped.
    assert len(found.skipped_short) == 1 and 104.0 <= found.skipped_short[0][0] <= 106.0
    assert found.failed["gyro_variance"] > 0 and found.failed["accel_variance"] > 0
    # Thresholds are reported: a few times the rest noise, far below the vibration.
    th = found.thresholds
    assert all(0.002**2 < v < 10 * 0.002**2 for v in th.gyro_var_max)
    assert all(0.02**2 < v < 10 * 0.02**2 for v in th.accel_var_max)
    np.testing.assert_allclose(th.gyro_mean_ref_rad_s, [0.005, -0.004, 0.003], atol=1e-3)


def test_slow_turn_with_low_variance_is_rejected_by_the_mean_rate():
    rng = np.random.default_rng(1)
    t = np.arange(int(60 * RATE)) / RATE
    gyro = 0.002 * rng.standard_normal((t.size, 3))
    accel = rest_accel(t.size) + 0.02 * rng.standard_normal((t.size, 3))
    turning = (t >= 20) & (t < 40)
    gyro[turning, 2] += np.deg2rad(5.0)  # a level turntable at 5 °/s: accel unchanged
    found = find_rest(t, gyro, accel, RestParams())
    assert found.failed["gyro_mean"] == 20
    for s in found.segments:
        assert s.t_end_s < 20.0 or s.t_start_s >= 40.0


def test_a_log_without_rest_finds_none():
    rng = np.random.default_rng(2)
    t = np.arange(int(60 * RATE)) / RATE
    gyro = 0.2 * rng.standard_normal((t.size, 3))  # vibration everywhere: the quietest window is no rest
    accel = rest_accel(t.size) + 1.5 * rng.standard_normal((t.size, 3))
    found = find_rest(t, gyro, accel, RestParams())
    assert found.segments == ()


def test_windows_do_not_span_gaps():
    t = np.concatenate((np.arange(0, 30, 1 / RATE), np.arange(31, 60, 1 / RATE)))
    assert blocks(t) == [(0, 6000), (6000, t.size)]
    rng = np.random.default_rng(3)
    gyro = 0.002 * rng.standard_normal((t.size, 3))
    accel = rest_accel(t.size) + 0.02 * rng.standard_normal((t.size, 3))
    found = find_rest(t, gyro, accel, RestParams())
    assert len(found.segments) == 2
    assert found.segments[0].t_end_s < 30 and found.segments[1].t_start_s > 31


def test_given_segments_split_at_gaps_and_are_checked():
    t = np.concatenate((np.arange(0, 30, 1 / RATE), np.arange(31, 60, 1 / RATE)))
    rng = np.random.default_rng(4)
    gyro = 0.002 * rng.standard_normal((t.size, 3))
    accel = rest_accel(t.size) + 0.02 * rng.standard_normal((t.size, 3))
    got = given_segments(t, gyro, accel, [(5.0, 50.0)], RestParams())
    assert [(round(s.t_start_s, 3), round(s.t_end_s, 3)) for s in got.segments] == [(5.0, 29.995), (31.0, 50.0)]
    assert all(s.source == "given" and s.rest_fraction == 1.0 for s in got.segments)
    with pytest.raises(CalibrationError, match="only 3.00 s"):
        given_segments(t, gyro, accel, [(10.0, 13.0)], RestParams())
    with pytest.raises(CalibrationError, match="outside the data"):
        given_segments(t, gyro, accel, [(100.0, 130.0)], RestParams())
    with pytest.raises(CalibrationError, match="overlap"):
        given_segments(t, gyro, accel, [(0.0, 20.0), (15.0, 29.0)], RestParams())
