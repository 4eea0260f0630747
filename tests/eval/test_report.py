"""The report renders every table and figure from a constructed results.json, in the paper's format."""

import functools
import json

import numpy as np

from bridge.eval import report, router_analysis
from bridge.eval.success_stats import TrialResult, aggregate

BATTERY_RUBRIC = {"full": 1.0, "not_fully_inserted": 0.75, "improperly_placed": 0.5, "ejected_or_dropped": 0.25,
                  "missed_pick": 0.0}
# The paper's Table 4, Base Policy (Handheld): counts per level for L--C--R.
PAPER_BASE_HANDHELD = {"full": (0, 3, 0), "not_fully_inserted": (1, 0, 1), "improperly_placed": (7, 1, 2),
                       "ejected_or_dropped": (1, 2, 4), "missed_pick": (1, 4, 3)}


def _trials(counts, method):
    out = []
    for label, per_pos in counts.items():
        for pos, n in zip("LCR", per_pos):
            for i in range(n):
                out.append(TrialResult("battery", method, pos, i, i, label, BATTERY_RUBRIC[label], label == "full"))
    return out


@functools.lru_cache(maxsize=1)
def _constructed():
    return json.dumps(_build(), default=lambda o: o.tolist() if hasattr(o, "tolist") else o)


def constructed_results():
    return json.loads(_constructed())


def _build():
    rng = np.random.default_rng(0)
    trials = _trials(PAPER_BASE_HANDHELD, "base_handheld")
    trials.append(TrialResult("battery", "base_handheld", "C", 9, 9, "", 0.0, False, faulted=True))
    task = {"info": {"positions": ["L", "C", "R"], "rubric": BATTERY_RUBRIC, "trials_per_position": 10}}
    for k, t in enumerate(trials):  # contact records: the seated ones pushed 3 times, 2.5 s
        seated = t.label == "full"
        t.extra["contact"] = {"touched": seated or k % 2 == 0, "pushes": 3 if seated else k % 2, "seated": seated,
                              "contact_to_seat_s": 2.5 if seated else None,
                              "max_compression_mm": 4.0 if seated else 1.25, "travel_mm": 5.0}
    task["base_handheld"] = aggregate(trials, ["L", "C", "R"], BATTERY_RUBRIC)
    for m in ("naive_mix", "bridge", "base_teleop"):
        task[m] = aggregate(_trials({"full": (3, 4, 3), "missed_pick": (7, 6, 7)}, m), ["L", "C", "R"], BATTERY_RUBRIC)
    truth = rng.random(300) < 0.3
    gate = np.clip(truth * 0.7 + rng.random(300) * 0.5, 0, 1)
    latents = rng.normal(size=(300, 8)) + truth[:, None] * 2.0
    t = np.linspace(0, 3, 90)
    desired = np.stack([0 * t, 0 * t, 0.1 - 0.03 * t], 1)
    observed = desired.copy()
    observed[60:, 2] = desired[60, 2]
    task["analysis"] = {
        "dataset": {"base": 290, "support": 59, "full_teleop": 100, "support_temporal": 0.611,
                    "support_distance": 0.149},
        "collection_time": {"base": {"mean": 11.1, "std": 1.7}, "support": {"mean": 15.5, "std": 3.6},
                            "full_teleop": {"mean": 27.6, "std": 4.0}},
        "router": router_analysis.router_metrics(gate, truth, latents=latents, tsne_points=120),
        "eta_sweep": router_analysis.eta_sweep(gate, truth),
        "epsilon_sweep": [{"epsilon": 0.0, "bank_size": 0, "features": "latent", "accuracy": None, "precision": None,
                           "recall": None},
                          {"epsilon": 0.75, "bank_size": 896, "features": "latent", "accuracy": 0.882,
                           "precision": 0.957, "recall": 0.779}],
        "tracking": {"t": t, "desired": desired, "observed": observed, "phase": (t > 2).astype(int),
                     "stiffness": 1000.0},
        "coverage": {"pos": np.cumsum(rng.normal(size=(50, 3)), 0) * 0.01, "support": np.arange(50) > 40,
                     "distance_fraction": 0.149},
    }
    task["demonstrator"] = {"teleop": {"trials": 30, "successes": 29, "success_rate": 29 / 30, "ci95": [0.833, 0.994],
                                       "faults": 1, "score": 29.0, "outcomes": {"full": 29, "faulted": 1},
                                       "start": "reset"}}
    task["experts"] = {"support_alone": {"measure": "success from the support start (pre_insert)", "trials": 30,
                                         "successes": 27, "rate": 0.9, "ci95": [0.744, 0.965],
                                         "seeds": [{"seed": 0, "trials": 30, "successes": 27}],
                                         "demonstrator": "support", "demonstrator_rate": 1.0, "ratio": 0.9,
                                         "meets_target": True}}
    return {"_meta": {"preset": "test", "seed": 0, "version": "0", "command": "constructed"}, "battery": task}


