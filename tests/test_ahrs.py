"""The default quaternion filter, the chip method and the estimator protocol, against simulator truth."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav import ahrs as A
from vimu_mav import protocol, rotations as R, sim
from vimu_mav.samples import ImuSample

DECL = math.radians(4.0)          # SimConfig.earth_field default declination


def simulate(tmp_path, scenario: str, duration_s: float, seed: int = 0, **kw):
    """Capture -> decode -> (samples, truth q_ns per sample, truth dict, truth rows)."""
    path = tmp_path / f"{scenario}_{seed}.bin"
    sim.write_capture(sim.SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, n_imu=1, **kw), path)
    tr = dict(np.load(sim.truth_path(path)))
    events, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in events if isinstance(e, ImuSample) and e.valid]
    index = {int(t): i for i, t in enumerate(tr["imu_t_us"][:, 0])}
    rows = np.array([index[s.t_us] for s in ss])
    q_ns = R.quat_mul(tr["q_nb"][rows], R.quat_from_matrix(tr["mount_R"][0]))
    return ss, q_ns, tr, rows


def repeated(ss) -> list[bool]:
    """True where acc and gyro repeat the previous read: the board polls on its clock, the BNO055 samples
    on its own, so now and then a poll returns the same acc/gyr again. STALE flags only reads identical in
    all 18 bytes; when the magnetometer is new (MAG_NEW) the repeat is unflagged, so compare raw counts."""
    out = [False]
    for a, b in zip(ss, ss[1:]):
        out.append(b.stale or (b.raw.acc == a.raw.acc and b.raw.gyr == a.raw.gyr))
    return out


def fresh(ss):
    """(t s from the first sample, sample) for every sample that is not a repeat (:func:`repeated`)."""
    t0 = ss[0].t_us
    for s, rep in zip(ss, repeated(ss)):
        if not rep:
            yield (s.t_us - t0) * 1e-6, s


def chip_period_s(ss) -> float:
    """The chip's own sample period from the fresh samples: each stands for one chip period."""
    t = [s.t_us for s, r in zip(ss, repeated(ss)) if not r]
    return (t[-1] - t[0]) * 1e-6 / (len(t) - 1)


def run(est, ss, tr, mag_every: int = 1, use_mag: bool = True):
    """Feed decoded samples (magnetometer calibrated with the simulator's true hard/soft iron); STALE
    repeats keep the previous output."""
    a_inv = np.linalg.inv(tr["soft_iron"][0])
    h = tr["hard_iron_ut"][0]
    out, bias = [], []
    dt = chip_period_s(ss)
    n_mag = 0
    for s, rep in zip(ss, repeated(ss)):
        if rep and out:
            out.append(out[-1])
            bias.append(bias[-1])
            continue
        m = None
        if use_mag and s.mag_new:
            n_mag += 1
            if n_mag % mag_every == 0:
                m = tuple(a_inv @ (np.asarray(s.mag_ut) - h))
        est.update(s.gyr_rads, s.acc_mps2, m, dt)
        out.append(est.quat)
        bias.append(est.gyr_bias_rads)
    return np.array(out), np.array(bias)


def errors_deg(q_est, q_ref):
    """(total, heading, inclination) error per sample, earth frame (BROAD's definitions, NED)."""
    e = R.quat_mul(q_est, R.quat_conj(q_ref))
    w, z = np.abs(e[:, 0]), np.abs(e[:, 3])
    tot = np.degrees(2 * np.arccos(np.clip(w, 0, 1)))
    head = np.degrees(2 * np.arctan2(z, w))
    inc = np.degrees(2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1)))
    return tot, head, inc


def rms(a):
    return float(np.sqrt(np.mean(np.asarray(a) ** 2)))


def qp(**kw) -> A.QuatParams:
    return A.QuatParams(mag_declination_rad=DECL, **kw)


# ------------------------------------------------------------------------------------------ helpers

def test_scalar_quaternion_helpers_match_rotations_module():
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = rng.normal(size=4)
        a /= np.linalg.norm(a)
        b = rng.normal(size=4)
        b /= np.linalg.norm(b)
        v = rng.normal(size=3)
        np.testing.assert_allclose(A.quat_mul(a, b), R.quat_mul(a, b), atol=1e-12)
        np.testing.assert_allclose(A.quat_rotate(a, v), R.quat_rotate(a, v), atol=1e-12)


