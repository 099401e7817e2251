"""MAVLink IMU messages → SI, one test per message type (bridge.logs.units, bridge.logs.imu_messages).

Every message is a real pymavlink message, packed to MAVLink 2 bytes and decoded back by our
codec, then taken apart by ``imu_messages.sample_row`` and converted by ``imu_messages.to_si``.

Why the half-count "untruncation": ArduPilot fills RAW_IMU and SCALED_IMU* from its calibrated
SI values with a C cast to int16, which truncates toward zero (``GCS_Common.cpp``:
``accel.x * 1000.0f / GRAVITY_MSS`` → int16). A reading of n > 0 therefore came from a value in
[n, n + 1), whose middle is n + ½ (n − ½ for n < 0). Taking n at face value shrinks every
nonzero reading by half a count on average: for the gyro that is a bias of 0.5 mrad/s
(0.029 °/s, 1.7° of heading per minute of integration), which a stationary bias estimate would
then partly absorb and partly not (it depends on the sign of the rate). ``scaled_to_si`` adds
the half count back to gyro and accelerometer (not to the magnetometer, which is only used for
a heading direction).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.logs import units
from bridge.logs.codec import MavlinkCodec
from bridge.logs.imu_messages import BY_NAME, RawStream, Samples, sample_row, to_si

G = units.GRAVITY_M_S2
MG = G / 1000.0  # m/s² per milli-g


def decoded(msg: mav.MAVLink_message) -> mav.MAVLink_message:
    """``msg`` after a trip through MAVLink 2 bytes (packed and decoded by our codec)."""
    codec = MavlinkCodec()
    frames = codec.feed(codec.pack(msg, sysid=1, compid=1))
    assert len(frames) == 1
    out = codec.decode(frames[0])
    assert out is not None and out.get_type() == msg.get_type()
    return out


def convert(name: str, msgs: list[mav.MAVLink_message],
            scale: units.RawScale = units.ARDUPILOT_SCALE) -> tuple[list[int], Samples]:
    source = BY_NAME[name]
    rows = [sample_row(decoded(m), source) for m in msgs]
    stream = RawStream(1, source, [t for t, _ in rows], [v for _, v in rows], list(range(len(rows))))
    return [t for t, _ in rows], to_si(stream, scale)


# acc (mG), gyro (mrad/s), mag (mG) as ArduPilot packs them, and the SI they stand for
ACC = (12, -7, -1001)
GYRO = (3, -250, 0)
MAG = (224, 80, -528)
ACC_SI = np.array([12.5, -7.5, -1001.5]) * MG
GYRO_SI = np.array([3.5e-3, -250.5e-3, 0.0])
MAG_SI = np.array([0.224, 0.080, -0.528])


def assert_scaled_sample(samples: Samples) -> None:
    np.testing.assert_allclose(samples.accel_m_s2[0], ACC_SI, rtol=0, atol=1e-12)
    np.testing.assert_allclose(samples.gyro_rad_s[0], GYRO_SI, rtol=0, atol=1e-15)
    np.testing.assert_allclose(samples.mag_gauss[0], MAG_SI, rtol=0, atol=1e-15)
    assert samples.valid.tolist() == [True] and samples.saturated == 0 and samples.non_finite == 0
    assert samples.has_mag and not samples.mag_rescaled


def test_raw_imu_ardupilot_milli_units_to_si() -> None:
    t, samples = convert("raw_imu", [mav.MAVLink_raw_imu_message(123_456_789, *ACC, *GYRO, *MAG, 0, 4500)])
    assert t == [123_456_789]  # time_usec as is
    assert_scaled_sample(samples)


def test_scaled_imu_milli_units_to_si_and_time_boot_ms_to_usec() -> None:
    t, samples = convert("scaled_imu", [mav.MAVLink_scaled_imu_message(98_765, *ACC, *GYRO, *MAG, 4500)])
    assert t == [98_765_000]
    assert_scaled_sample(samples)


def test_scaled_imu2_milli_units_to_si() -> None:
    t, samples = convert("scaled_imu2", [mav.MAVLink_scaled_imu2_message(4_000_001, *ACC, *GYRO, *MAG, 0)])
    assert t == [4_000_001_000]
    assert_scaled_sample(samples)


def test_scaled_imu3_milli_units_to_si() -> None:
    t, samples = convert("scaled_imu3", [mav.MAVLink_scaled_imu3_message(17, *ACC, *GYRO, *MAG, 0)])
    assert t == [17_000]
    assert_scaled_sample(samples)


def test_untruncation_adds_half_a_count_away_from_zero_except_at_zero() -> None:
    counts = np.array([[1, -1, 0], [1000, -1000, 32766]])
    gyro, acc, mag = units.scaled_to_si(counts, counts, counts)
    np.testing.assert_allclose(gyro, np.array([[1.5, -1.5, 0.0], [1000.5, -1000.5, 32766.5]]) * 1e-3)
    np.testing.assert_allclose(acc, np.array([[1.5, -1.5, 0.0], [1000.5, -1000.5, 32766.5]]) * MG)
    np.testing.assert_allclose(mag, counts * 1e-3)  # the magnetometer is taken as is
    exact = units.RawScale(truncated=False)
    gyro, acc, _ = units.scaled_to_si(counts, counts, counts, exact)
    np.testing.assert_allclose(gyro, counts * 1e-3)
    np.testing.assert_allclose(acc, counts * MG)


def test_untruncation_removes_the_half_count_bias_of_a_noisy_reading() -> None:
    """The reason for the half count: a rate of 5.3 mrad/s with noise, packed as ArduPilot packs it."""
    rng = np.random.default_rng(7)
    true_mrad_s = 5.3 + rng.normal(0.0, 2.0, 200_000)
    _, counts, _ = units.si_to_scaled(np.c_[true_mrad_s * 1e-3, np.zeros((true_mrad_s.size, 2))],
                                      np.zeros((true_mrad_s.size, 3)), np.zeros((true_mrad_s.size, 3)))
    naive = counts[:, 0].mean()
    gyro, _, _ = units.scaled_to_si(np.zeros_like(counts), counts, np.zeros_like(counts))
    assert abs(naive - 5.3) > 0.35  # truncation toward zero costs ~half a count
    assert abs(gyro[:, 0].mean() * 1e3 - 5.3) < 0.05


def test_si_to_scaled_uses_ardupilots_operation_order() -> None:
    """accel·1000/g, in that order: −1 g packs to exactly −1000 mG."""
    acc, gyro, mag = units.si_to_scaled([0.0, 0.0, 0.0], [0.0, 0.0, -G], [0.0, 0.0, 0.0])
    assert acc.tolist() == [0, 0, -1000] and acc.dtype == np.int16
    assert units.si_to_scaled([0, 0, 0], [G, 2 * G, -0.5 * G], [0, 0, 0])[0].tolist() == [1000, 2000, -500]
    # Specific forces of exactly n milli-g as float64 values: the operation order decides the
    # truncated count for many of them, and the packing must follow ArduPilot's.
    n = np.arange(-3000, 3001)
    accel = (n * G / 1000.0)[:, None] * np.ones(3)
    packed = units.si_to_scaled(np.zeros_like(accel), accel, np.zeros_like(accel))[0]
    ardupilot = np.trunc(accel * 1000.0 / G)
    other_order = np.trunc(accel * (1000.0 / G))
    assert np.count_nonzero(ardupilot != other_order) > 0  # the test can tell the orders apart
    np.testing.assert_array_equal(packed, ardupilot)


def test_si_to_scaled_truncates_toward_zero() -> None:
    acc, gyro, mag = units.si_to_scaled([0.0019, -0.0019, 0.0009], [1.99 * MG, -1.99 * MG, 0.4 * MG],
                                        [0.2249, -0.0801, -0.0005])
    assert gyro.tolist() == [1, -1, 0]
    assert acc.tolist() == [1, -1, 0]
    assert mag.tolist() == [224, -80, 0]


def test_si_to_scaled_saturates_at_the_int16_limits() -> None:
    acc, gyro, mag = units.si_to_scaled([40.0, -40.0, 1e9], [400.0, -400.0, -1e12], [100.0, -100.0, 0.0])
    assert gyro.tolist() == [32767, -32768, 32767]
    assert acc.tolist() == [32767, -32768, -32768]
    assert mag.tolist() == [32767, -32768, 0]
    gyro_max, accel_max = units.saturation_limits_si()
    assert gyro_max == pytest.approx(32.767) and accel_max == pytest.approx(32767 * MG)


def test_a_sample_at_an_int16_limit_is_saturated() -> None:
    msgs = [mav.MAVLink_raw_imu_message(1000 * k, *ACC, *GYRO, *MAG, 0, 0) for k in range(4)]
    msgs[1].xgyro = 32767
    msgs[2].zacc = -32768
    msgs[3].xmag = 32767  # the magnetometer's range says nothing about the motion
    _, samples = convert("raw_imu", msgs)
    assert samples.valid.tolist() == [True, False, False, True]
    assert samples.saturated == 2 and samples.non_finite == 0


def test_highres_imu_floats_are_si_already() -> None:
    acc, gyro, mag = (0.12, -0.25, -9.8175), (1.5e-3, -0.7, 2.25), (0.2240155, 0.0806392, -0.5289117)
    t, samples = convert("highres_imu", [mav.MAVLink_highres_imu_message(5_000_123, *acc, *gyro, *mag,
                                                                          1013.2, 0.0, 584.0, 25.0, 0x1FF, 0)])
    assert t == [5_000_123]
    # float32 on the wire: equal to the values rounded to float32, no untruncation, no scale
    np.testing.assert_array_equal(samples.accel_m_s2[0], np.float32(acc).astype(float))
    np.testing.assert_array_equal(samples.gyro_rad_s[0], np.float32(gyro).astype(float))
    np.testing.assert_array_equal(samples.mag_gauss[0], np.float32(mag).astype(float))
    assert not samples.mag_rescaled and samples.has_mag and samples.saturated == 0


def test_highres_imu_magnetometer_in_micro_gauss_is_detected_and_rescaled() -> None:
    """ArduPilot before 2026 sends HIGHRES_IMU's field ×10⁶ (µG): RAW_IMU xmag 224 ↔ 224015."""
    assert units.highres_mag_scale(0.58) == 1.0
    assert units.highres_mag_scale(5.0) == 1.0  # a strong local field in gauss is still gauss
    assert units.highres_mag_scale(5.8e5) == 1e-6
    assert units.highres_mag_scale(2.2e5) == 1e-6  # the weakest field on Earth, in µG
    micro = (224015.5, 80639.2, -528911.7)
    msgs = [mav.MAVLink_highres_imu_message(1000 * k, 0.0, 0.0, -G, 0.0, 0.0, 0.0, *micro,
                                            0.0, 0.0, 0.0, 0.0, 0x1FF, 0) for k in range(3)]
    _, samples = convert("highres_imu", msgs)
    assert samples.mag_rescaled
    np.testing.assert_allclose(samples.mag_gauss, np.tile(np.float32(micro).astype(float) * 1e-6, (3, 1)), rtol=1e-12)
    assert np.linalg.norm(samples.mag_gauss[0]) == pytest.approx(0.5800, abs=5e-4)


