"""Small vectorised quaternion helpers (w, x, y, z) for the control loop.

scipy's Rotation costs tens of microseconds per call, which at 100 Hz dominated a rollout; these
do the same sums in plain numpy.  Results agree with ``bridge.data.poses`` (tested).
"""

from __future__ import annotations

import numpy as np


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
