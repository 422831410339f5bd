"""The pure core on simulator data: methods, slots of disabled IMUs, determinism."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vimu_mav.align import MountConfig
from vimu_mav.config import ImuConfig, load_config
from vimu_mav.pipeline import GapBridge, Pipeline, PipelineConfig, pipeline_epochs
from vimu_mav.protocol import StreamDecoder, decode_all
from vimu_mav.samples import BodyImuSample, Health, ImuSample, RawCounts, SampleFlags
from vimu_mav.session import pipeline_config
from vimu_mav.sim import BoardSim, SimConfig

from attitude_errors import angles_deg
from simmounts import sim_mounts


def _run(scenario: str, method: str, full: bool = False, seed: int = 3, duration: float = 30.0):
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=duration, seed=seed, full=full))
    events, counters = decode_all(b"".join(b for _, b in sim.wire()))
    assert counters.errors == 0
    mounts = sim_mounts(sim)
    eps = pipeline_epochs(events, PipelineConfig(mounts=mounts, estimator=method))
    return eps, sim.truth()


def _attitude_errors_deg(eps, truth, settle_s: float = 5.0, inclination: bool = False):
    t = np.array([e.t_us for e in eps])
    q = np.array([e.nav.q_nb for e in eps])
    k = np.searchsorted(truth["t_us"], t).clip(0, len(truth["t_us"]) - 1)
    ang = angles_deg(q, truth["q_nb"][k], inclination)
    return ang[t > t[0] + settle_s * 1e6]


def test_chip_method_uses_each_imus_ndof_quaternion_in_the_body_frame():
    """IMU_FULL frames: the chip's own attitude of each IMU, rotated by its mounting and fused. The
    simulated chip is truth plus a small error (sim.py), so this checks the frames and the plumbing."""
    eps, truth = _run("oscillation_z", "chip", full=True)
    err = _attitude_errors_deg(eps, truth)
    assert np.sqrt(np.mean(err ** 2)) < 3.0 and err.max() < 6.0


def test_chip_method_without_imu_full_falls_back_to_gyro_propagation():
    eps, truth = _run("static", "chip", full=False, duration=10.0)
    assert len(eps) > 900          # still produces epochs (from the accelerometer tilt and the gyro)


def test_disabled_imu_leaves_no_slot():
    """[[imu]] enabled = false: that board IMU's samples are ignored, the others keep their mounting."""
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, imu=(ImuConfig(index=0, enabled=False),
                                        dataclasses.replace(cfg.imu_config(1))))
    pc = pipeline_config(cfg)
    assert pc.board_index == (1,) and len(pc.mounts) == 1
    sim = BoardSim(SimConfig(scenario="static", duration_s=5.0, seed=1))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(pc)
    eps = [e for ev in events for e in p.step(ev)]
    assert len(eps) > 400 and p.ignored_samples > 400
    assert all(len(e.virtual.health) == 1 and e.virtual.health[0].imu == 0 for e in eps)
    # level board, IMU1 mounted ROLL_180_YAW_90: in the body frame the specific force at rest is -g on z (FRD)
    assert eps[-1].virtual.acc_mps2[2] == pytest.approx(-9.8, abs=0.3)


def test_the_core_is_deterministic():
    a, _ = _run("flight", "quaternion", seed=5, duration=20.0)
    b, _ = _run("flight", "quaternion", seed=5, duration=20.0)
    assert [e.nav for e in a] == [e.nav for e in b]


def _fault_window_rmse(lane_recovery_s: float, seed: int, imu: int) -> tuple[float, int]:
    """Inclination RMSE (deg) from the fault onset to the end, and the number of recoveries."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=seed, faults=(f"{imu}:gyro_bias_ramp:15:40:0.35",))
    sim = BoardSim(cfg)
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    # calibrated magnetometers (the simulator's true hard/soft iron), as after `vimu-mav calibrate`
    mounts = sim_mounts(sim, truth)
    est = load_config(None).estimator.params             # the service's settings (tau_acc_s 10 s)
    p = Pipeline(PipelineConfig(mounts=mounts, estimator_params=est, lane_recovery_s=lane_recovery_s))
    eps = [e for ev in events for e in p.step(ev)]
    err = _attitude_errors_deg(eps, truth, settle_s=0.0, inclination=True)
    t = np.array([e.t_us for e in eps]) * 1e-6
    t = t[t > t[0]]                                    # as _attitude_errors_deg keeps them
    return float(np.sqrt(np.mean(err[t >= 15.0] ** 2))), (p.recovery.recoveries if p.recovery else 0)


def test_lane_recovery_reduces_the_error_of_a_slow_gyro_ramp():
    """A 0.35 °/s² gyro ramp on the second IMU is conclusive only after seconds; meanwhile it tilts the
    fused attitude. Rebuilding the attitude from the healthy IMU's own lane at the exclusion removes part
    of that: on average over eight boards, inclination RMSE 0.827° against 0.864° (0.96 ×; 0.824°
    against 0.879° while the offsets learned from every 8th epoch alone, 0.821° against 0.883° before the
    τ_acc scaling counted the manoeuvres, 0.828° against 0.893° with the slow gate at 0.5 °/s and offsets
    over 120 s, which detected the ramp later)."""
    without, with_rec = [], []
    for seed in range(8):
        a, n0 = _fault_window_rmse(0.0, seed=seed, imu=1)
        b, n1 = _fault_window_rmse(3.0, seed=seed, imu=1)
        assert n0 == 0 and n1 >= 1
        without.append(a)
        with_rec.append(b)
    assert np.mean(with_rec) < 0.97 * np.mean(without), (with_rec, without)


def test_lane_recovery_rebuilds_from_the_lanes_relative_motion():
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.rotations import quat_from_euler, quat_mul
    from vimu_mav.samples import FaultReason, Health

    class Est:
        q = (1.0, 0.0, 0.0, 0.0)

        def set_attitude(self, q):
            self.q = tuple(q)

    rec = LaneRecovery(lookback_s=1.0, period_s=0.1, switch_after_s=1.5)     # look-back for quick faults
    offset = quat_from_euler(0.02, -0.01, 0.5)           # the lane's own constant offset and heading
    for k in range(30):                                  # 3 s of yaw rotation at 0.2 rad/s
        q_true = quat_from_euler(0.0, 0.0, 0.2 * k * 0.1)
        rec.observe(k * 100_000, q_true, [tuple(quat_mul(offset, q_true)), None])
    est = Est()
    lanes_now = [tuple(quat_mul(offset, quat_from_euler(0.0, 0.0, 0.2 * 3.0))), None]
    excl = [FusionEvent(3_000_000, 1, Health.SUSPECT, Health.EXCLUDED, FaultReason.TIMEOUT, "")]
    assert not rec.on_events(est, excl, lanes_now, (1.0, 0.0), 3_000_000)   # a timeout fused nothing bad
    excl = [FusionEvent(3_000_000, 1, Health.SUSPECT, Health.EXCLUDED, FaultReason.DISAGREE_GYR, "")]
    assert rec.on_events(est, excl, lanes_now, (1.0, 0.0), 3_000_000)
    # the relative rotation of a lane with a constant offset in the earth frame is not its true body
    # rotation; here offset and motion commute (both about z, plus a small tilt), so the check is on yaw
    yaw = math.atan2(2 * (est.q[0] * est.q[3] + est.q[1] * est.q[2]), 1 - 2 * (est.q[2] ** 2 + est.q[3] ** 2))
    assert yaw == pytest.approx(0.6, abs=0.03)


def test_lanes_at_a_lower_rate_follow_the_every_sample_lanes():
    """``lane_rate_hz``: the recovery lanes integrate block means at about 50 Hz instead of every sample.
    Over a flight with yaw turns and vibration their attitude stays within a fraction of a degree of the
    lanes run on every sample, and a lane read between two block ends includes its partial block."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=24.0, seed=2, rate_hz=200.0))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    mounts = sim_mounts(sim)
    slow = Pipeline(PipelineConfig(mounts=mounts, lane_rate_hz=50.0))
    every = Pipeline(PipelineConfig(mounts=mounts, lane_rate_hz=0.0))
    worst = 0.0
    n_read = 0
    for i, ev in enumerate(events):
        slow.step(ev)
        every.step(ev)
        if i % 97 == 0 and i > 2000:                      # reads at arbitrary phases of the 4-sample blocks
            for qa, qb in zip(slow._lane_quats(), every._lane_quats()):
                assert qa is not None and qb is not None
                c = min(1.0, abs(sum(x * y for x, y in zip(qa, qb))))
                worst = max(worst, math.degrees(2.0 * math.acos(c)))
                n_read += 1
    assert n_read > 100
    assert 0.0 < worst < 0.4, worst


