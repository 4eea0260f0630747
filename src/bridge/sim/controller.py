"""The simulated Cartesian impedance controller and its trajectory generator.

As on a Franka with a trajectory generator: a chunk of timestamped absolute EE poses + gripper
widths (env clock, believed frame) is checked, clamped, interpolated once to a 100 Hz reference
stream (linear position, slerp rotation), slowed where it moves faster than the robot may, and
converted to the true TCP frame once, so the 1 kHz loop only indexes the stream.  The impedance
law F = K (x_d - x) + D (v_d - v) is the position actuators' own: the reference pose drives the
mocap body, its velocity enters as a feed-forward through ``ctrl``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from bridge.control import rotations as R
from bridge.control.gains import Gains
from bridge.control.safety import clamp_to_box
from bridge.sim.calibration import Calibration
from bridge.sim.config import SimConfig
from bridge.sim.fastrot import mat_to_pose6, mat_to_rotvec, quat_to_mat
from bridge.sim.model import GripperIds


def _all_finite(*arrays: np.ndarray) -> bool:
    """Every entry of every array finite (``np.isfinite(a).all()`` for each), through one dot
    product per array in the common case (a square sum that overflows falls through to the test)."""
    flat = [a.ravel() for a in arrays]
    if math.isfinite(sum(v.dot(v) for v in flat)):
        return True
    return all(bool(np.isfinite(v).all()) for v in flat)


def _all(mask: np.ndarray) -> bool:
    """``mask.all()`` (one C call instead of the method's Python wrapper; the chunk path does a dozen)."""
    return np.count_nonzero(mask) == mask.size


def _as_slice(idx: np.ndarray):
    """``idx`` as a slice when it is a run of consecutive indices, else as it is."""
    idx = np.asarray(idx)
    if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


class ImpedanceController:
    """Gains, the reference stream and the commands it writes into ``data`` on each control tick.

    ``event(kind, **fields)`` records a rejected or altered command.  Step counts are the env's
    physics steps since reset; a control tick is ``steps_per_tick`` of them.
    """

    def __init__(self, model, data, cfg: SimConfig, calibration: Calibration, ids: GripperIds, steps_per_tick: int,
                 event: Callable[..., None]):
        self.model, self.data, self.cfg, self.calib = model, data, cfg, calibration
        self.ids = ids
        self.imp_act, self.finger_act, self.mocap_id = ids.imp_act, ids.finger_act, ids.mocap
        self.steps_per_tick = steps_per_tick
        self._event = event
        # the actuators as slices where they are consecutive (a slice write costs a fraction of a
        # fancy-index one, and ``apply`` runs every control tick)
        self._imp = _as_slice(self.imp_act)
        self._fingers = [int(a) for a in self.finger_act]
        self._mat9 = np.zeros(9)  # the mocap target's rotation matrix, refilled each moving tick
        self._ff = np.zeros(6)  # and the reference velocity in its frame
        # views into ``data`` (its arrays keep their memory for its lifetime)
        self._mocap_pos, self._mocap_quat = data.mocap_pos[self.mocap_id], data.mocap_quat[self.mocap_id]
        self._ctrl = data.ctrl
        self.lag_steps = 0  # command latency in physics steps (the robot device only)
        self.pending: list = []  # (install at step, t, poses, widths) of chunks still in flight

    # --- gains -------------------------------------------------------------------------------
    def apply_gains(self, g: Gains, robot: bool = True) -> None:
        """Write gains to the actuators; the robot's controller realises them scaled (its dynamics)."""
        m = self.model
        K, D = g.K, g.D
        if robot and self.cfg.stiffness_scale != 1.0:
            K = K * self.cfg.stiffness_scale
        if robot and self.cfg.damping_scale != 1.0:
            D = D * self.cfg.damping_scale
        for i, a in enumerate(self.imp_act):
            m.actuator_gainprm[a, 0] = K[i]
            m.actuator_biasprm[a, 1] = -K[i]
            m.actuator_biasprm[a, 2] = -D[i]
        self.active_gains = g
        self._ff_gain = np.where(K > 0, D / np.maximum(K, 1e-9), 0.0)

    def set_grip_force(self, force: float) -> None:
        self.model.actuator_forcerange[self.finger_act] = [-float(force), float(force)]

    def use_device(self, robot: bool, robot_gains: Gains) -> None:
        """The robot (its gains, calibration error, latency, gripper) or a rigid human hand (none of them)."""
        cfg = self.cfg
        self.calib.active = robot and not cfg.calibrated
        self.lag_steps = int(round(cfg.command_latency / cfg.timestep)) if robot else 0
        if robot:
            self.apply_gains(robot_gains)
            self.set_grip_force(cfg.finger_force_limit)
        else:
            K = np.asarray(cfg.hand_stiffness)
            D = 2.0 * np.sqrt(K * np.asarray(Gains.NOMINAL_MASS))
            self.apply_gains(Gains(stiffness=list(K), damping=list(D)), robot=False)

    def teleport(self, pose6: np.ndarray, width: float) -> None:
        """Put the real gripper (its true TCP) and the reference at ``pose6``, at rest, fingers at ``width``."""
        d, ids = self.data, self.ids
        q = R.single_rotvec_to_quat(pose6[3:6])
        d.qpos[ids.g_qadr:ids.g_qadr + 3] = pose6[:3]
        d.qpos[ids.g_qadr + 3:ids.g_qadr + 7] = q
        d.qvel[ids.g_vadr:ids.g_vadr + 6] = 0
        d.mocap_pos[ids.mocap] = pose6[:3]
        d.mocap_quat[ids.mocap] = q
        w = float(np.clip(width, 0.0, self.cfg.max_gripper_width))
        d.qpos[ids.finger_qadr] = w / 2
        d.ctrl[ids.finger_act] = w / 2
        d.ctrl[ids.imp_act] = 0.0

    # --- the reference now -------------------------------------------------------------------
    def mocap_mat(self) -> np.ndarray:
        return quat_to_mat(self.data.mocap_quat[self.mocap_id])

    def desired_pose(self) -> np.ndarray:
        """The reference the controller tracks now, in the robot's believed frame."""
        d = self.data
        if self.calib.active:
            T = np.eye(4)
            T[:3, :3] = self.mocap_mat()
            T[:3, 3] = d.mocap_pos[self.mocap_id]
            return mat_to_pose6(self.calib.believed_mat(T))
        return np.concatenate([self._mocap_pos, mat_to_rotvec(quat_to_mat(self._mocap_quat))])

    def ref_index(self, step: int) -> int:
        return min(max(0, (step - self._ref_t0) // self.steps_per_tick), self._ref_n - 1)

    def desired_gripper(self, step: int) -> float:
        return float(self._ref_grip[self.ref_index(step)])

    def hold(self, step: int) -> None:
        """Reference stream = the current reference pose, held.

        ``_ref_pos``/``_ref_quat`` are the stream in the robot's believed frame (what it was told),
        ``_ref_mpos``/``_ref_mquat`` the same stream for the true TCP (what drives the physics).
        """
        d = self.data
        self._ref_t0 = step
        self._ref_mpos = d.mocap_pos[self.mocap_id][None].copy()
        self._ref_mquat = d.mocap_quat[self.mocap_id][None].copy()
        if self.calib.active:
            pose = self.desired_pose()
            self._ref_quat = R.single_rotvec_to_quat(pose[3:])[None]
        else:
            pose = np.r_[d.mocap_pos[self.mocap_id], mat_to_rotvec(self.mocap_mat())]
            self._ref_quat = self._ref_mquat.copy()
        self._ref_pos = pose[None, :3]
        self._ref_grip = np.array([2 * d.ctrl[self.finger_act[0]]])
        self._set_vel(np.zeros((1, 6)))

    def _set_vel(self, vel: np.ndarray) -> None:
        """The stream's velocity (feed-forward) and its length."""
        self._ref_vel = vel
        self._ref_moving = vel.any(axis=1).tolist()  # which ticks have a feed-forward at all
        self._ref_n = len(vel)

    # --- chunks ------------------------------------------------------------------------------
    def set_chunk(self, timestamps, poses, gripper, step: int) -> bool:
        """Check, clamp and schedule a chunk (see ``BridgeSimEnv.set_action_chunk``)."""
        t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        p = np.asarray(poses, dtype=np.float64)
        g = np.asarray(gripper, dtype=np.float64).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 6 or len(t) != len(p) or len(g) != len(p) or len(t) == 0:
            self._event("rejected", reason=f"bad chunk shapes t{t.shape} poses{p.shape} gripper{g.shape}")
            return False
        if not _all_finite(t, p, g):
            self._event("rejected", reason="non-finite value in chunk")
            return False
        if len(t) > 1 and not _all(t[1:] > t[:-1]):  # np.any(np.diff(t) <= 0), NaN-free here
            self._event("rejected", reason="timestamps not increasing")
            return False
        lo = np.asarray(self.cfg.workspace_low, dtype=np.float64)
        hi = np.asarray(self.cfg.workspace_high, dtype=np.float64)
        xyz = p[:, :3]
        if not (_all(xyz >= lo) and _all(xyz <= hi)):  # inside the box the clamp changes nothing
            clipped, excess = clamp_to_box(xyz, lo, hi)
            if excess > 1e-9:
                self._event("clamped", reason="target outside workspace", max_excess_m=excess)
                p = p.copy()
                p[:, :3] = clipped
        gmax = self.cfg.max_gripper_width
        if _all(g >= 0.0) and _all(g <= gmax):
            gc = g.copy()  # as np.clip would give: not the caller's array, which a pending chunk outlives
        else:
            gc = np.clip(g, 0.0, gmax)
            if np.any(gc != g):
                self._event("clamped", reason="gripper width out of range")
        if self.lag_steps:
            self.pending.append((step + self.lag_steps, t + self.lag_steps * self.cfg.timestep, p, gc))
            return True
        self._install(t, p, gc, step)
        return True

    def install_pending(self, step: int) -> None:
        """Install the chunks whose latency has elapsed (called on control ticks only)."""
        while self.pending and self.pending[0][0] <= step:
            _, t, p, gc = self.pending.pop(0)
            self._install(t, p, gc, step)

    def _install(self, t: np.ndarray, p: np.ndarray, gc: np.ndarray, step: int) -> None:
        """Interpolate a validated chunk to the 100 Hz reference stream, starting now."""
        now_tick = step // self.steps_per_tick
        tick_dt = 1.0 / self.cfg.control_hz
        t_now = now_tick * tick_dt
        i_now = self.ref_index(step)
        p_now, g_now = self._ref_pos[i_now], self._ref_grip[i_now]
        q_now = self._ref_quat[i_now]
        quat = R.rotvec_to_quat(p[:, 3:6])
        pos = p[:, :3]
        if t[0] > t_now + 1e-9:  # start from where the reference is now
            t = np.concatenate([[t_now], t])
            pos = np.concatenate([p_now[None], pos])
            quat = np.concatenate([q_now[None], quat])
            gc = np.concatenate([[g_now], gc])
        n = max(1, int(math.ceil((t[-1] - t_now) / tick_dt - 1e-9)) + 1)
        q = t_now + tick_dt * np.arange(n)
        rpos, rquat = R.interpolate(t, pos, quat, q)
        grip = np.interp(q, t, gc)
        rpos, rquat = self._limit_speed(p_now, q_now, rpos, rquat)
        mpos, mquat = self.calib.stream_to_true(rpos, rquat)  # the reference for the true TCP
        vel = np.zeros((n, 6))
        if n > 1:
            vel[:-1, :3] = (mpos[1:] - mpos[:-1]) / tick_dt  # np.diff
            dq = R.quat_mul(mquat[1:], R.quat_conj(mquat[:-1]))
            vel[:-1, 3:] = R.quat_to_rotvec(dq) / tick_dt  # world-frame angular velocity
        self._ref_t0 = now_tick * self.steps_per_tick
        self._ref_pos = rpos
        self._ref_quat = rquat
        self._ref_mpos, self._ref_mquat = mpos, mquat
        self._ref_grip = grip
        self._set_vel(vel)

    def _limit_speed(self, p0: np.ndarray, q0: np.ndarray, pos: np.ndarray, quat: np.ndarray):
        """Slow down reference motion faster than the configured limits (a huge jump becomes a ramp)."""
        dt = 1.0 / self.cfg.control_hz
        vmax, wmax = self.cfg.max_speed * dt, self.cfg.max_angular_speed * dt
        fp = np.concatenate([p0[None], pos])
        fq = np.concatenate([q0[None], quat])
        dp = R.row_norm(fp[1:] - fp[:-1])[:, 0]  # norm of np.diff(fp, axis=0) along axis 1
        dr = R.quat_angle(fq[1:], fq[:-1])
        if _all(dp <= vmax + 1e-12) and _all(dr <= wmax + 1e-12):
            return pos, quat
        self._event("clamped", reason="reference too fast (jump)", max_step_m=float(dp.max()),
                    max_step_rad=float(dr.max()))
        pos, quat = pos.copy(), quat.copy()
        prev_p, prev_q = p0.copy(), q0.copy()
        for i in range(len(pos)):
            step = pos[i] - prev_p
            n = float(np.linalg.norm(step))
            prev_p = prev_p + (step * (vmax / n) if n > vmax else step)
            a = float(R.quat_angle(prev_q, quat[i]))
            prev_q = R.slerp(prev_q, quat[i], min(1.0, wmax / a) if a > 1e-12 else 1.0)
            pos[i], quat[i] = prev_p, prev_q
        return pos, quat

    # --- the control tick ----------------------------------------------------------------------
    def apply(self, step: int) -> None:
        """Write the reference at ``step`` into the mocap target, the feed-forward and the fingers."""
        i = min(max(0, (step - self._ref_t0) // self.steps_per_tick), self._ref_n - 1)  # ref_index
        q = self._ref_mquat[i]
        self._mocap_pos[:] = self._ref_mpos[i]
        self._mocap_quat[:] = q
        # velocity feed-forward through ctrl: K (ctrl - len) - D len' = K (x_d - x) + D (v_d - v)
        ctrl = self._ctrl
        if self._ref_moving[i]:
            vel = self._ref_vel[i]
            mujoco.mju_quat2Mat(self._mat9, q)  # = quat_to_mat(q): the mocap target's rotation
            Rt, ff = self._mat9.reshape(3, 3).T, self._ff
            np.matmul(Rt, vel[:3], out=ff[:3])  # the velocity in the target's frame
            np.matmul(Rt, vel[3:], out=ff[3:])
            ctrl[self._imp] = ff * self._ff_gain
        else:
            ctrl[self._imp] = 0.0
        # finger targets move at <= finger_speed: a fast-closing jaw tunnels through thin parts
        step_w = self.cfg.finger_speed / self.cfg.control_hz
        target = float(self._ref_grip[i]) / 2
        for a in self._fingers:
            cur = float(ctrl[a])
            ctrl[a] = cur + min(max(target - cur, -step_w), step_w)
