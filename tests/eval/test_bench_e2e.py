"""The bench end to end at a tiny size with the real parts: sim demos, real training, real rollouts.

A few demos, a few training steps, one trial per position: every table and figure must come out,
and a second run on the same directory must redo nothing.
"""

import json

import pytest

pytest.importorskip("bridge.sim.demos")
pytest.importorskip("bridge.training.stages")
pytest.importorskip("bridge.policy.bridge_policy")

from bridge.eval import bench, studies  # noqa: E402
from bridge.eval.ledger import Ledger  # noqa: E402

pytestmark = pytest.mark.timeout(600)
# every study but takeover, whose rollouts need a base that reaches the contact phase (a tiny one
# does not): its recording is tested in tests/runtime/test_takeover.py
STUDIES = ("switching", "data_scaling", "cross_robot", "tokens", "support_coverage", "gains", "auto_labels")


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    results = bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
                        studies=STUDIES)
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
    # the per-seed router summary is the analysis' router for the seed the analysis is built on
    from bridge.eval.analysis import ROUTER_SUMMARY

    assert list(an["router_by_seed"]) == ["0"]
    assert an["router_by_seed"]["0"] == pytest.approx({k: an["router"][k] for k in ROUTER_SUMMARY}, nan_ok=True)
    for f in ("results.json", "report.md", "table_battery.csv", "dataset_stats.csv", "collection_time.csv",
              "epsilon_sweep.csv", "eta_sweep.csv", "manifest.json", "ledger.json"):
        assert (out / f).is_file(), f
    for f in ("success", "pr", "tsne", "tracking", "coverage"):
        assert (out / "figures" / f"{f}_battery.png").is_file(), f
    # the optional hard-vs-smooth switching study: same checkpoint, same trial seeds
    sw = task["studies"]["switching"]
    assert {k for k, v in sw.items() if isinstance(v, dict)} == {"bridge", "bridge_smooth"}
    # its rows keep their trials and seed (so a study of another seed pools with it) and are paired
    assert sw["_train_seeds"] == [0] and sw["bridge"]["trials_detail"] == task["bridge"]["trials_detail"]
    assert [(r["method"], r["against"], r["n_pairs"]) for r in sw["_paired"]] == [("bridge_smooth", "bridge", 3)]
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
    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False, studies=STUDIES)
    after = Ledger(out).entries
    assert {k: v["finished"] for k, v in after.items() if k in before} == {k: v["finished"] for k, v in before.items()}
    err = capsys.readouterr().err
    assert "done earlier, skipped (battery/train/router)" in err
    assert "done earlier, skipped (battery/eval/bridge)" in err
    assert "done earlier, skipped (battery/eval/bridge_adapted_robotB)" in err


def test_each_study_collects_trains_and_evaluates_what_it_declares(tiny_bench):
    out, results = tiny_bench
    led = Ledger(out).entries
    for study in (studies.REGISTRY[name] for name in STUDIES):
        keys = ([f"battery/data/{r}" for r in study.datasets] + [f"battery/train/{n}" for n in study.trains]
                + [f"battery/eval/{m}" for m in study.evaluates])
        assert [k for k in keys if k not in led] == [], study.name
        assert set(study.evaluates) <= set(results["battery"]["studies"][study.name]), study.name


def test_data_scaling_study_trains_on_more_demos(tiny_bench):
    """More handheld demos for a new base; more support demos for a new support expert on the old base."""
    out, results = tiny_bench
    ds = results["battery"]["studies"]["data_scaling"]
    methods = {k for k in ds if not k.startswith("_")}
    assert methods == {"base_handheld", "base_handheld_more", "bridge", "bridge_more_support"}
    led = Ledger(out).entries
    assert led["battery/data/base_extra"]["n"] == 3 and led["battery/data/base_extra"]["kind"] == "handheld"
    assert led["battery/data/support_more"]["n"] == 7  # 3 support demos x 200/81
    # the router of the more-support BRIDGE was trained on its own kNN labels: a bigger support bank
    # (7 vs 3 support demos) against the same base bank
    more = json.loads((out / "battery" / "ckpt" / "router_more" / "label_stats.json").read_text())["knn"]
    default = json.loads((out / "battery" / "ckpt" / "router" / "label_stats.json").read_text())["knn"]
    assert more["support_bank"] > default["support_bank"] > 0
    assert more["base_bank_before_filter"] == default["base_bank_before_filter"]
    from bridge.data.replay_buffer import ReplayBuffer
    assert ReplayBuffer.open(out / "battery" / "data" / "base_extra.zarr").n_episodes == 3
    for m in ("base_handheld_more", "bridge_more_support"):
        assert ds[m]["trials"] + ds[m]["faults"] >= 3
    assert "Study: data_scaling" in (out / "report.md").read_text()


