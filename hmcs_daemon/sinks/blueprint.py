"""The default Rerun layout of the daemon, built in code and sent with :class:`RerunSink`.

Left: the 3D body (node boxes with their axes, skeleton bones and joints) above the joint angles.
Right: Euler angles per node, the filter's ``lambda`` and its acceleration/magnetic errors, and tabs with
the health counters and the raw sensor values per node. Time series show the last ``window`` seconds of
``device_time`` before the time cursor, so a live view scrolls.

Rerun's entity-path filters only take ``/**`` at the end, so per-node views need the node names; the sink
sends this blueprint again whenever it meets a node it did not know.
"""

from __future__ import annotations

from typing import Sequence

import rerun.blueprint as rrb

from hmcs_daemon.sinks.rerun_sink import TIMELINE

#: with more nodes than this, per-node views go into tabs instead of a grid
GRID_MAX_NODES = 4


def _panels() -> rrb.TimePanel:
    # "following": the cursor stays on the newest data, live and when a file is opened
    return rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following")


def _series(name: str, contents: list[str] | str, window: float, origin: str = "/") -> rrb.TimeSeriesView:
    recent = rrb.VisibleTimeRange(
        TIMELINE,
        start=rrb.TimeRangeBoundary.cursor_relative(seconds=-window),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    return rrb.TimeSeriesView(name=name, origin=origin, contents=contents, time_ranges=recent)


def _group(views: list, name: str) -> rrb.Container:
    if len(views) <= GRID_MAX_NODES:
        return rrb.Grid(*views, name=name)
    return rrb.Tabs(*views, name=name)


def default_blueprint(nodes: Sequence[str] = (), *, window: float = 10.0) -> rrb.Blueprint:
    """The layout for the given node names (may be empty: then one view plots every series).

    :param nodes: node names as logged under ``/world/nodes/<name>``.
    :param window: seconds of device time the time series show before the cursor.
    """
    if not window > 0:
        raise ValueError(f"window must be positive seconds, got {window!r}")
    nodes = list(nodes)
    # a camera in front of the body (which faces +x) and to its right, framing the skeleton hanging from
    # the shoulder at 1.4 m and the row of node boxes beside it (the sink's NODE_ROW_ORIGIN)
    body = rrb.Spatial3DView(
        name="Body (ENU, metres)", origin="/world",
        eye_controls=rrb.EyeControls3D(position=[0.85, -1.05, 1.45], look_target=[0.05, -0.3, 1.05], eye_up=[0, 0, 1]),
    )
    joints = _series("Joint angles (deg)", "/joints/**", window, origin="/joints")
    if nodes:
        euler = _group([_series(f"{n}: roll, pitch, yaw (deg)", f"/nodes/{n}/euler/**", window) for n in nodes],
                       "Euler angles")
        lam = _series("Filter lambda", [f"/nodes/{n}/filter/lambda" for n in nodes], window)
        errors = _series("Filter errors (acc m/s^2, mag uT)", [f"/nodes/{n}/filter/errors" for n in nodes], window)
        rates = _series("Rates (Hz)", [f"/nodes/{n}/counters/rate_hz" for n in nodes], window)
        counters = _series(
            "Counters",
            [f"+ /nodes/{n}/counters/**" for n in nodes]
            + [f"- /nodes/{n}/counters/{k}" for n in nodes for k in ("rate_hz", "temp")]
            + ["+ /sink/dropped"],
            window,
        )
        raw = [rrb.Vertical(*[_series(f"{n} {k}", f"/nodes/{n}/{k}", window) for k in ("gyr", "acc", "mag")],
                            name=f"{n} raw") for n in nodes]
    else:  # before the first node is known
        everything = _series("Time series", "/**", window)
        return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(body, joints, row_shares=[3, 1]), everything),
                             _panels(), collapse_panels=True)
    filt = rrb.Horizontal(lam, errors)
    health = rrb.Tabs(rates, counters, *raw, name="Health and raw sensors")
    layout = rrb.Horizontal(
        rrb.Vertical(body, joints, row_shares=[3, 1]),
        rrb.Vertical(euler, filt, health, row_shares=[2, 1, 1]),
        column_shares=[1, 1],
    )
    return rrb.Blueprint(layout, _panels(), collapse_panels=True)
