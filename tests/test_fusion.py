"""The virtual IMU on synthetic boards with known truth: weighting (eqs. 9–10), floor and cap, noise
gain, 2- and 3-IMU configurations, epochs, faults with latency, re-admission hysteresis, output level."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from vimu_mav.align import MountConfig
from vimu_mav.attribution import _along
from vimu_mav.fusion import FusionParams, VirtualImu
from vimu_mav.slowerror import SlowError
from vimu_mav.weighting import fuse_attitudes, fuse_vectors
from vimu_mav.rotations import quat_from_rotvec, quat_mul, quat_rotate, rotation_matrix
from vimu_mav.samples import FaultReason, Health, ImuSample, RawCounts, SampleFlags

G = 9.80665
DEG = math.pi / 180.0
MAG_NED_UT = np.array([22.0, 1.0, 42.0])


@dataclass
class Fault:
    """A fault on one IMU in [t0, t1) s: kind in stuck, dropout, noise, gyr_bias, acc_bias, gyr_ramp,
    i2c, saturate, chip, mag (value: bias in rad/s or m/s², ramp rate rad/s², noise factor, µT)."""

    imu: int
    kind: str
    t0: float
    t1: float
    value: float = 0.0
    axis: int = 0


@dataclass
class Board:
    """A synthetic rigid board: truth motion, per-IMU mounting, lever arm, noise, turn-on bias."""

    n_imu: int = 2
    rate_hz: float = 100.0
    duration_s: float = 10.0
    seed: int = 0
    motion: str = "wobble"      # "rest", "wobble", "spin", "yaw_swing"
    mounts: tuple = ()
    gyr_noise_rads: float = 0.0025
    acc_noise_mps2: float = 0.012
    mag_noise_ut: float = 0.4
    gyr_bias_rads: float = 0.3 * DEG
    acc_bias_mps2: float = 0.05
    noise_scale: tuple = ()
    faults: list = field(default_factory=list)
    skew_us: int = 500
    spin_rads: float = 3.0

    def mount(self, k: int) -> MountConfig:
        return self.mounts[k] if self.mounts else MountConfig()


def truth(b: Board):
    """(t_s, omega_b, alpha_b, f_ref_b, q_nb, m_b) at the sample times of IMU 0 (N×...)."""
    n = int(b.duration_s * b.rate_hz)
    t = np.arange(n) / b.rate_hz
    if b.motion == "rest":
        w = np.zeros((n, 3))
    elif b.motion == "spin":
        w = np.zeros((n, 3))
        w[:, 2] = b.spin_rads * np.minimum(1.0, t / 1.0)
    elif b.motion == "yaw_swing":
        w = np.zeros((n, 3))
        w[:, 2] = 1.5 * np.sin(2 * np.pi * 0.3 * t)     # ±86 °/s, |ω̇| up to 2.8 rad/s², about yaw only
    else:
        w = np.stack((0.6 * np.sin(2 * np.pi * 0.5 * t), 0.5 * np.sin(2 * np.pi * 0.31 * t + 1.0),
                      0.8 * np.sin(2 * np.pi * 0.23 * t + 2.0)), axis=1)
    alpha = np.gradient(w, 1.0 / b.rate_hz, axis=0)
    q = np.empty((n, 4))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    for i in range(1, n):
        q[i] = quat_mul(q[i - 1], quat_from_rotvec(0.5 * (w[i - 1] + w[i]) / b.rate_hz))
    qc = q * np.array([1, -1, -1, -1])
    f = quat_rotate(qc, np.array([0.0, 0.0, -G]))
    m = quat_rotate(qc, MAG_NED_UT)
    return t, w, alpha, f, q, m


def samples(b: Board):
    """ImuSamples of all IMUs interleaved in arrival order (IMU k read k·skew after IMU 0)."""
    rng = np.random.default_rng(b.seed)
    t, w, alpha, f, q, m = truth(b)
    n = len(t)
    per_imu = []
    for k in range(b.n_imu):
        mt = b.mount(k)
        R = rotation_matrix(mt.rotation)
        r = np.array(mt.lever_arm_m)
        f_k = f + np.cross(alpha, r) + np.cross(w, np.cross(w, r))
        sc = b.noise_scale[k] if b.noise_scale else 1.0
        gb = rng.normal(0, b.gyr_bias_rads, 3)
        ab = rng.normal(0, b.acc_bias_mps2, 3)
        gyr = w + gb + rng.normal(0, b.gyr_noise_rads * sc, (n, 3))
        acc = f_k + ab + rng.normal(0, b.acc_noise_mps2 * sc, (n, 3))
        mag = m + rng.normal(0, b.mag_noise_ut, (n, 3))
        flags = np.zeros(n, dtype=int)
        keep = np.ones(n, dtype=bool)
        sysst = np.zeros(n, dtype=int)
        for fl in b.faults:
            if fl.imu != k:
                continue
            sel = (t >= fl.t0) & (t < fl.t1)
            if fl.kind == "gyr_bias":
                gyr[sel, fl.axis] += fl.value
            elif fl.kind == "acc_bias":
                acc[sel, fl.axis] += fl.value
            elif fl.kind == "gyr_ramp":
                gyr[sel, fl.axis] += fl.value * (t[sel] - fl.t0)
            elif fl.kind == "noise":
                gyr[sel] += rng.normal(0, b.gyr_noise_rads * fl.value, (sel.sum(), 3))
                acc[sel] += rng.normal(0, b.acc_noise_mps2 * fl.value, (sel.sum(), 3))
            elif fl.kind == "stuck":
                i0 = int(np.argmax(sel))
                gyr[sel] = gyr[i0]
                acc[sel] = acc[i0]
            elif fl.kind == "frozen_dither":
                # frozen output that still toggles one LSB: not bit-identical, yet (almost) no noise
                i0 = int(np.argmax(sel))
                gyr[sel] = gyr[i0]
                acc[sel] = acc[i0]
                gyr[sel, 0] += (np.arange(sel.sum()) % 2) * DEG / 16.0
                acc[sel, 0] += (np.arange(sel.sum()) % 2) * 0.01
            elif fl.kind == "dropout":
                keep &= ~sel
            elif fl.kind == "i2c":
                flags[sel & (np.arange(n) % 3 == 0)] |= SampleFlags.I2C_ERROR
            elif fl.kind == "saturate":
                acc[sel] = np.clip(acc[sel] * 5.0, -39.2, 39.2)
                flags[sel] |= SampleFlags.SATURATED
            elif fl.kind == "chip":
                sysst[sel] = 1
            elif fl.kind == "mag":
                mag[sel, fl.axis] += fl.value
        # into sensor axes and BNO055 LSBs
        gyr_s = gyr @ R        # R^T applied to rows: v_s = R^T v_b
        acc_s = acc @ R
        mag_s = mag @ R
        gq = np.round(gyr_s / DEG * 16.0).astype(int)
        aq = np.round(acc_s * 100.0).astype(int)
        mq = np.round(mag_s * 16.0).astype(int)
        out = []
        for i in range(n):
            if not keep[i]:
                continue
            fl_i = int(flags[i]) | (SampleFlags.MAG_NEW if i % 5 == 0 else 0)
            if i > 0 and (gq[i] == gq[i - 1]).all() and (aq[i] == aq[i - 1]).all():
                fl_i |= SampleFlags.STALE
            raw = RawCounts(tuple(aq[i].tolist()), tuple(mq[i].tolist()), tuple(gq[i].tolist()), 25, 0xFF, 0, fl_i)
            out.append(ImuSample(
                imu=k, seq=i & 0xFFFF, t_us=int(round(t[i] * 1e6)) + k * b.skew_us,
                acc_mps2=tuple((aq[i] / 100.0).tolist()), gyr_rads=tuple((gq[i] / 16.0 * DEG).tolist()),
                mag_ut=tuple((mq[i] / 16.0).tolist()), temp_c=25.0, calib_stat=0xFF, sys_status=int(sysst[i]) or 5,
                sys_err=0, flags=fl_i, raw=raw))
        per_imu.append(out)
    return sorted((s for lst in per_imu for s in lst), key=lambda s: (s.t_us, s.imu))


def run(b: Board, params: FusionParams | None = None, reference: bool = True):
    """Push every sample; returns (virtual samples, events, the VirtualImu). With ``reference`` the
    truth attitude is given as the attitude reference (as the pipeline's estimator would)."""
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], params or FusionParams())
    _, _, _, _, q, _ = truth(b)
    out = []
    for s in samples(b):
        for v in vi.push(s):
            out.append(v)
            if reference:
                i = min(len(q) - 1, int(round(v.t_us * 1e-6 * b.rate_hz)))
                vi.set_attitude_reference(q[i], b.motion == "rest")
    out += vi.flush()
    return out, list(vi.events), vi


