"""The one error calibration raises for data it cannot calibrate from (the CLI maps it to exit 2)."""


class CalibrationError(ValueError):
    """The data hold no usable stationary segment, too little of it, or no gyro signal."""
