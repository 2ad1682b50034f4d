"""The Rerun output, in parts with one job each.

- :mod:`.viewer`: the viewer as a process and an endpoint (display, ports, spawning, reachability).
- :mod:`.plan`: which outputs a run gets, and the lines that say so.
- :mod:`.layout`: entity paths (host and subject prefixes) and the timeline.
- :mod:`.blueprint`: the default view, from the layout.
- :mod:`.columns`: whole arrays to Rerun through the public ``send_columns``.
- :mod:`.entities`: rows to chunks for one recording stream.
- :mod:`.output`: one stream, its queue, thread and loss policy.
- :mod:`.sink`: :class:`RerunSink`, fanning rows out to a file and a live output.
- :mod:`.rrd`: checks that a written file is complete.
"""

from hmcs_daemon.sinks.rerun.layout import APPLICATION_ID, TIMELINE, EntityLayout, seconds_to_duration
from hmcs_daemon.sinks.rerun.plan import OutputPlan, plan_outputs
from hmcs_daemon.sinks.rerun.sink import RerunSink
from hmcs_daemon.sinks.rerun.viewer import (
    DEFAULT_GRPC_PORT,
    ViewerUnreachable,
    display_available,
    free_port,
    grpc_url,
    port_open,
    spawn_viewer,
)

__all__ = [
    "APPLICATION_ID", "TIMELINE", "DEFAULT_GRPC_PORT", "EntityLayout", "OutputPlan", "RerunSink",
    "ViewerUnreachable", "display_available", "free_port", "grpc_url", "plan_outputs", "port_open",
    "seconds_to_duration", "spawn_viewer",
]
