"""Pulley routing: rubric on constructed ring states, the tension lag, scripted demos, validity."""

import json

import gymnasium
import numpy as np
import pytest

from bridge.control.gains import profile
from bridge.data.replay_buffer import ReplayBuffer
from bridge.sim import make_env, validity
from bridge.sim.demos import generate, record_episode
from bridge.sim.tasks import pulley as PM


@pytest.fixture(scope="module")
def env():
    e = make_env("pulley", seed=0)
    yield e
    e.close()


def test_rubric_on_constructed_states(env, parked_pose):
    t = env.task
    env.reset(seed=0, options={"fixture": "C"})
    assert env.evaluate().label == "failed"  # parked on pulley A and the pins
    assert t.winding(PM.A_POS) == 1 and t.winding(PM.B_POS) == 0

    # routed round both pulleys, in the grooves, hand away: success, and it stays (tension holds it)
    env.reset(seed=0, options={"fixture": "T"})
    env.place_gripper(parked_pose, 0.08)
    t.set_ring(t.ring_on_circles(PM.ROUTED_CIRCLES))
    info = env.settle(0.6)
    out = env.evaluate()
    assert out.label == "routed" and out.success and out.score == 1.0 and info["error"] is None
    assert t.ring_length() > 1.3 * PM.RING_REST  # stretched: it pulls itself into the grooves

    # the same loop lifted onto the top flanges: winds round B but is not seated -> failure
    env.reset(seed=0, options={"fixture": "C"})
    env.place_gripper(parked_pose, 0.08)
    ring = t.ring_on_circles(PM.ROUTED_CIRCLES)
    ring[:, 2] = t.rig_z() + PM.GROOVE_HI + PM.FLANGE_T + PM.RING_R + 0.0005
    t.set_ring(ring)
    assert t.winding(PM.B_POS) == 1 and env.evaluate().label == "failed"

    # held in the hand near B (a support start): not routed, loaded-routing phase
    env.reset(seed=3, options={"fixture": "C", "start": "pre_insert"})
    assert t.ring_touches_gripper() and env.evaluate().label == "failed"
    assert env.info()["phase"] == 1


def _hold_beyond_b(env, K, beyond=0.03):
    """Ring hooked in the hand; command the TCP to ``beyond`` past B's axis; return (lag m, force N)."""
    g = profile("teleop")
    env.set_impedance([K] * 3 + [g.K[3] * K / 1000] * 3)
    env.reset(seed=5, options={"fixture": "C", "start": "pre_insert"})
    w = env.task.waypoints()
    tgt = env.tcp_pose()
    tgt[0] = w["b_center"][0] + beyond
    env.set_action_chunk([env.time + 1.5], tgt[None], [0.0])
    info = env.settle(2.5)
    lag = float(env.desired_pose()[0] - env.tcp_pose()[0])
    force = float(np.linalg.norm(env.data.actuator_force[env.ids.imp_act[:3]]))
    ok = env.task.ring_touches_gripper() and info["error"] is None
    env.set_impedance(g.K, g.D)
    return lag, force, ok


def test_ring_tension_makes_the_impedance_gap(env):
    """The stretched ring pulls the hand back: x_d - x = F / K, several times larger at teleop K than high K."""
    lag_t, f_t, ok_t = _hold_beyond_b(env, 1000.0)
    lag_h, f_h, ok_h = _hold_beyond_b(env, 4000.0)
    assert ok_t and ok_h  # still holding the ring, no physics error
    assert lag_t > 0.012  # > 1 cm short of the target at teleop stiffness
    assert f_t == pytest.approx(1000.0 * lag_t, rel=0.1) and f_h == pytest.approx(4000.0 * lag_h, rel=0.1)
    assert lag_h < lag_t / 2.5
    assert f_h > f_t  # going further stretches the ring more


