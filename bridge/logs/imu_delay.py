"""How late a log's IMU samples are (:mod:`estimator.latency`), from what the log says.

1. ``--imu-delay-ms`` when given (0 turns the compensation off).
2. ArduPilot's low-pass cutoffs in the log (INS_GYRO_FILTER, INS_ACCEL_FILTER, Hz; 0: no filter),
   each a 2nd-order Butterworth. Its logged IMU and its RAW_IMU, SCALED_IMU and HIGHRES_IMU are
   the filtered values.
3. An ArduPilot log without them (a telemetry log recorded after the parameters were fetched):
   ArduPilot's defaults by vehicle (AP_InertialSensor: a rover or boat 4 Hz gyro and 10 Hz
   accelerometer, every other vehicle 20 and 20), labelled as assumed.
4. Anything else: no delay. PX4's logged sensor_combined integrates the raw samples (its
   low-pass feeds only the rate controller); an unknown source is taken as unfiltered.

The autopilot is told by the log: a DataFlash log is ArduPilot's, a ULog PX4's, a telemetry
log's flight controller says so in its HEARTBEAT.
"""

from __future__ import annotations

from dataclasses import dataclass

from bridge.errors import ConfigError
from bridge.logs.contents import AUTOPILOT_ARDUPILOT
from estimator.latency import butterworth_delay_s

IMU_DELAY_PARAMS = ("INS_GYRO_FILTER", "INS_ACCEL_FILTER")
MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT = 10, 11
ARDUPILOT_DEFAULT_HZ = 20.0, 20.0  # gyro, accelerometer
ARDUPILOT_ROVER_DEFAULT_HZ = 4.0, 10.0
MAX_DELAY_MS = 500.0


@dataclass(frozen=True)
class ImuDelay:
    """The gyro's and the accelerometer's delay (s) and where they come from (summary text)."""

    gyro_s: float = 0.0
    accel_s: float = 0.0
    source: str = "none"

    @property
    def accel_usec(self) -> int:
        return int(round(self.accel_s * 1e6))


NO_DELAY = ImuDelay()


def imu_delay(delay_ms: float | None, params: dict[tuple[int, str], float],
              autopilots: dict[int, tuple[int, int]], sysid: int) -> ImuDelay:
    """The delay of system ``sysid``'s IMU (see the module's docstring for the order)."""
    if delay_ms is not None:
        if not (0.0 <= delay_ms <= MAX_DELAY_MS):
            raise ConfigError(f"--imu-delay-ms must be in 0..{MAX_DELAY_MS:g}, got {delay_ms:g}")
        return ImuDelay(delay_ms * 1e-3, delay_ms * 1e-3, "--imu-delay-ms")
    gyro_hz, accel_hz = (params.get((sysid, name)) for name in IMU_DELAY_PARAMS)
    autopilot, vehicle_type = autopilots.get(sysid, (None, 0))
    if gyro_hz is None and autopilot != AUTOPILOT_ARDUPILOT:
        return NO_DELAY
    rover = vehicle_type in (MAV_TYPE_GROUND_ROVER, MAV_TYPE_SURFACE_BOAT)
    default_gyro_hz, default_accel_hz = ARDUPILOT_ROVER_DEFAULT_HZ if rover else ARDUPILOT_DEFAULT_HZ
    if gyro_hz is None:
        source = f"ArduPilot's default INS_GYRO_FILTER {default_gyro_hz:g} Hz (not in the log)"
        gyro_hz = default_gyro_hz
    else:
        source = f"INS_GYRO_FILTER {gyro_hz:g} Hz"
    if accel_hz is None:
        accel_hz = default_accel_hz
    return ImuDelay(_delay(gyro_hz), _delay(accel_hz), source)


def _delay(cutoff_hz: float) -> float:
    """A logged cutoff's delay; a cutoff no filter could have (negative, not finite) counts as none."""
    return butterworth_delay_s(cutoff_hz) if cutoff_hz > 0.0 and cutoff_hz < 1e6 else 0.0
