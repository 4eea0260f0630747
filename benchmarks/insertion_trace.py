"""Where a battery or pipe rollout loses the insertion: a policy beside the teleop demonstrator, from
the same evaluation resets.

    python benchmarks/insertion_trace.py CKPT [--task battery|pipe] [--positions L,C,R] [--trials 0,1,2]
                                              [--ddim-steps N] [--path]

For each trial (the evaluation's trial seed at attempt 0) it rolls the policy out through the
runtime exactly as ``bridge eval`` does (``--replan-period``, default the ``cpu`` preset's; the task's
time limit) and then runs the
scripted teleop demonstrator from the same reset, and prints for both: the outcome; when the part
was lifted, reached the support phase and latched; the lateral offset of its bottom from the
opening's axis when it first came down through 33 mm and through 8 mm above the rim (battery: 60 and
35 mm above the rig, radial clearance 0.75 mm; pipe: 78 and 53 mm, 0.4 mm); and the pushes and the
deepest compression of the sprung seat.  Prints what it measures; asserts nothing.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402

ABOVE_RIM_MM = (33, 8)  # the part's bottom above the rim: coming down over the opening, about to enter


def sample(env) -> tuple:
    """(t, lifted, phase, latched, lateral m, height m) of the part's bottom now, then its bottom's
    offset from the opening's centre (x, y, z m)."""
    task = env.task
    lateral, height = task.bottom_offset()
    bottom = task.battery_ends()[0] - task.hole_pos()
    return (env.time, int(task.lifted), task.phase(), int(task.latched), lateral, height, *bottom)


def path(rows: list[tuple], every_s: float = 1.0) -> list[str]:
    """The part's bottom against the opening, once per ``every_s`` from the lift on (``--path``)."""
    r = np.asarray(rows, dtype=np.float64)
    lifted = np.flatnonzero(r[:, 1] > 0)
    if not len(lifted):
        return ["    (never lifted)"]
    out = []
    for t in np.arange(r[lifted[0], 0], r[-1, 0] + 1e-9, every_s):
        x = r[min(np.searchsorted(r[:, 0], t), len(r) - 1)]
        out.append(f"    t {x[0]:5.1f} s  bottom - opening x {1000 * x[6]:7.1f}  y {1000 * x[7]:7.1f}  "
                   f"z {1000 * x[8]:7.1f} mm  phase {int(x[2])}")
    return out


def milestones(rows: list[tuple], heights_mm: tuple[int, ...]) -> dict:
    r = np.asarray(rows, dtype=np.float64)
    t = r[:, 0]

    def first(mask) -> float | None:
        i = np.flatnonzero(mask)
        return float(t[i[0]]) if len(i) else None

    out = {"lifted_s": first(r[:, 1] > 0), "phase_s": first(r[:, 2] > 0), "latched_s": first(r[:, 3] > 0)}
    lifted = r[:, 1] > 0
    out["lateral_mm"] = {}  # per height (mm above the rig): the lateral offset when first coming down through it
    for h in heights_mm:  # first time the lifted part comes down through h, after having been above it
        above = lifted & (r[:, 5] > h / 1000)
        below = np.flatnonzero(lifted & (r[:, 5] <= h / 1000) & (np.cumsum(above) > 0))
        out["lateral_mm"][h] = float(1000 * r[below[0], 4]) if len(below) else None
    return out


def recorder(step, env, rows: list):
    """``step`` that also appends :func:`sample` of ``env`` to ``rows`` after every frame."""
    def stepped(*args, **kw):
        out = step(*args, **kw)
        rows.append(sample(env))
        return out
    return stepped


def fmt(v, unit: str = "") -> str:
    return "-" if v is None else f"{v:.1f}{unit}"


def line(name: str, outcome: str, m: dict, contact: dict) -> str:
    lat = "  ".join(f"lateral at {h} mm {fmt(v, ' mm'):>8s}" for h, v in m["lateral_mm"].items())
    push = (f"pushes {contact['pushes']:2d}, compressed {contact['max_compression_mm']:.1f} "
            f"of {contact['travel_mm']:.0f} mm")
    return (f"  {name:6s} {outcome:18s} lifted {fmt(m['lifted_s'], ' s'):>7s}  phase {fmt(m['phase_s'], ' s'):>7s}  "
            f"latched {fmt(m['latched_s'], ' s'):>7s}  {lat}  {push}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt", help="a policy checkpoint folder (teleop base, BRIDGE, ...)")
    ap.add_argument("--task", default="battery", choices=("battery", "pipe"))
    ap.add_argument("--positions", default="L,C,R")
    ap.add_argument("--trials", default="0,1,2", help="trial indices per position")
    ap.add_argument("--ddim-steps", type=int, default=None, help="sample with this many DDIM steps")
    ap.add_argument("--seed", type=int, default=0, help="the evaluation's seed (bench --seed)")
    ap.add_argument("--replan-period", type=float, default=None,
                    help="seconds between policy calls (default: the cpu preset's)")
    ap.add_argument("--path", action="store_true", help="also print the part's path against the opening, each second")
    a = ap.parse_args()
    import torch

    from bridge.eval import trials as T
    from bridge.policy import BridgePolicy
    from bridge.precision import cpu_model
    from bridge.runtime.loop import run_episode
    from bridge.sim import make_env
    from bridge.sim.demos import record_episode

    torch.set_num_threads(1)
    print(f"cpu: {cpu_model()}; load average {os.getloadavg()[0]:.1f}")
    policy = BridgePolicy.from_pretrained(a.ckpt)
    if a.ddim_steps:
        for expert in policy.experts.values():
            expert.head.set_sampler(a.ddim_steps)
    from bridge.eval.presets import get_preset

    replan = a.replan_period or get_preset("cpu").replan_period_s
    opts = T.EvalOptions(trials_per_position=1, seed=a.seed, method="trace", replan_period_s=replan)
    backend = T._make_backend(a.task, opts)
    cfg = T._loop_config(backend.env, opts)
    demo_env = make_env(a.task, obs_mode="lowdim", seed=a.seed)
    rim_mm = 1000 * backend.env.task.RIM_Z
    heights = tuple(round(rim_mm + h) for h in ABOVE_RIM_MM)
    positions = list(backend.env.positions)
    step_sim, step_demo = backend.advance, demo_env.step_frame
    try:
        for pos in a.positions.split(","):
            for i in (int(x) for x in a.trials.split(",")):
                s = T.trial_seed(a.seed, positions.index(pos), i, 0)
                rows: list[tuple] = []
                backend.advance = recorder(step_sim, backend.env, rows)
                backend.reset(seed=s, options={"fixture": pos})
                T._seed_everything(s)
                policy.reset(seed=s)
                summary = run_episode(policy, backend, cfg, reset_policy=False)
                print(f"trial {pos}{i} (seed {s})")
                print(line("policy", str(summary.outcome.get("outcome")), milestones(rows, heights),
                           backend.env.task.contact_stats()))
                if a.path:
                    print("\n".join(path(rows)))
                demo_rows: list[tuple] = []
                demo_env.step_frame = recorder(step_demo, demo_env, demo_rows)
                _, _, info = record_episode(demo_env, a.task, "teleop", s, fixture=pos)
                print(line("demo", str(info["outcome"]), milestones(demo_rows, heights), demo_env.task.contact_stats()))
                if a.path:
                    print("\n".join(path(demo_rows)))
    finally:
        backend.close()
        demo_env.close()


if __name__ == "__main__":
    main()
