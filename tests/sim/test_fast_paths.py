"""The sim's fast paths equal the straightforward numpy code they replace, bit for bit.

The hot loop (``BridgeSimEnv.step_frame`` and the chunk path) works on plain floats, cached views
and fewer numpy calls (issue 18: the sim at >= 50x real time); the physics must not notice.  Each
test here recomputes one of them the plain way, from the same state, and asks for equality with
``==`` (not a tolerance): any difference, even in the last bit, would let trajectories drift.
The rotation library the chunk path runs on (``bridge.control.rotations``, written for few numpy
calls) is checked the same way against the textbook formulas, and against scipy to ~1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from bridge.control import rotations as R
from bridge.data import poses as P
from bridge.sim import fastrot as F
from bridge.sim import make_env
from bridge.sim.demos import gains_for
from bridge.sim.scripts import make_script


def _rand_quats(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[rng.random(n) < 0.3, 0] *= -1.0  # both hemispheres
    return q


# --- bridge.control.rotations against plain references --------------------------------------------
# The textbook formulas the library's vectorised functions were first written as (np.linalg.norm,
# np.where for every special case, np.clip, one column per quaternion component).  The library
# computes the same numbers in fewer numpy calls; for float64 it must agree bit for bit (the sim's
# chunk path, and so its goldens, depend on it), and in every case with the same output dtype.
def _ref_rotvec_to_quat(rv):
    rv = np.asarray(rv, dtype=np.float64)
    a = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * a
    k = np.where(a > 1e-8, np.sin(half) / np.where(a > 1e-8, a, 1.0), 0.5 - a * a / 48.0)
    return np.concatenate([np.cos(half), rv * k], axis=-1)


def _ref_quat_to_rotvec(q):
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-8, ang / np.where(s > 1e-8, s, 1.0), 2.0)
    return q[..., 1:] * k


def _ref_quat_mul(a, b):
    aw, ax, ay, az = np.moveaxis(np.asarray(a), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b), -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _ref_quat_conj(q):
    return np.asarray(q) * np.array([1.0, -1.0, -1.0, -1.0])


def _ref_quat_angle(a, b):
    d = np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1))
    return 2.0 * np.arccos(np.clip(d, -1.0, 1.0))


def _ref_slerp(q0, q1, s):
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


def _ref_interpolate(times, pos, quat, query):
    times = np.asarray(times, dtype=np.float64)
    pos, quat = np.asarray(pos), np.asarray(quat)
    query = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        n = len(query)
        return np.repeat(pos[:1], n, 0), np.repeat(quat[:1], n, 0)
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    s = (query - times[i]) / (times[i + 1] - times[i])
    p = pos[i] + s[:, None] * (pos[i + 1] - pos[i])
    return p, _ref_slerp(quat[i], quat[i + 1], s)


def _same(got, want):
    """Bit for bit, with the same dtype and shape."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.dtype == want.dtype and got.shape == want.shape, (got.dtype, want.dtype, got.shape, want.shape)
    assert np.array_equal(got, want)


def _edge_quats(rng, n):
    """Random unit quaternions, both signs of w, with the identity and a w < 0 near-identity."""
    q = _rand_quats(rng, n)
    q[0] = [1.0, 0.0, 0.0, 0.0]
    if n > 1:
        q[1] = -q[1] if q[1, 0] > 0 else q[1]
    if n > 2:
        q[2] = [-1.0, 1e-10, 0.0, 0.0]
        q[2] /= np.linalg.norm(q[2])
    return q


