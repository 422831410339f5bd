"""Availability of the virtual IMU at the rates and outages a real board has (simulator, ground truth).

Found on the simulator at 2 × 400 Hz: BNO055 clock stretches longer than three periods timed a healthy
IMU out, and with both excluded in turn the virtual IMU gave no output for seconds. These tests keep
both fixed: a timeout needs another IMU to have delivered whole rounds meanwhile (align.py; a stall of
the shared bus lets it deliver one sample), and a silence all IMUs share excludes none (fusion.py
``_can_exclude``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav.align import MountConfig
from vimu_mav.fusion import FusionParams
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.protocol import decode_all
from vimu_mav.samples import FaultReason, Health
from vimu_mav.sim import BoardSim, SimConfig

from simmounts import run_pipeline, sim_mounts


def _run(rate_hz: float, faults: tuple[str, ...] = (), seed: int = 0, duration_s: float = 20.0):
    sim = BoardSim(SimConfig(scenario="flight", duration_s=duration_s, seed=seed, rate_hz=rate_hz,
                             odr_hz=rate_hz if rate_hz > 100.0 else None, faults=faults))
    events, counters = decode_all(b"".join(b for _, b in sim.wire()))
    mounts = sim_mounts(sim)
    p = Pipeline(PipelineConfig(mounts=mounts))
    eps = [e for ev in events for e in p.step(ev)]
    return eps, counters


@pytest.mark.parametrize("rate_hz", [400.0, 500.0])
def test_fast_rates_keep_both_imus(rate_hz):
    """2 × 400 and 2 × 500 Hz flights with the simulator's clock stretches (up to 8 ms): no exclusion,
    and one epoch per board round."""
    eps, counters = _run(rate_hz, seed=0)
    assert counters.errors == 0
    rounds = 20.0 * rate_hz
    assert len(eps) > 0.98 * rounds
    excluded = [x for e in eps for x in e.events if "EXCLUDED" in x]
    assert excluded == []
    assert all(h.state == Health.HEALTHY for h in eps[-1].virtual.health)


@pytest.mark.parametrize("rate_hz", [100.0, 400.0])
def test_an_outage_of_every_imu_excludes_none(rate_hz):
    """Both IMUs silent for 200 ms together (a board or link outage): the output pauses and resumes with
    both IMUs fused at once, instead of one of them set aside for the re-admission period; neither is
    even suspected (the one read first after the outage does not time the other out)."""
    eps, _ = _run(rate_hz, faults=("0:dropout:10:10.2", "1:dropout:10:10.2"), duration_s=25.0)
    t = np.array([e.t_us for e in eps]) * 1e-6
    gap = np.diff(t).max()
    assert 0.19 < gap < 0.25
    events = [x for e in eps for x in e.events]
    assert not [x for x in events if "EXCLUDED" in x]
    assert not [x for x in events if "SUSPECT" in x]
    first = next(e for e in eps if e.t_us * 1e-6 >= 10.19)
    assert all(h.weight > 0.2 for h in first.virtual.health)
    after = [e for e in eps if 10.5 <= e.t_us * 1e-6 <= 11.0]
    assert after and all(min(h.weight for h in e.virtual.health) > 0.2 for e in after)


@pytest.mark.parametrize("scenario,seed,t0,t1", [("flight", 2, 14.6, 15.1), ("hover", 3, 15.9, 16.1),
                                                  ("flight", 1, 13.3, 18.3)])
def test_a_link_outage_in_a_manoeuvre_excludes_none(scenario, seed, t0, t1):
    """Every frame lost for 0.2-5 s while the body turns (bench/link_gap.py's boards): the first epoch after
    the outage weighs in the residual low-passes and gates as the time a silent IMU is still expected
    (3 periods), not as the outage. Weighted by the outage (0.1 s at most), that one residual, of two
    BNO055s sampling a 50 Hz vibration at their own instants, took half the low-pass and put 0.2 s of
    excess into a gate that fires at 0.1 s: an IMU excluded on its first sample after the outage
    (DISAGREE_GYR, held until the attribution 10 s later on the first board)."""
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=32.0, seed=seed, faults=(f"link:drop:{t0}:{t1}:1",)))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))
    eps = [e for ev in events for e in p.step(ev)]
    assert not [x for e in eps for x in e.events if "EXCLUDED" in x or "SUSPECT" in x]
    assert all(h.state == Health.HEALTHY for h in eps[-1].virtual.health)


@pytest.mark.parametrize("rate_hz", [100.0, 400.0])
def test_a_dropout_of_one_imu_is_still_a_timeout(rate_hz):
    """One IMU silent while the other delivers: excluded within 5 sample periods of the first missing
    sample (issue 6), and the other carries the output alone."""
    eps, _ = _run(rate_hz, faults=("1:dropout:10:14",), duration_s=25.0)
    period = 1.0 / rate_hz
    w = np.array([e.virtual.health[1].weight for e in eps])
    t = np.array([e.t_us for e in eps]) * 1e-6
    state = [e.virtual.health[1].state for e in eps]
    first_out = next(tt for tt, s in zip(t, state) if tt >= 10.0 and s == Health.EXCLUDED)
    assert first_out - 10.0 <= 5 * period + 1e-3      # onset: the first sample not sent
    inside = (t > first_out) & (t < 14.0)
    assert inside.sum() > 0.9 * 3.9 * rate_hz and np.all(w[inside] == 0.0)


def test_the_timeout_rule_is_made_of_fusion_parameters():
    from vimu_mav.fusion import FusionParams, VirtualImu
    mounts = (MountConfig(), MountConfig())
    ep = VirtualImu(mounts, FusionParams())._epochs
    assert (ep.timeout_min_us, ep.timeout_others) == (0.0, 2)
    ep = VirtualImu(mounts, FusionParams(timeout_min_s=0.02, timeout_others=3))._epochs
    assert ep.timeout_min_us == pytest.approx(20_000.0) and ep.timeout_others == 3
    with pytest.raises(ValueError, match="timeout_min_s"):
        FusionParams(timeout_min_s=-1.0)
    with pytest.raises(ValueError, match="timeout_others"):
        FusionParams(timeout_others=0)


def test_a_magnetic_disturbance_on_one_calibrated_imu_excludes_only_its_magnetometer():
    """Calibrated magnetometers (the field strength is a reference) and a 40 µT disturbance near IMU1:
    its magnetometer alone is set aside and comes back. The last magnetometer left must not be judged
    against the excluded one (this raised ValueError inside VirtualImu.push before: flight seed 14)."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=40.0, seed=14, faults=("0:mag_disturbance:10:25:40",)))
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    mounts = sim_mounts(sim, truth)
    p = Pipeline(PipelineConfig(mounts=mounts))
    eps = [e for ev in events for e in p.step(ev)]
    assert eps[-1].t_us * 1e-6 > 39.0                       # ran to the end
    during = [e for e in eps if 12.0 <= e.t_us * 1e-6 < 25.0]
    assert sum(e.virtual.health[0].mag_excluded for e in during) > 0.8 * len(during)
    assert not any(e.virtual.health[1].mag_excluded for e in eps)
    assert all(h.state != Health.EXCLUDED for e in eps for h in e.virtual.health)
    assert not eps[-1].virtual.health[0].mag_excluded       # re-admitted after the disturbance


@pytest.mark.parametrize("imu", [0, 1])
def test_a_magnetic_disturbance_near_one_calibrated_imu_from_power_on_excludes_its_magnetometer(imu):
    """A 40 µT disturbance near one IMU from 0.3 s (a tool left beside it at power-on), flight seed 994,
    calibrated magnetometers. The relative offsets were learned over the first 5 s without a test, as for
    uncalibrated ones: the disturbance became that magnetometer's offset and half of it the other's, and
    the virtual IMU's heading was 25° off until 20 s (the healthy one set aside when it ended, at 8 s).
    Calibrated magnetometers have no offsets to learn and are tested from their first readings: the
    disturbed one is out within 0.6 s (0.52 / 0.54 s), its heading corrections undone, and the virtual IMU
    within 2° over 2-12 s (at most 1.15° / 1.62°, on average 0.99° / 1.20°; 1.36° / 1.09° without the
    disturbance)."""
    eps, t, err = _flight_errors((f"{imu}:mag_disturbance:0.3:8:40",), seed=994, duration_s=20.0)
    out = next((ti for e, ti in zip(eps, t) if e.virtual.health[imu].mag_excluded), None)
    assert out is not None and out < 0.6, out
    assert not any(e.virtual.health[1 - imu].mag_excluded for e in eps)
    w = (t >= 2.0) & (t < 12.0)
    assert err[w].max() < 2.0, err[w].max()


@pytest.mark.parametrize("seed,imu", [(0, 1), (2, 0)])
def test_without_a_calibration_the_disturbed_magnetometer_is_the_one_whose_field_moved_in_ned(seed, imu):
    """Uncalibrated magnetometers (|B| is no reference) and 30 µT near one of two IMUs: both residuals
    against the other are the same, and the one set aside was the first whose reading crossed the gate,
    here the undisturbed one. The disturbed field moved in NED, by the attitude reference, since the two
    last agreed (28-32 µT on 6 boards); the other's by the common hard iron turned with the body, at most
    4 µT. That one is set aside, and only it."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=40.0, seed=seed,
                             faults=(f"{imu}:mag_disturbance:15:30:30",)))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))            # no magnetometer calibration
    eps = [e for ev in events for e in p.step(ev)]
    during = [e for e in eps if 15.5 <= e.t_us * 1e-6 < 30.0]
    assert all(e.virtual.health[imu].mag_excluded for e in during)
    assert not any(e.virtual.health[1 - imu].mag_excluded for e in eps)
    assert all(h.state != Health.EXCLUDED for e in eps for h in e.virtual.health)


def _truth_error_deg(eps, truth) -> np.ndarray:
    """Attitude error of each epoch's estimate against the simulator's truth (true north), degrees."""
    m = truth["mag_earth_ned_ut"]
    d = math.atan2(m[1], m[0])
    cd, sd = math.cos(d / 2), math.sin(d / 2)                     # magnetic -> true north, about down
    out = []
    for e in eps:
        w, x, y, z = e.nav.q_nb
        q = np.array([cd * w - sd * z, cd * x - sd * y, cd * y + sd * x, cd * z + sd * w])
        i = int(np.clip(np.searchsorted(truth["t_us"], e.t_us, "right") - 1, 0, len(truth["t_us"]) - 1))
        out.append(math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q, truth["q_nb"][i])))))))
    return np.array(out)


def _flight_errors(faults: tuple[str, ...], seed: int = 0, duration_s: float = 30.0, on_epoch=None,
                   scenario: str = "flight", params: FusionParams | None = None):
    """Epochs of a flight (or ``scenario``) through the service's pipeline, their times (s) and their
    attitude errors against truth (deg); ``on_epoch(pipeline, epoch)`` is called as each epoch comes out."""
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, faults=faults))
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    _, eps, _ = run_pipeline(sim, events, truth, params, on_epoch)
    return eps, np.array([e.t_us * 1e-6 for e in eps]), _truth_error_deg(eps, truth)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_lane_whose_magnetometer_is_out_takes_the_heading_of_the_magnetometers_in_use(seed):
    """IMU1's magnetometer disturbed by 40 µT from 8 s to the end (flight): excluded alone within 0.3 s. Its
    lane then ran without a field, its heading on its gyro alone, and a later switch to it would hand the
    output that drift; it now takes the virtual IMU's field (the magnetometers in use, Pipeline._lane_mag).
    Its heading against IMU2's lane over 14-20 s: 0.32° and 0.21° on average, 0.78° and 0.56° before
    (seeds 1, 2)."""
    from vimu_mav.ahrs import quat_to_euler_zyx
    diffs = []

    def on_epoch(p, e):
        t = e.t_us * 1e-6
        if 14.0 <= t < 20.0:
            q = p._lane_quats_now()
            d = math.degrees(quat_to_euler_zyx(q[0])[2] - quat_to_euler_zyx(q[1])[2])
            diffs.append(abs((d + 180.0) % 360.0 - 180.0))

    eps, t, _ = _flight_errors(("0:mag_disturbance:8:30:40",), seed=seed, duration_s=30.0, on_epoch=on_epoch)
    h = eps[-1].virtual.health[0]
    assert h.mag_excluded and h.state == Health.HEALTHY
    assert 0.0 < float(np.mean(diffs)) < 0.45, float(np.mean(diffs))


def test_a_second_fault_on_the_last_imu_in_use_falls_back_to_the_excluded_one():
    """Two faults in turn, flight seed 265: IMU2's gyro steps by 10 °/s per axis (11.26-13.2 s) and is
    excluded; then IMU1, the last in use, is pinned at full range (12.59-14.48 s). The last IMU is never
    excluded for evidence, and its pinned ±2000 °/s went into the estimator: 91° RMS over 12-15 s, 41°
    over 15-20 s. An excluded IMU whose reading is within range is now used alone meanwhile, flagged
    degraded (its 10 °/s bias until 13.2 s leaves 9°), and stays excluded; STATUSTEXT says which, within
    a second of the fallback (12.6 s)."""
    from vimu_mav.mavlink import MavComponent

    eps, t, err = _flight_errors(("1:gyro_bias_step:11.26:13.2:10.3", "0:saturation:12.59:14.48"), seed=265,
                                 duration_s=20.0)
    sat = [e for e, ti in zip(eps, t) if 12.65 <= ti < 14.45]
    assert sat and all(e.virtual.degraded and e.virtual.health[1].weight == 1.0 for e in sat)
    assert all(h.state == Health.EXCLUDED for e, ti in zip(eps, t) if 11.4 <= ti for h in e.virtual.health[1:])
    after = [e for e, ti in zip(eps, t) if ti >= 14.6]
    assert after and not any(e.virtual.degraded for e in after)
    assert all(e.virtual.health[0].weight == 1.0 for e in after)
    assert err[(t >= 5.0) & (t < 12.5)].max() < 5.0
    assert err[t >= 12.5].max() < 15.0, err[t >= 12.5].max()
    comp = MavComponent()
    sent = [(e.t_us * 1e-6, m.text) for e in eps for m in comp.on_epoch(e) if m.get_type() == "STATUSTEXT"]
    texts = [x for _, x in sent]
    fb = "vIMU: DEGRADED, IMU2 (excluded) as a fallback"
    assert fb in texts and "vIMU: degraded cleared" in texts[texts.index(fb):]
    # the CRITICAL goes out with the next token, ahead of the INFO texts queued before it (FIFO: 18.3 s)
    assert sent[texts.index(fb)][0] < 13.7, sent


def test_at_output_level_an_epoch_closed_before_one_without_imus_keeps_the_virtual_imus_estimate():
    """Four IMUs on a static board: IMU4's gyro steps (excluded), the link is corrupted 10-15.7 s (IMU1 and
    IMU2 time out), frames are duplicated from 14.1 s. A push then closed two epochs, the second with no
    IMU in use; the output-level fusion of the first read the fusion's weights after the second, all 0,
    and raised ValueError("no attitude to fuse"): the service stopped. That epoch now keeps the virtual
    IMU's own estimate."""
    from vimu_mav.fusion import FusionParams

    sim = BoardSim(SimConfig(scenario="static", duration_s=16.0, seed=654, n_imu=4,
                             faults=("3:gyro_bias_step:7.05:12.1:19.2", "link:corrupt:10.01:15.7:2.81",
                                     "link:duplicate:14.11:23.84:0.149")))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, sim.truth()), fusion=FusionParams(level="output")))
    eps = [e for ev in events for e in p.step(ev)]
    assert eps[-1].t_us * 1e-6 > 15.9
    assert all(all(math.isfinite(c) for c in e.nav.q_nb) for e in eps)


