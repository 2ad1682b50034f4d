"""Text line formats: i2cdevlib's raw ``a/g:`` lines and CSV with a header.

Both accept LF or CRLF line ends; a line longer than ``max_line`` bytes is dropped up to the next line
end (``stats.overflow``); a recognised line with too few fields or an unparsable number is rejected
(``stats.bad_frames``; the first rejection is logged with its line number and the reason, and the
sample's number is skipped so the pipeline counts it lost); a line with more fields than the format
has (a logger variant that appends a field) is decoded from its known fields and counted
(``stats.extra_fields``); other text (banners such as "Initializing I2C devices...") is skipped
(``stats.other``). At the end of a recording :meth:`~drivers.formats.base.StreamDecoder.flush`
decodes a last line that has no newline. Text carries no units, so they are configured per node.
Without a CSV time column the samples have no device clock: ``t_dev`` is the arrival time, flagged
:data:`drivers.sample.HOST_TIME`, and the node pipeline times them from the arrivals.
"""

from __future__ import annotations

import logging
import math
import re

from drivers.axes import AxisRemap
from drivers.chips import hmc5883l, mpu6050
from drivers.formats.base import NumberingDecoder
from drivers.sample import Sample

_SEPARATORS = re.compile(r"[,\t ]+")

log = logging.getLogger(__name__)
_BOM = b"\xef\xbb\xbf"  # UTF-8 byte order mark


class _LineDecoder(NumberingDecoder):
    """Splits the stream into lines and hands each one to :meth:`_line`."""

    def __init__(self, node_id: int = 0, max_line: int = 1024, remap: AxisRemap | str | None = None,
                 mag_remap: AxisRemap | str | None = None) -> None:
        if not isinstance(max_line, int) or max_line < 16:
            raise ValueError(f"max_line must be an integer >= 16, got {max_line!r}")
        super().__init__(node_id, remap, mag_remap)
        self.max_line = max_line
        self._buf = bytearray()
        self._skipping = False  # inside an over-long line: drop up to its end
        self.line_no = 0  # lines seen (1-based number of the line being decoded)
        self._logged_reject = False
        self._logged_extra = False

    def reset(self) -> None:
        self._buf.clear()
        self._skipping = False

    def _reject(self, reason: str, sample: bool = True) -> None:
        """Count a rejected line (logged the first time, with its number); ``sample``: the line
        stood for a sample, whose number is skipped so the loss is seen downstream."""
        self._stats.bad_frames += 1
        if sample:
            self._skip()
        if not self._logged_reject:
            self._logged_reject = True
            log.warning("%s: line %d rejected: %s (further rejections are only counted)", self.name,
                        self.line_no, reason)

    def _extra(self, n_known: int, n_got: int) -> None:
        """Count a line decoded from its known fields although it had more."""
        self._stats.extra_fields += 1
        if not self._logged_extra:
            self._logged_extra = True
            log.info("%s: line %d has %d fields, %d known: decoded from the known ones (counted in "
                     "extra_fields)", self.name, self.line_no, n_got, n_known)

    def flush(self, t_host: float) -> list[Sample]:
        """Decode a last line that ended without a newline (the end of a recording)."""
        if not self._buf or self._skipping:
            self._buf.clear()
            return []
        out = self.feed(b"\n", t_host)
        self._stats.bytes_in -= 1  # the newline was not received
        return out

    def feed(self, data: bytes, t_host: float) -> list[Sample]:
        stats = self._stats
        stats.bytes_in += len(data)
        buf = self._buf
        buf += data
        out: list[Sample] = []
        start = 0
        while True:
            i = buf.find(b"\n", start)
            if i < 0:
                break
            raw = bytes(buf[start:i])
            start = i + 1
            self.line_no += 1
            if self._skipping:
                self._skipping = False
                stats.bytes_discarded += len(raw) + 1
                continue
            if len(raw) > self.max_line:
                stats.overflow += 1
                stats.bytes_discarded += len(raw) + 1
                continue
            line = raw.rstrip(b"\r").strip()
            if line.startswith(_BOM):  # a file saved by a Windows editor starts with one
                line = line[len(_BOM):].strip()
            if not line:
                continue
            try:
                text = line.decode("ascii")
            except UnicodeDecodeError:
                stats.bytes_discarded += len(raw) + 1
                self._reject("not ASCII text", sample=False)
                continue
            sample = self._line(text, t_host)
            if sample is not None:
                out.append(sample)
        if start:
            del buf[:start]
        if len(buf) > self.max_line:
            stats.overflow += 1
            stats.bytes_discarded += len(buf)
            buf.clear()
            self._skipping = True
        return out

    def _line(self, text: str, t_host: float) -> Sample | None:
        raise NotImplementedError


