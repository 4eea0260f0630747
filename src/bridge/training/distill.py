"""Distillation of a trained expert's diffusion head into a few-step student (Consistency Policy,
Prasad et al., RSS 2024; the discrete form of Song et al. 2023 and of latent consistency models).

The student starts as a copy of the head's noise model and learns to map a noisy chunk at a
timestep of the teacher's DDIM grid straight to the end of the teacher's deterministic (eta 0)
DDIM path through it.  Two ways to get that target (``DistillConfig.method``):

* ``consistency``: per sample, a training chunk a0 noised to x_t at a grid timestep t; the
  teacher's DDIM step takes x_t to the next grid timestep s; the target is the EMA student's clean
  chunk from (x_s, s), or the teacher's own clean chunk when t is the grid's last step (at the
  clean end the map is the identity).  One teacher evaluation per sample, but the target is
  bootstrapped through up to 16 grid steps of the student's own error.
* ``direct``: only at the timesteps the student samples at, the teacher runs its whole remaining
  DDIM path from x_t (from pure noise at the first one, as at run time) and its endpoint is the
  target (knowledge distillation, Luhman & Luhman 2021).  Up to 16 teacher evaluations per
  sample, no bootstrapping.  With ``teacher_eta`` 1 the teacher's path is its stochastic sampler
  (the one the cpu heads run) and the student regresses the mean of its samples given x_t.
  ``teacher_samples`` K > 1 averages K such samples from the same x_t into the target.
  With ``pairs`` > 0 the teacher's paths are made once, that many, and the student trains on
  them pass after pass (Luhman & Luhman's dataset of teacher samples): the teacher's cost is
  fixed instead of growing with the steps.

The loss is the masked mean squared error between the student's clean chunk from (x_t, t) and the
target.  The student's output is the clean chunk itself by default (``student_prediction``
sample; see ``HeadConfig.student_prediction``).  At run time the student samples in one or a few
evaluations (``HeadConfig.consistency_timesteps``) instead of the teacher's 16.

    bridge train distill --checkpoint runs/base --data data/battery_base.zarr --out runs/base_cd \\
        [--expert base] [--steps 2000] [--timesteps 45,21] [--method direct|consistency] [--pairs N]

The checkpoint written carries both samplers: the teacher's noise model (DDIM) and the student
(``head.sampler`` consistency by default; ``set_sampler(kind="ddim")`` goes back).  The encoder, the
adapters, the normalisers and every other expert stay as they were.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bridge.errors import ConfigError


@dataclass
class DistillConfig:
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    grad_clip: float = 1.0
    target_ema: float = 0.95  # the target network's EMA of the student (latent consistency models)
    timesteps: tuple[int, ...] | None = None  # where the student samples; None: the grid's first and middle
    method: str = "direct"  # direct (the teacher's whole path) | consistency (one teacher step, bootstrapped)
    student_prediction: str = "sample"  # sample | epsilon: what the student's output is
    # direct method: the teacher's DDIM eta along its path.  0: the target is its deterministic
    # sample from x_t; 1: a stochastic sample (the sampler the cpu heads run), so the student learns
    # the mean of the teacher's samples given x_t
    teacher_eta: float = 0.0
    # direct method at teacher_eta > 0: the target is the mean of this many teacher paths from the
    # same x_t, each with its own injected noise.  One path is an unbiased but noisy target for the
    # mean the student regresses, and on a fixed set of pairs, seen pass after pass, the student can
    # fit that noise; K paths cut the target's variance K-fold for K times the teacher's cost
    teacher_samples: int = 1
    # direct method: make this many teacher paths once and train on them (0: a fresh path for
    # every sample).  The teacher's cost then no longer grows with the steps; each path is seen
    # steps * batch_size / pairs times
    pairs: int = 0
    # the loss on the chunk's first prefix_steps at full weight and on the rest at tail_weight: a
    # policy call executes only the chunk's first actions before the next one (at replanning every
    # 0.4 s, 4 of the 24), so the student's capacity goes where its output is used.  0: every step alike
    prefix_steps: int = 0
    tail_weight: float = 0.1
    # the student written is an EMA of its weights (the experts' schedule, training.config.EMAConfig)
    # instead of its last iterate: a final iterate carries the noise of its last few minibatches
    ema: bool = False
    seed: int = 0
    log_every: int = 100


def grid(head) -> torch.Tensor:
    """The teacher's DDIM timesteps (decreasing), the discretisation the student learns along."""
    return head.sample_scheduler.timesteps.to(torch.long).clone()


