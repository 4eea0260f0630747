"""Where BRIDGE hands over to its support expert, against where its support demos start.

    python benchmarks/handover_trace.py CKPT --task battery [--positions L,C,R] [--trials 0,1,2] [--seed 0]

Rolls a BRIDGE checkpoint out through the runtime exactly as ``bridge eval`` does
(``--replan-period``, default the ``cpu`` preset's; the task's time limit, the evaluation's trial
seeds at attempt 0) and prints, per trial, the outcome, when the part was lifted and first entered
the support phase, and at every switch of the active expert: the time, the phase, and on battery
and pipe the lateral offset of the part's bottom from the opening's axis and its height above the
hole.  A summary compares the offsets at the first switch to support with the region the scripted
support demos start in (``Task.intermediate_start``: within ``start_lateral`` per axis of the
axis, 8-20 mm above the hole).  A support expert trained only there meets the handovers outside
it for the first time.
Prints what it measures; asserts nothing.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402


def part_offset(task) -> tuple[float, float]:
    """(lateral m, height above the hole m) of the part's bottom; NaN where the task has no opening."""
    if not hasattr(task, "bottom_offset"):
        return float("nan"), float("nan")
    lateral, _ = task.bottom_offset()
    bottom, _ = task.battery_ends()
    return float(lateral), float(bottom[2] - task.hole_pos()[2])


def trace_trial(policy, backend, cfg, seed: int, fixture: str) -> dict:
    """One rollout: the active expert per policy call, the phase and part offset per frame."""
    from bridge.eval import trials as T
    from bridge.runtime.loop import run_episode

    env = backend.env
    calls, frames = [], []
    step, advance = policy.step, backend.advance

    def traced_step(window, t, generator=None):
        out = step(window, t, generator)
        calls.append((float(t), out.expert))
        return out

    def traced_advance(*a, **kw):
        out = advance(*a, **kw)
        frames.append((env.time, int(bool(getattr(env.task, "lifted", False))), int(env.task.phase()),
                       *part_offset(env.task)))
        return out

    policy.step, backend.advance = traced_step, traced_advance
    try:
        backend.reset(seed=seed, options={"fixture": fixture})
        T._seed_everything(seed)
        policy.reset(seed=seed)
        summary = run_episode(policy, backend, cfg, reset_policy=False)
    finally:
        del policy.step  # back to the class's method
        backend.advance = advance
    f = np.asarray(frames, dtype=np.float64).reshape(-1, 5)

    def first(mask) -> float | None:
        i = np.flatnonzero(mask)
        return float(f[i[0], 0]) if len(i) else None

    switches = []
    for k in range(1, len(calls)):
        if calls[k][1] != calls[k - 1][1]:
            t, expert = calls[k]
            j = min(int(np.searchsorted(f[:, 0], t)), len(f) - 1)
            switches.append({"t": t, "to": expert, "phase": int(f[j, 2]), "lateral_m": float(f[j, 3]),
                             "height_m": float(f[j, 4])})
    return {"outcome": str(summary.outcome.get("outcome")), "lifted_s": first(f[:, 1] > 0),
            "phase_s": first(f[:, 2] > 0), "switches": switches}


def fmt(v, scale: float = 1.0, unit: str = "") -> str:
    return "-" if v is None or not np.isfinite(v) else f"{scale * v:.1f}{unit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt", help="a BRIDGE checkpoint folder (base, support and router)")
    ap.add_argument("--task", default="battery", choices=("battery", "pipe", "pulley"))
    ap.add_argument("--positions", default=None, help="fixture positions (default: the task's)")
    ap.add_argument("--trials", default="0,1,2", help="trial indices per position")
    ap.add_argument("--seed", type=int, default=0, help="the evaluation's seed (bench --seed)")
    ap.add_argument("--replan-period", type=float, default=None,
                    help="seconds between policy calls (default: the cpu preset's)")
    a = ap.parse_args()
    import torch

    from bridge.eval import trials as T
    from bridge.policy import BridgePolicy
    from bridge.precision import cpu_model
    from bridge.sim.tasks.battery import SUPPORT_START_HEIGHT, SUPPORT_START_LATERAL

    torch.set_num_threads(1)
    print(f"cpu: {cpu_model()}; load average {os.getloadavg()[0]:.1f}")
    policy = BridgePolicy.from_pretrained(a.ckpt)
    if "support" not in policy.experts or policy.router is None:
        raise SystemExit(f"{a.ckpt}: not a BRIDGE checkpoint (needs a support expert and a router)")
    from bridge.eval.presets import get_preset

    replan = a.replan_period or get_preset("cpu").replan_period_s
    opts = T.EvalOptions(trials_per_position=1, seed=a.seed, method="bridge", replan_period_s=replan)
    backend = T._make_backend(a.task, opts)
    cfg = T._loop_config(backend.env, opts)
    positions = list(backend.env.positions)
    handovers = []
    try:
        for pos in (a.positions.split(",") if a.positions else positions):
            for i in (int(x) for x in a.trials.split(",")):
                s = T.trial_seed(a.seed, positions.index(pos), i, 0)
                r = trace_trial(policy, backend, cfg, s, pos)
                print(f"trial {pos}{i} (seed {s}): {r['outcome']}; lifted {fmt(r['lifted_s'], unit=' s')}, "
                      f"support phase from {fmt(r['phase_s'], unit=' s')}")
                for sw in r["switches"]:
                    lateral, height = fmt(sw["lateral_m"], 1000, " mm"), fmt(sw["height_m"], 1000, " mm")
                    print(f"    to {sw['to']:7s} at {sw['t']:5.1f} s  phase {sw['phase']}  lateral {lateral:>8s}  "
                          f"above the hole {height:>8s}")
                first = next((sw for sw in r["switches"] if sw["to"] == "support"), None)
                if first is not None:
                    handovers.append((first, r["outcome"]))
    finally:
        backend.close()
    lat = np.array([h["lateral_m"] for h, _ in handovers])
    hgt = np.array([h["height_m"] for h, _ in handovers])
    print(f"\n{len(handovers)} trials switched to support")
    if len(handovers) and np.isfinite(lat).all():
        lo, hi = SUPPORT_START_HEIGHT
        inside = (lat <= SUPPORT_START_LATERAL * np.sqrt(2)) & (hgt >= lo) & (hgt <= hi)
        print(f"  at the first switch: lateral median {1000 * np.median(lat):.1f} mm "
              f"[{1000 * lat.min():.1f}, {1000 * lat.max():.1f}], above the hole median {1000 * np.median(hgt):.1f} mm "
              f"[{1000 * hgt.min():.1f}, {1000 * hgt.max():.1f}]")
        reach = 1000 * SUPPORT_START_LATERAL * np.sqrt(2)
        print(f"  inside the support demos' start region (lateral <= {reach:.1f} mm, "
              f"{1000 * lo:.0f}-{1000 * hi:.0f} mm above the hole): {int(inside.sum())} of {len(handovers)}")


if __name__ == "__main__":
    main()
