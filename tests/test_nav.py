"""ZUPT navigation: equations by hand, then on simulator truth (rest, translation, the 5 cm circle)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav import ahrs as A
from vimu_mav import nav as N
from vimu_mav import protocol, sim
from vimu_mav.samples import ImuSample, NavState

G = N.G0_MPS2
LEVEL = (1.0, 0.0, 0.0, 0.0)


def test_linear_acc_hand_values():
    assert N.linear_acc_ned(LEVEL, (0.0, 0.0, -G)) == pytest.approx((0.0, 0.0, 0.0))
    assert N.linear_acc_ned(LEVEL, (1.0, 0.0, -G)) == pytest.approx((1.0, 0.0, 0.0))
    yaw90 = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))          # body x points east
    assert N.linear_acc_ned(yaw90, (1.0, 0.0, -G)) == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)


def test_moving_std_matches_numpy():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(300, 3)) * [1.0, 2.0, 0.5]
    ms = N.MovingStd(50)
    out = [ms.push(v) for v in x]
    assert math.isinf(out[48])
    for i in (49, 120, 299):
        w = x[i - 49:i + 1]
        assert out[i] == pytest.approx(math.sqrt(w.var(axis=0).sum()), rel=1e-9)


def test_constant_acceleration_integrates_exactly():
    nav = N.Navigator(N.NavParams(zupt_th_mps2=0.0))      # never at rest
    for _ in range(100):
        st = nav.update(0, LEVEL, (1.0, 0.0, -G), 0.01)
    assert st.vel_ned_mps == pytest.approx((1.0, 0.0, 0.0))
    assert st.pos_ned_m == pytest.approx((0.5, 0.0, 0.0))
    assert isinstance(st, NavState) and not st.rest


def test_a_bridged_gap_moves_the_position_at_the_velocity_and_counts_in_the_covariance():
    """Navigator.bridge(G): between ZUPTs the position advances by v·G (1 m/s for 0.3 s: 0.3 m), the
    velocity is kept and the covariance grows as if the gap had been integrated; at rest nothing moves."""
    def moving():
        nav = N.Navigator(N.NavParams(zupt_th_mps2=0.0))  # never at rest
        for _ in range(100):
            st = nav.update(0, LEVEL, (1.0, 0.0, -G), 0.01)
        return nav, st
    nav, st = moving()
    nav.bridge(0.3)
    after = nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    ref, _ = moving()
    for _ in range(30):
        ref.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    cont = ref.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    assert after.pos_ned_m[0] == pytest.approx(st.pos_ned_m[0] + 0.3 + 0.01, abs=1e-9)
    assert after.pos_ned_m == pytest.approx(cont.pos_ned_m, abs=1e-9)   # = the gap at constant velocity
    assert after.vel_ned_mps == pytest.approx((1.0, 0.0, 0.0))
    assert after.pos_var[0] == pytest.approx(cont.pos_var[0], rel=1e-6) and after.pos_var[0] > st.pos_var[0]
    rest = N.Navigator(N.NavParams(window_s=0.1, zupt_min_s=0.1))
    for _ in range(40):
        st = rest.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    assert st.rest
    rest.bridge(0.3)
    assert rest.update(0, LEVEL, (0.0, 0.0, -G), 0.01).pos_ned_m == st.pos_ned_m


def test_zupt_sets_velocity_to_zero_and_corrects_a_linear_drift():
    """A constant acceleration error b over τ: the ZUPT finds v = bτ and removes the drift v·τ/2."""
    out = {}
    for corr in (True, False):
        nav = N.Navigator(N.NavParams(window_s=0.1, zupt_min_s=0.1, learn_at_rest=False,
                                      zupt_pos_correction=corr))
        rng = np.random.default_rng(0)
        for _ in range(50):
            nav.update(0, LEVEL, (0.0, 0.0, -G + 1e-4 * rng.normal()), 0.01)
        assert nav.rest and nav.zupt_count == 1
        for i in range(1000):                  # 10 s: ±0.5 m/s² jitter (zero mean) + 0.05 m/s² error
            nav.update(0, LEVEL, (0.05 + 0.5 * (-1) ** i, 0.0, -G), 0.01)
        assert nav.vel[0] == pytest.approx(0.5, abs=0.01)
        while not nav.rest:
            v, tau, p = nav.vel[0], nav._tau_s, nav.pos[0]
            st = nav.update(0, LEVEL, (0.0, 0.0, -G + 1e-4 * rng.normal()), 0.01)
        assert st.vel_ned_mps == (0.0, 0.0, 0.0) and st.zupt_count == 2
        out[corr] = (nav.pos[0], p, v, tau)
    (p_c, p_before, v, tau), (p_u, _, _, _) = out[True], out[False]
    assert p_u == pytest.approx(p_before) and p_u > 2.0             # 0.05·10²/2 + the detection delay
    assert p_c == pytest.approx(p_before - 0.5 * v * tau, rel=1e-6)
    assert abs(p_c) < 0.1


def test_covariance_grows_between_zupts_and_velocity_resets():
    nav = N.Navigator(N.NavParams(window_s=0.1, zupt_min_s=0.1))
    for _ in range(40):
        st = nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    v_rest = st.vel_var[0]
    pv = [st.pos_var[0]]
    for i in range(300):
        st = nav.update(0, LEVEL, ((-1) ** i * 1.0, 0.0, -G), 0.01)
        pv.append(st.pos_var[0])
    assert np.all(np.diff(pv) >= 0) and pv[-1] > 100 * max(pv[0], 1e-12)
    assert st.vel_var[0] > v_rest
    for _ in range(40):
        st = nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01)
    assert st.vel_var[0] == pytest.approx(v_rest) and st.pos_var[0] >= pv[-1]


def test_reset_counter_counts_navigator_and_estimator_resets():
    nav = N.Navigator()
    st = nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01, est_reset_count=2)
    assert st.reset_counter == 2
    nav.reset()
    st = nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01, est_reset_count=2)
    assert st.reset_counter == 3 and st.zupt_count == 0


# ------------------------------------------------------------------------------------------ simulator

def run_sim(tmp_path, scenario, duration_s, seed=1):
    path = tmp_path / f"{scenario}.bin"
    sim.write_capture(sim.SimConfig(scenario=scenario, duration_s=duration_s, seed=seed, n_imu=1), path)
    tr = dict(np.load(sim.truth_path(path)))
    ev, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in ev if isinstance(e, ImuSample) and e.valid]
    index = {int(t): i for i, t in enumerate(tr["imu_t_us"][:, 0])}
    rows = np.array([index[s.t_us] for s in ss])
    # repeated acc/gyr reads (board poll vs chip clock) are skipped; each fresh one is one chip period
    rep = [False] + [b.raw.acc == a.raw.acc and b.raw.gyr == a.raw.gyr for a, b in zip(ss, ss[1:])]
    t_fresh = [s.t_us for s, r in zip(ss, rep) if not r]
    dt = (t_fresh[-1] - t_fresh[0]) * 1e-6 / (len(t_fresh) - 1)
    a_inv, h = np.linalg.inv(tr["soft_iron"][0]), tr["hard_iron_ut"][0]
    est = A.QuatFilter(A.QuatParams(mag_declination_rad=math.radians(4.0)))
    nav = N.Navigator()
    pos, var, rest = [], [], []
    st = None
    for s, r in zip(ss, rep):
        if not r or st is None:
            m = tuple(a_inv @ (np.asarray(s.mag_ut) - h)) if s.mag_new else None
            est.update(s.gyr_rads, s.acc_mps2, m, dt)
            st = nav.update(s.t_us, est.quat, s.acc_mps2, dt, s.gyr_rads, est.att_var, est.reset_count,
                            est.gyr_bias_rads)
        pos.append(st.pos_ned_m)
        var.append(st.pos_var)
        rest.append(st.rest)
    pos = np.array(pos)
    truth = tr["pos_ned_m"][rows]
    err = (pos - pos[0]) - (truth - truth[0])
    return err, np.array(var), np.array(rest), nav


def test_static_stays_put(tmp_path):
    err, var, rest, nav = run_sim(tmp_path, "static", 8.0)
    assert nav.zupt_count == 1 and rest[-300:].all()
    assert np.abs(err).max() < 0.02


def test_shuttle_translation_error_bound(tmp_path):
    """Two fast ±0.15 m shuttles with rests (paper Fig. 7): measured max error 0.30 m (seed 1)."""
    err, var, rest, nav = run_sim(tmp_path, "shuttle_x", 20.0)
    assert nav.zupt_count >= 2
    assert np.linalg.norm(err, axis=1).max() < 0.6
    assert np.abs(err[-1]).max() < 0.3


def test_circle_error_is_within_the_reported_covariance(tmp_path):
    """The 5 cm circle (paper Fig. 8): 14 s of free integration between ZUPTs. Measured errors are metres
    (tilt errors of a few tenths of a degree integrated twice); the claim tested is honesty: the error
    stays inside 3 σ of the reported position covariance."""
    err, var, rest, nav = run_sim(tmp_path, "circle", 20.0)
    sig = np.sqrt(var)
    assert nav.zupt_count >= 2
    assert np.all(np.abs(err[:, :2]) <= 3.0 * sig[:, :2] + 0.01)
    assert np.linalg.norm(err[-1, :2]) < 2.0                      # after the final ZUPT correction


def _moving_std_reference(xs, n):
    """The running-sum σ as first written (lists updated in place, re-summed every n pushes with sum())."""
    buf, s, s2, out, k = [], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [], 0
    for v in xs:
        x, y, z = (float(c) for c in v)
        buf.append((x, y, z))
        for i, c in enumerate((x, y, z)):
            s[i] += c
            s2[i] += c * c
        if len(buf) > n:
            old = buf.pop(0)
            for i in range(3):
                s[i] -= old[i]
                s2[i] -= old[i] * old[i]
        k += 1
        if k >= n:
            k = 0
            for i in range(3):
                s[i] = sum(b[i] for b in buf)
                s2[i] = sum(b[i] * b[i] for b in buf)
        m = len(buf)
        if m < n:
            out.append(math.inf)
            continue
        var = [s2[i] / m - (s[i] / m) ** 2 for i in range(3)]
        out.append(math.sqrt(sum(v if v > 0.0 else 0.0 for v in var)))
    return out


def test_moving_std_is_bit_identical_to_the_plain_running_sums():
    """The O(1) σ keeps its sums in locals and re-sums column-wise: the same floats as the plain running
    sums, to the bit, across re-sums (every n pushes), on an offset signal where cancellation is large."""
    rng = np.random.default_rng(11)
    x = rng.normal(size=(700, 3)) * [0.05, 0.3, 2.0] + [0.1, -0.2, -9.81]
    x[5] = (-0.0, 0.0, -9.81)
    for n in (2, 7, 200):
        ms = N.MovingStd(n)
        got = [ms.push(tuple(v)) for v in x]
        assert got == _moving_std_reference(x, n)


def test_navstate_covariance_is_the_closed_form_of_the_module_docstring():
    """Between ZUPTs (τ since the rest): var_v = σ_v0² + σ_b² τ² + q τ, var_p = var_p0 + σ_v0² τ² + σ_b² τ⁴/4
    + q τ³/3, with q = σ_n² dt and σ_b² = g² (var_roll + var_pitch)/2 + σ_bias² horizontally."""
    p = N.NavParams(window_s=0.1, zupt_min_s=0.1)
    nav = N.Navigator(p)
    att_var = (1e-5, 3e-5, 1e-3)
    for _ in range(40):
        nav.update(0, LEVEL, (0.0, 0.0, -G), 0.01, att_var=att_var)
    assert nav.rest
    p0 = nav._pos_var0
    for i in range(150):
        st = nav.update(0, LEVEL, ((-1) ** i * 1.0, 0.0, -G), 0.01, att_var=att_var)
    tau, v0, g = 150 * 0.01, p.zupt_vel_sigma_mps ** 2, nav.g_mps2
    q = p.acc_noise_mps2 ** 2 * 0.01
    sb_h = g ** 2 * 0.5 * (att_var[0] + att_var[1]) + p.acc_bias_mps2 ** 2
    sb_v = p.acc_bias_mps2 ** 2
    assert st.vel_var == pytest.approx((v0 + sb_h * tau ** 2 + q * tau,) * 2 + (v0 + sb_v * tau ** 2 + q * tau,),
                                       rel=1e-9)
    exp_p = [p0[i] + v0 * tau ** 2 + sb * tau ** 4 / 4 + q * tau ** 3 / 3 for i, sb in enumerate((sb_h, sb_h, sb_v))]
    assert st.pos_var == pytest.approx(exp_p, rel=1e-9)
    # without an attitude variance the tilt σ of the parameters is used
    st = nav.update(0, LEVEL, (1.0, 0.0, -G), 0.01)
    tau += 0.01
    sb_h = (g * p.tilt_sigma_rad) ** 2 + p.acc_bias_mps2 ** 2
    assert all(math.isnan(x) for x in st.att_var)
    assert st.vel_var[0] == pytest.approx(v0 + sb_h * tau ** 2 + q * tau, rel=1e-9)
