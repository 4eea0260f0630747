"""Simulation speed: low-dim scripted rollouts (x real time, one core) and wrist-camera fps.

    MUJOCO_GL=egl python benchmarks/sim_speed.py [--task battery] [--episodes 5]

Prints figures side by side with their targets (>= 50x real time per core; 100 handheld demos in
< 2 minutes).  CPU time (process_time) is reported next to wall time because the machine may be
shared.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="battery")
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()

    from bridge.sim import make_env
    from bridge.sim.demos import record_episode

    env = make_env(args.task, seed=0)
    print(f"task {args.task}: physics dt {env.cfg.timestep * 1e3:.1f} ms, reference {env.cfg.control_hz:.0f} Hz, "
          f"{env.fps:.0f} fps; nv={env.model.nv} ngeom={env.model.ngeom}")
    for kind in ("handheld", "teleop"):
        sim_t = wall = cpu = 0.0
        for i in range(args.episodes):
            w0, c0 = time.perf_counter(), time.process_time()
            _, meta, _ = record_episode(env, args.task, kind, 1000 + i)
            wall += time.perf_counter() - w0
            cpu += time.process_time() - c0
            sim_t += meta["extra"]["duration_s"]
        print(f"  {kind:9s} rollouts: {sim_t / args.episodes:5.1f} s sim/episode | {sim_t / cpu:5.1f}x real time (cpu) "
              f"{sim_t / wall:5.1f}x (wall) | target >= 50x | per episode {cpu / args.episodes:.2f} s cpu"
              + (f" -> 100 demos {100 * cpu / args.episodes:.0f} s (target < 120 s)" if kind == "handheld" else ""))
    # raw physics with the Python layer removed, same state mid-task
    env.reset(seed=0, options={"start": "pre_insert"})
    m, d = env.model, env.data
    c0 = time.process_time()
    mujoco.mj_step(m, d, nstep=5000)
    raw = 5000 * m.opt.timestep / (time.process_time() - c0)
    print(f"  raw mj_step (gripper holding the object, {d.ncon} contacts): {raw:5.1f}x real time")
    for size in (96, 224):
        env.render_camera(size=size)
        n = 60
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(n):
            env.render_camera(size=size)
        print(f"  wrist camera {size:3d} px ({os.environ.get('MUJOCO_GL')}): "
              f"{n / (time.perf_counter() - w0):6.0f} fps wall, "
              f"{n / max(time.process_time() - c0, 1e-9):6.0f} fps cpu")
    env.close()
    print(f"  load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    np.set_printoptions()


if __name__ == "__main__":
    main()
