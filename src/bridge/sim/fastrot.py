"""The sim's rotation library: quaternions (w, x, y, z), rotation vectors and 4x4 poses.

scipy's Rotation costs tens of microseconds per call, which at 100 Hz dominated a rollout; these
do the same sums in plain numpy (vectorised over a chunk) or through MuJoCo's C helpers (one pose
at a time).  Results agree with ``bridge.data.poses`` (tested).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np


def single_rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """One rotation vector -> quaternion, exact at zero (the per-pose path of the 1 kHz loop)."""
    rv = np.asarray(rv, dtype=np.float64)
    a = float(np.linalg.norm(rv))
    if a < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.r_[math.cos(a / 2), rv / a * math.sin(a / 2)]


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """One 3x3 rotation matrix -> rotation vector (scipy costs ~0.3 ms per call)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    if q[0] < 0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return np.zeros(3)
    return q[1:] / s * (2.0 * math.atan2(s, q[0]))


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """One quaternion -> 3x3 rotation matrix."""
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, dtype=np.float64))
    return m.reshape(3, 3)


def pose6_to_mat(pose6: np.ndarray) -> np.ndarray:
    """pos3 + rotvec3 -> 4x4 homogeneous pose."""
    T = np.eye(4)
    T[:3, :3] = quat_to_mat(single_rotvec_to_quat(pose6[3:6]))
    T[:3, 3] = pose6[:3]
    return T


def mat_to_pose6(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], mat_to_rotvec(T[:3, :3])])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate the vector ``v`` by each quaternion of ``q`` (N, 4)."""
    w, u = q[:, :1], q[:, 1:]
    c = np.cross(u, v)
    return v + 2.0 * w * c + 2.0 * np.cross(u, c)


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    a = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * a
    # sin(a/2)/a with its limit 0.5 at a -> 0
    k = np.where(a > 1e-8, np.sin(half) / np.where(a > 1e-8, a, 1.0), 0.5 - a * a / 48.0)
    return np.concatenate([np.cos(half), rv * k], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-8, ang / np.where(s > 1e-8, s, 1.0), 2.0)
    return q[..., 1:] * k


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = np.moveaxis(np.asarray(a), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle between orientations."""
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
    w1 = np.where(small, s, np.sin(s * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def interpolate(times: np.ndarray, pos: np.ndarray, quat: np.ndarray, query: np.ndarray):
    """Linear position + slerp at ``query`` (clamped to the ends): returns (pos (N,3), quat (N,4))."""
    times = np.asarray(times, dtype=np.float64)
    query = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        n = len(query)
        return np.repeat(pos[:1], n, 0), np.repeat(quat[:1], n, 0)
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    s = (query - times[i]) / (times[i + 1] - times[i])
    p = pos[i] + s[:, None] * (pos[i + 1] - pos[i])
    return p, slerp(quat[i], quat[i + 1], s)
