"""Stand-ins for a Rerun recording stream, shared by the tests of the Rerun writer and sink."""

from __future__ import annotations

import threading


class StreamStandIn:
    """Takes every call a ``rerun.RecordingStream`` gets from the writer and does nothing; a test
    overrides the calls it looks at."""

    def __init__(self) -> None:
        self.lock = threading.Lock()

    def log(self, path, obj, static=False) -> None:
        pass

    def send_columns(self, path, indexes, columns) -> None:
        pass

    def send_blueprint(self, *args, **kwargs) -> None:
        pass

    def flush(self, timeout_sec: float) -> None:
        pass

    def disconnect(self) -> None:
        pass


class CaptureStream(StreamStandIn):
    """Keeps what was sent: ``static`` the (entity, archetype name) of every ``log`` call, ``chunks``
    per entity the list of its chunks, each (times in ns, [(component, values as a list), ...])."""

    def __init__(self) -> None:
        super().__init__()
        self.chunks: dict[str, list] = {}
        self.static: list = []

    def log(self, path, obj, static=False) -> None:
        with self.lock:
            self.static.append((path, type(obj).__name__))

    def send_columns(self, path, indexes, columns) -> None:
        t = list(indexes)[0].as_arrow_array().cast("int64").to_pylist()
        cols = [(str(c.component_descriptor()), c.as_arrow_array().to_pylist()) for c in columns]
        with self.lock:
            self.chunks.setdefault(path, []).append((t, cols))


def read_passes(fused: dict, sizes: tuple[int, ...]) -> list[list[list]]:
    """Each node's rows (``fused``: name -> rows) cut into read passes, node after node: in pass k node j
    gives its next ``sizes[(k + j) % len(sizes)]`` rows (0: none of that node in the pass); passes with no
    rows at all are left out."""
    names = list(fused)
    at = dict.fromkeys(names, 0)
    out, k = [], 0
    while any(at[n] < len(fused[n]) for n in names):
        one = []
        for j, n in enumerate(names):
            part = fused[n][at[n]:at[n] + sizes[(k + j) % len(sizes)]]
            at[n] += len(part)
            if part:
                one.append(part)
        if one:
            out.append(one)
        k += 1
    return out
