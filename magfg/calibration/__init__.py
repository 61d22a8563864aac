"""Calibration: fitting sensor (Hall, accelerometer) models from reference measurements."""