def test_a_frozen_last_imu_in_a_manoeuvre_falls_back_to_the_excluded_one():
    """IMU1's gyro steps by 5 °/s (11-13.5 s, excluded); IMU2, the last in use, freezes (12.5-14.5 s) in
    a manoeuvre. Its frozen rate went into the estimator: 55° at 14.5 s. Frozen while the excluded IMU's
    rate is 20 °/s away from it, it counts as no motion, and IMU1 is used alone meanwhile: at most 5.8°
    (from IMU1's bias; bound 10°). Frozen at rest the reading is still right, and a biased spare would be
    worse: frozen alone starts no fallback."""
    eps, t, err = _flight_errors(("0:gyro_bias_step:11:13.5:2.88675", "1:stuck:12.5:14.5"))
    win = (t >= 12.5) & (t < 20.0)
    assert err[win].max() < 10.0, err[win].max()
    assert any(e.virtual.degraded and e.virtual.health[0].weight == 1.0 for e, ti in zip(eps, t) if 12.6 <= ti < 14.5)
    assert all(e.virtual.health[0].state == Health.EXCLUDED for e, ti in zip(eps, t) if 11.5 <= ti < 20.0)


def test_a_frozen_last_imu_falls_back_at_once_to_an_excluded_imu_whose_gyro_is_not_in_doubt():
    """IMU1's noise blows up ×10 (11-13.5 s, excluded for NOISE); IMU2, the last in use, freezes
    (12.5-14.5 s) on the gentle stretch of a 20 s flight, where the two rates stay within 20 °/s. A noisy
    gyro is still a gyro: frozen counts as no motion at once against such a spare
    (``fallback_frozen_clean_rads``), and IMU1 is used alone, flagged degraded, until IMU2 delivers again.
    Before, the frozen reading stayed in the output: 9.5° RMS on average over the window in
    ``bench/double_faults.py`` (20 s runs), against 0.7° for IMU1 alone."""
    eps, t, err = _flight_errors(("0:noise:11:13.5:10", "1:stuck:12.5:14.5"), duration_s=20.0)
    fb = [ti for e, ti in zip(eps, t) if 12.5 <= ti < 14.5 and e.virtual.degraded and e.virtual.health[0].weight == 1.0]
    assert fb and fb[0] < 12.5 + 0.2, fb[:1]                 # stuck_s (0.1 s) after the freeze
    assert fb[-1] > 14.4
    assert all(e.virtual.health[0].state == Health.EXCLUDED for e, ti in zip(eps, t) if 11.5 <= ti < 20.0)
    win = (t >= 12.5) & (t < 20.0)
    assert err[win].max() < 3.0, err[win].max()


