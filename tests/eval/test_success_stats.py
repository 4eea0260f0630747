"""Wilson intervals against published values; aggregation in the paper's table layout."""

import pytest

from bridge.eval.success_stats import TrialResult, aggregate, binary_metrics, wilson


@pytest.mark.parametrize(
    "k,n,lo,hi",
    [  # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score)
        (81, 263, 0.2553, 0.3662),
        (15, 148, 0.0624, 0.1605),
        (0, 20, 0.0, 0.1611),
        (1, 29, 0.0061, 0.1718),
        # symmetric case: centre 0.5
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
    ],
)
def test_wilson_known_values(k, n, lo, hi):
    got = wilson(k, n)
    assert got[0] == pytest.approx(lo, abs=5e-5)
    assert got[1] == pytest.approx(hi, abs=5e-5)


def test_wilson_edges_and_errors():
    assert wilson(0, 0) == (0.0, 1.0)
    assert wilson(0, 30)[0] == 0.0 and wilson(30, 30)[1] == 1.0
    with pytest.raises(ValueError):
        wilson(3, 2)


RUBRIC = {"full": 1.0, "partial": 0.75, "aligned": 0.5, "failed": 0.0}


def _t(pos, label, faulted=False, i=0):
    return TrialResult(task="pipe", method="bridge", position=pos, trial=i, seed=i, label="" if faulted else label,
                       score=0.0 if faulted else RUBRIC[label], success=(label == "full") and not faulted,
                       faulted=faulted)


def test_aggregate_counts_score_and_faults():
    trials = [_t("L", "full"), _t("L", "partial"), _t("C", "full"), _t("C", "aligned"), _t("R", "failed"),
              _t("R", "", faulted=True)]
    agg = aggregate(trials, ["L", "C", "R"], RUBRIC)
    assert agg["trials"] == 5 and agg["faults"] == 1 and agg["faults_by_position"]["R"] == 1
    assert agg["successes"] == 2 and agg["success_rate"] == pytest.approx(0.4)
    assert agg["score"] == pytest.approx(1 + 0.75 + 1 + 0.5 + 0) and agg["max_score"] == 5.0
    assert agg["counts"]["full"] == {"L": 1, "C": 1, "R": 0}
    assert agg["counts"]["failed"] == {"L": 0, "C": 0, "R": 1}
    assert list(agg["counts"]) == ["full", "partial", "aligned", "failed"]
    assert agg["ci95"] == pytest.approx(list(wilson(2, 5)))


def test_aggregate_pools_contact_records():
    def c(touched, pushes, seated, t=None, comp=0.0):
        return {"touched": touched, "pushes": pushes, "seated": seated, "contact_to_seat_s": t,
                "max_compression_mm": comp, "travel_mm": 6.0}

    trials = [_t("L", "full"), _t("L", "full"), _t("C", "full"), _t("C", "partial"), _t("R", "failed"),
              _t("R", "", faulted=True)]
    recs = [c(True, 1, True, 0.5, 4.1), c(True, 5, True, 4.0, 4.0), c(True, 2, True, 1.5, 4.2),
            c(True, 7, False, None, 2.5), c(False, 0, False), c(True, 9, False, None, 3.5)]
    for t, r in zip(trials, recs):
        t.extra["contact"] = r
    got = aggregate(trials, ["L", "C", "R"], RUBRIC)["contact"]
    # the faulted trial's record is left out, as its outcome is
    assert got == {"trials": 5, "touched": 4, "seated": 3, "first_push": 1, "pushes_median": 2.0,
                   "contact_to_seat_s_median": 1.5, "max_compression_mm_median": 2.5, "travel_mm": 6.0,
                   "seated_within_s": {"1": 1, "2": 2, "5": 3}}
    assert "contact" not in aggregate([_t("L", "full")], ["L", "C", "R"], RUBRIC)  # no records, no summary


def test_aggregate_rejects_unknown_label():
    with pytest.raises(ValueError, match="not in the rubric"):
        aggregate([TrialResult("pipe", "b", "L", 0, 0, "bogus", 0.0, False)], ["L"], RUBRIC)


def test_binary_metrics():
    m = binary_metrics([1, 1, 0, 0, 1], [1, 0, 0, 1, 1])
    assert (m["tp"], m["fp"], m["tn"], m["fn"]) == (2, 1, 1, 1)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert binary_metrics([0, 0], [0, 0])["precision"] is None


def _a(pos, i, attempt, label="", faulted=False, gave_up=False, method="bridge"):
    """One attempt of trial ``i`` at ``pos``."""
    return TrialResult(task="pipe", method=method, position=pos, trial=i, seed=100 * i + attempt,
                       label="" if faulted else label, score=0.0 if faulted else RUBRIC[label],
                       success=(label == "full") and not faulted, faulted=faulted, attempt=attempt, gave_up=gave_up)


def test_a_trial_whose_every_attempt_faulted_is_a_failure_in_the_denominator():
    trials = [
        _a("L", 0, 0, "full"),
        _a("L", 1, 0, faulted=True), _a("L", 1, 1, "partial"),  # re-run after a fault: its valid outcome counts
        _a("C", 0, 0, faulted=True), _a("C", 0, 1, faulted=True, gave_up=True),  # cap ran out: a failure
        _a("R", 0, 0, faulted=True), _a("R", 0, 1, faulted=True, gave_up=True),
        _a("R", 1, 0, "full"),
        _a("R", 2, 0, faulted=True),  # unfinished (no valid attempt, not given up): left out
    ]
    agg = aggregate(trials, ["L", "C", "R"], RUBRIC)
    assert agg["trials"] == 5 and agg["successes"] == 2 and agg["success_rate"] == pytest.approx(0.4)
    assert agg["gave_up"] == 2 and agg["gave_up_by_position"] == {"L": 0, "C": 1, "R": 1}
    assert agg["faults"] == 6 and agg["faults_by_position"] == {"L": 1, "C": 2, "R": 3}
    assert agg["trials_by_position"] == {"L": 2, "C": 1, "R": 2}
    assert agg["score"] == pytest.approx(1 + 0.75 + 1) and agg["max_score"] == 5.0
    assert agg["ci95"] == pytest.approx(list(wilson(2, 5)))
    # given-up trials are in no rubric level
    assert sum(sum(v.values()) for v in agg["counts"].values()) == 3


def test_trial_outcomes_keep_the_valid_attempts_and_label_the_given_up():
    from bridge.eval.success_stats import GAVE_UP, trial_outcomes

    out = {(t.position, t.trial): t for t in trial_outcomes(
        [_a("L", 0, 1, "partial"), _a("L", 0, 0, faulted=True), _a("C", 0, 0, faulted=True, gave_up=True)])}
    assert out["L", 0].label == "partial" and out["L", 0].attempt == 1 and not out["L", 0].gave_up
    g = out["C", 0]
    assert g.label == GAVE_UP and g.gave_up and not g.success and g.score == 0.0
