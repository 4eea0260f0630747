"""What a task contributes to the environment: its scene, fixture positions, rubric and state checks.

A task never looks at the script or policy that moves the gripper: outcomes, phase labels and the
scene state are read from the simulation state only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bridge.control.gains import Gains
from bridge.errors import ConfigError
from bridge.sim.fastrot import eye4


@dataclass(frozen=True)
class Outcome:
    label: str
    score: float
    success: bool

    def to_dict(self) -> dict:
        return {"label": self.label, "score": self.score, "success": self.success}


@dataclass
class TaskSpec:
    """Static facts of a task."""

    name: str
    positions: tuple[str, ...]  # fixture labels in the paper's order
    position_offsets: dict[str, tuple[float, float, float]]  # label -> rig offset (m)
    rubric: dict[str, float]  # outcome label -> score, best first
    success_label: str
    force_limit: float  # N, contact-force reflex threshold
    torque_limit: float  # N m
    time_limit: float  # s, episode truncation
    train_offset_range: tuple[float, float, float]  # half-range of continuous training offsets (m)
    scene_dim: int = 18
    # the controller gains the contact phase is demonstrated and executed at (support demos, takeover
    # segments, the support expert); None: the teleop profile.  Chosen per task from
    # benchmarks/contact_gains.py (docs/sim.md, "Gains of the contact phase")
    support_gains: Gains | None = None
    extra: dict = field(default_factory=dict)


class Task:
    """Base class; subclasses fill in the MJCF and the state checks."""

    spec: TaskSpec
    object_body: str = "object"
    fixture_body: str = "rig"

    # --- model -------------------------------------------------------------------------------
    def scene_xml(self) -> str:
        raise NotImplementedError

    def extra_xml(self) -> str:
        return ""

    def bind(self, env) -> None:
        """Look up ids once the model exists."""
        m = env.model
        import mujoco

        self.env = env
        self.rig_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self.fixture_body)
        self.obj_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, self.object_body)
        self.rig_pos0 = m.body_pos[self.rig_id].copy()

    # --- episode -----------------------------------------------------------------------------
    def draw_fixture(self, options: dict, rng: np.random.Generator) -> tuple[str | None, np.ndarray]:
        """The episode's fixture (label or None, rig offset in m) from the reset options.

        ``fixture_offset`` (3 numbers) wins, then ``fixture`` (a label of ``spec.positions``), else a
        continuous offset drawn within ``spec.train_offset_range``.
        """
        spec = self.spec
        r = np.asarray(spec.train_offset_range)
        drawn = rng.uniform(-r, r)  # always drawn, so a seed gives the same episode whatever the option
        if "fixture_offset" in options and options["fixture_offset"] is not None:
            off = np.asarray(options["fixture_offset"], dtype=float).reshape(-1)
            if off.shape != (3,) or not np.all(np.isfinite(off)):
                raise ConfigError("reset option fixture_offset must be 3 finite numbers, "
                                  f"got {options['fixture_offset']!r}")
            return options.get("fixture"), off
        label = options.get("fixture")
        if label is not None:
            if label not in spec.position_offsets:
                raise ConfigError(f"task {spec.name}: unknown fixture {label!r}; choose one of {spec.positions}")
            return label, np.asarray(spec.position_offsets[label], dtype=float)
        return None, drawn

    def reset(self, rng: np.random.Generator, offset: np.ndarray, options: dict) -> None:
        raise NotImplementedError

    def update(self) -> None:
        """Called every control tick (100 Hz): latches, bookkeeping flags."""

    def evaluate(self):
        raise NotImplementedError

    def contact_stats(self) -> dict:
        """How the episode's contact phase went (task-specific; empty when the task has no terminal)."""
        return {}

    def phase(self) -> int:
        raise NotImplementedError

    def perturbation_scale(self) -> float:
        """How much of a demo's command perturbation to apply now (``recording.Perturbation``, with
        ``perturb_until="contact"``): 1 away from the contact, 0 where contact is demonstrated as is.
        By default the support phase is the contact."""
        return 0.0 if self.phase() else 1.0

    def fixture_pose(self) -> np.ndarray:
        """4x4 pose of the fixture feature the camera sees (hole / pulley)."""
        raise NotImplementedError

    def object_pose(self) -> np.ndarray:
        d = self.env.data
        T = eye4()
        T[:3, :3] = d.xmat[self.obj_id].reshape(3, 3)
        T[:3, 3] = d.xpos[self.obj_id]
        return T
