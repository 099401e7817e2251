"""calib.calibrate on arrays: the whole pipeline, and the data it refuses."""

import numpy as np
import pytest
from scipy.signal import lfilter

from calib.calibrate import CalibParams, calibrate
from calib.errors import CalibrationError

RATE = 200.0
G = 9.80665


def rest_data(seconds=60.0, seed=40, bias=(0.004, -0.003, 0.002)):
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    drift = lfilter([1.0], [1.0, -1.2, 0.5], 2e-3 * rng.standard_normal((n + 500, 3)), axis=0)[500:]
    gyro = np.asarray(bias) + drift + 1e-3 * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, -G]) + 0.01 * rng.standard_normal((n, 3))
    mag = np.array([0.2322, 0.0527, -0.5289]) + 0.001 * rng.standard_normal((n, 3))
    return t, gyro, accel, mag


def test_pipeline_on_rest_data():
    t, gyro, accel, mag = rest_data()
    res = calibrate(t, gyro, accel, mag, CalibParams(max_order=4))
    assert len(res.search.segments) == 1 and res.rate_hz == pytest.approx(RATE)
    model = res.gyro_model()
    for a, b in zip(res.axes, (0.004, -0.003, 0.002), strict=True):
        assert a.fit.order == 2
        assert abs(a.cleaned.bias - b) < 4.5 * a.bias_stderr_rad_s
        assert a.stationarity.stationary and a.whiteness.p_value > 1e-3
        assert a.allan_read.arw_rad_sqrt_s is not None
    assert model.x.ar == res.axes[0].fit.coeffs and model.x.meas_var == res.axes[0].fit.meas_var
    assert not res.accel.identifiable
    assert res.mag.inclination_deg == pytest.approx(-65.77, abs=0.2)


def test_data_it_refuses():
    t, gyro, accel, mag = rest_data(30.0)
    with pytest.raises(CalibrationError, match="all zeros"):
        calibrate(t, np.zeros_like(gyro), accel, mag)
    with pytest.raises(CalibrationError, match="only 4.00 s"):
        calibrate(t, gyro, accel, mag, ranges=[(1.0, 5.0)])
    rng = np.random.default_rng(41)
    with pytest.raises(CalibrationError, match="no stationary segment of at least 10 s"):
        calibrate(t, gyro + 0.3 * rng.standard_normal(gyro.shape), accel + 2.0 * rng.standard_normal(accel.shape))
    quantized = np.where(t[:, None] < 0, 0.0, 0.001 * np.ones_like(gyro))
    quantized[rng.random(t.size) < 0.3, 0] = 0.0  # one axis moves, the others are stuck at one count
    with pytest.raises(CalibrationError, match="gyro y is constant"):
        calibrate(t, quantized, accel, ranges=[(0.0, 29.0)])
