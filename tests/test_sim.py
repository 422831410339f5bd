"""Board simulator: determinism, protocol conformance, chip model, board timing, faults, CLI paths."""
from __future__ import annotations

import math
import os
import select
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from vimu_mav import protocol as P
from vimu_mav.bno055 import NoiseSpec
from vimu_mav.motion import SCENARIOS, make_motion
from vimu_mav.rotations import (quat_conj, quat_from_matrix, quat_mul, quat_to_matrix, quat_to_rotvec,
                                rotation_matrix)
from vimu_mav.samples import ImuSample, SampleFlags
from vimu_mav.sim import (FAULT_KINDS, LINK_KINDS, BoardSim, SimConfig, parse_fault, truth_path,
                          write_capture)


def wire_bytes(cfg: SimConfig) -> tuple[bytes, BoardSim]:
    sim = BoardSim(cfg)
    return b"".join(w for _, w in sim.wire()), sim


def decode(cfg: SimConfig):
    data, sim = wire_bytes(cfg)
    ev, c = P.decode_all(data)
    return [e for e in ev if isinstance(e, ImuSample)], c, sim


def by_imu(samples, imu):
    return [s for s in samples if s.imu == imu]


# ---------------------------------------------------------------------------------------- basics

def test_deterministic_per_seed():
    cfg = SimConfig(scenario="oscillation_z", duration_s=9.0, seed=3)
    a, _ = wire_bytes(cfg)
    b, _ = wire_bytes(cfg)
    c, _ = wire_bytes(SimConfig(scenario="oscillation_z", duration_s=9.0, seed=4))
    assert a == b
    assert a != c


def test_clean_capture_decodes_without_errors_and_in_time_order():
    cfg = SimConfig(scenario="flight", duration_s=25.0, seed=1, full=True, rate_hz=100.0)
    sim = BoardSim(cfg)
    items = list(sim.wire())
    t = np.array([x[0] for x in items])
    assert np.all(np.diff(t) >= 0) and t[-1] <= 25.1
    ev, c = P.decode_all(b"".join(w for _, w in items))
    assert c.errors == 0 and c.board_resets == 0 and c.log_frames == 3
    assert 24 <= c.status_frames <= 27
    for i in (0, 1):
        ic = c.imu[i]
        assert ic.lost == 0 and ic.duplicates == 0 and ic.i2c_errors == 0
        assert ic.full == ic.frames and abs(ic.frames - 2500) <= 2
    # every sample's t_us is strictly increasing per IMU, and matches the truth's burst times
    tr = sim.truth()
    for i in (0, 1):
        tu = np.array([s.t_us for s in ev if isinstance(s, ImuSample) and s.imu == i])
        assert np.all(np.diff(tu) > 0)
        np.testing.assert_array_equal(tu, tr["imu_t_us"][:, i])


def test_status_frames_announce_config():
    cfg = SimConfig(duration_s=3.0, seed=2, n_imu=3, rate_hz=50.0, unit_sel=P.UNIT_GYR_RADS)
    data, _ = wire_bytes(cfg)
    d = P.StreamDecoder()
    ev = d.feed(data)
    st = d.last_status
    assert st is not None and st.n_imu == 3 and st.fw_version == cfg.fw_version
    assert all(s.unit_sel == P.UNIT_GYR_RADS and s.rate_hz == 50 and s.st_result == 0x0F for s in st.imus)
    # the decoder honours unit_sel: gyro at rest is still about zero rad/s (not 57x off)
    g = np.array([e.gyr_rads for e in ev if isinstance(e, ImuSample)])
    assert np.all(np.abs(g) < 0.05)


# ---------------------------------------------------------------------------------------- chip model

def test_stale_when_polling_faster_than_odr_and_mag_new_rate():
    samples, c, _ = decode(SimConfig(duration_s=6.0, seed=5, rate_hz=200.0, odr_hz=100.0))
    for i in (0, 1):
        frac = c.imu[i].stale / c.imu[i].frames
        assert 0.4 < frac < 0.6
        s = by_imu(samples, i)
        n_mag = sum(1 for x in s if x.flags & SampleFlags.MAG_NEW)
        dur = (s[-1].t_us - s[0].t_us) * 1e-6
        assert 18.0 < n_mag / dur < 22.5            # 20 Hz magnetometer in the chip's own clock
    # polling at the ODR: (almost) no STALE
    _, c2, _ = decode(SimConfig(duration_s=6.0, seed=5, rate_hz=100.0, odr_hz=200.0))
    assert c2.imu[0].stale <= 2


