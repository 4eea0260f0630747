"""Policy step latency: BRIDGE vs a base-only diffusion policy of the same config, one run.

    python benchmarks/policy_step.py [--steps 15] [--threads 1] [--scene-dim 18] [--compile]

Low-dim BRIDGE with the paper's heads (base U-Net 128/256/512, support 96/192/384, D = 384,
Z_latent 4 x 384, H = 24, DDIM 16) against the same network without support expert and router.
Variants are interleaved step by step (the machine is shared; interleaving spreads the noise evenly)
and the medians are reported, in fp32 and with bf16 inference heads, beside the base with a
consistency student (``bridge train distill``) sampling in 2 and in 1 evaluations.  Targets:
BRIDGE <= 1.15x base-only (DESIGN.md); a control step <= 30 ms on one core.  LeRobot's
DiffusionPolicy beside ours, timed in the same run: ``benchmarks/peer_speed.py``.  Prints figures
and ratios; asserts nothing.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import time

import numpy as np
import torch

from bridge.data.schema import START_POSE
from bridge.policy import BridgePolicy, PolicyConfig


def window(rng, scene_dim):
    return {
        "robot0_eef_pos": rng.normal(size=(3, 3)) * 0.01 + np.array([0.4, 0.0, 0.3]),
        "robot0_eef_rot_axis_angle": rng.normal(size=(3, 3)) * 0.05 + np.array([np.pi, 0, 0]),
        "robot0_gripper_width": np.full((3, 1), 0.05),
        START_POSE: np.array([0.3, 0.0, 0.4, np.pi, 0.0, 0.0]),
        "scene_state": rng.normal(size=(3, scene_dim)),
    }


def force_gate(policy, logit):
    with torch.no_grad():
        policy.router.head.weight.zero_()
        policy.router.head.bias.fill_(logit)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1, help="1 on a shared machine: oversubscribed OpenMP threads spin")
    ap.add_argument("--scene-dim", type=int, default=18)
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile'd heads (compilation takes minutes on 2 cores)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)

    bridge = BridgePolicy(PolicyConfig.lowdim(args.scene_dim)).eval()
    base_only = BridgePolicy(PolicyConfig.lowdim(args.scene_dim, support=None, router=None)).eval()
    base_only.load_state_dict({k: v for k, v in bridge.state_dict().items() if k in base_only.state_dict()})
    # the same base with a consistency student (random weights: the timing is the weights'), 2 and 1 evaluations
    distilled = {}
    for ts in ([45, 21], [45]):
        d = copy.deepcopy(base_only)
        d.experts["base"].head.add_student(ts)
        d.experts["base"].head.set_sampler(kind="consistency")
        distilled[len(ts)] = d.eval()
    n_params = {name: sum(p.numel() for p in ex.parameters()) / 1e6 for name, ex in bridge.experts.items()}
    print(f"torch {torch.__version__}, {args.threads} thread(s), "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus")
    print(f"experts (M params): {', '.join(f'{k} {v:.1f}' for k, v in n_params.items())}; router "
          f"{sum(p.numel() for p in bridge.router.parameters()) / 1e6:.2f}; H={bridge.cfg.window.action_horizon}, "
          f"DDIM {bridge.cfg.base.head.num_inference_steps}")

    precisions = ["fp32", "bf16"] + (["bf16+compile", "fp32+compile"] if args.compile else [])
    for prec in precisions:
        p_name, compiled = prec.split("+")[0], prec.endswith("compile")
        t0 = time.perf_counter()
        for pol in (bridge, base_only, *distilled.values()):
            pol.set_inference(p_name, compile=compiled)
        setup = time.perf_counter() - t0
        variants = {
            "base-only DP": (base_only, None),
            "BRIDGE (base active)": (bridge, -10.0),
            "BRIDGE (support active)": (bridge, 10.0),
            "BRIDGE compute_both": (bridge, 10.0),
            "base-only, consistency 2": (distilled[2], None),
            "base-only, consistency 1": (distilled[1], None),
        }
        times = {k: [] for k in variants}
        cpu = {k: [] for k in variants}
        w = window(rng, args.scene_dim)
        for i in range(args.steps + 2):  # 2 warm-up rounds
            for name, (pol, logit) in variants.items():
                pol.cfg.compute_both = name.endswith("compute_both")
                if logit is not None:
                    force_gate(pol, logit)
                pol.reset(seed=i)
                if logit is not None and logit > 0:  # get past the 0.25 s debounce first
                    pol.step(w, 0.0)
                    pol.step(w, 0.3)
                t, c = time.perf_counter(), time.process_time()
                out = pol.step(w, 0.6)
                dt, dc = time.perf_counter() - t, time.process_time() - c
                expect = "support" if (logit or -1) > 0 else "base"
                assert out.expert == expect, (name, out.expert)
                if i >= 2:
                    times[name].append(dt * 1e3)
                    cpu[name].append(dc * 1e3)
        bridge.cfg.compute_both = False
        ref_med = statistics.median(times["base-only DP"])
        ref_min = min(times["base-only DP"])
        extra = f" (compile/setup {setup:.0f} s)" if compiled else ""
        print(f"\n[{prec}]{extra}  ms per control step over {args.steps} interleaved steps (wall clock; cpu = this"
              f" process's CPU time, which waiting for a shared core does not inflate)")
        print(f"  {'variant':26s} {'median':>8s} {'min':>8s} {'cpu med':>8s}   ratio vs base-only (median / min / cpu)")
        ref_cpu = statistics.median(cpu["base-only DP"])
        for name, ts in times.items():
            med, mn, mc = statistics.median(ts), min(ts), statistics.median(cpu[name])
            print(f"  {name:26s} {med:8.1f} {mn:8.1f} {mc:8.1f}   "
                  f"{med / ref_med:5.2f}x / {mn / ref_min:5.2f}x / {mc / ref_cpu:5.2f}x")
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
