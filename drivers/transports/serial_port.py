"""Serial transport through pyserial's ``serial_for_url``.

Accepts device paths (``/dev/rfcomm0``, ``/dev/ttyUSB0``, ``/dev/ttyACM0``) and pyserial URLs
(``socket://host:port``, ``rfc2217://host:port``, and for tests ``loop://`` and ``spy://...``).
Device paths are opened with ``os.open`` and ``termios`` (:class:`TtyPort`), not pyserial, so that
the bytes a node sent before a (re)open are kept (pyserial's ``open()`` flushes them); URLs go
through ``serial.serial_for_url``.
Opening errors are translated into the project's exception tree with the fix in the message;
any failure of an open link (pyserial's "device reports readiness to read but returned no data",
``read failed``, EIO, a closed socket) becomes :class:`drivers.errors.LinkLostError`, after which
:meth:`SerialTransport.open` may be called again.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import select
import termios
import time

import serial
from serial.urlhandler import protocol_socket

from drivers.errors import (LinkLostError, PortBusyError, PortNotFoundError, PortPermissionError,
                            TransportError)
from drivers.transports.base import Transport

log = logging.getLogger(__name__)

_NOT_FOUND = {errno.ENOENT, errno.ENODEV, errno.ENXIO}
_PERMISSION = {errno.EACCES, errno.EPERM}
_BUSY = {errno.EBUSY, errno.EAGAIN, errno.EWOULDBLOCK}
_UNREACHABLE = {errno.ECONNREFUSED, errno.EHOSTDOWN, errno.EHOSTUNREACH, errno.ETIMEDOUT,
                errno.ECONNRESET, errno.ENETUNREACH}


def _errno_of(err: BaseException) -> int | None:
    """The errno of ``err`` or of the exception it was raised from (pyserial wraps OSErrors)."""
    seen = 0
    while err is not None and seen < 4:
        code = getattr(err, "errno", None)
        if isinstance(code, int):
            return code
        err = err.__cause__ or err.__context__
        seen += 1
    return None


def open_error(url: str, err: BaseException) -> TransportError:
    """The project's error for a failed open of ``url`` (kept public so ``hmcs ports`` can reuse it)."""
    code = _errno_of(err)
    if code in _NOT_FOUND:
        m = re.search(r"rfcomm(\d+)$", url)
        n = m.group(1) if m else "0"
        return PortNotFoundError(
            f"serial port {url} not found ({err}). Is the node plugged in, or the Bluetooth link bound "
            f"(sudo rfcomm bind {n} <MAC> 1 creates /dev/rfcomm{n})? `hmcs ports` lists the ports.")
    if code in _PERMISSION:
        return PortPermissionError(
            f"no permission to open {url} ({err}). Serial ports belong to the 'dialout' group: run "
            f"`sudo usermod -aG dialout $USER`, then log out and in again (check with `groups`).")
    if code in _BUSY:
        return PortBusyError(
            f"serial port {url} is busy ({err}): another process holds it, e.g. ModemManager, another "
            f"hmcs, or a serial terminal. Find it with `fuser -v {url}` or `lsof {url}`.")
    if code in _UNREACHABLE:
        return TransportError(f"could not connect {url} ({err}): is the node powered and in range?")
    return TransportError(f"could not open {url}: {err}")


#: pyserial URL schemes this transport accepts (``serial.serial_for_url``'s handlers)
URL_SCHEMES = ("socket", "rfc2217", "loop", "spy", "hwgrep", "alt")
_NET_SCHEMES = ("socket", "rfc2217")


def parse_url(url: str) -> str:
    """Check a serial port path or pyserial URL without opening it; returns it unchanged.

    :raises ValueError: for control characters, an unknown ``scheme://``, a ``socket://`` or
        ``rfc2217://`` without ``host:port``, or something that is neither a path nor a URL.
    """
    if not isinstance(url, str) or not url or len(url) > 4096:
        raise ValueError(f"a serial port or URL of 1..4096 characters, got {url[:80]!r}")
    if any(ord(c) < 32 or ord(c) == 127 for c in url):
        raise ValueError(f"{url[:80]!r}: a serial port cannot hold control characters (NUL, newline)")
    m = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$", url)
    if m:
        scheme, rest = m.group(1).lower(), m.group(2)
        if scheme not in URL_SCHEMES:
            raise ValueError(f"{url!r}: unknown URL scheme {scheme!r} (known: "
                             f"{', '.join(s + '://' for s in URL_SCHEMES)})")
        if scheme in _NET_SCHEMES:
            hostport = rest.partition("?")[0].rstrip("/")
            host, sep, port = hostport.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"{url!r}: expected {scheme}://HOST:PORT with PORT in 1..65535")
        return url
    if url.startswith("/") or re.match(r"^COM\d+$", url):
        return url
    raise ValueError(f"{url!r}: expected a serial port (/dev/rfcomm0, /dev/ttyUSB0) or a pyserial URL "
                     f"(socket://HOST:PORT)")


