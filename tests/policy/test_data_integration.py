"""The policy against the real data layer: the features it computes at run time are the sampler's."""

import numpy as np
import torch
from torch.utils.data import DataLoader

from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.schema import START_POSE
from bridge.data.synthetic import make_buffer
from bridge.policy import BridgePolicy

torch.set_num_threads(1)


def window_from_episode(ep, t, cfg):
    """What the runtime's history gives the policy at frame t (oldest first, clamped at the start)."""
    spec = cfg.window
    idx = np.maximum(t - np.arange(spec.state_horizon - 1, -1, -1) * spec.state_step, 0)
    w = {k: ep[k][idx] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width", "scene_state")}
    w[START_POSE] = np.concatenate([ep["robot0_eef_pos"][0], ep["robot0_eef_rot_axis_angle"][0]])
    return w


def test_runtime_features_match_the_sampler_and_actions_invert(tmp_path, kit):
    path = make_buffer(tmp_path / "demos.zarr", n_episodes=2, lengths=[50, 40], scene_dim=kit.SCENE_DIM,
                       source="teleop")
    cfg = kit.tiny_cfg(support=False, router=False)
    ds = SequenceDataset(path, SamplerConfig(window=cfg.window, jitter=None), target="observed")
    policy = BridgePolicy(cfg, {"base": ds.normalizer})
    processor = policy.experts["base"].processor
    rb = ReplayBuffer.open(path)
    for idx in (0, 5, 17, 49, 60):
        sample = ds[idx]
        e, t = int(sample["episode_index"]), int(sample["frame_index"])
        ep = rb.get_episode(e)
        window = window_from_episode(ep, t, cfg)
        batch = processor.preprocess(window)
        torch.testing.assert_close(batch["state"][0], sample["state"], atol=1e-5, rtol=0)
        torch.testing.assert_close(batch["scene"][0], sample["scene"], atol=1e-5, rtol=0)
        # the sample's target chunk, mapped back to absolute poses, is the episode's future
        absolute, _ = processor.postprocess(sample["action"], window, t / 30)
        steps = t + np.arange(cfg.window.action_horizon) * cfg.window.action_step
        frames = np.minimum(steps, len(ep["robot0_eef_pos"]) - 1)
        np.testing.assert_allclose(absolute[:, :3], ep["robot0_eef_pos"][frames], atol=1e-5)
        np.testing.assert_allclose(absolute[:, 6], ep["robot0_gripper_width"][frames, 0], atol=1e-5)
    # a default-collated batch trains the expert
    batch = next(iter(DataLoader(ds, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))))
    loss = policy.experts["base"].compute_loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.base_latent(batch).shape == (8, 64)
    # and the live step runs on the same window format
    policy.reset(seed=0)
    out = policy.step(window_from_episode(rb.get_episode(0), 20, cfg), 20 / 30)
    assert out.actions.shape == (cfg.window.action_horizon, 7) and np.isfinite(out.actions).all()
