"""Two-process DDP on the CPU (gloo, under ``torchrun``): the trainer's global batch, and every stage
through ``bridge train`` with only rank 0 printing and writing.

One ``torchrun --nproc_per_node 2`` job (tests/training/ddp_worker.py) trains a deterministic toy at
batch B per process, then runs ``bridge train base|support|router|teleop|mix`` on tiny configs.
Two processes at B must follow one process at 2B: each rank takes its half of the same global batch
(the trainer's sampler) and DDP averages the gradients, so with a loss that draws no noise the loss
curve and the weights agree up to float rounding."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from bridge.data.synthetic import make_buffer
from bridge.policy import BridgePolicy
from bridge.training.config import load_config, save_config

sys.path.insert(0, str(Path(__file__).parent))
from ddp_worker import noise_draws, train_toy  # noqa: E402
from toy import write_support_segments  # noqa: E402

B, TOY_STEPS, STAGE_STEPS = 8, 12, 2  # 96 samples at a global 16: the run crosses an epoch boundary
TINY = {
    "policy": {"encoder": {"dim": 16, "n_heads": 2},
               "base": {"adapter": {"n_heads": 2}, "head": {"down_dims": [8, 16]}},
               "support": {"adapter": {"n_heads": 2}, "head": {"down_dims": [8, 16]}},
               "router": {"dim": 16, "hidden": 16}},
    "router": {"batch_size": 16},
    "train": {"batch_size": 4, "num_threads": 1, "logging": {"progress_bar": False, "every_steps": 1}},
}
SINGLE = {**TINY, "policy": {k: v for k, v in TINY["policy"].items() if k in ("encoder", "base")}}


RGB_DINO = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14)
RGB = {"policy": {"mode": "rgb", "encoder": {"dim": 16, "n_heads": 2, "weights": None, "image_size": 28,
                                             "dino_overrides": RGB_DINO, "freeze": False, "scene_dim": 0},
                  "base": TINY["policy"]["base"]},
       "sampler": {"image_size": 28}, "train": TINY["train"]}


def _commands(d: Path) -> list[list[str]]:
    cfgs = {s: save_config(load_config(f"cpu/{s}", SINGLE if s in ("teleop", "mix") else TINY), d / f"{s}.yaml")
            for s in ("base", "support", "router", "teleop", "mix")}
    cfgs["base_rgb"] = save_config(load_config("cpu/base", RGB), d / "base_rgb.yaml")
    images = make_buffer(d / "images.zarr", 2, [20, 20], image_size=32, seed=0)
    base = make_buffer(d / "base.zarr", 3, [40] * 3, source="handheld", role="base", scene_dim=4, seed=0)
    support = write_support_segments(d / "support.zarr", 3, T=40)
    teleop = make_buffer(d / "teleop.zarr", 2, [40] * 2, source="teleop", role="full_teleop", scene_dim=4, seed=50,
                         with_force=True)
    out = d / "out"
    common = ["--steps", str(STAGE_STEPS), "--device", "cpu"]

    def train(stage, *args, run=None):
        return ["train", stage, "--config", str(cfgs[run or stage]), "--out", str(out / (run or stage)), *args,
                *common]

    return [train("base", "--data", str(base)),
            train("support", "--base", str(out / "base"), "--data", str(support)),
            train("router", "--base", str(out / "base"), "--support", str(out / "support"), "--data", str(base),
                  "--support-data", str(support)),
            train("teleop", "--data", str(teleop)),
            train("mix", "--data", str(base), "--support-data", str(support)),
            train("base", "--data", str(images), run="base_rgb")]  # DINOv2 fine-tuned: its mask token gets no grad


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    d = tmp_path_factory.mktemp("ddp")
    records = d / "records"
    records.mkdir()
    spec = {"out": str(d / "out"), "records": str(records), "toy_batch": B, "toy_steps": TOY_STEPS,
            "commands": _commands(d)}
    (d / "spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[2] / "src"), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(Path(__file__).parent / "ddp_worker.py"), str(d / "spec.json")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ranks = [json.loads((records / f"rank{r}.json").read_text()) for r in (0, 1)]
    return {"dir": d, "out": d / "out", "ranks": ranks}


def _log(run: Path) -> list[dict]:
    with open(run / "log.csv") as fh:
        return list(csv.DictReader(fh))


def _final(run: Path, name: str) -> dict:
    return load_file(str(sorted((run / "checkpoints").glob("step_*"))[-1] / name))


def test_two_processes_at_batch_b_follow_one_process_at_2b(job, tmp_path):
    train_toy(tmp_path / "single", 2 * B, TOY_STEPS)
    ddp, single = _log(job["out"] / "toy"), _log(tmp_path / "single")
    assert [r["step"] for r in ddp] == [r["step"] for r in single] == [str(s) for s in range(1, TOY_STEPS + 1)]
    loss_ddp = torch.tensor([float(r["loss"]) for r in ddp])
    loss_single = torch.tensor([float(r["loss"]) for r in single])
    torch.testing.assert_close(loss_ddp, loss_single, rtol=1e-5, atol=1e-6)
    assert loss_single[-3:].mean() < 0.7 * loss_single[:3].mean()  # it trained: agreeing is not agreeing on nothing
    for name in ("model.safetensors", "ema.safetensors"):
        a, b = _final(job["out"] / "toy", name), _final(tmp_path / "single", name)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=f"{name} {k}")
    state = json.loads((sorted((job["out"] / "toy" / "checkpoints").glob("step_*"))[-1]
                        / "trainer_state.json").read_text())
    assert state["world_size"] == 2


def test_each_process_draws_its_own_noise(job, tmp_path):
    """A diffusion loss's noise comes from the global RNG: rank 1 must not repeat rank 0's draws
    (half the global batch would share its noise), and rank 0 draws what one process draws."""
    rank0, rank1 = (r["noise"] for r in job["ranks"])
    assert len(rank0) == len(rank1) == 5
    assert all(a != b for a, b in zip(rank0, rank1))
    assert rank0 == noise_draws(tmp_path / "single", 2 * B, 5)


def test_each_process_resumes_its_own_stream(job):
    """Killed after step 3 (checkpoint at step 2) and resumed: every rank draws what it would have."""
    for r in job["ranks"]:
        assert r["noise_resumed"] == r["noise"], r["rank"]


def test_every_stage_trains_under_ddp(job):
    assert [r["codes"] for r in job["ranks"]] == [[0] * 6, [0] * 6]
    out = job["out"]
    experts = {"base": {"base"}, "support": {"base", "support"}, "router": {"base", "support"}, "teleop": {"base"},
               "mix": {"base"}, "base_rgb": {"base"}}
    for stage, names in experts.items():
        rows = _log(out / stage / "train")
        assert rows and int(rows[-1]["step"]) == STAGE_STEPS, stage
        policy = BridgePolicy.from_pretrained(out / stage)
        assert set(policy.experts) == names and (policy.router is not None) == (stage == "router"), stage
    assert (out / "router" / "label_stats.json").is_file()


def test_only_rank_0_prints_and_writes(job):
    rank0, rank1 = job["ranks"]
    out = str(job["out"])
    assert rank1["writes"] == [], rank1["writes"][:5]
    assert rank1["printed"] == ""
    assert any(p.startswith(out) for _, p in rank0["writes"])
    for stage in ("base", "support", "router", "teleop", "mix"):
        runs = 2 if stage == "base" else 1  # lowdim and rgb
        assert rank0["printed"].count(f"bridge train {stage}: wrote") == runs, rank0["printed"][-2000:]
