"""Small synthetic episodes with the real schema, for tests and benchmarks in every area.

A smooth reach-then-press motion: free-space approach, then a contact phase (``support_label`` 1)
in which a teleop episode's desired pose goes ``gap`` metres deeper than the observed one, as a
stiff contact would make it.  Deterministic given ``seed``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import EpisodeMeta


def make_episode(T: int = 60, *, source: str = "handheld", role: str = "base", task: str = "synthetic",
                 fps: float = 30.0, image_size: int | None = None, with_force: bool = False, scene_dim: int = 0,
                 contact_start: float = 0.5, gap: float = 0.01, seed: int = 0,
                 stiffness: list[float] | None = None) -> tuple[dict[str, np.ndarray], EpisodeMeta]:
    """One episode's arrays (schema keys) and its :class:`EpisodeMeta`.

    ``source='teleop'`` adds ``action`` (desired pos3+rotvec3+gripper); ``image_size`` adds
    ``camera0_rgb`` (T, s, s, 3); ``scene_dim`` adds ``scene_state``; ``with_force`` adds force.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(T) / fps
    u = np.linspace(0.0, 1.0, T)
    start = np.array([0.4, 0.0, 0.3]) + rng.uniform(-0.05, 0.05, 3)
    goal = np.array([0.5, 0.1, 0.1]) + rng.uniform(-0.02, 0.02, 3)
    s = 0.5 - 0.5 * np.cos(np.pi * u)  # smooth 0 -> 1
    pos = start + s[:, None] * (goal - start)
    yaw = 0.3 * s + rng.uniform(-0.1, 0.1)
    # gripper pointing down (about pi around x, kept below pi so the axis-angle stays canonical)
    rot = np.stack([2.8 + 0.05 * np.sin(2 * np.pi * u), 0.02 * np.cos(np.pi * u), yaw], axis=-1)
    grip = (0.08 - 0.06 * np.clip((u - 0.3) / 0.2, 0, 1))[:, None]
    contact = (u >= contact_start).astype(np.uint8)
    data: dict[str, np.ndarray] = {
        "robot0_eef_pos": pos.astype(np.float32),
        "robot0_eef_rot_axis_angle": rot.astype(np.float32),
        "robot0_gripper_width": grip.astype(np.float32),
        "timestamp": t.astype(np.float64),
        "support_label": contact,
    }
    if source == "teleop":
        desired = pos.copy()
        desired[:, 2] -= gap * contact  # pushes deeper than the surface it rests on
        data["action"] = np.concatenate([desired, rot, grip], axis=-1).astype(np.float32)
    if with_force:
        data["robot0_eef_force"] = np.stack([np.zeros(T), np.zeros(T), 10.0 * contact], -1).astype(np.float32)
    if scene_dim:
        base = np.concatenate([goal - pos, np.zeros((T, max(scene_dim - 3, 0)))], axis=-1)[:, :scene_dim]
        data["scene_state"] = base.astype(np.float32)
    if image_size:
        yy, xx = np.mgrid[0:image_size, 0:image_size] / image_size
        frames = np.empty((T, image_size, image_size, 3), dtype=np.uint8)
        for i in range(T):
            cx, cy = 0.5 + 2 * (goal[0] - pos[i, 0]), 0.5 + 2 * (goal[1] - pos[i, 1])
            blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 0.02)
            frames[i, ..., 0] = (255 * blob).astype(np.uint8)
            frames[i, ..., 1] = (200 * xx).astype(np.uint8)
            frames[i, ..., 2] = (200 * yy * (1 - s[i]) + 50).astype(np.uint8)
        data["camera0_rgb"] = frames
    meta = EpisodeMeta(source=source, role=role, task=task, fps=fps, fixture="C", fixture_offset=[0.0, 0.0, 0.0],
                       stiffness=stiffness, start_time=float(seed))
    return data, meta


def make_buffer(path: str | Path, n_episodes: int = 4, lengths: list[int] | None = None, *,
                overwrite: bool = True, image_codec: str = "blosc", seed: int = 0, **episode_kwargs) -> Path:
    """Write ``n_episodes`` synthetic episodes (``lengths`` frames each) to a new buffer at ``path``."""
    lengths = lengths or [60] * n_episodes
    with ReplayBuffer.create(path, overwrite=overwrite, image_codec=image_codec) as rb:
        for i, T in enumerate(lengths):
            data, meta = make_episode(T, seed=seed + i, **episode_kwargs)
            rb.add_episode(data, meta)
    return Path(path)
