"""Settings of the simulated robot, controller and safety layer (no task specifics here).

Numbers follow a Franka set-up driven by a Cartesian impedance controller; see docs/sim.md for
why each one is what it is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from bridge.errors import ConfigError


@dataclass
class SimConfig:
    timestep: float = 0.001  # s, 1 kHz physics (the impedance loop)
    control_hz: float = 100.0  # reference stream rate (the trajectory generator)
    fps: float = 30.0  # recorded / observed frame rate
    # workspace of the TCP target (world frame, m); targets outside are clamped
    workspace_low: tuple[float, float, float] = (-0.35, -0.35, -0.03)
    workspace_high: tuple[float, float, float] = (0.35, 0.35, 0.45)
    # reference speed limits; faster reference motion is slowed down (clamped) with a safety event
    max_speed: float = 1.0  # m/s
    max_angular_speed: float = 4.0  # rad/s
    max_gripper_width: float = 0.085  # m
    # physics instability: contact penetration deeper than this ends the episode with an error
    penetration_limit: float = 0.004  # m
    # fault (reflex) detection: a sample above threshold this many control ticks in a row faults
    fault_consecutive_ticks: int = 2
    # the handheld "hand": a human moving the device is effectively rigid at these gains
    hand_stiffness: tuple[float, ...] = (20000.0, 20000.0, 20000.0, 300.0, 300.0, 300.0)
    # robot gripper: finger servo stiffness (N/m) and force limit (N) per finger
    finger_kp: float = 15000.0
    finger_force_limit: float = 20.0
    finger_speed: float = 0.1  # m/s per finger (a real jaw closes at ~0.1 m/s)
    # --- the robot (see ROBOTS; the defaults are robot "A", a perfectly calibrated arm) -----------
    robot: str = "A"  # a label: env.robot
    # kinematic calibration error: the true TCP is the believed (reported/commanded) TCP composed
    # with this offset, expressed in the believed TCP frame (translation m, rotation vector rad)
    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tcp_rot_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # controller dynamics: the arm realises K * stiffness_scale and D * damping_scale of the gains
    # it is commanded, and follows the reference stream command_latency seconds late
    stiffness_scale: float = 1.0
    damping_scale: float = 1.0
    command_latency: float = 0.0  # s
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("tcp_offset", "tcp_rot_offset"):
            v = getattr(self, name)
            try:
                t = tuple(float(x) for x in v)
            except (TypeError, ValueError):
                raise ConfigError(f"SimConfig.{name} must be 3 numbers, got {v!r}") from None
            if len(t) != 3 or not all(math.isfinite(x) for x in t):
                raise ConfigError(f"SimConfig.{name} must be 3 finite numbers, got {v!r}")
            setattr(self, name, t)
        for name, lo_ok in (("stiffness_scale", False), ("damping_scale", True), ("command_latency", True)):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and not lo_ok):
                raise ConfigError(f"SimConfig.{name} must be a finite number {'>= 0' if lo_ok else '> 0'}, got {v!r}")
            setattr(self, name, float(v))

    @property
    def calibrated(self) -> bool:
        """True when believed and true TCP coincide (no kinematic calibration error)."""
        return not (any(self.tcp_offset) or any(self.tcp_rot_offset))


# Robots of the cross-robot study (paper appendix, "Cross-Robot Teleoperation Transfer": a pipe
# policy trained on Franka A fell from 93.3 % to 3.3 % on Franka B).  B is sized against the pipe
# task: the fitting's 2 mm chamfer, 0.4 mm clearance and the pipe's rounded end funnel a lateral
# error of up to ~3.1 mm (measured: replayed A support commands seat at 3.1 mm, jam at 3.5 mm), so
# B's tool-frame error of 2.5 / -2.5 / 1.0 mm (3.5 mm lateral when pointing down) puts an open-loop
# A insertion on the rim, while an operator watching the wrist camera still aligns.  Its 0.46 deg
# tilt is realistic and harmless alone.  0.7x stiffness makes a push tuned on A press 30 % less
# against the 13.5 N collet (stalls short of the click); 1.3x damping makes it sluggish (damping
# ratio ~1.55); commands arrive 20 ms late.  docs/sim.md has the measured effects.
ROBOTS: dict[str, dict] = {
    "A": dict(tcp_offset=(0.0, 0.0, 0.0), tcp_rot_offset=(0.0, 0.0, 0.0), stiffness_scale=1.0, damping_scale=1.0,
              command_latency=0.0),
    "B": dict(tcp_offset=(0.0025, -0.0025, 0.0010), tcp_rot_offset=(0.006, -0.005, 0.002), stiffness_scale=0.7,
              damping_scale=1.3, command_latency=0.02),
}


def robot_config(name: str, base: SimConfig | None = None) -> SimConfig:
    """``base`` (default settings if None) with the named robot's calibration and controller dynamics."""
    if name not in ROBOTS:
        raise ConfigError(f"robot={name!r} is unknown; choose one of {sorted(ROBOTS)}")
    return replace(base or SimConfig(), robot=name, **ROBOTS[name])
