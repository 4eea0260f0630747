"""Policy.step_batch: forks of one BridgePolicy stepped together equal their sequential steps."""

import numpy as np
import pytest
import torch

from bridge.data.schema import START_POSE
from bridge.policy import BridgePolicy
from bridge.policy.interface import step_batch
from bridge.runtime.scripted_policy import ScriptedPolicy

torch.set_num_threads(1)

N_STREAMS, N_TICKS = 4, 10


def policy_with_a_lively_router(kit, **cfg_kw) -> BridgePolicy:
    """A tiny low-dim BRIDGE policy whose gate swings across 0.5 with the window (random init gives ~0.5)."""
    torch.manual_seed(0)
    policy = BridgePolicy(kit.tiny_cfg(**cfg_kw))
    with torch.no_grad():
        w = policy.router.head.weight
        w.copy_(torch.randn(w.shape, generator=torch.Generator().manual_seed(1)) * 8.0)
        policy.router.head.bias.zero_()
    return policy.eval()


def streams(kit):
    """Per stream: the (tick, window, t) of its steps; streams step at different ticks, so batches vary."""
    out = []
    for i in range(N_STREAMS):
        rng = np.random.default_rng(100 + i)
        steps = []
        for k in range(N_TICKS):
            if k % (1 + i % 2) and i != 0:  # streams 1 and 3 skip every other tick
                continue
            w = kit.make_window(rng, shift=0.01 * k)
            w["scene_state"] = w["scene_state"] + np.float32(0.6 * np.sin(0.9 * k + 2.0 * i))
            steps.append((k, w, 0.1 * k))
        out.append(steps)
    return out


def run_sequential(policy, plan, seeds):
    res = []
    for steps, seed in zip(plan, seeds):
        fork = policy.fork()
        fork.reset(seed=seed)
        res.append([fork.step(w, t) for _, w, t in steps])
    return res


def run_batched(policy, plan, seeds):
    forks = [policy.fork() for _ in plan]
    for f, s in zip(forks, seeds):
        f.reset(seed=s)
    res = [[] for _ in plan]
    cursor = [0] * len(plan)
    for k in range(N_TICKS):
        due = [i for i, steps in enumerate(plan) if cursor[i] < len(steps) and steps[cursor[i]][0] == k]
        outs = step_batch([forks[i] for i in due], [plan[i][cursor[i]][1] for i in due],
                          [plan[i][cursor[i]][2] for i in due])
        for i, o in zip(due, outs):
            res[i].append(o)
            cursor[i] += 1
    return res


@pytest.mark.parametrize("variant", ["ddim", "eta1_both_blend"])
def test_step_batch_equals_sequential_steps_of_each_fork(kit, variant):
    kw = {} if variant == "ddim" else {"compute_both": True}
    policy = policy_with_a_lively_router(kit, **kw)
    if variant != "ddim":  # per-step DDIM noise and a second denoised expert: the generators' draw order
        for ex in policy.experts.values():
            ex.head.ddim_eta = 1.0
        policy.cfg.switching.blend_s = 0.3
    plan, seeds = streams(kit), [11, 12, 13, 14]
    seq, bat = run_sequential(policy, plan, seeds), run_batched(policy, plan, seeds)
    experts = [[o.expert for o in s] for s in seq]
    assert any(o.switched for s in seq for o in s), experts  # the test exercises per-fork switching
    assert len({tuple(e) for e in experts}) > 1  # streams disagree, so batches mix experts
    for s_outs, b_outs in zip(seq, bat):
        assert [o.expert for o in b_outs] == [o.expert for o in s_outs]
        assert [o.switched for o in b_outs] == [o.switched for o in s_outs]
        for so, bo in zip(s_outs, b_outs):
            np.testing.assert_allclose(bo.actions, so.actions, atol=1e-4)
            np.testing.assert_allclose(bo.timestamps, so.timestamps, atol=1e-9)
            np.testing.assert_allclose(bo.gate, so.gate, atol=1e-5)
            assert bo.gains == so.gains
            if so.extra:
                np.testing.assert_allclose(bo.extra["actions_mixed"], so.extra["actions_mixed"], atol=1e-4)
    # the seeds matter: another seed for stream 0 changes its actions
    other = run_sequential(policy, plan[:1], [99])[0]
    assert not np.allclose(other[0].actions, seq[0][0].actions, atol=1e-4)


def test_step_batch_of_scripted_policies_loops_over_step():
    forks = [ScriptedPolicy().fork() for _ in range(3)]
    windows = [{"robot0_eef_pos": np.full((3, 3), 0.1 * i), "robot0_eef_rot_axis_angle": np.zeros((3, 3)),
                START_POSE: np.array([0.1 * i, 0, 0.3, 0, 0, 0])} for i in range(3)]
    outs = step_batch(forks, windows, [0.0, 0.5, 1.0])
    alone = [ScriptedPolicy().step(w, t) for w, t in zip(windows, [0.0, 0.5, 1.0])]
    for o, a in zip(outs, alone):
        np.testing.assert_allclose(o.actions, a.actions)
    assert [f.calls for f in forks] == [1, 1, 1]
    with pytest.raises(ValueError, match="2 policies, 1 windows"):
        step_batch(forks[:2], windows[:1], [0.0, 0.1])
