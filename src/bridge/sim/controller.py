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

import numpy as np

from bridge.control import rotations as R
from bridge.control.gains import Gains
from bridge.control.safety import clamp_to_box
from bridge.sim.calibration import Calibration
from bridge.sim.config import SimConfig
from bridge.sim.fastrot import mat_to_pose6, mat_to_rotvec, quat_to_mat
from bridge.sim.model import GripperIds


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
        return np.concatenate([d.mocap_pos[self.mocap_id], mat_to_rotvec(self.mocap_mat())])

    def ref_index(self, step: int) -> int:
        return min(max(0, (step - self._ref_t0) // self.steps_per_tick), len(self._ref_pose) - 1)

    def desired_gripper(self, step: int) -> float:
        return float(self._ref_grip[self.ref_index(step)])

    def _current_ref(self, step: int) -> np.ndarray:
        i = self.ref_index(step)
        return np.concatenate([self._ref_pose[i], [self._ref_grip[i]]])

    def hold(self, step: int) -> None:
        """Reference stream = the current reference pose, held.

        ``_ref_pose``/``_ref_quat`` are the stream in the robot's believed frame (what it was told),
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
        self._ref_pose = pose[None]
        self._ref_grip = np.array([2 * d.ctrl[self.finger_act[0]]])
        self._ref_vel = np.zeros((1, 6))

    # --- chunks ------------------------------------------------------------------------------
    def set_chunk(self, timestamps, poses, gripper, step: int) -> bool:
        """Check, clamp and schedule a chunk (see ``BridgeSimEnv.set_action_chunk``)."""
        t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        p = np.asarray(poses, dtype=np.float64)
        g = np.asarray(gripper, dtype=np.float64).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 6 or len(t) != len(p) or len(g) != len(p) or len(t) == 0:
            self._event("rejected", reason=f"bad chunk shapes t{t.shape} poses{p.shape} gripper{g.shape}")
            return False
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(g))):
            self._event("rejected", reason="non-finite value in chunk")
            return False
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            self._event("rejected", reason="timestamps not increasing")
            return False
        clipped, excess = clamp_to_box(p[:, :3], self.cfg.workspace_low, self.cfg.workspace_high)
        if excess > 1e-9:
            self._event("clamped", reason="target outside workspace", max_excess_m=excess)
            p = p.copy()
            p[:, :3] = clipped
        gc = np.clip(g, 0.0, self.cfg.max_gripper_width)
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
        cur = self._current_ref(step)
        q_now = self._ref_quat[self.ref_index(step)]
        quat = R.rotvec_to_quat(p[:, 3:6])
        pos = p[:, :3]
        if t[0] > t_now + 1e-9:  # start from where the reference is now
            t = np.concatenate([[t_now], t])
            pos = np.vstack([cur[:3], pos])
            quat = np.vstack([q_now, quat])
            gc = np.concatenate([[cur[6]], gc])
        n = max(1, int(math.ceil((t[-1] - t_now) / tick_dt - 1e-9)) + 1)
        q = t_now + tick_dt * np.arange(n)
        rpos, rquat = R.interpolate(t, pos, quat, q)
        grip = np.interp(q, t, gc)
        rpos, rquat = self._limit_speed(cur[:3], q_now, rpos, rquat)
        mpos, mquat = self.calib.stream_to_true(rpos, rquat)  # the reference for the true TCP
        vel = np.zeros((n, 6))
        if n > 1:
            vel[:-1, :3] = np.diff(mpos, axis=0) / tick_dt
            dq = R.quat_mul(mquat[1:], R.quat_conj(mquat[:-1]))
            vel[:-1, 3:] = R.quat_to_rotvec(dq) / tick_dt  # world-frame angular velocity
        self._ref_t0 = now_tick * self.steps_per_tick
        self._ref_pose = np.concatenate([rpos, R.quat_to_rotvec(rquat)], axis=1)
        self._ref_quat = rquat
        self._ref_mpos, self._ref_mquat = mpos, mquat
        self._ref_grip = grip
        self._ref_vel = vel

    def _limit_speed(self, p0: np.ndarray, q0: np.ndarray, pos: np.ndarray, quat: np.ndarray):
        """Slow down reference motion faster than the configured limits (a huge jump becomes a ramp)."""
        dt = 1.0 / self.cfg.control_hz
        vmax, wmax = self.cfg.max_speed * dt, self.cfg.max_angular_speed * dt
        fp = np.vstack([p0[None], pos])
        fq = np.vstack([q0[None], quat])
        dp = np.linalg.norm(np.diff(fp, axis=0), axis=1)
        dr = R.quat_angle(fq[1:], fq[:-1])
        if np.all(dp <= vmax + 1e-12) and np.all(dr <= wmax + 1e-12):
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
        d = self.data
        i = self.ref_index(step)
        d.mocap_pos[self.mocap_id] = self._ref_mpos[i]
        d.mocap_quat[self.mocap_id] = self._ref_mquat[i]
        # velocity feed-forward through ctrl: K (ctrl - len) - D len' = K (x_d - x) + D (v_d - v)
        vel = self._ref_vel[i]
        if vel.any():
            Rt = self.mocap_mat().T
            v = np.concatenate([Rt @ vel[:3], Rt @ vel[3:]])
            d.ctrl[self.imp_act] = v * self._ff_gain
        else:
            d.ctrl[self.imp_act] = 0.0
        # finger targets move at <= finger_speed: a fast-closing jaw tunnels through thin parts
        step_w = self.cfg.finger_speed / self.cfg.control_hz
        cur = d.ctrl[self.finger_act]
        d.ctrl[self.finger_act] = cur + np.clip(self._ref_grip[i] / 2 - cur, -step_w, step_w)
