"""Captured byte streams replayed through a pseudo-terminal (and loop://, socket://) into SerialTransport
and the node frame decoder give exactly the frames that were sent."""

from __future__ import annotations

import os
import random
import socket
import struct
import threading
import time
import tty

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.errors import LinkLostError
from drivers.formats import create_decoder
from drivers.formats.node_frame import IMU_FRAME_SIZE, NodeFrameDecoder
from drivers.transports import open_transport
from drivers.transports.serial_port import SerialTransport
from tests.conftest import REPO

DATA = REPO / "tests" / "data"
CAPTURES = ["node_c_encoder.bin", "node_py_encoder.bin"]
GUARD_S = 20.0  # a hang guard only, never a timing assertion


def split_frames(data: bytes) -> list[bytes]:
    assert len(data) % IMU_FRAME_SIZE == 0
    return [data[i:i + IMU_FRAME_SIZE] for i in range(0, len(data), IMU_FRAME_SIZE)]


def frame_key(f: bytes) -> tuple[int, int, int]:
    seq, t_us = struct.unpack_from("<HI", f, 5)
    return f[4], seq, t_us


def sample_key(s) -> tuple[int, int, int]:
    return s.node_id, s.seq, round(s.t_dev * 1e6) & 0xFFFFFFFF


class Pty:
    """A pseudo-terminal pair in raw mode; ``path`` is the slave, bytes written to the master arrive there."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)

    def send(self, data: bytes, chunks: list[int] | None = None) -> threading.Thread:
        """Write ``data`` from a thread (a pty holds only a few kB), in the given chunk sizes."""

        def run() -> None:
            pos, k = 0, 0
            while pos < len(data):
                n = chunks[k % len(chunks)] if chunks else 4096
                k += 1
                os.write(self.master, data[pos:pos + n])
                pos += n

        t = threading.Thread(target=run, daemon=True)
        t.start()
        return t

    def close_master(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1

    def close(self) -> None:
        self.close_master()
        if self.slave >= 0:
            os.close(self.slave)
            self.slave = -1


@pytest.fixture
def pty_pair():
    p = Pty()
    yield p
    p.close()


def receive(transport, decoder, n_frames: int) -> list:
    """Read and decode until ``n_frames`` samples came (or the hang guard expires)."""
    out: list = []
    deadline = time.monotonic() + GUARD_S
    while len(out) < n_frames and time.monotonic() < deadline:
        data, t_host = transport.read(0.05)
        if data:
            out += decoder.feed(data, t_host)
    return out


def read_until_link_lost(transport) -> bytes:
    """Read until the transport raises (LinkLostError is the expected end) or the hang guard expires;
    returns what came before, so a caller that expects nothing more can check it."""
    got = b""
    deadline = time.monotonic() + GUARD_S
    while time.monotonic() < deadline:
        data, _ = transport.read(0.05)
        got += data
    return got


def drain(transport, decoder, quiet_reads: int = 4) -> list:
    """Read until the link stays quiet for a few reads (for streams whose frame count is the question)."""
    out: list = []
    quiet = 0
    deadline = time.monotonic() + GUARD_S
    while quiet < quiet_reads and time.monotonic() < deadline:
        data, t_host = transport.read(0.05)
        if data:
            quiet = 0
            out += decoder.feed(data, t_host)
        else:
            quiet += 1
    return out


@pytest.mark.parametrize("capture", CAPTURES)
def test_clean_capture_through_pty(pty_pair, capture):
    data = (DATA / capture).read_bytes()
    frames = split_frames(data)
    dec = create_decoder("hmcs")
    with open_transport(pty_pair.path) as tr:
        assert isinstance(tr, SerialTransport) and tr.is_open
        writer = pty_pair.send(data)
        out = receive(tr, dec, len(frames))
        writer.join()
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]
    assert dec.stats.crc_errors == 0 and dec.stats.bytes_discarded == 0
    assert all(s.t_host > 0 for s in out)


def test_garbage_between_frames_through_pty(pty_pair):
    rng = random.Random(21)
    frames = split_frames((DATA / "node_py_encoder.bin").read_bytes())
    stream = bytearray()
    for f in frames:
        if rng.random() < 0.4:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))
        stream += f
    dec = NodeFrameDecoder()
    with SerialTransport(pty_pair.path) as tr:
        w = pty_pair.send(bytes(stream), chunks=[1, 7, 35, 100, 3])
        out = receive(tr, dec, len(frames))
        w.join()
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]
    assert dec.stats.resyncs > 0


def test_bit_flips_through_pty(pty_pair):
    rng = random.Random(22)
    frames = split_frames((DATA / "node_c_encoder.bin").read_bytes())
    stream = bytearray()
    intact = []
    for f in frames:
        b = bytearray(f)
        if rng.random() < 0.25:
            for _ in range(rng.randrange(1, 5)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        if bytes(b) == f:
            intact.append(f)
        stream += b
    dec = NodeFrameDecoder()
    with SerialTransport(pty_pair.path) as tr:
        w = pty_pair.send(bytes(stream), chunks=[64])
        out = drain(tr, dec)
        w.join()
        out += drain(tr, dec)
    assert [sample_key(s) for s in out] == [frame_key(f) for f in intact]
    assert len(intact) < len(frames) and dec.stats.crc_errors > 0


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.integers(min_value=1, max_value=300), min_size=1, max_size=20))
def test_any_write_chunking_through_pty(chunks):
    frames = split_frames((DATA / "node_py_encoder.bin").read_bytes())[:60]
    p = Pty()
    try:
        dec = NodeFrameDecoder()
        with SerialTransport(p.path) as tr:
            w = p.send(b"".join(frames), chunks=chunks)
            out = receive(tr, dec, len(frames))
            w.join()
    finally:
        p.close()
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]


def test_link_drops_and_comes_back(tmp_path):
    """Like /dev/rfcomm0 going away and coming back: the path is a symlink repointed to a new pty."""
    frames = split_frames((DATA / "node_c_encoder.bin").read_bytes())
    first, cut, second = frames[:100], frames[100], frames[101:]
    link = tmp_path / "rfcomm0"
    p1 = Pty()
    os.symlink(p1.path, link)
    dec = NodeFrameDecoder()
    tr = SerialTransport(str(link))
    try:
        tr.open()
        w = p1.send(b"".join(first) + cut[:17])  # the link dies in the middle of a frame
        out = receive(tr, dec, len(first))
        w.join()
        # wait until the partial frame has been read too, then pull the plug
        deadline = time.monotonic() + GUARD_S
        while dec.stats.bytes_in < 100 * IMU_FRAME_SIZE + 17 and time.monotonic() < deadline:
            data, t = tr.read(0.05)
            out += dec.feed(data, t)
        p1.close()
        with pytest.raises(LinkLostError):
            read_until_link_lost(tr)
        assert not tr.is_open
        dec.reset()
        p2 = Pty()
        try:
            os.remove(link)
            os.symlink(p2.path, link)
            tr.open()
            w = p2.send(b"".join(second))
            out += receive(tr, dec, len(second))
            w.join()
        finally:
            tr.close()
            p2.close()
    finally:
        tr.close()
        p1.close()
    assert [sample_key(s) for s in out] == [frame_key(f) for f in first + second]
    assert dec.stats.seq_gaps == 0  # the reset forgets the sequence across the reconnect
    assert dec.stats.crc_errors == 0


def test_loop_url_round_trip():
    frames = split_frames((DATA / "node_py_encoder.bin").read_bytes())[:50]
    dec = NodeFrameDecoder()
    with SerialTransport("loop://") as tr:
        assert tr.exclusive is None
        for f in frames:
            tr.write(f)
        out = receive(tr, dec, len(frames))
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]


def test_socket_url_then_peer_closes():
    data = (DATA / "node_c_encoder.bin").read_bytes()
    frames = split_frames(data)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    done = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            rng = random.Random(3)
            pos = 0
            while pos < len(data):
                n = rng.randrange(1, 200)
                conn.sendall(data[pos:pos + n])
                pos += n
            done.wait(GUARD_S)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    dec = NodeFrameDecoder()
    tr = SerialTransport(f"socket://127.0.0.1:{port}")
    try:
        tr.open()
        out = receive(tr, dec, len(frames))
        done.set()
        with pytest.raises(LinkLostError):
            read_until_link_lost(tr)
    finally:
        done.set()
        tr.close()
        server.close()
        th.join(5)
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]


def test_socket_url_keeps_bytes_sent_before_open_returns(monkeypatch):
    """A peer that streams the moment it accepts, then hangs up: every byte arrives, then LinkLostError.
    pyserial's socket open() flushes its input after connecting; the hook below holds open() at that
    point until the peer has sent and closed, so the bytes are always waiting when the flush would run."""
    import serial.urlhandler.protocol_socket as protocol_socket

    data = (DATA / "node_py_encoder.bin").read_bytes()
    frames = split_frames(data)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    sent = threading.Event()

    def serve() -> None:
        conn, _ = server.accept()
        with conn:
            conn.sendall(data)
        sent.set()

    reconfigure = protocol_socket.Serial._reconfigure_port

    def held_reconfigure(self, *args, **kwargs):
        assert sent.wait(GUARD_S), "the peer never sent"
        return reconfigure(self, *args, **kwargs)

    monkeypatch.setattr(protocol_socket.Serial, "_reconfigure_port", held_reconfigure)
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    dec = NodeFrameDecoder()
    tr = SerialTransport(f"socket://127.0.0.1:{port}")
    out: list = []
    try:
        tr.open()
        got = b""
        with pytest.raises(LinkLostError):
            deadline = time.monotonic() + GUARD_S
            while time.monotonic() < deadline:
                chunk, t = tr.read(0.05)
                got += chunk
                out += dec.feed(chunk, t)
        assert not tr.is_open
    finally:
        tr.close()
        server.close()
        th.join(5)
    assert got == data
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]


def test_fuzz_random_bytes_through_pty(pty_pair):
    data = random.Random(5).randbytes(200_000)
    dec = NodeFrameDecoder()
    with SerialTransport(pty_pair.path) as tr:
        w = pty_pair.send(data)
        out = []
        deadline = time.monotonic() + GUARD_S
        while dec.stats.bytes_in < len(data) and time.monotonic() < deadline:
            chunk, t = tr.read(0.05)
            out += dec.feed(chunk, t)
        w.join()
    assert out == [] and dec.stats.bytes_in == len(data)


def test_spy_url_hexdumps_the_traffic(pty_pair, tmp_path):
    frames = split_frames((DATA / "node_py_encoder.bin").read_bytes())[:10]
    log = tmp_path / "spy.txt"
    dec = NodeFrameDecoder()
    with SerialTransport(f"spy://{pty_pair.path}?file={log}") as tr:
        w = pty_pair.send(b"".join(frames))
        out = receive(tr, dec, len(frames))
        w.join()
    assert [sample_key(s) for s in out] == [frame_key(f) for f in frames]
    assert "A5 5A 11 16" in log.read_text()


@pytest.mark.parametrize("fmt, capture, options", [
    ("witmotion", "witmotion_wt901.bin", {}),
    ("i2cdevlib", "i2cdevlib_raw.bin", {}),
    ("csv", "node_text.bin", {"units": "raw", "accel_g": 8}),
])
def test_other_formats_through_pty(pty_pair, fmt, capture, options):
    """Each format's capture through the pty gives the same samples as decoding the file at once."""
    data = (DATA / capture).read_bytes()
    reference = create_decoder(fmt, **options).feed(data, 0.0)
    dec = create_decoder(fmt, **options)
    with SerialTransport(pty_pair.path) as tr:
        w = pty_pair.send(data, chunks=[13, 1, 200, 64])
        out = receive(tr, dec, len(reference))
        w.join()
    assert len(out) == len(reference) > 0
    for a, b in zip(out, reference):
        assert a.seq == b.seq
        assert (a.gyr == b.gyr).all() and (a.acc == b.acc).all()
        assert (a.mag is None) == (b.mag is None)
        if fmt != "witmotion" and fmt != "i2cdevlib":
            assert a.t_dev == b.t_dev  # device time from the data, not from arrival
