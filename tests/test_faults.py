"""Every single-IMU fault kind of the board simulator, through the decoder, the virtual IMU and the
attitude estimator, against ground truth: detection latency and the fused attitude error bounded."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav.ahrs import make_estimator
from vimu_mav.align import MountConfig
from vimu_mav.config import load_config
from vimu_mav.fusion import FusionParams
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.protocol import decode_all
from vimu_mav.samples import FaultReason, Health, ImuSample, SampleFlags
from vimu_mav.sim import BoardSim, SimConfig

from simmounts import sim_mounts

T0, T1 = 8.0, 16.0


def simulate(cfg: SimConfig, params: FusionParams | None = None, service_estimator: bool = False):
    """Returns (epoch times s, fused-estimator error deg, per-IMU estimator errors deg, weights, events).

    The fused attitude is the service's: its pure core (``Pipeline``: the virtual IMU, the estimator on it,
    and after an exclusion the switch to the healthy IMU's lane, with that IMU's gyro bias); beside it the
    same estimator (the library's defaults) on each body-frame IMU alone. ``service_estimator``: the
    pipeline's estimator with the service's embedded configuration (its τ_acc), as the benchmarks run it."""
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(w for _, w in sim.wire()))
    truth = sim.truth()
    mounts = [MountConfig(R.tolist(), tuple(lever.tolist()), tuple(truth["hard_iron_ut"][k].tolist()),
                          np.linalg.inv(truth["soft_iron"][k]).tolist())
              for k, (R, lever) in enumerate(sim.mounts)]
    est = load_config(None).estimator if service_estimator else None
    pipe = Pipeline(PipelineConfig(mounts=tuple(mounts), fusion=params or FusionParams(),
                                   estimator_params=est.params if est is not None else None))
    vi = pipe.fusion
    kept: list = []
    pipe.fusion_log = kept
    per = [make_estimator("quaternion") for _ in range(cfg.n_imu)]
    last = [None] * cfg.n_imu
    m = truth["mag_earth_ned_ut"]
    d = math.atan2(m[1], m[0])
    qd = np.array([math.cos(d / 2), 0, 0, math.sin(d / 2)])   # magnetic -> true north
    ts, ef, ek, ws = [], [], [], []

    def err(q, qt):
        q = np.asarray(q)
        qw = np.array([qd[0] * q[0] - qd[3] * q[3], qd[0] * q[1] - qd[3] * q[2],
                       qd[0] * q[2] + qd[3] * q[1], qd[0] * q[3] + qd[3] * q[0]])
        return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(qw, qt))))))

    for ev in events:
        for e in pipe.step(ev):                 # a push may close two epochs: each has its own samples
            for b in e.per_imu:
                k = b.imu
                dk = 0.01 if last[k] is None or b.t_us - last[k] > 50_000 else (b.t_us - last[k]) * 1e-6
                last[k] = b.t_us
                per[k].update(b.gyr_rads, b.acc_mps2, b.mag_ut, dk)
            i = int(np.clip(np.searchsorted(truth["t_us"], e.t_us, "right") - 1, 0, len(truth["t_us"]) - 1))
            qt = truth["q_nb"][i]
            ts.append(e.t_us * 1e-6)
            ef.append(err(e.nav.q_nb, qt))
            ek.append([err(p.quat, qt) for p in per])
            ws.append([h.weight for h in e.virtual.health])
    return np.array(ts), np.array(ef), np.array(ek), np.array(ws), kept + list(vi.events)


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def first_attributed_exclusion(events, imu):
    for e in events:
        if e.imu == imu and e.new == Health.EXCLUDED and not e.reasons & FaultReason.UNRESOLVED:
            return e
    return None


# kind, VALUE (vector norms per issue 6: 5 °/s, 1 m/s²), latency bound s, expected reason bit
CASES = [
    ("stuck", None, 0.3, FaultReason.STUCK),
    ("dropout", None, 0.05, FaultReason.TIMEOUT),
    ("noise", 10.0, 1.0, FaultReason.NOISE),
    ("gyro_bias_step", 5.0 / math.sqrt(3), 1.0, FaultReason.DISAGREE_GYR),
    ("acc_bias_step", 1.0 / math.sqrt(3), 1.0, FaultReason.DISAGREE_ACC),
    ("i2c_error", 1.0, 0.2, FaultReason.I2C_ERRORS),
    ("saturation", None, 0.2, FaultReason.SATURATION),
]


@pytest.mark.parametrize("kind,value,max_s,reason", CASES, ids=[c[0] for c in CASES])
def test_fault_on_static_board(kind, value, max_s, reason):
    imu = 1
    spec = f"{imu}:{kind}:{T0:g}:{T1:g}" + ("" if value is None else f":{value:g}")
    cfg = SimConfig(scenario="static", duration_s=T1 + 1.0, seed=3, n_imu=2, faults=(spec,))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, imu)
    assert e is not None, [x.text for x in ev]
    lat = e.t_us * 1e-6 - T0
    assert 0.0 <= lat <= max_s, lat
    assert e.reasons & reason, e.text
    assert first_attributed_exclusion(ev, 0) is None, [x.text for x in ev]
    if kind == "dropout":
        assert lat * cfg.rate_hz <= 5.0           # timeout within 5 sample periods
    # during the fault, the fused attitude error stays within 1.2 × that of the healthy IMU alone
    win = (t >= T0) & (t < T1)
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 0]) + 0.05, (rms(ef[win]), rms(ek[win, 0]))
    assert np.all(w[(t > T0 + max_s + 0.05) & (t < T1), imu] == 0.0)


def test_gyro_bias_ramp_on_static_board():
    """0.2 °/s per s on every axis (0.35 °/s² in norm): the slow gate (0.5 °/s at rest) sees it before
    the bias reaches the 2 °/s fast gate; attributed and excluded no later than 1.5 s after that."""
    cfg = SimConfig(scenario="static", duration_s=20.0, seed=4, n_imu=2, faults=("0:gyro_bias_ramp:5:20:0.2",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.reasons & FaultReason.DISAGREE_GYR
    t_gate = 5.0 + 2.0 / (0.2 * math.sqrt(3))
    assert 6.0 <= e.t_us * 1e-6 <= t_gate + 1.5
    assert first_attributed_exclusion(ev, 1) is None
    win = t >= 5.0
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1]) + 0.05


def test_gyro_bias_ramp_in_flight_is_excluded_before_it_reaches_the_fast_gate():
    """In flight the slow gate allows for the unsynchronised chips' skew per axis, T·LP(|ω̇_c|), and for
    scale on LP(|ω|): this board's 0.35 °/s² ramp is set aside 3.7 s after its onset (held out while
    unresolved, 2 s before the bias reaches the 2 °/s fast gate; 3.8 s with attr_slow_start 0) and
    attributed later; with the skew allowance on |ω̇| for every axis the hold came at 4.3 s, with
    0.86 °/s + 0.01·|ω| at 6.0 s. The fused attitude stays within 1.2 × the healthy IMU's over the
    fault (1.05)."""
    cfg = SimConfig(scenario="flight", duration_s=30.0, seed=0, n_imu=2, faults=("0:gyro_bias_ramp:15:30:0.2",))
    t, ef, ek, w, ev = simulate(cfg)
    out = next((x for x in ev if x.new == Health.EXCLUDED), None)
    assert out is not None and out.imu == 0 and out.reasons & FaultReason.DISAGREE_GYR, [x.text for x in ev]
    assert out.t_us * 1e-6 - 15.0 <= 4.0, out.text
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.reasons & FaultReason.DISAGREE_GYR, [x.text for x in ev]
    assert first_attributed_exclusion(ev, 1) is None
    win = t >= 15.0
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1])


def first_exclusion_of(cfg: SimConfig, params: FusionParams, imu: int):
    """Run ``cfg``; every exclusion is of IMU ``imu`` (the faulty one). Returns its first exclusion event
    and the run (epoch times, fused and per-IMU errors, events)."""
    t, ef, ek, w, ev = simulate(cfg, params)
    out = [x for x in ev if x.new == Health.EXCLUDED]
    assert out and all(x.imu == imu for x in out), [x.text for x in ev]
    return out[0], t, ef, ek, ev


def test_two_imu_ramp_is_attributed_by_the_references_started_before_the_slow_gate_fires():
    """attr_slow_start: the reference checks start when the slow statistic passes 0.6 of its gate, and
    attribute once it passes 1, before its accumulated excess persists. This board's ramp on IMU 0 is
    attributed at 18.76 s, without an unresolved hold; with the checks started only once the gate holds
    excess (attr_slow_start 0) IMU 1 was held alone at 19.64 s and the fault attributed at 19.74 s."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=3, n_imu=2, faults=("0:gyro_bias_ramp:15:30:0.2",))
    first = {}
    for start in (0.6, 0.0):
        first[start], t, ef, ek, _ = first_exclusion_of(cfg, FusionParams(attr_slow_start=start), 0)
        win = t >= 15.0
        assert rms(ef[win]) <= 1.2 * rms(ek[win, 1])
    early, late = first[0.6], first[0.0]
    assert early.reasons & FaultReason.REFERENCE and not early.reasons & FaultReason.UNRESOLVED, early.text
    assert late.reasons & FaultReason.UNRESOLVED, late.text
    assert early.t_us * 1e-6 - 15.0 <= 4.3
    assert early.t_us <= late.t_us - 500_000