@pytest.mark.parametrize("seed", range(5))
def test_rotations_equal_the_textbook_formulas_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 5, 22):
        rv = rng.normal(size=(n, 3)) * rng.choice([1e-10, 1e-3, 1.0, 3.0], size=(n, 1))
        rv[0] = 0.0  # exactly zero: the small-angle branch
        _same(R.rotvec_to_quat(rv), _ref_rotvec_to_quat(rv))
        _same(R.rotvec_to_quat(rv[1:]), _ref_rotvec_to_quat(rv[1:]))  # perhaps no small angle at all
        six = rng.normal(size=(n, 6))
        _same(R.rotvec_to_quat(six[:, 3:6]), _ref_rotvec_to_quat(six[:, 3:6]))  # a strided view
        _same(R.row_norm(six[:, 3:6]), np.linalg.norm(six[:, 3:6], axis=-1, keepdims=True))
        a, b = _edge_quats(rng, n), _rand_quats(rng, n)
        b[0] = a[0]  # identical: zero angle, small sin
        b[-1] = -a[-1]  # antipodal: the shortest-path flip
        _same(R.quat_to_rotvec(a), _ref_quat_to_rotvec(a))
        _same(R.quat_to_rotvec(np.abs(a)), _ref_quat_to_rotvec(np.abs(a)))  # no w < 0
        _same(R.quat_mul(a, b), _ref_quat_mul(a, b))
        _same(R.quat_mul(a, b[:1]), _ref_quat_mul(a, b[:1]))  # broadcasting (N, 4) x (1, 4) (calibration)
        _same(R.quat_mul(b[:1], a), _ref_quat_mul(b[:1], a))  # (1, 4) x (N, 4)
        _same(R.quat_mul(b[0], a), _ref_quat_mul(b[0], a))  # (4,) x (N, 4)
        _same(R.quat_mul(a[1:], R.quat_conj(a[:-1])), _ref_quat_mul(a[1:], _ref_quat_conj(a[:-1])))
        _same(R.quat_conj(a), _ref_quat_conj(a))
        _same(R.quat_angle(a, b), _ref_quat_angle(a, b))
        s = rng.random(n)
        s[0] = 0.0
        _same(R.slerp(a, b, s), _ref_slerp(a, b, s))
        _same(R.slerp(a[0], b[0], s), _ref_slerp(a[0], b[0], s))  # one pair, many fractions
        _same(R.slerp(a, a, s), _ref_slerp(a, a, s))  # every pair equal: all small
        near = a + rng.normal(size=a.shape) * 1e-9  # nearly identical quaternions
        near /= np.linalg.norm(near, axis=1, keepdims=True)
        _same(R.slerp(a, near, s), _ref_slerp(a, near, s))
        _same(R.slerp(a, -near, s), _ref_slerp(a, -near, s))
        t = np.cumsum(rng.uniform(0.005, 0.02, size=n))
        q = np.linspace(t[0] - 0.05, t[-1] + 0.05, 17)  # both ends clamped
        q[3] = t[-1]  # exactly the last knot
        pos = rng.normal(size=(n, 3))
        for got, want in zip(R.interpolate(t, pos, a, q), _ref_interpolate(t, pos, a, q)):
            _same(got, want)


