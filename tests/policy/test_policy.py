"""BridgePolicy: configs, only-active-head computation, support start pose, losses, checkpoints."""

import json

import numpy as np
import pytest
import torch

from bridge.data.schema import WindowSpec
from bridge.errors import BridgeError, ConfigError, DataError
from bridge.policy import AdapterConfig, BridgePolicy, ExpertConfig, HeadConfig, PolicyConfig, RouterConfig
from bridge.policy.config import SwitchingConfig
from bridge.policy.processor import current_pose

torch.set_num_threads(1)


def count_unet_calls(policy):
    counts = {name: 0 for name in policy.experts}
    for name, ex in policy.experts.items():
        ex.head.unet.register_forward_hook(lambda *a, n=name: counts.__setitem__(n, counts[n] + 1))
    return counts


def force_gate(policy, logit):
    with torch.no_grad():
        policy.router.head.weight.zero_()
        policy.router.head.bias.fill_(logit)


def test_config_json_round_trip_and_errors():
    cfg = PolicyConfig()
    assert PolicyConfig.from_json(cfg.to_json()) == cfg
    assert cfg.base.head.down_dims == [128, 256, 512] and cfg.support.head.down_dims == [96, 192, 384]
    assert cfg.switching.eta == 0.5 and cfg.switching.debounce_s == 0.25 and cfg.base.head.num_inference_steps == 16
    d = cfg.to_dict()
    d["switching"]["debounse_s"] = 0.3
    with pytest.raises(ConfigError, match=r"switching.debounse_s: unknown field"):
        PolicyConfig.from_dict(d)
    with pytest.raises(ConfigError, match="mode"):
        PolicyConfig(mode="depth").validate()
    with pytest.raises(ConfigError, match="action_horizon"):
        PolicyConfig(window=WindowSpec(action_horizon=10)).validate()
    with pytest.raises(ConfigError, match="router needs a support"):
        PolicyConfig(support=None).validate()
    with pytest.raises(ConfigError, match=r"switching.pin: 'teleop' is not null"):
        PolicyConfig(switching=SwitchingConfig(pin="teleop")).validate()
    with pytest.raises(ConfigError, match="switching.pin: 'support' needs a support expert"):
        PolicyConfig(support=None, router=None, switching=SwitchingConfig(pin="support")).validate()
    lowdim = PolicyConfig.lowdim(12, support=None, router=None)
    assert lowdim.mode == "lowdim" and lowdim.encoder.scene_dim == 12


def test_only_the_active_expert_denoises(kit):
    policy = BridgePolicy(kit.tiny_cfg())
    counts = count_unet_calls(policy)
    rng = np.random.default_rng(0)
    policy.reset(seed=0)
    force_gate(policy, -10.0)  # gate ~0: base
    out = policy.step(kit.make_window(rng), 0.0)
    assert out.expert == "base" and counts == {"base": 4, "support": 0}
    np.testing.assert_allclose(out.gains.K, policy.experts["base"].gains.K)
    force_gate(policy, 10.0)  # gate ~1: support after the 0.25 s debounce
    experts = [policy.step(kit.make_window(rng), t).expert for t in (0.1, 0.2, 0.3, 0.4)]
    assert experts == ["base", "base", "base", "support"]  # 0.1 -> 0.35 is the first >= 0.25 s
    assert counts == {"base": 4 * 4, "support": 4}
    out = policy.step(kit.make_window(rng), 0.5)
    assert out.expert == "support" and out.mask.all() and out.gate.shape == (8,)
    np.testing.assert_allclose(out.gains.K, policy.experts["support"].gains.K)
    assert counts == {"base": 16, "support": 8}
    policy.cfg.compute_both = True
    out = policy.step(kit.make_window(rng), 0.6)
    assert counts == {"base": 20, "support": 12}
    assert set(out.extra) == {"actions_base", "actions_support", "actions_mixed"}
    np.testing.assert_array_equal(out.extra["actions_mixed"], out.extra["actions_support"])  # all steps masked


