"""A fake I2C bus with the subset of the ``smbus2.SMBus`` interface the I2C transport uses.

Addresses nobody answers raise ``OSError(EREMOTEIO)``, which is what smbus2 raises on Linux when a
transfer gets no ACK. Devices behind an MPU6050's auxiliary bus appear only while the MPU6050 has
its I2C bypass enabled.
"""

from __future__ import annotations

import ctypes
import errno
import os
import time
from collections.abc import Callable, Iterable
from typing import Any

try:  # smbus2 is a runtime dependency; the fake only needs its flag value
    from smbus2 import I2C_M_RD
except ImportError:  # pragma: no cover
    I2C_M_RD = 0x0001

SMBUS_BLOCK_MAX = 32  # the SMBus layer's limit on one block transfer (kernel smbus-protocol.rst)


class FakeClock:
    """A manual clock: ``monotonic()`` reads it, ``sleep(dt)`` advances it and records ``dt``."""

    def __init__(self, start: float = 1000.0) -> None:
        self.now = float(start)
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.now

    __call__ = monotonic

    def sleep(self, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"sleep length must be non-negative, got {dt!r}")
        self.sleeps.append(dt)
        self.now += dt

    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds pass without a recorded sleep."""
        self.now += dt


def as_source(source: Callable[[float], Any] | Iterable | None, default: Any) -> Callable[[float], Any]:
    """A function of time from a data source.

    ``source`` is a callable ``source(t) -> sample`` (t in seconds on the fake's clock), an iterable
    of samples (one per measurement; the last is held when it ends) or ``None`` (``default`` forever).
    """
    if source is None:
        return lambda t: default
    if callable(source):
        return source
    it = iter(source)
    last = [default]

    def next_sample(t: float) -> Any:
        try:
            last[0] = next(it)
        except StopIteration:
            pass
        return last[0]

    return next_sample


class FakeI2CDevice:
    """A device with 256 byte registers, an auto-incrementing pointer and a log of writes.

    Subclasses override :meth:`read_register`, :meth:`write_register`, :meth:`next_register` and
    :meth:`update` (called before every transfer to advance time-dependent state).

    :ivar writes: every register write received, ``[(reg, value), ...]`` in order.
    :ivar present: set to False to make the device stop answering (unplugged).
    """

    def __init__(self, address: int, clock: Callable[[], float] = time.monotonic) -> None:
        if not 0x03 <= address <= 0x77:
            raise ValueError(f"7-bit I2C address must be 0x03..0x77, got {address!r}")
        self.address = address
        self.clock = clock
        self.regs = bytearray(256)
        self.writes: list[tuple[int, int]] = []
        self.present = True
        self.pointer = 0

    def aux_devices(self) -> list["FakeI2CDevice"]:
        """Devices this one currently makes visible on the host bus (an MPU6050 in bypass)."""
        return []

    def update(self) -> None:
        """Advance time-dependent state to ``clock()``."""

    def read_register(self, reg: int) -> int:
        return self.regs[reg]

    def write_register(self, reg: int, value: int) -> None:
        self.regs[reg] = value

    def next_register(self, reg: int) -> int:
        return (reg + 1) & 0xFF

    def after_read(self, first: int, regs_read: list[int]) -> None:
        """Hook after a read transfer covering ``regs_read`` (in order)."""

    def read(self, reg: int, length: int) -> bytes:
        """One read transfer of ``length`` bytes starting at ``reg``."""
        self.update()
        out = bytearray()
        visited = []
        r = reg & 0xFF
        for _ in range(length):
            out.append(self.read_register(r) & 0xFF)
            visited.append(r)
            r = self.next_register(r)
        self.pointer = r
        self.after_read(reg, visited)
        return bytes(out)

    def write(self, reg: int, data: bytes) -> None:
        """One write transfer: ``data`` into ``reg`` and the registers after it."""
        self.update()
        r = reg & 0xFF
        for value in data:
            self.writes.append((r, value & 0xFF))
            self.write_register(r, value & 0xFF)
            r = self.next_register(r)
        self.pointer = r

    def writes_to(self, reg: int) -> list[int]:
        """Values written to ``reg``, in order."""
        return [v for r, v in self.writes if r == reg]


def _no_ack(addr: int) -> OSError:
    return OSError(errno.EREMOTEIO, f"{os.strerror(errno.EREMOTEIO)} (no ACK from 0x{addr:02X})")


class FakeI2CBus:
    """Stands in for ``smbus2.SMBus``: hosts :class:`FakeI2CDevice` objects by address.

    :ivar transfers: count of bus transfers, for tests that check the driver does not busy-poll.
    """

    def __init__(self, devices: Iterable[FakeI2CDevice] = ()) -> None:
        self.devices: list[FakeI2CDevice] = list(devices)
        self.closed = False
        self.transfers = 0

    def add(self, device: FakeI2CDevice) -> FakeI2CDevice:
        self.devices.append(device)
        return device

    def visible(self) -> list[int]:
        """Addresses that currently answer (like ``i2cdetect``)."""
        out = []
        for d in self.devices:
            if d.present:
                out.append(d.address)
                out.extend(a.address for a in d.aux_devices() if a.present)
        return sorted(out)

    def _device(self, addr: int) -> FakeI2CDevice:
        if self.closed:
            raise OSError(errno.EBADF, "bus is closed")
        self.transfers += 1
        for d in self.devices:
            if d.address == addr and d.present:
                return d
        for d in self.devices:
            if d.present:
                for a in d.aux_devices():
                    if a.address == addr and a.present:
                        return a
        raise _no_ack(addr)

    # --- the smbus2.SMBus subset -----------------------------------------------------------------
    def read_byte(self, i2c_addr: int, force: bool | None = None) -> int:
        dev = self._device(i2c_addr)
        return dev.read(dev.pointer, 1)[0]

    def write_byte(self, i2c_addr: int, value: int, force: bool | None = None) -> None:
        self._device(i2c_addr).pointer = value & 0xFF

    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._device(i2c_addr).read(register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force: bool | None = None) -> None:
        self._device(i2c_addr).write(register, bytes([value & 0xFF]))

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force: bool | None = None) -> list[int]:
        if length > SMBUS_BLOCK_MAX:
            raise ValueError(f"Desired block length over {SMBUS_BLOCK_MAX} bytes")
        return list(self._device(i2c_addr).read(register, length))

    def write_i2c_block_data(self, i2c_addr: int, register: int, data, force: bool | None = None) -> None:
        if len(data) > SMBUS_BLOCK_MAX:
            raise ValueError(f"Data length cannot exceed {SMBUS_BLOCK_MAX} bytes")
        self._device(i2c_addr).write(register, bytes(data))

    def i2c_rdwr(self, *i2c_msgs) -> None:
        """Combined transfers with ``smbus2.i2c_msg``: a write sets the pointer (and writes any
        further bytes); a read fills the message buffer from the pointer."""
        for msg in i2c_msgs:
            dev = self._device(msg.addr)
            if msg.flags & I2C_M_RD:
                data = dev.read(dev.pointer, msg.len)
                ctypes.memmove(msg.buf, data, msg.len)
            else:
                raw = bytes(msg)
                if raw:
                    dev.pointer = raw[0]
                    if len(raw) > 1:
                        dev.write(raw[0], raw[1:])

    def close(self) -> None:
        self.closed = True

    def __enter__(self) -> "FakeI2CBus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
