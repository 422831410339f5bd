"""Configuration: defaults, the embedded default, and every kind of error naming file, key and accepted."""
from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import pytest

from vimu_mav import config as C
from vimu_mav.cli import main as cli_main
from vimu_mav.config import ConfigError, apply_overrides, load_config, parse_config

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _err(text: str, tmp_path: pathlib.Path, name: str = "bad.toml") -> ConfigError:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert msg.startswith(f"{p}: "), msg       # every error names the file
    return ei.value


MIN = '[source]\nurl = "/dev/ttyACM0"\n'


# ------------------------------------------------------------------------------------- good files

def test_embedded_default_is_the_simulated_standalone_vehicle():
    cfg = load_config()
    assert cfg.source.url.startswith("sim://flight")
    assert cfg.mavlink.mode == "standalone"
    assert (cfg.mavlink.sysid, cfg.mavlink.component_id) == (1, 1)
    assert "udpout:127.0.0.1:14550" in cfg.mavlink.endpoints
    assert "udpout:127.0.0.1:14551" in cfg.mavlink.endpoints   # `vimu-mav status`
    assert [c.index for c in cfg.imu] == [0, 1]


def test_embedded_default_and_config_sim_toml_are_identical():
    assert (ROOT / "config" / "sim.toml").read_bytes() == \
        (ROOT / "vimu_mav" / "data" / "sim.toml").read_bytes()


def test_embedded_default_matches_the_simulated_board():
    """The [[imu]] tables of sim.toml are the simulator's mounting (else the fusion sees disagreement)."""
    from urllib.parse import parse_qs, urlsplit
    from vimu_mav import sim
    cfg = load_config()
    n = int(parse_qs(urlsplit(cfg.source.url).query)["imus"][0])
    assert len(cfg.imu) == n
    for c in cfg.imu:
        np.testing.assert_array_equal(c.matrix, C.rotation_matrix(sim.DEFAULT_MOUNTS[c.index]))
        assert c.lever_arm_m == tuple(sim.DEFAULT_LEVERS_M[c.index])


def test_deployment_example_validates():
    cfg = load_config(ROOT / "config" / "vimu-mav.toml")
    assert cfg.mavlink.mode == "autopilot" and cfg.mavlink.component_id == 200
    assert cfg.source.url == "/dev/vimu-board" and cfg.source.baud == 921600
    assert any(e.startswith("serial:/dev/serial0") for e in cfg.mavlink.endpoints)
    assert "udpout:127.0.0.1:14551" in cfg.mavlink.endpoints


def test_defaults_come_from_the_dataclasses(tmp_path):
    cfg = parse_config(MIN)
    from vimu_mav.fusion import FusionParams
    from vimu_mav.nav import NavParams
    assert cfg.fusion == FusionParams()
    assert cfg.navigation.params == NavParams()
    from vimu_mav.mavlink import Rates
    assert cfg.mavlink.rates == Rates()          # the MAVLink layer's own defaults, one place
    assert cfg.tlog == C.TlogConfig()
    f = {x.name: x for x in dataclasses.fields(C.SourceConfig)}
    assert cfg.source.baud == f["baud"].default