def test_euler_round_trip_and_hand_values():
    q = A.quat_from_euler_zyx(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(A.quat_rotate(q, (1.0, 0.0, 0.0)), (0.0, 1.0, 0.0), atol=1e-12)  # N -> E
    for r, p, y in [(0.3, -0.2, 2.0), (-2.5, 1.2, -0.4)]:
        np.testing.assert_allclose(A.quat_to_euler_zyx(A.quat_from_euler_zyx(r, p, y)), (r, p, y), atol=1e-12)


def test_tilt_quat_maps_specific_force_to_up():
    for acc in [(0.0, 0.0, -9.8), (0.0, 0.0, 9.8), (3.0, -4.0, 5.0), (9.8, 0.0, 0.0), (0.0, 0.0, 9.8 + 1e-12)]:
        q = A.tilt_quat_from_acc(acc)
        up = np.array(A.quat_rotate(q, acc)) / np.linalg.norm(acc)
        np.testing.assert_allclose(up, (0.0, 0.0, -1.0), atol=1e-9)


def test_butterworth_dc_gain_and_first_order_gain():
    b0, b1, b2, a1, a2 = A.butter2_coeffs(3.0, 0.0035)
    assert (b0 + b1 + b2) / (1 + a1 + a2) == pytest.approx(1.0, rel=1e-9)
    assert A.gain_from_tau(1.0, 0.01) == pytest.approx(1 - math.exp(-0.01))
    assert A.gain_from_tau(0.0, 0.01) == 1.0


def test_kalman_scalar_update_hand_values():
    b = [0.0, 0.0, 0.0]
    p = [4.0, 0.0, 0.0, 4.0, 0.0, 4.0]
    A._kf_scalar(b, p, 1.0, 0.0, 0.0, 1.0, 1.0, 10.0)     # K = 4 / (4 + 1) = 0.8
    assert b == pytest.approx([0.8, 0.0, 0.0])
    assert p == pytest.approx([0.8, 0.0, 0.0, 4.0, 0.0, 4.0])
    A._kf_scalar(b, p, 1.0, 0.0, 0.0, 100.0, 1.0, 0.5)    # innovation clipped to 0.5
    assert b[0] == pytest.approx(0.8 + 0.8 / 1.8 * 0.5)


# ------------------------------------------------------------------------------------------ protocol

@pytest.mark.parametrize("method", A.METHODS)
def test_make_estimator_gives_the_protocol(method):
    est = A.make_estimator(method)
    assert isinstance(est, A.AttitudeEstimator)
    est.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.81), (20.0, 0.0, 45.0), 0.01)
    q = est.quat
    assert len(q) == 4 and sum(v * v for v in q) == pytest.approx(1.0)
    assert len(est.gyr_bias_rads) == 3 and len(est.att_var) == 3
    n = est.reset_count
    est.reset()
    assert est.reset_count == n + 1


def test_make_estimator_rejects_unknown_and_accepts_dict():
    with pytest.raises(ValueError, match="quaternion"):
        A.make_estimator("kalman")
    with pytest.raises(TypeError):
        A.make_estimator("paper", A.QuatParams())
    est = A.make_estimator("quaternion", {"tau_acc_s": 5.0})
    assert est.params.tau_acc_s == 5.0


def test_level_frd_input_gives_identity():
    est = A.make_estimator("quaternion")
    for _ in range(300):
        est.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), (20.0, 0.0, 45.0), 0.01)
    tot, _, _ = errors_deg(np.array([est.quat]), np.array([[1.0, 0.0, 0.0, 0.0]]))
    assert tot[0] < 0.01


# ------------------------------------------------------------------------------------------ simulator

def test_static_converges_fast_and_estimates_bias(tmp_path):
    ss, q_ns, tr, rows = simulate(tmp_path, "static", 20.0, seed=3)
    q, b = run(A.QuatFilter(qp()), ss, tr)
    tot, head, inc = errors_deg(q, q_ns)
    assert inc[:100].max() < 1.0                 # roll/pitch right from the first second
    # the turn-on gyro bias (≈0.6 °/s per axis here) integrates until rest is detected (1.5 s), then the
    # stationary alignment re-levels (heading: without rotation no reference field is accepted, so the
    # heading gain stays halved, τ = 18 s)
    assert tot[200:].max() < 2.0
    assert rms(tot[1500:]) < 1.3 and tot[-1] < tot[200]
    b_true = tr["gyr_bias_rads"][rows, 0]
    err = np.degrees(np.abs(b[-1] - b_true[-1]))
    assert err.max() < 0.05, err                 # °/s, at rest the Kalman filter sees the bias directly


