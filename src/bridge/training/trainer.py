"""A small trainer for any module with ``compute_loss(batch) -> scalar``, on Hugging Face accelerate.

One process, or DDP under ``torchrun`` / ``accelerate launch`` (NCCL on GPUs, gloo on CPUs: the
batch size is per process, every global batch is split across the processes, so N processes at B
train as one at N * B; only rank 0 logs and writes); bf16 mixed precision where the hardware has it.
AdamW with parameter groups, linear warmup then cosine, gradient clipping, EMA, a tqdm bar (loss,
samples/s), a CSV log (tensorboard / wandb optional) and checkpoints that make ``resume=True`` continue exactly:

* a checkpoint is a folder ``checkpoints/step_<N>`` written under a temporary name and renamed
  when complete, so a kill -9 at any moment leaves the previous checkpoints intact;
* it holds the model and EMA weights (safetensors), the optimiser and scheduler state, the step,
  the RNG states (python, numpy, torch; every process's) and the data order (a seeded per-epoch
  permutation and how many batches of it were consumed);
* on resume, CSV rows written after that checkpoint are dropped, so the loss curve continues as if
  the run had never stopped.  Bit-identical continuation holds for ``num_workers = 0`` (random
  augmentations drawn in the main process); with workers the data order is still exact.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.utils.data import BatchSampler, DataLoader, Dataset, Sampler, SequentialSampler

from bridge import precision
from bridge.atomic_io import atomic_dir, atomic_open
from bridge.errors import ConfigError
from bridge.training.config import TrainConfig
from bridge.training.ema import EMA
from bridge.training.processes import on_cpu, rng_state, seed_all, set_rng_state

CSV_FIELDS = ("step", "epoch", "loss", "lr", "grad_norm", "val_loss", "samples_per_s", "wall_s")


# ---------------------------------------------------------------------- data order
class ResumableBatchSampler(Sampler[list[int]]):
    """Batches of a seeded per-epoch permutation; ``epoch`` and ``position`` say where it is.

    Under DDP each rank takes its share of every global batch (``batch_size`` per rank).  Epochs
    drop the last incomplete global batch, except when the data is smaller than one batch.
    """

    def __init__(self, n: int, batch_size: int, seed: int = 0, rank: int = 0, world: int = 1):
        if n <= 0:
            raise ConfigError("training set is empty (no samples)")
        self.n, self.batch_size, self.seed, self.rank, self.world = n, batch_size, seed, rank, world
        self.epoch = 0
        self.position = 0

    @property
    def batches_per_epoch(self) -> int:
        return max(1, self.n // (self.batch_size * self.world))

    def _order(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g)

    def __iter__(self) -> Iterator[list[int]]:
        order = self._order(self.epoch)
        per = min(self.batch_size * self.world, self.n)
        for b in range(self.position, self.batches_per_epoch):
            chunk = order[b * per:(b + 1) * per]
            yield chunk[self.rank::self.world].tolist()

    def __len__(self) -> int:
        return self.batches_per_epoch - self.position

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed}

    def load_state_dict(self, d: dict) -> None:
        self.epoch, self.position = int(d["epoch"]), int(d["position"])


# ---------------------------------------------------------------------- schedule
def warmup_cosine(warmup: int, total: int, schedule: str = "cosine") -> Callable[[int], float]:
    """LR multiplier: linear 0 -> 1 over ``warmup`` steps, then cosine to 0 at ``total`` (or constant)."""
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        if schedule == "constant":
            return 1.0
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return f


class _Objective(nn.Module):
    """Wraps ``module.compute_loss`` as ``forward`` so that DDP sees a forward pass."""

    def __init__(self, module: nn.Module):
        super().__init__()
        self.module = module

    def forward(self, batch):
        return self.module.compute_loss(batch)


def default_collate(samples: list[dict]) -> dict:
    return torch.utils.data.default_collate(samples)


class _BatchFetch(Dataset):
    """A dataset indexed by a whole batch of indices, through its ``get_batch`` (a vectorised fetch
    of what ``default_collate`` would stack from its samples one by one)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, indices: list[int]):
        return self.dataset.get_batch(indices)


def batch_loader(dataset: Dataset, batch_sampler: Iterable[list[int]], collate_fn: Callable = default_collate,
                 **kw) -> DataLoader:
    """A DataLoader over ``batch_sampler``'s batches; a dataset with ``get_batch`` (and the default
    collate) serves each batch in one call, any other one sample by sample."""
    if collate_fn is default_collate and callable(getattr(dataset, "get_batch", None)):
        return DataLoader(_BatchFetch(dataset), sampler=batch_sampler, batch_size=None, **kw)
    return DataLoader(dataset, batch_sampler=batch_sampler, collate_fn=collate_fn, **kw)


