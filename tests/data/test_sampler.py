"""Sequence sampler: index arithmetic, padding masks, down-sampling, latency, targets, splits."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from bridge.data import features, schema
from bridge.data.normalizer import Normalizer
from bridge.data.replay_buffer import ReplayBuffer
from bridge.data.sampler import SamplerConfig, SequenceDataset
from bridge.data.schema import EpisodeMeta, WindowSpec
from bridge.data.synthetic import make_buffer, make_episode
from bridge.errors import DataError

RAW = Normalizer.identity({"state": 16, "action": 10, "scene": 6})


def ramp_episode(T, x0=0.0, gap=0.0, teleop=False):
    """x = x0 + 0.01 * frame, no rotation: relative actions are readable by eye."""
    pos = np.zeros((T, 3), np.float32)
    pos[:, 0] = x0 + 0.01 * np.arange(T)
    data = {
        "robot0_eef_pos": pos,
        "robot0_eef_rot_axis_angle": np.zeros((T, 3), np.float32),
        "robot0_gripper_width": np.full((T, 1), 0.05, np.float32),
        "support_label": (np.arange(T) >= T // 2).astype(np.uint8),
    }
    if teleop:
        act = np.zeros((T, 7), np.float32)
        act[:, :3] = pos
        act[:, 2] -= gap
        act[:, 6] = 0.02
        data["action"] = act
    return data, EpisodeMeta(source="teleop" if teleop else "handheld", role="support" if teleop else "base")


@pytest.fixture()
def ramps(tmp_path):
    path = tmp_path / "ramps.zarr"
    with ReplayBuffer.create(path) as rb:
        rb.add_episode(*ramp_episode(40, teleop=True, gap=0.005))
        rb.add_episode(*ramp_episode(5, x0=1.0, teleop=True, gap=0.005))  # shorter than the action horizon
        rb.add_episode(*ramp_episode(30, x0=2.0, teleop=True, gap=0.005))
    return path


def test_episode_samples_are_the_episode_frames_in_order(tmp_path):
    path = make_buffer(tmp_path / "d.zarr", n_episodes=3, lengths=[12, 7, 9])
    ds = SequenceDataset(path, episodes=[0, 2])
    for e, n in ((0, 12), (2, 9)):
        idx = ds.episode_samples(e)
        assert [int(ds[int(i)]["episode_index"]) for i in idx] == [e] * n
        assert [int(ds[int(i)]["frame_index"]) for i in idx] == list(range(n))
    assert len(ds.episode_samples(1)) == 0  # not selected


def test_sample_keys_shapes_and_collate(tmp_path):
    path = make_buffer(tmp_path / "d.zarr", n_episodes=3, lengths=[50, 40, 30], scene_dim=6, with_force=True)
    ds = SequenceDataset(path, SamplerConfig(use_force=True))
    assert len(ds) == 120 and ds.n_episodes == 3
    s = ds[7]
    want = {"state": ((3, 19), torch.float32), "scene": ((3, 6), torch.float32), "action": ((24, 10), torch.float32),
            "action_is_pad": ((24,), torch.bool), "state_is_pad": ((3,), torch.bool),
            "support_label": ((24,), torch.float32), "privileged": ((9,), torch.float32),
            "episode_index": ((), torch.int64), "frame_index": ((), torch.int64)}
    assert {k: (tuple(v.shape), v.dtype) for k, v in s.items()} == want
    batch = next(iter(DataLoader(ds, batch_size=8, shuffle=True)))
    assert batch["action"].shape == (8, 24, 10) and batch["state"].shape == (8, 3, 19)


def test_features_match_the_live_window_function(tmp_path):
    """The sampler's state equals features.state_features on the window a live policy would see."""
    path = make_buffer(tmp_path / "d.zarr", n_episodes=2, lengths=[60, 45], seed=3)
    ds = SequenceDataset(path, SamplerConfig(), normalizer=RAW)
    rb = ReplayBuffer.open(path)
    for idx in [0, 4, 17, 59, 60, 75, 104]:
        raw = ds.raw_sample(idx)
        e, t = int(ds[idx]["episode_index"]), int(ds[idx]["frame_index"])
        ep = rb.get_episode(e)
        hist = np.clip(t - np.array([6, 3, 0]), 0, None)
        window = {k: ep[k][hist] for k in ("robot0_eef_pos", "robot0_eef_rot_axis_angle", "robot0_gripper_width")}
        window[schema.START_POSE] = ep[schema.START_POSE][0]
        np.testing.assert_allclose(raw["state"], features.state_features(window), atol=1e-5)
        np.testing.assert_allclose(raw["privileged"], features.privileged_features(window), atol=1e-5)
        fut = np.minimum(t + 3 * np.arange(24), len(ep["robot0_eef_pos"]) - 1)
        pose6 = np.concatenate([ep["robot0_eef_pos"], ep["robot0_eef_rot_axis_angle"]], -1)
        expected = features.actions_to_relative(pose6[t], pose6[fut], ep["robot0_gripper_width"][fut, 0])
        np.testing.assert_allclose(raw["action"], expected, atol=1e-5)


