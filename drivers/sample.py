"""The one sample type every stage speaks, from the decoder on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


#: ``Sample.flags`` bit (above every wire format's own bits): the format has no device clock, so
#: ``t_dev`` is only the arrival time; the node pipeline replaces it with a device clock estimated from
#: the arrivals (``hmcs_daemon.clock.ArrivalClock``). Decoders of such formats number their samples
#: and skip a number for every sample they know was lost, so the gap is seen.
HOST_TIME = 1 << 16


@dataclass(slots=True)
class Sample:
    """One time instant of one node, in SI units.

    :param node_id: the node's id (from the wire format, or assigned per port).
    :param seq: sequence counter as sent by the node (wraps; the pipeline unwraps it).
    :param t_dev: device time of the sample, seconds (unwrapped device clock).
    :param t_host: host arrival time of the bytes that completed the sample, seconds
        (``time.monotonic()`` domain), or NaN for offline data.
    :param gyr: angular rate, rad/s, shape (3,), MPU6050 body axes.
    :param acc: specific force, m/s^2, shape (3,), MPU6050 body axes (about +9.81 on the up axis at rest).
    :param mag: magnetic field, microtesla, shape (3,), already remapped to the MPU6050 axes; ``None``
        when this sample carries no fresh magnetometer reading (75 Hz magnetometer, overflow, 6-axis node).
    :param temp: die temperature, degrees Celsius, or NaN when unknown.
    :param flags: format-specific status bits (see the decoder that made the sample), plus
        :data:`HOST_TIME`.
    """

    node_id: int
    seq: int
    t_dev: float
    t_host: float
    gyr: np.ndarray
    acc: np.ndarray
    mag: np.ndarray | None = None
    temp: float = float("nan")
    flags: int = 0
    extra: dict = field(default_factory=dict)
