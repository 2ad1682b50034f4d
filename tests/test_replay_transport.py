"""Replay of recordings: recorded times preserved, pacing through an injectable clock, raw dumps."""

from __future__ import annotations

import pytest

from drivers.dump import DumpWriter
from drivers.errors import EndOfData, LinkLostError, PortNotFoundError
from drivers.fakes import FakeClock, FakeHMC5883L, FakeI2CBus, FakeMPU6050
from drivers.formats.node_frame import NodeFrameDecoder
from drivers.transports import open_transport
from drivers.transports.i2c import I2CTransport
from drivers.transports.replay import EndOfReplay, ReplayTransport, parse_url


def make_dump(path, recs):
    with DumpWriter(path, node="n0", url="test", wire_format="hmcs") as w:
        for t, d in recs:
            w.write(d, t)
    return path


def drain(tr, timeout=0.1):
    out = []
    while True:
        try:
            data, t = tr.read(timeout)
        except EndOfReplay:
            return out
        if data:
            out.append((t, data))


RECS = [(500.0 + 0.01 * i, bytes([i]) * (1 + i % 5)) for i in range(101)]


def test_speed_zero_returns_recorded_chunks_and_times_without_sleeping(tmp_path):
    p = make_dump(tmp_path / "a.hmcsdump", RECS)
    clock = FakeClock()
    tr = ReplayTransport(f"replay:{p}?speed=0", clock=clock, sleep=clock.sleep)
    tr.open()
    assert tr.metadata["node"] == "n0" and tr.metadata["wire_format"] == "hmcs"
    assert drain(tr) == RECS
    assert clock.sleeps == []
    assert tr.at_end and tr.chunks == len(RECS)


def test_end_of_replay_is_a_link_lost_and_eof_and_repeats(tmp_path):
    p = make_dump(tmp_path / "e.hmcsdump", RECS[:2])
    tr = ReplayTransport(f"replay:{p}?speed=0")
    tr.open()
    tr.read(), tr.read()
    for _ in range(2):
        with pytest.raises(EndOfReplay) as e:
            tr.read()
        assert isinstance(e.value, EndOfData) and not isinstance(e.value, LinkLostError)
        assert "2 chunks" in str(e.value)
    tr.close()
    tr.open()  # opening again starts over
    assert tr.read()[1] == RECS[0][0] and not tr.at_end


@pytest.mark.parametrize("speed", [1.0, 2.0, 0.5])
def test_pacing_sleeps_the_recorded_duration_over_speed(tmp_path, speed):
    p = make_dump(tmp_path / "s.hmcsdump", RECS)
    clock = FakeClock()
    tr = ReplayTransport(f"replay:{p}?speed={speed}", clock=clock, sleep=clock.sleep)
    tr.open()
    assert drain(tr, timeout=1.0) == RECS  # times are the recorded ones, not the replay's
    assert sum(clock.sleeps) == pytest.approx(1.0 / speed, abs=1e-9)
    assert len(clock.sleeps) == len(RECS) - 1  # one wait per chunk after the first


def test_pacing_respects_the_read_timeout(tmp_path):
    p = make_dump(tmp_path / "g.hmcsdump", [(10.0, b"a"), (10.5, b"b")])
    clock = FakeClock()
    tr = ReplayTransport(f"replay:{p}", clock=clock, sleep=clock.sleep)
    tr.open()
    assert tr.read(0.1) == (b"a", 10.0)
    data, t = tr.read(0.1)
    assert data == b"" and clock.sleeps == [0.1]
    assert t == pytest.approx(10.1)  # the replay's position in recorded time
    while not data:
        data, t = tr.read(0.1)
    assert (data, t) == (b"b", 10.5)
    assert sum(clock.sleeps) == pytest.approx(0.5)


def test_speed_keyword_overrides_the_url(tmp_path):
    p = make_dump(tmp_path / "k.hmcsdump", RECS[:3])
    clock = FakeClock()
    tr = ReplayTransport(f"replay:{p}?speed=1", speed=0, clock=clock, sleep=clock.sleep)
    tr.open()
    drain(tr)
    assert clock.sleeps == []


