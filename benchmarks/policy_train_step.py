"""Training step time of the base expert (low-dim, paper head) at batch 64: fp32 and bf16 autocast.

    python benchmarks/policy_train_step.py [--steps 6] [--threads 1] [--batch 64]

compute_loss + backward + AdamW step on random normalised data, the work one stage-1 iteration
does (no data loading).  LeRobot's DiffusionPolicy beside ours, timed in the same run:
``benchmarks/peer_speed.py``.  Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from bridge.policy import BridgePolicy, PolicyConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1, help="1 on a shared machine: oversubscribed OpenMP threads spin")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--scene-dim", type=int, default=18)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = BridgePolicy(PolicyConfig.lowdim(args.scene_dim, support=None, router=None)).train()
    expert = policy.experts["base"]
    params = list(policy.encoder.parameters()) + list(expert.parameters())
    opt = torch.optim.AdamW(params, lr=5e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    B, H = args.batch, policy.cfg.window.action_horizon
    batch = {"state": torch.randn(B, 3, 16), "scene": torch.randn(B, 3, args.scene_dim),
             "action": torch.rand(B, H, 10) * 2 - 1, "action_is_pad": torch.zeros(B, H, dtype=torch.bool)}
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {B}, load average {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} cpus; base expert {sum(p.numel() for p in expert.parameters()) / 1e6:.1f} M params")
    for name, autocast in (("fp32", False), ("bf16 autocast", True)):
        wall, cpu = [], []
        for i in range(args.steps + 1):
            t, c = time.perf_counter(), time.process_time()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                loss = expert.compute_loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if i:  # first step warms up
                wall.append((time.perf_counter() - t) * 1e3)
                cpu.append((time.process_time() - c) * 1e3)
        med = statistics.median(wall)
        print(f"  {name:14s} median {med:7.1f} ms  min {min(wall):7.1f} ms  cpu {statistics.median(cpu):7.1f} ms")


if __name__ == "__main__":
    main()
