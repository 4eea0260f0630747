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


def test_the_sim_backend_records_whether_the_support_phase_was_reached():
    pytest.importorskip("mujoco")
    from bridge.runtime.backends import SimBackend

    be = SimBackend.make("battery", seed=0, start="pre_insert")  # part in hand at the opening
    try:
        be.advance()
        assert be.reached_phase and be.outcome()["reached_phase"]
        be.reset(seed=0)  # from the tray: the phase is seconds away
        for _ in range(3):
            be.advance()
        assert not be.reached_phase and not be.outcome()["reached_phase"]
    finally:
        be.close()


def test_each_expert_is_measured_against_its_own_demonstrator():
    from bridge.eval.demonstrator import experts_against_demonstrators
    from bridge.eval.trials import TrialResult

    def trial(method, i, success=False, reached=False, faulted=False, attempt=0, gave_up=False):
        return TrialResult(task="battery", method=method, position="C", trial=i, seed=i, label="" if faulted else "x",
                           score=0.0, success=success, faulted=faulted, attempt=attempt, gave_up=gave_up,
                           extra={"reached_phase": reached and not faulted})

    per_seed = {
        "base_teleop": {0: [trial("t", 0, True), trial("t", 1, True), trial("t", 2)],
                        1: [trial("t", 0, True), trial("t", 1), trial("t", 2, faulted=True),
                            trial("t", 2, True, attempt=1)]},
        "support_alone": {0: [trial("s", i, True) for i in range(3)]},
        # the handheld base never seats, but reaches the support phase in 2 of 3 (a given-up trial counts as not)
        "base_handheld": {0: [trial("h", 0, reached=True), trial("h", 1, reached=True),
                              trial("h", 2, faulted=True, gave_up=True)]},
    }
    demo = {kind: {"success_rate": 1.0} for kind in ("teleop", "support", "handheld")}
    out = experts_against_demonstrators(per_seed, demo)
    assert list(out) == ["base_teleop", "support_alone", "base_handheld"]
    t = out["base_teleop"]
    assert (t["successes"], t["trials"]) == (4, 6) and [s["successes"] for s in t["seeds"]] == [2, 2]
    assert t["ratio"] == pytest.approx(4 / 6) and not t["meets_target"]
    assert out["support_alone"]["ratio"] == 1.0 and out["support_alone"]["meets_target"]
    h = out["base_handheld"]
    assert (h["successes"], h["trials"]) == (2, 3) and h["measure"] == "reaching the support phase"
    assert h["ci95"][0] < 2 / 3 < h["ci95"][1]
    half = experts_against_demonstrators(per_seed, {**demo, "teleop": {"success_rate": 0.8}})["base_teleop"]
    assert half["ratio"] == pytest.approx((4 / 6) / 0.8) and half["meets_target"]
    assert experts_against_demonstrators({"base_teleop": per_seed["base_teleop"]}, {}) == {}
    old = {0: [TrialResult(task="battery", method="h", position="C", trial=0, seed=0, label="x", score=0.0,
                           success=False, faulted=False)]}  # evaluated before reached_phase was recorded
    assert "base_handheld" not in experts_against_demonstrators({"base_handheld": old}, demo)


def test_a_perturbed_preset_records_its_teleoperated_sets_with_recoveries(tmp_path):
    pytest.importorskip("mujoco")
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.errors import ConfigError
    from bridge.eval.bench import Bench, BenchOptions
    from bridge.eval.presets import get_preset

    preset = get_preset("tiny").override({"perturb": 0.003})
    b = Bench(BenchOptions(out=tmp_path, tasks=("battery",), preset=preset, progress=False))
    for role, perturbed in (("full_teleop", True), ("support", True), ("base", False)):
        metas = ReplayBuffer.open(str(b.dataset("battery", role, 1))).episode_metas()
        assert all(m.extra.get("perturb_m") == (0.003 if perturbed else None) for m in metas), role
    assert b.ledger.entries["battery/data/full_teleop"]["perturb"] == 0.003
    assert "perturb" not in b.ledger.entries["battery/data/base"]
    with pytest.raises(ConfigError, match="perturb: invalid value 0.5"):
        get_preset("tiny").override({"perturb": 0.5})
    # `--preset-set perturb=3e-3`: PyYAML reads the exponent without a dot as text
    assert get_preset("tiny").override({"perturb": "3e-3"}).perturb == pytest.approx(0.003)
    with pytest.raises(ConfigError, match="perturb: invalid value 'some'"):
        get_preset("tiny").override({"perturb": "some"})
