"""Training seeds and code provenance of a bench, with the heavy parts (demos, training, rollouts) faked."""

import json
import subprocess
from pathlib import Path

import pytest

from bridge.errors import ConfigError
from bridge.eval import bench_manifest, report
from bridge.eval.bench import Bench, BenchOptions
from bridge.eval.bench_manifest import check_or_write_manifest, code_version, note_parts
from bridge.eval.ledger import Ledger
from bridge.eval.presets import get_preset
from bridge.eval.success_stats import TrialResult, mcnemar_exact

A = {"commit": "a" * 40, "code_tree": "1" * 40, "dirty": False}
B = {"commit": "b" * 40, "code_tree": "2" * 40, "dirty": True}


def _opts(out, **kw):
    return BenchOptions(out=Path(out), tasks=("battery",), preset=get_preset("tiny"), progress=False, **kw)


def _unit(path):
    def fn():
        path.write_text("x")
        return path, {}
    return fn


def test_code_version_of_this_checkout():
    got = code_version()
    here = Path(__file__).resolve().parent
    head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("tests are not in a git checkout")
    assert got["commit"] == head.stdout.strip() and isinstance(got["dirty"], bool) and len(got["code_tree"]) == 40


def test_code_version_outside_a_git_checkout(tmp_path, monkeypatch):
    import bridge

    (tmp_path / "bridge").mkdir()
    monkeypatch.setattr(bridge, "__file__", str(tmp_path / "bridge" / "__init__.py"))
    got = code_version()
    assert got["commit"] is None and got["dirty"] is None and "not in a git checkout" in got["note"]


def test_a_resumed_bench_with_other_code_refuses_unless_allowed(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(A))
    b = Bench(_opts(tmp_path))
    check_or_write_manifest(b.opts, None, b.code)
    b._step("battery/data/base", _unit(tmp_path / "a.txt"), "a")
    assert Ledger(tmp_path).get("battery/data/base")["commit"] == A["commit"]
    # the same code resumes
    check_or_write_manifest(b.opts, None, bench_manifest.code_version())
    # a commit that changed only files outside the package (same package tree) resumes too
    check_or_write_manifest(b.opts, None, {**B, "code_tree": A["code_tree"]})

    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(B))
    b2 = Bench(_opts(tmp_path))
    with pytest.raises(ConfigError, match=r"made by other code \(commit aaaaaaaaaaaa; now bbbbbbbbbbbb\).*"
                                          r"--allow-code-change"):
        check_or_write_manifest(b2.opts, None, b2.code)
    b3 = Bench(_opts(tmp_path, allow_code_change=True))
    m = check_or_write_manifest(b3.opts, None, b3.code)
    b3._step("battery/data/support", _unit(tmp_path / "b.txt"), "b")
    note_parts(tmp_path)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["code"] == A and m["resumed"][-1]["commit"] == B["commit"]
    assert [(c["commit"], c["parts"]) for c in m["commits"]] == [(A["commit"], ["battery/data/base"]),
                                                                 (B["commit"], ["battery/data/support"])]


def test_training_seeds_add_to_a_bench_and_keep_the_first_seeds_layout(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(A))
    check_or_write_manifest(_opts(tmp_path), None)
    m = check_or_write_manifest(_opts(tmp_path, train_seeds=(0, 1, 2)), None)
    assert m["train_seeds"] == [0, 1, 2] and m["seed"] == 0
    b = Bench(_opts(tmp_path, train_seeds=(0, 1)))
    assert b.seed_part(0) == "" and b.seed_part(1) == "seed1/"
    seen = {}

    def fake_train(cfg, out_dir):
        seen[Path(out_dir).relative_to(tmp_path).as_posix()] = cfg.train.seed
        Path(out_dir).mkdir(parents=True)
        return str(out_dir)

    b.train("battery", "base", fake_train)
    b.train("battery", "base", fake_train, tseed=1)
    assert seen == {"battery/ckpt/base": 0, "battery/seed1/ckpt/base": 1}
    led = Ledger(tmp_path).entries
    assert led["battery/train/base"]["train_seed"] == 0 and led["battery/seed1/train/base"]["train_seed"] == 1


# ------------------------------------------------------------------ two training seeds, end to end, faked