def test_stationary_alignment_removes_the_drift_before_rest_was_known(tmp_path):
    """The turn-on bias (≈0.6 °/s per axis on seed 3) drifts the attitude by ≈1.3° before the rest detector
    fires (1.5 s); the alignment at the first rest takes the bias from the rest low-pass and re-levels from
    the accelerometer at once, instead of leaving the tilt to the start's running mean of the specific force
    (a restart's: it weighs the drifted early samples as 1/n; before, the low-pass kept them for τ_acc:
    largest tilt after 1.7 s without the alignment 0.72°, before 1.29°; with it 0.36° either way)."""
    ss, q_ns, tr, rows = simulate(tmp_path, "static", 20.0, seed=3)
    i_rest = 170                                         # 1.7 s at 100 Hz: rest detected, aligned
    err = {}
    for align in (True, False):
        est = A.QuatFilter(qp(align_at_rest=align))
        q, b = run(est, ss, tr)
        tot, head, inc = errors_deg(q, q_ns)
        err[align] = inc[i_rest:].max()
        assert est.state.aligned == align
    assert err[True] < 0.45, err                         # the accelerometer bias's tilt (≈0.3°) and noise
    assert err[False] > 1.5 * err[True], err             # the drift, left to the running mean
    # and the bias is the rest low-pass's from the first rest on
    est = A.QuatFilter(qp())
    q, b = run(est, ss, tr)
    b_true = tr["gyr_bias_rads"][rows, 0]
    e = np.degrees(np.abs(b[i_rest:] - b_true[i_rest:]))
    assert e.max() < 0.06, e.max(axis=0)


def test_a_bias_shift_with_its_input_keeps_the_filter_on_the_unshifted_ones_track(tmp_path):
    """shift_gyr_bias(d) says the input's own bias moved by d (the virtual IMU's offset release): a filter
    fed gyro + o(t), shifted by every change of o, gives the attitude of one fed the gyro alone. With the
    estimate shifted but not the low-passes that hold it, the bias filter's next measurements were off by
    their lag, and the two drifted apart (0.03° here, τ_acc 20 s; 0.24° in 15 s after a lane switch on a
    simulated 2 × 400 Hz flight)."""
    ss, q_ns, tr, rows = simulate(tmp_path, "flight", 40.0, seed=2)
    a = A.QuatFilter(qp(tau_acc_s=20.0))
    b = A.QuatFilter(qp(tau_acc_s=20.0))
    o0 = np.radians([0.3, -0.2, 0.25])
    dt = chip_period_s(ss)
    worst, o_prev = 0.0, None
    for t, s in fresh(ss):
        m = s.mag_ut if s.mag_new else None
        a.update(s.gyr_rads, s.acc_mps2, m, dt)
        if t < 10.0:
            b.update(s.gyr_rads, s.acc_mps2, m, dt)
            continue
        o = o0 * math.exp(-(t - 10.0) / 5.0)                      # the offset, released from t = 10 s
        if o_prev is None:
            b.adopt(a)                                            # as the lane switch: the state, input + o0
            b.shift_gyr_bias(o)
        else:
            b.shift_gyr_bias(o - o_prev)
            b.update(tuple(np.add(s.gyr_rads, o)), s.acc_mps2, m, dt)
        o_prev = o
        if o_prev is not None and t > 10.5:
            worst = max(worst, errors_deg(np.array([b.quat]), np.array([a.quat]))[0][0])
    assert worst < 1e-4, worst


def test_setting_the_attitude_turns_the_earth_frame_states_with_it(tmp_path):
    """set_attitude (the lane switch to several healthy lanes' fused attitude) turns the states kept in
    the 6D earth frame with the heading part of its turn. Without a magnetometer the filter cannot tell
    one heading from another, so a filter set to a's attitude turned 40° about the vertical mid-flight
    must go on as a does, turned 40° (to 7e-5° here; the bias filter clips its innovations per axis, which no turn keeps exactly).
    Left in the old frame, the low-passed specific force of the manoeuvres pointed elsewhere, and the
    attitude drifted 1.5° from a's. On three IMUs with uncalibrated magnetometers, whose lanes' headings
    differ by tens of degrees, that was a fused / healthy RMSE ratio of up to 2.6 after an exclusion
    (bench/faults.py --imus 3 --uncalibrated)."""
    ss, q_ns, tr, rows = simulate(tmp_path, "flight", 30.0, seed=2)
    a = A.QuatFilter(qp())
    b = A.QuatFilter(qp())
    yaw = (math.cos(math.radians(20.0)), 0.0, 0.0, math.sin(math.radians(20.0)))     # Rz(40°)
    dt = chip_period_s(ss)
    worst, turned = 0.0, False
    for t, s in fresh(ss):
        a.update(s.gyr_rads, s.acc_mps2, None, dt)
        b.update(s.gyr_rads, s.acc_mps2, None, dt)
        if t < 16.0:
            continue
        if not turned:
            b.set_attitude(A.quat_mul(yaw, a.quat))
            turned = True
        worst = max(worst, errors_deg(np.array([b.quat]), np.array([A.quat_mul(yaw, a.quat)]))[0][0])
    assert turned and worst < 0.01, worst


