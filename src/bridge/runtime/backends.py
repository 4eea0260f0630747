"""Robot back-ends: what a control loop needs of a robot, for the sim and for a real arm.

A back-end reports the robot's state, accepts a stream of Cartesian targets (with the time each
is meant for) and sets the impedance gains; ``advance()`` lets one observation frame pass (the sim
steps its physics; a real robot waits for the wall clock).  The loop, the teleop recorder and the
evaluation code talk only to the :class:`Backend` protocol, so the path to a Franka is the path the
sim tests.

- :class:`SimBackend` wraps a `bridge.sim` environment (its 1 kHz impedance controller).
- :class:`KinematicBackend` is a dependency-free ideal arm (first-order tracking, virtual spring
  force), for dry runs and for exercising the loop where MuJoCo is not wanted;
  :class:`RealtimeKinematicBackend` is the same arm on the wall clock.
- :class:`FrankyBackend` drives a Franka through `franky` (import-guarded; tested against a fake
  `franky` module, tests/runtime/fake_franky).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from bridge.control.gains import Gains
from bridge.control.safety import SafetyConfig
from bridge.errors import BridgeError


@dataclass
class RobotState:
    """One observation of the robot: time, EE pose (pos3 + rotvec3), gripper width, EE force."""

    t: float
    pose: np.ndarray
    gripper: float
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    obs: dict = field(default_factory=dict)  # full observation (cameras, scene state) as the source gave it
    phase: int | None = None  # ground-truth contact phase where the source knows it (the sim)

    def frame(self) -> dict:
        """The observation as a live frame for :class:`bridge.runtime.history.ObsHistory`."""
        out = dict(self.obs)
        out["robot0_eef_pos"] = np.asarray(self.pose[:3], dtype=np.float32)
        out["robot0_eef_rot_axis_angle"] = np.asarray(self.pose[3:6], dtype=np.float32)
        out["robot0_gripper_width"] = np.asarray([self.gripper], dtype=np.float32)
        out.setdefault("robot0_eef_force", np.asarray(self.force, dtype=np.float32))
        out["timestamp"] = float(self.t)
        return out


@runtime_checkable
class Backend(Protocol):
    """A robot as the loop, the teleop recorder and the evaluation drive it."""

    frame_dt: float  # seconds between two observations (``advance`` lets one pass)
    realtime: bool  # True: the clock runs on while the loop computes (a real arm); False: time is the back-end's state

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        """Start an episode; ``seed`` and ``options`` (e.g. ``fixture``) matter where the back-end has randomness."""

    def now(self) -> float:
        """The back-end's clock (the sim's time, or the wall clock since reset on a real arm)."""

    def get_state(self) -> RobotState: ...

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        """Queue the target pose (pos3 + rotvec3) and gripper width for time ``t`` (back-end clock)."""

    def set_impedance(self, gains: Gains) -> None:
        """Command the Cartesian stiffness and damping from now on."""

    def advance(self) -> RobotState:
        """Let one frame pass (sending the queued targets); the new state."""

    @property
    def done(self) -> bool:
        """The episode has ended on the back-end's side (the sim terminated it, or the task succeeded)."""

    def default_safety(self) -> SafetyConfig:
        """Safety limits matching this robot's workspace and gripper."""

    def frame_events(self) -> list[dict]:
        """The back-end's own interventions during the last ``advance`` (the sim's clamps, rejections)."""

    def outcome(self) -> dict:
        """The verdict on the episode where the back-end can judge it (the sim's task); else ``{}``."""

    def close(self) -> None: ...


def _state_from_obs(obs: dict, info: dict) -> RobotState:
    pose = np.concatenate([np.asarray(obs["robot0_eef_pos"], dtype=np.float64).reshape(3),
                           np.asarray(obs["robot0_eef_rot_axis_angle"], dtype=np.float64).reshape(3)])
    force = np.asarray(obs.get("robot0_eef_force", np.zeros(3)), dtype=np.float64).reshape(3)
    phase = info.get("phase")
    gripper = float(np.asarray(obs["robot0_gripper_width"]).reshape(-1)[0])
    return RobotState(float(obs["timestamp"]), pose, gripper, force, obs, None if phase is None else int(phase))


