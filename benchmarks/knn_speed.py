"""kNN pseudo-labelling speed: bridge.training.knn (bf16 / fp32) vs faiss IndexFlatIP vs scikit-learn.

All methods compute the same thing: the paper's epsilon filter and rho labels (k = 16, cosine,
self excluded) for a base bank and a support bank of 384-d latents, and the labels are checked to
be identical.  Run:  python benchmarks/knn_speed.py [--n-base 100000 --n-support 20000 --threads 2]
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np


def synthetic_banks(n_base: int, n_support: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Trajectory-like latents: episodes of 200 frames as smooth random walks (adjacent frames
    are near duplicates, as real policy latents are), and support segments that re-visit the last
    third of base episodes with a shifted offset, so the banks overlap near the contact phase."""
    rng = np.random.default_rng(seed)
    n_ep = -(-n_base // 200)
    walks = rng.normal(scale=0.08, size=(n_ep, 200, d)).cumsum(1) + rng.normal(size=(n_ep, 1, d))
    base = walks.reshape(-1, d)[:n_base] + 0.05 * rng.normal(size=(n_base, d)) + 0.3
    shift = rng.normal(size=d)
    n_seg = -(-n_support // 60)
    src = walks[rng.integers(0, n_ep, n_seg), 140:200]  # (n_seg, 60, d)
    support = src + 0.6 * shift * rng.uniform(0.2, 1.0, size=(n_seg, 1, 1)) + 0.05 * rng.normal(size=src.shape)
    support = support.reshape(-1, d)[:n_support] + 0.3
    return base.astype(np.float32), support.astype(np.float32)


def labels_from_search(search, base, support, k, epsilon, eta):
    """The pseudo-label recipe on top of any exact inner-product search(queries, bank, k) -> (sims, ids)."""
    def unit(x):
        return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)

    def mean_excluding_self(sims, ids, self_ids):
        keep = ids != self_ids[:, None]
        # drop exactly one self hit per row (the rest of the k+1 list are real neighbours)
        out = np.empty(sims.shape[0], np.float32)
        for r in range(sims.shape[0]):
            out[r] = sims[r][keep[r]][:k].mean()
        return out

    zb, zs = unit(base), unit(support)
    sims, _ = search(zb, zs, k)
    sims = np.clip(sims, -1, 1)
    keep = sims[:, 0] <= epsilon
    zk = zb[keep]
    base_plus = sims[keep].mean(1)
    s_ss, i_ss = search(zs, zs, k + 1)
    sup_plus = mean_excluding_self(np.clip(s_ss, -1, 1), i_ss, np.arange(len(zs)))
    s_sb, _ = search(zs, zk, k)
    sup_minus = np.clip(s_sb, -1, 1).mean(1)
    s_bb, i_bb = search(zk, zk, k + 1)
    base_minus = mean_excluding_self(np.clip(s_bb, -1, 1), i_bb, np.arange(len(zk)))
    return keep, (base_plus - base_minus) > eta, (sup_plus - sup_minus) > eta


def faiss_search(q, b, k):
    import faiss

    index = faiss.IndexFlatIP(b.shape[1])
    index.add(b)
    return index.search(q, k)


def sklearn_search(q, b, k):
    from sklearn.neighbors import NearestNeighbors

    nn = NearestNeighbors(n_neighbors=k, algorithm="brute", metric="cosine").fit(b)
    dist, ids = nn.kneighbors(q)
    return (1.0 - dist).astype(np.float32), ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n-base", type=int, default=100_000)
    ap.add_argument("--n-support", type=int, default=20_000)
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--epsilon", type=float, default=0.75)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--skip", nargs="*", default=[], help="methods to skip: fp32 faiss sklearn")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    try:
        import faiss

        faiss.omp_set_num_threads(args.threads)
    except ImportError:
        args.skip.append("faiss")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    from bridge.training.knn import pseudo_label

    base, support = synthetic_banks(args.n_base, args.n_support, args.dim)
    print(f"banks: base {base.shape}, support {support.shape}, k={args.k}, epsilon={args.epsilon}, "
          f"threads={args.threads}, load avg {os.getloadavg()[0]:.2f}")

    results = {}

    def run(name, fn):
        t0 = time.perf_counter()
        out = fn()
        results[name] = (time.perf_counter() - t0, out)
        print(f"  {name:10s} {results[name][0]:8.2f} s", flush=True)

    def ours(precision):
        r = pseudo_label(base, support, k=args.k, epsilon=args.epsilon, precision=precision)
        print(f"    stats: {r.stats}")
        return r.keep_base, r.base_labels, r.support_labels

    run("ours-bf16", lambda: ours("bf16"))
    if "fp32" not in args.skip:
        run("ours-fp32", lambda: ours("fp32"))
    if "faiss" not in args.skip:
        run("faiss", lambda: labels_from_search(faiss_search, base, support, args.k, args.epsilon, 0.0))
    if "sklearn" not in args.skip:
        run("sklearn", lambda: labels_from_search(sklearn_search, base, support, args.k, args.epsilon, 0.0))

    t_ref, ref = results["ours-bf16"]
    print(f"\n{'method':10s} {'time s':>8s} {'x vs ours-bf16':>15s}  labels identical to ours-bf16")
    for name, (t, out) in results.items():
        same = all(np.array_equal(a, b) for a, b in zip(out, ref))
        print(f"{name:10s} {t:8.2f} {t / t_ref:15.2f}  {same}")
    if "faiss" in results:
        print(f"\nours-bf16 is {results['faiss'][0] / t_ref:.2f}x faster than faiss IndexFlatIP")


if __name__ == "__main__":
    main()
