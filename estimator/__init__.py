"""mavatt estimator: pure attitude math (alignment, gyro error model, Kalman filters, integration)."""