OUTCOMES = {  # (method, training seed) -> L0 L1 C0 C1 R0 R1 (1 success, 0 failure, g gave up)
    ("bridge", 0): "111100", ("bridge", 1): "110110",
    ("base_handheld", 0): "100000", ("base_handheld", 1): "0g0000",
    ("naive_mix", 0): "111100", ("naive_mix", 1): "110110",
    ("base_teleop", 0): "011100", ("base_teleop", 1): "110101",
    ("bridge_smooth", 0): "110100", ("bridge_smooth", 1): "110111",  # the switching study's
}
RUBRIC_LABELS = ("full", "missed_pick")


class FakeBench(Bench):
    """The bench's orchestration with fixed checkpoints and outcomes instead of demos, training and rollouts."""

    def datasets(self, task):
        self.ledger.record(f"{task}/time_match", None, 0.0, n_teleop=3)
        return {r: self.out / f"{r}.zarr" for r in ("eval", "base", "support", "full_teleop")}

    def train(self, task, name, fn, stage=None, overrides=None, tseed=None):
        return self.out / task / self.seed_part(self._tseed(tseed)) / "ckpt" / name

    def evaluation(self, task, method, ckpt, smooth_s=None, robot="A", image_size=None, tseed=None):
        assert Path(ckpt).parent.parent == self.out / task / self.seed_part(self._tseed(tseed)).rstrip("/")
        out = []
        for j, o in enumerate(OUTCOMES[method, self._tseed(tseed)]):
            pos, i = "LCR"[j // 2], j % 2
            if o == "g":
                out += [TrialResult(task, method, pos, i, i + 7919 * a, "", 0.0, False, faulted=True, attempt=a,
                                    gave_up=(a == 1)) for a in range(2)]
            else:
                out.append(TrialResult(task, method, pos, i, i, RUBRIC_LABELS[o == "0"], float(o == "1"), o == "1"))
        return out

    def analysis(self, task, data, bridge_ckpt):
        return {}

    def router_of_seed(self, task, data, bridge_ckpt, tseed):
        assert Path(bridge_ckpt) == self.out / task / self.seed_part(tseed) / "ckpt" / "router"
        return {"n": 50, "eta": 0.5, "positives": 10, "accuracy": 0.9, "precision": 0.75 + 0.05 * tseed,
                "recall": 1.0, "average_precision": 0.95}


def test_two_training_seeds_pool_pair_and_report(tmp_path, monkeypatch):
    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(A))
    b = FakeBench(_opts(tmp_path, train_seeds=(0, 1)))
    res = b.run_task("battery")
    assert res["info"]["train_seeds"] == [0, 1] and "shared" in res["info"]["datasets"]
    br, bh = res["bridge"], res["base_handheld"]
    assert [(s["seed"], s["successes"], s["trials"]) for s in br["seeds"]] == [(0, 4, 6), (1, 4, 6)]
    assert (br["successes"], br["trials"]) == (8, 12) and br["seed_interval"]["ci95"] == pytest.approx([4 / 6, 4 / 6])
    assert (bh["successes"], bh["trials"], bh["gave_up"], bh["faults"]) == (1, 12, 1, 2)
    assert bh["seeds"][1] == {"seed": 1, "trials": 6, "successes": 0, "success_rate": 0.0, "score": 0.0,
                              "faults": 2, "gave_up": 1}
    assert {t["train_seed"] for t in br["trials_detail"]} == {0, 1} and len(br["trials_detail"]) == 12
    cmp = res["comparisons"]
    # seed 0: only BRIDGE on L1 C0 C1 (3); seed 1: only BRIDGE on L0 L1 C1 R0 (4) -> b = 7, c = 0
    assert {k: (v["b"], v["c"], v["n_pairs"]) for k, v in cmp.items()} == {
        "bridge_vs_base_handheld": (7, 0, 12), "bridge_vs_naive_mix": (0, 0, 12), "bridge_vs_base_teleop": (2, 1, 12)}
    assert cmp["bridge_vs_base_handheld"]["p_value"] == pytest.approx(mcnemar_exact(7, 0)) == pytest.approx(1 / 64)
    assert cmp["bridge_vs_base_handheld"]["diff"] == pytest.approx(7 / 12)
    # the report shows per-seed successes, pooled intervals and the p-values
    path = report.write({"_meta": {"preset": "tiny", "seed": 0, "train_seeds": [0, 1]}, "battery": res}, tmp_path)
    md = path.read_text()
    row = next(line for line in md.splitlines() if line.startswith("| BRIDGE (Ours)"))
    assert "| 66.7% |" in row and "| 4/6 · 4/6 |" in row and "| [66.7, 66.7] |" in row
    assert "| BRIDGE vs Base Policy (Handheld) | 12 | 7 | 0 | +58.3 pts | 0.016 |" in md
    assert (tmp_path / "comparisons_battery.csv").is_file()
    assert "Training seeds 0, 1, pooled" in md


