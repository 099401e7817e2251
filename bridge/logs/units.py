"""MAVLink IMU messages ↔ SI units: the one module that knows each message's units.

* RAW_IMU as ArduPilot fills it, SCALED_IMU, SCALED_IMU2 and SCALED_IMU3: int16
  accel in milli-g, gyro in mrad/s, mag in milligauss. ArduPilot computes these
  from calibrated SI values and truncates toward zero
  (``GCS_Common.cpp``, ``send_raw_imu``/``send_scaled_imu``: accel·1000/9.80665,
  gyro·1000, mag in mG). True raw counts in RAW_IMU need the calibration file's
  ``[units]`` scale factors (:class:`RawScale`).
* HIGHRES_IMU: floats, accel m/s², gyro rad/s, mag gauss. ArduPilot before early
  2026 sent its magnetometer in µG (10⁶ too large); :func:`highres_mag_scale`
  detects that from the field's norm.

* Onboard logs: ArduPilot DataFlash ``IMU`` (GyrX/Y/Z rad/s, AccX/Y/Z m/s²) is SI already; its
  ``MAG`` is in milligauss (:func:`dataflash_mag_to_gauss`). PX4 ULog ``sensor_combined``
  (gyro_rad, accelerometer_m_s2, magnetometer_ga) and ``vehicle_magnetometer`` (magnetometer_ga)
  are SI/gauss; ``sensor_mag`` (x, y, z) is gauss too (:func:`ulog_mag_to_gauss`).

Inside mavatt everything is SI: rad/s, m/s², gauss.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from calib.model import Calibration

GRAVITY_M_S2 = 9.80665

# Milli-units used by RAW_IMU (ArduPilot) and SCALED_IMU*: value_SI = count × scale.
MILLI_G_TO_M_S2 = GRAVITY_M_S2 / 1000.0
MRAD_S_TO_RAD_S = 1e-3
MGAUSS_TO_GAUSS = 1e-3

INT16_MIN, INT16_MAX = -32768, 32767

# Earth's field is 0.22–0.67 G everywhere; anything beyond this is not a field in gauss.
PLAUSIBLE_FIELD_MAX_GAUSS = 10.0


@dataclass(frozen=True)
class RawScale:
    """Scale factors turning RAW_IMU counts into SI (the calibration file's ``[units]``).

    The defaults are ArduPilot's: RAW_IMU carries milli-g, mrad/s and milligauss.
    """

    accel_m_s2_per_count: float = MILLI_G_TO_M_S2
    gyro_rad_s_per_count: float = MRAD_S_TO_RAD_S
    mag_gauss_per_count: float = MGAUSS_TO_GAUSS
    # ArduPilot truncates toward zero when it packs; on average that shrinks every
    # nonzero reading by half a count. Undo that on average (see ``scaled_to_si``).
    truncated: bool = True


ARDUPILOT_SCALE = RawScale()


def raw_scale(cal: Calibration | None) -> RawScale:
    """The scale of a calibration's ``[units]`` (each factor it leaves out ArduPilot's); the
    factors are then the counts' own, not truncated. ArduPilot's scale without any."""
    if cal is None or not cal.units.given:
        return ARDUPILOT_SCALE
    given = cal.units
    d = ARDUPILOT_SCALE
    return RawScale(
        accel_m_s2_per_count=given.accel_m_s2_per_count or d.accel_m_s2_per_count,
        gyro_rad_s_per_count=given.gyro_rad_s_per_count or d.gyro_rad_s_per_count,
        mag_gauss_per_count=given.mag_gauss_per_count or d.mag_gauss_per_count,
        truncated=False,
    )


def _untruncate(counts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Expected value of x given trunc(x) = counts, for x dithered over a count.

    trunc(x) = n ≠ 0 holds for x in [n, n + 1) (n > 0) or (n − 1, n] (n < 0), whose
    middle is n ± ½; n = 0 holds for x in (−1, 1), whose middle is 0.
    """
    return counts + 0.5 * np.sign(counts)


