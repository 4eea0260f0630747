"""Tiny policy configs and observation windows shared by the policy tests (fixture ``kit``)."""

import types

import numpy as np
import pytest

from bridge.control.gains import profile
from bridge.data.schema import START_POSE, WindowSpec
from bridge.policy import AdapterConfig, EncoderConfig, ExpertConfig, HeadConfig, PolicyConfig, RouterConfig

SCENE_DIM = 6
TINY_DINO = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14)


def tiny_cfg(mode="lowdim", support=True, router=True, reads="latent", latency_steps=0.0, **kw) -> PolicyConfig:
    enc = EncoderConfig(dim=32, weights=None, n_heads=4, n_queries=4, perceiver_blocks=1,
                        scene_dim=SCENE_DIM if mode == "lowdim" else 0, image_size=56, dino_overrides=TINY_DINO)
    adapter = AdapterConfig(n_tokens=2, n_blocks=1, n_heads=4)
    head = dict(down_dims=[16, 32], num_inference_steps=4)
    cfg = PolicyConfig(
        mode=mode, window=WindowSpec(action_horizon=8, latency_steps=latency_steps), encoder=enc,
        base=ExpertConfig(adapter=adapter, head=HeadConfig(**head), gains=profile("low")),
        support=ExpertConfig(adapter=adapter, head=HeadConfig(down_dims=[8, 16], num_inference_steps=4),
                             gains=profile("high"), target="desired", reads=reads) if support else None,
        router=RouterConfig(dim=16, hidden=16) if router else None,
        **kw,
    )
    return cfg.validate()


def make_window(rng, mode="lowdim", start=None, shift=0.0):
    w = {
        "robot0_eef_pos": rng.normal(size=(3, 3)) * 0.01 + np.array([0.4 + shift, 0.0, 0.3]),
        "robot0_eef_rot_axis_angle": rng.normal(size=(3, 3)) * 0.05 + np.array([np.pi, 0, 0]),
        "robot0_gripper_width": np.full((3, 1), 0.05),
        START_POSE: np.array([0.3, 0.0, 0.4, np.pi, 0.0, 0.0]) if start is None else start,
    }
    if mode == "lowdim":
        w["scene_state"] = rng.normal(size=(3, SCENE_DIM))
    else:
        w["camera0_rgb"] = rng.integers(0, 255, size=(1, 48, 48, 3), dtype=np.uint8)
    return w


@pytest.fixture
def kit():
    return types.SimpleNamespace(SCENE_DIM=SCENE_DIM, TINY_DINO=TINY_DINO, tiny_cfg=tiny_cfg, make_window=make_window)
