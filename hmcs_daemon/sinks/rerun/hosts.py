"""The merged view of several hosts' daemons in one Rerun recording.

Each daemon sends the default layout of its own paths (:mod:`hmcs_daemon.sinks.rerun.blueprint`),
which cannot name the other hosts. :func:`hosts_blueprint` is the layout of the whole session: one 3D
view per host side by side, each host's joint angles and each host's nodes' Euler angles, built from
the same :class:`~hmcs_daemon.sinks.rerun.layout.EntityLayout` paths the daemons log to.
:func:`send_hosts_blueprint` sends it into the shared recording of a running viewer or collector
(``tools/rerun_hosts.py`` is the command line), where it becomes the active layout.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import rerun.blueprint as rrb

from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID, TIMELINE, EntityLayout


def hosts_blueprint(hosts: Sequence[str], nodes: Mapping[str, Sequence[str]] | None = None, *,
                    subjects: Mapping[str, Mapping[str, str]] | None = None, window: float = 10.0) -> rrb.Blueprint:
    """The session's layout.

    :param hosts: the ``--host-name`` of every daemon, in the order the views show them.
    :param nodes: host -> its node names, for per-node Euler panels (a host not listed gets one panel of
        everything under its ``nodes`` tree).
    :param subjects: host -> (node -> subject), as each daemon's ``[[bodies]]`` give them.
    :param window: seconds of ``device_time`` the time series show before the cursor.
    """
    if not hosts:
        raise ValueError("hosts_blueprint needs at least one host name")
    if not window > 0:
        raise ValueError(f"window must be positive seconds, got {window!r}")
    nodes = nodes or {}
    subjects = subjects or {}
    recent = rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window),
                                  end=rrb.TimeRangeBoundary.cursor_relative())

    def series(name: str, contents) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin="/", contents=contents, time_ranges=recent,
                                  plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True))

    eye = rrb.EyeControls3D(position=[0.85, -1.05, 1.45], look_target=[0.05, -0.3, 1.05], eye_up=[0, 0, 1])
    worlds, angles, eulers = [], [], []
    for host in hosts:
        lay = EntityLayout(host=host, subjects=dict(subjects.get(host, {})))
        worlds.append(rrb.Spatial3DView(name=f"{host} (ENU, metres)", origin=lay.world(), eye_controls=eye))
        angles.append(series(f"{host}: joint angles (deg)",
                             [f"{lay.joint_angles(s)}/**" for s in [None] + lay.subject_names()]))
        names = list(nodes.get(host, ()))
        if names:
            eulers.append(series(f"{host}: roll, pitch, yaw (deg)", [lay.node_series(n, "euler") for n in names]))
        else:
            eulers.append(series(f"{host}: node series", f"{lay.host_root}/nodes/**"))
    layout = rrb.Vertical(rrb.Horizontal(*worlds, name="Hosts"), rrb.Horizontal(*angles, name="Joint angles"),
                          rrb.Horizontal(*eulers, name="Euler angles"), row_shares=[3, 2, 2])
    return rrb.Blueprint(layout, rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following"),
                         collapse_panels=True)


def send_hosts_blueprint(url: str, recording_id: str, blueprint: rrb.Blueprint, timeout: float = 10.0) -> None:
    """Send ``blueprint`` to the viewer or collector at gRPC ``url`` as the active layout of the
    application's recording ``recording_id`` (the one the daemons share)."""
    import rerun as rr

    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    rec.connect_grpc(url)
    rec.send_blueprint(blueprint, make_active=True, make_default=True)
    rec.flush(timeout_sec=timeout)
    rec.disconnect()
