"""The demonstrators' own success under the evaluation protocol (the ceiling of every expert)."""

import pytest

from bridge.eval.demonstrator import demonstrator_success


def test_scripted_demonstrators_succeed_from_the_evaluation_resets():
    pytest.importorskip("mujoco")
    res = demonstrator_success("battery", 1, seed=0, kinds=("teleop", "support"), positions=["C"])
    assert set(res) == {"teleop", "support"}
    for kind, r in res.items():
        assert r["trials"] == 1 and r["faults"] == 0, (kind, r)
        assert r["successes"] == 1 and r["outcomes"] == {"full": 1}, (kind, r)
        assert r["ci95"][0] < 1.0 == r["ci95"][1]
    assert res["support"]["start"] == "pre_insert" and res["teleop"]["start"] == "reset"
