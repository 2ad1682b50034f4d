"""A register-level MPU6050: power-on sleep, reset, sample timing, data registers, FIFO, bypass."""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from drivers.chips import mpu6050 as m
from drivers.fakes.bus import FakeI2CDevice, as_source

#: at rest, level, 25 C: accel m/s^2, gyro rad/s, temperature C
REST_SAMPLE = ((0.0, 0.0, m.STANDARD_GRAVITY), (0.0, 0.0, 0.0), 25.0)
_BE16 = struct.Struct(">h")
_READ_ONLY = {m.WHO_AM_I, m.INT_STATUS, m.FIFO_COUNTH, m.FIFO_COUNTH + 1, *range(m.ACCEL_XOUT_H, m.GYRO_XOUT_H + 6)}


def _sat16(v: float) -> int:
    return int(max(-32768, min(32767, round(v))))


class FakeMPU6050(FakeI2CDevice):
    """An MPU6050 on the fake bus.

    :param address: 0x68 (AD0 low) or 0x69.
    :param who_am_i: the WHO_AM_I byte (0x68 for a genuine part; see ``mpu6050.WHO_AM_I_LOOKALIKES``).
    :param source: per-sample data, a callable ``source(t)`` or an iterable. With ``units="si"`` a
        sample is ``(acc m/s^2 (3,), gyr rad/s (3,)[, temp C])`` or any object with ``acc``, ``gyr``
        (and ``temp``) attributes such as :class:`drivers.sample.Sample`; the fake converts with the
        configured full-scale ranges and saturates like the chip. With ``units="counts"`` a sample is
        ``(acc counts (3,), gyr counts (3,)[, temp count])``.
    :param aux: devices on the auxiliary I2C bus (GY-86/GY-87 magnetometer), visible on the host
        bus only while bypass is on (INT_PIN_CFG.I2C_BYPASS_EN = 1 and USER_CTRL.I2C_MST_EN = 0).
    :param reset_time_s: how long PWR_MGMT_1.DEVICE_RESET reads back as 1 after a reset.
    :param clock_error: relative error of the chip's sample clock (0.01: samples 1% faster than
        configured; the datasheet allows about +-1% over temperature).
    :param clock: time source, seconds.

    :ivar fifo: the FIFO contents (1024 bytes at most; on overflow the oldest bytes are lost).
    :ivar overflows: how many samples overflowed the FIFO.
    :ivar samples: how many sample instants the chip has produced while awake.
    """

    def __init__(self, address: int = m.ADDRESS_AD0_LOW, *, who_am_i: int = m.WHO_AM_I_MPU6050,
                 source: Callable[[float], Any] | Iterable | None = None, units: str = "si",
                 aux: Iterable[FakeI2CDevice] = (), reset_time_s: float = 0.02, clock_error: float = 0.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(address, clock)
        if units not in ("si", "counts"):
            raise ValueError(f"units must be 'si' or 'counts', got {units!r}")
        self.units = units
        self.who_am_i = who_am_i
        self.source = as_source(source, REST_SAMPLE if units == "si" else ((0, 0, 0), (0, 0, 0)))
        self.aux = list(aux)
        self.reset_time_s = reset_time_s
        self.clock_error = clock_error
        self.fifo = bytearray()
        self.overflows = 0
        self.samples = 0
        self._power_on()

    # --- state -----------------------------------------------------------------------------------
    def _power_on(self) -> None:
        self.regs[:] = bytes(256)
        for reg, value in m.RESET_VALUES.items():
            self.regs[reg] = value
        self.regs[m.WHO_AM_I] = self.who_am_i
        self.fifo.clear()
        self._last_fifo_byte = 0
        self._latched_count: int | None = None
        self._reset_until = -math.inf
        self._next_t: float | None = None

    @property
    def asleep(self) -> bool:
        return bool(self.regs[m.PWR_MGMT_1] & m.PWR_MGMT_1_SLEEP)

    @property
    def bypass_enabled(self) -> bool:
        return bool(self.regs[m.INT_PIN_CFG] & m.INT_PIN_CFG_I2C_BYPASS_EN) and not (
            self.regs[m.USER_CTRL] & m.USER_CTRL_I2C_MST_EN)

    @property
    def sample_rate_hz(self) -> float:
        rate = m.sample_rate_hz(self.regs[m.CONFIG] & m.DLPF_CFG_MASK, self.regs[m.SMPLRT_DIV])
        return rate * (1.0 + self.clock_error)

    def aux_devices(self) -> list[FakeI2CDevice]:
        return self.aux if self.bypass_enabled else []

    def _restart_schedule(self) -> None:
        self._next_t = None if self.asleep else self.clock() + 1.0 / self.sample_rate_hz

    def update(self) -> None:
        if self._next_t is None:
            return
        now = self.clock()
        period = 1.0 / self.sample_rate_hz
        frame = self._fifo_frame_size()
        # beyond one FIFO's worth of samples nothing more is observable: skip ahead (counted as lost)
        limit = m.FIFO_SIZE // max(frame, 1) + 2
        if self._next_t <= now:
            due = int((now - self._next_t) // period) + 1
            if due > limit:
                skip = due - limit
                self.samples += skip
                if frame and self._fifo_enabled():
                    self.overflows += skip
                self._next_t += skip * period
        while self._next_t <= now:
            self._sample(self._next_t)
            self._next_t += period

    def _flag(self, bit: int) -> None:
        if self.regs[m.INT_ENABLE] & bit:
            self.regs[m.INT_STATUS] |= bit

    def _fifo_enabled(self) -> bool:
        return bool(self.regs[m.USER_CTRL] & m.USER_CTRL_FIFO_EN)

    def _fifo_frame_size(self) -> int:
        en = self.regs[m.FIFO_EN]
        return (6 * bool(en & m.FIFO_EN_ACCEL) + 2 * bool(en & m.FIFO_EN_TEMP)
                + 2 * sum(bool(en & b) for b in (m.FIFO_EN_XG, m.FIFO_EN_YG, m.FIFO_EN_ZG)))

    def _counts(self, t: float) -> tuple[list[int], int, list[int]]:
        s = self.source(t)
        if hasattr(s, "acc") and hasattr(s, "gyr"):
            acc, gyr, temp = s.acc, s.gyr, getattr(s, "temp", REST_SAMPLE[2])
        else:
            acc, gyr = s[0], s[1]
            temp = s[2] if len(s) > 2 else None
        if self.units == "si":
            afs = (self.regs[m.ACCEL_CONFIG] >> m.FS_SHIFT) & 3
            fs = (self.regs[m.GYRO_CONFIG] >> m.FS_SHIFT) & 3
            a = [_sat16(v / m.accel_scale(afs)) for v in np.asarray(acc, dtype=float)]
            g = [_sat16(v / m.gyro_scale(fs)) for v in np.asarray(gyr, dtype=float)]
            tc = REST_SAMPLE[2] if temp is None or not math.isfinite(float(temp)) else float(temp)
            t_count = _sat16((tc - m.TEMP_OFFSET_C) * m.TEMP_LSB_PER_C)
        else:
            a = [_sat16(v) for v in acc]
            g = [_sat16(v) for v in gyr]
            t_count = _sat16(temp) if temp is not None else _sat16((25.0 - m.TEMP_OFFSET_C) * m.TEMP_LSB_PER_C)
        return a, t_count, g

    def _sample(self, t: float) -> None:
        a, t_count, g = self._counts(t)
        self.samples += 1
        raw = struct.pack(">7h", *a, t_count, *g)
        self.regs[m.ACCEL_XOUT_H:m.ACCEL_XOUT_H + 14] = raw
        self._flag(m.INT_DATA_RDY)
        if not self._fifo_enabled():
            return
        en = self.regs[m.FIFO_EN]
        # the FIFO takes the enabled registers in register order (RM, FIFO_R_W)
        chunk = bytearray()
        if en & m.FIFO_EN_ACCEL:
            chunk += raw[0:6]
        if en & m.FIFO_EN_TEMP:
            chunk += raw[6:8]
        for i, bit in enumerate((m.FIFO_EN_XG, m.FIFO_EN_YG, m.FIFO_EN_ZG)):
            if en & bit:
                chunk += raw[8 + 2 * i:10 + 2 * i]
        if not chunk:
            return
        self.fifo += chunk
        excess = len(self.fifo) - m.FIFO_SIZE
        if excess > 0:
            del self.fifo[:excess]  # the oldest data is lost; frame alignment with it
            self.overflows += 1
            self._flag(m.INT_FIFO_OFLOW)

    # --- register access -------------------------------------------------------------------------
    def read_register(self, reg: int) -> int:
        if reg == m.PWR_MGMT_1 and self.clock() < self._reset_until:
            return self.regs[reg] | m.PWR_MGMT_1_DEVICE_RESET
        if reg == m.FIFO_COUNTH:
            self._latched_count = len(self.fifo)  # reading H latches both bytes
            return self._latched_count >> 8
        if reg == m.FIFO_COUNTH + 1:
            count = len(self.fifo) if self._latched_count is None else self._latched_count
            self._latched_count = None
            return count & 0xFF
        if reg == m.FIFO_R_W:
            if self.fifo:
                self._last_fifo_byte = self.fifo.pop(0)
            return self._last_fifo_byte  # an empty FIFO repeats the last byte
        return self.regs[reg]

    def after_read(self, first: int, regs_read: list[int]) -> None:
        if m.INT_STATUS in regs_read:
            self.regs[m.INT_STATUS] = 0  # cleared by reading it

    def next_register(self, reg: int) -> int:
        return reg if reg == m.FIFO_R_W else (reg + 1) & 0xFF

    def write_register(self, reg: int, value: int) -> None:
        if self.clock() < self._reset_until:
            return  # still resetting
        if reg in _READ_ONLY:
            return
        if reg == m.PWR_MGMT_1:
            if value & m.PWR_MGMT_1_DEVICE_RESET:
                self._power_on()
                self._reset_until = self.clock() + self.reset_time_s
                return
            self.regs[reg] = value
            self._restart_schedule()
            return
        if reg == m.USER_CTRL:
            if value & m.USER_CTRL_FIFO_RESET and not value & m.USER_CTRL_FIFO_EN:
                self.fifo.clear()
            self.regs[reg] = value & 0xF0  # the reset bits clear themselves
            return
        if reg == m.SIGNAL_PATH_RESET:
            self.regs[reg] = 0
            return
        if reg == m.FIFO_R_W:
            self.fifo.append(value)
            return
        self.regs[reg] = value
        if reg in (m.CONFIG, m.SMPLRT_DIV) and self._next_t is not None:
            self._restart_schedule()
