"""Apply a node's sensor calibration to samples (SI in, SI out)."""

from __future__ import annotations

import numpy as np

from hmcs_daemon.calibration.files import CalibrationFile


class SensorCalibration:
    """Corrections of one node: ``gyr - bias``, ``M @ (acc - offset)``, ``A_inv @ (mag - hard_iron)``.

    A missing part is the identity. Every array may carry leading axes ((3,) or (N, 3)).

    With a runtime bias tracker, feed the tracker the raw rate and subtract its bias instead of this one::

        tracker = RestBiasTracker(rate, initial_bias=cal.gyro_bias if cal.gyro_bias_known else None)
        _, acc, mag = cal.apply(gyr_raw, acc_raw, mag_raw)
        gyr = gyr_raw - tracker.update(gyr_raw, acc, mag)

    :param gyro_bias: (3,) rad/s. :param accel_offset: (3,) m/s^2. :param accel_matrix: (3, 3).
    :param hard_iron: (3,) uT. :param soft_iron: (3, 3).
    """

    def __init__(self, gyro_bias=None, accel_offset=None, accel_matrix=None, hard_iron=None, soft_iron=None) -> None:
        self.gyro_bias = np.zeros(3) if gyro_bias is None else self._v(gyro_bias, "gyro_bias")
        #: whether a gyro bias was given (seed :class:`RestBiasTracker` with it only then)
        self.gyro_bias_known = gyro_bias is not None
        self.accel_offset = np.zeros(3) if accel_offset is None else self._v(accel_offset, "accel_offset")
        self.accel_matrix = np.eye(3) if accel_matrix is None else self._m(accel_matrix, "accel_matrix")
        self.hard_iron = np.zeros(3) if hard_iron is None else self._v(hard_iron, "hard_iron")
        self.soft_iron = np.eye(3) if soft_iron is None else self._m(soft_iron, "soft_iron")

    @staticmethod
    def _v(v, name: str) -> np.ndarray:
        a = np.array(v, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
        return a

    @staticmethod
    def _m(v, name: str) -> np.ndarray:
        a = np.array(v, dtype=float)
        if a.shape != (3, 3) or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be a finite 3x3 matrix")
        return a

    @classmethod
    def identity(cls) -> "SensorCalibration":
        return cls()

    @classmethod
    def from_file(cls, cal: CalibrationFile) -> "SensorCalibration":
        """From a loaded :class:`~hmcs_daemon.calibration.files.CalibrationFile`."""
        return cls(
            gyro_bias=None if cal.gyro is None else cal.gyro.bias,
            accel_offset=None if cal.accel is None else cal.accel.offset,
            accel_matrix=None if cal.accel is None else cal.accel.matrix,
            hard_iron=None if cal.mag is None else cal.mag.hard_iron,
            soft_iron=None if cal.mag is None else cal.mag.soft_iron,
        )

    def apply(self, gyr, acc, mag=None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Corrected ``(gyr rad/s, acc m/s^2, mag uT or None)``; ``mag=None`` passes through as None."""
        g = np.asarray(gyr, dtype=float) - self.gyro_bias
        a = (np.asarray(acc, dtype=float) - self.accel_offset) @ self.accel_matrix.T
        m = None if mag is None else (np.asarray(mag, dtype=float) - self.hard_iron) @ self.soft_iron.T
        return g, a, m
