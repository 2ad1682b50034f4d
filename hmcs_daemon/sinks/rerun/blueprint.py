"""The default Rerun layout, built in code from the entity layout alone (it imports no sink).

Left: the 3D body (node boxes with their axes, skeleton bones and joints) above one panel per joint
(each with its own scale). Right: each node's rotation from the N-pose (Euler angles for a node on no segment), the filter's ``lambda`` and its
acceleration/magnetic errors, and tabs with the health counters and the raw sensor values per node.
Time series show the last ``window`` seconds of ``device_time`` before the time cursor, so a live view
scrolls; their legends sit in the corner, out of the way.

Rerun's entity-path filters only take ``/**`` at the end, so per-node and per-joint views need the names;
the sink sends this blueprint again whenever it meets a node or joint it did not know.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import rerun.blueprint as rrb

from hmcs_daemon.sinks.rerun.layout import TIMELINE, EntityLayout

#: with more panels than this, per-node and per-joint views go into tabs instead of a grid
GRID_MAX = 4


def _time_panel() -> rrb.TimePanel:
    # "following": the cursor stays on the newest data, live and when a file is opened
    return rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following")


def _series(name: str, contents: list[str] | str, window: float) -> rrb.TimeSeriesView:
    recent = rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, time_ranges=recent,
                              plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True))


def _group(views: list, name: str) -> rrb.Container:
    if len(views) <= GRID_MAX:
        return rrb.Grid(*views, name=name)
    return rrb.Tabs(*views, name=name)


def default_blueprint(layout: EntityLayout | None = None, nodes: Sequence[str] = (), *,
                      joints: Mapping[str | None, Sequence[str]] | None = None, rotation_nodes: Sequence[str] = (),
                      window: float = 10.0) -> rrb.Blueprint:
    """The layout for the given nodes and joints (both may be empty: then one view plots every series).

    :param layout: entity paths (default: one host, one body).
    :param nodes: node names.
    :param joints: subject (``None`` for the single body) -> joint names with angle series (``elbow``,
        ``shoulder``); without it one panel shows every joint angle.
    :param rotation_nodes: nodes on a body segment, plotted as their rotation from the N-pose
        (``nodes/<node>/rotation``) instead of Euler angles.
    :param window: seconds of device time the time series show before the cursor.
    """
    if not window > 0:
        raise ValueError(f"window must be positive seconds, got {window!r}")
    lay = layout if layout is not None else EntityLayout()
    nodes = list(nodes)
    subjects = [None] + lay.subject_names()
    # a camera in front of the body (which faces +x) and to its right, framing the skeleton hanging from
    # the shoulder at 1.4 m and the row of node boxes beside it (the writer's NODE_ROW_ORIGIN)
    eye = rrb.EyeControls3D(position=[0.85, -1.05, 1.45], look_target=[0.05, -0.3, 1.05], eye_up=[0, 0, 1])
    worlds = [s for s in subjects if s is None or any(lay.subject_of(n) == s for n in nodes)]
    body = rrb.Spatial3DView(name="Body (ENU, metres)" if len(subjects) == 1 else "Bodies (ENU, metres)",
                             origin=lay.world(), eye_controls=eye)
    joint_views = []
    for subject, names in (joints or {}).items():
        who = "" if subject is None else f"{subject} "
        joint_views += [_series(f"{who}{j} (deg)", lay.joint_angle(j, subject), window) for j in names]
    if not joint_views:
        joint_views = [_series("Joint angles (deg)", f"{lay.joint_angles(s)}/**", window) for s in worlds]
    angles = _group(joint_views, "Joint angles")
    left = rrb.Vertical(body, angles, row_shares=[3, 2])
    if not nodes:  # before the first node is known
        everything = _series("Time series", f"{lay.host_root}/**" if lay.host_root else "/**", window)
        return rrb.Blueprint(rrb.Horizontal(left, everything), _time_panel(), collapse_panels=True)
    s = lay.node_series
    rot = set(rotation_nodes)
    euler = _group([_series(f"{n}: rotation from the N-pose (deg)", s(n, "rotation"), window) if n in rot
                    else _series(f"{n}: roll, pitch, yaw (deg)", s(n, "euler"), window) for n in nodes],
                   "Orientations")
    lam = _series("Filter lambda", [s(n, "filter/lambda") for n in nodes], window)
    errors = _series("Filter errors (acc m/s^2, mag uT)", [s(n, "filter/errors") for n in nodes], window)
    rates = _series("Rates (Hz)", [s(n, "rate_hz") for n in nodes], window)
    counters = _series("Counters", [s(n, "counters") for n in nodes] + [lay.sink_health("dropped")], window)
    raw = [rrb.Vertical(*[_series(f"{n} {k}", s(n, k), window) for k in ("gyr", "acc", "mag")], name=f"{n} raw")
           for n in nodes]
    filt = rrb.Horizontal(lam, errors)
    health = rrb.Tabs(rates, counters, *raw, name="Health and raw sensors")
    layout_ = rrb.Horizontal(left, rrb.Vertical(euler, filt, health, row_shares=[2, 1, 1]), column_shares=[1, 1])
    return rrb.Blueprint(layout_, _time_panel(), collapse_panels=True)
