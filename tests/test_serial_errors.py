"""SerialTransport errors: each failure is the project's exception, naming the port and the fix."""

from __future__ import annotations

import errno
import os
import tty

import pytest
import serial

from drivers.errors import (LinkLostError, PortBusyError, PortNotFoundError, PortPermissionError,
                            TransportError)
from drivers.transports import serial_port
from drivers.transports.serial_port import SerialTransport


def test_missing_port_named():
    with pytest.raises(PortNotFoundError, match="/dev/ttyHMCS_missing"):
        SerialTransport("/dev/ttyHMCS_missing").open()


@pytest.mark.parametrize("url, n", [("/dev/rfcomm0", "0"), ("/dev/rfcomm1", "1"), ("/dev/rfcomm12", "12"),
                                    ("/dev/ttyUSB0", "0")])
def test_missing_port_suggests_its_own_rfcomm_number(url, n):
    err = serial_port.open_error(url, OSError(errno.ENOENT, "No such file or directory"))
    assert isinstance(err, PortNotFoundError)
    assert f"rfcomm bind {n} <MAC> 1 creates /dev/rfcomm{n})" in str(err)


def _raise_on_open(monkeypatch, exc):
    """Opening fails with ``exc``, for URLs (pyserial) and device paths (``TtyPort``) alike."""
    def fake(url, *args, **kwargs):
        raise exc
    monkeypatch.setattr(serial_port.serial, "serial_for_url", fake)
    monkeypatch.setattr(serial_port, "TtyPort", fake)


def test_permission_names_dialout(monkeypatch):
    _raise_on_open(monkeypatch, serial.SerialException(
        errno.EACCES, "could not open port /dev/rfcomm0: [Errno 13] Permission denied: '/dev/rfcomm0'"))
    with pytest.raises(PortPermissionError) as info:
        SerialTransport("/dev/rfcomm0").open()
    msg = str(info.value)
    assert "dialout" in msg and "sudo usermod -aG dialout $USER" in msg and "/dev/rfcomm0" in msg
    assert "log out" in msg


def test_ebusy_names_holders(monkeypatch):
    _raise_on_open(monkeypatch, serial.SerialException(errno.EBUSY, "could not open port /dev/ttyUSB0: busy"))
    with pytest.raises(PortBusyError) as info:
        SerialTransport("/dev/ttyUSB0").open()
    assert "ModemManager" in str(info.value) and "hmcs" in str(info.value) and "/dev/ttyUSB0" in str(info.value)


def test_wrapped_oserror_errno_is_found(monkeypatch):
    """pyserial's socket handler raises a SerialException without errno from inside an except block."""
    def fake(url, **kwargs):
        try:
            raise ConnectionRefusedError(errno.ECONNREFUSED, "Connection refused")
        except OSError as e:
            raise serial.SerialException(f"Could not open port {url}: {e}")
    monkeypatch.setattr(serial_port.serial, "serial_for_url", fake)
    with pytest.raises(TransportError, match="powered and in range"):
        SerialTransport("socket://10.0.0.1:5000").open()


def test_exclusive_lock_makes_second_open_busy():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    a = SerialTransport(path)
    try:
        a.open()
        with pytest.raises(PortBusyError, match="ModemManager"):
            SerialTransport(path).open()
    finally:
        a.close()
        os.close(master)
        os.close(slave)


def test_refused_socket_is_a_transport_error():
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(TransportError, match=f"127.0.0.1:{port}"):
        SerialTransport(f"socket://127.0.0.1:{port}").open()


def test_unknown_url_scheme_is_a_value_error():
    with pytest.raises(ValueError, match="nosuch://"):
        SerialTransport("nosuch://x").open()


@pytest.mark.parametrize("bad", [dict(url=""), dict(url="loop://", baudrate=0), dict(url="loop://", read_size=0)])
def test_bad_arguments(bad):
    with pytest.raises(ValueError):
        SerialTransport(**bad)


class _FailingSerial:
    """Stands in for an open pyserial port whose reads fail."""

    def __init__(self, exc):
        self.exc = exc
        self.timeout = 0
        self.closed = False

    @property
    def in_waiting(self):
        return 0

    def read(self, n=1):
        raise self.exc

    def write(self, data):
        raise self.exc

    def fileno(self):
        raise AttributeError("no fd")

    def close(self):
        self.closed = True


@pytest.mark.parametrize("exc", [
    serial.SerialException("device reports readiness to read but returned no data "
                           "(device disconnected or multiple access on port?)"),
    serial.SerialException("read failed: [Errno 5] Input/output error"),
    OSError(errno.EIO, "Input/output error"),
])
def test_read_failures_are_link_lost(monkeypatch, exc):
    fake = _FailingSerial(exc)
    monkeypatch.setattr(serial_port, "TtyPort", lambda url, *a, **kw: fake)
    tr = SerialTransport("/dev/rfcomm0")
    tr.open()
    with pytest.raises(LinkLostError, match="/dev/rfcomm0"):
        tr.read(0.01)
    # detached at once, closed only by close() (the reading thread never pays for a slow close)
    assert not tr.is_open and not fake.closed
    tr.close()
    assert fake.closed
    with pytest.raises(LinkLostError, match="not open"):
        tr.read(0.01)


def test_no_data_message_names_other_readers(monkeypatch):
    fake = _FailingSerial(serial.SerialException("device reports readiness to read but returned no data"))
    monkeypatch.setattr(serial_port, "TtyPort", lambda url, *a, **kw: fake)
    tr = SerialTransport("/dev/rfcomm1")
    tr.open()
    with pytest.raises(LinkLostError, match="ModemManager"):
        tr.read(0.01)


def test_write_failure_is_link_lost(monkeypatch):
    fake = _FailingSerial(serial.SerialException("write failed: [Errno 5] Input/output error"))
    monkeypatch.setattr(serial_port, "TtyPort", lambda url, *a, **kw: fake)
    tr = SerialTransport("/dev/rfcomm2")
    tr.open()
    with pytest.raises(LinkLostError):
        tr.write(b"\xff\xaa\x00\x00\x00")


def test_close_is_idempotent_and_exclusive_only_for_devices():
    tr = SerialTransport("loop://")
    tr.open()
    tr.open()  # already open: no-op
    tr.close()
    tr.close()
    assert SerialTransport("/dev/ttyUSB0").exclusive is True
    assert SerialTransport("socket://h:1").exclusive is None
