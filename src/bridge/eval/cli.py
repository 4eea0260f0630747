"""``bridge eval | report | bench | demo``: evaluate checkpoints, run the benchmark, render reports."""

from __future__ import annotations

import argparse
import sys

from bridge.eval.presets import PRESETS
from bridge.eval.studies import REGISTRY as STUDY_REGISTRY
from bridge.eval.studies import STUDIES


def register(subparsers) -> None:
    p = subparsers.add_parser("eval", help="evaluate a checkpoint on a sim task with the paper's protocol")
    p.add_argument("ckpt", metavar="CKPT", help="BRIDGE or single-expert checkpoint folder")
    p.add_argument("--task", required=True, choices=("pipe", "battery", "pulley"))
    p.add_argument("--trials", type=int, default=None, help="trials per position (default: the paper's, 10 or 5)")
    p.add_argument("--positions", default=None, help="comma-separated fixture labels (default: all of the task's)")
    p.add_argument("--method", default="bridge", choices=("base_handheld", "naive_mix", "bridge", "base_teleop"),
                   help="key to file the results under in results.json")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-retries", type=int, default=10,
                   help="re-runs of a faulted trial (default 10); a trial faulted every time counts as a failure "
                        "(gave_up)")
    p.add_argument("--envs", type=int, default=None,
                   help="sim environments per worker stepped together, one batched policy call per frame "
                        "(default: 8 per core, at most 16; 1 = one trial after the other)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes sharing the trials (default: one per core, at most 2)")
    p.add_argument("--out", default="runs/eval", help="directory for results.json and report.md")
    p.add_argument("--logs", action="store_true", help="also save a per-step rollout log (.npz) per trial")
    p.add_argument("--replan-period", type=float, default=None,
                   help="seconds between policy calls (default: the runtime's 0.2; the cpu preset uses 0.8, "
                        "the demo preset 0.4)")
    p.add_argument("--call-at-decision", action="store_true",
                   help="BRIDGE: call the policy again when a pending switch's debounce ends, not only at the "
                        "replanning period (switching.call_at_decision)")
    p.add_argument("--start", default="initial", choices=("initial", "pre_insert"),
                   help="pre_insert: every trial starts where support demos do (part in hand near the opening), "
                        "to evaluate the contact phase alone")
    p.add_argument("--max-seconds", type=float, default=None, help="episode time limit (default: the task's)")
    p.add_argument("--sampler", default=None, choices=("ddim", "consistency"),
                   help="every expert's sampler (default: the checkpoint's; consistency needs `bridge train distill`)")
    p.add_argument("--ddim-steps", type=int, default=None,
                   help="DDIM steps of every expert (default: the checkpoint's)")
    p.set_defaults(func=_eval)

    p = subparsers.add_parser("report", help="re-render report.md, CSVs and figures from results.json or a run log")
    p.add_argument("path", metavar="DIR|LOG", nargs="+",
                   help="a bench/eval directory (results.json) or a `bridge run` .npz log; several directories "
                        "of one preset (each with its own tasks, or its own training seeds of a task on "
                        "the same datasets) merge into one report (needs --out)")
    p.add_argument("--out", default=None, help="output directory (default: beside the input)")
    p.set_defaults(func=_report)

    p = subparsers.add_parser("bench", help="reproduce the paper's experiments in the sim (resumable)")
    p.add_argument("--task", default="all", choices=("pipe", "battery", "pulley", "all"))
    p.add_argument("--preset", default="cpu", choices=tuple(PRESETS))
    p.add_argument("--out", required=True, help="bench directory (an existing one is resumed)")
    p.add_argument("--seed", type=int, default=0, help="seed of the datasets and the trial seeds (default 0)")
    p.add_argument("--seeds", type=_seed_list, default=(),
                   help="comma-separated training seeds, e.g. 0,1,2: every method is trained and evaluated once per "
                        "seed on the same datasets and trial seeds (default: --seed)")
    p.add_argument("--allow-code-change", action="store_true",
                   help="resume parts made by another code commit (the manifest lists every commit that contributed)")
    p.add_argument("--redo-changed", action="store_true",
                   help="a stage whose training config changed since the bench started: retrain it and redo "
                        "what was built on it (e.g. teleop: its training and evaluation), keep the rest; a preset "
                        "whose rollout fields alone changed (replan_period_s, max_fault_retries, max_episode_s): "
                        "redo the evaluations of the tasks they reach, keep every training "
                        "(manifest.json's 'redone' lists what was redone and why)")
    p.add_argument("--envs", type=int, default=None, help="sim environments run together per evaluation worker "
                                                          "(default: the evaluator's)")
    p.add_argument("--workers", type=int, default=None, help="evaluation worker processes (default: the evaluator's)")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps of every stage (router included) instead of the preset's")
    p.add_argument("--scale", type=float, default=None,
                   help="fraction of the paper's Table 1 demo counts instead of the preset's")
    p.add_argument("--trials", type=int, default=None, help="trials per position instead of the preset's")
    p.add_argument("--preset-set", action="append", default=[], metavar="FIELD=VALUE", type=_assignment,
                   help="any other preset field (repeatable; VALUE is YAML), e.g. min_demos=2, eval_demos=2, "
                        "max_teleop=2, batch_size=8, max_episode_s=3, max_fault_retries=0, image_size=28")
    p.add_argument("--set", dest="config_set", action="append", default=[], metavar="KEY=VALUE", type=_assignment,
                   help="a training-config value for every stage (repeatable; dotted KEY, YAML VALUE), e.g. "
                        "policy.encoder.weights=/path/to/dinov2 or train.num_workers=0")
    p.add_argument("--study", action="append", default=[], choices=STUDIES,
                   help="optional studies (repeatable): "
                        + ", ".join(f"{s.name} ({s.help})" for s in STUDY_REGISTRY.values()))
    p.add_argument("--study-seeds", type=_seed_list, default=(), metavar="SEEDS",
                   help="training seeds the studies run on, each on its own checkpoints, pooled with paired "
                        "tests within each seed (default: the first of --seeds)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for data and training (default 1: on a loaded 2-core machine a second "
                        "thread was 6-9x slower; 0 = torch default); rollouts always use 1")
    p.add_argument("--jobs", type=int, default=1, choices=(1, 2),
                   help="2: train and evaluate the two baselines in a second process beside BRIDGE's stages, "
                        "and run the studies on two sides (one core each; about halves the wall time on 2 cores)")
    p.set_defaults(func=_bench)

    p = subparsers.add_parser("demo", help="the main job: a reduced bench on the battery task (~15 min on 2 cores)")
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo; resumed if present)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=None, choices=(1, 2),
                   help="processes (default: 2 on a machine with 2+ cores, the baselines beside BRIDGE's stages)")
    p.set_defaults(func=_demo)