def test_calibration_files_give_the_fusion_its_field_strength():
    """Calibration files are applied before fusion (sensor axes), so the pipeline passes their fitted
    field strength on: the field is then a reference from the start (fusion.mag_reference_trusted)."""
    from vimu_mav.calib import ImuCalibration
    cals = {0: ImuCalibration(imu=0, field_ut=49.0), 1: ImuCalibration(imu=1, field_ut=51.0)}
    p = Pipeline(PipelineConfig(calibrations=cals))
    assert p.fusion.params.mag_field_ut == pytest.approx(50.0)
    assert p.fusion.mag_reference_trusted
    one = Pipeline(PipelineConfig(calibrations={0: cals[0]}))         # IMU 1 uncalibrated: no claim
    assert one.fusion.params.mag_field_ut is None and not one.fusion.mag_reference_trusted
    remapped = Pipeline(PipelineConfig(mounts=(MountConfig(),), board_index=(1,), calibrations={1: cals[1]}))
    assert remapped.fusion.params.mag_field_ut == pytest.approx(51.0)


def test_lane_block_means_are_the_running_sums_to_the_bit():
    """A lane block keeps its samples and sums them at its update: the same floats as the running sums
    the block used to keep (left to right from 0.0), and the newest magnetometer reading only if asked."""
    from vimu_mav.pipeline import _LaneBlock
    rng = np.random.default_rng(5)
    blk = _LaneBlock()
    g = a = (0.0, 0.0, 0.0)
    n, length = 0, 0.0
    for i in range(9):
        gyr = tuple(float(x) for x in rng.normal(size=3) * 0.3)
        acc = (-0.0, 0.0, -9.81) if i == 0 else tuple(float(x) for x in rng.normal(size=3) + [0, 0, -9.81])
        mag = (20.0 + i, 0.0, 45.0) if i in (2, 5) else None
        assert blk.add(BodyImuSample(0, i * 2500, acc, gyr, mag), 0.0025) == length + 0.0025
        g = tuple(x + y for x, y in zip(g, gyr))
        a = tuple(x + y for x, y in zip(a, acc))
        n += 1
        length += 0.0025
    samples = list(blk.samples)
    mean_g, mean_a, mag, dt = blk.take(True)
    assert mean_g == tuple(x * (1.0 / n) for x in g) and mean_a == tuple(x * (1.0 / n) for x in a)
    assert mag == (25.0, 0.0, 45.0) and dt == length
    assert not blk.samples and blk.dt_s == 0.0
    blk.samples = samples
    assert blk.take(False)[2] is None


def test_an_accelerometer_step_at_rest_is_attributed_by_the_estimator_s_rest():
    """The fusion attributes a two-IMU disagreement at rest by |f| ≈ g: the rest it is told of is the
    estimator's (gyro and specific force near their low-passes), which a 0.58 m/s² step per axis of one
    accelerometer leaves alone. The ZUPT's moving standard deviation took the step for motion for a window
    and a half: the attribution waited for it, 1.48 s after the onset (here 0.50 s; the unresolved hold of
    the healthy IMU came at 0.40 s either way)."""
    cfg = SimConfig(scenario="static", duration_s=11.0, seed=3, n_imu=2,
                    faults=(f"1:acc_bias_step:8:16:{1 / math.sqrt(3):g}",))
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    pipe = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))
    texts = []
    for ev in events:
        for e in pipe.step(ev):
            texts += [(e.t_us * 1e-6, x) for x in e.events]
    attributed = [t for t, x in texts if x.startswith("IMU2 EXCLUDED") and "UNRESOLVED" not in x]
    assert attributed and 8.0 < attributed[0] <= 8.75, texts
    assert not any(x.startswith("IMU1 EXCLUDED") and "UNRESOLVED" not in x for _, x in texts), texts


def test_slots_and_step_sample():
    """Samples of a board IMU without a slot are ignored (with and without board_index); step_sample is
    step for an ImuSample."""
    sim = BoardSim(SimConfig(scenario="static", duration_s=3.0, seed=1))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    one = Pipeline(PipelineConfig(mounts=(MountConfig(),)))                       # board IMU 1 has no slot
    listed = Pipeline(PipelineConfig(mounts=(MountConfig(),), board_index=(0, 1)))  # more boards than mounts
    direct = Pipeline(PipelineConfig(mounts=(MountConfig(),)))
    from vimu_mav.samples import ImuSample
    a = [e for ev in events for e in one.step(ev)]
    b = [e for ev in events for e in listed.step(ev)]
    c = [e for ev in events if isinstance(ev, ImuSample) for e in direct.step_sample(ev)]
    n1 = sum(1 for ev in events if isinstance(ev, ImuSample) and ev.imu == 1)
    assert n1 > 200 and one.ignored_samples == listed.ignored_samples == direct.ignored_samples == n1
    assert len(a) > 200 and a == b == c
    assert all(len(e.virtual.health) == 1 for e in a)


def test_per_imu_attitudes_and_lanes_by_configuration():
    """The per-IMU step chosen at construction: per-IMU attitudes in every epoch when asked for (the
    lanes then run on every sample), recovery lanes alone otherwise, neither without recovery."""
    sim = BoardSim(SimConfig(scenario="static", duration_s=3.0, seed=2))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    mounts = sim_mounts(sim)
    runs = {}
    for name, kw in {"lanes": {}, "per_imu": dict(per_imu_attitude=True),
                     "none": dict(lane_recovery_s=0.0)}.items():
        p = Pipeline(PipelineConfig(mounts=mounts, **kw))
        runs[name] = (p, [e for ev in events for e in p.step(ev)])
    p, eps = runs["per_imu"]
    assert all(len(e.per_imu_att) == 2 for e in eps)
    assert all(a is not None and a.t_us == b.t_us for e in eps[5:] for a, b in zip(e.per_imu_att, e.per_imu))
    assert all(q is not None for q in p._lane_quats())
    p, eps = runs["lanes"]
    assert p.recovery is not None and all(e.per_imu_att == () for e in eps)
    assert all(q is not None for q in p._lane_quats()) and all(b.samples == [] for b in p._lane_acc)
    p, eps = runs["none"]
    assert p.recovery is None and p.imu_estimators == [None, None]
    # the fused solution does not depend on whether per-IMU attitudes are reported
    assert [e.nav for e in runs["lanes"][1]] == [e.nav for e in runs["per_imu"][1]]


