"""The calibration a file holds (SPEC §6), as plain values: no file format here.

The TOML reading and writing lives in :mod:`bridge.calibfile`; this module is
what the estimator needs from it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from estimator.attitude import GyroModel


@dataclass(frozen=True)
class RawUnits:
    """Scale factors of true raw counts in RAW_IMU (``[units]``); None means ArduPilot's milli-units."""

    accel_m_s2_per_count: float | None = None
    gyro_rad_s_per_count: float | None = None
    mag_gauss_per_count: float | None = None

    @property
    def given(self) -> bool:
        return any(v is not None for v in (self.accel_m_s2_per_count, self.gyro_rad_s_per_count,
                                           self.mag_gauss_per_count))


@dataclass(frozen=True)
class Calibration:
    """Everything a calibration file says. SI units; angles in degrees where the key says so."""

    source: str = ""
    imu: str = ""
    sample_rate_hz: float = 0.0
    gyro: GyroModel = field(default_factory=GyroModel)
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mag_offset_gauss: tuple[float, float, float] = (0.0, 0.0, 0.0)
    declination_deg: float | None = None
    units: RawUnits = field(default_factory=RawUnits)

