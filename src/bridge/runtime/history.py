"""Observation history: single live frames -> the windows `bridge.data.features` expects.

Training samples a window of ``state_horizon`` frames spaced ``state_step`` frames apart (and
``image_horizon`` images spaced ``image_step``) ending at the current frame, plus the episode's
start pose.  At run time frames arrive one by one, possibly irregularly; the history keeps them
with their timestamps and picks, for each slot of the window, the latest frame captured at or
before that slot's time (slots before the first frame repeat the first frame, as the sampler pads
at an episode's start).  Selection is by time, not by count, so a dropped frame does not shift
the window.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from bridge.data.schema import FORCE, KEYS, POS, RGB, ROT, SCENE, START_POSE, WINDOW_STATE_KEYS, WindowSpec
from bridge.errors import DataError

OPTIONAL_KEYS = (FORCE, SCENE)


@dataclass
class HistoryConfig:
    """The window to build (the policy's :class:`WindowSpec`) and whether frames' images go in it."""

    window: WindowSpec = field(default_factory=WindowSpec)
    use_images: bool = True  # include camera0_rgb when frames carry it

    def to_dict(self) -> dict:
        return {"window": self.window.to_dict(), "use_images": self.use_images}

    @classmethod
    def from_dict(cls, d: dict) -> HistoryConfig:
        names = set(WindowSpec.__dataclass_fields__)
        window = d["window"] if isinstance(d.get("window"), dict) else d  # flat: servers before WindowSpec
        return cls(WindowSpec(**{k: v for k, v in window.items() if k in names}), bool(d.get("use_images", True)))


def history_config_for(policy) -> HistoryConfig:
    """The window a policy was trained on, as its metadata states it (a BridgePolicy from its
    config, a remote policy from the server's), else the contract defaults."""
    history = policy.metadata.get("history")
    return HistoryConfig.from_dict(history) if isinstance(history, dict) else HistoryConfig()


def check_frame(obs: dict, where: str = "observation") -> None:
    """Raise DataError naming the key if a live frame is incomplete or not finite (shapes: schema.KEYS)."""
    for k in WINDOW_STATE_KEYS:
        if k not in obs:
            raise DataError(f"{where}: missing key {k!r}")
    for k in WINDOW_STATE_KEYS + (FORCE,):
        if k in obs:
            shape = KEYS[k].frame_shape
            a = np.asarray(obs[k])
            if a.dtype.kind not in "fiu" or a.reshape(-1).shape != (int(np.prod(shape)),):
                raise DataError(f"{where}: key {k!r} must be {shape} numbers, got shape {a.shape} dtype {a.dtype}")
            if not np.all(np.isfinite(a)):
                raise DataError(f"{where}: key {k!r} has NaN/Inf")
    if SCENE in obs:
        a = np.asarray(obs[SCENE])
        if a.dtype.kind not in "fiu" or a.ndim != 1 or not np.all(np.isfinite(a)):
            raise DataError(f"{where}: key {SCENE!r} must be a finite 1-D vector, got shape {a.shape}")
    if RGB in obs:
        a = np.asarray(obs[RGB])
        if a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3:
            raise DataError(f"{where}: key {RGB!r} must be (H,W,3) uint8, got shape {a.shape} dtype {a.dtype}")


class ObsHistory:
    """Ring of recent frames; ``window(t)`` builds the policy input at time ``t``."""

    def __init__(self, config: HistoryConfig | None = None):
        self.config = config or HistoryConfig()
        self._span = self.config.window.span_s  # seconds of history a window needs
        self._frames: deque[tuple[float, dict]] = deque()
        self._start_pose: np.ndarray | None = None
        self._n = 0

    def reset(self) -> None:
        self._frames.clear()
        self._start_pose = None
        self._n = 0

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def start_pose(self) -> np.ndarray | None:
        return None if self._start_pose is None else self._start_pose.copy()

    def set_start_pose(self, pose6: np.ndarray) -> None:
        self._start_pose = np.asarray(pose6, dtype=np.float32).reshape(6).copy()

    def push(self, obs: dict, t: float | None = None) -> float:
        """Add one frame (keys as the sim/robot observation); returns its timestamp."""
        check_frame(obs)
        if t is None:
            t = float(obs["timestamp"]) if "timestamp" in obs else self._n / self.config.window.fps
        t = float(t)
        if self._frames and t < self._frames[-1][0] - 1e-9:
            raise DataError(f"observation timestamp {t:.4f} is earlier than the previous one "
                            f"{self._frames[-1][0]:.4f}")
        frame = {k: np.asarray(obs[k], dtype=np.float32).reshape(-1)
                 for k in WINDOW_STATE_KEYS + OPTIONAL_KEYS if k in obs}
        if self.config.use_images and RGB in obs:
            frame[RGB] = np.asarray(obs[RGB], dtype=np.uint8)
        self._frames.append((t, frame))
        self._n += 1
        if self._start_pose is None:
            self._start_pose = np.concatenate([frame[POS], frame[ROT]]).astype(np.float32)
        # keep one frame older than the span so the oldest slot always has a real frame
        while len(self._frames) > 2 and self._frames[1][0] < t - self._span - 1e-6:
            self._frames.popleft()
        return t

    def _pick(self, times: np.ndarray) -> list[dict]:
        stamps = np.array([f[0] for f in self._frames])
        idx = np.searchsorted(stamps, times + 1e-6, side="right") - 1
        return [self._frames[max(int(i), 0)][1] for i in idx]

    def window(self, t: float | None = None) -> dict:
        if not self._frames:
            raise DataError("observation history is empty: push a frame before asking for a window")
        c = self.config
        t = self._frames[-1][0] if t is None else float(t)
        frames = self._pick(c.window.state_times(t))
        keys = [k for k in frames[-1] if k != RGB]
        for k in keys:
            if any(k not in f for f in frames):
                raise DataError(f"observation history: key {k!r} is in the latest frame but missing from an "
                                "earlier one (send the same keys in every frame, or reset)")
        out = {k: np.stack([f[k] for f in frames]).astype(np.float32) for k in keys}
        out[START_POSE] = self._start_pose.copy()
        if c.use_images and RGB in self._frames[-1][1]:
            out[RGB] = np.stack([f[RGB] for f in self._pick(c.window.image_times(t))])
        return out