def exclusion_time(events, imu: int, after_s: float = 0.0) -> float | None:
    """First attributed exclusion of ``imu`` (a transient UNRESOLVED hold-out does not count)."""
    for e in events:
        if e.imu == imu and e.new == Health.EXCLUDED and e.t_us * 1e-6 >= after_s \
                and not e.reasons & FaultReason.UNRESOLVED:
            return e.t_us * 1e-6
    return None


def fused_errors(b: Board, out):
    """Fused gyro/accel minus truth at each epoch (truth at the epoch's round)."""
    t, w, alpha, f, q, m = truth(b)
    idx = np.clip(np.round(np.array([v.t_us for v in out]) * 1e-6 * b.rate_hz).astype(int), 0, len(t) - 1)
    g = np.array([v.gyr_rads for v in out]) - w[idx]
    a = np.array([v.acc_mps2 for v in out]) - f[idx]
    return g, a


# ---------------------------------------------------------------------------------------- weighting

def test_equal_imus_fuse_to_one_over_sqrt2_noise():
    b = Board(motion="rest", duration_s=12, seed=1)
    out, ev, vi = run(b)
    g, a = fused_errors(b, out[300:])
    single = math.hypot(b.gyr_noise_rads, DEG / 16 / math.sqrt(12))   # white + LSB quantisation
    ratio = (g - g.mean(0)).std(0).mean() / single
    assert 0.6 < ratio < 0.75, ratio
    assert not [e for e in ev if e.new == Health.EXCLUDED]
    assert all(v.n_used == 2 for v in out[10:])
    h = out[-1].health
    assert abs(h[0].weight - 0.5) < 0.1 and abs(h[0].weight + h[1].weight - 1.0) < 1e-3


def test_inverse_variance_weights_eq_9_10():
    """σ and 2σ: weights 1/u² → 0.8 / 0.2, fused variance 1/Γ = 0.8 σ², below the better IMU."""
    b = Board(motion="rest", duration_s=12, seed=2, noise_scale=(1.0, 2.0), gyr_noise_rads=0.006,
              acc_noise_mps2=0.03)
    out, ev, vi = run(b)
    w0 = np.mean([v.health[0].weight for v in out[500:]])
    assert 0.72 < w0 < 0.8, w0          # the cap (0.75 for two) bounds it at 0.75
    v = out[-1]
    s2 = b.gyr_noise_rads ** 2
    assert 0.6 * s2 < v.gyr_var[0] < 1.1 * s2       # reported variance Σw²u² ≈ 1/Γ
    g, _ = fused_errors(b, out[300:])
    assert (g - g.mean(0)).std(0).mean() < 0.95 * b.gyr_noise_rads


