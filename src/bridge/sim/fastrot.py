"""The sim's single-pose matrix helpers through MuJoCo's C routines (3x3 / 4x4, one pose at a time).

A scipy matrix -> rotvec conversion costs ~50 µs, these a few.  Quaternions, rotation
vectors, slerp and chunk interpolation (no MuJoCo needed) live in ``bridge.control.rotations``,
shared with the runtime interpolator; the vectorised twins at the end of this module compute the
same numbers bit for bit with fewer numpy calls, for the sim's chunk path.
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


# --- vectorised twins of bridge.control.rotations (the controller's chunk path) -----------------
# Each does the same floating-point operations on the same array layouts as its namesake there, so
# the results are equal bit for bit (tests/sim/test_fast_paths.py checks it), with fewer numpy
# calls: no asarray/moveaxis/stack wrappers, np.where only where a branch is actually taken, and
# np.linalg.norm(x, axis=-1) spelled as the sqrt(add.reduce(x * x)) it computes.  A chunk is
# sent ten times a second and its conversion (a few dozen small numpy calls) was a fifth of a
# scripted rollout's Python time.

def row_norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1, keepdims=True)`` for real ``x``, bit for bit."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))


def rotvec_to_quat_n(rv: np.ndarray) -> np.ndarray:
    """``rotations.rotvec_to_quat`` of float64 rotation vectors (N, 3)."""
    a = row_norm(rv)
    half = 0.5 * a
    big = a > 1e-8
    if np.count_nonzero(big) == big.size:  # big.all(), without the method's Python wrapper
        k = np.sin(half) / a
    else:
        k = np.where(big, np.sin(half) / np.where(big, a, 1.0), 0.5 - a * a / 48.0)
    out = np.empty(rv.shape[:-1] + (4,))
    out[..., :1] = np.cos(half)
    out[..., 1:] = rv * k
    return out


def quat_to_rotvec_n(q: np.ndarray) -> np.ndarray:
    """``rotations.quat_to_rotvec`` of float64 quaternions (N, 4)."""
    neg = q[..., :1] < 0
    if np.count_nonzero(neg):  # neg.any()
        q = np.where(neg, -q, q)
    v = q[..., 1:]
    s = row_norm(v)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    big = s > 1e-8
    if np.count_nonzero(big) == big.size:
        k = ang / s
    else:
        k = np.where(big, ang / np.where(big, s, 1.0), 2.0)
    return v * k


# quat_mul's 16 products, per output component (w, x, y, z) in its order of terms, as indices
# into the flattened outer product a_i * b_j (i * 4 + j), with the sign each term enters with
_MUL_IDX = np.array([[0, 5, 10, 15], [1, 4, 11, 14], [2, 7, 8, 13], [3, 6, 9, 12]])
_MUL_SIGN = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])


def quat_mul_n(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``rotations.quat_mul`` of two float64 quaternion arrays (N, 4) (or broadcasting (1, 4)).

    The same products summed in the same order (``aw*bw - ax*bx - ...`` left to right; ``u - v``
    is ``u + (-v)`` exactly), in a handful of array operations instead of 28 column ones.
    """
    prod = (a[..., :, None] * b[..., None, :]).reshape(np.broadcast_shapes(a.shape, b.shape)[:-1] + (16,))
    t = prod[..., _MUL_IDX] * _MUL_SIGN  # (..., 4 components, 4 terms)
    return ((t[..., 0] + t[..., 1]) + t[..., 2]) + t[..., 3]


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quat_conj_n(q: np.ndarray) -> np.ndarray:
    return q * _CONJ


def quat_angle_n(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``rotations.quat_angle`` of float64 quaternions."""
    d = np.abs(np.add.reduce(a * b, axis=-1))
    return 2.0 * np.arccos(np.minimum(d, 1.0))  # d >= 0: clip(d, -1, 1) is min(d, 1)


def slerp_n(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``rotations.slerp`` of float64 quaternions (N, 4) or (4,) at float64 fractions ``s`` (N,)."""
    s = s[..., None]
    dot = np.add.reduce(q0 * q1, axis=-1, keepdims=True)
    neg = dot < 0
    if np.count_nonzero(neg):
        q1 = np.where(neg, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.minimum(dot, 1.0))  # dot >= 0: clip(dot, -1, 1) is min(dot, 1)
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    if np.count_nonzero(small):
        safe = np.where(small, 1.0, sin_t)
        w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
        w1 = np.where(small, s, np.sin(s * theta) / safe)
    else:
        w0 = np.sin((1.0 - s) * theta) / sin_t
        w1 = np.sin(s * theta) / sin_t
    out = w0 * q0 + w1 * q1
    return out / row_norm(out)


def interpolate_n(times: np.ndarray, pos: np.ndarray, quat: np.ndarray, query: np.ndarray):
    """``rotations.interpolate`` (linear position + slerp, clamped to the ends) of float64 arrays."""
    query = np.minimum(np.maximum(query, times[0]), times[-1])  # np.clip(query, times[0], times[-1])
    if len(times) == 1:
        n = len(query)
        return np.repeat(pos[:1], n, 0), np.repeat(quat[:1], n, 0)
    i = np.searchsorted(times, query, side="right") - 1
    i = np.minimum(np.maximum(i, 0), len(times) - 2)
    j = i + 1
    t0 = times[i]
    s = (query - t0) / (times[j] - t0)
    p0 = pos[i]
    p = p0 + s[:, None] * (pos[j] - p0)
    return p, slerp_n(quat[i], quat[j], s)