def test_noise_at_rest_matches_configured_density():
    samples, _, sim = decode(SimConfig(duration_s=20.0, seed=6))
    tr = sim.truth()
    for i in (0, 1):                 # CALIB_STAT ramps up after power-on; the die warms up
        cal = np.array([x.calib_stat for x in by_imu(samples, i)])
        lv = np.stack([(cal >> k) & 3 for k in (6, 4, 2, 0)], axis=1)
        assert cal[0] == 0 and cal[-1] == 0xFF and np.all(np.diff(lv, axis=0) >= 0)
        assert tr["temp_c"][-1, i] > tr["temp_c"][0, i] + 0.3
    for i in (0, 1):
        s = by_imu(samples, i)
        a = np.array([x.acc_mps2 for x in s])
        g = np.array([x.gyr_rads for x in s])
        q_a, q_g = 0.01, math.radians(1 / 16)
        sa = math.hypot(tr["acc_noise_mps2"][i], q_a / math.sqrt(12))
        sg = math.hypot(tr["gyr_noise_rads"][i], q_g / math.sqrt(12))
        # configured: 150 µg/√Hz and 0.014 °/s/√Hz over the 50 Hz Nyquist band, ±20 % chip spread
        assert 0.8 * 150e-6 * 9.80665 * math.sqrt(50) <= tr["acc_noise_mps2"][i] <= 1.2 * 150e-6 * 9.80665 * math.sqrt(50)
        np.testing.assert_allclose(a.std(axis=0), sa, rtol=0.12)
        np.testing.assert_allclose((g - g.mean(axis=0)).std(axis=0), sg, rtol=0.15)


@pytest.mark.parametrize("mount", ["ROLL_180_YAW_90", "PITCH_90", "ROLL_90_PITCH_68_YAW_293"])
def test_gravity_in_sensor_frame_follows_mount(mount):
    cfg = SimConfig(duration_s=5.0, seed=7, mounts=("NONE", mount))
    samples, _, sim = decode(cfg)
    tr = sim.truth()
    R_nb = quat_to_matrix(tr["q_nb"][0])
    f_b = R_nb.T @ np.array([0.0, 0.0, -9.80665])
    np.testing.assert_allclose(tr["mount_R"][1], rotation_matrix(mount))
    for i in (0, 1):
        a = np.array([x.acc_mps2 for x in by_imu(samples, i)]).mean(axis=0)
        expect = tr["acc_scale"][i] @ (tr["mount_R"][i].T @ f_b) + tr["acc_bias_mps2"][:, i].mean(axis=0)
        np.testing.assert_allclose(a, expect, atol=0.01)
        # and without the error terms within what they can explain
        np.testing.assert_allclose(a, tr["mount_R"][i].T @ f_b, atol=0.35)


def test_lever_arm_specific_force_under_spin():
    cfg = SimConfig(scenario="oscillation_z", duration_s=12.0, seed=8, levers_m=((0.05, 0.0, 0.0),
                                                                                   (-0.05, 0.03, 0.0)),
                    noise=NoiseSpec(acc_bias_mps2=0.0))
    samples, _, sim = decode(cfg)
    tr = sim.truth()
    for i in (0, 1):
        s = by_imu(samples, i)
        idx = {int(t): k for k, t in enumerate(tr["imu_t_us"][:, i])}
        rows = np.array([idx[x.t_us] for x in s])
        t_samp = tr["imu_sample_t_s"][rows, i]
        mo = sim.motion.eval(t_samp)
        r = tr["lever_m"][i]
        # independent formula: ω×(ω×r) + α×r, rotated into the sensor axes
        lever = np.cross(mo.alpha_body_rads2, r) + np.cross(mo.gyr_body_rads, np.cross(mo.gyr_body_rads, r))
        R = tr["mount_R"][i]
        g_b = np.einsum("nji,j->ni", quat_to_matrix(mo.q_nb), np.array([0, 0, -9.80665]))
        a = np.array([x.acc_mps2 for x in s])
        pred_s = (g_b + lever) @ R @ tr["acc_scale"][i].T + tr["acc_bias_mps2"][rows, i]
        resid = a - pred_s
        lever_s = lever @ R
        assert np.abs(lever_s).max() > 0.2                          # the effect is there ...
        assert np.sqrt(np.mean(resid ** 2)) < 0.02                  # ... and modelled to noise level
        # the lever term is needed: leaving it out is much worse
        assert np.sqrt(np.mean((resid + lever_s @ tr["acc_scale"][i].T) ** 2)) > 3 * np.sqrt(np.mean(resid ** 2))