def test_two_imu_ramp_with_early_checks_is_held_out_sooner_on_the_slow_gates_excess():
    """slow_excess_gain: once the reference checks run early, the slow gate's excess over 1 counts 4×
    (one sample still adds at most (cusum_step − 1)·dt). This board's ramp on IMU 1 is set aside (IMU 0
    held alone, the references not yet decisive) at 19.24 s against 19.35 s with a gain of 1, IMU 0 is
    never excluded, and the fault is attributed later. (Before the gravity reference was compared along
    the disagreement only, which supports the choice to hold sooner: 19.28 s against 19.84 s.)"""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=2, n_imu=2, faults=("1:gyro_bias_ramp:15:30:0.2",))
    first = {}
    for gain in (4.0, 1.0):
        first[gain], _, _, _, ev = first_exclusion_of(cfg, FusionParams(slow_excess_gain=gain), 1)
        assert first_attributed_exclusion(ev, 1) is not None
    fast, slow = first[4.0], first[1.0]
    assert fast.reasons & FaultReason.UNRESOLVED and fast.reasons & FaultReason.DISAGREE_GYR, fast.text
    assert fast.t_us <= slow.t_us - 100_000


def test_three_imu_ramp_is_excluded_sooner_on_the_ranked_slow_residuals_excess():
    """slow_excess_gain with three IMUs: each one's slow residual is to its partner of middle rank, which
    attributes the fault by itself, so once it passes 1 its excess counts 4× as the two-IMU rule's does
    after an early start. This board's ramp on IMU 0 passes 1 at 18.04 s and is excluded, attributed,
    at 18.27 s, against 18.53 s when the excess counted once."""
    cfg = SimConfig(scenario="flight", duration_s=30.0, seed=0, n_imu=3, faults=("0:gyro_bias_ramp:15:30:0.2",))
    first = {}
    for gain in (4.0, 1.0):
        first[gain], t, ef, ek, _ = first_exclusion_of(cfg, FusionParams(slow_excess_gain=gain), 0)
        win = t >= 15.0
        assert rms(ef[win]) <= 1.2 * min(rms(ek[win, 1]), rms(ek[win, 2]))
    fast, slow = first[4.0], first[1.0]
    assert fast.reasons & FaultReason.DISAGREE_GYR and not fast.reasons & FaultReason.UNRESOLVED, fast.text
    assert fast.t_us * 1e-6 - 15.0 <= 3.4, fast.text
    assert fast.t_us <= slow.t_us - 150_000, (fast.text, slow.text)


