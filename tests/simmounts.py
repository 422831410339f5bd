"""The simulated board's mountings as the core's MountConfig (a helper shared by the tests).

``sim_mounts(sim)`` gives each chip's rotation and lever arm; with ``truth`` (``sim.truth()``) also its
true magnetometer calibration (hard iron, inverse soft iron), as after ``vimu-mav calibrate``.
bench/fusion_gain.py has the same for the benchmarks (``mounts_from_sim``).
"""
from __future__ import annotations

import numpy as np

from vimu_mav.align import MountConfig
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
