"""``hmcs ports``: list serial ports (Bluetooth /dev/rfcomm*, USB serial) and probe I2C buses for chips."""

from __future__ import annotations

import argparse
import glob
import os

HELP = "list serial ports (incl. /dev/rfcomm*) and probe I2C buses for MPU6050/HMC5883L/QMC5883L"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-i2c", action="store_true", help="do not probe I2C buses")
    p.add_argument("--bus", action="append", metavar="N", help="probe only this I2C bus number (repeatable)")


def serial_ports() -> list[tuple[str, str]]:
    """``(device, description)`` for every serial port pyserial sees, plus bound ``/dev/rfcomm*``
    (pyserial does not list those on every system)."""
    from serial.tools import list_ports

    # pyserial says "n/a" when the system gives no description (built-in UARTs such as /dev/ttyS0)
    ports = {p.device: ("" if p.description in (None, "", "n/a") else p.description)
             for p in list_ports.comports(include_links=True)}
    for dev in sorted(glob.glob("/dev/rfcomm*")):
        ports.setdefault(dev, "Bluetooth RFCOMM (rfcomm bind)")
    return sorted(ports.items())


def probe_bus(bus) -> list[str]:
    """What answers on an open smbus2-like ``bus``: one line per chip found. Reads only; writes nothing
    (so a magnetometer behind an MPU6050's disabled I2C bypass, as on GY-86/GY-87 boards, stays hidden)."""
    from drivers.chips import hmc5883l as hmc
    from drivers.chips import mpu6050 as mpu
    from drivers.chips import qmc5883l as qmc

    found = []
    for addr in (mpu.ADDRESS_AD0_LOW, mpu.ADDRESS_AD0_HIGH):
        try:
            who = bus.read_byte_data(addr, mpu.WHO_AM_I)
        except OSError:
            continue
        name = mpu.identify(who) or "unknown chip"
        found.append(f"0x{addr:02X}: WHO_AM_I 0x{who:02X} ({name})")
    try:
        ident = bytes(bus.read_i2c_block_data(hmc.ADDRESS, hmc.ID_A, 3))
        label = "HMC5883L" if ident == hmc.IDENTITY else f"unknown chip (identification {ident!r})"
        found.append(f"0x{hmc.ADDRESS:02X}: {label}")
    except OSError:
        pass
    try:
        bus.read_byte_data(qmc.ADDRESS, qmc.DATA_X_L)
        a, b = bus.read_byte_data(qmc.ADDRESS, qmc.ID_0C), bus.read_byte_data(qmc.ADDRESS, qmc.CHIP_ID)
        label = "QMC5883L" if qmc.is_identity(a, b) else f"unknown chip (0x0C=0x{a:02X}, 0x0D=0x{b:02X})"
        found.append(f"0x{qmc.ADDRESS:02X}: {label}")
    except OSError:
        pass
    return found


def i2c_buses() -> list[int]:
    out = []
    for dev in glob.glob("/dev/i2c-*"):
        suffix = dev.rsplit("-", 1)[-1]
        if suffix.isdigit():
            out.append(int(suffix))
    return sorted(out)


def run(args: argparse.Namespace) -> int:
    ports = serial_ports()
    print("Serial ports:")
    if not ports:
        print("  none (pair a node and `sudo rfcomm bind 0 <MAC> 1` to get /dev/rfcomm0; see docs/config.md)")
    for dev, desc in ports:
        access = "" if os.access(dev, os.R_OK | os.W_OK) else "  [no permission: add yourself to the dialout group]"
        print(f"  {dev:<20} {desc}{access}")
    if args.no_i2c:
        return 0
    buses = [int(b) for b in args.bus] if args.bus else i2c_buses()
    print("I2C buses:")
    if not buses:
        print("  none (/dev/i2c-* missing; on a Raspberry Pi enable I2C with raspi-config)")
        return 0
    try:
        from smbus2 import SMBus
    except ImportError:
        print("  smbus2 is not installed")
        return 1
    for n in buses:
        try:
            with SMBus(n) as bus:
                chips = probe_bus(bus)
        except OSError as err:
            print(f"  i2c-{n}: cannot open ({err.strerror or err})")
            continue
        if chips:
            print(f"  i2c-{n}: " + "; ".join(chips) + f"   -> transport = \"i2c:{n}\"")
        else:
            print(f"  i2c-{n}: no MPU6050, HMC5883L or QMC5883L answers")
    return 0
