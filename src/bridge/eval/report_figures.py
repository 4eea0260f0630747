"""The report's PNG figures, drawn from ``results.json`` alone (see :mod:`bridge.eval.report`).

Per task: success rates with Wilson intervals, the router's precision-recall curve and a t-SNE of
the base latents (held-out episodes), desired-vs-observed tracking, and the support segment's
coverage of a trajectory.  :func:`task_figures` says which of them a task's results can draw.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path

from bridge.atomic_io import save_figure_atomic
from bridge.eval.report import METHOD_NAMES, METHODS, TASK_NAMES, fmt_num, tasks_of


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    save_figure_atomic(fig, path, dpi=110, bbox_inches="tight")
    _plt().close(fig)


def fig_success(task: str, task_res: dict, path: Path) -> None:
    plt = _plt()
    ms = [m for m in METHODS if m in task_res]
    rates = [100 * task_res[m]["success_rate"] for m in ms]
    lo = [100 * (task_res[m]["success_rate"] - task_res[m]["ci95"][0]) for m in ms]
    hi = [100 * (task_res[m]["ci95"][1] - task_res[m]["success_rate"]) for m in ms]
    score = [100 * task_res[m]["score"] / task_res[m]["max_score"] if task_res[m]["max_score"] else 0 for m in ms]
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    x = range(len(ms))
    ax.bar([i - 0.2 for i in x], rates, 0.4, yerr=[lo, hi], capsize=3, label="success rate (Wilson 95% CI)")
    ax.bar([i + 0.2 for i in x], score, 0.4, label="score / max score")
    per_seed = [(i, 100 * s["success_rate"]) for i, m in enumerate(ms) for s in task_res[m].get("seeds") or []
                if len(task_res[m]["seeds"]) > 1]
    if per_seed:  # several training seeds: each seed's own rate beside the pooled bar
        ax.plot([i - 0.2 for i, _ in per_seed], [r for _, r in per_seed], "o", ms=3, color="k",
                label="per training seed")
    ax.set_xticks(list(x), [METHOD_NAMES[m].replace(" Policy", "") for m in ms], fontsize=8)
    ax.set_ylim(0, 100)
    ax.set_ylabel("%")
    ax.set_title(TASK_NAMES.get(task, task))
    ax.legend(fontsize=7)
    _save(fig, path)


def fig_pr(task: str, router: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(3.6, 3.2))
    pr = router.get("pr_curve") or {}
    if pr.get("recall"):
        ax.plot(pr["recall"], pr["precision"], lw=1.5)
    if router.get("recall") is not None and router.get("precision") is not None:
        ax.plot([router["recall"]], [router["precision"]], "o", color="C3", label=f"eta={router.get('eta', 0.5)}")
        ax.legend(fontsize=7)
    ax.set_xlabel("support recall")
    ax.set_ylabel("support precision")
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_title(f"Router PR, {TASK_NAMES.get(task, task)}\nAP={fmt_num(router.get('average_precision'))}", fontsize=9)
    _save(fig, path)


def fig_tsne(task: str, router: dict, path: Path) -> None:
    plt = _plt()
    ts = router.get("tsne") or {}
    fig, ax = plt.subplots(figsize=(4.2, 3.6))
    if ts.get("xy"):
        import numpy as np

        xy = np.asarray(ts["xy"], dtype=float)
        phase = np.asarray(ts["phase"], dtype=int)
        fp = np.asarray(ts.get("false_positive", [0] * len(phase)), dtype=bool)
        for v, name, c in ((0, "free space", "C0"), (1, "contact-sensitive", "C1")):
            sel = phase == v
            ax.scatter(xy[sel, 0], xy[sel, 1], s=5, c=c, label=name, alpha=0.6)
        if fp.any():
            ax.scatter(xy[fp, 0], xy[fp, 1], s=18, facecolors="none", edgecolors="k", linewidths=0.7,
                       label="false positive")
        ax.legend(fontsize=7, markerscale=2)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"t-SNE of base latents, {TASK_NAMES.get(task, task)}", fontsize=9)
    _save(fig, path)


def fig_tracking(task: str, tr: dict, path: Path) -> None:
    import numpy as np

    plt = _plt()
    t = np.asarray(tr["t"], dtype=float)
    xd, x = np.asarray(tr["desired"], dtype=float), np.asarray(tr["observed"], dtype=float)
    k = float(tr.get("stiffness", 1000.0))
    phase = np.asarray(tr.get("phase", [0] * len(t)), dtype=int)
    axis = int(tr.get("axis", 2))
    gap = np.linalg.norm(xd - x, axis=1) if xd.ndim == 2 else np.abs(xd - x)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 4.2), sharex=True)
    yd = xd[:, axis] if xd.ndim == 2 else xd
    yo = x[:, axis] if x.ndim == 2 else x
    a1.plot(t, yd * 1000, label="desired $x_d$")
    a1.plot(t, yo * 1000, label="observed $x$")
    a1.fill_between(t, yd * 1000, yo * 1000, color="orange", alpha=0.3, label=r"$\Delta = x_d - x$")
    for a in (a1, a2):
        if phase.any():
            a.fill_between(t, 0, 1, where=phase > 0, color="C1", alpha=0.08, transform=a.get_xaxis_transform())
    a1.set_ylabel(f"{'xyz'[axis]} (mm)")
    a1.legend(fontsize=7)
    a2.plot(t, gap * 1000, color="C2")
    a2.set_ylabel(r"$|\Delta|$ (mm)")
    a2.set_xlabel("time (s)")
    r = a2.twinx()
    r.plot(t, gap * k, color="C2", alpha=0)
    r.set_ylabel(rf"$K|\Delta|$ (N), K={k:.0f} N/m")
    a1.set_title(f"Desired vs observed EE position, {TASK_NAMES.get(task, task)} ({tr.get('source', 'teleop')})",
                 fontsize=9)
    _save(fig, path)


def fig_coverage(task: str, cov: dict, path: Path) -> None:
    import numpy as np

    plt = _plt()
    fig = plt.figure(figsize=(4.4, 4.0))
    ax = fig.add_subplot(111, projection="3d")
    pos = np.asarray(cov["pos"], dtype=float)
    sup = np.asarray(cov["support"], dtype=bool)
    ax.plot(pos[:, 0], pos[:, 1], pos[:, 2], color="C0", lw=1.2, label="trajectory")
    if sup.any():
        p = pos.copy()
        p[~sup] = np.nan
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="C3", lw=2.4, label="support segment")
    ax.scatter(*pos[0], color="k", s=20, label="start")
    ax.scatter(*pos[-1], color="gold", marker="*", s=60, label="end")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.legend(fontsize=6)
    ax.set_title(f"Support coverage, {TASK_NAMES.get(task, task)}\n"
                 f"support = {100 * cov.get('distance_fraction', 0):.1f}% of path", fontsize=9)
    _save(fig, path)


def task_figures(task: str, task_res: dict) -> dict[str, Callable[[Path], None]]:
    """The figures one task's results can draw, by kind (the file is ``<kind>_<task>.png``)."""
    out: dict[str, Callable[[Path], None]] = {}
    if any(m in task_res for m in METHODS):
        out["success"] = partial(fig_success, task, task_res)
    an = task_res.get("analysis", {})
    if router := an.get("router"):
        out["pr"] = partial(fig_pr, task, router)
        out["tsne"] = partial(fig_tsne, task, router)
    if an.get("tracking"):
        out["tracking"] = partial(fig_tracking, task, an["tracking"])
    if an.get("coverage"):
        out["coverage"] = partial(fig_coverage, task, an["coverage"])
    return out


def draw_figures(results: dict, fig_dir: Path) -> list[Path]:
    """Every task's figures into ``fig_dir``; the paths written."""
    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for task in tasks_of(results):
        for kind, draw in task_figures(task, results[task]).items():
            paths.append(fig_dir / f"{kind}_{task}.png")
            draw(paths[-1])
    return paths
