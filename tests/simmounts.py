"""The simulated board's mountings as the core's MountConfig, and a session through the service's pipeline
(helpers shared by the tests).

``sim_mounts(sim)`` gives each chip's rotation and lever arm; with ``truth`` (``sim.truth()``) also its
true magnetometer calibration (hard iron, inverse soft iron), as after ``vimu-mav calibrate``.
bench/fusion_gain.py has the same for the benchmarks (``mounts_from_sim``). ``run_pipeline`` pushes
decoded board events through :class:`vimu_mav.pipeline.Pipeline` on those mounts.
"""
from __future__ import annotations

import numpy as np

from vimu_mav.align import MountConfig
from vimu_mav.fusion import FusionParams
from vimu_mav.pipeline import Pipeline, PipelineConfig
from vimu_mav.sim import BoardSim


def sim_mounts(sim: BoardSim, truth: dict | None = None) -> tuple[MountConfig, ...]:
    out = []
    for k, (R, arm) in enumerate(sim.mounts):
        lever = tuple(float(x) for x in arm)
        if truth is None:
            out.append(MountConfig(rotation=R.tolist(), lever_arm_m=lever))
        else:
            out.append(MountConfig(rotation=R.tolist(), lever_arm_m=lever,
                                   mag_offset_ut=tuple(float(x) for x in truth["hard_iron_ut"][k]),
                                   mag_matrix=np.linalg.inv(truth["soft_iron"][k]).tolist()))
    return tuple(out)


def run_pipeline(sim: BoardSim, events, truth: dict | None = None, params: FusionParams | None = None,
                 on_epoch=None):
    """``events`` (decoded from ``sim``) through the service's pipeline on the board's true mounts and
    magnetometer calibrations; ``on_epoch(pipeline, epoch)`` is called as each epoch comes out. Returns
    the pipeline, its epochs and the fusion's events (``Pipeline.fusion_log``)."""
    p = Pipeline(PipelineConfig(mounts=sim_mounts(sim, truth if truth is not None else sim.truth()),
                                fusion=params or FusionParams()))
    p.fusion_log = log = []
    eps = []
    for ev in events:
        for e in p.step(ev):
            eps.append(e)
            if on_epoch is not None:
                on_epoch(p, e)
    return p, eps, log
