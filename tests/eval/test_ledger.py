"""Resume: finished units are recorded and skipped; a unit killed mid-way leaves nothing behind."""

import pytest

from bridge.eval.bench import Bench, BenchOptions
from bridge.eval.bench_manifest import check_or_write_manifest
from bridge.eval.ledger import Ledger, staged_output
from bridge.eval.presets import get_preset


def test_staged_output_is_all_or_nothing(tmp_path):
    final = tmp_path / "data" / "base.zarr"
    with pytest.raises(RuntimeError):
        with staged_output(final) as tmp:
            tmp.mkdir()
            (tmp / "half").write_text("x")
            raise RuntimeError("killed")
    assert not final.exists() and not any(p.name.startswith(".base") for p in final.parent.iterdir())
    with staged_output(final) as tmp:
        tmp.mkdir()
        (tmp / "whole").write_text("y")
    assert (final / "whole").read_text() == "y"


def test_bench_steps_resume_from_the_ledger(tmp_path):
    calls = []

    def unit(name):
        def fn():
            calls.append(name)
            out = tmp_path / f"{name}.txt"
            out.write_text(name)
            return out, {"n": 1}
        return fn

    opts = BenchOptions(out=tmp_path, tasks=("battery",), preset=get_preset("tiny"), progress=False)
    b = Bench(opts)
    b._step("battery/data/base", unit("a"), "a")
    b._step("battery/train/base", unit("b"), "b")
    with pytest.raises(KeyboardInterrupt):  # interrupted in the third unit
        b._step("battery/eval/bridge", lambda: (_ for _ in ()).throw(KeyboardInterrupt()), "c")
    # a new process resumes: the two finished units are skipped, the interrupted one runs
    b2 = Bench(opts)
    for key, name in (("battery/data/base", "a"), ("battery/train/base", "b"), ("battery/eval/bridge", "c")):
        b2._step(key, unit(name), name)
    assert calls == ["a", "b", "c"]
    led = Ledger(tmp_path)
    assert led.done("battery/eval/bridge") and led.get("battery/data/base")["n"] == 1
    # an output deleted by hand is redone
    (tmp_path / "a.txt").unlink()
    Bench(opts)._step("battery/data/base", unit("a"), "a")
    assert calls == ["a", "b", "c", "a"]


def test_bench_refuses_a_different_preset(tmp_path):
    from bridge.errors import ConfigError

    check_or_write_manifest(BenchOptions(out=tmp_path, tasks=("battery",), preset=get_preset("tiny")), None)
    with pytest.raises(ConfigError, match="preset"):
        check_or_write_manifest(BenchOptions(out=tmp_path, tasks=("battery",), preset=get_preset("demo")), None)


def test_bench_refuses_changed_training_configs(tmp_path):
    """A resumed bench whose training configs changed would mix old and new trainings: refused,
    naming the field.  A field the old manifest lacks counts as its default (so adding one is fine)."""
    import json

    from bridge.errors import ConfigError
    from bridge.eval import bench

    opts = BenchOptions(out=tmp_path, tasks=("battery",), preset=get_preset("tiny"))
    cfg = {"base": bench.training_config(opts.preset, "base").to_dict()}
    check_or_write_manifest(opts, cfg)
    check_or_write_manifest(opts, cfg)  # unchanged: resumes
    m = json.loads((tmp_path / "manifest.json").read_text())
    del m["training_config"]["base"]["sampler"]["action_rot6d"]  # an older run, before the field existed
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    default = json.loads(json.dumps(cfg))
    default["base"]["sampler"]["action_rot6d"] = "identity"
    check_or_write_manifest(opts, default)  # the default is what the old run used
    changed = json.loads(json.dumps(cfg))
    changed["base"]["sampler"]["action_rot6d"] = "range"
    changed["base"]["train"]["batch_size"] = 7
    with pytest.raises(ConfigError, match=r"base\.sampler\.action_rot6d, base\.train\.batch_size"):
        check_or_write_manifest(opts, changed)


def test_two_processes_sharing_a_ledger_keep_each_others_entries(tmp_path):
    """Two bench processes on one directory (a study beside the main run) must not clobber entries."""
    import multiprocessing as mp

    first, second = Ledger(tmp_path), Ledger(tmp_path)  # both loaded before either wrote
    first.record("pipe/train/base", None, 1.0)
    second.record("pipe/train/base_more", None, 2.0)
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_record_many, args=(str(tmp_path), f"p{i}")) for i in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    keys = set(Ledger(tmp_path).entries)
    assert {"pipe/train/base", "pipe/train/base_more"} <= keys
    assert {f"p{i}/unit{k}" for i in range(2) for k in range(20)} <= keys


def _record_many(root: str, prefix: str) -> None:
    led = Ledger(root)
    for k in range(20):
        led.record(f"{prefix}/unit{k}", None, 0.0)


def test_stage_parts_follow_what_each_stage_built():
    """A changed base config reaches the support experts and routers trained on it and everything
    evaluated or recorded with them; a baseline's reaches only its own training and evaluations."""
    from bridge.eval.bench_manifest import stage_parts

    entries = {k: {} for k in (
        "pipe/data/base", "pipe/data/support_takeover", "pipe/data/support_gap", "pipe/time_match",
        "pipe/demonstrator", "pipe/analysis",
        "pipe/train/base", "pipe/train/support", "pipe/train/router", "pipe/train/teleop", "pipe/train/mix",
        "pipe/train/support_takeover", "pipe/train/router_takeover", "pipe/seed1/train/teleop",
        "pipe/eval/base_handheld", "pipe/eval/bridge", "pipe/eval/bridge_takeover", "pipe/eval/support_alone",
        "pipe/eval/base_teleop", "pipe/seed1/eval/base_teleop", "pipe/eval/naive_mix")}
    entries["pipe/train/teleop_rgb_cls"] = {"stage": "teleop"}
    entries["pipe/train/base_more"] = {"stage": "base"}
    assert stage_parts(entries, ["teleop"]) == ["pipe/eval/base_teleop", "pipe/seed1/eval/base_teleop",
                                                "pipe/seed1/train/teleop", "pipe/train/teleop",
                                                "pipe/train/teleop_rgb_cls"]
    assert stage_parts(entries, ["router"]) == ["pipe/analysis", "pipe/data/support_takeover", "pipe/eval/bridge",
                                                "pipe/eval/bridge_takeover", "pipe/train/router",
                                                "pipe/train/router_takeover", "pipe/train/support_takeover"]
    base = set(stage_parts(entries, ["base"]))
    assert base == {"pipe/analysis", "pipe/data/support_takeover", "pipe/train/base", "pipe/train/base_more",
                    "pipe/train/support", "pipe/train/router", "pipe/train/support_takeover",
                    "pipe/train/router_takeover", "pipe/eval/base_handheld", "pipe/eval/bridge",
                    "pipe/eval/bridge_takeover", "pipe/eval/support_alone"}
