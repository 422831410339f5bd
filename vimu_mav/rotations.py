"""Quaternion and rotation helpers shared by the whole package (numpy, no I/O).

Conventions (see :mod:`vimu_mav.samples`): quaternions are ``(w, x, y, z)``, scalar first, Hamilton
product; ``q_ab`` maps frame b to frame a: ``v_a = q_ab ⊗ v_b ⊗ q_ab*`` (= ``quat_to_matrix(q_ab) @ v_b``).
Euler angles are the aerospace ZYX sequence (yaw about z, then pitch about the new y, then roll about the
new x): ``R = Rz(yaw) · Ry(pitch) · Rx(roll)``, in radians.

Every function takes a single quaternion/vector (shape ``(4,)`` / ``(3,)``) or a stack ``(N, 4)`` /
``(N, 3)`` and broadcasts where that is cheap.

Mounting rotations use ArduPilot's ``enum Rotation`` names (``libraries/AP_Math/rotations.h``): a
rotation named ROLL_r_PITCH_p_YAW_y applies roll first, then pitch, then yaw, all about fixed axes, so
``R = Rz(y) · Ry(p) · Rx(r)`` and ``v_rotated = R @ v`` — the same numbers ArduPilot's
``Vector3::rotate()`` computes. Here ``rotation_matrix(spec)`` is read as ``R_bs``: it maps a vector in
the sensor's axes to body FRD, ``v_body = R_bs @ v_sensor``.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

__all__ = [
    "quat_mul", "quat_conj", "quat_rotate", "quat_normalize", "quat_from_rotvec", "quat_to_rotvec",
    "quat_to_matrix", "quat_from_matrix", "quat_to_euler", "quat_from_euler", "quat_slerp",
    "rotation_matrix", "rotation_from_euler_deg", "ROTATION_NAMES", "ROTATION_IDS",
]

ArrayLike = np.ndarray | Sequence[float] | Sequence[Sequence[float]]


def _arr(a: ArrayLike) -> np.ndarray:
    return np.asarray(a, dtype=float)


def quat_mul(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (w, x, y, z) quaternions; broadcasts over leading axes."""
    a = _arr(a)
    b = _arr(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack((aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw), axis=-1)


def quat_conj(q: ArrayLike) -> np.ndarray:
    """Conjugate (the inverse of a unit quaternion)."""
    q = _arr(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q: ArrayLike) -> np.ndarray:
    """Unit quaternion with a non-negative scalar part (a canonical sign)."""
    q = _arr(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("cannot normalise a zero quaternion")
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_rotate(q: ArrayLike, v: ArrayLike) -> np.ndarray:
    """``q ⊗ v ⊗ q*`` for a unit quaternion ``q`` and 3-vector(s) ``v`` (no normalisation done)."""
    q = _arr(q)
    v = _arr(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_rotvec(rv: ArrayLike) -> np.ndarray:
    """Quaternion of the rotation vector ``rv`` (axis · angle, rad): ``exp(rv / 2)``."""
    rv = _arr(rv)
    th = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * th
    # sin(θ/2)/θ, with its Taylor series near 0
    small = th < 1e-6
    k = np.where(small, 0.5 - th * th / 48.0, np.sin(half) / np.where(small, 1.0, th))
    return np.concatenate((np.cos(half), k * rv), axis=-1)


def quat_to_rotvec(q: ArrayLike) -> np.ndarray:
    """Rotation vector (axis · angle, rad, angle in [0, π]) of a unit quaternion: ``2 log(q)``."""
    q = _arr(q)
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = q[..., :1]
    u = q[..., 1:]
    s = np.linalg.norm(u, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, w)
    small = s < 1e-9
    k = np.where(small, 2.0 / np.where(small, np.maximum(w, 1e-300), 1.0), ang / np.where(small, 1.0, s))
    return k * u


def quat_to_matrix(q: ArrayLike) -> np.ndarray:
    """Rotation matrix ``R`` with ``R @ v == quat_rotate(q, v)``; shape (3, 3) or (N, 3, 3)."""
    q = _arr(q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - w * z)
    r[..., 0, 2] = 2 * (x * z + w * y)
    r[..., 1, 0] = 2 * (x * y + w * z)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - w * x)
    r[..., 2, 0] = 2 * (x * z - w * y)
    r[..., 2, 1] = 2 * (y * z + w * x)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_from_matrix(R: ArrayLike) -> np.ndarray:
    """Unit quaternion (w ≥ 0) of a rotation matrix (Shepperd's method, branch per largest diagonal)."""
    R = _arr(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"expected (..., 3, 3), got {R.shape}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack((tr, m00, m11, m22), axis=-1)
    k = np.argmax(cand, axis=-1)
    out = np.empty(R.shape[:-2] + (4,))
    # branch 0: w largest
    s0 = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    q0 = np.stack((0.25 * s0, (R[..., 2, 1] - R[..., 1, 2]) / s0, (R[..., 0, 2] - R[..., 2, 0]) / s0,
                   (R[..., 1, 0] - R[..., 0, 1]) / s0), axis=-1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    q1 = np.stack(((R[..., 2, 1] - R[..., 1, 2]) / s1, 0.25 * s1, (R[..., 0, 1] + R[..., 1, 0]) / s1,
                   (R[..., 0, 2] + R[..., 2, 0]) / s1), axis=-1)
    s2 = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2.0
    q2 = np.stack(((R[..., 0, 2] - R[..., 2, 0]) / s2, (R[..., 0, 1] + R[..., 1, 0]) / s2, 0.25 * s2,
                   (R[..., 1, 2] + R[..., 2, 1]) / s2), axis=-1)
    s3 = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2.0
    q3 = np.stack(((R[..., 1, 0] - R[..., 0, 1]) / s3, (R[..., 0, 2] + R[..., 2, 0]) / s3,
                   (R[..., 1, 2] + R[..., 2, 1]) / s3, 0.25 * s3), axis=-1)
    kk = k[..., None]
    out = np.where(kk == 0, q0, np.where(kk == 1, q1, np.where(kk == 2, q2, q3)))
    return quat_normalize(out)


def quat_to_euler(q: ArrayLike) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """(roll, pitch, yaw) in rad, aerospace ZYX; pitch in [-π/2, π/2], roll and yaw in (-π, π]."""
    q = _arr(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    if q.ndim == 1:
        return float(roll), float(pitch), float(yaw)
    return roll, pitch, yaw


def quat_from_euler(roll: ArrayLike | float, pitch: ArrayLike | float, yaw: ArrayLike | float) -> np.ndarray:
    """Quaternion ``qz(yaw) ⊗ qy(pitch) ⊗ qx(roll)`` (aerospace ZYX), angles in rad."""
    r = 0.5 * _arr(roll)
    p = 0.5 * _arr(pitch)
    y = 0.5 * _arr(yaw)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack((cr * cp * cy + sr * sp * sy,
                     sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy,
                     cr * cp * sy - sr * sp * cy), axis=-1)


def quat_slerp(a: ArrayLike, b: ArrayLike, t: ArrayLike | float) -> np.ndarray:
    """Spherical linear interpolation from ``a`` (t=0) to ``b`` (t=1) along the shorter arc.

    ``t`` is a scalar or an array of shape (N,) that broadcasts against the leading axes of a and b.
    """
    a = quat_normalize(a)
    b = quat_normalize(b)
    t = _arr(t)[..., None]
    rel = quat_to_rotvec(quat_mul(quat_conj(a), b))      # shorter arc: quat_to_rotvec picks w >= 0
    return quat_normalize(quat_mul(a, quat_from_rotvec(rel * t)))


# ------------------------------------------------------------------------------- ArduPilot rotations

def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_from_euler_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``Rz(yaw) · Ry(pitch) · Rx(roll)`` (roll applied first), degrees in, exact zeros/ones kept."""
    R = _rz(math.radians(yaw_deg)) @ _ry(math.radians(pitch_deg)) @ _rx(math.radians(roll_deg))
    R[np.abs(R) < 1e-15] = 0.0
    return R


# ArduPilot enum Rotation (libraries/AP_Math/rotations.h): id -> (name, roll, pitch, yaw) in degrees.
# ROTATION_ROLL_90_PITCH_68_YAW_293 (38) is a special board orientation: ArduPilot builds it from the
# Euler angles (90, 68.8, 293.3) degrees.
_AP_TABLE: tuple[tuple[int, str, float, float, float], ...] = (
    (0, "NONE", 0, 0, 0),
    (1, "YAW_45", 0, 0, 45), (2, "YAW_90", 0, 0, 90), (3, "YAW_135", 0, 0, 135),
    (4, "YAW_180", 0, 0, 180), (5, "YAW_225", 0, 0, 225), (6, "YAW_270", 0, 0, 270),
    (7, "YAW_315", 0, 0, 315),
    (8, "ROLL_180", 180, 0, 0), (9, "ROLL_180_YAW_45", 180, 0, 45), (10, "ROLL_180_YAW_90", 180, 0, 90),
    (11, "ROLL_180_YAW_135", 180, 0, 135), (12, "PITCH_180", 0, 180, 0),
    (13, "ROLL_180_YAW_225", 180, 0, 225), (14, "ROLL_180_YAW_270", 180, 0, 270),
    (15, "ROLL_180_YAW_315", 180, 0, 315),
    (16, "ROLL_90", 90, 0, 0), (17, "ROLL_90_YAW_45", 90, 0, 45), (18, "ROLL_90_YAW_90", 90, 0, 90),
    (19, "ROLL_90_YAW_135", 90, 0, 135),
    (20, "ROLL_270", 270, 0, 0), (21, "ROLL_270_YAW_45", 270, 0, 45), (22, "ROLL_270_YAW_90", 270, 0, 90),
    (23, "ROLL_270_YAW_135", 270, 0, 135),
    (24, "PITCH_90", 0, 90, 0), (25, "PITCH_270", 0, 270, 0),
    (26, "PITCH_180_YAW_90", 0, 180, 90), (27, "PITCH_180_YAW_270", 0, 180, 270),
    (28, "ROLL_90_PITCH_90", 90, 90, 0), (29, "ROLL_180_PITCH_90", 180, 90, 0),
    (30, "ROLL_270_PITCH_90", 270, 90, 0), (31, "ROLL_90_PITCH_180", 90, 180, 0),
    (32, "ROLL_270_PITCH_180", 270, 180, 0), (33, "ROLL_90_PITCH_270", 90, 270, 0),
    (34, "ROLL_180_PITCH_270", 180, 270, 0), (35, "ROLL_270_PITCH_270", 270, 270, 0),
    (36, "ROLL_90_PITCH_180_YAW_90", 90, 180, 90), (37, "ROLL_90_YAW_270", 90, 0, 270),
    (38, "ROLL_90_PITCH_68_YAW_293", 90, 68.8, 293.3),
    (39, "PITCH_315", 0, 315, 0), (40, "ROLL_90_PITCH_315", 90, 315, 0),
    (41, "PITCH_7", 0, 7, 0), (42, "ROLL_45", 45, 0, 0), (43, "ROLL_315", 315, 0, 0),
)

#: Accepted ArduPilot rotation names (without the ``ROTATION_`` prefix), in enum order.
ROTATION_NAMES: tuple[str, ...] = tuple(e[1] for e in _AP_TABLE)
#: Name -> ArduPilot enum value (the AHRS_ORIENTATION / INS / COMPASS_ORIENT parameter value).
ROTATION_IDS: dict[str, int] = {e[1]: e[0] for e in _AP_TABLE}
_MATRICES: dict[str, np.ndarray] = {e[1]: rotation_from_euler_deg(e[2], e[3], e[4]) for e in _AP_TABLE}
for _m in _MATRICES.values():
    _m.setflags(write=False)


def rotation_matrix(spec: str | int | ArrayLike) -> np.ndarray:
    """3×3 ``R_bs`` mapping sensor axes to body FRD (``v_body = R_bs @ v_sensor``).

    ``spec``: an ArduPilot rotation name (case-insensitive, with or without ``ROTATION_``), its enum
    value (int), or a 3×3 nested list/array that must be orthonormal with determinant +1.
    """
    if isinstance(spec, (int, np.integer)) and not isinstance(spec, bool):
        for ident, name, *_ in _AP_TABLE:
            if ident == int(spec):
                return _MATRICES[name].copy()
        raise ValueError(f"unknown ArduPilot rotation id {spec}; accepted: 0..{_AP_TABLE[-1][0]}")
    if isinstance(spec, str):
        key = spec.strip().upper()
        if key.startswith("ROTATION_"):
            key = key[len("ROTATION_"):]
        if key not in _MATRICES:
            raise ValueError(f"unknown rotation {spec!r}; accepted: a 3x3 matrix or one of "
                             f"{', '.join(ROTATION_NAMES)} (optionally prefixed ROTATION_)")
        return _MATRICES[key].copy()
    try:
        R = np.asarray(spec, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"rotation must be a name or a 3x3 matrix, got {spec!r}") from exc
    if R.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError("rotation matrix has non-finite entries")
    err = np.max(np.abs(R @ R.T - np.eye(3)))
    if err > 1e-6:
        raise ValueError(f"rotation matrix is not orthonormal (max |R·Rᵀ − I| = {err:.3g})")
    det = float(np.linalg.det(R))
    if det < 0:
        raise ValueError(f"rotation matrix has determinant {det:.6f} (a reflection, not a rotation)")
    return R.copy()