@torch.no_grad()
def teacher_step(head, x: torch.Tensor, t: torch.Tensor, s: torch.Tensor, cond: torch.Tensor, eta: float = 0.0,
                 noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_s, x0): the teacher's DDIM step from ``x`` at ``t`` to ``s`` (-1: the clean end), the step
    its own sampler takes (diffusers' DDIM: the clean chunk clipped, the noise the network's own,
    not re-derived from the clipped chunk), so a path of them ends at the teacher's sample.  At
    ``eta`` > 0 the step adds ``noise`` (standard normal, like x) at DDIM's posterior scale."""
    x0, eps = head.predict_x0(head.unet, x, t, cond=cond)
    ab_s = head.alpha_bar(s).view(-1, 1, 1)
    if not eta:
        return ab_s.sqrt() * x0 + (1 - ab_s).sqrt() * eps, x0
    ab_t = head.alpha_bar(t).view(-1, 1, 1)
    std = eta * ((1 - ab_s) / (1 - ab_t) * (1 - ab_t / ab_s)).clamp(min=0).sqrt()
    return ab_s.sqrt() * x0 + (1 - ab_s - std**2).clamp(min=0).sqrt() * eps + std * noise, x0


def consistency_loss(head, target_net, a0: torch.Tensor, cond: torch.Tensor, pad: torch.Tensor | None,
                     generator: torch.Generator | None = None, weights: torch.Tensor | None = None) -> torch.Tensor:
    """The distillation loss of one batch (see the module docstring)."""
    g = grid(head).to(a0.device)
    B = a0.shape[0]
    n = torch.randint(0, len(g), (B,), generator=generator, device=a0.device)
    t = g[n]
    s = torch.where(n + 1 < len(g), g[(n + 1).clamp(max=len(g) - 1)], torch.full_like(t, -1))
    noise = torch.randn(a0.shape, generator=generator, device=a0.device)
    ab_t = head.alpha_bar(t).view(-1, 1, 1)
    x_t = ab_t.sqrt() * a0 + (1 - ab_t).sqrt() * noise
    with torch.no_grad():
        x_s, x0_teacher = teacher_step(head, x_t, t, s, cond)
        target_x0, _ = head.predict_x0(target_net, x_s, s.clamp(min=0), cond=cond,
                                       prediction=head.cfg.student_prediction)
        target = torch.where((s >= 0).view(-1, 1, 1), target_x0, x0_teacher)
    pred, _ = head.predict_x0(head.student, x_t, t, cond=cond, prediction=head.cfg.student_prediction)
    return _masked_mse(pred, target, pad, weights)


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, pad: torch.Tensor | None,
                weights: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over the chunk's unpadded steps, each step weighted by ``weights`` (H,)."""
    err = (pred - target) ** 2
    if pad is None and weights is None:
        return err.mean()
    keep = torch.ones(err.shape[:2], dtype=err.dtype, device=err.device) if pad is None else \
        (~pad.bool()).to(err.dtype)
    if weights is not None:
        keep = keep * weights.to(err.dtype)[None, :]
    keep = keep.unsqueeze(-1)
    return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp(min=1e-8)


def step_weights(horizon: int, prefix_steps: int, tail_weight: float) -> torch.Tensor | None:
    """(H,) loss weights over a chunk: 1 on its first ``prefix_steps`` (the actions executed before
    the next policy call), ``tail_weight`` after; None (every step alike) when prefix_steps is 0."""
    if not prefix_steps:
        return None
    w = torch.full((horizon,), float(tail_weight))
    w[:prefix_steps] = 1.0
    return w


@torch.no_grad()
def teacher_endpoint(head, x: torch.Tensor, start: torch.Tensor, cond: torch.Tensor, eta: float = 0.0,
                     generator: torch.Generator | None = None, samples: int = 1) -> torch.Tensor:
    """The clean end of the teacher's DDIM path (at ``eta``) from ``x`` (B, H, A), row i entering
    the grid at index ``start[i]`` (its x is at timestep ``grid[start[i]]``); each grid step runs the
    teacher on the rows already on the path only.  At ``eta`` > 0, the mean of the ends of
    ``samples`` paths from each row, each with its own injected noise."""
    if samples > 1 and eta:
        B = x.shape[0]  # the K paths of row i are rows i, i + B, ..., i + (K-1) B of one batch
        ends = teacher_endpoint(head, x.repeat((samples,) + (1,) * (x.dim() - 1)), start.repeat(samples),
                                cond.repeat((samples,) + (1,) * (cond.dim() - 1)), eta=eta, generator=generator)
        return ends.view(samples, B, *x.shape[1:]).mean(0)
    g = grid(head).to(x.device)
    x = x.float().clone()
    for k in range(int(start.min()), len(g)):
        rows = (start <= k).nonzero().squeeze(-1)
        t = g[k].expand(len(rows))
        s = g[k + 1].expand(len(rows)) if k + 1 < len(g) else torch.full_like(t, -1)
        noise = torch.randn(x[rows].shape, generator=generator, device=x.device) if eta else None
        x_s, x0 = teacher_step(head, x[rows], t, s, cond[rows], eta=eta, noise=noise)
        x[rows] = x0 if k + 1 == len(g) else x_s
    return x


