"""The seam every policy presents to the run-time: ``reset(seed)`` and ``step(window, t)``.

A :class:`BridgePolicy`, the scripted policy, and a websocket client of a remote server all return
the same :class:`PolicyOutput`, so the control loop, the server and the evaluation take any of them.
"""

from __future__ import annotations

from collections.abc import Mapping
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