def test_adopting_a_lane_at_another_rate_converts_the_low_pass(tmp_path):
    """The pipeline's lanes run at 50 Hz (block means), its fused filter at the sample rate: a 400 Hz
    filter that adopts a 50 Hz lane's state then runs on the same samples as a 400 Hz filter that ran all
    along, and must converge to it. Copied as they were, the 50 Hz low-pass states gave a transient of
    0.38° and an RMS of 0.19° over the next 30 s; converted, 0.02°."""
    ss, q_ns, tr, rows = simulate(tmp_path, "flight", 40.0, seed=2, rate_hz=400.0, odr_hz=400.0)
    dt = chip_period_s(ss)
    p = qp(tau_acc_s=20.0)
    ref, lane, fused = A.QuatFilter(p), A.QuatFilter(p), None
    block, diff = [], []
    for t, s in fresh(ss):
        m = s.mag_ut if s.mag_new else None
        ref.update(s.gyr_rads, s.acc_mps2, m, dt)
        block.append(s)
        if len(block) == 8:
            mb = next((x.mag_ut for x in reversed(block) if x.mag_new), None)
            lane.update(tuple(np.mean([x.gyr_rads for x in block], axis=0)),
                        tuple(np.mean([x.acc_mps2 for x in block], axis=0)), mb, 8 * dt)
            block = []
            if fused is None and t >= 10.0:
                fused = A.QuatFilter(p)
                for _ in range(20):
                    fused.update(s.gyr_rads, s.acc_mps2, None, dt)   # a 400 Hz filter, coefficients and all
                fused.adopt(lane)
                assert fused.s.dt_nom == pytest.approx(dt) and fused.coeffs.dt_s == pytest.approx(dt, rel=0.05)
                continue
        if fused is not None:
            fused.update(s.gyr_rads, s.acc_mps2, m, dt)
            diff.append(errors_deg(np.array([fused.quat]), np.array([ref.quat]))[0][0])
    assert len(diff) > 1000
    assert rms(diff) < 0.05 and max(diff) < 0.1, (rms(diff), max(diff))


def test_adopting_a_lane_in_its_restart_keeps_the_running_mean_s_span_at_another_rate():
    """After a restart the inclination is a running mean of the specific force until it spans tau_acc_s,
    counted in samples. A 100 Hz filter that adopts a 50 Hz lane 4 s into its mean must weigh what follows
    as the lane does: through 2 s of a sustained 2 m/s² forward acceleration both tilt alike (counted as the
    lane's samples, the mean spanned 2 s at 100 Hz, and the adopted filter tilted about half as much again
    as the lane)."""
    p = A.QuatParams(tau_acc_s=10.0)
    lane, fused = A.QuatFilter(p), A.QuatFilter(p)
    _hold(lane, (1.0, 0.0, 0.0, 0.0), 150, dt=0.02, mag=False)
    _hold(fused, (1.0, 0.0, 0.0, 0.0), 300, mag=False)
    lane.restart()
    _hold(lane, (1.0, 0.0, 0.0, 0.0), 200, dt=0.02, mag=False)       # 4 s of the mean at 50 Hz
    fused.adopt(lane)
    assert fused.s.fast and fused.s.fast_n * fused.s.dt_nom == pytest.approx(lane.s.fast_n * lane.s.dt_nom)
    f = (2.0, 0.0, -A.G0_MPS2)                 # level, accelerating forward: the specific force tilts back
    for i in range(200):
        fused.update((0.0, 0.0, 0.0), f, None, 0.01)
        if i % 2:
            lane.update((0.0, 0.0, 0.0), f, None, 0.02)
    level = np.array([(1.0, 0.0, 0.0, 0.0)])
    inc_lane = errors_deg(np.array([lane.quat]), level)[2][0]
    inc_fused = errors_deg(np.array([fused.quat]), level)[2][0]
    assert 1.0 < inc_lane and abs(inc_fused - inc_lane) < 0.05 * inc_lane, (inc_fused, inc_lane)