def test_rotations_take_lists_leading_dims_and_keep_the_dtype_they_kept():
    rng = np.random.default_rng(11)
    a = _rand_quats(rng, 6).reshape(2, 3, 4)
    b = _rand_quats(rng, 6).reshape(2, 3, 4)
    rv = rng.normal(size=(2, 3, 3))
    s = rng.random((2, 3))
    _same(R.rotvec_to_quat(rv), _ref_rotvec_to_quat(rv))
    _same(R.quat_to_rotvec(a), _ref_quat_to_rotvec(a))
    _same(R.quat_mul(a, b), _ref_quat_mul(a, b))
    _same(R.quat_mul(a, b[:1]), _ref_quat_mul(a, b[:1]))  # (1, 3, 4) broadcast over (2, 3, 4)
    _same(R.quat_angle(a, b), _ref_quat_angle(a, b))
    _same(R.slerp(a, b, s), _ref_slerp(a, b, s))
    _same(R.rotvec_to_quat(rv[0, 0]), _ref_rotvec_to_quat(rv[0, 0]))  # one vector (3,) -> (4,)
    _same(R.quat_to_rotvec(a[0, 0]), _ref_quat_to_rotvec(a[0, 0]))
    _same(R.slerp(a[0, 0], b[0, 0], 0.3), _ref_slerp(a[0, 0], b[0, 0], 0.3))  # scalar fraction
    # lists (and ints)
    _same(R.rotvec_to_quat([[0, 0, 0], [0.1, 0.2, 0.3]]), _ref_rotvec_to_quat([[0, 0, 0], [0.1, 0.2, 0.3]]))
    _same(R.quat_to_rotvec([[1, 0, 0, 0], [-0.5, 0.5, 0.5, 0.5]]),
          _ref_quat_to_rotvec([[1, 0, 0, 0], [-0.5, 0.5, 0.5, 0.5]]))
    _same(R.quat_mul([1, 0, 0, 0], [[0, 1, 0, 0], [0, 0, 1, 0]]),
          _ref_quat_mul([1, 0, 0, 0], [[0, 1, 0, 0], [0, 0, 1, 0]]))
    _same(R.quat_conj([1, 2, 3, 4]), _ref_quat_conj([1, 2, 3, 4]))
    _same(R.quat_angle([[1, 0, 0, 0]], [[0, 1, 0, 0]]), _ref_quat_angle([[1, 0, 0, 0]], [[0, 1, 0, 0]]))
    _same(R.slerp([1, 0, 0, 0], [0, 1, 0, 0], [0.0, 0.5, 1.0]), _ref_slerp([1, 0, 0, 0], [0, 1, 0, 0], [0.0, 0.5, 1.0]))
    times, pos, quats, query = [0.0, 1.0], [[0, 0, 0], [1, 2, 3]], [[1, 0, 0, 0], [0, 0, 0, 1]], [-1.0, 0.25, 2.0]
    for got, want in zip(R.interpolate(times, pos, quats, query), _ref_interpolate(times, pos, quats, query)):
        _same(got, want)
    # float32: quat_mul and quat_angle stay float32 (and round like the formulas in float32); the
    # others are float64 (conversions, slerp) or promote (quat_conj's float64 signs), as before
    a32, b32, rv32, s32 = a.astype(np.float32), b.astype(np.float32), rv.astype(np.float32), s.astype(np.float32)
    assert R.quat_mul(a32, b32).dtype == np.float32 and R.quat_angle(a32, b32).dtype == np.float32
    _same(R.quat_mul(a32, b32), _ref_quat_mul(a32, b32))
    _same(R.quat_mul(a32, b32[:1]), _ref_quat_mul(a32, b32[:1]))
    _same(R.quat_angle(a32, b32), _ref_quat_angle(a32, b32))
    _same(R.quat_conj(a32), _ref_quat_conj(a32))
    _same(R.rotvec_to_quat(rv32), _ref_rotvec_to_quat(rv32))
    _same(R.quat_to_rotvec(a32), _ref_quat_to_rotvec(a32))
    _same(R.slerp(a32, b32, s32), _ref_slerp(a32, b32, s32))
    p32, q32 = rng.normal(size=(4, 3)).astype(np.float32), _rand_quats(rng, 4).astype(np.float32)
    t4 = np.array([0.0, 0.1, 0.2, 0.3])
    for times_, pos_, quat_ in ((t4, p32, q32), (t4[:1], p32[:1], q32[:1])):  # one knot: repeated, float32
        query = np.array([-0.1, 0.05, 0.3, 0.4])
        for got, want in zip(R.interpolate(times_, pos_, quat_, query), _ref_interpolate(times_, pos_, quat_, query)):
            _same(got, want)
    # no rows at all
    _same(R.rotvec_to_quat(np.zeros((0, 3))), _ref_rotvec_to_quat(np.zeros((0, 3))))
    _same(R.quat_to_rotvec(np.zeros((0, 4))), _ref_quat_to_rotvec(np.zeros((0, 4))))
    _same(R.quat_mul(np.zeros((0, 4)), np.zeros((0, 4))), _ref_quat_mul(np.zeros((0, 4)), np.zeros((0, 4))))


