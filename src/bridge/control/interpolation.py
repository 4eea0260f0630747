"""Trajectory interpolation at 100 Hz with velocity and acceleration limits.

A policy emits a chunk of absolute end-effector targets every few hundred milliseconds; the
impedance controller (1 kHz in the sim, the robot library on a Franka) wants a smooth reference.
:class:`TrajectoryInterpolator` keeps the active chunk, samples it at the requested time (positions
linear or cubic, rotations slerp, gripper linear) and passes the sample through a rate limiter so
that the commanded reference is continuous across chunk replacements and never exceeds the
configured speed or acceleration, whatever the policy asked for.

Cost: a tick must stay far below its 10 ms.  The curve is sampled at all of a chunk's grid ticks in
one vectorised call when the chunk arrives (quaternion slerp from ``bridge.control.rotations``, the
same code the sim's controller uses), and the per-tick limiter works on plain Python floats, where
numpy's per-call overhead would exceed the arithmetic of a few 3-vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from bridge.control.rotations import (
    Quat,
    Vec3,
    interpolate,
    quat_mul_conj_f,
    quat_mul_f,
    quat_normalize_f,
    quat_to_rotvec,
    quat_to_rotvec_f,
    rotvec_to_quat,
    rotvec_to_quat_f,
)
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
    """A time-parametrised path through pose waypoints; clamped outside its time span.

    Waypoint rotations are held as quaternions (``quats``, w >= 0) from construction on; consecutive
    waypoints are joined by the shorter slerp arc.
    """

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
        self.quats = rotvec_to_quat(poses[:, 3:6])
        self._single = len(times) == 1
        # natural spline: C2 through the waypoints, no invented end slopes
        cubic = position_mode == "cubic" and len(times) >= 3
        self._spline = CubicSpline(times, poses[:, :3], bc_type="natural") if cubic else None

    @property
    def t_start(self) -> float:
        return float(self.times[0])

    @property
    def t_end(self) -> float:
        return float(self.times[-1])

    @property
    def constant(self) -> bool:
        """A single waypoint: the same sample at every time."""
        return self._single

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (N, 3), quaternions (N, 4) and gripper widths (N,) at the times ``t``, in one call."""
        tq = np.clip(np.asarray(t, dtype=np.float64).reshape(-1), self.times[0], self.times[-1])
        pos, quat = interpolate(self.times, self.poses[:, :3], self.quats, tq)
        if self._spline is not None:
            pos = np.asarray(self._spline(tq), dtype=np.float64)
        return pos, quat, np.interp(tq, self.times, self.gripper)

    def sample(self, t: float) -> tuple[np.ndarray, float]:
        if self._single:
            return self.poses[0].copy(), float(self.gripper[0])
        pos, quat, grip = self.sample_many(np.array([t], dtype=np.float64))
        return np.concatenate([pos[0], quat_to_rotvec(quat[0])]), float(grip[0])


class _TickSamples:
    """A curve sampled at every tick k / rate of the grid it spans, computed once per curve.

    ``at(t)`` answers from the table when ``t`` is exactly a grid tick (as :meth:`TrajectoryInterpolator.ticks`
    yields them), else samples the curve; past the end every tick holds the end sample.
    """

    def __init__(self, curve: PoseCurve, dt: float, rest: tuple[Vec3, Quat, float] | None = None):
        self.curve, self.dt = curve, dt
        if curve.constant:
            # ``rest``: the interpolator's own state for a curve made of it, so that the error to the
            # target is exactly zero (not a rotvec->quaternion round trip), as it is for positions
            self.k0 = None
            self.const = rest or (tuple(curve.poses[0, :3].tolist()), tuple(curve.quats[0].tolist()),
                                  float(curve.gripper[0]))
            return
        self.k0 = math.ceil(curve.t_start / dt)
        k1 = math.ceil(curve.t_end / dt) + 1  # one tick past the end: clamped to the end sample
        pos, quat, grip = curve.sample_many(np.arange(self.k0, k1 + 1, dtype=np.float64) * dt)
        self.pos, self.quat, self.grip = pos.tolist(), quat.tolist(), grip.tolist()
        self.last = len(self.grip) - 1

    def at(self, t: float) -> tuple[Vec3, Quat, float]:
        if self.k0 is None:
            return self.const
        k = round(t / self.dt)
        if k >= self.k0 and t == k * self.dt:
            i = min(k - self.k0, self.last)
            return self.pos[i], self.quat[i], self.grip[i]
        pos, quat, grip = self.curve.sample_many(np.array([t], dtype=np.float64))
        return pos[0].tolist(), quat[0].tolist(), float(grip[0])


