"""Quaternions (w, x, y, z) and rotation vectors without scipy: the one rotation/interpolation library.

scipy's ``Rotation`` costs tens of microseconds per call, which at 100 Hz dominated a rollout.  Two
kinds of helpers live here:

- numpy functions, vectorised over leading dimensions (a whole chunk in one call): conversions,
  products, slerp and :func:`interpolate` (linear position + slerp at query times).  Both the runtime
  interpolator (``bridge.control.interpolation``) and the sim's controller sample chunks with them.
- functions on plain Python float tuples for one rotation at a time (``*_f``), where numpy's per-call
  overhead would dominate the few dozen flops of a single quaternion (the interpolator's 100 Hz
  rate limiter).

Rotation vectors come out with angles in [0, pi] (quaternions with w >= 0), as scipy's do.
MuJoCo-backed single-pose helpers (matrices, 4x4 poses) stay in ``bridge.sim.fastrot``.
"""

from __future__ import annotations

import math

import numpy as np

Quat = tuple[float, float, float, float]
Vec3 = tuple[float, float, float]


# --- numpy, vectorised ---------------------------------------------------------------------------
def single_rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """One rotation vector -> quaternion, exact at zero (the per-pose path of the sim's 1 kHz loop)."""
    rv = np.asarray(rv, dtype=np.float64)
    a = float(np.linalg.norm(rv))
    if a < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.r_[math.cos(a / 2), rv / a * math.sin(a / 2)]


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
    """Shortest-path spherical interpolation from ``q0`` (s = 0) to ``q1`` (s = 1)."""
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


# --- one rotation, plain floats --------------------------------------------------------------------
def rotvec_to_quat_f(x: float, y: float, z: float) -> Quat:
    a = math.sqrt(x * x + y * y + z * z)
    k = math.sin(0.5 * a) / a if a > 1e-8 else 0.5 - a * a / 48.0  # sin(a/2)/a, limit 0.5 at 0
    return (math.cos(0.5 * a), x * k, y * k, z * k)


def quat_to_rotvec_f(w: float, x: float, y: float, z: float) -> Vec3:
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(s, w) / s if s > 1e-8 else 2.0
    return (x * k, y * k, z * k)


def quat_mul_f(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_mul_conj_f(a: Quat, b: Quat) -> Quat:
    """a * b^-1 for unit quaternions, grouped so that equal inputs give exactly the identity
    (a zero error stays zero, not a rounding residue)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw + (ax * bx + ay * by + az * bz),
            (bw * ax - aw * bx) - (ay * bz - az * by),
            (bw * ay - aw * by) - (az * bx - ax * bz),
            (bw * az - aw * bz) - (ax * by - ay * bx))


def quat_normalize_f(q: Quat) -> Quat:
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)