def _sp(q):
    """scipy Rotation of (w, x, y, z) quaternions (..., 4)."""
    return Rotation.from_quat(np.asarray(q).reshape(-1, 4)[:, [1, 2, 3, 0]])


def _wxyz(r):
    return r.as_quat()[:, [3, 0, 1, 2]]


def _same_rotation(got, want, tol=1e-12):
    """Quaternions equal up to sign, row by row."""
    got, want = np.asarray(got).reshape(-1, 4), np.asarray(want).reshape(-1, 4)
    sign = np.where(np.sum(got * want, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    assert np.max(np.abs(got - sign * want)) < tol


@pytest.mark.parametrize("seed", range(3))
def test_rotations_agree_with_scipy(seed):
    rng = np.random.default_rng(100 + seed)
    n = 200
    rv = rng.normal(size=(n, 3)) * rng.choice([0.0, 1e-10, 1e-3, 1.0, 3.0], size=(n, 1))  # angles past pi too
    q = R.rotvec_to_quat(rv)
    _same_rotation(q, _wxyz(Rotation.from_rotvec(rv)))
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=0, atol=1e-15)
    a, b = _edge_quats(rng, n), _rand_quats(rng, n)
    want_rv = _sp(a).as_rotvec()
    assert np.max(np.abs(R.quat_to_rotvec(a) - want_rv)) < 1e-12
    assert np.max(np.abs(R.quat_to_rotvec(-a) - want_rv)) < 1e-12  # q and -q: one rotation, angle <= pi
    assert np.all(np.linalg.norm(R.quat_to_rotvec(a), axis=-1) <= np.pi + 1e-12)
    assert np.max(np.abs(R.quat_to_rotvec(R.rotvec_to_quat(want_rv)) - want_rv)) < 1e-12  # round trip
    _same_rotation(R.quat_mul(a, b), _wxyz(_sp(a) * _sp(b)))
    _same_rotation(R.quat_mul(a, b[:1]), _wxyz(_sp(a) * _sp(b[:1])))  # (N, 4) x (1, 4)
    _same_rotation(R.quat_mul(b[:1], a), _wxyz(_sp(b[:1]) * _sp(a)))  # (1, 4) x (N, 4)
    _same_rotation(R.quat_mul(a, R.quat_conj(a)), np.tile([1.0, 0, 0, 0], (n, 1)))
    _same_rotation(R.quat_conj(a), _wxyz(_sp(a).inv()))
    ang = R.quat_angle(a, b)
    assert np.max(np.abs(ang - (_sp(a).inv() * _sp(b)).magnitude())) < 1e-12
    assert np.max(R.quat_angle(a, a)) < 1e-7 and np.max(R.quat_angle(a, -a)) < 1e-7  # arccos at 1: ~sqrt(eps)
    # slerp: q0 (q0^-1 q1)^s, the shorter way; with rows of nearly identical and antipodal pairs
    b[:20] = a[:20] + rng.normal(size=(20, 4)) * 1e-9
    b[:20] /= np.linalg.norm(b[:20], axis=1, keepdims=True)
    b[20:30] = -a[20:30]
    s = rng.random(n)
    s[:3] = [0.0, 1.0, 0.5]
    r0 = _sp(a)
    want = r0 * Rotation.from_rotvec((r0.inv() * _sp(b)).as_rotvec() * s[:, None])
    _same_rotation(R.slerp(a, b, s), _wxyz(want))
    _same_rotation(R.slerp(a[:20], b[:20], s[:20]), _wxyz(want[:20]))  # all nearly identical
    one = r0[5] * Rotation.from_rotvec(np.outer(s, (r0[5].inv() * _sp(b[5])).as_rotvec()))
    _same_rotation(R.slerp(a[5], b[5], s), _wxyz(one))  # one pair, many fractions
    # interpolate: positions as np.interp, rotations as scipy's Slerp; query times outside the range clamp
    m = 9
    t = np.cumsum(rng.uniform(0.005, 0.05, size=m))
    pos, quat = rng.normal(size=(m, 3)), _rand_quats(rng, m)
    query = np.r_[t[0] - 1.0, t[0], rng.uniform(t[0] - 0.1, t[-1] + 0.1, 40), t[-1], t[-1] + 2.0]
    p, qq = R.interpolate(t, pos, quat, query)
    qc = np.clip(query, t[0], t[-1])
    want_p = np.stack([np.interp(qc, t, pos[:, k]) for k in range(3)], axis=1)
    assert np.max(np.abs(p - want_p)) < 1e-12
    _same_rotation(qq, _wxyz(Slerp(t, _sp(quat))(qc)))
    _same_rotation(qq[:2], quat[[0, 0]])  # before and at the first knot
    _same_rotation(qq[-2:], quat[[-1, -1]])  # at and after the last
    p1, q1 = R.interpolate(t[:1], pos[:1], quat[:1], query)  # one knot: that pose throughout
    assert np.array_equal(p1, np.repeat(pos[:1], len(query), 0))
    assert np.array_equal(q1, np.repeat(quat[:1], len(query), 0))


def _mat_to_rotvec_plain(Rm):
    import math

    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(Rm, dtype=np.float64).reshape(9))
    if q[0] < 0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return np.zeros(3)
    return q[1:] / s * (2.0 * math.atan2(s, q[0]))