def test_a_frozen_last_imu_falls_back_to_a_spare_with_a_gyro_step_once_it_is_twice_that_steps_error():
    """IMU1's gyro steps by 5 °/s (11-13.5 s, excluded for DISAGREE_GYR); IMU2, the last in use, freezes
    (12.5-14.5 s) in a 30 s flight (seed 1). Against a spare whose gyro is in doubt frozen counts as no
    motion only where the spare's rate is far from the frozen one: a frozen reading at rest is right, the
    spare's is off by its bias. The fixed 20 °/s (``fallback_frozen_rads``) left the frozen reading in
    the output while the body turned more slowly than that; the spare's own error, its slow residual
    before the freeze (5 °/s), says what is far: twice that (``fallback_frozen_bias_factor``). IMU1 is
    used alone from 12.92 s: 7.0° at most over 12.5-20 s, against 13.6° with the fixed rule alone (0)."""
    faults = ("0:gyro_bias_step:11:13.5:2.887", "1:stuck:12.5:14.5")
    res = {}
    for factor in (2.0, 0.0):
        eps, t, err = _flight_errors(faults, seed=1, params=FusionParams(fallback_frozen_bias_factor=factor))
        fb = [ti for e, ti in zip(eps, t) if 12.5 <= ti < 14.5 and e.virtual.degraded
              and e.virtual.health[0].weight == 1.0]
        win = (t >= 12.5) & (t < 20.0)
        res[factor] = (fb[0] if fb else None, float(np.sqrt(np.mean(err[win] ** 2))), float(err[win].max()))
    (fb, rms_, top), (fb0, rms0, top0) = res[2.0], res[0.0]
    assert fb is not None and fb < 13.0, res                 # measured 12.92 s
    assert top < 8.0 and rms_ < 5.0, res                     # measured 7.0° at most, 4.4° RMS
    assert (fb0 is None or fb0 > 13.0) and top0 > top + 3.0 and rms0 > rms_, res   # 20 °/s alone: 13.6°, 8.6°


