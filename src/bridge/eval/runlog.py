"""Plot one `bridge run` / evaluation rollout log (the runtime loop's ``.npz``).

Four stacked panels over time: active expert and gate probability, commanded stiffness,
desired vs observed EE position (per axis), and EE force: where the support expert is active the
background is shaded, so switching, gains and the desired-observed gap can be read together.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bridge.atomic_io import save_figure_atomic
from bridge.errors import BridgeError


def plot_run_log(log_path: str | os.PathLike, out_dir: str | os.PathLike | None = None) -> Path:
    from bridge.runtime.loop import load_log

    log_path = Path(log_path)
    try:
        log = load_log(log_path)
    except (OSError, KeyError, ValueError) as e:
        raise BridgeError(f"{log_path}: not a rollout log ({e})") from None
    for key in ("t", "expert", "gate", "stiffness", "desired_pose", "observed_pose", "force"):
        if key not in log:
            raise BridgeError(f"{log_path}: rollout log lacks key {key!r}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(log["t"], dtype=float)
    t = t - (t[0] if len(t) else 0.0)
    sup = np.asarray(log["expert"]) > 0
    fig, axes = plt.subplots(4, 1, figsize=(7.5, 8.0), sharex=True)
    a = axes[0]
    a.step(t, sup.astype(int), where="post", label="support expert active")
    a.plot(t, log["gate"], lw=1, label="gate g_t")
    a.set_ylim(-0.05, 1.05)
    a.legend(fontsize=7, loc="upper left")
    a = axes[1]
    k = np.asarray(log["stiffness"], dtype=float)
    a.plot(t, k[:, 0], label="K x (N/m)")
    a.plot(t, k[:, 2], "--", label="K z (N/m)")
    a.legend(fontsize=7, loc="upper left")
    a = axes[2]
    d, o = np.asarray(log["desired_pose"], float), np.asarray(log["observed_pose"], float)
    for i, c in enumerate("xyz"):
        a.plot(t, d[:, i] * 1000, color=f"C{i}", lw=1, label=f"desired {c}")
        a.plot(t, o[:, i] * 1000, color=f"C{i}", lw=1, ls="--", label=f"observed {c}")
    a.set_ylabel("mm")
    a.legend(fontsize=6, ncol=3, loc="upper left")
    a = axes[3]
    f = np.asarray(log["force"], float)
    a.plot(t, np.linalg.norm(f, axis=1), label="|F| (N)")
    a.plot(t, np.linalg.norm(d[:, :3] - o[:, :3], axis=1) * np.nan_to_num(k[:, 0]), lw=1, label="K |x_d - x| (N)")
    a.set_xlabel("time (s)")
    a.legend(fontsize=7, loc="upper left")
    for a in axes:
        if sup.any():
            a.fill_between(t, 0, 1, where=sup, color="C3", alpha=0.08, transform=a.get_xaxis_transform())
    outcome = log.get("meta", {}).get("summary", {}).get("outcome", {})
    axes[0].set_title(f"{log_path.name}: outcome {outcome.get('outcome', '?')} (score {outcome.get('score', '?')})",
                      fontsize=9)
    out_dir = Path(out_dir) if out_dir is not None else log_path.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    out = save_figure_atomic(fig, out_dir / f"{log_path.stem}.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
