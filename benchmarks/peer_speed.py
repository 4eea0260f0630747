"""Speed beside LeRobot's DiffusionPolicy, measured in the same run: one action chunk and one
training step, ours and LeRobot 0.4.4's, at matched sizes, one thread each.

    python benchmarks/peer_speed.py [--steps 10] [--train-steps 6] [--batch 64] [--venv DIR]

LeRobot runs in its own virtual environment (it pins another torch), created when missing by
``benchmarks/lerobot_peer.py setup``'s code; ``benchmarks/peers/lerobot_worker.py speed`` times it
there and answers in JSON.  Both sides: U-Net 128/256/512 (kernel 5, 8 groups), diffusion step
embedding 32, horizon 24, 10-d actions, DDIM 16 of 50 steps, random weights, batch 1 for a chunk
and ``--batch`` for a training step (loss, backward, clipping, Adam(W) step), at two
conditioning sizes:

* 102: LeRobot's own low-dim conditioning for our inputs (3 frames of 16 state + 18 scene values);
* 1536: ours (Z_latent, 4 tokens x 384), LeRobot's environment state padded to give the same.

Ours is timed as its diffusion head alone (the part LeRobot's numbers cover), once on our torch
and once on LeRobot's (the same process kind as LeRobot's, so a kernel difference between the two
torch builds shows apart from the model code), and as the whole low-dim policy step / stage-1
training step with the paper's heads (perceiver encoder and latent adapter included).  The rounds
alternate (ours, LeRobot, ours, ...) so a shared machine's load falls on both; medians, the CPU,
the load and the versions are printed.  Asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import lerobot_peer  # noqa: E402

STATE_DIM, SCENE_DIM, N_OBS, H, ACTION_DIM = 16, 18, 3, 24, 10
CONDS = (N_OBS * (STATE_DIM + SCENE_DIM), 1536)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def lerobot(args, cond: int, ours: bool = False) -> dict:
    """LeRobot's DiffusionPolicy timed in its environment (``ours``: our head, on that torch)."""
    env_dim = cond // N_OBS - STATE_DIM
    cmd = [str(lerobot_peer.venv_python(args)), str(lerobot_peer.WORKER), "speed", "--state-dim", str(STATE_DIM),
           "--env-dim", str(env_dim), "--action-dim", str(ACTION_DIM), "--n-obs", str(N_OBS), "--horizon", str(H),
           "--steps", str(args.steps), "--train-steps", str(args.train_steps), "--batch", str(args.batch),
           "--threads", "1"] + (["--ours"] if ours else [])
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, env=lerobot_peer._env()).stdout
    return json.loads(out.strip().splitlines()[-1])


