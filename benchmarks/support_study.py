"""What the CPU-size support expert needs: its U-Net width and what its adapter reads, measured alone
from the support demos' start (``--start pre_insert``), on a `bridge bench --preset cpu` directory's
datasets and frozen base experts.

    python benchmarks/support_study.py --bench /path/to/bench --out runs/support                 # resumable
    python benchmarks/support_study.py --bench DIR --out runs/support --shard 0/2 &             # one per core
    python benchmarks/support_study.py --bench DIR --out runs/support --shard 1/2 &
    python benchmarks/support_study.py --out runs/support --report                              # tables only
    python benchmarks/support_study.py --bench DIR --out runs/support_takeover --tasks pipe --seeds 0 \
        --data support_takeover --variants wide_raw,wide_raw_force --reference wide_raw --bridge

A *variant* is ``configs/cpu/support.yaml`` with overrides of the support expert's head width and
``reads`` ("latent": the frozen base adapter's Z_latent, Stage 2's pi_s(phi_s(Z_latent)); "raw": its own
adapter on (Z_vision, Z_state), the paper's inference equation).  Each variant is trained with the
bench's support step budget on the bench's support demos against the bench's base expert of the same
training seed (``<task>/ckpt/base`` for the bench's first seed, ``<task>/seed<k>/ckpt/base`` otherwise),
then run alone under the bench's protocol: its trials per position and trial seeds, faulted attempts
re-run up to 10 times, replanning every 0.4 s.  ``--data ROLE`` trains on another of the bench's
support datasets (e.g. ``support_takeover``, the takeover study's segments); ``--bridge`` also trains
a router on the base and that support expert (``configs/cpu/router.yaml``, the bench's router steps)
and runs the whole BRIDGE on the full task, paired with the reference variant's BRIDGE likewise.
Every finished evaluation is a file; a killed run resumes.  ``results.json`` / ``report.md`` hold per
variant the pooled success over training seeds (Wilson 95 %), the per-seed figures, and an exact
McNemar test against ``--reference`` on the same trials, with the CPU, the load and the git commit.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

# name -> overrides of the support expert in configs/cpu/support.yaml
VARIANTS: dict[str, dict] = {
    "narrow_latent": {"head": {"down_dims": [24, 48, 96]}, "reads": "latent"},
    "narrow_raw": {"head": {"down_dims": [24, 48, 96]}, "reads": "raw"},
    "wide_latent": {"head": {"down_dims": [32, 64, 128]}, "reads": "latent"},
    "wide_raw": {"head": {"down_dims": [32, 64, 128]}, "reads": "raw"},
    # the EE-frame force in the support expert's own state (the base, trained on handheld data, has none)
    "wide_raw_force": {"head": {"down_dims": [32, 64, 128]}, "reads": "raw", "use_force": True},
}


def cpu_model() -> str:
    from bridge.precision import cpu_model as model  # after the thread settings above

    return model()


def _say(msg: str) -> None:
    print(f"[support-study] {msg}", flush=True)


def base_checkpoint(bench: Path, task: str, tseed: int, first_seed: int) -> Path:
    part = "" if tseed == first_seed else f"seed{tseed}/"
    ck = bench / task / part / "ckpt" / "base"
    if not (ck / "policy").is_dir():
        raise SystemExit(f"{ck}: no base expert of training seed {tseed} (run `bridge bench --preset cpu "
                         f"--seeds ...` into {bench} first)")
    return ck


def run_one(args, task: str, variant: str, tseed: int) -> None:
    from bridge.atomic_io import write_json_atomic
    from bridge.eval.bench_manifest import code_version
    from bridge.eval.presets import get_preset
    from bridge.eval.success_stats import trial_outcomes
    from bridge.eval.trials import evaluate
    from bridge.policy import BridgePolicy
    from bridge.training import stages
    from bridge.training.config import load_config

    where = args.out / task / variant / f"seed{tseed}"
    result = where / "eval.json"
    whole = where / "bridge.json"
    preset = get_preset("cpu")
    steps = args.steps or preset.steps["support"]
    trials_per_position = args.trials or preset.trials(task)
    if result.exists():
        done = json.loads(result.read_text())
        if done.get("steps") != steps or done.get("data", "support") != args.data:
            raise SystemExit(f"{result}: trained {done.get('steps')} steps on {done.get('data', 'support')}, not "
                             f"{steps} on {args.data}; give another --out")
        if args.bridge and not whole.exists():
            run_bridge(args, task, variant, tseed, where / "ckpt" / "policy", whole)
        return
    over = {"policy": {"support": VARIANTS[variant]},
            "train": {"seed": tseed, "max_steps": steps, "logging": {"progress_bar": False}}}
    cfg = load_config("cpu/support", overrides=over)
    data = args.bench / task / "data" / f"{args.data}.zarr"
    if not data.is_dir():
        raise SystemExit(f"{data}: no {args.data} dataset in the bench (the takeover study records support_takeover)")
    base = base_checkpoint(args.bench, task, tseed, args.first_seed)
    _say(f"{task} {variant} seed {tseed}: train {steps} steps")
    t0 = time.perf_counter()
    ckpt = stages.train_support(cfg, str(base), [str(data)], str(where / "ckpt"), resume=True)
    train_s = time.perf_counter() - t0
    policy = BridgePolicy.from_pretrained(str(ckpt))
    policy.cfg.switching.pin = "support"
    policy.cfg.validate()
    _say(f"{task} {variant} seed {tseed}: evaluate alone from pre_insert")
    t0 = time.perf_counter()
    trials = evaluate(policy, task, trials_per_position=trials_per_position, seed=args.seed, method=variant,
                      max_retries=preset.max_fault_retries, max_episode_s=preset.max_episode_s,
                      replan_period_s=preset.replan_period_s, threads=1, workers=1,
                      reset_options={"start": "pre_insert"})
    write_json_atomic(result, {"task": task, "variant": variant, "overrides": VARIANTS[variant], "train_seed": tseed,
                               "steps": steps, "data": args.data, "train_wall_s": train_s,
                               "eval_wall_s": time.perf_counter() - t0,
                               "cpu": cpu_model(), "load": os.getloadavg(), "code": code_version(),
                               "trials": [t.to_dict() for t in trials]})
    outcomes = trial_outcomes(trials)
    _say(f"{task} {variant} seed {tseed}: {sum(o.success for o in outcomes)} of {len(outcomes)}")
    if args.bridge:
        run_bridge(args, task, variant, tseed, ckpt, whole)


def run_bridge(args, task: str, variant: str, tseed: int, support_ckpt: Path, result: Path) -> None:
    """A router on the base and ``support_ckpt`` (the bench's router config and steps), then the whole
    BRIDGE on the full task under the bench's protocol."""
    from bridge.atomic_io import write_json_atomic
    from bridge.eval.bench_manifest import code_version
    from bridge.eval.presets import get_preset
    from bridge.eval.success_stats import trial_outcomes
    from bridge.eval.trials import evaluate
    from bridge.policy import BridgePolicy
    from bridge.training import stages
    from bridge.training.config import load_config

    preset = get_preset("cpu")
    cfg = load_config("cpu/router", overrides={"train": {"seed": tseed, "logging": {"progress_bar": False}},
                                                "router": {"steps": preset.steps["router"]}})
    base = base_checkpoint(args.bench, task, tseed, args.first_seed)
    data = [str(args.bench / task / "data" / f"{r}.zarr") for r in ("base", args.data)]
    _say(f"{task} {variant} seed {tseed}: train the router, evaluate BRIDGE on the full task")
    ckpt = stages.train_router(cfg, str(base), str(support_ckpt), data[:1], data[1:], str(result.parent / "router"),
                               resume=True)
    t0 = time.perf_counter()
    trials = evaluate(BridgePolicy.from_pretrained(str(ckpt)), task,
                      trials_per_position=args.trials or preset.trials(task), seed=args.seed,
                      method=f"bridge_{variant}", max_retries=preset.max_fault_retries,
                      max_episode_s=preset.max_episode_s, replan_period_s=preset.replan_period_s, threads=1,
                      workers=1)
    write_json_atomic(result, {"task": task, "variant": variant, "train_seed": tseed, "data": args.data,
                               "eval_wall_s": time.perf_counter() - t0, "cpu": cpu_model(), "load": os.getloadavg(),
                               "code": code_version(), "trials": [t.to_dict() for t in trials]})
    outcomes = trial_outcomes(trials)
    _say(f"{task} BRIDGE with {variant} seed {tseed}: {sum(o.success for o in outcomes)} of {len(outcomes)}")


def collect(out: Path, reference: str) -> dict:
    from bridge.eval.success_stats import TrialResult, paired_comparison, trial_outcomes, wilson

    runs: dict = {}
    for f in sorted(out.glob("*/*/seed*/eval.json")) + sorted(out.glob("*/*/seed*/bridge.json")):
        d = json.loads(f.read_text())
        name = d["variant"] if f.name == "eval.json" else f"bridge_{d['variant']}"  # the whole BRIDGE, full task
        runs.setdefault(d["task"], {}).setdefault(name, {})[d["train_seed"]] = d
    table: dict = {}
    for task, variants in runs.items():
        trials = {v: {s: [TrialResult.from_dict(t) for t in d["trials"]] for s, d in seeds.items()}
                  for v, seeds in variants.items()}
        rows = {}
        for v, per_seed in trials.items():
            outs = [o for s in sorted(per_seed) for o in trial_outcomes(per_seed[s])]
            k, n = sum(o.success for o in outs), len(outs)
            row = {"successes": k, "trials": n, "ci95": wilson(k, n),
                   "seeds": {s: sum(o.success for o in trial_outcomes(t)) for s, t in sorted(per_seed.items())},
                   "overrides": VARIANTS.get(v.removeprefix("bridge_")),
                   "measure": "BRIDGE, full task" if v.startswith("bridge_") else "alone, from pre_insert",
                   "data": sorted({variants[v][s].get("data", "support") for s in variants[v]}),
                   "train_wall_s": {s: variants[v][s].get("train_wall_s") for s in sorted(variants[v])},
                   "code": sorted({json.dumps(variants[v][s]["code"]) for s in variants[v]})}
            ref = f"bridge_{reference}" if v.startswith("bridge_") else reference
            if v != ref and ref in trials:
                common = sorted(set(per_seed) & set(trials[ref]))
                if common:
                    row["vs_reference"] = paired_comparison({s: per_seed[s] for s in common},
                                                            {s: trials[ref][s] for s in common})
            rows[v] = row
        table[task] = rows
    return table


def report(out: Path, reference: str) -> None:
    from bridge.atomic_io import write_json_atomic, write_text_atomic

    table = collect(out, reference)
    write_json_atomic(out / "results.json", {"reference": reference, "tasks": table, "cpu": cpu_model()})
    lines = ["# The support expert alone from its start (`benchmarks/support_study.py`)", "",
             f"Reference for the paired test: `{reference}` (BRIDGE rows: BRIDGE with it). CPU: {cpu_model()}.", ""]
    for task, rows in table.items():
        lines += [f"## {task}", "",
                  "| variant | measure | data | head | reads | force | per seed | pooled | Wilson 95 % | vs reference "
                  "| McNemar p |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for v, r in rows.items():
            o = r["overrides"] or {}
            seeds = " / ".join(f"{k}" for k in r["seeds"].values())
            lo, hi = r["ci95"]
            c = r.get("vs_reference")
            vs = f"+{c['b']} / -{c['c']} of {c['n_pairs']}" if c else ""
            p = f"{c['p_value']:.2g}" if c else ""
            lines.append(f"| {v} | {r['measure']} | {', '.join(r['data'])} | {o.get('head', {}).get('down_dims')} | "
                         f"{o.get('reads')} | {'yes' if o.get('use_force') else 'no'} | {seeds} | "
                         f"{r['successes']}/{r['trials']} | [{100 * lo:.0f}, {100 * hi:.0f}] | {vs} | {p} |")
        lines.append("")
    write_text_atomic(out / "report.md", "\n".join(lines))
    print("\n".join(lines))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bench", type=Path, help="a `bridge bench --preset cpu` directory (datasets, base experts)")
    ap.add_argument("--out", type=Path, default=Path("runs/support"))
    ap.add_argument("--tasks", default="pulley")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seeds", default="0,1", help="training seeds")
    ap.add_argument("--first-seed", type=int, default=0, help="the bench's first training seed (its top-level ckpt/)")
    ap.add_argument("--seed", type=int, default=0, help="trial seeds (the bench's --seed)")
    ap.add_argument("--reference", default="narrow_latent")
    ap.add_argument("--steps", type=int, default=None, help="support training steps (default: the cpu preset's)")
    ap.add_argument("--trials", type=int, default=None, help="trials per position (default: the cpu preset's)")
    ap.add_argument("--shard", default="0/1", help="i/n: run every n-th job from the i-th")
    ap.add_argument("--data", default="support", help="the bench's support dataset to train on (<task>/data/ROLE.zarr; "
                                                      "e.g. support_takeover)")
    ap.add_argument("--bridge", action="store_true", help="also train a router and evaluate the whole BRIDGE on the "
                                                          "full task")
    ap.add_argument("--report", action="store_true", help="only collect what is done")
    args = ap.parse_args(argv)
    if not args.report:
        if args.bench is None:
            ap.error("--bench is required unless --report")
        bad = [v for v in args.variants.split(",") if v not in VARIANTS]
        if bad:
            ap.error(f"unknown variant {bad[0]!r}; choose from {', '.join(VARIANTS)}")
        i, n = (int(x) for x in args.shard.split("/"))
        jobs = [(t, v, int(s)) for t in args.tasks.split(",") for s in args.seeds.split(",")
                for v in args.variants.split(",")]
        _say(f"CPU {cpu_model()}, load {os.getloadavg()[0]:.1f}; {len(jobs[i::n])} of {len(jobs)} jobs in this shard")
        for job in jobs[i::n]:
            run_one(args, *job)
    report(args.out, args.reference)
    return 0


if __name__ == "__main__":
    sys.exit(main())