def test_a_hover_ramp_is_told_apart_by_gravity_during_an_altitude_change():
    """In this hover an altitude change (vertical acceleration 0.4–0.9 m/s², 14–20 s) keeps | |f| − g |
    above attr_calm_mps2 through the ramp's first seconds, without tilting f. A gravity reference on calm
    epochs only (attr_calm_only) leaves the field direction alone, whose error is as large as the early
    separation: IMU 1, the healthy one, is set aside at 18.34 s and the faulty IMU 2 held alone until
    20.70 s. Compared along the disagreement, with the common error across it added to the separation
    required, gravity holds the healthy IMU from the start (the service's output: fused 0.59° against 1.08°;
    0.69° against 2.52° before this test ran the service's lane switch). (With the slow
    gate at 0.5 °/s and offsets over 120 s, seed 6's ramp on IMU 1 showed the same, 1.27° against 2.97°.)
    The calm-only run also goes without attr_hold_gravity_ratio, which compares gravity along the
    disagreement for the hold whatever attr_calm_only says, and with it holds the healthy IMU here too."""
    cfg = SimConfig(scenario="hover", duration_s=30.0, seed=3, n_imu=2, faults=("1:gyro_bias_ramp:15:30:0.2",))
    first, t, ef, ek, _ = first_exclusion_of(cfg, FusionParams(), 1)
    assert first.t_us * 1e-6 - 15.0 <= 3.7
    t2, ef2, _, _, ev2 = simulate(cfg, FusionParams(attr_calm_only=True, attr_hold_gravity_ratio=0.0))
    set_aside = [e for e in ev2 if e.new == Health.EXCLUDED and e.imu == 0]
    assert set_aside and set_aside[0].reasons & FaultReason.UNRESOLVED, [e.text for e in ev2]
    win = t >= 15.0
    assert rms(ef[win]) <= 0.6 * rms(ef2[t2 >= 15.0]), (rms(ef[win]), rms(ef2[t2 >= 15.0]))


def test_a_gravity_anchor_taken_in_motion_is_kept_when_it_has_gathered_more_separation_than_error():
    """attr_keep_anchor: this hover ramp's reference checks start during an altitude change, the gravity
    anchor taken in motion. At the first calm epoch it had separated the two IMUs by more along their
    disagreement than the common error across it: kept, the faulty IMU is set aside at 18.15 s;
    re-taken, the separation starts again from zero, 18.39 s. (With the slow gate at 0.5 °/s and
    offsets over 120 s, 18.24 s against 18.63 s: there the checks started at 17.29 s, the calm epoch
    at 18.0 s, 0.006 rad along against 0.003 rad across.)"""
    cfg = SimConfig(scenario="hover", duration_s=30.0, seed=2, n_imu=2, faults=("1:gyro_bias_ramp:15:30:0.2",))
    first = {keep: first_exclusion_of(cfg, FusionParams(attr_keep_anchor=keep), 1)[0] for keep in (True, False)}
    assert all(e.reasons & FaultReason.UNRESOLVED for e in first.values()), [e.text for e in first.values()]
    assert first[True].t_us <= first[False].t_us - 200_000