def _braking_speed(dist: float, acc: float, dt: float) -> float:
    """Fastest speed from which tick-wise braking (speed falling by acc*dt per tick) ends exactly
    at ``dist``: speeds v, v - a dt, ..., r with 0 < r <= a dt, covering n+1 ticks.
    """
    if dist <= 0.0:
        return 0.0
    adt = acc * dt
    x = dist / (adt * dt)
    n = max(0, math.ceil((-3.0 + math.sqrt(1.0 + 8.0 * x)) / 2.0 - 1e-12))
    r = (dist / dt - adt * n * (n + 1) / 2.0) / (n + 1)
    return r + n * adt


def _rate_limited_step(ex: float, ey: float, ez: float, vx: float, vy: float, vz: float,
                       v_max: float, a_max: float, dt: float) -> tuple[float, float, float, float, float, float]:
    """One tick towards the error (ex, ey, ez): (step xyz, new velocity xyz) with |v| <= v_max,
    |dv| <= a_max dt, braking ahead of the target and never passing it.  Plain floats: at this size
    numpy's per-call overhead is most of the cost."""
    dist = math.sqrt(ex * ex + ey * ey + ez * ez)
    cap = min(v_max, _braking_speed(dist, a_max, dt))
    dx, dy, dz = ex / dt, ey / dt, ez / dt  # desired velocity, limited to the cap
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n > cap:
        f = cap / n
        dx, dy, dz = dx * f, dy * f, dz * f
    ax, ay, az = dx - vx, dy - vy, dz - vz  # velocity change, limited to a_max dt
    n, lim = math.sqrt(ax * ax + ay * ay + az * az), a_max * dt
    if n > lim:
        f = lim / n
        ax, ay, az = ax * f, ay * f, az * f
    vx, vy, vz = vx + ax, vy + ay, vz + az
    n = math.sqrt(vx * vx + vy * vy + vz * vz)
    if n > v_max:
        f = v_max / n
        vx, vy, vz = vx * f, vy * f, vz * f
    sx, sy, sz = vx * dt, vy * dt, vz * dt
    if math.sqrt(sx * sx + sy * sy + sz * sz) > dist and sx * ex + sy * ey + sz * ez > 0:  # do not pass the target
        return ex, ey, ez, ex / dt, ey / dt, ez / dt
    return sx, sy, sz, vx, vy, vz