def test_bad_training_seeds_are_refused(tmp_path, capsys):
    from bridge.cli import main
    from bridge.eval import bench

    with pytest.raises(SystemExit) as e:
        main(["bench", "--out", str(tmp_path / "b"), "--seeds", "0,x"])
    assert e.value.code == 2 and "--seeds: expected comma-separated integers" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="twice"):
        bench.run(task="battery", preset="tiny", out=tmp_path / "b", seeds=(0, 1, 0), progress=False)
    with pytest.raises(ConfigError, match=r"--study-seeds \[2\]: each must be one of the bench's training seeds"):
        bench.run(task="battery", preset="tiny", out=tmp_path / "b", seeds=(0, 1), study_seeds=(2,), progress=False)


def test_a_preset_field_added_since_counts_as_its_default_on_resume(tmp_path):
    """A bench started before a preset field existed resumes with the field at its default, and is
    refused with any other value (its datasets were made without it)."""
    from dataclasses import replace

    opts = _opts(tmp_path)
    check_or_write_manifest(opts, None, {"commit": None})
    path = tmp_path / "manifest.json"
    m = json.loads(path.read_text())
    del m["preset"]["perturb"]  # as a manifest written before Preset.perturb
    path.write_text(json.dumps(m))
    check_or_write_manifest(opts, None, {"commit": None})  # perturb 0: the default, resumes
    m = json.loads(path.read_text())
    del m["preset"]["perturb"]
    path.write_text(json.dumps(m))
    with pytest.raises(ConfigError, match=r"preset 'tiny' changed since this bench started \(perturb\)"):
        check_or_write_manifest(replace(opts, preset=opts.preset.override({"perturb": 0.003})), None,
                                {"commit": None})


# ------------------------------------------------------------------ a task's own preset fields


def test_a_task_runs_with_its_own_preset_fields_and_the_command_line_reaches_every_task():
    cpu = get_preset("cpu")
    pipe, battery = cpu.for_task("pipe"), cpu.for_task("battery")
    assert pipe.steps["teleop"] == 10000 and pipe.steps["router"] == cpu.steps["router"] and pipe.perturb == 0.008
    assert battery == cpu and battery.steps["teleop"] == 5000 and battery.perturb == 0.003
    # a field changed on the command line replaces the task's (a stage's steps: only that stage's)
    assert cpu.override({"perturb": 0.0}).for_task("pipe").perturb == 0.0
    one = cpu.override({"steps": {"teleop": 7}}).for_task("pipe").steps
    assert one["teleop"] == 7 and one["base"] == 10000
    assert set(cpu.override({"steps": 3}).for_task("pipe").steps.values()) == {3}
    more = cpu.override({"tasks": {"pulley": {"perturb": 0.001}}})
    assert more.for_task("pulley").perturb == 0.001 and more.for_task("pipe").perturb == 0.008
    with pytest.raises(ConfigError, match=r"tasks: unknown task 'pip'"):
        cpu.override({"tasks": {"pip": {"perturb": 0.0}}})
    with pytest.raises(ConfigError, match=r"^bench preset 'cpu': tasks: pipe: no field 'nope'"):
        cpu.override({"tasks": {"pipe": {"nope": 1}}})
    with pytest.raises(ConfigError, match=r"tasks: pipe: perturb: invalid value 0.5"):
        cpu.override({"tasks": {"pipe": {"perturb": 0.5}}})


def test_the_bench_gives_each_task_its_own_preset(tmp_path, monkeypatch):
    from dataclasses import replace

    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(A))
    seen = {}

    class Seen(FakeBench):
        def datasets(self, task):
            seen[task] = (self.preset.steps["teleop"], self.preset.steps["base"], self.preset.perturb)
            return super().datasets(task)

        def evaluation(self, task, method, ckpt, **kw):  # pipe's rubric names its failures otherwise
            return [replace(t, label="failed") if task == "pipe" and t.label == "missed_pick" else t
                    for t in super().evaluation(task, method, ckpt, **kw)]

    preset = get_preset("tiny").override({"tasks": {"pipe": {"steps": {"teleop": 7}, "perturb": 0.008}}})
    res = Seen(replace(_opts(tmp_path), tasks=("battery", "pipe"), preset=preset)).run()
    assert seen == {"battery": (3, 3, 0.0), "pipe": (7, 3, 0.008)}
    sizes = res["_meta"]["sizes"]
    assert sizes["pipe"]["steps"]["teleop"] == 7 and sizes["pipe"]["perturb"] == 0.008
    assert "steps" not in sizes["battery"] and sizes["battery"]["perturb"] == 0.0
    assert json.loads((tmp_path / "manifest.json").read_text())["preset"]["tasks"]["pipe"]["perturb"] == 0.008