def test_a_new_inclination_time_constant_in_flight_acts_as_that_filter(tmp_path):
    """set_tau_acc in flight (the pipeline's τ_acc·√N_eff for the virtual IMU): the filter then follows one
    that ran at the new τ_acc all along (20 s on, 0.19° from it against 0.30° for the old τ_acc: the bias
    estimate, made at the start-up, stays the old filter's); its low-pass states are converted with their outputs kept
    (exactly, for a steady input, whatever the two coefficient sets); adopt takes the other's τ_acc."""
    old, new = A.butter2_coeffs(10.0, 0.01), A.butter2_coeffs(14.0, 0.0025)
    st = [math.nan, math.nan]
    for _ in range(3):
        A.lp2_vec((2.5,), st, old)
    st[0], st[1] = A._convert_lp2(st[0], st[1], old, new, 0.25)
    assert A.lp2_vec((2.5,), st, new)[0] == pytest.approx(2.5, rel=1e-12)
    ss, q_ns, tr, rows = simulate(tmp_path, "flight", 40.0, seed=1)
    dt = chip_period_s(ss)
    ref10, ref14, f = (A.QuatFilter(qp(tau_acc_s=tau)) for tau in (10.0, 14.0, 10.0))
    far = []
    t_set = None
    for t, s in fresh(ss):
        if t_set is None and t >= 12.0:
            f.set_tau_acc(14.0, 0.5)
            t_set = t
            assert f.params.tau_acc_s == 14.0 and ref10.params.tau_acc_s == 10.0   # its own copy of the params
        m = s.mag_ut if s.mag_new else None
        for e in (ref10, ref14, f):
            e.update(s.gyr_rads, s.acc_mps2, m, dt)
        if t >= 32.0:
            far.append((errors_deg(np.array([f.quat]), np.array([ref14.quat]))[0][0],
                        errors_deg(np.array([ref10.quat]), np.array([ref14.quat]))[0][0]))
    f14, f10 = (rms([x[i] for x in far]) for i in (0, 1))
    assert len(far) > 500 and f14 < 0.75 * f10, (f14, f10)
    # att_var: bias variance × τ_acc², the bias variance of N averaged gyros being 1/N of one's
    g = A.QuatFilter(qp(tau_acc_s=10.0))
    g.state = ref10.state
    v10 = g.att_var[0]
    g.set_tau_acc(10.0 * math.sqrt(2.0), 0.5)
    assert g.att_var[0] == pytest.approx(v10, rel=1e-9)
    g.adopt(ref10)
    assert g.params.tau_acc_s == 10.0 and g.gyr_var_scale == 1.0 and g.att_var[0] == pytest.approx(v10, rel=1e-9)


def test_rotation_yaw_oscillation(tmp_path):
    ss, q_ns, tr, _ = simulate(tmp_path, "oscillation_z", 20.0, seed=1)
    q, _ = run(A.QuatFilter(qp()), ss, tr)
    tot, _, inc = errors_deg(q, q_ns)
    assert rms(tot[500:]) < 2.0 and rms(inc[500:]) < 0.7


def test_translation_shuttle_keeps_inclination(tmp_path):
    # about 1.4 g of linear acceleration along x: the inertial-frame low-pass must not tilt
    ss, q_ns, tr, _ = simulate(tmp_path, "shuttle_x", 20.0, seed=2)
    q, _ = run(A.QuatFilter(qp()), ss, tr)
    tot, _, inc = errors_deg(q, q_ns)
    assert inc.max() < 1.5 and rms(tot[500:]) < 1.5


@pytest.mark.parametrize("seed", [0, 5])
def test_gimbal_lock_tumble(tmp_path, seed):
    # pitch through ±90°: no singularity in the quaternion filter
    ss, q_ns, tr, _ = simulate(tmp_path, "tumble", 20.0, seed=seed)
    pitch = np.degrees(np.arcsin(np.clip(2 * (tr["q_nb"][:, 0] * tr["q_nb"][:, 2] - tr["q_nb"][:, 3] * tr["q_nb"][:, 1]), -1, 1)))
    assert np.abs(pitch).max() > 89.0
    q, _ = run(A.QuatFilter(qp()), ss, tr)
    tot, _, inc = errors_deg(q, q_ns)
    assert tot[300:].max() < 3.0 and rms(inc) < 1.0


def test_magnetic_disturbance_is_rejected_and_recovered(tmp_path):
    # 30 µT fixed in the body frame from 20 s to 26 s: after the reference field has been learned while
    # turning (mag_new_first_s = 5 s of rotation) and the rejection budget has built up (it grows at
    # mag_reject_factor s per undisturbed s, up to mag_max_reject_s): heading must hold, then recover
    ss, q_ns, tr, _ = simulate(tmp_path, "oscillation_z", 40.0, seed=4, faults=("0:mag_disturbance:20:26:30",))
    est = A.QuatFilter(qp())
    q, _ = run(est, ss, tr)
    t = np.array([s.t_us for s in ss]) * 1e-6
    _, head, _ = errors_deg(q, q_ns)
    dist = (t > 20.5) & (t < 26.0)
    assert head[dist].max() < 3.0
    assert head[t > 35.0].max() < 2.0
    # without rejection the same disturbance drags the heading away
    q2, _ = run(A.QuatFilter(qp(mag_dist_rejection=False)), ss, tr)
    _, head2, _ = errors_deg(q2, q_ns)
    assert head2[dist].max() > 2 * head[dist].max()


