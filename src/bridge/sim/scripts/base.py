"""What every scripted demonstrator shares: minimum-jerk segments, a person's style, the runner.

The demonstrators, a "human" with the handheld device and a teleoperator, follow the same plan: a
sequence of minimum-jerk segments whose goals are computed, when a segment starts, from what the
person sees (object and fixture poses), so the motion is a smooth function of the observable state
with per-episode variation in speed, approach height and grasp point.  They differ where the
paper's two data sources differ:

* ``handheld``: the device is in a human hand — rigid (``SimConfig.hand_stiffness``) — so in contact
  the hand applies whatever force the task needs and the *achieved* pose lands on the contact
  surface; only that observed pose is recorded (through :mod:`bridge.sim.slam`).
* ``teleop``: the operator commands *desired* poses to the impedance controller at teleop
  stiffness and, watching the scene, keeps pushing past the contact surface until the part seats;
  slower and less varied than handheld (the paper's timing table), both x_d and x are recorded.

On a robot with a calibration error (robot B) the people plan in the world they see — the wrist
camera shows the parts relative to the real gripper — and turn each goal into a command through
``env.view_to_command`` (from where the robot reports it is); replanning at each segment closes
the loop, as a teleoperator's eyes do.  On a calibrated robot both maps are the identity.
Task plans live beside this module (:mod:`.battery`, :mod:`.pulley`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from bridge.control import rotations as R


def min_jerk(tau: np.ndarray) -> np.ndarray:
    tau = np.minimum(np.maximum(tau, 0.0), 1.0)  # np.clip(tau, 0, 1), without its wrapper's overhead
    return tau ** 3 * (10 - 15 * tau + 6 * tau ** 2)


@dataclass
class Segment:
    """Minimum-jerk move from ``start`` to ``goal`` (pose6) in ``duration`` s, width ramped likewise."""

    name: str
    t0: float
    duration: float
    start: np.ndarray
    goal: np.ndarray
    w0: float
    w1: float
    push_rate: float = 0.0  # m/s: after reaching goal keep descending (pushing) at this rate
    push_limit: float = 0.0  # m: how far past the goal the push may go

    def __post_init__(self):
        self._q = R.rotvec_to_quat(np.stack([self.start[3:6], self.goal[3:6]]))

    @property
    def t1(self) -> float:
        return self.t0 + self.duration

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        s = min_jerk((t - self.t0) / max(self.duration, 1e-6))
        pos = self.start[:3] + s[:, None] * (self.goal[:3] - self.start[:3])
        if self.push_rate > 0:
            extra = np.clip((t - self.t0) * self.push_rate, 0.0, self.push_limit)
            frac = np.clip((t - self.t0) / max(self.duration, 1e-6), 0, 1)
            pos = self.start[:3] + (self.goal[:3] - self.start[:3]) * frac[:, None]
            pos[:, 2] -= extra
        rot = R.quat_to_rotvec(R.slerp(self._q[0], self._q[1], np.minimum(np.maximum(s, 0.0), 1.0)))
        w = self.w0 + s * (self.w1 - self.w0)
        return np.concatenate([pos, rot], axis=1), w


@dataclass
class Style:
    """Per-episode variation of the person demonstrating."""

    speed: float  # m/s of the free-space moves
    approach_height: float  # m above the object before descending
    transfer_height: float  # m of clearance during transfer
    grasp_depth: float  # m from the object's top to the TCP
    grip_force: float  # N per finger (human squeeze; the robot uses its own limit)
    open_width: float  # m
    pause: float  # s, typical dwell between moves
    push_rate: float  # m/s, descending while pushing into contact
    push_past: float  # m, how far past the seat the person is prepared to push
    reaction: float  # s, time to notice the part has seated
    yaw_jitter: float  # rad


def sample_style(kind: str, rng: np.random.Generator) -> Style:
    if kind == "handheld":  # fast, varied
        return Style(speed=rng.uniform(0.10, 0.16), approach_height=rng.uniform(0.03, 0.06),
                     transfer_height=rng.uniform(0.03, 0.06), grasp_depth=rng.uniform(0.015, 0.018),
                     grip_force=rng.uniform(9.0, 13.0), open_width=rng.uniform(0.028, 0.04),
                     pause=rng.uniform(0.15, 0.35), push_rate=rng.uniform(0.015, 0.025),
                     push_past=rng.uniform(0.0015, 0.0025), reaction=rng.uniform(0.08, 0.2),
                     yaw_jitter=rng.uniform(-0.15, 0.15))
    # teleop (full / support / eval): ~2.5x slower, less varied, pushes past the seat until it clicks
    return Style(speed=rng.uniform(0.045, 0.055), approach_height=rng.uniform(0.04, 0.05),
                 transfer_height=rng.uniform(0.04, 0.05), grasp_depth=rng.uniform(0.016, 0.017),
                 grip_force=0.0, open_width=rng.uniform(0.032, 0.036), pause=rng.uniform(0.4, 0.6),
                 push_rate=rng.uniform(0.010, 0.014), push_past=0.035, reaction=rng.uniform(0.2, 0.35),
                 yaw_jitter=rng.uniform(-0.05, 0.05))


class Script:
    """Base runner: a queue of segment builders, each called with the env when the previous ends."""

    lookahead = 0.2  # s of future targets sent with each chunk (sent every 0.1 s)

    def __init__(self, env, rng: np.random.Generator, kind: str, style: Style | None = None):
        self.env, self.rng, self.kind = env, rng, kind
        self.style = style or sample_style("handheld" if kind == "handheld" else "teleop", rng)
        self.steps = self.plan()
        self.seg: Segment | None = None
        self.done = False
        self.cmd_pose = env.desired_pose()
        self.cmd_width = env.gripper_width()

    def plan(self) -> list:
        raise NotImplementedError

    def _start_next(self, t: float) -> None:
        while self.steps:
            builder = self.steps.pop(0)
            seg = builder(t)
            if seg is not None:
                self.seg = seg
                return
        self.seg = None
        self.done = True

    def segment_over(self, t: float) -> bool:
        return t >= self.seg.t1 - 1e-9

    def chunk(self, t: float):
        """Targets from now to now + lookahead at 100 Hz (a policy-like chunk)."""
        if self.seg is None or self.segment_over(t):
            self._start_next(t)
        if self.seg is None:
            return None
        times = t + np.arange(0.0, self.lookahead + 1e-9, 0.01)
        poses, widths = self.seg.at(times)
        self.cmd_pose, self.cmd_width = poses[0], float(widths[0])
        return times, poses, widths

    # helpers
    def move(self, name: str, goal: np.ndarray, w1: float | None = None, speed: float | None = None,
             min_time: float = 0.3):
        def build(t: float) -> Segment:
            start = self.cmd_pose.copy()
            g = goal() if callable(goal) else goal
            dist = float(np.linalg.norm(g[:3] - start[:3]))
            ang = float((Rotation.from_rotvec(g[3:6]) * Rotation.from_rotvec(start[3:6]).inv()).magnitude())
            v = speed or self.style.speed
            dur = max(min_time, 1.875 * dist / v, ang / 1.0)  # min-jerk peak speed = 1.875 x mean
            w = self.cmd_width if w1 is None else (w1() if callable(w1) else w1)
            return Segment(name, t, dur, start, g, self.cmd_width, w)
        return build

    def wait(self, name: str, duration: float, w1: float | None = None):
        def build(t: float) -> Segment:
            p = self.cmd_pose.copy()
            w = self.cmd_width if w1 is None else w1
            return Segment(name, t, duration, p, p, self.cmd_width, w)
        return build