def direct_pairs(head, a0: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None = None,
                 eta: float = 0.0, samples: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(x_t, t, target) of one batch for the ``direct`` method: each row at one of the student's
    timesteps, the first from pure noise (what the sampler starts from), the others from a0 noised
    to that level; the target is the teacher's endpoint from there (see the module docstring), at
    ``eta`` > 0 the mean of ``samples`` endpoints."""
    g = grid(head).tolist()
    ts = list(head.cfg.consistency_timesteps)
    B = a0.shape[0]
    k = torch.randint(0, len(ts), (B,), generator=generator, device=a0.device)
    t = torch.tensor(ts, device=a0.device)[k]
    start = torch.tensor([g.index(v) for v in ts], device=a0.device)[k]
    noise = torch.randn(a0.shape, generator=generator, device=a0.device)
    ab = head.alpha_bar(t).view(-1, 1, 1)
    x_t = torch.where((k == 0).view(-1, 1, 1), noise, ab.sqrt() * a0 + (1 - ab).sqrt() * noise)
    return x_t, t, teacher_endpoint(head, x_t, start, cond, eta=eta, generator=generator, samples=samples)


def student_loss(head, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, target: torch.Tensor,
                 pad: torch.Tensor | None, weights: torch.Tensor | None = None) -> torch.Tensor:
    pred, _ = head.predict_x0(head.student, x_t, t, cond=cond, prediction=head.cfg.student_prediction)
    return _masked_mse(pred, target, pad, weights)


def direct_loss(head, a0: torch.Tensor, cond: torch.Tensor, pad: torch.Tensor | None,
                generator: torch.Generator | None = None, eta: float = 0.0,
                weights: torch.Tensor | None = None, samples: int = 1) -> torch.Tensor:
    """The ``direct`` method's loss of one batch, on fresh teacher paths."""
    x_t, t, target = direct_pairs(head, a0, cond, generator, eta, samples)
    return student_loss(head, x_t, t, cond, target, pad, weights)


class PairSet:
    """A fixed set of (x_t, t, conditioning, teacher endpoint, pad mask) rows, made once by the
    teacher: Luhman & Luhman's dataset of teacher samples.  Each teacher path costs up to 16
    network evaluations and a student step one forward and backward, so when a path is reused r
    times the distillation's teacher cost falls r-fold."""

    def __init__(self, head, batches, n: int, generator: torch.Generator, eta: float = 0.0, log=None,
                 samples: int = 1):
        parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("x", "t", "cond", "target", "pad")}
        have, t0 = 0, time.time()
        for a0, cond, pad in batches:
            x_t, t, target = direct_pairs(head, a0, cond, generator, eta, samples)
            keep = min(len(a0), n - have)
            for k, v in zip(("x", "t", "cond", "target"), (x_t, t, cond, target)):
                parts[k].append(v[:keep].detach())
            parts["pad"].append((torch.zeros(a0.shape[:2], dtype=torch.bool) if pad is None else pad.bool())[:keep])
            have += keep
            if log is not None and (len(parts["x"]) % 50 == 0 or have >= n):
                log(f"distill: {have}/{n} teacher pairs ({time.time() - t0:.0f} s)")
            if have >= n:
                break
        if have < n:
            raise ConfigError(f"distill: the data gave {have} teacher pairs, not the {n} asked for")
        self.rows = {k: torch.cat(v) for k, v in parts.items()}
        self.n, self.seconds = n, time.time() - t0

    def batches(self, batch_size: int, generator: torch.Generator):
        """Minibatches drawn without replacement, pass after pass, as (x_t, t, cond, target, pad)."""
        while True:
            order = torch.randperm(self.n, generator=generator)
            for i in range(0, self.n - batch_size + 1 if self.n >= batch_size else 1, batch_size):
                idx = order[i:i + batch_size]
                r = self.rows
                yield r["x"][idx], r["t"][idx], r["cond"][idx], r["target"][idx], r["pad"][idx]