class _EstWithBias:
    """The two recovery entry points of an estimator (ahrs.QuatFilter has both), recorded."""

    def __init__(self) -> None:
        self.q = (1.0, 0.0, 0.0, 0.0)
        self.bias = (0.0, 0.0, 0.0)

    def set_attitude(self, q):
        self.q = tuple(q)

    def set_gyr_bias(self, b):
        self.bias = tuple(b)


def test_lane_recovery_switches_to_the_lane_after_a_slowly_built_fault_and_hands_the_bias_over():
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.rotations import quat_from_euler
    from vimu_mav.samples import FaultReason, Health

    t = 10_000_000
    lane0 = tuple(quat_from_euler(0.1, -0.05, 1.0))
    fused_then = tuple(quat_from_euler(0.0, 0.0, 0.0))
    excl = [FusionEvent(t, 1, Health.SUSPECT, Health.EXCLUDED, FaultReason.DISAGREE_GYR, "")]
    biases = [(0.01, -0.02, 0.003), (0.5, 0.5, 0.5)]
    offsets = [(0.004, 0.001, -0.002), (-0.004, -0.001, 0.002)]
    # IMU2 had disagreed for 4 s: the fused attitude is contaminated beyond any look-back -> the lane's
    rec = LaneRecovery(lookback_s=3.0, period_s=0.1, switch_after_s=1.5)
    rec.observe(t - 3_000_000, fused_then, [fused_then, fused_then])
    est = _EstWithBias()
    assert rec.on_events(est, excl, [lane0, None], (1.0, 0.0), t, biases, offsets, [t - 100_000, t - 4_000_000])
    assert est.q == lane0 and rec.switches == 1
    assert est.bias == pytest.approx((0.006, -0.021, 0.005))          # lane bias less the fusion's offset
    # a fault that built up within 0.3 s: rebuilt from the look-back (the lane's relative motion: none)
    rec = LaneRecovery(lookback_s=3.0, period_s=0.1, switch_after_s=1.5)
    rec.observe(t - 3_000_000, fused_then, [lane0, lane0])
    est = _EstWithBias()
    assert rec.on_events(est, excl, [lane0, None], (1.0, 0.0), t, biases, offsets, [t - 100_000, t - 300_000])
    assert est.q == pytest.approx(fused_then) and rec.switches == 0
    assert est.bias == pytest.approx((0.006, -0.021, 0.005))
    # without the handover the bias is left alone
    rec = LaneRecovery(lookback_s=3.0, period_s=0.1, bias_handover=False)
    est = _EstWithBias()
    assert rec.on_events(est, excl, [lane0, None], (1.0, 0.0), t, biases, offsets, [t, t - 4_000_000])
    assert est.bias == (0.0, 0.0, 0.0) and est.q == lane0


def test_lane_recovery_switches_by_default_for_every_exclusion_and_adopts_the_lanes_state():
    """The default hands the output to the healthy lane whatever the reason (a timeout too: the fused
    state was built on both IMUs), taking the lane estimator's whole state where it is the same filter."""
    from vimu_mav.ahrs import QuatFilter
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.samples import FaultReason, Health

    t = 10_000_000
    lane, fused = QuatFilter(), QuatFilter()
    for k in range(300):                  # the lane tilted and turning, the fused filter level and still
        lane.update((0.0, 0.0, 0.3), (-2.0, 1.0, -9.5), None, 0.01)
        fused.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.81), None, 0.005)
    excl = [FusionEvent(t, 1, Health.HEALTHY, Health.EXCLUDED, FaultReason.TIMEOUT, "")]
    offsets = [(0.004, 0.001, -0.002), (-0.004, -0.001, 0.002)]
    rec = LaneRecovery()
    assert rec.on_events(fused, excl, [lane.quat, None], (1.0, 0.0), t, [lane.gyr_bias_rads, None], offsets,
                         [t, t], [lane, QuatFilter()])
    assert rec.switches == rec.recoveries == 1
    assert fused.quat == pytest.approx(lane.quat, abs=1e-12)
    assert fused.s.delta == lane.s.delta
    assert fused.s.dt_nom == pytest.approx(0.005)                       # its own sample period kept
    # the specific-force low-pass converted to its own coefficients: the same filtered output
    cf, cl = fused.coeffs.acc_b, lane.coeffs.acc_b
    np.testing.assert_allclose(np.divide(fused.s.lp2, cf[2] - cf[4]), np.divide(lane.s.lp2, cl[2] - cl[4]),
                               rtol=1e-12)
    assert fused.gyr_bias_rads == pytest.approx(np.subtract(lane.gyr_bias_rads, offsets[0]))


def test_a_switch_counts_a_fault_stamped_after_the_virtual_sample_as_built_up_for_no_time():
    """The virtual sample of an epoch in which an IMU is out of use carries its used samples' time, which
    can precede the epoch time the fusion stamps agreement with: that is a fault built up for 0 s, which
    the default (switch_after_s 0) switches for, not a negative time that took the look-back instead."""
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.rotations import quat_from_euler
    from vimu_mav.samples import FaultReason, Health

    t = 10_000_000
    lane0 = tuple(quat_from_euler(0.1, -0.05, 1.0))
    excl = [FusionEvent(t, 1, Health.SUSPECT, Health.EXCLUDED, FaultReason.NOISE, "")]
    rec = LaneRecovery()
    rec.observe(t - 3_000_000, quat_from_euler(0.0, 0.0, 0.0), [lane0, lane0])
    est = _EstWithBias()
    assert rec.on_events(est, excl, [lane0, None], (1.0, 0.0), t, [(0.0, 0.0, 0.0), None],
                         [(0.0, 0.0, 0.0)] * 2, [t, t + 250])
    assert est.q == lane0 and rec.switches == 1


