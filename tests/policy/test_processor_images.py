"""The image step of the policy processor is the training sampler's: one frame gives the encoder the
same tensor in training and in ``policy.step``, and the gripper mask travels with the checkpoint."""

import json

import numpy as np
import pytest
import torch

from bridge.data.images import ImageMask, JitterConfig
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.schema import RGB, START_POSE, WindowSpec
from bridge.data.synthetic import make_buffer
from bridge.errors import ConfigError
from bridge.policy import BridgePolicy
from bridge.policy.processor import ExpertProcessor

torch.set_num_threads(1)

BOTTOM_LEFT = [[0.0, 0.55], [0.6, 0.55], [0.6, 1.0], [0.0, 1.0]]  # the gripper body, normalised (x, y)


def write_mask(folder, kind):
    """The same kind of gripper mask in each format the sampler reads (not at the image's resolution)."""
    if kind == "json":
        path = folder / "gripper.json"
        path.write_text(json.dumps({"polygons": [BOTTOM_LEFT], "size": [40, 40]}))
        return path
    mask = np.zeros((64, 48), dtype=bool)
    mask[36:, :29] = True
    if kind == "npy":
        path = folder / "gripper.npy"
        np.save(path, mask)
        return path
    import imagecodecs

    path = folder / "gripper.png"
    path.write_bytes(imagecodecs.png_encode(mask.astype(np.uint8) * 255))
    return path


