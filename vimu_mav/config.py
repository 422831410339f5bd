"""Configuration: one TOML file -> frozen dataclasses, validated at start.

Defaults live in one place: the field defaults of the dataclasses below. Each field's ``metadata`` carries
what the validator and the reference table in ``docs/deploy.md`` need:

* ``range`` (lo, hi), inclusive, for numbers (element-wise for arrays of numbers),
* ``choices`` for strings,
* ``unit`` and ``doc`` for the reference table (:func:`render_reference`),
* ``check`` a callable ``value -> None`` raising ``ValueError("accepted: …")`` for values with a grammar
  (rotations, endpoint URLs).

A field without a default is required. An unknown key, a wrong type or an out-of-range value raises
:class:`ConfigError` naming the file, the dotted key (``fusion.readmit_s``, ``imu[1].rotation``) and what
is accepted, with a "did you mean" for near-miss keys.

The algorithms' tunables are not repeated here: ``[estimator]`` (next to ``method``), ``[fusion]``,
``[navigation]`` (next to ``dead_reckoning``) and ``[mavlink.rates]`` are validated against the Params
dataclasses of the modules that use them (``TUNABLES``: ``ahrs.QuatParams`` / ``PaperParams`` /
``ChipParams``, ``fusion.FusionParams``, ``nav.NavParams``, ``mavlink.Rates``) with the same generic rules:
names and types from :func:`dataclasses.fields`, ranges from field metadata when present (else
``TUNABLES_META``), units from the field names, and the class's own ``__post_init__`` checks.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib.resources
import logging
import math
import os
import sys
import tomllib
import types
import typing
from dataclasses import MISSING, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from .rotations import rotation_matrix

logger = logging.getLogger(__name__)

__all__ = [
    "ConfigError", "Config", "SourceConfig", "ImuConfig", "EstimatorConfig", "NavigationConfig",
    "MavlinkConfig", "TlogConfig", "ServiceConfig", "ReplayConfig", "load_config", "parse_config", "apply_overrides",
    "render_reference", "reference_keys", "update_reference", "state_directory", "mavlink_identity",
    "odometry_config", "main_check_config", "DEFAULT_CONFIG_NAME", "TUNABLES", "TUNABLES_META",
]

DEFAULT_CONFIG_NAME = "sim.toml"   # vimu_mav/data/sim.toml, the embedded default (same as config/sim.toml)


class ConfigError(ValueError):
    """A configuration problem: ``str()`` is ``"FILE: KEY: what is wrong; accepted: …"``."""

    def __init__(self, file: str, key: str = "", message: str = "") -> None:
        self.file = file
        self.key = key
        self.message = message
        if not key and not message:        # ConfigError("whole text") also works
            super().__init__(file)
        else:
            super().__init__(f"{file}: {key}: {message}" if key else f"{file}: {message}")


# ------------------------------------------------------------------------------------- value checks

COMPANION_COMPID = 200                    # MAV_COMP_ID_IMU
COMPANION_COMPIDS = (*range(191, 195), *range(200, 203))   # ONBOARD_COMPUTER(2-4), IMU(_2,_3)

ENDPOINT_SCHEMES = ("udpout", "udpin", "udp", "tcp", "tcpin", "serial")
_ENDPOINT_GRAMMAR = ("udpout:HOST:PORT (send to), udpin:ADDR:PORT or udp:ADDR:PORT (listen), tcp:HOST:PORT "
                     "(connect), tcpin:ADDR:PORT (listen), serial:DEVICE:BAUD; optionally ?sign=KEYFILE")
_ENDPOINT_OPTIONS = ("sign", "link_id", "unsigned")


def _check_endpoint(url: str) -> None:
    """The grammar of :func:`vimu_mav.endpoints.open_endpoint`, checked without opening anything."""
    base, _, query = url.partition("?")
    for item in filter(None, query.split("&")):
        k, eq, v = item.partition("=")
        if k not in _ENDPOINT_OPTIONS or not eq:
            raise ValueError(f"{url!r}: option {item!r}; accepted options: sign=KEYFILE, link_id=N, unsigned=0|1")
        if k == "sign" and not Path(v).expanduser().is_file():
            raise ValueError(f"{url!r}: signing key file not found: {v}")
    scheme, sep, rest = base.partition(":")
    if not sep or scheme.lower() not in ENDPOINT_SCHEMES:
        raise ValueError(f"{url!r} is not an endpoint URL; accepted: {_ENDPOINT_GRAMMAR}")
    if scheme.lower() == "serial":
        dev, _, baud = rest.rpartition(":")
        if not dev or not baud.isdigit():
            dev, baud = rest, ""
        if not dev:
            raise ValueError(f"{url!r}: missing device; accepted: serial:DEVICE:BAUD")
        if baud and not 1200 <= int(baud) <= 4_000_000:
            raise ValueError(f"{url!r}: baud {baud} is not in [1200, 4000000]")
        return
    host, _, port = rest.rpartition(":")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{url!r}: accepted: {scheme}:HOST:PORT with PORT in [1, 65535]")


def _check_endpoints(urls: tuple[str, ...]) -> None:
    for i, u in enumerate(urls):
        try:
            _check_endpoint(u)
        except ValueError as exc:
            raise ValueError(f"element {i}: {exc}") from None
    dup = sorted({u for u in urls if urls.count(u) > 1})
    if dup:
        raise ValueError(f"duplicate endpoint(s) {', '.join(dup)}")


def _check_source(url: str) -> None:
    """The grammar of :func:`vimu_mav.sources.open_source`, checked without opening anything."""
    from . import sources
    grammar = " ".join(sources.ACCEPTED.split())
    if not url.strip():
        raise ValueError(f"empty; accepted: {grammar}")
    try:
        scheme = sources.scheme_of(url)
        if scheme == "sim":
            from .motion import SCENARIOS
            scenario, _ = sources._parse_sim(url)
            if scenario not in SCENARIOS:
                raise ValueError(f"unknown sim scenario {scenario!r}; accepted: {', '.join(SCENARIOS)}")
        elif scheme == "serial":
            sources._split_serial(url)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if "accepted" in msg else f"{msg}; accepted: {grammar}") from None


# ------------------------------------------------------------------------------------- sections

def _f(default: Any = MISSING, *, doc: str, unit: str = "", range: tuple[float, float] | None = None,
       choices: tuple[str, ...] | None = None, check: Callable[[Any], Any] | None = None) -> Any:
    """A field with its default and the metadata the validator and the reference table read."""
    md: dict[str, Any] = {"doc": doc, "unit": unit}
    if range is not None:
        md["range"] = range
    if choices is not None:
        md["choices"] = choices
    if check is not None:
        md["check"] = check
    return field(default=default, metadata=md)


@dataclass(frozen=True)
class SourceConfig:
    """``[source]``: where the board's bytes come from, and how a lost link is retried."""

    url: str = _f(doc="board link: /dev/vimu-board, serial:/dev/ttyACM0?baud=N, can://IFACE/CHANNEL, "
                      "sim://SCENARIO?…, or a capture file (grammar: vimu_mav.sources)", check=_check_source)
    baud: int = _f(921600, unit="baud", range=(1200, 4_000_000),
                   doc="serial speed when the URL gives none (921600 LaunchPad ICDI, 1000000 direct UART)")
    reopen_backoff_s: float = _f(0.5, unit="s", range=(0.05, 60.0),
                                 doc="first delay before reopening a vanished source; doubles per failure")
    reopen_backoff_max_s: float = _f(10.0, unit="s", range=(0.1, 600.0),
                                     doc="ceiling of the reopen delay")


