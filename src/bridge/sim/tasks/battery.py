"""Spring-loaded battery insertion.

An AA-size battery stands in a tray; it must be picked and pushed into a compartment whose spring
terminal (a slide joint with stiffness and preload, stiff limits) pushes back.  Seating needs the
spring held fully compressed: a snap latch (a weld switched on by the simulation when the battery
bottom reaches the seat, centred and upright) then keeps it, as a real battery clip does.  With a
Cartesian impedance controller a target *at* the seat stops short by Delta = k (T + p) / (K + k)
(T travel, p preload, k spring, K controller stiffness): the paper's action-validity gap.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from bridge.control.gains import Gains
from bridge.sim.fastrot import eye4
from bridge.sim.tasks.base import Outcome, Task, TaskSpec
from bridge.sim.tasks.geometry import ring_walls

RADIUS = 0.00725  # AA: 14.5 mm diameter
LENGTH = 0.050  # 50 mm
MASS = 0.025  # kg (AA ~ 23 g)
CLEARANCE = 0.00075  # radial, square hole
HOLE = RADIUS + CLEARANCE  # apothem of the square hole
RIM_Z = 0.027  # top of the compartment walls (rig frame)
NEAR_HOLE = 0.025  # the part's bottom this close to the hole's axis (m): over the opening
PERTURB_FLOOR, PERTURB_RAMP = 0.003, 0.010  # m above the rim: see BatteryTask.perturbation_scale
PLUNGER_TOP = 0.015  # spring terminal top at rest
TRAVEL = 0.005  # T: spring travel to the seat
PRELOAD = 0.0025  # p: preload compression
SPRING_K = 2500.0  # k: N/m
SEAT_Z = PLUNGER_TOP - TRAVEL  # battery bottom when seated
SEAT_TOL = 0.001  # latch when the bottom is within this of the seat
TRAY = np.array([-0.14, 0.0, 0.0])  # battery tray in the rig frame
RIG_NOMINAL = np.array([0.10, 0.0, 0.0])
COS_UPRIGHT = float(np.cos(np.deg2rad(8.0)))  # seated only with the axis within 8 degrees of vertical

# Insertion against a sprung seat: compliant across the insertion axis, so the chamfer can centre a
# part that arrives off axis instead of the controller pressing it into the rim; stiff along it, so
# the seat's spring force k (T + p) needs a small overshoot of the command.  Measured with
# `python benchmarks/contact_gains.py --task battery --lateral-mm 6` (docs/sim.md).
INSERTION_GAINS = Gains(stiffness=[300.0, 300.0, 2000.0, 30.0, 30.0, 30.0])
# where the scripted support demos start (intermediate_start): the part's bottom within this
# half-width (m, per axis) of the opening's axis, and this high (m) above the rim
SUPPORT_START_LATERAL = 0.003
SUPPORT_START_HEIGHT = (0.008, 0.020)

SPEC = TaskSpec(
    name="battery",
    positions=("L", "C", "R"),
    position_offsets={"L": (0.0, 0.01, 0.0), "C": (0.0, 0.0, 0.0), "R": (0.0, -0.01, 0.0)},
    rubric={"full": 1.0, "not_fully_inserted": 0.75, "improperly_placed": 0.5, "ejected_or_dropped": 0.25,
            "missed_pick": 0.0},
    success_label="full",
    force_limit=40.0,
    torque_limit=25.0,
    time_limit=40.0,
    train_offset_range=(0.005, 0.015, 0.0),
    support_gains=INSERTION_GAINS,
    extra={"spring_k": SPRING_K, "travel": TRAVEL, "preload": PRELOAD},
)


class BatteryTask(Task):
    spec = SPEC
    object_body = "battery"
    RADIUS = RADIUS
    LENGTH = LENGTH
    MASS = MASS
    CLEARANCE = CLEARANCE
    HOLE = HOLE
    RIM_Z = RIM_Z
    PLUNGER_TOP = PLUNGER_TOP
    TRAVEL = TRAVEL
    PRELOAD = PRELOAD
    SPRING_K = SPRING_K
    SEAT_Z = SEAT_Z
    SEAT_TOL = SEAT_TOL
    TRAY = TRAY
    RIG_NOMINAL = RIG_NOMINAL
    N_SIDES = 4
    WALL_RGBA = "0.20 0.22 0.25 1"
    OBJECT_RGBA = "0.15 0.55 0.20 1"
    CHAMFER = 0.003
    FOOT = 0.0045  # flat foot (half side): a capsule alone balances on a point
    WALL = 0.012

    def scene_xml(self) -> str:
        walls = ring_walls("comp", self.N_SIDES, self.HOLE, self.WALL, 0.0, self.RIM_Z,
                           chamfer=self.CHAMFER, rgba=self.WALL_RGBA)
        tray = ring_walls("tray", 4, self.RADIUS + 0.0025, 0.004, 0.0, 0.010, rgba="0.55 0.35 0.25 1")
        return f"""
    <body name="rig" pos="{self.RIG_NOMINAL[0]} {self.RIG_NOMINAL[1]} 0">
      {walls}
      <geom name="chassis" type="box" size="0.045 0.035 0.004" pos="0 0 0.004" rgba="0.30 0.32 0.36 1"/>
      <body name="plunger" pos="0 0 {self.PLUNGER_TOP - 0.002}">
        <joint name="spring" type="slide" axis="0 0 1" range="-{self.TRAVEL} 0" stiffness="{self.SPRING_K}"
               springref="{self.PRELOAD}" damping="4" armature="0.01" limited="true"/>
        <geom name="terminal" type="box" size="{self.HOLE - 0.0006} {self.HOLE - 0.0006} 0.002" mass="0.05"
              rgba="0.80 0.70 0.30 1"/>
      </body>
      <body name="tray" pos="{self.TRAY[0]} {self.TRAY[1]} 0">
        {tray}
      </body>
    </body>
    <body name="{self.object_body}" pos="{self.RIG_NOMINAL[0] + self.TRAY[0]} 0 {self.LENGTH / 2 + 0.0005}">
      <freejoint name="{self.object_body}"/>
      <geom name="{self.object_body}" type="capsule" size="{self.RADIUS} {self.LENGTH / 2 - self.RADIUS}"
            mass="{self.MASS}" rgba="{self.OBJECT_RGBA}" friction="0.6 0.005 0.0001"/>
      <geom name="{self.object_body}_foot" type="box" size="{self.FOOT} {self.FOOT} 0.0008"
            pos="0 0 {-self.LENGTH / 2 + 0.0007}" mass="0.001" rgba="{self.OBJECT_RGBA}"/>
      <geom name="{self.object_body}_cap" class="visual" type="cylinder" size="0.0035 0.0012"
            pos="0 0 {self.LENGTH / 2}" rgba="0.85 0.85 0.85 1"/>
    </body>
