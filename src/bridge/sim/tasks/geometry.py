"""MJCF helpers for holes: MuJoCo collides meshes as convex hulls, so a hole is a ring of boxes."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def _quat(R: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return f"{w:.6f} {x:.6f} {y:.6f} {z:.6f}"


def ring_walls(name: str, n_sides: int, apothem: float, thickness: float, z0: float, z1: float,
               chamfer: float = 0.0, rgba: str = "0.3 0.3 0.35 1", extra: str = "") -> str:
    """Boxes whose inner faces form a regular ``n_sides``-gon of inner radius ``apothem``.

    The walls span z0..z1 (local frame); with ``chamfer`` > 0 the top ``chamfer`` metres are a
    45-degree lead-in that widens the opening by ``chamfer`` on each side.
    """
    half_len = (apothem + 2 * thickness + chamfer) * math.tan(math.pi / n_sides) * 1.02
    top = z1 - chamfer
    hz = (top - z0) / 2
    out = []
    for i in range(n_sides):
        th = 2 * math.pi * i / n_sides
        n = np.array([math.cos(th), math.sin(th), 0.0])
        t = np.array([-math.sin(th), math.cos(th), 0.0])
        R = np.stack([n, t, np.cross(n, t)], axis=1)
        c = (apothem + thickness) * n + np.array([0, 0, z0 + hz])
        out.append(f'<geom name="{name}_w{i}" type="box" size="{thickness:.6f} {half_len:.6f} {hz:.6f}" '
                   f'pos="{c[0]:.6f} {c[1]:.6f} {c[2]:.6f}" quat="{_quat(R)}" rgba="{rgba}" {extra}/>')
        if chamfer > 0:
            s = math.sqrt(0.5)
            ex = np.array([s * n[0], s * n[1], -s])  # outward-down: into the material
            ez = np.cross(ex, t)
            Rc = np.stack([ex, t, ez], axis=1)
            mid = (apothem + chamfer / 2) * n + np.array([0, 0, z1 - chamfer / 2])
            cc = mid + thickness * ex
            out.append(f'<geom name="{name}_c{i}" type="box" size="{thickness:.6f} {half_len:.6f} {chamfer * s:.6f}" '
                       f'pos="{cc[0]:.6f} {cc[1]:.6f} {cc[2]:.6f}" quat="{_quat(Rc)}" rgba="{rgba}" {extra}/>')
    return "\n".join(out)
