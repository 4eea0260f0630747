"""Training-seed pooling, the seed-level bootstrap and the exact McNemar test against hand-computed values."""

import math

import numpy as np
import pytest

from bridge.eval.success_stats import (
    TrialResult,
    bootstrap_seed_rates,
    comparisons,
    mcnemar_exact,
    paired_comparison,
    pooled,
    seed_interval,
    wilson,
)

RUBRIC = {"full": 1.0, "failed": 0.0}


def _trials(outcomes, method="bridge", positions="LR"):
    """Trials from a string of 1/0/g (success, failure, gave up), filled position by position."""
    out = []
    per = len(outcomes) // len(positions)
    for j, o in enumerate(outcomes):
        pos, i = positions[j // per], j % per
        if o == "g":
            out.append(TrialResult("pipe", method, pos, i, i, "", 0.0, False, faulted=True, gave_up=True))
        else:
            out.append(TrialResult("pipe", method, pos, i, i, "full" if o == "1" else "failed", float(o == "1"),
                                   o == "1"))
    return out


@pytest.mark.parametrize("b,c", [(1, 6), (0, 5), (3, 3), (2, 9), (10, 0)])
def test_mcnemar_exact_against_the_binomial_sum(b, c):
    n = b + c
    hand = min(1.0, 2 * sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2**n)
    assert mcnemar_exact(b, c) == pytest.approx(hand, rel=1e-12)
    assert mcnemar_exact(c, b) == pytest.approx(hand, rel=1e-12)


def test_mcnemar_exact_known_figures():
    assert mcnemar_exact(1, 6) == pytest.approx(0.125)  # 2 * (1 + 7) / 128
    assert mcnemar_exact(0, 5) == pytest.approx(0.0625)  # 2 / 32
    assert mcnemar_exact(3, 3) == 1.0 and mcnemar_exact(0, 0) == 1.0
    scipy_stats = pytest.importorskip("scipy.stats")
    assert mcnemar_exact(2, 9) == pytest.approx(scipy_stats.binomtest(2, 11, 0.5).pvalue, rel=1e-9)
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_paired_comparison_counts_discordant_pairs_within_each_training_seed():
    # seed 0: bridge 1100|1100, baseline 0100|0000 -> only bridge on (L0, R0, R1): b=3, c=0
    # seed 1: bridge 0g00, baseline 1010 -> only the baseline on (L0, R0): c=2; the given-up trial (L1) is a
    # failure that ties with the baseline's failure there
    ours = {0: _trials("11001100"), 1: _trials("0g00")}
    base = {0: _trials("01000000", "base"), 1: _trials("1010", "base")}
    got = paired_comparison(ours, base)
    assert (got["b"], got["c"], got["n_pairs"]) == (3, 2, 12)
    assert got["diff"] == pytest.approx(1 / 12)
    assert got["p_value"] == pytest.approx(mcnemar_exact(3, 2)) and got["p_value"] == 1.0
    # seeds only one method has are not paired
    assert paired_comparison({0: ours[0], 2: _trials("1111")}, base)["n_pairs"] == 8
    cmp = comparisons({"bridge": ours, "base_handheld": base, "naive_mix": base})
    assert set(cmp) == {"bridge_vs_base_handheld", "bridge_vs_naive_mix"}


def test_pooled_sums_the_seeds_and_keeps_them_apart():
    per_seed = {0: _trials("11000000"), 1: _trials("1111g000"), 2: _trials("1g")}
    got = pooled(per_seed, ["L", "R"], RUBRIC)
    assert [s["seed"] for s in got["seeds"]] == [0, 1, 2]
    assert [(s["trials"], s["successes"], s["gave_up"]) for s in got["seeds"]] == [(8, 2, 0), (8, 4, 1), (2, 1, 1)]
    assert got["seeds"][1]["success_rate"] == pytest.approx(0.5) and got["seeds"][1]["faults"] == 1
    assert (got["trials"], got["successes"], got["gave_up"]) == (18, 7, 2)
    assert got["success_rate"] == pytest.approx(7 / 18) and got["ci95"] == pytest.approx(list(wilson(7, 18)))
    assert got["gave_up_by_position"] == {"L": 0, "R": 2}  # "1111|g000" and "1|g"
    assert got["seed_interval"]["n_seeds"] == 3 and got["seed_interval"]["ci95"] is not None


def test_seed_bootstrap_with_two_seeds_has_the_hand_computed_distribution():
    # seeds at 2/10 and 8/10: a draw of two seeds pools to 0.2 (p 1/4), 0.5 (p 1/2) or 0.8 (p 1/4)
    rates = bootstrap_seed_rates([2, 8], [10, 10], resamples=20_000)
    values, freq = np.unique(np.round(rates, 9), return_counts=True)
    assert values.tolist() == [0.2, 0.5, 0.8]
    assert freq / freq.sum() == pytest.approx([0.25, 0.5, 0.25], abs=0.015)
    assert seed_interval([2, 8], [10, 10])["ci95"] == pytest.approx([0.2, 0.8])


def test_seed_bootstrap_pools_by_trials_not_by_mean_rate():
    # seeds 1/2 and 0/10: the draw (a, b) pools to 1/12, not the mean rate 1/4
    rates = bootstrap_seed_rates([1, 0], [2, 10], resamples=4000)
    assert set(np.round(rates, 9).tolist()) == {round(1 / 12, 9), 0.5, 0.0}


def test_seed_interval_is_fixed_by_its_generator_and_absent_for_one_seed():
    a = seed_interval([3, 5, 9], [10, 10, 10])
    assert a == seed_interval([3, 5, 9], [10, 10, 10])
    assert 0.3 <= a["ci95"][0] <= a["ci95"][1] <= 0.9
    one = seed_interval([3], [10])
    assert one["ci95"] is None and "one training seed" in one["note"]