def test_short_episode_padding_masks_and_downsampling(ramps):
    ds = SequenceDataset(ramps, SamplerConfig(), target="observed", normalizer=RAW)
    assert len(ds) == 40 + 5 + 30  # every frame is an anchor, the 5-frame segment included
    short = [i for i in range(len(ds)) if int(ds[i]["episode_index"]) == 1]
    assert len(short) == 5
    s = ds[short[0]]  # t = 0 of a 5-frame episode
    assert s["action_is_pad"].tolist() == [False, False] + [True] * 22  # frames 0, 3 real; 6.. past the end
    assert s["state_is_pad"].tolist() == [True, True, False]
    dx = s["action"][:, 0].numpy()
    np.testing.assert_allclose(dx[:2], [0.0, 0.03], atol=1e-6)  # step 3 frames = 3 cm
    np.testing.assert_allclose(dx[2:], 0.04, atol=1e-6)  # padding repeats the last frame (frame 4)
    np.testing.assert_allclose(s["state"][:, 0].numpy(), 0.0, atol=1e-6)  # padded history = first frame
    s = ds[short[4]]  # last frame: one real action, the rest padding
    assert s["action_is_pad"].tolist() == [False] + [True] * 23
    s = ds[20]  # long episode, mid: history real, down-sampled by 3
    assert not s["state_is_pad"].any()
    np.testing.assert_allclose(s["state"][:, 0].numpy(), [-0.06, -0.03, 0.0], atol=1e-6)
    np.testing.assert_allclose(s["action"][:7, 0].numpy(), 0.03 * np.arange(7), atol=1e-6)
    assert s["action_is_pad"].tolist() == [False] * 7 + [True] * 17  # frames 20..38 real, 41.. past 39
    np.testing.assert_allclose(s["support_label"][:7].numpy(), (20 + 3 * np.arange(7) >= 20).astype(float))


def test_other_steps_and_latency(ramps):
    window = WindowSpec(action_horizon=4, action_step=2, state_horizon=2, state_step=1, latency_steps=3)
    cfg = SamplerConfig(window=window)
    ds = SequenceDataset(ramps, cfg, normalizer=RAW)
    assert len(ds) == (40 - 3) + (5 - 3) + (30 - 3)  # anchors need their first action in the episode
    s = ds[10]
    np.testing.assert_allclose(s["action"][:, 0].numpy(), [0.03, 0.05, 0.07, 0.09], atol=1e-6)
    np.testing.assert_allclose(s["state"][:, 0].numpy(), [-0.01, 0.0], atol=1e-6)
    assert s["state"].shape == (2, 16)