def _open_socket_keeping_input(url: str, kwargs: dict) -> serial.SerialBase:
    """Open a ``socket://`` URL without discarding what the peer has already sent.

    pyserial's socket ``open()`` ends with ``reset_input_buffer()``, which throws away every byte the
    peer sent between accepting the connection and that call: a node or bridge that streams at once
    loses its first frames. A fresh TCP connection holds no stale bytes, so the flush is skipped.
    """
    ser = serial.serial_for_url(url, do_not_open=True, **kwargs)
    if isinstance(ser, protocol_socket.Serial):
        ser.reset_input_buffer = lambda: None  # shadows the method for this one open() only
        try:
            ser.open()
        finally:
            del ser.reset_input_buffer
    else:
        ser.open()
    return ser


class TtyPort:
    """A serial device path opened with ``os.open`` and set to raw mode with ``termios``, keeping the
    bytes already waiting in the port.

    pyserial's ``open()`` ends with a flush of the input queue, which throws away whatever the node
    sent before the (re)open: after a link loss that is every frame the kernel still held. This
    class is what :class:`SerialTransport` needs of a device (``fileno``, ``write``, ``close``)
    and nothing more; reading is ``os.read`` on the descriptor.

    :param path: the device (``/dev/rfcomm0``, ``/dev/ttyUSB0``, a pty).
    :param baudrate: UART rate, baud (a standard rate: ``termios.B<rate>`` must exist).
    :param exclusive: take ``flock(LOCK_EX)`` on the port, so a second reader is refused.
    :raises OSError: from ``os.open`` / ``flock`` (``open_error`` turns it into the project's error).
    :raises ValueError: for a baud rate the terminal interface has no constant for.
    """

    def __init__(self, path: str, baudrate: int = 115200, exclusive: bool = True) -> None:
        speed = getattr(termios, f"B{baudrate}", None)
        if speed is None:
            raise ValueError(f"baudrate {baudrate} is not a standard rate of this system's serial ports")
        fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            if exclusive:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError as err:
                    raise OSError(err.errno, f"could not lock {path}: {err.strerror}", path) from None
            try:
                attrs = termios.tcgetattr(fd)
            except termios.error as err:
                raise OSError(errno.ENOTTY, f"{path} is not a serial port ({err})", path) from None
            iflag, oflag, cflag, lflag, _, _, cc = attrs
            iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
                       | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY)
            oflag &= ~termios.OPOST
            lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
            cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | getattr(termios, "CRTSCTS", 0))
            cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
            cc[termios.VMIN], cc[termios.VTIME] = 0, 0
            # TCSANOW: TCSAFLUSH would discard the waiting input this class exists to keep
            termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])
        except BaseException:
            os.close(fd)
            raise
        self.path = path
        self._fd: int | None = fd

    def fileno(self) -> int:
        if self._fd is None:
            raise ValueError(f"{self.path} is closed")
        return self._fd

    def write(self, data: bytes) -> None:
        view = memoryview(bytes(data))
        while view:
            fd = self.fileno()
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                select.select((), (fd,), (), 1.0)
                continue
            view = view[n:]

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


