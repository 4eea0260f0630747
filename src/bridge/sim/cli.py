"""``bridge sim demos`` and ``bridge sim validity``."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="MuJoCo benchmark: scripted demos and the action-validity experiment")
    sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")

    d = sub.add_parser("demos", help="generate scripted demonstrations into a replay buffer")
    d.add_argument("--task", required=True, choices=["battery", "pipe", "pulley"])
    d.add_argument("--kind", required=True, choices=["handheld", "teleop", "support", "eval"])
    d.add_argument("--n", type=int, required=True, help="number of successful episodes to keep")
    d.add_argument("--out", required=True, help="output replay buffer (*.zarr directory or *.zarr.zip)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--image-size", type=int, default=None, help="also record the wrist camera at this size")
    d.add_argument("--robot", default="A", help="simulated arm to collect on: A (default) or B, the "
                   "cross-robot study's second arm (see docs/sim.md)")
    d.add_argument("--perturb", type=float, default=0.0, metavar="M",
                   help="robot demos: the executed commands wander off the demonstrator's path by about M metres "
                        "outside the contact phase and the recorded actions bring them back (DART-style "
                        "recovery data; docs/sim.md)")
    d.add_argument("--perturb-until", default="phase", choices=["phase", "contact"],
                   help="with --perturb: off in the whole support phase (phase), or on until the part is "
                        "about to touch the fixture (contact: the approach over the opening with recoveries)")
    d.add_argument("--takeover", default=None, metavar="CKPT",
                   help="--kind support: a trained policy drives and the scripted operator takes over at the "
                        "handover; the segments from there are the support demos (bridge.runtime.takeover)")
    d.add_argument("--handover", default="auto", choices=["auto", "router", "phase"],
                   help="with --takeover: the router's switch (auto, where the checkpoint has a router) or the "
                        "task's support phase beginning (auto for a base-only checkpoint)")
    d.add_argument("--overwrite", action="store_true")
    d.set_defaults(func=_demos)

    v = sub.add_parser("validity", help="replay observed vs desired trajectories at low/teleop/high stiffness")
    v.add_argument("--task", required=True, choices=["battery", "pipe", "pulley"])
    v.add_argument("--out", required=True, help="output directory (validity.json, validity.png)")
    v.add_argument("--trials", type=int, default=5)
    v.add_argument("--seed", type=int, default=0)
    v.set_defaults(func=_validity)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])


def _check_task(task: str) -> None:
    from bridge.errors import ConfigError
    from bridge.sim.tasks import TASKS

    if task not in TASKS:
        raise ConfigError(f"sim task {task!r} is not available in this build (have: {', '.join(sorted(TASKS))}); "
                          "see docs/sim.md")


def _demos(args: argparse.Namespace) -> int:
    _check_task(args.task)
    if args.takeover is not None:
        return _takeover(args)
    from bridge.sim.demos import generate

    r = generate(args.task, args.kind, args.n, seed=args.seed, out=args.out, image_size=args.image_size,
                 overwrite=args.overwrite, robot=args.robot, perturb=args.perturb, perturb_until=args.perturb_until)
    on = "" if r.robot == "A" else f" on robot {r.robot}"
    print(f"{r.task}/{r.kind}{on}: kept {r.kept}/{r.attempts} (yield {r.yield_rate:.2f}); outcomes {r.outcomes}; "
          f"episode {r.mean_duration_s:.1f} +- {r.std_duration_s:.1f} s; wall {r.wall_s:.1f} s -> {r.path}")
    return 0 if r.kept == args.n else 1


def _takeover(args: argparse.Namespace) -> int:
    from bridge.errors import ConfigError
    from bridge.runtime.takeover import generate_takeover

    if args.kind != "support":
        raise ConfigError(f"--takeover records support segments: use --kind support (got --kind {args.kind})")
    if args.perturb or args.image_size is not None or args.robot != "A":
        raise ConfigError("--takeover: --perturb, --image-size and --robot are not supported with a takeover")
    if not Path(args.takeover).exists():
        raise ConfigError(f"--takeover {args.takeover}: no such checkpoint folder")
    if Path(args.out).exists() and not args.overwrite:
        raise ConfigError(f"{args.out}: exists (pass --overwrite to replace it)")
    r = generate_takeover(args.task, args.takeover, args.n, seed=args.seed, out=args.out, handover=args.handover,
                          overwrite=args.overwrite)
    print(f"{r.task}/takeover: kept {r.kept}/{r.attempts} (yield {r.yield_rate:.2f}); handovers {r.handovers}; "
          f"operator outcomes {r.outcomes}; segment {r.mean_duration_s:.1f} s; wall {r.wall_s:.1f} s -> {r.path}")
    return 0 if r.kept == args.n else 1


def _validity(args: argparse.Namespace) -> int:
    _check_task(args.task)
    from bridge.sim import validity

    rows = validity.run(args.task, trials=args.trials, seed=args.seed, out_dir=args.out)
    print(validity.format_table(rows))
    print(f"wrote {args.out}/validity.json and {args.out}/validity.png")
    return 0
