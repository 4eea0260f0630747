"""The three BRIDGE stages at the paper's size through ``bridge train``, for a GPU: time, throughput, memory.

Writes small synthetic image datasets (handheld base episodes, teleop support episodes), then runs
``bridge train base``, ``bridge train support`` and ``bridge train router`` exactly as a user does
(``bridge.cli.main``, so the CLI's config loading, the stages, the trainer and accelerate all run),
with the paper presets (DINOv2 ViT-S/14 at 518 px, random init here: the machine may be offline, the
FLOPs are the real weights'; Perceiver-IO adapter; base U-Net [128, 256, 512]; support U-Net
[96, 192, 384]; precision auto: bf16 on a GPU that has it).  Per stage it prints the wall time,
the trainer's samples/s (its log.csv, data loading included), the peak GPU memory and the loss;
then the GPU-hours 300 epochs of ``--dataset-samples`` would take at stage 1's rate and the latency
of one ``policy.step`` of the trained three-stage checkpoint at batch 1.

    python benchmarks/gpu_paper_check.py                     # on a GPU: 200 steps per stage
    python benchmarks/gpu_paper_check.py --tiny --out /tmp/g # tiny sizes, a few steps, on this CPU

The data is written into ``--out`` (a temporary folder by default).  Several GPUs: write the data
once, then run each ``bridge train`` command this script prints under ``torchrun --nproc_per_node N``.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TINY_VIT = {"hidden_size": 32, "num_attention_heads": 2, "num_hidden_layers": 1, "intermediate_size": 64,
            "patch_size": 14}


def overrides(stage: str, args) -> dict:
    """The paper preset of ``stage`` with random-init DINOv2 (and, with --tiny, CPU-sized networks)."""
    enc = {"weights": None}
    train = {"logging": {"progress_bar": False, "every_steps": max(1, args.steps // 10)},
             "checkpoint_every_steps": 10**9}
    if args.batch:
        train["batch_size"] = args.batch
    policy: dict = {"mode": "rgb", "encoder": enc}
    out: dict = {"policy": policy, "train": train}
    if stage == "router":  # synthetic latents are not the paper's: no epsilon filter, so every label exists
        out["router"] = {"knn": {"epsilon": 1.0}}
    if args.tiny:
        enc.update({"dino_overrides": TINY_VIT, "image_size": 28, "dim": 32, "n_heads": 2, "n_queries": 4})
        expert = {"adapter": {"n_heads": 2}, "head": {"down_dims": [16, 32], "num_inference_steps": 2}}
        policy.update({"base": expert, "support": expert, "router": {"dim": 32, "hidden": 32}})
        train.update({"batch_size": args.batch or 4, "num_workers": 0, "num_threads": 1})
        out["sampler"] = {"image_size": 28}
        if stage == "router":
            out["router"].update({"batch_size": 32, "extract_batch_size": 16})
    return out


def write_data(root: Path, args) -> dict[str, Path]:
    from bridge.data.synthetic import make_buffer

    n, T, s = args.episodes, args.frames, args.record_size
    return {"base": make_buffer(root / "base.zarr", n, [T] * n, image_size=s, source="handheld", role="base",
                                seed=0),
            "support": make_buffer(root / "support.zarr", n, [T] * n, image_size=s, source="teleop",
                                   role="support", seed=1000)}


def read_log(run: Path) -> list[dict]:
    with open(run / "train" / "log.csv") as fh:
        return list(csv.DictReader(fh))


def run_stage(stage: str, argv: list[str], out: Path, device: torch.device) -> dict:
    from bridge.cli import main as bridge

    print(f"$ bridge {' '.join(argv)}", flush=True)
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    code = bridge(argv)
    if code != 0:
        sys.exit(f"gpu_paper_check: bridge train {stage} exited {code}")
    wall = time.perf_counter() - t0
    rows = read_log(out / stage)
    sps = [float(r["samples_per_s"]) for r in rows[1:]] or [float(rows[-1]["samples_per_s"])]
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    result = {"stage": stage, "steps": int(rows[-1]["step"]), "wall_s": wall, "samples_per_s": statistics.median(sps),
              "peak_gib": peak, "loss_first": float(rows[0]["loss"]), "loss_last": float(rows[-1]["loss"])}
    note = " (latents and kNN labels included)" if stage == "router" else ""
    print(f"{stage:8s} {result['steps']:5d} steps in {wall:7.1f} s{note}  {result['samples_per_s']:8.1f} samples/s  "
          f"peak mem {peak:6.2f} GiB  loss {result['loss_first']:.3f} -> {result['loss_last']:.3f}", flush=True)
    return result


def window(policy, rng: np.random.Generator, image_size: int) -> dict[str, np.ndarray]:
    """An observation window of the policy's keys and shapes (images at ``image_size``)."""
    from bridge.data.schema import START_POSE

    w = {}
    for key, shape in policy.cfg.observation_keys().items():
        shape = [image_size if d == -1 else d for d in shape]
        if key == "camera0_rgb":
            w[key] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        elif key == START_POSE:
            w[key] = np.array([0.4, 0.0, 0.3, np.pi, 0.0, 0.0])
        elif key == "robot0_eef_rot_axis_angle":
            w[key] = np.tile([np.pi, 0.0, 0.0], (shape[0], 1)) + rng.normal(size=shape) * 0.01
        elif key == "robot0_gripper_width":
            w[key] = np.full(shape, 0.05)
        else:
            w[key] = np.tile([0.4, 0.0, 0.3][: shape[-1]], (shape[0], 1)) + rng.normal(size=shape) * 0.01
    return w


