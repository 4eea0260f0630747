"""The simulated robot: floating gripper under Cartesian impedance control, with a reflex model.

Control path (as on a Franka with a trajectory generator): a policy sends timestamped chunks of
absolute EE poses + gripper widths (env clock); they are interpolated once per chunk to a 100 Hz
reference stream (linear position, slerp rotation); between reference updates MuJoCo runs 10
physics steps at 1 kHz in one call, the impedance law F = K (x_d - x) + D (v_d - v) being the
position actuators' own.  After each batch the contact wrench on the gripper (and a held object)
is checked against the task's reflex thresholds (-> *faulted*), and the state against NaN,
solver warnings and deep penetration (-> *error*); neither is ever silently continued.

Robots (``robot=``, :data:`bridge.sim.config.ROBOTS`) differ in calibration and controller
dynamics.  A kinematic calibration error E (``SimConfig.tcp_offset`` / ``tcp_rot_offset``) splits
the TCP in two: the robot *believes* its TCP is at B while it really is at T = B E.  Commands,
``desired_pose`` and proprioception (``robot0_eef_pos``/``rot``, the force's frame) live in the
believed frame; physics, ``tcp_pose()`` and everything the wrist camera sees (``camera0_rgb``,
``scene_state``) come from the true pose, since the camera is bolted to the real flange.  The
reference is converted to the true frame once per chunk, so the 1 kHz loop is unchanged.  The
error, gain scaling and command latency apply to the ``robot`` device only: the handheld device is
a person's hand, with no robot kinematics in it.
"""

from __future__ import annotations

import math
import os
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from bridge.control.gains import Gains, profile
from bridge.data import poses as P
from bridge.errors import ConfigError
from bridge.sim import fastrot as R
from bridge.sim import model as M
from bridge.sim.config import ROBOTS, SimConfig, robot_config
from bridge.sim.tasks import TASKS
from bridge.sim.tasks.base import Outcome

_BAD_WARNINGS = np.array([int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQPOS),
                          int(mujoco.mjtWarning.mjWARN_BADQVEL)])
GRIPPER_BODIES = ("gripper", "finger_l", "finger_r", "pad_l", "pad_r")
DEVICES = ("robot", "handheld")


def quat_wxyz_from_rotvec(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=np.float64)
    a = float(np.linalg.norm(rv))
    if a < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.r_[math.cos(a / 2), rv / a * math.sin(a / 2)]


def mat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Fast single-matrix version of poses.mat_to_rotvec (scipy costs ~0.3 ms per call)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    if q[0] < 0:
        q = -q
    s = float(np.linalg.norm(q[1:]))
    if s < 1e-12:
        return np.zeros(3)
    return q[1:] / s * (2.0 * math.atan2(s, q[0]))


def pose6_to_mat(pose6: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, quat_wxyz_from_rotvec(pose6[3:6]))
    T[:3, :3] = m.reshape(3, 3)
    T[:3, 3] = pose6[:3]
    return T