@dataclass(frozen=True)
class ImuConfig:
    """``[[imu]]``: one BNO055 on the board (index = the board protocol's ``src``)."""

    index: int = _f(doc="IMU index on the board (protocol src); HIGHRES_IMU.id is index + 1", range=(0, 7))
    rotation: str | tuple[tuple[float, float, float], tuple[float, float, float],
                          tuple[float, float, float]] = _f(
        "NONE", check=rotation_matrix,
        doc="mounting, sensor axes -> body FRD: an ArduPilot rotation name (ROLL_180_YAW_90 …) or a "
            "3x3 rotation matrix R_bs [[…],[…],[…]]")
    lever_arm_m: tuple[float, float, float] = _f((0.0, 0.0, 0.0), unit="m", range=(-10.0, 10.0),
                                                doc="position of the IMU from the reference point, body FRD")
    calibration: str = _f("", doc="calibration file from `vimu-mav calibrate` (relative to this config "
                                  "file); empty: none")
    enabled: bool = _f(True, doc="false: the IMU's samples are ignored (a known-bad sensor)")

    @property
    def matrix(self):
        """``R_bs`` (3x3 numpy array): ``v_body = R_bs @ v_sensor``."""
        return rotation_matrix(self.rotation if isinstance(self.rotation, str) else
                               [list(r) for r in self.rotation])


#: name -> (module, class) of the Params dataclass a table is validated against (fields, types, and
#: ranges from field metadata when present); resolved lazily by :func:`_tunables_class`.
TUNABLES: dict[str, tuple[str, str]] = {
    "quaternion": ("vimu_mav.ahrs", "QuatParams"),
    "paper": ("vimu_mav.ahrs", "PaperParams"),
    "chip": ("vimu_mav.ahrs", "ChipParams"),
    "fusion": ("vimu_mav.fusion", "FusionParams"),
    "navigation": ("vimu_mav.nav", "NavParams"),
    "rates": ("vimu_mav.mavlink", "Rates"),
}
#: metadata for the fields of a Params class that carries none itself (same keys as field metadata)
TUNABLES_META: dict[str, dict[str, Any]] = {
    "rates": {"range": (0.0, 400.0), "unit": "Hz",
              "doc": "stream rate on sample time; 0: off (the MAV_R_* parameter's default)"},
}