def test_a_pinned_support_expert_runs_alone_without_a_router_and_survives_a_save(kit, tmp_path):
    """Evaluating the support expert alone (the bench's support_alone, from the support start): a
    stage-2 checkpoint has no router; pinned, its support expert acts from the first call at its gains."""
    policy = BridgePolicy(kit.tiny_cfg(router=False))
    counts = count_unet_calls(policy)
    rng = np.random.default_rng(0)
    policy.reset(seed=0)
    assert policy.step(kit.make_window(rng), 0.0).expert == "base"  # no router: the base, as before
    policy.cfg.switching.pin = "support"
    policy.reset(seed=0)
    outs = [policy.step(kit.make_window(rng), t) for t in (0.0, 0.1)]
    assert [o.expert for o in outs] == ["support", "support"] and counts == {"base": 4, "support": 8}
    np.testing.assert_allclose(outs[0].gains.K, policy.experts["support"].gains.K)
    policy.save_pretrained(tmp_path / "pinned")
    assert BridgePolicy.from_pretrained(tmp_path / "pinned").cfg.switching.pin == "support"


def test_set_sampler_and_set_gains_travel_in_the_checkpoint(kit, tmp_path):
    """What an evaluation worker reloads (bench --study gains, bridge eval --ddim-steps): the sampler
    and the gains set on a policy object are in the folder it saves, and the step uses them."""
    from bridge.control.gains import profile

    policy = BridgePolicy(kit.tiny_cfg(router=False))
    counts = count_unet_calls(policy)
    policy.set_sampler("base", num_inference_steps=2)
    policy.set_gains("support", profile("low"))
    policy.reset(seed=0)
    policy.step(kit.make_window(np.random.default_rng(0)), 0.0)
    assert counts["base"] == 2
    back = BridgePolicy.from_pretrained(policy.save_pretrained(tmp_path / "ck"))
    assert back.experts["base"].head.num_inference_steps == 2
    assert back.experts["support"].gains.stiffness == profile("low").stiffness
    with pytest.raises(ConfigError, match="support sampler: .*no distilled student"):
        back.set_sampler("support", kind="consistency", consistency_timesteps=[45])
    with pytest.raises(ConfigError, match="no expert 'router'"):
        back.set_gains("router", profile("low"))


def test_support_expert_window_starts_at_the_switch_pose(kit):
    policy = BridgePolicy(kit.tiny_cfg())
    seen = []
    policy.experts["base"].adapter.register_forward_pre_hook(lambda m, args: seen.append(args[0].clone()))
    rng = np.random.default_rng(1)
    force_gate(policy, 10.0)
    policy.reset(seed=0)
    for t in (0.0, 0.1, 0.2):
        policy.step(kit.make_window(rng, shift=t), t)
    w_switch = kit.make_window(rng, shift=0.3)
    out = policy.step(w_switch, 0.3)
    assert out.switched and out.expert == "support"
    np.testing.assert_allclose(policy._support_start, current_pose(w_switch))
    w_later = kit.make_window(rng, shift=0.35)
    seen.clear()
    policy.step(w_later, 0.4)
    base_state, support_state = seen  # base adapter: router/base input, then phi_b inside phi_s
    ref_base = policy.experts["base"].processor.preprocess(w_later)["state"]
    ref_sup = policy.experts["support"].processor.preprocess(w_later, start_pose=current_pose(w_switch))["state"]
    torch.testing.assert_close(base_state, ref_base)
    torch.testing.assert_close(support_state, ref_sup)
    assert (base_state[..., 9:15] - support_state[..., 9:15]).abs().max() > 1e-3  # orientation vs start differs


def test_actions_are_absolute_and_timestamped(kit):
    cfg = kit.tiny_cfg(support=False, router=False, latency_steps=2.0)
    policy = BridgePolicy(cfg)
    rng = np.random.default_rng(2)
    w = kit.make_window(rng)
    policy.reset(seed=0)
    out = policy.step(w, 10.0)
    assert out.actions.shape == (8, 7) and out.expert == "base" and not out.mask.any()
    np.testing.assert_allclose(out.timestamps, 10.0 + (2.0 + 3 * np.arange(8)) / 30.0)
    # a zero relative action maps to the current pose (identity normaliser)
    ident = torch.tensor([0, 0, 0, 1, 0, 0, 0, 1, 0, 0.05], dtype=torch.float32).repeat(8, 1)
    absolute, _ = policy.experts["base"].processor.postprocess(ident, w, 10.0)
    np.testing.assert_allclose(absolute[:, :6], np.tile(current_pose(w), (8, 1)), atol=1e-6)
    with pytest.raises(DataError, match="robot0_eef_pos: 2 frames"):
        policy.step({**w, "robot0_eef_pos": w["robot0_eef_pos"][:2]}, 11.0)
    with pytest.raises(DataError, match="missing key"):
        policy.step({k: v for k, v in w.items() if k != "scene_state"}, 11.0)


