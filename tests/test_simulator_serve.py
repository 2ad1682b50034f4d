"""Live simulated nodes: decodable frames over ptys and TCP, drop and reconnect, injected garbage."""

from __future__ import annotations

import os
import select
import socket
import time

import numpy as np
import pytest

from drivers.formats.node_frame import NodeFrameDecoder
from hmcs_daemon.simulator.serve import NodeSpec, SimulatedNodeServer


def _read_fd(fd: int, dec: NodeFrameDecoder, want: int, timeout: float = 5.0) -> list:
    out: list = []
    end = time.monotonic() + timeout
    while len(out) < want and time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            out += dec.feed(os.read(fd, 4096), time.monotonic())
    return out


def test_pty_server_delivers_every_frame_of_both_arm_nodes_in_order():
    specs = [NodeSpec("upper_arm", 1, "arm_swing"), NodeSpec("forearm", 7, "arm_swing")]
    with SimulatedNodeServer(specs, realtime=False, loop=False, duration=15.0) as srv:
        urls = srv.urls
        assert set(urls) == {"upper_arm", "forearm"} and all(os.path.islink(u) for u in urls.values())
        fds = {name: os.open(url, os.O_RDONLY | os.O_NOCTTY) for name, url in urls.items()}
        decs = {name: NodeFrameDecoder() for name in urls}
        got: dict[str, list] = {name: [] for name in urls}
        try:
            end = time.monotonic() + 10.0
            while min(len(v) for v in got.values()) < 1500 and time.monotonic() < end:
                ready, _, _ = select.select(list(fds.values()), [], [], 0.1)
                for name, fd in fds.items():
                    if fd in ready:
                        got[name] += decs[name].feed(os.read(fd, 4096), time.monotonic())
        finally:
            for fd in fds.values():
                os.close(fd)
        assert srv.wait_done(2.0)
        for name, node_id in (("upper_arm", 1), ("forearm", 7)):
            samples, dec, tr = got[name], decs[name], srv.truth(name)
            assert len(samples) == len(tr) == 1500
            assert dec.stats.crc_errors == 0 and dec.stats.seq_gaps == 0
            assert {s.node_id for s in samples} == {node_id}
            assert np.array_equal(np.array([s.gyr for s in samples]), tr.gyr)
        assert "elbow_angle" in srv.result("forearm").extra
    assert not os.path.exists(urls["forearm"])  # cleaned up on stop


def test_realtime_looping_server_paces_frames_and_runs_on_past_the_end():
    with SimulatedNodeServer([NodeSpec("node", 3, "static")], duration=15.0, speed=10.0) as srv:
        fd = os.open(srv.urls["node"], os.O_RDONLY | os.O_NOCTTY)
        try:
            dec = NodeFrameDecoder()
            samples = _read_fd(fd, dec, 1600, timeout=10.0)
        finally:
            os.close(fd)
        dropped = srv.stats()["node"]["dropped_frames"]
    assert len(samples) >= 1600
    seqs = np.array([s.seq for s in samples])
    assert np.all(np.diff(seqs) >= 1) and seqs[-1] > 1500  # seq runs on through the loop
    # frames are consecutive unless the server had to drop some for a lagging reader
    assert np.count_nonzero(np.diff(seqs) != 1) <= (1 if dropped else 0) + dec.stats.seq_gaps
    t = np.array([s.t_dev for s in samples])
    steps = np.diff(t) / 0.01
    assert np.allclose(steps, np.round(steps)) and np.all(np.round(steps) >= 1)


def test_drop_closes_the_link_and_it_comes_back_at_the_same_path():
    with SimulatedNodeServer([NodeSpec("node", 1, "static")], duration=15.0, speed=5.0) as srv:
        path = srv.urls["node"]
        fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
        dec = NodeFrameDecoder()
        assert len(_read_fd(fd, dec, 20)) >= 20
        srv.drop("node", 0.3)
        lost = False
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            select.select([fd], [], [], 0.1)
            try:
                if os.read(fd, 4096) == b"":
                    lost = True
                    break
            except OSError:
                lost = True
                break
        os.close(fd)
        assert lost
        time.sleep(0.5)
        fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
        try:
            assert len(_read_fd(fd, NodeFrameDecoder(), 20)) >= 20
        finally:
            os.close(fd)


def test_tcp_server_and_garbage_injection():
    with SimulatedNodeServer([NodeSpec("node", 1, "static")], duration=15.0, speed=10.0, transport="tcp") as srv:
        url = srv.urls["node"]
        assert url.startswith("socket://127.0.0.1:")
        port = int(url.rsplit(":", 1)[1])
        with socket.create_connection(("127.0.0.1", port), timeout=2.0) as sock:
            dec = NodeFrameDecoder()
            got: list = []
            end = time.monotonic() + 5.0
            injected = False
            while time.monotonic() < end and len(got) < 200:
                data = sock.recv(4096)
                got += dec.feed(data, time.monotonic())
                if len(got) > 50 and not injected:
                    srv.inject_garbage("node", 300)
                    injected = True
    assert len(got) >= 200
    assert dec.stats.bytes_discarded > 0  # the garbage was seen and skipped
    assert np.all(np.diff([s.seq for s in got]) == 1)  # and no frame was lost around it


def test_bad_arguments():
    with pytest.raises(ValueError):
        SimulatedNodeServer([])
    with pytest.raises(ValueError):
        SimulatedNodeServer([NodeSpec("a", 1, "static", role="forearm")], duration=15.0)
    with pytest.raises(ValueError):
        NodeSpec.from_url("sim://x?scenario=nope")
    spec = NodeSpec.from_url("sim://forearm?scenario=arm_swing", node_id=2)
    assert (spec.name, spec.role, spec.scenario, spec.node_id) == ("forearm", "forearm", "arm_swing", 2)