def _tunables_class(name: str) -> type:
    mod, cls = TUNABLES[name]
    return getattr(importlib.import_module(mod), cls)


@dataclass(frozen=True)
class EstimatorConfig:
    """``[estimator]``: the per-IMU attitude filter; other keys of the table are its tunables."""

    method: str = _f("quaternion", choices=("quaternion", "paper", "chip"),
                     doc="quaternion: the default filter; paper: the paper's complementary filter; "
                         "chip: the BNO055's NDOF quaternion (needs IMU_FULL frames)")
    tau_acc_scaling: bool = _f(True, doc="quaternion: the estimator on the virtual IMU runs tau_acc_s x "
                                         "sqrt(N_eff), N_eff the number of equal IMUs its weights average "
                                         "(its gyro holds the inclination longer); one IMU alone and the "
                                         "lanes keep tau_acc_s; false: tau_acc_s for all")
    tau_acc_manoeuvre_mps2: float = _f(0.3, unit="m/s²", range=(0.0, 20.0),
                                       doc="with tau_acc_scaling: N_eff counts only as far as the vehicle "
                                           "manoeuvres, 1 + (N_eff - 1) A / (A + a0²), A the mean square of "
                                           "the horizontal linear acceleration over tau_acc_s, a0 this; in "
                                           "hover the longer time constant would only turn the averaged "
                                           "gyro bias into the same tilt; 0: all of N_eff at all times")
    params: Any = field(default=None, metadata={"doc": "tunables of the method", "selector": "method",
                                                "flat": True})

    def __post_init__(self) -> None:
        if self.params is None:
            object.__setattr__(self, "params", _tunables_class(self.method)())


@dataclass(frozen=True)
class NavigationConfig:
    """``[navigation]``: velocity/position output; the other keys of the table are ``nav.NavParams``
    (ZUPT detector, covariance model)."""

    dead_reckoning: bool = _f(False, doc="ODOMETRY carries the integrated velocity and position (drifts "
                                         "between zero-velocity updates); false: NaN, attitude only")
    params: Any = field(default=None, metadata={"doc": "NavParams", "tunables": "navigation", "flat": True})

    def __post_init__(self) -> None:
        if self.params is None:
            object.__setattr__(self, "params", _tunables_class("navigation")())


@dataclass(frozen=True)
class MavlinkConfig:
    """``[mavlink]``: identity, endpoints, signing. Write ``endpoints`` before ``[mavlink.rates]``."""

    mode: str = _f("standalone", choices=("standalone", "autopilot"),
                   doc="standalone: present a vehicle to a GCS (component 1, vehicle MAV_TYPE); autopilot: "
                       "a companion component of the autopilot's system")
    sysid: int = _f(1, range=(0, 255), doc="MAVLink system id; autopilot mode: the autopilot's SYSID, or 0 "
                                           "to adopt it from the autopilot's HEARTBEAT")
    compid: int = _f(0, range=(0, 255), doc="component id; 0: 1 in standalone, 200 (MAV_COMP_ID_IMU) in "
                                            "autopilot mode, where 191-194 or 200-202 are accepted")
    target: str = _f("ardupilot", choices=("ardupilot", "px4"),
                     doc="autopilot mode: which autopilot's ODOMETRY conventions to follow")
    signing_key: str = _f("", doc="MAVLink 2 signing key file for every endpoint (32 raw bytes, 64 hex "
                                  "digits, or a passphrase as MAVProxy hashes it), relative to this config "
                                  "file; empty: unsigned")
    endpoints: tuple[str, ...] = _f(("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14551"),
                                    check=_check_endpoints,
                                    doc="MAVLink endpoints (routed, no echo); 14551 on loopback serves "
                                        "`vimu-mav status`")
    rates: Any = field(default=None, metadata={"doc": "output rates", "tunables": "rates", "flat": False})

    def __post_init__(self) -> None:
        if self.rates is None:
            object.__setattr__(self, "rates", _tunables_class("rates")())

    @property
    def component_id(self) -> int:
        """The component id in force (``compid``, or the mode's default when it is 0)."""
        if self.compid:
            return self.compid
        return 1 if self.mode == "standalone" else COMPANION_COMPID


@dataclass(frozen=True)
class TlogConfig:
    """``[tlog]``: recording of everything sent and received (and the raw board samples)."""

    path: str = _f("", doc="empty: no recording; a name ending .tlog: that file; otherwise a directory "
                           "for timestamped files. Relative: under $STATE_DIRECTORY (else the cwd)")
    rotate_mb: float = _f(64.0, unit="MB", range=(0.0, 100_000.0), doc="start a new file past this size; 0: never")
    rotate_s: float = _f(3600.0, unit="s", range=(0.0, 7 * 86400.0),
                         doc="start a new file after this long; 0: never")
    record_raw: bool = _f(True, doc="record the raw board samples too (what replay needs)")