"""

    def extra_xml(self) -> str:
        return f"""<contact><exclude body1="rig" body2="plunger"/></contact>
  <equality><weld name="latch" body1="rig" body2="{self.object_body}" active="false" solref="0.004 1"/></equality>"""

    def bind(self, env) -> None:
        super().bind(env)
        m = env.model
        self.latch_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, "latch")
        self.spring_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "spring")]
        self.obj_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, self.object_body)]
        self.obj_vadr = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, self.object_body)]
        # views of the rows read every control tick (``data``'s arrays keep their memory)
        d = env.data
        self._obj_xpos, self._obj_xmat, self._rig_xpos = d.xpos[self.obj_id], d.xmat[self.obj_id], d.xpos[self.rig_id]
        self._spring_q = d.qpos[self.spring_qadr:self.spring_qadr + 1]

    # --- geometry read-outs --------------------------------------------------------------------
    def hole_pos(self) -> np.ndarray:
        return self.env.data.xpos[self.rig_id] + np.array([0.0, 0.0, self.RIM_Z])

    def tray_pos(self) -> np.ndarray:
        return self.env.data.xpos[self.rig_id] + self.TRAY

    def battery_axis(self) -> np.ndarray:
        return self.env.data.xmat[self.obj_id].reshape(3, 3)[:, 2]

    def object_pose(self) -> np.ndarray:
        """The part as the wrist camera sees it: position and symmetry axis.

        Its roll about its own axis is invisible (and irrelevant to the task), so the frame is built
        from the axis alone; with the body's full rotation, support segments (which start with the
        part already in hand) and full episodes differed in that unobservable roll, which made
        their scene states separable for no physical reason.
        """
        d = self.env.data
        m = d.xmat[self.obj_id].tolist()
        zx, zy, zz = m[2], m[5], m[8]
        # x = ref - (ref . z) z, normalised, for ref the world x axis (or y when z is close to it)
        if abs(zx) < 0.99:
            x = (1.0 - zx * zx, -zx * zy, -zx * zz)
        else:
            x = (-zy * zx, 1.0 - zy * zy, -zy * zz)
        n = _norm(x)
        x0, x1, x2 = x[0] / n, x[1] / n, x[2] / n
        T = eye4()
        T[:3, 0] = x0, x1, x2
        T[:3, 1] = zy * x2 - zz * x1, zz * x0 - zx * x2, zx * x1 - zy * x0  # z cross x
        T[:3, 2] = zx, zy, zz
        T[:3, 3] = d.xpos[self.obj_id]
        return T

    def battery_ends(self) -> tuple[np.ndarray, np.ndarray]:
        bottom, top, _ = self._ends()
        return np.array(bottom), np.array(top)

    def _ends(self) -> tuple[tuple[float, float, float], tuple[float, float, float], float]:
        """(bottom, top, the axis' z): the part's ends as plain floats (read every control tick).

        The axis is the body's z, turned to point up; its z before the turn comes back too.
        """
        cx, cy, cz = self._obj_xpos.tolist()
        m = self._obj_xmat.tolist()
        ax, ay, az = raw = m[2], m[5], m[8]
        if az < 0:
            ax, ay, az = -ax, -ay, -az
        L = self.LENGTH
        hx, hy, hz = ax * L / 2, ay * L / 2, az * L / 2
        return (cx - hx, cy - hy, cz - hz), (cx + hx, cy + hy, cz + hz), raw[2]

    def fixture_pose(self) -> np.ndarray:
        d = self.env.data
        T = eye4()
        T[:3, :3] = d.xmat[self.rig_id].reshape(3, 3)
        x, y, z = d.xpos[self.rig_id].tolist()
        T[:3, 3] = x + 0.0, y + 0.0, z + self.RIM_Z  # hole_pos()
        return T

    # --- episode ---------------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator, offset: np.ndarray, options: dict) -> None:
        m, d = self.env.model, self.env.data
        m.body_pos[self.rig_id] = self.rig_pos0 + offset
        d.eq_active[self.latch_id] = 0
        d.qpos[self.spring_qadr] = 0.0
        jitter = rng.uniform(-0.0015, 0.0015, size=2) if options.get("jitter", True) else np.zeros(2)
        pos = self.rig_pos0 + offset + self.TRAY + np.array([jitter[0], jitter[1], self.LENGTH / 2 + 0.0003])
        yaw = rng.uniform(-np.pi, np.pi) if options.get("jitter", True) else 0.0
        d.qpos[self.obj_qadr:self.obj_qadr + 3] = pos
        d.qpos[self.obj_qadr + 3:self.obj_qadr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        d.qvel[self.obj_vadr:self.obj_vadr + 6] = 0
        mujoco.mj_kinematics(m, d)
        self.latched = False
        self.latch_time = None
        self.lifted = False
        self.pushes = PushCounter()

    def place_object(self, pos: np.ndarray, quat_wxyz=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Put the battery at a world pose (constructed states for tests and intermediate starts)."""
        d = self.env.data
        d.qpos[self.obj_qadr:self.obj_qadr + 3] = pos
        d.qpos[self.obj_qadr + 3:self.obj_qadr + 7] = quat_wxyz
        d.qvel[self.obj_vadr:self.obj_vadr + 6] = 0

    def _lateral(self, point) -> float:
        """Horizontal distance of ``point`` from the hole's axis."""
        rx, ry, _ = self._rig_xpos.tolist()
        return _norm((float(point[0]) - rx, float(point[1]) - ry))

    def seated(self) -> bool:
        bottom, _, az = self._ends()
        return self._seated(bottom, az)

    def _seated(self, bottom, az: float) -> bool:
        """Upright, centred and down at the seat (the cheap tests first; the verdict is the same)."""
        if not (az > COS_UPRIGHT or az < -COS_UPRIGHT):
            return False
        if not bottom[2] - float(self._rig_xpos[2]) <= self.SEAT_Z + self.SEAT_TOL:
            return False
        return self._lateral(bottom) < self.CLEARANCE + 0.001

    def update(self) -> None:
        bottom, _, az = self._ends()
        if not self.lifted and bottom[2] > 0.02 and self.env.object_grasped():
            self.lifted = True
        if not self.latched:
            self.pushes.update(self.env.time, -float(self._spring_q[0]))
            if self._seated(bottom, az):
                self._latch()

    def _latch(self) -> None:
        m, d = self.env.model, self.env.data
        # weld relpose: pose of body2 (battery) in the frame of body1 (rig), frozen at the click
        R1 = d.xmat[self.rig_id].reshape(3, 3)
        p_rel = R1.T @ (d.xpos[self.obj_id] - d.xpos[self.rig_id])
        q1 = d.xquat[self.rig_id].copy()
        q1_inv = q1 * np.array([1, -1, -1, -1])
        q_rel = np.zeros(4)
        mujoco.mju_mulQuat(q_rel, q1_inv, d.xquat[self.obj_id])
        m.eq_data[self.latch_id, 0:3] = 0.0
        m.eq_data[self.latch_id, 3:6] = p_rel
        m.eq_data[self.latch_id, 6:10] = q_rel
        m.eq_data[self.latch_id, 10] = 1.0
        d.eq_active[self.latch_id] = 1
        self.latched = True
        self.latch_time = self.env.time

    def bottom_offset(self) -> tuple[float, float]:
        """The object's bottom: lateral distance from the hole's axis and height above the rig (m)."""
        bottom, _, _ = self._ends()
        return self._lateral(bottom), bottom[2] - float(self.env.data.xpos[self.rig_id][2])

    def evaluate(self) -> Outcome:
        r = self.spec.rubric
        lat, z = self.bottom_offset()
        if self.latched:
            label = "full"
        elif lat < self.HOLE + 0.001 and z < self.RIM_Z - 0.003:
            label = "not_fully_inserted"
        elif lat < 0.03 and z < self.RIM_Z + 0.03:
            label = "improperly_placed"
        elif self.lifted:
            label = "ejected_or_dropped"
        else:
            label = "missed_pick"
        return Outcome(label, r[label], label == self.spec.success_label)

    def contact_stats(self) -> dict:
        """The push against the spring terminal: the paper's contact-phase failure, measured.

        A target that tracks an observed trajectory stops short of the seat (Delta = k (T + p) / (K + k)),
        so a policy that seats anyway must push harder than the demonstration showed, or push again:
        ``pushes`` counts compressions of the terminal before the click, ``contact_to_seat_s`` the time
        from first touching it.
        """
        return self.pushes.stats(self.latch_time, self.TRAVEL)

    def phase(self) -> int:
        bottom, top, _ = self._ends()
        z = bottom[2] - float(self.env.data.xpos[self.rig_id][2])
        near_hole = self._lateral(bottom) < NEAR_HOLE and z < self.RIM_Z + 0.02
        if not near_hole:
            return 0
        tx, ty, tz = self.env.data.site_xpos[self.env.ids.tcp_site].tolist()
        hand_on_battery = _norm((tx - top[0], ty - top[1], tz - top[2])) < 0.035
        released = self.latched and self.env.gripper_width() > 2 * self.RADIUS + 0.004
        return int(hand_on_battery and not released)

    def perturbation_scale(self) -> float:
        """Demo command perturbations (``perturb_until="contact"``) fade out as the part's bottom comes
        down over the opening from PERTURB_FLOOR + PERTURB_RAMP to PERTURB_FLOOR above the rim, so the
        approach inside the support phase is shown with recoveries and the contact as it is."""
        lateral, z = self.bottom_offset()
        if lateral >= NEAR_HOLE:
            return 1.0
        return min(1.0, max(0.0, (z - self.RIM_Z - PERTURB_FLOOR) / PERTURB_RAMP))

    # --- what the scripted demonstrators need ------------------------------------------------------
    def waypoints(self) -> dict:
        """Key world positions derived from the current state (the camera would see these)."""
        bottom, top = self.battery_ends()
        return {"object_top": top, "object_bottom": bottom, "hole": self.hole_pos(),
                "seat_z": self.env.data.xpos[self.rig_id][2] + self.SEAT_Z, "object_length": self.LENGTH,
                "object_radius": self.RADIUS, "rim_z": self.env.data.xpos[self.rig_id][2] + self.RIM_Z,
                "contact_z": self.env.data.xpos[self.rig_id][2] + self.PLUNGER_TOP}

    # --- starts ------------------------------------------------------------------------------------
    def start_pose(self, rng: np.random.Generator) -> np.ndarray:
        """Initial TCP pose: above the tray, pointing down, with a little spread."""
        p = self.tray_pos() + np.array([0.02, 0.0, 0.17]) + rng.uniform([-0.03, -0.03, -0.02], [0.03, 0.03, 0.02])
        return np.r_[p, down_rotvec(rng.uniform(-0.2, 0.2))]

    def intermediate_start(self, rng: np.random.Generator, options: dict) -> None:
        """Battery already in hand a little above the compartment (where support demos begin).

        ``options["start_lateral"]``: half-width (m) of the uniform lateral offset from the hole,
        3 mm by default; wider starts cover where a learned base actually hands over.
        """
        env, m, d = self.env, self.env.model, self.env.data
        hole = self.hole_pos()
        half = float(options.get("start_lateral", SUPPORT_START_LATERAL))
        lat = rng.uniform(-half, half, size=2)
        height = rng.uniform(*SUPPORT_START_HEIGHT)
        g = rng.uniform(0.015, 0.018)
        bottom = np.array([hole[0] + lat[0], hole[1] + lat[1], hole[2] + height])
        tcp = bottom + np.array([0, 0, self.LENGTH - g])
        yaw = rng.uniform(-0.15, 0.15)
        env.teleport_gripper(np.r_[tcp, down_rotvec(yaw)], 2 * self.RADIUS + 0.004)
        pose = bottom + np.array([0, 0, self.LENGTH / 2])
        self.place_object(pose)
        mujoco.mj_forward(m, d)
        target = options.get("grip_width", 0.0) / 2
        for i in range(40):  # close at the jaw's speed (object held in place until gripped), then settle
            cur = d.ctrl[env.ids.finger_act]
            d.ctrl[env.ids.finger_act] = cur + np.clip(target - cur, -0.001, 0.001)
            if i < 8:
                self.place_object(pose)
            mujoco.mj_step(m, d, nstep=10)
        self.lifted = True


class PushCounter:
    """Compressions of a sprung terminal, with hysteresis: a push starts past ``start`` and ends
    once the terminal springs back above ``end`` (m of compression)."""

    def __init__(self, start: float = 0.0005, end: float = 0.0002):
        self.start, self.end = start, end
        self.count = 0
        self.t_first: float | None = None
        self.max_compression = 0.0
        self._inside = False

    def update(self, t: float, compression: float) -> None:
        if self.t_first is None and compression > self.end:
            self.t_first = float(t)
        self.max_compression = max(self.max_compression, compression)
        if not self._inside and compression > self.start:
            self.count += 1
            self._inside = True
        elif self._inside and compression < self.end:
            self._inside = False

    def stats(self, t_seated: float | None, travel: float) -> dict:
        return {"touched": self.t_first is not None, "pushes": self.count, "seated": t_seated is not None,
                "contact_to_seat_s": (None if t_seated is None or self.t_first is None
                                      else float(t_seated - self.t_first)),
                "max_compression_mm": 1e3 * self.max_compression, "travel_mm": 1e3 * travel}


def _norm(v) -> float:
    """Euclidean norm of a few floats, equal to ``np.linalg.norm`` of them bit for bit (its dot kernel)."""
    a = np.array(v)
    return math.sqrt(a.dot(a))


def down_rotvec(yaw: float) -> np.ndarray:
    """Rotation vector of a TCP pointing straight down (z_ee = -z_world), turned by ``yaw`` about z."""
    from scipy.spatial.transform import Rotation

    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_rotvec()
