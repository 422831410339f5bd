"""Quaternion helpers: round trips, conventions; ArduPilot rotation table against rotate() formulas."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu_mav.rotations import (ROTATION_IDS, ROTATION_NAMES, quat_conj, quat_from_euler,
                                quat_from_matrix, quat_from_rotvec, quat_mul, quat_normalize,
                                quat_rotate, quat_slerp, quat_to_euler, quat_to_matrix, quat_to_rotvec,
                                rotation_matrix)

H = math.sqrt(0.5)

# ArduPilot Vector3::rotate() written out (libraries/AP_Math/vector3.cpp), independent of the table.
AP_ROTATE = {
    "NONE": lambda x, y, z: (x, y, z),
    "YAW_45": lambda x, y, z: (H * (x - y), H * (x + y), z),
    "YAW_90": lambda x, y, z: (-y, x, z),
    "YAW_135": lambda x, y, z: (-H * (x + y), H * (x - y), z),
    "YAW_270": lambda x, y, z: (y, -x, z),
    "ROLL_180": lambda x, y, z: (x, -y, -z),
    "ROLL_180_YAW_45": lambda x, y, z: (H * (x + y), H * (x - y), -z),
    "ROLL_180_YAW_90": lambda x, y, z: (y, x, -z),
    "ROLL_180_YAW_270": lambda x, y, z: (-y, -x, -z),
    "PITCH_180": lambda x, y, z: (-x, y, -z),
    "ROLL_90": lambda x, y, z: (x, -z, y),
    "ROLL_270": lambda x, y, z: (x, z, -y),
    "ROLL_90_YAW_90": lambda x, y, z: (z, x, y),
    "PITCH_90": lambda x, y, z: (z, y, -x),
    "PITCH_270": lambda x, y, z: (-z, y, x),
    "PITCH_180_YAW_90": lambda x, y, z: (-y, -x, -z),
    "PITCH_180_YAW_270": lambda x, y, z: (y, x, -z),
    "ROLL_90_PITCH_90": lambda x, y, z: (y, -z, -x),
    "ROLL_270_PITCH_270": lambda x, y, z: (y, z, x),
    "ROLL_90_YAW_270": lambda x, y, z: (-z, -x, y),
    "ROLL_90_PITCH_180_YAW_90": lambda x, y, z: (z, -x, -y),
}


@pytest.mark.parametrize("name", sorted(AP_ROTATE))
def test_ardupilot_rotate_formulas(name: str) -> None:
    rng = np.random.default_rng(1)
    R = rotation_matrix(name)
    for v in rng.normal(size=(5, 3)):
        np.testing.assert_allclose(R @ v, AP_ROTATE[name](*v), atol=1e-12)


def test_table_complete_and_proper() -> None:
    assert len(ROTATION_NAMES) == 44 and ROTATION_IDS["ROLL_90_PITCH_68_YAW_293"] == 38
    assert ROTATION_IDS["ROLL_315"] == 43
    for name in ROTATION_NAMES:
        R = rotation_matrix(name)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    # duplicates documented in rotations.h
    np.testing.assert_allclose(rotation_matrix("PITCH_180_YAW_90"), rotation_matrix("ROLL_180_YAW_270"),
                               atol=1e-12)
    # special board orientation 38 (ArduPilot's explicit matrix row 0)
    np.testing.assert_allclose(rotation_matrix(38)[0], [0.143039, 0.368776, -0.918446], atol=2e-6)


def test_name_forms_and_errors() -> None:
    np.testing.assert_array_equal(rotation_matrix("rotation_roll_180_yaw_90"),
                                  rotation_matrix("ROLL_180_YAW_90"))
    np.testing.assert_array_equal(rotation_matrix([[0, -1, 0], [1, 0, 0], [0, 0, 1]]),
                                  rotation_matrix("YAW_90"))
    with pytest.raises(ValueError, match="accepted"):
        rotation_matrix("YAW_46")
    with pytest.raises(ValueError, match="determinant"):
        rotation_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="orthonormal"):
        rotation_matrix(np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="3x3"):
        rotation_matrix([1, 2, 3])


def test_quaternion_round_trips() -> None:
    rng = np.random.default_rng(2)
    q = quat_normalize(rng.normal(size=(200, 4)))
    np.testing.assert_allclose(quat_from_matrix(quat_to_matrix(q)), q, atol=1e-12)
    np.testing.assert_allclose(quat_normalize(quat_from_rotvec(quat_to_rotvec(q))), q, atol=1e-12)
    r, p, y = quat_to_euler(q)
    np.testing.assert_allclose(quat_normalize(quat_from_euler(r, p, y)), q, atol=1e-9)
    v = rng.normal(size=(200, 3))
    np.testing.assert_allclose(quat_rotate(q, v), np.einsum("nij,nj->ni", quat_to_matrix(q), v), atol=1e-12)
    np.testing.assert_allclose(quat_mul(q, quat_conj(q)), np.tile([1.0, 0, 0, 0], (200, 1)), atol=1e-12)
    # single-sample shapes
    assert quat_from_rotvec([0.0, 0.0, 0.0]).shape == (4,)
    assert isinstance(quat_to_euler(q[0])[0], float)


def test_euler_convention_aerospace() -> None:
    # yaw 90 deg: body x (forward) points east in NED
    q = quat_from_euler(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(quat_rotate(q, [1.0, 0, 0]), [0, 1.0, 0], atol=1e-12)
    # pitch up 30 deg: forward axis gains a negative (up) down-component
    q = quat_from_euler(0.0, math.radians(30), 0.0)
    np.testing.assert_allclose(quat_rotate(q, [1.0, 0, 0]), [math.cos(math.radians(30)), 0,
                                                             -math.sin(math.radians(30))], atol=1e-12)
    # matrix equals Rz·Ry·Rx as rotation_matrix uses, for the ArduPilot-named angles
    R = quat_to_matrix(quat_from_euler(math.pi / 2, 0.0, math.pi / 2))
    np.testing.assert_allclose(R, rotation_matrix("ROLL_90_YAW_90"), atol=1e-12)
    # rotvec small-angle and pi edge
    np.testing.assert_allclose(quat_to_rotvec(quat_from_rotvec([1e-9, 0, 0])), [1e-9, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(quat_to_rotvec([0.0, 0, 0, 1.0])), math.pi)


def test_slerp() -> None:
    a = np.array([1.0, 0, 0, 0])
    b = quat_from_rotvec([0, 0, 1.0])
    np.testing.assert_allclose(quat_slerp(a, b, 0.5), quat_from_rotvec([0, 0, 0.5]), atol=1e-12)
    np.testing.assert_allclose(quat_slerp(a, -b, 1.0), b, atol=1e-12)     # shorter arc, sign-free
    out = quat_slerp(a, b, np.array([0.0, 0.25, 1.0]))
    assert out.shape == (3, 4)
    np.testing.assert_allclose(out[1], quat_from_rotvec([0, 0, 0.25]), atol=1e-12)