def test_mat_to_rotvec_equals_the_plain_version():
    rng = np.random.default_rng(0)
    for q in np.r_[[[1.0, 0, 0, 0]], _rand_quats(rng, 200)]:
        Rm = F.quat_to_mat(q)
        assert np.array_equal(F.mat_to_rotvec(Rm), _mat_to_rotvec_plain(Rm))


def _wrench_plain(env):
    """The vectorised contact wrench (world frame, about the TCP) and grasp flag."""
    m, d, rf = env.model, env.data, env.reflexes
    n = d.ncon
    if n == 0:
        return np.zeros(6), False
    g = d.contact.geom[:n]
    valid = g >= 0
    gs = np.maximum(g, 0)
    obj_flex = getattr(env.task, "object_flex", None)
    is_obj = np.where(valid, m.geom_bodyid[gs] == env.task.obj_id, False)
    if obj_flex is not None:
        is_obj |= (~valid) & (d.contact.flex[:n] == obj_flex)
    is_grip = valid & rf.geom_is_gripper[gs]
    pl, pr = rf.pad_geoms
    touch_l = ((g[:, 0] == pl) & is_obj[:, 1]) | ((g[:, 1] == pl) & is_obj[:, 0])
    touch_r = ((g[:, 0] == pr) & is_obj[:, 1]) | ((g[:, 1] == pr) & is_obj[:, 0])
    grasped = bool(touch_l.any() and touch_r.any())
    side = is_grip | (is_obj & grasped)
    ext = (side[:, 0] != side[:, 1]) & (d.contact.efc_address[:n] >= 0)
    if not np.any(ext):
        return np.zeros(6), grasped
    idx = np.nonzero(ext)[0]
    adr = d.contact.efc_address[idx]
    tangential = d.contact.dim[idx] >= 3
    f_t1 = np.where(tangential, d.efc_force[np.where(tangential, adr + 1, adr)], 0.0)
    f_t2 = np.where(tangential, d.efc_force[np.where(tangential, adr + 2, adr)], 0.0)
    f_local = np.stack([d.efc_force[adr], f_t1, f_t2], axis=1)
    frames = d.contact.frame[idx].reshape(-1, 3, 3)
    f_world = np.einsum("nij,ni->nj", frames, f_local)
    f_on = f_world * np.where(side[idx, 1], 1.0, -1.0)[:, None]
    r = d.contact.pos[idx] - d.site_xpos[rf.tcp_id]
    return np.concatenate([f_on.sum(0), np.cross(r, f_on).sum(0)]), grasped