def step_latency(ckpt: Path, device: torch.device, image_size: int, n: int = 5) -> float:
    from bridge.policy import BridgePolicy

    policy = BridgePolicy.from_pretrained(ckpt, map_location=device)
    policy.reset(seed=0)
    rng = np.random.default_rng(0)
    times = []
    for i in range(n):
        w = window(policy, rng, image_size)
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        policy.step(w, 0.1 * i)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200, help="optimisation steps of stages 1 and 2")
    ap.add_argument("--router-steps", type=int, default=500)
    ap.add_argument("--batch", type=int, default=None, help="per-process batch (default: the preset's, 64)")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per synthetic dataset")
    ap.add_argument("--frames", type=int, default=120, help="frames per episode")
    ap.add_argument("--record-size", type=int, default=224, help="recorded image size (the sampler resizes)")
    ap.add_argument("--dataset-samples", type=int, default=50_000, help="for the GPU-hours estimate")
    ap.add_argument("--out", default=None, help="folder for the data and the runs (default: a temporary one)")
    ap.add_argument("--tiny", "--cpu-smoke", dest="tiny", action="store_true",
                    help="tiny networks, images and data, a few steps, on the CPU (checks the script runs)")
    args = ap.parse_args()
    if args.tiny:
        args.steps, args.router_steps = min(args.steps, 3), min(args.router_steps, 5)
        args.episodes, args.frames, args.record_size = min(args.episodes, 2), min(args.frames, 24), 32
        torch.set_num_threads(1)
    device = torch.device("cuda" if torch.cuda.is_available() and not args.tiny else "cpu")
    if device.type == "cpu" and not args.tiny:
        print("no CUDA device: the paper-size stages on the CPU will be very slow (use --tiny to smoke test)")
    if device.type == "cuda":
        print(f"device: {torch.cuda.get_device_name()}  torch {torch.__version__}")
    else:
        print(f"device: cpu ({torch.get_num_threads()} threads)  torch {torch.__version__}")

    from bridge.training.config import load_config, save_config

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="gpu_paper_check_"))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data = write_data(root / "data", args)
    print(f"data: {args.episodes} x {args.frames} frames per dataset at {args.record_size} px "
          f"({time.perf_counter() - t0:.1f} s) in {root / 'data'}")
    cfgs = {s: save_config(load_config(f"paper/{s}", overrides(s, args)), root / f"{s}.yaml")
            for s in ("base", "support", "router")}
    runs = root / "runs"
    dev = ["--device", "cpu" if device.type == "cpu" else "cuda"]

    def argv(stage: str, steps: int, *rest: str) -> list[str]:
        return ["train", stage, "--config", str(cfgs[stage]), "--out", str(runs / stage), "--steps", str(steps),
                *rest, *dev]

    results = [
        run_stage("base", argv("base", args.steps, "--data", str(data["base"])), runs, device),
        run_stage("support", argv("support", args.steps, "--base", str(runs / "base"), "--data",
                                  str(data["support"])), runs, device),
        run_stage("router", argv("router", args.router_steps, "--base", str(runs / "base"), "--support",
                                 str(runs / "support"), "--data", str(data["base"]), "--support-data",
                                 str(data["support"])), runs, device),
    ]
    if device.type == "cuda":
        hours = 300 * args.dataset_samples / results[0]["samples_per_s"] / 3600
        print(f"stage 1: 300 epochs x {args.dataset_samples} samples at this rate: {hours:.1f} GPU-hours")
    size = load_config("paper/base", overrides("base", args)).policy.encoder.image_size
    latency = step_latency(runs / "router" / "policy", device, args.record_size)
    print(f"inference: one policy.step of the three-stage checkpoint ({size} px encoder, batch 1): "
          f"{latency * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
