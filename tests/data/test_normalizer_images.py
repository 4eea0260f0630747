"""Normaliser fit/apply/save/load (numpy and torch) and the image pre-processing ops."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bridge.data import images as I
from bridge.data.normalizer import Normalizer
from bridge.errors import ConfigError, DataError


def test_fit_ranges_identity_dims_and_constant_dims():
    rng = np.random.default_rng(0)
    action = rng.normal(size=(500, 10)) * [1, 2, 3, 1, 1, 1, 1, 1, 1, 0.01] + [5, 0, -1, 0, 0, 0, 0, 0, 0, 0.04]
    scene = np.c_[rng.normal(size=(500, 2)), np.full(500, 7.0)]
    n = Normalizer.fit({"action": action, "scene": scene})
    y = n.normalize("action", action)
    np.testing.assert_allclose(y[:, [0, 1, 2, 9]].min(0), -1, atol=1e-6)
    np.testing.assert_allclose(y[:, [0, 1, 2, 9]].max(0), 1, atol=1e-6)
    np.testing.assert_allclose(y[:, 3:9], action[:, 3:9], atol=1e-6)  # rot6d untouched
    np.testing.assert_allclose(n.normalize("scene", scene)[:, 2], 0.0, atol=1e-6)  # constant dim -> 0, centred
    np.testing.assert_allclose(n.unnormalize("action", y), action, atol=1e-5)
    np.testing.assert_allclose(n.unnormalize("scene", n.normalize("scene", scene)), scene, atol=1e-5)


def test_nearly_constant_dims_do_not_amplify_small_deviations():
    """A scene dimension 0.0008 wide in training (the fixture's tilt) must not turn a 0.007 live
    deviation into an input of ~20: the range floor keeps it below 1."""
    rng = np.random.default_rng(3)
    scene = np.c_[rng.uniform(0.0, 0.15, 400), rng.uniform(-0.0004, 0.0004, 400)]
    n = Normalizer.fit({"scene": scene, "state": np.c_[rng.uniform(-0.002, 0.002, (400, 16))]})
    live = np.array([[0.075, 0.0073]])
    assert abs(n.normalize("scene", live)[0, 1]) < 0.5
    np.testing.assert_allclose(n.normalize("scene", scene)[:, 0].min(), -1, atol=1e-3)  # wide dims keep [-1, 1]
    np.testing.assert_allclose(n.normalize("scene", scene)[:, 0].max(), 1, atol=1e-3)
    assert np.abs(n.normalize("state", np.full((1, 16), 0.003))[0, :3]).max() < 1.0  # 1 cm floor on state
    raw = Normalizer.fit({"scene": scene}, min_range={"scene": 0.0})  # no floor: the old min-max
    assert abs(raw.normalize("scene", live)[0, 1]) > 15
    np.testing.assert_allclose(n.unnormalize("scene", n.normalize("scene", scene)), scene, atol=1e-6)


def test_batches_reduce_like_one_array():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(300, 4, 10))
    whole = Normalizer.fit({"action": a})
    parts = Normalizer.fit([{"action": a[:100]}, {"action": a[100:]}])
    assert whole == parts


def test_torch_and_numpy_agree_and_save_load(tmp_path):
    rng = np.random.default_rng(2)
    n = Normalizer.fit({"action": rng.normal(size=(100, 10)), "state": rng.normal(size=(100, 16))})
    x = rng.normal(size=(8, 24, 10)).astype(np.float32)
    t = torch.from_numpy(x)
    np.testing.assert_allclose(n.normalize("action", t).numpy(), n.normalize("action", x), atol=1e-6)
    assert isinstance(n.unnormalize("action", t), torch.Tensor)
    path = n.save(tmp_path / "ckpt" / "normalizer_base.json")
    d = json.loads(path.read_text())
    assert d["format"] == "bridge-normalizer/1" and len(d["keys"]["state"]["scale"]) == 16
    m = Normalizer.load(path)
    assert m == n
    np.testing.assert_array_equal(m.normalize("action", x), n.normalize("action", x))
    with pytest.raises(DataError, match="no statistics for key=scene"):
        n.normalize("scene", x)
    with pytest.raises(DataError, match="last dimension 9 != fitted 10"):
        n.normalize("action", x[..., :9])
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(DataError, match="bad.json: not valid JSON"):
        Normalizer.load(tmp_path / "bad.json")
    with pytest.raises(DataError, match="non-finite"):
        Normalizer.fit({"action": np.full((3, 10), np.nan)})


def test_jitter_ops_follow_their_definitions():
    x = torch.rand(2, 3, 16, 16) * 0.5 + 0.25
    np.testing.assert_allclose(I.adjust_brightness(x, 1.1), x * 1.1, atol=1e-6)
    gray = I._gray(x)
    np.testing.assert_allclose(I.adjust_saturation(x, 0.0), gray.expand_as(x), atol=1e-6)
    m = gray.mean(dim=(-3, -2, -1), keepdim=True)
    np.testing.assert_allclose(I.adjust_contrast(x, 0.0), m.expand_as(x), atol=1e-6)
    # hue: greys stay grey, a full turn is the identity, a third of a turn permutes R->G->B
    g = torch.full((1, 3, 4, 4), 0.4)
    np.testing.assert_allclose(I.adjust_hue(g, 0.05), g, atol=1e-6)
    np.testing.assert_allclose(I.adjust_hue(x, 1.0), x, atol=1e-5)
    np.testing.assert_allclose(I.adjust_hue(x, 1 / 3), x[:, [2, 0, 1]], atol=1e-5)
    # composed jitter == the ops one after another (away from clamping)
    params = [("hue", 0.03), ("contrast", 0.93), ("brightness", 1.06), ("saturation", 0.97)]
    seq = x
    for name, f in params:
        seq = getattr(I, f"adjust_{name}")(seq, f)
    np.testing.assert_allclose(I.color_jitter(x, params=params), seq, atol=1e-5)


def test_jitter_probability_and_bounds():
    torch.manual_seed(0)
    cfg = I.JitterConfig()
    draws = [I.jitter_params(cfg) for _ in range(2000)]
    applied = [d for d in draws if d is not None]
    assert 0.87 < len(applied) / len(draws) < 0.93  # p = 0.9
    f = {k: [dict(d)[k] for d in applied] for k in ("brightness", "contrast", "saturation", "hue")}
    assert 0.9 <= min(f["brightness"]) and max(f["brightness"]) <= 1.1
    assert 0.95 <= min(f["saturation"]) and max(f["saturation"]) <= 1.05
    assert -0.05 <= min(f["hue"]) and max(f["hue"]) <= 0.05 and min(f["hue"]) < -0.04
    assert len({tuple(n for n, _ in d) for d in applied}) > 12  # random order


def test_resize_and_masks(tmp_path):
    x = torch.rand(1, 3, 64, 48)
    assert I.resize(x, 32).shape == (1, 3, 32, 32)
    assert I.resize(x, (20, 30)).shape == (1, 3, 20, 30)
    flat = torch.full((1, 3, 40, 40), 0.3)
    np.testing.assert_allclose(I.resize(flat, 17), 0.3, atol=1e-6)
    tri = I.ImageMask.from_polygons([[[0, 0], [1, 0], [0, 1]]], size=(100, 100))
    assert tri.mask[5, 5] and not tri.mask[95, 95] and abs(tri.mask.mean() - 0.5) < 0.02
    np.save(tmp_path / "m.npy", tri.mask)
    m = I.ImageMask.from_file(tmp_path / "m.npy")
    y = m.apply(torch.ones(1, 3, 10, 10))
    assert y[0, :, 0, 0].sum() == 0 and y[0, :, 9, 9].sum() == 3
    with pytest.raises(ConfigError, match="no such mask file"):
        I.ImageMask.from_file(tmp_path / "missing.json")
    frames = (np.random.default_rng(0).random((2, 20, 20, 3)) * 255).astype(np.uint8)
    out = I.ImageTransform(size=10, jitter=None, mask=m)(frames)
    assert out.shape == (2, 3, 10, 10) and out[:, :, 0, 0].abs().sum() == 0


def test_per_step_action_ranges_resolve_the_near_waypoints():
    """A chunk relative to the current pose: step 0 spans millimetres, step 23 decimetres.  Per-step
    statistics give each step its own range, so the near waypoints fill [-1, 1] too."""
    rng = np.random.default_rng(3)
    chunk = np.cumsum(rng.normal(0.0, 0.005, size=(400, 24, 10)), axis=1)  # a random walk from 0
    glob = Normalizer.fit({"action": chunk}, identity_dims={"action": ()})
    per = Normalizer.fit({"action": chunk}, identity_dims={"action": ()}, per_step_keys=("action",))
    assert per.per_step("action") and not glob.per_step("action")
    assert per.params["action"]["scale"].shape == (24, 10)
    y_glob, y_per = glob.normalize("action", chunk), per.normalize("action", chunk)
    assert y_per.min() == pytest.approx(-1.0) and y_per.max() == pytest.approx(1.0)
    # step 0 (one 5 mm step): all of [-1, 1] per step, under a third of it with one global range
    assert (np.ptp(y_per[:, 0, :3], axis=0) > 1.99).all() and (np.ptp(y_glob[:, 0, :3], axis=0) < 0.6).all()
    np.testing.assert_allclose(per.unnormalize("action", y_per), chunk, atol=1e-9)
    t = torch.from_numpy(chunk[:8].astype(np.float32))
    np.testing.assert_allclose(per.unnormalize("action", per.normalize("action", t)).numpy(), chunk[:8], atol=1e-6)
    # the (H, D) statistics survive a save and load; a chunk of another length is refused
    assert Normalizer.from_dict(json.loads(json.dumps(per.to_dict()))) == per
    with pytest.raises(DataError, match="per-step statistics for 24 steps"):
        per.normalize("action", chunk[:, :12])
    with pytest.raises(DataError, match=r"key=action: per-step statistics need \(N, H, D\)"):
        Normalizer.fit({"action": chunk[:, 0]}, per_step_keys=("action",))