def test_a_clear_gravity_separation_chooses_the_hold_before_a_weak_integrated_evidence():
    """attr_hold_gravity_ratio: this hover board's faster ramp (0.35 °/s² per axis) on IMU 2 is split
    unresolved at 17.69 s. The statistics integrated over the hold's wait favoured the faulty IMU by
    0.0006 rad·s, while gravity along the disagreement lay 0.0054 rad from IMU 1's accelerometer and
    0.0122 rad from IMU 2's, more apart than the common error across: with the gravity comparison first
    IMU 2 is the one set aside; without it (0) IMU 1, the healthy one, was, for 1.0 s."""
    cfg = SimConfig(scenario="hover", duration_s=30.0, seed=8, n_imu=2, faults=("1:gyro_bias_ramp:15:30:0.35",))
    first, t, ef, ek, _ = first_exclusion_of(cfg, FusionParams(), 1)
    assert first.reasons & FaultReason.UNRESOLVED, first.text
    _, _, _, _, ev0 = simulate(cfg, FusionParams(attr_hold_gravity_ratio=0.0))
    out0 = [e for e in ev0 if e.new == Health.EXCLUDED]
    assert out0 and out0[0].imu == 0 and out0[0].reasons & FaultReason.UNRESOLVED, [e.text for e in ev0]