def collated_batch(rng, cfg, scene_dim, B=4):
    H = cfg.window.action_horizon
    pad = np.zeros((B, H), dtype=bool)
    pad[0, -3:] = True
    return {
        "state": torch.randn(B, 3, 16), "scene": torch.randn(B, 3, scene_dim),
        "action": torch.rand(B, H, 10) * 2 - 1, "action_is_pad": torch.as_tensor(pad),
        "support_label": torch.zeros(B, H), "privileged": torch.randn(B, 9),
    }


def test_compute_loss_base_latent_and_parameter_groups(kit):
    cfg = kit.tiny_cfg()
    policy = BridgePolicy(cfg)
    batch = collated_batch(np.random.default_rng(0), cfg, kit.SCENE_DIM)
    z = policy.base_latent(batch)
    assert z.shape == (4, 2 * 32)
    enc_ids = {id(p) for p in policy.encoder.parameters()}
    base, support = policy.experts["base"], policy.experts["support"]
    assert not enc_ids & {id(p) for p in base.parameters()}  # references, not owned
    loss = base.compute_loss(batch)
    assert loss.ndim == 0 and loss.item() > 0
    loss.backward()
    assert all(p.grad is not None for p in base.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.encoder.parameters())
    # stage 2: frozen encoder + base, support trains through phi_b(Z) without touching them
    policy.zero_grad(set_to_none=True)
    policy.encoder.requires_grad_(False)
    base.requires_grad_(False)
    support.compute_loss(batch).backward()
    assert all(p.grad is None for p in list(policy.encoder.parameters()) + list(base.parameters()))
    assert all(p.grad is not None for p in support.parameters())


def test_checkpoint_round_trip_gives_identical_actions(tmp_path, kit):
    policy = BridgePolicy(kit.tiny_cfg())
    with torch.no_grad():
        policy.router.head.bias.fill_(3.0)
    rng = np.random.default_rng(3)
    windows = [kit.make_window(rng) for _ in range(5)]
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    assert sorted(p.name for p in ckpt.iterdir()) == [
        "config.json", "encoder.safetensors", "expert_base.safetensors", "expert_support.safetensors",
        "normalizer_base.json", "normalizer_support.json", "processor_base.json", "processor_support.json",
        "router.safetensors"]
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["config"]["support"]["gains"]["stiffness"] == policy.experts["support"].gains.stiffness
    loaded = BridgePolicy.from_pretrained(ckpt)
    for p in (policy, loaded):
        p.reset(seed=7)
    outs = [[p.step(w, 0.1 * i) for i, w in enumerate(windows)] for p in (policy, loaded)]
    for a, b in zip(*outs):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.gate, b.gate)
        assert a.expert == b.expert
    assert outs[0][-1].expert == "support"  # the run crossed the switch
    # overwrite in place is atomic and loadable; a missing file is a one-line error
    policy.save_pretrained(ckpt)
    (ckpt / "router.safetensors").unlink()
    with pytest.raises(BridgeError, match="missing router.safetensors"):
        BridgePolicy.from_pretrained(ckpt)
    with pytest.raises(BridgeError, match="no config.json"):
        BridgePolicy.from_pretrained(tmp_path)


def test_single_expert_baseline_and_stages_through_the_same_api(tmp_path, kit):
    base_only = BridgePolicy(kit.tiny_cfg(support=False, router=False))
    ckpt = base_only.save_pretrained(tmp_path / "teleop")
    loaded = BridgePolicy.from_pretrained(ckpt)
    assert list(loaded.experts) == ["base"] and loaded.router is None
    rng = np.random.default_rng(4)
    w = kit.make_window(rng)
    for p in (base_only, loaded):
        p.reset(seed=0)
    np.testing.assert_array_equal(base_only.step(w, 0).actions, loaded.step(w, 0).actions)
    # stage 2 and 3 grow a loaded base policy
    loaded.add_support(ExpertConfig(adapter=AdapterConfig(n_tokens=2, n_blocks=1, n_heads=4),
                                    head=HeadConfig(down_dims=[8, 16], num_inference_steps=4), target="desired"))
    loaded.add_router(RouterConfig(dim=16, hidden=16))
    again = BridgePolicy.from_pretrained(loaded.save_pretrained(tmp_path / "bridge"))
    assert set(again.experts) == {"base", "support"} and again.router is not None


