"""Which controller gains a task's contact phase calls for: the scripted support operator at several
stiffnesses, with the errors a learned expert makes added to its commands.

    python benchmarks/contact_gains.py --task battery [--n 6] [--lateral-mm 6] [--depth-mm 4]

A learned support expert does not hit the demonstrated path exactly: it arrives a few millimetres
off the opening's axis and pushes too far or not far enough.  Each condition adds one such error to
every command the operator sends (a constant lateral offset, spread evenly over the directions, or
a constant offset along the push axis) and runs the task's support demo (from ``start=pre_insert``)
at each gain setting.  Gains that seat or route under those errors without tripping the contact
reflex are what the contact phase calls for; ``bridge.sim.tasks.<task>.SPEC.support_gains`` records
the choice.  Prints what it measures (success, faults, outcomes, mean peak contact force); asserts
nothing.  One core; a support demo takes 2-10 s of wall time.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")

import numpy as np  # noqa: E402

# (translation stiffness x, y, z in N/m): isotropic settings and ones compliant across the push
# axis; rotation stiffness stays at the teleop profile's 30 N m/rad throughout
CANDIDATES = {"iso 500": (500, 500, 500), "iso 1000 (teleop)": (1000, 1000, 1000), "iso 2000": (2000, 2000, 2000),
              "iso 4000 (high)": (4000, 4000, 4000), "xy 300 / z 2000": (300, 300, 2000),
              "xy 500 / z 4000": (500, 500, 4000), "xy 2000 / z 500": (2000, 2000, 500)}


class CommandError:
    """Adds a constant offset (m, world frame) to every pose the operator commands."""

    def __init__(self, env):
        self.env, self.offset = env, np.zeros(3)
        self._send = env.set_action_chunk
        env.set_action_chunk = self.send

    def send(self, times, poses, widths):
        poses = np.array(poses, dtype=np.float64, copy=True)
        poses[:, :3] += self.offset
        return self._send(times, poses, widths)


def conditions(lateral_mm: float, depth_mm: float, n: int) -> dict[str, list[np.ndarray]]:
    ang = 2 * np.pi * np.arange(n) / n
    lateral = [np.array([np.cos(a), np.sin(a), 0.0]) * lateral_mm * 1e-3 for a in ang]
    return {"none": [np.zeros(3)] * n, f"lateral {lateral_mm:g} mm": lateral,
            f"push {depth_mm:g} mm further": [np.array([0.0, 0.0, -depth_mm * 1e-3])] * n,
            f"push {depth_mm:g} mm short": [np.array([0.0, 0.0, depth_mm * 1e-3])] * n}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="battery", choices=("battery", "pipe", "pulley"))
    ap.add_argument("--n", type=int, default=6, help="support demos per condition and gain setting")
    ap.add_argument("--lateral-mm", type=float, default=6.0)
    ap.add_argument("--depth-mm", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    from bridge.control.gains import Gains
    from bridge.sim import make_env
    from bridge.sim.demos import episode_seed
    from bridge.sim.recording import record_scripted

    print(f"cpu: {platform.processor() or platform.machine()}; task {args.task}; {args.n} demos per cell")
    env = make_env(args.task, obs_mode="lowdim", seed=args.seed)
    err = CommandError(env)
    rows = []
    t0 = time.time()
    for cond, offsets in conditions(args.lateral_mm, args.depth_mm, args.n).items():
        for name, k in CANDIDATES.items():
            gains = Gains(stiffness=[*k, 30.0, 30.0, 30.0])
            ok = faults = 0
            outcomes: dict[str, int] = {}
            peaks = []
            for i, off in enumerate(offsets):
                seed = episode_seed(args.seed, i)
                env.set_gains(gains)
                env.reset(seed=seed, options={"device": "robot", "start": "pre_insert"})
                err.offset = off
                _, info, _ = record_scripted(env, np.random.default_rng(seed), "support")
                ok += bool(info["success"] and not info["faulted"] and not info["error"])
                faults += bool(info["faulted"])
                label = "faulted" if info["faulted"] else info["outcome"]
                outcomes[label] = outcomes.get(label, 0) + 1
                peaks.append(info["peak_force"])
            rows.append((cond, name, ok, faults, outcomes, float(np.mean(peaks))))
            print(f"{cond:22s} {name:18s} success {ok}/{args.n}  faults {faults}  peak {np.mean(peaks):5.1f} N  "
                  f"{outcomes}", flush=True)
    print("\n| error | gains (N/m) | success | faults | mean peak force (N) |\n|---|---|---|---|---|")
    for cond, name, ok, faults, _, peak in rows:
        print(f"| {cond} | {name} | {ok}/{args.n} | {faults} | {peak:.1f} |")
    print(f"\nwall {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
