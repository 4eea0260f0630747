"""The simulated robot as a gymnasium env: a floating gripper under Cartesian impedance control.

The env is the shell: it owns the episode clock and composes the parts —
:mod:`~bridge.sim.controller` (chunk checks, 100 Hz reference, speed limit, gains, feed-forward),
:mod:`~bridge.sim.calibration` (believed vs true TCP frame), :mod:`~bridge.sim.reflexes` (contact
wrench, reflex *fault*, physics *error*), :mod:`~bridge.sim.observations` and
:mod:`~bridge.sim.rendering`.  Between reference updates MuJoCo runs 10 physics steps at 1 kHz in
one call; after each batch the reflexes and the task's bookkeeping run.  Robots (``robot=``,
:data:`bridge.sim.config.ROBOTS`) differ in calibration and controller dynamics, which apply to
the ``robot`` device only (the handheld device is a person's hand, with no robot kinematics in it).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from bridge.control.gains import Gains, profile
from bridge.errors import ConfigError
from bridge.sim import fastrot as F
from bridge.sim import model as M
from bridge.sim import observations as O
from bridge.sim.calibration import Calibration
from bridge.sim.config import ROBOTS, SimConfig, robot_config
from bridge.sim.controller import ImpedanceController
from bridge.sim.reflexes import Reflexes
from bridge.sim.rendering import CameraRenderer, device_colours
from bridge.sim.tasks import TASKS
from bridge.sim.tasks.base import Outcome

DEVICES = ("robot", "handheld")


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
        self.calib = Calibration(self.cfg.tcp_offset, self.cfg.tcp_rot_offset)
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
        self.ids = M.gripper_ids(self.model)
        self._finger_qadr = tuple(int(a) for a in self.ids.finger_qadr)
        # views of what every frame reads (``data``'s arrays keep their memory for its lifetime)
        self._qpos = self.data.qpos
        self._tcp_xmat, self._tcp_xpos = self.data.site_xmat[self.ids.tcp_site], self.data.site_xpos[self.ids.tcp_site]
        self.task.bind(self)
        self.steps_per_tick = int(round(1.0 / (self.cfg.control_hz * self.cfg.timestep)))
        self._events: list[dict] = []
        self.controller = ImpedanceController(self.model, self.data, self.cfg, self.calib, self.ids,
                                              self.steps_per_tick, self._event)
        self.reflexes = Reflexes(self.model, self.data, self.task, self.cfg, self.ids, self._event)
        self._camera = CameraRenderer(self.model)
        self._rgba = device_colours(self.model, self.ids.geom_is_gripper)
        self.gains = profile("teleop")  # the robot's commanded gains (kept while the handheld device is used)
        self.device = "robot"
        self.observation_space = O.observation_space(self.task.spec.scene_dim, obs_mode, self.image_size)
        self.action_space = O.action_space(self.cfg)
        self.np_random = np.random.default_rng(seed)
        self._ready = False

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

    @property
    def faulted(self) -> bool:
        return self.reflexes.faulted

    @property
    def fault_reason(self) -> str | None:
        return self.reflexes.fault_reason

    @property
    def error(self) -> str | None:
        return self.reflexes.error

    # --- gains and devices -----------------------------------------------------------------------
    def set_gains(self, gains: Gains) -> None:
        """The robot's Cartesian gains (used on the robot device; kept for it while handheld)."""
        if not isinstance(gains, Gains):
            raise ConfigError(f"set_gains: expected a bridge.control.gains.Gains, got {type(gains).__name__}")
        robot = self.device == "robot"
        self.controller.apply_gains(gains, robot=robot)
        if robot:
            self.gains = gains

    def set_impedance(self, K, D=None) -> None:
        """Cartesian stiffness K (N/m x3, N m/rad x3) and damping D (None: critically damped)."""
        try:
            g = Gains(stiffness=list(np.asarray(K, dtype=float).reshape(-1)),
                      damping=None if D is None else list(np.asarray(D, dtype=float).reshape(-1)))
        except ValueError as e:
            raise ConfigError(f"set_impedance: {e}") from None
        self.set_gains(g)

    def set_grip_force(self, force: float) -> None:
        """Per-finger force limit (N): the robot's gripper, or a human's squeeze on the handheld device."""
        self.controller.set_grip_force(force)

    def set_device(self, device: str) -> None:
        """``robot`` (impedance-controlled arm) or ``handheld`` (a human hand: rigid, different look)."""
        if device not in DEVICES:
            raise ConfigError(f"device={device!r}: use one of {DEVICES}")
        self.device = device
        self.model.geom_rgba[:] = self._rgba[device]
        self.controller.use_device(device == "robot", self.gains)

    # --- reset -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        rng = self.np_random
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.fixture_label, self.fixture_offset_xyz = self.task.draw_fixture(options, rng)
        self.set_device(options.get("device", "robot"))
        if "grip_force" in options:
            self.set_grip_force(options["grip_force"])
        self.task.reset(rng, self.fixture_offset_xyz, options)
        start = options.get("gripper_pose")
        start = self.task.start_pose(rng) if start is None else np.asarray(start, dtype=float)
        self.teleport_gripper(self.believed_to_true(start), options.get("gripper_width", 0.08))
        self._t0 = 0.0
        self._ready = True
        self.reflexes.reset()
        self._events = []
        self.controller.pending = []
        mujoco.mj_forward(m, d)
        if options.get("start", "initial") != "initial":
            self.task.intermediate_start(rng, options)
        self._t0 = float(d.time)
        self._step_count = 0
        self._frame = 0
        self.controller.hold(self._step_count)
        self.reflexes.contact_wrench()
        return self.observation(), self.info()

    def teleport_gripper(self, pose6: np.ndarray, width: float) -> None:
        """Put the real gripper (its true TCP) at ``pose6``, at rest on its reference, fingers at ``width``.

        For a task building its start state inside ``reset``/``intermediate_start`` (the
        reference stream is set after it); anything else uses :meth:`place_gripper`.
        """
        self.controller.teleport(pose6, width)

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
        self.controller.pending = []
        self.teleport_gripper(p, w)
        self.controller.hold(self._step_count)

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
        return self.info() if info is None else info

    # --- actions and stepping ----------------------------------------------------------------------
    def _event(self, kind: str, **kw) -> None:
        self._events.append({"type": kind, "t": round(self.time, 4), **kw})

    def set_action_chunk(self, timestamps, poses, gripper) -> bool:
        """Absolute EE targets (N,6) + widths (N,) at env-clock times (N,); returns False if rejected.

        Poses are in the robot's believed frame.  With a command latency the chunk reaches the
        controller ``command_latency`` s later and its whole schedule runs that much late.
        """
        return self.controller.set_chunk(timestamps, poses, gripper, self._step_count)

    def step_frame(self):
        """Advance one frame (1/fps) with the current reference stream."""
        if not self._ready:
            raise ConfigError("call reset() before step_frame()")
        ctrl, reflexes = self.controller, self.reflexes
        if reflexes.terminal is None:
            m, d = self.model, self.data
            self._frame += 1
            frame_end = int(round(self._frame / (self.fps * self.cfg.timestep)))
            spt, step = self.steps_per_tick, self._step_count
            update, after_batch = self.task.update, reflexes.after_batch
            robot = self.device == "robot"
            # one batch per control tick (cut at the frame's end): the reference update, then MuJoCo's
            # steps in one call, then the checks (physics; task bookkeeping; reflex), which must see
            # every batch
            while step < frame_end and reflexes.terminal is None:
                if step % spt == 0:
                    if ctrl.pending:
                        ctrl.install_pending(step)
                    ctrl.apply(step)
                n = min(spt - step % spt, frame_end - step)
                mujoco.mj_step(m, d, nstep=n)
                step += n
                self._step_count = step
                after_batch(robot, update)
        obs = self.observation()
        info = self.info()
        terminated = reflexes.terminal is not None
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

    # --- read-outs ---------------------------------------------------------------------------------
    def object_grasped(self) -> bool:
        return self.reflexes.grasped

    def gripper_width(self) -> float:
        q, (a, b) = self._qpos, self._finger_qadr
        return float(q[a] + q[b])  # = qpos[finger_qadr].sum() (two fingers: one addition)

    def tcp_mat(self) -> np.ndarray:
        T = F.eye4()
        T[:3, :3] = self._tcp_xmat.reshape(3, 3)
        T[:3, 3] = self._tcp_xpos
        return T

    def tcp_pose(self) -> np.ndarray:
        """The true TCP pose (physics, what the wrist camera moves with)."""
        return F.mat_to_pose6(self.tcp_mat())

    def eef_mat(self) -> np.ndarray:
        """The TCP pose the robot reports (4x4, believed frame): the true pose with the error removed."""
        return self.calib.believed_mat(self.tcp_mat())

    def believed_to_true(self, pose6: np.ndarray) -> np.ndarray:
        """Where the true TCP is when the robot believes it is at ``pose6``."""
        return self.calib.believed_to_true(pose6)

    def true_to_believed(self, pose6: np.ndarray) -> np.ndarray:
        """The command that puts the true TCP at ``pose6`` (needs the error itself: sim-only knowledge)."""
        return self.calib.true_to_believed(pose6)

    def view_to_command(self, pose6: np.ndarray) -> np.ndarray:
        """The command an operator gives for a TCP goal they see at world pose ``pose6``
        (:meth:`bridge.sim.calibration.Calibration.view_to_command`)."""
        return self.calib.view_to_command(self.tcp_mat(), pose6)

    def command_to_view(self, pose6: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`view_to_command` at the current pose (a command -> where it is seen to lead)."""
        return self.calib.command_to_view(self.tcp_mat(), pose6)

    def desired_pose(self) -> np.ndarray:
        """The reference the controller tracks now, in the robot's believed frame."""
        return self.controller.desired_pose()

    def desired_gripper(self) -> float:
        """The commanded gripper width the reference stream holds now."""
        return self.controller.desired_gripper(self._step_count)

    def scene_state(self) -> np.ndarray:
        """Fixture and object poses in the EE frame (pos3 + rot6d each): what the wrist camera reveals."""
        return O.scene_state(self)

    def observation(self) -> dict[str, Any]:
        """The observation now (what ``reset``/``step`` return), keyed by ``bridge.data.schema`` names."""
        return O.observation(self)

    def info(self) -> dict[str, Any]:
        """The step info now: outcome, faults and errors, safety events, phase, reference, forces."""
        return O.step_info(self, self._events)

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
        return self._camera.render(self.data, camera, size or self.image_size)

    def render(self):
        return self.render_camera()

    def close(self) -> None:
        self._camera.close()
