"""The daemon's configuration: a TOML file loaded into frozen dataclasses and validated at load.

Every problem is a :class:`hmcs_daemon.errors.ConfigError` whose message names the file, the key
path (``nodes[1].transport``) and what was expected; unknown keys are rejected with the closest
known key as a suggestion. The reference of every key is ``docs/config.md``.

Paths: input files the config names (calibration files, the body model) are relative to the
config file's folder; output paths (``.rrd`` file, CSV folder, recording folder) are relative to
the working directory at load time, so the embedded demo never writes into the installed package.
"""

from __future__ import annotations

import difflib
import logging
import math
import re
from hmcs_daemon.compat import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.axes import AxisRemap
from drivers.formats import FORMAT_NAMES as KNOWN_FORMATS
from hmcs_daemon.errors import ConfigError
from hmcs_daemon.export.settings import ExportConfig, VmcConfig, parse_export, parse_vmc

GYRO_RANGES_DPS = (250, 500, 1000, 2000)
ACCEL_RANGES_G = (2, 4, 8, 16)
RERUN_MODES = ("auto", "spawn", "connect", "save", "serve", "off")
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HOST_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]*$")
_BODY_KEYS = ("model", "alignment", "align_window_s", "pose", "forward", "subject_yaw_deg")

DEMO_RESOURCE = "demo.toml"
#: the longest time any ``[daemon]`` setting may name, seconds (one day)
MAX_SECONDS = 86400.0
#: the highest sample rate a node may declare, Hz
MAX_SAMPLE_RATE = 10_000.0
#: the longest string value, characters (paths and URLs included), and the longest name
MAX_STRING = 4096
MAX_NAME = 64

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Ranges:
    """Full-scale settings of a node's chips (used by formats that do not carry them, and checked
    against calibration files). ``mag_gain`` is the HMC5883L gain code GN (0..7)."""

    gyro_dps: int = 2000
    accel_g: int = 16
    mag_gain: int = 1


@dataclass(frozen=True, slots=True)
class NodeConfig:
    """One wearable node.

    :param name: entity name in Rerun and in file names (letters, digits, underscore).
    :param transport: transport URL (``/dev/rfcomm0``, ``socket://...``, ``i2c:1``, ``replay:...``,
        or ``sim://NAME?scenario=...`` for a simulated node served over a pseudo-terminal).
    :param format: wire-format name for ``drivers.formats.create_decoder``.
    :param node_id: expected node id in the frames, or ``None`` to accept any (one node per link).
    :param segment: body segment the node drives, or ``""``.
    :param calibration: calibration file, or ``None``.
    :param axis_remap: magnetometer-to-MPU6050 axis remap such as ``"x,-y,-z"``, or ``None``.
    """

    name: str
    transport: str
    format: str = "hmcs"
    node_id: int | None = None
    segment: str = ""
    calibration: Path | None = None
    axis_remap: str | None = None
    ranges: Ranges = field(default_factory=Ranges)
    #: estimate the gyroscope bias while the node is still at start-up and track it at rest
    track_gyro_bias: bool = False

    @property
    def simulated(self) -> bool:
        return self.transport.startswith("sim://")


@dataclass(frozen=True, slots=True)
class FilterConfig:
    """The orientation filter every node runs (``hmcs_daemon.fusion.create(name, sample_rate, **params)``)."""

    name: str = "ahf"
    sample_rate: float = 100.0
    params: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class RerunConfig:
    """Rerun output.

    ``mode``: ``auto`` (spawn a viewer when a display is present, else save), ``spawn``, ``connect``
    (gRPC URL in ``connect``), ``save`` (``.rrd`` at ``save``), ``serve`` (gRPC server on
    ``serve_port`` that viewers connect to) or ``off``. ``save`` is also written alongside the
    other modes when set. ``diagnostics_every``: write the filter internals and raw sensor series of
    every k-th sample only (default 2; orientations, Euler and joint angles are never thinned).
    ``file_manifest``: end a saved file with the manifest of every chunk (faster random access for
    readers, but memory that grows by about 1 KiB per chunk for the whole run; default off).
    """

    mode: str = "auto"
    connect: str = ""
    save: Path | None = None
    serve_port: int = 9876
    diagnostics_every: int = 2
    #: a recording id shared by the daemons of several hosts logging into one viewer or collector;
    #: ``""``: a new recording per run
    recording_id: str = ""
    file_manifest: bool = False


@dataclass(frozen=True, slots=True)
class CsvConfig:
    """Per-node CSV of fused outputs; ``dir`` ``None`` means off."""

    dir: Path | None = None


@dataclass(frozen=True, slots=True)
class RecorderConfig:
    """Raw-byte recording of every link (``hmcs run --record``, ``hmcs record``)."""

    enabled: bool = False
    dir: Path = Path("recordings")


@dataclass(frozen=True, slots=True)
class LslConfig:
    """Lab Streaming Layer output (``hmcs_daemon.sinks.lsl_sink``): off unless ``enabled``.

    :param enabled: publish every node's orientation and every body's joint angles.
    :param samples: also publish every node's calibrated samples (what ``lsl://`` nodes read).
    """

    enabled: bool = False
    samples: bool = False


