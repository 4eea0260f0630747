"""A robot's kinematic calibration error: the believed TCP frame vs the true one.

The robot believes its TCP is at B while it really is at T = B E, E being ``SimConfig.tcp_offset``
/ ``tcp_rot_offset`` (expressed in the believed TCP frame).  Commands and proprioception live in
the believed frame; physics and the wrist camera in the true one.  The error applies to the
``robot`` device only (a handheld device is a person's hand, with no robot kinematics in it), so
the maps here are the identity while :attr:`Calibration.active` is False.
"""

from __future__ import annotations

import numpy as np

from bridge.control import rotations as R
from bridge.data import poses as P
from bridge.sim import fastrot as F


class Calibration:
    """Tables for the believed <-> true TCP maps (true = believed @ E)."""

    def __init__(self, tcp_offset, tcp_rot_offset):
        self.E = F.pose6_to_mat(np.r_[tcp_offset, tcp_rot_offset])
        self.E_inv = P.invert(self.E)
        self._E_t = np.asarray(tcp_offset, dtype=np.float64)
        self._E_q = R.single_rotvec_to_quat(np.asarray(tcp_rot_offset, dtype=np.float64))[None]
        self.active = False  # the error in force now (the robot device of an uncalibrated robot)

    def believed_mat(self, T_true: np.ndarray) -> np.ndarray:
        """The 4x4 pose the robot reports for a true TCP pose."""
        return T_true @ self.E_inv if self.active else T_true

    def believed_to_true(self, pose6: np.ndarray) -> np.ndarray:
        """Where the true TCP is when the robot believes it is at ``pose6``."""
        if not self.active:
            return np.asarray(pose6, dtype=np.float64)
        return F.mat_to_pose6(F.pose6_to_mat(pose6) @ self.E)

    def true_to_believed(self, pose6: np.ndarray) -> np.ndarray:
        """The command that puts the true TCP at ``pose6``."""
        if not self.active:
            return np.asarray(pose6, dtype=np.float64)
        return F.mat_to_pose6(F.pose6_to_mat(pose6) @ self.E_inv)

    def view_to_command(self, T_true: np.ndarray, pose6: np.ndarray) -> np.ndarray:
        """The command an operator gives for a TCP goal they see at world pose ``pose6``.

        They see the goal relative to the real gripper (the wrist camera: T^-1 G) and command that
        relative move from where the robot says it is (B): B T^-1 G.  This uses nothing the
        operator could not observe; replanned as the gripper moves it converges on the goal (its
        fixed point is T = G), one move errs by ~rotation error x move length.
        """
        if not self.active:
            return np.asarray(pose6, dtype=np.float64)
        return F.mat_to_pose6(self.believed_mat(T_true) @ P.invert(T_true) @ F.pose6_to_mat(pose6))

    def command_to_view(self, T_true: np.ndarray, pose6: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`view_to_command` at the true pose ``T_true``."""
        if not self.active:
            return np.asarray(pose6, dtype=np.float64)
        return F.mat_to_pose6(T_true @ P.invert(self.believed_mat(T_true)) @ F.pose6_to_mat(pose6))

    def stream_to_true(self, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A believed-frame reference stream (N,3), (N,4) -> the stream for the true TCP."""
        if not self.active:
            return pos, quat
        return pos + R.quat_rotate(quat, self._E_t), R.quat_mul(quat, self._E_q)
