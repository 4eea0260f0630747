"""One rank of the two-process job of test_ddp.py (run under ``torchrun``).

``--toy``: the trainer on a deterministic regression (no noise in the loss) at the per-process batch
the spec gives.  Then every ``bridge train`` command of the spec through ``bridge.cli.main``, as a
user runs them.  Each rank records what it printed and every file it created, opened for writing,
renamed or removed under ``--out`` (Python audit events), in ``<records>/rank<R>.json``.
"""

import argparse
import contextlib
import io
import json
import os
import sys
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).parent))
from toy import ToyData  # noqa: E402

WRITE_EVENTS = ("os.mkdir", "os.rename", "os.remove", "os.rmdir", "shutil.rmtree", "shutil.move", "os.truncate")


class Regressor(nn.Module):
    """A small MLP behind a frozen layer, with a per-sample mean loss and no randomness."""

    def __init__(self):
        super().__init__()
        self.frozen = nn.Linear(4, 4)
        self.frozen.requires_grad_(False)
        self.net = nn.Sequential(nn.Linear(4, 16), nn.Tanh(), nn.Linear(16, 2))

    def compute_loss(self, batch):
        return ((self.net(self.frozen(batch["x"])) - batch["y"]) ** 2).mean()


def toy_config(batch_size: int, steps: int, checkpoint_every: int | None = None):
    from bridge.training.config import EMAConfig, LoggingConfig, OptimConfig, TrainConfig

    return TrainConfig(batch_size=batch_size, max_steps=steps, checkpoint_every_steps=checkpoint_every or steps,
                       seed=3, device="cpu",
                       precision="fp32", num_workers=0, val_fraction=0.0,
                       optim=OptimConfig(lr=3e-2, warmup_steps=2, grad_clip=1.0, schedule="constant"),
                       ema=EMAConfig(enabled=True), logging=LoggingConfig(every_steps=1, progress_bar=False))


class NoiseRecorder(Regressor):
    """The regression with the noise a diffusion loss would draw from the global RNG, recorded."""

    def __init__(self):
        super().__init__()
        self.draws = []

    def compute_loss(self, batch):
        noise = torch.randn(3)
        self.draws.append(noise.tolist())
        return super().compute_loss(batch) + 0.0 * noise.sum()


class Crash(RuntimeError):
    pass


def _crash_at(step: int):
    def hook(s, loss):
        if s == step:
            raise Crash
    return hook


def noise_draws(out: Path, batch_size: int, steps: int = 3, crash_at: int | None = None) -> list[list[float]]:
    """The noise of every step; with ``crash_at``, the run dies after that step (its last checkpoint
    is the step before) and a new trainer resumes it."""
    from bridge.training.trainer import Trainer

    torch.manual_seed(0)
    module = NoiseRecorder()
    cfg = toy_config(batch_size, steps, checkpoint_every=1)
    if crash_at is None:
        Trainer(module, ToyData(96), cfg, out, name="noise").fit()
        return module.draws
    try:
        Trainer(module, ToyData(96), cfg, out, name="noise", hooks=[_crash_at(crash_at)]).fit()
    except Crash:
        pass
    draws = module.draws[:crash_at - 1]
    torch.manual_seed(1)  # the resumed trainer restores the RNG state, whatever it is now
    module = NoiseRecorder()
    Trainer(module, ToyData(96), cfg, out, name="noise").fit(resume=True)
    return draws + module.draws


def train_toy(out: Path, batch_size: int, steps: int) -> None:
    from bridge.training.trainer import Trainer

    torch.manual_seed(0)
    Trainer(Regressor(), ToyData(96), toy_config(batch_size, steps), out, name="toy").fit()


def _audit(root: str, writes: list):
    def hook(event, args):
        if event == "open":
            path, mode, flags = args
            writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
                mode is None and isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))
            paths = [path] if writing else []
        elif event in WRITE_EVENTS:
            paths = [a for a in args[:2] if isinstance(a, (str, bytes, os.PathLike))]
        else:
            return
        for p in paths:
            p = os.fsdecode(p) if isinstance(p, (str, bytes, os.PathLike)) else ""
            if p and os.path.abspath(p).startswith(root):
                writes.append([event, p])
    return hook


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("spec")
    args = ap.parse_args()
    spec = json.loads(Path(args.spec).read_text())
    rank = int(os.environ["RANK"])
    writes, printed = [], io.StringIO()
    sys.addaudithook(_audit(os.path.abspath(spec["out"]), writes))
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(printed):
        train_toy(Path(spec["out"]) / "toy", spec["toy_batch"], spec["toy_steps"])
        draws = noise_draws(Path(spec["out"]) / "noise", spec["toy_batch"], 5)
        resumed = noise_draws(Path(spec["out"]) / "noise_resumed", spec["toy_batch"], 5, crash_at=3)
        from bridge.cli import main as bridge

        codes = [bridge(argv) for argv in spec["commands"]]
    record = {"rank": rank, "codes": codes, "printed": printed.getvalue(), "writes": writes, "noise": draws,
              "noise_resumed": resumed}
    Path(spec["records"], f"rank{rank}.json").write_text(json.dumps(record))


if __name__ == "__main__":
    main()
