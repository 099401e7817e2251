"""Tests of the calibration package (pure computation)."""