class TrajectoryInterpolator:
    """Stateful 100 Hz reference generator.

    ``reset(pose, gripper, t)`` sets the starting reference; ``set_chunk`` replaces the future part
    of the path (waypoints before ``t_now`` are dropped and the path is re-anchored at the current
    reference, so a new chunk never makes the reference jump); ``step(t)`` returns the limited
    reference at the next tick.  The limiter brakes ahead of the target (|v| <= sqrt(2 a d)) so it
    settles without overshoot.  The state is kept in plain floats (position, orientation quaternion
    and its rotation vector, velocities) so that a tick costs microseconds.
    """

    def __init__(self, config: InterpolatorConfig | None = None):
        self.config = config or InterpolatorConfig()
        self._curve: PoseCurve | None = None
        self._samples: _TickSamples | None = None
        self._p: Vec3 = (0.0, 0.0, 0.0)
        self._q: Quat = (1.0, 0.0, 0.0, 0.0)
        self._rv: Vec3 = (0.0, 0.0, 0.0)
        self._grip = 0.0
        self._v: Vec3 = (0.0, 0.0, 0.0)
        self._w: Vec3 = (0.0, 0.0, 0.0)
        self._t: float | None = None

    # -- state ---------------------------------------------------------------------------------
    @property
    def pose(self) -> np.ndarray:
        if self._t is None:
            raise RuntimeError("interpolator used before reset(pose, gripper, t)")
        return np.array(self._p + self._rv)

    @property
    def gripper(self) -> float:
        return self._grip

    @property
    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self._v), np.array(self._w)

    @property
    def time(self) -> float | None:
        return self._t

    @property
    def curve(self) -> PoseCurve | None:
        return self._curve

    def _follow(self, curve: PoseCurve, at_rest: bool = False) -> None:
        self._curve = curve
        rest = (self._p, self._q, self._grip) if at_rest else None
        self._samples = _TickSamples(curve, self.config.dt, rest)

    def reset(self, pose: np.ndarray, gripper: float, t: float) -> None:
        pose = np.asarray(pose, dtype=np.float64).reshape(6)
        self._p, self._rv = tuple(pose[:3].tolist()), tuple(pose[3:].tolist())
        self._q = rotvec_to_quat_f(*self._rv)
        self._grip = float(gripper)
        self._v = self._w = (0.0, 0.0, 0.0)
        self._t = float(t)
        self._follow(PoseCurve([t], pose[None], [self._grip]), at_rest=True)

    def hold(self, t: float) -> None:
        """Stop following the chunk: the path becomes the current reference (the watchdog's hold)."""
        self._follow(PoseCurve([t], self.pose[None], [self._grip]), at_rest=True)

    def set_chunk(self, timestamps: np.ndarray, poses: np.ndarray, gripper: np.ndarray, t_now: float) -> int:
        """Replace the path by the waypoints after ``t_now``; returns how many waypoints were kept."""
        ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        keep = ts > t_now + 1e-9
        if not np.any(keep):
            return 0
        kept = np.asarray(poses, dtype=np.float64).reshape(-1, 6)[keep]
        anchor_pose = self.pose if self._t is not None else kept[0]
        times = np.concatenate([[t_now], ts[keep]])
        all_poses = np.concatenate([anchor_pose[None], kept])
        grips = np.concatenate([[self._grip], np.asarray(gripper, dtype=np.float64).reshape(-1)[keep]])
        self._follow(PoseCurve(times, all_poses, grips, self.config.position_mode))
        return int(keep.sum())

    # -- stepping ------------------------------------------------------------------------------
    def step(self, t: float) -> tuple[np.ndarray, float]:
        """Advance the reference to time ``t`` (normally the previous tick + 1/rate)."""
        if self._t is None or self._samples is None:
            raise RuntimeError("interpolator used before reset(pose, gripper, t)")
        t = float(t)
        dt = t - self._t
        if dt <= 0:
            return self.pose, self._grip
        cfg = self.config
        (wx, wy, wz), q_want, want_grip = self._samples.at(t)

        # translation
        px, py, pz = self._p
        vx, vy, vz = self._v
        sx, sy, sz, vx, vy, vz = _rate_limited_step(wx - px, wy - py, wz - pz, vx, vy, vz,
                                                    cfg.max_linear_velocity, cfg.max_linear_acceleration, dt)
        self._p = (px + sx, py + sy, pz + sz)
        self._v = (vx, vy, vz)

        # rotation: world-frame error rotvec (q_want q_now^-1), same limiter on angular velocity
        ex, ey, ez = quat_to_rotvec_f(*quat_mul_conj_f(q_want, self._q))
        wx_, wy_, wz_ = self._w
        rx, ry, rz, wx_, wy_, wz_ = _rate_limited_step(ex, ey, ez, wx_, wy_, wz_, cfg.max_angular_velocity,
                                                       cfg.max_angular_acceleration, dt)
        self._q = quat_normalize_f(quat_mul_f(rotvec_to_quat_f(rx, ry, rz), self._q))
        self._rv = quat_to_rotvec_f(*self._q)
        self._w = (wx_, wy_, wz_)

        # gripper: velocity limit only (the finger controller has its own dynamics)
        g_lim = cfg.max_gripper_velocity * dt
        self._grip += min(max(want_grip - self._grip, -g_lim), g_lim)
        self._t = t
        return np.array(self._p + self._rv), self._grip

    def ticks(self, t_from: float, t_to: float) -> np.ndarray:
        """Tick times of the fixed-rate grid in (t_from, t_to]."""
        dt = self.config.dt
        k0 = int(np.floor(t_from / dt + 1e-9)) + 1
        k1 = int(np.floor(t_to / dt + 1e-9))
        return np.arange(k0, k1 + 1, dtype=np.float64) * dt
