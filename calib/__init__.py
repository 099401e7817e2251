"""mavatt calib: the sensor error model and its fitting from stationary data (pure computation)."""