def test_after_a_switch_the_output_is_the_healthy_imu_alone():
    """The lanes integrate the epochs the caller is given (not the first, which only sets the clock), so a
    single-IMU estimator fed from ``Epoch.per_imu`` (and, where an epoch has no sample of its IMU, from
    the virtual IMU with that IMU's offsets, as Pipeline._fill: two split epochs here) is the lane, bit for
    bit; after a switch the virtual samples carry the healthy IMU's own times, not the mean with the
    excluded IMU's read jitter. Measured (hover, seed 2, IMU2 stuck, every-sample lanes): the fused
    attitude 0.005° RMS from that IMU alone after the switch; 0.035° with the mean times, 0.08° with the
    lanes one sample ahead."""
    from vimu_mav.ahrs import make_estimator
    from vimu_mav.pipeline import _PeriodTracker

    sim = BoardSim(SimConfig(scenario="hover", duration_s=25.0, seed=2, faults=("1:stuck:15:25",)))
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    est = load_config(None).estimator
    pipe = Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params, lane_rate_hz=0.0))
    single = make_estimator("quaternion", est.params)
    period = _PeriodTracker(pipe.config.max_dt_s)
    lane = pipe.imu_estimators[0]
    same, stamps, diffs, filled = [], [], [], 0
    for ev in events:
        for e in pipe.step(ev):
            b = next((b for b in e.per_imu if b.imu == 0), None)
            if b is None and e.virtual.n_used and period.last_us is not None:
                v, go, ao = e.virtual, pipe.fusion.gyr_offset_rads(0), pipe.fusion.acc_offset_mps2(0)
                b = BodyImuSample(0, v.t_us, tuple(x + o for x, o in zip(v.acc_mps2, ao)),
                                  tuple(x + o for x, o in zip(v.gyr_rads, go)), None)
                filled += 1
            if b is not None:
                dt = period.step(b.t_us)
                if dt is not None:
                    single.update(b.gyr_rads, b.acc_mps2, b.mag_ut, dt)
                if e.virtual.health[1].weight == 0.0 and any(x.imu == 1 for x in e.per_imu):
                    stamps.append(e.t_us == b.t_us)      # IMU2 delivered, out of use
            same.append(lane.quat == single.quat)
            if e.t_us > 16_000_000:
                d = abs(float(np.dot(pipe.estimator.quat, single.quat)))
                diffs.append(math.degrees(2.0 * math.acos(min(1.0, d))))
    assert all(same) and filled == 2
    assert pipe.recovery.switches == 1
    assert len(stamps) > 500 and all(stamps)
    assert math.sqrt(np.mean(np.square(diffs))) < 0.015, math.sqrt(np.mean(np.square(diffs)))


def test_the_estimator_on_the_virtual_imu_holds_the_inclination_longer_by_the_number_of_imus_it_averages():
    """τ_acc·√N_eff on the virtual IMU (N_eff from the health weights), τ_acc for the lanes; after an
    exclusion the switch hands over a lane at τ_acc; the reported attitude variance is not scaled
    (bias variance 1/N_eff times τ_acc² N_eff); tau_acc_scaling false keeps τ_acc. (The whole of N_eff,
    ``tau_acc_manoeuvre_mps2`` 0: in this hover the default would keep τ_acc, the next test.)"""
    sim = BoardSim(SimConfig(scenario="hover", duration_s=20.0, seed=2, faults=("1:stuck:14:20",)))
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    est = load_config(None).estimator
    tau = est.params.tau_acc_s
    pipes = [Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params,
                                     tau_acc_scaling=on, tau_acc_manoeuvre_mps2=0.0)) for on in (True, False)]
    seen: list[list[float]] = [[], []]
    var: list[tuple[float, float]] = []
    for ev in events:
        for j, p in enumerate(pipes):
            for e in p.step(ev):
                seen[j].append(p.estimator.params.tau_acc_s)
                if j == 0 and 5e6 < e.t_us < 14e6:
                    var.append((e.nav.att_var[0], p.imu_estimators[0].att_var[0]))
    on, off = np.array(seen[0]), np.array(seen[1])
    n = len(on)
    mid = on[n // 4:n * 2 // 3]
    assert np.all(np.abs(mid / (tau * math.sqrt(2.0)) - 1.0) < 0.05), (mid.min(), mid.max())   # both IMUs in use
    assert pipes[0].recovery.switches == 1 and on[-1] == tau                          # IMU2 excluded
    assert pipes[0].imu_estimators[0].params.tau_acc_s == tau and np.all(off == tau)
    v = np.array(var)
    assert np.all(np.abs(v[:, 0] / v[:, 1] - 1.0) < 0.2), (v[:, 0] / v[:, 1]).min()


def test_the_virtual_imus_longer_time_constant_comes_with_the_manoeuvres():
    """``tau_acc_manoeuvre_mps2`` (0.3 m/s²): N_eff counts as far as the vehicle manoeuvres. The averaged
    gyro holds the inclination longer through the linear accelerations of a manoeuvre, which are the
    same for every IMU; in hover it has nothing to hold, and the longer low-pass would only turn the
    averaged gyro bias into the same tilt. It starts as if manoeuvring (within 5 % of √2, its steps); in
    hover it falls (A over τ_acc: below 1.2 τ_acc after 35 s, 11.3 s at 39 s), in flight it stays within
    10 % of √2 while the translations last (the flight profile translates from about 10 s)."""
    est = load_config(None).estimator
    tau = est.params.tau_acc_s
    seen = {}
    for scenario in ("hover", "flight"):
        sim = BoardSim(SimConfig(scenario=scenario, duration_s=40.0, seed=2))
        truth = sim.truth()
        events, _ = decode_all(b"".join(b for _, b in sim.wire()))
        p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params))
        seen[scenario] = np.array([(e.t_us * 1e-6, p.estimator.params.tau_acc_s) for ev in events
                                   for e in p.step(ev)])
    hover, flight = seen["hover"], seen["flight"]
    assert abs(hover[0, 1] / (tau * math.sqrt(2.0)) - 1.0) < 0.05, hover[0]
    assert np.all(hover[hover[:, 0] > 35.0, 1] < 1.2 * tau), hover[-1]
    late = flight[flight[:, 0] > 12.0, 1]
    assert np.all(late > 0.9 * tau * math.sqrt(2.0)), late.min()


def test_after_a_switch_the_virtual_imus_time_constant_waits_until_the_lanes_state_is_forgotten():
    """Three IMUs, one stuck: the switch hands over a lane's state, made at τ_acc; τ_acc·√N_eff for the two
    left resumes 2 τ_acc later (raised at once, the largest fused / healthy RMSE ratio of bench/faults.py
    --imus 3 was 1.26 for a stuck IMU, against 1.00), rising by at most ``tau_acc_rise_per_s`` (here 5 %/s,
    in steps of 5 %)."""
    sim = BoardSim(SimConfig(scenario="hover", duration_s=36.0, seed=1, n_imu=3, faults=("2:stuck:6:36",)))
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    est = load_config(None).estimator
    tau = est.params.tau_acc_s
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params,
                                tau_acc_rise_per_s=0.05, tau_acc_manoeuvre_mps2=0.0))
    seen = []
    for ev in events:
        for e in p.step(ev):
            seen.append((e.t_us * 1e-6, p.estimator.params.tau_acc_s))
    t = np.array([x[0] for x in seen])
    v = np.array([x[1] for x in seen])
    assert p.recovery.switches == 1
    assert np.all(np.abs(v[(t > 2.0) & (t < 6.0)] / (tau * math.sqrt(3.0)) - 1.0) < 0.05)
    assert np.all(v[(t > 6.2) & (t < 6.0 + 1.9 * tau)] == tau)
    after = (t > 6.2 + 2.0 * tau)
    ta, va = t[after], v[after]
    assert np.all(np.diff(va) >= 0.0)
    steps = np.nonzero(np.diff(va))[0]
    assert len(steps) >= 5                                   # 5 % steps: 10 s -> 14.1 s
    ts = ta[steps + 1]
    assert np.all(np.diff(ts) > 0.8)                         # 5 % each at 5 %/s: about 1 s apart
    assert 0.9 < va[-1] / (tau * math.sqrt(2.0)) < 1.05      # (within 5 % of its target: steps of 5 %)