def test_support_coverage_study_retrains_on_wider_support_starts(tiny_bench):
    """Same support episodes (seeds) from wider intermediate starts; new support expert and router on the old base."""
    out, results = tiny_bench
    sc = results["battery"]["studies"]["support_coverage"]
    assert {"base_handheld", "bridge", "bridge_wide_support", "base_teleop"} <= set(sc)
    led = Ledger(out).entries
    wide, default = led["battery/data/support_wide"], led["battery/data/support"]
    assert wide["start_options"] == {"start_lateral": studies.SUPPORT_COVERAGE_LATERAL}
    assert "start_options" not in default
    assert wide["seed"] == default["seed"] and wide["n"] == default["n"]
    assert led["battery/train/support_wide"]["stage"] == "support"
    assert led["battery/train/router_wide"]["stage"] == "router"
    assert sc["bridge_wide_support"]["trials"] + sc["bridge_wide_support"]["faults"] >= 3
    # every evaluated method carries the contact-phase record of the spring terminal
    assert sc["bridge_wide_support"]["contact"]["trials"] == sc["bridge_wide_support"]["trials"]
    md = (out / "report.md").read_text()
    assert "Study: support_coverage" in md and "BRIDGE (support from where the base hands over)" in md
    assert "Contact phase: pushes against the spring terminal" in md


def test_gains_study_runs_the_support_expert_at_its_own_and_at_the_base_gains(tiny_bench):
    """Same checkpoints and trial seeds; only the support expert's gains differ (checked in the rollouts)."""
    out, results = tiny_bench
    g = results["battery"]["studies"]["gains"]
    assert {"support_alone", "support_alone_base_gains", "bridge", "bridge_base_gains"} <= set(g)
    assert [(r["method"], r["against"]) for r in g["_paired"]] == [("support_alone", "support_alone_base_gains"),
                                                          ("bridge", "bridge_base_gains")]
    assert all(r["n_pairs"] > 0 for r in g["_paired"])
    led = Ledger(out).entries
    assert "battery/train/support_base_gains" not in led  # no retraining: the same checkpoint
    # the support expert was recorded (and so runs) at the battery's insertion gains, not the base's
    from bridge.policy import BridgePolicy
    from bridge.sim.tasks.battery import INSERTION_GAINS

    policy = BridgePolicy.from_pretrained(out / led["battery/train/support"]["output"])
    assert policy.experts["support"].gains.stiffness == INSERTION_GAINS.stiffness
    assert policy.experts["base"].gains.stiffness[:3] == [1000.0] * 3
    assert "p = " in g["_note"] and "Study: gains" in (out / "report.md").read_text()


def test_auto_labels_study_cuts_the_same_teleop_demos_two_ways(tiny_bench):
    out, results = tiny_bench
    al = results["battery"]["studies"]["auto_labels"]
    assert {"bridge_clutch_labels", "bridge_gap_labels"} <= set(al)
    led = Ledger(out).entries
    clutch, gap = led["battery/data/support_clutch"], led["battery/data/support_gap"]
    assert clutch["src"] == gap["src"] and clutch["episodes"] == gap["episodes"] >= 2
    assert gap["segments"] >= gap["episodes"] and gap["score"]["recall"] > 0.5  # every push found
    from bridge.data.replay_buffer import ReplayBuffer

    for role in ("support_clutch", "support_gap"):
        rb = ReplayBuffer.open(out / led[f"battery/data/{role}"]["output"])
        assert all(m.role == "support" for m in rb.episode_metas())
    assert led["battery/train/router_gap"]["stage"] == "router"
    assert "BRIDGE (support cut by the desired-observed gap)" in (out / "report.md").read_text()


