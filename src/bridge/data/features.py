"""Network inputs and action targets, computed the same way at training and at run time.

The sampler and the live policy both call these functions, so the features a policy was trained on
are exactly the ones it sees on the robot.  Conventions (UMI's "relative" representation):

* state, per frame k of the window: pose_k relative to the *current* (last) pose as pos3 + rot6d (9),
  orientation relative to the episode (or support-segment) start pose as rot6d (6), gripper width (1),
  optionally the EE-frame force (3) -> (To, 16 [+3]).
* actions: future poses relative to the current *observed* pose, pos3 + rot6d + gripper -> (H, 10).
  Desired (commanded) actions are made relative to the observed pose too, which keeps the gap
  between desired and observed that the support expert must learn.

The ``*_from_mats`` variants take precomputed 4x4 pose matrices (the sampler caches them per
episode); the window/pose6 variants convert and call them.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bridge.data import poses
from bridge.data.schema import FORCE, GRIPPER, POS, ROT, START_POSE

STATE_DIM = 16
FORCE_DIM = 3
ACTION_DIM = 10
PRIVILEGED_DIM = 9


def state_dim(use_force: bool = False) -> int:
    return STATE_DIM + (FORCE_DIM if use_force else 0)


def _inv(mat: np.ndarray) -> np.ndarray:
    return poses.invert(mat)


def state_features_from_mats(mats: np.ndarray, start_mat: np.ndarray, gripper: np.ndarray,
                             force: np.ndarray | None = None) -> np.ndarray:
    """(..., To,4,4) observed pose matrices (oldest first, last = now), (..., 4,4) start pose,
    (..., To,1) gripper [, (..., To,3) force] -> (..., To, 16 [+3]).  Broadcasts over leading dims."""
    mats = np.asarray(mats, dtype=np.float64)
    cur_inv = _inv(mats[..., -1, :, :])
    rel = cur_inv[..., None, :, :] @ mats  # (..., To,4,4)
    start_inv = _inv(np.asarray(start_mat, dtype=np.float64))
    rel_rot_start = start_inv[..., None, :3, :3] @ mats[..., :3, :3]
    lead = mats.shape[:-2]
    parts = [
        rel[..., :3, 3],
        rel[..., :2, :3].reshape(lead + (6,)),
        rel_rot_start[..., :2, :].reshape(lead + (6,)),
        np.asarray(gripper, dtype=np.float64).reshape(lead + (1,)),
    ]
    if force is not None:
        parts.append(np.asarray(force, dtype=np.float64).reshape(lead + (FORCE_DIM,)))
    return np.concatenate(parts, axis=-1).astype(np.float32)


def state_features(window: Mapping[str, np.ndarray], use_force: bool = False) -> np.ndarray:
    """(To, 16 [+3]) float32 unnormalised state from an observation window (see module doc)."""
    pose6 = np.concatenate([np.asarray(window[POS]), np.asarray(window[ROT])], axis=-1)
    mats = poses.pose_to_mat(pose6)
    start = poses.pose_to_mat(np.asarray(window[START_POSE]).reshape(6))
    force = None
    if use_force:
        if FORCE not in window:
            raise KeyError(f"state_features(use_force=True) needs window[{FORCE!r}]")
        force = window[FORCE]
    return state_features_from_mats(mats, start, np.asarray(window[GRIPPER]), force)


def privileged_from_mats(current_mat: np.ndarray, start_mat: np.ndarray) -> np.ndarray:
    """(..., 4,4) current and start poses -> (..., 9) current relative to start (pos3 + rot6d)."""
    rel = _inv(np.asarray(start_mat, dtype=np.float64)) @ np.asarray(current_mat, dtype=np.float64)
    rot6d = rel[..., :2, :3].reshape(rel.shape[:-2] + (6,))
    return np.concatenate([rel[..., :3, 3], rot6d], axis=-1).astype(np.float32)


def privileged_features(window: Mapping[str, np.ndarray]) -> np.ndarray:
    """(9,) current pose relative to the start pose (pos3 + rot6d): used only for kNN labelling."""
    cur = np.concatenate([np.asarray(window[POS])[-1], np.asarray(window[ROT])[-1]])
    return privileged_from_mats(poses.pose_to_mat(cur), poses.pose_to_mat(np.asarray(window[START_POSE]).reshape(6)))


def actions_to_relative_from_mats(current_mat: np.ndarray, future_mats: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(..., 4,4) current observed pose, (..., H,4,4) future targets, (..., H) gripper -> (..., H,10)."""
    rel = _inv(np.asarray(current_mat, dtype=np.float64))[..., None, :, :] @ np.asarray(future_mats, dtype=np.float64)
    lead = rel.shape[:-2]
    return np.concatenate(
        [rel[..., :3, 3], rel[..., :2, :3].reshape(lead + (6,)),
         np.asarray(gripper, dtype=np.float64).reshape(lead + (1,))],
        axis=-1,
    ).astype(np.float32)


def actions_to_relative(current_pose6: np.ndarray, future_pose6: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """Future absolute poses (H,6) + gripper (H,) -> (H,10) relative to the current pose (6,)."""
    return actions_to_relative_from_mats(
        poses.pose_to_mat(np.asarray(current_pose6).reshape(6)), poses.pose_to_mat(np.asarray(future_pose6)), gripper
    )


def relative_to_actions(current_pose6: np.ndarray, rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`actions_to_relative`: (H,10) -> absolute poses (H,6) and gripper (H,).

    rot6d is re-orthonormalised (Gram-Schmidt), so any network output maps to a valid rotation.
    """
    rel = np.asarray(rel, dtype=np.float64)
    rel_mats = poses.pose9_to_mat(rel[..., :9])
    absolute = poses.from_relative(rel_mats, poses.pose_to_mat(np.asarray(current_pose6).reshape(6)))
    return poses.mat_to_pose(absolute), rel[..., 9].copy()