def test_values_are_read(tmp_path):
    cfg = parse_config(MIN + """
[[imu]]
index = 1
rotation = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
lever_arm_m = [0.1, 0, -0.05]
[mavlink]
mode = "autopilot"
endpoints = ["serial:/dev/serial0:921600"]
[mavlink.rates]
odometry_hz = 50
""")
    imu = cfg.imu_config(1)
    assert imu.lever_arm_m == (0.1, 0.0, -0.05)
    np.testing.assert_allclose(imu.matrix, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    assert cfg.imu_config(3) == C.ImuConfig(index=3)      # not listed: defaults
    assert cfg.mavlink.rates.odometry_hz == 50.0 and isinstance(cfg.mavlink.rates.odometry_hz, float)
    assert cfg.mavlink.component_id == 200


def test_rotation_name_gives_the_rotations_matrix():
    from vimu_mav.rotations import rotation_matrix
    cfg = parse_config(MIN + '[[imu]]\nindex = 0\nrotation = "ROLL_180_YAW_90"\n')
    np.testing.assert_array_equal(cfg.imu[0].matrix, rotation_matrix("ROLL_180_YAW_90"))


def test_input_files_resolve_relative_to_the_config_file(tmp_path):
    (tmp_path / "cal").mkdir()
    (tmp_path / "cal" / "imu0.toml").write_text("# calibration\n")
    (tmp_path / "key").write_text("ab" * 32 + "\n")
    p = tmp_path / "vimu.toml"
    p.write_text(MIN + '[[imu]]\nindex = 0\ncalibration = "cal/imu0.toml"\n'
                 '[mavlink]\nsigning_key = "key"\n')
    cfg = load_config(p)
    assert cfg.imu[0].calibration == str(tmp_path / "cal" / "imu0.toml")
    assert cfg.mavlink.signing_key == str(tmp_path / "key")


def test_state_paths_under_state_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    cfg = parse_config(MIN + '[tlog]\npath = "tlogs"\n')
    assert cfg.state_path(cfg.tlog.path) == tmp_path / "tlogs"
    assert cfg.state_path("/abs/x.tlog") == pathlib.Path("/abs/x.tlog")


# ------------------------------------------------------------------------------------- errors

def test_unknown_key_with_did_you_mean(tmp_path):
    e = _err(MIN + "[fusion]\nreadmit = 5.0\n", tmp_path)
    assert e.key == "fusion.readmit"
    assert "unknown key" in e.message and "did you mean 'readmit_s'" in e.message
    assert "accepted keys:" in e.message and "level" in e.message


def test_unknown_section(tmp_path):
    e = _err(MIN + "[mavlnk]\nsysid = 1\n", tmp_path)
    assert e.key == "mavlnk" and "did you mean 'mavlink'" in e.message


def test_unknown_key_inside_imu_table(tmp_path):
    e = _err(MIN + "[[imu]]\nindex = 0\n[[imu]]\nindex = 1\nrotaton = \"NONE\"\n", tmp_path)
    assert e.key == "imu[1].rotaton" and "did you mean 'rotation'" in e.message


def test_bad_source(tmp_path):
    e = _err('[source]\nurl = "sim://flight?speed=2"\n', tmp_path)
    assert e.key == "source.url" and "unknown sim option 'speed'" in e.message and "accepted" in e.message
    e = _err('[source]\nurl = "sim://flite"\n', tmp_path)
    assert "unknown sim scenario" in e.message and "flight" in e.message


def test_wrong_type(tmp_path):
    e = _err(MIN + '[mavlink]\nsysid = "1"\n', tmp_path)
    assert e.key == "mavlink.sysid" and "expected an integer" in e.message
    e = _err(MIN + "[navigation]\ndead_reckoning = 1\n", tmp_path)
    assert e.key == "navigation.dead_reckoning" and "true or false" in e.message
    e = _err(MIN + "[[imu]]\nindex = 0\nlever_arm_m = [0, 0]\n", tmp_path)
    assert e.key == "imu[0].lever_arm_m" and "array of 3 numbers" in e.message
    e = _err(MIN + "[mavlink]\nsysid = 2.0\n", tmp_path)
    assert "expected an integer" in e.message


def test_out_of_range_names_range_and_unit(tmp_path):
    e = _err(MIN + "[service]\nstatus_interval_s = 0.1\n", tmp_path)
    assert e.key == "service.status_interval_s"
    assert "out of range" in e.message and "[0.5, 600.0] s" in e.message
    # a Params class's own checks (fusion.FusionParams.__post_init__) name the key too
    e = _err(MIN + "[fusion]\nreadmit_s = 0.0\n", tmp_path)
    assert e.key == "fusion.readmit_s" and "must be > 0" in e.message
    e = _err(MIN + "[[imu]]\nindex = 0\nlever_arm_m = [0, 11.0, 0]\n", tmp_path)
    assert e.key == "imu[0].lever_arm_m[1]" and "[-10.0, 10.0] m" in e.message
    e = _err(MIN + "[mavlink.rates]\nodometry_hz = -1\n", tmp_path)
    assert e.key == "mavlink.rates.odometry_hz" and "[0.0, 400.0] Hz" in e.message
    e = _err(MIN + "[mavlink.rates]\nodometry = 5\n", tmp_path)
    assert e.key == "mavlink.rates.odometry" and "did you mean 'odometry_hz'" in e.message
    e = _err(MIN + "[fusion]\nreadmit_s = nan\n", tmp_path)     # no range metadata: finite still required
    assert e.key == "fusion.readmit_s" and "finite" in e.message


def test_bad_choice(tmp_path):
    e = _err(MIN + '[mavlink]\nmode = "autopilo"\n', tmp_path)
    assert e.key == "mavlink.mode"
    assert 'did you mean "autopilot"' in e.message and '"standalone"' in e.message


def test_bad_rotation(tmp_path):
    e = _err(MIN + '[[imu]]\nindex = 0\n[[imu]]\nindex = 1\nrotation = "ROLL_180_YAW_91"\n', tmp_path)
    assert e.key == "imu[1].rotation" and "ROLL_180_YAW_90" in e.message
    e = _err(MIN + "[[imu]]\nindex = 0\nrotation = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]\n", tmp_path)
    assert e.key == "imu[0].rotation" and "determinant" in e.message


def test_required_and_duplicate(tmp_path):
    e = _err("[source]\nbaud = 921600\n", tmp_path)
    assert e.key == "source.url" and "required" in e.message
    e = _err(MIN + "[[imu]]\nrotation = \"NONE\"\n", tmp_path)
    assert e.key == "imu[0].index" and "required" in e.message
    e = _err(MIN + "[[imu]]\nindex = 0\n[[imu]]\nindex = 0\n", tmp_path)
    assert e.key == "imu[1].index" and "already used by imu[0]" in e.message


def test_bad_endpoint(tmp_path):
    e = _err(MIN + '[mavlink]\nendpoints = ["udq:127.0.0.1:14550"]\n', tmp_path)
    assert e.key == "mavlink.endpoints" and "udpout:HOST:PORT" in e.message
    e = _err(MIN + '[mavlink]\nendpoints = ["udpout:127.0.0.1:14550?sign=nokey"]\n', tmp_path)
    assert "signing key file not found" in e.message
    e = _err(MIN + '[mavlink]\nendpoints = ["udpout:127.0.0.1:1", "udpout:127.0.0.1:1"]\n', tmp_path)
    assert "duplicate" in e.message
    e = _err(MIN + '[mavlink]\nendpoints = ["udpout:127.0.0.1:70000"]\n', tmp_path)
    assert "PORT in [1, 65535]" in e.message


def test_missing_input_file(tmp_path):
    e = _err(MIN + '[[imu]]\nindex = 0\ncalibration = "nope.toml"\n', tmp_path)
    assert e.key == "imu[0].calibration" and "file not found" in e.message
    (tmp_path / "k").write_text("\n")
    e = _err(MIN + '[mavlink]\nsigning_key = "k"\n', tmp_path)
    assert e.key == "mavlink.signing_key" and "empty" in e.message and "64 hex digits" in e.message


def test_estimator_tunables_follow_the_method(tmp_path):
    method = C.EstimatorConfig().method
    tcls = C._tunables_class(method)
    f = dataclasses.fields(tcls)[0]
    cfg = parse_config(MIN + f"[estimator]\n{f.name} = {_toml_value(f.default)}\n")
    assert isinstance(cfg.estimator.params, tcls)
    e = _err(MIN + '[estimator]\nmethod = "chip"\nnot_a_tunable = 1\n', tmp_path)
    assert e.key == "estimator.not_a_tunable" and 'of method "chip"' in e.message


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v)


