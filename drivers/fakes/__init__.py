"""Register-level fakes of the I2C chips behind the smbus2 interface, for tests and demos.

``FakeI2CBus`` hosts devices by address and implements the subset of ``smbus2.SMBus`` the I2C
transport uses. ``FakeMPU6050``, ``FakeHMC5883L`` and ``FakeQMC5883L`` model the registers, power-on
values, sample timing, FIFO and data-ready flags that a driver depends on, and record every register
write (``device.writes``) so tests can compare an initialisation with the datasheet. Time comes from
an injectable clock (``FakeClock`` makes runs deterministic and instant).

Data sources are callables ``source(t) -> sample`` or iterables of samples; see each chip's class.
"""

from drivers.fakes.bus import FakeClock, FakeI2CBus, FakeI2CDevice
from drivers.fakes.hmc5883l import FakeHMC5883L
from drivers.fakes.mpu6050 import FakeMPU6050
from drivers.fakes.qmc5883l import FakeQMC5883L

__all__ = ["FakeClock", "FakeI2CBus", "FakeI2CDevice", "FakeHMC5883L", "FakeMPU6050", "FakeQMC5883L"]