@dataclass(frozen=True)
class ServiceConfig:
    """``[service]``: systemd integration and persisted state."""

    watchdog: bool = _f(True, doc="pet the systemd watchdog (WatchdogSec) while the pipeline makes progress")
    status_interval_s: float = _f(5.0, unit="s", range=(0.5, 600.0),
                                  doc="sd_notify STATUS= text and the periodic counter log line")
    param_file: str = _f("params.json", doc="persisted MAVLink parameters; relative: under "
                                            "$STATE_DIRECTORY (else the cwd)")
    resume_file: str = _f("resume.bin", doc="the estimators' gyro biases, saved for a process restarted on "
                                            "the same board boot (resume.py); relative: under "
                                            "$STATE_DIRECTORY (else the cwd); empty: off")
    resume_period_s: float = _f(10.0, unit="s", range=(1.0, 600.0), doc="how often the resume file is saved")
    resume_max_age_s: float = _f(600.0, unit="s", range=(0.0, 86400.0),
                                 doc="an older resume file is not taken over (its biases drifted with temperature)")
    batch: bool = _f(True, doc="a tty board: sleep until just after the frame closing the next epoch with "
                               "an output arrives, and read it with the frames before it in one go (service.py)")
    max_sleep_s: float = _f(0.02, unit="s", range=(0.001, 0.1),
                            doc="longest sleep of the batched loop (housekeeping, watchdog, kernel buffer)")


@dataclass(frozen=True)
class ReplayConfig:
    """``[replay]``: ``vimu-mav replay`` of a third-party autopilot tlog (IMU telemetry at a few Hz)."""

    autopilot_tau_acc_s: float = _f(
        3.0, unit="s", range=(0.0, 60.0),
        doc="the quaternion estimator's tau_acc_s on an autopilot tlog, whose IMU messages are snapshots "
            "at a few Hz, not mean rates over the period, so the gyro integrates poorly between them; "
            "0: the [estimator] value")


@dataclass(frozen=True)
class Config:
    """The whole configuration. ``file`` is the path it was read from (``<embedded sim.toml>`` for the
    default)."""

    source: SourceConfig = field(default_factory=SourceConfig, metadata={"doc": "[source]"})
    imu: tuple[ImuConfig, ...] = field(default=(), metadata={
        "doc": "[[imu]]: one table per IMU; IMUs 0 .. the highest index listed are fused (0 and 1 without "
               "tables), one without a table with the defaults"})
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig, metadata={"doc": "[estimator]"})
    fusion: Any = field(default=None, metadata={"doc": "[fusion]: fusion.FusionParams", "tunables": "fusion"})
    navigation: NavigationConfig = field(default_factory=NavigationConfig, metadata={"doc": "[navigation]"})
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig, metadata={"doc": "[mavlink]"})
    tlog: TlogConfig = field(default_factory=TlogConfig, metadata={"doc": "[tlog]"})
    service: ServiceConfig = field(default_factory=ServiceConfig, metadata={"doc": "[service]"})
    replay: ReplayConfig = field(default_factory=ReplayConfig, metadata={"doc": "[replay]"})
    file: str = field(default="", metadata={"internal": True})

    def __post_init__(self) -> None:
        if self.fusion is None:
            object.__setattr__(self, "fusion", _tunables_class("fusion")())

    def imu_config(self, index: int) -> ImuConfig:
        """The ``[[imu]]`` table of IMU ``index``, or the defaults for an IMU the file does not list."""
        for c in self.imu:
            if c.index == index:
                return c
        return ImuConfig(index=index)

    def state_path(self, p: str) -> Path:
        """An output path (tlog, param file): absolute as given, else under :func:`state_directory`."""
        q = Path(p).expanduser()
        return q if q.is_absolute() else state_directory() / q


def state_directory() -> Path:
    """``$STATE_DIRECTORY`` (systemd StateDirectory=, first entry) or the current directory."""
    sd = os.environ.get("STATE_DIRECTORY", "")
    return Path(sd.split(":")[0]) if sd else Path.cwd()


# ------------------------------------------------------------------------------------- the validator

def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str or tp is Path:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_plural(args[0])}"
        if all(a == args[0] for a in args):
            return f"an array of {len(args)} {_plural(args[0])}"
        return f"an array of {len(args)} items"
    if _is_dataclass_type(tp):
        return "a table"
    return getattr(tp, "__name__", str(tp))


def _plural(tp: Any) -> str:
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        return f"arrays of {len(args)} {_plural(args[0])}"
    return {bool: "booleans", int: "integers", float: "numbers", str: "strings"}.get(
        tp, "tables" if _is_dataclass_type(tp) else _describe(tp))


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return f"{v:.1f}"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):
        return "a table"
    return str(v)


class _Ctx:
    """Where the values come from (for messages and for resolving relative input paths)."""

    def __init__(self, file: str, base_dir: Path) -> None:
        self.file = file
        self.base_dir = base_dir

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.file, key, message)