def mat_to_pose6(T: np.ndarray) -> np.ndarray:
    return np.concatenate([T[:3, 3], mat_to_rotvec(T[:3, :3])])


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate the vector ``v`` by each quaternion (N,4) wxyz."""
    w, u = q[:, :1], q[:, 1:]
    c = np.cross(u, v)
    return v + 2.0 * w * c + 2.0 * np.cross(u, c)


class BridgeSimEnv(gym.Env):
    """One of the paper's tasks (``battery``, ``pipe``, ``pulley``) on a simulated impedance robot."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str = "battery", obs_mode: str = "lowdim", image_size: int = 96, seed: int | None = None,
                 config: SimConfig | None = None, render_mode: str | None = None, obs_noise: float = 0.0,
                 robot: str | None = None):
        """``robot``: a name in ``ROBOTS`` whose calibration/dynamics replace those of ``config``
        (None: ``config``'s own, by default robot A)."""
        if task not in TASKS:
            raise ConfigError(f"unknown sim task {task!r}; choose one of {sorted(TASKS)}")
        if obs_mode not in ("lowdim", "rgb"):
            raise ConfigError(f"obs_mode={obs_mode!r}: use 'lowdim' or 'rgb'")
        if robot is not None and robot not in ROBOTS:
            raise ConfigError(f"robot={robot!r} is unknown; choose one of {sorted(ROBOTS)}")
        self.cfg = config or SimConfig()
        if robot is not None:
            self.cfg = robot_config(robot, self.cfg)
        self.robot = self.cfg.robot
        self._init_calibration()
        self.task = TASKS[task]()
        self.task_name = task
        self.obs_mode = obs_mode
        self.image_size = int(image_size)
        self.render_mode = render_mode
        self.obs_noise = float(obs_noise)
        self.fps = float(self.cfg.fps)
        self.model = M.build_model(self.task.scene_xml(), self.task.extra_xml(), timestep=self.cfg.timestep,
                                   finger_kp=self.cfg.finger_kp, finger_force_limit=self.cfg.finger_force_limit)
        self.data = mujoco.MjData(self.model)
        self._ids()
        self.task.bind(self)
        self.steps_per_tick = int(round(1.0 / (self.cfg.control_hz * self.cfg.timestep)))
        self._renderer = None
        self.gains = profile("teleop")
        self.device = "robot"
        sd = self.task.spec.scene_dim
        box = lambda n, lo=-np.inf, hi=np.inf: gym.spaces.Box(lo, hi, (n,), np.float32)  # noqa: E731
        spaces = {"robot0_eef_pos": box(3), "robot0_eef_rot_axis_angle": box(3),
                  "robot0_gripper_width": box(1, 0.0, 0.2), "robot0_eef_force": box(3), "scene_state": box(sd),
                  "timestamp": gym.spaces.Box(0.0, np.inf, (), np.float64)}
        if obs_mode == "rgb":
            spaces["camera0_rgb"] = gym.spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        lo = np.r_[self.cfg.workspace_low, [-math.pi] * 3, 0.0].astype(np.float32)
        hi = np.r_[self.cfg.workspace_high, [math.pi] * 3, self.cfg.max_gripper_width].astype(np.float32)
        self.action_space = gym.spaces.Box(lo, hi, (7,), np.float32)
        self._seed = seed
        self.np_random = np.random.default_rng(seed)
        self._ready = False

    def _init_calibration(self) -> None:
        """Tables for the believed <-> true TCP maps (true = believed @ E, in the believed TCP frame)."""
        cfg = self.cfg
        self._E = pose6_to_mat(np.r_[cfg.tcp_offset, cfg.tcp_rot_offset])
        self._E_inv = P.invert(self._E)
        self._E_t = np.asarray(cfg.tcp_offset, dtype=np.float64)
        self._E_q = quat_wxyz_from_rotvec(np.asarray(cfg.tcp_rot_offset, dtype=np.float64))[None]
        self._calib = False  # the error in force now: the robot device only (set_device)
        self._lag_steps = 0
        self._pending: list = []

    # --- ids and static tables -----------------------------------------------------------------
    def _ids(self) -> None:
        m = self.model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        self.tcp_id = name(mujoco.mjtObj.mjOBJ_SITE, "tcp")
        self.gripper_body = name(mujoco.mjtObj.mjOBJ_BODY, "gripper")
        self.mocap_id = m.body_mocapid[name(mujoco.mjtObj.mjOBJ_BODY, "ref")]
        self.imp_act = np.array([name(mujoco.mjtObj.mjOBJ_ACTUATOR, f"imp_{a}") for a in ("x", "y", "z", "rx", "ry", "rz")])
        self.finger_act = np.array([name(mujoco.mjtObj.mjOBJ_ACTUATOR, f"finger_{s}") for s in "lr"])
        gj = name(mujoco.mjtObj.mjOBJ_JOINT, "gripper")
        self.g_qadr, self.g_vadr = m.jnt_qposadr[gj], m.jnt_dofadr[gj]
        self.finger_qadr = np.array([m.jnt_qposadr[name(mujoco.mjtObj.mjOBJ_JOINT, f"finger_{s}")] for s in "lr"])
        self.pad_geoms = np.array([name(mujoco.mjtObj.mjOBJ_GEOM, f"pad_{s}") for s in "lr"])
        gbodies = {name(mujoco.mjtObj.mjOBJ_BODY, b) for b in GRIPPER_BODIES}
        self.geom_is_gripper = np.isin(m.geom_bodyid, list(gbodies))
        self.device_geoms = {g: None for g in range(m.ngeom) if self.geom_is_gripper[g]}
        self._rgba = {}
        for dev, table in (("robot", M.ROBOT_RGBA), ("handheld", M.HANDHELD_RGBA)):
            rgba = m.geom_rgba.copy()
            for g in self.device_geoms:
                gname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
                key = next((k for k in ("pad", "finger", "handle") if gname.startswith(k)), "body")
                rgba[g] = [float(v) for v in table[key].split()]
            self._rgba[dev] = rgba

    # --- properties ----------------------------------------------------------------------------
    @property
    def positions(self) -> tuple[str, ...]:
        return self.task.spec.positions

    @property
    def rubric(self) -> dict[str, float]:
        return dict(self.task.spec.rubric)

    @property
    def time(self) -> float:
        return float(self.data.time - self._t0) if self._ready else 0.0

    # --- gains -------------------------------------------------------------------------------
    def set_impedance(self, K, D=None) -> None:
        """Cartesian stiffness K (N/m x3, N m/rad x3) and damping D (None: critically damped)."""
        try:
            g = Gains(stiffness=list(np.asarray(K, dtype=float).reshape(-1)),
                      damping=None if D is None else list(np.asarray(D, dtype=float).reshape(-1)))
        except ValueError as e:
            raise ConfigError(f"set_impedance: {e}") from None
        self._apply_gains(g, robot=self.device == "robot")
        if self.device == "robot":
            self.gains = g

    def _apply_gains(self, g: Gains, robot: bool = True) -> None:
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
        self._active_gains = g
        self._ff_gain = np.where(K > 0, D / np.maximum(K, 1e-9), 0.0)

    def set_grip_force(self, force: float) -> None:
        """Per-finger force limit (N): the robot's gripper, or a human's squeeze on the handheld device."""
        self.model.actuator_forcerange[self.finger_act] = [-float(force), float(force)]

    def set_device(self, device: str) -> None:
        """``robot`` (impedance-controlled arm) or ``handheld`` (a human hand: rigid, different look)."""
        if device not in DEVICES:
            raise ConfigError(f"device={device!r}: use one of {DEVICES}")
        self.device = device
        self.model.geom_rgba[:] = self._rgba[device]
        robot = device == "robot"
        self._calib = robot and not self.cfg.calibrated
        self._lag_steps = int(round(self.cfg.command_latency / self.cfg.timestep)) if robot else 0
        if device == "handheld":
            K = np.asarray(self.cfg.hand_stiffness)
            D = 2.0 * np.sqrt(K * np.asarray(Gains.NOMINAL_MASS))
            self._apply_gains(Gains(stiffness=list(K), damping=list(D)), robot=False)
        else:
            self._apply_gains(self.gains)
            self.set_grip_force(self.cfg.finger_force_limit)

    # --- reset -------------------------------------------------------------------------------
    def fixture_offset(self, options: dict, rng: np.random.Generator) -> tuple[str | None, np.ndarray]:
        spec = self.task.spec
        r = np.asarray(spec.train_offset_range)
        drawn = rng.uniform(-r, r)  # always drawn, so a seed gives the same episode whatever the option
        if "fixture_offset" in options and options["fixture_offset"] is not None:
            off = np.asarray(options["fixture_offset"], dtype=float).reshape(-1)
            if off.shape != (3,) or not np.all(np.isfinite(off)):
                raise ConfigError(f"reset option fixture_offset must be 3 finite numbers, got {options['fixture_offset']!r}")
            return options.get("fixture"), off
        label = options.get("fixture")
        if label is not None:
            if label not in spec.position_offsets:
                raise ConfigError(f"task {spec.name}: unknown fixture {label!r}; choose one of {spec.positions}")
            return label, np.asarray(spec.position_offsets[label], dtype=float)
        return None, drawn

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        rng = self.np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.fixture_label, self.fixture_offset_xyz = self.fixture_offset(options, rng)
        self.set_device(options.get("device", "robot"))
        if "grip_force" in options:
            self.set_grip_force(options["grip_force"])
        self.task.reset(rng, self.fixture_offset_xyz, options)
        start = options.get("gripper_pose")
        start = self.task.start_pose(rng) if start is None else np.asarray(start, dtype=float)
        self._place_gripper(self.believed_to_true(start), options.get("gripper_width", 0.08))
        self._t0 = 0.0
        self._ready = True
        self._terminal = None
        self.faulted = False
        self.fault_reason = None
        self.error = None
        self._over = 0
        self._events: list[dict] = []
        self._peak_force = 0.0
        self._wrench = np.zeros(6)
        self._grasped = False
        self._pending = []
        mujoco.mj_forward(m, d)
        if options.get("start", "initial") != "initial":
            self.task.intermediate_start(rng, options)
        self._t0 = float(d.time)
        self._step_count = 0
        self._frame = 0
        self._hold_reference()
        self._contact_wrench()
        return self._obs(), self._info()

    def _place_gripper(self, pose6: np.ndarray, width: float) -> None:
        """Put the real gripper (its true TCP) at ``pose6``, at rest on its reference."""
        d = self.data
        q = quat_wxyz_from_rotvec(pose6[3:6])
        d.qpos[self.g_qadr:self.g_qadr + 3] = pose6[:3]
        d.qpos[self.g_qadr + 3:self.g_qadr + 7] = q
        d.qvel[self.g_vadr:self.g_vadr + 6] = 0
        d.mocap_pos[self.mocap_id] = pose6[:3]
        d.mocap_quat[self.mocap_id] = q
        w = float(np.clip(width, 0.0, self.cfg.max_gripper_width))
        d.qpos[self.finger_qadr] = w / 2
        d.ctrl[self.finger_act] = w / 2
        d.ctrl[self.imp_act] = 0.0

    def place_gripper(self, pose6, width: float = 0.08) -> None:
        """Teleport the gripper: its true TCP to world ``pose6`` (pos3 + rotvec3), fingers at ``width``,
        at rest, and hold the reference there (any chunk still in flight is dropped).

        A test / benchmark utility for building states by hand (e.g. parking the gripper out of the
        way before placing a part); no real robot can do this, so policies and scripts must not.
        The pose is the true TCP's, like :meth:`tcp_pose` (on a robot with a calibration error
        ``desired_pose()`` then reads the believed pose; convert with :meth:`believed_to_true`).
        Body positions (``tcp_pose()``, contacts) update on the next step.
        """
        if not self._ready:
            raise ConfigError("call reset() before place_gripper()")
        p = np.asarray(pose6, dtype=np.float64).reshape(-1)
        if p.shape != (6,) or not np.all(np.isfinite(p)):
            raise ConfigError(f"place_gripper: pose6 must be 6 finite numbers (pos3, rotvec3), got {pose6!r}")
        w = float(width)
        if not math.isfinite(w) or w < 0:
            raise ConfigError(f"place_gripper: width must be a finite number >= 0 (m), got {width!r}")
        self._pending = []
        self._place_gripper(p, w)
        self._hold_reference()

    def settle(self, seconds: float = 0.5) -> dict[str, Any]:
        """Step ``int(seconds * fps)`` frames with the reference stream as it is; return the last info.

        The test / benchmark way to let a hand-built state come to rest (with zero frames, the
        current info).  Frames after a fault or error do not advance the physics, as in step_frame.
        """
        s = float(seconds)
        if not math.isfinite(s) or s < 0:
            raise ConfigError(f"settle: seconds must be a finite number >= 0, got {seconds!r}")
        if not self._ready:
            raise ConfigError("call reset() before settle()")
        info = None
        for _ in range(int(s * self.fps)):
            _, _, _, _, info = self.step_frame()
        return self._info() if info is None else info

    def _hold_reference(self) -> None:
        """Reference stream = the current reference pose, held.

        ``_ref_pose``/``_ref_quat`` are the stream in the robot's believed frame (what it was told),
        ``_ref_mpos``/``_ref_mquat`` the same stream for the true TCP (what drives the physics).
        """
        d = self.data
        self._ref_t0 = self._step_count
        self._ref_mpos = d.mocap_pos[self.mocap_id][None].copy()
        self._ref_mquat = d.mocap_quat[self.mocap_id][None].copy()
        if self._calib:
            pose = self.desired_pose()
            self._ref_quat = quat_wxyz_from_rotvec(pose[3:])[None]
        else:
            pose = np.r_[d.mocap_pos[self.mocap_id], mat_to_rotvec(self._mocap_mat())]
            self._ref_quat = self._ref_mquat.copy()
        self._ref_pose = pose[None]
        self._ref_grip = np.array([2 * d.ctrl[self.finger_act[0]]])
        self._ref_vel = np.zeros((1, 6))

    def _mocap_mat(self) -> np.ndarray:
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, self.data.mocap_quat[self.mocap_id])
        return R.reshape(3, 3)

    # --- actions ---------------------------------------------------------------------------------
    def _event(self, kind: str, **kw) -> None:
        self._events.append({"type": kind, "t": round(self.time, 4), **kw})

    def set_action_chunk(self, timestamps, poses, gripper) -> bool:
        """Absolute EE targets (N,6) + widths (N,) at env-clock times (N,); returns False if rejected.

        Poses are in the robot's believed frame.  With a command latency the chunk reaches the
        controller ``command_latency`` s later and its whole schedule runs that much late.
        """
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
        lo, hi = np.asarray(self.cfg.workspace_low), np.asarray(self.cfg.workspace_high)
        clipped = np.clip(p[:, :3], lo, hi)
        if np.any(np.abs(clipped - p[:, :3]) > 1e-9):
            self._event("clamped", reason="target outside workspace", max_excess_m=float(np.max(np.abs(clipped - p[:, :3]))))
            p = p.copy()
            p[:, :3] = clipped
        gc = np.clip(g, 0.0, self.cfg.max_gripper_width)
        if np.any(gc != g):
            self._event("clamped", reason="gripper width out of range")
        if self._lag_steps:
            self._pending.append((self._step_count + self._lag_steps, t + self._lag_steps * self.cfg.timestep, p, gc))
            return True
        self._install_chunk(t, p, gc)
        return True

    def _install_pending(self) -> None:
        """Install the chunks whose latency has elapsed (called on control ticks only)."""
        while self._pending and self._pending[0][0] <= self._step_count:
            _, t, p, gc = self._pending.pop(0)
            self._install_chunk(t, p, gc)

    def _install_chunk(self, t: np.ndarray, p: np.ndarray, gc: np.ndarray) -> None:
        """Interpolate a validated chunk to the 100 Hz reference stream, starting now."""
        now_tick = self._step_count // self.steps_per_tick
        tick_dt = 1.0 / self.cfg.control_hz
        t_now = now_tick * tick_dt
        cur = self._current_ref()
        quat = R.rotvec_to_quat(p[:, 3:6])
        pos = p[:, :3]
        if t[0] > t_now + 1e-9:  # start from where the reference is now
            t = np.concatenate([[t_now], t])
            pos = np.vstack([cur[:3], pos])
            quat = np.vstack([self._ref_quat[self._ref_index()], quat])
            gc = np.concatenate([[cur[6]], gc])
        n = max(1, int(math.ceil((t[-1] - t_now) / tick_dt - 1e-9)) + 1)
        q = t_now + tick_dt * np.arange(n)
        rpos, rquat = R.interpolate(t, pos, quat, q)
        grip = np.interp(q, t, gc)
        rpos, rquat = self._limit_speed(cur[:3], self._ref_quat[self._ref_index()], rpos, rquat)
        if self._calib:  # the controller's reference for the true TCP: believed @ E
            mquat = R.quat_mul(rquat, self._E_q)
            mpos = rpos + _quat_rotate(rquat, self._E_t)
        else:
            mpos, mquat = rpos, rquat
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

    def _ref_index(self) -> int:
        return min(max(0, (self._step_count - self._ref_t0) // self.steps_per_tick), len(self._ref_pose) - 1)

    def _current_ref(self) -> np.ndarray:
        i = self._ref_index()
        return np.concatenate([self._ref_pose[i], [self._ref_grip[i]]])

    # --- stepping ----------------------------------------------------------------------------------
    def _apply_reference(self) -> None:
        d = self.data
        i = self._ref_index()
        d.mocap_pos[self.mocap_id] = self._ref_mpos[i]
        d.mocap_quat[self.mocap_id] = self._ref_mquat[i]
        # velocity feed-forward through ctrl: K (ctrl - len) - D len' = K (x_d - x) + D (v_d - v)
        vel = self._ref_vel[i]
        if vel.any():
            Rt = self._mocap_mat().T
            v = np.concatenate([Rt @ vel[:3], Rt @ vel[3:]])
            d.ctrl[self.imp_act] = v * self._ff_gain
        else:
            d.ctrl[self.imp_act] = 0.0
        # finger targets move at <= finger_speed: a fast-closing jaw tunnels through thin parts
        step = self.cfg.finger_speed / self.cfg.control_hz
        cur = d.ctrl[self.finger_act]
        d.ctrl[self.finger_act] = cur + np.clip(self._ref_grip[i] / 2 - cur, -step, step)

    def step_frame(self):
        """Advance one frame (1/fps) with the current reference stream."""
        if not self._ready:
            raise ConfigError("call reset() before step_frame()")
        if self._terminal is None:
            m, d = self.model, self.data
            self._frame += 1
            frame_end = int(round(self._frame / (self.fps * self.cfg.timestep)))
            while self._step_count < frame_end and self._terminal is None:
                if self._step_count % self.steps_per_tick == 0:
                    if self._pending:
                        self._install_pending()
                    self._apply_reference()
                n = min(self.steps_per_tick - self._step_count % self.steps_per_tick, frame_end - self._step_count)
                mujoco.mj_step(m, d, nstep=n)
                self._step_count += n
                self._check_physics()
                if self._terminal is None:
                    self.task.update()
                    self._check_fault()
        obs = self._obs()
        info = self._info()
        terminated = self._terminal is not None
        truncated = (not terminated) and self.time >= self.task.spec.time_limit - 1e-9
        reward = 1.0 if info["success"] else 0.0
        self._events = []
        return obs, reward, terminated, truncated, info

    def step(self, action):
        """Gymnasium step: reach the absolute target ``action`` (pos3, rotvec3, width) over one frame."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,):
            self._event("rejected", reason=f"action must have 7 values, got {a.shape}")
        else:
            t = self.time + 1.0 / self.fps
            self.set_action_chunk([t], a[None, :6], a[6:7])
        return self.step_frame()

    def _check_physics(self) -> None:
        d = self.data
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            self._fail_error("physics: non-finite state (NaN/Inf)")
            return
        if d.warning.number[_BAD_WARNINGS].any():
            kind = mujoco.mjtWarning(int(_BAD_WARNINGS[np.argmax(d.warning.number[_BAD_WARNINGS] > 0)]))
            self._fail_error(f"physics: simulator warning {kind.name} (MuJoCo reset the state)")
            return
        if d.ncon:
            dist = d.contact.dist[: d.ncon]
            if dist.min() < -self.cfg.penetration_limit:
                i = int(np.argmin(dist))
                g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
                self._fail_error(f"physics: penetration {-dist[i] * 1000:.1f} mm between "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g1)} and "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g2)}")

    def _fail_error(self, msg: str) -> None:
        self.error = msg
        self._terminal = "error"

    def _contact_wrench(self) -> np.ndarray:
        """External wrench (world frame, about the TCP) on the gripper and the object it holds.

        Contacts with a flex (a deformable object) carry geom id -1 and the flex id instead; a task
        whose object is a flex names it in ``task.object_flex``.
        """
        m, d = self.model, self.data
        n = d.ncon
        self._grasped = False
        if n == 0:
            self._wrench = np.zeros(6)
            return self._wrench
        g = d.contact.geom[:n]
        valid = g >= 0
        gs = np.maximum(g, 0)
        obj_flex = getattr(self.task, "object_flex", None)
        is_obj = np.where(valid, m.geom_bodyid[gs] == self.task.obj_id, False)
        if obj_flex is not None:
            is_obj |= (~valid) & (d.contact.flex[:n] == obj_flex)
        is_grip = valid & self.geom_is_gripper[gs]
        pl, pr = self.pad_geoms
        touch_l = ((g[:, 0] == pl) & is_obj[:, 1]) | ((g[:, 1] == pl) & is_obj[:, 0])
        touch_r = ((g[:, 0] == pr) & is_obj[:, 1]) | ((g[:, 1] == pr) & is_obj[:, 0])
        self._grasped = bool(touch_l.any() and touch_r.any())
        side = is_grip | (is_obj & self._grasped)  # (n, 2): which contact sides belong to "the robot"
        ext = (side[:, 0] != side[:, 1]) & (d.contact.efc_address[:n] >= 0)
        if not np.any(ext):
            self._wrench = np.zeros(6)
            return self._wrench
        idx = np.nonzero(ext)[0]
        adr = d.contact.efc_address[idx]
        tangential = (d.contact.dim[idx] >= 3)  # frictionless (condim 1) contacts have one row
        f_local = np.stack([d.efc_force[adr], np.where(tangential, d.efc_force[np.where(tangential, adr + 1, adr)], 0.0),
                            np.where(tangential, d.efc_force[np.where(tangential, adr + 2, adr)], 0.0)], axis=1)
        frames = d.contact.frame[idx].reshape(-1, 3, 3)
        f_world = np.einsum("nij,ni->nj", frames, f_local)  # force of side 0 on side 1
        sign = np.where(side[idx, 1], 1.0, -1.0)[:, None]
        f_on = f_world * sign
        r = d.contact.pos[idx] - d.site_xpos[self.tcp_id]
        self._wrench = np.concatenate([f_on.sum(0), np.cross(r, f_on).sum(0)])
        return self._wrench

    def _check_fault(self) -> None:
        w = self._contact_wrench()
        f, tq = float(np.linalg.norm(w[:3])), float(np.linalg.norm(w[3:]))
        self._peak_force = max(self._peak_force, f)
        spec = self.task.spec
        if self.device != "robot":
            return  # a human hand has no reflex
        if f > spec.force_limit or tq > spec.torque_limit:
            self._over += 1
            if self._over >= self.cfg.fault_consecutive_ticks:
                self.faulted = True
                self.fault_reason = (f"contact force {f:.1f} N > {spec.force_limit:.0f} N" if f > spec.force_limit
                                     else f"contact torque {tq:.2f} N m > {spec.torque_limit:.0f} N m")
                self._terminal = "fault"
                self._event("fault", reason=self.fault_reason)
        else:
            self._over = 0

    # --- read-outs ---------------------------------------------------------------------------------
    def object_grasped(self) -> bool:
        return self._grasped

    def gripper_width(self) -> float:
        return float(self.data.qpos[self.finger_qadr].sum())

    def tcp_mat(self) -> np.ndarray:
        d = self.data
        T = np.eye(4)
        T[:3, :3] = d.site_xmat[self.tcp_id].reshape(3, 3)
        T[:3, 3] = d.site_xpos[self.tcp_id]
        return T

    def tcp_pose(self) -> np.ndarray:
        """The true TCP pose (physics, what the wrist camera moves with)."""
        T = self.tcp_mat()
        return np.concatenate([T[:3, 3], mat_to_rotvec(T[:3, :3])])

    def eef_mat(self) -> np.ndarray:
        """The TCP pose the robot reports (4x4, believed frame): the true pose with the error removed."""
        T = self.tcp_mat()
        return T @ self._E_inv if self._calib else T

    def eef_pose(self) -> np.ndarray:
        return mat_to_pose6(self.eef_mat())

    def believed_to_true(self, pose6: np.ndarray) -> np.ndarray:
        """Where the true TCP is when the robot believes it is at ``pose6``."""
        return mat_to_pose6(pose6_to_mat(pose6) @ self._E) if self._calib else np.asarray(pose6, dtype=np.float64)

    def true_to_believed(self, pose6: np.ndarray) -> np.ndarray:
        """The command that puts the true TCP at ``pose6`` (needs the error itself: sim-only knowledge)."""
        return mat_to_pose6(pose6_to_mat(pose6) @ self._E_inv) if self._calib else np.asarray(pose6, dtype=np.float64)

    def view_to_command(self, pose6: np.ndarray) -> np.ndarray:
        """The command an operator gives for a TCP goal they see at world pose ``pose6``.

        They see the goal relative to the real gripper (the wrist camera: T^-1 G) and command that
        relative move from where the robot says it is (B): B T^-1 G.  This uses nothing the
        operator could not observe; replanned as the gripper moves it converges on the goal (its
        fixed point is T = G), one move errs by ~rotation error x move length.
        """
        if not self._calib:
            return np.asarray(pose6, dtype=np.float64)
        T = self.tcp_mat()
        return mat_to_pose6(self.eef_mat() @ P.invert(T) @ pose6_to_mat(pose6))

    def command_to_view(self, pose6: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`view_to_command` at the current pose (a command -> where it is seen to lead)."""
        if not self._calib:
            return np.asarray(pose6, dtype=np.float64)
        T = self.tcp_mat()
        return mat_to_pose6(T @ P.invert(self.eef_mat()) @ pose6_to_mat(pose6))

    def desired_pose(self) -> np.ndarray:
        """The reference the controller tracks now, in the robot's believed frame."""
        if self._calib:
            T = np.eye(4)
            T[:3, :3] = self._mocap_mat()
            T[:3, 3] = self.data.mocap_pos[self.mocap_id]
            return mat_to_pose6(T @ self._E_inv)
        return np.concatenate([self.data.mocap_pos[self.mocap_id], mat_to_rotvec(self._mocap_mat())])

    def desired_gripper(self) -> float:
        """The commanded gripper width the reference stream holds now."""
        return float(self._ref_grip[self._ref_index()])

    def scene_state(self) -> np.ndarray:
        """Fixture and object poses in the EE frame (pos3 + rot6d each): what the wrist camera reveals.

        Relative to the true TCP: the camera is rigidly mounted on the real gripper, so a
        calibration error does not enter what it sees.
        """
        T_inv = P.invert(self.tcp_mat())
        fx = P.mat_to_pose9(T_inv @ self.task.fixture_pose())
        ob = P.mat_to_pose9(T_inv @ self.task.object_pose())
        s = np.concatenate([fx, ob])
        if self.obs_noise > 0:
            s = s + self.np_random.normal(0.0, self.obs_noise, s.shape) * np.r_[[1] * 3, [0.1] * 6, [1] * 3, [0.1] * 6]
        return s.astype(np.float32)

    def _obs(self) -> dict[str, Any]:
        T = self.eef_mat()  # proprioception: the believed pose (and the force in that frame)
        pose = np.concatenate([T[:3, 3], mat_to_rotvec(T[:3, :3])])
        force_ee = T[:3, :3].T @ self._wrench[:3]
        obs = {"robot0_eef_pos": pose[:3].astype(np.float32),
               "robot0_eef_rot_axis_angle": pose[3:].astype(np.float32),
               "robot0_gripper_width": np.array([self.gripper_width()], dtype=np.float32),
               "robot0_eef_force": force_ee.astype(np.float32),
               "scene_state": self.scene_state(),
               "timestamp": self.time}
        if self.obs_mode == "rgb":
            obs["camera0_rgb"] = self.render_camera()
        return obs

    def _info(self) -> dict[str, Any]:
        out = self.task.evaluate()
        return {"outcome": out.label, "score": out.score, "success": out.success, "faulted": self.faulted,
                "fault_reason": self.fault_reason, "error": self.error, "safety_events": list(self._events),
                "phase": self.task.phase(), "desired_pose": self.desired_pose(),
                "contact_force": float(np.linalg.norm(self._wrench[:3])), "peak_force": self._peak_force,
                "fixture": self.fixture_label, "fixture_offset": self.fixture_offset_xyz.copy()}

    def evaluate(self) -> Outcome:
        return self.task.evaluate()

    def contact_stats(self) -> dict:
        """The task's account of its contact phase so far (e.g. pushes against a spring terminal)."""
        return self.task.contact_stats()

    def state_dict(self) -> dict[str, Any]:
        d = self.data
        return {"time": self.time, "qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "mocap_pos": d.mocap_pos.copy(),
                "mocap_quat": d.mocap_quat.copy(), "eq_active": d.eq_active.copy(),
                "fixture_offset": self.fixture_offset_xyz.copy(), "outcome": self.evaluate().to_dict()}

    # --- rendering ---------------------------------------------------------------------------------
    def render_camera(self, camera: str = "wrist", size: int | None = None) -> np.ndarray:
        s = int(size or self.image_size)
        if self._renderer is None or self._renderer.height != s:
            if self._renderer is not None:
                self._renderer.close()
            os.environ.setdefault("MUJOCO_GL", "egl")
            self._renderer = mujoco.Renderer(self.model, s, s)
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render()

    def render(self):
        return self.render_camera()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