def test_with_two_healthy_imus_left_the_switch_takes_their_fused_lanes():
    """Three IMUs, one excluded: the attitude becomes the health-weighted fusion of the two remaining lanes
    (not the heavier lane alone, whose own errors would then be the output's); the rest of the state is
    the heavier lane's."""
    from vimu_mav.ahrs import QuatFilter
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.weighting import fuse_attitudes
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.samples import FaultReason, Health

    t = 10_000_000
    lanes = [QuatFilter(), QuatFilter(), QuatFilter()]
    for k in range(300):                  # three lanes tilted differently, IMU3's the faulty one
        for j, f in enumerate(((-0.3, 0.2, -9.8), (0.4, -0.1, -9.8), (3.0, 0.0, -9.3))):
            lanes[j].update((0.0, 0.0, 0.1), f, None, 0.01)
    fused = QuatFilter()
    for k in range(300):
        fused.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.81), None, 0.01)
    excl = [FusionEvent(t, 2, Health.SUSPECT, Health.EXCLUDED, FaultReason.STUCK, "")]
    weights = (0.6, 0.4, 0.0)
    qs = [ln.quat for ln in lanes]
    rec = LaneRecovery()
    assert rec.on_events(fused, excl, qs, weights, t, [ln.gyr_bias_rads for ln in lanes], [(0.0,) * 3] * 3,
                         [t, t, t], lanes)
    want = fuse_attitudes([qs[0], qs[1], None], None, weights)[0]
    assert fused.quat == pytest.approx(want, abs=1e-9)
    for q in qs:                          # neither lane alone
        assert abs(float(np.dot(fused.quat, q))) < 1.0 - 1e-7
    assert fused.s.delta == lanes[0].s.delta and rec.switches == 1


def test_with_two_healthy_imus_left_the_bias_handed_over_is_their_weighted_mean():
    """Three IMUs, one excluded: the fused estimator's gyro bias becomes the health-weighted mean of the
    remaining lanes' estimates, each less its relative offset (the virtual IMU's bias as each sees it),
    not the heavier lane's alone."""
    from vimu_mav.ahrs import QuatFilter
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.samples import FaultReason, Health

    t = 10_000_000
    d = math.pi / 180.0
    lanes = [QuatFilter(), QuatFilter(), QuatFilter()]
    for ln in lanes:
        for k in range(300):
            ln.update((0.0, 0.0, 0.1), (0.0, 0.0, -9.81), None, 0.01)
    biases = [(0.5 * d, -0.2 * d, 0.1 * d), (-0.3 * d, 0.4 * d, 0.2 * d), (1.0 * d, 1.0 * d, 1.0 * d)]
    for ln, b in zip(lanes, biases):
        ln.set_gyr_bias(b)
    offsets = [(0.3 * d, -0.1 * d, 0.0), (-0.2 * d, 0.2 * d, 0.1 * d), (-0.1 * d, -0.1 * d, -0.1 * d)]
    fused = QuatFilter()
    for k in range(300):
        fused.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.81), None, 0.01)
    excl = [FusionEvent(t, 2, Health.SUSPECT, Health.EXCLUDED, FaultReason.STUCK, "")]
    weights = (0.6, 0.4, 0.0)
    rec = LaneRecovery()
    assert rec.on_events(fused, excl, [ln.quat for ln in lanes], weights, t,
                         [ln.gyr_bias_rads for ln in lanes], offsets, [t, t, t], lanes)
    want = [sum(weights[j] * (lanes[j].gyr_bias_rads[c] - offsets[j][c]) for j in (0, 1)) for c in range(3)]
    assert fused.gyr_bias_rads == pytest.approx(want, abs=1e-12)
    one = [lanes[0].gyr_bias_rads[c] - offsets[0][c] for c in range(3)]     # the heavier lane's alone
    assert max(abs(a - b) for a, b in zip(fused.gyr_bias_rads, one)) > 0.1 * d


def test_a_lane_switch_counts_as_an_estimate_reset_in_odometry():
    """A stuck IMU is excluded in flight: the pipeline switches to the other lane once, the fused attitude of
    that epoch is the lane's (its samples are not integrated a second time), and the navigation state's
    reset_counter (ODOMETRY.reset_counter) counts the switch."""
    cfg = SimConfig(scenario="flight", duration_s=22.0, seed=1, faults=("0:stuck:15:22",))
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim), per_imu_attitude=True))   # lanes on every sample
    eps = [e for ev in events for e in p.step(ev)]
    assert p.recovery.switches == 1
    t = np.array([e.t_us for e in eps]) * 1e-6
    rc = np.array([e.nav.reset_counter for e in eps])
    assert rc[t < 15.0].max() == rc[0] and rc[-1] == rc[0] + 1
    i = int(np.argmax(rc > rc[0]))                    # the switch epoch
    lane = eps[i].per_imu_att[1].q
    assert abs(abs(float(np.dot(eps[i].nav.q_nb, lane))) - 1.0) < 1e-12


def test_a_relabelled_exclusion_switches_to_the_lane_once():
    """A 5 °/s gyro step on IMU1 in flight: the split is excluded unresolved (the output switched to IMU2's
    lane), then attributed, an event EXCLUDED -> EXCLUDED. That second event switched again: the lane the
    output already ran on, a second estimate reset in ODOMETRY's reset_counter. Now one switch, one reset."""
    from vimu_mav.ahrs import QuatFilter
    from vimu_mav.fusion import FusionEvent
    from vimu_mav.pipeline import LaneRecovery
    from vimu_mav.samples import FaultReason, Health

    cfg = SimConfig(scenario="flight", duration_s=20.0, seed=0, faults=("0:gyro_bias_step:11:20:2.88675",))
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))
    eps = [e for ev in events for e in p.step(ev)]
    ex = [x for ep in eps for x in ep.events if x.startswith("IMU1 EXCLUDED")]
    assert ex == ["IMU1 EXCLUDED: excluded (DISAGREE_GYR|UNRESOLVED)",
                  "IMU1 EXCLUDED: fault attributed (DISAGREE_GYR|REFERENCE)"], ex
    assert p.recovery.switches == p.recovery.recoveries == 1
    assert eps[-1].nav.reset_counter == eps[0].nav.reset_counter + 1
    # the rule itself: a relabelling after the switch is none, after a fallback (off the lanes) it is one
    t = 10_000_000
    lane, fused = QuatFilter(), QuatFilter()
    rec = LaneRecovery()

    def on(old: Health) -> bool:
        ev = [FusionEvent(t, 1, old, Health.EXCLUDED, FaultReason.DISAGREE_GYR, "")]
        return rec.on_events(fused, ev, [lane.quat, None], (1.0, 0.0), t, [lane.gyr_bias_rads, None],
                             [(0.0,) * 3] * 2, [t, t], [lane, QuatFilter()])
    assert on(Health.SUSPECT) and not on(Health.EXCLUDED) and rec.recoveries == 1
    rec.off_lanes()
    assert on(Health.EXCLUDED) and rec.recoveries == 2


def test_the_estimator_follows_the_virtual_imus_offset_release():
    """A dropout excludes IMU2; as IMU1's offset is released the fused gyro's bias moves, and the estimator's
    bias estimate moves with it by exactly the reported shift (beside its own slow Kalman updates)."""
    from vimu_mav.ahrs import QuatFilter

    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=2, faults=("1:dropout:15:40",))
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))
    assert isinstance(p.estimator, QuatFilter)
    shifted = []
    orig = p.estimator.shift_gyr_bias
    p.estimator.shift_gyr_bias = lambda d: (shifted.append(tuple(d)), orig(d))[1]
    o_excl = None
    for ev in events:
        o = p.fusion.gyr_offset_rads(0)
        recoveries = p.recovery.recoveries
        p.step(ev)
        if p.recovery.recoveries > recoveries:
            o_excl = o                      # IMU1's offset before the exclusion epoch's release step
    # the lane switch hands over the adopted lane's bias less IMU1's offset, then the release moves it:
    # in all, the virtual IMU's bias shift less the offset at the exclusion
    total = np.sum(shifted, axis=0)
    assert o_excl is not None and len(shifted) > 100                   # every epoch of the release
    np.testing.assert_allclose(total, np.subtract(p.fusion.gyr_bias_shift_rads, o_excl), atol=1e-12)
    assert np.linalg.norm(p.fusion.gyr_bias_shift_rads) > 0.01 * math.pi / 180   # it did move the bias


