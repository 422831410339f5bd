"""The paper's pipeline, equation by equation against hand-computed values, then on simulator truth."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav import ahrs as A
from vimu_mav import calib as C
from vimu_mav import protocol, rotations as R, sim
from vimu_mav.samples import ImuSample

D = math.radians


def test_eq1_hard_iron_minmax_hand_values():
    m = np.array([[10.0, -4.0, 30.0], [2.0, 6.0, 50.0], [6.0, 0.0, 40.0]])
    # (max + min) / 2 per axis: (10 + 2)/2, (6 - 4)/2, (50 + 30)/2
    np.testing.assert_allclose(C.hard_iron_minmax(m, check=False), [6.0, 1.0, 40.0])


def test_eq2_3_gravity_low_pass_hand_values():
    # τ = 0.09 s, dt = 0.01 s: α = 0.9; g = 0.9 · 1 + 0.1 · 11 = 2.0
    alpha = 0.09 / (0.09 + 0.01)
    assert alpha == pytest.approx(0.9)
    np.testing.assert_allclose(A.paper_gravity_lp((1.0, 0.0, -1.0), (11.0, 5.0, 9.0), alpha),
                               (2.0, 0.5, 0.0), atol=1e-12)


def test_eq4_linear_acceleration_is_a_minus_g():
    f = A.PaperFilter(A.PaperParams(lp_tau_s=0.09))
    f.update((0.0, 0.0, 0.0), (0.0, 0.0, 9.81), None, 0.01)        # g starts at the first sample
    f.update((0.0, 0.0, 0.0), (1.0, 0.0, 9.81), None, 0.01)        # g_x = 0.9·0 + 0.1·1 = 0.1
    np.testing.assert_allclose(f.lin_acc_mps2, (0.9, 0.0, 0.0), atol=1e-12)


def test_eq5_6_roll_pitch_hand_values():
    assert A.paper_roll_pitch((0.0, 0.0, 1.0)) == pytest.approx((0.0, 0.0))
    r, p = A.paper_roll_pitch((0.0, math.sin(D(30)), math.cos(D(30))))
    assert (r, p) == pytest.approx((D(30), 0.0))
    r, p = A.paper_roll_pitch((-math.sin(D(20)), 0.0, math.cos(D(20))))
    assert (r, p) == pytest.approx((0.0, D(20)))
    # g = (-0.5, 0.5, √½): φ = atan2(0.5, 0.7071) = 35.264°, θ = atan(0.5 / (0.5 sφ + 0.7071 cφ)) = 30°
    r, p = A.paper_roll_pitch((-0.5, 0.5, math.sqrt(0.5)))
    assert math.degrees(r) == pytest.approx(35.2644, abs=1e-4)
    assert math.degrees(p) == pytest.approx(30.0, abs=1e-9)


def test_eq7_tilt_compensated_yaw_hand_values():
    # level: ψ = atan2(-B_y, B_x): (20, -20, 40) µT -> 45°
    assert math.degrees(A.paper_yaw((20.0, -20.0, 40.0), 0.0, 0.0)) == pytest.approx(45.0)
    # tilted: the field seen by a body with (φ, θ, ψ) = (-30°, 20°, 60°) gives back ψ (AN4248 form)
    q = A.quat_from_euler_zyx(D(-30), D(20), D(60))
    qc = (q[0], -q[1], -q[2], -q[3])
    b_body = A.quat_rotate(qc, (20.0, 0.0, 45.0))
    assert math.degrees(A.paper_yaw(b_body, D(-30), D(20))) == pytest.approx(60.0, abs=1e-9)


def test_eq8_complementary_filter_hand_values():
    # γ = 0.9 (0.1 + 1 · 0.01) + 0.1 · 0.2 = 0.119
    assert A.paper_complementary(0.1, 1.0, 0.01, 0.2, 0.9) == pytest.approx(0.119)
    # on the circle: 179° and a reference of -179° meet at ±180°, not at 0°
    g = A.paper_complementary(D(179), 0.0, 0.01, D(-179), 0.5)
    assert abs(abs(math.degrees(g)) - 180.0) < 1e-9


def test_paper_filter_level_and_heading():
    f = A.PaperFilter()
    b = (20.0 * math.cos(D(30)), -20.0 * math.sin(D(30)), 45.0)    # FRD body heading 30°, level
    for _ in range(200):
        f.update((0.0, 0.0, 0.0), (0.0, 0.0, -9.80665), b, 0.01)
    r, p, y = f.euler
    assert (math.degrees(r), math.degrees(p), math.degrees(y)) == pytest.approx((0.0, 0.0, 30.0), abs=1e-6)
    assert f.gyr_bias_rads == (0.0, 0.0, 0.0) and all(math.isnan(v) for v in f.att_var)


def test_raw_gyro_axes_variant_matches_at_level():
    a = A.PaperFilter(A.PaperParams(euler_rates=True))
    b = A.PaperFilter(A.PaperParams(euler_rates=False))
    for _ in range(50):
        for f in (a, b):
            f.update((0.0, 0.0, 0.2), (0.0, 0.0, -9.80665), None, 0.01)
    assert a.euler == pytest.approx(b.euler, abs=1e-9)


def _sim(tmp_path, scenario, duration, seed):
    path = tmp_path / "c.bin"
    sim.write_capture(sim.SimConfig(scenario=scenario, duration_s=duration, seed=seed, n_imu=1), path)
    tr = dict(np.load(sim.truth_path(path)))
    ev, _ = protocol.decode_all(path.read_bytes())
    ss = [e for e in ev if isinstance(e, ImuSample) and e.valid]
    index = {int(t): i for i, t in enumerate(tr["imu_t_us"][:, 0])}
    rows = np.array([index[s.t_us] for s in ss])
    return ss, R.quat_mul(tr["q_nb"][rows], R.quat_from_matrix(tr["mount_R"][0])), tr


def test_paper_filter_on_simulator_static_and_yaw(tmp_path):
    """Measured bounds (seeded simulator) for the paper's method: good when level and still."""
    for scenario, bound_incl, bound_head in (("static", 1.0, 2.0), ("oscillation_z", 2.0, 8.0)):
        ss, q_ns, tr = _sim(tmp_path, scenario, 15.0, 1)
        hard = tuple(tr["hard_iron_ut"][0])
        a_inv = np.linalg.inv(tr["soft_iron"][0])
        f = A.PaperFilter(A.PaperParams(hard_iron_ut=(0.0, 0.0, 0.0)))
        out = []
        for s in ss:
            m = tuple(a_inv @ (np.asarray(s.mag_ut) - hard))
            f.update(s.gyr_rads, s.acc_mps2, m, 0.01)
            out.append(f.quat)
        # the paper's yaw refers to magnetic north: rotate the truth by the declination (4°)
        decl = D(4.0)
        q_mag = R.quat_mul(np.array([math.cos(-decl / 2), 0, 0, math.sin(-decl / 2)]), q_ns)
        e = R.quat_mul(np.array(out), R.quat_conj(q_mag))
        head = np.degrees(2 * np.arctan2(np.abs(e[:, 3]), np.abs(e[:, 0])))
        inc = np.degrees(2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1)))
        k = len(out) // 5
        assert inc[k:].max() < bound_incl, scenario
        assert np.sqrt(np.mean(head[k:] ** 2)) < bound_head, scenario
