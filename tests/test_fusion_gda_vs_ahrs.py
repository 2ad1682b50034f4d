"""Our GDA against an independent implementation of Madgwick's filter: the ``ahrs`` package (0.4.0).

``ahrs.filters.Madgwick`` works in NWU when fed a real accelerometer (specific force, +g Up): its
magnetic reference lies on x. Our filter works in ENU. With ``r`` the rotation taking ENU coordinates
to NWU (-90 deg about Up), ``q_nwu = r (x) q_enu``; body-frame readings are the same for both.
``ahrs`` returns the previous quaternion unchanged when the gyroscope reads exactly zero, so the
motion here never has a zero rate.
"""

from __future__ import annotations

import numpy as np
import pytest

from hmcs_daemon.fusion import quaternion as quat
from hmcs_daemon.fusion.gda import GradientDescentFilter

ahrs_madgwick = pytest.importorskip("ahrs.filters.madgwick")

ENU_TO_NWU = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), -np.pi / 2)


def _data(n: int, seed: int, dt: float = 0.01):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    rates = np.stack((1.5 * np.sin(1.1 * t), 0.9 * np.cos(0.6 * t + 0.3), 1.2 * np.sin(0.5 * t + 1.0)), axis=1)
    q = np.empty((n, 4))
    q[0] = quat.from_euler(0.2, -0.4, 2.5)
    for i in range(1, n):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.from_rotation_vector(rates[i] * dt)))
    acc = quat.rotate_inverse(q, [0.0, 0.0, 9.81]) + rng.normal(0.0, 0.4, (n, 3))
    mag = quat.rotate_inverse(q, [0.0, 22.0, -42.0]) + rng.normal(0.0, 1.5, (n, 3))
    gyr = rates + np.radians([0.8, -0.5, 0.3]) + rng.normal(0.0, 0.01, (n, 3))
    return q, gyr, acc, mag


def _theirs(q0_enu, gyr, acc, mag, beta, dts):
    f = ahrs_madgwick.Madgwick(gain=beta, frequency=100.0)
    assert f.gain == beta  # its default gain depends on the constructor's arguments
    q = quat.multiply(ENU_TO_NWU, q0_enu)
    out = []
    for i in range(len(gyr)):
        if mag is None:
            q = f.updateIMU(q, gyr[i], acc[i], dt=dts[i])
        else:
            q = f.updateMARG(q, gyr[i], acc[i], mag[i], dt=dts[i])
        out.append(q)
    return quat.multiply(quat.conjugate(ENU_TO_NWU), np.array(out))


@pytest.mark.parametrize("axes", [9, 6])
@pytest.mark.parametrize("beta", [0.033, 0.1, 0.5])
def test_gda_matches_ahrs_madgwick(axes, beta):
    truth, gyr, acc, mag = _data(1500, seed=int(beta * 1000) + axes)
    if axes == 6:
        mag = None
    dts = 0.01 * (1.0 + 0.1 * np.random.default_rng(2).standard_normal(len(gyr)))
    ours = GradientDescentFilter(sample_rate=100.0, beta=beta, q0=truth[0])
    mine = np.array([ours.update(gyr[i], acc[i], None if mag is None else mag[i], dts[i]) for i in range(len(gyr))])
    theirs = _theirs(truth[0], gyr, acc, mag, beta, dts)
    np.testing.assert_allclose(quat.canonical(mine), quat.canonical(theirs), rtol=0.0, atol=1e-6)
    # and the comparison is not vacuous: the filter moved far from its start and tracked the motion
    assert np.degrees(quat.angle_between(mine[-1], truth[0])) > 20.0
    assert np.degrees(quat.angle_between(mine, truth)).mean() < 10.0


def test_frame_mapping_is_needed():
    """Fed to both without the ENU/NWU mapping, the magnetometer pulls the two apart: the test above
    would catch a filter that worked in the wrong earth frame."""
    truth, gyr, acc, mag = _data(500, seed=11)
    ours = GradientDescentFilter(sample_rate=100.0, beta=0.1, q0=truth[0])
    mine = ours.update_batch(gyr, acc, mag, 0.01)
    f = ahrs_madgwick.Madgwick(gain=0.1, frequency=100.0)
    q = truth[0]
    for i in range(len(gyr)):
        q = f.updateMARG(q, gyr[i], acc[i], mag[i])
    assert np.degrees(quat.angle_between(mine[-1], q)) > 10.0
