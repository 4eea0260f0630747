"""Exact k-nearest-neighbour pseudo-labels for the router (stage 3 of BRIDGE).

The paper labels every latent z by comparing its mean cosine similarity to its k = 16 nearest
neighbours in the support bank B_s (sigma+) and in the filtered base bank B_b (sigma-):
rho(z) = (sigma+ - sigma-) > eta_rho.  Before that, base latents that lie in the
epsilon-neighbourhood of the support bank are dropped.  Definitions used here (docs/training.md):

* cosine similarity of L2-normalised rows, clamped to [-1, 1];
* epsilon filter: a base latent b is *kept* iff max_s cos(b, s) <= epsilon (dropped iff it
  exceeds epsilon).  epsilon = 1.0 therefore keeps every base latent; epsilon <= 0 empties the bank
  whenever each base latent has at least one support latent at a non-negative cosine (what the
  paper's appendix table reports for -1, -0.5, 0); an empty bank is a ConfigError because the
  labels are then undefined;
* self-exclusion is by index: a sample is never its own neighbour, but an identical vector
  stored at another index is a legitimate neighbour;
* a query with fewer than k candidates in a bank averages over the ones there are; with none,
  its sigma is -1 (the lowest cosine);
* sigma- of a support latent and sigma+ of a base latent are taken against the whole other bank.

Speed: the similarity matrix is never materialised, and in fp32 a bank searched against itself
(sigma+ of support latents, sigma- of base latents) computes each block of it once for both of its
row sets.
Queries and bank are processed in chunks whose size is bounded by ``chunk_bytes``; per chunk a
matmul (bf16 on CPUs with AMX, or fp32) is followed by an exact top-k that only sorts the best k'
groups of ``GROUP`` strided columns (the k'-th largest group maximum bounds the k'-th largest
value, so the top-k' values lie in the k' best groups).  With bf16 the k' = k + margin candidates
are re-scored in fp32 and each result carries a certified upper bound (a left-out candidate
scored <= the k'-th bf16 score, so its fp32 score is at most that plus ``BF16_ERROR_BOUND``).
Filter decisions and labels the bounds do not settle are recomputed exactly in fp32 for those
rows, so bf16 labels equal fp32 labels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from bridge.errors import ConfigError
from bridge.precision import resolve as resolve_precision

GROUP = 64  # columns per group in the grouped top-k
_U_BF16 = 2.0**-9  # unit round-off of bfloat16 (round to nearest)
# |s_bf16 - s_fp32| for unit vectors: input rounding (2u + u^2), output rounding (u), fp32
# accumulation over <= 4096 terms.  Measured maximum on random 64-384-d data: ~0.5 of this.
BF16_ERROR_BOUND = 3.0 * _U_BF16 + _U_BF16**2 + 4096 * 2.0**-24


AUTO_BF16_MIN_BANK = 16384




@dataclass
class TopK:
    """Per query: mean and max cosine over its k nearest neighbours in one bank, with bounds.

    fp32 results are exact (``*_upper`` equal the values).  bf16 results are exact lower bounds
    with certified upper bounds: the true value lies in [mean, mean_upper] and [max, max_upper].
    -1 where the bank holds no candidate for the query.
    """

    mean: np.ndarray
    max: np.ndarray
    mean_upper: np.ndarray
    max_upper: np.ndarray

    def refine(self, rows: np.ndarray, exact: TopK) -> None:
        """Replace ``rows`` by the exact values in ``exact`` (computed for those rows only)."""
        for name in ("mean", "max", "mean_upper", "max_upper"):
            getattr(self, name)[rows] = getattr(exact, name[:4] if name.startswith("mean") else "max")


@dataclass
class PseudoLabels:
    """Router targets and what produced them."""

    keep_base: np.ndarray  # (n_base,) bool: base latents outside the epsilon-neighbourhood
    base_labels: np.ndarray  # (n_kept,) bool, rho of the kept base latents
    support_labels: np.ndarray  # (n_support,) bool, rho of the support latents
    base_sigma: tuple[np.ndarray, np.ndarray]  # (sigma+, sigma-) of kept base latents
    support_sigma: tuple[np.ndarray, np.ndarray]  # (sigma+, sigma-) of support latents
    base_max_support_cos: np.ndarray  # (n_base,) max cosine of each base latent to the support bank
    stats: dict = field(default_factory=dict)


def normalize_rows(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """fp32 rows scaled to unit L2 norm (zero rows stay zero)."""
    t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x).float()
    if t.ndim != 2:
        raise ValueError(f"expected a 2-D (n, d) array of features, got shape {tuple(t.shape)}")
    return t / t.norm(dim=1, keepdim=True).clamp_min(1e-12)


def labelling_features(
    latents: np.ndarray, privileged: np.ndarray | None = None, privileged_weight: float = 1.0,
    privileged_stats: tuple[np.ndarray, np.ndarray] | None = None, latent_mean: np.ndarray | None = None,
) -> np.ndarray:
    """Features used only for kNN labelling: the unit latent, optionally with privileged pose.

    ``latent_mean`` (optional, ``KnnConfig.center``) is subtracted first: latents that share a
    large common component all have cosines near 1, which no epsilon can separate.

    The privileged part (pose relative to the episode start) is standardised per dimension with
    ``privileged_stats`` = (mean, std) (computed over both banks by the caller), made unit norm
    and weighted, so cos = (cos_latent + w^2 cos_privileged) / (1 + w^2).
    """
    lat = np.asarray(latents, dtype=np.float32)
    if latent_mean is not None:
        lat = lat - np.asarray(latent_mean, dtype=np.float32)
    z = normalize_rows(lat).numpy()
    if privileged is None:
        return z
    p = np.asarray(privileged, dtype=np.float32)
    if p.shape[0] != z.shape[0]:
        raise ValueError(f"privileged features have {p.shape[0]} rows, latents {z.shape[0]}")
    if privileged_stats is not None:
        mean, std = privileged_stats
        p = (p - mean) / np.maximum(std, 1e-6)
    p = normalize_rows(p).numpy() * float(privileged_weight)
    return np.concatenate([z, p], axis=1) / math.sqrt(1.0 + float(privileged_weight) ** 2)


def _grouped_topk(sims: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact top-k (values, column indices) per row of ``sims`` (rows, cols), sorting little.

    Columns are split into W = cols / GROUP strided groups {j, j + W, j + 2W, ...} (a max over
    axis 1 of a (rows, GROUP, W) view vectorises well).  The k best groups by maximum hold the
    top-k values: every value above the k-th largest group maximum lies in one of them.
    """
    rows, cols = sims.shape
    width = cols // GROUP
    if cols % GROUP or width <= 2 * k:
        return sims.topk(min(k, cols), dim=1)
    g = sims.view(rows, GROUP, width)
    best = g.amax(dim=1).topk(k, dim=1).indices  # (rows, k) group ids
    cand = g.gather(2, best.unsqueeze(1).expand(-1, GROUP, -1)).reshape(rows, GROUP * k)
    vals, pos = cand.topk(k, dim=1)
    cols_idx = (pos // k) * width + best.gather(1, pos % k)
    return vals, cols_idx


def _chunk_sizes(n_query: int, n_bank: int, chunk_bytes: int, elt: int) -> tuple[int, int]:
    q = max(1, min(n_query, 2048))
    b = max(GROUP, (chunk_bytes // (q * elt)) // GROUP * GROUP)
    return q, min(b, -(-n_bank // GROUP) * GROUP)


def _blocks(n_bank: int, bc: int) -> list[tuple[int, int]]:
    """Bank column blocks of width bc (a multiple of GROUP), then a tail narrower than GROUP."""
    main = n_bank - n_bank % GROUP
    out = [(b0, min(main, b0 + bc)) for b0 in range(0, main, bc)]
    if main < n_bank:
        out.append((main, n_bank))
    return out


def _merge(run_v: torch.Tensor, run_i: torch.Tensor, r0: int, r1: int, sims: torch.Tensor, c0: int, k: int) -> None:
    """Fold a block of scores (rows r0:r1, columns from c0) into the running top-k of those rows."""
    v, i = _grouped_topk(sims, min(k, sims.shape[1]))
    v = v.float()
    i = (i + c0).masked_fill(~torch.isfinite(v), -1)
    vals, pos = torch.cat([run_v[r0:r1], v], 1).topk(k, dim=1)
    run_i[r0:r1] = torch.cat([run_i[r0:r1], i], 1).gather(1, pos)
    run_v[r0:r1] = vals


def _scan_chunk(
    q: torch.Tensor, bank: torch.Tensor, k: int, self_index: torch.Tensor | None, bc: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k (scores as fp32, bank indices; -inf / -1 where absent) of a block of queries.

    ``q`` and ``bank`` are already in the matmul dtype.
    """
    nq = q.shape[0]
    run_v = torch.full((nq, k), -math.inf)
    run_i = torch.full((nq, k), -1, dtype=torch.long)
    for b0, b1 in _blocks(bank.shape[0], bc):
        sims = q @ bank[b0:b1].T
        if self_index is not None:
            rows = torch.nonzero((self_index >= b0) & (self_index < b1)).squeeze(1)
            if rows.numel():
                sims[rows, self_index[rows] - b0] = -math.inf
        _merge(run_v, run_i, 0, nq, sims, b0, k)
    return run_v, run_i


def _scan(
    queries: torch.Tensor, bank: torch.Tensor, k: int, self_index: torch.Tensor | None,
    dtype: torch.dtype, chunk_bytes: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k (scores promoted to fp32, bank indices) of every query, chunked."""
    nq, nb = queries.shape[0], bank.shape[0]
    qc, bc = _chunk_sizes(nq, nb, chunk_bytes, torch.finfo(dtype).bits // 8)
    bd = bank.to(dtype)
    out_v = torch.empty((nq, k))
    out_i = torch.empty((nq, k), dtype=torch.long)
    for q0 in range(0, nq, qc):
        q1 = min(nq, q0 + qc)
        si = None if self_index is None else self_index[q0:q1]
        out_v[q0:q1], out_i[q0:q1] = _scan_chunk(queries[q0:q1].to(dtype), bd, k, si, bc)
    return out_v, out_i


def _scan_self(x: torch.Tensor, k: int, dtype: torch.dtype, chunk_bytes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k of every row of ``x`` against ``x`` itself, itself excluded by index, from half the
    similarity matrix: each off-diagonal block X_i X_j^T is computed once and read both ways
    (its rows for block i, its columns for block j), so a bank against itself costs about half
    the matmuls a search of the bank with its own rows as queries does."""
    n = x.shape[0]
    elt = torch.finfo(dtype).bits // 8
    bs = max(GROUP, min(n, int(math.isqrt(max(1, chunk_bytes // elt))) // GROUP * GROUP))
    xd = x.to(dtype)
    run_v = torch.full((n, k), -math.inf)
    run_i = torch.full((n, k), -1, dtype=torch.long)
    starts = list(range(0, n, bs))
    for i0 in starts:
        i1 = min(n, i0 + bs)
        for j0 in (j for j in starts if j >= i0):
            j1 = min(n, j0 + bs)
            sims = xd[i0:i1] @ xd[j0:j1].T
            if i0 == j0:
                sims.fill_diagonal_(-math.inf)
            _merge(run_v, run_i, i0, i1, sims, j0, k)
            if j0 != i0:
                _merge(run_v, run_i, j0, j1, sims.T.contiguous(), i0, k)
    return run_v, run_i


def _summarise(vals: torch.Tensor, k: int, upper: torch.Tensor | None = None) -> TopK:
    """TopK from sorted (descending) exact scores; ``upper`` bounds every score left out."""
    top = vals[:, :k]
    finite = torch.isfinite(top)
    count = finite.sum(1)
    none = torch.full(count.shape, -1.0)

    def mean_of(x):
        total = torch.where(finite, x, torch.zeros_like(x)).sum(1)
        return torch.where(count > 0, total / count.clamp_min(1), none).clamp(-1, 1).numpy().astype(np.float32)

    def max_of(x):
        return torch.where(count > 0, x[:, 0], none).clamp(-1, 1).numpy().astype(np.float32)

    mean, mx = mean_of(top), max_of(top)
    if upper is None:
        return TopK(mean, mx, mean.copy(), mx.copy())
    raised = torch.maximum(top, upper.unsqueeze(1))  # the best the left-out scores could do
    return TopK(mean, mx, mean_of(raised), max_of(raised))


def knn_topk(
    queries: np.ndarray | torch.Tensor, bank: np.ndarray | torch.Tensor, k: int = 16, *,
    self_index: np.ndarray | None = None, precision: str = "auto", margin: int = 8,
    chunk_bytes: int = 256 << 20, normalized: bool = False, symmetric: bool = False,
) -> TopK:
    """Mean and max cosine of each query to its ``k`` nearest rows of ``bank``, chunked.

    ``self_index[i]`` is the bank row that *is* query i (excluded), or -1.  ``precision``:
    ``"fp32"`` (exact) or ``"bf16"`` (matmul in bf16; the best k + margin candidates re-scored
    in fp32; certified bounds for what the left-out candidates could add, see ``TopK``).
    ``symmetric``: the queries are the bank's own rows, each excluded as its own neighbour
    (``self_index`` is ignored): in fp32 half the matmuls (:func:`_scan_self`).
    """
    if precision not in ("auto", "bf16", "fp32", "faiss"):
        raise ConfigError(f"knn precision must be 'auto', 'bf16', 'fp32' or 'faiss', got {precision!r}")
    q = queries if normalized else normalize_rows(queries)
    b = bank if normalized else normalize_rows(bank)
    q, b = torch.as_tensor(q).float(), torch.as_tensor(b).float()
    if q.shape[1] != b.shape[1]:
        raise ValueError(f"queries have {q.shape[1]} features, bank {b.shape[1]}")
    if symmetric and q.shape != b.shape:
        raise ValueError(f"symmetric search: queries {tuple(q.shape)} are not the bank {tuple(b.shape)}")
    si = None if self_index is None else torch.as_tensor(np.asarray(self_index), dtype=torch.long)
    if symmetric:
        si = torch.arange(b.shape[0])
    if b.shape[0] == 0 or q.shape[0] == 0:
        return _summarise(torch.full((q.shape[0], 1), -math.inf), 1)
    auto = precision == "auto"
    if auto and b.shape[0] < AUTO_BF16_MIN_BANK:
        precision = "fp32"  # bf16 pays off only once the matmul outweighs the fp32 re-scoring gather
    if precision != "faiss":
        precision = resolve_precision(precision, b.device, "kNN labelling")
    if auto and precision == "fp32" and faiss_available():
        precision = "faiss"  # exact too, and faster than our fp32 scan where measured (docs/training.md)
    if precision == "faiss":
        return _summarise(_faiss_topk(q, b, k, si), k)
    if precision == "fp32":
        v, _ = _scan_self(b, k, torch.float32, chunk_bytes) if symmetric else _scan(q, b, k, si, torch.float32,
                                                                                   chunk_bytes)
        return _summarise(v, k)
    # bf16 scans the query-by-query way: its matmuls are cheap beside the grouping and re-scoring,
    # and the symmetric scan's transposed blocks cost more than the matmuls it saves there
    exact, upper = _bf16_rescored(q, b, k + margin, si, chunk_bytes)
    return _summarise(exact, k, upper)


def faiss_available() -> bool:
    try:
        import faiss  # noqa: F401
    except ImportError:
        return False
    return True


def _faiss_topk(q: torch.Tensor, b: torch.Tensor, k: int, si: torch.Tensor | None) -> torch.Tensor:
    """Top-k scores (fp32, descending; -inf where absent) by faiss's exact inner-product search, one
    more neighbour asked for where a query's own row must be dropped."""
    try:
        import faiss
    except ImportError:
        raise ConfigError("knn precision 'faiss': faiss is not installed (pip install faiss-cpu, or the "
                          "bridge-policy[faiss] extra)") from None
    faiss.omp_set_num_threads(torch.get_num_threads())
    index = faiss.IndexFlatIP(b.shape[1])
    index.add(np.ascontiguousarray(b.numpy(), dtype=np.float32))
    extra = 0 if si is None else 1
    kk = min(k + extra, b.shape[0])
    sims, ids = index.search(np.ascontiguousarray(q.numpy(), dtype=np.float32), kk)
    sims, ids = torch.from_numpy(sims), torch.from_numpy(ids)
    gone = ids < 0
    if si is not None:
        gone |= ids == si.unsqueeze(1)
    sims = sims.masked_fill(gone, -math.inf).sort(dim=1, descending=True).values
    return sims[:, :k] if sims.shape[1] >= k else torch.cat(
        [sims, torch.full((sims.shape[0], k - sims.shape[1]), -math.inf)], 1)


def _bf16_rescored(q, b, kk, si, chunk_bytes) -> tuple[torch.Tensor, torch.Tensor]:
    """bf16 scan for kk candidates, re-scored in fp32 and sorted; bound on every left-out score.

    A left-out candidate scored <= the kk-th bf16 score c, so its fp32 score is <= c + bound;
    where nothing was left out the bound is -inf.
    """
    kk = min(kk, b.shape[0])
    nq, nb = q.shape[0], b.shape[0]
    qc, bc = _chunk_sizes(nq, nb, chunk_bytes, 2)
    bd = b.to(torch.bfloat16)
    exact = torch.empty((nq, kk))
    upper = torch.empty(nq)
    for q0 in range(0, nq, qc):
        q1 = min(nq, q0 + qc)
        sic = None if si is None else si[q0:q1]
        v16, i16 = _scan_chunk(q[q0:q1].to(torch.bfloat16), bd, kk, sic, bc)
        valid = i16 >= 0
        ex = torch.bmm(b[i16.clamp_min(0)], q[q0:q1].unsqueeze(2)).squeeze(2)
        exact[q0:q1] = ex.masked_fill(~valid, -math.inf).sort(dim=1, descending=True).values
        n_valid = nb - (0 if sic is None else (sic >= 0).long())
        complete = valid.sum(1) >= n_valid
        upper[q0:q1] = torch.where(complete, torch.full_like(v16[:, -1], -math.inf), v16[:, -1] + BF16_ERROR_BOUND)
    return exact, upper


def _settle(low: np.ndarray, high: np.ndarray, threshold: float) -> np.ndarray:
    """Rows whose decision ``value > threshold`` the interval [low, high] does not settle."""
    return np.nonzero((low <= threshold) & (high > threshold))[0]


def pseudo_label(
    base: np.ndarray, support: np.ndarray, *, k: int = 16, epsilon: float = 0.75,
    eta_rho: float = 0.0, precision: str = "auto", chunk_bytes: int = 256 << 20,
) -> PseudoLabels:
    """The paper's kNN pseudo-labels for base and support features (rows = samples)."""
    if k < 1:
        raise ConfigError(f"knn.k must be >= 1, got {k}")
    zb, zs = normalize_rows(base), normalize_rows(support)
    nb, ns = zb.shape[0], zs.shape[0]
    if ns < 2:
        raise ConfigError(f"knn: the support bank needs at least 2 samples, got {ns}")
    kw = dict(precision=precision, chunk_bytes=chunk_bytes, normalized=True)
    exact = dict(kw, precision="fp32")
    refined = 0
    # base -> support: gives both the epsilon filter (max) and sigma+ of base latents
    b_to_s = knn_topk(zb, zs, k, **kw)
    rows = _settle(b_to_s.max, b_to_s.max_upper, epsilon)
    if rows.size:
        b_to_s.refine(rows, knn_topk(zb[torch.as_tensor(rows)], zs, k, **exact))
        refined += rows.size
    keep = b_to_s.max <= epsilon
    kept = np.nonzero(keep)[0]
    if kept.size == 0:
        raise ConfigError(
            f"knn.epsilon={epsilon}: every one of the {nb} base latents lies within the epsilon-neighbourhood "
            "of the support bank, so the non-support bank is empty and kNN labels are undefined (paper: 0.75)")
    zk = zb[torch.as_tensor(kept)]
    s_self, k_self = np.arange(ns), np.arange(kept.size)
    s_to_s = knn_topk(zs, zs, k, symmetric=True, **kw)
    s_to_b = knn_topk(zs, zk, k, **kw)
    b_to_b = knn_topk(zk, zk, k, symmetric=True, **kw)
    b_plus = TopK(*(getattr(b_to_s, n)[kept] for n in ("mean", "max", "mean_upper", "max_upper")))
    # labels the bf16 bounds leave open are recomputed exactly (both banks, those rows only)
    for plus, minus, zq, plus_bank, minus_bank, plus_self, minus_self in (
        (s_to_s, s_to_b, zs, zs, zk, s_self, None),
        (b_plus, b_to_b, zk, zs, zk, None, k_self),
    ):
        rows = _settle(plus.mean - minus.mean_upper, plus.mean_upper - minus.mean, eta_rho)
        if rows.size:
            rt = torch.as_tensor(rows)
            plus_index = None if plus_self is None else plus_self[rows]
            minus_index = None if minus_self is None else minus_self[rows]
            plus.refine(rows, knn_topk(zq[rt], plus_bank, k, self_index=plus_index, **exact))
            minus.refine(rows, knn_topk(zq[rt], minus_bank, k, self_index=minus_index, **exact))
            refined += rows.size
    base_plus, base_minus = b_plus.mean, b_to_b.mean
    sup_plus, sup_minus = s_to_s.mean, s_to_b.mean
    base_labels = (base_plus - base_minus) > eta_rho
    support_labels = (sup_plus - sup_minus) > eta_rho
    n_pos = int(base_labels.sum() + support_labels.sum())
    n_all = int(base_labels.size + support_labels.size)
    stats = {
        "k": k, "epsilon": float(epsilon), "eta_rho": float(eta_rho), "precision": precision,
        "base_bank_before_filter": nb, "base_bank_after_filter": int(kept.size),
        "base_removed_by_filter": int(nb - kept.size), "support_bank": ns,
        "labels_total": n_all, "labels_support": n_pos, "labels_base": n_all - n_pos,
        "support_fraction": n_pos / max(1, n_all),
        "base_latents_labelled_support": int(base_labels.sum()),
        "support_latents_labelled_base": int((~support_labels).sum()),
        "fp32_refined_rows": int(refined),
    }
    return PseudoLabels(keep, base_labels, support_labels, (base_plus, base_minus), (sup_plus, sup_minus),
                        b_to_s.max, stats)


def reference_pseudo_labels(
    base: np.ndarray, support: np.ndarray, *, k: int = 16, epsilon: float = 0.75, eta_rho: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute-force fp64 reference (full similarity matrices): (keep_base, base_labels, support_labels).

    Small banks only; used by the tests and the benchmark's equality check.
    """
    def unit(x):
        x = np.asarray(x, np.float64)
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    def mean_topk(sims):
        out = np.full(sims.shape[0], -1.0)
        for i, row in enumerate(sims):
            row = row[np.isfinite(row)]
            if row.size:
                out[i] = np.sort(row)[::-1][:k].mean()
        return out

    zb, zs = unit(base), unit(support)
    bs = np.clip(zb @ zs.T, -1, 1)
    keep = bs.max(1) <= epsilon
    zk = zb[keep]
    ss = np.clip(zs @ zs.T, -1, 1)
    np.fill_diagonal(ss, -np.inf)
    bb = np.clip(zk @ zk.T, -1, 1)
    np.fill_diagonal(bb, -np.inf)
    base_labels = (mean_topk(bs[keep]) - mean_topk(bb)) > eta_rho
    support_labels = (mean_topk(ss) - mean_topk(np.clip(zs @ zk.T, -1, 1))) > eta_rho
    return keep, base_labels, support_labels
