"""Teleoperation with a handheld pose device, and recording of teleop/support episodes.

The paper's dual-mode device (DM-UMI) streams a 6-DoF pose (SLAM camera) and a gripper width
(encoder).  In teleop mode its *relative* motion drives the robot: while the clutch is engaged the
robot target moves by the device's displacement since engagement (scaled, in the robot base frame);
releasing the clutch freezes the target, so the operator can re-grip and re-engage without the
robot jumping.  Targets pass through the safety layer; the 100 Hz interpolator smooths them for the
controller.  :func:`record_episode` logs what a teleop episode must hold for BRIDGE's support
expert: the *desired* targets sent (``action``) next to the *observed* robot state (+ force,
cameras, scene state, ground-truth phase where the sim has it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from bridge.control.gains import Gains
from bridge.control.interpolation import InterpolatorConfig, TrajectoryInterpolator
from bridge.control.safety import SafetyConfig, SafetyLayer
from bridge.errors import BridgeError
from bridge.runtime.backends import Backend


@dataclass
class DeviceSample:
    t: float
    pose: np.ndarray  # (6,) device pose in its own (SLAM) frame: pos3 + rotvec3
    gripper: float  # gripper width from the encoder (m)
    engaged: bool  # clutch pressed


class PoseDevice(Protocol):
    done: bool  # the device has nothing more to send (a script that finished); a hand-held device: always False

    def read(self, t: float) -> DeviceSample: ...


class ScriptedDevice:
    """A device that replays a timed script: poses (slerp/linear), gripper widths and clutch state.

    Pose and gripper are interpolated between script points; the clutch holds the value of the
    latest point at or before ``t``.  Used by tests and by `bridge record` without hardware.
    """

    done = False  # after the script's end it holds the last point

    def __init__(self, times, poses, grippers, engaged):
        self.times = np.asarray(times, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        self.grippers = np.asarray(grippers, dtype=np.float64).reshape(-1)
        self.engaged = np.asarray(engaged, dtype=bool).reshape(-1)
        n = len(self.times)
        same = n == len(self.poses) == len(self.grippers) == len(self.engaged)
        if not same or n < 2 or np.any(np.diff(self.times) <= 0):
            raise BridgeError("ScriptedDevice: times/poses/grippers/engaged must have the same length >= 2, "
                              "times increasing")
        self._slerp = Slerp(self.times, Rotation.from_rotvec(self.poses[:, 3:]))

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])

    def read(self, t: float) -> DeviceSample:
        tq = float(np.clip(t, self.times[0], self.times[-1]))
        pos = np.array([np.interp(tq, self.times, self.poses[:, i]) for i in range(3)])
        rot = self._slerp([tq]).as_rotvec()[0]
        i = max(int(np.searchsorted(self.times, tq, side="right")) - 1, 0)
        grip = float(np.interp(tq, self.times, self.grippers))
        return DeviceSample(float(t), np.concatenate([pos, rot]), grip, bool(self.engaged[i]))

    @classmethod
    def demo_pattern(cls, duration: float = 6.0, origin=(0.1, -0.2, 1.0, 0.0, 0.0, 0.0), down: float = 0.04,
                     lateral: float = 0.03, gripper: float = 0.08, close_to: float = 0.06) -> ScriptedDevice:
        """A generic operator motion: lateral move, clutch release/re-grip (device moves back while
        released), then down while closing the gripper.  Relative motion only matters."""
        o = np.asarray(origin, dtype=np.float64)

        def p(dx=0.0, dy=0.0, dz=0.0, rz=0.0):
            q = o.copy()
            q[:3] += [dx, dy, dz]
            q[3:] = (Rotation.from_rotvec([0, 0, rz]) * Rotation.from_rotvec(o[3:])).as_rotvec()
            return q

        d = duration
        times = [0.0, 0.1 * d, 0.35 * d, 0.4 * d, 0.5 * d, 0.55 * d, 0.9 * d, d]
        poses = [p(), p(), p(dx=lateral, rz=0.1), p(dx=lateral, rz=0.1), p(), p(), p(dz=-down), p(dz=-down)]
        grips = [gripper, gripper, gripper, gripper, gripper, gripper, close_to, close_to]
        engaged = [False, True, True, False, False, True, True, True]
        return cls(times, poses, grips, engaged)


class SimOperator:
    """The sim's scripted teleoperator (`bridge.sim.scripts`) held as a handheld device.

    It watches the scene (the script plans from the env's state) and moves the device along the
    targets a teleoperator would command; the device frame is the robot base frame and the clutch
    is held throughout.  ``done`` turns True when the script has finished.
    """

    def __init__(self, env, seed: int = 0, kind: str = "teleop"):
        from bridge.sim.scripts import make_script

        self.env = env
        try:
            self.script = make_script(env, np.random.default_rng(seed), kind)
        except KeyError:
            raise BridgeError(f"the sim has no scripted operator for task {getattr(env, 'task_name', '?')!r}; "
                              "use a real device (bridge.runtime.teleop.PoseDevice)") from None
        self.done = False
        self._last = (np.asarray(env.desired_pose(), dtype=np.float64).copy(), float(env.gripper_width()))

    def read(self, t: float) -> DeviceSample:
        if not self.done:
            c = self.script.chunk(self.env.time)
            if c is None:
                self.done = True
            else:
                self._last = (np.asarray(c[1][0], dtype=np.float64), float(c[2][0]))
        return DeviceSample(float(t), self._last[0].copy(), self._last[1], True)


@dataclass
class TeleopConfig:
    translation_scale: float = 1.0
    rotation_scale: float = 1.0
    device_to_robot: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])  # rotvec: device axes -> robot base


class TeleopMapper:
    """Device samples -> robot targets by relative motion with a clutch; safety-limited."""

    def __init__(self, config: TeleopConfig | None = None, safety: SafetyLayer | None = None):
        self.config = config or TeleopConfig()
        self.safety = safety or SafetyLayer()
        self._M = Rotation.from_rotvec(self.config.device_to_robot)
        self.target: np.ndarray | None = None
        self.gripper = 0.0
        self._engaged = False
        self._anchor = None  # (device sample, robot target pose, robot gripper) at engagement

    def reset(self, robot_pose: np.ndarray, gripper: float) -> None:
        self.target = np.asarray(robot_pose, dtype=np.float64).reshape(6).copy()
        self.gripper = float(gripper)
        self._engaged = False
        self._anchor = None

    @property
    def engaged(self) -> bool:
        return self._engaged

    def update(self, s: DeviceSample) -> tuple[np.ndarray, float]:
        if self.target is None:
            raise BridgeError("TeleopMapper: call reset(robot_pose, gripper) first")
        if s.engaged and not self._engaged:  # engage: anchor here, the target does not move
            self._anchor = (s, self.target.copy(), self.gripper)
        self._engaged = s.engaged
        if not s.engaged:
            return self.target.copy(), self.gripper
        d0, r0, g0 = self._anchor
        c, M = self.config, self._M
        dp = M.apply(s.pose[:3] - d0.pose[:3]) * c.translation_scale
        dR = Rotation.from_rotvec(s.pose[3:]) * Rotation.from_rotvec(d0.pose[3:]).inv()  # device-frame delta
        dR_robot = Rotation.from_rotvec(M.apply(dR.as_rotvec()) * c.rotation_scale)
        want = np.concatenate([r0[:3] + dp, (dR_robot * Rotation.from_rotvec(r0[3:])).as_rotvec()])
        grip = g0 + (s.gripper - d0.gripper)
        safe = self.safety.filter_target(want, grip, s.t, self.target)
        if safe is not None:
            self.target, self.gripper = safe
        return self.target.copy(), self.gripper


def record_episode(backend: Backend, device: PoseDevice, duration_s: float, gains: Gains | None = None,
                   mapper: TeleopMapper | None = None, interpolator: InterpolatorConfig | None = None,
                   safety: SafetyConfig | None = None) -> dict[str, np.ndarray]:
    """Teleoperate ``backend`` from ``device`` for ``duration_s``; return the episode's arrays.

    Arrays (UMI keys): observed ``robot0_eef_pos``/``rot_axis_angle``/``gripper_width``,
    ``robot0_eef_force``, ``action`` (the desired target sent at that frame: pos3 + rotvec3 +
    gripper), ``timestamp`` (s since start), and ``camera0_rgb``/``scene_state``/``support_label``
    when the back-end provides them.
    """
    mapper = mapper or TeleopMapper(safety=SafetyLayer(safety))
    interp = TrajectoryInterpolator(interpolator)
    if gains is not None:
        backend.set_impedance(gains)
    state = backend.get_state()
    t0 = state.t
    mapper.reset(state.pose, state.gripper)
    interp.reset(state.pose, state.gripper, state.t)
    cols: dict[str, list] = {k: [] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width",
                                             "robot0_eef_force", "action", "timestamp")}
    extra: dict[str, list] = {}
    n_frames = int(round(duration_s / backend.frame_dt))
    for _ in range(n_frames):
        sample = device.read(state.t - t0)
        if device.done or backend.done:
            break
        target, grip = mapper.update(sample)
        cols["robot0_eef_pos"].append(state.pose[:3])
        cols["robot0_eef_rot_axis_angle"].append(state.pose[3:6])
        cols["robot0_gripper_width"].append([state.gripper])
        cols["robot0_eef_force"].append(state.force)
        cols["action"].append(np.concatenate([target, [grip]]))
        cols["timestamp"].append(state.t - t0)
        for k in ("camera0_rgb", "scene_state"):
            if k in state.obs:
                extra.setdefault(k, []).append(np.asarray(state.obs[k]))
        if state.phase is not None:
            extra.setdefault("support_label", []).append(state.phase)
        t_next = state.t + backend.frame_dt
        interp.set_chunk([t_next], target[None], [grip], state.t)
        for tk in interp.ticks(state.t, t_next):
            pose, g = interp.step(tk)
            backend.set_target(pose, g, tk)
        state = backend.advance()
    n = len(cols["timestamp"])
    if n == 0:
        raise BridgeError("record_episode: no frames recorded (the device or back-end finished at once)")
    out = {k: np.asarray(v, dtype=np.float64 if k == "timestamp" else np.float32) for k, v in cols.items()}
    for k, v in extra.items():
        if len(v) == n:
            out[k] = np.asarray(v, dtype=np.uint8 if k in ("camera0_rgb", "support_label") else np.float32)
    return out


def record_to_buffer(path, episodes: list[dict], metas: list) -> int:
    """Append recorded episodes to a replay buffer (created if absent); returns its episode count."""
    from pathlib import Path

    from bridge.data.replay_buffer import ReplayBuffer

    path = Path(path)
    rb = ReplayBuffer.open(path, mode="a") if path.exists() else ReplayBuffer.create(path)
    try:
        for ep, meta in zip(episodes, metas):
            rb.add_episode(ep, meta)
        return rb.n_episodes
    finally:
        rb.close()