def default_timesteps(head, n: int = 2) -> list[int]:
    """``n`` student timesteps spread over the teacher's grid, the first where pure noise starts."""
    g = grid(head).tolist()
    idx = np.linspace(0, len(g) - 1, n + 1)[:-1].round().astype(int)
    return [int(g[i]) for i in idx]


def train_student(head, batches, cfg: DistillConfig, log=print, name: str = "head") -> dict:
    """Distil ``head``'s noise model into a student on ``batches`` (an iterable yielding
    (normalised action chunk, conditioning, pad mask or None), as long as the steps need);
    returns the loss log.  Only the student learns."""
    timesteps = list(cfg.timesteps) if cfg.timesteps else default_timesteps(head)
    if cfg.method not in ("direct", "consistency"):
        raise ConfigError(f"distill: method must be 'direct' or 'consistency', got {cfg.method!r}")
    if not 0.0 <= cfg.teacher_eta <= 1.0:
        raise ConfigError(f"distill: teacher eta must be in [0, 1], got {cfg.teacher_eta}")
    if cfg.teacher_eta and cfg.method != "direct":
        raise ConfigError("distill: a teacher eta applies to the direct method only "
                          "(the consistency method follows the deterministic path)")
    if cfg.pairs and cfg.method != "direct":
        raise ConfigError("distill: precomputed teacher pairs apply to the direct method only "
                          "(the consistency method's target moves with the student)")
    if cfg.teacher_samples < 1 or (cfg.teacher_samples > 1 and not (cfg.method == "direct" and cfg.teacher_eta)):
        raise ConfigError(f"distill: teacher samples must be >= 1, and more than 1 only for the direct method at a "
                          f"teacher eta > 0 (a deterministic path has one endpoint), got {cfg.teacher_samples}")
    if cfg.pairs < 0:
        raise ConfigError(f"distill: pairs must be >= 0, got {cfg.pairs}")
    if not 0 <= cfg.prefix_steps <= head.horizon or not 0 <= cfg.tail_weight <= 1:
        raise ConfigError(f"distill: prefix steps must be in [0, {head.horizon}] and the tail weight in [0, 1], "
                          f"got {cfg.prefix_steps} and {cfg.tail_weight}")
    try:
        student = head.add_student(timesteps, prediction=cfg.student_prediction)
    except ValueError as e:
        raise ConfigError(f"distill: --timesteps: {e}") from None
    if cfg.method == "direct":
        g = grid(head).tolist()
        missing = [t for t in timesteps if t not in g]
        if missing:
            raise ConfigError(f"distill: timesteps {missing} are not on the teacher's DDIM grid {g} "
                              "(the direct method runs the teacher from them)")
    head.unet.requires_grad_(False)
    student.train()
    # the consistency method's bootstrap target: an EMA of the student (the direct one needs none)
    target_net = copy.deepcopy(student).requires_grad_(False) if cfg.method == "consistency" else None
    opt = torch.optim.AdamW(student.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = None
    if cfg.ema:
        from bridge.training.ema import EMA

        ema = EMA(student)
    gen = torch.Generator().manual_seed(cfg.seed)
    weights = step_weights(head.horizon, cfg.prefix_steps, cfg.tail_weight)
    pair_set = PairSet(head, batches, cfg.pairs, gen, eta=cfg.teacher_eta, log=log,
                       samples=cfg.teacher_samples) if cfg.pairs else None
    losses, t0 = [], time.time()

    def losses_of_steps():
        if pair_set is not None:
            for x_t, t, cond, target, pad in pair_set.batches(cfg.batch_size, gen):
                yield student_loss(head, x_t, t, cond, target, pad, weights)
            return
        for a0, cond, pad in batches:
            yield (direct_loss(head, a0, cond, pad, gen, eta=cfg.teacher_eta, weights=weights,
                               samples=cfg.teacher_samples)
                   if cfg.method == "direct" else consistency_loss(head, target_net, a0, cond, pad, gen, weights))

    for step, loss in enumerate(losses_of_steps(), start=1):
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(student.parameters(), cfg.grad_clip)
        opt.step()
        if target_net is not None:
            with torch.no_grad():
                for pt, ps in zip(target_net.parameters(), student.parameters()):
                    pt.lerp_(ps, 1.0 - cfg.target_ema)
        if ema is not None:
            ema.update(student)
        losses.append(loss.item())
        if log is not None and (step % cfg.log_every == 0 or step == cfg.steps):
            log(f"distill {name}: step {step}/{cfg.steps} loss {np.mean(losses[-cfg.log_every:]):.5f} "
                f"({time.time() - t0:.0f} s)")
        if step >= cfg.steps:
            break
    if ema is not None:
        ema.copy_to(student)
    student.eval().requires_grad_(False)
    head.set_sampler(kind="consistency")
    return {"steps": len(losses), "timesteps": timesteps, "method": cfg.method, "teacher_eta": cfg.teacher_eta,
            "teacher_samples": cfg.teacher_samples,
            "ema": cfg.ema, "seed": cfg.seed,
            "student_prediction": cfg.student_prediction, "pairs": cfg.pairs, "prefix_steps": cfg.prefix_steps,
            "tail_weight": cfg.tail_weight, "loss": losses,
            "seconds": time.time() - t0, "pair_seconds": pair_set.seconds if pair_set is not None else 0.0}


def distill_expert(policy, expert: str, dataset, cfg: DistillConfig, log=print) -> dict:
    """Distil ``policy.experts[expert]``'s head on batches of ``dataset`` (the expert's normalised
    training windows, conditioned through the frozen encoder and adapters)."""
    from torch.utils.data import DataLoader

    if expert not in policy.experts:
        raise ConfigError(f"distill: no expert {expert!r} in the checkpoint (have {sorted(policy.experts)})")
    ex = policy.experts[expert]
    policy.eval().requires_grad_(False)
    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=True, drop_last=len(dataset) > cfg.batch_size,
                        generator=torch.Generator().manual_seed(cfg.seed))

    def batches():
        while True:
            for batch in loader:
                with torch.no_grad():
                    cond = ex.batch_condition(batch)
                yield batch["action"].float(), cond, batch.get("action_is_pad")

    report = train_student(ex.head, batches(), cfg, log, name=expert)
    policy.set_sampler(expert, kind="consistency")  # and into the config the checkpoint saves
    return {"expert": expert, **report}