def test_an_imu_back_from_a_silence_restarts_its_lane_from_the_virtual_imus_attitude():
    """IMU1's accelerometer steps (11-13.5 s; the split is held on IMU2), IMU2 is silent 12.5-14.5 s and
    IMU1 is used alone meanwhile (8.3° at most by 15.15 s). IMU2's lane stood still over the silence while
    the body turned, and the attribution at 15.2 s switched the output to it: 10.8° after it. The lane
    now starts again from the virtual IMU's attitude when IMU2 is back, and the switch adds nothing (7.4°)."""
    apart: list[float] = []

    def lane_at_return(p, e) -> None:
        if not apart and e.t_us > 14.5e6 and any(b.imu == 1 for b in e.per_imu):
            q, r = p.imu_estimators[1].quat, p.estimator.quat
            apart.append(math.degrees(2 * math.acos(min(1.0, abs(sum(a * b for a, b in zip(q, r)))))))

    eps, t, err = _flight_errors(("0:acc_bias_step:11:13.5:0.57735", "1:dropout:12.5:14.5"), on_epoch=lane_at_return)
    assert apart and apart[0] < 0.5, apart
    before = err[(t >= 14.5) & (t < 15.15)].max()
    assert err[(t >= 15.3) & (t < 20.0)].max() < before + 0.5, (err[(t >= 15.3) & (t < 20.0)].max(), before)


