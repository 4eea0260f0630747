"""Evaluation throughput: simulated seconds per wall second, sequential vs batched, in one run.

    python benchmarks/eval_throughput.py [--task battery] [--seconds 10] [--envs 8] [--workers 2]

A BRIDGE policy with the cpu preset's networks (configs/cpu/router.yaml: base, support and router;
random weights, a normaliser fitted to small synthetic ranges so the random chunks stay a few cm)
is saved with ``save_pretrained`` to a temporary folder and evaluated twice on the same trial seeds:
``envs=1, workers=1`` (one trial after the other, one process) and ``envs=N, workers=W`` (N sim
environments per worker stepped together, one batched policy call per frame).  The batched run
gets enough trials to fill its environments.  Wall times include the workers' start (spawn,
imports, loading the checkpoint).  Prints the CPU, the load average, both figures and the ratio;
asserts nothing.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time

import numpy as np
import torch

from bridge.precision import cpu_model


def build_policy(task: str, out: str) -> str:
    """The cpu preset's BRIDGE networks, random init, saved as a checkpoint folder; its path."""
    from bridge.data.normalizer import Normalizer
    from bridge.policy import BridgePolicy
    from bridge.sim import make_env
    from bridge.training.config import load_config

    cfg = load_config("configs/cpu/router.yaml").policy
    env = make_env(task, obs_mode="lowdim", seed=0)
    obs, _ = env.reset(seed=0)
    env.close()
    cfg.encoder.scene_dim = int(np.asarray(obs["scene_state"]).shape[-1])
    cfg.validate()
    rng = np.random.default_rng(0)
    n = 512
    rot6d = np.array([1.0, 0, 0, 0, 1.0, 0]) + rng.normal(0, 0.01, (n, 6))
    action = np.concatenate([rng.normal(0, 0.01, (n, 3)), rot6d, rng.uniform(0.0, 0.08, (n, 1))], axis=1)
    norm = Normalizer.fit({"action": action, "state": rng.normal(0, 0.1, (n, cfg.state_dim)),
                           "scene": rng.normal(0, 0.1, (n, cfg.encoder.scene_dim))})
    torch.manual_seed(0)
    policy = BridgePolicy(cfg, normalizers={"base": norm, "support": norm})
    return str(policy.save_pretrained(os.path.join(out, "policy")))


def run(ckpt: str, task: str, trials: int, seconds: float, envs: int, workers: int, replan: float) -> tuple:
    from bridge.eval.trials import evaluate

    w0 = time.perf_counter()
    res = evaluate(ckpt, task, trials_per_position=trials, max_episode_s=seconds, replan_period_s=replan,
                   envs=envs, workers=workers, max_retries=0)
    wall = time.perf_counter() - w0
    sim = sum(r.sim_time_s for r in res)
    return sim, wall, len(res), sum(r.steps for r in res)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="battery", choices=("battery", "pipe", "pulley"))
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per trial (the task's 40 s max)")
    ap.add_argument("--trials", type=int, default=1, help="sequential run: trials per position")
    ap.add_argument("--envs", type=int, default=8, help="batched run: environments per worker")
    ap.add_argument("--workers", type=int, default=2, help="batched run: worker processes")
    ap.add_argument("--replan-period", type=float, default=0.4, help="s between policy calls (the cpu preset's)")
    ap.add_argument("--one-worker-too", action="store_true",
                    help="also the batched envs in this one process (batching without the second core)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from bridge.sim import make_env

    n_positions = len(make_env(args.task).positions)
    batch_trials = max(args.trials, math.ceil(args.envs * args.workers / n_positions))
    print(f"{cpu_model()}, {os.cpu_count()} cpus, load average {os.getloadavg()[0]:.2f} "
          f"(1 min) at the start; torch {torch.__version__}")
    with tempfile.TemporaryDirectory(prefix="bridge-throughput-") as tmp:
        ckpt = build_policy(args.task, tmp)
        rows = []
        runs = [("sequential", args.trials, 1, 1), ("batched", batch_trials, args.envs, args.workers)]
        if args.one_worker_too:
            runs.append(("batched/1", math.ceil(args.envs / n_positions), args.envs, 1))
        for name, trials, envs, workers in runs:
            sim, wall, n, steps = run(ckpt, args.task, trials, args.seconds, envs, workers, args.replan_period)
            rows.append((name, sim / wall))
            print(f"{name:>10}: envs {envs:2d} x workers {workers}: {n:3d} trials, {sim:7.1f} sim s, {steps:5d} "
                  f"policy calls in {wall:6.1f} s wall -> {sim / wall:6.2f} sim s / wall s")
    print(f"load average {os.getloadavg()[0]:.2f} (1 min) at the end")
    for name, rate in rows[1:]:
        print(f"{name} / sequential: {rate / rows[0][1]:.1f}x")


if __name__ == "__main__":
    main()
