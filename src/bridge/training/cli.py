"""``bridge train base|support|router|teleop|mix``: the training stages from the command line.

Several processes (DDP): ``torchrun --nproc_per_node N -m bridge.cli train STAGE ...`` (GPUs, or
CPUs with ``--device cpu``; on GPUs ``accelerate launch --multi_gpu --num_processes N -m bridge.cli
...`` too): the trainer picks the process group up from the launcher's environment (NCCL on GPUs,
gloo on CPUs); ``batch_size`` is per process, so N processes at B train on global batches of N * B;
only rank 0 prints and writes.
"""

from __future__ import annotations

import argparse

from bridge.errors import ConfigError

DEFAULT_PRESET = "cpu/{stage}"

HELP = {
    "base": "stage 1: encoder + base expert on handheld data (observed actions)",
    "support": "stage 2: support expert on teleop support data (desired actions), base frozen (--base)",
    "router": "stage 3: kNN pseudo-labels on base latents -> router (--base, --support; --data base, --support-data)",
    "teleop": "baseline: base architecture on full-teleop desired actions",
    "mix": "baseline: base architecture on handheld + support data naively mixed (--data, --support-data)",
}


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train BRIDGE stages and baselines",
                              description="Train the BRIDGE stages (base -> support -> router) and the paper's "
                                          "baselines.")
    sub = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for stage, text in HELP.items():
        s = sub.add_parser(stage, help=text, description=text)
        s.add_argument("--config", default=None,
                       help=f"YAML file or preset name (paper/{stage}, cpu/{stage}); default cpu/{stage}")
        s.add_argument("--data", nargs="+", required=True, metavar="ZARR",
                       help="replay buffer(s): base data (base, router, mix), support data (support), "
                            "full teleop (teleop)")
        if stage in ("router", "mix"):
            s.add_argument("--support-data", nargs="+", required=True, metavar="ZARR", help="support replay buffer(s)")
        s.add_argument("--out", required=True, help="output folder (policy/, train/, config.yaml)")
        if stage in ("support", "router"):
            s.add_argument("--base", required=stage == "support", help="stage-1 output folder or policy checkpoint")
        if stage == "router":
            s.add_argument("--support", required=True, help="stage-2 output folder or policy checkpoint")
        s.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
        s.add_argument("--steps", type=int, default=None, help="optimisation steps (overrides the config)")
        s.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None, help="overrides train.device")
        s.add_argument("--threads", type=int, default=None, help="torch CPU threads (overrides train.num_threads)")
        s.set_defaults(func=_handler)
    d = sub.add_parser("distill", help="distil a trained expert's head into a few-step student beside DDIM",
                       description="Few-step distillation (bridge.training.distill): the written checkpoint "
                                   "carries the teacher (DDIM) and the student (sampler 'consistency').")
    d.add_argument("--checkpoint", required=True, help="stage output folder or policy checkpoint")
    d.add_argument("--data", nargs="+", required=True, metavar="ZARR", help="the data the expert was trained on")
    d.add_argument("--out", required=True, help="output folder (policy/, distill.json)")
    d.add_argument("--expert", default="base", help="which expert's head (base or support)")
    d.add_argument("--steps", type=int, default=2000)
    d.add_argument("--batch-size", type=int, default=64)
    d.add_argument("--lr", type=float, default=1e-4)
    d.add_argument("--timesteps", default=None, metavar="T1,T2",
                   help="training timesteps the student samples at, decreasing (default: two over the DDIM grid)")
    d.add_argument("--method", choices=("direct", "consistency"), default="direct",
                   help="direct: regress the teacher's whole DDIM path's endpoint at the student's timesteps; "
                        "consistency: one teacher step, bootstrapped through the EMA student")
    d.add_argument("--teacher-eta", type=float, default=0.0,
                   help="direct method: the teacher's DDIM eta along its path (1: its stochastic sampler; the "
                        "student then learns the mean of its samples)")
    d.add_argument("--teacher-samples", type=int, default=1, metavar="K",
                   help="direct method at --teacher-eta > 0: the target is the mean of K teacher paths from the "
                        "same noise (K-fold less target noise for K times the teacher's cost)")
    d.add_argument("--pairs", type=int, default=0, metavar="N",
                   help="direct method: make N teacher paths once and train on them (0: a fresh path per "
                        "sample); the teacher's cost stops growing with --steps")
    d.add_argument("--prefix-steps", type=int, default=0, metavar="N",
                   help="weight the loss on the chunk's first N steps (those executed before the next call) "
                        "fully and the rest by --tail-weight (0: every step alike)")
    d.add_argument("--tail-weight", type=float, default=0.1)
    d.add_argument("--student-prediction", choices=("sample", "epsilon"), default="sample",
                   help="what the student's output is (sample: the clean chunk)")
    d.add_argument("--ema", action="store_true",
                   help="write an EMA of the student's weights (the experts' schedule) instead of its last iterate")
    d.add_argument("--seed", type=int, default=0, help="seed of the minibatches, the noise and the teacher pairs")
    d.add_argument("--config", default=None, help="experiment config for the data sampler (default: the "
                   "checkpoint's config.yaml)")
    d.add_argument("--threads", type=int, default=None)
    d.set_defaults(func=_distill)


def _handler(args: argparse.Namespace) -> int:
    from bridge.training import stages
    from bridge.training.config import load_config

    cfg = load_config(args.config or DEFAULT_PRESET.format(stage=args.stage))
    if cfg.stage != args.stage:
        raise ConfigError(f"{cfg.source}: stage is {cfg.stage!r} but the command is `bridge train {args.stage}`")
    if args.device:
        cfg.train.device = args.device
    if args.threads is not None:
        cfg.train.num_threads = args.threads
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    kw = dict(resume=args.resume, steps=args.steps)
    if args.stage == "base":
        path = stages.train_base(cfg, args.data, args.out, **kw)
    elif args.stage == "support":
        path = stages.train_support(cfg, args.base, args.data, args.out, **kw)
    elif args.stage == "router":
        path = stages.train_router(cfg, args.base, args.support, args.data, args.support_data, args.out, **kw)
    elif args.stage == "teleop":
        path = stages.train_teleop(cfg, args.data, args.out, **kw)
    else:
        path = stages.train_mix(cfg, args.data, args.support_data, args.out, **kw)
    from bridge.training.processes import is_main_process

    if is_main_process():
        print(f"bridge train {args.stage}: wrote {path}")
    return 0


def _distill(args: argparse.Namespace) -> int:
    import torch

    from bridge.training.distill import DistillConfig, distill

    if args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    ts = None
    if args.timesteps:
        try:
            ts = tuple(int(t) for t in args.timesteps.split(","))
        except ValueError:
            raise ConfigError(f"--timesteps {args.timesteps!r}: expected integers like 45,21") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = DistillConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, timesteps=ts, method=args.method,
                        student_prediction=args.student_prediction, teacher_eta=args.teacher_eta,
                        teacher_samples=args.teacher_samples, pairs=args.pairs, prefix_steps=args.prefix_steps,
                        tail_weight=args.tail_weight,
                        ema=args.ema, seed=args.seed)
    path = distill(args.checkpoint, args.data, args.out, expert=args.expert, cfg=cfg, config=args.config)
    print(f"bridge train distill: wrote {path}")
    return 0
