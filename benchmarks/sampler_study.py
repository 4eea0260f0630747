"""Fewer network evaluations per action: a trained expert's DDIM step counts beside its consistency-
distilled student, success measured closed loop in the sim on the same trials.

    python benchmarks/sampler_study.py CKPT --data DATA --task battery --out runs/sampler/battery \\
        [--trials 10] [--distill-steps 2000] [--expert base]

CKPT is a trained single-expert or BRIDGE checkpoint and DATA the replay buffer(s) its expert was
trained on.  The script distils the expert's head once (``bridge.training.distill``; kept in
``OUT/distilled``), then evaluates one checkpoint that carries both samplers with DDIM 16 (the
head as trained), 8, 4 and 2 steps and with the student at 2 and 1 evaluations, under the bench's
protocol (the bench's trial seeds, ``--trials`` per fixture position, faulted attempts re-run up
to 10 times, a policy call every ``--replan-period`` seconds, by default the ``cpu`` preset's).
Every variant meets the same trials, so each is compared with DDIM 16 by an exact McNemar test;
the table also says whether its success lies inside the 16-step head's Wilson interval.  Each
variant's trials are saved as they finish (a rerun resumes).
The control step's latency at the paper's head sizes is ``benchmarks/policy_step.py``'s.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

# name -> (sampler kind, DDIM steps or how many of the student's timesteps[, DDIM eta]); without an
# eta the head's own.
# The student learns the deterministic (eta 0) DDIM path, so the eta-0 teacher is the one it copies.
VARIANTS = {"ddim16": ("ddim", 16), "ddim8": ("ddim", 8), "ddim4": ("ddim", 4), "ddim2": ("ddim", 2),
            "ddim50_eta0": ("ddim", 50, 0.0), "ddim16_eta0": ("ddim", 16, 0.0), "ddim4_eta0": ("ddim", 4, 0.0),
            "consistency2": ("consistency", 2), "consistency1": ("consistency", 1)}


def commit() -> str | None:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=20).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def configure(policy, expert: str, kind: str, arg, eta: float | None = None) -> int:
    if kind == "ddim":
        policy.set_sampler(expert, num_inference_steps=arg, eta=eta, kind="ddim")
    else:  # the first ``arg`` of the timesteps the student was distilled at
        ts = policy.experts[expert].head.cfg.consistency_timesteps
        if len(ts) < arg:
            sys.exit(f"variant consistency{arg}: the student was distilled at {ts} only")
        policy.set_sampler(expert, kind="consistency", consistency_timesteps=ts[:arg])
    return policy.experts[expert].head.evaluations


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--task", required=True, choices=("battery", "pipe", "pulley"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--expert", default="base")
    ap.add_argument("--trials", type=int, default=10, help="trials per fixture position")
    ap.add_argument("--seed", type=int, default=0, help="trial seeds (the bench's --seed)")
    ap.add_argument("--distill-steps", type=int, default=2000)
    ap.add_argument("--distill-method", choices=("direct", "consistency"), default="direct")
    ap.add_argument("--student-prediction", choices=("sample", "epsilon"), default="sample")
    ap.add_argument("--distill-lr", type=float, default=1e-4)
    ap.add_argument("--teacher-eta", type=float, default=0.0, help="direct method: the teacher's DDIM eta")
    ap.add_argument("--teacher-samples", type=int, default=1, metavar="K",
                    help="direct method at --teacher-eta > 0: the target is the mean of K teacher paths")
    ap.add_argument("--distill-pairs", type=int, default=0,
                    help="direct method: teacher paths made once and trained on (0: fresh paths)")
    ap.add_argument("--distill-prefix-steps", type=int, default=0,
                    help="the loss on the chunk's first N steps at full weight, the rest at --distill-tail-weight")
    ap.add_argument("--distill-tail-weight", type=float, default=0.1)
    ap.add_argument("--distill-timesteps", default=None, metavar="T1,T2",
                    help="the student's timesteps (default: distill's, 45,21)")
    ap.add_argument("--distill-seed", type=int, default=0,
                    help="the distillation's seed (teacher pairs, student init, batches): repeats of one recipe")
    ap.add_argument("--distill-ema", action="store_true",
                    help="the student written is an EMA of its weights, not its last iterate")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--replan-period", type=float, default=None, metavar="S",
                    help="seconds between policy calls (default: the cpu preset's)")
    args = ap.parse_args(argv)

    from bridge.atomic_io import write_json_atomic
    from bridge.eval.presets import get_preset
    from bridge.eval.success_stats import TrialResult, paired_comparison, trial_outcomes, wilson
    from bridge.eval.trials import evaluate
    from bridge.policy import BridgePolicy
    from bridge.precision import cpu_model
    from bridge.training.distill import DistillConfig, distill

    replan_s = args.replan_period if args.replan_period is not None else get_preset("cpu").replan_period_s
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cpu = f"{cpu_model()}, load {os.getloadavg()[0]:.1f}"
    distilled = out / "distilled" / "policy"
    if not (distilled / "config.json").is_file():
        t0 = time.time()
        distill(args.checkpoint, args.data, out / "distilled", expert=args.expert,
                cfg=DistillConfig(steps=args.distill_steps, method=args.distill_method,
                                  student_prediction=args.student_prediction, lr=args.distill_lr,
                                  teacher_eta=args.teacher_eta, teacher_samples=args.teacher_samples,
                                  pairs=args.distill_pairs,
                                  prefix_steps=args.distill_prefix_steps, tail_weight=args.distill_tail_weight,
                                  seed=args.distill_seed, ema=args.distill_ema,
                                  timesteps=tuple(int(t) for t in args.distill_timesteps.split(","))
                                  if args.distill_timesteps else None))
        print(f"[sampler] distilled in {time.time() - t0:.0f} s", flush=True)
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown:
        sys.exit(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    trials: dict[str, list] = {}
    for name in names:
        final, partial = out / f"eval_{name}.json", out / f"eval_{name}.trials.json"
        if final.is_file():
            trials[name] = [TrialResult.from_dict(d) for d in json.loads(final.read_text())["trials"]]
            continue
        policy = BridgePolicy.from_pretrained(str(distilled))
        evals = configure(policy, args.expert, *VARIANTS[name])
        done = [TrialResult.from_dict(d) for d in json.loads(partial.read_text())] if partial.is_file() else []
        t0 = time.time()
        res = evaluate(policy, args.task, trials_per_position=args.trials, seed=args.seed, method=name, max_retries=10,
                       replan_period_s=replan_s, threads=1, workers=args.workers, done=done,
                       on_trial=lambda ts, p=partial: write_json_atomic(p, [t.to_dict() for t in ts]))
        write_json_atomic(final, {"variant": name, "evaluations": evals, "task": args.task,
                                  "checkpoint": str(args.checkpoint), "wall_s": time.time() - t0,
                                  "replan_period_s": replan_s,
                                  "trials": [t.to_dict() for t in res], "commit": commit(), "cpu": cpu,
                                  "load": os.getloadavg()[0]})
        partial.unlink(missing_ok=True)
        trials[name] = res
        ok = sum(t.success for t in trial_outcomes(res))
        print(f"[sampler] {args.task} {name}: {ok}/{len(trial_outcomes(res))} ({time.time() - t0:.0f} s)", flush=True)

    ref = "ddim16"
    rows, table = [], []
    lo16 = hi16 = None
    if ref in trials:
        o = trial_outcomes(trials[ref])
        lo16, hi16 = wilson(sum(t.success for t in o), len(o))
    for name in names:
        o = trial_outcomes(trials[name])
        k, n = sum(t.success for t in o), len(o)
        lo, hi = wilson(k, n)
        kind, arg = VARIANTS[name][:2]
        evals = arg
        row = {"variant": name, "evaluations": evals, "successes": k, "trials": n, "ci95": [lo, hi]}
        if ref in trials and name != ref:
            row["vs_ddim16"] = paired_comparison({0: trials[name]}, {0: trials[ref]})
            row["inside_ddim16_interval"] = lo16 <= k / max(n, 1) <= hi16
        rows.append(row)
        vs = row.get("vs_ddim16")
        table.append(f"| {name} | {evals} | {k}/{n} | [{100 * lo:.0f}, {100 * hi:.0f}] | "
                     + (f"{vs['b']} won, {vs['c']} lost, p = {vs['p_value']:.2g} | "
                        f"{'yes' if row['inside_ddim16_interval'] else 'no'} |" if vs else "-- | -- |"))
    md = ([f"{args.task}, {args.checkpoint} ({args.expert} expert); {args.trials} trials per position, trial seed "
           f"{args.seed}; a policy call every {replan_s} s; commit {commit()}; cpu {cpu}", "",
           "| sampler | network evaluations | success | Wilson 95 % | vs DDIM 16 (exact McNemar) | inside DDIM 16's "
           "interval |", "|---|---|---|---|---|---|"] + table)
    write_json_atomic(out / "results.json", {"task": args.task, "checkpoint": str(args.checkpoint), "rows": rows,
                                             "replan_period_s": replan_s, "commit": commit(), "cpu": cpu})
    (out / "table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    from bridge.errors import BridgeError

    try:
        sys.exit(main())
    except BridgeError as e:  # bad input: one line naming the file or key, exit 2
        print(f"sampler_study: {e}", file=sys.stderr)
        sys.exit(2)
