"""Dataset statistics as the paper reports them (Table 1 and the appendix's duration table).

Definitions (also in docs/data.md):

* duration of an episode = frames / fps (s); path length = sum of |p_{k+1} - p_k| of the observed
  EE position (m).  Reported per role as mean +- std.
* support temporal % / support distance % (Table 1: "the median fraction of time / of the
  end-effector path length covered by a support demonstration").  A support demonstration is a
  segment of a task; its *matching full demonstration* is the free-space part of a base
  demonstration of the same task up to where the support segment begins, followed by the support
  segment.  "Where it begins" is the base demonstration's frame closest (in position) to the
  support segment's first pose.  For support demo s and base demo b with that frame k:
      temporal(s, b) = T_s / (T_s + T_b[:k]),   distance(s, b) = L_s / (L_s + L_b[:k]),
  each support demo takes the median over the base demos of its task, and the table reports the
  median over support demos.  (Label-free, so it applies to real UMI data as well.)
* support phase % (where ground-truth ``support_label`` exists, e.g. sim full-teleop or eval
  episodes): the fraction of an episode's time / path with label 1; median over episodes per role.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from pathlib import Path

import numpy as np

from bridge.data import schema
from bridge.data.replay_buffer import ReplayBuffer


def path_length(pos: np.ndarray) -> float:
    pos = np.asarray(pos, dtype=np.float64)
    return float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum()) if len(pos) > 1 else 0.0


def _cum_path(pos: np.ndarray) -> np.ndarray:
    steps = np.linalg.norm(np.diff(np.asarray(pos, dtype=np.float64), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _mean_std(x) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if not len(x):
        return {"n": 0, "mean": None, "std": None, "median": None}
    return {"n": int(len(x)), "mean": float(x.mean()), "std": float(x.std(ddof=1)) if len(x) > 1 else 0.0,
            "median": float(np.median(x))}


def _median(x) -> float | None:
    x = [v for v in x if v is not None and not math.isnan(v)]
    return float(np.median(x)) if x else None


def support_fractions(support_pos: np.ndarray, support_fps: float, base_episodes: list[tuple[np.ndarray, float]]
                      ) -> tuple[float | None, float | None]:
    """(temporal, distance) fraction of one support demo against the base demos of its task."""
    if not base_episodes:
        return None, None
    t_s = len(support_pos) / support_fps
    l_s = path_length(support_pos)
    temporal, distance = [], []
    for pos_b, fps_b in base_episodes:
        k = int(np.argmin(np.linalg.norm(pos_b - support_pos[0], axis=1)))
        t_free = k / fps_b
        l_free = _cum_path(pos_b)[k]
        temporal.append(t_s / (t_s + t_free) if t_s + t_free > 0 else np.nan)
        distance.append(l_s / (l_s + l_free) if l_s + l_free > 0 else np.nan)
    return float(np.nanmedian(temporal)), float(np.nanmedian(distance))


def compute_stats(paths: list[str | os.PathLike]) -> dict:
    """Per task: counts per role and source, durations, path lengths, Table-1 support fractions."""
    episodes = []  # (task, meta, pos, labels or None)
    for p in paths:
        rb = ReplayBuffer.open(p)
        n = rb.n_frames
        pos_all = np.asarray(rb.array(schema.POS)[:n], dtype=np.float64)
        lab_all = np.asarray(rb.array(schema.SUPPORT_LABEL)[:n]) if schema.SUPPORT_LABEL in rb else None
        for i in range(rb.n_episodes):
            meta = rb.episode_meta(i)
            sl = rb.episode_slice(i)
            task = meta.task or Path(p).name.split(".")[0]
            episodes.append((task, meta, pos_all[sl], None if lab_all is None else lab_all[sl]))
    out: dict = {"files": [str(p) for p in paths], "tasks": {}}
    by_task = defaultdict(list)
    for ep in episodes:
        by_task[ep[0]].append(ep)
    for task, eps in sorted(by_task.items()):
        roles = defaultdict(int)
        sources = defaultdict(int)
        durations = defaultdict(list)
        lengths = defaultdict(list)
        phase_time = defaultdict(list)
        phase_path = defaultdict(list)
        for _, meta, pos, lab in eps:
            roles[meta.role] += 1
            sources[meta.source] += 1
            durations[meta.role].append(len(pos) / meta.fps)
            lengths[meta.role].append(path_length(pos))
            if lab is not None and (lab != schema.SUPPORT_UNKNOWN).all() and len(pos) > 1:
                phase_time[meta.role].append(float((lab == 1).mean()))
                steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
                total = steps.sum()
                phase_path[meta.role].append(float(steps[lab[1:] == 1].sum() / total) if total > 0 else np.nan)
        base = [(pos, meta.fps) for _, meta, pos, _ in eps if meta.role == "base"]
        temporal, distance = [], []
        for _, meta, pos, _ in eps:
            if meta.role == "support":
                t, d = support_fractions(pos, meta.fps, base)
                temporal.append(t)
                distance.append(d)
        out["tasks"][task] = {
            "demos_per_role": dict(sorted(roles.items())),
            "demos_per_source": dict(sorted(sources.items())),
            "duration_s": {r: _mean_std(v) for r, v in sorted(durations.items())},
            "path_length_m": {r: _mean_std(v) for r, v in sorted(lengths.items())},
            "support_temporal_pct_median": None if _median(temporal) is None else 100.0 * _median(temporal),
            "support_distance_pct_median": None if _median(distance) is None else 100.0 * _median(distance),
            "support_phase_time_pct_median": {r: 100.0 * _median(v) for r, v in sorted(phase_time.items())
                                              if _median(v) is not None},
            "support_phase_path_pct_median": {r: 100.0 * _median(v) for r, v in sorted(phase_path.items())
                                              if _median(v) is not None},
        }
    return out


def _pm(d: dict, fmt: str = "{:.1f}") -> str:
    if not d or d.get("n", 0) == 0:
        return "-"
    return f"{fmt.format(d['mean'])} +- {fmt.format(d['std'])}"


def _pct(v) -> str:
    return "-" if v is None else f"{v:.1f}%"


def format_stats(stats: dict) -> str:
    lines = []
    roles = ("base", "support", "full_teleop", "eval")
    head = (f"{'task':<16} {'base #':>7} {'support #':>9} {'teleop #':>8} {'eval #':>6} "
            f"{'support temporal %':>18} {'support dist. %':>15}")
    lines += ["Demonstrations (Table 1)", head, "-" * len(head)]
    for task, s in stats["tasks"].items():
        c = s["demos_per_role"]
        lines.append(f"{task:<16} {c.get('base', 0):>7} {c.get('support', 0):>9} {c.get('full_teleop', 0):>8} "
                     f"{c.get('eval', 0):>6} {_pct(s['support_temporal_pct_median']):>18} "
                     f"{_pct(s['support_distance_pct_median']):>15}")
    lines += ["", "Episode duration, s (mean +- std)"]
    head = f"{'task':<16} " + " ".join(f"{r:>14}" for r in roles)
    lines += [head, "-" * len(head)]
    for task, s in stats["tasks"].items():
        lines.append(f"{task:<16} " + " ".join(f"{_pm(s['duration_s'].get(r, {})):>14}" for r in roles))
    lines += ["", "EE path length, m (mean +- std)", head, "-" * len(head)]
    for task, s in stats["tasks"].items():
        lines.append(f"{task:<16} " + " ".join(f"{_pm(s['path_length_m'].get(r, {}), '{:.3f}'):>14}" for r in roles))
    labelled = {t: s for t, s in stats["tasks"].items() if s["support_phase_time_pct_median"]}
    if labelled:
        lines += ["", "Ground-truth support phase (support_label == 1), median % of time / path"]
        for task, s in labelled.items():
            time_pct, path_pct = s["support_phase_time_pct_median"], s["support_phase_path_pct_median"]
            parts = [f"{r}: {time_pct[r]:.1f}% / {path_pct.get(r, float('nan')):.1f}%"
                     for r in time_pct]
            lines.append(f"{task:<16} " + ", ".join(parts))
    return "\n".join(lines)


def info_text(path: str | os.PathLike, episodes: bool = False) -> str:
    """What ``bridge data info`` prints: layout, keys (shape, dtype, chunks, codec), episodes."""
    rb = ReplayBuffer.open(path)
    lengths = rb.episode_lengths
    metas = rb.episode_metas()
    lines = [f"{path}: {'zip' if str(path).endswith('.zip') else 'directory'} replay buffer, "
             f"{rb.n_episodes} episodes, {rb.n_frames} frames"
             + ("" if rb.has_bridge_meta else " (no bridge metadata: read as handheld/base)")]
    if len(lengths):
        lines.append(f"episode length: min {lengths.min()}, median {int(np.median(lengths))}, "
                     f"max {lengths.max()} frames")
    roles = defaultdict(int)
    for m in metas:
        roles[(m.source, m.role, m.task)] += 1
    for (src, role, task), c in sorted(roles.items()):
        lines.append(f"  {c:5d} x source={src} role={role} task={task or '-'}")
    lines.append("keys:")
    for k in rb.keys:
        a = rb.array(k)
        codec = a.compressor.codec_id if a.compressor is not None else "none"
        lines.append(f"  {k:<28} shape={tuple(a.shape)!s:<22} dtype={a.dtype!s:<8} "
                     f"chunks={tuple(a.chunks)!s:<18} codec={codec}")
    if episodes:
        lines.append("episodes:")
        for i, (n, m) in enumerate(zip(lengths, metas)):
            lines.append(f"  {i:5d}: {n:6d} frames {n / m.fps:7.2f} s  {m.source}/{m.role}  task={m.task or '-'} "
                         f"fixture={m.fixture or '-'} stiffness={m.stiffness}")
    return "\n".join(lines)