@pytest.mark.parametrize("reads", ["latent", "raw"])
def test_rgb_policy_with_tiny_dinov2_and_support_reading_modes(reads, tmp_path, kit):
    cfg = kit.tiny_cfg(mode="rgb", reads=reads)
    policy = BridgePolicy(cfg)
    assert policy.encoder.vision.n_tokens() == 16
    rng = np.random.default_rng(5)
    force_gate(policy, 10.0)
    policy.reset(seed=0)
    outs = [policy.step(kit.make_window(rng, mode="rgb"), t) for t in (0.0, 0.3)]
    assert [o.expert for o in outs] == ["base", "support"]
    batch = {"state": torch.randn(2, 3, 16), "image": torch.rand(2, 1, 3, 56, 56),
             "action": torch.rand(2, 8, 10), "action_is_pad": torch.zeros(2, 8, dtype=torch.bool)}
    assert policy.base_latent(batch).shape == (2, 64)
    assert policy.experts["support"].compute_loss(batch).ndim == 0
    loaded = BridgePolicy.from_pretrained(policy.save_pretrained(tmp_path / "rgb"))
    w = kit.make_window(rng, mode="rgb")
    for p in (policy, loaded):
        p.reset(seed=1)
    np.testing.assert_array_equal(policy.step(w, 0).actions, loaded.step(w, 0).actions)


def test_bf16_inference_is_close_to_fp32(kit):
    torch.manual_seed(0)
    policy = BridgePolicy(kit.tiny_cfg(support=False, router=False))
    w = kit.make_window(np.random.default_rng(6))
    policy.reset(seed=0)
    ref = policy.step(w, 0.0).actions
    policy.set_inference("bf16")
    policy.reset(seed=0)
    low = policy.step(w, 0.0).actions
    # bf16 rounding compounds over 16 DDIM steps: close on average, bounded at worst
    scale = max(1.0, np.abs(ref).max())
    assert np.abs(low - ref).mean() < 0.02 * scale
    assert np.abs(low - ref).max() < 0.10 * scale
    policy.set_inference("fp32")
    policy.reset(seed=0)
    np.testing.assert_array_equal(policy.step(w, 0.0).actions, ref)


def test_from_pretrained_accepts_a_training_output_folder(kit, tmp_path):
    torch.manual_seed(0)
    policy = BridgePolicy(kit.tiny_cfg(support=False, router=False))
    policy.save_pretrained(tmp_path / "run" / "policy")
    w = kit.make_window(np.random.default_rng(0))
    loaded = BridgePolicy.from_pretrained(tmp_path / "run")
    for p in (policy, loaded):
        p.reset(seed=3)
    np.testing.assert_array_equal(policy.step(w, 0.0).actions, loaded.step(w, 0.0).actions)
    with pytest.raises(BridgeError, match="no config.json"):
        BridgePolicy.from_pretrained(tmp_path)


