"""SE(3) helpers in UMI's conventions.

Poses are 6-vectors (position xyz in metres + axis-angle rotation vector) or 4x4 homogeneous
matrices.  rot6d is the first two *rows* of the rotation matrix, flattened (UMI's convention), and
maps back through Gram-Schmidt.  "Relative" poses are expressed in the frame of a base pose
(T_rel = T_base^-1 @ T), which is what the policy predicts and what makes SLAM's absolute drift
irrelevant.  All functions broadcast over leading batch dimensions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def rotvec_to_mat(rotvec: np.ndarray) -> np.ndarray:
    rotvec = np.asarray(rotvec, dtype=np.float64)
    flat = rotvec.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(rotvec.shape[:-1] + (3, 3))


def mat_to_rotvec(mat: np.ndarray) -> np.ndarray:
    mat = np.asarray(mat, dtype=np.float64)
    flat = mat.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(mat.shape[:-2] + (3,))


def mat_to_rot6d(mat: np.ndarray) -> np.ndarray:
    mat = np.asarray(mat)
    return mat[..., :2, :].reshape(mat.shape[:-2] + (6,)).copy()


DEGENERATE = 1e-6  # below this a 6-D row (or its part orthogonal to the first) carries no direction


def rot6d_to_mat(d6: np.ndarray) -> np.ndarray:
    """Gram-Schmidt of the first two rows; any input gives a rotation.

    A network can output a zero first row or two parallel rows (seen in a rollout: rows clipped to
    the same corner of [-1, 1]); the missing direction is then completed with the world axis least
    aligned with what is known, so the result stays a proper rotation instead of a singular matrix.
    """
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = np.where(n1 > DEGENERATE, a1 / np.maximum(n1, DEGENERATE), np.array([1.0, 0.0, 0.0]))
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(a2, axis=-1, keepdims=True)
    if np.any(n2 <= DEGENERATE):
        axis = np.eye(3)[np.argmin(np.abs(b1), axis=-1)]  # least aligned with b1
        fill = axis - np.sum(b1 * axis, axis=-1, keepdims=True) * b1
        fill /= np.linalg.norm(fill, axis=-1, keepdims=True)
        a2 = np.where(n2 > DEGENERATE, a2, fill)
        n2 = np.linalg.norm(a2, axis=-1, keepdims=True)
    b2 = a2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2)


def pose_to_mat(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    out = np.zeros(pose.shape[:-1] + (4, 4))
    out[..., :3, :3] = rotvec_to_mat(pose[..., 3:6])
    out[..., :3, 3] = pose[..., :3]
    out[..., 3, 3] = 1.0
    return out


def mat_to_pose(mat: np.ndarray) -> np.ndarray:
    mat = np.asarray(mat, dtype=np.float64)
    return np.concatenate([mat[..., :3, 3], mat_to_rotvec(mat[..., :3, :3])], axis=-1)


def mat_to_pose9(mat: np.ndarray) -> np.ndarray:
    """pos3 + rot6d: the continuous pose encoding networks see."""
    mat = np.asarray(mat, dtype=np.float64)
    return np.concatenate([mat[..., :3, 3], mat_to_rot6d(mat[..., :3, :3])], axis=-1)


def pose9_to_mat(pose9: np.ndarray) -> np.ndarray:
    pose9 = np.asarray(pose9, dtype=np.float64)
    out = np.zeros(pose9.shape[:-1] + (4, 4))
    out[..., :3, :3] = rot6d_to_mat(pose9[..., 3:9])
    out[..., :3, 3] = pose9[..., :3]
    out[..., 3, 3] = 1.0
    return out


def invert(mat: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms: [R^T, -R^T t] (no general matrix inverse)."""
    mat = np.asarray(mat, dtype=np.float64)
    rt = np.swapaxes(mat[..., :3, :3], -1, -2)
    out = np.empty_like(mat)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ mat[..., :3, 3:4])[..., 0]
    out[..., 3, :3] = 0.0
    out[..., 3, 3] = 1.0
    return out


def to_relative(pose_mat: np.ndarray, base_mat: np.ndarray) -> np.ndarray:
    """Express poses in the frame of ``base_mat`` (UMI's ``relative`` representation)."""
    return invert(base_mat) @ pose_mat


def from_relative(rel_mat: np.ndarray, base_mat: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_relative`: used to turn predicted actions into absolute targets."""
    return np.asarray(base_mat, dtype=np.float64) @ rel_mat


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear position + slerp rotation interpolation of 6-D poses, clamped at the ends."""
    times = np.asarray(times, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64)
    query = np.clip(np.asarray(query, dtype=np.float64), times[0], times[-1])
    if len(times) == 1:
        return np.repeat(poses[:1], len(np.atleast_1d(query)), axis=0)
    pos = np.stack([np.interp(query, times, poses[:, i]) for i in range(3)], axis=-1)
    rot = Slerp(times, Rotation.from_rotvec(poses[:, 3:6]))(query).as_rotvec()
    return np.concatenate([pos, rot], axis=-1)