@dataclass
class TrainResult:
    step: int
    checkpoint: Path
    history: list[dict] = field(default_factory=list)  # CSV rows of this call
    ema: EMA | None = None


def _fused_if_supported(params: list[torch.Tensor], device: torch.device) -> dict:
    """AdamW's fused kernel where torch has one (CPU and CUDA, floating dense parameters): the
    per-parameter Python loop of the default is most of the optimiser's time for small heads
    (benchmarks/train_step_overheads.py)."""
    ok = device.type in ("cpu", "cuda") and all(p.is_floating_point() and not p.is_sparse for p in params)
    return {"fused": True} if ok else {}


# ---------------------------------------------------------------------- trainer
class Trainer:
    """Train ``module`` (anything with ``compute_loss(batch)``) on ``train_set``.

    ``param_groups``: AdamW groups as ``[{"params": [...], "lr": ...}, ...]``; default: every
    parameter that requires grad at ``cfg.optim.lr``.  ``hooks`` are called as
    ``hook(step, loss)`` after every optimisation step (tests use one to simulate a crash).
    """

    def __init__(self, module: nn.Module, train_set: Dataset, cfg: TrainConfig, out_dir: str | os.PathLike,
                 val_set: Dataset | None = None, param_groups: list[dict] | None = None,
                 collate_fn: Callable = default_collate, hooks: Iterable[Callable[[int, float], None]] = (),
                 name: str = "train"):
        from accelerate import Accelerator
        from accelerate.state import AcceleratorState
        from accelerate.utils import DistributedDataParallelKwargs

        self.cfg, self.module, self.name = cfg, module, name
        self.out_dir = Path(out_dir)
        self.ckpt_root = self.out_dir / "checkpoints"
        self.hooks = list(hooks)
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        cpu = on_cpu(cfg)
        probe = torch.device("cpu" if cpu else "cuda")
        mixed = "bf16" if precision.resolve(cfg.precision, probe, "training") == "bf16" else "no"
        # several trainers in one process (the stages, tests), each with its own precision; the
        # process group (accelerate's PartialState) is kept
        AcceleratorState._reset_state()
        # DDP must be told that a loss may leave trainable parameters without a gradient (DINOv2's
        # mask token serves masked-image pretraining only); one process is unaffected
        ddp = DistributedDataParallelKwargs(find_unused_parameters=True)
        self.accelerator = Accelerator(cpu=cpu, mixed_precision=mixed, kwargs_handlers=[ddp])
        self.precision = mixed
        acc = self.accelerator

        trainable = [p for p in module.parameters() if p.requires_grad]
        if not trainable:
            raise ConfigError(f"{name}: the module has no trainable parameters")
        groups = param_groups or [{"params": trainable, "lr": cfg.optim.lr}]
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(groups, lr=o.lr, betas=tuple(o.betas), eps=o.eps,
                                           weight_decay=o.weight_decay,
                                           **_fused_if_supported(trainable, probe))
        self.sampler = ResumableBatchSampler(len(train_set), cfg.batch_size, cfg.seed, acc.process_index,
                                             acc.num_processes)
        self.total_steps = cfg.max_steps or cfg.epochs * self.sampler.batches_per_epoch
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, warmup_cosine(o.warmup_steps, self.total_steps, o.schedule))
        self.objective, self.optimizer = acc.prepare(_Objective(module), self.optimizer)
        self._trainable = trainable  # clipped with foreach kernels: no per-step module traversal
        self.train_set, self.val_set, self.collate_fn = train_set, val_set, collate_fn
        self.ema = EMA(module, cfg.ema) if cfg.ema.enabled else None
        if acc.process_index > 0:
            # each process's share of a global batch draws its own noise (diffusion timesteps and
            # noise, augmentations), as one process drawing for the whole batch would; rank 0 keeps
            # the caller's stream, so one process trains as it always did
            seed_all(cfg.seed * 1_000_003 + acc.process_index)
        self.step = 0
        self._window: list[float] = []
        self._writers = None

    def _clip_gradients(self, max_norm: float) -> torch.Tensor:
        from accelerate.utils import DistributedType

        acc = self.accelerator
        if acc.distributed_type != DistributedType.NO or acc.scaler is not None:
            return acc.clip_grad_norm_(self._trainable, max_norm)  # unscales / reduces as accelerate must
        return torch.nn.utils.clip_grad_norm_(self._trainable, max_norm, foreach=True)

    # ------------------------------------------------------------------ loaders
    def _loader(self) -> DataLoader:
        # a private generator: creating an iterator must not draw from the global RNG (exact resume),
        # and worker seeds depend only on where in the data order the iterator starts
        g = torch.Generator().manual_seed(self.cfg.seed * 7919 + self.sampler.epoch * 100_003 + self.sampler.position
                                          + 1_000_000_007 * self.accelerator.process_index)
        return batch_loader(self.train_set, self.sampler, self.collate_fn, generator=g,
                            num_workers=self.cfg.num_workers, pin_memory=self.accelerator.device.type == "cuda")

    def _to_device(self, batch):
        dev = self.accelerator.device
        if isinstance(batch, dict):
            return {k: self._to_device(v) for k, v in batch.items()}
        return batch.to(dev, non_blocking=True) if isinstance(batch, torch.Tensor) else batch

    # ------------------------------------------------------------------ main loop
    def fit(self, resume: bool = False) -> TrainResult:
        acc, cfg = self.accelerator, self.cfg
        existing = latest_checkpoint(self.ckpt_root)
        if existing is not None and not resume:
            raise ConfigError(f"{self.out_dir}: already holds checkpoints (latest {existing.name}); "
                              "pass --resume to continue, or choose another --out")
        if existing is not None:
            self._load(existing)
        self._open_logs()
        history: list[dict] = []
        t_start = time.perf_counter()
        t_last, samples_since = time.perf_counter(), 0
        grad_norm = float("nan")
        bar = None
        if cfg.logging.progress_bar and acc.is_main_process:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc=self.name, dynamic_ncols=True)
        self.objective.train()
        while self.step < self.total_steps:
            for batch in self._loader():
                self.sampler.position += 1  # consumed (the loader may prefetch further)
                batch = self._to_device(batch)
                with acc.autocast():
                    loss = self.objective(batch)
                if not torch.isfinite(loss):
                    raise FloatingPointError(f"{self.name}: loss is {loss.item()} at step {self.step}")
                acc.backward(loss)
                if cfg.optim.grad_clip > 0:
                    grad_norm = float(self._clip_gradients(cfg.optim.grad_clip))
                self.optimizer.step()
                self.scheduler.step()
                self.optimizer.zero_grad(set_to_none=True)
                if self.ema is not None:
                    self.ema.update(self.module)
                self.step += 1
                value = float(loss.detach())
                self._window.append(value)
                samples_since += len(next(iter(batch.values()))) if isinstance(batch, dict) else cfg.batch_size
                if bar is not None:
                    now = time.perf_counter()
                    sps = samples_since / max(1e-9, now - t_last)
                    bar.set_postfix(loss=f"{value:.4f}", sps=f"{sps:.0f}", refresh=False)
                    bar.update(1)
                val_loss = None
                if self._val_due():
                    val_loss = self.validate()
                if self.step % cfg.logging.every_steps == 0 or self.step == self.total_steps or val_loss is not None:
                    now = time.perf_counter()
                    row = {"step": self.step, "epoch": self.sampler.epoch, "loss": self._mean_loss(),
                           "lr": self.scheduler.get_last_lr()[0], "grad_norm": grad_norm,
                           "val_loss": "" if val_loss is None else val_loss,
                           "samples_per_s": samples_since * acc.num_processes / max(1e-9, now - t_last),
                           "wall_s": now - t_start}
                    self._window = []
                    t_last, samples_since = now, 0
                    self._log(row)
                    history.append(row)
                for hook in self.hooks:
                    hook(self.step, value)
                if self.step % cfg.checkpoint_every_steps == 0 or self.step == self.total_steps:
                    self.save_checkpoint()
                if self.step >= self.total_steps:
                    break
            else:
                self.sampler.epoch += 1
                self.sampler.position = 0
                continue
            if self.sampler.position >= self.sampler.batches_per_epoch:
                self.sampler.epoch += 1
                self.sampler.position = 0
        if bar is not None:
            bar.close()
        self._close_logs()
        ckpt = latest_checkpoint(self.ckpt_root)
        if ckpt is None or checkpoint_step(ckpt) != self.step:
            ckpt = self.save_checkpoint()
        return TrainResult(self.step, ckpt, history, self.ema)

    def _mean_loss(self) -> float:
        """The mean loss of the steps since the last row, over every process's share of the global
        batches (each rank holds as many steps; shards are equal, so this is the global batch mean)."""
        mean = float(np.mean(self._window))
        if self.accelerator.num_processes == 1:
            return mean
        t = torch.tensor([mean], dtype=torch.float64, device=self.accelerator.device)
        return float(self.accelerator.reduce(t, reduction="mean"))

    def _val_due(self) -> bool:
        if self.val_set is None or len(self.val_set) == 0:
            return False
        every = self.cfg.val_every_steps or self.sampler.batches_per_epoch
        return self.step % every == 0 or self.step == self.total_steps

    @torch.no_grad()
    def validate(self) -> float:
        """Mean loss over the first ``val_batches`` batches in a fixed order and a fixed noise seed,
        without touching the training RNG stream."""
        losses = []
        order = BatchSampler(SequentialSampler(range(len(self.val_set))), self.cfg.batch_size, drop_last=False)
        loader = batch_loader(self.val_set, order, self.collate_fn)
        self.objective.eval()
        cuda = [torch.cuda.current_device()] if self.accelerator.device.type == "cuda" else []
        with torch.random.fork_rng(devices=cuda):  # leaves the training stream (CPU and this GPU) as it was
            torch.manual_seed(self.cfg.seed + 12345)
            for i, batch in enumerate(loader):
                if i >= self.cfg.val_batches:
                    break
                with self.accelerator.autocast():
                    losses.append(float(self.objective(self._to_device(batch))))
        self.objective.train()
        return float(np.mean(losses)) if losses else float("nan")

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> Path:
        acc = self.accelerator
        final = self.ckpt_root / f"step_{self.step:08d}"
        others = []
        if acc.num_processes > 1:  # the other processes' RNG states and loss windows, written by rank 0
            from accelerate.utils import gather_object

            others = gather_object([self._process_state()])[1:]
        acc.wait_for_everyone()
        if acc.is_main_process:
            with atomic_dir(final) as tmp:  # the same step saved twice (final == periodic) replaces it
                self._write_checkpoint(tmp, others)
                _fsync_dir(tmp)
            _fsync_dir(self.ckpt_root)
            self._prune()
        acc.wait_for_everyone()
        return final

    def _process_state(self) -> dict:
        """What differs between processes: the RNG states and the loss window of this one."""
        return {**rng_state(cuda=self.accelerator.device.type == "cuda"), "window": list(self._window)}

    def _write_checkpoint(self, tmp: Path, others: list[dict] = ()) -> None:
        save_file(_plain_tensors(self.module.state_dict()), str(tmp / "model.safetensors"))
        if self.ema is not None:
            save_file(_plain_tensors(self.ema.state_dict()), str(tmp / "ema.safetensors"))
        torch.save({"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict()},
                   tmp / "optimizer.pt")
        mine = rng_state()
        rng = {"torch": mine["torch"]}
        if torch.cuda.is_available():
            rng.update({f"cuda{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())})
        for rank, other in enumerate(others, start=1):
            rng[f"torch_rank{rank}"] = other["torch"]
            if "cuda" in other:
                rng[f"cuda_rank{rank}"] = other["cuda"]
        save_file(rng, str(tmp / "rng.safetensors"))
        state = {
            "step": self.step, "sampler": self.sampler.state_dict(), "total_steps": self.total_steps,
            "ema_step": None if self.ema is None else self.ema.step, "window": self._window,
            "numpy_rng": mine["numpy_rng"], "python_rng": mine["python_rng"],
            "world_size": self.accelerator.num_processes, "precision": self.precision,
            "other_processes": [{k: o[k] for k in ("window", "numpy_rng", "python_rng")} for o in others],
        }
        (tmp / "trainer_state.json").write_text(json.dumps(state))

    def _prune(self) -> None:
        ckpts = list_checkpoints(self.ckpt_root)
        for old in ckpts[:-self.cfg.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        # temp and moved-aside folders of a killed save (none is in flight here: only this
        # process writes checkpoints, one at a time)
        for stale in [*self.ckpt_root.glob(".step_*.tmp"), *self.ckpt_root.glob(".step_*.old")]:
            shutil.rmtree(stale, ignore_errors=True)

    def _load(self, ckpt: Path) -> None:
        state = json.loads((ckpt / "trainer_state.json").read_text())
        if state["world_size"] != self.accelerator.num_processes:
            raise ConfigError(f"{ckpt}: written with {state['world_size']} processes, resuming with "
                              f"{self.accelerator.num_processes}; exact resume needs the same number")
        self.module.load_state_dict(self._saved_weights(ckpt / "model.safetensors"))
        if self.ema is not None:
            self.ema.load_state_dict(self._saved_weights(ckpt / "ema.safetensors"), state["ema_step"])
        opt = torch.load(ckpt / "optimizer.pt", map_location="cpu", weights_only=True)
        self.optimizer.load_state_dict(opt["optimizer"])
        self.scheduler.load_state_dict(opt["scheduler"])
        rng = load_file(str(ckpt / "rng.safetensors"))
        rank = self.accelerator.process_index
        if rank > 0 and len(state.get("other_processes", [])) >= rank:  # else (older checkpoints): rank 0's
            proc = {**state["other_processes"][rank - 1], "torch": rng[f"torch_rank{rank}"]}
            if f"cuda_rank{rank}" in rng and self.accelerator.device.type == "cuda":
                proc["cuda"] = rng[f"cuda_rank{rank}"]
        else:
            proc = {**state, "torch": rng["torch"]}
            if torch.cuda.is_available() and "cuda0" in rng:
                cuda = [rng[f"cuda{i}"] for i in range(torch.cuda.device_count()) if f"cuda{i}" in rng]
                torch.cuda.set_rng_state_all(cuda)
        set_rng_state(proc)
        self.sampler.load_state_dict(state["sampler"])
        self.step = int(state["step"])
        self._window = list(proc["window"])
        if self.sampler.position >= self.sampler.batches_per_epoch:
            self.sampler.epoch += 1
            self.sampler.position = 0
        if self.accelerator.is_main_process:
            _truncate_csv(self.out_dir / "log.csv", self.step)

    def _saved_weights(self, path: Path) -> dict[str, torch.Tensor]:
        """A checkpoint's weights; frozen tensors it lacks keep their current values (a stage-2
        checkpoint written before its frozen encoder travelled with the trained module)."""
        saved = load_file(str(path))
        frozen = {n for n, p in self.module.named_parameters() if not p.requires_grad}
        current = self.module.state_dict()
        return {**{k: v for k, v in current.items() if k in frozen and k not in saved}, **saved}

    # ------------------------------------------------------------------ logs
    def _open_logs(self) -> None:
        if not self.accelerator.is_main_process:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / "log.csv"
        new = not path.exists() or path.stat().st_size == 0
        self._csv_file = open(path, "a", newline="")
        self._csv = csv.DictWriter(self._csv_file, fieldnames=CSV_FIELDS)
        if new:
            self._csv.writeheader()
        self._writers = []
        lg = self.cfg.logging
        if lg.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise ConfigError("train.logging.tensorboard: the tensorboard package is not installed") from None
            self._writers.append(("tb", SummaryWriter(str(self.out_dir / "tensorboard"))))
        if lg.wandb:
            try:
                import wandb
            except ImportError:
                raise ConfigError("train.logging.wandb: the wandb package is not installed") from None
            self._writers.append(("wandb", wandb.init(project=lg.wandb_project, name=self.name, dir=str(self.out_dir),
                                                      resume="allow")))

    def _log(self, row: dict) -> None:
        if not self.accelerator.is_main_process:
            return
        self._csv.writerow(row)
        self._csv_file.flush()
        os.fsync(self._csv_file.fileno())
        for kind, w in self._writers or []:
            scalars = {k: v for k, v in row.items() if k not in ("step",) and v != ""}
            if kind == "tb":
                for k, v in scalars.items():
                    w.add_scalar(f"{self.name}/{k}", v, row["step"])
            else:
                w.log({f"{self.name}/{k}": v for k, v in scalars.items()}, step=row["step"])

    def _close_logs(self) -> None:
        if getattr(self, "_csv_file", None) is not None:
            self._csv_file.close()
            self._csv_file = None
        for kind, w in self._writers or []:
            w.close() if kind == "tb" else w.finish()
        self._writers = None


# ---------------------------------------------------------------------- helpers
def list_checkpoints(root: str | os.PathLike) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        return []
    return sorted((p for p in root.glob("step_*") if (p / "trainer_state.json").exists()), key=checkpoint_step)


def latest_checkpoint(root: str | os.PathLike) -> Path | None:
    ckpts = list_checkpoints(root)
    return ckpts[-1] if ckpts else None


def checkpoint_step(path: Path) -> int:
    return int(path.name.split("_")[-1])


def _plain_tensors(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in sd.items()}


def _fsync_dir(path: Path) -> None:
    for f in path.iterdir() if path.is_dir() else []:
        if f.is_file():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
    try:
        fd = os.open(path, os.O_RDONLY)
        os.fsync(fd)
        os.close(fd)
    except OSError:
        pass


def _truncate_csv(path: Path, step: int) -> None:
    """Drop CSV rows logged after ``step`` (they belong to the part of the run that was lost)."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    keep = [r for r in rows if r.get("step", "").isdigit() and int(r["step"]) <= step]
    with atomic_open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(keep)