def test_a_lane_back_from_a_silence_restarts_when_the_fallback_gyro_was_in_doubt():
    """Hover seed 336 (bench/fault_combos.py --seed 4, case 32): IMU1's gyro steps by 17.6 °/s per axis
    (11.63-15.51 s) and the split is held on IMU2, which is then silent 11.75-17.22 s. IMU1, excluded for
    its gyro, is the fallback meanwhile, and the attitude goes 100° off. IMU2's lane took that attitude on
    its return, the attribution at 17.44 s switched the output to it, and the output stayed 56-100° off
    until 30 s. A fallback whose gyro is in doubt is no reference: the lane restarts from its own samples,
    and from 18 s the output is back within a few degrees (1° measured)."""
    eps, t, err = _flight_errors(("0:gyro_bias_step:11.63:15.51:17.6", "1:dropout:11.75:17.22"), seed=336,
                                 duration_s=25.0, scenario="hover")
    assert err[(t >= 14.0) & (t < 17.0)].min() > 30.0          # (the fallback's gyro: nothing to undo)
    assert err[t >= 18.0].max() < 5.0, err[t >= 18.0].max()
    assert all(e.virtual.health[0].state == Health.EXCLUDED for e, ti in zip(eps, t) if 11.8 <= ti)


def _excluded_at(eps, t, k: int) -> float | None:
    """When IMU ``k`` was first excluded with evidence against its values (not a timeout alone), s."""
    for e, ti in zip(eps, t):
        h = e.virtual.health[k]
        if h.state == Health.EXCLUDED and h.reasons & (FaultReason.DISAGREE_GYR | FaultReason.DISAGREE_ACC):
            return float(ti)
    return None


