"""The sim's single-pose matrix helpers through MuJoCo's C routines (3x3 / 4x4, one pose at a time).

A scipy matrix -> rotvec conversion costs ~50 µs, these a few.  Everything that needs no MuJoCo --
quaternions, rotation vectors, products, slerp and chunk interpolation, vectorised or on plain
floats -- lives in the one rotation library, ``bridge.control.rotations``, which the sim's
controller and scripts share with the runtime interpolator and the safety layer.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from bridge.control.rotations import single_rotvec_to_quat

_EYE4 = np.eye(4)


def eye4() -> np.ndarray:
    """A fresh 4x4 identity (``np.eye(4)``, at a fifth of its cost: a copy of a stored one)."""
    return _EYE4.copy()


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """One 3x3 rotation matrix -> rotation vector."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    if q[0] < 0:
        q = -q
    v = q[1:]
    s = math.sqrt(v.dot(v))  # np.linalg.norm(v), bit for bit
    if s < 1e-12:
        return np.zeros(3)
    return v / s * (2.0 * math.atan2(s, q[0]))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """One quaternion -> 3x3 rotation matrix."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def pose6_to_mat(pose6: np.ndarray) -> np.ndarray:
    """pos3 + rotvec3 -> 4x4 homogeneous pose."""
    T = eye4()
    T[:3, :3] = quat_to_mat(single_rotvec_to_quat(pose6[3:6]))
    T[:3, 3] = pose6[:3]
    return T


def mat_to_pose6(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], mat_to_rotvec(T[:3, :3])])