def test_stuck_sensor_never_takes_over():
    """A frozen output has (almost) zero white noise: the floor and the cap keep its weight ≤ 0.75 even
    with every detector disabled and the weighting variance its white part alone; with its share of the
    slow residual error (the frozen one no longer follows the motion), the weight stays at ≤ 1/2; with
    the detectors it is excluded (bit-identical: STUCK within stuck_s; frozen with a toggling LSB: it
    stops following the motion, DISAGREE)."""
    off = dict(stuck_s=1e9, stuck_min_samples=10 ** 9, persist_s=1e9, noise_ratio=1e9, attr_slow_start=0.0)
    b = Board(motion="wobble", duration_s=15, seed=3, faults=[Fault(0, "frozen_dither", 5.0, 15.0)])
    out, ev, vi = run(b, FusionParams(slow_var_tau_s=0.0, **off))
    w = np.array([v.health[0].weight for v in out])
    t = np.array([v.t_us for v in out]) * 1e-6
    assert w[t < 5].max() < 0.65
    assert w[t > 5].max() <= 0.75 + 1e-3
    assert w[t > 9].min() > 0.7          # its variance hit the floor: the cap is what holds it
    out, ev, vi = run(b, FusionParams(**off))
    w = np.array([v.health[0].weight for v in out])
    t = np.array([v.t_us for v in out]) * 1e-6
    assert w[t > 6].max() <= 0.5 + 1e-3   # the slow share (equal for two) outweighs the white part
    out, ev, vi = run(b)
    te = exclusion_time(ev, 0, 5.0)
    assert te is not None and te - 5.0 <= 1.0 and exclusion_time(ev, 1) is None
    b = Board(motion="wobble", duration_s=15, seed=3, faults=[Fault(0, "stuck", 5.0, 15.0)])
    out, ev, vi = run(b)
    te = exclusion_time(ev, 0, 5.0)
    assert te is not None and te - 5.0 <= 0.2
    assert [e.reasons for e in ev if e.new == Health.EXCLUDED][0] & FaultReason.STUCK


def test_slow_error_shares_split_the_pairs_by_three_cornered_hat():
    """Independent slow errors of three sensors (0.1, 0.2, 0.4 rms) with white noise on top: each one's
    share of the pairwise mean squares (a running mean over 600 s here) comes back within 15 % and
    0.004 (a difference of mean squares: the small one carries the others' estimation error); two
    sensors share their sum equally."""
    rng = np.random.default_rng(1)
    dt = 0.04
    t = np.arange(0.0, 600.0, dt)
    amps = (0.1, 0.2, 0.4)
    ys = []
    for k, a in enumerate(amps):
        ph = rng.uniform(0, 2 * np.pi, 2)
        f1, f2 = (0.011, 0.017, 0.023)[k], (0.031, 0.037, 0.043)[k]     # apart: uncorrelated over 600 s
        slow = a * (np.sin(2 * np.pi * f1 * t + ph[0]) + np.sin(2 * np.pi * f2 * t + ph[1]))
        ys.append(slow[:, None] + rng.normal(0.0, 0.1, (len(t), 2)))     # leaves 2e-4 through the low-pass
    se = SlowError(2, 1.0, 1e6)
    for i in range(len(t)):
        shares = se.update([0, 1, 2], [y[i] for y in ys], dt)
    for a, sh in zip(amps, shares):
        assert sh is not None
        assert np.allclose(sh, a * a, rtol=0.15, atol=0.004), (a * a, sh)   # two unit sines: a²
    se2 = SlowError(2, 1.0, 1e6)
    for i in range(len(t)):
        s2 = se2.update([0, 2], [ys[0][i], ys[2][i]], dt)
    assert s2[0] == s2[1]
    assert np.allclose(s2[0], 0.5 * (amps[0] ** 2 + amps[2] ** 2), rtol=0.15)
    sp = SlowError(2, 1.0, 1e6, pooled=(1,))     # channel 1 pooled: the mean share for every sensor
    for i in range(len(t)):
        s3 = sp.update([0, 1, 2], [y[i] for y in ys], dt)
    assert np.allclose([x[0] for x in s3], [x[0] for x in shares])
    assert np.allclose([x[1] for x in s3], np.mean([a * a for a in amps]), rtol=0.15)


def test_an_imu_with_an_accel_bias_below_the_gates_is_weighted_down_with_three():
    """A 0.2 m/s² accelerometer bias on every axis of IMU 2 from 8 s, below the gate (no exclusion): its
    share of the slow residual error takes its weight from 1/3 to under 0.25 while the others rise; with
    the white part alone as the weighting variance (``slow_var_tau_s = 0``) it stays near 1/3. With two
    IMUs the error cannot be attributed and the weights stay near 1/2."""
    faults = [Fault(2, "acc_bias", 8.0, 20.0, 0.2, axis=a) for a in range(3)]
    b = Board(n_imu=3, motion="wobble", duration_s=20, seed=5, faults=faults)
    for params, lo, hi in ((FusionParams(), 0.0, 0.25), (FusionParams(slow_var_tau_s=0.0), 0.28, 0.4)):
        out, ev, vi = run(b, params)
        assert not [e for e in ev if e.new == Health.EXCLUDED]
        t = np.array([v.t_us for v in out]) * 1e-6
        w = np.array([[h.weight for h in v.health] for v in out])[t > 14]
        assert lo < w[:, 2].mean() and w[:, 2].max() < hi, (w[:, 2].mean(), w[:, 2].max())
        if hi < 0.3:
            assert w[:, 0].mean() > 0.36 and w[:, 1].mean() > 0.36
    faults = [Fault(1, "acc_bias", 8.0, 20.0, 0.2, axis=a) for a in range(3)]
    out, ev, vi = run(Board(n_imu=2, motion="wobble", duration_s=20, seed=5, faults=faults))
    t = np.array([v.t_us for v in out]) * 1e-6
    w = np.array([v.health[1].weight for v in out])[t > 14]
    assert abs(w.mean() - 0.5) < 0.05


# ---------------------------------------------------------------------------------------- faults

@pytest.mark.parametrize("kind,value,max_s,motion", [
    ("dropout", 0.0, 0.05, "wobble"),
    ("stuck", 0.0, 0.2, "wobble"),
    ("noise", 10.0, 1.0, "rest"),
    ("gyr_bias", 5 * DEG, 1.0, "wobble"),
    ("gyr_bias", 5 * DEG, 1.0, "rest"),
    ("acc_bias", 1.0, 1.0, "rest"),
    ("i2c", 0.0, 0.5, "wobble"),
    ("saturate", 0.0, 0.2, "wobble"),
    ("chip", 0.0, 0.1, "wobble"),
])
@pytest.mark.parametrize("imu", [0, 1])
def test_fault_detected_and_attributed(kind, value, max_s, motion, imu):
    b = Board(motion=motion, duration_s=14, seed=4, faults=[Fault(imu, kind, 8.0, 14.0, value, axis=2)])
    out, ev, vi = run(b)
    te = exclusion_time(ev, imu, 8.0)
    assert te is not None, [e.text for e in ev]
    assert te - 8.0 <= max_s
    assert exclusion_time(ev, 1 - imu) is None, [e.text for e in ev]   # never the healthy one
    assert vi.health[1 - imu].state == Health.HEALTHY
    # the fused output follows the healthy IMU after the exclusion
    late = [v for v in out if v.t_us * 1e-6 > te + 0.05]
    assert all(v.health[imu].weight == 0.0 and v.n_used == 1 for v in late)
    g, a = fused_errors(b, late)
    assert np.abs(g.mean(0)).max() < 0.03 and np.abs(a.mean(0)).max() < 0.3