class SimBackend:
    """A `bridge.sim` environment as a robot.

    Targets given with ``set_target`` between two ``advance`` calls are handed to the env as one
    timestamped chunk (``env.set_action_chunk``) before it steps a frame, so the env's impedance
    controller sees exactly the 100 Hz reference the interpolator produced.
    """

    realtime = False

    def __init__(self, env, reset_seed: int | None = None, reset_options: dict | None = None,
                 stop_on_success: bool = False):
        self.env = env
        self.stop_on_success = stop_on_success  # evaluation: a trial ends once the task is done
        self.frame_dt = 1.0 / float(env.fps)
        self._pending: list[tuple[float, np.ndarray, float]] = []
        self._state: RobotState | None = None
        self.info: dict = {}
        self.terminated = False
        self.truncated = False
        self.reached_phase = False
        if reset_seed is not None or reset_options is not None:
            self.reset(seed=reset_seed, options=reset_options)

    @classmethod
    def make(cls, task: str, seed: int = 0, obs_mode: str = "lowdim", image_size: int = 96,
             **reset_options) -> SimBackend:
        from bridge.sim import make_env

        env = make_env(task, obs_mode=obs_mode, image_size=image_size, seed=seed)
        return cls(env, reset_seed=seed, reset_options=reset_options or None)

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        obs, info = self.env.reset(seed=seed, options=options)
        self._pending.clear()
        self.info = dict(info)
        self.terminated = self.truncated = False
        self.reached_phase = False  # whether the task's support phase (env.task.phase()) was reached
        self._state = _state_from_obs(obs, self.info)
        return self._state

    def now(self) -> float:
        return self.get_state().t

    @property
    def done(self) -> bool:
        if self.stop_on_success and bool(self.info.get("success", False)):
            return True
        return self.terminated or self.truncated

    def default_safety(self) -> SafetyConfig:
        """Safety limits matching the env's own workspace and gripper range."""
        cfg = self.env.cfg
        return SafetyConfig(workspace_low=list(cfg.workspace_low), workspace_high=list(cfg.workspace_high),
                            gripper_max=float(cfg.max_gripper_width))

    def get_state(self) -> RobotState:
        if self._state is None:
            raise BridgeError("SimBackend: call reset() before get_state()")
        return self._state

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        self._pending.append((float(t), np.asarray(pose, dtype=np.float64).reshape(6), float(gripper)))

    def set_impedance(self, gains: Gains) -> None:
        self.env.set_gains(gains)

    def advance(self) -> RobotState:
        if self._pending:
            ts = np.array([p[0] for p in self._pending])
            poses = np.stack([p[1] for p in self._pending])
            grips = np.array([p[2] for p in self._pending])
            self.env.set_action_chunk(ts, poses, grips)
            self._pending.clear()
        obs, _reward, terminated, truncated, info = self.env.step_frame()
        self.info = dict(info)
        self.reached_phase = self.reached_phase or bool(self.info.get("phase", 0))
        self.terminated, self.truncated = bool(terminated), bool(truncated)
        self._state = _state_from_obs(obs, self.info)
        return self._state

    def frame_events(self) -> list[dict]:
        return [dict(e) for e in self.info.get("safety_events") or []]

    def outcome(self) -> dict:
        """The env's verdict on the episode (label, score, success, faulted; ``contact``: how the
        contact phase went, where the task measures it)."""
        o = self.env.evaluate()
        out: dict[str, Any] = {"outcome": o.label, "score": float(o.score), "success": bool(o.success),
                               "reached_phase": self.reached_phase or bool(o.success)}
        if stats := self.env.contact_stats():
            out["contact"] = stats
        out["faulted"] = bool(self.info.get("faulted", False))
        if self.info.get("fault_reason"):
            out["fault_reason"] = str(self.info["fault_reason"])
        return out

    def close(self) -> None:
        self.env.close()


class _NoTaskBackend:
    """What a back-end without a task reports: the default safety limits, no per-frame events, no
    rubric outcome (the kinematic stand-ins, a real arm)."""

    def default_safety(self) -> SafetyConfig:
        return SafetyConfig()

    def frame_events(self) -> list[dict]:
        return []

    def outcome(self) -> dict:
        return {}