class I2cdevlibDecoder(_LineDecoder):
    """i2cdevlib ``MPU6050_raw`` output: ``a/g:\\tax\\tay\\taz\\tgx\\tgy\\tgz`` in raw counts.

    Optional ``mag:\\tmx\\tmy\\tmz[\\theading:\\tdeg]`` lines (i2cdevlib ``HMC5883L_raw``, counts in
    X, Y, Z order) give the magnetometer of the next ``a/g:`` sample; a -4096 reading is an overflow
    (no magnetometer, ``stats.mag_overflows``). Separators may be tabs, commas or spaces.

    :param accel_g: accelerometer range the sketch configured, g (i2cdevlib's default is 2).
    :param gyro_dps: gyroscope range, deg/s (i2cdevlib's default is 250).
    :param mag_gain: HMC5883L gain code GN (default 1: 1090 LSB/G).
    :param mag_remap: magnetometer axes to MPU6050 axes; ``remap``: the whole board; ``max_line``: bytes.
    """

    name = "i2cdevlib"

    def __init__(self, node_id: int = 0, accel_g: int = 2, gyro_dps: int = 250, mag_gain: int = 1,
                 mag_remap: AxisRemap | str | None = None, remap: AxisRemap | str | None = None,
                 max_line: int = 1024) -> None:
        super().__init__(node_id=node_id, max_line=max_line, remap=remap, mag_remap=mag_remap)
        self._sa = mpu6050.accel_scale(mpu6050.accel_afs_sel(accel_g))
        self._sg = mpu6050.gyro_scale(mpu6050.gyro_fs_sel(gyro_dps))
        self._sm = hmc5883l.mag_scale(mag_gain)
        self._pending_mag: tuple[float, float, float] | None = None

    def reset(self) -> None:
        super().reset()
        self._pending_mag = None

    def _line(self, text: str, t_host: float) -> Sample | None:
        tok = _SEPARATORS.split(text)
        head = tok[0].lower()
        if head == "a/g:":
            if len(tok) < 7:
                self._reject(f"an a/g: line needs 6 numbers, got {len(tok) - 1}")
                return None
            try:
                ax, ay, az, gx, gy, gz = (int(v) for v in tok[1:7])
            except ValueError:
                self._reject(f"a/g: fields are not integers: {' '.join(tok[1:7])[:60]!r}")
                return None
            if len(tok) > 7:
                self._extra(6, len(tok) - 1)
            sa, sg = self._sa, self._sg
            mag, self._pending_mag = self._pending_mag, None
            return self._make(t_host, t_host, (gx * sg, gy * sg, gz * sg), (ax * sa, ay * sa, az * sa), mag,
                              host_time=True)
        if head == "mag:":
            if len(tok) < 4:
                self._reject(f"a mag: line needs 3 numbers, got {len(tok) - 1}", sample=False)
                return None
            try:
                mx, my, mz = (int(v) for v in tok[1:4])
            except ValueError:
                self._reject(f"mag: fields are not integers: {' '.join(tok[1:4])[:60]!r}", sample=False)
                return None
            if len(tok) > 4 and not (len(tok) == 6 and tok[4].lower() == "heading:"):
                self._extra(3, len(tok) - 1)
            if hmc5883l.OVERFLOW in (mx, my, mz):
                self._stats.mag_overflows += 1
                self._pending_mag = None
            else:
                sm = self._sm
                self._pending_mag = (mx * sm, my * sm, mz * sm)
            return None
        self._stats.other += 1
        return None