def test_cross_robot_study_evaluates_on_robot_b_and_adapts(tiny_bench):
    out, results = tiny_bench
    cr = results["battery"]["studies"]["cross_robot"]
    assert {"base_teleop_robotB", "bridge_robotB", "bridge_adapted_robotB"} <= set(cr)
    led = Ledger(out).entries
    assert led["battery/data/support_robotB"]["robot"] == "B"
    assert led["battery/train/support_robotB"]["stage"] == "support"

    def seeds(m):  # the same fixed trial seeds on both robots: only the robot differs
        trials = json.loads((out / "battery" / "eval" / f"{m}.json").read_text())
        return sorted(t["seed"] for t in trials if t["attempt"] == 0)

    assert seeds("bridge_robotB") == seeds("bridge") == seeds("bridge_adapted_robotB")
    assert "BRIDGE on robot B" in (out / "report.md").read_text()


def test_tokens_study_trains_cls_and_spatial_image_policies(tiny_bench):
    """Same re-recorded teleop demos (now with images), two visual conditionings, rgb rollouts."""
    from bridge.data.replay_buffer import ReplayBuffer
    from bridge.policy import BridgePolicy

    out, results = tiny_bench
    tk = results["battery"]["studies"]["tokens"]
    assert {"base_teleop_spatial", "base_teleop_cls"} <= set(tk)
    rgb = ReplayBuffer.open(out / "battery" / "data" / "full_teleop_rgb.zarr")
    low = ReplayBuffer.open(out / "battery" / "data" / "full_teleop.zarr")
    assert "camera0_rgb" in rgb and rgb.array("camera0_rgb").shape[1:] == (56, 56, 3)
    assert rgb.n_frames == low.n_frames  # the same episodes, recorded again with the camera
    cls = BridgePolicy.from_pretrained(out / "battery" / "ckpt" / "teleop_rgb_cls")
    spatial = BridgePolicy.from_pretrained(out / "battery" / "ckpt" / "teleop_rgb_spatial")
    assert cls.cfg.mode == spatial.cfg.mode == "rgb"
    assert cls.cfg.encoder.cls_only and not spatial.cfg.encoder.cls_only
    for m in ("base_teleop_spatial", "base_teleop_cls"):
        assert tk[m]["trials"] + tk[m]["faults"] >= 3


def test_unknown_study_is_refused(tmp_path):
    from bridge.errors import ConfigError
    with pytest.raises(ConfigError, match="unknown study 'nope'"):
        bench.run(task="battery", preset="tiny", out=tmp_path / "b", studies=("nope",))


def test_two_jobs_run_the_baselines_beside_and_give_the_same_results(tiny_bench, tmp_path):
    """``jobs=2``: teleop/mix trainings and their evaluations run in a second process, and so does
    one side of the studies; every checkpoint and trial is what the one-process bench produced
    (same seeds, one thread each)."""
    from safetensors.torch import load_file

    key = lambda r: [(t["position"], t["trial"], t["attempt"], t["seed"], t["label"], t["score"], t["faulted"])  # noqa: E731
                     for t in r["trials_detail"]]
    out1, res1 = tiny_bench
    out2 = tmp_path / "bench2"
    two = ("gains", "auto_labels")
    assert bench.split_studies(list(two)) == (["auto_labels"], ["gains"])
    res2 = bench.run(task="battery", preset="tiny", out=out2, seed=0, command="pytest", progress=False, jobs=2,
                     studies=two)
    entries = Ledger(out2).entries
    main_pid = entries["battery/train/base"]["pid"]
    for k in ("train/teleop", "train/mix", "eval/naive_mix", "eval/base_teleop"):
        assert entries[f"battery/{k}"]["pid"] != main_pid, k
    for k in ("train/support", "train/router", "eval/base_handheld", "eval/bridge"):
        assert entries[f"battery/{k}"]["pid"] == main_pid, k
    # the studies: auto_labels here, gains beside, each study's results as the one process made them
    for k in ("train/support_gap", "train/router_clutch", "eval/bridge_gap_labels"):
        assert entries[f"battery/{k}"]["pid"] == main_pid, k
    studies_pid = entries["battery/eval/support_alone_base_gains"]["pid"]
    assert studies_pid not in (main_pid, entries["battery/train/teleop"]["pid"])
    assert entries["battery/eval/bridge_base_gains"]["pid"] == studies_pid
    for name in two:
        a, b = res1["battery"]["studies"][name], res2["battery"]["studies"][name]
        assert {m: key(b[m]) for m in b if isinstance(b[m], dict)} == {m: key(a[m]) for m in a
                                                                      if isinstance(a[m], dict)}, name
        assert b["_note"] == a["_note"] and b["_paired"] == a["_paired"], name
    for name in ("teleop", "mix", "router"):
        for f in sorted((out1 / "battery" / "ckpt" / name / "policy").glob("*.safetensors")):
            a, b = load_file(str(f)), load_file(str(out2 / "battery" / "ckpt" / name / "policy" / f.name))
            assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a), (name, f.name)
    for m in bench.METHODS:
        assert key(res2["battery"][m]) == key(res1["battery"][m]), m


