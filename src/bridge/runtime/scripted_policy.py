"""A deterministic scripted policy with the BridgePolicy step interface.

It moves the end effector toward a goal pose at a fixed speed and reports the support expert (and
its gains) once the gate says the goal region is near.  It has no network: the server, the loop
and the benchmarks use it to measure and test the run-time path on its own, and `bridge serve
scripted:` serves it so a robot integration can be checked before any checkpoint exists.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.spatial.transform import Rotation, Slerp
from scipy.special import expit

from bridge.control.gains import Gains, profile
from bridge.data.schema import START_POSE
from bridge.policy.interface import PolicyOutput, step_each


class ScriptedPolicy:
    """Straight-line motion to ``goal`` (pos3 + rotvec3) at ``speed`` m/s; support near the goal.

    ``goal=None``: 3 cm below the window's start pose (a harmless move wherever the arm starts).

    ``gate`` per action = 1 when that action's position is within ``support_radius`` of the goal
    (smoothly, via a logistic of width 5 mm); the active expert is "support" when the first gate
    value exceeds ``eta``.  ``calls`` counts steps; ``last_window`` keeps the last input.
    """

    def __init__(self, goal=None, speed: float = 0.05, horizon: int = 24,
                 action_dt: float = 0.1, support_radius: float = 0.03, eta: float = 0.5, gripper: float = 0.08,
                 gains: dict[str, Gains] | None = None):
        self.goal = None if goal is None else np.asarray(goal, dtype=np.float64).reshape(6)
        self.speed, self.horizon, self.action_dt = float(speed), int(horizon), float(action_dt)
        self.support_radius, self.eta, self.gripper = float(support_radius), float(eta), float(gripper)
        self.gains = gains or {"base": profile("high"), "support": profile("low")}
        self.calls = 0
        self.resets = 0
        self.last_window: dict | None = None

    @property
    def metadata(self) -> dict:
        return {"policy": "scripted", "action_horizon": self.horizon, "action_dt": self.action_dt, "fps": 30.0,
                "experts": {k: g.to_dict() for k, g in self.gains.items()}}

    def fork(self) -> ScriptedPolicy:
        return copy.copy(self)  # reset() reassigns every per-episode attribute

    def reset(self, seed: int | None = None) -> None:
        self.resets += 1
        self.last_window = None

    @classmethod
    def step_batch(cls, policies: Sequence[ScriptedPolicy], windows: Sequence[Mapping[str, np.ndarray]],
                   ts: Sequence[float]) -> list[PolicyOutput]:
        return step_each(policies, windows, ts)

    def step(self, window: Mapping[str, np.ndarray], t: float) -> PolicyOutput:
        self.calls += 1
        self.last_window = window
        goal = self.goal
        if goal is None:
            goal = np.asarray(window[START_POSE], dtype=np.float64).reshape(6) + [0.0, 0.0, -0.03, 0.0, 0.0, 0.0]
        p0 = np.asarray(window["robot0_eef_pos"], dtype=np.float64)[-1]
        r0 = np.asarray(window["robot0_eef_rot_axis_angle"], dtype=np.float64)[-1]
        d = goal[:3] - p0
        dist = float(np.linalg.norm(d))
        k = np.arange(self.horizon, dtype=np.float64)
        travel = np.minimum(k * self.action_dt * self.speed, dist)
        u = d / dist if dist > 1e-9 else np.zeros(3)
        pos = p0 + travel[:, None] * u
        frac = travel / dist if dist > 1e-9 else np.ones_like(travel)
        rots = Slerp([0.0, 1.0], Rotation.from_rotvec(np.stack([r0, goal[3:]])))(frac).as_rotvec()
        actions = np.concatenate([pos, rots, np.full((self.horizon, 1), self.gripper)], axis=1)
        remaining = np.linalg.norm(goal[:3] - pos, axis=1)
        gate = expit((self.support_radius - remaining) / 0.005)
        mask = gate > self.eta
        expert = "support" if mask[0] else "base"
        return PolicyOutput(actions, float(t) + k * self.action_dt, expert, gate.astype(np.float32), mask,
                          Gains(**self.gains[expert].to_dict()))
