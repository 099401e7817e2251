"""How late a log's sensor data are against their stamps, from what the log says.

**The IMU** (:mod:`estimator.latency`): an autopilot low-passes gyro and accelerometer before it
logs or sends them.

1. ``--imu-delay-ms`` when given (0 turns the compensation off).
2. ArduPilot's cutoffs in the log (INS_GYRO_FILTER, INS_ACCEL_FILTER, Hz; 0: no filter), each a
   2nd-order Butterworth. Its logged IMU and its RAW_IMU, SCALED_IMU and HIGHRES_IMU are the
   filtered values, less half the stream's sample interval (below).
3. An ArduPilot log without them (a telemetry log recorded after the parameters were fetched):
   ArduPilot's defaults by vehicle (AP_InertialSensor: a rover or boat 4 Hz gyro and 10 Hz
   accelerometer, every other vehicle 20 and 20), labelled as assumed.
4. Anything else: no delay. PX4's logged sensor_combined integrates the raw samples (its
   low-pass feeds only the rate controller); an unknown source is taken as unfiltered.

ArduPilot's values are **point samples**: the filtered rate and specific force at the instant
the loop logs or sends them, stamped with that instant (AP_InertialSensor's ``get_gyro()`` under
``AP_HAL::micros64()`` in ``Write_IMU`` and the GCS's ``send_raw_imu``). The estimator integrates
each sample over the interval before its stamp (the mean rate of that interval, as PX4's
integrated samples are), so a point sample is taken half an interval early and the attitude
runs that much ahead: 1.25 ms at 400 Hz, 2.5 ms at 200 Hz, 10 ms in a 50 Hz telemetry stream (on
ArduPilot SITL's logs the estimate led its truth by 1.3–1.5 ms in the 400 Hz onboard log and
2.3–2.5 ms in the 200 Hz telemetry log). So the filter's delay is carried less half the stream's
sample interval — below zero where the half interval is the larger (a stream slower than about
45 Hz behind a 20 Hz filter): the attitude is then carried back, q ⊗ exp(ω·τ) with τ < 0, and
the fixes compared with an earlier state. ``--imu-delay-ms`` is carried as given.

**The receiver**: ArduPilot stamps a fix (GPS_RAW_INT ``time_usec``, DataFlash GPA ``SMS``) when
its driver receives it, after the receiver has computed and sent it; its own EKF takes the fix
as that much older (AP_GPS ``get_lag``): ``--gnss-delay-ms``, else GPSn_DELAY_MS / GPS_DELAY_MS
when set (> 0), else the u-blox driver's figure for an M8 and later, 120 ms. PX4's fixes come
with their own sample time (the ULog reader takes EKF2_GPS_DELAY off), and so do the
simulator's in this project's sense: no correction for anything but ArduPilot.

The autopilot is told by the log: a DataFlash log is ArduPilot's, a ULog PX4's, a telemetry
log's flight controller says so in its HEARTBEAT.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bridge.errors import ConfigError
from bridge.logs.contents import AUTOPILOT_ARDUPILOT
from estimator.latency import butterworth_delay_s

IMU_FILTER_PARAMS = ("INS_GYRO_FILTER", "INS_ACCEL_FILTER")
RECEIVER_DELAY_PARAMS = ("GPS1_DELAY_MS", "GPS_DELAY_MS")  # ArduPilot 4.5 and later, and before
DELAY_PARAMS = IMU_FILTER_PARAMS + RECEIVER_DELAY_PARAMS
MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT = 10, 11
ARDUPILOT_DEFAULT_HZ = 20.0, 20.0  # gyro, accelerometer
ARDUPILOT_ROVER_DEFAULT_HZ = 4.0, 10.0
ARDUPILOT_RECEIVER_DEFAULT_MS = 120.0  # AP_GPS_UBLOX::get_lag, u-blox 7, M8, M9, M10, F9
MAX_DELAY_MS = 500.0


@dataclass(frozen=True)
class SensorDelays:
    """The gyro's and the accelerometer's delay (s), where they come from; the receiver's lag not
    yet taken off its fixes' stamps (s), and where that comes from (summary texts)."""

    gyro_s: float = 0.0
    accel_s: float = 0.0
    source: str = "none"
    receiver_s: float = 0.0
    receiver_source: str = "none"

    @property
    def fix_shift_usec(self) -> int:
        """What moves a fix's stamp onto the IMU's clock (:meth:`estimator.gnss.GnssFixes.lagged`):
        later by the accelerometer's delay, earlier by the receiver's lag."""
        return int(round((self.accel_s - self.receiver_s) * 1e6))