def ours_head(args, cond: int) -> dict:
    from bridge.models.diffusion import DiffusionHead, HeadConfig

    torch.manual_seed(0)
    head = DiffusionHead(ACTION_DIM, H, cond, HeadConfig(down_dims=[128, 256, 512], step_embed_dim=32))
    head.eval()
    chunk = []
    for i in range(args.steps + 1):
        c = torch.randn(1, cond)
        t = time.perf_counter()
        head.sample(c)
        if i:
            chunk.append((time.perf_counter() - t) * 1e3)
    head.train()
    opt = torch.optim.AdamW(head.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    B = args.batch
    action, c = torch.rand(B, H, ACTION_DIM) * 2 - 1, torch.randn(B, cond)
    pad = torch.zeros(B, H, dtype=torch.bool)
    train = []
    for i in range(args.train_steps + 1):
        t = time.perf_counter()
        loss = head.loss(action, c, pad)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
        if i:
            train.append((time.perf_counter() - t) * 1e3)
    return {"params_m": sum(p.numel() for p in head.unet.parameters()) / 1e6, "chunk_ms": chunk, "train_ms": train}


def ours_policy(args) -> dict:
    """The whole low-dim policy, paper heads: a control step (batch 1) and a stage-1 training step."""
    import numpy as np

    from bridge.data.schema import START_POSE
    from bridge.policy import BridgePolicy, PolicyConfig

    torch.manual_seed(0)
    policy = BridgePolicy(PolicyConfig.lowdim(SCENE_DIM, support=None, router=None))
    rng = np.random.default_rng(0)
    window = {"robot0_eef_pos": rng.normal(size=(3, 3)) * 0.01 + [0.4, 0.0, 0.3],
              "robot0_eef_rot_axis_angle": rng.normal(size=(3, 3)) * 0.05 + [np.pi, 0, 0],
              "robot0_gripper_width": np.full((3, 1), 0.05), START_POSE: np.array([0.3, 0.0, 0.4, np.pi, 0.0, 0.0]),
              "scene_state": rng.normal(size=(3, SCENE_DIM))}
    policy.eval()
    step = []
    for i in range(args.steps + 1):
        policy.reset(seed=i)
        t = time.perf_counter()
        policy.step(window, 0.0)
        if i:
            step.append((time.perf_counter() - t) * 1e3)
    policy.train()
    expert = policy.experts["base"]
    params = list(policy.encoder.parameters()) + list(expert.parameters())
    opt = torch.optim.AdamW(params, lr=5e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    B = args.batch
    batch = {"state": torch.randn(B, N_OBS, STATE_DIM), "scene": torch.randn(B, N_OBS, SCENE_DIM),
             "action": torch.rand(B, H, ACTION_DIM) * 2 - 1, "action_is_pad": torch.zeros(B, H, dtype=torch.bool)}
    train = []
    for i in range(args.train_steps + 1):
        t = time.perf_counter()
        loss = expert.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        if i:
            train.append((time.perf_counter() - t) * 1e3)
    return {"params_m": sum(p.numel() for p in expert.parameters()) / 1e6, "chunk_ms": step, "train_ms": train}


def med(xs) -> float:
    return statistics.median(xs) if xs else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=10, help="timed action chunks per round")
    ap.add_argument("--train-steps", type=int, default=6, help="timed training steps per round")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of ours and LeRobot")
    default_venv = os.environ.get("BRIDGE_LEROBOT_VENV", str(ROOT / "runs" / "peers" / "lerobot-venv"))
    ap.add_argument("--venv", default=default_venv, help="LeRobot's virtual environment (created when missing)")
    ap.add_argument("--torch", default=lerobot_peer.TORCH)
    ap.add_argument("--torchvision", default=lerobot_peer.TORCHVISION)
    args = ap.parse_args()
    torch.set_num_threads(1)
    versions = lerobot_peer.setup(args)
    print(f"cpu: {cpu_name()} ({os.cpu_count()} cpus); load average {os.getloadavg()[0]:.1f} at the start; "
          f"one thread each; ours torch {torch.__version__}, LeRobot {versions.get('lerobot', '?')} on torch "
          f"{versions.get('torch', '?')}")
    runs: dict[str, dict[str, list]] = {}

    def add(name, r):
        d = runs.setdefault(name, {"chunk_ms": [], "train_ms": [], "params_m": r["params_m"]})
        d["chunk_ms"] += r["chunk_ms"]
        d["train_ms"] += r["train_ms"]

    t0 = time.time()
    for _ in range(args.rounds):
        for cond in CONDS:
            add(f"ours head, cond {cond}", ours_head(args, cond))
            add(f"LeRobot DP, cond {cond}", lerobot(args, cond))
            add(f"ours head on LeRobot's torch, cond {cond}", lerobot(args, cond, ours=True))
        add("ours whole policy, cond 1536", ours_policy(args))
    print(f"load average {os.getloadavg()[0]:.1f} at the end; {time.time() - t0:.0f} s\n")
    print(f"| model | U-Net M params | action chunk (ms, batch 1) | training step (ms, batch {args.batch}) |")
    print("|---|---|---|---|")
    for name, d in runs.items():
        print(f"| {name} | {d['params_m']:.1f} | {med(d['chunk_ms']):.1f} | {med(d['train_ms']):.1f} |")
    print("\nratios (LeRobot / ours; > 1: ours faster)")
    for cond in CONDS:
        p = runs[f"LeRobot DP, cond {cond}"]
        for label, o in (("ours", runs[f"ours head, cond {cond}"]),
                         ("ours on LeRobot's torch", runs[f"ours head on LeRobot's torch, cond {cond}"])):
            print(f"  cond {cond:5d}, {label:24s}: chunk {med(p['chunk_ms']) / med(o['chunk_ms']):.2f}x, "
                  f"training step {med(p['train_ms']) / med(o['train_ms']):.2f}x")
    o, p = runs["ours whole policy, cond 1536"], runs[f"LeRobot DP, cond {CONDS[0]}"]
    print(f"  ours whole policy (cond 1536) vs LeRobot at its own cond {CONDS[0]}: control step "
          f"{med(p['chunk_ms']) / med(o['chunk_ms']):.2f}x, "
          f"training step {med(p['train_ms']) / med(o['train_ms']):.2f}x")


if __name__ == "__main__":
    main()