def test_raw_dump_gets_synthetic_times(tmp_path):
    p = tmp_path / "dump.bin"
    blob = bytes(range(200)) + bytes(150)
    p.write_bytes(blob)
    tr = ReplayTransport(f"replay:{p}?speed=0")
    tr.open()
    got = drain(tr)
    assert b"".join(d for _, d in got) == blob
    assert [len(d) for _, d in got] == [35] * 10
    assert [t for t, _ in got] == pytest.approx([0.01 * (i + 1) for i in range(10)])
    tr = ReplayTransport(f"replay:{p}?speed=0&raw_bps=1000&raw_chunk=100")
    tr.open()
    assert [t for t, _ in drain(tr)] == pytest.approx([0.1, 0.2, 0.3, 0.35])


def test_truncated_dump_replays_what_is_complete(tmp_path):
    p = make_dump(tmp_path / "t.hmcsdump", RECS[:5])
    p.write_bytes(p.read_bytes()[:-1])
    tr = ReplayTransport(f"replay:{p}?speed=0")
    tr.open()
    got = []
    with pytest.raises(EndOfReplay, match="cut short at byte offset"):
        while True:
            got.append(tr.read())
    assert got == [(d, t) for t, d in RECS[:4]]


def test_missing_file_and_bad_urls(tmp_path):
    with pytest.raises(PortNotFoundError, match="nope.hmcsdump"):
        ReplayTransport(f"replay:{tmp_path / 'nope.hmcsdump'}").open()
    for url in ("replay:", "replay:x?speed=-1", "replay:x?speed=fast", "replay:x?loop=1", "replay:x?raw_bps=0",
                "replay:x?raw_chunk=0", "file:x"):
        with pytest.raises(ValueError):
            parse_url(url)
    with pytest.raises(LinkLostError):
        ReplayTransport("replay:x").read()


def test_registry_opens_replay(tmp_path):
    p = make_dump(tmp_path / "r.hmcsdump", RECS[:1])
    tr = open_transport(f"replay:{p}?speed=0")
    assert isinstance(tr, ReplayTransport)
    with tr:
        assert tr.read() == (RECS[0][1], RECS[0][0])


def test_replay_of_a_recorded_i2c_run_decodes_identically(tmp_path):
    clock = FakeClock()
    mag = FakeHMC5883L(clock=clock)
    bus = FakeI2CBus([FakeMPU6050(clock=clock, aux=[mag],
                                  source=lambda t: ((0.1 * (t % 3), 0.2, 9.8), (0.3, -0.2 * (t % 2), 0.1), 22.0))])
    live = I2CTransport("i2c:1", bus_factory=lambda b: bus, clock=clock, sleep=clock.sleep)
    live.open()
    dec_live = NodeFrameDecoder()
    p = tmp_path / "i2c.hmcsdump"
    live_samples = []
    with DumpWriter(p, node="imu", url=live.url, wire_format="hmcs") as w:
        for _ in range(60):
            data, t = live.read(0.1)
            w.write(data, t)
            live_samples += dec_live.feed(data, t)
    live.close()
    dec_replay = NodeFrameDecoder()
    rep = ReplayTransport(f"replay:{p}?speed=0")
    rep.open()
    replay_samples = []
    for t, data in drain(rep):
        replay_samples += dec_replay.feed(data, t)
    assert len(live_samples) == len(replay_samples) >= 55
    for a, b in zip(live_samples, replay_samples):
        assert (a.seq, a.t_dev, a.temp, a.flags) == (b.seq, b.t_dev, b.temp, b.flags)
        # arrival times are stored to the nanosecond (bit-exact for time.monotonic() values; the
        # fake clock's sums of float sleeps are not whole nanoseconds)
        assert b.t_host == pytest.approx(a.t_host, abs=1e-9)
        assert (a.acc == b.acc).all() and (a.gyr == b.gyr).all()
        assert (a.mag is None and b.mag is None) or (a.mag == b.mag).all()


def test_an_unreadable_header_is_a_transport_error_naming_the_offset(tmp_path):
    from drivers.errors import TransportError

    p = tmp_path / "bad.dump"
    p.write_bytes(b"HMCSDUMP" + bytes([2, 0]) + (0xFFFFFFF0).to_bytes(4, "little"))
    with pytest.raises(TransportError, match="byte offset 10"):
        ReplayTransport(f"replay:{p}").open()