def _coerce(value: Any, tp: Any, key: str, ctx: _Ctx) -> Any:
    """``value`` (as tomllib returns it) converted to ``tp``, or a ConfigError naming ``key``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        arms = [a for a in args if a is not type(None)]
        errors = []
        for a in arms:
            try:
                return _coerce(value, a, key, ctx)
            except ConfigError as exc:
                errors.append(exc)
        raise ctx.error(key, f"expected {_describe(tp)}, got {_fmt(value)}")
    if origin is Literal:
        if value in args:
            return value
        raise ctx.error(key, f"{_fmt(value)} is not accepted; accepted: {', '.join(_fmt(a) for a in args)}")
    if _is_dataclass_type(tp):
        if not isinstance(value, dict):
            raise ctx.error(key, f"expected a table, got {_fmt(value)}")
        return _build(tp, value, key, ctx)
    if origin is tuple:
        if not isinstance(value, list):
            raise ctx.error(key, f"expected {_describe(tp)}, got {_fmt(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]", ctx) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ctx.error(key, f"expected {_describe(tp)}, got {len(value)} item(s)")
        return tuple(_coerce(v, a, f"{key}[{i}]", ctx) for i, (v, a) in enumerate(zip(value, args)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ctx.error(key, f"expected true or false, got {_fmt(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            raise ctx.error(key, f"expected an integer, got {_fmt(value)} (write it without the '.0')")
        raise ctx.error(key, f"expected an integer, got {_fmt(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ctx.error(key, f"expected a finite number, got {value}")
            return float(value)
        raise ctx.error(key, f"expected a number, got {_fmt(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ctx.error(key, f"expected a string, got {_fmt(value)}")
    if tp is Path:
        if isinstance(value, str):
            return Path(value)
        raise ctx.error(key, f"expected a string (a path), got {_fmt(value)}")
    raise ctx.error(key, f"cannot be set from a config file (type {_describe(tp)})")


def _accepted(md: Any, tp: Any, unit: bool = True) -> str:
    """What a field accepts, from its type and (effective) metadata."""
    parts = [_describe(tp)]
    if "range" in md:
        lo, hi = md["range"]
        parts.append(f"in [{lo}, {hi}]" + (f" {md['unit']}" if unit and md.get("unit") else ""))
    elif unit and md.get("unit"):
        parts.append(md["unit"])
    if "choices" in md:
        parts = ["one of " + ", ".join(f'"{c}"' for c in md["choices"])]
    return " ".join(parts)


def _numbers(tp: Any) -> bool:
    """True for float/int fields and tuples of them (where a range applies)."""
    if tp in (int, float):
        return True
    return typing.get_origin(tp) is tuple and all(a in (int, float, Ellipsis) for a in typing.get_args(tp))


#: unit of a field without ``unit`` metadata, from its name's suffix (the package names units in names)
UNIT_SUFFIXES = (("_rads", "rad/s"), ("_mps2", "m/s²"), ("_mps", "m/s"), ("_ut", "µT"), ("_rad", "rad"),
                 ("_deg", "°"), ("_hz", "Hz"), ("_us", "µs"), ("_ms", "ms"), ("_s", "s"), ("_m", "m"))


def _meta(f: dataclasses.Field, tp: Any, fallback: dict[str, Any]) -> dict[str, Any]:
    """The field's metadata over the section's fallback (a fallback range only for numeric fields) over
    a unit read from the field's name."""
    md: dict[str, Any] = {}
    if _numbers(tp):
        md["unit"] = next((u for suffix, u in UNIT_SUFFIXES if f.name.endswith(suffix)), "")
    md.update({k: v for k, v in fallback.items() if k != "range" or _numbers(tp)} if fallback else {})
    md.update(f.metadata)
    return md


def _check_field(md: Any, tp: Any, value: Any, key: str, ctx: _Ctx) -> None:
    if "range" in md:
        lo, hi = md["range"]
        items = value if isinstance(value, tuple) else (value,)
        for i, v in enumerate(items):
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not lo <= v <= hi:
                where = f"{key}[{i}]" if isinstance(value, tuple) else key
                raise ctx.error(where, f"{_fmt(v)} is out of range; accepted: {_accepted(md, tp)}")
    if "choices" in md:
        items = value if isinstance(value, tuple) else (value,)
        for v in items:
            if v not in md["choices"]:
                hint = difflib.get_close_matches(str(v), md["choices"], n=1)
                dym = f" (did you mean \"{hint[0]}\"?)" if hint else ""
                raise ctx.error(key, f"{_fmt(v)} is not accepted{dym}; accepted: {_accepted(md, tp)}")
    if "check" in md:
        try:
            md["check"](value)
        except ValueError as exc:
            raise ctx.error(key, str(exc)) from None


