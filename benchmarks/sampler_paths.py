"""How far each sampler of one trained head lands from the demonstrated chunk, offline.

    python benchmarks/sampler_paths.py CKPT --data DATA [--expert base] [--windows 256] [--draws 3] \\
        [--prefix 8] [--samplers 1:16,0:16,0:50[,student]]

CKPT is a trained checkpoint and DATA the replay buffer(s) its expert was trained on.  On the same
training windows (fixed by ``--seed``) every sampler (``ETA:STEPS`` for DDIM, ``student`` for the
distilled student of a ``bridge train distill`` checkpoint at all its timesteps) draws one chunk per window,
``--draws`` times with different noise, and the script prints the mean squared error, in the
expert's normalised action units, between the chunk's first ``--prefix`` steps (the actions a call
executes: 8 at the ``cpu`` preset's 0.8 s) and the demonstrated ones, with the spread over draws,
and the share of values the sampler clipped at the normalised range's bound.  A sampler whose
closed-loop success lags (``benchmarks/sampler_study.py``) and whose chunks also lie further from
the demonstrations here is off the data already in free sampling, before any rollout.
"""

from __future__ import annotations

import argparse
import os
import platform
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

    from bridge.policy import BridgePolicy
    from bridge.training.config import load_config
    from bridge.training.stages import _dataset, resolve_checkpoint, validate_datasets

    torch.set_num_threads(1)
    try:
        samplers = [None if s == "student" else tuple(float(v) for v in s.split(":"))
                    for s in args.samplers.split(",") if s]
        assert all(s is None or len(s) == 2 for s in samplers)
    except (ValueError, AssertionError):
        sys.exit(f"--samplers: expected ETA:STEPS or student, comma-separated, got {args.samplers!r}")
    ckpt = resolve_checkpoint(args.checkpoint, "policy")
    policy = BridgePolicy.from_pretrained(ckpt)
    policy.eval().requires_grad_(False)
    if args.expert not in policy.experts:
        sys.exit(f"{ckpt}: no expert {args.expert!r} (have {sorted(policy.experts)})")
    ex = policy.experts[args.expert]
    beside = ckpt.parent / "config.yaml"
    exp = load_config(str(beside) if beside.is_file() else f"cpu/{'support' if args.expert == 'support' else 'base'}")
    exp.policy = policy.cfg
    paths = validate_datasets(args.data, args.expert, need_desired=ex.cfg.target == "desired")
    ds = _dataset(exp, paths, "auto" if ex.cfg.target == "mixed" else ex.cfg.target, normalizer=ex.normalizer,
                  expert=args.expert)
    batch = next(iter(DataLoader(ds, batch_size=min(args.windows, len(ds)), shuffle=True,
                                 generator=torch.Generator().manual_seed(args.seed))))
    with torch.no_grad():
        cond = ex.batch_condition(batch)
    demo = batch["action"].float()[:, :args.prefix]
    head = ex.head
    print(f"{ckpt} ({args.expert}); {demo.shape[0]} training windows, first {args.prefix} of {head.horizon} steps, "
          f"{args.draws} draws; cpu {platform.processor() or platform.machine()}")
    print("| sampler | network evaluations | MSE to the demonstrated chunk (mean over draws, min-max) | "
          "clipped at the bound |")
    print("|---|---|---|---|")
    for spec in samplers:
        if spec is None:
            if head.cfg.consistency_timesteps is None:
                sys.exit(f"{ckpt}: expert {args.expert!r} has no distilled student (bridge train distill)")
            head.set_sampler(kind="consistency")
            name = f"student at {list(head.cfg.consistency_timesteps)}"
        else:
            head.set_sampler(num_inference_steps=int(spec[1]), eta=spec[0], kind="ddim")
            name = f"DDIM, eta {spec[0]:g}"
        errs, clipped = [], []
        for d in range(args.draws):
            with torch.no_grad():
                x = head.sample(cond, generator=torch.Generator().manual_seed(1000 + d))[:, :args.prefix]
            errs.append(((x - demo) ** 2).mean().item())
            clipped.append((x.abs() >= 0.999).float().mean().item())
        print(f"| {name} | {head.evaluations} | {sum(errs) / len(errs):.4f} ({min(errs):.4f}-{max(errs):.4f}) | "
              f"{100 * sum(clipped) / len(clipped):.2f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
