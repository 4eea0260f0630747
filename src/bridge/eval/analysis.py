"""Per-task analysis data for the report: datasets, collection time, router, tracking, coverage.

Everything returned is small and JSON-able (subsampled arrays), so the report can be re-rendered
from ``results.json`` alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bridge.eval import router_analysis

MAX_POINTS = 600  # per plotted time series


def _rb(path):
    from bridge.data.replay_buffer import ReplayBuffer

    return ReplayBuffer.open(str(path))


def _sub(n: int, max_points: int = MAX_POINTS) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, max_points)).round().astype(int))


def durations(path) -> np.ndarray:
    rb = _rb(path)
    return np.asarray([rb.episode_lengths[i] / float(rb.episode_meta(i).fps or 30.0) for i in range(rb.n_episodes)])


def collection_time(paths: dict) -> dict:
    """Mean and std of demonstration duration (s) per dataset role (the appendix timing table)."""
    out = {}
    for role in ("base", "support", "full_teleop"):
        if role in paths:
            d = durations(paths[role])
            out[role] = {"mean": float(d.mean()) if d.size else 0.0, "std": float(d.std(ddof=1)) if d.size > 1 else 0.0,
                         "n": int(d.size), "total": float(d.sum())}
    return out


def dataset_stats(paths: dict, task: str) -> dict:
    """Table 1 (counts per role, median support temporal / distance fractions) via ``bridge.data.dataset_stats``."""
    from bridge.data.dataset_stats import compute_stats

    st = compute_stats([str(paths[r]) for r in ("base", "support", "full_teleop") if r in paths])
    t = st["tasks"].get(task) or next(iter(st["tasks"].values()), {})
    roles = t.get("demos_per_role", {})

    def frac(key):
        v = t.get(key)
        return None if v is None else float(v) / 100.0

    return {"base": int(roles.get("base", 0)), "support": int(roles.get("support", 0)),
            "full_teleop": int(roles.get("full_teleop", 0)), "support_temporal": frac("support_temporal_pct_median"),
            "support_distance": frac("support_distance_pct_median"), "duration_s": t.get("duration_s"),
            "path_length_m": t.get("path_length_m"),
            "support_phase_time_pct_median": t.get("support_phase_time_pct_median"),
            "support_phase_path_pct_median": t.get("support_phase_path_pct_median")}


def tracking(path, episode: int = 0) -> dict:
    """Desired vs observed EE position of one teleop episode, with its phase labels."""
    rb = _rb(path)
    ep = rb.get_episode(episode)
    meta = rb.episode_meta(episode)
    n = len(ep["robot0_eef_pos"])
    idx = _sub(n)
    t = ep["timestamp"][idx] if "timestamp" in ep else idx / float(meta.fps)
    phase = ep["support_label"][idx] if "support_label" in ep else np.zeros(len(idx))
    desired, observed = ep["action"][idx, :3], ep["robot0_eef_pos"][idx]
    gap = np.linalg.norm(ep["action"][:, :3] - ep["robot0_eef_pos"], axis=1)
    axis = int(np.argmax(np.abs(ep["action"][:, :3] - ep["robot0_eef_pos"]).max(0)))
    k = float(meta.stiffness[axis]) if meta.stiffness else 1000.0
    return {"t": t, "desired": desired, "observed": observed, "phase": (phase == 1).astype(int), "axis": axis,
            "stiffness": k, "source": f"{meta.role} episode {episode}", "peak_gap_m": float(gap.max()),
            "peak_force_n": float(gap.max() * k)}


def coverage(path, episode: int | None = None) -> dict:
    """One episode's 3-D path with its support segment, and the median support distance share."""
    rb = _rb(path)
    fracs, best = [], None
    for i in range(rb.n_episodes):
        ep = rb.get_episode(i, keys=["robot0_eef_pos", "support_label"]) if "support_label" in rb else None
        if ep is None:
            break
        pos, lab = ep["robot0_eef_pos"], ep["support_label"] == 1
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        total = step.sum()
        frac = float(step[lab[1:]].sum() / total) if total > 0 else 0.0
        fracs.append(frac)
        if best is None and lab.any() and (episode is None or episode == i):
            best = (i, pos, lab, frac)
    if best is None:
        ep = rb.get_episode(0)
        best = (0, ep["robot0_eef_pos"], np.zeros(len(ep["robot0_eef_pos"]), bool), 0.0)
    i, pos, lab, frac = best
    idx = _sub(len(pos))
    return {"pos": pos[idx], "support": lab[idx].astype(int), "episode": i, "distance_fraction": frac,
            "median_distance_fraction": float(np.median(fracs)) if fracs else None}


