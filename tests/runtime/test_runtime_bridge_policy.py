"""The run-time path with the real BridgePolicy (a tiny random-weight lowdim checkpoint)."""

import threading

import numpy as np
import pytest
import torch

from bridge.cli import main
from bridge.control.gains import profile
from bridge.data.schema import SCENE, START_POSE
from bridge.policy import AdapterConfig, BridgePolicy, ExpertConfig, HeadConfig, PolicyConfig, RouterConfig
from bridge.policy.config import EncoderConfig
from bridge.runtime.backends import SimBackend
from bridge.runtime.cli import load_policy
from bridge.runtime.client import PolicyClient, RemotePolicy
from bridge.runtime.loop import LoopConfig, load_log, run_episode
from bridge.runtime.server import PolicyServer, ServerConfig, fork_policy

SCENE_DIM = 18  # the battery task's scene_state


def _expert(**kw):
    return ExpertConfig(adapter=AdapterConfig(n_tokens=2, n_blocks=1, n_heads=2, mlp_ratio=2.0),
                        head=HeadConfig(down_dims=[16, 32], step_embed_dim=8, num_inference_steps=4), **kw)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    cfg = PolicyConfig(mode="lowdim", encoder=EncoderConfig(weights=None, scene_dim=SCENE_DIM, dim=32, n_queries=4,
                                                            perceiver_blocks=1, n_heads=2, mlp_ratio=2.0),
                       base=_expert(gains=profile("high")), support=_expert(gains=profile("low"), target="desired"),
                       router=RouterConfig(dim=32, hidden=32))
    policy = BridgePolicy(cfg)
    with torch.no_grad():  # a router that always says "support": the switch must wait for the debounce
        policy.router.head.weight.zero_()
        policy.router.head.bias.fill_(10.0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny"
    policy.save_pretrained(path)
    return path


def _window(x=0.0):
    return {"robot0_eef_pos": np.array([[x, 0, 0.2]] * 3, np.float32),
            "robot0_eef_rot_axis_angle": np.array([[np.pi, 0, 0]] * 3, np.float32),
            "robot0_gripper_width": np.full((3, 1), 0.08, np.float32),
            START_POSE: np.array([x, 0, 0.2, np.pi, 0, 0], np.float32),
            "scene_state": np.zeros((3, SCENE_DIM), np.float32)}


def test_forks_share_weights_but_not_switching_state(ckpt):
    policy = load_policy(str(ckpt))
    a, b = fork_policy(policy), fork_policy(policy)
    assert a.experts["base"].head is policy.experts["base"].head  # no copy of the network
    assert a.switching is not b.switching
    for k in range(4):
        a.step(_window(), 0.1 * k)
    assert a.switching.active == "support" and b.switching.active == "base"


def test_server_metadata_and_independent_seeded_connections(ckpt):
    policy = load_policy(str(ckpt))
    ref = fork_policy(policy)
    ref.reset(seed=7)
    want = [ref.step(_window(), 0.0).actions, ref.step(_window(), 0.1).actions]
    with PolicyServer(policy, ServerConfig(port=0)) as srv:
        clients = [PolicyClient(srv.url, port=None) for _ in range(2)]
        meta = clients[0].metadata
        assert meta["action_horizon"] == 24 and meta["mode"] == "lowdim"
        assert meta["experts"]["support"]["stiffness"] == profile("low").stiffness
        assert meta["history"]["use_images"] is False
        # every key the policy reads, with its shape: a low-dim client learns it must send scene_state
        assert meta["observation"][SCENE] == [3, SCENE_DIM]
        assert set(meta["observation"]) == {"robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width",
                                            START_POSE, SCENE}
        for c in clients:
            c.reset(seed=7)
        got = {0: [], 1: []}
        lock = threading.Barrier(2)

        def drive(i):
            for k in range(2):
                lock.wait()  # interleave the two connections step by step
                got[i].append(RemotePolicy(clients[i]).step(_window(), 0.1 * k).actions)

        threads = [threading.Thread(target=drive, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        for c in clients:
            c.close()
    for i in range(2):  # each connection has its own sampler state: same seed -> same actions
        assert np.allclose(got[i][0], want[0], atol=1e-5) and np.allclose(got[i][1], want[1], atol=1e-5)


def test_bridge_run_in_the_sim_switches_after_the_debounce_and_repeats(ckpt, tmp_path):
    pytest.importorskip("bridge.sim")
    logs = []
    for name in ("a", "b"):
        log = tmp_path / f"{name}.npz"
        assert main(["run", "--sim", "battery", "--policy", str(ckpt), "--duration", "1", "--seed", "3",
                     "--log", str(log)]) == 0
        logs.append(load_log(log))
    a, b = logs
    assert np.array_equal(a["desired_pose"], b["desired_pose"])  # seeded: the rollout repeats exactly
    support = a["expert"] == 1
    t_switch = a["t"][np.argmax(support)]
    assert support.any() and 0.25 <= t_switch - a["t"][0] <= 0.45  # gate ~1 from t=0; policy steps every 0.2 s
    assert np.allclose(a["stiffness"][~support], profile("high").stiffness)
    assert np.allclose(a["stiffness"][support], profile("low").stiffness)
    assert np.all(np.isfinite(a["observed_pose"]))


def test_run_episode_with_a_local_bridge_policy_in_the_sim(ckpt):
    sim = pytest.importorskip("bridge.sim")
    backend = SimBackend(sim.make_env("battery", seed=0), reset_seed=0)
    loop = LoopConfig(max_duration_s=0.6, safety=backend.default_safety())
    s = run_episode(load_policy(str(ckpt)), backend, loop, seed=0)
    assert s.policy_calls == 3 and s.frames == 18
    assert s.chunks_rejected == 0