def test_the_second_process_trains_with_the_tasks_preset(tmp_path, monkeypatch):
    from dataclasses import replace

    from bridge.eval import bench as bench_mod
    from bridge.eval.bench_parallel import run_beside

    seen = {}
    monkeypatch.setattr(bench_mod.Bench, "baselines",
                        lambda self, task, *a: seen.update({task: (self.preset.steps["teleop"], self.preset.perturb)}))
    preset = get_preset("tiny").override({"tasks": {"pipe": {"steps": {"teleop": 7}, "perturb": 0.008}}})
    run_beside(replace(_opts(tmp_path), preset=preset), "baselines", "pipe", ())
    assert seen == {"pipe": (7, 0.008)}


def test_a_bench_records_its_teleoperated_demos_with_the_presets_perturbation(tmp_path):
    """The preset's perturbation and where it stops reach the recorded episodes (a real support demo)."""
    from dataclasses import replace

    from bridge.data.replay_buffer import ReplayBuffer

    preset = get_preset("tiny").override({"perturb": 0.003, "perturb_until": "contact"})
    b = Bench(replace(_opts(tmp_path), preset=preset))
    path = b.dataset("battery", "support", 1)
    extra = ReplayBuffer.open(str(path)).episode_meta(0).extra
    assert extra["perturb_m"] == 0.003 and extra["perturb_until"] == "contact"
    entry = Ledger(tmp_path).get("battery/data/support")
    assert entry["perturb"] == 0.003 and entry["perturb_until"] == "contact"
    with pytest.raises(ConfigError, match="perturb_until: 'touch'"):
        preset.override({"perturb_until": "touch"})


def test_rollout_changes_names_the_tasks_a_rollout_field_reaches():
    """What `--redo-changed` may re-evaluate instead of refusing: rollout fields only, per task."""
    from dataclasses import replace

    from bridge.eval.bench_manifest import rollout_changes

    as_json = lambda p: json.loads(json.dumps(p.to_dict()))  # noqa: E731  (as the manifest holds it)
    cpu = get_preset("cpu")
    old = as_json(cpu)
    other = 2 * cpu.replan_period_s
    assert rollout_changes(old, old) == {}
    assert rollout_changes(old, as_json(cpu.override({"replan_period_s": other}))) == {
        t: ["replan_period_s"] for t in ("pipe", "battery", "pulley")}
    pipe_only = as_json(cpu.override({"tasks": {"pipe": {"replan_period_s": other}}}))
    assert rollout_changes(old, pipe_only) == {"pipe": ["replan_period_s"]}
    same = as_json(cpu.override({"tasks": {"battery": {"replan_period_s": cpu.replan_period_s}}}))
    assert rollout_changes(old, same) == {}  # a task entry that repeats the preset's value changes nothing
    both = as_json(replace(cpu, replan_period_s=other, tasks={
        **cpu.tasks, "pulley": {**cpu.tasks.get("pulley", {}), "replan_period_s": cpu.replan_period_s,
                                "max_fault_retries": 3}}))
    assert rollout_changes(old, both) == {"pipe": ["replan_period_s"], "battery": ["replan_period_s"],
                                          "pulley": ["max_fault_retries"]}
    assert rollout_changes(old, as_json(cpu.override({"replan_period_s": other, "batch_size": 32}))) is None
    assert rollout_changes(old, as_json(cpu.override({"tasks": {"pipe": {"perturb": 0.003}}}))) is None


def test_rollout_parts_are_every_evaluation_and_what_the_takeover_rollouts_made():
    keys = ["pipe/eval/bridge", "pipe/seed2/eval/base_teleop_robotB", "pipe/data/support_takeover",
            "pipe/seed1/train/support_takeover", "pipe/train/router_takeover", "pipe/train/support",
            "pipe/data/support", "pipe/demonstrator", "pipe/analysis", "battery/train/teleop"]
    assert bench_manifest.matching_parts(dict.fromkeys(keys), bench_manifest.ROLLOUT_PARTS) == sorted(keys[:5])


