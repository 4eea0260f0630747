"""An rgb stage gives its expert the sampler's image preprocessing: the checkpoint resizes and masks
like training did (without the mask file), and stage 2 keeps the base's while adding the support's."""

import json
import warnings

import numpy as np
import pytest
import torch

from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.schema import RGB, START_POSE
from bridge.data.synthetic import make_buffer
from bridge.policy import BridgePolicy
from bridge.training import stages
from bridge.training.config import load_config

TINY_DINO = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14)


def rgb_overrides(mask_path, image_size=28):
    enc = {"dim": 32, "n_heads": 2, "weights": None, "image_size": 28, "dino_overrides": TINY_DINO,
           "scene_dim": 0}
    expert = {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32], "num_inference_steps": 2}}
    return {"policy": {"mode": "rgb", "encoder": enc, "base": expert, "support": expert},
            "sampler": {"image_size": image_size, "mask_path": None if mask_path is None else str(mask_path)},
            "train": {"batch_size": 8, "logging": {"progress_bar": False}}}


@pytest.fixture(scope="module")
def rgb_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("rgb")
    base = make_buffer(d / "base.zarr", 2, [20, 20], image_size=32, seed=0)
    support = make_buffer(d / "support.zarr", 2, [16, 16], image_size=32, source="teleop", role="support", seed=9)
    mask = d / "gripper.json"
    mask.write_text(json.dumps({"polygons": [[[0.0, 0.6], [0.5, 0.6], [0.5, 1.0], [0.0, 1.0]]]}))
    return {"base": base, "support": support, "mask": mask, "dir": d}


def test_rgb_stages_save_and_apply_the_sampler_image_settings(rgb_data, tmp_path):
    cfg = load_config("cpu/base", rgb_overrides(rgb_data["mask"]))
    ckpt = stages.train_base(cfg, [rgb_data["base"]], tmp_path / "base", steps=1)
    train_val = stages._dataset(cfg, [rgb_data["base"]], "observed", train=False)  # the training sampler
    saved_mask = rgb_data["dir"] / "gripper.saved.json"
    rgb_data["mask"].rename(saved_mask)  # the training machine's file is gone at run time
    try:
        policy = BridgePolicy.from_pretrained(ckpt)
        image = policy.experts["base"].processor.image_step
        assert image.size == 28 and image.mask is not None
        ep = ReplayBuffer.open(rgb_data["base"]).get_episode(1)
        sample = next(train_val[i] for i in range(len(train_val)) if int(train_val[i]["episode_index"]) == 1)
        t = int(sample["frame_index"])
        idx = np.maximum(t - np.arange(policy.cfg.window.state_horizon - 1, -1, -1) * policy.cfg.window.state_step, 0)
        window = {k: ep[k][idx] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")}
        window[START_POSE] = np.concatenate([ep["robot0_eef_pos"][0], ep["robot0_eef_rot_axis_angle"][0]])
        window[RGB] = ep[RGB][[t]]
        got = policy.experts["base"].processor.preprocess(window)["image"][0]
        torch.testing.assert_close(got, sample["image"], atol=1e-6, rtol=0)
        assert (got[..., 17:, :14] == 0).all() and got[..., :14, :].max() > 0.1

        # stage 2 from that base: the support expert gets its own sampler's settings, the base keeps its
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            s = stages.train_support(load_config("cpu/support", rgb_overrides(saved_mask)), ckpt,
                                     [rgb_data["support"]], tmp_path / "support", steps=1)
        both = BridgePolicy.from_pretrained(s)
        assert both.experts["base"].processor.image_step.same_settings(image)
        assert both.experts["support"].processor.image_step.same_settings(image)
        assert sorted(p.name for p in s.glob("mask_*")) == ["mask_base.png", "mask_support.png"]
        # stage 2 without the base's mask warns: the shared encoder would read other images than it trained on
        with pytest.warns(UserWarning, match="preprocessed otherwise"):
            stages.train_support(load_config("cpu/support", rgb_overrides(None)), ckpt, [rgb_data["support"]],
                                 tmp_path / "support_nomask", steps=1)
    finally:
        saved_mask.rename(rgb_data["mask"])