def test_chip_quaternion_frame_convention():
    cfg = SimConfig(scenario="tumble", duration_s=12.0, seed=9, full=True)
    samples, c, sim = decode(cfg)
    tr = sim.truth()
    qen = tr["q_chip_earth_ned"]
    for i in (0, 1):
        s = by_imu(samples, i)
        assert all(x.quat is not None for x in s)
        idx = {int(t): k for k, t in enumerate(tr["imu_t_us"][:, i])}
        rows = np.array([idx[x.t_us] for x in s])
        mo = sim.motion.eval(tr["imu_sample_t_s"][rows, i])
        q_bs = quat_from_matrix(tr["mount_R"][i])
        q_model = quat_mul(qen, quat_mul(mo.q_nb, q_bs))
        q_chip = np.array([x.quat for x in s])
        err = np.degrees(np.linalg.norm(quat_to_rotvec(quat_mul(q_chip, quat_conj(q_model))), axis=1))
        assert err.max() < 3.5 and err.mean() > 0.05               # a decent, imperfect fusion


def test_saturation_at_configured_range():
    # yaw oscillation peaks at about 141 °/s: clipped at a ±125 °/s range, not at the default ±2000
    samples, c, _ = decode(SimConfig(scenario="oscillation_z", duration_s=9.0, seed=10, gyr_range_dps=125))
    g = np.degrees(np.array([x.gyr_rads for x in by_imu(samples, 0)]))
    assert np.abs(g).max() == pytest.approx(125.0, abs=0.1)
    assert c.imu[0].saturated > 0
    _, c2, _ = decode(SimConfig(scenario="oscillation_z", duration_s=9.0, seed=10))
    assert c2.imu[0].saturated == 0


def test_gyro_scale_option():
    cfg = dict(scenario="oscillation_z", duration_s=9.0, seed=11)
    s16, _, _ = decode(SimConfig(**cfg))
    s16k, _, _ = decode(SimConfig(**cfg, gyr_lsb_dps=16.384))
    g1 = np.array([x.gyr_rads[2] for x in by_imu(s16, 0)])
    g2 = np.array([x.gyr_rads[2] for x in by_imu(s16k, 0)])
    big = np.abs(g1) > 1.0
    assert np.median(g2[big] / g1[big]) == pytest.approx(1.024, abs=0.002)


# ---------------------------------------------------------------------------------------- board

def test_t_us_wrap():
    t0 = (1 << 32) - 2_000_000
    cfg = SimConfig(duration_s=5.0, seed=12, t0_us=t0)
    samples, c, sim = decode(cfg)
    assert c.errors == 0 and c.imu[0].lost == 0
    tu = np.array([x.t_us for x in by_imu(samples, 0)])
    assert tu[0] > t0 and tu[-1] > 1 << 32 and np.all(np.diff(tu) > 0)
    np.testing.assert_array_equal(tu, sim.truth()["imu_t_us"][:, 0])
    raw_t = tu & 0xFFFFFFFF
    assert raw_t.min() < 3_000_000 < raw_t.max()              # the u32 field itself wrapped