def first_exclusions_in_flight(seed: int, imu: int, params: FusionParams, t_end_s: float = 17.0):
    """The service's core (Pipeline) on a 40 s flight with a 5 °/s gyro step on ``imu`` from 15 s, up
    to ``t_end_s``: its EXCLUDED events."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=40.0, seed=seed, n_imu=2,
                             faults=(f"{imu}:gyro_bias_step:15:30:2.887",)))
    wire = b"".join(b for t, b in sim.wire() if t < t_end_s)   # truth() runs on to 40 s: the mag calibration
    events, _ = decode_all(wire)
    pipe = Pipeline(PipelineConfig(mounts=sim_mounts(sim, sim.truth()), fusion=params))
    kept: list = []
    pipe.fusion_log = kept
    for e in events:
        pipe.step(e)
    return [e for e in kept if e.new == Health.EXCLUDED]


@pytest.mark.parametrize("imu", [0, 1])
def test_a_gyro_step_during_a_changing_linear_acceleration_holds_the_healthy_imu_by_the_field(imu):
    """attr_hold_field_ratio: flight seed 17 accelerates north from 1.4 to 1.7 m/s² over the 0.7 s from a
    5 °/s step to the unresolved split's hold. The accelerometers' common direction change then lay along
    the disagreement: the healthy IMU's propagated gravity was 0.057 rad from its accelerometer, the
    faulty one's 0.010, so gravity held the faulty IMU, whichever of the two stepped. Its propagated field
    direction was 0.043 rad from the pair's mean field against 0.008 for the healthy IMU (a linear
    acceleration does not move it): with the field first the faulty IMU is the one set aside; without it
    (0) the healthy one was, until the attribution 0.6 s later. (The step test, which chooses this hold
    first now, is off in both runs: attr_hold_step_ratio 0.)"""
    out = first_exclusions_in_flight(17, imu, FusionParams(attr_hold_step_ratio=0.0))
    assert out and out[0].imu == imu and out[0].t_us * 1e-6 - 15.0 <= 1.0, [e.text for e in out]
    assert not [e for e in out if e.imu != imu], [e.text for e in out]
    out0 = first_exclusions_in_flight(17, imu, FusionParams(attr_hold_field_ratio=0.0, attr_hold_step_ratio=0.0))
    assert out0 and out0[0].imu == 1 - imu and out0[0].reasons & FaultReason.UNRESOLVED, [e.text for e in out0]


def test_the_field_observers_start_from_the_low_passed_field_not_one_reading():
    """attr_field_anchor_tau_s: both IMUs' field observers start from the pair's mean field, whose error is
    common to the two and, against the disagreement, can make the faulty IMU's term the smaller. From one
    reading per magnetometer (0), flight seed 20 with a 5 °/s step on IMU1 had the healthy IMU's term at
    0.015–0.02 rad from the onset on, and the hold set the healthy IMU aside (0.024 rad against the faulty
    one's 0.007 at 0.38 s) until the attribution 0.4 s later; from the field low-passed over 0.15 s the
    faulty IMU is the one set aside, within 0.4 s. (The step test off in both runs, as above.)"""
    out = first_exclusions_in_flight(20, 0, FusionParams(attr_hold_step_ratio=0.0))
    assert out and out[0].imu == 0 and out[0].t_us * 1e-6 - 15.0 <= 0.4, [e.text for e in out]
    assert not [e for e in out if e.imu != 0], [e.text for e in out]
    out0 = first_exclusions_in_flight(20, 0, FusionParams(attr_field_anchor_tau_s=0.0, attr_hold_step_ratio=0.0))
    assert out0 and out0[0].imu == 1 and out0[0].reasons & FaultReason.UNRESOLVED, [e.text for e in out0]


@pytest.mark.parametrize("seed,imu", [(9, 1), (4, 0)])
def test_a_hover_accelerometer_step_holds_the_imu_under_which_the_common_acceleration_is_likelier(seed, imu):
    """attr_hold_acc_ratio: a 1 m/s² step split unresolved in hover, the hold chosen 0.39 s after the
    step, after 0.3 s of observation. The vertical mean since the observers' start, which the
    attribution uses after attr_min_dyn_s, is then still the altitude change's acceleration: seed 9 had
    0.59 m/s² on the healthy IMU 1 and 0.005 on the faulty IMU 2, whose bias cancelled it. In NED,
    against what the linear acceleration looked like before (hover: σ 0.02 m/s² north and east, 0.37
    m/s² down), the healthy IMU's mean is the likelier one by two orders of magnitude in squared
    distance: it is held, and the faulty IMU set aside at once. Without (0) the healthy IMU was set
    aside until the attribution, for 1.8 s (seed 9) and 2.0 s (seed 4). (The step test, which chooses this
    hold first now, is off in both runs: attr_hold_step_ratio 0.)"""
    cfg = SimConfig(scenario="hover", duration_s=30.0, seed=seed, n_imu=2,
                    faults=(f"{imu}:acc_bias_step:15:30:{1 / math.sqrt(3):g}",))
    first, *_ = first_exclusion_of(cfg, FusionParams(attr_hold_step_ratio=0.0), imu)
    assert first.reasons & FaultReason.DISAGREE_ACC and first.t_us * 1e-6 - 15.0 <= 1.0, first.text
    _, _, _, _, ev0 = simulate(cfg, FusionParams(attr_hold_acc_ratio=0.0, attr_hold_step_ratio=0.0))
    out0 = [e for e in ev0 if e.new == Health.EXCLUDED]
    assert out0 and out0[0].imu == 1 - imu and out0[0].reasons & FaultReason.UNRESOLVED, [e.text for e in ev0]


@pytest.mark.parametrize("seed", [0, 2])
def test_an_accelerometer_step_during_a_landing_is_not_attributed_by_the_landings_deceleration(seed):
    """attr_lin_veto_ratio: a 20 s flight lands from 13.5 to 17 s, and a 1 m/s² step on IMU1 at 15 s is
    held at once (15.37–15.39 s, the faulty IMU set aside). At 17.2 s the vertical mean since the
    onset, |Δv_down| / T, is the landing's deceleration for the healthy IMU2 and smaller for IMU1, whose
    bias is partly opposite to it: without the veto (0) it excluded the healthy IMU2 as the culprit and
    the fused attitude became the faulty IMU's (2.35° / 2.24° RMS from 15 s against 0.61° / 0.91° for
    IMU2 alone). The linear-acceleration scores name IMU1 there: the split stays held until the vehicle
    rests, and |f| ≈ g attributes it at 18.86 s. (The bound attr_max_dv_down_mps stops it too: the
    veto is tested without it.)"""
    cfg = SimConfig(scenario="flight", duration_s=20.0, seed=seed, n_imu=2,
                    faults=(f"0:acc_bias_step:15:30:{1 / math.sqrt(3):g}",))
    first, t, ef, ek, ev = first_exclusion_of(cfg, FusionParams(attr_max_dv_down_mps=0.0), 0)
    assert first.t_us * 1e-6 - 15.0 <= 1.0, first.text
    assert first_attributed_exclusion(ev, 0) is not None, [e.text for e in ev]
    win = t >= 15.0
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1])
    _, _, _, _, ev0 = simulate(cfg, FusionParams(attr_lin_veto_ratio=0.0, attr_max_dv_down_mps=0.0))
    assert first_attributed_exclusion(ev0, 1) is not None, [e.text for e in ev0]


@pytest.mark.parametrize("seed,imu,onset", [(0, 1, 33.0), (2, 0, 34.0)])
def test_an_accelerometer_step_in_a_vertical_manoeuvre_is_attributed_by_a_vertical_mean_the_motion_cannot_reach(
        seed, imu, onset):
    """attr_max_dv_down_mps: the 40 s flight lands from 33 to 37 s. The vertical mean since the onset is
    |Δv_down| / T of the landing for the healthy IMU, and a bias whose vertical part is opposite to the
    landing's acceleration makes the faulty IMU's the smaller: without the bound (0) the healthy IMU was
    excluded at 35.22 s (seed 0, step on IMU2; both statistics named IMU1, the hold too) and 36.67 s
    (seed 2, step on IMU1, held right at 34.88 s; 2.85° RMS from the onset against 0.64° for IMU2
    alone). With it the vertical means must be 3 m/s / T apart, more than the healthy IMU's can be,
    and the split is held until the vehicle rests and |f| ≈ g attributes it (38.75 s, 38.89 s)."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=seed, n_imu=2,
                    faults=(f"{imu}:acc_bias_step:{onset:g}:40:{1 / math.sqrt(3):g}",))
    t, ef, _, _, ev = simulate(cfg, FusionParams())
    assert first_attributed_exclusion(ev, imu) is not None, [e.text for e in ev]
    assert first_attributed_exclusion(ev, 1 - imu) is None, [e.text for e in ev]
    _, ef0, _, _, ev0 = simulate(cfg, FusionParams(attr_max_dv_down_mps=0.0))
    assert first_attributed_exclusion(ev0, 1 - imu) is not None, [e.text for e in ev0]
    win = t >= onset
    assert rms(ef[win]) < rms(ef0[win])


