"""UMI-style timing of observations and action chunks.

An observation is stamped with the time it was *captured* (receive time minus the observation
latency); the k-th action of the chunk predicted from it is meant for capture time + k*dt.  A
command takes ``action_latency_s`` to take effect, so an action is sent at its time minus that
latency, and any action whose send time has already passed when the chunk arrives is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.errors import ConfigError


@dataclass
class TimingConfig:
    """Latencies (s) to compensate and the spacing of actions in a chunk."""

    action_dt: float = 0.1  # s between consecutive actions (action step 3 at 30 fps)
    obs_latency_s: float = 0.0  # capture -> arrival of an observation
    action_latency_s: float = 0.0  # send -> effect of a command

    def __post_init__(self) -> None:
        if not (np.isfinite(self.action_dt) and self.action_dt > 0):
            raise ConfigError(f"timing action_dt must be positive, got {self.action_dt!r}")
        for name in ("obs_latency_s", "action_latency_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"timing {name} must be a non-negative number, got {v!r}")


def capture_time(receive_time: float, cfg: TimingConfig) -> float:
    """When an observation that arrived at ``receive_time`` was actually taken."""
    return float(receive_time) - cfg.obs_latency_s


def action_timestamps(obs_time: float, n: int, dt: float) -> np.ndarray:
    """obs time + i*dt for i = 0..n-1 (the chunk's nominal times)."""
    return float(obs_time) + np.arange(n, dtype=np.float64) * float(dt)


@dataclass
class ScheduledChunk:
    """The part of a chunk still worth sending: send times already shifted by the action latency."""

    send_times: np.ndarray  # (N,) when to command each action
    actions: np.ndarray  # (N, 7)
    n_dropped: int

    @property
    def empty(self) -> bool:
        return len(self.send_times) == 0


def schedule(actions: np.ndarray, timestamps: np.ndarray, now: float, cfg: TimingConfig) -> ScheduledChunk:
    """Shift a chunk by the action latency and drop the actions whose time has passed.

    ``timestamps`` are the actions' target times (capture time + i*dt); an action is kept if
    ``timestamp - action_latency > now``.
    """
    actions = np.asarray(actions)
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(ts) != len(actions):
        raise ValueError(f"chunk has {len(actions)} actions but {len(ts)} timestamps")
    send = ts - cfg.action_latency_s
    keep = send > now + 1e-9
    return ScheduledChunk(send[keep], actions[keep], int((~keep).sum()))
