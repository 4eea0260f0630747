"""Per-tick cost of the 100 Hz interpolator: ``bridge.control.interpolation`` vs a scipy reference.

``ScipyReferenceInterpolator`` is the straightforward version of the same algorithm (scipy ``Slerp``
/ ``Rotation`` sampled and composed at every tick, numpy 3-vectors in the limiter); the tests compare
the two on random chunks (tests/control/test_control_interpolation_reference.py).  Both are driven
the way the runtime loop drives them: a chunk of 24 waypoints 0.1 s apart every 0.2 s, then the
20 grid ticks until the next one; the cost per tick includes the chunk installs.
Run:  python benchmarks/control_interpolation.py [--seconds 20 --repeats 5 --mode linear]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from bridge.control.interpolation import InterpolatorConfig, TrajectoryInterpolator, _braking_speed
from bridge.precision import cpu_model


def _limit_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)


def _limited_step(err, v_prev, v_max, a_max, dt):
    dist = float(np.linalg.norm(err))
    v = v_prev + _limit_norm(_limit_norm(err / dt, min(v_max, _braking_speed(dist, a_max, dt))) - v_prev, a_max * dt)
    v = _limit_norm(v, v_max)
    step = v * dt
    if np.linalg.norm(step) > dist and np.dot(step, err) > 0:
        return err, err / dt
    return step, v


class ScipyReferenceInterpolator:
    """The interpolator's algorithm written directly on scipy objects (the reference, not fast)."""

    def __init__(self, config: InterpolatorConfig | None = None):
        self.config = config or InterpolatorConfig()
        self.pose = np.zeros(6)
        self.gripper = 0.0
        self.v, self.w = np.zeros(3), np.zeros(3)
        self.t = 0.0
        self._curve = None

    def set_curve(self, times, poses, grips):
        times, poses, grips = np.asarray(times, float), np.asarray(poses, float), np.asarray(grips, float)
        if len(times) == 1:
            self._curve = (times, poses, grips, None, None)
            return
        cubic = self.config.position_mode == "cubic" and len(times) >= 3
        spline = CubicSpline(times, poses[:, :3], bc_type="natural") if cubic else None
        self._curve = (times, poses, grips, spline, Slerp(times, Rotation.from_rotvec(poses[:, 3:])))

    def sample(self, t):
        times, poses, grips, spline, slerp = self._curve
        if slerp is None:
            return poses[0].copy(), float(grips[0])
        tq = float(np.clip(t, times[0], times[-1]))
        pos = spline(tq) if spline is not None else np.array([np.interp(tq, times, poses[:, i]) for i in range(3)])
        return np.concatenate([pos, slerp([tq]).as_rotvec()[0]]), float(np.interp(tq, times, grips))

    def reset(self, pose, gripper, t):
        self.pose, self.gripper, self.t = np.asarray(pose, float).copy(), float(gripper), float(t)
        self.v, self.w = np.zeros(3), np.zeros(3)
        self.set_curve([t], self.pose[None], [self.gripper])

    def hold(self, t):
        self.set_curve([t], self.pose[None], [self.gripper])

    def set_chunk(self, timestamps, poses, gripper, t_now):
        ts = np.asarray(timestamps, float)
        keep = ts > t_now + 1e-9
        if not keep.any():
            return 0
        self.set_curve(np.r_[t_now, ts[keep]], np.vstack([self.pose[None], np.asarray(poses, float)[keep]]),
                        np.r_[self.gripper, np.asarray(gripper, float)[keep]])
        return int(keep.sum())

    def step(self, t):
        cfg, dt = self.config, float(t) - self.t
        if dt <= 0:
            return self.pose.copy(), self.gripper
        want, want_grip = self.sample(t)
        step, self.v = _limited_step(want[:3] - self.pose[:3], self.v, cfg.max_linear_velocity,
                                     cfg.max_linear_acceleration, dt)
        r_now = Rotation.from_rotvec(self.pose[3:])
        r_err = (Rotation.from_rotvec(want[3:]) * r_now.inv()).as_rotvec()
        rstep, self.w = _limited_step(r_err, self.w, cfg.max_angular_velocity, cfg.max_angular_acceleration, dt)
        g_lim = cfg.max_gripper_velocity * dt
        self.pose = np.concatenate([self.pose[:3] + step, (Rotation.from_rotvec(rstep) * r_now).as_rotvec()])
        self.gripper += float(np.clip(want_grip - self.gripper, -g_lim, g_lim))
        self.t = float(t)
        return self.pose.copy(), self.gripper

    def ticks(self, t_from, t_to):
        return TrajectoryInterpolator(self.config).ticks(t_from, t_to)


def policy_like_chunks(seconds: float, seed: int = 0, start: np.ndarray | None = None):
    """(t_now, timestamps, poses, gripper) every 0.2 s: 24 waypoints 0.1 s apart, a smooth random walk."""
    rng = np.random.default_rng(seed)
    base = np.array([0.45, 0.0, 0.25, np.pi, 0.0, 0.0]) if start is None else start
    out, t = [], 0.0
    while t < seconds - 1e-9:
        ts = t + 0.1 * np.arange(1, 25)
        walk = np.cumsum(np.concatenate([rng.normal(0, 0.004, (24, 3)), rng.normal(0, 0.03, (24, 3))], 1), 0)
        out.append((t, ts, base + walk, 0.04 + 0.03 * np.sin(ts)))
        t = round(t + 0.2, 9)
    return base, out


def drive(interp, start, chunks, step_s: float = 0.2):
    """Run the loop's pattern; returns (wall seconds, ticks, stacked poses)."""
    interp.reset(start, 0.04, 0.0)
    poses, n = [], 0
    t0 = time.perf_counter()
    for t_now, ts, p, g in chunks:
        interp.set_chunk(ts, p, g, t_now)
        for tk in interp.ticks(t_now, t_now + step_s):
            poses.append(interp.step(tk)[0])
            n += 1
    return time.perf_counter() - t0, n, np.stack(poses)


def pose_difference(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Largest position difference (m) and rotation angle between (rad) of two pose sequences."""
    rot = (Rotation.from_rotvec(a[:, 3:]) * Rotation.from_rotvec(b[:, 3:]).inv()).magnitude()
    return float(np.abs(a[:, :3] - b[:, :3]).max()), float(rot.max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=5, help="runs per implementation (the best is reported)")
    ap.add_argument("--mode", choices=("linear", "cubic"), default="linear")
    args = ap.parse_args()
    cfg = InterpolatorConfig(position_mode=args.mode)
    start, chunks = policy_like_chunks(args.seconds)
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    best = {}
    for name, cls in (("bridge", TrajectoryInterpolator), ("scipy reference", ScipyReferenceInterpolator)):
        runs = [drive(cls(cfg), start, chunks) for _ in range(args.repeats)]
        wall, n, poses = min(runs, key=lambda r: r[0])
        best[name] = (wall / n * 1e6, poses)
        print(f"{name:>16}: {wall / n * 1e6:8.1f} us/tick  ({n} ticks, {len(chunks)} chunks, best of {args.repeats})")
    dp, dr = pose_difference(best["bridge"][1], best["scipy reference"][1])
    print(f"ratio scipy/bridge: {best['scipy reference'][0] / best['bridge'][0]:.1f}x; "
          f"largest difference {dp:.1e} m, {dr:.1e} rad")


if __name__ == "__main__":
    main()