def test_magnetometer_at_a_lower_rate(tmp_path):
    ss, q_ns, tr, _ = simulate(tmp_path, "oscillation_z", 20.0, seed=6)
    q, _ = run(A.QuatFilter(qp()), ss, tr, mag_every=4)      # 20 Hz chip magnetometer -> 5 Hz
    tot, _, _ = errors_deg(q, q_ns)
    assert rms(tot[500:]) < 2.0


def test_6d_heading_drifts_slowly_without_magnetometer(tmp_path):
    ss, q_ns, tr, _ = simulate(tmp_path, "oscillation_z", 20.0, seed=1)
    q, _ = run(A.QuatFilter(qp()), ss, tr, use_mag=False)
    _, head, inc = errors_deg(q, q_ns)
    assert rms(inc[300:]) < 0.7
    assert head.max() - head.min() < 3.0          # constant offset (unobservable), little drift


def test_state_is_restorable_and_batch_equals_loop(tmp_path):
    ss, _, tr, _ = simulate(tmp_path, "oscillation_z", 8.0, seed=2)
    g = [s.gyr_rads for s in ss]
    a = [s.acc_mps2 for s in ss]
    m = [s.mag_ut for s in ss]
    e1 = A.QuatFilter()
    q_loop = []
    for i in range(len(g)):
        e1.update(g[i], a[i], m[i], 0.01)
        q_loop.append(e1.quat)
    e2 = A.QuatFilter()
    q_batch, _ = A.run_batch(e2, g, a, m, 0.01)
    assert q_batch == q_loop
    e3 = A.QuatFilter()
    half = len(g) // 2
    A.run_batch(e3, g[:half], a[:half], m[:half], 0.01)
    saved = e3.state
    rest1, _ = A.run_batch(e3, g[half:], a[half:], m[half:], 0.01)
    e3.state = saved
    rest2, _ = A.run_batch(e3, g[half:], a[half:], m[half:], 0.01)
    assert rest1 == rest2 == q_loop[half:]


def test_rest_flag_follows_motion(tmp_path):
    ss, _, tr, _ = simulate(tmp_path, "oscillation_z", 12.0, seed=1)
    est = A.QuatFilter()
    flags = []
    for s in ss:
        est.update(s.gyr_rads, s.acc_mps2, None, 0.01)
        flags.append(est.rest)
    w = np.linalg.norm(tr["gyr_body_rads"], axis=1)
    flags = np.array(flags)
    assert not flags[w > math.radians(10)].any()
    assert flags.any()


def test_chip_method_uses_the_chip_quaternion(tmp_path):
    ss, q_ns, tr, _ = simulate(tmp_path, "oscillation_z", 10.0, seed=1, full=True)
    assert ss[0].quat is not None
    est = A.make_estimator("chip")
    out = []
    for s in ss:
        if s.quat is not None:
            est.update_quat(s.quat, s.gyr_rads, s.acc_mps2, 0.01)
        else:
            est.update(s.gyr_rads, s.acc_mps2, None, 0.01)
        out.append(est.quat)
    tot, _, inc = errors_deg(np.array(out), q_ns)
    # the simulated chip has a slow error of ≈0.3° tilt and ≈1.5° heading
    assert tot.max() < 3.0 and inc.max() < 1.0


def test_acceleration_gate_is_bounded_in_time():
    # a gate that never re-opens would freeze the inclination: after acc_reject_max_s it accepts again
    est = A.QuatFilter(A.QuatParams(acc_reject_mps2=1.0, acc_reject_max_s=1.0))
    for _ in range(100):
        est.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.81), None, 0.01)
    tilt = (0.0, 9.81 * math.sin(0.2) * 1.3, -9.81 * math.cos(0.2) * 1.3)     # 1.3 g, tilted 0.2 rad
    for _ in range(1500):
        est.update((0.0, 0.0, 0.0), tilt, None, 0.01)
    roll = A.quat_to_euler_zyx(est.quat)[0]
    assert abs(abs(roll) - 0.2) < 0.02


# ------------------------------------------------------------------------------------------ restart

def _hold(est, q_nb, n: int, dt: float = 0.01, mag: bool = True) -> None:
    """``n`` noiseless samples of a body at rest in attitude ``q_nb`` (field 20 µT north, 45 µT down)."""
    qc = (q_nb[0], -q_nb[1], -q_nb[2], -q_nb[3])
    f = A.quat_rotate(qc, (0.0, 0.0, -A.G0_MPS2))
    m = A.quat_rotate(qc, (20.0, 0.0, 45.0))
    for _ in range(n):
        est.update((0.0, 0.0, 0.0), f, m if mag else None, dt)


