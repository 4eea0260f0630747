"""Trainer: exact resume after a crash (exception and a real kill -9), EMA, schedule, data order."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from bridge.errors import ConfigError
from bridge.training.config import EMAConfig, LoggingConfig, OptimConfig, TrainConfig
from bridge.training.ema import EMA
from bridge.training.trainer import ResumableBatchSampler, Trainer, latest_checkpoint, warmup_cosine

sys.path.insert(0, str(Path(__file__).parent))
from toy import NoisyRegressor, ToyData  # noqa: E402

STEPS = 14


def _cfg(**kw):
    base = dict(batch_size=16, max_steps=STEPS, precision="fp32", checkpoint_every_steps=4, seed=3,
                optim=OptimConfig(warmup_steps=3, lr=1e-2), logging=LoggingConfig(every_steps=1, progress_bar=False),
                val_every_steps=5)
    base.update(kw)
    return TrainConfig(**base)


def _run(out, hooks=(), resume=False, cfg=None):
    torch.manual_seed(0)  # the model init; the trainer restores its own RNG state on resume
    model = NoisyRegressor()
    result = Trainer(model, ToyData(), cfg or _cfg(), out, val_set=ToyData(32, 1), hooks=hooks).fit(resume=resume)
    return model, result


def _losses(out):
    with open(Path(out) / "log.csv") as fh:
        return [(int(r["step"]), r["loss"], r["val_loss"]) for r in csv.DictReader(fh)]


class Crash(RuntimeError):
    pass


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_resume_after_exception_is_bit_identical(tmp_path, precision):
    cfg = _cfg(precision=precision)
    ref_model, ref = _run(tmp_path / "ref", cfg=cfg)

    def crash(step, loss):
        if step == 10:  # after the step-8 checkpoint, before the step-12 one
            raise Crash()

    with pytest.raises(Crash):
        _run(tmp_path / "run", hooks=[crash], cfg=cfg)
    assert latest_checkpoint(tmp_path / "run" / "checkpoints").name == "step_00000008"
    model, res = _run(tmp_path / "run", resume=True, cfg=cfg)
    assert res.step == STEPS
    for (n, a), (_, b) in zip(ref_model.state_dict().items(), model.state_dict().items()):
        assert torch.equal(a, b), n
    for k, v in ref.ema.state_dict().items():
        assert torch.equal(v, res.ema.state_dict()[k]), k
    # the loss curve continues as if uninterrupted (rows after the checkpoint were dropped)
    assert _losses(tmp_path / "run") == _losses(tmp_path / "ref")
    assert len(_losses(tmp_path / "ref")) == STEPS


CHILD = r"""
import sys, time, torch
sys.path.insert(0, {tests!r})
from toy import NoisyRegressor, ToyData
from bridge.training.config import LoggingConfig, OptimConfig, TrainConfig
from bridge.training.trainer import Trainer
torch.set_num_threads(1)
cfg = TrainConfig(batch_size=16, max_steps={steps}, precision="fp32", checkpoint_every_steps=4, seed=3,
                  optim=OptimConfig(warmup_steps=3, lr=1e-2), logging=LoggingConfig(every_steps=1, progress_bar=False),
                  val_every_steps=5)
def stall(step, loss):
    if step == 10 and {stall}:
        print("STALLED", flush=True)
        time.sleep(60)
torch.manual_seed(0)
Trainer(NoisyRegressor(), ToyData(), cfg, {out!r}, val_set=ToyData(32, 1), hooks=[stall]).fit(resume={resume})
"""


def test_resume_after_kill9_is_bit_identical(tmp_path):
    ref_model, _ = _run(tmp_path / "ref")
    out = str(tmp_path / "run")
    code = CHILD.format(tests=str(Path(__file__).parent), steps=STEPS, out=out, stall=True, resume=False)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env)
    try:
        deadline = time.time() + 120
        line = ""
        while "STALLED" not in line and time.time() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"child exited early: {proc.stderr.read()}")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert latest_checkpoint(Path(out) / "checkpoints").name == "step_00000008"
    model, res = _run(out, resume=True)
    assert res.step == STEPS
    for (n, a), (_, b) in zip(ref_model.state_dict().items(), model.state_dict().items()):
        assert torch.equal(a, b), n
    assert _losses(out) == _losses(tmp_path / "ref")


def test_refuses_to_overwrite_without_resume(tmp_path):
    _run(tmp_path / "a", cfg=_cfg(max_steps=4))
    with pytest.raises(ConfigError, match="--resume"):
        _run(tmp_path / "a", cfg=_cfg(max_steps=4))


def test_checkpoint_save_clears_debris_of_a_killed_save(tmp_path):
    root = tmp_path / "a" / "checkpoints"
    for debris in (".step_00000004.k1ll3d.tmp", ".step_00000004.old"):
        (root / debris).mkdir(parents=True)
        (root / debris / "model.safetensors").write_bytes(b"half")
    _, res = _run(tmp_path / "a", cfg=_cfg(max_steps=4), resume=True)
    assert sorted(p.name for p in root.iterdir()) == ["step_00000004"]
    assert res.checkpoint == root / "step_00000004"


def test_training_reduces_loss(tmp_path):
    model, res = _run(tmp_path / "fit", cfg=_cfg(max_steps=150, checkpoint_every_steps=150, val_every_steps=0,
                                                 logging=LoggingConfig(every_steps=25, progress_bar=False)))
    losses = [r["loss"] for r in res.history]
    assert losses[-1] < 0.3 * losses[0]


def test_ema_schedule_and_frozen_copy():
    cfg = EMAConfig(power=0.75, max_decay=0.9999)
    m = NoisyRegressor()
    ema = EMA(m, cfg)
    assert ema.decay(0) == 0.0 and ema.decay(1) == 0.0
    assert ema.decay(2) == pytest.approx(1 - 2 ** -0.75)
    assert ema.decay(10**9) == 0.9999
    # after two zero-decay updates the shadow equals the weights
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    ema.update(m)
    ema.update(m)
    for k, v in m.state_dict().items():
        assert torch.equal(ema.shadow[k], v)
    # then trainable weights are averaged, frozen ones copied
    before = {k: v.clone() for k, v in ema.shadow.items()}
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    ema.update(m)
    d = 1 - 2 ** -0.75
    w = m.state_dict()
    assert torch.allclose(ema.shadow["net.0.weight"], d * before["net.0.weight"] + (1 - d) * w["net.0.weight"])
    assert torch.equal(ema.shadow["frozen.weight"], w["frozen.weight"])


def test_sampler_order_is_seeded_and_resumable():
    s = ResumableBatchSampler(50, 8, seed=1)
    full = list(s)
    flat = sum(full, [])
    # six full batches of distinct indices, shuffled, the same for the same seed and not for another
    assert len(full) == 6 and all(len(b) == 8 for b in full)
    assert len(set(flat)) == 48 and set(flat) <= set(range(50)) and flat != sorted(flat)
    assert list(ResumableBatchSampler(50, 8, seed=1)) == full and list(ResumableBatchSampler(50, 8, seed=2)) != full
    s2 = ResumableBatchSampler(50, 8, seed=1)
    s2.load_state_dict({"epoch": 0, "position": 4})
    assert list(s2) == full[4:]
    # two DDP ranks split each global batch
    r0, r1 = (list(ResumableBatchSampler(50, 4, seed=1, rank=r, world=2)) for r in (0, 1))
    assert all(set(a).isdisjoint(b) for a, b in zip(r0, r1))


def test_warmup_then_cosine():
    f = warmup_cosine(10, 110)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.5) and f(110) == pytest.approx(0.0, abs=1e-12)