def test_report_renders_every_table_and_figure(tmp_path):
    results = constructed_results()
    path = report.write(results, tmp_path)
    md = path.read_text()
    for f in ("results.json", "report.md", "table_battery.csv", "dataset_stats.csv", "collection_time.csv",
              "epsilon_sweep.csv", "eta_sweep.csv", "contact_battery.csv"):
        assert (tmp_path / f).is_file(), f
    for f in ("success", "pr", "tsne", "tracking", "coverage"):
        png = tmp_path / "figures" / f"{f}_battery.png"
        assert png.is_file() and png.read_bytes()[:4] == b"\x89PNG", f
        assert f"figures/{f}_battery.png" in md
    # the paper's Table 4 row, reproduced from the counts
    row = next(line for line in md.splitlines() if line.startswith("| Base Policy (Handheld)"))
    assert "| 0--3--0 | 1--0--1 | 7--1--2 | 1--2--4 | 1--4--3 | 11.25/30 | 10.0% |" in row
    assert "| 1 |" in row  # the faulted trial is counted apart, not in the 30
    assert "| 10/30 |" in md  # whole scores print without decimals
    assert "| 290 | 59 | 100 | 61.1% | 14.9% |" in md
    assert "11.1 ± 1.7" in md and "| 0.75 | 896 | 88.2% | 95.7% | 77.9% |" in md
    assert "| 0.00 | 0 | -- | -- | -- |" in md
    # the contact phase: only base-handheld has records; 3 seated of 30, 27 unseated of which 13 touched (even index)
    assert "| Base Policy (Handheld) | 16/30 | 3/30 | 0/30 | 3.0 | 2.50 | 0 / 0 / 3 | 1.25 of 5.0 |" in md
    assert md.count("| Naive Mix") == 1  # no contact row for methods without records
    assert "| teleop | 29/30 (96.7%) | [83.3, 99.4] | 1 | reset |" in md  # the demonstrator's ceiling
    assert ("| Support expert alone | success from the support start (pre_insert) | 27/30 (90.0%) | [74.4, 96.5] "
            "| 27 | support 100.0% | 0.90 (>= 0.8) |") in md
    # results.json is the per-task, per-method layout, and re-renders identically
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert set(on_disk["battery"]) >= set(report.METHODS)
    assert on_disk["battery"]["base_handheld"]["faults"] == 1
    assert report.render(tmp_path).read_text() == md


def test_results_table_text_and_formatting():
    assert report.fmt_counts({"C": 4, "L": 5, "R": 2, "T": 0, "B": 0}, ["C", "L", "R", "T", "B"]) == "4--5--2--0--0"
    assert report.fmt_score(11.0, 25) == "11/25" and report.fmt_score(22.0, 30) == "22/30"
    assert report.fmt_score(17.25, 30) == "17.25/30"
    # binary rubric (pulley) shows only the Full column, as the paper's Table 2
    assert report.shown_levels({"success": 1.0, "failure": 0.0}) == ["success"]
    text = report.results_table_text(constructed_results())
    assert "Battery Insertion" in text and "11.25/30" in text