def _scene_plain(env):
    T_inv = P.invert(env.tcp_mat())
    fx = P.mat_to_pose9(T_inv @ env.task.fixture_pose())
    ob = P.mat_to_pose9(T_inv @ env.task.object_pose())
    return np.concatenate([fx, ob]).astype(np.float32)


def _battery_plain(task):
    """ends, seated, phase and the object frame of the battery/pipe task, the numpy way."""
    d = task.env.data
    c = d.xpos[task.obj_id]
    a = d.xmat[task.obj_id].reshape(3, 3)[:, 2]
    a = -a if a[2] < 0 else a
    bottom, top = c - a * task.LENGTH / 2, c + a * task.LENGTH / 2
    hole = d.xpos[task.rig_id] + np.array([0.0, 0.0, task.RIM_Z])
    lateral = float(np.linalg.norm(bottom[:2] - hole[:2]))
    az = d.xmat[task.obj_id].reshape(3, 3)[2, 2]
    upright = az > np.cos(np.deg2rad(8.0)) or az < -np.cos(np.deg2rad(8.0))
    rig_z = d.xpos[task.rig_id][2]
    seated = bool(upright and lateral < task.CLEARANCE + 0.001 and bottom[2] - rig_z <= task.SEAT_Z + task.SEAT_TOL)
    near = lateral < 0.025 and bottom[2] - rig_z < task.RIM_Z + 0.02
    hand = np.linalg.norm(d.site_xpos[task.env.ids.tcp_site] - top) < 0.035
    released = task.latched and task.env.gripper_width() > 2 * task.RADIUS + 0.004
    T = np.eye(4)
    T[:3, :3] = d.xmat[task.obj_id].reshape(3, 3)
    T[:3, 3] = d.xpos[task.obj_id]
    z = T[:3, 2]
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = ref - np.dot(ref, z) * z
    x /= np.linalg.norm(x)
    T[:3, 0], T[:3, 1] = x, np.cross(z, x)
    return bottom, top, seated, int(near and hand and not released), (lateral, float(bottom[2] - rig_z)), T


@pytest.mark.parametrize("task,kind", [("battery", "support"), ("pipe", "support"), ("battery", "handheld"),
                                       ("pulley", "support")])
def test_per_frame_read_outs_equal_the_plain_numpy_code(task, kind):
    """Along a scripted episode: the contact wrench and grasp, the scene state, the task's geometry."""
    env = make_env(task, seed=0)
    rng = np.random.default_rng(7)
    options = {"device": "handheld" if kind == "handheld" else "robot"}
    if kind == "support":
        options["start"] = "pre_insert"
    gains = gains_for(env.task.spec, kind)
    if gains is not None:
        env.set_gains(gains)
    env.reset(seed=7, options=options)
    script = make_script(env, rng, kind)
    if kind == "handheld":
        env.set_grip_force(script.style.grip_force)
    contacts = 0
    for k in range(240):
        if k % 3 == 0:
            c = script.chunk(env.time)
            if c is None:
                break
            env.set_action_chunk(*c)
        _, _, term, trunc, info = env.step_frame()
        w, grasped = _wrench_plain(env)
        got = env.reflexes.contact_wrench()
        assert np.array_equal(got, w) and env.reflexes.grasped == grasped
        contacts += int(w.any())
        assert np.array_equal(env.scene_state(), _scene_plain(env))
        assert env.gripper_width() == float(env.data.qpos[env.ids.finger_qadr].sum())
        if task in ("battery", "pipe"):
            bottom, top, seated, phase, offset, T = _battery_plain(env.task)
            b2, t2 = env.task.battery_ends()
            assert np.array_equal(b2, bottom) and np.array_equal(t2, top)
            assert env.task.seated() == seated and env.task.phase() == phase == info["phase"]
            assert env.task.bottom_offset() == offset
            assert np.array_equal(env.task.object_pose(), T)
        if term or trunc:
            break
    assert contacts > 0  # the episode did push on something
    env.close()


