"""Settings of the simulated robot, controller and safety layer (no task specifics here).

Numbers follow a Franka set-up driven by a Cartesian impedance controller; see docs/sim.md for
why each one is what it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field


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
    extra: dict = field(default_factory=dict)
