"""What the per-node pipeline hands to every sink."""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from drivers.sample import Sample


@dataclass(slots=True)
class NodeOutput:
    """One fused sample of one node.

    :param node: the node's configured name (also its Rerun entity name).
    :param segment: body segment the node drives, or ``""``.
    :param sample: the calibrated input sample (SI units).
    :param q_sensor: filter output, sensor to ENU earth, ``[w, x, y, z]``, (4,).
    :param q_segment: segment orientation after sensor-to-segment alignment, (4,); equals
        ``q_sensor`` when the node has no alignment.
    :param euler_deg: ``[roll, pitch, yaw]`` of ``q_segment``, degrees, (3,).
    :param internals: the filter's read-only internal values (see ``OrientationFilter.internals``).
    :param counters: the node's health counters (frames, crc_errors, resyncs, seq_gaps, drops, ...).
    :param t_arrival: host time the sample's bytes arrived, seconds (``time.monotonic()`` domain).
    """

    node: str
    segment: str
    sample: Sample
    q_sensor: np.ndarray
    q_segment: np.ndarray
    euler_deg: np.ndarray
    internals: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    t_arrival: float = float("nan")


class Sink(abc.ABC):
    """Receives every node's outputs. ``handle`` must never block acquisition for long."""

    @abc.abstractmethod
    def handle(self, out: NodeOutput) -> None: ...

    def handle_skeleton(self, t_dev: float, joints: dict[str, np.ndarray], angles: dict[str, float]) -> None:
        """Optional: the body's joint positions (m, ENU) and joint angles (degrees) at device time ``t_dev``."""

    def handle_body(self, t_dev: float, q_segments: dict[str, np.ndarray]) -> None:
        """Optional: every node-driven segment's orientation ``q_GB`` (4,) (segment to ENU) paired at device
        time ``t_dev`` (the exports' frames; see :class:`hmcs_daemon.pipeline.BodyTracker`)."""

    def close(self) -> None:
        """Flush and close. Idempotent."""