def test_gyro_bias_handover_and_shift_are_clipped():
    from vimu_mav.ahrs import QuatFilter

    est = QuatFilter()
    clip = est.params.bias_clip_rads
    est.set_gyr_bias((0.001, -1.0, 1.0))
    assert est.gyr_bias_rads == (0.001, -clip, clip)
    est.shift_gyr_bias((0.002, 2 * clip, -0.5 * clip))
    assert est.gyr_bias_rads == pytest.approx((0.003, clip, 0.5 * clip))


def test_the_recovery_lanes_at_50_hz_are_as_good_as_the_same_estimator_on_every_sample():
    """The lanes a switch hands the output to run on 50 Hz block means; the recovery's history reads them
    every 0.05 s without integrating the partial block into them. (It did: steps of 10 and 20 ms on
    coefficients for their mean biased the lanes' bias filters, 1.10° instead of 0.76° here, and the fused
    attitude after a switch was that lane's: 4.3 × the healthy IMU's error, stuck fault, 2 × 400 Hz.)"""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=0)
    sim = BoardSim(cfg)
    truth = sim.truth()
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    est = load_config(None).estimator
    pipes = [Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params,
                                     per_imu_attitude=every)) for every in (False, True)]
    errs: list[list[float]] = [[], []]
    m = truth["mag_earth_ned_ut"]
    d = math.atan2(m[1], m[0])
    qd = np.array([math.cos(d / 2), 0.0, 0.0, math.sin(d / 2)])            # magnetic -> true north
    for ev in events:
        outs = [p.step(ev) for p in pipes]
        for e in outs[0]:
            if e.t_us < 5_000_000:
                continue
            i = int(np.clip(np.searchsorted(truth["t_us"], e.t_us, "right") - 1, 0, len(truth["t_us"]) - 1))
            for j, p in enumerate(pipes):
                q = np.asarray(p.imu_estimators[0].quat)
                w = qd[0] * q[0] - qd[3] * q[3]
                v = np.array([qd[0] * q[1] - qd[3] * q[2], qd[0] * q[2] + qd[3] * q[1], qd[0] * q[3] + qd[3] * q[0]])
                qw = np.concatenate(([w], v))
                errs[j].append(math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(qw, truth["q_nb"][i])))))))
    lane, every = (float(np.sqrt(np.mean(np.square(x)))) for x in errs)
    assert pipes[0]._imu_step.__name__ == "_lane_block_step" and pipes[1]._imu_step.__name__ == "_per_imu_step"
    assert lane <= 1.1 * every, (lane, every)


@pytest.mark.parametrize("method", ["quaternion", "paper"])
def test_a_late_sample_that_splits_a_round_into_extra_epochs_adds_no_rotation(method):
    """One IMU's read late by 0.55 of a period (I²C jitter) falls outside the open epoch: that round gives
    three epochs in two periods (IMU 0 alone, a pair, IMU 1 alone). The estimator on the virtual IMU
    integrates the time that passed between epochs, not one nominal period per epoch (which added a
    period of rotation per late read, 0.005 rad at 0.5 rad/s)."""
    rate_z = 0.5                                      # rad/s, level yaw turn, body FRD
    acc, gyr, mag = (0.0, 0.0, -9.80665), (0.0, 0.0, rate_z), (20.0, 0.0, 40.0)
    raw = RawCounts((0, 0, -981), (320, 0, 640), (0, 0, int(round(rate_z * 180 / math.pi * 16))), 25, 0xFF, 0, 0)
    samples = []
    for i in range(400):                              # 4 s at 100 Hz
        for k in (0, 1):
            t = i * 10_000 + k * 500
            if k == 1 and i % 20 == 10:
                t += 5_500                            # a late read, then the next one on time
            samples.append(ImuSample(k, i, t, acc, gyr, mag, 25.0, 0xFF, 5, 0, int(SampleFlags(0)), raw))
    samples.sort(key=lambda s: s.t_us)
    pipe = Pipeline(PipelineConfig(estimator=method, use_mag=False, lane_recovery_s=0.0))
    eps = [e for s in samples for e in pipe.step_sample(s)]
    assert sum(len(e.per_imu) == 1 for e in eps) >= 30          # the late reads did split rounds

    def yaw(q):
        w, x, y, z = q
        return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    turned = math.remainder(yaw(eps[-1].nav.q_nb) - yaw(eps[0].nav.q_nb), 2 * math.pi)
    expected = rate_z * (eps[-1].t_us - eps[0].t_us) * 1e-6
    # the smoothed period on every epoch (the code before) turned 0.012 rad too far: each split round
    # added 0.005 rad at once, which its average period then took back only in part
    assert abs(turned - expected) < 0.001, (turned, expected)



def _mag_disturbance_runs(level: str, rewind: bool = True) -> list[tuple[dict, Pipeline]]:
    """Hover seed 2 without, then with, 30 µT near IMU2 from 15 s: per epoch time the fused attitude,
    IMU2's own (output level) and the reset counter; and the pipeline."""
    from vimu_mav.fusion import FusionParams

    out = []
    for faults in ((), ("1:mag_disturbance:15:25:30",)):
        sim = BoardSim(SimConfig(scenario="hover", duration_s=25.0, seed=2, faults=faults))
        events, _ = decode_all(b"".join(b for _, b in sim.wire()))
        p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, sim.truth()), fusion=FusionParams(level=level)))
        if faults and not rewind:
            p.heading_rewind = None
        eps = [e for ev in events for e in p.step(ev)]
        out.append(({e.t_us: (e.nav.q_nb, e.per_imu_att[1].q if e.per_imu_att and e.per_imu_att[1] else None,
                                  e.nav.reset_counter)
                     for e in eps}, p))
    return out


def _apart_deg(a: dict, b: dict, which: int, t0_s: float = 15.5) -> np.ndarray:
    """Angle between the two runs' attitudes (``which``: 0 fused, 1 IMU2's own) at the epochs after t0_s."""
    ts = [t for t in a if t in b and t > t0_s * 1e6 and a[t][which] is not None and b[t][which] is not None]
    return np.array([math.degrees(2.0 * math.acos(min(1.0, abs(float(np.dot(a[t][which], b[t][which]))))))
                     for t in ts])


