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


def run_one(method: str, args) -> tuple[float, tuple[np.ndarray, ...], dict]:
    """Time one method in this process (the parent runs each in a fresh process: no shared thread pools)."""
    import torch

    torch.set_num_threads(args.threads)
    base, support = synthetic_banks(args.n_base, args.n_support, args.dim)
    stats: dict = {}
    if method.startswith("ours"):
        from bridge.training.knn import pseudo_label

        t0 = time.perf_counter()
        r = pseudo_label(base, support, k=args.k, epsilon=args.epsilon, precision=method.split("-")[1])
        dt = time.perf_counter() - t0
        return dt, (r.keep_base, r.base_labels, r.support_labels), r.stats
    search = {"faiss": faiss_search, "sklearn": sklearn_search}[method]
    if method == "faiss":
        import faiss

        faiss.omp_set_num_threads(args.threads)
    t0 = time.perf_counter()
    out = labels_from_search(search, base, support, args.k, args.epsilon, 0.0)
    return time.perf_counter() - t0, out, stats


def main() -> None:
    import json
    import subprocess
    import sys
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n-base", type=int, default=100_000)
    ap.add_argument("--n-support", type=int, default=20_000)
    ap.add_argument("--dim", type=int, default=384)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--epsilon", type=float, default=0.75)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--methods", nargs="*", default=["ours-bf16", "ours-fp32", "faiss", "sklearn"])
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    ap.add_argument("--_out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        dt, labels, stats = run_one(args._child, args)
        np.savez(args._out, *labels)
        print(json.dumps({"time": dt, "stats": stats}))
        return

    from bridge.precision import cpu_model, native_bf16
    from bridge.training.knn import faiss_available

    auto = "bf16" if native_bf16() else "faiss" if faiss_available() else "fp32"
    print(f"cpu: {cpu_model()}; native bf16: {native_bf16()}; precision auto on banks of >= 16384: {auto}")
    print(f"banks: base ({args.n_base}, {args.dim}), support ({args.n_support}, {args.dim}), k={args.k}, "
          f"epsilon={args.epsilon}, threads={args.threads}, load avg {os.getloadavg()[0]:.2f}; "
          "each method in its own process")
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for m in args.methods:
            out = os.path.join(tmp, f"{m}.npz")
            cmd = [sys.executable, __file__, "--_child", m, "--_out", out, "--n-base", str(args.n_base),
                   "--n-support", str(args.n_support), "--dim", str(args.dim), "--k", str(args.k),
                   "--epsilon", str(args.epsilon), "--threads", str(args.threads)]
            p = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if p.returncode != 0:
                print(f"  {m:10s} failed: {p.stderr.strip().splitlines()[-1] if p.stderr.strip() else p.returncode}")
                continue
            info = json.loads(p.stdout.strip().splitlines()[-1])
            z = np.load(out)
            results[m] = (info["time"], tuple(z[f"arr_{i}"] for i in range(3)))
            print(f"  {m:10s} {info['time']:8.2f} s  {info['stats'] or ''}", flush=True)

    ref_name = "ours-bf16" if "ours-bf16" in results else next(iter(results))
    t_ref, ref = results[ref_name]
    print(f"\n{'method':10s} {'time s':>8s} {'x ' + ref_name:>15s}  labels identical to {ref_name}")
    for name, (t, out) in results.items():
        same = all(np.array_equal(a, b) for a, b in zip(out, ref))
        print(f"{name:10s} {t:8.2f} {t / t_ref:15.2f}  {same}")
    for ours in ("ours-auto", "ours-bf16"):
        if "faiss" in results and ours in results:
            print(f"\n{ours} is {results['faiss'][0] / results[ours][0]:.2f}x as fast as faiss IndexFlatIP")


if __name__ == "__main__":
    main()