def test_round_trip_si_to_scaled_to_si_within_one_count() -> None:
    rng = np.random.default_rng(11)
    gyro = rng.uniform(-30.0, 30.0, (5000, 3))  # rad/s, inside the int16 range of mrad/s
    accel = rng.uniform(-300.0, 300.0, (5000, 3))  # m/s², inside ±32.7 g
    mag = rng.uniform(-0.7, 0.7, (5000, 3))  # gauss
    gyro[:10] = 0.0
    accel[:10] = 0.0
    acc_c, gyro_c, mag_c = units.si_to_scaled(gyro, accel, mag)
    gyro_back, accel_back, mag_back = units.scaled_to_si(acc_c, gyro_c, mag_c)
    assert np.max(np.abs(gyro_back - gyro)) <= 1e-3
    assert np.max(np.abs(accel_back - accel)) <= MG
    assert np.max(np.abs(mag_back - mag)) <= 1e-3
    # untruncation centres the error: at most half a count away from zero
    assert np.max(np.abs(gyro_back - gyro)[np.abs(gyro) >= 1e-3]) <= 0.5e-3 + 1e-12
    assert abs(np.mean(gyro_back - gyro)) < 2e-5


def _scaled_rows_numpy(v: np.ndarray, scale: units.RawScale) -> tuple[np.ndarray, ...]:
    """What to_si did with numpy before the compiled pass: the reference for scaled_rows_to_si."""
    acc, gyro, mag = v[:, 0:3], v[:, 3:6], v[:, 6:9]
    finite = np.all(np.isfinite(v[:, :6]), axis=1)
    mag = np.where(np.isfinite(mag), mag, 0.0)
    saturated = np.any(np.isin(v[:, :6], (units.INT16_MIN, units.INT16_MAX)), axis=1)
    gyro_si, acc_si, mag_si = units.scaled_to_si(np.where(finite[:, None], acc, 0),
                                                 np.where(finite[:, None], gyro, 0), mag, scale)
    return gyro_si, acc_si, mag_si, finite, saturated


_FIELD_VALUES = st.one_of(st.integers(units.INT16_MIN, units.INT16_MAX).map(float),
                          st.sampled_from([0.0, -0.0, np.nan, np.inf, -np.inf, float(units.INT16_MIN),
                                           float(units.INT16_MAX), 0.25, -7.5]))


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.lists(_FIELD_VALUES, min_size=9, max_size=9), max_size=40),
       truncated=st.booleans(), gyro_scale=st.sampled_from([1e-3, 0.0010652, 2.5e-4]))
def test_compiled_scaled_rows_match_the_numpy_conversion_bit_for_bit(rows, truncated, gyro_scale) -> None:
    v = np.array(rows, dtype=float).reshape(-1, 9)
    scale = units.RawScale(gyro_rad_s_per_count=gyro_scale, truncated=truncated)
    got = units.scaled_rows_to_si(v, scale)
    want = _scaled_rows_numpy(v, scale)
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and g.shape == w.shape
        assert g.tobytes() == w.tobytes()
