"""The pure core on simulator data: methods, slots of disabled IMUs, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vimu_mav.align import MountConfig
from vimu_mav.config import ImuConfig, load_config
from vimu_mav.pipeline import Pipeline, PipelineConfig, pipeline_epochs
from vimu_mav.protocol import decode_all
from vimu_mav.session import pipeline_config
from vimu_mav.sim import BoardSim, SimConfig


def _run(scenario: str, method: str, full: bool = False, seed: int = 3, duration: float = 30.0):
    sim = BoardSim(SimConfig(scenario=scenario, duration_s=duration, seed=seed, full=full))
    events, counters = decode_all(b"".join(b for _, b in sim.wire()))
    assert counters.errors == 0
    mounts = tuple(MountConfig(rotation=R.tolist(), lever_arm_m=tuple(arm)) for R, arm in sim.mounts)
    eps = pipeline_epochs(events, PipelineConfig(mounts=mounts, estimator=method))
    return eps, sim.truth()


def _attitude_errors_deg(eps, truth, settle_s: float = 5.0):
    t = np.array([e.t_us for e in eps])
    q = np.array([e.nav.q_nb for e in eps])
    k = np.searchsorted(truth["t_us"], t).clip(0, len(truth["t_us"]) - 1)
    qt = truth["q_nb"][k]
    w = np.abs(np.sum(q * qt, axis=1)).clip(0.0, 1.0)      # |q_est · q_true| = cos(angle / 2)
    ang = np.degrees(2.0 * np.arccos(w))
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
