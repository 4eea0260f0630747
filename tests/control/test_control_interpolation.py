import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bridge.control.interpolation import InterpolatorConfig, PoseCurve, TrajectoryInterpolator
from bridge.errors import ConfigError

START = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])


def _run(interp, t0, t1):
    ts = interp.ticks(t0, t1)
    out = [interp.step(t) for t in ts]
    return ts, np.stack([p for p, _ in out]), np.array([g for _, g in out])


def _ang_steps(poses):
    r = Rotation.from_rotvec(poses[:, 3:])
    return np.linalg.norm((r[1:] * r[:-1].inv()).as_rotvec(), axis=1)


def test_ticks_are_the_100hz_grid():
    it = TrajectoryInterpolator()
    ts = it.ticks(0.0, 1 / 30)
    assert np.allclose(ts, [0.01, 0.02, 0.03])
    assert np.allclose(it.ticks(1 / 30, 2 / 30), [0.04, 0.05, 0.06])


def test_slow_chunk_is_tracked_closely():
    it = TrajectoryInterpolator(InterpolatorConfig(position_mode="linear"))
    it.reset(START, 0.08, 0.0)
    ts = np.arange(1, 25) * 0.1
    poses = np.repeat(START[None], 24, axis=0)
    poses[:, 0] += 0.05 * ts  # 5 cm/s along x, far below the limits
    it.set_chunk(ts, poses, np.full(24, 0.08), 0.0)
    tt, out, _ = _run(it, 0.0, 2.0)
    want = START[0] + 0.05 * tt
    assert np.max(np.abs(out[tt > 0.1, 0] - want[tt > 0.1])) < 1e-3
    assert np.allclose(out[:, 1:3], START[1:3], atol=1e-9)


def test_far_target_respects_velocity_and_acceleration_limits_without_overshoot():
    cfg = InterpolatorConfig(max_linear_velocity=0.3, max_linear_acceleration=2.0)
    it = TrajectoryInterpolator(cfg)
    it.reset(START, 0.08, 0.0)
    goal = START.copy()
    goal[:3] += [0.3, -0.2, 0.1]
    it.set_chunk([0.05], goal[None], [0.08], 0.0)
    tt, out, _ = _run(it, 0.0, 3.0)
    dt = cfg.dt
    v = np.diff(np.vstack([START[None, :3], out[:, :3]]), axis=0) / dt
    speed = np.linalg.norm(v, axis=1)
    acc = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt
    assert speed.max() <= cfg.max_linear_velocity + 1e-9
    assert speed.max() > 0.99 * cfg.max_linear_velocity  # the limit is actually reached
    assert acc.max() <= cfg.max_linear_acceleration + 1e-6
    dist = np.linalg.norm(out[:, :3] - goal[:3], axis=1)
    assert np.all(np.diff(dist) <= 1e-12)  # approaches monotonically: no overshoot
    assert dist[-1] < 1e-9


def test_rotation_is_slerped_and_rate_limited():
    cfg = InterpolatorConfig(max_angular_velocity=1.0, max_angular_acceleration=10.0)
    it = TrajectoryInterpolator(cfg)
    it.reset(START, 0.08, 0.0)
    goal = START.copy()
    goal[3:] = (Rotation.from_rotvec([0, 0, 1.2]) * Rotation.from_rotvec(START[3:])).as_rotvec()
    it.set_chunk([0.1], goal[None], [0.08], 0.0)
    _, out, _ = _run(it, 0.0, 3.0)
    steps = _ang_steps(np.vstack([START[None], out]))
    assert steps.max() <= cfg.max_angular_velocity * cfg.dt + 1e-9
    w = steps / cfg.dt
    assert np.max(np.abs(np.diff(w))) / cfg.dt <= cfg.max_angular_acceleration + 1e-6
    final = Rotation.from_rotvec(out[-1, 3:]) * Rotation.from_rotvec(goal[3:]).inv()
    assert final.magnitude() < 1e-6
    # the rotation axis stays the slerp axis (world z): x/y components of each step are ~0
    r = Rotation.from_rotvec(np.vstack([START[None], out])[:, 3:])
    rel = (r[1:] * r[:-1].inv()).as_rotvec()
    assert np.max(np.abs(rel[:, :2])) < 1e-9


