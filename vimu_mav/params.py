"""MAVLink parameters: a typed, range-checked registry, persisted to JSON, with the PARAM_* protocol.

Every tunable of the service is a :class:`ParamSpec` (name ≤ 16 characters, ``A-Z 0-9 _``, kind, range,
default). :class:`ParamRegistry` holds the current values, validates every set (an out-of-range or
non-integral value for an integer parameter is refused and the value stays unchanged), notifies
subscribers, and writes the non-default values atomically (temporary file, fsync, rename) so they survive a
restart. :meth:`ParamRegistry.handle` answers PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET the way
QGroundControl and MAVProxy expect (``docs/mavlink.md``).

Wire type: every value is sent as ``MAV_PARAM_TYPE_REAL32``. The MAVLink parameter union is encoded
"bytewise" by PX4 and "C-cast" by ArduPilot, and a ground station picks one by firmware; REAL32 is the one
type both encodings agree on, and every integer parameter here is below 2²⁴, so it is exact as a float.
Integer parameters are still integer-validated (and rounded nowhere).

No clock, no socket: the only I/O is the optional persistence file.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from .fsutil import write_atomic  # noqa: E402

logger = logging.getLogger(__name__)

NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")
PARAM_TYPE_WIRE = mavlink2.MAV_PARAM_TYPE_REAL32

Listener = Callable[[str, float], None]


def f32(x: float) -> float:
    """``x`` rounded to IEEE single precision (what PARAM_VALUE can carry)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter. ``kind`` is ``"float"``, ``"int"`` or ``"bool"`` (0/1); ``min``/``max`` inclusive."""

    name: str
    default: float
    min: float
    max: float
    kind: str = "float"
    description: str = ""
    units: str = ""

    def __post_init__(self) -> None:
        if not NAME_RE.match(self.name):
            raise ValueError(f"parameter name {self.name!r}: 1-16 chars of A-Z 0-9 _, starting with a letter")
        if self.kind not in ("float", "int", "bool"):
            raise ValueError(f"parameter {self.name}: kind {self.kind!r} not float/int/bool")
        if self.kind == "bool" and (self.min, self.max) != (0, 1):
            raise ValueError(f"parameter {self.name}: bool range must be 0..1")
        if not (self.min <= self.max):
            raise ValueError(f"parameter {self.name}: min > max")
        if self.kind != "float" and (abs(self.min) >= 1 << 24 or abs(self.max) >= 1 << 24):
            raise ValueError(f"parameter {self.name}: integer range must fit a float32 exactly (< 2^24)")
        err = self.check(self.default)
        if err:
            raise ValueError(f"parameter {self.name}: default {self.default}: {err}")

    def check(self, value: float) -> str | None:
        """None when ``value`` is acceptable, else the reason it is refused."""
        if not isinstance(value, (int, float)):
            return "not a number"
        v = float(value)
        if not math.isfinite(v):
            return "not finite"
        if self.kind != "float" and v != math.floor(v):
            return "not an integer"
        # compare in float32: the GCS can only send float32, so the bounds must admit their own f32
        if v < f32(self.min) - abs(f32(self.min)) * 1e-7 or v > f32(self.max) + abs(f32(self.max)) * 1e-7:
            return f"out of range [{self.min}, {self.max}]"
        return None

    def coerce(self, value: float) -> float:
        """The stored form of an accepted value: int kinds as exact integers, floats clamped to range."""
        v = float(value)
        if self.kind != "float":
            return float(int(v))
        return min(max(v, self.min), self.max)


class ParamRegistry:
    """Current values of a fixed, ordered set of parameters; optional JSON persistence.

    ``path``: the JSON file holding the non-default values (read at construction if it exists; an unknown
    name or an invalid value in it is ignored with a warning). Subscribers (:meth:`subscribe`) are called
    as ``listener(name, value)`` after each accepted change, in the caller's thread.
    """

    def __init__(self, specs: Iterable[ParamSpec], path: str | os.PathLike[str] | None = None) -> None:
        self._specs: dict[str, ParamSpec] = {}
        for s in specs:
            if s.name in self._specs:
                raise ValueError(f"duplicate parameter {s.name}")
            self._specs[s.name] = s
        self._names = list(self._specs)
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values: dict[str, float] = {n: float(s.default) for n, s in self._specs.items()}
        self._listeners: list[Listener] = []
        self.path = Path(path) if path is not None else None
        if self.path is not None and self.path.exists():
            self.load()

    # -- access ----------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def names(self) -> list[str]:
        return list(self._names)

    def spec(self, name: str) -> ParamSpec:
        return self._specs[name]

    def index(self, name: str) -> int:
        return self._index[name]

    def get(self, name: str) -> float:
        return self._values[name]

    def values(self) -> dict[str, float]:
        return dict(self._values)

    def subscribe(self, listener: Listener) -> None:
        """Call ``listener(name, value)`` after every accepted change (including :meth:`reset_defaults`)."""
        self._listeners.append(listener)

    # -- change ----------------------------------------------------------------------------------------
    def set(self, name: str, value: float, *, persist: bool = True) -> bool:
        """Validate and apply; False (value unchanged) when unknown or refused. Persists on change."""
        spec = self._specs.get(name)
        if spec is None:
            logger.warning("param set %s: unknown parameter", name)
            return False
        err = spec.check(value)
        if err:
            logger.warning("param set %s=%r refused: %s", name, value, err)
            return False
        v = spec.coerce(value)
        if v == self._values[name]:
            return True
        self._values[name] = v
        logger.info("param %s = %g", name, v)
        if persist:
            self.save()
        for cb in list(self._listeners):
            cb(name, v)
        return True

    def reset_defaults(self) -> None:
        """All parameters back to their defaults (MAV_CMD_PREFLIGHT_STORAGE param1 = 2)."""
        changed = [n for n, s in self._specs.items() if self._values[n] != float(s.default)]
        for n in changed:
            self._values[n] = float(self._specs[n].default)
        self.save()
        for n in changed:
            for cb in list(self._listeners):
                cb(n, self._values[n])

    # -- persistence -----------------------------------------------------------------------------------
    def load(self) -> int:
        """Read :attr:`path`; returns the number of values applied."""
        assert self.path is not None
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            logger.warning("parameter file %s unreadable (%s): using defaults", self.path, e)
            return 0
        values = data.get("params", data) if isinstance(data, dict) else {}
        n = 0
        for name, value in values.items():
            spec = self._specs.get(name)
            if spec is None:
                logger.warning("parameter file %s: unknown %s ignored", self.path, name)
                continue
            err = spec.check(value) if isinstance(value, (int, float)) else "not a number"
            if err:
                logger.warning("parameter file %s: %s=%r ignored: %s", self.path, name, value, err)
                continue
            self._values[name] = spec.coerce(value)
            n += 1
        return n

    def save(self) -> None:
        """Write the non-default values atomically (:func:`vimu_mav.fsutil.write_atomic`)."""
        if self.path is None:
            return
        changed = {n: v for n, v in self._values.items() if v != float(self._specs[n].default)}
        text = json.dumps({"format": "vimu-mav params 1", "params": changed}, indent=1, sort_keys=True)
        write_atomic(self.path, (text + "\n").encode("utf-8"))

    # -- MAVLink ---------------------------------------------------------------------------------------
    def param_value(self, name: str) -> mavlink2.MAVLink_param_value_message:
        """PARAM_VALUE of ``name`` (unpacked; the component packs it with its identity)."""
        return mavlink2.MAVLink_param_value_message(
            name.encode("ascii"), f32(self._values[name]), PARAM_TYPE_WIRE, len(self._names), self._index[name])

    def handle(self, msg: Any, sysid: int, compid: int) -> list[mavlink2.MAVLink_message] | None:
        """Answer a PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET addressed to (sysid, compid).

        Returns None when ``msg`` is not a parameter request for us (so the caller may try other handlers),
        else the PARAM_VALUE replies (possibly empty: a read of an unknown name is not answered, as the
        protocol says). PARAM_SET is answered with the current value whether or not it was accepted.
        """
        mtype = msg.get_type()
        if mtype not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return None
        if msg.target_system not in (0, sysid) or msg.target_component not in (0, compid):
            return None
        if mtype == "PARAM_REQUEST_LIST":
            return [self.param_value(n) for n in self._names]
        if mtype == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < len(self._names):
                    return [self.param_value(self._names[msg.param_index])]
                return []
            name = _param_name(msg.param_id)
            return [self.param_value(name)] if name in self._specs else []
        name = _param_name(msg.param_id)
        if name not in self._specs:
            logger.warning("PARAM_SET of unknown %r ignored", name)
            return []
        self.set(name, float(msg.param_value))
        return [self.param_value(name)]


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0]


def specs_from_dataclass(prefix: str, obj: Any, ranges: dict[str, tuple[float, float]],
                         names: dict[str, str] | None = None) -> list[ParamSpec]:
    """ParamSpecs for the numeric fields of a dataclass instance (its current values as defaults).

    ``ranges`` maps field name → (min, max) and must cover every numeric field (no unbounded tunable);
    the parameter name is ``prefix + FIELD`` upper-cased unless ``names`` gives one. bool fields become
    0/1 parameters, int fields integer ones. Raises ValueError for a name that does not fit 16 characters.
    """
    out: list[ParamSpec] = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if not isinstance(v, (int, float)):
            continue
        name = (names or {}).get(f.name, (prefix + f.name).upper())
        if isinstance(v, bool):
            out.append(ParamSpec(name, float(v), 0, 1, "bool", f.name))
            continue
        if f.name not in ranges:
            raise ValueError(f"{type(obj).__name__}.{f.name}: no range given")
        lo, hi = ranges[f.name]
        out.append(ParamSpec(name, float(v), lo, hi, "int" if isinstance(v, int) else "float", f.name))
    return out
