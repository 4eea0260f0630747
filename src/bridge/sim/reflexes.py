"""Faults and errors: the robot's contact reflex and the simulator's own sanity checks.

After each batch of physics steps the contact wrench on the gripper (and the object it holds) is
compared with the task's reflex thresholds: held above them for ``fault_consecutive_ticks`` the
robot stops (*fault*, as a Franka's reflex does).  NaN states, MuJoCo's bad-acceleration warnings
and deep penetration end the episode as *error*: the physics can no longer be trusted, and neither
case is ever silently continued.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from bridge.sim.config import SimConfig
from bridge.sim.model import GripperIds

_BAD_WARNINGS = np.array([int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQPOS),
                          int(mujoco.mjtWarning.mjWARN_BADQVEL)])


class Reflexes:
    """The wrench read-out and the fault / error state of one episode.

    ``terminal`` is None while the episode runs, then ``"fault"`` or ``"error"``.
    """

    def __init__(self, model, data, task, cfg: SimConfig, ids: GripperIds, event: Callable[..., None]):
        self.model, self.data, self.task, self.cfg = model, data, task, cfg
        self.tcp_id, self.geom_is_gripper, self.pad_geoms = ids.tcp_site, ids.geom_is_gripper, ids.pad_geoms
        self._event = event
        self.reset()

    def reset(self) -> None:
        self.terminal: str | None = None
        self.faulted = False
        self.fault_reason: str | None = None
        self.error: str | None = None
        self.peak_force = 0.0
        self.wrench = np.zeros(6)
        self.grasped = False
        self._over = 0

    def _fail_error(self, msg: str) -> None:
        self.error = msg
        self.terminal = "error"

    def check_physics(self) -> None:
        d = self.data
        if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
            self._fail_error("physics: non-finite state (NaN/Inf)")
            return
        if d.warning.number[_BAD_WARNINGS].any():
            kind = mujoco.mjtWarning(int(_BAD_WARNINGS[np.argmax(d.warning.number[_BAD_WARNINGS] > 0)]))
            self._fail_error(f"physics: simulator warning {kind.name} (MuJoCo reset the state)")
            return
        if d.ncon:
            dist = d.contact.dist[: d.ncon]
            if dist.min() < -self.cfg.penetration_limit:
                i = int(np.argmin(dist))
                g1, g2 = d.contact.geom1[i], d.contact.geom2[i]
                self._fail_error(f"physics: penetration {-dist[i] * 1000:.1f} mm between "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g1)} and "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g2)}")

    def contact_wrench(self) -> np.ndarray:
        """External wrench (world frame, about the TCP) on the gripper and the object it holds.

        Contacts with a flex (a deformable object) carry geom id -1 and the flex id instead; a task
        whose object is a flex names it in ``task.object_flex``.
        """
        m, d = self.model, self.data
        n = d.ncon
        self.grasped = False
        if n == 0:
            self.wrench = np.zeros(6)
            return self.wrench
        g = d.contact.geom[:n]
        valid = g >= 0
        gs = np.maximum(g, 0)
        obj_flex = getattr(self.task, "object_flex", None)
        is_obj = np.where(valid, m.geom_bodyid[gs] == self.task.obj_id, False)
        if obj_flex is not None:
            is_obj |= (~valid) & (d.contact.flex[:n] == obj_flex)
        is_grip = valid & self.geom_is_gripper[gs]
        pl, pr = self.pad_geoms
        touch_l = ((g[:, 0] == pl) & is_obj[:, 1]) | ((g[:, 1] == pl) & is_obj[:, 0])
        touch_r = ((g[:, 0] == pr) & is_obj[:, 1]) | ((g[:, 1] == pr) & is_obj[:, 0])
        self.grasped = bool(touch_l.any() and touch_r.any())
        side = is_grip | (is_obj & self.grasped)  # (n, 2): which contact sides belong to "the robot"
        ext = (side[:, 0] != side[:, 1]) & (d.contact.efc_address[:n] >= 0)
        if not np.any(ext):
            self.wrench = np.zeros(6)
            return self.wrench
        idx = np.nonzero(ext)[0]
        adr = d.contact.efc_address[idx]
        tangential = (d.contact.dim[idx] >= 3)  # frictionless (condim 1) contacts have one row
        f_t1 = np.where(tangential, d.efc_force[np.where(tangential, adr + 1, adr)], 0.0)
        f_t2 = np.where(tangential, d.efc_force[np.where(tangential, adr + 2, adr)], 0.0)
        f_local = np.stack([d.efc_force[adr], f_t1, f_t2], axis=1)
        frames = d.contact.frame[idx].reshape(-1, 3, 3)
        f_world = np.einsum("nij,ni->nj", frames, f_local)  # force of side 0 on side 1
        sign = np.where(side[idx, 1], 1.0, -1.0)[:, None]
        f_on = f_world * sign
        r = d.contact.pos[idx] - d.site_xpos[self.tcp_id]
        self.wrench = np.concatenate([f_on.sum(0), np.cross(r, f_on).sum(0)])
        return self.wrench

    def check_fault(self, robot: bool) -> None:
        """Update the wrench and peak force; on the robot device, trip the reflex when held too long."""
        w = self.contact_wrench()
        f, tq = float(np.linalg.norm(w[:3])), float(np.linalg.norm(w[3:]))
        self.peak_force = max(self.peak_force, f)
        spec = self.task.spec
        if not robot:
            return  # a human hand has no reflex
        if f > spec.force_limit or tq > spec.torque_limit:
            self._over += 1
            if self._over >= self.cfg.fault_consecutive_ticks:
                self.faulted = True
                self.fault_reason = (f"contact force {f:.1f} N > {spec.force_limit:.0f} N" if f > spec.force_limit
                                     else f"contact torque {tq:.2f} N m > {spec.torque_limit:.0f} N m")
                self.terminal = "fault"
                self._event("fault", reason=self.fault_reason)
        else:
            self._over = 0