def test_chunk_replacement_keeps_the_reference_continuous():
    cfg = InterpolatorConfig()
    it = TrajectoryInterpolator(cfg)
    it.reset(START, 0.08, 0.0)
    rng = np.random.default_rng(0)
    allp = [START[None]]
    t = 0.0
    for _ in range(15):  # a new, wildly different chunk every 0.2 s
        ts = t + np.arange(1, 25) * 0.1
        poses = START + np.concatenate([rng.normal(0, 0.1, (24, 3)), rng.normal(0, 0.5, (24, 3))], axis=1)
        it.set_chunk(ts, poses, rng.uniform(0, 0.08, 24), t)
        _, out, _ = _run(it, t, t + 0.2)
        allp.append(out)
        t += 0.2
    p = np.vstack(allp)
    v = np.diff(p[:, :3], axis=0) / cfg.dt
    assert np.linalg.norm(v, axis=1).max() <= cfg.max_linear_velocity + 1e-9
    assert (np.linalg.norm(np.diff(v, axis=0), axis=1) / cfg.dt).max() <= cfg.max_linear_acceleration + 1e-6
    assert _ang_steps(p).max() <= cfg.max_angular_velocity * cfg.dt + 1e-9


def test_gripper_velocity_is_limited():
    cfg = InterpolatorConfig(max_gripper_velocity=0.1)
    it = TrajectoryInterpolator(cfg)
    it.reset(START, 0.08, 0.0)
    it.set_chunk([0.01], START[None], [0.0], 0.0)
    _, _, g = _run(it, 0.0, 1.0)
    assert np.max(np.abs(np.diff(np.concatenate([[0.08], g])))) <= 0.1 * cfg.dt + 1e-12
    assert g[-1] == pytest.approx(0.0)


def test_past_waypoints_are_dropped_and_hold_stops_motion():
    it = TrajectoryInterpolator()
    it.reset(START, 0.08, 1.0)
    ts = np.array([0.8, 0.9, 1.0])
    assert it.set_chunk(ts, np.repeat(START[None], 3, 0), np.full(3, 0.08), 1.0) == 0
    ts = np.array([0.9, 1.1, 1.3])
    poses = np.repeat(START[None], 3, 0)
    poses[:, 2] += [0.5, 0.01, 0.02]  # the past waypoint (0.9 s) is far away: must be ignored
    assert it.set_chunk(ts, poses, np.full(3, 0.08), 1.0) == 2
    _, out, _ = _run(it, 1.0, 1.3)
    assert out[:, 2].max() <= START[2] + 0.02 + 1e-9
    it.hold(1.3)
    p_hold = it.pose
    _, out, _ = _run(it, 1.3, 2.0)
    # holding: decelerates within the acceleration limit and then stays
    assert np.linalg.norm(out[-1, :3] - out[-2, :3]) < 1e-12
    assert np.linalg.norm(out[-1, :3] - p_hold[:3]) < 0.01


def test_cubic_curve_passes_waypoints_and_is_smooth():
    ts = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    poses = np.repeat(START[None], 5, axis=0)
    poses[:, 0] += [0.0, 0.01, 0.03, 0.02, 0.04]
    lin = PoseCurve(ts, poses, np.zeros(5), "linear")
    cub = PoseCurve(ts, poses, np.zeros(5), "cubic")
    for t, p in zip(ts, poses):
        assert np.allclose(cub.sample(t)[0], p, atol=1e-12)
        assert np.allclose(lin.sample(t)[0], p, atol=1e-12)
    h = 1e-4

    def kink(c, t):  # jump of the slope across a waypoint
        return abs((c.sample(t + h)[0][0] - c.sample(t)[0][0]) - (c.sample(t)[0][0] - c.sample(t - h)[0][0])) / h

    assert kink(lin, 0.1) > 0.1
    assert kink(cub, 0.1) < 1e-3


def test_config_is_validated():
    with pytest.raises(ConfigError, match="position_mode"):
        InterpolatorConfig(position_mode="quintic")
    with pytest.raises(ConfigError, match="max_linear_velocity"):
        InterpolatorConfig(max_linear_velocity=0.0)
    with pytest.raises(RuntimeError):
        TrajectoryInterpolator().step(0.1)