def _turned() -> tuple[float, float, float, float]:
    """Rolled 40°, then yawed 90° (body -> NED)."""
    roll = (math.cos(math.radians(20.0)), math.sin(math.radians(20.0)), 0.0, 0.0)
    yaw = (math.cos(math.radians(45.0)), 0.0, 0.0, math.sin(math.radians(45.0)))
    return A.quat_mul(yaw, roll)


def test_a_restart_re_levels_at_once_restarts_the_heading_average_and_keeps_the_bias():
    """The body turned during a silence of the input: without a restart the filter goes on from the stale
    attitude (40° off in inclination after the next sample); after ``restart()`` the next sample re-levels
    (heading kept), the next magnetometer update sets the heading, and the gyro bias is the one before."""
    q1 = _turned()
    stale = A.QuatFilter(A.QuatParams())
    _hold(stale, (1.0, 0.0, 0.0, 0.0), 300)
    _hold(stale, q1, 1)
    assert errors_deg(np.array([stale.quat]), np.array([q1]))[2][0] > 35.0
    est = A.QuatFilter(A.QuatParams())
    _hold(est, (1.0, 0.0, 0.0, 0.0), 300)
    est.s.bias = [0.002, -0.001, 0.0005]             # an estimate the restart must keep
    b0 = est.gyr_bias_rads
    est.restart()
    assert est.reset_count == 1
    _hold(est, q1, 1)
    tot, head, inc = errors_deg(np.array([est.quat]), np.array([q1]))
    assert inc[0] < 0.01 and head[0] > 80.0          # levelled; the heading waits for the magnetometer
    _hold(est, q1, 3)                                # the slow loop (20 ms) with its magnetometer sample
    tot, head, inc = errors_deg(np.array([est.quat]), np.array([q1]))
    assert tot[0] < 0.5, tot
    assert est.gyr_bias_rads == b0


def test_after_a_restart_the_heading_follows_the_tilt_as_it_converges():
    """A restart in a manoeuvre: the first second accelerates east at 3 m/s², so the restart's short mean
    tilts 17° about north, and the tilt-compensated magnetometer's heading is then 33° off (dip 66°: about
    tan(dip) times the roll error). The heading's fast start takes the heading of the mean field seen at
    the current tilt: it follows the inclination as the inclination converges at rest (measured: 13.0° at
    a 5.8° tilt after 3 s, 0.38° after 11 s). The mean of the per-sample headings kept the first second's
    error and lost it over τ_mag (20 s): 24.6° after 3 s, 10.5° after 11 s."""
    def feed(est, q, n, acc_ned=(0.0, 0.0, 0.0)):
        qc = (q[0], -q[1], -q[2], -q[3])
        f = A.quat_rotate(qc, (acc_ned[0], acc_ned[1], acc_ned[2] - A.G0_MPS2))
        m = A.quat_rotate(qc, (20.0, 0.0, 45.0))
        for i in range(n):
            est.update((0.0, 0.0, 0.0), f, m if i % 5 == 0 else None, 0.01)    # magnetometer at 20 Hz
    yaw = (math.cos(math.radians(45.0)), 0.0, 0.0, math.sin(math.radians(45.0)))
    est = A.QuatFilter(A.QuatParams())
    feed(est, (1.0, 0.0, 0.0, 0.0), 300)
    est.restart()
    feed(est, yaw, 100, (0.0, 3.0, 0.0))
    feed(est, yaw, 200)
    _, head, inc = errors_deg(np.array([est.quat]), np.array([yaw]))
    assert inc[0] > 3.0 and head[0] < 2.5 * inc[0], (head[0], inc[0])
    feed(est, yaw, 800)
    _, head, inc = errors_deg(np.array([est.quat]), np.array([yaw]))
    assert inc[0] < 0.3 and head[0] < 1.0, (head[0], inc[0])
    assert est.s.mag_fast_e is not None           # (the fast start still on: its mean is what the heading is)


def test_a_start_in_a_manoeuvre_is_a_restart_without_a_prior():
    """The service restarted in flight (systemd after a crash) starts on a manoeuvre: the first second
    accelerates east at 3 m/s², then the body flies on at that speed, vibrating (no rest: the stationary
    alignment never comes). Started as a restart with no prior, the inclination is the running mean of the
    specific force, which holds Δv / T, and the heading that of the mean field at the current tilt
    (measured: 1.75° of inclination and 3.95° of heading after 10 s). Started as before, on the first
    sample's tilt with the low-pass at steady state, the first second's 17° faded over τ_acc and the heading
    kept the mean of the tilted samples' own: 7.76° and 26.9°."""
    yaw = (math.cos(math.radians(45.0)), 0.0, 0.0, math.sin(math.radians(45.0)))
    qc = (yaw[0], -yaw[1], -yaw[2], -yaw[3])
    m = A.quat_rotate(qc, (20.0, 0.0, 45.0))
    est = A.QuatFilter(A.QuatParams(tau_acc_s=10.0))
    for i in range(1000):
        f = A.quat_rotate(qc, (0.0, 3.0 if i < 100 else 0.0, -A.G0_MPS2))
        vib = 0.8 if i % 2 else -0.8                     # along body z: no tilt, but no rest either
        est.update((0.0, 0.0, 0.0), (f[0], f[1], f[2] + vib), m if i % 5 == 0 else None, 0.01)
        assert not est.s.rest
    _, head, inc = errors_deg(np.array([est.quat]), np.array([yaw]))
    assert inc[0] < 2.5 and head[0] < 6.0, (head[0], inc[0])


