"""Two-IMU gyro attribution with magnetometers that carry no calibration (as the service runs when none
is configured): the hard-iron offsets make the field direction a wrong reference under rotation, and it
must never attribute a gyro fault to the healthy IMU (regression: seed 1, a 0.35 °/s² ramp per axis on
IMU 0 made the healthy IMU 1 "the culprit" and the fused inclination error grew to ~80°; seed 3, a
5 °/s step during the tail of a braking manoeuvre: the gravity anchor held the residual deceleration)."""
from __future__ import annotations

import numpy as np
import pytest

from vimu_mav.config import load_config
from vimu_mav.protocol import decode_all
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.samples import FaultReason, Health, ImuSample
from vimu_mav.sim import BoardSim, SimConfig

from simmounts import sim_mounts

T_FAULT_S = 15.0


def _down(q: np.ndarray) -> np.ndarray:
    """NED down axis in body FRD for quaternions q_nb (rows, w x y z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=1)


def run_uncalibrated(imu: int, seed: int = 1, fault: str = "gyro_bias_ramp:{t0:g}:40:0.35"):
    """The flight profile with ``fault`` (a simulator fault spec after the IMU, onset ``t0``) on ``imu``
    from 15 s (default: the ramp), through the Pipeline whose mounts carry no magnetometer calibration.
    Returns (epoch times s, inclination error deg, per-epoch health)."""
    cfg = SimConfig(scenario="flight", duration_s=40.0, seed=seed, n_imu=2,
                    faults=(f"{imu}:" + fault.format(t0=T_FAULT_S),))
    sim = BoardSim(cfg)
    events, _ = decode_all(b"".join(w for _, w in sim.wire()))
    truth = sim.truth()
    mounts = sim_mounts(sim)
    est = load_config(None).estimator             # the service's estimator settings (tau_acc_s 10 s)
    pipe = Pipeline(PipelineConfig(mounts=mounts, estimator=est.method, estimator_params=est.params))
    ts, qs, health = [], [], []
    for ev in (e for e in events if isinstance(e, ImuSample)):
        for ep in pipe.step(ev):
            ts.append(ep.t_us * 1e-6)
            qs.append(ep.nav.q_nb)
            health.append(ep.virtual.health)
    t = np.array(ts)
    i = np.clip(np.searchsorted(truth["t_us"], t * 1e6, "right") - 1, 0, len(truth["t_us"]) - 1)
    inc = np.degrees(np.arccos(np.clip(np.sum(_down(np.array(qs)) * _down(truth["q_nb"][i]), axis=1), -1, 1)))
    return t, inc, health


@pytest.mark.parametrize("imu", [0, 1])
def test_uncalibrated_mags_never_attribute_a_gyro_ramp_to_the_healthy_imu(imu):
    t, inc, health = run_uncalibrated(imu)
    healthy = 1 - imu
    # the healthy IMU is never excluded as the culprit (an unresolved hold-out is flagged, not attributed)
    blamed = _blamed(t, health, healthy)
    assert not blamed, f"healthy IMU{healthy + 1} excluded as the culprit from t={blamed[0]:.2f} s"
    # ... and is in use at the end, while the faulty one (its bias 15 °/s by then) is out
    assert health[-1][healthy].weight > 0.99 and health[-1][imu].state == Health.EXCLUDED
    # the fused inclination stays bounded against truth (the old attribution let it reach ~80°)
    m = t >= 5.0
    rmse = float(np.sqrt(np.mean(inc[m] ** 2)))
    assert rmse < 3.0 and inc[m].max() < 10.0, (rmse, inc[m].max())


def _blamed(t, health, healthy: int) -> list[float]:
    return [t[j] for j, h in enumerate(health)
            if h[healthy].state == Health.EXCLUDED and not h[healthy].reasons & FaultReason.UNRESOLVED]


@pytest.mark.parametrize("imu", [0, 1])
def test_a_gyro_step_at_the_end_of_a_manoeuvre_is_not_attributed_to_the_healthy_imu(imu):
    """Seed 3: the 5 °/s step (2.89 °/s per sensor axis) comes while the vehicle brakes from 5 m/s².
    The gravity reference must not be anchored on the braking's tail: |f| is within 0.3 m/s² of g while
    0.3-2 m/s² of deceleration are still in the low-passed accelerometers, the healthy IMU's term then
    holds that anchor error, and the faulty one's drift crossed it (both runs blamed the healthy IMU at
    17.5 s before FusionParams.attr_calm_hold_s)."""
    t, _, health = run_uncalibrated(imu, seed=3, fault="gyro_bias_step:{t0:g}:30:2.88675")
    blamed = _blamed(t, health, 1 - imu)
    assert not blamed, f"healthy IMU{2 - imu} excluded as the culprit from t={blamed[0]:.2f} s"
    j = int(np.searchsorted(t, 29.9))
    assert health[j][imu].state == Health.EXCLUDED and health[j][1 - imu].weight > 0.99


def test_without_a_credible_reference_the_hold_goes_to_the_imu_gravity_favours_along_the_disagreement():
    """Seed 0, a 5 °/s step on IMU 1 (index 0) in a manoeuvre: the field carries no calibration and the
    accelerometers a linear acceleration of about 0.17 rad across the disagreement, so nothing can
    attribute the fault, and the unresolved split must hold one IMU alone. Along the disagreement the
    faulty IMU's propagated gravity stood 0.07 rad from its accelerometer, the healthy one's 0.008 rad:
    the healthy IMU is held (by the lower index, as before, the faulty one was, until 16.8 s)."""
    t, _, health = run_uncalibrated(0, seed=0, fault="gyro_bias_step:{t0:g}:30:2.88675")
    out = [(t[j], k) for j, h in enumerate(health) for k in (0, 1) if h[k].state == Health.EXCLUDED]
    assert out and out[0][1] == 0, out[:1]
    assert not [x for x in out if x[1] == 1]