def test_dropout_timeout_within_five_periods():
    b = Board(motion="wobble", duration_s=10, seed=5, faults=[Fault(1, "dropout", 6.0, 10.0)])
    out, ev, vi = run(b)
    last = 6.0 - 1.0 / b.rate_hz + 500e-6
    te = exclusion_time(ev, 1, 5.0)
    assert te is not None and (te - last) * b.rate_hz <= 5.0
    assert [e for e in ev if e.imu == 1 and e.new == Health.EXCLUDED][0].reasons & FaultReason.TIMEOUT


def test_the_gravity_reference_tells_two_gyros_apart_only_along_their_disagreement():
    """_along: a linear acceleration tilts both accelerometers' directions alike (the common error, here
    mostly across the disagreement): the distances along it are the healthy IMU's share of that error
    and the faulty one's drift minus it; the full distances would be nearly equal."""
    def unit(v):
        v = np.asarray(v, float)
        return (v / np.linalg.norm(v)).tolist()
    r = unit([0.0, 0.0, 1.0])
    healthy = unit([0.002, 0.03, 1.0])          # the accelerometer's common error: 0.03 rad across, 0.002 along
    faulty = unit([0.002 + 0.02, 0.03, 1.0])    # the faulty gyro's drift of 0.02 rad, along x
    (a_h, a_f), across = _along([healthy, faulty], [r, r])
    assert a_h == pytest.approx(0.002, abs=2e-4) and a_f == pytest.approx(0.022, abs=5e-4)
    assert across == pytest.approx(0.03, abs=1e-3)
    full = [float(np.linalg.norm(np.subtract(g, r))) for g in (healthy, faulty)]
    assert full[1] / full[0] < 1.3 < a_f / a_h
    # the order does not matter; a pair without a reference gives no distance
    assert _along([faulty, healthy], [r, r])[0] == pytest.approx([a_f, a_h])
    assert _along([healthy, None], [r, r])[0] == [math.inf, math.inf]


def test_gyro_bias_ramp_detected_after_gate():
    """1 °/s² on z: the 2 °/s gate (+ |ω|-relative part) is reached after 2-3 s; exclusion follows."""
    b = Board(motion="rest", duration_s=20, seed=6, faults=[Fault(0, "gyr_ramp", 6.0, 20.0, 1 * DEG, axis=2)])
    out, ev, vi = run(b)
    te = exclusion_time(ev, 0, 6.0)
    assert te is not None and 6.0 + 1.5 < te < 6.0 + 4.0
    assert exclusion_time(ev, 1) is None


def test_slow_gate_at_telemetry_rates():
    """At 6 Hz (replayed autopilot telemetry) the 5 Hz low-pass of the slow gate's ω̇ would be above
    Nyquist, where its second-order recursion diverges (pole 2.0) and the gate's skew allowance with it:
    the gyro is taken as it is there, so the slow gate still sees a 1.2 °/s bias step (below the fast
    gate's 2 °/s) and excludes the IMU, and the statistics stay finite (slow statistic 1.51 within 4 s
    of the onset; through the diverging filter 1.09)."""
    b = Board(rate_hz=6.0, motion="rest", duration_s=60, seed=2,
              faults=[Fault(1, "gyr_bias", 30.0, 60.0, 1.2 * DEG, axis=0)])
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], FusionParams())
    slow = []
    for s in samples(b):
        for v in vi.push(s):
            stats = [vi.gate_statistics(k) for k in range(2)]
            assert all(math.isfinite(x) for st in stats for x in st), (v.t_us, stats)
            if 30.0 <= v.t_us * 1e-6 < 34.0:
                slow.append(stats[1][1])
    assert max(slow) > 1.2, max(slow)
    te = exclusion_time(vi.events, 1, 30.0)
    assert te is not None and te < 30.0 + 5.0, [e.text for e in vi.events]
    assert exclusion_time(vi.events, 0) is None


def test_slow_gate_skew_allowance_is_per_axis():
    """The slow gate allows for the chips' sampling skew only on the axes with angular acceleration:
    swinging in yaw (|ω̇| up to 2.8 rad/s²), a 1.5 °/s roll-gyro bias step (below the fast gate) is
    excluded. An isotropic allowance T·LP(|ω̇|) on every axis kept that statistic near 0.7."""
    b = Board(motion="yaw_swing", duration_s=40, seed=3, faults=[Fault(1, "gyr_bias", 20.0, 40.0, 1.5 * DEG)])
    out, ev, vi = run(b)
    dz = vi.slow_skew_allowance()
    assert dz[2] > 10.0 * max(dz[0], dz[1]), dz
    te = exclusion_time(ev, 1, 20.0)
    assert te is not None and te < 20.0 + 5.0, [e.text for e in ev]
    assert exclusion_time(ev, 0) is None


def test_unresolved_two_imu_disagreement_holds_one_and_flags_degraded():
    """Attribution disabled (no evidence, no reference): the two are never averaged."""
    b = Board(motion="wobble", duration_s=12, seed=7, faults=[Fault(1, "acc_bias", 6.0, 12.0, 1.0)])
    p = FusionParams(attr_ratio=1e9)
    out, ev, vi = run(b, p, reference=False)
    split = [v for v in out if v.degraded]
    assert split, [e.text for e in ev]
    assert all(v.n_used == 1 for v in split)
    assert all(sorted(h.weight for h in v.health) == [0.0, 1.0] for v in split)
    assert any(e.reasons & FaultReason.UNRESOLVED for e in ev)
    assert not any(v.degraded for v in out if v.t_us * 1e-6 < 6.0)


