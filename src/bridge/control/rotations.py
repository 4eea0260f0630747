"""Quaternions (w, x, y, z) and rotation vectors without scipy: the one rotation/interpolation library.

scipy's ``Rotation`` costs tens of microseconds per call, which at 100 Hz dominated a rollout.  Two
kinds of helpers live here:

- numpy functions, vectorised over leading dimensions (a whole chunk in one call): conversions,
  products, slerp and :func:`interpolate` (linear position + slerp at query times).  The runtime
  interpolator (``bridge.control.interpolation``), the safety layer, and the sim's controller and
  scripts all use them.
- functions on plain Python float tuples for one rotation at a time (``*_f``), where numpy's per-call
  overhead would dominate the few dozen flops of a single quaternion (the interpolator's 100 Hz
  rate limiter, the safety layer's per-waypoint limits).

Why the numpy functions look the way they do: the sim converts a chunk ten times a second, and a
few dozen small numpy calls per chunk were once a fifth of a scripted rollout's Python time.  So
each function converts its inputs once (``np.asarray``) and then spends as few numpy calls as it
can on the textbook formula without changing a single rounding: ``np.linalg.norm(x, axis=-1)`` is
spelled as the ``sqrt(add.reduce(x * x))`` it computes (:func:`row_norm`), a ``np.where`` for a
special case (zero angle, negative w, nearly equal quaternions) runs only when some row needs it,
``np.clip`` of a non-negative value is ``np.minimum``, and :func:`quat_mul` sums the same 16
products in the same order from one outer product.  For float64 inputs the results are bit for bit
those of the plain formulas (``tests/sim/test_fast_paths.py`` checks it against them, and against
scipy): the sim's scripted-rollout goldens depend on the exact numbers.

Rotation vectors come out with angles in [0, pi] (quaternions with w >= 0), as scipy's do.
MuJoCo-backed single-pose helpers (matrices, 4x4 poses) live in ``bridge.sim.fastrot``.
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


def row_norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1, keepdims=True)`` of a real array, bit for bit (what it computes)."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))


def rotvec_to_quat(rv: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) -> quaternions (..., 4), float64."""
    rv = np.asarray(rv, dtype=np.float64)
    a = row_norm(rv)
    half = 0.5 * a
    big = a > 1e-8
    if np.count_nonzero(big) == big.size:  # big.all(), without the method's Python wrapper
        k = np.sin(half) / a
    else:  # sin(a/2)/a with its limit 0.5 at a -> 0
        k = np.where(big, np.sin(half) / np.where(big, a, 1.0), 0.5 - a * a / 48.0)
    out = np.empty(rv.shape[:-1] + (4,))
    out[..., :1] = np.cos(half)
    out[..., 1:] = rv * k
    return out


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) -> rotation vectors (..., 3), float64, angles in [0, pi]."""
    q = np.asarray(q, dtype=np.float64)
    neg = q[..., :1] < 0
    if np.count_nonzero(neg):  # neg.any()
        q = np.where(neg, -q, q)
    v = q[..., 1:]
    s = row_norm(v)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    big = s > 1e-8
    if np.count_nonzero(big) == big.size:
        k = ang / s
    else:  # angle / |v| with its limit 2 at |v| -> 0
        k = np.where(big, ang / np.where(big, s, 1.0), 2.0)
    return v * k


# quat_mul's 16 products, per output component (w, x, y, z) in the textbook order of terms
# (aw*bw - ax*bx - ay*by - az*bz, ...), as indices into the flattened outer product a_i * b_j
# (i * 4 + j), with the sign each term enters with
_MUL_IDX = np.array([[0, 5, 10, 15], [1, 4, 11, 14], [2, 7, 8, 13], [3, 6, 9, 12]])
_MUL_SIGN = np.array([[1.0, -1.0, -1.0, -1.0], [1.0, 1.0, 1.0, -1.0], [1.0, -1.0, 1.0, 1.0], [1.0, 1.0, -1.0, 1.0]])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a * b`` of quaternion arrays (..., 4), broadcast; the inputs' dtype is kept.

    The textbook sums (``aw*bw - ax*bx - ay*by - az*bz`` left to right, ...; ``u - v`` is
    ``u + (-v)`` exactly) from one outer product: a handful of array operations instead of 28
    column ones.
    """
    a, b = np.asarray(a), np.asarray(b)
    prod = (a[..., :, None] * b[..., None, :]).reshape(np.broadcast_shapes(a.shape, b.shape)[:-1] + (16,))
    sign = _MUL_SIGN if prod.dtype == _MUL_SIGN.dtype else _MUL_SIGN.astype(prod.dtype)
    t = prod[..., _MUL_IDX] * sign  # (..., 4 components, 4 terms)
    return ((t[..., 0] + t[..., 1]) + t[..., 2]) + t[..., 3]


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugates (inverses of unit quaternions) of (..., 4); the product with a float64 sign
    vector, so float32 input comes back float64."""
    return np.asarray(q) * _CONJ


def quat_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Geodesic angle between orientations (..., 4); float32 input stays float32."""
    d = np.abs(np.add.reduce(np.multiply(a, b), axis=-1))
    return 2.0 * np.arccos(np.minimum(d, 1.0))  # d >= 0: clip(d, -1, 1) is min(d, 1)


