"""GDA: Madgwick's gradient-descent MARG/IMU orientation filter (the paper's baseline, ref. [11]).

Madgwick, Harrison & Vaidyanathan, "Estimation of IMU and MARG orientation using a gradient descent
algorithm", ICORR 2011. Written here in the project's frames (ENU earth, ``q`` body to earth,
accelerometer = specific force pointing Up at rest); see ``docs/filters.md`` for the derivation.

One step, with ``q`` the previous estimate and ``omega`` the gyroscope minus the bias estimate:

- objective ``f(q) = [R(q)^T e_z - a ; R(q)^T b - m]`` with ``a``, ``m`` the normalised
  accelerometer and magnetometer and ``b`` the earth reference rebuilt every step from ``h = R(q) m``:
  horizontal part ``|h_EN|`` on magnetic North, vertical part ``h_U``. The magnetometer part is
  evaluated in Madgwick's own earth frame (North on x, NWU) and its gradient rotated back to ENU,
  because his polynomial form is only invariant on the unit sphere and the radial part of the
  gradient enters its normalisation (see ``docs/filters.md``);
- gradient ``grad = J^T f`` (analytic), normalised;
- optional drift compensation: ``omega_err = 2 vec(q* (x) grad)``, ``bias += zeta * omega_err * dt``;
- ``q_dot = 0.5 q (x) [0, omega] - beta * grad``; ``q += q_dot * dt``; normalise.

Without a usable magnetometer the accelerometer part alone is used (Madgwick's IMU filter); without a
usable accelerometer the gyroscope alone is integrated (the magnetometer needs the accelerometer).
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
    non_negative,
    one_of,
    reject_unknown,
    unit3,
    unit4,
)

#: cos(45 deg): the components of r = Rz(-90 deg), the rotation from ENU to NWU coordinates
_C = math.sqrt(0.5)
#: variant -> scale of the magnetic reference (see the class docstring)
_VARIANTS = {"paper": 1.0, "c": 0.5}


def _chord_angle(chord: float) -> float:
    """Angle, rad, between two unit vectors whose difference has length ``chord``."""
    return 2.0 * math.asin(min(1.0, 0.5 * chord))


class GradientDescentFilter(BaselineFilter):
    """Madgwick's gradient-descent filter.

    :param sample_rate: nominal sample rate, Hz (used when ``dt`` is ``None``).
    :param beta: gradient-step gain, 1/s (quaternion units per second). Madgwick: ``sqrt(3/4)`` times
        the gyroscope's mean measurement error in rad/s. Default 0.1 (Madgwick's reference code).
    :param zeta: drift-compensation gain, rad/s^2 (bias rate per unit error direction);
        ``0`` (default) disables bias estimation, as in the paper's GDA.
    :param variant: ``"paper"`` (default): the equations of the 2011 paper, as the ``ahrs`` package
        implements them. ``"c"``: as Madgwick's widely used ``MadgwickAHRS.c`` (2011-2012), whose
        magnetic reference ``_2bx``, ``_2bz`` holds the field's components rather than twice them, so
        the reference has half the measured field's length and the magnetometer weighs half as much
        in the gradient. The BROAD dataset's published Madgwick results use that code.
    :param q0: initial orientation ``[w, x, y, z]``; ``None`` (default) initialises from the first
        accelerometer (and magnetometer) sample.
    :param bias0: initial gyroscope bias estimate, rad/s (3,); default zero.

    ``internals``: ``bias`` rad/s; ``acc_error`` / ``mag_error`` the angle, rad, between measured and
    predicted direction; flags ``gyr_invalid``, ``acc_invalid`` / ``acc_rejected``, ``mag_invalid`` /
    ``mag_rejected``, ``dt_replaced``, ``initialized``.
    :param acc_range: accelerometer per-axis full scale, m/s^2; readings at 98 % of it are skipped.
    :param mag_range: magnetometer per-axis full scale, microtesla.
    :param max_dt: longest time step integrated, s; longer steps are clamped (flag ``dt_replaced``).
    """

    name = "gda"

    def __init__(
        self,
        sample_rate: float = 100.0,
        beta: float = 0.1,
        zeta: float = 0.0,
        variant: str = "paper",
        q0: Any = None,
        bias0: Any = None,
        acc_range: float = DEFAULT_ACC_RANGE,
        mag_range: float = DEFAULT_MAG_RANGE,
        max_dt: float = DEFAULT_MAX_DT,
        **unknown: Any,
    ) -> None:
        reject_unknown(self.name, unknown)
        super().__init__(sample_rate)
        self.beta = non_negative("beta", beta)
        self.zeta = non_negative("zeta", zeta)
        self.variant = one_of("variant", variant, _VARIANTS)
        self._ref_scale = _VARIANTS[variant]
        self._common_settings(q0, bias0, acc_range, mag_range, max_dt)
        self.reset()

    # ----------------------------------------------------------------- update
    def update(self, gyr, acc, mag=None, dt: float | None = None) -> np.ndarray:
        g, a, m, step = self._read(gyr, acc, mag, dt)
        if not self._initialised:
            if a is not None:
                self._initialise(a, m)
            return np.array(self._q)

        w, x, y, z = self._q
        bx, by, bz = self._bias
        if g is None:
            gx = gy = gz = 0.0  # no usable rate: hold the orientation, keep correcting
        else:
            gx, gy, gz = g.tolist()

        sw = sx = sy = sz = 0.0  # normalised gradient
        self._acc_error = self._mag_error = 0.0
        if a is not None:
            ax, ay, az = unit3(*a.tolist())
            # accelerometer residual: predicted body Up minus measured
            f1 = 2.0 * (x * z - w * y) - ax
            f2 = 2.0 * (w * x + y * z) - ay
            f3 = 1.0 - 2.0 * (x * x + y * y) - az
            sw = -2.0 * y * f1 + 2.0 * x * f2
            sx = 2.0 * z * f1 + 2.0 * w * f2 - 4.0 * x * f3
            sy = -2.0 * w * f1 + 2.0 * z * f2 - 4.0 * y * f3
            sz = 2.0 * x * f1 + 2.0 * y * f2
            self._acc_error = _chord_angle(math.sqrt(f1 * f1 + f2 * f2 + f3 * f3))
            if m is not None:
                mx, my, mz = unit3(*m.tolist())
                # Madgwick's magnetometer objective is written for an earth frame with North on x
                # (NWU). Its polynomial in q is not invariant off the unit sphere, and the radial part
                # of the gradient changes the normalisation, so evaluate it in NWU exactly:
                # p = r (x) q with r = Rz(-90 deg), then map the gradient back with r*.
                pw = _C * (w + z)
                px = _C * (x + y)
                py = _C * (y - x)
                pz = _C * (z - w)
                # field in NWU, h = R(p) m; reference b = [|h_xy|, 0, h_z]
                hx = ((1.0 - 2.0 * (py * py + pz * pz)) * mx + 2.0 * (px * py - pw * pz) * my
                      + 2.0 * (px * pz + pw * py) * mz)
                hy = (2.0 * (px * py + pw * pz) * mx + (1.0 - 2.0 * (px * px + pz * pz)) * my
                      + 2.0 * (py * pz - pw * px) * mz)
                hz = (2.0 * (px * pz - pw * py) * mx + 2.0 * (py * pz + pw * px) * my
                      + (1.0 - 2.0 * (px * px + py * py)) * mz)
                rx = self._ref_scale * math.sqrt(hx * hx + hy * hy)
                rz = self._ref_scale * hz
                # residual R(p)^T b - m
                e1 = 2.0 * rx * (0.5 - py * py - pz * pz) + 2.0 * rz * (px * pz - pw * py) - mx
                e2 = 2.0 * rx * (px * py - pw * pz) + 2.0 * rz * (pw * px + py * pz) - my
                e3 = 2.0 * rx * (pw * py + px * pz) + 2.0 * rz * (0.5 - px * px - py * py) - mz
                # J^T e in NWU
                tw = -2.0 * rz * py * e1 + (2.0 * rz * px - 2.0 * rx * pz) * e2 + 2.0 * rx * py * e3
                tx = 2.0 * rz * pz * e1 + (2.0 * rx * py + 2.0 * rz * pw) * e2 + (2.0 * rx * pz - 4.0 * rz * px) * e3
                ty = (-4.0 * rx * py - 2.0 * rz * pw) * e1 + (2.0 * rx * px + 2.0 * rz * pz) * e2 + (
                    2.0 * rx * pw - 4.0 * rz * py
                ) * e3
                tz = (2.0 * rz * px - 4.0 * rx * pz) * e1 + (2.0 * rz * py - 2.0 * rx * pw) * e2 + 2.0 * rx * px * e3
                # back to ENU: r* (x) t with r* = C [1, 0, 0, 1]
                sw += _C * (tw - tz)
                sx += _C * (tx - ty)
                sy += _C * (ty + tx)
                sz += _C * (tz + tw)
                self._mag_error = _chord_angle(math.sqrt(e1 * e1 + e2 * e2 + e3 * e3))
            gn = math.sqrt(sw * sw + sx * sx + sy * sy + sz * sz)
            if gn > 0.0:
                gn = 1.0 / gn
                sw *= gn
                sx *= gn
                sy *= gn
                sz *= gn
                if self.zeta > 0.0:
                    # omega_err = 2 vec(q* (x) grad): the body rate the gradient step stands for
                    k = 2.0 * self.zeta * step
                    bx += k * (w * sx - x * sw - y * sz + z * sy)
                    by += k * (w * sy + x * sz - y * sw - z * sx)
                    bz += k * (w * sz - x * sy + y * sx - z * sw)
                    self._bias = [bx, by, bz]

        if g is not None:
            gx -= bx
            gy -= by
            gz -= bz
        beta = self.beta
        dw = 0.5 * (-x * gx - y * gy - z * gz) - beta * sw
        dx = 0.5 * (w * gx + y * gz - z * gy) - beta * sx
        dy = 0.5 * (w * gy - x * gz + z * gx) - beta * sy
        dz = 0.5 * (w * gz + x * gy - y * gx) - beta * sz
        w += dw * step
        x += dx * step
        y += dy * step
        z += dz * step
        self._q = list(unit4(w, x, y, z))
        return np.array(self._q)
