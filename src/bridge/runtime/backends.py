"""Robot back-ends: the three calls a control loop needs, for the sim and for a real arm.

A back-end reports the robot's state, accepts a stream of Cartesian targets (with the time each
is meant for) and sets the impedance gains; ``advance()`` lets one observation frame pass (the sim
steps its physics; a real robot waits for the wall clock).  The loop, the teleop recorder and the
evaluation code talk only to this interface, so the path to a Franka is the path the sim tests.

- :class:`SimBackend` wraps a `bridge.sim` environment (its 1 kHz impedance controller).
- :class:`KinematicBackend` is a dependency-free ideal arm (first-order tracking, virtual spring
  force), for dry runs and for exercising the loop where MuJoCo is not wanted;
  :class:`RealtimeKinematicBackend` is the same arm on the wall clock.
- :class:`FrankyBackend` drives a Franka through `franky` (import-guarded; not run in CI).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from bridge.errors import BridgeError


@dataclass
class RobotState:
    """One observation of the robot: time, EE pose (pos3 + rotvec3), gripper width, EE force."""

    t: float
    pose: np.ndarray
    gripper: float
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    obs: dict = field(default_factory=dict)  # full observation (cameras, scene state) as the source gave it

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
    frame_dt: float

    def get_state(self) -> RobotState: ...

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None: ...

    def set_impedance(self, K: np.ndarray, D: np.ndarray) -> None: ...

    def advance(self) -> RobotState: ...

    def close(self) -> None: ...


def _state_from_obs(obs: dict) -> RobotState:
    pose = np.concatenate([np.asarray(obs["robot0_eef_pos"], dtype=np.float64).reshape(3),
                           np.asarray(obs["robot0_eef_rot_axis_angle"], dtype=np.float64).reshape(3)])
    force = np.asarray(obs.get("robot0_eef_force", np.zeros(3)), dtype=np.float64).reshape(3)
    return RobotState(float(obs["timestamp"]), pose, float(np.asarray(obs["robot0_gripper_width"]).reshape(-1)[0]), force, obs)


class SimBackend:
    """A `bridge.sim` environment as a robot.

    Targets given with ``set_target`` between two ``advance`` calls are handed to the env as one
    timestamped chunk (``env.set_action_chunk``) before it steps a frame, so the env's impedance
    controller sees exactly the 100 Hz reference the interpolator produced.
    """

    def __init__(self, env, reset_seed: int | None = None, reset_options: dict | None = None,
                 stop_on_success: bool = False):
        self.env = env
        self.stop_on_success = stop_on_success  # evaluation: a trial ends once the task is done
        self.frame_dt = 1.0 / float(getattr(env, "fps", 30))
        self._pending: list[tuple[float, np.ndarray, float]] = []
        self._state: RobotState | None = None
        self.info: dict = {}
        self.terminated = False
        self.truncated = False
        if reset_seed is not None or reset_options is not None:
            self.reset(seed=reset_seed, options=reset_options)

    @classmethod
    def make(cls, task: str, seed: int = 0, obs_mode: str = "lowdim", image_size: int = 96, **reset_options) -> "SimBackend":
        from bridge.sim import make_env

        env = make_env(task, obs_mode=obs_mode, image_size=image_size, seed=seed)
        return cls(env, reset_seed=seed, reset_options=reset_options or None)

    def reset(self, seed: int | None = None, options: dict | None = None) -> RobotState:
        obs, info = self.env.reset(seed=seed, options=options)
        self._pending.clear()
        self.info = dict(info)
        self.terminated = self.truncated = False
        self._state = _state_from_obs(obs)
        return self._state

    @property
    def done(self) -> bool:
        if self.stop_on_success and bool(self.info.get("success", False)):
            return True
        return self.terminated or self.truncated

    def default_safety(self):
        """Safety limits matching the env's own workspace and gripper range."""
        from bridge.control.safety import SafetyConfig

        cfg = getattr(self.env, "cfg", None)
        if cfg is None:
            return SafetyConfig()
        return SafetyConfig(workspace_low=list(cfg.workspace_low), workspace_high=list(cfg.workspace_high),
                            gripper_max=float(cfg.max_gripper_width))

    def get_state(self) -> RobotState:
        if self._state is None:
            raise BridgeError("SimBackend: call reset() before get_state()")
        return self._state

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        self._pending.append((float(t), np.asarray(pose, dtype=np.float64).reshape(6), float(gripper)))

    def set_impedance(self, K: np.ndarray, D: np.ndarray) -> None:
        self.env.set_impedance(np.asarray(K, dtype=np.float64), np.asarray(D, dtype=np.float64))

    def advance(self) -> RobotState:
        if self._pending:
            ts = np.array([p[0] for p in self._pending])
            poses = np.stack([p[1] for p in self._pending])
            grips = np.array([p[2] for p in self._pending])
            self.env.set_action_chunk(ts, poses, grips)
            self._pending.clear()
        obs, _reward, terminated, truncated, info = self.env.step_frame()
        self.info = dict(info)
        self.terminated, self.truncated = bool(terminated), bool(truncated)
        self._state = _state_from_obs(obs)
        return self._state

    def outcome(self) -> dict:
        """The env's verdict on the episode (label, score, success, faulted; ``contact``: how the
        contact phase went, where the task measures it)."""
        out: dict[str, Any] = {}
        try:
            o = self.env.evaluate()
            out.update({"outcome": getattr(o, "label", str(o)), "score": float(getattr(o, "score", 0.0)),
                        "success": bool(getattr(o, "success", False))})
        except Exception:  # env without evaluate(): fall back to the last info
            for k in ("outcome", "score", "success"):
                if k in self.info:
                    out[k] = self.info[k]
        contact = getattr(self.env, "contact_stats", None)
        if contact is not None and (stats := contact()):
            out["contact"] = stats
        out["faulted"] = bool(self.info.get("faulted", False))
        if self.info.get("fault_reason"):
            out["fault_reason"] = str(self.info["fault_reason"])
        return out

    def close(self) -> None:
        close = getattr(self.env, "close", None)
        if close is not None:
            close()


