"""WitMotion 11-byte protocol: scaling, grouping, checksum, byte-by-byte resync, time packets."""

from __future__ import annotations

import math
import random
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.chips.mpu6050 import STANDARD_GRAVITY
from drivers.formats import create_decoder
from drivers.formats.witmotion import PACKET_SIZE, WitMotionDecoder, encode_packet, encode_time
from tests.conftest import REPO

DATA = REPO / "tests" / "data"


def period(k: int, with_time: bool = False, t0: datetime | None = None, mag: bool = True, quat: bool = True) -> bytes:
    """One output period as a module sends it, ascending types; values derived from k."""
    out = b""
    if with_time:
        out += encode_time((t0 or datetime(2026, 12, 13, 10, 0, 0, tzinfo=timezone.utc)) + timedelta(milliseconds=10 * k))
    out += encode_packet(0x51, (k * 10, -2048, 2048, 2512))
    out += encode_packet(0x52, (k, -1638, 16384, 2512))
    out += encode_packet(0x53, (0, 0, (k * 100) % 32768, 0x2C3))
    if mag:
        out += encode_packet(0x54, (300 + k, -200, 450, 2512))
    if quat:
        out += encode_packet(0x59, (32767, 0, 0, -k))
    return out


def test_packet_layout_and_checksum():
    p = encode_packet(0x51, (1, -1, 256, 0))
    assert len(p) == PACKET_SIZE and p[:2] == b"\x55\x51"
    assert p[2:10] == b"\x01\x00\xff\xff\x00\x01\x00\x00"
    assert p[10] == sum(p[:10]) & 0xFF
    with pytest.raises(ValueError):
        encode_packet(0x60, (0, 0, 0, 0))


def test_scaling():
    dec = WitMotionDecoder(node_id=4)
    out = dec.feed(period(7) + period(8), 1.0)
    s = out[0]
    assert s.node_id == 4 and s.seq == 0
    np.testing.assert_allclose(s.acc, np.array([70, -2048, 2048]) / 32768 * 16 * STANDARD_GRAVITY)
    np.testing.assert_allclose(s.gyr, np.radians(np.array([7, -1638, 16384]) / 32768 * 2000))
    np.testing.assert_allclose(s.mag, [30.7, -20.0, 45.0])
    assert s.temp == pytest.approx(25.12)
    np.testing.assert_allclose(s.extra["angles_deg"], (0, 0, 700 / 32768 * 180))
    np.testing.assert_allclose(s.extra["quat"], [32767 / 32768, 0, 0, -7 / 32768])
    dec2 = WitMotionDecoder(temp_format="mpu6050", accel_g=8, gyro_dps=1000, mag_ut_per_count=1.0)
    s2 = dec2.feed(period(7) + period(8), 1.0)[0]
    assert s2.temp == pytest.approx(2512 / 340 + 36.53)
    np.testing.assert_allclose(s2.acc[1], -2048 / 32768 * 8 * STANDARD_GRAVITY)
    np.testing.assert_allclose(s2.mag, [307, -200, 450])


def test_grouping_emits_on_last_packet_after_first_period():
    stream = b"".join(period(k) for k in range(5))
    dec = WitMotionDecoder()
    emitted_at = []
    for i in range(len(stream)):
        for s in dec.feed(stream[i:i + 1], float(i)):
            emitted_at.append((s.seq, i))
    per = 5 * PACKET_SIZE
    # first period: emitted when the next begins (its last type is not known yet); then on its last packet
    assert emitted_at[0] == (0, per + PACKET_SIZE - 1)
    assert [i for _, i in emitted_at[1:]] == [per * (k + 2) - 1 for k in range(4)]
    assert [s for s, _ in emitted_at] == [0, 1, 2, 3, 4]


def test_acc_gyro_only_module_and_missing_packets():
    stream = b"".join(period(k, mag=False, quat=False) for k in range(4))
    out = WitMotionDecoder().feed(stream, 0.0)
    assert len(out) == 4 and all(s.mag is None and "quat" not in s.extra for s in out)
    # a period that lost its 0x51 yields nothing and is counted
    broken = period(0) + period(1)[PACKET_SIZE:] + period(2) + period(3)
    dec = WitMotionDecoder()
    out = dec.feed(broken, 0.0)
    assert len(out) == 3 and dec.stats.bad_frames == 1


