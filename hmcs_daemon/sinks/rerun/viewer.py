"""The Rerun viewer as a process and as a network endpoint: display check, ports, spawning, reachability."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from urllib.parse import urlsplit

DEFAULT_GRPC_PORT = 9876
#: the URL schemes a Rerun gRPC endpoint can have
URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


class ViewerUnreachable(ConnectionError):
    """Nothing answers at a viewer URL; the message names the URL and how to start a viewer."""


def display_available(env: dict | None = None) -> bool:
    """True when a local viewer window can open: X11 or Wayland on Linux, always on macOS and Windows."""
    env = os.environ if env is None else env
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def grpc_url(host: str, port: int) -> str:
    """The URL a viewer or SDK uses for a Rerun gRPC endpoint."""
    return f"rerun+http://{host}:{port}/proxy"


def endpoint_of(url: str) -> tuple[str, int]:
    """``(host, port)`` of a Rerun gRPC URL (port 9876 when the URL has none).

    :raises ValueError: for a URL that is not a Rerun gRPC URL.
    """
    if not str(url).startswith(URL_SCHEMES):
        raise ValueError(f"connect URL must look like rerun+http://HOST:PORT/proxy, got {url!r}")
    parts = urlsplit(str(url))
    try:
        port = parts.port
    except ValueError:
        raise ValueError(f"connect URL {url!r} has a bad port") from None
    if not parts.hostname:
        raise ValueError(f"connect URL {url!r} names no host")
    return parts.hostname, port if port is not None else DEFAULT_GRPC_PORT


def port_open(port: int, host: str = "127.0.0.1", timeout: float = 0.2) -> bool:
    """True when something accepts TCP connections at ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def check_endpoint(url: str, timeout: float = 1.0) -> None:
    """Make sure a viewer (or any Rerun gRPC server) accepts connections at ``url``.

    :raises ViewerUnreachable: naming the URL, why, and how to start a viewer there.
    """
    host, port = endpoint_of(url)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return
    except OSError as err:
        why = err.strerror or type(err).__name__
    raise ViewerUnreachable(
        f"no Rerun viewer at {url} ({why}); start one there with `rerun --port {port}` "
        f"(or use --serve and `rerun --connect`, or --save FILE.rrd)")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (Rerun's port 0 would report ``:0`` in its URL)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def spawn_viewer(port: int = DEFAULT_GRPC_PORT, *, timeout: float = 15.0) -> subprocess.Popen | None:
    """Start a Rerun viewer listening on 127.0.0.1:``port``, detached from this process's session (so
    Ctrl-C here does not close it), and wait until it listens. A viewer already listening there is reused
    (returns ``None``). ``rerun.spawn`` would bind the viewer to every interface; this binds loopback only.

    :raises RuntimeError: when the viewer exits or does not listen within ``timeout`` seconds.
    """
    if port_open(port):
        return None
    exe = shutil.which("rerun")
    cmd = [exe] if exe else [sys.executable, "-m", "rerun"]
    cmd += ["--port", str(port), "--bind", "127.0.0.1", "--expect-data-soon", "--hide-welcome-screen",
            "--memory-limit", "75%"]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if port_open(port):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"the Rerun viewer exited with status {proc.returncode} ({' '.join(cmd)})")
        time.sleep(0.05)
    raise RuntimeError(f"the Rerun viewer did not listen on 127.0.0.1:{port} within {timeout:.0f} s")