def test_toml_syntax_error(tmp_path):
    e = _err("[source\nurl = 1\n", tmp_path)
    assert "TOML syntax error" in e.message


def test_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


# ------------------------------------------------------------------------------------- overrides, CLI

def test_apply_overrides():
    cfg = apply_overrides(load_config(), source="/dev/ttyACM0", endpoints=["udpout:127.0.0.1:14600"],
                          tlog="/tmp/x.tlog")
    assert cfg.source.url == "/dev/ttyACM0"
    assert cfg.mavlink.endpoints == ("udpout:127.0.0.1:14600",)
    assert cfg.tlog.path == "/tmp/x.tlog"
    assert apply_overrides(load_config()) == load_config()
    with pytest.raises(ConfigError, match="--endpoint"):
        apply_overrides(load_config(), endpoints=["bogus"])


def test_check_config_command(tmp_path, capsys):
    assert cli_main(["check-config", str(ROOT / "config" / "vimu-mav.toml")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"OK: {ROOT / 'config' / 'vimu-mav.toml'}") and "autopilot" in out
    p = tmp_path / "bad.toml"
    p.write_text(MIN + "[fusion]\nreadmit_s = -1.0\n")
    assert cli_main(["check-config", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "fusion.readmit_s" in err


# ------------------------------------------------------------------------------------- reference

def test_reference_lists_every_settable_key():
    keys = C.reference_keys()
    for k in ("source.url", "imu[].rotation", "fusion.readmit_s", "mavlink.rates.odometry_hz",
              "mavlink.endpoints", "tlog.rotate_mb", "service.param_file", "estimator.method"):
        assert k in keys
    table = C.render_reference()
    assert all(f"`{k}`" in table for k in keys)


def test_deploy_doc_embeds_the_current_reference():
    """Every key is in docs/deploy.md; the rows of config.py's own sections verbatim (the tunables'
    rows follow their Params classes, whose docs live in their modules)."""
    doc = (ROOT / "docs" / "deploy.md").read_text()
    begin, end = "<!-- config-reference:begin -->\n", "<!-- config-reference:end -->"
    assert begin in doc and end in doc
    embedded = doc.split(begin, 1)[1].split(end, 1)[0]
    stale = "docs/deploy.md is stale: run `python -m vimu_mav.config --update docs/deploy.md`"
    missing = [k for k in C.reference_keys() if f"`{k}`" not in embedded]
    assert not missing, f"{stale}; missing {missing}"
    for row in C.render_reference().splitlines():
        if "vimu_mav." not in row:
            assert row in embedded.splitlines(), f"{stale}; differs: {row}"


def test_mavlink_identity_and_odometry_follow_the_config(tmp_path):
    from vimu_mav.mavlink import ODOM_ARDUPILOT, ODOM_PX4
    standalone = load_config()
    idt = C.mavlink_identity(standalone)
    assert idt.standalone and (idt.sysid, idt.compid) == (1, 1)
    cfg = parse_config(MIN + '[navigation]\ndead_reckoning = true\n'
                             '[mavlink]\nmode = "autopilot"\nsysid = 0\ntarget = "px4"\n')
    idt = C.mavlink_identity(cfg)
    assert not idt.standalone and idt.learn_sysid and idt.compid == C.COMPANION_COMPID
    odo = C.odometry_config(cfg)
    assert odo.mode == ODOM_PX4 and odo.dead_reckoning
    assert C.odometry_config(load_config(ROOT / "config" / "vimu-mav.toml")).mode == ODOM_ARDUPILOT


def test_identity_rules(tmp_path):
    e = _err(MIN + "[mavlink]\ncompid = 197\n", tmp_path)
    assert e.key == "mavlink.compid" and "component 1" in e.message
    e = _err(MIN + '[mavlink]\nmode = "autopilot"\ncompid = 197\n', tmp_path)
    assert e.key == "mavlink.compid" and "200-202" in e.message
    e = _err(MIN + "[mavlink]\nsysid = 0\n", tmp_path)
    assert e.key == "mavlink.sysid" and "autopilot" in e.message


def test_estimator_tunables_are_the_ahrs_params(tmp_path):
    from vimu_mav import ahrs
    cfg = parse_config(MIN + '[estimator]\nmethod = "paper"\ncf_tau_s = 2.5\n[estimator.rest]\nmin_s = 3\n')
    assert isinstance(cfg.estimator.params, ahrs.PaperParams)
    assert cfg.estimator.params.cf_tau_s == 2.5 and cfg.estimator.params.rest.min_s == 3.0
    ahrs.make_estimator(cfg.estimator.method, cfg.estimator.params)      # accepted as is
    assert isinstance(load_config().estimator.params, ahrs.QuatParams)
    e = _err(MIN + '[estimator]\nmethod = "paper"\ntau_acc_s = 1.0\n', tmp_path)
    assert e.key == "estimator.tau_acc_s" and 'of method "paper"' in e.message
