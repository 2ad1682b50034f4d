"""A register-level QMC5883L: CTRL1 modes and rates, DRDY/OVL/DOR, X,Y,Z little-endian data."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from drivers.chips import qmc5883l as q
from drivers.fakes.bus import FakeI2CDevice, as_source
from drivers.fakes.hmc5883l import DEFAULT_FIELD_UT

_DATA = range(q.DATA_X_L, q.DATA_X_L + 6)


class FakeQMC5883L(FakeI2CDevice):
    """A QMC5883L on the fake bus.

    Power-on state: CTRL1 0x00 (standby, no measurements). In continuous mode it measures at the
    ODR; a result outside the int16 range saturates and sets OVL; a result that replaces unread data
    sets DOR; reading a data register clears DRDY and DOR. The identification registers 0x0C/0x0D
    read 0 until register 0x00 has been read once (``needs_dummy_read``, as ArduPilot reports).

    :param source: the field, callable ``source(t)`` or iterable, X, Y, Z in microtesla
        (``units="si"``) or counts.
    """

    def __init__(self, address: int = q.ADDRESS, *, source: Callable[[float], Any] | Iterable | None = None,
                 units: str = "si", needs_dummy_read: bool = True,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(address, clock)
        if units not in ("si", "counts"):
            raise ValueError(f"units must be 'si' or 'counts', got {units!r}")
        self.units = units
        self.source = as_source(source, DEFAULT_FIELD_UT if units == "si" else (0, 0, 0))
        self.needs_dummy_read = needs_dummy_read
        self.measurements = 0
        self._power_on()

    def _power_on(self) -> None:
        self.regs[:] = bytes(256)
        self.regs[q.ID_0C] = q.ID_0C_VALUE
        self.regs[q.CHIP_ID] = q.CHIP_ID_VALUE
        self._dummy_done = not self.needs_dummy_read
        self._next_t: float | None = None

    @property
    def continuous(self) -> bool:
        return (self.regs[q.CTRL1] & 0x03) == q.MODE_CONTINUOUS

    def update(self) -> None:
        if self._next_t is None:
            return
        now = self.clock()
        period = 1.0 / q.DATA_RATE_HZ[(self.regs[q.CTRL1] >> q.ODR_SHIFT) & 3]
        if self._next_t <= now:
            due = int((now - self._next_t) // period) + 1
            if due > 2:
                self.measurements += due - 2
                self._next_t += (due - 2) * period
                self.regs[q.STATUS] |= q.STATUS_DOR
        while self._next_t <= now:
            self._measure(self._next_t)
            self._next_t += period

    def _measure(self, t: float) -> None:
        self.measurements += 1
        rng = (self.regs[q.CTRL1] >> q.RNG_SHIFT) & 1
        sample = np.asarray(self.source(t), dtype=float).reshape(3)
        if self.units == "si":
            raw = [v / q.UT_PER_GAUSS * q.LSB_PER_GAUSS[rng] if math.isfinite(v) else 1e9 for v in sample]
        else:
            raw = list(sample)
        counts = [int(max(-32768, min(32767, round(v)))) for v in raw]
        status = self.regs[q.STATUS]
        status = (status & ~q.STATUS_OVL) | (q.STATUS_OVL if counts != [round(v) for v in raw] else 0)
        if status & q.STATUS_DRDY:
            status |= q.STATUS_DOR
        self.regs[q.DATA_X_L:q.DATA_X_L + 6] = struct.pack("<3h", *counts)
        self.regs[q.STATUS] = status | q.STATUS_DRDY

    def next_register(self, reg: int) -> int:
        if reg == q.STATUS and self.regs[q.CTRL2] & q.CTRL2_ROL_PNT:
            return q.DATA_X_L
        return (reg + 1) & 0xFF

    def read_register(self, reg: int) -> int:
        if reg in (q.ID_0C, q.CHIP_ID) and not self._dummy_done:
            return 0x00
        return self.regs[reg]

    def after_read(self, first: int, regs_read: list[int]) -> None:
        if q.DATA_X_L in regs_read:
            self._dummy_done = True
        if any(r in _DATA for r in regs_read):
            self.regs[q.STATUS] &= ~(q.STATUS_DRDY | q.STATUS_DOR)

    def write_register(self, reg: int, value: int) -> None:
        if reg <= q.STATUS + 2 or reg in (q.ID_0C, q.CHIP_ID):
            return  # data, status, temperature and identification are read-only
        if reg == q.CTRL2 and value & q.CTRL2_SOFT_RST:
            self._power_on()
            return
        self.regs[reg] = value
        if reg == q.CTRL1:
            self._next_t = self.clock() + 1.0 / q.DATA_RATE_HZ[(value >> q.ODR_SHIFT) & 3] if self.continuous else None