def test_a_fault_on_the_last_imu_while_the_other_is_out_for_a_timeout_is_attributed():
    """Hover seed 209 (bench/fault_combos.py --seed 1 --cases 40, case 38): 16 % of the frames dropped from
    7.64 s timed IMU2 out (9.87 s); IMU1, the last in use, then steps by 11.6 °/s per axis (10.14-11.53 s)
    and turns 28× noisy (from 10.59 s). The last IMU is never excluded for evidence and IMU2's
    re-admission needed agreement with it: IMU1 alone until 28 s, 24-27° RMS over 12-20 s. IMU2, out
    for a timeout alone, now challenges IMU1 as a two-IMU disagreement. The lossy link alone no longer
    times an IMU out (test_lossy_link.py), so IMU2 drops out for 0.1 s at 9.8 s as well (its seq stops;
    out at 9.86 s on the loss-lengthened timeout): IMU1 is attributed at 10.35 s and the error stays near
    IMU2's (1.5° at most after 12 s). Without the challenge IMU1 is never excluded."""
    faults = ("link:drop:7.64:13.58:0.163", "1:dropout:9.8:9.9", "0:noise:10.59:19.23:28.2",
              "0:gyro_bias_step:10.14:11.53:11.6")
    eps, t, err = _flight_errors(faults, seed=209, duration_s=20.0, scenario="hover")
    assert any(e.virtual.health[1].reasons & FaultReason.TIMEOUT for e, ti in zip(eps, t) if 9.8 < ti < 10.1)
    t_out = _excluded_at(eps, t, 0)
    assert t_out is not None and t_out < 11.14, t_out
    assert all(e.virtual.health[1].weight == 1.0 for e, ti in zip(eps, t) if ti > t_out + 0.05)
    assert err[t >= 12.0].max() < 4.0, err[t >= 12.0].max()


