"""Success statistics for the paper's evaluation tables.

A trial ends in one rubric level (e.g. ``full`` 1.0, ``partial`` 0.75, ...).  Faulted attempts are not
policy outcomes (the paper excludes and re-runs them), so they are counted apart; a trial whose every
allowed attempt faulted counts as a failure (``gave_up``).  Intervals are Wilson score intervals:
they stay inside [0, 1] and behave at 0/n and n/n, where the normal approximation collapses —
important at the paper's 25-30 trials.  Over training seeds: pooled rates, a bootstrap interval
over the seeds, and exact McNemar tests on the trials two methods share.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

Z95 = 1.959963984540054  # two-sided 95 % standard-normal quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials; (0, 1) when n == 0."""
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"wilson: need 0 <= k <= n, got k={k}, n={n}")
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    lo, hi = max(0.0, centre - half), min(1.0, centre + half)
    # exact endpoints at the boundaries (floating error would give 1e-17 instead of 0)
    if k == 0:
        lo = 0.0
    if k == n:
        hi = 1.0
    return (lo, hi)


@dataclass
class TrialResult:
    """One evaluation trial of one method at one fixture position."""

    task: str
    method: str
    position: str
    trial: int  # index within the position (0..trials_per_position-1)
    seed: int  # environment reset seed: identical across methods for the same (position, trial)
    label: str  # rubric level reached ("" when faulted)
    score: float
    success: bool
    faulted: bool = False
    fault_reason: str = ""
    attempt: int = 0  # 0 = first try; re-runs after faults count up
    gave_up: bool = False  # a faulted attempt that was the trial's last allowed one: the trial is a failure
    steps: int = 0  # policy steps taken
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0
    support_fraction: float = 0.0  # share of policy steps on the support expert
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrialResult:
        """From :meth:`to_dict`; keys that are not fields (e.g. a report's ``train_seed``) are left out."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


GAVE_UP = "gave_up"  # the label of a trial whose every allowed attempt faulted: a failure, score 0


def trial_outcomes(trials: Iterable[TrialResult]) -> list[TrialResult]:
    """The outcomes of a method's attempts: every valid attempt, plus one ``gave_up`` failure for each
    trial (position, index) whose attempts all faulted up to the cap.

    Faulted attempts followed by a valid re-run are not outcomes (the paper re-runs them).  A trial
    whose cap ran out (the evaluator flags its last attempt ``gave_up``) enters the denominator as a
    failure instead of being dropped, which would flatter the methods that fault most.  A trial with
    faulted attempts only and no flag is unfinished (an interrupted evaluation, or results recorded
    before the flag existed) and is left out.
    """
    trials = list(trials)
    has_valid = {(t.position, t.trial) for t in trials if not t.faulted}
    last: dict[tuple[str, int], TrialResult] = {}
    for t in trials:
        key = (t.position, t.trial)
        if t.gave_up and key not in has_valid and (key not in last or t.attempt >= last[key].attempt):
            last[key] = t
    out = [t for t in trials if not t.faulted]
    out += [replace(t, label=GAVE_UP, score=0.0, success=False, gave_up=True) for t in last.values()]
    return out


def aggregate(trials: Iterable[TrialResult], positions: Sequence[str], rubric: dict[str, float]) -> dict:
    """Summarise one method's trials on one task (one training seed) in the layout of ``results.json``.

    Returns trials (one per trial: valid outcomes plus ``gave_up`` failures), successes,
    success_rate, ci95 (Wilson), score (sum of rubric points; a given-up trial scores 0),
    max_score, faults (every faulted attempt, re-run or not), gave_up (trials whose every attempt
    faulted) with ``gave_up_by_position``, and ``counts[label][position]`` for every rubric level,
    including levels nobody reached (given-up trials are in no rubric level).
    """
    trials = list(trials)
    return _summary(trial_outcomes(trials), trials, positions, rubric)


def _summary(outcomes: list[TrialResult], attempts: list[TrialResult], positions: Sequence[str],
             rubric: dict[str, float]) -> dict:
    valid = [t for t in outcomes if not t.gave_up]
    unknown = sorted({t.label for t in valid} - set(rubric))
    if unknown:
        raise ValueError(f"aggregate: trial labels {unknown} are not in the rubric {sorted(rubric)}")
    bad_pos = sorted({t.position for t in attempts} - set(positions))
    if bad_pos:
        raise ValueError(f"aggregate: positions {bad_pos} are not among {list(positions)}")
    counts = {label: {p: 0 for p in positions} for label in rubric_order(rubric)}
    for t in valid:
        counts[t.label][t.position] += 1
    per_pos = lambda ts: {p: sum(1 for t in ts if t.position == p) for p in positions}  # noqa: E731
    n = len(outcomes)
    k = sum(1 for t in outcomes if t.success)
    lo, hi = wilson(k, n)
    gave_up = [t for t in outcomes if t.gave_up]
    return {
        "trials": n,
        "successes": k,
        "success_rate": (k / n) if n else 0.0,
        "ci95": [lo, hi],
        "score": sum(float(t.score) for t in valid),
        "max_score": float(n) * max(rubric.values()),
        "faults": sum(1 for t in attempts if t.faulted),
        "faults_by_position": per_pos([t for t in attempts if t.faulted]),
        "gave_up": len(gave_up),
        "gave_up_by_position": per_pos(gave_up),
        "counts": counts,
        "trials_by_position": per_pos(outcomes),
        "support_fraction": (sum(t.support_fraction for t in valid) / len(valid)) if valid else 0.0,
        **({"contact": contact} if (contact := contact_summary(valid)) else {}),
    }


CONTACT_BUDGETS_S = (1.0, 2.0, 5.0)  # fixed before any result was seen; not tuned


def contact_summary(trials: Iterable[TrialResult]) -> dict:
    """Pool the per-trial contact-phase records (``extra["contact"]``, tasks with a spring terminal).

    touched: trials that reached the terminal; seated; first_push: seated on the first compression;
    pushes_median and contact_to_seat_s_median over the seated; max_compression_mm_median over the
    touched but not seated (how far short of ``travel_mm`` a push stopped); seated_within_s[b]: seated
    at most b s after first touch.  Empty when no trial has a record.
    """
    recs = [t.extra["contact"] for t in trials if isinstance(t.extra, dict) and t.extra.get("contact")]
    if not recs:
        return {}
    seated = [r for r in recs if r.get("seated")]
    short = [r for r in recs if r.get("touched") and not r.get("seated")]
    med = lambda xs: float(np.median(xs)) if xs else None  # noqa: E731
    return {
        "trials": len(recs),
        "touched": sum(1 for r in recs if r.get("touched")),
        "seated": len(seated),
        "first_push": sum(1 for r in seated if int(r.get("pushes", 0)) <= 1),
        "pushes_median": med([int(r.get("pushes", 0)) for r in seated]),
        "contact_to_seat_s_median": med([float(r["contact_to_seat_s"]) for r in seated
                                         if r.get("contact_to_seat_s") is not None]),
        "max_compression_mm_median": med([float(r.get("max_compression_mm", 0.0)) for r in short]),
        "travel_mm": float(recs[0].get("travel_mm", float("nan"))),
        # seated within a budget of time from first touching the terminal: persistence against the
        # spring pays off only when the episode leaves time to retry (the sim's limit is 40 s)
        "seated_within_s": {f"{b:g}": sum(1 for r in seated if r.get("contact_to_seat_s") is not None
                                          and float(r["contact_to_seat_s"]) <= b) for b in CONTACT_BUDGETS_S},
    }


def rubric_order(rubric: dict[str, float]) -> list[str]:
    """Rubric levels from the best to the worst score (the paper's column order)."""
    return sorted(rubric, key=lambda label: -float(rubric[label]))


def binary_metrics(pred: Sequence[bool], truth: Sequence[bool]) -> dict:
    """TP/FP/TN/FN, accuracy, precision and recall of the positive (support) class.

    Precision or recall with an empty denominator is None (the paper prints ``--``).
    """
    tp = fp = tn = fn = 0
    for p, t in zip(pred, truth, strict=True):
        p, t = bool(p), bool(t)
        if p and t:
            tp += 1
        elif p and not t:
            fp += 1
        elif t:
            fn += 1
        else:
            tn += 1
    n = tp + fp + tn + fn
    return {
        "tp": tp,
        "fp": fp,
        "tn": tn,
        "fn": fn,
        "n": n,
        "accuracy": (tp + tn) / n if n else None,
        "precision": tp / (tp + fp) if (tp + fp) else None,
        "recall": tp / (tp + fn) if (tp + fn) else None,
    }


# ------------------------------------------------------------------ training seeds and paired tests

SEED_RESAMPLES = 10_000  # bootstrap resamples of the training seeds
SEED_RNG = 20_240_601  # the bootstrap's fixed generator seed: a report re-renders to the same interval


def pooled(per_seed: Mapping[int, Sequence[TrialResult]], positions: Sequence[str], rubric: dict[str, float]) -> dict:
    """One method's trials over several training seeds: :func:`aggregate` of every seed's outcomes
    pooled (trials, successes, Wilson ``ci95`` over all of them), plus ``seeds`` (the per-seed
    figures) and ``seed_interval`` (bootstrap over training seeds, :func:`seed_interval`)."""
    outcomes, attempts, seeds = [], [], []
    for seed in sorted(per_seed):
        trials = list(per_seed[seed])
        one = trial_outcomes(trials)
        outcomes += one
        attempts += trials
        agg = _summary(one, trials, positions, rubric)
        seeds.append({"seed": int(seed), **{k: agg[k] for k in ("trials", "successes", "success_rate", "score",
                                                                "faults", "gave_up")}})
    out = _summary(outcomes, attempts, positions, rubric)
    out["seeds"] = seeds
    out["seed_interval"] = seed_interval([s["successes"] for s in seeds], [s["trials"] for s in seeds])
    return out


def bootstrap_seed_rates(successes: Sequence[int], trials: Sequence[int], resamples: int = SEED_RESAMPLES,
                         rng_seed: int = SEED_RNG) -> np.ndarray:
    """Pooled success rates of ``resamples`` draws of the training seeds with replacement.

    A draw picks as many seeds as there are and pools their trials (sum of successes over sum of
    trials), so a seed weighs by its trials, as in the pooled rate itself.
    """
    k, n = np.asarray(successes, dtype=float), np.asarray(trials, dtype=float)
    rng = np.random.default_rng(rng_seed)
    idx = rng.integers(0, len(k), size=(int(resamples), len(k)))
    tot = n[idx].sum(axis=1)
    return np.divide(k[idx].sum(axis=1), tot, out=np.zeros_like(tot), where=tot > 0)


def seed_interval(successes: Sequence[int], trials: Sequence[int], level: float = 0.95,
                  resamples: int = SEED_RESAMPLES, rng_seed: int = SEED_RNG) -> dict:
    """Percentile bootstrap interval over training seeds of the pooled success rate.

    It says how much the rate moves between training runs, which the Wilson interval (trials of
    one pooled sample) does not.  With one seed there is nothing to resample: ``ci95`` is None and
    the note says so.
    """
    n_seeds = len(successes)
    out = {"ci95": None, "n_seeds": n_seeds, "resamples": int(resamples), "rng_seed": int(rng_seed),
           "method": "percentile bootstrap over training seeds of the pooled success rate"}
    if n_seeds < 2:
        out["note"] = "one training seed: no seed-level interval"
        return out
    rates = bootstrap_seed_rates(successes, trials, resamples, rng_seed)
    a = (1.0 - level) / 2.0
    out["ci95"] = [float(np.quantile(rates, a)), float(np.quantile(rates, 1.0 - a))]
    return out


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value: under no difference each of the b + c discordant pairs goes
    either way with probability 1/2, so p = 2 P[X <= min(b, c)], X ~ Binomial(b + c, 1/2), at most 1."""
    if b < 0 or c < 0:
        raise ValueError(f"mcnemar_exact: need b, c >= 0, got b={b}, c={c}")
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))
    return min(1.0, 2.0 * tail / 2.0**n)


def paired_comparison(a: Mapping[int, Sequence[TrialResult]], b: Mapping[int, Sequence[TrialResult]]) -> dict:
    """Method ``a`` against ``b`` on the same trials: exact McNemar over the discordant pairs.

    Both map training seed -> attempts.  A pair is one trial (position, index) of one training seed
    that both methods ran (the same trial seeds); given-up trials are failures.  ``b`` counts the
    pairs where only ``a`` succeeded, ``c`` those where only the other did; pairs of every training
    seed are pooled into one test (each discordant pair is a fair coin under no difference,
    whatever its seed).  ``diff`` = (b - c) / n_pairs, ``a``'s success rate minus the other's on the
    paired trials.
    """
    n_pairs = only_a = only_b = 0
    for seed in sorted(set(a) & set(b)):
        oa = {(t.position, t.trial): t.success for t in trial_outcomes(a[seed])}
        ob = {(t.position, t.trial): t.success for t in trial_outcomes(b[seed])}
        for key in oa.keys() & ob.keys():
            n_pairs += 1
            only_a += oa[key] and not ob[key]
            only_b += ob[key] and not oa[key]
    return {"diff": (only_a - only_b) / n_pairs if n_pairs else None,
            "p_value": mcnemar_exact(only_a, only_b) if n_pairs else None,
            "n_pairs": n_pairs, "b": only_a, "c": only_b, "test": "exact McNemar, two-sided"}


def comparisons(per_method: Mapping[str, Mapping[int, Sequence[TrialResult]]], ours: str = "bridge",
                baselines: Sequence[str] = ("base_handheld", "naive_mix", "base_teleop")) -> dict:
    """``{"<ours>_vs_<baseline>": paired_comparison(...)}`` for each baseline evaluated beside ours."""
    if ours not in per_method:
        return {}
    return {f"{ours}_vs_{m}": paired_comparison(per_method[ours], per_method[m]) for m in baselines
            if m in per_method}