def test_board_reset():
    cfg = SimConfig(duration_s=6.0, seed=13, faults=("board:reset:2.5:3.0",))
    data, sim = wire_bytes(cfg)
    d = P.StreamDecoder()
    ev = d.feed(data)
    c = d.counters
    assert c.board_resets == 1 and c.errors == 0 and c.log_frames == 6
    s0 = [e for e in ev if isinstance(e, ImuSample) and e.imu == 0]
    assert len({e.boot_id for e in s0}) == 2
    t = np.array([e.t_us for e in s0])
    assert np.all(np.diff(t) > 0)                                   # the decoder keeps time monotonic
    tr = sim.truth()
    assert set(tr["boot"].tolist()) == {0, 1}
    # each truth row names the boot_id its STATUS carried, which the samples of that boot carry too
    ids = [e.boot_id for e in s0]
    assert [int(tr["boot_id"][tr["boot"] == b][0]) for b in (0, 1)] == [ids[0], ids[-1]]
    gap = np.diff(tr["t_s"]).max()
    assert 0.45 < gap < 0.6


def test_boot_frames_come_first_even_at_high_rate():
    cfg = SimConfig(duration_s=3.0, seed=21, rate_hz=1000.0, odr_hz=1000.0, n_imu=1, unit_sel=P.UNIT_ACC_MG,
                    stretch_prob=0.0,
                    faults=("board:reset:1:1.2",))
    bodies = [b for _, b in BoardSim(cfg).bodies()]
    types = [b[0] for b in bodies]
    assert types[:2] == [P.MSG_STATUS, P.MSG_LOG]
    k = [j for j, b in enumerate(bodies) if b[0] == P.MSG_STATUS and j > 0]
    boot2 = next(j for j in k if bodies[j - 1][0] == P.MSG_IMU_RAW and struct.unpack_from("<H", bodies[j], 10)
                 != struct.unpack_from("<H", bodies[0], 10))
    assert types[boot2 + 1] == P.MSG_LOG
    ev, c = P.decode_all(b"".join(P.frame(b) for b in bodies))
    assert c.board_resets == 1 and c.imu[0].reorders == 0 and c.imu[0].lost == 0
    assert c.imu[0].overruns == 0                 # polling starts after the boot frames, none is missed
    acc = np.array([e.acc_mps2 for e in ev if isinstance(e, ImuSample)])
    assert np.all(np.abs(np.linalg.norm(acc, axis=1) - 9.81) < 0.5)    # mg scaling honoured from the start


def test_crystal_drift_between_board_and_true_time():
    sim = BoardSim(SimConfig(duration_s=10.0, seed=14, drift_ppm=50.0))
    tr = sim.truth()
    slope = np.polyfit(tr["t_s"], tr["t_us"] * 1e-6, 1)[0]
    assert slope == pytest.approx(1 + 50e-6, abs=2e-6)


def test_bus_jitter_and_overrun_at_high_rate():
    cfg = SimConfig(duration_s=4.0, seed=15, rate_hz=800.0, odr_hz=1000.0, stretch_prob=0.05)
    samples, c, sim = decode(cfg)
    tr = sim.truth()
    d01 = tr["imu_t_us"][:, 1] - tr["imu_t_us"][:, 0]
    assert d01.min() >= 500 and d01.max() > 2000                 # burst length plus stretching tails
    assert c.imu[0].overruns > 0
    assert d_last_status(samples, sim) > 0


def test_uart_overflow_drops_frames_with_overrun():
    cfg = SimConfig(duration_s=3.0, seed=15, rate_hz=400.0, full=True, baud=115200)
    samples, c, sim = decode(cfg)
    # seq is assigned when sampled: a frame lost in the TX buffer is a seq gap, and the next one says so
    assert c.errors == 0 and c.imu[0].lost > 0 and c.imu[0].overruns == c.imu[0].gaps
    assert d_last_status(samples, sim) > 0
    # 38-byte frames at 115200 baud: about 2 x 140 fit per second, not 2 x 400
    assert c.imu[0].frames < 0.5 * 400 * 3


def test_ext_clock_flag_and_full_mode_rate():
    samples, c, _ = decode(SimConfig(duration_s=3.0, seed=20, ext_clock=True, full=True, rate_hz=200.0))
    assert all(s.flags & SampleFlags.EXT_CLOCK for s in samples)
    assert 0.4 < c.imu[0].stale / c.imu[0].frames < 0.6           # fusion output is 100 Hz
    with pytest.raises(ValueError, match="fixed 100 Hz"):
        SimConfig(full=True, odr_hz=400.0)