def _install_plain(ctrl, t, p, gc, step):
    """The reference stream of ``ImpedanceController._install`` through bridge.control.rotations."""
    cfg = ctrl.cfg
    now_tick = step // ctrl.steps_per_tick
    tick_dt = 1.0 / cfg.control_hz
    t_now = now_tick * tick_dt
    i = ctrl.ref_index(step)
    p_now, g_now, q_now = ctrl._ref_pos[i], ctrl._ref_grip[i], ctrl._ref_quat[i]
    quat = R.rotvec_to_quat(p[:, 3:6])
    pos = p[:, :3]
    if t[0] > t_now + 1e-9:
        t = np.concatenate([[t_now], t])
        pos = np.vstack([p_now, pos])
        quat = np.vstack([q_now, quat])
        gc = np.concatenate([[g_now], gc])
    n = max(1, int(np.ceil((t[-1] - t_now) / tick_dt - 1e-9)) + 1)
    q = t_now + tick_dt * np.arange(n)
    rpos, rquat = R.interpolate(t, pos, quat, q)
    dp = np.linalg.norm(np.diff(np.vstack([p_now[None], rpos]), axis=0), axis=1)
    dr = R.quat_angle(np.vstack([q_now[None], rquat])[1:], np.vstack([q_now[None], rquat])[:-1])
    assert np.all(dp <= cfg.max_speed * tick_dt + 1e-12) and np.all(dr <= cfg.max_angular_speed * tick_dt + 1e-12)
    mpos, mquat = ctrl.calib.stream_to_true(rpos, rquat)
    vel = np.zeros((n, 6))
    if n > 1:
        vel[:-1, :3] = np.diff(mpos, axis=0) / tick_dt
        vel[:-1, 3:] = R.quat_to_rotvec(R.quat_mul(mquat[1:], R.quat_conj(mquat[:-1]))) / tick_dt
    return rpos, rquat, mpos, mquat, np.interp(q, t, gc), vel


@pytest.mark.parametrize("robot", ["A", "B"])
def test_chunk_stream_and_feed_forward_equal_the_plain_numpy_code(robot):
    env = make_env("battery", seed=0, robot=robot)
    env.reset(seed=3)
    ctrl = env.controller
    ctrl.lag_steps = 0  # install at once (robot B's latency only delays the same computation)
    rng = np.random.default_rng(1)
    for _ in range(12):
        p0 = env.desired_pose()
        n = int(rng.integers(1, 8))
        t = env.time + 0.01 * np.arange(1, n + 1) + rng.uniform(0, 0.004)
        poses = p0 + np.cumsum(rng.normal(0, 0.001, (n, 6)), axis=0)
        grip = rng.uniform(0.0, 0.08, n)
        step = env._step_count
        want = _install_plain(ctrl, t, poses, grip, step)
        assert env.set_action_chunk(t, poses, grip)
        got = (ctrl._ref_pos, ctrl._ref_quat, ctrl._ref_mpos, ctrl._ref_mquat, ctrl._ref_grip, ctrl._ref_vel)
        for a, b in zip(got, want):
            assert np.array_equal(a, b)
        # the tick's feed-forward, as (quat_to_mat(q).T @ v) * (D / K)
        i = ctrl.ref_index(step)
        ctrl.apply(step)
        Rt = F.quat_to_mat(ctrl._ref_mquat[i]).T
        v = ctrl._ref_vel[i]
        ff = np.concatenate([Rt @ v[:3], Rt @ v[3:]]) * ctrl._ff_gain if v.any() else np.zeros(6)
        assert np.array_equal(env.data.ctrl[ctrl.imp_act], ff)
        for _ in range(2):
            env.step_frame()
    env.close()