def _seed_list(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds: expected comma-separated integers, got {text!r}") from None
    if not seeds:
        raise argparse.ArgumentTypeError("--seeds: no seed given")
    return seeds


def _assignment(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with a YAML value (``3``, ``0.5``, ``null``, ``[1, 2]``, ``{a: 1}``, text)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key.strip(), yaml.safe_load(value)
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f"{key}: VALUE is not YAML ({str(exc).splitlines()[0]})") from None


def preset_changes(args: argparse.Namespace) -> dict:
    """The preset fields `bridge bench` replaces: --steps, --scale, --trials, --preset-set and --set."""
    changes: dict = {}
    for key, value in args.preset_set:
        changes[key] = value
    for key, value in (("steps", args.steps), ("scale", args.scale), ("trials_per_position", args.trials)):
        if value is not None:
            changes[key] = value
    if args.config_set:
        nested: dict = {}
        for key, value in args.config_set:
            *parents, leaf = key.split(".")
            node = nested
            for part in parents:
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    from bridge.errors import ConfigError

                    raise ConfigError(f"bridge bench: --set {key}: {part} is given both a value and keys")
            node[leaf] = value
        changes["config_overrides"] = nested
    return changes


def _command() -> str:
    return "bridge " + " ".join(sys.argv[1:])


def _eval(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridge.errors import ConfigError
    from bridge.eval import report
    from bridge.eval.presets import PAPER_TRIALS
    from bridge.eval.success_stats import aggregate
    from bridge.eval.trials import evaluate
    from bridge.policy import BridgePolicy
    from bridge.sim import make_env

    for flag, value in (("--replan-period", args.replan_period), ("--max-seconds", args.max_seconds),
                        ("--envs", args.envs), ("--workers", args.workers)):
        if value is not None and not value > 0:
            raise ConfigError(f"bridge eval: {flag} must be positive, got {value}")
    if args.max_retries < 0:
        raise ConfigError(f"bridge eval: --max-retries must be >= 0, got {args.max_retries}")
    policy = BridgePolicy.from_pretrained(args.ckpt)  # a bad checkpoint fails here, before any worker starts
    sampler = args.sampler is not None or args.ddim_steps is not None
    if sampler or args.call_at_decision:  # the workers get this policy object, saved with the changes
        if sampler:
            for name in policy.experts:
                policy.set_sampler(name, kind=args.sampler, num_inference_steps=args.ddim_steps)
        if args.call_at_decision:
            policy.cfg.switching.call_at_decision = True
    else:
        policy = args.ckpt  # the workers load it from its folder
    env = make_env(args.task)
    positions = args.positions.split(",") if args.positions else list(env.positions)
    rubric = dict(env.rubric)
    trials = args.trials or PAPER_TRIALS[args.task]
    out = Path(args.out)
    res = evaluate(policy, args.task, trials_per_position=trials, seed=args.seed, positions=positions,
                   method=args.method, max_retries=args.max_retries, progress=True,
                   log_dir=str(out / "logs") if args.logs else None, replan_period_s=args.replan_period,
                   max_episode_s=args.max_seconds, envs=args.envs, workers=args.workers,
                   reset_options=None if args.start == "initial" else {"start": args.start})
    results = report.load_results(out) if (out / report.RESULTS).exists() else {}
    task = results.setdefault(args.task, {})
    task["info"] = {"positions": positions, "rubric": rubric, "trials_per_position": trials}
    task[args.method] = aggregate(res, positions, rubric)
    task[args.method]["trials_detail"] = [t.to_dict() for t in res]
    task[args.method]["checkpoint"] = str(args.ckpt)
    results["_meta"] = {"command": _command(), "seed": args.seed, "preset": "eval",
                        **({"note": f"Every trial starts at `{args.start}`."} if args.start != "initial" else {})}
    path = report.write(results, out)
    print(report.results_table_text({args.task: task}))
    print(f"report: {path}")
    return 0


def _report_merged(paths, out) -> int:
    """Several result directories' tasks (or one task's seeds) in one report, with every source's
    manifest beside it."""
    import json
    from pathlib import Path

    from bridge.atomic_io import write_json_atomic
    from bridge.errors import BridgeError
    from bridge.eval import report

    if out is None:
        raise BridgeError("bridge report: merging several directories needs --out")
    for p in paths:
        if not p.is_dir():
            raise BridgeError(f"{p}: not a directory (merging takes bench or eval directories)")
    out = Path(out)
    if any(p.resolve() == out.resolve() for p in paths):
        raise BridgeError(f"{out}: --out is one of the merged directories; its results.json would be replaced")
    results = report.merge_results(paths)
    md = report.write(results, out)
    manifests = [{"dir": s["dir"], "tasks": s["tasks"],
                  "manifest": json.loads((Path(s["dir"]) / "manifest.json").read_text())
                  if (Path(s["dir"]) / "manifest.json").is_file() else None} for s in results["_meta"]["sources"]]
    write_json_atomic(out / "manifest.json", {"merged_from": manifests})
    print(report.results_table_text(results))
    print(f"report: {md}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bridge.errors import BridgeError

    if len(args.path) > 1:
        return _report_merged([Path(p) for p in args.path], args.out)
    path = Path(args.path[0])
    if path.suffix == ".npz":
        from bridge.eval.runlog import plot_run_log

        print(f"figure: {plot_run_log(path, args.out)}")
        return 0
    if not path.exists():
        raise BridgeError(f"{path}: no such file or directory")
    from bridge.eval import report

    results = report.load_results(path)
    out = Path(args.out) if args.out else (path if path.is_dir() else path.parent)
    if args.out is None:
        md = report.render(out, results)
    else:  # export: results, report, CSVs, figures and the manifest; never datasets or checkpoints
        md = report.write(results, out)
        src = path if path.is_dir() else path.parent
        if (src / "manifest.json").is_file() and src.resolve() != out.resolve():
            import shutil

            shutil.copyfile(src / "manifest.json", out / "manifest.json")
    print(report.results_table_text(results))
    print(f"report: {md}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from bridge.eval import bench, report

    results = bench.run(task=args.task, preset=args.preset, out=args.out, seed=args.seed, studies=args.study,
                        command=_command(), progress=not args.no_progress, threads=args.threads or None,
                        jobs=args.jobs, seeds=args.seeds, study_seeds=args.study_seeds,
                        allow_code_change=args.allow_code_change,
                        redo_changed=args.redo_changed, envs=args.envs, workers=args.workers,
                        preset_overrides=preset_changes(args))
    print(report.results_table_text(results))
    print(f"report: {args.out}/report.md")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from bridge.eval.demo import run_demo

    return run_demo(out=args.out, seed=args.seed, command=_command(), jobs=args.jobs)
