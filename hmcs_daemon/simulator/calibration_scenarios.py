"""Simulated calibration sessions: what ``hmcs calibrate accel`` and ``hmcs calibrate mag`` read.

- ``six_pose``: one node held still in six orientations, each of its axes pointing up and then down
  (the six-position accelerometer calibration), 6 s each, turned between them in 2-3 s.
- ``tumble``: one node turned slowly through every orientation (about 20-45 deg/s about three axes at
  incommensurate rates), so its magnetometer sweeps the whole sphere (hard/soft-iron fit).

The chips' errors are the :class:`~hmcs_daemon.simulator.sensors.SensorConfig` of the run
(``accel_bias``, ``hard_iron_ut``, ``soft_iron``), so a test or a user can simulate a node with known
errors and check that the calibration recovers them::

    run = simulate("six_pose", sensor=SensorConfig(accel_bias=(0.3, -0.2, 0.1)))
    write_recording(run, "cal")      # then: hmcs calibrate accel cal/node.dump --node node

Neither is an accuracy benchmark (``benchmark=False``). Quaternions ``[w, x, y, z]``, angles radians.
"""

from __future__ import annotations

import math

import numpy as np

from hmcs_daemon.simulator import signals as sg
from hmcs_daemon.simulator.motion import NodeMotion, RotationChain
from hmcs_daemon.simulator.scenarios import DEG, X, Y, Z, NodeSetup, Scenario, ScenarioSetup, _Integral, register

#: (start, end, axis, turn) of each turn between the six poses, seconds and radians: from +z up, about
#: x to -y, -z and +y up and back, then about y to -x and +x up and back
_SIX_POSE_TURNS = (
    (6.0, 8.0, "x", 90 * DEG), (14.0, 16.0, "x", 90 * DEG), (22.0, 24.0, "x", 90 * DEG),
    (30.0, 32.0, "x", 90 * DEG), (38.0, 40.0, "y", 90 * DEG), (46.0, 49.0, "y", -180 * DEG),
    (55.0, 57.0, "y", 90 * DEG),
)
SIX_POSE_DURATION_S = 63.0


def _build_six_pose(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    """All six poses take :data:`SIX_POSE_DURATION_S`; a shorter run holds the first few only."""
    heading = rng.uniform(-180.0, 180.0) * DEG
    about = {"x": [], "y": []}
    for t0, t1, axis, turn in _SIX_POSE_TURNS:
        about[axis].append(sg.SmoothStep(t0, t1, 0.0, turn))
    # small random tilts, so the poses are held by a hand, not a machined jig
    tilt_x, tilt_y = rng.uniform(-3.0, 3.0, 2) * DEG
    chain = RotationChain([(Z, sg.Const(heading)), (X, sg.total(about["x"]) + tilt_x),
                           (Y, sg.total(about["y"]) + tilt_y)])
    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(chain))])


def _build_tumble(duration: float, rng: np.random.Generator) -> ScenarioSetup:
    on = sg.SmoothStep(3.0, 6.0)  # still at first, then the turning ramps in
    sign = rng.choice([-1.0, 1.0], 3)
    yaw = sg.Const(rng.uniform(-math.pi, math.pi)) + float(sign[0]) * 23 * DEG * _Integral(on)
    pitch = on * sg.Sine(75 * DEG, 1 / 17.0, float(rng.uniform(0, 2 * math.pi)))
    roll = float(sign[2]) * 41 * DEG * _Integral(on)
    chain = RotationChain([(Z, yaw), (Y, pitch), (X, roll)])
    return ScenarioSetup([NodeSetup("node", 1, NodeMotion(chain))])


CALIBRATION_SCENARIOS = (
    Scenario("six_pose", "one node held still in six poses (each axis up, then down) for `hmcs calibrate accel`",
             _build_six_pose, duration_s=SIX_POSE_DURATION_S + 3.0, convergence_s=5.0, benchmark=False),
    Scenario("tumble", "one node turned slowly through every orientation for `hmcs calibrate mag`",
             _build_tumble, duration_s=60.0, convergence_s=5.0, still_s=3.0, benchmark=False),
)

register(*CALIBRATION_SCENARIOS)