# ------------------------------------------------------------------ seeds benched apart, merged


class DataFakeBench(FakeBench):
    """FakeBench on real (synthetic) datasets, so the bench records their digests; ``offset``
    changes the handheld data, as another dataset would."""

    offset = 0
    DEMONSTRATOR = {k: {"trials": 6, "successes": 6, "success_rate": 1.0, "ci95": [0.61, 1.0], "faults": 0}
                    for k in ("handheld", "teleop", "support")}
    SUPPORT = {0: "111110", 1: "101111"}

    def evaluation(self, task, method, ckpt, tseed=None, **kw):
        if method != "support_alone":
            return super().evaluation(task, method, ckpt, tseed=tseed, **kw)
        return [TrialResult(task, method, "LCR"[j // 2], j % 2, j % 2, RUBRIC_LABELS[o == "0"], float(o == "1"),
                            o == "1") for j, o in enumerate(self.SUPPORT[self._tseed(tseed)])]

    def demonstrator(self, task):
        return self.DEMONSTRATOR

    def datasets(self, task):
        from bridge.data.synthetic import make_buffer

        paths = super().datasets(task)
        for i, (role, p) in enumerate(sorted(paths.items())):
            if not p.exists():
                make_buffer(p, n_episodes=2, seed=i + (self.offset if role == "base" else 0))
        return paths


def _bench_dir(out, seeds, offset=0, studies=("switching",), study_seeds=()):
    from dataclasses import replace

    preset = get_preset("tiny").override({"demonstrator": True})
    b = DataFakeBench(replace(_opts(out, train_seeds=seeds, studies=studies, study_seeds=study_seeds), preset=preset))
    b.offset = offset
    res = b.run_task("battery")
    report.write({"_meta": {"preset": "tiny", "seed": 0, "train_seeds": list(seeds)}, "battery": res}, out)
    return res


def test_seeds_benched_in_two_directories_merge_as_one_bench(tmp_path, monkeypatch):
    """--seeds 0 in one place and --seeds 1 in another report what --seeds 0,1 in one directory
    reports: the same pooled counts, per-seed figures and paired tests; other datasets are refused."""
    import pytest

    from bridge.cli import main
    from bridge.errors import BridgeError

    monkeypatch.setattr(bench_manifest, "code_version", lambda: dict(A))
    whole = _bench_dir(tmp_path / "whole", (0, 1))
    _bench_dir(tmp_path / "s0", (0,))
    _bench_dir(tmp_path / "s1", (1,))
    assert whole["info"]["dataset_digests"].keys() == {"base", "eval", "full_teleop", "support"}
    assert main(["report", str(tmp_path / "s1"), str(tmp_path / "s0"), "--out", str(tmp_path / "m")]) == 0
    merged = report.load_results(tmp_path / "m")["battery"]
    assert merged["info"]["train_seeds"] == [0, 1]
    assert [s["train_seeds"] for s in merged["info"]["merged_from"]] == [[0], [1]]
    for m in ("bridge", "base_handheld", "naive_mix", "base_teleop"):
        for key in ("trials", "successes", "faults", "gave_up", "seeds", "counts"):
            assert merged[m][key] == whole[m][key], (m, key)
        assert merged[m]["ci95"] == pytest.approx(whole[m]["ci95"])
    assert merged["bridge"]["successes"] == 8 and merged["base_handheld"]["gave_up"] == 1
    assert merged["comparisons"] == whole["comparisons"]
    assert merged["comparisons"]["bridge_vs_base_handheld"]["b"] == 7
    # each training seed's router, from whichever directory trained it
    assert merged["analysis"]["router_by_seed"] == whole["analysis"]["router_by_seed"]
    assert {k: v["precision"] for k, v in merged["analysis"]["router_by_seed"].items()} == {"0": 0.75, "1": 0.8}
    assert ("By training seed (each seed's own router, the same frames): seed 0: precision 75.0%"
            in (tmp_path / "m" / "report.md").read_text())
    assert merged["experts"] == whole["experts"] and merged["experts"]["support_alone"]["successes"] == 10
    assert merged["experts"]["base_teleop"]["seeds"] == [{"seed": 0, "trials": 6, "successes": 3},
                                                         {"seed": 1, "trials": 6, "successes": 4}]

    # each directory studied its own first seed: the study pools over both, its pairs re-counted
    # within each seed (seed 0: smooth loses C0; seed 1: it wins R1)
    one = whole["studies"]["switching"]
    assert one["_train_seeds"] == [0] and one["bridge_smooth"]["successes"] == 3
    assert (one["_paired"][0]["b"], one["_paired"][0]["c"]) == (0, 1) and one["bridge"]["successes"] == 4
    st = merged["studies"]["switching"]
    assert st["_train_seeds"] == [0, 1]
    assert [(s["seed"], s["successes"]) for s in st["bridge_smooth"]["seeds"]] == [(0, 3), (1, 5)]
    assert st["bridge"]["successes"] == merged["bridge"]["successes"] == 8
    assert {k: st["_paired"][0][k] for k in ("method", "against", "b", "c", "n_pairs")} == {
        "method": "bridge_smooth", "against": "bridge", "b": 1, "c": 1, "n_pairs": 12}
    assert st["_note"].count("Paired (exact McNemar)") == 1 and "Pooled over training seeds 0, 1" in st["_note"]
    assert "bridge_smooth vs bridge: 1 won, 1 lost of 12 paired trials, p = 1" in st["_note"]
    from bridge.eval.studies import note_of_one_seed  # a pooled note pooled again keeps one of each

    assert note_of_one_seed(st["_note"]) == note_of_one_seed(one["_note"]) and "Pooled" not in one["_note"]
    assert "Study: switching" in (tmp_path / "m" / "report.md").read_text()
    # one directory studying both seeds (--study-seeds 0,1) gives the same pooled study, each seed
    # on its own checkpoints
    both = _bench_dir(tmp_path / "both", (0, 1), study_seeds=(0, 1))["studies"]["switching"]
    for key in ("_train_seeds", "_paired", "_note"):
        assert both[key] == st[key], key
    for m in ("bridge", "bridge_smooth"):
        assert {k: both[m][k] for k in ("successes", "trials", "seeds")} == {k: st[m][k] for k in
                                                                            ("successes", "trials", "seeds")}
    # merged again (a merged result is a source like any other), nothing changes
    assert main(["report", str(tmp_path / "m"), "--out", str(tmp_path / "m2")]) == 0
    assert report.load_results(tmp_path / "m2")["battery"]["studies"] == merged["studies"]

    # the same seed twice, or a seed trained on other data, does not merge
    with pytest.raises(BridgeError, match=r"task 'battery' is also in .* with training seed 0"):
        report.merge_results([tmp_path / "s0", tmp_path / "whole"])
    s1 = json.loads((tmp_path / "s1" / "results.json").read_text())
    s1["battery"]["demonstrator"]["teleop"]["successes"] = 5
    report.write(s1, tmp_path / "s1b")
    with pytest.raises(BridgeError, match=r"s1b: task 'battery': the demonstrators' outcomes differ"):
        report.merge_results([tmp_path / "s0", tmp_path / "s1b"])
    s1 = json.loads((tmp_path / "s1" / "results.json").read_text())
    del s1["battery"]["naive_mix"]
    report.write(s1, tmp_path / "s1c")
    with pytest.raises(BridgeError, match=r"s1c: task 'battery': its methods differ from .*s0's \(naive_mix\)"):
        report.merge_results([tmp_path / "s0", tmp_path / "s1c"])
    s1 = json.loads((tmp_path / "s1" / "results.json").read_text())
    del s1["battery"]["experts"]["support_alone"]
    report.write(s1, tmp_path / "s1d")
    with pytest.raises(BridgeError, match=r"s1d: task 'battery': its experts differ .*\(support_alone\)"):
        report.merge_results([tmp_path / "s1d", tmp_path / "s0"])
    # a study made before studies recorded their seed and trials does not pool
    s1 = json.loads((tmp_path / "s1" / "results.json").read_text())
    del s1["battery"]["studies"]["switching"]["_train_seeds"]
    report.write(s1, tmp_path / "s1e")
    with pytest.raises(BridgeError, match=r"s1e: task 'battery': study 'switching' records no _train_seeds"):
        report.merge_results([tmp_path / "s0", tmp_path / "s1e"])
    _bench_dir(tmp_path / "other", (1,), offset=5)
    with pytest.raises(BridgeError, match=r"other: task 'battery': datasets differ from .*s0 \(base\)"):
        report.merge_results([tmp_path / "s0", tmp_path / "other"])
