"""Pulley routing task (owned by the pulley engineer).

NIST task board #2 style: an elastic O-ring lies in the groove of a large pulley (A) and is parked,
slightly stretched, over two short pins; it must be grasped at its free end (the straight span
between the pins), stretched over a small flanged pulley (B) and let go in B's groove, so that it
ends wrapped around both pulleys.  The ring is a real 1-D ``flexcomp`` (a loop of spring edges with
capsule contacts), so routing, slipping and snapping back are simulated, not scripted.  Closing on
the span puts the inner pad inside the loop: the ring hangs on it (the tension is taken by the
pad's normal force, the squeeze keeps it from sliding down the pad) and is let go by a wrist twist.
Details and measurements: docs/sim_pulley.md.

Why the task has the paper's action-validity gap: while the ring is stretched towards B its tension
(two strands, ~10 N each at the peak stretch) pulls the gripper back towards A.  A rigid hand (the handheld
device) goes where the person wants; an impedance controller lags by ``Delta = F / K``.  A handheld
*observed* path, replayed at teleop stiffness, therefore lowers the ring end short of B's far side,
onto the flange and the bolt: the ring misses the groove and springs back (the paper's "touches the
top of the pulley and misses the groove").  A teleoperator, who watches the ring, commands the end
past the target until it is where it should be: the *desired* path carries the gap and succeeds.

Success (1.0) is read from the ring's vertices only: the ring's projection winds once round each
pulley's axis, every vertex within reach of either pulley's flanges is down in its groove (none
resting on a flange or the bolt), and the gripper no longer touches the ring.  Anything else is a
failure (0.0).
"""

from __future__ import annotations

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from bridge.sim.fastrot import eye4
from bridge.sim.tasks.base import Outcome, Task, TaskSpec

# --- geometry (rig frame, m) -------------------------------------------------------------------
PLATE_TOP = 0.006
GROOVE_LO, GROOVE_HI = 0.020, 0.032  # groove between the flanges
GROOVE_Z = 0.5 * (GROOVE_LO + GROOVE_HI)
FLANGE_T = 0.004
A_POS = np.array([-0.060, 0.0])  # large pulley: the ring starts here
A_GROOVE, A_FLANGE = 0.028, 0.033
B_POS = np.array([0.055, 0.0])  # small pulley: route the ring around it
B_GROOVE, B_FLANGE = 0.005, 0.0095
BOLT_R, BOLT_TOP = 0.0045, 0.041
PIN_X, PIN_Y, PIN_R, PIN_TOP = 0.0, 0.015, 0.0025, 0.034  # two parking pins at (PIN_X, +-PIN_Y)
RING_R = 0.002  # cross-section radius of the O-ring
RING_VERTS = 40
RING_MASS = 0.36  # kg: heavy for a stable explicit spring at dt = 1 ms; its weight is compensated
RING_REST = 0.235  # m, unstretched circumference
EDGE_STIFFNESS = 2500.0  # per edge (N/m); ring stiffness ~ EDGE_STIFFNESS / RING_VERTS
EDGE_DAMPING = 2.0
RING_FRICTION = 0.4  # rubber on polished pulleys and on the gripper pads (the ring has contact priority)
RIG_NOMINAL = np.array([0.06, 0.0, 0.0])
ROBOT_GRIP_FORCE = 40.0  # N per finger (a Franka hand holds 70 N): the hooked ring pulls the fingers apart

SPEC = TaskSpec(
    name="pulley",
    positions=("C", "L", "R", "T", "B"),
    position_offsets={"C": (0.0, 0.0, 0.0), "L": (0.0, 0.02, 0.0), "R": (0.0, -0.02, 0.0),
                      "T": (0.02, 0.0, 0.0), "B": (-0.02, 0.0, 0.0)},
    rubric={"routed": 1.0, "failed": 0.0},
    success_label="routed",
    force_limit=60.0,
    torque_limit=25.0,
    time_limit=40.0,
    train_offset_range=(0.025, 0.025, 0.0),
    extra={"support_profile": "teleop", "ring_rest_length": RING_REST, "edge_stiffness": EDGE_STIFFNESS},
)


def hull_path(circles, n: int, samples: int = 72) -> np.ndarray:
    """``n`` points evenly spaced (by arc length) on the taut loop around circles [(x, y, r), ...].

    A stretched elastic ring lying on pulleys/pins in one plane follows the boundary of the convex
    hull of their circles; used to construct ring states (park, in-hand, routed) directly.
    """
    th = np.linspace(0.0, 2 * np.pi, samples, endpoint=False)
    pts = np.concatenate([np.c_[x + r * np.cos(th), y + r * np.sin(th)] for x, y, r in circles])
    hull = pts[ConvexHull(pts).vertices]  # counter-clockwise
    closed = np.vstack([hull, hull[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    q = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.c_[np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])]


def loop_length(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1).sum())