def test_processor_is_saved_with_declared_steps_and_read_back(kit, tmp_path):
    policy = BridgePolicy(kit.tiny_cfg(mode="rgb", support=False, router=False))
    proc = policy.experts["base"].processor
    assert proc.steps == ["check_window", "state_features", "image", "normalize", "to_batch",
                          "unnormalize", "relative_to_absolute", "timestamps"]
    ckpt = policy.save_pretrained(tmp_path / "p")
    saved = json.loads((ckpt / "processor_base.json").read_text())
    assert [s["step"] for s in saved["preprocess"]] == proc.steps[:5] and saved["normalizer"] == "normalizer_base.json"
    # a declared image step is what the loaded policy runs: resize to 28 px before the encoder
    saved["preprocess"][2]["size"] = 28
    (ckpt / "processor_base.json").write_text(json.dumps(saved))
    loaded = BridgePolicy.from_pretrained(ckpt)
    w = kit.make_window(np.random.default_rng(0), mode="rgb")
    assert loaded.experts["base"].processor.preprocess(w)["image"].shape == (1, 1, 3, 28, 28)
    assert policy.experts["base"].processor.preprocess(w)["image"].shape == (1, 1, 3, 48, 48)
    saved["preprocess"][2]["step"] = "colour_jitter"
    (ckpt / "processor_base.json").write_text(json.dumps(saved))
    unknown_step = r"processor_base.json: preprocess\[2\]: unknown processor step 'colour_jitter'"
    with pytest.raises(ConfigError, match=unknown_step):
        BridgePolicy.from_pretrained(ckpt)


def test_config_reads_gains_dicts_and_flat_window_fields():
    d = PolicyConfig().to_dict()
    d["base"]["gains"] = {"profile": "high"}
    d["support"]["gains"] = {"stiffness": [500.0] * 6}
    d["action_horizon"] = 16  # a format-1 file: window fields at the top level
    del d["window"]
    cfg = PolicyConfig.from_dict(d)
    assert cfg.base.gains.stiffness == [4000.0] * 3 + [120.0] * 3
    assert cfg.support.gains.stiffness == [500.0] * 6 and len(cfg.support.gains.damping) == 6
    assert cfg.window == WindowSpec(action_horizon=16)
    d["base"]["gains"] = {"profile": "squishy"}
    with pytest.raises(ConfigError, match="policy.base.gains: unknown stiffness profile 'squishy'"):
        PolicyConfig.from_dict(d)


def test_forks_share_networks_not_episode_state(kit):
    policy = BridgePolicy(kit.tiny_cfg())
    force_gate(policy, 10.0)
    a, b = policy.fork(), policy.fork()
    assert a.experts["base"].head is policy.experts["base"].head and a.switching is not b.switching
    rng = np.random.default_rng(0)
    for t in (0.0, 0.1, 0.2, 0.3):
        a.step(kit.make_window(rng), t)
    assert a.switching.active == "support" and b.switching.active == "base"


def test_one_window_check_names_the_key_and_the_shape(kit):
    policy = BridgePolicy(kit.tiny_cfg(support=False, router=False))
    keys = policy.cfg.observation_keys()
    assert keys["scene_state"] == [3, kit.SCENE_DIM] and keys["robot0_demo_start_pose"] == [6]
    w = kit.make_window(np.random.default_rng(0))
    with pytest.raises(DataError, match=r"key=scene_state: shape \(3, 4\), the policy needs \(3, 6\)"):
        policy.step({**w, "scene_state": w["scene_state"][:, :4]}, 0.0)
    with pytest.raises(DataError, match="key=robot0_gripper_width: non-finite"):
        policy.step({**w, "robot0_gripper_width": np.full((3, 1), np.nan)}, 0.0)
    with pytest.raises(DataError, match="missing key.*robot0_demo_start_pose"):
        policy.step({k: v for k, v in w.items() if k != "robot0_demo_start_pose"}, 0.0)
    d = policy.cfg.to_dict()
    d["window"]["action_step"] = 0
    with pytest.raises(ConfigError, match="policy.window: window.action_step must be >= 1"):
        PolicyConfig.from_dict(d)


def test_call_at_decision_names_when_a_pending_switch_is_decided(kit):
    """With switching.call_at_decision, the output of a call that starts the debounce says when it
    ends (so the loop asks again then); once switched, and without the option, it says nothing."""
    rng = np.random.default_rng(2)
    for on in (True, False):
        cfg = kit.tiny_cfg()
        cfg.switching.call_at_decision = on
        policy = BridgePolicy(cfg)
        force_gate(policy, 10.0)
        policy.reset(seed=0)
        first = policy.step(kit.make_window(rng, shift=0.0), 1.0)
        assert first.expert == "base"
        assert first.decide_by == (pytest.approx(1.0 + cfg.switching.debounce_s) if on else None)
        second = policy.step(kit.make_window(rng, shift=0.3), 1.0 + cfg.switching.debounce_s)
        assert second.switched and second.expert == "support" and second.decide_by is None
