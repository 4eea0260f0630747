"""A SLAM-like error model for handheld recordings (the paper's DS80 characterisation table).

Recorded pose = T_abs @ T_true @ dT_k: a per-episode absolute offset (mean ~26 mm / ~6 deg, as the
paper measured against motion capture) times a slowly varying relative error (~1 mm / ~0.2 deg).
Relative-pose policies never see T_abs; it is stored with the episode so the true trajectory can
be recovered for replays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bridge.data import poses as P


@dataclass
class SlamErrorModel:
    abs_trans_std: float = 0.016  # m per axis -> mean norm ~ 26 mm
    abs_rot_std_deg: float = 4.0  # per axis -> mean ~ 6 deg
    rel_trans_std: float = 0.0007  # m per axis -> mean norm ~ 1.1 mm
    rel_rot_std_deg: float = 0.12  # per axis -> mean ~ 0.2 deg
    correlation: float = 0.9  # AR(1) coefficient per frame (errors drift, they do not flicker)
    width_std: float = 0.0002  # m, encoder noise on the gripper width

    def sample_offset(self, rng: np.random.Generator) -> np.ndarray:
        t = rng.normal(0.0, self.abs_trans_std, 3)
        r = rng.normal(0.0, np.deg2rad(self.abs_rot_std_deg), 3)
        return np.r_[t, r]

    def _ar1(self, rng: np.random.Generator, n: int, std: float) -> np.ndarray:
        a = self.correlation
        e = rng.normal(0.0, std * np.sqrt(1 - a * a), (n, 3))
        out = np.empty((n, 3))
        out[0] = rng.normal(0.0, std, 3)
        for i in range(1, n):
            out[i] = a * out[i - 1] + e[i]
        return out

    def apply(self, rng: np.random.Generator, poses6: np.ndarray, widths: np.ndarray):
        """Corrupt a true trajectory; returns (recorded poses (T,6), widths (T,), offset pose6)."""
        offset = self.sample_offset(rng)
        n = len(poses6)
        rel = np.concatenate([self._ar1(rng, n, self.rel_trans_std),
                              self._ar1(rng, n, np.deg2rad(self.rel_rot_std_deg))], axis=1)
        T = P.pose_to_mat(offset) @ P.pose_to_mat(poses6) @ P.pose_to_mat(rel)
        w = np.clip(widths + rng.normal(0.0, self.width_std, np.shape(widths)), 0.0, None)
        return P.mat_to_pose(T), w, offset

    @staticmethod
    def remove_offset(recorded6: np.ndarray, offset6: np.ndarray) -> np.ndarray:
        """Undo the absolute part (true trajectory + relative noise), as a relative policy would see it."""
        return P.mat_to_pose(P.invert(P.pose_to_mat(offset6)) @ P.pose_to_mat(recorded6))
