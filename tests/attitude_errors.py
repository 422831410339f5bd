"""Attitude error angles against the simulator's truth (a helper shared by the tests)."""
from __future__ import annotations

import numpy as np


def angles_deg(q: np.ndarray, qt: np.ndarray, inclination: bool) -> np.ndarray:
    """Per row, the angle of q ⊗ q_true* (deg): the total, or the inclination only."""
    if inclination:     # BROAD's metric on q_est ⊗ q_true*: 2·acos(√(w² + z²)), heading left out
        w = np.sum(q * qt, axis=1)
        z = -q[:, 0] * qt[:, 3] - q[:, 1] * qt[:, 2] + q[:, 2] * qt[:, 1] + q[:, 3] * qt[:, 0]
        return np.degrees(2.0 * np.arccos(np.sqrt(w * w + z * z).clip(0.0, 1.0)))
    w = np.abs(np.sum(q * qt, axis=1)).clip(0.0, 1.0)  # |q_est · q_true| = cos(angle / 2)
    return np.degrees(2.0 * np.arccos(w))
