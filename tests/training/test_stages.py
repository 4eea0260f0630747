"""The training stages on small synthetic replay buffers: base -> support -> router, baselines, errors."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from bridge.data.schema import START_POSE
from bridge.data.synthetic import make_buffer
from bridge.errors import DataError
from bridge.training import stages
from bridge.training.config import LoggingConfig, OptimConfig, TrainConfig, load_config
from bridge.training.trainer import Trainer

sys.path.insert(0, str(Path(__file__).parent))
from toy import write_support_segments  # noqa: E402

TINY = {
    "policy": {"encoder": {"dim": 32, "n_heads": 2},
               "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32]}},
               "support": {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32]}},
               "router": {"dim": 32, "hidden": 32}},
    "train": {"batch_size": 32, "logging": {"progress_bar": False}},
}
TINY_SINGLE = {**TINY, "policy": {k: v for k, v in TINY["policy"].items() if k in ("encoder", "base")}}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    base = make_buffer(d / "base.zarr", 6, [80] * 6, source="handheld", role="base", scene_dim=4, seed=0)
    support = write_support_segments(d / "support.zarr", 6)
    teleop = make_buffer(d / "teleop.zarr", 4, [80] * 4, source="teleop", role="full_teleop", scene_dim=4, seed=50,
                         with_force=True, stiffness=[800.0] * 3 + [25.0] * 3)
    return {"base": base, "support": support, "teleop": teleop}


@pytest.fixture(scope="module")
def pipeline(data, tmp_path_factory):
    from bridge.policy import BridgePolicy

    out = tmp_path_factory.mktemp("runs")
    b = stages.train_base(load_config("cpu/base", TINY), [data["base"]], out / "base", steps=30)
    # record the support expert's initial weights and its per-step training loss
    support_init, support_losses = {}, []
    add_support = BridgePolicy.add_support

    def recording_add_support(self, *args, **kwargs):
        expert = add_support(self, *args, **kwargs)
        support_init.update({k: v.detach().clone() for k, v in expert.state_dict().items()})
        return expert

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(BridgePolicy, "add_support", recording_add_support)
        s = stages.train_support(load_config("cpu/support", TINY), out / "base", [data["support"]], out / "support",
                                 steps=30, hooks=[lambda step, loss: support_losses.append(loss)])
    r = stages.train_router(load_config("cpu/router", TINY), b, s, [data["base"]], [data["support"]], out / "router",
                            steps=150)
    return {"out": out, "base": b, "support": s, "router": r, "support_init": support_init,
            "support_losses": support_losses}


def test_stage2_leaves_base_and_encoder_bit_identical(pipeline):
    for f in ("encoder.safetensors", "expert_base.safetensors"):
        before = load_file(str(pipeline["base"] / f))
        for stage in ("support", "router"):
            after = load_file(str(pipeline[stage] / f))
            assert before.keys() == after.keys()
            for k in before:
                assert torch.equal(before[k], after[k]), (stage, f, k)


def test_stage2_trains_the_support_expert(pipeline):
    losses = pipeline["support_losses"]
    assert len(losses) == 30
    assert np.mean(losses[-5:]) < 0.95 * np.mean(losses[:5]), losses  # about 0.88 on the tiny set
    init = pipeline["support_init"]
    trained = load_file(str(pipeline["support"] / "expert_support.safetensors"))
    assert init.keys() == trained.keys()
    moved = [k for k in init
             if init[k].is_floating_point() and not torch.allclose(init[k], trained[k], rtol=0, atol=1e-6)]
    weights = [k for k in init if k.endswith("weight")]
    assert weights and set(weights) <= set(moved), sorted(set(weights) - set(moved))[:5]


def test_pipeline_yields_a_loadable_bridge_checkpoint(pipeline, data):
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.policy import BridgePolicy

    policy = BridgePolicy.from_pretrained(pipeline["router"])
    assert set(policy.experts) == {"base", "support"} and policy.router is not None
    # the gains the support segments were recorded at (their metadata), stiffness and damping
    assert policy.experts["support"].gains.stiffness == [500.0] * 3 + [20.0] * 3
    assert policy.experts["support"].gains.damping == [40.0] * 3 + [1.5] * 3
    assert policy.experts["base"].gains.stiffness[0] == 1000.0  # teleop profile
    # the support expert reads inputs through the base encoder: base input statistics, its own actions
    nb, ns = policy.experts["base"].normalizer.params, policy.experts["support"].normalizer.params
    for key in ("state", "scene"):
        assert all(np.array_equal(nb[key][p], ns[key][p]) for p in nb[key])
    assert not np.array_equal(nb["action"]["scale"], ns["action"]["scale"])
    stats = json.loads((pipeline["out"] / "router" / "label_stats.json").read_text())
    k = stats["knn"]
    assert k["base_bank_before_filter"] == 480 and k["support_bank"] == 240
    assert k["base_bank_after_filter"] + k["base_removed_by_filter"] == 480
    assert 0 < k["labels_support"] < k["labels_total"]
    # one control step on a real window
    ep = ReplayBuffer.open(data["base"]).get_episode(0)
    idx = [40, 43, 46]
    keys = ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width", "scene_state")
    window = {key: ep[key][idx] for key in keys}
    window[START_POSE] = np.concatenate([ep["robot0_eef_pos"][0], ep["robot0_eef_rot_axis_angle"][0]])
    out = policy.step(window, 46 / 30)
    assert out.actions.shape == (24, 7) and np.isfinite(out.actions).all()
    assert out.gate.shape == (24,) and out.expert in ("base", "support")


def test_router_learns_its_pseudo_labels(pipeline):
    stats = json.loads((pipeline["out"] / "router" / "label_stats.json").read_text())
    assert stats["router"]["train_vs_knn"]["accuracy"] > 0.8


def test_router_separates_a_toy_problem(tmp_path):
    from bridge.models import Router

    torch.manual_seed(0)
    n, d, H = 1200, 32, 24
    z = torch.randn(n, d)
    w = torch.randn(d)
    label = (z @ w > 0).float()
    targets = label[:, None].expand(n, H).contiguous()
    split = 1000
    train = stages._TensorSet(z=z[:split], target=targets[:split], known=torch.ones(split, H, dtype=torch.bool))
    router = Router(d, H, 32, 32)
    cfg = TrainConfig(batch_size=128, max_steps=300, precision="fp32", checkpoint_every_steps=300,
                      optim=OptimConfig(lr=3e-3, warmup_steps=20), logging=LoggingConfig(progress_bar=False))
    cfg.ema.enabled = False
    Trainer(stages.RouterObjective(router), train, cfg, tmp_path / "r").fit()
    with torch.no_grad():
        pred = router.probs(z[split:])[:, 0] > 0.5
    assert (pred == label[split:].bool()).float().mean() > 0.95


def test_future_router_targets():
    labels = np.array([0, 0, 1, 1, np.nan, 1], np.float32)
    episode = np.array([0, 0, 0, 0, 0, 1])
    frame = np.array([0, 1, 2, 3, 4, 0])
    t, known = stages.router_targets(labels, episode, frame, horizon=3, step=1)
    assert t[0].tolist() == [0, 0, 1] and known[0].all()
    assert t[2].tolist()[:2] == [1, 1] and known[2].tolist() == [True, True, False]  # frame 4 was filtered
    assert t[5].tolist() == [1, 1, 1]  # past the episode end: its last frame
    b, kb = stages.router_targets(labels, episode, frame, horizon=3, step=1, mode="broadcast")
    assert b[2].tolist() == [1, 1, 1]


def test_baselines_load_as_single_expert_policies(data, tmp_path):
    from bridge.policy import BridgePolicy

    t = stages.train_teleop(load_config("cpu/teleop", TINY_SINGLE), [data["teleop"]], tmp_path / "teleop", steps=5)
    m = stages.train_mix(load_config("cpu/mix", TINY_SINGLE), [data["base"]], [data["support"]], tmp_path / "mix",
                         steps=5)
    pt, pm = BridgePolicy.from_pretrained(t), BridgePolicy.from_pretrained(m)
    assert set(pt.experts) == {"base"} and pt.router is None and pt.cfg.name == "teleop"
    assert pt.experts["base"].gains.stiffness[0] == 800.0  # recorded with the teleop episodes
    assert set(pm.experts) == {"base"} and pm.experts["base"].gains.stiffness[0] == 4000.0  # the 'high' profile


def test_bad_data_fails_before_training(data, tmp_path):
    cfg = load_config("cpu/base", TINY)
    with pytest.raises(DataError, match="does not exist"):
        stages.train_base(cfg, [tmp_path / "missing.zarr"], tmp_path / "a", steps=2)
    with pytest.raises(DataError, match="key=action"):
        stages.train_support(load_config("cpu/support", TINY), tmp_path / "nothing", [data["base"]], tmp_path / "b",
                             steps=2)
    # a corrupted buffer: episode_ends past the data
    import zarr

    bad = make_buffer(tmp_path / "bad.zarr", 2, [30, 30], source="handheld", role="base", scene_dim=4)
    zarr.open(str(bad), "r+")["meta/episode_ends"][-1] = 999
    with pytest.raises(DataError):
        stages.train_base(cfg, [bad], tmp_path / "c", steps=2)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c" / "train").exists()


def test_cli_train_base_and_errors(data, tmp_path, capsys):
    from bridge.cli import main
    from bridge.training.config import save_config

    cfg_file = save_config(load_config("cpu/base", TINY), tmp_path / "tiny.yaml")
    args = ["train", "base", "--config", str(cfg_file), "--data", str(data["base"]), "--out", str(tmp_path / "o"),
            "--steps", "3", "--device", "cpu"]
    assert main(args) == 0
    assert (tmp_path / "o" / "policy" / "config.json").is_file() and (tmp_path / "o" / "config.yaml").is_file()
    assert main(args) == 2 and "--resume" in capsys.readouterr().err  # refuses to overwrite
    assert main(args + ["--resume"]) == 0  # already at step 3: just re-exports
    assert main(["train", "support", "--config", str(cfg_file), "--data", str(data["support"]),
                 "--out", str(tmp_path / "s"),
                 "--base", str(tmp_path / "o")]) == 2
    assert "stage is 'base'" in capsys.readouterr().err


def test_cli_distill_writes_a_checkpoint_with_both_samplers(pipeline, data, tmp_path, capsys):
    """`bridge train distill`: the student is added beside the untouched teacher; the step runs
    with it (2 evaluations) and, switched back, with DDIM as before."""
    from bridge.cli import main
    from bridge.policy import BridgePolicy

    out = tmp_path / "cd"
    assert main(["train", "distill", "--checkpoint", str(pipeline["out"] / "base"), "--data", str(data["base"]),
                 "--out", str(out), "--steps", "5", "--batch-size", "16", "--timesteps", "45,21"]) == 0
    assert "wrote" in capsys.readouterr().out
    before = BridgePolicy.from_pretrained(pipeline["base"])
    after = BridgePolicy.from_pretrained(out / "policy")
    head = after.experts["base"].head
    assert head.sampler == "consistency" and head.cfg.consistency_timesteps == [45, 21] and head.evaluations == 2
    for k, v in before.state_dict().items():  # everything but the student is the checkpoint's
        torch.testing.assert_close(after.state_dict()[k], v)
    assert any(k.startswith("experts.base.head.student.") for k in after.state_dict())
    assert json.loads((out / "distill.json").read_text())["steps"] == 5
    from bridge.data.replay_buffer import ReplayBuffer

    ep = ReplayBuffer.open(data["base"]).get_episode(0)
    keys = ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width", "scene_state")
    window = {key: ep[key][[40, 43, 46]] for key in keys}
    window[START_POSE] = np.concatenate([ep["robot0_eef_pos"][0], ep["robot0_eef_rot_axis_angle"][0]])
    for pol in (before, after):
        pol.reset(seed=1)
    assert np.isfinite(after.step(window, 46 / 30).actions).all()
    head.set_sampler(kind="ddim")
    after.reset(seed=1)
    before.reset(seed=1)
    np.testing.assert_allclose(after.step(window, 46 / 30).actions, before.step(window, 46 / 30).actions, atol=1e-5)
    # a bad timestep list is one line, exit 2
    assert main(["train", "distill", "--checkpoint", str(pipeline["out"] / "base"), "--data", str(data["base"]),
                 "--out", str(tmp_path / "bad"), "--steps", "1", "--timesteps", "10,30"]) == 2
    assert "decreasing order" in capsys.readouterr().err