class KinematicBackend(_NoTaskBackend):
    """An ideal arm: the pose follows the latest target with a first-order lag ``tau``.

    The reported force is the virtual spring force K * (target - pose) in the EE frame, so a loop
    that logs force sees the gap Delta = x_d - x the paper talks about.  No physics, no contact.
    """

    realtime = False
    done = False  # an ideal arm never ends an episode by itself

    def __init__(self, start_pose: np.ndarray | None = None, gripper: float = 0.08, fps: float = 30.0,
                 tau: float = 0.03, rate_hz: float = 1000.0, command_delay_s: float = 0.0,
                 obs_extra: dict | None = None):
        self.frame_dt = 1.0 / fps
        self.tau = float(tau)
        self.command_delay_s = float(command_delay_s)  # a target sent for time t takes effect at t + delay
        self._dt = 1.0 / rate_hz
        start = start_pose if start_pose is not None else [0.4, 0.0, 0.3, np.pi, 0.0, 0.0]
        self._start = np.asarray(start, dtype=np.float64)
        self._grip0 = float(gripper)
        self._extra = dict(obs_extra or {})
        self.K = np.array([1000.0] * 3 + [30.0] * 3)
        self.D = 2 * np.sqrt(self.K * np.array([1.0] * 3 + [0.01] * 3))
        self.reset()

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        self.t = 0.0
        self.pose = self._start.copy()
        self.grip = self._grip0
        self._targets: list[tuple[float, np.ndarray, float]] = []
        self._target = (self.pose.copy(), self.grip)
        return self.get_state()

    def now(self) -> float:
        return self.t

    def get_state(self) -> RobotState:
        tgt = self._target[0]
        r = Rotation.from_rotvec(self.pose[3:6])
        force_world = self.K[:3] * (tgt[:3] - self.pose[:3])
        obs = dict(self._extra)
        return RobotState(self.t, self.pose.copy(), self.grip, r.inv().apply(force_world), obs)

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        self._targets.append((float(t), np.asarray(pose, dtype=np.float64).reshape(6).copy(), float(gripper)))

    def set_impedance(self, gains: Gains) -> None:
        self.K, self.D = gains.K, gains.D


    def advance(self) -> RobotState:
        t_end = self.t + self.frame_dt
        pending = sorted(self._targets, key=lambda x: x[0])
        n = int(round(self.frame_dt / self._dt))
        a = 1.0 - np.exp(-self._dt / self.tau)
        a10 = 1.0 - np.exp(-10 * self._dt / self.tau)
        for k in range(1, n + 1):
            tk = self.t + k * self._dt
            while pending and pending[0][0] + self.command_delay_s <= tk + 1e-9:
                p = pending.pop(0)
                self._target = (p[1], p[2])
            tgt, g = self._target
            self.pose[:3] += a * (tgt[:3] - self.pose[:3])
            self.grip += a * (g - self.grip)
            if k % 10 == 0:  # rotations every 10 ms: enough for a lag model, 10x cheaper
                r_now = Rotation.from_rotvec(self.pose[3:6])
                err = (Rotation.from_rotvec(tgt[3:6]) * r_now.inv()).as_rotvec()
                self.pose[3:6] = (Rotation.from_rotvec(a10 * err) * r_now).as_rotvec()
        self._targets = pending  # not yet in effect (command delay)
        self.t = t_end
        return self.get_state()

    def close(self) -> None:
        pass


class RealtimeKinematicBackend(KinematicBackend):
    """:class:`KinematicBackend` on the wall clock, like a real arm: time passes while the loop
    thinks.  ``advance()`` sleeps to the next frame boundary; a late loop finds the arm having
    moved on (frames are simulated up to now, the last target held).  For checking real-time
    behaviour (async inference, latency) without hardware."""

    realtime = True

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        self._t0 = time.monotonic()
        return super().reset(seed, options)

    def now(self) -> float:
        return time.monotonic() - self._t0

    def advance(self) -> RobotState:
        state = super().advance()
        delay = self.t - self.now()
        if delay > 0:
            time.sleep(delay)
        while self.now() - self.t >= self.frame_dt:  # the loop was late: the arm did not wait
            state = super().advance()
        return state


def _import_franky():
    """The `franky` module, or a one-line BridgeError naming the package to install."""
    try:
        import franky
    except ImportError as e:
        raise BridgeError(f"the Franka back-end needs the franky-control package >= 2 "
                          f"(pip install 'franky-control>=2'; {e})") from None
    if not hasattr(franky, "CartesianImpedanceTracker"):
        found = getattr(franky, "__version__", "an older version")
        raise BridgeError(f"the Franka back-end needs franky-control >= 2.0 (CartesianImpedanceTracker); found {found}")
    return franky


