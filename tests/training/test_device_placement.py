"""Everything a stage's loss reads lives in the module the trainer prepares.

The trainer moves only the module it is given (``accelerator.prepare``).  Each stage is stopped at
``Trainer.fit``, its prepared module is moved to the ``meta`` device (a second device type on a CPU
machine) and one training batch goes through its loss under a torch-function mode that checks every
tensor every op reads: a frozen encoder or base adapter left on the CPU shows up as a CPU weight in
a ``linear`` call.  Stage 2 failed this when the support expert held the encoder and base adapter
as plain references."""

import sys
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

from bridge.data.synthetic import make_buffer
from bridge.training import stages
from bridge.training.config import load_config
from bridge.training.trainer import Trainer

sys.path.insert(0, str(Path(__file__).parent))
from toy import write_support_segments  # noqa: E402

TINY = {
    "policy": {"encoder": {"dim": 16, "n_heads": 2},
               "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [8, 16]}},
               "support": {"adapter": {"n_heads": 2}, "head": {"down_dims": [8, 16]}},
               "router": {"dim": 16, "hidden": 16}},
    "train": {"batch_size": 8, "logging": {"progress_bar": False}},
}
TINY_SINGLE = {**TINY, "policy": {k: v for k, v in TINY["policy"].items() if k in ("encoder", "base")}}
# the support expert reading the frozen base adapter's Z_latent (the paper's Stage 2; the cpu preset reads raw)
TINY_LATENT = {**TINY, "policy": {**TINY["policy"], "support": {**TINY["policy"]["support"], "reads": "latent"}}}
# moving a tensor is how code gets it onto the device (diffusers' scheduler moves its table on use)
MOVES = {torch.Tensor.to, torch.Tensor.cpu, torch.Tensor.cuda}


class _Stop(Exception):
    pass


class _OnDevice(TorchFunctionMode):
    """Fails on the first tensor a torch function reads that is not on ``device`` (0-d constants aside)."""

    def __init__(self, device: str, what: str):
        super().__init__()
        self.device, self.what, self.ops = device, what, 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.ops += 1
        if func not in MOVES and getattr(func, "__name__", "") != "__get__":  # attributes are not reads
            for t in tree_flatten((args, kwargs))[0]:
                if isinstance(t, torch.Tensor) and t.device.type != self.device and t.dim() > 0:
                    name = getattr(func, "__name__", str(func))
                    raise AssertionError(f"{self.what}: {name} reads a {tuple(t.shape)} tensor on {t.device} "
                                         f"that the trainer did not move to {self.device}")
        return func(*args, **kwargs)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    base = make_buffer(d / "base.zarr", 3, [40] * 3, source="handheld", role="base", scene_dim=4, seed=0)
    support = write_support_segments(d / "support.zarr", 3, T=40)
    teleop = make_buffer(d / "teleop.zarr", 2, [40] * 2, source="teleop", role="full_teleop", scene_dim=4, seed=50,
                         with_force=True)
    return {"base": base, "support": support, "teleop": teleop}