#: column name (lower case) -> field; several spellings are accepted
_COLUMNS = {
    "t": "t", "time": "t", "t_dev": "t", "timestamp": "t", "t_s": "t", "t_ms": "t", "t_us": "t",
    "gx": "gx", "gy": "gy", "gz": "gz", "gyr_x": "gx", "gyr_y": "gy", "gyr_z": "gz",
    "ax": "ax", "ay": "ay", "az": "az", "acc_x": "ax", "acc_y": "ay", "acc_z": "az",
    "mx": "mx", "my": "my", "mz": "mz", "mag_x": "mx", "mag_y": "my", "mag_z": "mz",
    "temp": "temp", "temperature": "temp", "seq": "seq", "node": "node", "node_id": "node",
}
_REQUIRED = ("gx", "gy", "gz", "ax", "ay", "az")

_UNIT_PRESETS = {"si": ("rad/s", "m/s2", "uT"), "deg": ("deg/s", "g", "uT"), "raw": ("raw", "raw", "raw")}
_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}
#: time column names that carry their unit (they override ``time_unit``)
_TIMED_COLUMNS = {"t_s": 1.0, "t_ms": 1e-3, "t_us": 1e-6}


class CsvDecoder(_LineDecoder):
    """CSV text with a header line naming the columns.

    Recognised columns (case-insensitive): ``t`` (also ``time``, ``t_dev``, ``timestamp``; ``t_s``, ``t_ms``, ``t_us`` carry their unit), ``gx gy gz``,
    ``ax ay az``, ``mx my mz`` (also ``gyr_x``, ``acc_x``, ``mag_x``, ...), ``temp``, ``seq``, ``node``;
    others are ignored; the six gyro and accel columns are required. The delimiter is the first of
    ``,``, ``;``, tab found in the header, else whitespace. An empty or ``nan`` magnetometer cell means
    no magnetometer reading. A header line seen again (the node restarted) replaces the columns.

    :param units: preset for gyro/accel/mag units: ``"si"`` (rad/s, m/s^2, uT), ``"deg"`` (deg/s, g, uT)
        or ``"raw"`` (chip counts, scaled with the ranges below).
    :param gyr_unit: override: ``"rad/s"``, ``"deg/s"`` or ``"raw"``.
    :param acc_unit: override: ``"m/s2"``, ``"g"`` or ``"raw"``.
    :param mag_unit: override: ``"uT"``, ``"gauss"``, ``"mG"`` or ``"raw"``.
    :param time_unit: unit of the time column: ``"s"``, ``"ms"`` or ``"us"``.
    :param accel_g: accelerometer range for raw counts, g.
    :param gyro_dps: gyroscope range for raw counts, deg/s.
    :param mag_gain: HMC5883L gain code GN for raw magnetometer counts.
    :param mag_remap: magnetometer axes to MPU6050 axes; ``remap``: the whole board; ``max_line``: bytes.
    """

    name = "csv"

    def __init__(self, node_id: int = 0, units: str = "si", gyr_unit: str | None = None,
                 acc_unit: str | None = None, mag_unit: str | None = None, time_unit: str = "s",
                 accel_g: int = 16, gyro_dps: int = 2000, mag_gain: int = 1,
                 mag_remap: AxisRemap | str | None = None, remap: AxisRemap | str | None = None,
                 max_line: int = 1024) -> None:
        super().__init__(node_id=node_id, max_line=max_line, remap=remap, mag_remap=mag_remap)
        if units not in _UNIT_PRESETS:
            raise ValueError(f"units must be one of {sorted(_UNIT_PRESETS)}, got {units!r}")
        g_u, a_u, m_u = _UNIT_PRESETS[units]
        g_u, a_u, m_u = gyr_unit or g_u, acc_unit or a_u, mag_unit or m_u
        gyr_scales = {"rad/s": 1.0, "deg/s": math.radians(1.0),
                      "raw": mpu6050.gyro_scale(mpu6050.gyro_fs_sel(gyro_dps))}
        acc_scales = {"m/s2": 1.0, "g": mpu6050.STANDARD_GRAVITY,
                      "raw": mpu6050.accel_scale(mpu6050.accel_afs_sel(accel_g))}
        mag_scales = {"uT": 1.0, "gauss": hmc5883l.UT_PER_GAUSS, "mG": 0.1, "raw": hmc5883l.mag_scale(mag_gain)}
        for label, u, table in (("gyr_unit", g_u, gyr_scales), ("acc_unit", a_u, acc_scales),
                                ("mag_unit", m_u, mag_scales)):
            if u not in table:
                raise ValueError(f"{label} must be one of {sorted(table)}, got {u!r}")
        if time_unit not in _TIME_UNITS:
            raise ValueError(f"time_unit must be one of {sorted(_TIME_UNITS)}, got {time_unit!r}")
        self._sg, self._sa, self._sm = gyr_scales[g_u], acc_scales[a_u], mag_scales[m_u]
        self._time_unit_scale = self._st = _TIME_UNITS[time_unit]
        self._delim: str | None = None
        self._cols: dict[str, int] | None = None
        self._n_cols = 0

    def _split(self, text: str) -> list[str]:
        return [t.strip() for t in text.split(self._delim)] if self._delim else text.split()

    def _try_header(self, text: str) -> bool:
        delim = next((d for d in (",", ";", "\t") if d in text), None)
        names = [t.strip().lower() for t in (text.split(delim) if delim else text.split())]
        cols = {}
        time_scale = self._time_unit_scale
        for i, n in enumerate(names):
            f = _COLUMNS.get(n)
            if f is not None and f not in cols:
                cols[f] = i
                time_scale = _TIMED_COLUMNS.get(n, time_scale) if f == "t" else time_scale
        if not all(r in cols for r in _REQUIRED):
            return False
        self._st = time_scale
        self._delim, self._cols, self._n_cols = delim, cols, len(names)
        return True

    def _line(self, text: str, t_host: float) -> Sample | None:
        stats = self._stats
        first = text.lstrip()[:1]
        if first.isalpha() or first == "_":  # not a number: a header (or a banner)
            if not self._try_header(text):
                stats.other += 1
            return None
        if self._cols is None:
            stats.other += 1
            return None
        tok = self._split(text)
        if len(tok) < self._n_cols:
            self._reject(f"{len(tok)} fields, the header names {self._n_cols}")
            return None
        if len(tok) > self._n_cols:
            self._extra(self._n_cols, len(tok))
        c = self._cols
        try:
            sg, sa = self._sg, self._sa
            gyr = (float(tok[c["gx"]]) * sg, float(tok[c["gy"]]) * sg, float(tok[c["gz"]]) * sg)
            acc = (float(tok[c["ax"]]) * sa, float(tok[c["ay"]]) * sa, float(tok[c["az"]]) * sa)
            mag = None
            if "mx" in c and "my" in c and "mz" in c:
                cells = (tok[c["mx"]], tok[c["my"]], tok[c["mz"]])
                if all(cells) and not any(v.lower() == "nan" for v in cells):
                    sm = self._sm
                    mag = tuple(float(v) * sm for v in cells)
            t_dev = float(tok[c["t"]]) * self._st if "t" in c else t_host
            temp = float(tok[c["temp"]]) if "temp" in c and tok[c["temp"]] else float("nan")
            seq = int(tok[c["seq"]]) & 0xFFFF if "seq" in c else None
            node = int(tok[c["node"]]) if "node" in c else None
        except ValueError as err:
            self._reject(f"not a number: {str(err)[:80]}")
            return None
        if not all(math.isfinite(v) for v in gyr + acc):
            self._reject("a gyroscope or accelerometer value is not finite")
            return None
        return self._make(t_dev, t_host, gyr, acc, mag, temp, node, seq, host_time="t" not in c)
