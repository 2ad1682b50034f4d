"""HF: the fixed-gain hybrid of a Gauss-Newton acc/mag attitude and a complementary filter.

The paper's baseline ref. [10] (Sun, You & Zhong, "Attitude estimation based on conjugate gradient and
complementary filter", Chinese Journal of Sensors and Actuators 27(4), 2014) combines an iterative
acc/mag attitude solution with gyroscope integration through a complementary filter whose weight is a
fixed number; the AHF paper faults it for exactly that fixed weight. That paper is not at hand, so this
module implements the reading documented in ``docs/filters.md``: the AHF's structure with the
complementary weight held constant.

One step, with ``q`` the previous estimate and ``b`` the bias estimate (rad/s); ``a``, ``m`` the
normalised accelerometer and magnetometer:

1. gyroscope prediction (AHF paper eqs. 1-4, first order):
   ``q_w = normalise(q + 0.5 q (x) [0, omega - b] dt)``;
2. acc/mag attitude ``q_am`` by Gauss-Newton from ``q_w`` on the rotation (body frame), one
   iteration by default. Default (``decouple_heading=True``): with ``p = R(q_w)^T e_z`` the
   predicted Up, the magnetometer turns the estimate about ``p`` by ``sin(phi)``, ``phi`` the angle
   from the estimate's North to the field's horizontal part, and the accelerometer tilts it by
   ``-(p x a)``: each is the one-vector Gauss-Newton step, and the magnetometer cannot move roll
   or pitch. ``decouple_heading=False``: the joint 6-residual Gauss-Newton step on
   ``rho_a (R^T e_z - a)`` and ``rho_m (R^T h_ref - m)`` (AHF paper eq. 8) with
   ``h_ref = [0, sqrt(1 - (a.m)^2), a.m]`` from the measured dip, ``delta = -(H^T H)^-1 H^T r``;
3. complementary filter with the fixed weight ``k`` (the paper's eq. 14):
   ``q = normalise(k q_am + (1 - k) q_w)``;
4. gyroscope drift compensation: the correction applied, ``c = 2 vec(q_w* (x) q)`` (rad, body
   frame), is minus the gyroscope's error over the step; ``b -= zeta * c`` integrates it (time
   constant ``1 / zeta``), only on samples that agree with the prediction within ``bias_gate``,
   bounded by ``bias_max``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hmcs_daemon.fusion.common import (
    DEFAULT_ACC_RANGE,
    DEFAULT_MAG_RANGE,
    DEFAULT_MAX_DT,
    BaselineFilter,
    boolean,
    in_range,
    non_negative,
    positive,
    quat_multiply,
    reject_unknown,
    unit3,
    unit4,
)

#: largest Gauss-Newton rotation taken in one iteration, rad (guards a near-singular normal matrix)
_MAX_STEP = 1.0


def _cos_angle(ux: float, uy: float, uz: float, vx: float, vy: float, vz: float) -> float:
    """Angle, rad, between two unit vectors."""
    return math.acos(max(-1.0, min(1.0, ux * vx + uy * vy + uz * vz)))


def _rotate_body(w, x, y, z, dx, dy, dz, ang=None):
    """``q (x) exp(d)`` for a body-frame rotation vector ``d``, rad; ``ang`` its length if known."""
    if ang is None:
        ang = math.sqrt(dx * dx + dy * dy + dz * dz)
    if ang < 1e-300:
        return w, x, y, z
    s = math.sin(0.5 * ang) / ang
    return quat_multiply(w, x, y, z, math.cos(0.5 * ang), s * dx, s * dy, s * dz)


class HybridFilter(BaselineFilter):
    """Fixed-gain Gauss-Newton + complementary filter (the paper's HF).

    ``internals``: ``bias`` rad/s; ``acc_error`` (angle between predicted Up and the accelerometer)
    and ``mag_error`` (heading disagreement, or with ``decouple_heading=False`` the angle between
    predicted and measured field), rad, before the correction; ``k``; flags as the other filters.

    :param sample_rate: nominal sample rate, Hz.
    :param k: complementary weight of the acc/mag attitude per sample, 0..1 (eq. 14). The time
        constant is ``dt / k``: the default 0.01 gives 1 s at 100 Hz.
    :param zeta: drift-compensation gain, 1/s (bias time constant ``1 / zeta``); 0 disables it.
        Default 0.05 (20 s).
    :param rho_a: weight of the accelerometer residual (dimensionless, AHF paper eq. 8). Default 1.
    :param rho_m: weight of the magnetometer residual. Default 1.
    :param iterations: Gauss-Newton iterations per sample (1 to 10). Default 1.
    :param decouple_heading: magnetometer corrects heading only, accelerometer inclination only
        (default True); False is the joint 6-row Gauss-Newton step.
    :param bias_gate: disagreement, degrees, above which a sample does not update the bias. Default 10.
    :param bias_max: bound of each bias component, rad/s. Default 20 deg/s.
    :param q0: initial orientation ``[w, x, y, z]``, or ``None`` to initialise from the first sample.
    :param bias0: initial gyroscope bias estimate, rad/s (3,).
    :param acc_range: accelerometer per-axis full scale, m/s^2.
    :param mag_range: magnetometer per-axis full scale, microtesla.
    :param max_dt: longest time step integrated, s.
    """

    name = "hf"

    def __init__(
        self,
        sample_rate: float = 100.0,
        k: float = 0.01,
        zeta: float = 0.05,
        rho_a: float = 1.0,
        rho_m: float = 1.0,
        iterations: int = 1,
        decouple_heading: bool = True,
        bias_gate: float = 10.0,
        bias_max: float = math.radians(20.0),
        q0: Any = None,
        bias0: Any = None,
        acc_range: float = DEFAULT_ACC_RANGE,
        mag_range: float = DEFAULT_MAG_RANGE,
        max_dt: float = DEFAULT_MAX_DT,
        **unknown: Any,
    ) -> None:
        reject_unknown(self.name, unknown)
        super().__init__(sample_rate)
        self.k = in_range("k", k, 0.0, 1.0)
        self.zeta = non_negative("zeta", zeta)
        self.rho_a = positive("rho_a", rho_a)
        self.rho_m = positive("rho_m", rho_m)
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or not 1 <= iterations <= 10:
            raise ValueError(f"iterations must be an integer from 1 to 10, got {iterations!r}")
        self.iterations = int(iterations)
        self.decouple_heading = boolean("decouple_heading", decouple_heading)
        self.bias_gate = in_range("bias_gate", bias_gate, 0.0, 180.0)
        self.bias_max = positive("bias_max", bias_max)
        self._gate = math.radians(self.bias_gate)
        self._common_settings(q0, bias0, acc_range, mag_range, max_dt)
        self.reset()

    @property
    def internals(self) -> dict[str, Any]:
        """``k``, then the values of :attr:`BaselineFilter.internals`: ``bias`` rad/s; ``acc_error`` /
        ``mag_error``: angle, rad, between the measured and the predicted direction before the
        correction; rejection flags of the last sample."""
        return {"k": self.k, **super().internals}

    def _joint(self, w, x, y, z, ax, ay, az, mag):
        """Gauss-Newton on both residuals jointly (``decouple_heading=False``); unit ``a``, ``mag``."""
        if mag is not None:
            mx, my, mz = mag
            # reference [0, north, up] from the measured dip: the angle between a and m needs no
            # orientation, so a pose fitting both residuals exactly always exists
            ref_u = ax * mx + ay * my + az * mz
            ref_n = math.sqrt(max(0.0, 1.0 - ref_u * ref_u))
        m = mag
        qw, qx, qy, qz = w, x, y, z
        ra2 = self.rho_a * self.rho_a
        rm2 = self.rho_m * self.rho_m
        for it in range(self.iterations):
            # predicted body Up: third row of R(q)
            px = 2.0 * (qx * qz - qw * qy)
            py = 2.0 * (qw * qx + qy * qz)
            pz = 1.0 - 2.0 * (qx * qx + qy * qy)
            if it == 0:
                self._acc_error = _cos_angle(px, py, pz, ax, ay, az)
            # normal matrix N = sum rho^2 (I - p p^T), right side v = sum rho^2 p x meas
            n00 = ra2 * (1.0 - px * px)
            n11 = ra2 * (1.0 - py * py)
            n22 = ra2 * (1.0 - pz * pz)
            n01 = -ra2 * px * py
            n02 = -ra2 * px * pz
            n12 = -ra2 * py * pz
            vx = ra2 * (py * az - pz * ay)
            vy = ra2 * (pz * ax - px * az)
            vz = ra2 * (px * ay - py * ax)
            ux, uy, uz = vx, vy, vz  # the accelerometer's part, for the fall-back below
            det = 0.0
            if m is not None:
                # predicted body field R(q)^T [0, ref_n, ref_u]: rows 2 and 3 of R(q)
                sx = ref_n * 2.0 * (qx * qy + qw * qz) + ref_u * px
                sy = ref_n * (1.0 - 2.0 * (qx * qx + qz * qz)) + ref_u * py
                sz = ref_n * 2.0 * (qy * qz - qw * qx) + ref_u * pz
                if it == 0:
                    self._mag_error = _cos_angle(sx, sy, sz, mx, my, mz)
                n00 += rm2 * (1.0 - sx * sx)
                n11 += rm2 * (1.0 - sy * sy)
                n22 += rm2 * (1.0 - sz * sz)
                n01 -= rm2 * sx * sy
                n02 -= rm2 * sx * sz
                n12 -= rm2 * sy * sz
                vx += rm2 * (sy * mz - sz * my)
                vy += rm2 * (sz * mx - sx * mz)
                vz += rm2 * (sx * my - sy * mx)
                c00 = n11 * n22 - n12 * n12
                c01 = n02 * n12 - n01 * n22
                c02 = n01 * n12 - n02 * n11
                det = n00 * c00 + n01 * c01 + n02 * c02
            if det > 1e-6 * (ra2 + rm2) ** 3:
                c11 = n00 * n22 - n02 * n02
                c12 = n01 * n02 - n00 * n12
                c22 = n00 * n11 - n01 * n01
                inv = -1.0 / det
                dx = inv * (c00 * vx + c01 * vy + c02 * vz)
                dy = inv * (c01 * vx + c11 * vy + c12 * vz)
                dz = inv * (c02 * vx + c12 * vy + c22 * vz)
            else:
                # accelerometer only (or field parallel to gravity): the pseudo-inverse of
                # rho_a^2 (I - p p^T) on v, which is already perpendicular to p
                dx = -ux / ra2
                dy = -uy / ra2
                dz = -uz / ra2
            ang = math.sqrt(dx * dx + dy * dy + dz * dz)
            if ang > _MAX_STEP:
                s = _MAX_STEP / ang
                dx *= s
                dy *= s
                dz *= s
                ang = _MAX_STEP
            if ang < 1e-300:
                break
            qw, qx, qy, qz = _rotate_body(qw, qx, qy, qz, dx, dy, dz, ang)
        return qw, qx, qy, qz

    def _decoupled(self, w, x, y, z, ax, ay, az, mag):
        """Gauss-Newton steps with heading and inclination apart (``decouple_heading=True``): the
        magnetometer turns the estimate about its own Up, the accelerometer tilts it; unit ``a``, ``mag``.

        Turning about the estimate's Up (not the measured one) keeps the magnetometer out of roll and
        pitch, so a heading error correlated with accelerometer noise cannot leak into the inclination.
        Each step is the one-vector Gauss-Newton step, whose size is the sine of the error angle: it
        saturates for large disagreements (a hard acceleration, a magnet), as the joint solve does.
        """
        qw, qx, qy, qz = w, x, y, z
        for it in range(self.iterations):
            # predicted body Up p = third row of R(q)
            px = 2.0 * (qx * qz - qw * qy)
            py = 2.0 * (qw * qx + qy * qz)
            pz = 1.0 - 2.0 * (qx * qx + qy * qy)
            if mag is not None:
                mx, my, mz = mag
                d = mx * px + my * py + mz * pz
                hx, hy, hz = mx - d * px, my - d * py, mz - d * pz  # horizontal field, body frame
                hn = math.sqrt(hx * hx + hy * hy + hz * hz)
                if hn > 1e-3:  # else the field is along Up: no heading information
                    # the estimate's North in the body frame: second row of R(q)
                    nx = 2.0 * (qx * qy + qw * qz)
                    ny = 1.0 - 2.0 * (qx * qx + qz * qz)
                    nz = 2.0 * (qy * qz - qw * qx)
                    # sine and cosine of the angle from North to the field about Up
                    sphi = (px * (ny * hz - nz * hy) + py * (nz * hx - nx * hz) + pz * (nx * hy - ny * hx)) / hn
                    cphi = (nx * hx + ny * hy + nz * hz) / hn
                    if it == 0:
                        self._mag_error = abs(math.atan2(sphi, cphi))
                    # body rotation -sin(phi) p: the estimate's North turns towards the field
                    qw, qx, qy, qz = _rotate_body(qw, qx, qy, qz, -sphi * px, -sphi * py, -sphi * pz)
            # p is unchanged by the heading turn; step -(p x a) tilts p towards a
            cx = py * az - pz * ay
            cy = pz * ax - px * az
            cz = px * ay - py * ax
            if it == 0:
                self._acc_error = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), px * ax + py * ay + pz * az)
            qw, qx, qy, qz = _rotate_body(qw, qx, qy, qz, -cx, -cy, -cz)
        return qw, qx, qy, qz

    # ----------------------------------------------------------------- update
    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        g, a, m, step = self._read(gyr, acc, mag, dt)
        if not self._initialised:
            if a is not None:
                self._initialise(a, m)
            return np.array(self._q)

        w, x, y, z = self._q
        # 1. gyroscope prediction
        if g is not None:
            bx, by, bz = self._bias
            gx, gy, gz = g.tolist()
            h = 0.5 * step
            gx = (gx - bx) * h
            gy = (gy - by) * h
            gz = (gz - bz) * h
            w, x, y, z = (
                w - x * gx - y * gy - z * gz,
                x + w * gx + y * gz - z * gy,
                y + w * gy - x * gz + z * gx,
                z + w * gz + x * gy - y * gx,
            )
            w, x, y, z = unit4(w, x, y, z)

        self._acc_error = self._mag_error = 0.0
        if a is not None:
            ax, ay, az = unit3(*a.tolist())
            if m is not None:
                mx, my, mz = unit3(*m.tolist())
            # 2. the acc/mag attitude nearest the prediction
            if self.decouple_heading:
                qw, qx, qy, qz = self._decoupled(w, x, y, z, ax, ay, az, None if m is None else (mx, my, mz))
            else:
                qw, qx, qy, qz = self._joint(w, x, y, z, ax, ay, az, None if m is None else (mx, my, mz))
            if qw * w + qx * x + qy * y + qz * z < 0.0:  # blend along the short way
                qw, qx, qy, qz = -qw, -qx, -qy, -qz
            # 3. complementary filter with the fixed weight k (q_am is on the same side as q_w)
            k = self.k
            k1 = 1.0 - k
            nw = k * qw + k1 * w
            nx = k * qx + k1 * x
            ny = k * qy + k1 * y
            nz = k * qz + k1 * z
            nw, nx, ny, nz = unit4(nw, nx, ny, nz)
            # 4. drift compensation: c = 2 vec(q_w* (x) q_new), the correction applied this step
            # only samples that agree with the prediction teach the bias (a hard acceleration or a
            # magnet would otherwise be integrated into it)
            if (self.zeta > 0.0 and k > 0.0 and g is not None
                    and self._acc_error < self._gate and self._mag_error < self._gate):
                cx = 2.0 * (w * nx - x * nw - y * nz + z * ny)
                cy = 2.0 * (w * ny + x * nz - y * nw - z * nx)
                cz = 2.0 * (w * nz - x * ny + y * nx - z * nw)
                zt = self.zeta
                bx, by, bz = self._bias
                lim = self.bias_max
                self._bias = [
                    max(-lim, min(lim, bx - zt * cx)),
                    max(-lim, min(lim, by - zt * cy)),
                    max(-lim, min(lim, bz - zt * cz)),
                ]
            w, x, y, z = nw, nx, ny, nz

        self._q = [w, x, y, z]
        return np.array(self._q)