def test_the_heading_corrections_of_a_magnetometer_set_aside_are_undone():
    """30 µT near IMU2 in hover: until the fusion sets its magnetometer aside (0.28 s) half of it reached
    the virtual IMU's field, and at τ_mag = 20 s that turned the heading by 0.8°, kept for tens of seconds
    (0.68° RMS from the undisturbed run over the next 10 s). The heading offset from just before the
    disturbance is restored, so the run goes on as the undisturbed one (0.016° RMS), and the rewind counts
    as an estimate reset (ODOMETRY reset_counter)."""
    (clean, _), (hit, p) = _mag_disturbance_runs("sensor")
    d = _apart_deg(clean, hit, 0)
    assert p.heading_rewind.rewinds == 1
    assert math.sqrt(np.mean(d ** 2)) < 0.05 and d.max() < 0.1, (math.sqrt(np.mean(d ** 2)), d.max())
    (_, _), (kept, _) = _mag_disturbance_runs("sensor", rewind=False)
    assert math.sqrt(np.mean(_apart_deg(clean, kept, 0) ** 2)) > 0.5
    rc = [x[2] for x in hit.values()]
    assert rc[-1] == rc[0] + 1


def test_at_output_level_an_imus_own_estimator_leaves_its_magnetometer_when_the_fusion_does():
    """Output level fuses each IMU's own attitude: IMU2's estimator kept taking its disturbed field, its
    heading went tens of degrees astray and pulled the fused one with its weight (bench/faults.py
    --fusion 'level="output"' --kinds mag_disturbance: fused / healthy RMSE 8.3 on the worst board). While
    the fusion has a magnetometer set aside its lane runs without it, from the heading it had just before."""
    (clean, _), (hit, p) = _mag_disturbance_runs("output")
    lane = _apart_deg(clean, hit, 1)
    fused = _apart_deg(clean, hit, 0)
    assert lane.max() < 0.3, lane.max()
    assert math.sqrt(np.mean(fused ** 2)) < 0.05 and fused.max() < 0.1, (math.sqrt(np.mean(fused ** 2)), fused.max())


def test_after_a_re_admission_the_time_constant_rises_slowly_and_leaves_no_tilt():
    """Flight seed 1: IMU1's accelerometer biased from 15 to 25 s, excluded, re-admitted at 35.7 s while
    the vehicle manoeuvres. Raised to τ_acc·√2 within the 2 s weight ramp, the low-pass kept the part of
    that manoeuvre's linear acceleration it had taken at τ_acc and the rest undid less of it: the
    inclination over 40–70 s was 1.40° RMS against 0.58° on the same board without the fault. Rising by
    0.5 %/s it is 0.54°."""
    def inclination_rms(faults: tuple[str, ...], rise: float) -> float:
        sim = BoardSim(SimConfig(scenario="flight", duration_s=70.0, seed=1, faults=faults))
        truth = sim.truth()
        events, _ = decode_all(b"".join(b for _, b in sim.wire()))
        est = load_config(None).estimator
        p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth), estimator_params=est.params,
                                    tau_acc_rise_per_s=rise))
        eps = [e for ev in events for e in p.step(ev) if e.t_us >= 40_000_000]
        if faults:
            assert [h.state for h in eps[0].virtual.health] == [Health.HEALTHY, Health.HEALTHY]
        return math.sqrt(np.mean(_attitude_errors_deg(eps, truth, settle_s=0.0, inclination=True) ** 2))

    clean = inclination_rms((), 0.005)
    fault = ("0:acc_bias_step:15:25:0.577",)
    assert inclination_rms(fault, 0.005) < 1.1 * clean
    assert inclination_rms(fault, 0.0) > 2.0 * clean



