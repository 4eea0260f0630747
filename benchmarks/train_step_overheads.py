"""Where a CPU training step of the small low-dim heads goes, before and after the trainer's fused paths.

    python benchmarks/train_step_overheads.py [--steps 30] [--threads 1] [--demos 4]

Generates a few battery handheld demos, builds the `configs/cpu` base expert exactly as stage 1 does
and times, per step at batch 64: fetching + collating the batch, forward + backward, gradient
clipping, the AdamW step and the EMA update.  Each is timed two ways in the same run: the
reference (samples fetched one by one and stacked, aten's mish in the U-Net, torch's default
per-parameter AdamW loop, clipping over ``module.parameters()``, an EMA that walks ``state_dict()``
every step) against what the trainer now does (the dataset's vectorised ``get_batch``,
``unet1d.mish``'s one-exp CPU pass, fused AdamW, foreach clipping over a cached list, foreach EMA
lerp).  Prints figures and ratios; asserts nothing.  Run it on a quiet machine: other processes
skew both columns.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from unittest import mock

import torch
import torch.nn.functional as F


def _time(fn, steps: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(steps):
        t = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t) * 1e3)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--demos", type=int, default=4)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from bridge.eval.bench import training_config
    from bridge.eval.presets import get_preset
    from bridge.models import unet1d
    from bridge.policy import BridgePolicy
    from bridge.sim import demos
    from bridge.training import stages
    from bridge.training.ema import EMA
    from bridge.training.trainer import _fused_if_supported, default_collate

    tmp = tempfile.mkdtemp(prefix="bench-train-")
    path = os.path.join(tmp, "base.zarr")
    demos.generate("battery", "handheld", args.demos, seed=0, out=path, progress=False)
    cfg = training_config(get_preset("demo"), "base", progress=False)
    ds = stages._dataset(cfg, [path], "observed")
    pcfg = cfg.policy
    pcfg.support, pcfg.router, pcfg.name = None, None, "base"
    stages._fit_policy_to_data(pcfg, ds)
    torch.manual_seed(0)
    policy = BridgePolicy(pcfg, {"base": ds.normalizer})
    module = stages.ExpertObjective(policy.experts["base"]).train()
    params = [p for p in module.parameters() if p.requires_grad]
    B = cfg.train.batch_size
    g = torch.Generator().manual_seed(0)
    idx = lambda: torch.randint(len(ds), (B,), generator=g).tolist()  # noqa: E731
    batch = default_collate([ds[i] for i in idx()])
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {B}, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cpus; {len(ds)} samples; trainable {sum(p.numel() for p in params) / 1e6:.2f} M "
          f"params in {len(params)} tensors")

    def fwd_bwd():
        for p in params:
            p.grad = None
        module.compute_loss(batch).backward()

    def fwd_bwd_aten_mish():  # the same pass with aten's mish (what the U-Net used before unet1d.mish)
        with mock.patch.object(unet1d, "mish", F.mish):
            fwd_bwd()

    fwd_bwd()
    rows = [("batch fetch + collate", _time(lambda: default_collate([ds[i] for i in idx()]), args.steps),
             _time(lambda: ds.get_batch(idx()), args.steps)),
            ("forward + backward", _time(fwd_bwd_aten_mish, args.steps), _time(fwd_bwd, args.steps))]

    o = cfg.train.optim
    plain = torch.optim.AdamW(params, lr=o.lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay)
    fused = torch.optim.AdamW(params, lr=o.lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay,
                              **_fused_if_supported(params, torch.device("cpu")))
    rows.append(("AdamW step", _time(plain.step, args.steps), _time(fused.step, args.steps)))
    rows.append(("clip grad norm",
                 _time(lambda: torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0), args.steps),
                 _time(lambda: torch.nn.utils.clip_grad_norm_(params, 1.0, foreach=True), args.steps)))

    def ema_reference(ema: EMA):  # the per-tensor walk of the state dict
        d = ema.decay()
        ema.step += 1
        trainable = {n for n, p in module.named_parameters() if p.requires_grad}
        with torch.no_grad():
            for name, value in module.state_dict().items():
                s = ema.shadow[name]
                if name in trainable and value.is_floating_point():
                    s.mul_(d).add_(value.detach().to(s.dtype), alpha=1.0 - d)
                else:
                    s.copy_(value)

    ref, new = EMA(module, cfg.train.ema), EMA(module, cfg.train.ema)
    rows.append(("EMA update", _time(lambda: ema_reference(ref), args.steps),
                 _time(lambda: new.update(module), args.steps)))

    print(f"\n{'per step (median ms)':24s} {'reference':>10s} {'trainer':>10s} {'ratio':>7s}")
    before = after = 0.0
    for name, a, b in rows:
        b_ = a if b is None else b
        before, after = before + a, after + b_
        ratio = "" if b is None else f"{a / b:6.2f}x"
        print(f"{name:24s} {a:10.1f} {b_:10.1f} {ratio:>7s}")
    print(f"{'whole step':24s} {before:10.1f} {after:10.1f} {before / after:6.2f}x")


if __name__ == "__main__":
    main()