class KinematicBackend:
    """An ideal arm: the pose follows the latest target with a first-order lag ``tau``.

    The reported force is the virtual spring force K * (target - pose) in the EE frame, so a loop
    that logs force sees the gap Delta = x_d - x the paper talks about.  No physics, no contact.
    """

    def __init__(self, start_pose: np.ndarray | None = None, gripper: float = 0.08, fps: float = 30.0,
                 tau: float = 0.03, rate_hz: float = 1000.0, command_delay_s: float = 0.0, obs_extra: dict | None = None):
        self.frame_dt = 1.0 / fps
        self.tau = float(tau)
        self.command_delay_s = float(command_delay_s)  # a target sent for time t takes effect at t + delay
        self._dt = 1.0 / rate_hz
        self._start = np.asarray(start_pose if start_pose is not None else [0.4, 0.0, 0.3, np.pi, 0.0, 0.0], dtype=np.float64)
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

    def get_state(self) -> RobotState:
        tgt = self._target[0]
        r = Rotation.from_rotvec(self.pose[3:6])
        force_world = self.K[:3] * (tgt[:3] - self.pose[:3])
        obs = dict(self._extra)
        return RobotState(self.t, self.pose.copy(), self.grip, r.inv().apply(force_world), obs)

    def set_target(self, pose: np.ndarray, gripper: float, t: float) -> None:
        self._targets.append((float(t), np.asarray(pose, dtype=np.float64).reshape(6).copy(), float(gripper)))

    def set_impedance(self, K: np.ndarray, D: np.ndarray) -> None:
        self.K = np.asarray(K, dtype=np.float64).reshape(6).copy()
        self.D = np.asarray(D, dtype=np.float64).reshape(6).copy()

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
    try:
        import franky
    except ImportError as e:  # pragma: no cover - only on a robot PC
        raise BridgeError("the Franka back-end needs the 'franky' package (pip install 'franky-control>=2') and a reachable FCI") from e
    if not hasattr(franky, "CartesianImpedanceTracker"):  # pragma: no cover
        raise BridgeError(f"the Franka back-end needs franky-control >= 2.0 (CartesianImpedanceTracker); found {getattr(franky, '__version__', 'an older version')}")
    return franky


class FrankyBackend:  # pragma: no cover - needs a Franka (or franky-sim); documented in docs/runtime.md
    """A Franka (Panda / FR3) through `franky` >= 2: Cartesian impedance with streamed targets.

    One long-lived ``CartesianImpedanceTracker`` runs franky's 1 kHz Cartesian impedance controller;
    ``advance()`` feeds it the queued 100 Hz targets at their times (``set_target``) and
    ``set_impedance`` sends the full diagonal stiffness *and* damping
    (``CartesianImpedanceGains.diagonal``), which franky smooths with ``gains_time_constant``.
    The gripper is commanded (``move_async``) only when the requested width changes by more than
    ``gripper_deadband``.  Forces: ``O_F_ext_hat_K`` (base frame) rotated into the EE frame.
    ``realtime=False`` relaxes libfranka's real-time requirement (franky-sim, a dev PC).
    """

    def __init__(self, host: str, use_gripper: bool = True, fps: float = 30.0, relative_dynamics_factor: float = 0.1,
                 gripper_speed: float = 0.05, gripper_deadband: float = 0.002, gains_time_constant: float = 0.05,
                 realtime: bool = True, gains=None):
        from bridge.control.gains import profile

        franky = _import_franky()
        self._franky = franky
        rt = franky.RealtimeConfig.Enforce if realtime else franky.RealtimeConfig.Ignore
        self.robot = franky.Robot(host, realtime_config=rt)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = relative_dynamics_factor
        self.gripper = franky.Gripper(host) if use_gripper else None
        self.frame_dt = 1.0 / fps
        g = gains or profile("teleop")
        self.K, self.D = g.K.copy(), g.D.copy()
        self.tracker = franky.CartesianImpedanceTracker(self.robot, gains=self._gains(self.K, self.D),
                                                        gains_time_constant=gains_time_constant)
        self._gripper_speed = gripper_speed
        self._deadband = gripper_deadband
        self._last_grip_cmd: float | None = None
        self._queue: list[tuple[float, np.ndarray, float]] = []
        self._t0 = time.monotonic()
        self._next_frame = self._t0

    def _gains(self, K: np.ndarray, D: np.ndarray):
        return self._franky.CartesianImpedanceGains.diagonal(np.asarray(K, dtype=np.float64), np.asarray(D, dtype=np.float64))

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
        if self.gripper is not None and (self._last_grip_cmd is None or abs(gripper - self._last_grip_cmd) > self._deadband):
            self.gripper.move_async(float(gripper), self._gripper_speed)
            self._last_grip_cmd = float(gripper)

    def set_impedance(self, K: np.ndarray, D: np.ndarray) -> None:
        self.K = np.asarray(K, dtype=np.float64).reshape(6).copy()
        self.D = np.asarray(D, dtype=np.float64).reshape(6).copy()
        self.tracker.set_gains(gains=self._gains(self.K, self.D))

    def advance(self) -> RobotState:
        """Stream the queued targets at their times, then wait out the frame."""
        if not self.tracker.is_running:
            raise BridgeError("Franka controller stopped (reflex or error): check the robot, then recover_from_errors()")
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
        try:
            self.tracker.stop()
        except Exception:
            pass