def _slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """:func:`slerp` of float64 arrays."""
    s = s[..., None]
    dot = np.add.reduce(q0 * q1, axis=-1, keepdims=True)
    neg = dot < 0
    if np.count_nonzero(neg):  # shortest path: flip q1 into q0's hemisphere
        q1 = np.where(neg, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.minimum(dot, 1.0))  # dot >= 0: clip(dot, -1, 1) is min(dot, 1)
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    if np.count_nonzero(small):  # nearly equal: linear weights (then normalised)
        safe = np.where(small, 1.0, sin_t)
        w0 = np.where(small, 1.0 - s, np.sin((1.0 - s) * theta) / safe)
        w1 = np.where(small, s, np.sin(s * theta) / safe)
    else:
        w0 = np.sin((1.0 - s) * theta) / sin_t
        w1 = np.sin(s * theta) / sin_t
    out = w0 * q0 + w1 * q1
    return out / row_norm(out)


def slerp(q0: np.ndarray, q1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Shortest-path spherical interpolation from ``q0`` (s = 0) to ``q1`` (s = 1), float64.

    ``q0``, ``q1`` (..., 4) and the fractions ``s`` (...) broadcast: e.g. one pair (4,) at many
    fractions (N,), or N pairs (N, 4) at N fractions.
    """
    return _slerp(np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64),
                  np.asarray(s, dtype=np.float64))


def interpolate(times: np.ndarray, pos: np.ndarray, quat: np.ndarray, query: np.ndarray):
    """Linear position + slerp at ``query`` (clamped to the ends): returns (pos (N,3), quat (N,4)).

    ``times`` (M,) increasing, ``pos`` (M, 3), ``quat`` (M, 4), ``query`` (N,).  With one time the
    first pose is repeated (in the inputs' dtype); otherwise the results are float64.
    """
    times = np.asarray(times, dtype=np.float64)
    pos, quat = np.asarray(pos), np.asarray(quat)
    query = np.minimum(np.maximum(np.asarray(query, dtype=np.float64), times[0]), times[-1])  # np.clip
    if len(times) == 1:
        n = len(query)
        return np.repeat(pos[:1], n, 0), np.repeat(quat[:1], n, 0)
    i = np.searchsorted(times, query, side="right") - 1
    i = np.minimum(np.maximum(i, 0), len(times) - 2)  # np.clip(i, 0, len(times) - 2)
    j = i + 1
    t0 = times[i]
    s = (query - t0) / (times[j] - t0)
    p0 = pos[i]
    p = p0 + s[:, None] * (pos[j] - p0)
    q0, q1 = quat[i], quat[j]
    if quat.dtype != np.float64:
        q0, q1 = q0.astype(np.float64), q1.astype(np.float64)
    return p, _slerp(q0, q1, s)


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