def test_the_fused_field_is_carried_to_the_epoch_of_its_last_reading():
    """The magnetometers run unsynchronised: in a round of readings IMU 2's comes 20 ms after IMU 1's, and
    the fused field is emitted with the later one. Each reading is carried forward by the fused gyro over
    its age, so in a 3 rad/s spin the fused field's heading is the true one at the epoch: mean error
    −0.04°, at most 0.42° (without the carry 2.5° behind on average: the older reading stands 3.4° back)."""
    b = Board(motion="spin", duration_s=6, seed=21, mag_noise_ut=0.1)
    new = int(SampleFlags.MAG_NEW)
    ss = [dataclasses.replace(s, flags=(s.flags & ~new) | (new if s.seq % 5 == 2 else 0)) if s.imu == 1 else s
          for s in samples(b)]
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], FusionParams())
    *_, m = truth(b)
    err = []
    for s in ss:
        for v in vi.push(s):
            i = int(round(v.t_us * 1e-6 * b.rate_hz))
            if v.mag_ut is not None and v.t_us * 1e-6 > 2.0 and i < len(m):
                err.append(math.atan2(v.mag_ut[1], v.mag_ut[0]) - math.atan2(m[i][1], m[i][0]))
    assert len(err) > 60 and all(e == e for e in err)
    err = np.degrees(np.angle(np.exp(1j * np.array(err))))
    assert abs(err.mean()) < 0.3 and np.abs(err).max() < 1.0, (err.mean(), np.abs(err).max())


def test_mag_excluded_alone():
    """A disturbance that changes |B| near IMU 2: its magnetometer alone is excluded (attribution by
    |B| against the calibrated field; one that keeps |B| leaves both out, never the wrong one)."""
    b = Board(motion="wobble", duration_s=14, seed=8, faults=[Fault(1, "mag", 7.0, 14.0, 30.0, axis=2)])
    out, ev, vi = run(b, FusionParams(mag_field_ut=float(np.linalg.norm(MAG_NED_UT))))
    h = vi.health[1]
    assert h.mag_excluded and h.reasons & FaultReason.MAG_DISTURBED
    assert h.state != Health.EXCLUDED and vi.health[0].state == Health.HEALTHY
    assert not vi.health[0].mag_excluded
    late = [v for v in out if v.t_us * 1e-6 > 8.0 and v.mag_ut is not None]
    t, w, alpha, f, q, m = truth(b)
    i = int(round(late[-1].t_us * 1e-6 * b.rate_hz))
    assert np.linalg.norm(np.subtract(late[-1].mag_ut, m[min(i, len(m) - 1)])) < 3.0


# ---------------------------------------------------------------------------------------- re-admission

def test_readmission_after_clean_period_with_ramp():
    b = Board(motion="wobble", duration_s=30, seed=9, faults=[Fault(0, "gyr_bias", 5.0, 7.0, 5 * DEG, axis=2)])
    out, ev, vi = run(b)
    ex = [e for e in ev if e.imu == 0 and e.new == Health.EXCLUDED and e.old != Health.EXCLUDED]
    re = [e for e in ev if e.imu == 0 and e.new == Health.READMITTING]
    ok = [e for e in ev if e.imu == 0 and e.new == Health.HEALTHY and e.old == Health.READMITTING]
    assert len(ex) == 1 and len(re) == 1 and len(ok) == 1
    assert re[0].t_us * 1e-6 - 7.0 >= 10.0 - 0.2          # clean for readmit_s after the fault ended
    ramp = [v.health[0].weight for v in out if re[0].t_us <= v.t_us < ok[0].t_us]
    assert ramp[0] < 0.1 and ramp[-1] > 0.35 and all(x2 >= x1 - 0.02 for x1, x2 in zip(ramp, ramp[1:]))
    assert vi.health[0].state == Health.HEALTHY


def test_three_imus_readmission_after_clean_period():
    """Three IMUs; IMU 1's gyro 40 °/s off for 2 s: excluded with its residuals charged (e ≈ 6 × the
    gate). They keep running while it is out, so once re-admitted it is not excluded again on what the
    fault left in them (frozen at the exclusion, they did so within 0.1 s of the re-admission)."""
    b = Board(n_imu=3, motion="wobble", duration_s=30, seed=9,
              faults=[Fault(0, "gyr_bias", 5.0, 7.0, 40 * DEG, axis=0)])
    out, ev, vi = run(b)
    ex = [e for e in ev if e.imu == 0 and e.new == Health.EXCLUDED and e.old != Health.EXCLUDED]
    ok = [e for e in ev if e.imu == 0 and e.new == Health.HEALTHY and e.old == Health.READMITTING]
    assert len(ex) == 1 and len(ok) == 1, [e.text for e in ev]
    assert ex[0].t_us * 1e-6 < 5.5 and ok[0].t_us * 1e-6 >= 7.0 + 10.0
    assert not [e for e in ev if e.imu != 0 and e.new == Health.EXCLUDED], [e.text for e in ev]
    assert vi.health[0].state == Health.HEALTHY


def test_intermittent_fault_does_not_flap():
    """A bias that comes and goes every 2-3 s: excluded once, never re-admitted while it recurs."""
    faults = [Fault(0, "gyr_bias", t0, t0 + 1.0, 6 * DEG, axis=2) for t0 in np.arange(5.0, 35.0, 2.5)]
    b = Board(motion="wobble", duration_s=40, seed=10, faults=faults)
    out, ev, vi = run(b)
    trans = [e for e in ev if e.imu == 0 and e.new != e.old]
    excl = [e for e in trans if e.new == Health.EXCLUDED]
    assert len(excl) == 1, [e.text for e in trans]
    assert not [e for e in trans if e.new in (Health.READMITTING, Health.HEALTHY) and e.t_us * 1e-6 < 36.0]
    assert exclusion_time(ev, 1) is None