def _cyl(name: str, x: float, y: float, r: float, z0: float, z1: float, rgba: str, extra: str = "") -> str:
    return (f'<geom name="{name}" type="cylinder" size="{r:.5f} {(z1 - z0) / 2:.5f}" '
            f'pos="{x:.5f} {y:.5f} {(z0 + z1) / 2:.5f}" rgba="{rgba}" {extra}/>')


def _pulley(tag: str, xy: np.ndarray, groove: float, flange: float, rgba: str) -> str:
    x, y = float(xy[0]), float(xy[1])
    return "\n      ".join([
        _cyl(f"{tag}_hub", x, y, groove, PLATE_TOP, GROOVE_HI + FLANGE_T, rgba),
        _cyl(f"{tag}_flange_lo", x, y, flange, GROOVE_LO - FLANGE_T, GROOVE_LO, rgba),
        _cyl(f"{tag}_flange_hi", x, y, flange, GROOVE_HI, GROOVE_HI + FLANGE_T, rgba),
    ])


PARK_CIRCLES = [(A_POS[0], A_POS[1], A_GROOVE + RING_R),  # rig-frame (x, y, r) of the ring's centre line
                (PIN_X, PIN_Y, PIN_R + RING_R), (PIN_X, -PIN_Y, PIN_R + RING_R)]
ROUTED_CIRCLES = [(A_POS[0], A_POS[1], A_GROOVE + RING_R), (B_POS[0], B_POS[1], B_GROOVE + RING_R)]


