"""The demonstrators' own success under the evaluation protocol (the ceiling of every expert)."""

import pytest

from bridge.errors import BridgeError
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
    with pytest.raises(BridgeError, match="not \\['X'\\]"):
        demonstrator_success("battery", 1, positions=["X"])


def test_the_bench_records_the_demonstrators_once(tmp_path):
    pytest.importorskip("mujoco")
    from bridge.eval.bench import Bench, BenchOptions
    from bridge.eval.presets import get_preset

    preset = get_preset("tiny").override({"demonstrator": True})
    b = Bench(BenchOptions(out=tmp_path, tasks=("battery",), preset=preset, progress=False))
    first = b.demonstrator("battery")
    assert set(first) == {"handheld", "teleop", "support"}
    assert all(r["trials"] == 3 and r["successes"] == 3 for r in first.values())  # 1 trial x L-C-R each
    assert b.ledger.done("battery/demonstrator")
    import json

    path = tmp_path / "battery" / "demonstrator.json"
    path.write_text(json.dumps({**first, "marker": {}}))
    assert b.demonstrator("battery") == {**first, "marker": {}}  # resumed: read back, not re-run
