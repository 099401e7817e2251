"""The IMU messages mavatt reads, how to pick one, and their conversion to SI samples.

``--imu auto`` picks, per vehicle, the message with the highest rate whose gyro
and accelerometer carry data (ArduPilot SITL's SCALED_IMU3 is all zeros);
ties go in the order of :data:`SOURCES`: HIGHRES_IMU (floats), RAW_IMU,
SCALED_IMU, SCALED_IMU2, SCALED_IMU3.

Onboard logs (:data:`ONBOARD_SOURCES`, no MAVLink id): ArduPilot DataFlash ``IMU`` instances
``imu0``, ``imu1``, ``imu2`` (the primary first among equal rates) and PX4 ULog
``sensor_combined``; their readers (:mod:`bridge.logs.dataflash`, :mod:`bridge.logs.ulog`) fill the nine
fields with SI floats (mag in gauss, the latest magnetometer sample held).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.errors import InputError
from bridge.logs import units

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImuSource:
    """One IMU message type: its name for ``--imu``, MAVLink id and time field."""

    name: str
    msgid: int  # -1 for onboard-log sources (not MAVLink messages)
    time_field: str  # "time_usec" or "time_boot_ms"
    floats: bool  # HIGHRES_IMU and onboard logs: SI floats; the others int16 milli-units


SOURCES = (
    ImuSource("highres_imu", 105, "time_usec", True),
    ImuSource("raw_imu", 27, "time_usec", False),
    ImuSource("scaled_imu", 26, "time_boot_ms", False),
    ImuSource("scaled_imu2", 116, "time_boot_ms", False),
    ImuSource("scaled_imu3", 129, "time_boot_ms", False),
)
ONBOARD_SOURCES = (
    ImuSource("imu0", -1, "time_usec", True),
    ImuSource("imu1", -1, "time_usec", True),
    ImuSource("imu2", -1, "time_usec", True),
    ImuSource("sensor_combined", -1, "time_usec", True),
)
BY_NAME = {s.name: s for s in SOURCES}
BY_MSGID = {s.msgid: s for s in SOURCES}
ONBOARD_BY_NAME = {s.name: s for s in ONBOARD_SOURCES}
IMU_CHOICES = ("auto",) + tuple(BY_NAME) + tuple(ONBOARD_BY_NAME)
TIE_RATIO = 1.02

FIELDS = ("xacc", "yacc", "zacc", "xgyro", "ygyro", "zgyro", "xmag", "ymag", "zmag")


def sample_row(msg, source: ImuSource) -> tuple[int, tuple[float, ...]]:
    """(time in µs, the nine acc/gyro/mag fields in message units) of one decoded message."""
    t = getattr(msg, source.time_field)
    t_usec = int(t) if source.time_field == "time_usec" else int(t) * 1000
    return t_usec, tuple(getattr(msg, f) for f in FIELDS)


@dataclass
class RawStream:
    """One (system id, IMU source) as read: times, fields in message units, and record indices.

    The tlog scan fills lists; the onboard readers fill numpy arrays ((N,), (N, 9), (N,)).
    """

    sysid: int
    source: ImuSource
    t_usec: list[int]
    values: list[tuple[float, ...]]
    record_index: list[int]

    def arrays(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
        return (
            np.asarray(self.t_usec, dtype=np.int64),
            np.asarray(self.values, dtype=float).reshape(-1, 9),
            np.asarray(self.record_index, dtype=np.int64),
        )

    def rate_hz(self) -> float:
        """Typical rate: the inverse of the median forward interval (0 with fewer than 2 samples)."""
        t = np.asarray(self.t_usec, dtype=np.int64)
        steps = np.diff(t)
        steps = steps[steps > 0]
        return 1e6 / float(np.median(steps)) if steps.size else 0.0

    def has_motion_data(self) -> bool:
        """True when some gyro or accelerometer field is nonzero."""
        return any(any(v[:6]) for v in self.values[:2000]) or any(any(v[:6]) for v in self.values[-2000:])


def choose_stream(streams: dict[tuple[int, str], RawStream], imu: str, sysid: int) -> RawStream:
    """The stream of vehicle ``sysid`` that ``--imu`` selects (see module docstring)."""
    candidates = [s for (sid, _), s in streams.items() if sid == sysid]
    if imu != "auto":
        for s in candidates:
            if s.source.name == imu:
                if not s.has_motion_data():
                    raise InputError(f"{imu.upper()} of system {sysid} carries no gyro/accelerometer data")
                return s
        found = ", ".join(sorted(s.source.name.upper() for s in candidates)) or "none"
        raise InputError(f"no {imu.upper()} from system {sysid} (IMU messages found: {found})")
    usable = [s for s in candidates if s.has_motion_data()]
    if not usable:
        raise InputError(f"system {sysid} sends IMU messages without gyro/accelerometer data")
    rates = {id(s): s.rate_hz() for s in usable}
    best = max(rates.values())
    # Rates within 2 % are a tie (time_boot_ms streams quantize their intervals to 1 ms).
    tied = [s for s in usable if rates[id(s)] >= best / TIE_RATIO]
    order = {s.name: i for i, s in enumerate(SOURCES + ONBOARD_SOURCES)}
    return min(tied, key=lambda s: order[s.source.name])


@dataclass
class Samples:
    """IMU samples in SI: t (N,) µs; gyro rad/s, accel m/s², mag gauss (N, 3) body FRD."""

    t_usec: NDArray[np.int64]
    gyro_rad_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]
    mag_gauss: NDArray[np.float64]
    valid: NDArray[np.bool_]  # finite and not saturated
    saturated: int
    non_finite: int
    mag_rescaled: bool
    has_mag: bool


def mag_factor(stream: RawStream) -> float:
    """The factor :func:`to_si` applies to a stream's magnetometer: for HIGHRES_IMU
    :func:`bridge.logs.units.highres_mag_scale` of the median field norm, else 1."""
    if not stream.source.floats:
        return 1.0
    _, v, _ = stream.arrays()
    norms = np.linalg.norm(np.where(np.isfinite(v[:, 6:9]), v[:, 6:9], 0.0), axis=1)
    present = norms > 0
    return units.highres_mag_scale(float(np.median(norms[present]))) if present.any() else 1.0


def to_si(stream: RawStream, scale: units.RawScale = units.ARDUPILOT_SCALE, magnetometer_factor: float | None = None
          ) -> Samples:
    """Convert a stream's fields to SI, flagging saturated and non-finite samples.

    ``magnetometer_factor``: HIGHRES_IMU's field factor decided once for the whole stream (a
    streaming reader decides it on the log's start); None: :func:`mag_factor` of this stream.
    """
    t, v, _ = stream.arrays()
    rescaled = False
    if stream.source.floats:
        acc, gyro, mag = v[:, 0:3], v[:, 3:6], v[:, 6:9]
        finite = np.all(np.isfinite(v[:, :6]), axis=1)
        mag_si = np.where(np.isfinite(mag), mag, 0.0)
        saturated = np.zeros(t.size, dtype=bool)
        factor = mag_factor(stream) if magnetometer_factor is None else magnetometer_factor
        if factor != 1.0:
            rescaled = True
            mag_si = mag_si * factor
        gyro_si, acc_si = gyro.astype(float), acc.astype(float)
    else:
        gyro_si, acc_si, mag_si, finite, saturated = units.scaled_rows_to_si(v, scale)
    valid = finite & ~saturated
    return Samples(
        t_usec=t,
        gyro_rad_s=gyro_si,
        accel_m_s2=acc_si,
        mag_gauss=mag_si,
        valid=valid,
        saturated=int(np.count_nonzero(saturated & finite)),
        non_finite=int(np.count_nonzero(~finite)),
        mag_rescaled=rescaled,
        has_mag=bool(np.any(mag_si[valid] != 0.0)),
    )


@dataclass(frozen=True, slots=True)
class LiveSample:
    """One live IMU message in SI, exactly as :func:`to_si` converts it: body FRD, (3,) each.

    ``mag_gauss`` is HIGHRES_IMU's field as sent (the caller applies
    :func:`bridge.logs.units.highres_mag_scale`, decided once per stream); non-finite mag → 0.
    """

    t_usec: int
    gyro_rad_s: NDArray[np.float64]
    accel_m_s2: NDArray[np.float64]
    mag_gauss: NDArray[np.float64]
    saturated: bool
    finite: bool

    @property
    def valid(self) -> bool:
        return self.finite and not self.saturated


def live_sample(msg, source: ImuSource, scale: units.RawScale = units.ARDUPILOT_SCALE) -> LiveSample:
    """Convert one decoded IMU message, number for number as :func:`to_si` converts a stream."""
    t_usec, values = sample_row(msg, source)
    v = np.asarray(values, dtype=float)
    acc, gyro, mag = v[0:3], v[3:6], v[6:9]
    finite = bool(np.all(np.isfinite(v[:6])))
    mag = np.where(np.isfinite(mag), mag, 0.0)
    if source.floats:
        return LiveSample(t_usec, gyro.astype(float), acc.astype(float), mag, False, finite)
    saturated = bool(np.any(np.isin(v[:6], (units.INT16_MIN, units.INT16_MAX)))) and finite
    if not finite:
        acc, gyro = np.zeros(3), np.zeros(3)
    gyro_si, acc_si, mag_si = units.scaled_to_si(acc, gyro, mag, scale)
    return LiveSample(t_usec, gyro_si, acc_si, mag_si, saturated, finite)