def _gap_run(faults: tuple[str, ...], duration: float = 30.0, seed: int = 10, inclination: bool = True, **kw):
    """(pipeline, epochs, their times s, inclination (or total) error deg) of a flight with ``faults``."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=duration, seed=seed, faults=faults))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim), **kw))
    eps = [e for ev in events for e in p.step(ev)]
    return p, eps, np.array([e.t_us for e in eps]) * 1e-6, _attitude_errors_deg(eps, sim.truth(), -1.0, inclination)


def test_after_a_link_outage_the_estimators_restart_instead_of_going_on_from_a_stale_attitude():
    """Every frame lost for 3 s in flight: the body turned and no sample saw it. The estimators restart at
    the first epoch after the outage (restart_gap_s), which says so in its events (a STATUSTEXT);
    ODOMETRY's reset_counter counts it (the estimator and the navigator); 1–5 s after the outage the
    inclination is back to a fraction of a degree (0.26° on this board), where going on from the stale
    attitude left it 20° off, falling over τ_acc. (In a manoeuvre the re-levelled inclination holds its
    linear acceleration as Δv / T: bench/link_gap.py.)"""
    p, eps, t, err = _gap_run(("link:drop:15:18:1",), seed=3)
    assert p.restarts == 1
    said = [(e.t_us, x) for e in eps for x in e.events if "restarted" in x]
    assert len(said) == 1 and 18.0 < said[0][0] * 1e-6 < 18.1 and "no IMU sample for 3.0" in said[0][1]
    rc = np.array([e.nav.reset_counter for e in eps])
    assert rc[t < 15.0].max() == rc[0] and rc[t > 18.0].min() == rc[0] + 2
    q, _, t_q, stale = _gap_run(("link:drop:15:18:1",), seed=3, restart_gap_s=1e9)
    assert q.restarts == 0
    win, win_q = (t >= 19.0) & (t < 23.0), (t_q >= 19.0) & (t_q < 23.0)
    assert err[win].mean() < 1.0 < 10.0 < stale[win_q].mean(), (err[win].mean(), stale[win_q].mean())
    assert err[(t > 5.0) & (t < 15.0)].mean() < 2.0                    # (the board before the outage: 1.4°)


def _turn_error_deg(eps, truth, t0: float, t1: float) -> float:
    """The angle between the estimate's and the truth's rotation of the body from the last epoch before
    ``t0`` to the first at or after ``t1`` (q(t0)* ⊗ q(t1): a constant heading error cancels), deg."""
    t = np.array([e.t_us for e in eps]) * 1e-6
    i, j = int(np.searchsorted(t, t0)) - 1, int(np.searchsorted(t, t1))
    k = np.searchsorted(truth["t_us"], np.array([t[i], t[j]]) * 1e6)
    q_est = [np.array(eps[n].nav.q_nb) for n in (i, j)]
    q_tru = [truth["q_nb"][n] for n in k]

    def rel(a, b):                       # a* ⊗ b
        aw, ax, ay, az = a[0], -a[1], -a[2], -a[3]
        bw, bx, by, bz = b
        return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])

    w = abs(float(np.dot(rel(*q_est), rel(*q_tru))))
    return math.degrees(2.0 * math.acos(min(1.0, w)))


@pytest.mark.parametrize("seed,t0,turn", [(0, 19.5, "yaw"), (2, 14.0, "tilt")])
def test_a_short_link_outage_is_bridged_by_the_rates_either_side(seed, t0, turn):
    """Every frame lost for 0.2 s in flight, below restart_gap_s: the body turned by 8° meanwhile (a yaw
    turn; a tilt). The attitude turns through the silence by the trapezoid of the virtual IMU's rates
    either side (pairs of epochs): the estimate's rotation over the outage and the 0.3 s after it is
    within 1° of the truth's (0.31°, 0.55°), where without the bridge it misses the turn (8.7°, 8.0°);
    the variance the estimator reports shows the bridge's error (the change of rate across it: 0.46° →
    1.79° in the tilt), the dead reckoning goes on at the velocity before it (3.6 m/s in the turn: 0.75 m
    that the navigator without the bridge misses), and no IMU is excluded."""
    faults = (f"link:drop:{t0:g}:{t0 + 0.2:g}:1",)
    truth = BoardSim(SimConfig(scenario="flight", duration_s=30.0, seed=seed, faults=faults)).truth()
    (p, eps, t, inc), (_, eps_q, t_q, inc_q) = (_gap_run(faults, seed=seed, bridge_max_s=b) for b in (0.5, 0.0))
    bridged, missed = (_turn_error_deg(e, truth, t0, t0 + 0.5) for e in (eps, eps_q))
    assert bridged < 1.0 and missed > 7.0, (bridged, missed)
    assert p.restarts == 0 and not [x for e in eps for x in e.events if "EXCLUDED" in x]
    i, j = int(np.searchsorted(t, t0)), int(np.searchsorted(t_q, t0))   # (the first epoch after it, each)
    v = np.array(eps[i - 1].nav.vel_ned_mps)      # dead reckoning: the position goes on at the velocity
    silence = t[i] - t[i - 1] - 0.01             # (the first epoch after it only sets the clock)
    moved = np.array(eps[i].nav.pos_ned_m) - np.array(eps_q[j].nav.pos_ned_m)
    assert np.linalg.norm(v) > 1.0 and np.allclose(moved, v * silence, atol=0.01), (moved, v, silence)
    if turn == "tilt":               # 2 s after it: inclination 0.95° against 6.1°; its variance shows the bridge
        win, win_q = (t > t0 + 0.2) & (t < t0 + 2.2), (t_q > t0 + 0.2) & (t_q < t0 + 2.2)
        assert inc[win].mean() < 1.5 < 5.0 < inc_q[win_q].mean(), (inc[win].mean(), inc_q[win_q].mean())
        sd = np.degrees(np.sqrt(np.array([e.nav.att_var[0] + e.nav.att_var[1] for e in eps])))
        before, after = sd[(t > t0 - 1.0) & (t < t0)].max(), sd[(t > t0 + 0.25) & (t < t0 + 0.5)].min()
        assert after > 2.0 * before, (before, after)


def test_the_bridge_pairs_the_epochs_either_side_and_stops_at_bridge_max_s():
    """GapBridge: the mean rate over a silence is the trapezoid of the pair of epochs before it and the
    pair after it, the spread their difference, and the pair after becomes the side before the next one.
    In the pipeline a silence longer than ``bridge_max_s`` is not bridged (the epochs are those of no
    bridge to the bit); a shorter one that also restarts is (they differ)."""
    br = GapBridge()
    for g in ((0.0, 0.0, 0.1), (0.2, 0.0, 0.3), (0.4, 0.0, 0.5)):
        br.before.append(g)                         # (the last two count)
    br.begin((1.0, 0.0, 0.0), 0.3)
    br.after.append((3.0, 0.0, 0.0))
    rate, spread, gap = br.take()
    assert np.allclose(rate, (1.15, 0.0, 0.2)) and np.allclose(spread, (1.7, 0.0, -0.4)) and gap == 0.3
    assert list(br.before) == [(1.0, 0.0, 0.0), (3.0, 0.0, 0.0)] and not br.gap_s
    for silence, same in ((0.7, True), (0.4, False)):
        faults = (f"link:drop:14:{14 + silence:g}:1",)
        runs = [_gap_run(faults, duration=20.0, seed=2, bridge_max_s=b) for b in (0.5, 0.0)]
        assert runs[0][0].restarts == runs[1][0].restarts == 1
        q = [np.array([e.nav.q_nb for e in r[1]]) for r in runs]
        assert np.array_equal(q[0], q[1]) == same, silence


def test_a_board_reset_restarts_the_estimators():
    """A board reset: board time and sequence numbers restart and the decoder continues its time 1 µs
    after the last, so no silence shows in board time; the new boot_id restarts the estimators."""
    p, eps, t, _ = _gap_run(("board:reset:10:12",), duration=20.0)
    assert p.restarts == 1
    rc = np.array([e.nav.reset_counter for e in eps])
    assert rc[-1] == rc[0] + 2


def _reset_inclination_deg(host_time: bool) -> tuple[str, np.ndarray]:
    """A 0.3 s board reset in a flight manoeuvre (seed 339, 14.3–14.6 s): the restart's event and the
    inclination error (deg) of the epochs from the restart on. Each frame is decoded with the time it was
    sent as host time, as the live service stamps its reads, or without one, as a raw capture replays. The
    truth of the new boot is looked up at its own board time: the decoder carries board time on across the
    reset, 1 µs after the last, and the new boot's first sample is its first round (no frame is lost)."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=30.0, seed=339, faults=("board:reset:14.3:14.6",)))
    dec = StreamDecoder()
    events = [e for t, w in sim.wire() for e in dec.feed(w, t if host_time else None)]
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim)))
    eps = [e for ev in events for e in p.step(ev)]
    tr = sim.truth()
    b1 = tr["boot"] == 1
    s1 = next(e for e in events if isinstance(e, ImuSample) and e.boot_id == int(tr["boot_id"][b1][0]))
    off = s1.t_us - int(tr["imu_t_us"][b1][0][s1.imu])
    k = next(i for i, e in enumerate(eps) if any("restarted" in x for x in e.events))
    rows = np.searchsorted(tr["t_us"][b1], np.array([e.t_us - off for e in eps[k:]]), "right") - 1
    said = next(x for x in eps[k].events if "restarted" in x)
    return said, angles_deg(np.array([e.nav.q_nb for e in eps[k:]]), tr["q_nb"][b1][rows.clip(0)], True)


def test_a_board_reset_counts_the_stale_attitude_by_the_host_clock_s_silence():
    """Board time says nothing of how long a reset lasted; the host clock does, where the samples carry it.
    The restart then weighs the stale attitude as after an outage of that length ((restart_gap_s / 0.3 s)²
    = 0.7 s of samples) instead of not at all: in this manoeuvre the first second after the reset is 1.8°
    off in inclination, against 13.9° when the first samples re-levelled it alone."""
    said, inc = _reset_inclination_deg(True)
    assert "board reset" in said and "s by the host clock" in said
    said_raw, inc_raw = _reset_inclination_deg(False)
    assert "host clock" not in said_raw
    assert inc[:100].mean() < 3.0 < 10.0 < inc_raw[:100].mean(), (inc[:100].mean(), inc_raw[:100].mean())


@pytest.mark.parametrize("method,level", [("quaternion", "output"), ("paper", "sensor"), ("chip", "sensor")])
def test_every_method_and_level_restarts_after_an_outage_and_a_board_reset(method, level):
    """The paper's filter and the chip method have no restart(): they reset; at output level every IMU's
    own estimator and navigator restart too. A 3 s outage and a board reset: two restarts, each said in the
    epoch's events, a finite attitude throughout."""
    sim = BoardSim(SimConfig(scenario="flight", duration_s=25.0, seed=3, full=method == "chip",
                             faults=("link:drop:15:18:1", "board:reset:20:21")))
    events, _ = decode_all(b"".join(b for _, b in sim.wire()))
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim), estimator=method,
                                fusion=dataclasses.replace(PipelineConfig().fusion, level=level)))
    eps = [e for ev in events for e in p.step(ev)]
    assert p.restarts == 2
    said = [x for e in eps for x in e.events if "restarted" in x]
    assert len(said) == 2 and "no IMU sample for 3.0" in said[0] and "board reset" in said[1]
    assert np.isfinite(np.array([e.nav.q_nb for e in eps])).all()
