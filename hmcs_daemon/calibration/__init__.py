"""Sensor calibration: gyroscope bias, accelerometer six-position fit, magnetometer ellipsoid fit,
the per-node calibration file and its application to samples. Pure maths and file I/O; SI units."""

from hmcs_daemon.calibration.apply import SensorCalibration
from hmcs_daemon.calibration.files import CalibrationFile, FullScale, load_calibration, save_calibration
from hmcs_daemon.calibration.gyro_bias import RestBiasTracker, bias_at_rest

__all__ = ["SensorCalibration", "CalibrationFile", "FullScale", "load_calibration", "save_calibration",
           "RestBiasTracker", "bias_at_rest"]
