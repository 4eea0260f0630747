"""Success statistics for the paper's evaluation tables.

A trial ends in one rubric level (e.g. ``full`` 1.0, ``partial`` 0.75, ...).  Faulted trials are not
policy outcomes (the paper excludes and re-runs them), so they are counted apart and never enter the
success rate or the score.  Intervals are Wilson score intervals: they stay inside [0, 1] and behave
at 0/n and n/n, where the normal approximation collapses — important at the paper's 25-30 trials.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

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
        return cls(**d)


def aggregate(trials: Iterable[TrialResult], positions: Sequence[str], rubric: dict[str, float]) -> dict:
    """Summarise one method's trials on one task in the layout of ``results.json``.

    Returns trials (valid, i.e. not faulted), successes, success_rate, ci95 (Wilson), score (sum of
    rubric points), max_score, faults (faulted attempts, excluded), and ``counts[label][position]``
    for every rubric level, including levels nobody reached.
    """
    trials = list(trials)
    valid = [t for t in trials if not t.faulted]
    faults = sum(1 for t in trials if t.faulted)
    unknown = sorted({t.label for t in valid} - set(rubric))
    if unknown:
        raise ValueError(f"aggregate: trial labels {unknown} are not in the rubric {sorted(rubric)}")
    bad_pos = sorted({t.position for t in trials} - set(positions))
    if bad_pos:
        raise ValueError(f"aggregate: positions {bad_pos} are not among {list(positions)}")
    counts = {label: {p: 0 for p in positions} for label in rubric_order(rubric)}
    for t in valid:
        counts[t.label][t.position] += 1
    faults_by_position = {p: sum(1 for t in trials if t.faulted and t.position == p) for p in positions}
    n = len(valid)
    k = sum(1 for t in valid if t.success)
    lo, hi = wilson(k, n)
    score = sum(float(t.score) for t in valid)
    return {
        "trials": n,
        "successes": k,
        "success_rate": (k / n) if n else 0.0,
        "ci95": [lo, hi],
        "score": score,
        "max_score": float(n) * max(rubric.values()),
        "faults": faults,
        "faults_by_position": faults_by_position,
        "counts": counts,
        "trials_by_position": {p: sum(1 for t in valid if t.position == p) for p in positions},
        "support_fraction": (sum(t.support_fraction for t in valid) / n) if n else 0.0,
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
