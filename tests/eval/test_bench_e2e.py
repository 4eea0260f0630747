"""The bench end to end at a tiny size with the real parts: sim demos, real training, real rollouts.

A few demos, a few training steps, one trial per position: every table and figure must come out,
and a second run on the same directory must redo nothing.
"""

import json

import pytest

pytest.importorskip("bridge.sim.demos")
pytest.importorskip("bridge.training.stages")
pytest.importorskip("bridge.policy.bridge_policy")

from bridge.eval import bench  # noqa: E402
from bridge.eval.ledger import Ledger  # noqa: E402

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    results = bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
                        studies=("switching",))
    return out, results


def test_tiny_bench_writes_every_table_and_figure(tiny_bench):
    out, results = tiny_bench
    task = results["battery"]
    for m in bench.METHODS:
        r = task[m]
        assert r["trials"] + r["faults"] >= 3  # one trial per L-C-R position (plus re-runs)
        assert set(r["counts"]) == set(task["info"]["rubric"])
        assert 0.0 <= r["ci95"][0] <= r["success_rate"] <= r["ci95"][1] <= 1.0
    an = task["analysis"]
    assert an["dataset"]["base"] == 3 and an["dataset"]["support"] == 3
    assert an["router"]["n"] > 0 and len(an["eta_sweep"]) == 5 and len(an["epsilon_sweep"]) == 6
    for f in ("results.json", "report.md", "table_battery.csv", "dataset_stats.csv", "collection_time.csv",
              "epsilon_sweep.csv", "eta_sweep.csv", "manifest.json", "ledger.json"):
        assert (out / f).is_file(), f
    for f in ("success", "pr", "tsne", "tracking", "coverage"):
        assert (out / "figures" / f"{f}_battery.png").is_file(), f
    # the optional hard-vs-smooth switching study: same checkpoint, same trial seeds
    sw = task["studies"]["switching"]
    assert set(sw) == {"bridge", "bridge_smooth"}
    first = lambda trials: {(t["position"], t["trial"]): t["seed"] for t in trials if t["attempt"] == 0}  # noqa: E731
    smooth = json.loads((out / "battery" / "eval" / "bridge_smooth.json").read_text())
    assert first(task["bridge"]["trials_detail"]) == first(smooth) == first(task["base_teleop"]["trials_detail"])
    assert len(first(smooth)) == 3
    assert "Study: switching" in (out / "report.md").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["preset"]["name"] == "tiny" and manifest["versions"]["torch"]


def test_tiny_bench_resume_redoes_nothing(tiny_bench, capsys):
    out, _ = tiny_bench
    before = dict(Ledger(out).entries)
    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False, studies=("switching",))
    after = Ledger(out).entries
    assert {k: v["finished"] for k, v in after.items() if k in before} == {k: v["finished"] for k, v in before.items()}
    err = capsys.readouterr().err
    assert "done earlier, skipped (battery/train/router)" in err and "done earlier, skipped (battery/eval/bridge)" in err
