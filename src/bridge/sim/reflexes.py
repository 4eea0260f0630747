"""Faults and errors: the robot's contact reflex and the simulator's own sanity checks.

After each batch of physics steps the contact wrench on the gripper (and the object it holds) is
compared with the task's reflex thresholds: held above them for ``fault_consecutive_ticks`` the
robot stops (*fault*, as a Franka's reflex does).  NaN states, MuJoCo's bad-acceleration warnings
and deep penetration end the episode as *error*: the physics can no longer be trusted, and neither
case is ever silently continued.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import reduce
from operator import or_

import mujoco
import numpy as np

from bridge.sim.config import SimConfig
from bridge.sim.model import GripperIds

_BAD_WARNINGS = np.array([int(mujoco.mjtWarning.mjWARN_BADQACC), int(mujoco.mjtWarning.mjWARN_BADQPOS),
                          int(mujoco.mjtWarning.mjWARN_BADQVEL)])
_GRIP, _OBJ, _PAD_L, _PAD_R = 1, 2, 4, 8  # contact-side classes (bit flags)


def _pair_tables() -> tuple[list[int], tuple[list[bool], list[bool]]]:
    """Per pair of side classes (c0 << 4 | c1): which pads touch the object (bit 0 left, bit 1
    right), and whether the contact is external to "the robot" without / with a grasp (the
    gripper, plus the object while both pads hold it)."""
    touch, ext = [], ([], [])
    for c0 in range(16):
        for c1 in range(16):
            pads = (c1 if c0 & _OBJ else 0) | (c0 if c1 & _OBJ else 0)
            touch.append((1 if pads & _PAD_L else 0) | (2 if pads & _PAD_R else 0))
            for grasped in (False, True):
                robot = _GRIP | (_OBJ if grasped else 0)
                ext[grasped].append(bool(c0 & robot) != bool(c1 & robot))
    return touch, ext


_PAIR_TOUCH, _PAIR_EXT = _pair_tables()


class Reflexes:
    """The wrench read-out and the fault / error state of one episode.

    ``terminal`` is None while the episode runs, then ``"fault"`` or ``"error"``.

    The checks run after every physics batch (:meth:`after_batch`), so they work on plain Python
    numbers and on views of ``data``'s arrays taken once (its arrays keep their memory for its
    lifetime; the contact and constraint arrays, which MuJoCo lays out anew each step, are read
    afresh): numpy's per-call overhead on a handful of contacts used to cost as much as the
    physics.  The numbers are the same, bit for bit, as the vectorised code they replace.
    """

    def __init__(self, model, data, task, cfg: SimConfig, ids: GripperIds, event: Callable[..., None]):
        self.model, self.data, self.task, self.cfg = model, data, task, cfg
        self.tcp_id, self.geom_is_gripper, self.pad_geoms = ids.tcp_site, ids.geom_is_gripper, ids.pad_geoms
        self._event = event
        self._qpos, self._qvel, self._warn_number = data.qpos, data.qvel, data.warning.number
        self._tcp_xpos = data.site_xpos[self.tcp_id]
        self._codes, self._codes_obj = None, None  # per-geom contact classes, built on first use
        self.reset()

    def reset(self) -> None:
        self.terminal: str | None = None
        self.faulted = False
        self.fault_reason: str | None = None
        self.error: str | None = None
        self.peak_force = 0.0
        self.wrench = np.zeros(6)
        self._zero = True  # the wrench is all zeros (no external contact)
        self.grasped = False
        self._over = 0

    def _fail_error(self, msg: str) -> None:
        self.error = msg
        self.terminal = "error"

    # --- after a batch of physics steps ----------------------------------------------------------
    def after_batch(self, robot: bool, update: Callable[[], None]) -> None:
        """``check_physics()``; unless that ended the episode, ``update()`` (the task's bookkeeping,
        which may read ``grasped`` from the previous batch) and ``check_fault(robot)``; the contact
        list is read once for both checks."""
        d = self.data
        n = d.ncon
        con = d.contact if n else None
        self._check_physics(n, con)
        if self.terminal is None:
            update()
            self._check_fault(robot, self._contact_wrench(n, con))

    def check_physics(self) -> None:
        n = self.data.ncon
        self._check_physics(n, self.data.contact if n else None)

    def _check_physics(self, n: int, con) -> None:
        d = self.data
        # one dot product each: finite iff every entry is (an overflow to inf falls through to the
        # exact test, so the verdict is the elementwise one)
        if not (math.isfinite(self._qpos.dot(self._qpos)) and math.isfinite(self._qvel.dot(self._qvel))):
            if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
                self._fail_error("physics: non-finite state (NaN/Inf)")
                return
        wn = self._warn_number
        if np.count_nonzero(wn) and wn[_BAD_WARNINGS].any():
            kind = mujoco.mjtWarning(int(_BAD_WARNINGS[np.argmax(wn[_BAD_WARNINGS] > 0)]))
            self._fail_error(f"physics: simulator warning {kind.name} (MuJoCo reset the state)")
            return
        if n:
            dist = con.dist
            lim = -self.cfg.penetration_limit
            if min(dist.tolist()) < lim and dist.min() < lim:  # (numpy's min decides when a NaN is in)
                i = int(np.argmin(dist))
                g1, g2 = con.geom1[i], con.geom2[i]
                self._fail_error(f"physics: penetration {-dist[i] * 1000:.1f} mm between "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g1)} and "
                                 f"{mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, g2)}")

    # --- the contact wrench --------------------------------------------------------------------
    def _geom_codes(self) -> list[int]:
        """Per geom id: bit flags gripper / object / left pad / right pad; one extra entry (0) last,
        so that a flex contact's geom id -1 reads it."""
        m = self.model
        is_obj = m.geom_bodyid == self.task.obj_id
        codes = (np.where(self.geom_is_gripper, _GRIP, 0) | np.where(is_obj, _OBJ, 0)).astype(int)
        codes[int(self.pad_geoms[0])] |= _PAD_L
        codes[int(self.pad_geoms[1])] |= _PAD_R
        return codes.tolist() + [0]

    def contact_wrench(self) -> np.ndarray:
        """External wrench (world frame, about the TCP) on the gripper and the object it holds.

        Contacts with a flex (a deformable object) carry geom id -1 and the flex id instead; a task
        whose object is a flex names it in ``task.object_flex``.
        """
        n = self.data.ncon
        return self._contact_wrench(n, self.data.contact if n else None)

    def _contact_wrench(self, n: int, con) -> np.ndarray:
        """``contact_wrench`` on the contact list ``con`` of ``n`` contacts.

        Contacts are classified through a per-geom table (gripper, object, pads); the grasp is both
        pads on the object; only contacts between "the robot" (the gripper, and the object while
        grasped) and the rest are summed, in contact order and with the floating-point operations
        of the vectorised sum this replaces (frame^T f per contact, then sums over contacts).
        """
        self.grasped = False
        self._zero = True
        if n == 0:
            self.wrench = np.zeros(6)
            return self.wrench
        if self._codes is None or self._codes_obj != self.task.obj_id:
            self._codes, self._codes_obj = self._geom_codes(), self.task.obj_id
        code = self._codes
        gl = con.geom.tolist()
        obj_flex = getattr(self.task, "object_flex", None)
        if obj_flex is None:
            pc = [code[a] << 4 | code[b] for a, b in gl]  # the pair of side classes, as one index
        else:
            pc = [(code[a] | (_OBJ if a < 0 and f0 == obj_flex else 0)) << 4
                  | (code[b] | (_OBJ if b < 0 and f1 == obj_flex else 0))
                  for (a, b), (f0, f1) in zip(gl, con.flex.tolist())]
        touch = reduce(or_, map(_PAIR_TOUCH.__getitem__, pc), 0)
        self.grasped = grasped = touch == 3  # both pads on the object
        is_ext = _PAIR_EXT[grasped]
        ext = [i for i, x in enumerate(pc) if is_ext[x]]
        if ext:
            efc_adr = con.efc_address.tolist()
            ext = [i for i in ext if efc_adr[i] >= 0]
        if not ext:
            self.wrench = np.zeros(6)
            return self.wrench
        robot = _GRIP | (_OBJ if grasped else 0)  # the classes of "the robot"'s side
        dims = con.dim.tolist()
        frames = con.frame.tolist()
        cpos = con.pos.tolist()
        efc = self.data.efc_force
        tx, ty, tz = self._tcp_xpos.tolist()
        first = True
        for i in ext:
            adr = efc_adr[i]
            if dims[i] >= 3:  # normal, two tangential rows; frictionless (condim 1) contacts have one
                fn, f1, f2 = efc[adr:adr + 3].tolist()
            else:
                fn, f1, f2 = float(efc[adr]), 0.0, 0.0
            F0, F1, F2, F3, F4, F5, F6, F7, F8 = frames[i]  # rows: normal, tangents (world)
            fx = F0 * fn + F3 * f1 + F6 * f2  # force of side 0 on side 1
            fy = F1 * fn + F4 * f1 + F7 * f2
            fz = F2 * fn + F5 * f1 + F8 * f2
            if not (pc[i] & robot):  # side 1 (the low bits) is not the robot's: it gets minus that
                fx, fy, fz = fx * -1.0, fy * -1.0, fz * -1.0
            px, py, pz = cpos[i]
            rx, ry, rz = px - tx, py - ty, pz - tz
            if first:  # sums in contact order, from the first term (as numpy's sum over axis 0)
                sx, sy, sz = fx, fy, fz
                mx, my, mz = ry * fz - rz * fy, rz * fx - rx * fz, rx * fy - ry * fx
                first = False
            else:
                sx += fx
                sy += fy
                sz += fz
                mx += ry * fz - rz * fy
                my += rz * fx - rx * fz
                mz += rx * fy - ry * fx
        self.wrench = np.array((sx, sy, sz, mx, my, mz))
        self._zero = False
        return self.wrench

    # --- the reflex ------------------------------------------------------------------------------
    def check_fault(self, robot: bool) -> None:
        """Update the wrench and peak force; on the robot device, trip the reflex when held too long."""
        self._check_fault(robot, self.contact_wrench())

    def _check_fault(self, robot: bool, w: np.ndarray) -> None:
        if not self._zero:
            f3, t3 = w[:3], w[3:]
            f, tq = math.sqrt(f3.dot(f3)), math.sqrt(t3.dot(t3))  # = np.linalg.norm, bit for bit
            if f > self.peak_force:
                self.peak_force = f
        else:
            f = tq = 0.0
        if not robot:
            return  # a human hand has no reflex
        spec = self.task.spec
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