def d_last_status(samples, sim) -> int:
    data = b"".join(w for _, w in sim.wire())
    d = P.StreamDecoder()
    d.feed(data)
    return d.last_status.imus[0].frames_dropped


# ---------------------------------------------------------------------------------------- faults

def test_parse_fault_grammar():
    f = parse_fault("1:gyro_bias_step:2:3.5:4")
    assert (f.target, f.kind, f.t0_s, f.t1_s, f.value) == (1, "gyro_bias_step", 2.0, 3.5, 4.0)
    assert parse_fault("link:drop:1:2").target is None
    for bad in ("0:nonsense:1:2", "0:stuck:2:1", "link:stuck:1:2", "0:drop:1:2", "0:stuck:a:b", "stuck:1:2"):
        with pytest.raises(ValueError, match="IMU:KIND:T0:T1"):
            parse_fault(bad)
    assert set(FAULT_KINDS) >= {"stuck", "dropout", "noise", "gyro_bias_step", "acc_bias_step",
                                "gyro_bias_ramp", "saturation", "i2c_error", "calib_drop",
                                "mag_disturbance", "reset", "corrupt", "truncate", "drop", "duplicate"}
    with pytest.raises(ValueError, match="targets IMU 3"):
        SimConfig(faults=("3:noise:1:2",))


def _keyed(samples):
    return {(s.imu, s.t_us): s for s in samples}


def _sig(s: ImuSample):
    return (s.raw.acc, s.raw.gyr, s.raw.mag, s.raw.calib_stat, s.flags)


IMU_FAULTS = sorted(set(FAULT_KINDS) - LINK_KINDS - {"reset"})


@pytest.mark.parametrize("kind", IMU_FAULTS)
def test_each_imu_fault_changes_data_in_its_window_only(kind):
    base = dict(scenario="oscillation_z", duration_s=8.0, seed=16)
    T0, T1 = 4.0, 5.5
    clean, _, sim = decode(SimConfig(**base))
    faulty, _, _ = decode(SimConfig(**base, faults=(f"1:{kind}:{T0}:{T1}",)))
    t_s = lambda s: (s.t_us - 0) * 1e-6 / (1 + sim.drift_ppm * 1e-6)   # noqa: E731
    kc, kf = _keyed(clean), _keyed(faulty)
    inside = outside = 0
    for key, sc in kc.items():
        sf = kf.get(key)
        differs = sf is None or _sig(sf) != _sig(sc)
        if not differs:
            continue
        assert key[0] == 1, f"{kind} on IMU 1 changed IMU 0"
        t = t_s(sc)
        # the first samples after T1 may differ in STALE/MAG_NEW (they compare with the last burst)
        assert T0 - 0.025 <= t < T1 + 0.06, f"{kind} changed a sample at {t:.3f} s"
        inside += 1
    n_window = sum(1 for (i, _), s in kc.items() if i == 1 and T0 + 0.02 < t_s(s) < T1 - 0.02)
    need = 0.5 if kind in ("gyro_bias_ramp", "calib_drop") else 0.9
    assert inside >= need * n_window, f"{kind}: only {inside} of {n_window} window samples changed"
    assert set(kf) <= set(kc)
    del outside


def test_fault_truth_and_flags():
    cfg = SimConfig(duration_s=6.0, seed=17, faults=("0:gyro_bias_step:2:4:3", "1:i2c_error:1:2:0.5",
                                                     "0:stuck:4.5:5.5"))
    samples, c, sim = decode(cfg)
    tr = sim.truth()
    inwin = (tr["t_s"] > 2.05) & (tr["t_s"] < 3.95)
    before = (tr["t_s"] > 1.0) & (tr["t_s"] < 1.9)
    step = tr["gyr_bias_rads"][inwin, 0].mean(axis=0) - tr["gyr_bias_rads"][before, 0].mean(axis=0)
    np.testing.assert_allclose(np.degrees(step), 3.0, atol=0.05)
    assert 30 < c.imu[1].i2c_errors < 70
    bad = [s for s in by_imu(samples, 1) if not s.valid]
    assert all(s.raw.acc == (0, 0, 0) for s in bad)
    stuck = [s for s in by_imu(samples, 0) if 4.55e6 < s.t_us < 5.45e6]
    assert stuck and all(s.stale for s in stuck)
    assert tr["faults"].tolist() == ["0:gyro_bias_step:2:4:3", "1:i2c_error:1:2:0.5", "0:stuck:4.5:5.5"]