@pytest.mark.parametrize("seed,imu", [(0, 1), (3, 1)])
def test_an_accelerometer_step_during_a_landing_holds_the_imu_whose_own_series_did_not_step(seed, imu):
    """attr_hold_step_ratio: the 40 s flight lands from 33 to 37 s, and a 1 m/s² step at 34 s splits
    the accelerometers unresolved in mid-deceleration. The linear-acceleration scores then favoured the
    faulty IMU, whose bias cancelled part of the deceleration (seed 3: 9.9× against the healthy IMU1),
    and without the step test (0) the healthy IMU1 was set aside until the vehicle rested and |f| ≈ g
    attributed the split (38.75 s, 38.19 s). Where the disagreement stepped, the faulty IMU's own series
    jumped off its AR(4) prediction (scores 20900 and 11200 against 11.0 and 12.4 for the healthy one;
    python bench/step_scores.py): it is the one set aside, at once."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=seed, n_imu=2,
                    faults=(f"{imu}:acc_bias_step:34:40:{1 / math.sqrt(3):g}",))
    first, t, ef, ek, ev = first_exclusion_of(cfg, FusionParams(), imu)
    assert first.t_us * 1e-6 - 34.0 <= 0.5, first.text
    assert first_attributed_exclusion(ev, imu) is not None, [e.text for e in ev]
    win = t >= 34.0
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1 - imu])
    _, _, _, _, ev0 = simulate(cfg, FusionParams(attr_hold_step_ratio=0.0))
    out0 = [e for e in ev0 if e.new == Health.EXCLUDED]
    assert out0 and out0[0].imu == 1 - imu and out0[0].reasons & FaultReason.UNRESOLVED, [e.text for e in ev0]


def test_gyro_bias_step_in_flight():
    cfg = SimConfig(scenario="flight", duration_s=26.0, seed=0, n_imu=2, faults=("0:gyro_bias_step:15:24:2.887",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.t_us * 1e-6 - 15.0 <= 1.0
    assert first_attributed_exclusion(ev, 1) is None
    win = (t >= 15.0) & (t < 24.0)
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1])


def test_a_gyro_step_just_after_a_lost_sample_is_a_disagreement_not_noise():
    """Flight seed 1, a 5 °/s gyro step on IMU1 at 11 s: two spectra a lost chip sample had disturbed were
    still in its noise floor's median when the step disturbed the next two, and IMU1 was excluded for NOISE
    in 0.21 s. The floor that rose must have risen in its latest two disjoint blocks too: it is now a gyro
    disagreement, excluded and attributed within 1 s, and never flagged noisy."""
    cfg = SimConfig(scenario="flight", duration_s=30.0, seed=1, n_imu=2, faults=("0:gyro_bias_step:11:13.5:2.887",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.t_us * 1e-6 - 11.0 <= 1.0 and e.reasons & FaultReason.DISAGREE_GYR
    assert not any(x.reasons & FaultReason.NOISE for x in ev), [x.text for x in ev if x.reasons & FaultReason.NOISE]
    assert first_attributed_exclusion(ev, 1) is None


def test_nominal_flight_no_exclusion_and_three_imus():
    """A nominal flight (vibration, turns, 30° tilts, lever arms) with three IMUs: nothing excluded,
    all three used, and the fused attitude no worse than the worst single IMU."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=5, n_imu=3)
    t, ef, ek, w, ev = simulate(cfg)
    assert not [e for e in ev if e.new == Health.EXCLUDED], [e.text for e in ev]
    w1 = w[t > 1.0]
    split = (w1 == 0.0).any(axis=1)     # an epoch one IMU missed (a bus stall put its sample too late)
    assert split.mean() < 0.02
    assert np.all(w1[~split] > 0.15)
    m = t > 5.0
    assert rms(ef[m]) <= max(rms(ek[m, k]) for k in range(3))


