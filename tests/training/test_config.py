"""Config loading: presets, paper defaults, errors that name the file and the field."""

import pytest

from bridge.errors import ConfigError
from bridge.training.config import config_from_dict, load_config, preset_names


def test_every_preset_loads_and_paper_sizes():
    names = preset_names()
    for stage in ("base", "support", "router", "teleop", "mix"):
        assert f"paper/{stage}" in names and f"cpu/{stage}" in names
        assert load_config(f"cpu/{stage}").stage == stage
    p = load_config("paper/base")
    assert p.policy.encoder.image_size == 518 and p.policy.encoder.weights == "facebook/dinov2-small"
    assert p.policy.base.head.down_dims == [128, 256, 512] and p.policy.support.head.down_dims == [96, 192, 384]
    assert p.train.epochs == 300 and p.train.batch_size == 64 and p.train.precision == "auto"
    o = p.train.optim
    assert (o.lr, o.encoder_lr, o.betas, o.eps, o.weight_decay, o.warmup_steps, o.grad_clip) == (
        5e-4, 5e-5, (0.95, 0.999), 1e-8, 1e-6, 1000, 1.0)
    assert (p.train.ema.power, p.train.ema.max_decay, p.train.val_fraction) == (0.75, 0.9999, 0.1)
    r = load_config("paper/router").router.knn
    assert (r.k, r.epsilon) == (16, 0.75)
    assert load_config("cpu/base").policy.mode == "lowdim"
    assert load_config("paper/teleop").policy.support is None


def test_unknown_key_names_file_and_field(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("stage: base\ntrain:\n  optim:\n    lrr: 0.1\n")
    with pytest.raises(ConfigError) as e:
        load_config(f)
    assert "bad.yaml" in str(e.value) and "train.optim.lrr" in str(e.value) and "'lr'" in str(e.value)


def test_unknown_policy_key_names_the_field(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("policy:\n  base:\n    head:\n      down_dimz: [1, 2]\n")
    with pytest.raises(ConfigError, match=r"p\.yaml.*down_dimz"):
        load_config(f)


@pytest.mark.parametrize("data, field", [
    ({"train": {"batch_size": "big"}}, "train.batch_size"),
    ({"train": {"precision": "fp16"}}, "train.precision"),
    ({"stage": "finetune"}, "stage"),
    ({"router": {"knn": {"k": 0}}}, "router.knn.k"),
    ({"train": {"optim": {"betas": [0.9]}}}, "train.optim.betas"),
    ({"support_stiffness": [1.0, 2.0]}, "support_stiffness"),
    ({"sampler": {"action_rot6d": "minmax"}}, "sampler.action_rot6d"),
    ({"policy": {"base": {"head": {"down_dims": [30, 64]}}}}, "down_dims"),
])
def test_bad_values_name_the_field(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config_from_dict(data, "x.yaml")


def test_missing_preset_lists_presets():
    with pytest.raises(ConfigError, match="cpu/base"):
        load_config("gpu/huge")


def test_overrides_merge_with_the_preset():
    c = load_config("cpu/base", {"train": {"max_steps": 7}, "policy": {"base": {"head": {"down_dims": [16, 32]}}}})
    assert c.train.max_steps == 7 and c.policy.base.head.down_dims == [16, 32]
    assert c.policy.base.head.kernel_size == 5 and c.train.optim.warmup_steps == 100


def test_gains_in_a_file_replace_the_default_whole():
    c = load_config("cpu/base", {"policy": {"base": {"gains": {"stiffness": [2000.0] * 3 + [60.0] * 3}}}})
    k = c.policy.base.gains.stiffness
    assert k == [2000.0] * 3 + [60.0] * 3
    # damping derived from the new stiffness (critical), not the teleop profile's
    assert c.policy.base.gains.damping[0] == pytest.approx(2.0 * (2000.0 * 1.0) ** 0.5)


def test_exponent_without_a_dot_is_a_float():
    # PyYAML reads `2e-3` as text (YAML 1.1); `--set train.optim.lr=2e-3` must still mean 0.002
    import yaml

    assert yaml.safe_load("2e-3") == "2e-3"
    c = load_config("cpu/teleop", {"train": {"optim": {"lr": yaml.safe_load("2e-3")}}})
    assert c.train.optim.lr == pytest.approx(2e-3)
    with pytest.raises(ConfigError, match=r"train\.optim\.lr"):
        load_config("cpu/teleop", {"train": {"optim": {"lr": "fast"}}})
    with pytest.raises(ConfigError, match=r"train\.batch_size"):
        load_config("cpu/teleop", {"train": {"batch_size": "6e1"}})
