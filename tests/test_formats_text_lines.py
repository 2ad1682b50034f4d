"""Text line formats: i2cdevlib a/g lines and CSV with a header."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.chips import hmc5883l, mpu6050
from drivers.formats import FORMAT_NAMES, create_decoder
from drivers.formats.text_lines import CsvDecoder, I2cdevlibDecoder
from tests.conftest import REPO

DATA = REPO / "tests" / "data"

I2CDEVLIB = (b"Initializing I2C devices...\r\nTesting device connections...\r\nMPU6050 connection successful\r\n"
             b"a/g:\t-1234\t567\t16384\t131\t-262\t0\r\n"
             b"mag:\t100\t-200\t300\theading:\t45.00\r\n"
             b"a/g:\t1\t2\t3\t4\t5\t6\r\n"
             b"a/g:\t1\t2\t3\t4\t5\r\n"         # a field short: rejected
             b"a/g:\t1\t2\t3\t4\t5\tx\n"        # not a number: rejected
             b"mag:\t1\t-4096\t3\n"            # overflow: no magnetometer
             b"a/g:\t0\t0\t0\t0\t0\t0\n")


def test_i2cdevlib_lines():
    dec = create_decoder("i2cdevlib")
    out = dec.feed(I2CDEVLIB, 5.0)
    assert len(out) == 3
    s0, s1, s2 = out
    np.testing.assert_allclose(s0.acc, mpu6050.accel_counts_to_m_s2([-1234, 567, 16384], 0))
    np.testing.assert_allclose(s0.gyr, np.radians([1.0, -2.0, 0.0]))
    # the two rejected a/g lines were samples: their numbers are skipped, so the loss is seen downstream
    assert s0.mag is None and s0.t_dev == 5.0 and [s.seq for s in out] == [0, 1, 4]
    np.testing.assert_allclose(s1.mag, hmc5883l.counts_to_ut([100, -200, 300], 1))
    assert s2.mag is None
    assert dec.stats.bad_frames == 2 and dec.stats.other == 3 and dec.stats.mag_overflows == 1


def test_i2cdevlib_ranges_and_remap():
    dec = I2cdevlibDecoder(accel_g=16, gyro_dps=2000, mag_remap="y,x,-z")
    out = dec.feed(b"mag: 1090 0 0\na/g: 2048 0 0 0 0 164\n", 0.0)
    np.testing.assert_allclose(out[0].acc, [mpu6050.STANDARD_GRAVITY, 0, 0])
    np.testing.assert_allclose(out[0].gyr, [0, 0, math.radians(10)])
    np.testing.assert_allclose(out[0].mag, [0, 100.0, 0], atol=1e-12)
    with pytest.raises(ValueError):
        I2cdevlibDecoder(accel_g=3)


@settings(max_examples=50, deadline=None)
@given(cuts=st.lists(st.integers(min_value=0, max_value=len(I2CDEVLIB)), max_size=30))
def test_i2cdevlib_any_chunking(cuts):
    bounds = sorted(set([0, len(I2CDEVLIB), *cuts]))
    dec = I2cdevlibDecoder()
    out = []
    for a, b in zip(bounds, bounds[1:]):
        out += dec.feed(I2CDEVLIB[a:b], 0.0)
    assert len(out) == 3 and dec.stats.bad_frames == 2


CSV = (b"# recorded by a node\n"
       b"t,gx,gy,gz,ax,ay,az,mx,my,mz,temp\r\n"
       b"0.000,0.1,0.2,0.3,0,0,9.81,20,0,-40,25.5\r\n"
       b"0.010,0.1,0.2,0.3,0,0,9.81,,,,25.5\r\n"
       b"0.020,0.1,0.2\r\n"
       b"0.030,0.1,0.2,0.3,0,0,9.81,20,0,-40,25.6\n")


def test_csv_si():
    dec = create_decoder("csv", node_id=3)
    out = dec.feed(CSV, 9.0)
    assert [s.t_dev for s in out] == [0.0, 0.01, 0.03]
    np.testing.assert_allclose(out[0].gyr, [0.1, 0.2, 0.3])
    np.testing.assert_allclose(out[0].mag, [20, 0, -40])
    assert out[1].mag is None and out[0].temp == 25.5 and out[0].node_id == 3
    assert dec.stats.bad_frames == 1 and dec.stats.other == 1


def test_csv_units_and_columns():
    text = b"time;node;seq;ax;ay;az;gx;gy;gz\n1500;2;77;0;0;1;90;0;-90\n"
    out = CsvDecoder(units="deg", time_unit="ms").feed(text, 0.0)
    s = out[0]
    assert s.t_dev == 1.5 and s.node_id == 2 and s.seq == 77 and s.mag is None
    np.testing.assert_allclose(s.acc, [0, 0, mpu6050.STANDARD_GRAVITY])
    np.testing.assert_allclose(s.gyr, [math.pi / 2, 0, -math.pi / 2])
    raw = CsvDecoder(units="raw", accel_g=2, gyro_dps=250, mag_gain=1).feed(
        b"gx gy gz ax ay az mx my mz\n131 0 0 16384 0 0 1090 0 0\n", 4.0)[0]
    assert raw.t_dev == 4.0
    np.testing.assert_allclose(raw.gyr, [math.radians(1), 0, 0])
    np.testing.assert_allclose(raw.acc, [mpu6050.STANDARD_GRAVITY, 0, 0])
    np.testing.assert_allclose(raw.mag, [100.0, 0, 0])
    mixed = CsvDecoder(gyr_unit="deg/s", mag_unit="gauss").feed(b"gx,gy,gz,ax,ay,az,mx,my,mz\n180,0,0,0,0,9.8,0.5,0,0\n", 0)
    np.testing.assert_allclose(mixed[0].gyr, [math.pi, 0, 0])
    np.testing.assert_allclose(mixed[0].mag, [50.0, 0, 0])


def test_csv_header_required_and_replaced():
    dec = CsvDecoder()
    assert dec.feed(b"1,2,3,4,5,6\n", 0.0) == []           # data before any header
    assert dec.feed(b"t,ax,ay,az\n", 0.0) == []             # no gyro columns: not a header
    out = dec.feed(b"ax,ay,az,gx,gy,gz\n1,2,3,4,5,6\ngx,gy,gz,ax,ay,az\n1,2,3,4,5,6\n", 0.0)
    np.testing.assert_allclose(out[0].gyr, [4, 5, 6])
    np.testing.assert_allclose(out[1].gyr, [1, 2, 3])
    assert dec.stats.other == 2
    with pytest.raises(ValueError):
        CsvDecoder(units="imperial")
    with pytest.raises(ValueError):
        CsvDecoder(time_unit="min")


def test_long_lines_and_garbage_are_bounded():
    dec = CsvDecoder(max_line=64)
    dec.feed(b"gx,gy,gz,ax,ay,az\n", 0.0)
    out = dec.feed(b"9" * 500, 0.0) + dec.feed(b"9" * 500 + b"\n1,2,3,4,5,6\n", 0.0)
    assert len(out) == 1 and dec.stats.overflow >= 1
    assert len(dec._buf) == 0
    dec.feed(b"\xff\xfe\x00garbage\n", 0.0)
    assert dec.stats.bad_frames == 1


def test_capture_files():
    out = I2cdevlibDecoder().feed((DATA / "i2cdevlib_raw.bin").read_bytes(), 0.0)
    assert len(out) == 50 and all(abs(s.acc[2] - 9.8) < 0.3 for s in out)
    csv = CsvDecoder(units="raw", accel_g=8, gyro_dps=2000, mag_gain=1)  # the t_us column carries its unit
    out = csv.feed((DATA / "node_text.bin").read_bytes(), 0.0)
    assert len(out) == 50 and np.allclose(np.diff([s.t_dev for s in out]), 0.01)
    assert sum(s.mag is not None for s in out) > 30


def test_registry():
    assert set(FORMAT_NAMES) == {"hmcs", "witmotion", "i2cdevlib", "csv"}
    for name in FORMAT_NAMES:
        assert create_decoder(name).name == name
    with pytest.raises(ValueError, match="known"):
        create_decoder("nmea")


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=1500))
def test_fuzz_text_decoders_never_raise(data):
    for name in ("i2cdevlib", "csv"):
        dec = create_decoder(name)
        dec.feed(data, 0.0)
        assert dec.stats.bytes_in == len(data)


def test_a_utf8_byte_order_mark_before_the_header_is_ignored():
    dec = CsvDecoder()
    out = dec.feed(b"\xef\xbb\xbft,gx,gy,gz,ax,ay,az\r\n0.0,0,0,0,0,0,9.81\r\n0.01,0,0,0,0,0,9.81\r\n", 1.0)
    assert [s.t_dev for s in out] == [0.0, 0.01] and dec.stats.bad_frames == 0


def test_extra_fields_are_decoded_and_counted_and_the_last_line_needs_no_newline(caplog):
    dec = I2cdevlibDecoder()
    out = dec.feed(b"a/g:\t1\t2\t3\t4\t5\t6\t99\na/g:\t1\t2\t3\t4\t5\t6\t100", 0.0)
    assert len(out) == 1 and dec.stats.extra_fields == 1
    out += dec.flush(0.0)
    assert len(out) == 2 and dec.stats.extra_fields == 2 and dec.stats.bad_frames == 0
    assert dec.flush(0.0) == []  # nothing left
