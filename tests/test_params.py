"""ParamRegistry: specs, validation, persistence (atomic, across restarts), subscribers, PARAM_* protocol."""
from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import json  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import pytest  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from vimu_mav.params import ParamRegistry, ParamSpec, f32, specs_from_dataclass  # noqa: E402

SPECS = [
    ParamSpec("AHRS_GAIN", 0.02, 0.0, 1.0, "float", "filter gain"),
    ParamSpec("FUS_MIN_IMUS", 1, 1, 8, "int"),
    ParamSpec("NAV_ZUPT", 1, 0, 1, "bool"),
    ParamSpec("MNT1_ROLL_DEG", 0.0, -180.0, 180.0),
]


def msg(m, src=(255, 190)):
    m.pack(M.MAVLink(None, *src))
    return M.MAVLink(None).decode(bytearray(m.get_msgbuf()))


def test_spec_validation():
    with pytest.raises(ValueError):
        ParamSpec("THIS_NAME_IS_TOO_LONG", 0, 0, 1)
    with pytest.raises(ValueError):
        ParamSpec("lower", 0, 0, 1)
    with pytest.raises(ValueError):
        ParamSpec("X", 2, 0, 1)                       # default out of range
    with pytest.raises(ValueError):
        ParamSpec("X", 0.5, 0, 1, "int")              # non-integral default
    with pytest.raises(ValueError):
        ParamSpec("X", 0, 0, 2, "bool")
    with pytest.raises(ValueError):
        ParamRegistry([ParamSpec("A", 0, 0, 1), ParamSpec("A", 0, 0, 1)])
    assert ParamSpec("A" * 16, 0, 0, 1).name == "A" * 16


def test_set_validates_range_and_type_and_notifies():
    reg = ParamRegistry(SPECS)
    seen = []
    reg.subscribe(lambda n, v: seen.append((n, v)))
    assert reg.set("AHRS_GAIN", 0.5) and reg.get("AHRS_GAIN") == 0.5
    assert not reg.set("AHRS_GAIN", 1.5) and reg.get("AHRS_GAIN") == 0.5
    assert not reg.set("AHRS_GAIN", float("nan")) and reg.get("AHRS_GAIN") == 0.5
    assert not reg.set("FUS_MIN_IMUS", 2.5) and reg.get("FUS_MIN_IMUS") == 1
    assert reg.set("FUS_MIN_IMUS", 3.0) and reg.get("FUS_MIN_IMUS") == 3
    assert not reg.set("NOPE", 1)
    assert reg.set("AHRS_GAIN", 0.5)            # unchanged: accepted, no notification
    assert seen == [("AHRS_GAIN", 0.5), ("FUS_MIN_IMUS", 3.0)]
    # a float32 bound sent back by a GCS is admitted (0.1 is not exact in float32)
    reg2 = ParamRegistry([ParamSpec("G", 0.05, 0.0, 0.1)])
    assert reg2.set("G", f32(0.1)) and reg2.get("G") == 0.1


def test_persisted_atomically_and_reloaded(tmp_path):
    path = tmp_path / "sub" / "params.json"
    reg = ParamRegistry(SPECS, path)
    assert not path.exists()
    reg.set("AHRS_GAIN", 0.25)
    reg.set("MNT1_ROLL_DEG", -90.0)
    data = json.loads(path.read_text())
    assert data["params"] == {"AHRS_GAIN": 0.25, "MNT1_ROLL_DEG": -90.0}
    assert [p.name for p in path.parent.iterdir()] == ["params.json"]   # no temporary left behind
    again = ParamRegistry(SPECS, path)
    assert again.get("AHRS_GAIN") == 0.25 and again.get("MNT1_ROLL_DEG") == -90.0
    again.reset_defaults()
    assert ParamRegistry(SPECS, path).get("AHRS_GAIN") == 0.02


def test_bad_file_entries_are_ignored(tmp_path):
    path = tmp_path / "params.json"
    path.write_text(json.dumps({"params": {"AHRS_GAIN": 7.0, "GONE": 1, "FUS_MIN_IMUS": 2, "NAV_ZUPT": "x"}}))
    reg = ParamRegistry(SPECS, path)
    assert reg.get("AHRS_GAIN") == 0.02 and reg.get("FUS_MIN_IMUS") == 2 and reg.get("NAV_ZUPT") == 1
    path.write_text("{not json")
    assert ParamRegistry(SPECS, path).get("FUS_MIN_IMUS") == 1


def test_param_protocol_as_qgc_uses_it():
    reg = ParamRegistry(SPECS)
    r = reg.handle(msg(M.MAVLink_param_request_list_message(1, 0)), 1, 1)
    assert [m.param_id for m in r] == [s.name for s in SPECS]
    assert {m.param_count for m in r} == {4} and [m.param_index for m in r] == [0, 1, 2, 3]
    assert {m.param_type for m in r} == {M.MAV_PARAM_TYPE_REAL32}
    r = reg.handle(msg(M.MAVLink_param_request_read_message(1, 1, b"", 2)), 1, 1)
    assert r[0].param_id == "NAV_ZUPT" and r[0].param_value == 1.0
    r = reg.handle(msg(M.MAVLink_param_request_read_message(1, 1, b"FUS_MIN_IMUS", -1)), 1, 1)
    assert r[0].param_index == 1
    assert reg.handle(msg(M.MAVLink_param_request_read_message(1, 1, b"UNKNOWN", -1)), 1, 1) == []
    # out of range: refused and answered with the unchanged value
    r = reg.handle(msg(M.MAVLink_param_set_message(1, 1, b"AHRS_GAIN", 5.0, M.MAV_PARAM_TYPE_REAL32)), 1, 1)
    assert r[0].param_value == pytest.approx(0.02) and reg.get("AHRS_GAIN") == 0.02
    r = reg.handle(msg(M.MAVLink_param_set_message(1, 1, b"AHRS_GAIN", 0.5, M.MAV_PARAM_TYPE_REAL32)), 1, 1)
    assert r[0].param_value == 0.5 and reg.get("AHRS_GAIN") == 0.5
    # addressed to someone else / not a parameter message
    assert reg.handle(msg(M.MAVLink_param_request_list_message(2, 0)), 1, 1) is None
    assert reg.handle(msg(M.MAVLink_param_request_list_message(1, 100)), 1, 1) is None
    assert reg.handle(msg(M.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)), 1, 1) is None


def test_specs_from_dataclass():
    @dataclass(frozen=True)
    class FusionParams:
        k_sigma: float = 3.0
        hold_n: int = 5
        use_mag: bool = True
        label: str = "x"

    specs = specs_from_dataclass("FUS_", FusionParams(), {"k_sigma": (0.5, 10.0), "hold_n": (1, 100)})
    assert [(s.name, s.kind, s.default) for s in specs] == [("FUS_K_SIGMA", "float", 3.0),
                                                           ("FUS_HOLD_N", "int", 5.0), ("FUS_USE_MAG", "bool", 1.0)]
    with pytest.raises(ValueError):
        specs_from_dataclass("FUS_", FusionParams(), {"k_sigma": (0.5, 10.0)})
    with pytest.raises(ValueError):
        specs_from_dataclass("A_VERY_LONG_PREFIX_", FusionParams(), {"k_sigma": (0, 9), "hold_n": (1, 9)})