def _unknown_key(accepted: list[str], name: str, key: str, ctx: _Ctx, label: str = "") -> ConfigError:
    hint = difflib.get_close_matches(name, accepted, n=1, cutoff=0.6)
    dym = f"did you mean '{hint[0]}'? " if hint else ""
    return ctx.error(key, f"unknown key{label}; {dym}accepted keys: {', '.join(accepted) or '(none)'}")


def _settable(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("internal")]


def _is_tunables(f: dataclasses.Field) -> bool:
    return "tunables" in f.metadata or "selector" in f.metadata


def _selected(cls: type, f: dataclasses.Field, kwargs: dict[str, Any]) -> str:
    """The TUNABLES name a tunables field uses: fixed (``tunables``) or the value of its ``selector``."""
    if "tunables" in f.metadata:
        return f.metadata["tunables"]
    sel = f.metadata["selector"]
    return kwargs.get(sel, {x.name: x for x in dataclasses.fields(cls)}[sel].default)


def _build(cls: type, table: dict[str, Any], prefix: str, ctx: _Ctx,
           fallback: dict[str, Any] | None = None) -> Any:
    """An instance of the dataclass ``cls`` from a TOML table, every key validated.

    A field with ``tunables`` metadata holds the Params dataclass named by TUNABLES: with ``flat`` its
    keys sit in this same table (``[estimator] tau_acc_s``), otherwise in a sub-table named by the field
    (``[mavlink.rates]``).
    """
    hints = typing.get_type_hints(cls)
    flds = {f.name: f for f in _settable(cls)}
    flat = {n: f for n, f in flds.items() if f.metadata.get("flat")}
    own = {n: f for n, f in flds.items() if n not in flat}
    kwargs: dict[str, Any] = {}
    rest: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in own:
            if not flat:
                raise _unknown_key(list(own), name, key, ctx)
            rest[name] = value
            continue
        f = own[name]
        if _is_tunables(f):                    # a sub-table validated against a Params class
            if not isinstance(value, dict):
                raise ctx.error(key, f"expected a table, got {_fmt(value)}")
            tname = _selected(cls, f, kwargs)
            kwargs[name] = _build(_tunables_class(tname), value, key, ctx, TUNABLES_META.get(tname))
            continue
        md = _meta(f, hints[name], fallback or {})
        if (isinstance(value, float) and math.isinf(value) and isinstance(f.default, float)
                and math.isinf(f.default)):
            kwargs[name] = value          # a field whose default is ±inf ("no limit") accepts inf
            continue
        v = _coerce(value, hints[name], key, ctx)
        _check_field(md, hints[name], v, key, ctx)
        kwargs[name] = v
    for name, f in own.items():
        if name not in kwargs and f.default is MISSING and f.default_factory is MISSING:  # type: ignore
            raise ctx.error(f"{prefix}.{name}" if prefix else name,
                            f"required; accepted: {_accepted(f.metadata, hints[name])}")
    for name, f in flat.items():
        tname = _selected(cls, f, kwargs)
        tcls = _tunables_class(tname)
        accepted = list(own) + [x.name for x in _settable(tcls)]
        label = f" of {f.metadata['selector']} \"{tname}\"" if "selector" in f.metadata else ""
        for k in rest:
            if k not in accepted:
                raise _unknown_key(accepted, k, f"{prefix}.{k}", ctx, label)
        kwargs[name] = _build(tcls, rest, prefix, ctx, TUNABLES_META.get(tname))
    _resolve_inputs(cls, kwargs, prefix, ctx)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:      # a Params class's own __post_init__ checks
        msg = str(exc)
        words = msg.replace(":", " ").split()
        name = next((w for w in words[:3] if w in flds), None)     # "readmit_s must be > 0" -> the key
        key = f"{prefix}.{name}" if name and prefix else (name or prefix)
        raise ctx.error(key, f"{msg} (checked by {cls.__module__}.{cls.__name__})") from None


def _resolve_inputs(cls: type, kwargs: dict[str, Any], prefix: str, ctx: _Ctx) -> None:
    """Input files named in the config (calibration, signing key) are resolved and must exist."""
    for name in ("calibration", "signing_key"):
        if cls in (ImuConfig, MavlinkConfig) and kwargs.get(name):
            p = Path(kwargs[name]).expanduser()
            if not p.is_absolute():
                p = ctx.base_dir / p
            if not p.is_file():
                raise ctx.error(f"{prefix}.{name}", f"file not found: {p}")
            kwargs[name] = str(p)
    if cls is MavlinkConfig and kwargs.get("signing_key"):
        from .endpoints import load_signing_key
        try:
            load_signing_key(kwargs["signing_key"])
        except ValueError as exc:
            raise ctx.error(f"{prefix}.signing_key", f"{exc}; accepted: 32 raw bytes, 64 hex digits or a "
                                                     "passphrase") from None