def test_handheld_demos_succeed_at_every_fixture_without_nan(env):
    durations = []
    for i, fixture in enumerate(env.positions):  # C L R T B, each a full episode
        frames, meta, info = record_episode(env, "pulley", "handheld", 100 + i, fixture=fixture)
        assert info["error"] is None and all(np.isfinite(v).all() for v in frames.values() if v.dtype.kind == "f")
        assert info["success"], (fixture, info["outcome"])
        lab = frames["support_label"]
        assert lab[0] == 0 and lab[-1] == 0 and 0.1 < lab.mean() < 0.7
        assert frames["scene_state"].shape[1] == env.task.spec.scene_dim
        durations.append(meta["extra"]["duration_s"])
    assert 8.0 < np.mean(durations) < 15.0


def test_teleop_demo_commands_past_the_target(env):
    frames, meta, info = record_episode(env, "pulley", "teleop", 7)
    assert info["success"] and not info["faulted"]
    load = frames["support_label"] > 0
    gap = np.linalg.norm(frames["action"][load, :3] - frames["robot0_eef_pos"][load], axis=1)
    assert gap.max() > 0.015  # the operator's command runs > 1.5 cm ahead of the hand while loaded
    free = ~load & (frames["timestamp"] < 2.0)
    assert np.linalg.norm(frames["action"][free, :3] - frames["robot0_eef_pos"][free], axis=1).max() < 0.004
    assert meta["extra"]["duration_s"] > 15.0  # slower than handheld


def test_cli_demos_and_support_buffer(tmp_path):
    from bridge.cli import main

    out = tmp_path / "hh.zarr"
    assert main(["sim", "demos", "--task", "pulley", "--kind", "handheld", "--n", "2", "--out", str(out)]) == 0
    rb = ReplayBuffer.open(out)
    assert rb.n_episodes == 2 and "action" not in rb.keys
    assert all(m.task == "pulley" and m.source == "handheld" for m in rb.episode_metas())
    r = generate("pulley", "support", 1, seed=1, out=tmp_path / "sup.zarr", progress=False)
    assert r.kept == 1
    rb2 = ReplayBuffer.open(tmp_path / "sup.zarr")
    m = rb2.episode_meta(0)
    assert m.role == "support" and m.stiffness == list(profile("teleop").stiffness)
    ep = rb2.get_episode(0)
    assert ep["support_label"][0] == 1 and ep["support_label"].mean() > 0.4
    assert ep["timestamp"][-1] < 13.0  # the loaded phase only (the paper: 9.7 +- 4.5 s targeted teleop)


def test_validity_observed_fails_desired_succeeds(tmp_path):
    validity.run("pulley", trials=1, seed=0, out_dir=tmp_path, plot=False, stiffness=("teleop", "high"))
    rows = {(r["trajectory"], r["stiffness"]): r for r in json.loads((tmp_path / "validity.json").read_text())["rows"]}
    # teleop stiffness: the handheld (observed) path lowers the ring short of the groove; the desired one routes it
    assert rows["observed", "teleop"]["success_rate"] == 0.0
    assert rows["desired", "teleop"]["success_rate"] == 1.0
    assert rows["observed", "teleop"]["mean_gap_mm"] > 8.0
    # high stiffness: the observed path is tracked (the gap shrinks), the desired one - which runs past the
    # target - now really goes past it and pulls harder
    assert rows["observed", "high"]["mean_gap_mm"] < rows["observed", "teleop"]["mean_gap_mm"] / 2.5
    assert rows["desired", "high"]["peak_force_n"] > rows["desired", "teleop"]["peak_force_n"]


def test_gymnasium_make():
    e = gymnasium.make("bridge/PulleyRouting-v0")
    obs, info = e.reset(seed=2, options={"fixture": "L"})
    assert obs["scene_state"].shape == (18,) and info["fixture"] == "L"
    a = np.r_[obs["robot0_eef_pos"] + [0, 0, 0.01], obs["robot0_eef_rot_axis_angle"], 0.05]
    obs, r, term, trunc, info = e.step(a)
    assert not term and r == 0.0 and np.isfinite(obs["robot0_eef_pos"]).all()
    e.close()
