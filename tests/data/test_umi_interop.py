"""A dataset written the way UMI's pipeline writes it validates clean and trains unchanged.

UMI's ``07_generate_replay_buffer.py`` stores the EE pose and gripper as float32 but the demo
start/end poses as float64 (``np.empty_like`` of a float64 pose), rotation vectors from SciPy (whose
pi-rotations exceed pi once cast to float32), JpegXl images in a zip store, and no metadata of ours.
"""

import math

import numpy as np
import pytest
import zarr

from bridge.cli import main
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.validate import check, validate
from bridge.errors import DataError


@pytest.fixture(scope="module")
def umi_zip(tmp_path_factory, write_umi_zip):
    return write_umi_zip(tmp_path_factory.mktemp("umi") / "dataset.zarr.zip")  # tests/conftest.py


def test_umi_file_has_umi_dtypes_and_validates_clean(umi_zip, capsys):
    rb = ReplayBuffer.open(umi_zip)
    assert rb.array("robot0_demo_start_pose").dtype == np.float64
    assert rb.array("robot0_eef_pos").dtype == np.float32
    assert rb.array("camera0_rgb").compressor.codec_id == "imagecodecs_jpegxl"
    first = np.asarray(rb.array("robot0_eef_rot_axis_angle")[0], dtype=np.float64)
    assert np.linalg.norm(first) > math.pi  # the float32 pi-rotation the fixture is about
    assert validate(umi_zip) == []
    check(umi_zip)
    assert main(["data", "validate", str(umi_zip)]) == 0
    assert "problem" not in capsys.readouterr().out.lower()


def test_umi_file_trains_an_image_policy_unchanged(umi_zip, tmp_path):
    from bridge.policy import BridgePolicy
    from bridge.training import stages
    from bridge.training.config import load_config

    tiny_dino = {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 64,
                 "patch_size": 14}
    cfg = load_config("paper/base", {
        "policy": {"encoder": {"weights": None, "image_size": 28, "dim": 32, "n_heads": 2, "n_queries": 4,
                               "perceiver_blocks": 1, "dino_overrides": tiny_dino},
                   "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32], "num_inference_steps": 2}},
                   "support": {"adapter": {"n_heads": 2}}},
        "train": {"batch_size": 4, "precision": "fp32", "num_workers": 0, "epochs": 1,
                  "optim": {"warmup_steps": 1}, "logging": {"progress_bar": False}},
    })
    ckpt = stages.train_base(cfg, [str(umi_zip)], tmp_path / "base", steps=3)
    policy = BridgePolicy.from_pretrained(ckpt)
    ep = ReplayBuffer.open(umi_zip).get_episode(0)
    k = [0, 3, 6]
    window = {key: ep[key][k] for key in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")}
    window["robot0_demo_start_pose"] = ep["robot0_demo_start_pose"][0]
    window["camera0_rgb"] = ep["camera0_rgb"][[6]]
    out = policy.step(window, 0.2)
    assert out.actions.shape == (policy.cfg.window.action_horizon, 7) and np.isfinite(out.actions).all()


def test_umi_file_samples_with_images_resized(umi_zip):
    ds = SequenceDataset([str(umi_zip)], SamplerConfig(image_size=28, jitter=None))
    sample = ds[0]
    assert sample["image"].shape == (1, 3, 28, 28)
    assert np.isfinite(sample["state"]).all() and np.isfinite(sample["action"]).all()


def test_an_empty_buffer_is_one_line_error(tmp_path, capsys):
    path = tmp_path / "empty.zarr"
    root = zarr.open_group(str(path), mode="w")
    root.require_group("data")
    root.require_group("meta").zeros("episode_ends", shape=(0,), dtype=np.int64)
    problems = validate(path)
    assert [p.message for p in problems] == ["buffer has no episodes"]
    assert main(["data", "validate", str(path)]) == 2
    out = capsys.readouterr()
    assert "buffer has no episodes" in out.out + out.err and "Traceback" not in out.out + out.err
    with pytest.raises(DataError, match="buffer has no episodes"):
        SequenceDataset([str(path)], SamplerConfig())
