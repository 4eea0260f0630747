"""What the env reports: its spaces, the observation (keyed by ``bridge.data.schema`` names), the info.

Proprioception (pose, gripper width, force) is what the robot reports, in its believed frame; the
scene state and the wrist image come from the true gripper pose, because the camera is bolted to
the real flange and a calibration error does not enter what it sees.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from bridge.data.schema import FORCE, GRIPPER, POS, RGB, ROT, SCENE, TIMESTAMP
from bridge.sim import fastrot as F

# scene_state noise per component: positions (m) at obs_noise, rot6d entries at a tenth of it
_SCENE_NOISE_SCALE = np.r_[[1] * 3, [0.1] * 6, [1] * 3, [0.1] * 6]


def observation_space(scene_dim: int, obs_mode: str, image_size: int) -> gym.spaces.Dict:
    box = lambda n, lo=-np.inf, hi=np.inf: gym.spaces.Box(lo, hi, (n,), np.float32)  # noqa: E731
    spaces = {POS: box(3), ROT: box(3), GRIPPER: box(1, 0.0, 0.2), FORCE: box(3), SCENE: box(scene_dim),
              TIMESTAMP: gym.spaces.Box(0.0, np.inf, (), np.float64)}
    if obs_mode == "rgb":
        spaces[RGB] = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
    return gym.spaces.Dict(spaces)


def action_space(cfg) -> gym.spaces.Box:
    """Absolute targets: position in the workspace box, rotation vector, gripper width."""
    lo = np.r_[cfg.workspace_low, [-math.pi] * 3, 0.0].astype(np.float32)
    hi = np.r_[cfg.workspace_high, [math.pi] * 3, cfg.max_gripper_width].astype(np.float32)
    return gym.spaces.Box(lo, hi, (7,), np.float32)


def _invert(T: np.ndarray) -> np.ndarray:
    """``bridge.data.poses.invert`` of one 4x4 rigid transform: the same operations on the same
    array layouts (so the same numbers, bit for bit), without its batch-shape handling."""
    rt = T[:3, :3].T
    out = np.empty((4, 4))
    out[:3, :3] = rt
    out[:3, 3] = -(rt @ T[:3, 3:4])[:, 0]
    out[3, :3] = 0.0
    out[3, 3] = 1.0
    return out


def scene_state(env) -> np.ndarray:
    """Fixture and object poses in the true EE frame (pos3 + rot6d each), with ``env.obs_noise``."""
    T_inv = _invert(env.tcp_mat())
    fx = T_inv @ env.task.fixture_pose()
    ob = T_inv @ env.task.object_pose()
    # = np.concatenate([poses.mat_to_pose9(fx), poses.mat_to_pose9(ob)]) in one call
    s = np.concatenate([fx[:3, 3], fx[:2, :3].reshape(6), ob[:3, 3], ob[:2, :3].reshape(6)])
    if env.obs_noise > 0:
        s = s + env.np_random.normal(0.0, env.obs_noise, s.shape) * _SCENE_NOISE_SCALE
    return s.astype(np.float32)


def observation(env) -> dict[str, Any]:
    # proprioception: the believed pose (and the force in that frame); without a calibration error
    # it is the TCP site's own
    if env.calib.active:
        T = env.eef_mat()
        rot_m, pos = T[:3, :3], T[:3, 3]
    else:
        rot_m, pos = env._tcp_xmat.reshape(3, 3), env._tcp_xpos
    w = env.reflexes.wrench
    force_ee = rot_m.T @ w[:3] if np.count_nonzero(w) else np.zeros(3)
    obs = {POS: pos.astype(np.float32), ROT: F.mat_to_rotvec(rot_m).astype(np.float32),
           GRIPPER: np.array([env.gripper_width()], dtype=np.float32), FORCE: force_ee.astype(np.float32),
           SCENE: env.scene_state(), TIMESTAMP: env.time}
    if env.obs_mode == "rgb":
        obs[RGB] = env.render_camera()
    return obs


def step_info(env, events: list[dict]) -> dict[str, Any]:
    out = env.task.evaluate()
    rf = env.reflexes
    force = float(np.linalg.norm(rf.wrench[:3])) if np.count_nonzero(rf.wrench) else 0.0
    return {"outcome": out.label, "score": out.score, "success": out.success, "faulted": rf.faulted,
            "fault_reason": rf.fault_reason, "error": rf.error, "safety_events": list(events),
            "phase": env.task.phase(), "desired_pose": env.desired_pose(),
            "contact_force": force, "peak_force": rf.peak_force,
            "fixture": env.fixture_label, "fixture_offset": env.fixture_offset_xyz.copy()}