class SerialTransport(Transport):
    """A serial port or pyserial URL.

    :param url: device path or pyserial URL.
    :param baudrate: UART rate, baud (ignored by ``/dev/rfcommN`` and sockets, which have none).
    :param exclusive: take an exclusive lock (``flock``) on the port; default ``True`` for device
        paths and ``None`` (not supported) for URLs.
    :param read_size: most bytes returned by one :meth:`read`.
    :param serial_options: further keyword arguments for ``serial.serial_for_url``.
    """

    def __init__(self, url: str, baudrate: int = 115200, exclusive: bool | None = None,
                 read_size: int = 65536, **serial_options) -> None:
        parse_url(url)
        if not isinstance(baudrate, int) or baudrate <= 0:
            raise ValueError(f"baudrate must be a positive integer, got {baudrate!r}")
        if read_size < 1:
            raise ValueError(f"read_size must be >= 1, got {read_size!r}")
        self.url = url
        self.baudrate = baudrate
        self.is_device = "://" not in url
        self.exclusive = (True if self.is_device else None) if exclusive is None else exclusive
        self.read_size = read_size
        self._options = serial_options
        self._ser: serial.SerialBase | TtyPort | None = None
        self._fd: int | None = None
        self._dead: list = []  # ports detached after a failure, closed by close()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        if self._ser is not None:
            return
        kwargs = dict(baudrate=self.baudrate, timeout=0, **self._options)
        if self.exclusive is not None:
            kwargs["exclusive"] = self.exclusive
        try:
            if self.is_device and os.name == "posix":
                ser = TtyPort(self.url, self.baudrate, exclusive=bool(self.exclusive))
            elif self.url.lower().startswith("socket://"):
                ser = _open_socket_keeping_input(self.url, kwargs)
            else:
                ser = serial.serial_for_url(self.url, **kwargs)
        except ValueError as err:
            raise ValueError(f"serial url {self.url!r}: {err}") from err
        except (serial.SerialException, OSError) as err:
            raise open_error(self.url, err) from err
        fd = None
        try:
            fd = ser.fileno()  # device paths and socket://: wait with select, read without blocking
        except Exception:  # loop://, rfc2217:// have no descriptor
            fd = None
        if not isinstance(fd, int) or fd < 0:
            fd = None
        self._ser, self._fd = ser, fd
        log.info("opened %s", self.url)

    def fileno(self) -> int | None:
        """The open port's file descriptor, for waiting on several links at once (``select``); ``None``
        when closed or when the URL has none (``loop://``, ``rfc2217://``)."""
        return self._fd

    def raw_read(self) -> tuple[int, int] | None:
        """``(fd, read_size)`` when a ready port is read by one ``os.read(fd, read_size)`` of its
        non-blocking descriptor, stamped with ``time.monotonic()`` after it (what :meth:`read` does with
        ``timeout`` 0 on a device path), so that the shared I/O thread's compiled pass may read it
        itself; ``None`` when :meth:`read` must be called (a URL, or closed). An end or an error of that
        read is left to :meth:`read`, which reports it."""
        fd = self._fd
        if fd is None or self._ser is None or not self.is_device or os.name != "posix":
            return None
        return fd, self.read_size

    def read(self, timeout: float = 0.1) -> tuple[bytes, float]:
        ser = self._ser
        if ser is None:
            raise LinkLostError(f"{self.url} is not open")
        try:
            fd = self._fd
            if fd is not None:
                # timeout 0 from a caller that waited on the descriptor itself (the shared I/O thread):
                # a device is read without another select (its descriptor does not block)
                if not (timeout <= 0.0 and self.is_device):
                    ready, _, _ = select.select((fd,), (), (), max(0.0, timeout))
                    if not ready:
                        return b"", time.monotonic()
                if not self.is_device:  # socket://, spy://...: the URL handler's read does its part
                    return bytes(ser.read(self.read_size)), time.monotonic()
                # a device: read the descriptor directly; pyserial's read() would select twice more per
                # chunk, and every system call counts at 17 links x 100 Hz
                try:
                    data = os.read(fd, self.read_size)
                except BlockingIOError:  # readiness without data (another reader took it)
                    return b"", time.monotonic()
                if not data:  # readable with nothing to read: the other end is gone (as pyserial reports)
                    raise serial.SerialException("device reports readiness to read but returned no data "
                                                 "(device disconnected or multiple access on port?)")
                return data, time.monotonic()
            else:
                if ser.timeout != timeout:
                    ser.timeout = timeout
                data = ser.read(ser.in_waiting or 1)
                more = ser.in_waiting
                if data and more:
                    data += ser.read(min(more, self.read_size))
        except (serial.SerialException, OSError, ValueError, TypeError) as err:
            # ValueError/TypeError: pyserial racing a close of its own descriptor. The port is only
            # detached here: closing it (pyserial's socket close sleeps 0.3 s) is left to close(), which
            # the link's own thread calls, never the shared I/O thread that called read().
            self._detach()
            hint = ""
            if "returned no data" in str(err):
                hint = " (the device disconnected, or another process such as ModemManager or a second hmcs reads it)"
            raise LinkLostError(f"link to {self.url} lost: {err}{hint}") from err
        return bytes(data), time.monotonic()

    def write(self, data: bytes) -> None:
        ser = self._ser
        if ser is None:
            raise LinkLostError(f"{self.url} is not open")
        try:
            ser.write(data)
        except (serial.SerialException, OSError) as err:
            self._detach()
            raise LinkLostError(f"link to {self.url} lost while writing: {err}") from err

    def _detach(self) -> None:
        """The link broke: stop using the port; :meth:`close` closes it."""
        if self._ser is not None:
            self._dead.append(self._ser)
        self._ser, self._fd = None, None

    def close(self) -> None:
        was_open = self._ser is not None
        self._detach()
        dead, self._dead = self._dead, []
        for ser in dead:
            try:
                ser.close()
            except Exception as err:  # closing a dead port may fail again; the link is gone either way
                log.debug("closing %s after a failure: %s", self.url, err)
        if was_open:
            log.info("closed %s", self.url)

    def __repr__(self) -> str:
        return f"SerialTransport({self.url!r}, baudrate={self.baudrate})"