def test_events_are_logged_and_drained(caplog):
    b = Board(motion="wobble", duration_s=8, seed=11, faults=[Fault(1, "stuck", 4.0, 8.0)])
    with caplog.at_level("INFO", logger="vimu_mav.fusion"):
        out, ev, vi = run(b)
    assert any(r.levelname == "WARNING" and "IMU2 EXCLUDED" in r.getMessage() and "STUCK" in r.getMessage()
               for r in caplog.records)
    e = vi.drain_events()
    assert e and e[0].imu == 1 and e[0].new == Health.EXCLUDED and "STUCK" in e[0].text
    assert vi.drain_events() == []
    assert isinstance(e[0].reasons, FaultReason)


# ---------------------------------------------------------------------------------------- 3 IMUs

def test_three_imus_median_isolates_the_faulty_one():
    mounts = (MountConfig(), MountConfig("ROLL_180_YAW_90"), MountConfig("YAW_90"))
    b = Board(n_imu=3, motion="wobble", duration_s=14, seed=12, mounts=mounts,
              faults=[Fault(2, "acc_bias", 7.0, 14.0, 1.0, axis=1)])
    out, ev, vi = run(b, reference=False)
    te = exclusion_time(ev, 2, 7.0)
    assert te is not None and te - 7.0 < 1.0
    assert exclusion_time(ev, 0) is None and exclusion_time(ev, 1) is None
    ex = [e for e in ev if e.new == Health.EXCLUDED][0]
    assert ex.reasons & FaultReason.DISAGREE_ACC and not ex.reasons & FaultReason.UNRESOLVED
    late = [v for v in out if v.t_us * 1e-6 > te + 0.1]
    assert all(v.n_used == 2 and not v.degraded for v in late)


def test_three_imus_noise_gain():
    mounts = (MountConfig(), MountConfig("ROLL_180"), MountConfig("YAW_270"))
    b = Board(n_imu=3, motion="rest", duration_s=10, seed=13, mounts=mounts)
    out, ev, vi = run(b)
    g, _ = fused_errors(b, out[300:])
    single = math.hypot(b.gyr_noise_rads, DEG / 16 / math.sqrt(12))
    assert (g - g.mean(0)).std(0).mean() / single < 0.65       # 1/√3 = 0.577 ideal
    assert not [e for e in ev if e.new == Health.EXCLUDED]


def test_no_false_exclusion_with_lever_arms_and_fast_spin():
    mounts = (MountConfig("NONE", (0.05, 0.0, 0.01)), MountConfig("ROLL_180_YAW_90", (-0.05, 0.02, 0.0)))
    b = Board(motion="spin", spin_rads=6.0, duration_s=15, seed=14, mounts=mounts)
    out, ev, vi = run(b)
    assert not [e for e in ev if e.new in (Health.EXCLUDED, Health.SUSPECT)], [e.text for e in ev]
    _, a = fused_errors(b, out[200:])
    assert np.abs(a.mean(0)).max() < 0.1


# ---------------------------------------------------------------------------------------- output level

def test_fuse_vectors_inverse_variance():
    v, var = fuse_vectors([(1.0, 0.0, 2.0), (3.0, 0.0, 2.0)], [(1.0, 1.0, 1.0), (3.0, 1.0, 1.0)])
    # f = (1/Γ) Σ z/u², Γ = Σ 1/u²: (1/1 + 3/3) / (1 + 1/3) = 1.5
    assert v[0] == pytest.approx(1.5) and var[0] == pytest.approx(0.75) and v[2] == pytest.approx(2.0)
    v, _ = fuse_vectors([(1.0, 0.0, 0.0), (9.0, 9.0, 9.0)], None, weights=(1.0, 0.0))
    assert v == (1.0, 0.0, 0.0)


def test_fuse_attitudes_weighted_and_sign_aligned():
    qa = quat_from_rotvec([0.0, 0.0, 0.10])
    qb = -quat_from_rotvec([0.0, 0.0, 0.20])          # the same rotation family, opposite sign
    q, var = fuse_attitudes([qa, qb], [(1e-4,) * 3, (1e-4,) * 3])
    ang = 2 * math.atan2(q[3], q[0])
    assert ang == pytest.approx(0.15, abs=1e-3) and var[0] == pytest.approx(0.5e-4)
    q, _ = fuse_attitudes([qa, qb], None, weights=(1.0, 0.0))
    assert np.allclose(q, qa)


def test_output_level_uses_health_weights():
    b = Board(motion="wobble", duration_s=8, seed=15, faults=[Fault(1, "stuck", 4.0, 8.0)])
    out, ev, vi = run(b, FusionParams(level="output"))
    qa, qb = quat_from_rotvec([0.1, 0, 0]), quat_from_rotvec([0.5, 0, 0])
    q, _ = vi.fuse_outputs([qa, qb])
    assert np.allclose(q, qa)                         # IMU 2 is excluded: its attitude is not used
    with pytest.raises(ValueError):
        FusionParams(level="bogus")


@pytest.mark.parametrize("name", ["readmit_frac", "readmit_slow_frac"])
@pytest.mark.parametrize("value", [0.0, 1.5])
def test_a_readmission_fraction_outside_its_range_is_refused_by_name(name, value):
    with pytest.raises(ValueError, match=name):
        FusionParams(**{name: value})


@pytest.mark.parametrize("name", ["attr_hold_acc_ratio", "attr_lin_veto_ratio"])
def test_a_likelihood_ratio_below_one_is_refused_by_name_and_zero_turns_it_off(name):
    with pytest.raises(ValueError, match=name):
        FusionParams(**{name: 0.5})
    assert getattr(FusionParams(**{name: 0.0}), name) == 0.0


def test_a_negative_vertical_speed_bound_is_refused_by_name():
    with pytest.raises(ValueError, match="attr_max_dv_down_mps"):
        FusionParams(attr_max_dv_down_mps=-1.0)
    assert FusionParams(attr_max_dv_down_mps=0.0).attr_max_dv_down_mps == 0.0