class FrankyBackend(_NoTaskBackend):
    """A Franka (Panda / FR3) through `franky` >= 2: Cartesian impedance with streamed targets.

    One long-lived ``CartesianImpedanceTracker`` runs franky's 1 kHz Cartesian impedance controller;
    ``advance()`` feeds it the queued 100 Hz targets at their times (``set_target``) and
    ``set_impedance`` sends the full diagonal stiffness *and* damping
    (``CartesianImpedanceGains.diagonal``) every time it is called, which franky smooths with
    ``gains_time_constant``.  The gripper is commanded (``move_async``) only when the requested
    width changes by more than ``gripper_deadband``.  Forces: ``O_F_ext_hat_K`` (base frame)
    rotated into the EE frame.  ``realtime=False`` relaxes libfranka's real-time requirement
    (franky-sim, a dev PC).  ``close()`` ends the controller with franky's ``TorqueStopMotion``
    (``tracker.stop()``), which damps the arm to rest.
    """

    realtime = True
    done = False  # the operator ends an episode on the robot; a reflex stops ``advance`` with an error

    def __init__(self, host: str, use_gripper: bool = True, fps: float = 30.0, relative_dynamics_factor: float = 0.1,
                 gripper_speed: float = 0.05, gripper_deadband: float = 0.002, gains_time_constant: float = 0.05,
                 realtime: bool = True, gains: Gains | None = None):
        from bridge.control.gains import profile

        franky = _import_franky()
        self._franky = franky
        self.host = host
        rt = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        self.robot = franky.Robot(host, realtime_config=rt)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = relative_dynamics_factor
        self.gripper = franky.Gripper(host) if use_gripper else None
        self.frame_dt = 1.0 / fps
        self.gains = gains or profile("teleop")
        self._gains_time_constant = gains_time_constant
        self.tracker = self._start_tracker()
        self._gripper_speed = gripper_speed
        self._deadband = gripper_deadband
        self._last_grip_cmd: float | None = None
        self._queue: list[tuple[float, np.ndarray, float]] = []
        self._t0 = time.monotonic()
        self._next_frame = self._t0

    def _start_tracker(self):
        """The impedance controller, seeded by franky at the current pose (the arm does not jump)."""
        return self._franky.CartesianImpedanceTracker(self.robot, gains=self._franky_gains(self.gains),
                                                      gains_time_constant=self._gains_time_constant)

    def _franky_gains(self, gains: Gains):
        return self._franky.CartesianImpedanceGains.diagonal(gains.K, gains.D)

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        """Clear the queued targets and restart the clock (a real arm has no seed); after a reflex
        stopped the controller, recover from the error and start a fresh one at the current pose."""
        if not self.tracker.is_running:
            self.robot.recover_from_errors()
            self.tracker = self._start_tracker()
        self._queue.clear()
        self._last_grip_cmd = None
        self._t0 = time.monotonic()
        self._next_frame = self._t0
        return self.get_state()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def get_state(self) -> RobotState:
        ee = self.robot.current_cartesian_state.pose.end_effector_pose
        pos = np.array(ee.translation, dtype=np.float64).reshape(3)
        rot = Rotation.from_quat(np.array(ee.quaternion, dtype=np.float64).reshape(4))  # x, y, z, w
        f_base = np.array(self.robot.state.O_F_ext_hat_K, dtype=np.float64).reshape(6)[:3].copy()
        width = float(self.gripper.width) if self.gripper is not None else 0.0
        return RobotState(self.now(), np.concatenate([pos, rot.as_rotvec()]), width, rot.inv().apply(f_base))

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        """Queue a target for time ``t`` (backend clock); ``advance`` sends it when that time comes."""
        self._queue.append((float(t), np.asarray(pose, dtype=np.float64).reshape(6).copy(), float(gripper)))

    def _send(self, pose: np.ndarray, gripper: float) -> None:
        f = self._franky
        self.tracker.set_target(f.Affine(pose[:3], Rotation.from_rotvec(pose[3:6]).as_quat()))
        last = self._last_grip_cmd
        if self.gripper is not None and (last is None or abs(gripper - last) > self._deadband):
            self.gripper.move_async(float(gripper), self._gripper_speed)
            self._last_grip_cmd = float(gripper)

    def set_impedance(self, gains: Gains) -> None:
        """Send ``gains`` to the controller now (the loop calls this on every change of expert)."""
        self.gains = gains
        self.tracker.set_gains(gains=self._franky_gains(gains))

    def advance(self) -> RobotState:
        """Stream the queued targets at their times, then wait out the frame."""
        if not self.tracker.is_running:
            raise BridgeError(f"Franka at {self.host}: the controller stopped (reflex or error); check the robot, "
                              "then start again (the next reset recovers)")
        self._next_frame += self.frame_dt
        for t, pose, grip in sorted(self._queue, key=lambda x: x[0]):
            delay = (self._t0 + t) - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._send(pose, grip)
        self._queue.clear()
        delay = self._next_frame - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        return self.get_state()

    def close(self) -> None:
        """Stop the controller (franky's TorqueStopMotion brings the arm to rest); best effort."""
        try:
            self.tracker.stop()
        except Exception:  # a faulted controller re-raises its stored error here: nothing left to stop
            pass
