"""Simulated HMCS nodes with exact ground truth.

``simulate("arm_swing", seed=0)`` returns a :class:`SimResult` whose ``nodes`` hold, per node, the true
orientation and rate, the chip counts an MPU6050 + HMC5883L would report, and the SI values a perfect
decoder yields from them. :mod:`hmcs_daemon.simulator.recording` writes a run as wire-format frames and
CSV files; :mod:`hmcs_daemon.simulator.serve` serves live nodes on pseudo-terminals or local sockets.
"""

from hmcs_daemon.simulator.scenarios import SCENARIOS, Scenario, SimResult, simulate
from hmcs_daemon.simulator import mechanisms  # noqa: F401,E402  (registers the mechanism scenarios)
from hmcs_daemon.simulator.sensors import EarthField, NodeTrace, SensorConfig

from hmcs_daemon.simulator import calibration_scenarios  # noqa: F401,E402  (registers six_pose, tumble)

__all__ = ["SCENARIOS", "Scenario", "SimResult", "simulate", "EarthField", "NodeTrace", "SensorConfig"]