def test_uncalibrated_hard_iron_difference_is_learned_not_excluded():
    """Two magnetometers with a 20 µT hard-iron difference from power-on: the relative offset is
    learned (no exclusion), the virtual field carries the mean offset; a later 30 µT disturbance near one
    (no |B| reference without calibration) leaves both magnetometers out rather than the wrong one."""
    b = Board(motion="wobble", duration_s=16, seed=16, faults=[Fault(1, "mag", 0.0, 16.0, 20.0, axis=1)])
    out, ev, vi = run(b)
    assert not [e for e in ev if e.reasons & FaultReason.MAG_DISTURBED], [e.text for e in ev]
    t, w, alpha, f, q, m = truth(b)
    last = [v for v in out if v.mag_ut is not None][-1]
    i = min(len(m) - 1, int(round(last.t_us * 1e-6 * b.rate_hz)))
    assert np.allclose(np.subtract(last.mag_ut, m[i]), (0.0, 10.0, 0.0), atol=1.5)
    b = Board(motion="wobble", duration_s=16, seed=16, faults=[Fault(1, "mag", 0.0, 16.0, 20.0, axis=1),
                                                              Fault(0, "mag", 8.0, 16.0, 30.0, axis=0)])
    out, ev, vi = run(b)
    assert all(h.mag_excluded for h in vi.health)
    assert all(v.mag_ut is None for v in out if v.t_us * 1e-6 > 9.0)
    assert all(h.state == Health.HEALTHY for h in vi.health)


# ---------------------------------------------------------------------------------------- field reference

def _with_hard_iron(ss, offset_ut):
    """The same samples with a hard-iron offset (µT, sensor axes) added to every magnetometer reading."""
    import dataclasses
    return [dataclasses.replace(s, mag_ut=tuple(m + o for m, o in zip(s.mag_ut, offset_ut))) for s in ss]


def test_field_direction_is_trusted_only_when_it_rotates_with_the_gyros():
    """No magnetometer calibration configured: a clean field is validated online (its direction follows
    the gyros), one with a 35 µT hard-iron offset (fixed in the body, so the gyros do not rotate it) is not."""
    b = Board(motion="wobble", duration_s=10, seed=1)
    clean = samples(b)
    for ss, trusted in ((clean, True), (_with_hard_iron(clean, (25.0, -20.0, 15.0)), False)):
        vi = VirtualImu([b.mount(k) for k in range(b.n_imu)])
        for s in ss:
            vi.push(s)
        assert vi.mag_reference_trusted is trusted, vi.mag_reference_rate
        assert (vi.mag_reference_rate <= vi.params.mag_ref_validate_rate) is trusted


def test_field_reference_check_carries_each_reading_over_its_age():
    """The check of the field direction against the fused gyro compares a magnetometer reading with the
    direction carried since the window began. A reading fused 50 ms after it arrived (the other
    magnetometer's turn, 20 Hz) stands ω·age behind, and in a swing the rate differs between a window's
    two ends: taken as it is, a clean field looks wrong by more than the trust limit (0.05 rad/rad);
    carried over its age with the gyro, it is right."""
    from vimu_mav.magref import MagRefMonitor

    B_n = np.array([40.0, 0.0, 20.0])                  # µT, NED (a shallow dip: the yaw lag shows fully)
    dt, age = 0.01, 0.05
    rates = []
    for carried in (True, False):
        mon = MagRefMonitor(FusionParams(), configured=False)
        psi = 0.0
        hist = []
        for i in range(600):
            w = 1.5 + 1.5 * math.sin(2 * math.pi * 1.0 * i * dt)   # rad/s about body z, |ω̇| up to 9 rad/s²
            psi += w * dt
            c, s_ = math.cos(psi), math.sin(psi)
            hist.append((c * B_n[0] + s_ * B_n[1], -s_ * B_n[0] + c * B_n[1], B_n[2]))   # body FRD
            k = i - int(round(age / dt))
            mag = hist[k] if i % 5 == 0 and k >= 0 else None   # the reading of 50 ms ago, fused now
            mon.step(dt, 0.0, 0.0, w, mag, age if carried else 0.0)
        rates.append(mon.rate)
    limit = FusionParams().mag_ref_validate_rate
    assert rates[0] < 0.2 * limit and rates[1] > limit, rates


@pytest.mark.parametrize("imu", [0, 1])
def test_hard_iron_never_attributes_a_gyro_fault_to_the_healthy_imu(imu):
    """A 5 °/s gyro step while wobbling, with a common uncalibrated hard-iron offset: the field is no
    reference, yet gravity (calm: pure rotation) attributes it to the faulty IMU, never the healthy one."""
    b = Board(motion="wobble", duration_s=14, seed=4, faults=[Fault(imu, "gyr_bias", 8.0, 14.0, 5 * DEG, axis=0)])
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)])
    _, _, _, _, q, _ = truth(b)
    for s in _with_hard_iron(samples(b), (25.0, -20.0, 15.0)):
        for v in vi.push(s):
            vi.set_attitude_reference(q[min(len(q) - 1, int(round(v.t_us * 1e-6 * b.rate_hz)))], False)
    assert not vi.mag_reference_trusted
    ev = list(vi.events)
    assert exclusion_time(ev, 1 - imu) is None, [e.text for e in ev]
    te = exclusion_time(ev, imu, 8.0)
    assert te is not None and te - 8.0 <= 1.0, [e.text for e in ev]


# ------------------------------------------------------------------------- split epochs (2 × 400 Hz)

def _late(ss: list, imu: int, every: int, late_us: int) -> list:
    """Every ``every``-th sample of ``imu`` read ``late_us`` late (a bus stall, BNO055 clock stretch):
    beyond half a 400 Hz period from its partner, so the aligner splits that epoch in two."""
    out, n = [], 0
    for s in ss:
        if s.imu == imu:
            n += 1
            if n % every == 0:
                s = dataclasses.replace(s, t_us=s.t_us + late_us)
        out.append(s)
    return sorted(out, key=lambda s: (s.t_us, s.imu))


def _run_samples(b: Board, ss: list, params: FusionParams | None = None):
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], params or FusionParams())
    _, _, _, _, q, _ = truth(b)
    n_single = 0
    for s in ss:
        for v in vi.push(s):
            n_single += sum(h.weight > 0.0 for h in v.health) == 1 and not vi.degraded \
                and all(h.state != Health.EXCLUDED for h in v.health)
            i = min(len(q) - 1, int(round(v.t_us * 1e-6 * b.rate_hz)))
            vi.set_attitude_reference(q[i], False)
    return list(vi.events), n_single