def _check_whole(cfg: Config, ctx: _Ctx) -> None:
    seen: dict[int, int] = {}
    for i, imu in enumerate(cfg.imu):
        if imu.index in seen:
            raise ctx.error(f"imu[{i}].index", f"{imu.index} is already used by imu[{seen[imu.index]}]; "
                                               "accepted: one table per IMU index")
        seen[imu.index] = i
    m = cfg.mavlink
    if m.mode == "standalone":
        if m.sysid == 0:
            raise ctx.error("mavlink.sysid", "0 (adopt the autopilot's) needs mode = \"autopilot\"; accepted "
                                             "in standalone mode: an integer in [1, 255]")
        if m.compid not in (0, 1):
            raise ctx.error("mavlink.compid", f"{m.compid}: a standalone vehicle is component 1 (QGroundControl "
                                              "draws only a vehicle's component 1); accepted: 0 or 1")
    elif m.compid not in (0, *COMPANION_COMPIDS):
        raise ctx.error("mavlink.compid", f"{m.compid}: accepted in autopilot mode: 0 (= {COMPANION_COMPID}), "
                                          "191-194 (MAV_COMP_ID_ONBOARD_COMPUTER2-4) or 200-202 "
                                          "(MAV_COMP_ID_IMU, _2, _3)")
    src = cfg.source
    if src.reopen_backoff_max_s < src.reopen_backoff_s:
        raise ctx.error("source.reopen_backoff_max_s", f"{src.reopen_backoff_max_s} is below "
                        f"source.reopen_backoff_s = {src.reopen_backoff_s}; accepted: >= it")


def parse_config(text: str, file: str = "<string>", base_dir: Path | None = None) -> Config:
    """A validated :class:`Config` from TOML text (``file`` names it in errors)."""
    ctx = _Ctx(file, base_dir or Path.cwd())
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(file, "", f"TOML syntax error: {exc}") from None
    cfg = _build(Config, data, "", ctx)
    cfg = dataclasses.replace(cfg, file=file)
    _check_whole(cfg, ctx)
    return cfg


def _embedded_text() -> str:
    return importlib.resources.files("vimu_mav").joinpath("data", DEFAULT_CONFIG_NAME).read_text("utf-8")


def load_config(path: str | os.PathLike[str] | None = None) -> Config:
    """Read and validate ``path`` (None: the embedded default ``vimu_mav/data/sim.toml``)."""
    if path is None:
        res = importlib.resources.files("vimu_mav").joinpath("data", DEFAULT_CONFIG_NAME)
        return parse_config(_embedded_text(), f"<embedded {DEFAULT_CONFIG_NAME}>", Path(str(res)).parent)
    p = Path(path)
    try:
        text = p.read_text("utf-8")
    except OSError as exc:
        raise ConfigError(str(p), "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(p), "", f"not UTF-8 text: {exc}") from None
    cfg = parse_config(text, str(p), p.resolve().parent)
    logger.info("configuration %s: source %s, %d IMU table(s), mode %s", p, cfg.source.url, len(cfg.imu),
                cfg.mavlink.mode)
    return cfg


def apply_overrides(cfg: Config, source: str | None = None, endpoints: list[str] | None = None,
                    tlog: str | None = None) -> Config:
    """The command line's ``--source``, ``--endpoint`` (replaces the list) and ``--tlog`` applied."""
    ctx = _Ctx("<command line>", Path.cwd())
    if source is not None:
        try:
            _check_source(source)
        except ValueError as exc:
            raise ctx.error("--source", str(exc)) from None
        cfg = dataclasses.replace(cfg, source=dataclasses.replace(cfg.source, url=source))
    if endpoints:
        eps = tuple(endpoints)
        try:
            _check_endpoints(eps)
        except ValueError as exc:
            raise ctx.error("--endpoint", str(exc)) from None
        cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, endpoints=eps))
    if tlog is not None:
        cfg = dataclasses.replace(cfg, tlog=dataclasses.replace(cfg.tlog, path=tlog))
    return cfg


# ------------------------------------------------------------------------------------- for the service

def mavlink_identity(cfg: Config):
    """The :class:`vimu_mav.mavlink.Identity` the ``[mavlink]`` table describes."""
    from .mavlink import Identity
    m = cfg.mavlink
    if m.mode == "standalone":
        return Identity.vehicle(sysid=m.sysid)
    return Identity.companion(sysid=m.sysid or None, compid=m.component_id)


def odometry_config(cfg: Config):
    """The :class:`vimu_mav.mavlink.OdometryConfig`: conventions of ``mavlink.target``, dead reckoning of
    ``navigation.dead_reckoning``."""
    from .mavlink import ODOM_ARDUPILOT, ODOM_PX4, OdometryConfig
    mode = ODOM_PX4 if cfg.mavlink.target == "px4" else ODOM_ARDUPILOT
    return OdometryConfig(mode=mode, dead_reckoning=cfg.navigation.dead_reckoning)


# ------------------------------------------------------------------------------------- reference docs

