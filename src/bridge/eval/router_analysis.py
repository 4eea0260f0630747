"""How well does the router find the contact-sensitive phase?  (The paper's section 4 router analysis.)

Ground truth is the per-frame ``support_label`` of held-out teleoperated episodes (the sim knows the
phase).  Three analyses, all returning small JSON-able dicts that ``report`` renders:

* ``router_metrics``: gate vs truth at eta -> accuracy, precision, recall, the PR curve, and a t-SNE
  of the base latents coloured by phase with false positives marked;
* ``eta_sweep``: TP/FP/TN/FN per inference threshold (appendix table);
* ``epsilon_sweep``: relabel with the kNN teacher at several bank-filter epsilons and score the
  teacher's labels on the held-out frames (bank size, accuracy, precision, recall).

``collect`` runs a trained policy over a held-out dataset to get (latents, gate, truth).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bridge.errors import BridgeError
from bridge.eval.success_stats import binary_metrics

ETAS = (0.1, 0.3, 0.5, 0.7, 0.9)
EPSILONS = (-1.0, -0.5, 0.0, 0.5, 0.75, 1.0)


def _as_truth(truth) -> np.ndarray:
    t = np.asarray(truth).reshape(-1)
    if t.size and not np.isin(t, (0, 1)).all():
        raise BridgeError("router analysis: ground-truth labels must be 0/1 (unknown frames removed first)")
    return t.astype(bool)


def router_metrics(gate, truth, eta: float = 0.5, latents=None, tsne_points: int = 600, seed: int = 0) -> dict:
    """Per-frame gate probabilities vs ground-truth phase at threshold eta, PR curve, t-SNE."""
    gate = np.asarray(gate, dtype=np.float64).reshape(-1)
    truth = _as_truth(truth)
    if gate.shape != truth.shape:
        raise BridgeError(f"router analysis: {gate.size} gate values vs {truth.size} labels")
    out = binary_metrics(gate > eta, truth)
    out["eta"] = float(eta)
    out["positives"] = int(truth.sum())
    out.update(pr_curve(gate, truth))
    if latents is not None:
        out["tsne"] = tsne(latents, truth, gate > eta, max_points=tsne_points, seed=seed)
    return out


def pr_curve(gate, truth, max_points: int = 200) -> dict:
    """Precision-recall curve (subsampled) and average precision; empty when one class is absent."""
    from sklearn.metrics import average_precision_score, precision_recall_curve

    truth = _as_truth(truth)
    if truth.all() or not truth.any():
        return {"pr_curve": {"precision": [], "recall": []}, "average_precision": float("nan")}
    p, r, _ = precision_recall_curve(truth, gate)
    idx = np.unique(np.linspace(0, len(p) - 1, min(len(p), max_points)).round().astype(int))
    return {
        "pr_curve": {"precision": p[idx].round(4).tolist(), "recall": r[idx].round(4).tolist()},
        "average_precision": float(average_precision_score(truth, gate)),
    }


def tsne(latents, truth, pred, max_points: int = 600, seed: int = 0) -> dict:
    """2-D t-SNE (cosine metric) of up to max_points latents: xy, phase, false-positive flags."""
    from sklearn.manifold import TSNE

    z = np.asarray(latents, dtype=np.float32)
    z = z.reshape(len(z), -1)
    truth, pred = _as_truth(truth), np.asarray(pred, dtype=bool).reshape(-1)
    if len(z) != len(truth):
        raise BridgeError(f"router analysis: {len(z)} latents vs {len(truth)} labels")
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(z), size=min(max_points, len(z)), replace=False))
    if len(idx) < 5:
        return {"xy": [], "phase": [], "false_positive": []}
    perplexity = float(min(30.0, max(2.0, (len(idx) - 1) / 3.0)))
    from threadpoolctl import threadpool_limits

    # one thread: on a shared 2-core machine OpenMP threads contend and t-SNE slows down ~50x
    with threadpool_limits(1):
        xy = TSNE(n_components=2, perplexity=perplexity, metric="cosine", init="pca", random_state=seed,
                  max_iter=500).fit_transform(z[idx])
    return {
        "xy": xy.round(3).tolist(),
        "phase": truth[idx].astype(int).tolist(),
        "false_positive": (pred[idx] & ~truth[idx]).astype(int).tolist(),
    }


def eta_sweep(gate, truth, etas: Sequence[float] = ETAS) -> list[dict]:
    """Confusion counts, accuracy, precision and recall at each inference threshold."""
    gate = np.asarray(gate, dtype=np.float64).reshape(-1)
    truth = _as_truth(truth)
    return [{"eta": float(e), **binary_metrics(gate > e, truth)} for e in etas]


def epsilon_sweep(label_fn, base_latents, support_latents, eval_latents, eval_truth,
                  epsilons: Sequence[float] = EPSILONS, features: str = "latent") -> list[dict]:
    """Score the kNN teacher's labels on held-out frames at each bank-filter epsilon.

    ``label_fn(base_bank, support_bank, queries, epsilon) -> (labels (Q,) bool, non_support_bank_size)``
    is the training stage's kNN labeller (so the sweep measures the code that trains the router).
    With an empty non-support bank the labels are ill-defined: the row carries bank size 0 and ``--``.
    """
    truth = _as_truth(eval_truth)
    rows = []
    for eps in epsilons:
        labels, bank = label_fn(base_latents, support_latents, eval_latents, float(eps))
        row = {"epsilon": float(eps), "features": features, "bank_size": int(bank)}
        if bank == 0 or labels is None:
            row.update({"accuracy": None, "precision": None, "recall": None})
        else:
            row.update(binary_metrics(np.asarray(labels, dtype=bool).reshape(-1), truth))
        rows.append(row)
    return rows


def knn_label_fn(k: int = 16, eta_rho: float = 0.0):
    """The stage-3 teacher as a ``label_fn`` for ``epsilon_sweep`` (built on ``bridge.training.knn``).

    Held-out queries are not in either bank, so nothing is excluded as "self"; the base bank is
    filtered exactly as in training (a base latent is kept iff its max cosine to support <= epsilon).
    """
    from bridge.training import knn

    def label(base_bank, support_bank, queries, epsilon):
        zb, zs, zq = knn.normalize_rows(base_bank), knn.normalize_rows(support_bank), knn.normalize_rows(queries)
        keep = knn.knn_topk(zb, zs, k, normalized=True).max <= epsilon
        if not keep.any():
            return None, 0
        zk = zb[np.nonzero(keep)[0]]
        plus = knn.knn_topk(zq, zs, k, normalized=True).mean
        minus = knn.knn_topk(zq, zk, k, normalized=True).mean
        return (plus - minus) > eta_rho, int(keep.sum())

    return label