def expert_windows(checkpoint: str | Path, data, expert: str = "base", config: str | None = None):
    """(checkpoint folder, policy, its expert's normalised training windows on ``data``): what a
    trained head is distilled on, or its samplers compared on (``benchmarks/sampler_paths.py``).
    The windowing is the training config's beside the checkpoint (else the cpu preset's)."""
    from bridge.policy import BridgePolicy
    from bridge.training.config import load_config
    from bridge.training.stages import _dataset, resolve_checkpoint, validate_datasets

    ckpt = resolve_checkpoint(checkpoint, "policy")
    policy = BridgePolicy.from_pretrained(ckpt)
    if expert not in policy.experts:
        raise ConfigError(f"{ckpt}: no expert {expert!r} (have {sorted(policy.experts)})")
    beside = ckpt.parent / "config.yaml"
    preset = f"cpu/{'support' if expert == 'support' else 'base'}"
    exp = load_config(config or (str(beside) if beside.is_file() else preset))
    exp.policy = policy.cfg
    ex = policy.experts[expert]
    paths = validate_datasets(data, expert, need_desired=ex.cfg.target == "desired")
    ds = _dataset(exp, paths, "auto" if ex.cfg.target == "mixed" else ex.cfg.target, normalizer=ex.normalizer,
                  expert=expert)
    return ckpt, policy, ds, paths


def distill(checkpoint: str | Path, data, out: str | Path, expert: str = "base", cfg: DistillConfig | None = None,
            config: str | None = None) -> Path:
    """``bridge train distill``: load ``checkpoint``, distil one expert on ``data`` (the data it was
    trained on), write the checkpoint with both samplers to ``out/policy``."""
    from bridge.atomic_io import write_json_atomic

    cfg = cfg or DistillConfig()
    ckpt, policy, ds, paths = expert_windows(checkpoint, data, expert, config)
    torch.manual_seed(cfg.seed)
    report = distill_expert(policy, expert, ds, cfg)
    out = Path(out)
    path = policy.save_pretrained(out / "policy")
    write_json_atomic(out / "distill.json", {**{k: v for k, v in report.items() if k != "loss"},
                                             "final_loss": float(np.mean(report["loss"][-50:])),
                                             "checkpoint": str(ckpt), "data": [str(p) for p in paths],
                                             "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__}})
    return path