def test_desired_vs_observed_targets(ramps, tmp_path):
    obs = SequenceDataset(ramps, SamplerConfig(), target="observed", normalizer=RAW)
    des = SequenceDataset(ramps, SamplerConfig(), target="desired", normalizer=RAW)
    a_obs, a_des = obs[10]["action"].numpy(), des[10]["action"].numpy()
    np.testing.assert_allclose(a_obs[:, 0], a_des[:, 0], atol=1e-6)
    np.testing.assert_allclose(a_obs[:, 2], 0.0, atol=1e-6)
    np.testing.assert_allclose(a_des[:, 2], -0.005, atol=1e-6)  # the desired-observed gap is kept
    np.testing.assert_allclose(a_obs[:, 9], 0.05, atol=1e-6)
    np.testing.assert_allclose(a_des[:, 9], 0.02, atol=1e-6)  # commanded gripper
    np.testing.assert_array_equal(obs[10]["state"].numpy(), des[10]["state"].numpy())  # inputs stay observed
    # handheld data has no desired actions: 'desired' refuses, 'auto' falls back per episode
    mixed = tmp_path / "mixed.zarr"
    with ReplayBuffer.create(mixed) as rb:
        rb.add_episode(*ramp_episode(20, teleop=True, gap=0.01))
        rb.add_episode(*ramp_episode(20))
    with pytest.raises(DataError, match="key=action, episode=1: target='desired'"):
        SequenceDataset(mixed, SamplerConfig(), target="desired")
    auto = SequenceDataset(mixed, SamplerConfig(), target="auto", normalizer=RAW)
    assert np.allclose(auto[5]["action"][:, 2].numpy(), -0.01) and np.allclose(auto[25]["action"][:, 2].numpy(), 0.0)


def test_normalised_outputs_and_split(tmp_path):
    path = make_buffer(tmp_path / "d.zarr", n_episodes=10, lengths=[30 + 3 * i for i in range(10)])
    ds = SequenceDataset(path, SamplerConfig())
    acts = torch.stack([ds[i]["action"] for i in range(0, len(ds), 7)])
    assert acts[..., [0, 1, 2, 9]].abs().max() <= 1.0 + 1e-5
    assert acts[..., [0, 1, 2]].abs().max() > 0.9  # the range is used
    raw = SequenceDataset(path, SamplerConfig(), normalizer=RAW)
    raw_acts = torch.stack([raw[i]["action"] for i in range(0, len(ds), 7)])
    np.testing.assert_allclose(acts[..., 3:9].numpy(), raw_acts[..., 3:9].numpy())
    train, val = ds.split(0.2, seed=1)
    assert len(val.episodes) == 2 and len(train.episodes) == 8
    assert set(train.episodes) | set(val.episodes) == set(range(10)) and not set(train.episodes) & set(val.episodes)
    assert train.normalizer is ds.normalizer and val.train is False and train.train is True
    assert len(train) + len(val) == len(ds)
    assert ds.split(0.2, seed=1)[1].episodes.tolist() == val.episodes.tolist()
    assert len({tuple(ds.split(0.2, seed=k)[1].episodes.tolist()) for k in range(6)}) > 1  # the seed matters
    assert {int(val[i]["episode_index"]) for i in range(len(val))} == set(val.episodes.tolist())


def test_invalid_dataset_fails_before_training(tmp_path):
    import zarr

    path = make_buffer(tmp_path / "bad.zarr", n_episodes=2, lengths=[20, 20])
    arr = zarr.open_group(str(path), mode="r+")["data"]["robot0_eef_pos"]
    a = arr[:]
    a[25, 1] = np.nan
    arr[:] = a
    with pytest.raises(DataError, match=r"bad.zarr: key=robot0_eef_pos, episode=1, frame=5: NaN or Inf"):
        SequenceDataset(path, SamplerConfig())


def test_support_label_unknown_is_minus_one(tmp_path):
    path = tmp_path / "u.zarr"
    d, m = make_episode(20)
    d.pop("support_label")
    with ReplayBuffer.create(path) as rb:
        rb.add_episode(d, m)
    assert (SequenceDataset(path, SamplerConfig())[3]["support_label"] == -1).all()