@pytest.mark.parametrize("kind", sorted(LINK_KINDS))
def test_link_fault_counters(kind):
    cfg = SimConfig(duration_s=5.0, seed=18, faults=(f"link:{kind}:1:3:{2 if kind == 'corrupt' else 0.3}",))
    data, sim = wire_bytes(cfg)
    st = sim.link_stats
    ev, c = P.decode_all(data)
    lost = sum(ic.lost for ic in c.imu.values())
    dups = sum(ic.duplicates for ic in c.imu.values())
    damaged = sum(st["damaged_imu"].values())
    if kind in ("corrupt", "truncate"):
        n = st["corrupted"] + st["truncated"]
        assert n > 50 and c.errors == n
        assert lost == damaged
    elif kind == "drop":
        assert st["dropped"] > 50 and c.errors == 0
        assert lost == sum(st["dropped_imu"].values())
    else:
        assert st["duplicated"] > 50 and c.errors == 0
        assert dups == sum(st["duplicated_imu"].values()) and lost == 0


def test_overlapping_truncations_cut_every_frame_and_never_stop_the_link():
    """Two truncation faults over the same second may both hit a frame: the second cuts what the first left
    (down to one byte and the delimiter) and the frames still all arrive damaged, each counted once by the
    decoder (bench/fault_combos.py --seed 7, case 20 stopped the simulator here)."""
    cfg = SimConfig(duration_s=3.0, seed=28, faults=("link:truncate:1:2:1", "link:truncate:1:2:1"))
    data, sim = wire_bytes(cfg)
    st = sim.link_stats
    ev, c = P.decode_all(data)
    damaged = sum(st["damaged_imu"].values())
    assert damaged > 100 and st["truncated"] > damaged
    assert sum(ic.lost for ic in c.imu.values()) == damaged
    assert c.errors >= damaged


# ---------------------------------------------------------------------------------------- motion

@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenarios_truth_is_consistent(name):
    D = 90.0 if name in ("flight", "hover") else 30.0
    m = make_motion(name, D, seed=1)
    t = np.linspace(0.0, D, int(D * 1000) + 1)
    s = m.eval(t)
    dt = t[1] - t[0]
    w_fd = quat_to_rotvec(quat_mul(quat_conj(s.q_nb[:-1]), s.q_nb[1:])) / dt
    np.testing.assert_allclose(w_fd, 0.5 * (s.gyr_body_rads[1:] + s.gyr_body_rads[:-1]), atol=2e-3)
    v_fd = np.diff(s.pos_ned_m, axis=0) / dt
    np.testing.assert_allclose(v_fd, 0.5 * (s.vel_ned_mps[1:] + s.vel_ned_mps[:-1]), atol=1e-4)
    # rests at both ends (except the static scenario, which rests throughout)
    for k in (0, -1):
        assert np.abs(s.gyr_body_rads[k]).max() < 1e-9 and np.abs(s.vel_ned_mps[k]).max() < 1e-9
    if name == "tumble":
        assert np.degrees(np.abs(s.euler_rad[:, 1]).max()) > 100
    if name == "flight":
        tilt = np.degrees(np.arccos(np.clip(quat_to_matrix(s.q_nb)[:, 2, 2], -1, 1)))
        assert 15 < tilt.max() < 35 and s.pos_ned_m[:, 2].min() < -2.0
    if name == "hover":     # the same take-off, turns and climbs, holding position: no translation
        tilt = np.degrees(np.arccos(np.clip(quat_to_matrix(s.q_nb)[:, 2, 2], -1, 1)))
        assert np.abs(s.pos_ned_m[:, :2]).max() < 1e-9 and s.pos_ned_m[:, 2].min() < -2.0
        assert 1 < tilt.max() < 5 and np.degrees(np.ptp(s.euler_rad[:, 2])) > 80
    if name == "mag_cal":
        z = quat_to_matrix(s.q_nb)[:, 2, :]        # NED down in body axes: covers the sphere
        assert all(z[:, k].max() > 0.8 and z[:, k].min() < -0.8 for k in range(3))