NO_DELAY = SensorDelays()


def sensor_delays(imu_delay_ms: float | None, gnss_delay_ms: float | None, params: dict[tuple[int, str], float],
                  autopilots: dict[int, tuple[int, int]], sysid: int, sample_interval_s: float = 0.0) -> SensorDelays:
    """The delays of system ``sysid``'s IMU and receiver (see the module's docstring for the order);
    ``sample_interval_s``: the IMU stream's (0 or not finite: unknown, none taken off)."""
    for flag, value in (("--imu-delay-ms", imu_delay_ms), ("--gnss-delay-ms", gnss_delay_ms)):
        if value is not None and not (0.0 <= value <= MAX_DELAY_MS):
            raise ConfigError(f"{flag} must be in 0..{MAX_DELAY_MS:g}, got {value:g}")
    autopilot, vehicle_type = autopilots.get(sysid, (None, 0))
    ardupilot = autopilot == AUTOPILOT_ARDUPILOT
    gyro_s, accel_s, source = _imu(imu_delay_ms, params, ardupilot, vehicle_type, sysid)
    half = 0.5 * sample_interval_s if math.isfinite(sample_interval_s) and sample_interval_s > 0.0 else 0.0
    if imu_delay_ms is None and half > 0.0 and (gyro_s > 0.0 or accel_s > 0.0):
        gyro_s, accel_s = gyro_s - half, accel_s - half
        source += f", less half its {2e3 * half:.3g} ms sample interval, as point samples"
    if gnss_delay_ms is not None:
        receiver_s, receiver_source = gnss_delay_ms * 1e-3, "--gnss-delay-ms"
    elif ardupilot:
        set_ms = [(name, v) for name in RECEIVER_DELAY_PARAMS if (v := params.get((sysid, name))) is not None
                  and math.isfinite(v) and 0.0 < v <= MAX_DELAY_MS]
        receiver_s, receiver_source = ((set_ms[0][1] * 1e-3, f"{set_ms[0][0]} {set_ms[0][1]:g} ms") if set_ms else
                                       (ARDUPILOT_RECEIVER_DEFAULT_MS * 1e-3, "ArduPilot's u-blox lag"))
    else:
        receiver_s, receiver_source = 0.0, "none"
    return SensorDelays(gyro_s, accel_s, source, receiver_s, receiver_source)


def _imu(delay_ms: float | None, params: dict[tuple[int, str], float], ardupilot: bool, vehicle_type: int,
         sysid: int) -> tuple[float, float, str]:
    if delay_ms is not None:
        return delay_ms * 1e-3, delay_ms * 1e-3, "--imu-delay-ms"
    gyro_hz, accel_hz = (params.get((sysid, name)) for name in IMU_FILTER_PARAMS)
    if gyro_hz is None and not ardupilot:
        return 0.0, 0.0, "none"
    rover = vehicle_type in (MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT)
    default_gyro_hz, default_accel_hz = ARDUPILOT_ROVER_DEFAULT_HZ if rover else ARDUPILOT_DEFAULT_HZ
    if gyro_hz is None:
        source = f"ArduPilot's default INS_GYRO_FILTER {default_gyro_hz:g} Hz, assumed"
        gyro_hz = default_gyro_hz
    else:
        source = f"INS_GYRO_FILTER {gyro_hz:g} Hz"
    if accel_hz is None:
        accel_hz = default_accel_hz
    return _delay(gyro_hz), _delay(accel_hz), source


def _delay(cutoff_hz: float) -> float:
    """A logged cutoff's delay; a cutoff no filter could have (negative, not finite) counts as none."""
    return butterworth_delay_s(cutoff_hz) if 0.0 < cutoff_hz < 1e6 else 0.0