@pytest.mark.parametrize("imu", [0, 1])
def test_gyro_bias_step_in_flight_at_400hz(imu):
    """2 × 400 Hz (AMG, ODR 400 Hz), where bus stalls split about 1 % of the epochs (one IMU's sample
    more than half a 2.5 ms period late): a 5 °/s gyro step is attributed within 1 s as at 100 Hz, the
    healthy IMU is never set aside (not even held out by an unresolved split), and the fused attitude
    error stays within 1.2 × the healthy IMU's alone."""
    healthy = 1 - imu
    cfg = SimConfig(scenario="flight", duration_s=26.0, seed=0, n_imu=2, rate_hz=400.0, odr_hz=400.0,
                    faults=(f"{imu}:gyro_bias_step:15:24:2.887",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, imu)
    assert e is not None and e.reasons & FaultReason.DISAGREE_GYR, [x.text for x in ev]
    assert e.t_us * 1e-6 - 15.0 <= 1.0, e.text
    assert not [x for x in ev if x.imu == healthy and x.new == Health.EXCLUDED], [x.text for x in ev]
    assert np.all(w[(t > 16.0) & (t < 24.0), imu] == 0.0)
    win = (t >= 15.0) & (t < 24.0)
    assert rms(ef[win]) <= 1.2 * rms(ek[win, healthy]), (rms(ef[win]), rms(ek[win, healthy]))


def test_a_board_polled_at_four_times_its_chips_rate_takes_off_and_sets_a_saturated_imu_aside():
    """2 × 400 Hz polls of chips left at their 100 Hz output (three reads in four STALE): the noise
    estimates take each IMU's latest fresh second difference at the epochs they update, whichever epoch its
    sample came in. They took only the IMUs fresh at that epoch: on this board IMU1's chip missed it from
    3.0 to 4.8 s, its estimate stood still through the take-off while IMU2's rose ×30 with the vibration,
    and IMU2 was excluded for NOISE at 3.85 s; IMU1's saturation from 15 s then left no IMU to use, and
    the fused attitude was 35° off (bench/faults.py --rate 400 --odr 100). And a fresh sample is fresh
    in the epoch that carries it: with the IMU's state of its next sample, a repeat that closed a split
    epoch first, IMU2's noise floor lost a sample within a block, its vibration line leaked into every
    bin (×150), and IMU2 was excluded for NOISE at 7.67 s."""
    cfg = SimConfig(scenario="flight", duration_s=20.0, seed=1, n_imu=2, rate_hz=400.0,
                    faults=("0:saturation:15:20",))
    assert BoardSim(cfg).cfg.chip_odr_hz == 100.0
    t, ef, ek, w, ev = simulate(cfg)
    early = [x for x in ev if x.new == Health.EXCLUDED and x.t_us < 15_000_000]
    assert not early, [x.text for x in early]
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.reasons & FaultReason.SATURATION, [x.text for x in ev]
    assert e.t_us * 1e-6 - 15.0 <= 0.2, e.text
    assert not [x for x in ev if x.imu == 1 and x.new == Health.EXCLUDED], [x.text for x in ev]
    win = t >= 15.0
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1]), (rms(ef[win]), rms(ek[win, 1]))


@pytest.mark.parametrize("imu", [0, 1])
def test_a_noise_blow_up_on_a_chip_polled_at_four_times_its_rate_is_excluded_within_1_s(imu):
    """Polled at 4 × its ODR, a chip's fresh samples are its own regular sequence: the spectral noise
    floors take them, a new block only where a gap between two exceeds 1.5 of the chip's period. A
    repeat started a new block before, so three reads in four did and no spectrum was ever taken: ×10
    noise under flight vibration was never excluded (0 of 12 in bench/faults.py --rate 400 --odr 100)."""
    cfg = SimConfig(scenario="flight", duration_s=26.0, seed=0, n_imu=2, rate_hz=400.0,
                    faults=(f"{imu}:noise:15:24:10",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, imu)
    assert e is not None and e.reasons & FaultReason.NOISE, [x.text for x in ev]
    assert 0.0 <= e.t_us * 1e-6 - 15.0 <= 1.0, e.text
    assert not [x for x in ev if x.imu != imu and x.new == Health.EXCLUDED], [x.text for x in ev]


def test_repeats_of_a_chip_polled_at_four_times_its_rate_are_no_frozen_reading():
    """Polled at 4 × its ODR a chip repeats three reads in four, and now and then four or five (its clock
    a little slower than a quarter of the poll). Counted in reads, five were a frozen reading, the soft
    evidence that attributes an unresolved split: an accelerometer step on IMU1 was held as unresolved,
    then IMU2's run of five at 15.59 s excluded the healthy IMU2 for STUCK, and IMU1 with its step was
    the output (ratio 2.5). Counted in the chip's periods, the split is attributed to IMU1 (17.23 s).
    (The fault table's board: the flight profile depends on the duration.)"""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=2, n_imu=2, rate_hz=400.0,
                    faults=("0:acc_bias_step:15:30:0.57735",))
    t, ef, ek, w, ev = simulate(cfg, service_estimator=True)
    assert not [x for x in ev if x.imu == 1 and x.new == Health.EXCLUDED], [x.text for x in ev]
    e = first_attributed_exclusion(ev, 0)
    assert e is not None and e.reasons & FaultReason.DISAGREE_ACC, [x.text for x in ev]
    win = (t >= 15.0) & (t < 30.0)
    assert rms(ef[win]) <= 1.2 * rms(ek[win, 1]), (rms(ef[win]), rms(ek[win, 1]))


