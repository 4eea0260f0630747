"""The sim's fast paths equal the straightforward numpy code they replace, bit for bit.

The hot loop (``BridgeSimEnv.step_frame`` and the chunk path) works on plain floats, cached views
and fewer numpy calls (issue 18: the sim at >= 50x real time); the physics must not notice.  Each
test here recomputes one of them the plain way, from the same state, and asks for equality with
``==`` (not a tolerance): any difference, even in the last bit, would let trajectories drift.
"""

from __future__ import annotations

import numpy as np
import pytest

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


@pytest.mark.parametrize("seed", range(5))
def test_vectorised_twins_equal_bridge_control_rotations(seed):
    rng = np.random.default_rng(seed)
    for n in (1, 2, 5, 22):
        rv = rng.normal(size=(n, 3)) * rng.choice([1e-10, 1e-3, 1.0, 3.0], size=(n, 1))
        rv[0] = 0.0  # exactly zero: the small-angle branch
        assert np.array_equal(F.rotvec_to_quat_n(rv), R.rotvec_to_quat(rv))
        assert np.array_equal(F.rotvec_to_quat_n(rv[:, :3]), R.rotvec_to_quat(rv))
        six = rng.normal(size=(n, 6))
        assert np.array_equal(F.rotvec_to_quat_n(six[:, 3:6]), R.rotvec_to_quat(six[:, 3:6]))  # a strided view
        a, b = _rand_quats(rng, n), _rand_quats(rng, n)
        b[0] = a[0]  # identical: zero angle, small sin
        b[-1] = -a[-1]  # antipodal: the shortest-path flip
        with_identity = np.r_[[[1.0, 0.0, 0.0, 0.0]], a]
        assert np.array_equal(F.quat_to_rotvec_n(a), R.quat_to_rotvec(a))
        assert np.array_equal(F.quat_to_rotvec_n(with_identity), R.quat_to_rotvec(with_identity))
        assert np.array_equal(F.quat_mul_n(a, b), R.quat_mul(a, b))
        assert np.array_equal(F.quat_mul_n(a, b[:1]), R.quat_mul(a, b[:1]))  # broadcasting (calibration)
        assert np.array_equal(F.quat_mul_n(a[1:], F.quat_conj_n(a[:-1])), R.quat_mul(a[1:], R.quat_conj(a[:-1])))
        assert np.array_equal(F.quat_angle_n(a, b), R.quat_angle(a, b))
        s = rng.random(n)
        s[0] = 0.0
        assert np.array_equal(F.slerp_n(a, b, s), R.slerp(a, b, s))
        assert np.array_equal(F.slerp_n(a[0], b[0], s), R.slerp(a[0], b[0], s))  # one pair, many fractions
        t = np.cumsum(rng.uniform(0.005, 0.02, size=n))
        q = np.linspace(t[0] - 0.05, t[-1] + 0.05, 17)  # both ends clamped
        pos = rng.normal(size=(n, 3))
        for got, want in zip(F.interpolate_n(t, pos, a, q), R.interpolate(t, pos, a, q)):
            assert np.array_equal(got, want)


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
