"""The calibration a file holds (SPEC §6), as plain values: no file format here.

The TOML reading and writing lives in :mod:`bridge.calibfile`; this module is
what the estimator needs from it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from estimator.aided import AidedParams
from estimator.attitude import EstimatorParams, GyroModel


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
class NoiseStart:
    """What the aided filter learned of a vehicle's process noise over an earlier flight
    (``[aided]``; ``replay --save-learned``), for its next flights to start from: the IMU white
    noise scale λ (of the variance ceilings, ``AidedParams``) and the gyro bias walk (rad/s/√s)."""

    imu_noise_scale: float
    gyro_bias_walk_rad_s_sqrt_s: float
    source: str = ""

    @staticmethod
    def from_learned(learned: dict, source: str = "") -> NoiseStart:
        """From a replay summary's ``gnss.learned_noise``."""
        return NoiseStart(learned["imu_noise_scale"], learned["gyro_bias_walk_rad_s_sqrt_s"], source)

    def aided_params(self, base: AidedParams) -> AidedParams:
        """``base`` with its noise learning started here: λ as is; μ, which scales the walk's
        variance, the walk's square over ``base``'s ceiling's (both then held within their
        bounds by the filter)."""
        return dataclasses.replace(
            base, imu_noise_scale_start=self.imu_noise_scale,
            gyro_bias_walk_scale_start=(self.gyro_bias_walk_rad_s_sqrt_s / base.gyro_bias_walk_rad_s_sqrt_s) ** 2)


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
    noise_start: NoiseStart | None = None

    def tuned(self, params: EstimatorParams) -> EstimatorParams:
        """``params`` with what this calibration sets beyond the gyro model: aided mode's noise
        learning started at ``noise_start`` (the rest of ``params.aided`` kept)."""
        if self.noise_start is None:
            return params
        return dataclasses.replace(params, aided=self.noise_start.aided_params(params.aided))

