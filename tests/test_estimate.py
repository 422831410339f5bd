"""``vimu-mav estimate``: input contract, clear errors naming the line, output contract and accuracy."""
from __future__ import annotations

import csv
import logging
import math
import pathlib

import numpy as np
import pytest

from vimu_mav import cli, estimate as E
from vimu_mav import protocol, rotations as R, sim
from vimu_mav.samples import ImuSample

DATA = pathlib.Path(__file__).resolve().parent / "data"
HEADER = "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z"
Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])


def write_csv(path, rows, header=HEADER):
    path.write_text(header + "\n" + "\n".join(",".join(str(v) for v in r) for r in rows) + "\n")
    return path


def level_rows(n=300, dt=0.01, mag=True):
    rows = []
    for i in range(n):
        r = [round(i * dt, 6), 0.0, 0.0, 0.0, 0.0, 0.0, -9.80665]
        rows.append(r + ([20.0, 0.0, 45.0] if mag else []))
    return rows


def run_cli(*argv) -> int:
    return cli.main(["estimate", *map(str, argv)])


def read_out(path):
    with open(path) as f:
        rd = csv.reader(f)
        header = next(rd)
        return header, np.array([[float(v) for v in r] for r in rd])


def test_level_csv_gives_identity_and_rest(tmp_path):
    src = write_csv(tmp_path / "in.csv", level_rows())
    out = tmp_path / "out.csv"
    assert run_cli(src, "--output", out) == 0
    header, a = read_out(out)
    assert ",".join(header) == E.OUT_HEADER
    assert a.shape == (300, 12)
    np.testing.assert_allclose(a[-1, 1:5], (1.0, 0.0, 0.0, 0.0), atol=1e-6)
    np.testing.assert_allclose(a[:, 5:11], 0.0, atol=1e-6)
    assert a[-1, 11] == 1.0 and a[0, 11] == 0.0


def test_mag_columns_absent_or_empty(tmp_path):
    out = tmp_path / "out.csv"
    src = write_csv(tmp_path / "nomag.csv", level_rows(mag=False), header=HEADER.rsplit(",", 3)[0])
    assert run_cli(src, "--output", out, "--method", "paper") == 0
    rows = level_rows()
    for r in rows[::2]:
        r[7:10] = ["", "", ""]
    src = write_csv(tmp_path / "gaps.csv", rows)
    assert run_cli(src, "--output", out, "--no-mag") == 0
    assert run_cli(src, "--output", out) == 0
    _, a = read_out(out)
    assert np.all(np.isfinite(a))


def test_rate_block_averages(tmp_path):
    src = write_csv(tmp_path / "in.csv", level_rows(n=400))
    out = tmp_path / "out.csv"
    assert run_cli(src, "--output", out, "--rate", "25") == 0
    _, a = read_out(out)
    assert len(a) == 100
    np.testing.assert_allclose(np.diff(a[:, 0]), 0.04, atol=1e-9)


def test_block_average_hand_values():
    t = np.arange(6) * 0.01
    x = np.array([[0, 0, 0], [2, 2, 2], [4, 4, 4], [6, 6, 6], [np.nan] * 3, [10, 10, 10]], float)
    (avg,), last = E.block_average(t, (x,), 50.0)        # 20 ms blocks: samples (0,1), (2,3), (4,5)
    np.testing.assert_allclose(avg[:, 0], [1.0, 5.0, 10.0])
    assert list(last) == [1, 3, 5]


@pytest.mark.parametrize("case, message", [
    ("missing", "line 1 (header): missing column(s) acc_z"),
    ("nan", "line 5: column gyr_y is nan"),
    ("time", "line 7: time t_s=0.03 does not increase"),
    ("text", "line 4: column acc_x: not a number: 'abc'"),
    ("partial_mag", "magnetometer columns must be all of"),
])
def test_invalid_input_names_the_line(tmp_path, caplog, case, message):
    rows = level_rows(n=10)
    header = HEADER
    if case == "missing":
        header = HEADER.replace(",acc_z", "")
        rows = [r[:6] + r[7:] for r in rows]
    elif case == "nan":
        rows[3][2] = "nan"
    elif case == "time":
        rows[5][0] = 0.03
    elif case == "text":
        rows[2][4] = "abc"
    elif case == "partial_mag":
        header = HEADER.rsplit(",", 1)[0]
        rows = [r[:9] for r in rows]
    src = write_csv(tmp_path / "bad.csv", rows, header=header)
    out = tmp_path / "out.csv"
    with caplog.at_level(logging.ERROR):
        assert run_cli(src, "--output", out) == 2
    assert message in caplog.text
    assert not out.exists()


