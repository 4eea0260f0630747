"""The seam every policy presents to the run-time: ``reset(seed)`` and ``step(window, t)``.

A :class:`BridgePolicy`, the scripted policy, and a websocket client of a remote server all return
the same :class:`PolicyOutput`, so the control loop, the server and the evaluation take any of them.

:func:`step_batch` steps several episode streams of one policy (its forks) in one call: the batched
evaluation advances many sim environments together and asks once per frame for every stream that
needs a chunk.  A policy whose networks gain from batching (``BridgePolicy``) implements the
classmethod ``step_batch`` truly batched; the others loop over ``step`` (:func:`step_each`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from bridge.control.gains import Gains


@dataclass
class PolicyOutput:
    """One control step's result; actions are absolute pos3 + rotvec3 + gripper at ``timestamps``."""

    actions: np.ndarray            # (H, 7)
    timestamps: np.ndarray         # (H,) seconds, observation clock
    expert: str = "base"           # "base" | "support"
    gate: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.float32))  # (H,) g_{t:t+H}
    mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))        # (H,) m = 1[g > eta]
    gains: Gains | None = None     # stiffness/damping to command with this chunk (None: keep the current)
    switched: bool = False         # the active expert changed at this step
    decide_by: float | None = None  # observation time to ask again by: a pending switch is decided then
    extra: dict = field(default_factory=dict)  # compute_both: per-expert actions and the per-step mix


@runtime_checkable
class Policy(Protocol):
    """What the control loop, the server and the evaluation drive."""

    @property
    def metadata(self) -> dict:
        """What a client must know: under ``"history"`` the observation window it was trained on
        (``{"window": WindowSpec fields, "use_images": bool}``; absent: the contract defaults), and
        whatever else the policy states (observation keys and shapes, the experts' gains)."""

    def fork(self) -> Policy:
        """An independent copy for one more episode stream (a server connection): shares the
        weights, owns every per-episode state."""

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (clear history, switching state); ``seed`` fixes the sampler's noise."""

    def step(self, window: Mapping[str, np.ndarray], t: float) -> PolicyOutput:
        """One control step on an observation window (keys from ``bridge.data.schema``) at time ``t``."""

    @classmethod
    def step_batch(cls, policies: Sequence[Policy], windows: Sequence[Mapping[str, np.ndarray]],
                   ts: Sequence[float]) -> list[PolicyOutput]:
        """``policies[i].step(windows[i], ts[i])`` for every i, in one call: the policies are forks
        of one policy (one episode stream each).  Each stream's result, and the state it leaves,
        equal its own sequential ``step`` up to float rounding."""


def step_each(policies: Sequence[Policy], windows: Sequence[Mapping[str, np.ndarray]],
              ts: Sequence[float]) -> list[PolicyOutput]:
    """The plain ``step_batch``: each stream's own ``step``, in order."""
    _check_lengths(policies, windows, ts)
    return [p.step(w, t) for p, w, t in zip(policies, windows, ts)]


def step_batch(policies: Sequence[Policy], windows: Sequence[Mapping[str, np.ndarray]],
               ts: Sequence[float]) -> list[PolicyOutput]:
    """Step several streams at once through their class's ``step_batch`` (forks of one policy);
    streams of different classes, or a class without it, are stepped one by one."""
    _check_lengths(policies, windows, ts)
    if not policies:
        return []
    cls = type(policies[0])
    batched = getattr(cls, "step_batch", None)
    if batched is None or any(type(p) is not cls for p in policies):
        return step_each(policies, windows, ts)
    return list(batched(policies, windows, ts))


def _check_lengths(policies, windows, ts) -> None:
    if not len(policies) == len(windows) == len(ts):
        raise ValueError(f"step_batch: {len(policies)} policies, {len(windows)} windows and {len(ts)} times")
