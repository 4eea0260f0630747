"""How precise must an expert be?  Scripted demonstrators with policy-like command noise.

    python benchmarks/noise_tolerance.py [--task battery] [--kind teleop] [--episodes 6]

A learned expert differs from the demonstrator it imitates by an error that is redrawn whenever
it replans.  This runs the scripted demonstrator (closed loop on what it sees) and perturbs every
command it sends by an offset redrawn every ``--replan-s`` seconds: Gaussian position noise of
sigma per axis and a random rotation of sigma_rot (rotation vector with N(0, sigma_rot) per
axis).  The success rate per noise level, side by side, is the tolerance a learned expert must
meet; compare it with the experts' measured open-loop errors (docs/experiments.md).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

LEVELS = [(0.0, 0.0), (0.001, 0.01), (0.002, 0.02), (0.005, 0.05), (0.010, 0.09)]  # (m, rad)


class NoisyCommands:
    """Wraps ``env.set_action_chunk``: adds one offset per replan period to every pose of a chunk."""

    def __init__(self, env, rng: np.random.Generator, sigma: float, sigma_rot: float, replan_s: float):
        self.env, self.rng = env, rng
        self.sigma, self.sigma_rot, self.replan_s = sigma, sigma_rot, replan_s
        self._inner = env.set_action_chunk
        self._next = -1.0
        self._dp = np.zeros(3)
        self._dr = Rotation.identity()

    def __call__(self, t, poses, gripper):
        if self.env.time >= self._next:
            self._next = self.env.time + self.replan_s
            self._dp = self.rng.normal(0.0, self.sigma, 3)
            self._dr = Rotation.from_rotvec(self.rng.normal(0.0, self.sigma_rot, 3))
        p = np.array(poses, dtype=np.float64, copy=True)
        p[:, :3] += self._dp
        p[:, 3:6] = (self._dr * Rotation.from_rotvec(p[:, 3:6])).as_rotvec()
        return self._inner(t, p, gripper)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="battery")
    ap.add_argument("--kind", default="teleop", help="teleop (desired actions) or handheld (observed, rigid hand)")
    ap.add_argument("--episodes", type=int, default=6, help="per noise level, cycling the fixture positions")
    ap.add_argument("--replan-s", type=float, default=0.4)
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    args = ap.parse_args()

    from bridge.atomic_io import write_json_atomic
    from bridge.sim import make_env
    from bridge.sim.demos import record_episode

    env = make_env(args.task, seed=0)
    rows = []
    t0 = time.perf_counter()
    for sigma, sigma_rot in LEVELS:
        ok = faults = 0
        scores = []
        for i in range(args.episodes):
            seed = 50_000 + i
            env.set_action_chunk = NoisyCommands(env, np.random.default_rng(seed), sigma, sigma_rot, args.replan_s)
            try:
                fixture = env.positions[i % len(env.positions)]
                _, extra, info = record_episode(env, args.task, args.kind, seed, fixture=fixture)
            finally:
                del env.set_action_chunk  # back to the class method
            faults += bool(info["faulted"])
            ok += bool(info["success"]) and not info["faulted"]
            scores.append(0.0 if info["faulted"] else float(info["score"]))
        rows.append({"sigma_mm": sigma * 1000, "sigma_rot_rad": sigma_rot, "episodes": args.episodes,
                     "success": ok, "faults": faults, "mean_score": float(np.mean(scores))})
        r = rows[-1]
        print(f"sigma {r['sigma_mm']:4.1f} mm {r['sigma_rot_rad']:.2f} rad: success {ok}/{args.episodes}, "
              f"faults {faults}, mean score {r['mean_score']:.2f}", flush=True)
    print(f"{args.task} {args.kind}: {time.perf_counter() - t0:.0f} s")
    if args.out:
        write_json_atomic(args.out, {"task": args.task, "kind": args.kind, "replan_s": args.replan_s, "rows": rows})


if __name__ == "__main__":
    main()