def test_images_lazy_workers_jitter_and_mask(tmp_path):
    path = make_buffer(tmp_path / "img.zarr", n_episodes=2, lengths=[12, 10], image_size=32)
    mask = tmp_path / "mask.json"
    mask.write_text('{"polygons": [[[0.0, 0.5], [1.0, 0.5], [1.0, 1.0], [0.0, 1.0]]]}')  # bottom half
    cfg = SamplerConfig(window=WindowSpec(image_horizon=2), image_size=24, mask_path=str(mask))
    ds = SequenceDataset(path, cfg)
    img = ds[5]["image"]
    assert img.shape == (2, 3, 24, 24) and img.dtype == torch.float32
    assert 0.0 <= img.min() and img.max() <= 1.0
    assert (img[:, :, 12:, :] == 0).all() and img[:, :, :12, :].max() > 0.1
    evald = SequenceDataset(path, cfg, train=False, normalizer=ds.normalizer)
    torch.manual_seed(0)
    trains = [ds[5]["image"] for _ in range(5)]
    assert all(torch.equal(evald[5]["image"], evald[5]["image"]) for _ in range(2))  # eval: resize only
    assert any(not torch.allclose(t, evald[5]["image"]) for t in trains)  # train: jittered (p = 0.9)
    assert max((t - evald[5]["image"]).abs().max() for t in trains) < 0.35  # ...by small amounts
    # decoding in DataLoader workers: each opens the zarr itself
    batch = next(iter(DataLoader(ds, batch_size=4, num_workers=1)))
    assert batch["image"].shape == (4, 2, 3, 24, 24)
    frames = ReplayBuffer.open(path).get_episode(0)["camera0_rgb"]
    eval_ds = SequenceDataset(path, SamplerConfig(window=WindowSpec(image_horizon=1)), train=False,
                              normalizer=ds.normalizer)
    np.testing.assert_allclose(eval_ds[4]["image"][0].permute(1, 2, 0).numpy(), frames[4] / 255.0, atol=1e-6)


def test_several_buffers_and_episode_selection(tmp_path):
    a = make_buffer(tmp_path / "a.zarr", n_episodes=2, lengths=[10, 12], image_size=16, seed=0)
    b = make_buffer(tmp_path / "b.zarr.zip", n_episodes=3, lengths=[8, 9, 11], image_size=16, seed=10)
    ds = SequenceDataset([a, b], SamplerConfig(), train=False)
    assert ds.n_episodes == 5 and len(ds) == 10 + 12 + 8 + 9 + 11
    # global episode 3 = episode 1 of the zip; its frame 4 image comes from that file
    idx = [i for i in range(len(ds)) if int(ds[i]["episode_index"]) == 3 and int(ds[i]["frame_index"]) == 4][0]
    want = ReplayBuffer.open(b).get_episode(1)["camera0_rgb"][4] / 255.0
    np.testing.assert_allclose(ds[idx]["image"][0].permute(1, 2, 0).numpy(), want, atol=1e-6)
    sub = SequenceDataset([a, b], SamplerConfig(), episodes=[1, 4], normalizer=ds.normalizer)
    assert len(sub) == 12 + 11 and {int(sub[i]["episode_index"]) for i in range(len(sub))} == {1, 4}
    with pytest.raises(DataError, match="episodes must be in"):
        SequenceDataset([a, b], SamplerConfig(), episodes=[7])
    low = SequenceDataset([a, b], SamplerConfig(use_images=False))
    assert "image" not in low[0]