class PulleyTask(Task):
    spec = SPEC
    object_body = "ring_0"
    fixture_body = "rig"
    PHASE_RADIUS = 0.05  # m: ring end this close to B's axis (horizontally) ...
    PHASE_STRETCH = 1.15  # ... with the ring stretched this much: loaded routing
    ring_gravcomp = 1.0

    def scene_xml(self) -> str:
        rx, ry = RIG_NOMINAL[:2]
        spacing = RING_REST / RING_VERTS
        return f"""
    <body name="rig" pos="{rx} {ry} 0">
      <geom name="plate" type="box" size="0.11 0.05 {PLATE_TOP / 2}" pos="0 0 {PLATE_TOP / 2}" rgba="0.82 0.82 0.80 1"/>
      {_pulley("pa", A_POS, A_GROOVE, A_FLANGE, "0.25 0.27 0.30 1")}
      {_pulley("pb", B_POS, B_GROOVE, B_FLANGE, "0.60 0.62 0.66 1")}
      {_cyl("bolt", B_POS[0], B_POS[1], BOLT_R, GROOVE_HI + FLANGE_T, BOLT_TOP, "0.75 0.70 0.30 1")}
      {_cyl("pin_l", PIN_X, PIN_Y, PIN_R, PLATE_TOP, PIN_TOP, "0.55 0.35 0.25 1")}
      {_cyl("pin_r", PIN_X, -PIN_Y, PIN_R, PLATE_TOP, PIN_TOP, "0.55 0.35 0.25 1")}
    </body>
    <flexcomp name="ring" type="circle" count="{RING_VERTS + 1} 1 1" spacing="{spacing:.6f} {spacing:.6f} {spacing:.6f}"
              radius="{RING_R}" dim="1" mass="{RING_MASS}" pos="{rx + A_POS[0]} {ry + A_POS[1]} {GROOVE_Z + 0.05}"
              rgba="0.10 0.10 0.10 1">
      <edge stiffness="{EDGE_STIFFNESS}" damping="{EDGE_DAMPING}"/>
      <contact selfcollide="none" condim="4" priority="1" friction="{RING_FRICTION} 0.005 0.0001" solref="0.004 1"
               solimp="0.95 0.99 0.0005"/>
    </flexcomp>
"""

    def bind(self, env) -> None:
        super().bind(env)
        m = env.model
        self.flex_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "ring")
        adr, n = m.flex_vertadr[self.flex_id], m.flex_vertnum[self.flex_id]
        self.vert_body = m.flex_vertbodyid[adr:adr + n].copy()
        self.n_verts = int(n)
        self.vert_adr = int(adr)
        self.vert_qadr = np.array([m.jnt_qposadr[m.body_jntadr[b]] for b in self.vert_body])
        self.vert_vadr = np.array([m.jnt_dofadr[m.body_jntadr[b]] for b in self.vert_body])
        self.vert_pos0 = m.body_pos[self.vert_body].copy()  # the slide joints measure from here (world)
        e0, ne = m.flex_edgeadr[self.flex_id], m.flex_edgenum[self.flex_id]
        m.flexedge_length0[e0:e0 + ne] = RING_REST / ne
        m.body_gravcomp[self.vert_body] = self.ring_gravcomp
        self.pad_geoms = set(int(g) for g in env.ids.pad_geoms)

    # --- ring state ---------------------------------------------------------------------------
    def verts(self) -> np.ndarray:
        """World positions of the ring's vertices (n, 3), as of the last forward pass."""
        return self.env.data.flexvert_xpos[self.vert_adr:self.vert_adr + self.n_verts]

    def set_ring(self, xyz: np.ndarray) -> None:
        """Place the ring's vertices at world positions (n, 3), at rest."""
        d = self.env.data
        q = np.asarray(xyz, dtype=float) - self.vert_pos0
        for i in range(self.n_verts):
            d.qpos[self.vert_qadr[i]:self.vert_qadr[i] + 3] = q[i]
            d.qvel[self.vert_vadr[i]:self.vert_vadr[i] + 3] = 0.0
        mujoco.mj_forward(self.env.model, d)  # vertex positions and contacts for read-outs

    def rig_xy(self) -> np.ndarray:
        return self.env.data.xpos[self.rig_id][:2]

    def rig_z(self) -> float:
        return float(self.env.data.xpos[self.rig_id][2])

    def ring_on_circles(self, circles, z: float | None = None) -> np.ndarray:
        """Taut ring around rig-frame circles, as world vertex positions (n, 3)."""
        xy = hull_path([(x, y, r) for x, y, r in circles], self.n_verts) + self.rig_xy()
        zz = self.rig_z() + GROOVE_Z if z is None else z
        return np.c_[xy, np.full(self.n_verts, zz)]

    def ring_length(self) -> float:
        return loop_length(self.verts()[:, :2])

    def ring_touches_gripper(self) -> bool:
        d = self.env.data
        n = d.ncon
        if n == 0:
            return False
        c = d.contact
        fid, pads = self.flex_id, self.pad_geoms
        return any((f0 == fid and g1 in pads) or (f1 == fid and g0 in pads)
                   for (f0, f1), (g0, g1) in zip(c.flex.tolist(), c.geom.tolist()))

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, offset: np.ndarray, options: dict) -> None:
        m, d = self.env.model, self.env.data
        m.body_pos[self.rig_id] = self.rig_pos0 + offset
        if self.env.device == "robot" and "grip_force" not in options:
            self.env.set_grip_force(ROBOT_GRIP_FORCE)
        mujoco.mj_kinematics(m, d)
        self.set_ring(self.ring_on_circles(PARK_CIRCLES))

    def ring_end(self) -> np.ndarray:
        """World position of the ring's far end (the part that is grasped and routed): a soft arg-max
        of the vertices' horizontal distance from pulley A, so it moves smoothly."""
        v = self.verts()
        dist = np.linalg.norm(v[:, :2] - (self.rig_xy() + A_POS), axis=1)
        w = np.exp((dist - dist.max()) / 0.004)
        return (w[:, None] * v).sum(0) / w.sum()

    def winding(self, center_xy: np.ndarray) -> int:
        """How many times the ring (projected on the table) goes round a pulley's axis."""
        rel = self.verts()[:, :2] - (self.rig_xy() + center_xy)
        ang = np.arctan2(rel[:, 1], rel[:, 0])
        step = np.diff(np.r_[ang, ang[:1]])
        step = (step + np.pi) % (2 * np.pi) - np.pi
        return int(round(abs(step.sum()) / (2 * np.pi)))

    def seated_on(self, center_xy: np.ndarray, flange: float) -> bool:
        """Every vertex within the flange's reach is down in the groove (none on top of a flange)."""
        v = self.verts()
        near = np.linalg.norm(v[:, :2] - (self.rig_xy() + center_xy), axis=1) < flange + RING_R + 0.002
        z = v[near, 2] - self.rig_z()
        return bool(near.sum() >= 2 and np.all((z > GROOVE_LO) & (z < GROOVE_HI)))

    def evaluate(self) -> Outcome:
        """Routed: the ring goes once round each pulley, seated in both grooves, and is let go."""
        r = self.spec.rubric
        routed = (self.winding(B_POS) == 1 and self.winding(A_POS) == 1 and self.seated_on(B_POS, B_FLANGE)
                  and self.seated_on(A_POS, A_FLANGE) and not self.ring_touches_gripper())
        label = "routed" if routed else "failed"
        return Outcome(label, r[label], routed)

    def phase(self) -> int:
        """Loaded routing: the ring is in the hand, stretched, with its end near pulley B."""
        if not self.ring_touches_gripper():
            return 0
        end = self.ring_end()
        near_b = np.linalg.norm(end[:2] - (self.rig_xy() + B_POS)) < self.PHASE_RADIUS
        return int(near_b and self.ring_length() > self.PHASE_STRETCH * RING_REST)

    def object_pose(self) -> np.ndarray:
        """The ring's end, its frame's x axis pointing away from pulley A (horizontal), z up."""
        end = self.ring_end()
        ex = end[:2] - (self.rig_xy() + A_POS)
        ex = ex / max(np.linalg.norm(ex), 1e-9)
        T = eye4()
        T[:3, 0] = [ex[0], ex[1], 0.0]
        T[:3, 1] = [-ex[1], ex[0], 0.0]
        T[:3, 3] = end
        return T

    def fixture_pose(self) -> np.ndarray:
        T = eye4()
        T[:3, :3] = self.env.data.xmat[self.rig_id].reshape(3, 3)
        T[:2, 3] = self.rig_xy() + B_POS
        T[2, 3] = self.rig_z() + GROOVE_Z
        return T

    # --- what the scripted demonstrators need ------------------------------------------------------
    def waypoints(self) -> dict:
        """World positions a person would read off the scene (the camera sees ring and pulleys)."""
        rig = np.r_[self.rig_xy(), self.rig_z()]
        v = self.verts()
        span = v[(v[:, 0] - rig[0]) > PIN_X]  # the free span of the parked ring, beyond the pins
        grasp = span.mean(0) if len(span) else self.ring_end()
        return {"ring_end": self.ring_end(), "grasp": grasp, "a_center": np.r_[rig[:2] + A_POS, rig[2] + GROOVE_Z],
                "b_center": np.r_[rig[:2] + B_POS, rig[2] + GROOVE_Z], "groove_z": rig[2] + GROOVE_Z,
                "b_top": rig[2] + BOLT_TOP, "pin_top": rig[2] + PIN_TOP, "b_flange": B_FLANGE}

    # --- starts ------------------------------------------------------------------------------------
    def start_pose(self, rng: np.random.Generator) -> np.ndarray:
        """Initial TCP pose: above the parked ring, pointing down, with a little spread."""
        from bridge.sim.tasks.battery import down_rotvec

        p = np.r_[self.rig_xy() + [PIN_X, 0.0], self.rig_z() + 0.12]
        p = p + rng.uniform([-0.03, -0.03, -0.02], [0.03, 0.03, 0.02])
        return np.r_[p, down_rotvec(rng.uniform(-0.2, 0.2))]

    def hold_ring_at(self, tcp: np.ndarray) -> None:
        """Ring hooked on the closed gripper at ``tcp`` (world), strands running back to pulley A."""
        rig = np.r_[self.rig_xy(), self.rig_z()]
        end = tcp[:2] - rig[:2]
        half = 0.0085  # held across the pad width
        d = end - A_POS
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        circles = [(A_POS[0], A_POS[1], A_GROOVE + RING_R),
                   (*(end + half * n), RING_R), (*(end - half * n), RING_R)]
        xy = hull_path(circles, self.n_verts) + rig[:2]
        # height: in A's groove near A, rising linearly to the hand
        along = (xy - (rig[:2] + A_POS)) @ (d / np.linalg.norm(d))
        s = np.clip((along - A_GROOVE) / max(np.linalg.norm(d) - A_GROOVE, 1e-6), 0.0, 1.0)
        z = rig[2] + GROOVE_Z + s * (tcp[2] - rig[2] - GROOVE_Z)
        self.set_ring(np.c_[xy, z])

    def intermediate_start(self, rng: np.random.Generator, options: dict) -> None:
        """Ring already hooked in the hand, stretched, just short of pulley B (where support demos begin)."""
        from bridge.sim.tasks.battery import down_rotvec

        env, m, d = self.env, self.env.model, self.env.data
        rig = np.r_[self.rig_xy(), self.rig_z()]
        tcp = np.r_[rig[:2] + B_POS + [rng.uniform(-0.035, -0.025), rng.uniform(-0.004, 0.004)],
                    rig[2] + BOLT_TOP + rng.uniform(0.012, 0.018)]
        env.teleport_gripper(np.r_[tcp, down_rotvec(rng.uniform(-0.08, 0.08))], 0.004)
        mujoco.mj_kinematics(m, d)
        self.hold_ring_at(tcp)
        d.ctrl[env.ids.finger_act] = 0.0
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=300)