def test_a_fault_on_the_imu_back_from_a_timeout_keeps_it_out():
    """The other way round, flight seed 3: IMU2 drops out (10-11 s, a timeout) and its gyro steps by
    10 °/s per axis from 11.3 s, after its return. Its challenge of IMU1 is attributed to it: IMU1 stays in
    use throughout and IMU2 out, with the disagreement and the reference check among its reasons."""
    eps, t, err = _flight_errors(("1:dropout:10:11", "1:gyro_bias_step:11.3:20:10"), seed=3, duration_s=20.0)
    assert all(e.virtual.health[0].state != Health.EXCLUDED and e.virtual.health[0].weight == 1.0
               for e, ti in zip(eps, t) if ti >= 10.1)
    t_out = _excluded_at(eps, t, 1)
    assert t_out is not None and 11.3 < t_out < 12.3, t_out
    last = eps[-1].virtual.health[1]
    assert last.state == Health.EXCLUDED and last.reasons & FaultReason.REFERENCE
    assert err[t >= 10.0].max() < 5.0, err[t >= 10.0].max()


def test_a_ramp_on_the_last_imu_while_the_other_is_out_for_i2c_errors_is_attributed():
    """Hover seed 723 (bench/fault_combos.py --seed 7, case 8): IMU2's bus fails 88 % of the reads
    (7.72-9.26 s), it is excluded for I²C errors, and before its 10 s re-admission IMU1, the last in use,
    ramps (0.48 °/s² per axis from 18.59 s). Only a timeout made a challenger: IMU1 was never excluded and
    the output followed it to 9°, 6.1° RMS over 5-30 s against 1.35° for IMU2 alone. The failed reads are
    flagged and never fused, so an I²C exclusion is no evidence against IMU2's values either: it now
    challenges IMU1, which is attributed within 2.6 s of the ramp's onset (measured 21.09 s; 20.79 s before
    the offsets learned from every epoch and the gates took the two-tap mean of their residuals,
    20.89 s with the first alone)."""
    eps, t, err = _flight_errors(("0:gyro_bias_ramp:18.59:23.66:0.477", "1:i2c_error:7.72:9.26:0.878"),
                                 seed=723, duration_s=24.0, scenario="hover")
    assert any(e.virtual.health[1].reasons & FaultReason.I2C_ERRORS
               and e.virtual.health[1].state == Health.EXCLUDED for e, ti in zip(eps, t) if 7.7 < ti < 8.0)
    t_out = next((ti for e, ti in zip(eps, t) if e.virtual.health[0].state == Health.EXCLUDED
                  and e.virtual.health[0].reasons & FaultReason.REFERENCE), None)
    assert t_out is not None and 18.59 < t_out < 21.2, t_out
    assert all(e.virtual.health[1].weight == 1.0 for e, ti in zip(eps, t) if ti > t_out + 0.05)
    assert err[t >= 18.0].max() < 2.5, err[t >= 18.0].max()