def _rows(cls: type, prefix: str, note: str = "", fallback: dict[str, Any] | None = None
          ) -> list[tuple[str, str, str, str, str]]:
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, str, str, str, str]] = []
    for f in _settable(cls):
        tp = hints[f.name]
        key = f"{prefix}.{f.name}" if prefix else f.name
        if _is_tunables(f):
            sel = f.metadata.get("selector")
            names = ({x.name: x for x in dataclasses.fields(cls)}[sel].metadata["choices"] if sel
                     else (f.metadata["tunables"],))
            where = prefix if f.metadata.get("flat") else key
            for n in names:
                label = f"{sel} = \"{n}\"; " if sel else ""
                out += _rows(_tunables_class(n), where, f"{label}{'.'.join(TUNABLES[n])}", TUNABLES_META.get(n))
            continue
        args = typing.get_args(tp)
        if _is_dataclass_type(tp):
            out += _rows(tp, key, note, fallback)
            continue
        if typing.get_origin(tp) is tuple and len(args) == 2 and _is_dataclass_type(args[0]):
            out += _rows(args[0], f"{key}[]")
            continue
        if f.default is not MISSING:
            default = _fmt(f.default)
        elif f.default_factory is not MISSING:  # type: ignore[misc]
            default = _fmt(f.default_factory())  # type: ignore[misc]
        else:
            default = "(required)"
        md = _meta(f, tp, fallback or {})
        doc = md.get("doc", "")
        if note:
            doc = f"({note}) {doc}".rstrip()
        out.append((key, _accepted(md, tp, unit=False), default, md.get("unit", ""), doc))
    return out


def reference_keys() -> list[str]:
    """Every dotted key a config file may set (``imu[].rotation`` for the IMU tables)."""
    return [r[0] for r in _rows(Config, "")]


def render_reference() -> str:
    """The configuration reference as a Markdown table (docs/deploy.md embeds it verbatim)."""
    lines = ["| key | accepted | default | unit | meaning |", "|---|---|---|---|---|"]
    for key, acc, default, unit, doc in _rows(Config, ""):
        cell = lambda s: s.replace("|", "\\|")  # noqa: E731
        lines.append(f"| `{key}` | {cell(acc)} | `{cell(default)}` | {unit} | {cell(doc)} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------- CLI

def _summary(cfg: Config) -> str:
    m = cfg.mavlink
    imus = ", ".join(f"{c.index}:{c.rotation if isinstance(c.rotation, str) else 'matrix'}"
                     + ("" if c.enabled else " (disabled)") for c in cfg.imu) or "from the board, defaults"
    r = m.rates
    rates = ", ".join(f"{f.name.removesuffix('_hz')} {getattr(r, f.name):g}" for f in dataclasses.fields(r)
                      if getattr(r, f.name))
    return "\n".join([
        f"  source      {cfg.source.url} (baud {cfg.source.baud})",
        f"  imu         {imus}",
        f"  estimator   {cfg.estimator.method}; fusion level {cfg.fusion.level}; "
        f"dead reckoning {'on' if cfg.navigation.dead_reckoning else 'off'}",
        f"  mavlink     {m.mode} sysid {m.sysid} compid {m.component_id}"
        + (f" target {m.target}" if m.mode == "autopilot" else "")
        + (" signed" if m.signing_key else ""),
        f"  endpoints   {', '.join(m.endpoints) or '(none)'}",
        f"  rates Hz    {rates}",
        f"  tlog        {cfg.tlog.path + ' (' + str(cfg.state_path(cfg.tlog.path)) + ' here)' if cfg.tlog.path else 'off'}",
    ])


def main_check_config(args) -> int:
    """``vimu-mav check-config FILE``: ``OK: FILE`` and a summary, or the error and exit status 2."""
    try:
        cfg = load_config(args.file)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"OK: {args.file}")
    print(_summary(cfg))
    return 0


REFERENCE_BEGIN = "<!-- config-reference:begin -->\n"
REFERENCE_END = "<!-- config-reference:end -->"


def update_reference(doc_path: str | os.PathLike[str]) -> bool:
    """Rewrite the table between the reference markers of a Markdown file; True if it changed."""
    p = Path(doc_path)
    doc = p.read_text("utf-8")
    head, sep, rest = doc.partition(REFERENCE_BEGIN)
    _, sep2, tail = rest.partition(REFERENCE_END)
    if not sep or not sep2:
        raise ValueError(f"{p}: no {REFERENCE_BEGIN.strip()} … {REFERENCE_END} markers")
    new = head + REFERENCE_BEGIN + render_reference() + REFERENCE_END + tail
    if new != doc:
        p.write_text(new, "utf-8")
    return new != doc


if __name__ == "__main__":
    # python -m vimu_mav.config                      print the reference table
    # python -m vimu_mav.config --update docs/deploy.md   rewrite it in place between the markers
    if len(sys.argv) == 3 and sys.argv[1] == "--update":
        print(f"{sys.argv[2]}: {'updated' if update_reference(sys.argv[2]) else 'already current'}")
    else:
        sys.stdout.write(render_reference())