def scaled_to_si(
    acc: ArrayLike, gyro: ArrayLike, mag: ArrayLike, scale: RawScale = ARDUPILOT_SCALE
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """RAW_IMU / SCALED_IMU* integer fields (..., 3) → (gyro rad/s, accel m/s², mag gauss).

    With ``scale.truncated`` the half-count bias of truncation toward zero is
    removed from gyro and accel (for a signal that moves over more than a count,
    which noise guarantees for real sensors); mag is left as is.
    """
    acc = np.asarray(acc, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    if scale.truncated:
        acc = _untruncate(acc)
        gyro = _untruncate(gyro)
    return (
        gyro * scale.gyro_rad_s_per_count,
        acc * scale.accel_m_s2_per_count,
        np.asarray(mag, dtype=float) * scale.mag_gauss_per_count,
    )


def scaled_rows_to_si(values: NDArray[np.float64], scale: RawScale = ARDUPILOT_SCALE) -> tuple[NDArray, ...]:
    """Rows of RAW_IMU / SCALED_IMU* fields (N, 9: accel, gyro, mag counts, as floats) → gyro
    rad/s, accel m/s², mag gauss (N, 3 each), ``finite`` and ``saturated`` (N,), in one compiled
    pass. The numbers of :func:`scaled_to_si` after what :func:`bridge.logs.imu_messages.to_si` does
    first: a row with a non-finite gyro or accel field has zero gyro and accel, a non-finite
    mag field is 0; a row is saturated when a gyro or accel field sits at an int16 limit."""
    v = np.ascontiguousarray(values, dtype=np.float64)
    n = v.shape[0]
    gyro, acc, mag = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    finite, saturated = np.empty(n, np.bool_), np.empty(n, np.bool_)
    _scaled_rows(v, scale.accel_m_s2_per_count, scale.gyro_rad_s_per_count, scale.mag_gauss_per_count,
                 scale.truncated, gyro, acc, mag, finite, saturated)
    return gyro, acc, mag, finite, saturated


@numba.njit(cache=True, nogil=True)
def _scaled_rows(v, acc_scale, gyro_scale, mag_scale, truncated, gyro, acc, mag, finite, saturated
                 ):  # pragma: no cover - compiled
    for k in range(v.shape[0]):
        ok = True
        sat = False
        for j in range(6):
            x = v[k, j]
            ok = ok and math.isfinite(x)
            sat = sat or x == INT16_MIN or x == INT16_MAX
        finite[k] = ok
        saturated[k] = sat
        for j in range(3):
            a = v[k, j] if ok else 0.0
            g = v[k, 3 + j] if ok else 0.0
            if truncated:  # _untruncate: x + ½·sign(x)
                a = a + 0.5 * (1.0 if a > 0 else (-1.0 if a < 0 else 0.0))
                g = g + 0.5 * (1.0 if g > 0 else (-1.0 if g < 0 else 0.0))
            acc[k, j] = a * acc_scale
            gyro[k, j] = g * gyro_scale
            m = v[k, 6 + j]
            mag[k, j] = (m if math.isfinite(m) else 0.0) * mag_scale


def si_to_scaled(
    gyro_rad_s: ArrayLike, accel_m_s2: ArrayLike, mag_gauss: ArrayLike
) -> tuple[NDArray[np.int16], NDArray[np.int16], NDArray[np.int16]]:
    """SI (..., 3) → RAW_IMU/SCALED_IMU int16 (acc mG, gyro mrad/s, mag mG), as ArduPilot packs.

    Truncates toward zero and saturates at the int16 limits. Returns (acc, gyro, mag).
    """

    def pack(v: ArrayLike, multiplier: float, divisor: float = 1.0) -> NDArray[np.int16]:
        # The same operation order as ArduPilot (accel·1000/g), so −1 g packs to −1000, not −999.
        counts = np.trunc(np.asarray(v, dtype=float) * multiplier / divisor)
        return np.clip(counts, INT16_MIN, INT16_MAX).astype(np.int16)

    return (
        pack(accel_m_s2, 1000.0, GRAVITY_M_S2),
        pack(gyro_rad_s, 1000.0),
        pack(mag_gauss, 1000.0),
    )


def highres_mag_scale(mag_norm_gauss: float) -> float:
    """Factor that brings HIGHRES_IMU's magnetometer to gauss, judged from a typical field norm.

    ArduPilot firmware before early 2026 sent µG (≈ 5·10⁵ for Earth's field) where
    the message defines gauss; a norm beyond any physical field means that, and
    the factor is 10⁻⁶. Otherwise 1.
    """
    if mag_norm_gauss > PLAUSIBLE_FIELD_MAX_GAUSS * 1e3:
        return 1e-6
    return 1.0


def saturation_limits_si(scale: RawScale = ARDUPILOT_SCALE) -> tuple[float, float]:
    """Largest magnitudes (gyro rad/s, accel m/s²) an int16 field can carry at ``scale``.

    A sample with any gyro or accel component at the int16 limit is saturated.
    """
    return (INT16_MAX * scale.gyro_rad_s_per_count, INT16_MAX * scale.accel_m_s2_per_count)


def dataflash_mag_to_gauss(mag_mgauss: ArrayLike) -> NDArray[np.float64]:
    """ArduPilot DataFlash ``MAG`` MagX/Y/Z (milligauss, body FRD) → gauss."""
    return np.asarray(mag_mgauss, dtype=float) * MGAUSS_TO_GAUSS


def ulog_mag_to_gauss(mag_ga: ArrayLike) -> NDArray[np.float64]:
    """PX4 ULog magnetometer fields (``magnetometer_ga[i]``, ``sensor_mag`` x/y/z: gauss, FRD) → gauss."""
    return np.asarray(mag_ga, dtype=float)
