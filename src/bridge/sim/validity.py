"""The action-validity experiment (``bridge sim validity``): the paper's Figure 1 in simulation.

Scripted handheld demos give *observed* trajectories (SLAM offset removed, relative noise kept, as a
relative-action policy would reproduce them); scripted teleop demos give *desired* ones.  Each is
replayed as the controller's target at the ``low``, ``teleop`` and ``high`` stiffness profiles from
the same initial state.  Expected physics: at teleop stiffness the observed replay stops short in
contact (gap Delta = x_d - x, force K Delta) while the desired replay, which pushes past the contact
surface, succeeds; at high stiffness the observed replay presses much harder (or faults).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from bridge.atomic_io import save_figure_atomic, write_json_atomic
from bridge.control.gains import profile
from bridge.data.schema import ACTION, GRIPPER, POS, ROT, SUPPORT_LABEL, TIMESTAMP
from bridge.sim.demos import episode_seed, record_episode
from bridge.sim.recording import record_replay
from bridge.sim.slam import SlamErrorModel

STIFFNESS = ("low", "teleop", "high")


@dataclass
class ValidityRow:
    trajectory: str  # observed | desired
    stiffness: str  # low | teleop | high
    trials: int
    success_rate: float
    score: float  # mean rubric score
    peak_force_n: float  # mean over trials of the peak contact force
    faults: int
    mean_gap_mm: float  # mean in-contact |x_d - x| (contact-sensitive frames)


def source_trajectories(env, task: str, trials: int, seed: int):
    """Successful handheld (observed) and teleop (desired) trajectories with the seeds that made them."""
    out = {"observed": [], "desired": []}
    for traj, kind in (("observed", "handheld"), ("desired", "teleop")):
        i = 0
        while len(out[traj]) < trials and i < 4 * trials + 4:
            s = episode_seed(seed, i)
            frames, meta, info = record_episode(env, task, kind, s)
            i += 1
            if not info["success"]:
                continue
            t = frames[TIMESTAMP]
            if traj == "observed":
                rec = np.concatenate([frames[POS], frames[ROT]], axis=1)
                poses = SlamErrorModel.remove_offset(rec, np.asarray(meta["extra"]["slam_offset"]))
                widths = frames[GRIPPER][:, 0].astype(np.float64)
            else:
                poses = frames[ACTION][:, :6].astype(np.float64)
                widths = frames[ACTION][:, 6].astype(np.float64)
            out[traj].append({"seed": s, "times": t, "poses": poses, "widths": widths,
                              "fixture_offset": meta["fixture_offset"]})
    return out


def replay_one(env, src: dict, stiffness: str):
    g = profile(stiffness)
    env.set_gains(g)
    env.reset(seed=src["seed"], options={"device": "robot", "fixture_offset": src["fixture_offset"]})
    frames, info = record_replay(env, src["times"], src["poses"], src["widths"])
    return frames, info, g


def run(task: str = "battery", trials: int = 5, seed: int = 0, out_dir: str | Path | None = None,
        plot: bool = True, stiffness: tuple[str, ...] = STIFFNESS) -> list[ValidityRow]:
    from bridge.sim import make_env

    env = make_env(task, seed=seed)
    sources = source_trajectories(env, task, trials, seed)
    rows, traces = [], {}
    for traj in ("observed", "desired"):
        for stiff in stiffness:
            succ, scores, peaks, faults, gaps = [], [], [], 0, []
            for k, src in enumerate(sources[traj]):
                frames, info, g = replay_one(env, src, stiff)
                succ.append(bool(info["success"]) and not info["faulted"])  # a faulted trial never counts
                scores.append(float(info["score"]))
                peaks.append(float(info["peak_force"]))
                faults += int(info["faulted"])
                delta = frames[ACTION][:, :3] - frames[POS]
                contact = frames[SUPPORT_LABEL] > 0
                if contact.any():
                    gaps.append(float(np.linalg.norm(delta[contact], axis=1).mean()))
                if k == 0:
                    traces[(traj, stiff)] = (frames, g)
            n = len(sources[traj])
            rows.append(ValidityRow(traj, stiff, n, float(np.mean(succ)) if n else 0.0,
                                    float(np.mean(scores)) if n else 0.0, float(np.mean(peaks)) if n else 0.0,
                                    faults, 1000 * float(np.mean(gaps)) if gaps else 0.0))
    env.close()
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        report = {"task": task, "seed": seed, "rows": [asdict(r) for r in rows]}
        write_json_atomic(out / "validity.json", report, indent=2)
        if plot:
            plot_traces(traces, out / "validity.png", task)
    return rows


def plot_traces(traces: dict, path: Path, task: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    present = [s for s in STIFFNESS if any(k[1] == s for k in traces)]
    fig, axes = plt.subplots(2, len(present), figsize=(5 * len(present), 7), sharex="col", squeeze=False)
    colors = {"observed": "tab:blue", "desired": "tab:orange"}
    for j, stiff in enumerate(present):
        top, bot = axes[0, j], axes[1, j]
        bot2 = bot.twinx()
        for traj in ("observed", "desired"):
            if (traj, stiff) not in traces:
                continue
            fr, g = traces[(traj, stiff)]
            t = fr[TIMESTAMP]
            xd, x = fr[ACTION][:, 2], fr[POS][:, 2]
            c = colors[traj]
            top.plot(t, 1000 * xd, "--", color=c, lw=1.2, label=f"{traj} replay: x_d")
            top.plot(t, 1000 * x, "-", color=c, lw=1.5, label=f"{traj} replay: x")
            gap = np.linalg.norm(fr[ACTION][:, :3] - fr[POS], axis=1)
            bot.plot(t, 1000 * gap, color=c, lw=1.2, label=f"|Delta| ({traj})")
            bot2.plot(t, g.K[0] * gap, ":", color=c, lw=1.0, label=f"K|Delta| ({traj})")
            contact = fr[SUPPORT_LABEL] > 0
            if contact.any():
                top.fill_between(t, 1000 * min(xd.min(), x.min()), 1000 * max(xd.max(), x.max()), where=contact,
                                 color="0.85", alpha=0.4, lw=0)
        k_z = traces.get(("observed", stiff), (None, profile(stiff)))[1].K[0]
        top.set_title(f"{task}: stiffness {stiff} (K={k_z:.0f} N/m)")
        top.set_ylabel("TCP z (mm)")
        bot.set_ylabel("|Delta| = |x_d - x| (mm)")
        bot2.set_ylabel("K |Delta| (N)")
        bot.set_xlabel("time (s)")
        if j == 0:
            top.legend(fontsize=7, loc="upper right")
            bot.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
    plt.close(fig)


def format_table(rows: list[ValidityRow]) -> str:
    head = (f"{'trajectory':<10} {'stiffness':<8} {'trials':>6} {'success':>8} {'score':>6} "
            f"{'peak F (N)':>10} {'faults':>6} {'gap (mm)':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r.trajectory:<10} {r.stiffness:<8} {r.trials:>6} {r.success_rate:>8.2f} {r.score:>6.2f} "
                     f"{r.peak_force_n:>10.1f} {r.faults:>6} {r.mean_gap_mm:>8.1f}")
    return "\n".join(lines)
