"""EKF: a quaternion extended Kalman filter with gyroscope-bias state (the paper's baseline).

Multiplicative (error-state) form: the orientation is the quaternion ``q`` (body to ENU earth) and the
filter's 6-dimensional error state is ``x = [dtheta, dbias]`` with ``q_true = q (x) exp(dtheta)``
(``dtheta`` a body-frame rotation vector, rad) and ``bias_true = bias + dbias`` (rad/s); ``P`` is its
covariance (6, 6). Equations in ``docs/filters.md``.

- Propagation with the bias-corrected rate ``w = omega - bias``:
  ``q <- q (x) exp(w dt)``, ``F = [[exp(-[w dt]x), -dt I], [0, I]]``,
  ``P <- F P F^T + diag(gyr_noise^2 dt I, bias_noise^2 dt I)``.
- Measurement update with the normalised accelerometer ``a`` (model ``R(q)^T e_z``, noise
  ``acc_noise / g``) and, when present, the normalised magnetometer ``m`` (model ``R(q)^T r``, ``r``
  the unit geomagnetic reference, noise ``mag_noise / |reference|``). For a body-frame prediction
  ``p`` the Jacobian is ``d p / d dtheta = [p]x``. Gain ``K = P H^T (H P H^T + R)^-1``, correction
  ``q <- q (x) exp(K y)[:3]``, ``bias += (K y)[3:]``, covariance in Joseph form
  ``P <- (I - K H) P (I - K H)^T + K R K^T``, symmetrised; ``q`` renormalised.
- Large innovations: while the accelerometer or magnetometer disagrees with the prediction by more
  than ``bias_gate`` degrees the linearisation is poor and the bias would absorb the orientation
  error, so the bias rows of the gain are zeroed for that step (the Joseph form keeps ``P`` right
  for any gain); the bias is also bounded by ``bias_max`` per axis.
- Recovery: an EKF whose covariance has settled leaves a large error only slowly (its gain is
  small). When the accelerometer and the magnetometer (if present) both disagree with the
  prediction by more than ``reinit_angle`` for ``recovery_time`` seconds in a row, the filter
  re-initialises from the current sample (orientation, bias and covariance). A disagreement of one
  sensor alone is a disturbance (a hard acceleration, a magnet), not a wrong orientation.
- The geomagnetic reference is ``mag_ref`` if given, else learned once from the first usable
  magnetometer sample: ``[0, |h_EN|, h_U]`` with ``h = R(q) m`` (so only its dip and norm matter).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.common import (
    DEFAULT_ACC_RANGE,
    DEFAULT_MAG_RANGE,
    DEFAULT_MAX_DT,
    STANDARD_GRAVITY,
    BaselineFilter,
    boolean,
    in_range,
    non_negative,
    optional_vector3,
    positive,
    quat_multiply,
    reject_unknown,
    unit4,
)

_I6 = np.eye(6)


def _skew(x: float, y: float, z: float) -> list[list[float]]:
    """Rows of the cross-product matrix ``[v]x`` (``[v]x u = v x u``)."""
    return [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]


class QuaternionEKF(BaselineFilter):
    """Quaternion (multiplicative) EKF with a gyroscope-bias state.

    Noise defaults suit an MPU-6050 + HMC5883L worn on a moving body at 100 Hz: they are larger than
    the datasheet densities because linear acceleration of the limb and local field distortion are
    the dominant "measurement noise" of a body-worn node.

    :param sample_rate: nominal sample rate, Hz.
    :param gyr_noise: gyroscope white-noise density, rad/s/sqrt(Hz). Default 0.05 deg/s/sqrt(Hz)
        (ten times the MPU-6050's 0.005, to cover scale-factor and axis-misalignment errors).
    :param bias_noise: gyroscope bias random walk, rad/s/sqrt(s). Default 0.002 deg/s/sqrt(s).
    :param acc_noise: accelerometer noise per axis, m/s^2 (sensor noise plus limb acceleration).
        Default 0.5.
    :param mag_noise: magnetometer noise per axis, microtesla (sensor noise plus local
        distortion). Default 2.0.
    :param mag_ref: geomagnetic reference in ENU, microtesla (3,); ``None`` learns it from the first
        magnetometer sample.
    :param angle_std0: initial orientation uncertainty, rad (1 sigma per axis). Default 0.1.
    :param bias_std0: initial bias uncertainty, rad/s (1 sigma per axis). Default 1 deg/s.
    :param estimate_bias: keep the bias state (default True); False freezes the bias at ``bias0``.
    :param bias_gate: disagreement, degrees, above which a sample does not update the bias. Default 10.
    :param bias_max: bound of each bias component, rad/s. Default 20 deg/s (the MPU-6050's initial
        zero-rate tolerance).
    :param reinit_angle: disagreement, degrees, counted towards a re-initialisation. Default 30.
    :param recovery_time: how long the disagreement must last, s. Default 5.
    :param q0: initial orientation, or ``None`` to initialise from the first sample.
    :param bias0: initial gyroscope bias, rad/s (3,).
    :param acc_range: accelerometer per-axis full scale, m/s^2.
    :param mag_range: magnetometer per-axis full scale, microtesla.
    :param max_dt: longest time step integrated, s.
    """

    name = "ekf"
    _STATE_KEYS = ("q", "bias", "P", "mag_ref", "disagree_time", "initialized")

    def __init__(
        self,
        sample_rate: float = 100.0,
        gyr_noise: float = math.radians(0.05),
        bias_noise: float = math.radians(0.002),
        acc_noise: float = 0.5,
        mag_noise: float = 2.0,
        mag_ref: Any = None,
        angle_std0: float = 0.1,
        bias_std0: float = math.radians(1.0),
        estimate_bias: bool = True,
        bias_gate: float = 10.0,
        bias_max: float = math.radians(20.0),
        reinit_angle: float = 30.0,
        recovery_time: float = 5.0,
        q0: Any = None,
        bias0: Any = None,
        acc_range: float = DEFAULT_ACC_RANGE,
        mag_range: float = DEFAULT_MAG_RANGE,
        max_dt: float = DEFAULT_MAX_DT,
        **unknown: Any,
    ) -> None:
        reject_unknown(self.name, unknown)
        super().__init__(sample_rate)
        self.gyr_noise = positive("gyr_noise", gyr_noise)
        self.bias_noise = positive("bias_noise", bias_noise)
        self.acc_noise = positive("acc_noise", acc_noise)
        self.mag_noise = positive("mag_noise", mag_noise)
        self.mag_ref = optional_vector3("mag_ref", mag_ref, nonzero=True)
        self.angle_std0 = positive("angle_std0", angle_std0)
        self.bias_std0 = positive("bias_std0", bias_std0)
        self.estimate_bias = boolean("estimate_bias", estimate_bias)
        self.bias_gate = in_range("bias_gate", bias_gate, 0.0, 180.0)
        self.bias_max = positive("bias_max", bias_max)
        self.reinit_angle = in_range("reinit_angle", reinit_angle, 0.0, 180.0)
        self.recovery_time = positive("recovery_time", recovery_time)
        self._common_settings(q0, bias0, acc_range, mag_range, max_dt)
        # derived coefficients
        self._r_acc = (self.acc_noise / STANDARD_GRAVITY) ** 2
        self._cos_reinit = math.cos(math.radians(self.reinit_angle))
        self._cos_gate = math.cos(math.radians(self.bias_gate))
        self.reset()

    # ------------------------------------------------------------------ state
    def _initial_covariance(self) -> np.ndarray:
        b2 = self.bias_std0**2 if self.estimate_bias else 0.0
        return np.diag([self.angle_std0**2] * 3 + [b2] * 3)

    def reset(self, keep_bias: bool = False, gap: float = math.inf) -> None:
        """See :meth:`OrientationFilter.reset`; a warm start keeps the bias and its covariance grown by
        the bias random walk over ``gap`` (``bias_noise^2 gap``), at most the initial ``bias_std0^2``."""
        b_cov = self._P[3:, 3:].copy() if keep_bias and hasattr(self, "_P") else None
        super().reset(keep_bias, gap)
        self._P = self._initial_covariance()
        if b_cov is not None and self.estimate_bias and gap < math.inf:
            b_cov += np.eye(3) * (self.bias_noise**2 * gap)
            if np.all(np.diag(b_cov) <= self.bias_std0**2):  # else as unknown as at a first start
                self._P[3:, 3:] = b_cov
        self._ref = None if self.mag_ref is None else self.mag_ref.copy()
        self._disagree = 0.0  # s the sensors have disagreed with the estimate
        self._reinit = False

    def _get_state(self) -> dict[str, Any]:
        return {
            "q": np.array(self._q),
            "bias": np.array(self._bias),
            "P": self._P.copy(),
            "mag_ref": None if self._ref is None else self._ref.copy(),
            "disagree_time": self._disagree,
            "initialized": self._initialised,
        }

    def _set_state(self, v: dict[str, Any]) -> None:
        P = np.array(v["P"], dtype=float)
        if P.shape != (6, 6) or not np.all(np.isfinite(P)):
            raise ValueError("state['P'] must be a finite (6, 6) covariance")
        ref = optional_vector3("state['mag_ref']", v["mag_ref"], nonzero=True)
        disagree = non_negative("state['disagree_time']", v["disagree_time"])
        super()._set_state(v)
        self._P = P
        self._ref = ref
        self._disagree = disagree

    @property
    def internals(self) -> dict[str, Any]:
        """``bias`` rad/s; ``bias_std`` and ``angle_std`` (1 sigma from ``P``); ``acc_error`` /
        ``mag_error``: angle, rad, between measured and predicted direction before the update;
        ``mag_ref`` the geomagnetic reference in use (ENU, microtesla); rejection flags."""
        d = np.sqrt(np.maximum(np.diag(self._P), 0.0))
        return {
            "bias": np.array(self._bias),
            "angle_std": d[:3].copy(),
            "bias_std": d[3:].copy(),
            "acc_error": self._acc_error,
            "mag_error": self._mag_error,
            "mag_ref": None if self._ref is None else self._ref.copy(),
            **self._flag_internals(),
            "reinit": self._reinit,
            "initialized": self._initialised,
        }

    # ----------------------------------------------------------------- update
    def _learn_reference(self, m: np.ndarray) -> None:
        h = quat.rotate(np.array(self._q), m)
        self._ref = np.array([0.0, math.hypot(h[0], h[1]), h[2]])

    def _initialise(self, a: np.ndarray, m: np.ndarray | None) -> None:
        super()._initialise(a, m)
        if m is not None and self._ref is None:
            self._learn_reference(m)
        self._disagree = 0.0

    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        g, a, m, step = self._read(gyr, acc, mag, dt)
        self._reinit = False
        if not self._initialised:
            if a is not None:
                self._initialise(a, m)
            return np.array(self._q)

        # ---- propagation
        w, x, y, z = self._q
        P = self._P
        qa = self.gyr_noise**2 * step
        qb = self.bias_noise**2 * step if self.estimate_bias else 0.0
        if g is not None:
            bx, by, bz = self._bias
            gx, gy, gz = g.tolist()
            tx = (gx - bx) * step
            ty = (gy - by) * step
            tz = (gz - bz) * step
            ang = math.sqrt(tx * tx + ty * ty + tz * tz)
            if ang > 1e-12:
                c = math.cos(0.5 * ang)
                s = math.sin(0.5 * ang) / ang
            else:
                c = 1.0 - ang * ang / 8.0
                s = 0.5 - ang * ang / 48.0
            ex, ey, ez = s * tx, s * ty, s * tz
            w, x, y, z = quat_multiply(w, x, y, z, c, ex, ey, ez)
            # exp(-[theta]x) = R(e)^T with e = [c, ex, ey, ez]
            F = np.eye(6)
            F[:3, :3] = [
                [1.0 - 2.0 * (ey * ey + ez * ez), 2.0 * (ex * ey + c * ez), 2.0 * (ex * ez - c * ey)],
                [2.0 * (ex * ey - c * ez), 1.0 - 2.0 * (ex * ex + ez * ez), 2.0 * (ey * ez + c * ex)],
                [2.0 * (ex * ez + c * ey), 2.0 * (ey * ez - c * ex), 1.0 - 2.0 * (ex * ex + ey * ey)],
            ]
            if self.estimate_bias:
                F[0, 3] = F[1, 4] = F[2, 5] = -step
            P = F @ P @ F.T
        P[0, 0] += qa
        P[1, 1] += qa
        P[2, 2] += qa
        P[3, 3] += qb
        P[4, 4] += qb
        P[5, 5] += qb

        # ---- measurement update
        self._acc_error = self._mag_error = 0.0
        if a is not None:
            if m is not None and self._ref is None:
                self._learn_reference(m)
            # predicted body Up: third row of R(q)
            px = 2.0 * (x * z - w * y)
            py = 2.0 * (w * x + y * z)
            pz = 1.0 - 2.0 * (x * x + y * y)
            ax, ay, az = (a / math.sqrt(float(a @ a))).tolist()
            self._acc_error = math.acos(max(-1.0, min(1.0, px * ax + py * ay + pz * az)))
            rows = _skew(px, py, pz)
            innov = [ax - px, ay - py, az - pz]
            rdiag = [self._r_acc] * 3
            if m is not None:
                rx, ry, rz = self._ref.tolist()
                rn = math.sqrt(rx * rx + ry * ry + rz * rz)
                rx, ry, rz = rx / rn, ry / rn, rz / rn
                # predicted body field R(q)^T r
                sx = (1.0 - 2.0 * (y * y + z * z)) * rx + 2.0 * (x * y + w * z) * ry + px * rz
                sy = 2.0 * (x * y - w * z) * rx + (1.0 - 2.0 * (x * x + z * z)) * ry + py * rz
                sz = 2.0 * (x * z + w * y) * rx + 2.0 * (y * z - w * x) * ry + pz * rz
                mx, my, mz = (m / math.sqrt(float(m @ m))).tolist()
                self._mag_error = math.acos(max(-1.0, min(1.0, sx * mx + sy * my + sz * mz)))
                rows += _skew(sx, sy, sz)
                innov += [mx - sx, my - sy, mz - sz]
                rdiag += [(self.mag_noise / rn) ** 2] * 3
            cos_acc = px * ax + py * ay + pz * az
            cos_mag = sx * mx + sy * my + sz * mz if m is not None else 1.0
            # a wrong orientation shows in both sensors (a hard acceleration or a magnet in one only);
            # without a magnetometer the accelerometer alone decides
            if cos_acc < self._cos_reinit and (m is None or cos_mag < self._cos_reinit):
                self._disagree += step
                if self._disagree >= self.recovery_time:
                    self._bias = [float(v) for v in self.bias0]
                    self._P = self._initial_covariance()
                    self._initialise(a, m)
                    self._reinit = True
                    return np.array(self._q)
            else:
                self._disagree = 0.0
            k = len(innov)
            H = np.zeros((k, 6))
            H[:, :3] = rows
            Rm = np.diag(rdiag)
            PHt = P @ H.T
            S = H @ PHt + Rm
            K = np.linalg.solve(S, PHt.T).T
            if cos_acc < self._cos_gate or cos_mag < self._cos_gate:
                K[3:, :] = 0.0
            dxv = (K @ np.array(innov)).tolist()
            A = _I6 - K @ H
            P = A @ P @ A.T + K @ Rm @ K.T
            # apply the correction q <- q (x) exp(dtheta)
            tx, ty, tz = dxv[0], dxv[1], dxv[2]
            ang = math.sqrt(tx * tx + ty * ty + tz * tz)
            if ang > 1e-12:
                c = math.cos(0.5 * ang)
                s = math.sin(0.5 * ang) / ang
            else:
                c, s = 1.0, 0.5
            ex, ey, ez = s * tx, s * ty, s * tz
            w, x, y, z = quat_multiply(w, x, y, z, c, ex, ey, ez)
            if self.estimate_bias:
                bx, by, bz = self._bias
                lim = self.bias_max
                self._bias = [
                    max(-lim, min(lim, bx + dxv[3])),
                    max(-lim, min(lim, by + dxv[4])),
                    max(-lim, min(lim, bz + dxv[5])),
                ]
        P = 0.5 * (P + P.T)
        self._q = list(unit4(w, x, y, z))
        self._P = P
        return np.array(self._q)
