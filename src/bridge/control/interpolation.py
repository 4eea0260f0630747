"""Trajectory interpolation at 100 Hz with velocity and acceleration limits.

A policy emits a chunk of absolute end-effector targets every few hundred milliseconds; the
impedance controller (1 kHz in the sim, the robot library on a Franka) wants a smooth reference.
:class:`TrajectoryInterpolator` keeps the active chunk, samples it at the requested time (positions
linear or cubic, rotations slerp, gripper linear) and passes the sample through a rate limiter so
that the commanded reference is continuous across chunk replacements and never exceeds the
configured speed or acceleration, whatever the policy asked for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from bridge.errors import ConfigError

POSITION_MODES = ("linear", "cubic")


@dataclass
class InterpolatorConfig:
    """Rates and limits of the reference generator (SI units: m, rad, s)."""

    rate_hz: float = 100.0
    position_mode: str = "linear"  # "linear" | "cubic"
    max_linear_velocity: float = 0.5  # m/s
    max_linear_acceleration: float = 5.0  # m/s^2
    max_angular_velocity: float = 2.0  # rad/s
    max_angular_acceleration: float = 20.0  # rad/s^2
    max_gripper_velocity: float = 0.2  # m/s

    def __post_init__(self) -> None:
        if self.position_mode not in POSITION_MODES:
            raise ConfigError(f"interpolator position_mode {self.position_mode!r}: choose one of {POSITION_MODES}")
        for name in ("rate_hz", "max_linear_velocity", "max_linear_acceleration", "max_angular_velocity",
                     "max_angular_acceleration", "max_gripper_velocity"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ConfigError(f"interpolator {name} must be a positive number, got {v!r}")

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


class PoseCurve:
    """A time-parametrised path through pose waypoints; clamped outside its time span."""

    def __init__(self, times: np.ndarray, poses: np.ndarray, gripper: np.ndarray, position_mode: str = "linear"):
        times = np.asarray(times, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 6)
        gripper = np.asarray(gripper, dtype=np.float64).reshape(-1)
        if not (len(times) == len(poses) == len(gripper)) or len(times) == 0:
            raise ValueError("curve needs matching non-empty times/poses/gripper, "
                             f"got {len(times)}/{len(poses)}/{len(gripper)}")
        if np.any(np.diff(times) <= 0):
            raise ValueError("curve waypoint times must be strictly increasing")
        self.times, self.poses, self.gripper = times, poses, gripper
        self._single = len(times) == 1
        if not self._single:
            if position_mode == "cubic" and len(times) >= 3:
                # natural spline: C2 through the waypoints, no invented end slopes
                self._pos = CubicSpline(times, poses[:, :3], bc_type="natural")
            else:
                self._pos = None
            self._slerp = Slerp(times, Rotation.from_rotvec(poses[:, 3:6]))

    @property
    def t_start(self) -> float:
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        return float(self.times[-1])

    def sample(self, t: float) -> tuple[np.ndarray, float]:
        if self._single:
            return self.poses[0].copy(), float(self.gripper[0])
        tq = float(np.clip(t, self.times[0], self.times[-1]))
        if self._pos is not None:
            pos = np.asarray(self._pos(tq), dtype=np.float64)
        else:
            pos = np.array([np.interp(tq, self.times, self.poses[:, i]) for i in range(3)])
        rot = self._slerp([tq]).as_rotvec()[0]
        grip = float(np.interp(tq, self.times, self.gripper))
        return np.concatenate([pos, rot]), grip


def _braking_speed(dist: float, acc: float, dt: float) -> float:
    """Fastest speed from which tick-wise braking (speed falling by acc*dt per tick) ends exactly
    at ``dist``: speeds v, v - a dt, ..., r with 0 < r <= a dt, covering n+1 ticks.
    """
    if dist <= 0.0:
        return 0.0
    adt = acc * dt
    x = dist / (adt * dt)
    n = max(0, int(np.ceil((-3.0 + np.sqrt(1.0 + 8.0 * x)) / 2.0 - 1e-12)))
    r = (dist / dt - adt * n * (n + 1) / 2.0) / (n + 1)
    return r + n * adt


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def _rate_limited_step(err: np.ndarray, v_prev: np.ndarray, v_max: float, a_max: float, dt: float):
    """One tick towards ``err`` away: (step, new velocity) with |v| <= v_max, |dv| <= a_max dt, braking
    ahead of the target and never passing it."""
    dist = float(np.linalg.norm(err))
    v_cap = min(v_max, _braking_speed(dist, a_max, dt))
    v_des = _limit_norm(err / dt, v_cap)
    v = v_prev + _limit_norm(v_des - v_prev, a_max * dt)
    v = _limit_norm(v, v_max)
    step = v * dt
    if np.linalg.norm(step) > dist and np.dot(step, err) > 0:  # do not pass the target
        step = err
        v = err / dt
    return step, v


class TrajectoryInterpolator:
    """Stateful 100 Hz reference generator.

    ``reset(pose, gripper, t)`` sets the starting reference; ``set_chunk`` replaces the future part
    of the path (waypoints before ``t_now`` are dropped and the path is re-anchored at the current
    reference, so a new chunk never makes the reference jump); ``step(t)`` returns the limited
    reference at the next tick.  The limiter brakes ahead of the target (|v| <= sqrt(2 a d)) so it
    settles without overshoot.
    """

    def __init__(self, config: InterpolatorConfig | None = None):
        self.config = config or InterpolatorConfig()
        self._curve: PoseCurve | None = None
        self._pose: np.ndarray | None = None
        self._grip = 0.0
        self._v = np.zeros(3)
        self._w = np.zeros(3)
        self._t: float | None = None

    # -- state ---------------------------------------------------------------------------------
    @property
    def pose(self) -> np.ndarray:
        if self._pose is None:
            raise RuntimeError("interpolator used before reset(pose, gripper, t)")
        return self._pose.copy()

    @property
    def gripper(self) -> float:
        return self._grip

    @property
    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        return self._v.copy(), self._w.copy()

    @property
    def time(self) -> float | None:
        return self._t

    @property
    def curve(self) -> PoseCurve | None:
        return self._curve

    def reset(self, pose: np.ndarray, gripper: float, t: float) -> None:
        self._pose = np.asarray(pose, dtype=np.float64).reshape(6).copy()
        self._grip = float(gripper)
        self._v[:] = 0.0
        self._w[:] = 0.0
        self._t = float(t)
        self._curve = PoseCurve([t], self._pose[None], [self._grip])

    def hold(self, t: float) -> None:
        """Stop following the chunk: the path becomes the current reference (the watchdog's hold)."""
        self._curve = PoseCurve([t], self.pose[None], [self._grip])

    def set_chunk(self, timestamps: np.ndarray, poses: np.ndarray, gripper: np.ndarray, t_now: float) -> int:
        """Replace the path by the waypoints after ``t_now``; returns how many waypoints were kept."""
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        keep = ts > t_now + 1e-9
        if not np.any(keep):
            return 0
        anchor_pose = self.pose if self._pose is not None else np.asarray(poses, dtype=np.float64)[keep][0]
        times = np.concatenate([[t_now], ts[keep]])
        all_poses = np.concatenate([anchor_pose[None], np.asarray(poses, dtype=np.float64).reshape(-1, 6)[keep]])
        grips = np.concatenate([[self._grip], np.asarray(gripper, dtype=np.float64).reshape(-1)[keep]])
        self._curve = PoseCurve(times, all_poses, grips, self.config.position_mode)
        return int(keep.sum())

    # -- stepping ------------------------------------------------------------------------------
    def step(self, t: float) -> tuple[np.ndarray, float]:
        """Advance the reference to time ``t`` (normally the previous tick + 1/rate)."""
        if self._pose is None or self._curve is None or self._t is None:
            raise RuntimeError("interpolator used before reset(pose, gripper, t)")
        dt = float(t) - self._t
        if dt <= 0:
            return self.pose, self._grip
        cfg = self.config
        want_pose, want_grip = self._curve.sample(t)

        # translation
        err = want_pose[:3] - self._pose[:3]
        step, v = _rate_limited_step(err, self._v, cfg.max_linear_velocity, cfg.max_linear_acceleration, dt)
        pos = self._pose[:3] + step

        # rotation: world-frame error rotvec, same limiter on angular velocity
        r_now = Rotation.from_rotvec(self._pose[3:6])
        r_err = (Rotation.from_rotvec(want_pose[3:6]) * r_now.inv()).as_rotvec()
        rstep, w = _rate_limited_step(r_err, self._w, cfg.max_angular_velocity, cfg.max_angular_acceleration, dt)
        rot = (Rotation.from_rotvec(rstep) * r_now).as_rotvec()

        # gripper: velocity limit only (the finger controller has its own dynamics)
        dg = float(np.clip(want_grip - self._grip, -cfg.max_gripper_velocity * dt, cfg.max_gripper_velocity * dt))

        self._pose = np.concatenate([pos, rot])
        self._grip += dg
        self._v, self._w, self._t = v, w, float(t)
        return self.pose, self._grip

    def ticks(self, t_from: float, t_to: float) -> np.ndarray:
        """Tick times of the fixed-rate grid in (t_from, t_to]."""
        dt = self.config.dt
        k0 = int(np.floor(t_from / dt + 1e-9)) + 1
        k1 = int(np.floor(t_to / dt + 1e-9))
        return np.arange(k0, k1 + 1, dtype=np.float64) * dt
