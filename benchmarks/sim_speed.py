"""Simulation speed: scripted low-dim rollouts in x real time per core, against the 50x target.

    MUJOCO_GL=egl python benchmarks/sim_speed.py [--task all] [--episodes 2] [--repeat 3]
        [--before-src DIR] [--no-rollout] [--no-camera]

For each task (battery, pipe, pulley) and demo kind (handheld, teleop, support) it records
``--episodes`` scripted episodes (``bridge.sim.demos.record_episode``, seeds 1000, 1001, ...),
``--repeat`` times, and prints side by side:

* ``cpu x``: episode seconds over CPU seconds (``time.process_time``) of the best repetition: the
  per-core figure, fair on a shared machine;
* ``wall x``: the same over wall-clock seconds (best repetition);
* ``mj_step x``: episode seconds over the CPU seconds spent inside ``mujoco.mj_step`` during those
  episodes (a separate, instrumented pass): the ceiling with the Python layer removed;
* with ``--before-src DIR`` (a copy of an older ``src`` tree, e.g. from ``git show HEAD:...``), the
  same cpu / wall figures of that code, measured in a subprocess run with ``PYTHONPATH=DIR``,
  interleaved with this code's repetitions so both see the same machine load.

Then the low-dim policy loop (``bridge.runtime`` with a ``SimBackend`` and the scripted
point-to-point policy; overall and the env's share), the raw ``mj_step`` rate with the part in
hand, the wrist camera's fps, and the CPU model and load averages.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

TASKS = ("battery", "pipe", "pulley")
KINDS = ("handheld", "teleop", "support")
TARGET = 50.0


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def run_kind(env, task: str, kind: str, episodes: int) -> tuple[float, float, float]:
    """(episode seconds, cpu s, wall s) of ``episodes`` scripted episodes."""
    from bridge.sim.demos import record_episode

    sim = 0.0
    w0, c0 = time.perf_counter(), time.process_time()
    for i in range(episodes):
        _, meta, _ = record_episode(env, task, kind, 1000 + i)
        sim += meta["extra"]["duration_s"]
    return sim, time.process_time() - c0, time.perf_counter() - w0


def physics_share(env, task: str, kind: str, episodes: int) -> tuple[float, float]:
    """(episode seconds, cpu s inside mujoco.mj_step) of the same episodes, mj_step instrumented."""
    spent = [0.0]
    step = mujoco.mj_step

    def timed(m, d, nstep=1):
        c = time.process_time()
        step(m, d, nstep=nstep)
        spent[0] += time.process_time() - c

    mujoco.mj_step = timed  # every caller looks it up on the module (env, tasks' start states)
    try:
        sim, _, _ = run_kind(env, task, kind, episodes)
    finally:
        mujoco.mj_step = step
    return sim, spent[0]


def measure(tasks, episodes: int, repeat: int, ceiling: bool) -> dict:
    """{task: {kind: {sim, cpu, wall[, mj]}}}: best-of-``repeat`` cpu and wall."""
    from bridge.sim import make_env

    out: dict = {}
    for task in tasks:
        env = make_env(task, seed=0)
        run_kind(env, task, "handheld", 1)  # warm-up: imports, first-call caches
        out[task] = {}
        for kind in KINDS:
            best_cpu = best_wall = float("inf")
            sim = 0.0
            for _ in range(repeat):
                sim, cpu, wall = run_kind(env, task, kind, episodes)
                best_cpu, best_wall = min(best_cpu, cpu), min(best_wall, wall)
            row = {"sim": sim, "cpu": best_cpu, "wall": best_wall}
            if ceiling:
                row["mj"] = physics_share(env, task, kind, episodes)[1]
            out[task][kind] = row
        env.close()
    return out


def rollout(task: str, seconds: float = 8.0) -> dict:
    """The low-dim policy loop: RuntimeLoop -> SimBackend -> env.set_action_chunk / env.step_frame,
    with the scripted point-to-point policy (free-space moves).  Overall cpu and the env's part."""
    from bridge.runtime.backends import SimBackend
    from bridge.runtime.loop import LoopConfig, run_episode
    from bridge.runtime.scripted_policy import ScriptedPolicy
    from bridge.sim import make_env

    env = make_env(task, seed=0)
    backend = SimBackend(env, reset_seed=0)
    env_cpu = [0.0]
    step_frame, set_chunk = env.step_frame, env.set_action_chunk

    def timed(f):
        def g(*a):
            c = time.process_time()
            r = f(*a)
            env_cpu[0] += time.process_time() - c
            return r
        return g

    env.step_frame, env.set_action_chunk = timed(step_frame), timed(set_chunk)
    sim = cpu = 0.0
    for ep in range(2):
        s0 = backend.reset(seed=ep)
        goal = s0.pose.copy()
        goal[:3] += [0.02, 0.0, -0.03]
        cfg = LoopConfig(max_duration_s=seconds, safety=backend.default_safety())
        c0 = time.process_time()
        s = run_episode(ScriptedPolicy(goal=goal, speed=0.05), backend, cfg, log_path=None)
        cpu += time.process_time() - c0
        sim += s.frames / env.fps
    backend.close()
    return {"sim": sim, "cpu": cpu, "env": env_cpu[0]}


def child_main(args) -> None:
    res = {"kinds": measure(args.tasks, args.episodes, 1, ceiling=False)}
    if args.rollout:
        res["rollout"] = {t: rollout(t) for t in args.tasks}
    print("JSON" + json.dumps(res))


