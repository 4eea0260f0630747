"""The scripted demonstrators' own success under the evaluation protocol: the ceiling each learned
expert is measured against.

Each demonstrator runs once per evaluation trial, from that trial's reset seed and fixture position
(``trials.trial_seed``, attempt 0): the handheld and teleop operators on the full task, the support
operator from its own start (``start: pre_insert``, the state its segments begin in).  A fault is
a failure (no re-runs: the demonstrators are scripted, a re-run with another seed would be another
trial).  The rubric is the task's.
"""

from __future__ import annotations

from collections.abc import Sequence

from bridge.errors import BridgeError
from bridge.eval.success_stats import wilson
from bridge.eval.trials import trial_seed

KINDS = ("handheld", "teleop", "support")


def demonstrator_success(task: str, trials_per_position: int, seed: int = 0, kinds: Sequence[str] = KINDS,
                         positions: Sequence[str] | None = None) -> dict:
    """Per demonstrator kind: trials, successes, success_rate, ci95 (Wilson), faults, score and the
    outcome counts, over ``trials_per_position`` trials at each fixture position."""
    from bridge.sim import make_env
    from bridge.sim.demos import record_episode

    env = make_env(task, obs_mode="lowdim", seed=seed)
    try:
        positions = list(positions or env.positions)  # indexed as evaluate indexes them (trial seeds)
        bad = [p for p in positions if p not in env.positions]
        if bad:
            raise BridgeError(f"demonstrator_success: task {task!r} has positions {list(env.positions)}, not {bad}")
        out: dict = {}
        for kind in kinds:
            successes = faults = 0
            score = 0.0
            outcomes: dict[str, int] = {}
            for pi, pos in enumerate(positions):
                for i in range(trials_per_position):
                    s = trial_seed(seed, pi, i, 0)
                    _, _, info = record_episode(env, task, kind, s, fixture=pos)
                    bad = bool(info["faulted"] or info["error"])
                    label = "faulted" if bad else str(info["outcome"])
                    outcomes[label] = outcomes.get(label, 0) + 1
                    faults += bad
                    if not bad:
                        successes += bool(info["success"])
                        score += float(info["score"])
            n = trials_per_position * len(positions)
            lo, hi = wilson(successes, n)
            out[kind] = {"trials": n, "successes": successes, "success_rate": successes / n if n else 0.0,
                         "ci95": [lo, hi], "faults": faults, "score": round(score, 6),
                         "outcomes": outcomes, "start": "pre_insert" if kind == "support" else "reset"}
        return out
    finally:
        env.close()