def test_time_packet_gives_module_clock():
    stream = b"".join(period(k, with_time=True) for k in range(6))
    out = WitMotionDecoder().feed(stream, 123.0)
    t = [s.t_dev for s in out]
    assert np.allclose(np.diff(t), 0.01)
    expected = (datetime(2026, 12, 13, 10, 0, 0, tzinfo=timezone.utc)
                - datetime(2000, 1, 1, tzinfo=timezone.utc)).total_seconds()
    assert t[0] == pytest.approx(expected)
    host = WitMotionDecoder(clock="host").feed(stream, 123.0)
    assert all(s.t_dev == 123.0 for s in host)


def test_checksum_failure_and_resync():
    rng = random.Random(4)
    periods = [period(k) for k in range(60)]
    stream = bytearray()
    for p in periods:
        if rng.random() < 0.5:
            stream += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30))).replace(b"\x55", b"\x54")
        stream += p
    dec = WitMotionDecoder()
    out = dec.feed(bytes(stream), 0.0)
    assert [round(s.gyr[0] / math.radians(2000 / 32768)) for s in out] == list(range(60))
    assert dec.stats.resyncs > 0 and dec.stats.bytes_discarded > 0
    # a flipped bit in the 0x52 packet of period 3: that period's sample is lost, the others kept
    bad = bytearray(b"".join(periods[:6]))
    bad[3 * 55 + 11 + 4] ^= 0x10
    dec = WitMotionDecoder()
    out = dec.feed(bytes(bad) + periods[6], 0.0)
    assert [round(s.gyr[0] / math.radians(2000 / 32768)) for s in out] == [0, 1, 2, 4, 5, 6]
    assert dec.stats.crc_errors == 1


@settings(max_examples=50, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=55 * 20), max_size=40))
def test_any_chunking(cuts):
    data = b"".join(period(k) for k in range(20))
    bounds = sorted(set([0, len(data), *cuts]))
    dec = create_decoder("witmotion")
    out = []
    for a, b in zip(bounds, bounds[1:]):
        out += dec.feed(data[a:b], 0.0)
    assert [s.seq for s in out] == list(range(20))


def test_capture_file():
    data = (DATA / "witmotion_wt901.bin").read_bytes()
    dec = WitMotionDecoder()
    out = dec.feed(data, 0.0)
    assert len(out) == 100 and dec.stats.crc_errors == 0
    assert all(s.mag is not None and "quat" in s.extra for s in out)
    # module at rest, level: about +1 g on z, quaternion norm 1
    assert all(abs(s.acc[2] - STANDARD_GRAVITY) < 0.2 for s in out)
    assert all(abs(np.linalg.norm(s.extra["quat"]) - 1) < 1e-3 for s in out)


def test_reset_and_fuzz():
    dec = WitMotionDecoder()
    dec.feed(period(0) + period(1)[:20], 0.0)
    dec.reset()
    assert dec.feed(period(2) + period(3), 0.0)[0].gyr is not None
    rng = np.random.default_rng(1)
    data = rng.integers(0, 256, size=300_000, dtype=np.uint8).tobytes()
    dec = WitMotionDecoder()
    for i in range(0, len(data), 997):
        dec.feed(data[i:i + 997], 0.0)  # never raises; the 8-bit sum lets rare false packets through
    assert dec.stats.bytes_in == len(data)
    assert dec.stats.frames <= 2


def test_remaps():
    s = WitMotionDecoder(remap="y,x,-z", mag_remap="-x,y,z").feed(period(7) + period(8), 0.0)[0]
    ref = WitMotionDecoder().feed(period(7) + period(8), 0.0)[0]
    np.testing.assert_allclose(s.acc, [ref.acc[1], ref.acc[0], -ref.acc[2]])
    np.testing.assert_allclose(s.gyr, [ref.gyr[1], ref.gyr[0], -ref.gyr[2]])
    np.testing.assert_allclose(s.mag, [ref.mag[1], -ref.mag[0], -ref.mag[2]])


def test_daemon_option_names():
    """The daemon passes the configured ranges as accel_g / gyro_dps / mag_gain and the magnetometer
    remap as mag_remap to every decoder that takes them."""
    import inspect

    from drivers.formats import FORMAT_NAMES, decoder_class
    for name in FORMAT_NAMES:
        params = inspect.signature(decoder_class(name)).parameters
        assert "mag_remap" in params and "node_id" in params
        if name != "hmcs":
            assert "accel_g" in params and "gyro_dps" in params


@pytest.mark.parametrize("bad", [dict(accel_g=0), dict(temp_format="x"), dict(clock="gps"),
                                 dict(mag_ut_per_count=-1)])
def test_bad_options(bad):
    with pytest.raises(ValueError):
        WitMotionDecoder(**bad)
