"""Which Rerun outputs a run gets (viewer, remote viewer, file, server) and the lines that say so."""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from hmcs_daemon.sinks.rerun.viewer import DEFAULT_GRPC_PORT, display_available, endpoint_of, free_port, grpc_url


@dataclass(frozen=True)
class OutputPlan:
    """Where a Rerun sink sends its data, after the headless rule has been applied.

    :param spawn: start a local viewer (or reuse one on ``spawn_port``) and stream to it.
    :param connect: gRPC URL of a remote viewer, or ``None``.
    :param save: path of an ``.rrd`` file, or ``None``.
    :param serve_port: serve gRPC on 127.0.0.1 at this port for viewers to connect, or ``None``.
    :param fallback_dir: where a file goes when a viewer is lost mid-run.
    :param messages: human-readable lines: what goes where and how to view it.
    """

    spawn: bool = False
    spawn_port: int = DEFAULT_GRPC_PORT
    connect: str | None = None
    save: Path | None = None
    serve_port: int | None = None
    fallback_dir: Path = Path(".")
    messages: tuple[str, ...] = field(default_factory=tuple)

    @property
    def message(self) -> str:
        """All of :attr:`messages` on one line each."""
        return "\n".join(self.messages)

    @property
    def live(self) -> bool:
        """True when a viewer watches (spawned, connected or served)."""
        return self.spawn or self.connect is not None or self.serve_port is not None

    @property
    def viewer_url(self) -> str | None:
        """The gRPC URL the run streams to (spawned or connected viewer), or ``None``."""
        if self.connect is not None:
            return self.connect
        return grpc_url("127.0.0.1", self.spawn_port) if self.spawn else None


def fallback_path(directory: str | os.PathLike, stem: str = "hmcs") -> Path:
    """``directory/<stem>-YYYYmmdd-HHMMSS.rrd`` (a number added when that name exists)."""
    base = Path(directory) / time.strftime(f"{stem}-%Y%m%d-%H%M%S")
    path, k = base.with_suffix(".rrd"), 1
    while path.exists():
        path, k = Path(f"{base}-{k}.rrd"), k + 1
    return path


def check_writable(path: str | os.PathLike) -> None:
    """Create ``path`` (and its folder) as an empty file, or say in one line why it cannot be written.

    :raises OSError: with a message naming the path and the reason (permission, no such folder, full or
        read-only file system).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o666)
        try:
            # one byte written and taken back: a full disk refuses it (the open alone succeeds)
            os.write(fd, b"\0")
            if path.is_file():
                os.ftruncate(fd, 0)
        finally:
            os.close(fd)
    except OSError as err:
        reason = {errno.ENOSPC: "the disk is full", errno.EROFS: "read-only file system",
                  errno.EACCES: "permission denied"}.get(err.errno, err.strerror or str(err))
        raise OSError(err.errno, f"cannot write the Rerun file {path}: {reason}") from None


def plan_outputs(
    spawn: bool = False,
    connect: str | None = None,
    save: str | os.PathLike | None = None,
    serve: bool | int = False,
    *,
    spawn_port: int = DEFAULT_GRPC_PORT,
    fallback_dir: str | os.PathLike = ".",
    env: dict | None = None,
) -> OutputPlan:
    """Decide the outputs and say how to view them.

    With nothing asked for, a live viewer is spawned when a display is available; otherwise (and also
    when ``spawn`` is asked for without a display, since the viewer would fail to open) the data is
    saved to ``fallback_dir/hmcs-YYYYmmdd-HHMMSS.rrd`` and the message says ``rerun PATH``.

    :param serve: ``True`` serves on :data:`DEFAULT_GRPC_PORT`, an int on that port (0: a free port).
    :raises ValueError: for a bad URL, file name or port.
    """
    if connect is not None:
        endpoint_of(connect)  # raises ValueError with the reason
    if serve is True:
        serve_port: int | None = DEFAULT_GRPC_PORT
    elif serve is False or serve is None:
        serve_port = None
    else:
        serve_port = int(serve)
        if not 0 <= serve_port <= 65535:
            raise ValueError(f"serve port must be 0..65535, got {serve!r}")
        if serve_port == 0:
            serve_port = free_port()
    messages: list[str] = []
    nothing_asked = not spawn and connect is None and save is None and serve_port is None
    has_display = display_available(env)
    if (spawn or nothing_asked) and not has_display:
        if spawn:
            messages.append("no display (DISPLAY/WAYLAND_DISPLAY unset): not spawning a viewer")
        spawn = False
        if save is None and connect is None and serve_port is None:
            save = fallback_path(fallback_dir)
    elif nothing_asked:
        spawn = True
    save_path = Path(save) if save is not None else None
    if save_path is not None and save_path.suffix != ".rrd":
        raise ValueError(f"Rerun save path must end in .rrd, got {str(save_path)!r}")
    if spawn:
        messages.append(f"spawning a Rerun viewer on 127.0.0.1:{spawn_port} (or using the one already there; "
                        f"it stays open after hmcs stops) and streaming to it")
    if connect is not None:
        messages.append(f"streaming to the Rerun viewer at {connect}")
    if serve_port is not None:
        url = grpc_url("127.0.0.1", serve_port)
        messages.append(f"serving Rerun data at {url}; view it with: rerun --connect {url}")
    if save_path is not None:
        messages.append(f"saving Rerun data to {save_path}; open it with: rerun {save_path}")
    return OutputPlan(spawn=bool(spawn), spawn_port=spawn_port, connect=connect, save=save_path,
                      serve_port=serve_port, fallback_dir=Path(fallback_dir), messages=tuple(messages))