@pytest.mark.parametrize("n_imu", [2, 3])
def test_split_epochs_at_400hz_keep_the_evidence(n_imu):
    """A 5 °/s gyro step on IMU 1 at 400 Hz, with one of its samples in 40 (10 Hz) read 1.4 ms late: the
    split epochs (without it) are no evidence either way, so the gate still fires and the fault is
    attributed as without them (a split epoch used to restart the gates, or, with three IMUs, to
    apply the two-IMU rules to the two left for one epoch)."""
    b = Board(n_imu=n_imu, rate_hz=400.0, duration_s=6.0, seed=2,
              faults=[Fault(1, "gyr_bias", 3.0, 6.0, 5.0 * DEG)])
    ss = samples(b)
    ev_ref, _ = _run_samples(b, ss)
    ev, n_single = _run_samples(b, _late(ss, 1, 40, 1400))
    if n_imu == 2:
        assert n_single >= 40                   # the late reads did split epochs (60 late reads)
    t_ref, t_split = exclusion_time(ev_ref, 1), exclusion_time(ev, 1)
    assert t_ref is not None and t_split is not None, [e.text for e in ev]
    assert t_split - 3.0 <= 1.0 and abs(t_split - t_ref) <= 0.15, (t_ref, t_split)
    assert not [e for e in ev if e.imu != 1 and e.new == Health.EXCLUDED], [e.text for e in ev]


def test_split_epochs_at_400hz_do_not_block_readmission():
    """After the fault, IMU 1 is clean: the split epochs (every 0.1 s) hold its clean time instead of
    restarting it (it used to be never re-admitted), so it comes back when it does without them."""
    b = Board(rate_hz=400.0, duration_s=12.0, seed=2, faults=[Fault(1, "gyr_bias", 2.0, 3.0, 5.0 * DEG)])
    p = FusionParams(readmit_s=4.0)
    ss = samples(b)
    back = []
    for late in (False, True):
        ev, _ = _run_samples(b, _late(ss, 1, 40, 1400) if late else ss, p)
        t_x = exclusion_time(ev, 1)
        assert t_x is not None and t_x < 3.0, [e.text for e in ev]
        r = [e.t_us * 1e-6 for e in ev if e.imu == 1 and e.new == Health.READMITTING]
        assert r and r[0] >= 3.0 + p.readmit_s, [e.text for e in ev]
        back.append(r[0])
    assert abs(back[1] - back[0]) <= 0.2, back


def test_the_accelerometer_offset_is_released_at_once():
    """After an exclusion the virtual IMU's specific force is the remaining IMU's own one epoch later
    (offset_release_acc_s 0; the exclusion epoch's fusion precedes its release step): the estimator has no
    accelerometer bias to follow a gradual release with, and the lane it adopts ran on that accelerometer
    as it is. The gyro offset still decays slowly."""
    b = Board(motion="wobble", duration_s=30, seed=11, acc_bias_mps2=0.1, faults=[Fault(1, "dropout", 20.0, 30.0)])
    for p, instant in ((FusionParams(), True), (FusionParams(offset_release_acc_s=10.0), False)):
        vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], p)
        _, _, _, _, q, _ = truth(b)
        d_acc, d_gyr, t_x = [], [], None
        for s in samples(b):
            for v, bodies in vi.push_detailed(s):
                i = min(len(q) - 1, int(round(v.t_us * 1e-6 * b.rate_hz)))
                vi.set_attitude_reference(q[i], False)
                if vi.health[1].state == Health.EXCLUDED and bodies[0] is not None:
                    if t_x is None:
                        t_x = v.t_us
                    elif v.t_us > t_x:
                        d_acc.append(np.subtract(v.acc_mps2, bodies[0].acc_mps2))
                        d_gyr.append(np.subtract(v.gyr_rads, bodies[0].gyr_rads))
        assert t_x is not None and len(d_acc) > 100
        n_acc = np.linalg.norm(d_acc, axis=1)
        if instant:
            assert n_acc[1:].max() < 1e-9, n_acc[:3]
        else:
            assert n_acc[0] > 0.01, n_acc[0]                     # the relative bias (turn-on 0.1 m/s² σ)
        assert np.linalg.norm(d_gyr[0]) > 0.05 * DEG             # the gyro's offset is still in


def test_offset_release_moves_the_fused_gyro_bias_by_what_it_reports():
    """After an exclusion the remaining IMU's learned offset decays (offset_release_s) and the virtual
    IMU's gyro bias moves by the same amount: gyr_bias_shift_rads + its offset stays what the offset was at
    the exclusion, and the shift reaches it (the estimator on the virtual IMU follows it, pipeline.py)."""
    b = Board(motion="wobble", duration_s=40, seed=11, gyr_bias_rads=0.6 * DEG,
              faults=[Fault(1, "dropout", 20.0, 40.0)])
    vi = VirtualImu([b.mount(k) for k in range(b.n_imu)], FusionParams())
    _, _, _, _, q, _ = truth(b)
    at_excl = None
    sums = []
    for s in samples(b):
        for v in vi.push(s):
            i = min(len(q) - 1, int(round(v.t_us * 1e-6 * b.rate_hz)))
            vi.set_attitude_reference(q[i], False)
            if at_excl is None and vi.health[1].state == Health.EXCLUDED:
                # the release starts in the epoch of the exclusion: one step of it is in already
                at_excl = np.add(vi.gyr_bias_shift_rads, vi.gyr_offset_rads(0))
                assert np.linalg.norm(vi.gyr_bias_shift_rads) < 0.01 * np.linalg.norm(at_excl)
            if at_excl is not None:
                sums.append(np.add(vi.gyr_bias_shift_rads, vi.gyr_offset_rads(0)))
    assert at_excl is not None and np.linalg.norm(at_excl) > 0.1 * DEG    # turn-on biases differ
    np.testing.assert_allclose(sums, np.broadcast_to(at_excl, (len(sums), 3)), atol=1e-12)
    # 20 s after the exclusion (two release time constants) most of the offset has moved into the bias
    assert np.linalg.norm(vi.gyr_offset_rads(0)) < 0.2 * np.linalg.norm(at_excl)
