"""Observation windows -> normalised network inputs, and predicted chunks -> timestamped poses.

Uses :mod:`bridge.data.features` (the same functions the sampler uses, so training and run time
cannot drift apart) and :class:`bridge.data.normalizer.Normalizer`.  All numpy in, torch out.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from bridge.data import features
from bridge.data.normalizer import Normalizer
from bridge.data.schema import FORCE, GRIPPER, POS, ROT
from bridge.errors import DataError
from bridge.policy.config import PolicyConfig

SCENE = "scene_state"
IMAGE = "camera0_rgb"


def current_pose(window: Mapping[str, np.ndarray]) -> np.ndarray:
    """(6,) the newest observed pose of the window."""
    return np.concatenate([np.asarray(window[POS])[-1], np.asarray(window[ROT])[-1]]).astype(np.float64)


def check_window(window: Mapping[str, np.ndarray], cfg: PolicyConfig) -> None:
    need = [POS, ROT, GRIPPER, "start_pose"]
    if cfg.use_force:
        need.append(FORCE)
    if cfg.mode == "rgb":
        need.append(IMAGE)
    elif cfg.encoder.scene_dim > 0:
        need.append(SCENE)
    missing = [k for k in need if k not in window]
    if missing:
        raise DataError(f"observation window: missing key(s) {', '.join(missing)}")
    for k in (POS, ROT, GRIPPER) + ((SCENE,) if SCENE in need else ()):
        n = len(np.asarray(window[k]))
        if n != cfg.state_horizon:
            raise DataError(f"observation window: key={k}: {n} frames, the policy needs state_horizon={cfg.state_horizon}")
    for k in need:
        if not np.all(np.isfinite(np.asarray(window[k], dtype=np.float64))):
            raise DataError(f"observation window: key={k}: non-finite values")


def window_to_batch(
    window: Mapping[str, np.ndarray],
    cfg: PolicyConfig,
    normalizer: Normalizer,
    start_pose: np.ndarray | None = None,
    device: torch.device | str = "cpu",
) -> dict[str, torch.Tensor]:
    """One window -> a batch of one, keys as the sampler's (``state``, ``scene``, ``image``).

    ``start_pose`` overrides the window's start pose (the support expert starts at the switch).
    """
    if start_pose is not None:
        window = {**window, "start_pose": np.asarray(start_pose)}
    state = features.state_features(window, use_force=cfg.use_force)
    batch = {"state": torch.as_tensor(normalizer.normalize("state", state), dtype=torch.float32, device=device)[None]}
    if cfg.mode == "lowdim" and cfg.encoder.scene_dim > 0:
        scene = np.asarray(window[SCENE], dtype=np.float32)
        if scene.shape[-1] != cfg.encoder.scene_dim:
            raise DataError(f"observation window: key={SCENE}: dimension {scene.shape[-1]}, the policy needs {cfg.encoder.scene_dim}")
        batch["scene"] = torch.as_tensor(normalizer.normalize("scene", scene), dtype=torch.float32, device=device)[None]
    if cfg.mode == "rgb":
        img = np.asarray(window[IMAGE])
        if img.ndim == 3:
            img = img[None]
        img = img[-cfg.image_horizon:]
        t = torch.as_tensor(img, device=device).permute(0, 3, 1, 2).float()
        batch["image"] = (t / 255.0 if img.dtype == np.uint8 else t)[None]
    return batch


def action_timestamps(t: float, cfg: PolicyConfig) -> np.ndarray:
    """Execution times of the chunk's steps: t + (latency + j * action_step) / fps."""
    j = np.arange(cfg.action_horizon, dtype=np.float64)
    return t + (cfg.latency_steps + j * cfg.action_step) / cfg.fps


def to_absolute(rel_norm: torch.Tensor, current_pose6: np.ndarray, normalizer: Normalizer) -> np.ndarray:
    """Normalised relative chunk (H, 10) -> absolute pos3 + rotvec3 + gripper (H, 7), float64."""
    rel = normalizer.unnormalize("action", rel_norm.detach().float().cpu().numpy())
    pose, grip = features.relative_to_actions(current_pose6, rel)
    return np.concatenate([pose, grip[:, None]], axis=-1)


def merge_normalizers(inputs: Normalizer, actions: Normalizer) -> Normalizer:
    """A support expert's normaliser: the base's input statistics (state, scene) with its own
    action statistics, because the support expert reads inputs through the shared (base-fitted)
    encoder and adapter."""
    params = {k: v for k, v in inputs.params.items() if k != "action"}
    if "action" not in actions:
        raise DataError("merge_normalizers: the action normaliser has no 'action' key")
    params["action"] = actions.params["action"]
    return Normalizer(params)


def identity_normalizer(cfg: PolicyConfig) -> Normalizer:
    dims = {"state": cfg.state_dim, "action": cfg.action_dim}
    if cfg.encoder.scene_dim > 0:
        dims["scene"] = cfg.encoder.scene_dim
    return Normalizer.identity(dims)