@pytest.mark.parametrize("faulty", [0, 1])
def test_a_gyro_step_after_an_i2c_exclusion_is_attributed_once_the_burst_has_leaked_away(faulty):
    """Flight seed 3: IMU2's bus fails 90 % of the reads (10-11 s) and it is excluded for them; from 12 s
    IMU ``faulty`` steps by 10 °/s per axis. IMU2 is observed against IMU1 from the step's onset and the
    pair decided once its I²C burst has leaked below the exclusion level (13.41 s): restored with its reads
    still failing it would be excluded again at once. Its I²C errors are left out of the attribution's
    evidence (they blamed IMU2 for IMU1's step: IMU1 kept, 90° off by 20 s). IMU1 at fault: excluded
    with the reference check by 13.6 s and IMU2 in use from then, within 1° after 14 s. IMU2 at fault: it
    stays out with the disagreement and the reference check, IMU1 in use throughout."""
    eps, t, err = _flight_errors(("1:i2c_error:10:11:0.9", f"{faulty}:gyro_bias_step:12:20:10"), seed=3,
                                 duration_s=20.0)
    good = 1 - faulty
    t_out = next((ti for e, ti in zip(eps, t) if e.virtual.health[faulty].state == Health.EXCLUDED
                  and e.virtual.health[faulty].reasons & FaultReason.REFERENCE), None)
    assert t_out is not None and 12.0 < t_out < 13.6, t_out
    assert all(e.virtual.health[good].weight == 1.0 for e, ti in zip(eps, t) if ti > 14.0)
    last = eps[-1].virtual.health[faulty]
    assert last.state == Health.EXCLUDED and last.reasons & FaultReason.DISAGREE_GYR
    assert err[t >= 14.0].max() < 1.0, err[t >= 14.0].max()
    if faulty == 1:
        assert err[t >= 5.0].max() < 1.0 and all(e.virtual.health[0].state != Health.EXCLUDED for e in eps)


def test_a_noise_blow_up_on_the_last_imu_is_compared_with_the_imu_back_from_a_timeout():
    """IMU1 drops out (10-10.4 s, a timeout) and IMU2, the last in use, turns 10× noisy from 11 s. The noise
    test compares an IMU with the others in use, and there were none: IMU2 stayed in use until IMU1's
    re-admission at 20.4 s. The IMU back from the timeout now makes the pair: IMU2 is excluded for its
    noise within a second and IMU1 restored."""
    eps, t, _ = _flight_errors(("0:dropout:10:10.4", "1:noise:11:20:10"), duration_s=20.0)
    out = next((ti for e, ti in zip(eps, t) if e.virtual.health[1].state == Health.EXCLUDED), None)
    assert out is not None and 11.0 < out < 12.0, out
    assert eps[[i for i, ti in enumerate(t) if ti >= out][0]].virtual.health[1].reasons & FaultReason.NOISE
    assert all(e.virtual.health[0].state == Health.HEALTHY and e.virtual.health[0].weight == 1.0
               for e, ti in zip(eps, t) if ti > out + 0.05)


def test_at_output_level_an_imu_readmitted_after_a_fault_comes_back_with_the_virtual_imus_attitude():
    """bench/fault_combos.py --seed 8, case 32: output level, flight seed 5, a 1.09 m/s² accelerometer step
    on IMU1 over 3.62-10.86 s. IMU1 is excluded at once and re-admitted at 21.6 s; its own estimator ran
    through the step and still carried its tilt, which output-level fusion weighed back in: 2.20° on
    average over 22-30 s. Its lane now starts again from the virtual IMU's attitude at the re-admission
    (Pipeline._resync_readmitted): 1.04°."""
    eps, t, err = _flight_errors(("0:acc_bias_step:3.62:10.86:1.09",), seed=5, params=FusionParams(level="output"))
    back = [ti for e, ti in zip(eps, t) if e.virtual.health[0].state == Health.READMITTING]
    assert back and 20.0 < back[0] < 23.0, back[:1]
    assert err[t >= 22.0].mean() < 1.5, err[t >= 22.0].mean()