@dataclass(frozen=True, slots=True)
class OutputsConfig:
    rerun: RerunConfig = field(default_factory=RerunConfig)
    csv: CsvConfig = field(default_factory=CsvConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    lsl: LslConfig = field(default_factory=LslConfig)
    export: ExportConfig = field(default_factory=ExportConfig)  # hmcs_daemon.export.settings
    vmc: VmcConfig = field(default_factory=VmcConfig)


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    """Supervisor tuning (seconds unless named otherwise)."""

    #: no valid frame for this long reopens the link; longer than the 1 s bursts a Bluetooth link holds back
    watchdog_s: float = 3.0
    queue_size: int = 1024
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 8.0
    #: a device-time gap longer than this re-initialises the node's filter and clock mapping
    gap_reset_s: float = 1.0
    #: after such a gap or a silence restart the filter warm, keeping the gyroscope bias it learned
    warm_reset: bool = False
    #: status line refresh period
    status_period_s: float = 1.0
    #: fusion worker threads (node ``i`` goes to worker ``i % fusion_threads``)
    fusion_threads: int = 1
    #: read every link that has a file descriptor in one shared I/O thread
    shared_io: bool = True
    #: least seconds between two passes of the shared I/O thread over the links: fewer wake-ups, at
    #: the price of up to this much latency (bytes wait in the kernel for the next pass)
    read_pass_s: float = 0.005


DAEMON_KEYS = tuple(f.name for f in fields(DaemonConfig))


@dataclass(frozen=True, slots=True)
class BodyConfig:
    """One body (one subject) and the nodes that drive it: the ``[body]`` table or one ``[[bodies]]`` table.

    :param name: the subject's name (``[[bodies]]``: required, letters, digits, underscore); ``""`` for
        the single ``[body]`` table, which keeps today's entity paths and LSL names.
    :param nodes: names of the configured nodes that drive this body, in config order. ``[body]``: every
        node that names a segment; ``[[bodies]]``: the table's ``nodes`` list.
    :param model: a shipped template name (``"arm"``, ``"full_body"``) or a body TOML file.
    :param alignment: sensor-to-segment alignment file (``hmcs calibrate``), or ``None``.
    :param align_window_s: ``(start, end)`` seconds after each node's first sample during which the
        subject holds the calibration pose, for an alignment made at start-up; ``None`` for none.
    :param pose: the calibration pose, ``"npose"`` or ``"tpose"``.
    :param forward: world axis the body faces after the heading reset (``"+x"``, ``"-x"``, ``"+y"``, ``"-y"``).
    :param subject_yaw_deg: the subject's facing direction in the pose, degrees counter-clockwise from
        East, when known; otherwise each node's heading comes from its own forward axis.
    """

    model: Path | str
    alignment: Path | None = None
    name: str = ""
    nodes: tuple[str, ...] = ()
    align_window_s: tuple[float, float] | None = None
    pose: str = "npose"
    forward: str = "+x"
    subject_yaw_deg: float | None = None


@dataclass(frozen=True, slots=True)
class Config:
    """A whole configuration file."""

    path: Path | None
    nodes: tuple[NodeConfig, ...]
    filter: FilterConfig = field(default_factory=FilterConfig)
    outputs: OutputsConfig = field(default_factory=OutputsConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    #: the bodies (subjects): one from ``[body]``, one per ``[[bodies]]`` table, or none
    bodies: tuple[BodyConfig, ...] = ()
    title: str = ""
    #: this host's name in LSL names and ids and, when set, the Rerun prefix ``/hosts/<host_name>/``;
    #: ``""``: the machine's name for LSL and no Rerun prefix
    host_name: str = ""

    def node(self, name: str) -> NodeConfig:
        for n in self.nodes:
            if n.name == name:
                return n
        raise KeyError(name)

    @property
    def body(self) -> BodyConfig | None:
        """The config's only body, or ``None`` without one. With several bodies this raises
        ``ValueError``: code that handles one body must be told which (:meth:`body_of`, :attr:`bodies`)."""
        if len(self.bodies) > 1:
            raise ValueError(f"{self.path or '<config>'} has {len(self.bodies)} bodies "
                             f"({', '.join(b.name for b in self.bodies)}); use Config.bodies or Config.body_of(node)")
        return self.bodies[0] if self.bodies else None

    def body_of(self, node: str) -> BodyConfig | None:
        """The body node ``node`` drives, or ``None`` (a node of no body)."""
        for b in self.bodies:
            if node in b.nodes:
                return b
        return None

    def subject_of(self, node: str) -> str:
        """The subject name of node ``node`` for entity paths and LSL names: its ``[[bodies]]`` name, or
        ``""`` for the single ``[body]`` and for a node of no body."""
        b = self.body_of(node)
        return b.name if b is not None else ""


def range_limits(ranges: Ranges) -> dict[str, float]:
    """The full-scale limits of ``ranges`` in SI units, named as the filters' saturation parameters:
    ``gyr_range`` rad/s, ``acc_range`` m/s^2, ``mag_range`` uT (the HMC5883L's largest output before
    its overflow marker at gain ``mag_gain``)."""
    from drivers.chips import hmc5883l, mpu6050

    return {"gyr_range": math.radians(ranges.gyro_dps), "acc_range": ranges.accel_g * mpu6050.STANDARD_GRAVITY,
            "mag_range": hmc5883l.OUTPUT_MAX * hmc5883l.mag_scale(ranges.mag_gain)}


def node_filter_params(cfg: Config, node: NodeConfig) -> dict[str, Any]:
    """The parameters of ``node``'s filter: ``[filter.params]`` plus the saturation limits of the node's
    ``ranges`` (:func:`range_limits`) for every limit the filter takes and ``[filter.params]`` does not
    set, so a reading clipped at the configured full scale is flagged and skipped by the filter."""
    import inspect

    from hmcs_daemon.fusion import base

    params = dict(cfg.filter.params)
    cls = base.filter_class(cfg.filter.name)
    sig = inspect.signature(cls).parameters.values()
    names = {p.name for p in sig if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}
    if any(p.kind is p.VAR_KEYWORD for p in sig):
        # a filter taking **params lists every parameter it knows in its ``params`` attribute
        names |= set(getattr(cls(sample_rate=cfg.filter.sample_rate, **params), "params", {}))
    for key, value in range_limits(node.ranges).items():
        if key in names and key not in params:
            params[key] = value
    return params


def check_connect_url(url: str) -> str:
    """Check a Rerun viewer URL's form (not whether anything answers there); returns it unchanged.

    :raises ValueError: unless it is ``rerun+http://HOST:PORT/PATH`` (or ``rerun+https://``,
        ``rerun://``) with a host and a port in 1..65535 and no spaces or control characters.
    """
    from urllib.parse import urlsplit

    expected = "a Rerun URL such as rerun+http://127.0.0.1:9876/proxy"
    if not isinstance(url, str) or len(url) > 2048 or any(ord(c) <= 32 or ord(c) == 127 for c in url):
        raise ValueError(f"{expected} (at most 2048 characters, no spaces or control characters), "
                         f"got {str(url)[:80]!r}")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as err:
        raise ValueError(f"{expected} with a port in 1..65535, got {url[:80]!r} ({err})") from None
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ValueError(f"{expected}, got {url[:80]!r}")
    if port is None or not 0 < port < 65536:
        raise ValueError(f"{expected} with a port in 1..65535, got {url[:80]!r}")
    return url


# --------------------------------------------------------------------------------------- loading

def load(path: str | Path, cwd: str | Path | None = None) -> Config:
    """Load and validate the config file at ``path``; raises :class:`ConfigError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file: {err.strerror or err}") from err
    return loads(text, source=path, base_dir=path.resolve().parent, cwd=cwd)


def load_demo(cwd: str | Path | None = None) -> Config:
    """The demo configuration embedded in the package (two simulated arm nodes)."""
    text = demo_text()
    return loads(text, source=Path("<embedded demo.toml>"), base_dir=None, cwd=cwd)


def demo_text() -> str:
    """Text of the embedded demo configuration."""
    return resources.files("hmcs_daemon").joinpath("data", DEMO_RESOURCE).read_text(encoding="utf-8")


def loads(text: str, source: str | Path = "<string>", base_dir: str | Path | None = None,
          cwd: str | Path | None = None) -> Config:
    """Parse config ``text``; ``source`` names it in errors; ``base_dir`` resolves input paths."""
    src = str(source)
    check_toml_shape(text, src)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{src}: not valid TOML: {err}") from None
    except RecursionError:
        raise ConfigError(f"{src}: not valid TOML: tables or arrays nested too deeply") from None
    v = _Validator(src, Path(base_dir) if base_dir is not None else None, Path(cwd) if cwd else Path.cwd())
    return v.config(raw, Path(source) if base_dir is not None else None)


def _short(value: Any, limit: int = 80) -> Any:
    """``value`` for an error message: long strings and containers cut to ``limit`` characters."""
    if isinstance(value, str):
        return value if len(value) <= limit else value[:limit] + f"... ({len(value)} characters)"
    if isinstance(value, (list, dict)):
        try:
            text = repr(value)
        except RecursionError:
            text = f"<a deeply nested {type(value).__name__}>"
        return text if len(text) <= limit else text[:limit] + "..."
    return value


#: deepest nesting of arrays / inline tables, and the most parts of one dotted key, a config may have
MAX_TOML_DEPTH = 64
MAX_KEY_PARTS = 16
#: the largest config file, characters
MAX_CONFIG_CHARS = 16 * 1024 * 1024
_TOML_KEY = re.compile(r'^\s*(?:\[\[?([^\[\],=]*)\]\]?\s*$|([^\[\],=]+)=)')
_TOML_STRINGS = re.compile(r'"""[\s\S]*?"""|\'\'\'[\s\S]*?\'\'\'|"(?:\\.|[^"\\\n])*"|\'[^\'\n]*\'|#[^\n]*')


def check_toml_shape(text: str, source: str) -> None:
    """Refuse, before parsing, a text whose shape would make the TOML parser recurse or run for
    minutes (arrays nested thousands deep, a key of thousands of dotted parts).

    :raises ConfigError: naming the file and the line.
    """
    if len(text) > MAX_CONFIG_CHARS:
        raise ConfigError(f"{source}: {len(text)} characters; a config file has at most {MAX_CONFIG_CHARS}")
    bare = _TOML_STRINGS.sub('""', text)  # strings and comments hold no structure
    depth = 0
    for m in re.finditer(r"[\[\]{}]", bare):
        depth += 1 if m.group() in "[{" else -1
        if depth > MAX_TOML_DEPTH:
            line = bare.count("\n", 0, m.start()) + 1
            raise ConfigError(f"{source}: line {line}: not valid TOML for a config: arrays or tables nested more "
                              f"than {MAX_TOML_DEPTH} deep")
    for number, line in enumerate(bare.splitlines(), 1):
        m = _TOML_KEY.match(line)  # a table header or the key of a key = value line
        key = (m.group(1) or m.group(2)) if m else ""
        if key.count(".") >= MAX_KEY_PARTS:
            raise ConfigError(f"{source}: line {number}: a key of {key.count('.') + 1} dotted parts; "
                              f"at most {MAX_KEY_PARTS}")


class _Validator:
    def __init__(self, source: str, base_dir: Path | None, cwd: Path) -> None:
        self.source = source
        self.base_dir = base_dir
        self.cwd = cwd

    # ---- helpers
    def fail(self, key: str, expected: str, value: Any = ...) -> ConfigError:
        got = "" if value is ... else f", got {_short(value)!r}" if isinstance(value, str) else f", got {_short(value)}"
        return ConfigError(f"{self.source}: {key}: expected {expected}{got}")

    def table(self, raw: Any, key: str, allowed: tuple[str, ...]) -> dict:
        if not isinstance(raw, dict):
            raise self.fail(key or "top level", "a table", raw)
        for k in raw:
            if k not in allowed:
                # a key that extends a known one ("save_path") most likely means it
                close = [a for a in allowed if k.startswith(a) or a.startswith(k)]
                close = close or difflib.get_close_matches(k, allowed, n=1, cutoff=0.6)
                hint = f"; did you mean {close[0]!r}?" if close else f"; known keys: {', '.join(allowed)}"
                where = f"{key}.{k}" if key else k
                raise ConfigError(f"{self.source}: {where}: unknown key{hint}")
        return raw

    def string(self, raw: dict, key: str, path: str, default: Any = ..., nonempty: bool = True) -> Any:
        if key not in raw:
            if default is ...:
                raise self.fail(path, "a string (required key is missing)")
            return default
        val = raw[key]
        if not isinstance(val, str) or (nonempty and not val.strip()):
            raise self.fail(path, "a non-empty string" if nonempty else "a string", _short(val))
        if len(val) > MAX_STRING:
            raise self.fail(path, f"at most {MAX_STRING} characters", f"{len(val)} characters")
        if any(ord(c) < 32 and c != "\t" or ord(c) == 127 for c in val):
            raise self.fail(path, "text without control characters (NUL, newline)", _short(val))
        return val

    def integer(self, raw: dict, key: str, path: str, default: Any, choices=None, lo=None, hi=None) -> Any:
        if key not in raw:
            return default
        val = raw[key]
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.fail(path, "an integer", val)
        if choices is not None and val not in choices:
            raise self.fail(path, f"one of {', '.join(map(str, choices))}", val)
        if (lo is not None and val < lo) or (hi is not None and val > hi):
            raise self.fail(path, f"an integer in {lo}..{hi}", val)
        return val

    def number(self, raw: dict, key: str, path: str, default: float, positive: bool = True,
               lo: float | None = None, hi: float | None = None) -> float:
        if key not in raw:
            return default
        val = raw[key]
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
            raise self.fail(path, "a number", _short(val))
        if positive and val <= 0:
            raise self.fail(path, "a positive number", val)
        if (lo is not None and val < lo) or (hi is not None and val > hi):
            lo_s = "" if lo is None else f"{lo:g}"
            raise self.fail(path, f"a number in {lo_s}..{hi:g}" if hi is not None else f"a number >= {lo_s}", val)
        return float(val)

    def boolean(self, raw: dict, key: str, path: str, default: bool) -> bool:
        if key not in raw:
            return default
        val = raw[key]
        if not isinstance(val, bool):
            raise self.fail(path, "true or false", val)
        return val

    def input_path(self, value: str, path: str) -> Path:
        p = Path(value).expanduser()
        if not p.is_absolute():
            if self.base_dir is None:
                raise self.fail(path, "an absolute path (the embedded config has no folder)", value)
            p = self.base_dir / p
        return p

    def output_path(self, value: str) -> Path:
        p = Path(value).expanduser()
        return p if p.is_absolute() else self.cwd / p

    def output_folder(self, value: str, path: str) -> Path:
        """An output folder: refused when it names an existing file (or a folder inside one)."""
        p = self.output_path(value)
        blocker = next((q for q in (p, *p.parents) if q.exists() and not q.is_dir()), None)
        if blocker is not None:
            raise self.fail(path, f"a folder ({blocker} is a file)", value)
        return p

    # ---- sections
    def config(self, raw: dict, path: Path | None) -> Config:
        self.table(raw, "", ("title", "host_name", "nodes", "filter", "outputs", "daemon", "body", "bodies"))
        title = self.string(raw, "title", "title", default="", nonempty=False)
        host_name = self.string(raw, "host_name", "host_name", default="", nonempty=False)
        if host_name and not _HOST_RE.match(host_name):
            raise self.fail("host_name", "a name of letters, digits, '-' and '_'", host_name)
        if "nodes" not in raw:
            raise self.fail("nodes", "at least one [[nodes]] table (required key is missing)")
        nodes_raw = raw["nodes"]
        if not isinstance(nodes_raw, list) or not nodes_raw:
            raise self.fail("nodes", "a non-empty array of [[nodes]] tables", nodes_raw)
        nodes = tuple(self.node(n, f"nodes[{i}]") for i, n in enumerate(nodes_raw))
        self.check_nodes(nodes)
        if "body" in raw and "bodies" in raw:
            raise ConfigError(f"{self.source}: body: a config has either one [body] table or [[bodies]] "
                              f"tables, not both (move [body] into a [[bodies]] table with a name and nodes)")
        if "bodies" in raw:
            bodies = self.bodies(raw["bodies"], nodes)
        elif "body" in raw:
            bodies = (self.body(raw["body"], nodes, "body", list(range(len(nodes))), name=""),)
        else:
            bodies = ()
        return Config(
            path=path,
            nodes=nodes,
            filter=self.filter(raw.get("filter", {})),
            outputs=self.outputs(raw.get("outputs", {})),
            daemon=self.daemon(raw.get("daemon", {})),
            bodies=bodies,
            title=title,
            host_name=host_name,
        )

    def bodies(self, raw: Any, nodes: tuple[NodeConfig, ...]) -> tuple[BodyConfig, ...]:
        """``[[bodies]]``: each a name, a model and the node names it uses; a node is in one body at most,
        and a node that names a segment must be in one."""
        if not isinstance(raw, list) or not raw or not all(isinstance(b, dict) for b in raw):
            raise self.fail("bodies", "a non-empty array of [[bodies]] tables", raw)
        index = {n.name: i for i, n in enumerate(nodes)}
        names: dict[str, int] = {}
        owner: dict[str, int] = {}
        out = []
        for k, b in enumerate(raw):
            key = f"bodies[{k}]"
            self.table(b, key, _BODY_KEYS + ("name", "nodes"))
            name = self.string(b, "name", f"{key}.name")
            if not _NAME_RE.match(name):
                raise self.fail(f"{key}.name", "a subject name of letters, digits and underscores", name)
            if name in names:
                raise self.fail(f"{key}.name", f"a unique name (bodies[{names[name]}] is also {name!r})", name)
            names[name] = k
            listed = b.get("nodes")
            if listed is None:
                raise self.fail(f"{key}.nodes", "an array of the names of the nodes this body uses "
                                "(required key is missing)")
            if not isinstance(listed, list) or not listed:
                raise self.fail(f"{key}.nodes", "a non-empty array of node names", listed)
            idx = []
            for j, node in enumerate(listed):
                where = f"{key}.nodes[{j}]"
                if not isinstance(node, str) or node not in index:
                    raise self.fail(where, f"the name of a [[nodes]] table ({', '.join(index)})", node)
                if node in owner:
                    other = "this body" if owner[node] == k else f"bodies[{owner[node]}]"
                    raise self.fail(where, f"a node of one body only ({other} lists {node!r} too)", node)
                owner[node] = k
                idx.append(index[node])
            out.append(self.body(b, nodes, key, idx, name=name))
        for i, n in enumerate(nodes):
            if n.segment and n.name not in owner:
                raise self.fail(f"nodes[{i}].segment", f"a node listed in the nodes of one of the [[bodies]] "
                                f"({', '.join(names)}) when it names a segment", n.segment)
        return tuple(out)

    def body(self, raw: Any, nodes: tuple[NodeConfig, ...], key: str, members: list[int], name: str) -> BodyConfig:
        """One body table at ``key`` (``body`` or ``bodies[k]``); ``members`` are the indexes of the nodes
        it may use (``[body]``: every node; the ones naming a segment drive it)."""
        if key == "body":
            self.table(raw, key, _BODY_KEYS)
        m = self.string(raw, "model", f"{key}.model")
        # a bare name ("arm", "full_body") picks a template shipped with the package
        model: Path | str = m if _NAME_RE.match(m) else self.input_path(m, f"{key}.model")
        try:
            from hmcs_daemon.body.skeleton import load_body

            skeleton = load_body(model)
        except ImportError:
            skeleton = None
        except (ConfigError, ValueError, OSError) as err:
            raise ConfigError(f"{self.source}: {key}.model: {err}") from None
        if skeleton is not None:
            seg_names = skeleton.names
            for i in members:
                n = nodes[i]
                if n.segment and n.segment not in seg_names:
                    raise self.fail(f"nodes[{i}].segment", f"a segment of body {m!r} ({', '.join(seg_names)})",
                                    n.segment)
        if key != "body":
            # the tracker keys a body's orientations by segment: two nodes on one would overwrite each other
            seen: dict[str, int] = {}
            for j, i in enumerate(members):
                seg = nodes[i].segment
                if not seg:
                    raise self.fail(f"nodes[{i}].segment", f"the segment the node drives, since {key}.nodes[{j}] "
                                    f"lists it (required key is missing)")
                if seg in seen:
                    raise self.fail(f"nodes[{i}].segment", f"one node per segment of {key} (nodes[{seen[seg]}] "
                                    f"drives {seg!r} too)", seg)
                seen[seg] = i
        alignment = None
        if "alignment" in raw:
            alignment = self.input_path(self.string(raw, "alignment", f"{key}.alignment"), f"{key}.alignment")
            if not alignment.is_file():
                raise self.fail(f"{key}.alignment", "an existing alignment file", str(alignment))
        window = None
        if "align_window_s" in raw:
            w = raw["align_window_s"]
            if not (isinstance(w, list) and len(w) == 2 and all(isinstance(x, (int, float)) and
                                                                 not isinstance(x, bool) for x in w)
                    and 0 <= w[0] < w[1] <= MAX_SECONDS):
                raise self.fail(f"{key}.align_window_s",
                                f"[start, end] seconds with 0 <= start < end <= {MAX_SECONDS:g}", w)
            window = (float(w[0]), float(w[1]))
        pose = self.string(raw, "pose", f"{key}.pose", default="npose")
        if pose not in ("npose", "tpose"):
            raise self.fail(f"{key}.pose", "\"npose\" or \"tpose\"", pose)
        forward = self.string(raw, "forward", f"{key}.forward", default="+x")
        if forward not in ("+x", "-x", "+y", "-y"):
            raise self.fail(f"{key}.forward", "one of \"+x\", \"-x\", \"+y\", \"-y\"", forward)
        yaw = None
        if "subject_yaw_deg" in raw:
            yaw = self.number(raw, "subject_yaw_deg", f"{key}.subject_yaw_deg", 0.0, positive=False,
                              lo=-360.0, hi=360.0)
        used = tuple(nodes[i].name for i in members if key != "body" or nodes[i].segment)
        return BodyConfig(model=model, alignment=alignment, name=name, nodes=used, align_window_s=window,
                          pose=pose, forward=forward, subject_yaw_deg=yaw)

    def node(self, raw: Any, key: str) -> NodeConfig:
        self.table(raw, key, ("name", "transport", "format", "node_id", "segment", "calibration",
                              "axis_remap", "ranges", "track_gyro_bias"))
        name = self.string(raw, "name", f"{key}.name")
        if len(name) > MAX_NAME:
            raise self.fail(f"{key}.name", f"a name of at most {MAX_NAME} characters", name)
        if not _NAME_RE.match(name):
            raise self.fail(f"{key}.name", "a name of letters, digits and underscores", name)
        transport = self.string(raw, "transport", f"{key}.transport")
        self.check_transport(transport, f"{key}.transport")
        fmt = self.string(raw, "format", f"{key}.format", default="hmcs")
        if fmt not in KNOWN_FORMATS:
            raise self.fail(f"{key}.format", f"one of {', '.join(KNOWN_FORMATS)}", fmt)
        node_id = self.integer(raw, "node_id", f"{key}.node_id", None, lo=0, hi=255)
        segment = self.string(raw, "segment", f"{key}.segment", default="", nonempty=False)
        if segment and not _NAME_RE.match(segment):
            raise self.fail(f"{key}.segment", "a segment name of letters, digits and underscores", segment)
        calibration = None
        if "calibration" in raw:
            calibration = self.input_path(self.string(raw, "calibration", f"{key}.calibration"),
                                          f"{key}.calibration")
            if calibration.exists() and not calibration.is_file():
                raise self.fail(f"{key}.calibration", "a calibration file, not a folder", str(calibration))
            if not calibration.exists():
                # not an error yet: `hmcs calibrate --config` writes this file for the first time; a
                # run that needs it refuses to start (hmcs_daemon.cli.run.check_calibration_files)
                log.warning("%s: %s.calibration: %s does not exist yet; make it with `hmcs calibrate ... "
                            "--node %s --config %s` before running", self.source, key, calibration, name,
                            self.source)
        axis_remap = None
        if "axis_remap" in raw:
            axis_remap = self.string(raw, "axis_remap", f"{key}.axis_remap")
            self.check_axis_remap(axis_remap, f"{key}.axis_remap")
        ranges = self.ranges(raw.get("ranges", {}), f"{key}.ranges")
        track = self.boolean(raw, "track_gyro_bias", f"{key}.track_gyro_bias", False)
        return NodeConfig(name=name, transport=transport, format=fmt, node_id=node_id, segment=segment,
                          calibration=calibration, axis_remap=axis_remap, ranges=ranges, track_gyro_bias=track)

    def check_transport(self, url: str, key: str) -> None:
        """Simulated nodes here; every other URL by its transport's own parser (one source of rules)."""
        if url.startswith("sim://"):
            if not re.match(r"^sim://[A-Za-z0-9_]+(\?.*)?$", url):
                raise self.fail(key, "sim://NAME[?scenario=...] with NAME a simulated node", url[:200])
            return
        from drivers.transports import check_url

        try:
            check_url(url)
        except ValueError as err:
            raise ConfigError(f"{self.source}: {key}: {err}") from None

    def check_axis_remap(self, text: str, key: str) -> None:
        try:
            AxisRemap(text)
        except ValueError as err:
            raise self.fail(key, f"three signed axes naming x, y and z once each, such as \"x,-y,-z\" ({err})",
                            text) from None

    def check_nodes(self, nodes: tuple[NodeConfig, ...]) -> None:
        seen: dict[str, int] = {}
        for i, n in enumerate(nodes):
            if n.name in seen:
                raise self.fail(f"nodes[{i}].name", f"a unique name (nodes[{seen[n.name]}] is also {n.name!r})",
                                n.name)
            seen[n.name] = i
        by_link: dict[str, list[int]] = {}
        for i, n in enumerate(nodes):
            if not n.simulated:  # each simulated node is served on its own pty
                by_link.setdefault(n.transport, []).append(i)
        for url, idx in by_link.items():
            if len(idx) < 2:
                continue
            ids: dict[int, int] = {}
            for i in idx:
                n = nodes[i]
                if n.node_id is None:
                    raise self.fail(f"nodes[{i}].node_id", f"a node id: several nodes share transport {url!r}")
                if n.node_id in ids:
                    raise self.fail(f"nodes[{i}].node_id", f"an id unique on transport {url!r} "
                                    f"(nodes[{ids[n.node_id]}] has it too)", n.node_id)
                ids[n.node_id] = i
                if n.format != nodes[idx[0]].format:
                    raise self.fail(f"nodes[{i}].format", f"the same format as nodes[{idx[0]}], "
                                    f"which shares transport {url!r}", n.format)

    def ranges(self, raw: Any, key: str) -> Ranges:
        self.table(raw, key, ("gyro_dps", "accel_g", "mag_gain"))
        return Ranges(
            gyro_dps=self.integer(raw, "gyro_dps", f"{key}.gyro_dps", 2000, choices=GYRO_RANGES_DPS),
            accel_g=self.integer(raw, "accel_g", f"{key}.accel_g", 16, choices=ACCEL_RANGES_G),
            mag_gain=self.integer(raw, "mag_gain", f"{key}.mag_gain", 1, lo=0, hi=7),
        )

    def filter(self, raw: Any) -> FilterConfig:
        self.table(raw, "filter", ("name", "sample_rate", "params"))
        name = self.string(raw, "name", "filter.name", default=FilterConfig().name)
        from hmcs_daemon.fusion.base import available

        if name not in available():
            raise self.fail("filter.name", f"one of {', '.join(available())}", name)
        rate = self.number(raw, "sample_rate", "filter.sample_rate", FilterConfig().sample_rate, hi=MAX_SAMPLE_RATE)
        params = raw.get("params", {})
        if not isinstance(params, dict):
            raise self.fail("filter.params", "a table of filter parameters", params)
        for k, val in params.items():
            if isinstance(val, dict):
                raise self.fail(f"filter.params.{k}", "a number, boolean, string or array", val)
        self.check_filter_params(name, rate, params)
        return FilterConfig(name=name, sample_rate=rate, params=dict(params))

    def check_filter_params(self, name: str, rate: float, params: dict) -> None:
        """Let the filter itself judge its parameters, so this file never duplicates its rules."""
        from hmcs_daemon.fusion import base

        try:
            cls = base.filter_class(name)
        except ImportError:
            return  # the filter module is not importable here; it fails loudly when the run starts
        try:
            cls(sample_rate=rate, **params)
        except (TypeError, ValueError, ArithmeticError, RecursionError) as err:
            raise ConfigError(f"{self.source}: filter.params: {_short(str(err), 300)}") from None

    def outputs(self, raw: Any) -> OutputsConfig:
        self.table(raw, "outputs", ("rerun", "csv", "recorder", "lsl", "export", "vmc"))
        rr = self.table(raw.get("rerun", {}), "outputs.rerun", ("mode", "connect", "save", "serve_port",
                                                                 "diagnostics_every", "recording_id",
                                                                 "file_manifest"))
        mode = self.string(rr, "mode", "outputs.rerun.mode", default="auto")
        if mode not in RERUN_MODES:
            raise self.fail("outputs.rerun.mode", f"one of {', '.join(RERUN_MODES)}", mode)
        connect = self.string(rr, "connect", "outputs.rerun.connect", default="", nonempty=False)
        if mode == "connect" and not connect:
            raise self.fail("outputs.rerun.connect", "a gRPC URL such as "
                            "\"rerun+http://127.0.0.1:9876/proxy\" when mode is \"connect\"")
        if connect:
            try:
                check_connect_url(connect)
            except ValueError as err:
                raise ConfigError(f"{self.source}: outputs.rerun.connect: {err}") from None
        save = None
        if "save" in rr:
            s = self.string(rr, "save", "outputs.rerun.save")
            if not s.endswith(".rrd"):
                raise self.fail("outputs.rerun.save", "a file name ending in .rrd", s)
            save = self.output_path(s)
            if save.is_dir():
                raise self.fail("outputs.rerun.save", "a file name, not a folder", s)
        if mode == "save" and save is None:
            raise self.fail("outputs.rerun.save", "an .rrd path when mode is \"save\"")
        port = self.integer(rr, "serve_port", "outputs.rerun.serve_port", 9876, lo=1, hi=65535)
        every = self.integer(rr, "diagnostics_every", "outputs.rerun.diagnostics_every", 2, lo=1, hi=10_000)
        recording_id = self.string(rr, "recording_id", "outputs.rerun.recording_id", default="")
        lsl = self.table(raw.get("lsl", {}), "outputs.lsl", ("enabled", "samples"))
        csv_raw = self.table(raw.get("csv", {}), "outputs.csv", ("dir",))
        csv_dir = None
        if "dir" in csv_raw:
            csv_dir = self.output_folder(self.string(csv_raw, "dir", "outputs.csv.dir"), "outputs.csv.dir")
        rec = self.table(raw.get("recorder", {}), "outputs.recorder", ("enabled", "dir"))
        rec_dir = self.output_folder(self.string(rec, "dir", "outputs.recorder.dir", default="recordings"),
                                     "outputs.recorder.dir")
        return OutputsConfig(
            rerun=RerunConfig(mode=mode, connect=connect, save=save, serve_port=port, diagnostics_every=every,
                              recording_id=recording_id,
                              file_manifest=self.boolean(rr, "file_manifest", "outputs.rerun.file_manifest", False)),
            csv=CsvConfig(dir=csv_dir),
            recorder=RecorderConfig(enabled=self.boolean(rec, "enabled", "outputs.recorder.enabled", False),
                                    dir=rec_dir),
            lsl=LslConfig(enabled=self.boolean(lsl, "enabled", "outputs.lsl.enabled", False),
                          samples=self.boolean(lsl, "samples", "outputs.lsl.samples", False)),
            export=parse_export(self, raw.get("export", {})),
            vmc=parse_vmc(self, raw.get("vmc", {})),
        )

    def daemon(self, raw: Any) -> DaemonConfig:
        """``[daemon]``; every default is the one :class:`DaemonConfig` declares."""
        df = DaemonConfig()
        self.table(raw, "daemon", DAEMON_KEYS)
        seconds = {}
        for key in ("watchdog_s", "backoff_initial_s", "backoff_max_s", "gap_reset_s", "status_period_s"):
            # a status line redrawn more often than 20 times a second would only burn CPU
            lo = 0.05 if key == "status_period_s" else None
            val = self.number(raw, key, f"daemon.{key}", getattr(df, key), lo=lo)
            if val > MAX_SECONDS:  # 1e308 s would overflow the timers that use it
                raise self.fail(f"daemon.{key}", f"at most {MAX_SECONDS:g} seconds", raw[key])
            seconds[key] = val
        d = DaemonConfig(
            queue_size=self.integer(raw, "queue_size", "daemon.queue_size", df.queue_size, lo=1, hi=1_000_000),
            fusion_threads=self.integer(raw, "fusion_threads", "daemon.fusion_threads", df.fusion_threads,
                                        lo=1, hi=256),
            shared_io=self.boolean(raw, "shared_io", "daemon.shared_io", df.shared_io),
            warm_reset=self.boolean(raw, "warm_reset", "daemon.warm_reset", df.warm_reset),
            # the supervisor takes 0..0.1 s: a longer wait would add more latency than it saves CPU
            read_pass_s=self.number(raw, "read_pass_s", "daemon.read_pass_s", df.read_pass_s, positive=False,
                                    lo=0.0, hi=0.1),
            **seconds,
        )
        if d.backoff_max_s < d.backoff_initial_s:
            raise self.fail("daemon.backoff_max_s", f"a number >= daemon.backoff_initial_s "
                            f"({d.backoff_initial_s})", d.backoff_max_s)
        return d
