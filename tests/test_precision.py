import warnings

import pytest
import torch

from bridge import precision
from bridge.errors import ConfigError


@pytest.fixture
def emulated_bf16(monkeypatch):
    """A CPU without AMX / AVX512-BF16 (an AVX2 machine), whatever this one has."""
    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": False)
    monkeypatch.setattr(precision, "_warned", set())


def test_auto_is_bf16_exactly_where_it_is_native(monkeypatch):
    for native in (False, True):
        monkeypatch.setattr(precision, "native_bf16", lambda device="cpu", n=native: n)
        assert precision.resolve("auto") == ("bf16" if native else "fp32")
        assert precision.resolve("fp32") == "fp32"
    with pytest.raises(ConfigError, match="fp16"):
        precision.resolve("fp16")


def test_explicit_bf16_without_native_support_warns_once_with_the_cost(emulated_bf16):
    with pytest.warns(RuntimeWarning, match="training: bf16 requested .* emulated, much slower"):
        assert precision.resolve("bf16", "cpu", "training") == "bf16"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert precision.resolve("bf16", "cpu", "training") == "bf16"  # once per kind of work
    with pytest.warns(RuntimeWarning, match="kNN labelling"):
        precision.resolve("bf16", "cpu", "kNN labelling")


def test_native_probe_matches_the_cpu_flags():
    with open("/proc/cpuinfo") as f:
        flags = next(line.split(":", 1)[1].split() for line in f if line.startswith("flags"))
    assert precision.native_bf16("cpu") == ("amx_bf16" in flags or "avx512_bf16" in flags)
    assert precision.native_bf16(torch.device("meta")) is False


def test_trainer_follows_the_hardware_under_auto(emulated_bf16, tmp_path):
    from bridge.training.config import TrainConfig
    from bridge.training.trainer import Trainer

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(2))

        def compute_loss(self, batch):
            return ((self.w - batch["x"].mean(0)) ** 2).sum()

    data = [{"x": torch.ones(2)} for _ in range(8)]
    cfg = TrainConfig(batch_size=4, max_steps=1, precision="auto", val_fraction=0.0)
    assert Trainer(Tiny(), data, cfg, tmp_path / "t").precision == "no"


def test_policy_inference_auto_follows_the_hardware(monkeypatch):
    from bridge.policy import BridgePolicy, PolicyConfig

    policy = BridgePolicy(PolicyConfig.lowdim(scene_dim=4, support=None, router=None))
    for native, dtype in ((False, torch.float32), (True, torch.bfloat16)):
        monkeypatch.setattr(precision, "native_bf16", lambda device="cpu", n=native: n)
        policy.set_inference("auto")
        assert policy.experts["base"].head.inference_dtype == dtype
    assert policy.cfg.precision == "auto"  # saved as asked: another machine resolves it anew