@pytest.mark.parametrize("imu,n_imu", [(0, 2), (1, 2), (1, 3)])
def test_noise_blow_up_under_flight_vibration_is_excluded(imu, n_imu):
    """×10 white noise in flight at 100 Hz, where the motor vibration (aliased near Nyquist, sampled at
    unsynchronised chip instants) dominates the second differences of both IMUs and hides the blow-up
    from the variance test: the spectral noise floors (noisefloor.py) see it within 1 s, and no healthy
    IMU is excluded."""
    cfg = SimConfig(scenario="flight", duration_s=26.0, seed=0, n_imu=n_imu, faults=(f"{imu}:noise:15:24:10",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, imu)
    assert e is not None and e.reasons & FaultReason.NOISE, [x.text for x in ev]
    assert 0.0 <= e.t_us * 1e-6 - 15.0 <= 1.0, e.text
    assert not [x for x in ev if x.imu != imu and x.new == Health.EXCLUDED], [x.text for x in ev]
    assert np.all(w[(t > 16.0) & (t < 24.0), imu] == 0.0)


def test_a_noise_blow_up_is_excluded_within_1_s_through_a_cluster_of_repeated_samples():
    """Each repeated sample starts a new spectral block (fusion.py): on this board IMU 2's chip sampling
    instant crosses the poll's just before the onset, its repeats come 0.23–0.30 s apart (one after a
    read the I²C stretched by 2.2 ms, whose acc and gyro the next read repeats while its magnetometer is
    new, so without the STALE flag), and 32-sample blocks (0.32 s) took no spectrum for 0.88 s; after the
    last repeat the median needed three new spectra (32 + 2 × 16 samples): the ×10 blow-up was excluded
    after 1.04 s. With 24-sample blocks (24 + 2 × 12) after 0.88 s."""
    cfg = SimConfig(scenario="flight", duration_s=26.0, seed=21, n_imu=2, faults=("1:noise:15:24:10",))
    events, _ = decode_all(b"".join(w for _, w in BoardSim(cfg).wire()))
    ss = [e for e in events if isinstance(e, ImuSample) and e.imu == 1 and e.raw is not None]
    rep = [b.t_us * 1e-6 for a, b in zip(ss, ss[1:]) if 14.8 <= b.t_us * 1e-6 < 15.7
           and (b.flags & SampleFlags.STALE or (b.raw.acc, b.raw.gyr) == (a.raw.acc, a.raw.gyr))]
    assert len(rep) >= 3 and max(np.diff(rep)) < 0.32, rep      # the board still has its cluster
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 1)
    assert e is not None and e.reasons & FaultReason.NOISE, [x.text for x in ev]
    assert 0.0 <= e.t_us * 1e-6 - 15.0 <= 1.0, e.text
    assert not [x for x in ev if x.imu != 1 and x.new == Health.EXCLUDED], [x.text for x in ev]


def test_an_imu_excluded_for_noise_is_readmitted_once_the_blow_up_ends():
    """The noise evidence of an excluded IMU is judged against the IMUs in use, so it ends with the
    blow-up and the clean period (readmit_s 10 s, then the 2 s weight ramp) can run."""
    cfg = SimConfig(scenario="static", duration_s=26.0, seed=3, n_imu=2, faults=("1:noise:5:9:10",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 1)
    assert e is not None and e.reasons & FaultReason.NOISE, [x.text for x in ev]
    back = [x for x in ev if x.imu == 1 and x.new == Health.HEALTHY and x.t_us > e.t_us]
    assert back and 9.0 + 10.0 + 2.0 <= back[0].t_us * 1e-6 <= 26.0, [x.text for x in ev]
    assert np.all(w[t > back[0].t_us * 1e-6 + 0.1, 1] > 0.3)


def test_an_imu_is_readmitted_in_flight_after_its_fault_ends():
    """Re-admission needs readmit_s of agreement: the fast gyro gate below its own threshold (in flight its
    nominal residual reaches that gate's half every few seconds), the slow one and the accelerometer's
    below readmit_frac of theirs. A 5 °/s gyro step in [12, 16) s is re-admitted while still airborne (with
    the fast gate at half its threshold too, this board's IMU was still out at the end of the flight)."""
    cfg = SimConfig(scenario="flight", duration_s=60.0, seed=2, n_imu=2, faults=("1:gyro_bias_step:12:16:2.887",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 1)
    assert e is not None and e.t_us * 1e-6 < 16.0, [x.text for x in ev]
    assert not [x for x in ev if x.imu == 0 and x.new == Health.EXCLUDED and not x.reasons & FaultReason.UNRESOLVED]
    back = [x for x in ev if x.imu == 1 and x.new == Health.HEALTHY and x.t_us > e.t_us]
    assert back and 16.0 + 10.0 + 2.0 <= back[0].t_us * 1e-6 <= 36.0, [x.text for x in ev]
    after = w[(t > back[0].t_us * 1e-6 + 0.1) & (t < 50.0), 1]
    assert np.mean(after) > 0.35 and np.mean(after == 0.0) < 0.02      # in use again (but split epochs)


def test_three_imus_an_accelerometer_step_under_flight_vibration_within_one_second():
    """Three IMUs in flight, 1 m/s² accelerometer step on IMU 3: each IMU's residual is its difference to
    its nearest partner (leave-one-out), not to the median of all three, which the faulty one pulls and
    the vibration through the lever arms spreads (it stood at 1.1 × its gate and took 1.2 s to fire)."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=3, n_imu=3,
                    faults=(f"2:acc_bias_step:15:30:{1 / math.sqrt(3):g}",))
    t, ef, ek, w, ev = simulate(cfg)
    e = first_attributed_exclusion(ev, 2)
    assert e is not None and e.reasons & FaultReason.DISAGREE_ACC, [x.text for x in ev]
    assert 0.0 <= e.t_us * 1e-6 - 15.0 <= 1.0, e.text
    assert not [x for x in ev if x.imu != 2 and x.new == Health.EXCLUDED], [x.text for x in ev]
    assert np.all(w[t > e.t_us * 1e-6 + 0.05, 2] == 0.0)