# ---------------------------------------------------------------------------------------- CLI / I/O

def test_write_capture_and_cli(tmp_path, capsys):
    from vimu_mav.cli import main
    out = tmp_path / "cap.bin"
    assert main(["sim", "--scenario", "circle", "--duration", "11", "--seed", "2", "--fault",
                 "0:noise:2:3", "--out", str(out)]) == 0
    tr = np.load(truth_path(out))
    for key in ("t_s", "t_us", "q_nb", "gyr_body_rads", "acc_ned_mps2", "vel_ned_mps", "pos_ned_m",
                "mount_R", "lever_m", "gyr_bias_rads", "acc_bias_mps2", "mag_earth_ned_ut", "faults", "config"):
        assert key in tr.files
    assert tr["t_us"].dtype == np.int64 and tr["mount_R"].shape == (2, 3, 3)
    assert abs(np.abs(tr["pos_ned_m"][:, :2]).max() - 0.05) < 0.005
    ev, c = P.decode_all(out.read_bytes())
    assert c.errors == 0 and c.imu[0].frames > 1000
    stats = write_capture(SimConfig(scenario="circle", duration_s=11, seed=2, faults=("0:noise:2:3",)),
                          tmp_path / "b.bin")
    assert (tmp_path / "b.bin").read_bytes() == out.read_bytes() and stats["frames"] > 2000
    capsys.readouterr()
    assert main(["sim", "--list"]) == 0
    txt = capsys.readouterr().out
    assert all(k in txt for k in list(SCENARIOS) + list(FAULT_KINDS))
    assert main(["sim", "--fault", "0:bogus:1:2", "--out", str(out)]) == 2


def test_pty_streams_in_real_time():
    proc = subprocess.Popen([sys.executable, "-m", "vimu_mav", "sim", "--pty", "--duration", "1.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        r, _, _ = select.select([proc.stdout], [], [], 20.0)
        assert r, "no pty path printed"
        path = proc.stdout.readline().decode().strip()
        assert path.startswith("/dev/pts/")
        fd = os.open(path, os.O_RDONLY | os.O_NOCTTY)
        data = bytearray()
        t_end = time.monotonic() + 15.0
        while time.monotonic() < t_end:
            r, _, _ = select.select([fd], [], [], 0.5)
            if r:
                try:
                    chunk = os.read(fd, 65536)
                except OSError:
                    break
                if not chunk:
                    break
                data += chunk
            elif proc.poll() is not None:
                break
        os.close(fd)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    ev, c = P.decode_all(bytes(data))
    assert c.frames_ok > 100
    assert c.errors <= 1          # the frame in flight when the reader opened may be cut


def test_can_stream_on_virtual_bus():
    can = pytest.importorskip("can")
    canbus = pytest.importorskip("vimu_mav.canbus")
    from vimu_mav.sim import _stream_can
    rx = can.Bus(interface="virtual", channel="vimu-sim-test")
    try:
        sim = BoardSim(SimConfig(duration_s=1.0, seed=19))
        assert _stream_can(sim, "can://virtual/vimu-sim-test", realtime=False) == 0
        ids = []
        while True:
            msg = rx.recv(timeout=0.2)
            if msg is None:
                break
            ids.append(msg.arbitration_id)
        expect = sum(len(canbus.body_to_can(b)) for _, b in BoardSim(SimConfig(duration_s=1.0, seed=19)).bodies())
        assert len(ids) == expect and 0x100 in ids and 0x110 in ids
        # the command line path, paced in real time
        from vimu_mav.cli import main
        assert main(["sim", "--can", "can://virtual/vimu-sim-test", "--duration", "0.5", "--seed", "19"]) == 0
        n = 0
        while rx.recv(timeout=0.2) is not None:
            n += 1
        assert n > 200
        assert main(["sim", "--can", "virtual/x", "--duration", "0.5"]) == 2
    finally:
        rx.shutdown()
