"""`bridge demo`: the whole BRIDGE pipeline on the battery task, sized for a 2-core machine.

A reduced bench (preset ``demo``): generate handheld base demos, targeted support segments, a
time-matched full-teleop set and held-out labelled episodes; train base -> support -> router and
the two baselines; evaluate all four on the paper's L-C-R positions; run the scripted
demonstrators from the same resets and each expert against its own (the support expert alone from
the support demos' start); write the report.  It says how small it is (demos, steps, trials) and
what its comparison can and cannot tell at that size.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from bridge.eval.presets import get_preset

TASK = "battery"


def size_note(task_res: dict) -> str:
    """What the demo's numbers mean at its size, naming the methods whose every attempt faulted."""
    from bridge.eval import report

    faulted = [report.METHOD_NAMES.get(m, m) for m in report.METHODS  # no valid trial: none, or all given up
               if m in task_res and task_res[m]["trials"] == task_res[m].get("gave_up", 0)
               and task_res[m]["faults"] > 0]
    lines = []
    if faulted:
        lines.append(f"Every attempt of {', '.join(faulted)} faulted (the sim's contact-force reflex): policies "
                     "trained for this few steps are not yet precise enough to stay under it.")
    lines.append("At this size the full-task numbers exercise the pipeline; they are not the paper's result. "
                 "The committed runs at the paper's protocol: results/cpu (`bridge bench --preset cpu --jobs 2`), "
                 "docs/experiments.md.")
    return "\n".join(lines)


def experts_lines(task_res: dict) -> str:
    """Each expert against its scripted demonstrator on the same resets (results.json "experts")."""
    from bridge.eval.report import EXPERT_NAMES

    out = []
    for m, r in (task_res.get("experts") or {}).items():
        lo, hi = r["ci95"]
        ratio = ("" if r["ratio"] is None else
                 f", {r['ratio']:.2f} of its demonstrator's {100 * r['demonstrator_rate']:.0f} %")
        out.append(f"  {EXPERT_NAMES.get(m, m)}, {r['measure']}: {r['successes']}/{r['trials']} "
                   f"({100 * r['rate']:.0f} %, 95 % CI {100 * lo:.0f}-{100 * hi:.0f} %){ratio}")
    return "Each expert against its demonstrator:\n" + "\n".join(out) if out else ""


def comparison_line(task_res: dict, alpha: float = 0.05) -> str:
    """One line: BRIDGE against the handheld base on the same trials, with Wilson intervals and the
    paired exact McNemar p-value, and what that lets one conclude at this size."""
    b, h = task_res.get("bridge"), task_res.get("base_handheld")
    if not b or not h:
        return ""

    def rate(r: dict) -> str:
        lo, hi = r["ci95"]
        pct = f"{100 * r['success_rate']:.0f} %, 95 % CI {100 * lo:.0f}-{100 * hi:.0f} %"
        return f"{r['successes']}/{r['trials']} ({pct})"

    c = (task_res.get("comparisons") or {}).get("bridge_vs_base_handheld")
    if c is None:
        return f"BRIDGE {rate(b)} against the handheld base {rate(h)}; no paired trials to test."
    p = float(c["p_value"])
    if p < alpha:
        ahead = "BRIDGE" if c["diff"] > 0 else "the handheld base"
        verdict = f"{ahead} is ahead on the same trials (p < {alpha:g})"
    else:
        verdict = ("not distinguishable at this size; results/cpu has the paired comparison at the paper's "
                   "protocol (battery: 90 trials per method)")
    return f"BRIDGE {rate(b)} against the handheld base {rate(h)}, exact McNemar p = {p:.2g}: {verdict}."


def default_jobs() -> int:
    """Two processes where there are two cores: the baselines train beside BRIDGE's stages."""
    return 2 if (os.cpu_count() or 1) >= 2 else 1


def run_demo(out: str = "runs/demo", seed: int = 0, command: str = "bridge demo", jobs: int | None = None) -> int:
    from bridge.eval import bench, report

    jobs = default_jobs() if jobs is None else int(jobs)
    preset = get_preset("demo")
    n_base, n_support = preset.counts(TASK)
    t0 = time.perf_counter()
    print(f"bridge demo: {TASK} task, low-dim observations, preset 'demo' -> {out}\n"
          f"  demos: {n_base} handheld base, {n_support} support, {preset.eval_demos} held-out teleop, "
          f"full teleop time-matched (at most {preset.max_teleop})\n"
          f"  training steps: {preset.steps}\n"
          + (f"  teleoperated demos recorded with {1000 * preset.perturb:g} mm DART-style command perturbations\n"
             if preset.perturb > 0 else "")
          + f"  evaluation: {preset.trials(TASK)} trials per position (paper: 10), seed {seed}\n"
          + ("  jobs: 2 (the naive-mix and teleop baselines train and evaluate in a second process, "
             "which prints its stages without bars)\n" if jobs > 1 else ""), flush=True)
    results = bench.run(task=TASK, preset="demo", out=out, seed=seed, command=command, progress=True, jobs=jobs)
    elapsed = time.perf_counter() - t0
    meta = results.get("_meta", {}).get("sizes", {}).get(TASK, {})
    print()
    print(report.results_table_text({TASK: results[TASK]}))
    print(f"Sizes used: {meta.get('base')} base, {meta.get('support')} support, {meta.get('full_teleop')} full-teleop "
          f"demos; {preset.trials(TASK)} trials x {len(results[TASK]['info']['positions'])} positions per method; "
          f"steps {preset.steps}.")
    print(comparison_line(results[TASK]))
    if lines := experts_lines(results[TASK]):
        print(lines)
    print(size_note(results[TASK]))
    print(f"report: {Path(out) / 'report.md'}\nfigures: {Path(out) / 'figures'}\ntime: {elapsed / 60:.1f} min")
    return 0