def test_a_start_at_rest_ends_the_running_means_at_the_stationary_alignment():
    """On the ground the stationary alignment levels the filter from the rest low-pass: the start's running
    means (a restart's) end there, the low-pass goes on from the rest's level, and the heading's fast start
    goes on as the mean of each sample's own heading from the field mean's, at the aligned tilt."""
    q1 = _turned()
    est = A.QuatFilter(A.QuatParams(tau_acc_s=10.0))
    _hold(est, q1, 1)
    assert est.s.fast and est.s.mag_fast_e == [] and not est.s.aligned
    _hold(est, q1, 300)
    assert est.s.aligned and not est.s.fast and est.s.mag_fast_e is None and est.s.mag_k_init > 0.0
    tot, head, inc = errors_deg(np.array([est.quat]), np.array([q1]))
    assert tot[0] < 0.05, (tot[0], head[0], inc[0])


def test_a_bridge_turns_the_attitude_through_a_gap_by_the_mean_rate_less_the_bias():
    """bridge(ω̄, dt): q6 turns by (ω̄ − b)·dt about the input axes (here 30 °/s about x for 0.2 s: 6° of
    roll, the bias 0.5 °/s of it removed); the variance of the bridge's error, from the spread of the rates
    either side (|Δω|·dt / 2 = 2° about x: inclination), is in att_var and falls as the filter corrects the
    inclination (e^(-2t/τ_acc)); a spread about the vertical goes to the heading."""
    est = A.QuatFilter(A.QuatParams(tau_acc_s=3.0))
    _hold(est, (1.0, 0.0, 0.0, 0.0), 300)
    est.s.bias = [math.radians(0.5), 0.0, 0.0]
    q0, v0 = est.quat, est.att_var
    est.bridge((math.radians(30.0), 0.0, 0.0), 0.2, (math.radians(20.0), 0.0, 0.0))
    roll = math.degrees(A.quat_to_euler_zyx(est.quat)[0] - A.quat_to_euler_zyx(q0)[0])
    assert abs(roll - 5.9) < 1e-6, roll
    v = est.att_var
    assert abs(math.degrees(math.sqrt(v[0] + v[1] - v0[0] - v0[1])) - 2.0) < 1e-6    # (both halves: 2°)
    assert abs(v[2] - v0[2]) < 1e-12
    q_b = A.quat_mul(q0, (math.cos(math.radians(2.95)), math.sin(math.radians(2.95)), 0.0, 0.0))
    _hold(est, q_b, 300, mag=False)                 # 3 s = τ_acc: e^-2 of the bridge's variance left
    v3 = est.att_var
    assert abs((v3[0] - v0[0]) / (v[0] - v0[0]) - math.exp(-2.0)) < 0.02, v3
    est.bridge((0.0, 0.0, 0.0), 0.2, (0.0, 0.0, math.radians(20.0)))
    assert est.att_var[2] - v3[2] > math.radians(1.9) ** 2 > 0.0


def test_in_a_restart_the_stale_attitude_counts_as_prior_s_of_samples():
    """restart(prior_s = 1 s): the stale vertical weighs as 1 s of samples in the running mean, so 1 s
    after the restart the inclination error is half the turn's 40° (20.0° here); once the mean spans
    tau_acc_s (3 s) the low-pass takes over and the error keeps falling."""
    q1 = _turned()
    est = A.QuatFilter(A.QuatParams())
    _hold(est, (1.0, 0.0, 0.0, 0.0), 300, mag=False)
    est.restart(1.0)
    _hold(est, q1, 100, mag=False)
    inc = errors_deg(np.array([est.quat]), np.array([q1]))[2][0]
    assert 17.0 < inc < 23.0, inc
    assert est.s.fast
    _hold(est, q1, 200, mag=False)
    assert not est.s.fast
    inc3 = errors_deg(np.array([est.quat]), np.array([q1]))[2][0]
    _hold(est, q1, 600, mag=False)
    inc9 = errors_deg(np.array([est.quat]), np.array([q1]))[2][0]
    assert inc3 < 14.0 and inc9 < 1.0, (inc3, inc9)       # measured 11.9° and 0.04°
