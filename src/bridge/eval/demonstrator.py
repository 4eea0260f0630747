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


# Each expert, what it is measured on, and the demonstrator whose demos it was trained on.  The
# handheld base is trained on handheld demos that the paper does not expect it to finish: its own
# part is the approach, so it is measured on reaching the task's support phase (``env.task.phase()``,
# e.g. the battery at the holder's opening in the hand; a success counts as reached).
EXPERTS = (
    ("base_teleop", "teleop", "success on the full task", "success"),
    ("support_alone", "support", "success from the support start (pre_insert)", "success"),
    ("base_handheld", "handheld", "reaching the support phase", "reached_phase"),
)
TARGET_RATIO = 0.8  # an expert "learned what it was shown" at >= 80 % of its demonstrator's success


def experts_against_demonstrators(per_seed: dict, demonstrator: dict) -> dict:
    """``per_seed[method][training seed]``: the attempts of ``base_teleop``, ``support_alone`` and
    ``base_handheld`` (missing methods are skipped); ``demonstrator``: :func:`demonstrator_success`.

    Per expert: what it is measured on, trials, successes, rate, Wilson ci95 pooled over the
    training seeds, the per-seed counts, the demonstrator's rate on the same resets and the ratio of
    the two (``meets_target``: ratio >= ``TARGET_RATIO``).  The demonstrator's rate for the
    ``reached_phase`` measure is its success rate (a success reaches the phase on the way); an
    expert whose attempts do not record the measure is left out."""
    from bridge.eval.success_stats import trial_outcomes

    out = {}
    for method, kind, what, measure in EXPERTS:
        if method not in per_seed or kind not in demonstrator:
            continue
        attempts = [t for ts in per_seed[method].values() for t in ts]
        if measure != "success" and not all(measure in t.extra for t in attempts if not t.faulted):
            continue  # evaluated by code that did not record the measure
        seeds = []
        for ts in sorted(per_seed[method]):
            outs = trial_outcomes(per_seed[method][ts])
            k = sum(bool(o.success if measure == "success" else o.extra.get(measure, False)) for o in outs)
            seeds.append({"seed": int(ts), "trials": len(outs), "successes": k})
        out[method] = expert_entry(what, kind, seeds, demonstrator)
    return out


def expert_entry(what: str, kind: str, seeds: Sequence[dict], demonstrator: dict) -> dict:
    """One expert's entry of :func:`experts_against_demonstrators` from its per-seed counts
    (``{"seed", "trials", "successes"}``): pooled rate, Wilson ci95, ratio to the demonstrator."""
    seeds = sorted((dict(s) for s in seeds), key=lambda s: s["seed"])
    k_all, n_all = sum(int(s["successes"]) for s in seeds), sum(int(s["trials"]) for s in seeds)
    rate = k_all / n_all if n_all else 0.0
    demo = float(demonstrator[kind]["success_rate"])
    ratio = rate / demo if demo > 0 else None
    return {"measure": what, "trials": n_all, "successes": k_all, "rate": rate,
            "ci95": list(wilson(k_all, n_all)), "seeds": seeds, "demonstrator": kind,
            "demonstrator_rate": demo, "ratio": ratio,
            "meets_target": ratio is not None and ratio >= TARGET_RATIO}
