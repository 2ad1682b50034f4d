"""Where each thing goes in a Rerun recording: entity paths for one host and one body, or several.

One host, one body (the default): ``/world/nodes/<node>``, ``/nodes/<node>/...``, ``/world/skeleton/...``,
``/joints/<joint>``. Several bodies: a subject's paths gain ``/subjects/<subject>`` after the root of
their tree, so every subject stands in the one 3D world: ``/world/subjects/<subject>/nodes/<node>``,
``/world/subjects/<subject>/skeleton/...``, ``/subjects/<subject>/nodes/<node>/...``,
``/subjects/<subject>/joints/<joint>``. Several hosts: every path gains ``/hosts/<host>`` first
(``/hosts/<host>/world/subjects/<subject>/nodes/<node>``). The timeline is ``device_time``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

APPLICATION_ID = "hmcs"
TIMELINE = "device_time"

_BAD_PART = re.compile(r"[/\s\\]")


def _check_part(kind: str, value: str) -> str:
    if not isinstance(value, str) or not value or _BAD_PART.search(value) or value in (".", ".."):
        raise ValueError(f"{kind} name {value!r} cannot be part of a Rerun entity path "
                         "(non-empty, no '/', '\\' or white space)")
    return value


def seconds_to_duration(t: np.ndarray) -> np.ndarray:
    """Seconds (float) to ``timedelta64[ns]``, rounded to the nearest nanosecond, (N,)."""
    return np.round(np.asarray(t, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


@dataclass(frozen=True)
class EntityLayout:
    """Entity paths of one recording.

    :param host: ``None`` for one host; else every path starts with ``/hosts/<host>``.
    :param subjects: node name -> subject name for nodes that belong to a named subject (several bodies);
        a node not in it (and a skeleton logged without a subject) uses the paths without a subject.
    """

    host: str | None = None
    subjects: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.host is not None:
            _check_part("host", self.host)
        for node, subject in self.subjects.items():
            _check_part("node", node)
            _check_part("subject", subject)
        object.__setattr__(self, "subjects", dict(self.subjects))

    # ------------------------------------------------------------------ roots
    @property
    def host_root(self) -> str:
        """``""`` or ``/hosts/<host>``: the part of every path that names the host."""
        return "" if self.host is None else f"/hosts/{self.host}"

    @staticmethod
    def _subject_part(subject: str | None) -> str:
        return "" if not subject else f"/subjects/{_check_part('subject', subject)}"

    def root(self, subject: str | None = None) -> str:
        """The root of a subject's time series: ``host_root`` plus ``/subjects/<subject>`` when named."""
        return self.host_root + self._subject_part(subject)

    def subject_of(self, node: str) -> str | None:
        """The subject a node belongs to, or ``None``."""
        return self.subjects.get(node) or None

    def subject_names(self) -> list[str]:
        """Every named subject, in the order first met in :attr:`subjects`."""
        return list(dict.fromkeys(self.subjects.values()))

    # ------------------------------------------------------------------ 3D world
    def world(self) -> str:
        """The host's 3D space, shared by every subject (``ViewCoordinates`` right-handed, Z up)."""
        return f"{self.host_root}/world"

    def subject_world(self, subject: str | None = None) -> str:
        """A subject's part of the 3D space: ``.../world`` or ``.../world/subjects/<subject>``."""
        return self.world() + self._subject_part(subject)

    def node_transform(self, node: str) -> str:
        """The node's ``Transform3D`` (orientation) with its box and axes."""
        return f"{self.subject_world(self.subject_of(node))}/nodes/{_check_part('node', node)}"

    def node_poses(self) -> str:
        """Every node of the host as one ``Boxes3D``: the live view's 3D orientations
        (:mod:`~hmcs_daemon.sinks.rerun.poses`)."""
        return f"{self.world()}/node_poses"

    def bones(self, subject: str | None = None) -> str:
        """Skeleton bones (``LineStrips3D``, metres ENU)."""
        return f"{self.subject_world(subject)}/skeleton/bones"

    def joints(self, subject: str | None = None) -> str:
        """Skeleton joint positions (``Points3D``, metres ENU)."""
        return f"{self.subject_world(subject)}/skeleton/joints"

    # ------------------------------------------------------------------ time series
    def joint_angles(self, subject: str | None = None) -> str:
        """The parent of every joint-angle series of a subject."""
        return f"{self.root(subject)}/joints"

    def joint_angle(self, joint: str, subject: str | None = None) -> str:
        """One joint's angles (``Scalars``, degrees): ``.../joints/<joint>``."""
        return f"{self.joint_angles(subject)}/{_check_part('joint', joint)}"

    def node_root(self, node: str) -> str:
        """The parent of a node's time series: ``.../nodes/<node>``."""
        return f"{self.root(self.subject_of(node))}/nodes/{_check_part('node', node)}"

    def node_series(self, node: str, key: str) -> str:
        """One of a node's time series, e.g. ``key="euler"`` or ``"filter/lambda"``."""
        return f"{self.node_root(node)}/{key}"

    def sink_health(self, key: str) -> str:
        """The Rerun output's own counters (``dropped``, ``queued``), once per host."""
        return f"{self.host_root}/sink/{key}"
