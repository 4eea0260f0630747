"""How far each sampler of one trained head lands from the demonstrated chunk, offline.

    python benchmarks/sampler_paths.py CKPT --data DATA [--expert base] [--windows 256] [--draws 3] \\
        [--prefix 8] [--samplers 1:16,0:16,0:50[,student]]

CKPT is a trained checkpoint and DATA the replay buffer(s) its expert was trained on.  On the same
training windows (fixed by ``--seed``) every sampler (``ETA:STEPS`` for DDIM, ``student`` for the
distilled student of a ``bridge train distill`` checkpoint at all its timesteps) draws one chunk per window,
``--draws`` times with different noise, and the script prints the mean squared error, in the
expert's normalised action units, between the chunk's first ``--prefix`` steps (the actions a call
executes: 8 at the ``cpu`` preset's 0.8 s) and the demonstrated ones, with the spread over draws,
the spread of its chunks over the draws (the standard deviation across draws of the same window,
averaged: how much the sampler's output depends on its noise; 0 for a deterministic map), and the
share of values the sampler clipped at the normalised range's bound.  A sampler whose
closed-loop success lags (``benchmarks/sampler_study.py``) and whose chunks also lie further from
the demonstrations here is off the data already in free sampling, before any rollout.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--expert", default="base")
    ap.add_argument("--windows", type=int, default=256)
    ap.add_argument("--draws", type=int, default=3)
    ap.add_argument("--prefix", type=int, default=8, help="chunk steps compared (those a call executes)")
    ap.add_argument("--samplers", default="1:16,0:16,0:50",
                    help="ETA:STEPS,... DDIM samplers of the head; 'student': its distilled student")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import torch
    from torch.utils.data import DataLoader

    from bridge.errors import ConfigError
    from bridge.precision import cpu_model
    from bridge.training.distill import expert_windows

    torch.set_num_threads(1)
    samplers = []
    for spec in (s for s in args.samplers.split(",") if s):
        try:
            samplers.append(None if spec == "student" else tuple(float(v) for v in spec.split(":", 1)))
        except ValueError:
            sys.exit(f"--samplers: {spec!r} is not ETA:STEPS or student")
        if samplers[-1] is not None and (len(samplers[-1]) != 2 or samplers[-1][1] < 1):
            sys.exit(f"--samplers: {spec!r} is not ETA:STEPS (steps >= 1) or student")
    if args.windows < 1 or args.draws < 1 or args.prefix < 1:
        sys.exit("--windows, --draws and --prefix must be >= 1")
    try:
        ckpt, policy, ds, _ = expert_windows(args.checkpoint, args.data, args.expert)
    except ConfigError as e:
        sys.exit(str(e))
    policy.eval().requires_grad_(False)
    ex = policy.experts[args.expert]
    batch = next(iter(DataLoader(ds, batch_size=min(args.windows, len(ds)), shuffle=True,
                                 generator=torch.Generator().manual_seed(args.seed))))
    with torch.no_grad():
        cond = ex.batch_condition(batch)
    demo = batch["action"].float()[:, :args.prefix]
    head = ex.head
    print(f"{ckpt} ({args.expert}); {demo.shape[0]} training windows, first {args.prefix} of {head.horizon} steps, "
          f"{args.draws} draws; cpu {cpu_model()}, load {os.getloadavg()[0]:.1f}")
    print("| sampler | network evaluations | MSE to the demonstrated chunk (mean over draws, min-max) | "
          "spread over draws | clipped at the bound |")
    print("|---|---|---|---|---|")
    for spec in samplers:
        if spec is None:
            if head.cfg.consistency_timesteps is None:
                sys.exit(f"{ckpt}: expert {args.expert!r} has no distilled student (bridge train distill)")
            head.set_sampler(kind="consistency")
            name = f"student at {list(head.cfg.consistency_timesteps)}"
        else:
            head.set_sampler(num_inference_steps=int(spec[1]), eta=spec[0], kind="ddim")
            name = f"DDIM, eta {spec[0]:g}"
        errs, clipped, draws = [], [], []
        for d in range(args.draws):
            with torch.no_grad():
                x = head.sample(cond, generator=torch.Generator().manual_seed(1000 + d))[:, :args.prefix]
            errs.append(((x - demo) ** 2).mean().item())
            clipped.append((x.abs() >= 0.999).float().mean().item())
            draws.append(x)
        spread = torch.stack(draws).std(0).mean().item() if len(draws) > 1 else float("nan")
        print(f"| {name} | {head.evaluations} | {sum(errs) / len(errs):.4f} ({min(errs):.4f}-{max(errs):.4f}) | "
              f"{spread:.4f} | {100 * sum(clipped) / len(clipped):.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
