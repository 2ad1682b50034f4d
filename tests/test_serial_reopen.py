"""A reopened port keeps the bytes the node already sent, and a link that disconnects is closed by its
own thread, never by the shared I/O thread that every other link depends on."""

from __future__ import annotations

import os
import socket
import threading
import time

from drivers.transports.serial_port import SerialTransport
from hmcs_daemon.pipeline import NodePipeline
from hmcs_daemon.supervisor import LinkSpec, Supervisor
from tests.test_pipeline import RecordingFilter
from tests.test_serial_pty import Pty
from tests.test_supervisor import ListSink, frame
from tests.waiting import wait_for


def read_n(tr: SerialTransport, n: int, guard_s: float = 10.0) -> bytes:
    got = b""
    deadline = time.monotonic() + guard_s  # a hang guard only
    while len(got) < n and time.monotonic() < deadline:
        data, _ = tr.read(0.05)
        got += data
    return got


def test_open_and_reopen_keep_the_bytes_waiting_in_the_port():
    pty = Pty()
    frames = b"".join(frame(1, i) for i in range(60))
    half = len(frames) // 2
    try:
        os.write(pty.master, frames[:half])  # the node streams before the daemon opens the port
        tr = SerialTransport(pty.path)
        tr.open()
        assert read_n(tr, half) == frames[:half]
        tr.close()
        os.write(pty.master, frames[half:])  # ... and goes on while the link is down
        tr.open()
        assert read_n(tr, len(frames) - half) == frames[half:]
        tr.close()
    finally:
        pty.close_master()
        os.close(pty.slave)


class _Peer:
    """A TCP server on 127.0.0.1 that streams frames to the link that connects, until told to hang up."""

    def __init__(self, node_id: int) -> None:
        self.srv = socket.socket()
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(4)
        self.url = f"socket://127.0.0.1:{self.srv.getsockname()[1]}"
        self.node_id = node_id
        self.hang_up = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.srv.settimeout(0.2)
        seq = 0
        while not self.stop.is_set():
            try:
                conn, _ = self.srv.accept()
            except OSError:
                continue
            with conn:
                while not self.stop.is_set() and not self.hang_up.is_set():
                    try:
                        conn.sendall(frame(self.node_id, seq & 0xFFFF))
                    except OSError:
                        break
                    seq += 1
                    time.sleep(0.01)
            self.hang_up.clear()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.srv.close()


def test_a_disconnecting_socket_link_is_closed_outside_the_shared_io_thread(monkeypatch):
    from serial.urlhandler import protocol_socket

    closed_in: list[str] = []
    real_close = protocol_socket.Serial.close

    def recording_close(self):
        if self.is_open:
            closed_in.append(threading.current_thread().name)
        real_close(self)

    monkeypatch.setattr(protocol_socket.Serial, "close", recording_close)
    peers = [_Peer(1), _Peer(2)]
    specs = [LinkSpec(name=f"n{i}", url=p.url, format="hmcs", nodes={None: f"n{i}"}) for i, p in enumerate(peers)]
    pipes = {s.name: NodePipeline(s.name, RecordingFilter()) for s in specs}
    sup = Supervisor(specs, pipes, [ListSink()], backoff_initial_s=0.05, backoff_max_s=0.1)
    try:
        with sup:
            assert wait_for(lambda: all(sup.node_health[s.name].outputs > 20 for s in specs))
            peers[0].hang_up.set()
            assert wait_for(lambda: sup.link_health["n0"].link_losses >= 1)
            assert wait_for(lambda: sup.link_health["n0"].reconnects >= 1)
    finally:
        for p in peers:
            p.close()
    assert closed_in and "hmcs-io" not in closed_in, closed_in
    assert set(closed_in) <= {"hmcs-read-n0", "hmcs-read-n1"}