@pytest.fixture(scope="module")
def checkpoints(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    b = stages.train_base(load_config("cpu/base", TINY), [data["base"]], out / "base", steps=1)
    s = stages.train_support(load_config("cpu/support", TINY), b, [data["support"]], out / "support", steps=1)
    return {"base": b, "support": s, "out": out}


def _stopped_trainer(monkeypatch, run) -> Trainer:
    """The trainer a stage builds, stopped before its first step."""
    seen = []

    def fit(self, resume=False):
        seen.append(self)
        raise _Stop

    monkeypatch.setattr(Trainer, "fit", fit)
    with pytest.raises(_Stop):
        run()
    return seen[0]


STAGES = {
    "base": lambda d, c, o: stages.train_base(load_config("cpu/base", TINY), [d["base"]], o),
    "support": lambda d, c, o: stages.train_support(load_config("cpu/support", TINY), c["base"], [d["support"]], o),
    "support_latent": lambda d, c, o: stages.train_support(load_config("cpu/support", TINY_LATENT), c["base"],
                                                           [d["support"]], o),
    "router": lambda d, c, o: stages.train_router(load_config("cpu/router", TINY), None, c["support"], [d["base"]],
                                                  [d["support"]], o),
    "teleop": lambda d, c, o: stages.train_teleop(load_config("cpu/teleop", TINY_SINGLE), [d["teleop"]], o),
    "mix": lambda d, c, o: stages.train_mix(load_config("cpu/mix", TINY_SINGLE), [d["base"]], [d["support"]], o),
}


@pytest.mark.parametrize("stage", list(STAGES))
def test_the_prepared_module_holds_everything_the_loss_reads(stage, data, checkpoints, tmp_path, monkeypatch):
    trainer = _stopped_trainer(monkeypatch, lambda: STAGES[stage](data, checkpoints, tmp_path / stage))
    objective = trainer.accelerator.unwrap_model(trainer.objective)
    batch = trainer.collate_fn([trainer.train_set[i] for i in range(2)])
    with torch.no_grad():
        objective.to("meta")
        meta_batch = {k: v.to("meta") if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        with _OnDevice("meta", stage) as mode:
            loss = objective(meta_batch)
    assert loss.device.type == "meta" and mode.ops > 10


def test_stage2_optimises_and_averages_only_the_support_expert(data, checkpoints, tmp_path, monkeypatch):
    """The frozen encoder and base adapter travel with the objective but get no optimiser state, are
    copied (not averaged) by the EMA, and stay in eval mode while the support expert trains."""
    trainer = _stopped_trainer(monkeypatch, lambda: STAGES["support_latent"](data, checkpoints, tmp_path / "s"))
    objective = trainer.accelerator.unwrap_model(trainer.objective).module
    assert set(dict(objective.named_children())) == {"expert", "encoder", "base_adapter"}
    own = {id(p) for p in objective.expert.parameters()}
    frozen = [p for name in ("encoder", "base_adapter") for p in getattr(objective, name).parameters()]
    assert frozen and not any(p.requires_grad for p in frozen)
    assert {id(p) for g in trainer.optimizer.param_groups for p in g["params"]} == own
    _, _, averaged, _, copied = trainer.ema._pairs_for(objective)
    assert {id(p) for p in averaged} == own and {id(p) for p in frozen} <= {id(t) for t in copied}
    objective.train()
    assert objective.expert.training and not objective.encoder.training and not objective.base_adapter.training


def test_stage2_resumes_a_checkpoint_without_the_frozen_modules(data, checkpoints, tmp_path):
    """A stage-2 trainer checkpoint holding only the support expert (as written before the frozen
    encoder and base adapter travelled with it) resumes: the frozen tensors come from --base."""
    from safetensors.torch import load_file, save_file

    cfg = load_config("cpu/support", TINY_LATENT)
    first = stages.train_support(cfg, checkpoints["base"], [data["support"]], tmp_path / "s", steps=2)
    weights = load_file(str(first / "expert_support.safetensors"))
    last = sorted((tmp_path / "s" / "train" / "checkpoints").glob("step_*"))[-1]
    for name in ("model.safetensors", "ema.safetensors"):
        saved = load_file(str(last / name))
        assert any(k.startswith("encoder.") for k in saved)
        save_file({k: v for k, v in saved.items() if k.startswith("expert.")}, str(last / name))
    again = stages.train_support(cfg, checkpoints["base"], [data["support"]], tmp_path / "s", resume=True, steps=2)
    for k, v in load_file(str(again / "expert_support.safetensors")).items():
        assert torch.equal(v, weights[k]), k


def test_a_resume_refuses_checkpoints_of_a_training_with_another_config(data, checkpoints, tmp_path):
    """Continuing another config's checkpoints would train a model neither config describes: the
    resume stops naming the folder and the fields; the same config resumes."""
    from bridge.errors import ConfigError

    cfg = load_config("cpu/support", TINY_LATENT)
    stages.train_support(cfg, checkpoints["base"], [data["support"]], tmp_path / "s", steps=2)
    stages.train_support(cfg, checkpoints["base"], [data["support"]], tmp_path / "s", resume=True, steps=3)
    other = load_config("cpu/support", {**TINY_LATENT, "train": {**TINY_LATENT.get("train", {}), "seed": 5}})
    other.train.optim.lr = 2 * cfg.train.optim.lr
    differ = r"another config \(train\.seed, train\.optim\.lr differ\)"
    with pytest.raises(ConfigError, match=r"s/config\.yaml: .* " + differ):
        stages.train_support(other, checkpoints["base"], [data["support"]], tmp_path / "s", resume=True, steps=4)
    assert load_config(tmp_path / "s" / "config.yaml").train.seed == cfg.train.seed  # not overwritten
