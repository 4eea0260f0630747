"""The interpolator against a straightforward scipy version of the same algorithm.

The fast interpolator (per-chunk vectorised sampling, plain-float limiter) may differ from the
scipy one (``Slerp`` / ``Rotation`` every tick) by float rounding only: same poses, grippers and
velocities to ~1e-9 on random chunks, with orientations near pi (where rotation vectors flip
sign) and chunks replaced part-way through.  The reference lives in the benchmark that times both.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bridge.control.interpolation import InterpolatorConfig, PoseCurve, TrajectoryInterpolator

_BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "control_interpolation.py"
_spec = importlib.util.spec_from_file_location("control_interpolation_benchmark", _BENCH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

TOL = 1e-9


def _rot_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (rad) between two orientations given as rotation vectors."""
    return float((Rotation.from_rotvec(a) * Rotation.from_rotvec(b).inv()).magnitude())


def _near_pi(rng: np.random.Generator, n: int) -> np.ndarray:
    """Rotation vectors with angles within 0.05 rad of pi, either side (scipy folds them to <= pi)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * (np.pi + rng.uniform(-0.05, 0.05, (n, 1)))


def _chunk(rng, t_now, start, kind):
    ts = t_now + 0.1 * np.arange(1, 25)
    poses = np.repeat(start[None], 24, 0)
    if kind == "walk":  # policy-like: a smooth drift
        poses[:, :3] += np.cumsum(rng.normal(0, 0.01, (24, 3)), 0)
        poses[:, 3:] = (Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.08, (24, 3)), 0))
                        * Rotation.from_rotvec(start[3:])).as_rotvec()
    elif kind == "wild":  # far targets: the limiter saturates
        poses[:, :3] += rng.normal(0, 0.2, (24, 3))
        poses[:, 3:] = Rotation.random(24, random_state=int(rng.integers(1 << 31))).as_rotvec()
    else:  # "pi": orientations about pi from the identity, on varying axes
        poses[:, :3] += rng.normal(0, 0.02, (24, 3))
        poses[:, 3:] = _near_pi(rng, 24)
    return ts, poses, rng.uniform(0.0, 0.08, 24)


def _compare(a: TrajectoryInterpolator, b, t: float) -> None:
    pa, ga = a.step(t)
    pb, gb = b.step(t)
    assert np.abs(pa[:3] - pb[:3]).max() < TOL, t
    assert _rot_gap(pa[3:], pb[3:]) < TOL, t
    if np.linalg.norm(pb[3:]) < np.pi - 1e-6:  # off the fold the rotation vectors themselves agree
        assert np.abs(pa[3:] - pb[3:]).max() < TOL, t
    assert ga == pytest.approx(gb, abs=1e-12)
    va, wa = a.velocity
    assert np.abs(va - b.v).max() < TOL and np.abs(wa - b.w).max() < TOL, t


@pytest.mark.parametrize("mode", ["linear", "cubic"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_scipy_reference_on_random_chunks(mode, seed):
    rng = np.random.default_rng(seed)
    cfg = InterpolatorConfig(position_mode=mode)
    fast, ref = TrajectoryInterpolator(cfg), bench.ScipyReferenceInterpolator(cfg)
    start = np.r_[0.4, 0.0, 0.3, _near_pi(rng, 1)[0]]
    fast.reset(start, 0.05, 0.0)
    ref.reset(start, 0.05, 0.0)
    t = 0.0
    all_poses, all_w = [start], []
    for i in range(30):
        kind = ("walk", "wild", "pi")[i % 3]
        # replaced part-way: every 0.2 s of a 2.4-s chunk, sometimes off the tick grid
        t_now = t + (0.0 if i % 4 else 0.0037)
        ts, poses, grip = _chunk(rng, t_now, fast.pose, kind)
        assert fast.set_chunk(ts, poses, grip, t_now) == ref.set_chunk(ts, poses, grip, t_now) == 24
        if i == 9:  # a step between grid ticks samples the curve directly
            _compare(fast, ref, t + 0.0042)
        for tk in fast.ticks(t, t + 0.2):
            _compare(fast, ref, tk)
            all_poses.append(fast.pose)
            all_w.append(np.linalg.norm(fast.velocity[1]))
        if i == 17:  # the watchdog's hold, then a step at a time off the grid
            fast.hold(fast.time)
            ref.hold(ref.t)
            _compare(fast, ref, fast.time + 0.0042)
            all_poses.append(fast.pose)
        t = round(t + 0.2, 9)
    # both respect the limits (the reference by construction; the fast one agrees with it)
    p = np.stack(all_poses)
    assert max(all_w) <= cfg.max_angular_velocity + 1e-9
    steps = (Rotation.from_rotvec(p[1:, 3:]) * Rotation.from_rotvec(p[:-1, 3:]).inv()).magnitude()
    assert steps.max() <= cfg.max_angular_velocity * cfg.dt + 1e-9
    assert np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1).max() <= cfg.max_linear_velocity * cfg.dt + 1e-9


def test_curve_samples_match_scipy_slerp_near_pi():
    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.05, 0.2, 12))
    poses = np.concatenate([rng.normal(0, 0.1, (12, 3)), _near_pi(rng, 12)], 1)
    curve = PoseCurve(times, poses, rng.uniform(0, 0.08, 12))
    ref = bench.ScipyReferenceInterpolator()
    ref.set_curve(times, poses, curve.gripper)
    for t in np.r_[times[0] - 0.1, rng.uniform(times[0], times[-1], 50), times, times[-1] + 0.3]:
        (p, g), (pr, gr) = curve.sample(t), ref.sample(t)
        assert np.abs(p[:3] - pr[:3]).max() < 1e-12
        assert _rot_gap(p[3:], pr[3:]) < TOL
        assert g == pytest.approx(gr, abs=1e-12)


def test_grid_ticks_use_the_per_chunk_table(monkeypatch):
    """After set_chunk, stepping on the tick grid samples nothing more (the chunk was sampled once)."""
    it = TrajectoryInterpolator()
    start = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])
    it.reset(start, 0.05, 0.0)
    ts = 0.1 * np.arange(1, 25)
    poses = np.repeat(start[None], 24, 0)
    poses[:, 0] += 0.02 * ts
    it.set_chunk(ts, poses, np.full(24, 0.05), 0.0)
    calls = []
    monkeypatch.setattr(it.curve, "sample_many", lambda t: calls.append(t) or PoseCurve.sample_many(it.curve, t))
    for tk in it.ticks(0.0, 3.0):  # through the chunk's end and past it
        it.step(tk)
    assert calls == []
    it.step(3.0042)  # off the grid: sampled on demand
    assert len(calls) == 1
    assert it.pose[0] == pytest.approx(poses[-1, 0], abs=1e-9)