def task_analysis(task: str, paths: dict, bridge_ckpt, seed: int = 0, eval_path=None) -> dict:
    """Everything the report shows for a task besides the evaluation table."""
    out = {"collection_time": collection_time(paths)}
    out["dataset"] = dataset_stats(paths, task)
    out["tracking"] = tracking(paths["full_teleop"])
    out["coverage"] = coverage(paths["base"])
    held_out = eval_path or paths.get("eval")
    if bridge_ckpt is not None and held_out is not None:
        out.update(router_study(bridge_ckpt, paths["base"], paths["support"], held_out, seed=seed))
    return _jsonable(out)


def router_study(bridge_ckpt, base_path, support_path, eval_path, seed: int = 0) -> dict:
    """Router metrics, PR curve, t-SNE, eta sweep and epsilon sweep on held-out labelled frames."""
    from bridge.policy import BridgePolicy

    policy = BridgePolicy.from_pretrained(str(bridge_ckpt))
    z_eval, gate, truth = latents_and_gates(policy, eval_path)
    keep = truth >= 0
    z_eval, gate, truth = z_eval[keep], gate[keep], truth[keep].astype(bool)
    eta = float(policy.cfg.switching.eta)
    out = {"router": router_analysis.router_metrics(gate, truth, eta=eta, latents=z_eval, seed=seed),
           "eta_sweep": router_analysis.eta_sweep(gate, truth)}
    z_base, _, _ = latents_and_gates(policy, base_path, with_gate=False)
    z_sup, _, _ = latents_and_gates(policy, support_path, with_gate=False)
    out["epsilon_sweep"] = router_analysis.epsilon_sweep(router_analysis.knn_label_fn(), z_base, z_sup, z_eval, truth)
    return out


ROUTER_SUMMARY = ("n", "eta", "positives", "accuracy", "precision", "recall", "average_precision")


def router_summary(bridge_ckpt, eval_path) -> dict:
    """The router's held-out metrics alone (no curves, t-SNE or sweeps): what a bench records for
    every training seed, so the report can show how much the router moves between trainings."""
    from bridge.policy import BridgePolicy

    policy = BridgePolicy.from_pretrained(str(bridge_ckpt))
    _, gate, truth = latents_and_gates(policy, eval_path)
    keep = truth >= 0
    m = router_analysis.router_metrics(gate[keep], truth[keep].astype(bool), eta=float(policy.cfg.switching.eta))
    return _jsonable({k: m[k] for k in ROUTER_SUMMARY})


def latents_and_gates(policy, path, with_gate: bool = True, batch_size: int = 256):
    """Base latents, router gate (first action step) and ground-truth label for every frame of ``path``."""
    import torch

    loader = policy_frames(policy, path, batch_size)
    zs, gs, ts = [], [], []
    with torch.no_grad():
        for batch in loader:
            z = policy.base_latent(batch)
            zs.append(z.reshape(len(z), -1).float().numpy())
            if with_gate:
                gs.append(policy.gate(z).reshape(len(z), -1)[:, 0].float().numpy())
            lab = batch["support_label"]
            ts.append((lab[:, 0] if lab.ndim > 1 else lab).float().numpy())
    z = np.concatenate(zs) if zs else np.zeros((0, 1), np.float32)
    g = np.concatenate(gs) if gs else np.zeros(len(z), np.float32)
    return z, g, np.concatenate(ts).round().astype(int) if ts else np.zeros(0, int)


def policy_frames(policy, path, batch_size: int):
    """Sampler batches of ``path`` with the policy's own sampler config and normaliser."""
    import torch

    from bridge.data.sampler import SamplerConfig, SequenceDataset

    scfg = SamplerConfig.from_policy(policy.cfg, jitter=None, validate=False)
    ds = SequenceDataset([str(path)], scfg, target="observed", normalizer=policy.experts["base"].normalizer,
                         train=False)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False)


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not np.isfinite(o):
        return None
    if isinstance(o, Path):
        return str(o)
    return o
