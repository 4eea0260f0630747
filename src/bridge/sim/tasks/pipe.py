"""Pipe insertion into a push-to-connect fitting.

A pipe stands in a holder; it must be carried to a socket with 0.4 mm radial clearance (a ring of
24 boxes with a 45-degree chamfer, since MuJoCo collides meshes as convex hulls) and pushed home
past the fitting's sprung collet, which clicks (a weld switched on by the simulation) at full depth.
The contact phase has both failure modes of the paper: lateral/tilt misalignment jams on the rim
or chamfer, and a target at the fully-inserted pose stops short against the collet under impedance
control (Delta = k (T + p) / (K + k)).
"""

from __future__ import annotations

from bridge.sim.tasks.base import Outcome, TaskSpec
from bridge.sim.tasks.battery import INSERTION_GAINS, BatteryTask

RADIUS = 0.010
LENGTH = 0.090
CLEARANCE = 0.0004  # radial
RIM_Z = 0.045
PLUNGER_TOP = 0.020
TRAVEL = 0.006
PRELOAD = 0.003
SPRING_K = 1500.0

SPEC = TaskSpec(
    name="pipe",
    positions=("L", "C", "R"),
    position_offsets={"L": (0.0, 0.02, 0.0), "C": (0.0, 0.0, 0.0), "R": (0.0, -0.02, 0.0)},
    rubric={"full": 1.0, "partial": 0.75, "aligned": 0.5, "failed": 0.0},
    success_label="full",
    force_limit=40.0,
    torque_limit=25.0,
    time_limit=40.0,
    train_offset_range=(0.005, 0.025, 0.0),
    support_gains=INSERTION_GAINS,
    extra={"spring_k": SPRING_K, "travel": TRAVEL, "preload": PRELOAD, "clearance": CLEARANCE},
)


class PipeTask(BatteryTask):
    spec = SPEC
    object_body = "pipe"
    RADIUS = RADIUS
    LENGTH = LENGTH
    MASS = 0.05
    CLEARANCE = CLEARANCE
    HOLE = RADIUS + CLEARANCE
    RIM_Z = RIM_Z
    PLUNGER_TOP = PLUNGER_TOP
    TRAVEL = TRAVEL
    PRELOAD = PRELOAD
    SPRING_K = SPRING_K
    SEAT_Z = PLUNGER_TOP - TRAVEL
    SEAT_TOL = 0.001
    N_SIDES = 24
    CHAMFER = 0.002
    FOOT = 0.0065
    WALL = 0.006
    WALL_RGBA = "0.70 0.72 0.75 1"
    OBJECT_RGBA = "0.85 0.85 0.80 1"

    def evaluate(self) -> Outcome:
        r = self.spec.rubric
        lat, z = self.bottom_offset()
        if self.latched:
            label = "full"
        elif lat < self.HOLE + 0.001 and z < self.RIM_Z - 0.005:
            label = "partial"
        elif lat < self.RADIUS and z < self.RIM_Z + 0.01:
            label = "aligned"  # at least half the pipe's section over the opening, not in
        else:
            label = "failed"
        return Outcome(label, r[label], label == self.spec.success_label)
