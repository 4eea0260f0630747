"""Takeover collection in the sim: a policy drives, the scripted operator takes over at the handover,
and the segment from there is a support demo that starts at the base's own state."""

import numpy as np
import pytest

from bridge.data.replay_buffer import ReplayBuffer
from bridge.errors import ConfigError
from bridge.policy.interface import PolicyOutput
from bridge.runtime.backends import KinematicBackend, SimBackend
from bridge.runtime.loop import LoopConfig
from bridge.runtime.scripted_policy import ScriptedPolicy
from bridge.runtime.takeover import (
    drive_until_handover,
    generate_takeover,
    handover_rule,
    phase_reached,
    router_switched,
    sim_takeover,
)
from bridge.sim import make_env
from bridge.sim.demos import gains_for
from bridge.sim.scripts import make_script

CFG = LoopConfig(max_duration_s=40.0, replan_period_s=0.1)


class OperatorPolicy:
    """The full-task scripted teleoperator as a Policy (a base that does what the demonstrator does),
    offset sideways by ``offset`` m so that the handover happens off the operator's nominal path."""

    router = None
    metadata: dict = {}

    def __init__(self, env, offset=(0.0, 0.0, 0.0)):
        self.env, self.offset = env, np.asarray(offset, dtype=np.float64)

    def reset(self, seed=None):
        self.script = make_script(self.env, np.random.default_rng(seed or 0), "teleop")

    def fork(self):
        return self

    def step(self, window, t):
        c = self.script.chunk(self.env.time)
        times, poses, widths = c
        poses = poses.copy()
        poses[:, :3] += self.offset
        return PolicyOutput(np.concatenate([poses, widths[:, None]], axis=1), times, "base")


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.0, 0.004, 0.0)])
def test_takeover_segment_starts_at_the_base_state_and_carries_desired_actions(offset):
    env = make_env("battery", obs_mode="lowdim", seed=0)
    backend = SimBackend(env, reset_seed=3, reset_options={"device": "robot"})
    policy = OperatorPolicy(env, offset)
    policy.reset(3)
    frames, meta, h, info = sim_takeover(backend, policy, phase_reached, 3, CFG)
    assert h.reason == "phase" and h.t > 1.0
    # the segment's first frame is the state the base left at the handover
    np.testing.assert_allclose(frames["robot0_eef_pos"][0], h.state.pose[:3], atol=1e-6)
    np.testing.assert_allclose(frames["robot0_eef_rot_axis_angle"][0], h.state.pose[3:], atol=1e-6)
    assert frames["timestamp"][0] == 0.0 and meta["extra"]["handover_t"] == pytest.approx(h.t)
    # desired actions: finite, and in contact they run past the observed pose (the push into the spring)
    a = frames["action"]
    assert a.shape == (len(frames["timestamp"]), 7) and np.isfinite(a).all()
    gap = frames["robot0_eef_pos"][:, 2] - a[:, 2]
    assert gap.max() > 0.01
    # the operator ran at the contact phase's gains, and they are recorded
    want = gains_for(env.task.spec, "support")
    assert meta["stiffness"] == want.stiffness and meta["damping"] == want.damping
    np.testing.assert_allclose(env.controller.active_gains.K, want.K)
    assert want.K[0] < want.K[2]  # insertion: compliant across the axis, stiff along it
    assert info["success"] and meta["role"] == "support" and meta["extra"]["takeover"]
    env.close()


@pytest.mark.parametrize("task", ["pipe", "pulley"])
def test_the_operator_takes_over_off_its_path_on_pipe_and_pulley(task):
    """The scripted operator completes the task from a handover 4 mm off its own path (the base's
    states are never on it): the segment starts at that state, at the task's support gains."""
    env = make_env(task, obs_mode="lowdim", seed=0)
    backend = SimBackend(env, reset_seed=3, reset_options={"device": "robot"})
    policy = OperatorPolicy(env, (0.004, 0.0, 0.0))
    policy.reset(3)
    frames, meta, h, info = sim_takeover(backend, policy, phase_reached, 3, CFG)
    assert h.reason == "phase" and info["success"], (h.reason, info.get("outcome"))
    np.testing.assert_allclose(frames["robot0_eef_pos"][0], h.state.pose[:3], atol=1e-6)
    assert meta["stiffness"] == gains_for(env.task.spec, "support").stiffness
    env.close()


def test_generate_takeover_counts_rollouts_without_a_handover(tmp_path):
    class Still(OperatorPolicy):  # never moves: the sim truncates at its time limit, no handover
        def step(self, window, t):
            p = np.asarray(window["robot0_eef_pos"])[-1]
            r = np.asarray(window["robot0_eef_rot_axis_angle"])[-1]
            return PolicyOutput(np.r_[p, r, 0.03][None].repeat(4, 0), t + 0.1 * np.arange(4), "base")

    env = make_env("battery", obs_mode="lowdim", seed=0)
    out = tmp_path / "to.zarr"
    r = generate_takeover("battery", "unused", 1, seed=0, out=out, handover="phase", max_attempts=1,
                          policy=Still(env), progress=False)
    assert r.kept == 0 and r.attempts == 1 and r.handovers == {"ended": 1}  # the task's time limit
    assert ReplayBuffer.open(out).n_episodes == 0


def test_generate_takeover_writes_support_segments(tmp_path):
    from bridge.sim import demos

    env = make_env("battery", obs_mode="lowdim", seed=0)
    policy = OperatorPolicy(env, (0.003, 0.0, 0.0))
    out = tmp_path / "to.zarr"
    # the operator-as-policy reads the env it plans on: the rollouts must run in that one
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("bridge.sim.make_env", lambda *a, **k: env)
        r = generate_takeover("battery", "unused", 2, seed=5, out=out, handover="phase", policy=policy,
                              progress=False, replan_period_s=0.1)
    assert r.kept == 2 and r.handovers.get("phase", 0) >= 2
    rb = ReplayBuffer.open(out)
    assert rb.n_episodes == 2
    for i in range(2):
        m = rb.episode_meta(i)
        assert m.role == "support" and m.source == "teleop" and m.extra["handover"] == "phase"
        assert m.stiffness == demos.gains_for(env.task.spec, "support").stiffness
        assert (rb.get_episode(i)["support_label"] == 1).mean() > 0.8


def test_router_rule_fires_at_the_switch_and_needs_a_router():
    backend = KinematicBackend()
    start = backend.get_state().pose
    goal = start + [0.0, 0.0, -0.1, 0.0, 0.0, 0.0]
    policy = ScriptedPolicy(goal=goal, speed=0.1, support_radius=0.03)
    h = drive_until_handover(policy, backend, router_switched, LoopConfig(max_duration_s=5.0))
    assert h.reason == "router"
    # it hands over once inside the support radius (3 cm), on the way: short of the goal
    dist = float(np.linalg.norm(h.state.pose[:3] - goal[:3]))
    assert 0.005 < dist < 0.03
    with pytest.raises(ConfigError, match="no router"):
        handover_rule(policy, "router")
    assert handover_rule(policy, "auto") is phase_reached


def test_cli_takeover_refuses_what_it_cannot_record(tmp_path, capsys):
    from bridge.cli import main

    out = tmp_path / "to.zarr"
    assert main(["sim", "demos", "--task", "battery", "--kind", "teleop", "--takeover", str(tmp_path), "--n", "1",
                 "--out", str(out)]) == 2
    assert "use --kind support" in capsys.readouterr().err
    assert main(["sim", "demos", "--task", "battery", "--kind", "support", "--takeover", str(tmp_path / "nope"),
                 "--n", "1", "--out", str(out)]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert not out.exists()