def test_the_second_process_stops_when_the_bench_is_killed(tmp_path):
    """``jobs=2``: a SIGKILLed bench must not leave its second process training on (Linux /proc)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = (f"from bridge.eval import bench; "
            f"bench.run(task='battery', preset='tiny', out={str(tmp_path)!r}, progress=False, jobs=2)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children():
        out = []
        for d in filter(str.isdigit, os.listdir("/proc")):
            try:
                stat = open(f"/proc/{d}/stat").read()
                cmd = open(f"/proc/{d}/cmdline").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == parent.pid and "spawn_main" in cmd:
                out.append(int(d))
        return out

    def alive(pid):
        try:
            return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    try:
        deadline, kids = time.time() + 240, []
        while not kids and time.time() < deadline and parent.poll() is None:
            kids = children()
            time.sleep(0.2)
        assert kids, "the bench never started its second process"
        time.sleep(1.0)
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait()
        deadline = time.time() + 20
        while any(alive(k) for k in kids) and time.time() < deadline:
            time.sleep(0.2)
        assert not any(alive(k) for k in kids), "the second process outlived its killed bench"
    finally:
        if parent.poll() is None:
            parent.kill()
        for k in children():
            os.kill(k, signal.SIGKILL)


def test_eval_cli_from_the_support_start(tiny_bench, tmp_path):
    """`bridge eval --start pre_insert`: every trial begins with the part in hand above the opening,
    so even a tiny policy cannot end with a missed pick; the contact record comes along."""
    from bridge.cli import main

    out, _ = tiny_bench
    ckpt = out / "battery" / "ckpt" / "router" / "policy"
    dest = tmp_path / "ev"
    rc = main(["eval", str(ckpt), "--task", "battery", "--trials", "1", "--positions", "L,R", "--start", "pre_insert",
               "--max-seconds", "1.5", "--replan-period", "0.4", "--max-retries", "0", "--out", str(dest)])
    assert rc == 0
    res = json.loads((dest / "results.json").read_text())
    trials = res["battery"]["bridge"]["trials_detail"]
    assert [t["position"] for t in trials] == ["L", "R"]
    assert all(t["label"] != "missed_pick" for t in trials if not t["faulted"])  # started lifted, in hand
    assert all(t["sim_time_s"] <= 1.6 for t in trials)
    assert all("contact" in t["extra"] for t in trials if not t["faulted"])
    assert "pre_insert" in (dest / "report.md").read_text()
    # a sampler the checkpoint does not have: one line, exit 2
    rc = main(["eval", str(ckpt), "--task", "battery", "--trials", "1", "--sampler", "consistency",
               "--out", str(tmp_path / "cd")])
    assert rc == 2 and not (tmp_path / "cd" / "results.json").exists()


def test_eval_cli_call_at_decision_reaches_the_evaluated_policy(tiny_bench, tmp_path, monkeypatch):
    from pathlib import Path

    from bridge.cli import main
    from bridge.eval import trials as trials_mod

    out, _ = tiny_bench
    ckpt = out / "battery" / "ckpt" / "router" / "policy"
    seen = []
    real = trials_mod.evaluate

    def spy(policy, *a, **kw):
        seen.append(policy)
        return real(policy, *a, **kw)

    monkeypatch.setattr(trials_mod, "evaluate", spy)
    for flag in ([], ["--call-at-decision"]):
        rc = main(["eval", str(ckpt), "--task", "battery", "--trials", "1", "--positions", "L", "--max-seconds", "1.0",
                   "--max-retries", "0", "--workers", "1", "--out", str(tmp_path / f"ev{len(flag)}"), *flag])
        assert rc == 0
    plain, deciding = seen
    assert isinstance(plain, (str, Path))  # unchanged: the workers load the folder as saved
    assert deciding.cfg.switching.call_at_decision is True


def test_more_training_seeds_extend_a_finished_bench(tiny_bench, tmp_path):
    """``--seeds 0,1`` on a finished single-seed bench: seed 0's parts are reused where they are, seed 1
    trains and evaluates every method (its baselines in the second process) on the same datasets and
    trial seeds, and the results pool both seeds with paired comparisons."""
    import shutil

    src, _ = tiny_bench
    out = tmp_path / "bench"
    shutil.copytree(src, out)
    before = Ledger(out).entries
    res = bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False, seeds=(0, 1),
                    jobs=2)
    after = Ledger(out).entries
    assert {k: after[k]["finished"] for k in before} == {k: v["finished"] for k, v in before.items()}
    new = sorted(set(after) - set(before))
    assert new == sorted(f"battery/seed1/{k}" for k in ("train/base", "train/support", "train/router", "train/teleop",
                                                         "train/mix", "router", *(f"eval/{m}" for m in bench.METHODS)))
    assert after["battery/seed1/train/base"]["train_seed"] == 1
    assert after["battery/seed1/eval/naive_mix"]["pid"] != after["battery/seed1/eval/bridge"]["pid"]
    assert not any(k.startswith("battery/seed1/data") for k in after)  # datasets are shared
    task = res["battery"]
    assert task["info"]["train_seeds"] == [0, 1]
    assert list(task["analysis"]["router_by_seed"]) == ["0", "1"]
    for m in bench.METHODS:
        r = task[m]
        assert [s["seed"] for s in r["seeds"]] == [0, 1]
        assert r["trials"] == sum(s["trials"] for s in r["seeds"])
        first = {}
        for t in r["trials_detail"]:
            if t["attempt"] == 0:
                first.setdefault(t["train_seed"], {})[(t["position"], t["trial"])] = t["seed"]
        assert first[0] == first[1] and len(first[0]) == 3  # the same trial seeds for both training seeds
    from bridge.eval.success_stats import TrialResult, paired_comparison

    def by_seed(m):  # the per-trial details read back (from_dict leaves the added train_seed out)
        out = {}
        for t in task[m]["trials_detail"]:
            out.setdefault(t["train_seed"], []).append(TrialResult.from_dict(t))
        return out

    for m in ("base_handheld", "naive_mix", "base_teleop"):
        assert task["comparisons"][f"bridge_vs_{m}"] == paired_comparison(by_seed("bridge"), by_seed(m)), m
        assert task["comparisons"][f"bridge_vs_{m}"]["n_pairs"] <= 6  # 3 trials x 2 seeds (less: unfinished ones)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["train_seeds"] == [0, 1] and manifest["commits"][0]["parts"]
    assert "Training seeds 0, 1, pooled" in (out / "report.md").read_text()


def test_redo_changed_retrains_only_the_changed_stage_and_what_it_built(tiny_bench, tmp_path, monkeypatch):
    """A resumed bench whose teleop config changed retrains the teleop base and re-evaluates it (and
    the study parts built on teleop checkpoints are dropped); every other part is kept as it was."""
    import shutil

    src, _ = tiny_bench
    out = tmp_path / "bench"
    shutil.copytree(src, out)
    before = dict(Ledger(out).entries)
    real = bench.training_config

    def lr_changed(preset, stage, *a, **kw):
        cfg = real(preset, stage, *a, **kw)
        if stage == "teleop":
            cfg.train.optim.lr = 3.3e-4
        return cfg

    monkeypatch.setattr(bench, "training_config", lr_changed)
    from bridge.errors import ConfigError

    with pytest.raises(ConfigError, match=r"teleop\.train\.optim\.lr.*--redo-changed"):
        bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False)
    assert Ledger(out).entries == before  # the refusal touched nothing

    for name, stage in (("teleop_unfinished", "teleop"), ("base_unfinished", "base")):  # trainings cut short
        (out / "battery" / "ckpt" / name / "train").mkdir(parents=True)
        (out / "battery" / "ckpt" / name / "config.yaml").write_text(f"stage: {stage}\n")
    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False, redo_changed=True)
    assert not (out / "battery" / "ckpt" / "teleop_unfinished").exists()  # a resume would continue it
    assert (out / "battery" / "ckpt" / "base_unfinished").exists()
    after = Ledger(out).entries
    redone = {"battery/train/teleop", "battery/eval/base_teleop"}
    built_on_teleop = {"battery/eval/base_teleop_robotB", "battery/train/teleop_rgb_cls",
                       "battery/train/teleop_rgb_spatial", "battery/eval/base_teleop_cls",
                       "battery/eval/base_teleop_spatial"}  # the studies (not asked for now): dropped
    assert built_on_teleop <= set(before)
    assert not built_on_teleop & set(after), built_on_teleop & set(after)
    assert not (out / "battery" / "ckpt" / "teleop_rgb_cls").exists()
    kept = set(before) - redone - built_on_teleop
    assert {k: after[k]["finished"] for k in kept} == {k: before[k]["finished"] for k in kept}
    for k in redone:
        assert after[k]["finished"] > before[k]["finished"], k
    from bridge.training.config import load_config

    cfg = load_config(out / "battery" / "ckpt" / "teleop" / "config.yaml")
    assert cfg.train.optim.lr == pytest.approx(3.3e-4)  # the new config trained it, from scratch
    m = json.loads((out / "manifest.json").read_text())
    assert m["redone"][-1]["stages"] == ["teleop"] and "teleop.train.optim.lr" in m["redone"][-1]["changed"]
    assert set(m["redone"][-1]["parts"]) == redone | built_on_teleop
    assert m["training_config"]["teleop"]["train"]["optim"]["lr"] == pytest.approx(3.3e-4)
    assert not list(out.rglob("*.redone"))
    # resumed again with the same configs: nothing more is redone
    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False, redo_changed=True)
    assert Ledger(out).entries == after


def test_redo_changed_reevaluates_a_new_replanning_period_and_keeps_every_training(tiny_bench, tmp_path):
    """A preset change that only affects rollouts (the replanning period) is refused without
    --redo-changed; with it every evaluation is rolled out again at the new period (the studies'
    rollout parts not asked for now are dropped) and no dataset or training is touched."""
    import shutil

    from bridge.errors import ConfigError
    from bridge.eval import bench_manifest

    src, _ = tiny_bench
    out = tmp_path / "bench"
    shutil.copytree(src, out)
    before = dict(Ledger(out).entries)
    new = {"replan_period_s": 0.8}
    with pytest.raises(ConfigError, match=r"replan_period_s.*--redo-changed to redo its evaluations"):
        bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
                  preset_overrides=new)
    assert Ledger(out).entries == before
    with pytest.raises(ConfigError, match=r"started \(batch_size, replan_period_s\); use another --out$"):
        bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
                  preset_overrides={**new, "batch_size": 4}, redo_changed=True)  # a training field: refused
    assert Ledger(out).entries == before

    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
              preset_overrides=new, redo_changed=True)
    after = Ledger(out).entries
    rollouts = set(bench_manifest.matching_parts(before, bench_manifest.ROLLOUT_PARTS))
    assert {"battery/eval/bridge", "battery/eval/base_teleop", "battery/eval/bridge_smooth",
            "battery/eval/base_teleop_robotB"} <= rollouts
    kept = set(before) - rollouts
    assert any(k.startswith("battery/train/") for k in kept) and "battery/data/base" in kept
    assert {k: after[k]["finished"] for k in kept} == {k: before[k]["finished"] for k in kept}
    for m in bench.METHODS:  # the bench's own evaluations: rolled out again
        assert after[f"battery/eval/{m}"]["finished"] > before[f"battery/eval/{m}"]["finished"], m
    assert not {k for k in rollouts if k.endswith(("_robotB", "_smooth"))} & set(after)
    m = json.loads((out / "manifest.json").read_text())
    assert m["redone"][-1]["preset_changed"] == {"replan_period_s": [None, 0.8]}
    assert set(m["redone"][-1]["parts"]) == rollouts and m["preset"]["replan_period_s"] == 0.8
    assert json.loads((out / "results.json").read_text())["_meta"]["sizes"]["battery"]["replan_period_s"] == 0.8
    assert not list(out.rglob("*.redone"))
    bench.run(task="battery", preset="tiny", out=out, seed=0, command="pytest", progress=False,
              preset_overrides=new, redo_changed=True)  # the same period again: nothing more is redone
    assert Ledger(out).entries == after