def test_load_results_errors(tmp_path):
    import pytest

    from bridge.errors import BridgeError

    with pytest.raises(BridgeError, match="no such file"):
        report.load_results(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(BridgeError, match="not valid JSON"):
        report.load_results(tmp_path)


def test_epsilon_sweep_with_the_training_knn():
    """Two clusters: support near +e0, base near -e0 plus an overlap band; labels recover phases."""
    rng = np.random.default_rng(1)
    d = 16
    sup = rng.normal(size=(60, d)) * 0.3
    sup[:, 0] += 3
    base = rng.normal(size=(200, d)) * 0.3
    base[:, 0] -= 3
    base[:20, 0] += 6  # base latents that look like support (ambiguous region)
    q_truth = np.r_[np.ones(40, bool), np.zeros(40, bool)]
    queries = rng.normal(size=(80, d)) * 0.3
    queries[:, 0] += np.where(q_truth, 3, -3)
    rows = router_analysis.epsilon_sweep(router_analysis.knn_label_fn(k=8), base, sup, queries, q_truth,
                                         epsilons=(-1.0, 0.75, 1.0))
    by = {r["epsilon"]: r for r in rows}
    assert by[-1.0]["bank_size"] == 0 and by[-1.0]["accuracy"] is None
    assert by[0.75]["bank_size"] == 180 and by[0.75]["accuracy"] == 1.0
    assert by[1.0]["bank_size"] == 200  # the overlap band stays in the negative bank


def test_several_directories_merge_into_one_report(tmp_path):
    """Benches of one preset run task by task report together; overlapping tasks, another preset or
    an --out that is a source are refused before anything is written."""
    import pytest

    from bridge.cli import main
    from bridge.errors import BridgeError

    battery = constructed_results()
    battery["_meta"].update(train_seeds=[0, 1], sizes={"battery": {"base": 58}},
                            code={"parts_by_commit": {"a" * 40: ["battery/train/base"]}})
    pipe = {"_meta": {**battery["_meta"], "train_seeds": [0, 2], "command": "bench pipe",
                      "sizes": {"pipe": {"base": 20}}, "code": {"parts_by_commit": {"b" * 40: ["pipe/train/base"]}}},
            "pipe": {**battery["battery"]}}
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    report.write(battery, tmp_path / "a")
    report.write(pipe, tmp_path / "b")
    (tmp_path / "a" / "manifest.json").write_text(json.dumps({"code": {"commit": "a" * 40}}))
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m")]) == 0
    merged = report.load_results(tmp_path / "m")
    assert report.tasks_of(merged) == ["pipe", "battery"]
    meta = merged["_meta"]
    assert meta["train_seeds"] == [0, 1, 2] and set(meta["sizes"]) == {"battery", "pipe"}
    assert meta["code"]["commits"] == ["a" * 40, "b" * 40]
    assert [s["tasks"] for s in meta["sources"]] == [["battery"], ["pipe"]]
    md = (tmp_path / "m" / "report.md").read_text()
    assert "## Pipe Insertion" in md and "## Battery Insertion" in md
    man = json.loads((tmp_path / "m" / "manifest.json").read_text())["merged_from"]
    assert man[0]["manifest"]["code"]["commit"] == "a" * 40 and man[1]["manifest"] is None

    with pytest.raises(BridgeError, match=r"task 'battery' is also in"):
        report.merge_results([tmp_path / "a", tmp_path / "m"])
    other = {**pipe, "_meta": {**pipe["_meta"], "preset": "cpu_long"}}
    report.write(other, tmp_path / "c")
    with pytest.raises(BridgeError, match=r"_meta.preset is 'cpu_long'"):
        report.merge_results([tmp_path / "a", tmp_path / "c"])
    before = (tmp_path / "a" / "results.json").read_text()
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "a")]) != 0
    assert (tmp_path / "a" / "results.json").read_text() == before