def window_from_episode(ep, t, spec: WindowSpec):
    """What the runtime's history gives the policy at frame t (oldest first, clamped at the start)."""
    sidx = np.maximum(t - np.arange(spec.state_horizon - 1, -1, -1) * spec.state_step, 0)
    iidx = np.maximum(t - np.arange(spec.image_horizon - 1, -1, -1) * spec.image_step, 0)
    w = {k: ep[k][sidx] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")}
    w[START_POSE] = np.concatenate([ep["robot0_eef_pos"][0], ep["robot0_eef_rot_axis_angle"][0]])
    w[RGB] = ep[RGB][iidx]
    return w


def encoder_input(policy, window, t):
    """The image tensor ``policy.step`` hands the encoder (batch of one)."""
    seen = []
    hook = policy.encoder.register_forward_pre_hook(lambda mod, args: seen.append(args[0]["image"].clone()))
    try:
        policy.reset(seed=0)
        policy.step(window, t)
    finally:
        hook.remove()
    assert len(seen) == 1
    return seen[0][0]


@pytest.fixture
def rgb_cfg(kit):
    return lambda: kit.tiny_cfg(mode="rgb", support=False, router=False)


@pytest.mark.parametrize("kind", ["json", "npy", "png"])
def test_one_frame_gives_the_encoder_the_training_input(tmp_path, rgb_cfg, kind):
    path = make_buffer(tmp_path / "img.zarr", n_episodes=2, lengths=[14, 12], image_size=32)
    mask_file = write_mask(tmp_path, kind)
    cfg = rgb_cfg()
    scfg = SamplerConfig.from_policy(cfg, image_size=28, jitter=JitterConfig(), mask_path=str(mask_file))
    ds = SequenceDataset(path, scfg, train=False)  # the sampler as training builds it, without the jitter draw
    proc = ExpertProcessor.for_policy(cfg, ds.normalizer, transform=ds.image_transform)
    ckpt = BridgePolicy(cfg, processors={"base": proc}).save_pretrained(tmp_path / "policy")
    mask_file.unlink()  # the checkpoint must not need the training machine's file
    loaded = BridgePolicy.from_pretrained(ckpt)
    saved = json.loads((ckpt / "processor_base.json").read_text())
    assert {"step": "image", "size": 28, "mask": "mask_base.png"} in saved["preprocess"]
    rb = ReplayBuffer.open(path)
    bare = ExpertProcessor.for_policy(cfg, ds.normalizer, image_size=28)  # resize, no mask
    for idx in (0, 7, 19):
        sample = ds[idx]
        e, t = int(sample["episode_index"]), int(sample["frame_index"])
        window = window_from_episode(rb.get_episode(e), t, cfg.window)
        got = encoder_input(loaded, window, t / 30)
        assert got.shape == sample["image"].shape == (1, 3, 28, 28)
        torch.testing.assert_close(got, sample["image"], atol=1e-6, rtol=0)
        torch.testing.assert_close(loaded.experts["base"].processor.preprocess(window)["state"][0], sample["state"],
                                   atol=1e-5, rtol=0)
        # the mask is what makes them equal: blacked-out pixels the bare resize keeps
        unmasked = bare.preprocess(window)["image"][0]
        masked = sample["image"] == 0
        assert masked[..., 16:, :16].all() and (unmasked[masked] > 0).any()


def test_multi_frame_window_and_float_frames_match_the_sampler(tmp_path, kit):
    path = make_buffer(tmp_path / "img.zarr", n_episodes=1, lengths=[16], image_size=32)
    mask_file = write_mask(tmp_path, "npy")
    cfg = kit.tiny_cfg(mode="rgb", support=False, router=False)
    cfg.window = WindowSpec(action_horizon=8, image_horizon=2, image_step=2)
    ds = SequenceDataset(path, SamplerConfig.from_policy(cfg, image_size=24, mask_path=str(mask_file)), train=False)
    proc = ExpertProcessor.for_policy(cfg, ds.normalizer, transform=ds.image_transform)
    ep = ReplayBuffer.open(path).get_episode(0)
    sample = ds[9]
    window = window_from_episode(ep, int(sample["frame_index"]), cfg.window)
    torch.testing.assert_close(proc.preprocess(window)["image"][0], sample["image"], atol=1e-6, rtol=0)
    # frames already scaled to [0, 1] (not resized here) go through the same mask
    window[RGB] = window[RGB].astype(np.float32) / 255.0
    flat = ExpertProcessor.for_policy(cfg, ds.normalizer, mask_path=mask_file).preprocess(window)["image"][0]
    keep = ImageMask.from_file(mask_file).at((32, 32))
    expected = torch.as_tensor(window[RGB]).permute(0, 3, 1, 2) * keep
    torch.testing.assert_close(flat, expected, atol=1e-6, rtol=0)


def test_processor_files_without_a_saved_mask_load_as_before(tmp_path, rgb_cfg, kit):
    cfg = rgb_cfg()
    ckpt = BridgePolicy(cfg).save_pretrained(tmp_path / "p")
    f = ckpt / "processor_base.json"
    saved = json.loads(f.read_text())
    assert {"step": "image", "size": None, "mask": None} in saved["preprocess"]
    assert not list(ckpt.glob("mask_*"))
    w = kit.make_window(np.random.default_rng(1), mode="rgb")
    # a file of the format before masks were copied: the image step with mask_path
    saved["preprocess"][2] = {"step": "image", "size": None, "mask_path": None}
    f.write_text(json.dumps(saved))
    img = BridgePolicy.from_pretrained(ckpt).experts["base"].processor.preprocess(w)["image"][0]
    torch.testing.assert_close(img, torch.as_tensor(w[RGB]).permute(0, 3, 1, 2) / 255.0, atol=1e-6, rtol=0)
    mask_file = write_mask(tmp_path, "npy")
    saved["preprocess"][2]["mask_path"] = str(mask_file)
    f.write_text(json.dumps(saved))
    img = BridgePolicy.from_pretrained(ckpt).experts["base"].processor.preprocess(w)["image"][0]
    assert (img[:, :, 40:, :20] == 0).all() and img[:, :, :20, :].max() > 0.5


def test_a_masked_checkpoint_saved_again_keeps_its_mask(tmp_path, rgb_cfg, kit):
    """Stages 2 and 3 load the base checkpoint and save it again: the mask comes from memory."""
    cfg = rgb_cfg()
    mask_file = write_mask(tmp_path, "png")
    proc = ExpertProcessor.for_policy(cfg, None, image_size=28, mask_path=mask_file)
    first = BridgePolicy(cfg, processors={"base": proc}).save_pretrained(tmp_path / "a")
    again = BridgePolicy.from_pretrained(first).save_pretrained(tmp_path / "b")
    import shutil

    shutil.rmtree(first)
    w = kit.make_window(np.random.default_rng(2), mode="rgb")
    reloaded = BridgePolicy.from_pretrained(again).experts["base"].processor
    torch.testing.assert_close(reloaded.preprocess(w)["image"], proc.preprocess(w)["image"], atol=0, rtol=0)
    assert reloaded.image_step.same_settings(proc.image_step)
    np.testing.assert_array_equal(reloaded.image_step.mask.mask, ImageMask.from_file(mask_file).mask)


def test_bad_saved_masks_name_the_processor_file(tmp_path, rgb_cfg):
    cfg = rgb_cfg()
    proc = ExpertProcessor.for_policy(cfg, None, image_size=28, mask_path=write_mask(tmp_path, "json"))
    ckpt = BridgePolicy(cfg, processors={"base": proc}).save_pretrained(tmp_path / "p")
    (ckpt / "mask_base.png").unlink()
    with pytest.raises(ConfigError, match=r"processor_base.json: preprocess\[2\]: step 'image': .*mask_base.png"):
        BridgePolicy.from_pretrained(ckpt)
    f = ckpt / "processor_base.json"
    saved = json.loads(f.read_text())
    saved["preprocess"][2]["mask"] = "/elsewhere/mask.png"
    f.write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="must be a file name inside the checkpoint folder"):
        BridgePolicy.from_pretrained(ckpt)


def test_a_step_preprocesses_the_images_once_whichever_expert_is_active(kit, monkeypatch):
    """The support expert's conditioning reuses the shared encoder's output: its state only."""
    from bridge.policy import BridgePolicy
    from bridge.policy import processor as proc

    torch.manual_seed(0)
    policy = BridgePolicy(kit.tiny_cfg(mode="rgb"))
    policy.cfg.switching.debounce_s = 0.0
    calls = []
    real = proc.ImageInput.__call__
    monkeypatch.setattr(proc.ImageInput, "__call__", lambda self, data: calls.append(1) or real(self, data))
    monkeypatch.setattr(policy, "gate", lambda z: torch.ones(z.shape[0], policy.cfg.window.action_horizon))
    policy.reset(seed=0)
    out = policy.step(kit.make_window(np.random.default_rng(0), mode="rgb"), 0.0)
    assert out.expert == "support" and len(calls) == 1