def test_missing_file_and_bad_npz(tmp_path, caplog):
    with caplog.at_level(logging.ERROR):
        assert run_cli(tmp_path / "none.csv", "--output", tmp_path / "o.csv") == 2
        bad = tmp_path / "x.npz"
        np.savez(bad, imu_gyr=np.zeros((5, 3)))
        assert run_cli(bad, "--output", tmp_path / "o.csv") == 2
    assert "no such file" in caplog.text and "imu_acc" in caplog.text


def test_simulator_csv_orientation_matches_truth(tmp_path):
    """Sensor -> NED quaternions of the CSV path against simulator truth (magnetometer pre-calibrated)."""
    path = tmp_path / "c.bin"
    sim.write_capture(sim.SimConfig(scenario="oscillation_z", duration_s=15.0, seed=2, n_imu=1), path)
    tr = dict(np.load(sim.truth_path(path)))
    ev, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in ev if isinstance(e, ImuSample) and e.valid]
    keep = [True] + [not (b.raw.acc == a.raw.acc and b.raw.gyr == a.raw.gyr) for a, b in zip(ss, ss[1:])]
    ss = [s for s, k in zip(ss, keep) if k]
    a_inv, h = np.linalg.inv(tr["soft_iron"][0]), tr["hard_iron_ut"][0]
    rows = []
    for s in ss:
        m = a_inv @ (np.asarray(s.mag_ut) - h) if s.mag_new else ["", "", ""]
        rows.append([f"{s.t_us * 1e-6:.6f}", *s.gyr_rads, *s.acc_mps2, *m])
    src = write_csv(tmp_path / "sim.csv", rows)
    out = tmp_path / "out.csv"
    assert run_cli(src, "--output", out) == 0
    _, a = read_out(out)
    index = {int(t): i for i, t in enumerate(tr["imu_t_us"][:, 0])}
    q_ns = R.quat_mul(tr["q_nb"][[index[s.t_us] for s in ss]], R.quat_from_matrix(tr["mount_R"][0]))
    decl = math.radians(4.0)                    # the CLI refers heading to magnetic north
    q_ref = R.quat_mul(np.array([math.cos(-decl / 2), 0, 0, math.sin(-decl / 2)]), q_ns)
    e = R.quat_mul(a[:, 1:5], R.quat_conj(q_ref))
    tot = np.degrees(2 * np.arccos(np.clip(np.abs(e[:, 0]), 0, 1)))
    assert np.sqrt(np.mean(tot[300:] ** 2)) < 2.5


def test_broad_npz_fixture(tmp_path):
    """BROAD excerpt (tests/data, CC BY 4.0): the output converted to ENU matches opt_quat in inclination
    (6D; heading of an excerpt start is arbitrary)."""
    src = DATA / "broad05_excerpt.npz"
    out = tmp_path / "out.csv"
    assert run_cli(src, "--output", out, "--no-mag") == 0
    _, a = read_out(out)
    d = np.load(src)
    assert len(a) == len(d["imu_gyr"])
    q_enu = R.quat_mul(Q_ENU_NED, a[:, 1:5])
    ok = np.all(np.isfinite(d["opt_quat"]), axis=1)
    e = R.quat_mul(q_enu[ok], R.quat_conj(d["opt_quat"][ok]))
    inc = np.degrees(2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1)))
    assert np.sqrt(np.mean(inc ** 2)) < 1.5
    assert run_cli(src, "--output", out, "--rate", "100") == 0
    _, b = read_out(out)
    assert abs(len(b) - 700) <= 1