def test_index_arithmetic_matches_brute_force(tmp_path):
    """Random horizons/steps/latencies on ramp episodes: every sample equals the by-hand indices."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    path = tmp_path / "r.zarr"
    with ReplayBuffer.create(path) as rb:
        for T, x0 in [(3, 0.0), (17, 1.0), (40, 2.0)]:
            rb.add_episode(*ramp_episode(T, x0=x0))
    lengths = [3, 17, 40]

    @settings(max_examples=40, deadline=None)
    @given(st.integers(1, 8), st.integers(1, 4), st.integers(1, 4), st.integers(1, 3), st.integers(0, 4), st.data())
    def check(H, a_step, To, s_step, lat, data):
        cfg = SamplerConfig(window=WindowSpec(action_horizon=H, action_step=a_step, state_horizon=To, state_step=s_step,
                                              latency_steps=lat))
        ds = SequenceDataset(path, cfg, normalizer=RAW)
        assert len(ds) == sum(max(L - lat, 0) for L in lengths)
        s = ds[data.draw(st.integers(0, len(ds) - 1))]
        e, t = int(s["episode_index"]), int(s["frame_index"])
        last = lengths[e] - 1
        a_idx = t + lat + a_step * np.arange(H)
        np.testing.assert_allclose(s["action"][:, 0].numpy(), 0.01 * (np.minimum(a_idx, last) - t), atol=1e-5)
        assert s["action_is_pad"].tolist() == (a_idx > last).tolist()
        s_idx = t - s_step * np.arange(To - 1, -1, -1)
        np.testing.assert_allclose(s["state"][:, 0].numpy(), 0.01 * (np.maximum(s_idx, 0) - t), atol=1e-5)
        assert s["state_is_pad"].tolist() == (s_idx < 0).tolist()

    check()


def test_sampler_config_from_a_policy_config():
    """The windows a checkpoint was trained on come from its policy config, not a second copy."""
    from bridge.policy.config import PolicyConfig

    pc = PolicyConfig(mode="lowdim", window=WindowSpec(action_horizon=16, action_step=2, state_horizon=4, state_step=5,
                                                       latency_steps=1.4))
    sc = SamplerConfig.from_policy(pc, extra_latency_steps=2, jitter=None)
    assert sc.window is pc.window  # the same object: no second copy of the geometry
    w = sc.window
    assert (w.action_horizon, w.action_step, w.state_horizon, w.state_step) == (16, 2, 4, 5)
    assert sc.latency_frames == 3 and sc.use_images is False and sc.jitter is None
    rgb = SamplerConfig.from_policy(PolicyConfig(mode="rgb", window=WindowSpec(image_horizon=2, image_step=4)))
    assert rgb.use_images is True and (rgb.window.image_horizon, rgb.window.image_step) == (2, 4)


def test_action_rot6d_range_normalisation_round_trips(tmp_path):
    """``action_rot6d="range"`` spreads the small rotations of the data over [-1, 1] (identity keeps
    them within a few hundredths) and unnormalising gives back exactly the raw relative actions."""
    path = make_buffer(tmp_path / "d.zarr", n_episodes=6, lengths=[40] * 6)
    idx = range(0, 200, 5)
    raw = SequenceDataset(path, SamplerConfig(), normalizer=RAW)
    plain = SequenceDataset(path, SamplerConfig())
    ranged = SequenceDataset(path, SamplerConfig(action_rot6d="range"))
    r6 = torch.stack([raw[i]["action"] for i in idx])[..., 3:9]

    def spread(x):
        return float((x.amax(dim=(0, 1)) - x.amin(dim=(0, 1))).min())

    assert spread(torch.stack([plain[i]["action"] for i in idx])[..., 3:9]) == pytest.approx(spread(r6))
    a = torch.stack([ranged[i]["action"] for i in idx])
    assert a[..., 3:9].abs().max() <= 1.0 + 1e-5 and spread(a[..., 3:9]) > 10 * spread(r6)
    back = ranged.normalizer.unnormalize("action", a)
    np.testing.assert_allclose(back[..., 3:9].numpy(), r6.numpy(), atol=1e-5)
    with pytest.raises(DataError, match="action_rot6d: 'minmax'"):
        SamplerConfig(action_rot6d="minmax")


def test_get_batch_equals_the_stacked_samples_and_serves_the_trainer(tmp_path):
    """The trainer's vectorised fetch gives exactly what stacking the samples one by one gives (low-dim
    with scene and force, and with images, eval-mode so that no augmentation draws); bad indices fail."""
    from bridge.training.trainer import _BatchFetch, batch_loader, default_collate

    path = make_buffer(tmp_path / "d.zarr", n_episodes=3, lengths=[50, 40, 30], scene_dim=6, with_force=True)
    ds = SequenceDataset(path, SamplerConfig(use_force=True))
    idx = [0, 7, 49, 50, 119, -1, 60, 60]
    want = default_collate([ds[i] for i in idx])
    got = ds.get_batch(idx)
    assert set(got) == set(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and torch.equal(got[k], want[k]), k
    for bad in ([0, 120], [-121], []):
        with pytest.raises(IndexError):
            ds.get_batch(bad)
    img = make_buffer(tmp_path / "img.zarr", n_episodes=2, lengths=[12, 10], image_size=16)
    ids = SequenceDataset(img, SamplerConfig(window=WindowSpec(image_horizon=2), image_size=8), train=False)
    assert torch.equal(ids.get_batch([3, 15, 0])["image"], torch.stack([ids[i]["image"] for i in (3, 15, 0)]))
    # the trainer's loader fetches whole batches through get_batch, in the batch sampler's order
    batches = [[5, 1, 9], [30, 2]]
    loader = batch_loader(ds, batches)
    assert isinstance(loader.dataset, _BatchFetch)
    for got, b in zip(loader, batches):
        assert torch.equal(got["action"], torch.stack([ds[i]["action"] for i in b]))