def run_before(src: str, args) -> dict:
    env = dict(os.environ, PYTHONPATH=os.path.abspath(src))
    cmd = [sys.executable, os.path.abspath(__file__), "--_child", "--task", ",".join(args.tasks),
           "--episodes", str(args.episodes)] + ([] if args.rollout else ["--no-rollout"])
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    for line in p.stdout.splitlines():
        if line.startswith("JSON"):
            return json.loads(line[4:])
    raise RuntimeError(f"the before run failed:\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}")


def best(a: dict | None, b: dict) -> dict:
    """Merge repetition ``b`` into best-so-far ``a`` (smallest cpu and wall per case)."""
    if a is None:
        return b
    for t, kinds in b["kinds"].items():
        for k, row in kinds.items():
            r = a["kinds"][t][k]
            r["cpu"], r["wall"] = min(r["cpu"], row["cpu"]), min(r["wall"], row["wall"])
    for t, row in b.get("rollout", {}).items():
        if row["cpu"] < a["rollout"][t]["cpu"]:
            a["rollout"][t] = row
    return a


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="all", help="all, or a comma-separated list of battery, pipe, pulley")
    ap.add_argument("--episodes", type=int, default=2, help="episodes per task and kind, per repetition")
    ap.add_argument("--repeat", type=int, default=3, help="repetitions; the best one is reported")
    ap.add_argument("--before-src", default=None, help="an older src tree to measure alongside (PYTHONPATH)")
    ap.add_argument("--no-rollout", dest="rollout", action="store_false", help="skip the policy-loop figures")
    ap.add_argument("--no-camera", dest="camera", action="store_false", help="skip the wrist-camera fps")
    ap.add_argument("--_child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.tasks = list(TASKS) if args.task == "all" else args.task.split(",")
    if args._child:
        child_main(args)
        return

    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load average at the start {load()}")
    print(f"{args.episodes} episode(s) per task and kind, best of {args.repeat} repetitions"
          + (f"; before = {args.before_src}, measured in a subprocess between repetitions" if args.before_src else ""))
    t0 = time.perf_counter()
    after = before = None
    for r in range(args.repeat):
        if args.before_src:
            before = best(before, run_before(args.before_src, args))
        rep = {"kinds": measure(args.tasks, args.episodes, 1, ceiling=(r == 0))}
        if args.rollout:
            rep["rollout"] = {t: rollout(t) for t in args.tasks}
        if after is None:
            after = rep
        else:
            best(after, rep)

    x = lambda sim, s: sim / s if s > 0 else float("inf")  # noqa: E731
    head = f"{'task':8s} {'kind':9s} {'s/episode':>9s} {'cpu x':>7s} {'wall x':>7s} {'mj_step x':>9s}"
    if before:
        head += f" {'before cpu x':>12s} {'before wall x':>13s} {'speed-up':>8s}"
    print(f"\nscripted low-dim rollouts, x real time (target >= {TARGET:.0f}x per core)\n" + head)
    for t in args.tasks:
        for k in KINDS:
            row = after["kinds"][t][k]
            cx = x(row["sim"], row["cpu"])
            line = (f"{t:8s} {k:9s} {row['sim'] / args.episodes:9.1f} {cx:7.1f} {x(row['sim'], row['wall']):7.1f} "
                    f"{x(row['sim'], row['mj']):9.1f}")
            if before:
                b = before["kinds"][t][k]
                bx = x(b["sim"], b["cpu"])
                line += f" {bx:12.1f} {x(b['sim'], b['wall']):13.1f} {cx / bx:7.2f}x"
            verdict = "ok" if cx >= TARGET else ("physics-bound" if x(row["sim"], row["mj"]) < TARGET else "below")
            print(line + f"  {verdict}")
    if "battery" in args.tasks:
        hh = after["kinds"]["battery"]["handheld"]
        print(f"100 battery handheld demos: {100 * hh['cpu'] / args.episodes:.0f} s cpu (target < 120 s)")
    if args.rollout:
        print("\nlow-dim policy loop (bridge.runtime + SimBackend, scripted point-to-point policy), x real time (cpu)")
        print(f"{'task':8s} {'overall':>8s} {'env part':>9s} {'env share':>9s}"
              + (f" {'before overall':>14s} {'before env':>10s}" if before else ""))
        for t in args.tasks:
            r = after["rollout"][t]
            line = f"{t:8s} {x(r['sim'], r['cpu']):8.1f} {x(r['sim'], r['env']):9.1f} {r['env'] / r['cpu']:9.0%}"
            if before:
                b = before["rollout"][t]
                line += f" {x(b['sim'], b['cpu']):14.1f} {x(b['sim'], b['env']):10.1f}"
            print(line)

    from bridge.sim import make_env

    print("\nraw mj_step, no Python layer (5000 steps from the support start, part in hand)")
    for t in args.tasks:
        env = make_env(t, seed=0)
        env.reset(seed=0, options={"start": "pre_insert"})
        m, d = env.model, env.data
        c0 = time.process_time()
        mujoco.mj_step(m, d, nstep=5000)
        raw = 5000 * m.opt.timestep / (time.process_time() - c0)
        print(f"  {t:8s} {raw:6.1f}x real time ({d.ncon} contacts, nv={m.nv})")
        if args.camera and t == args.tasks[0]:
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
    print(f"\nload average at the end {load()} on {os.cpu_count()} cores; {time.perf_counter() - t0:.0f} s in all")
    np.set_printoptions()


if __name__ == "__main__":
    main()
