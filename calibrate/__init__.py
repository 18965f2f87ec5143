"""Gradient-based calibration of contact parameters (see the calibrate issue)."""
