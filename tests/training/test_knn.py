"""kNN pseudo-labels equal a brute-force fp64 reference: epsilon filter, self-exclusion, both precisions."""

import numpy as np
import pytest
import torch

from bridge.errors import ConfigError
from bridge.training import knn


def _banks(n_base=600, n_support=150, d=24, seed=0):
    """Clustered banks with trajectory-like near duplicates and a support region overlapping the base."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(size=(12, d))
    base = centers[rng.integers(0, 12, n_base)] + 0.6 * rng.normal(size=(n_base, d))
    support = centers[rng.integers(0, 4, n_support)] + 0.6 * rng.normal(size=(n_support, d)) + 0.4
    return base.astype(np.float32), support.astype(np.float32)


@pytest.mark.parametrize("precision", ["bf16", "fp32", "faiss"])
@pytest.mark.parametrize("epsilon", [0.5, 0.75, 0.9, 1.0])
def test_labels_equal_brute_force(precision, epsilon):
    if precision == "faiss":
        pytest.importorskip("faiss")
    base, support = _banks()
    got = knn.pseudo_label(base, support, k=16, epsilon=epsilon, precision=precision, chunk_bytes=64 << 10)
    keep, bl, sl = knn.reference_pseudo_labels(base, support, k=16, epsilon=epsilon)
    assert np.array_equal(got.keep_base, keep)
    assert np.array_equal(got.base_labels, bl)
    assert np.array_equal(got.support_labels, sl)
    # not a trivial problem: the filter bites (except at 1.0) and both labels occur
    assert (keep.sum() < len(keep)) == (epsilon < 1.0)
    assert 0 < bl.sum() + sl.sum() < bl.size + sl.size
    s = got.stats
    assert s["base_bank_before_filter"] == 600 and s["base_bank_after_filter"] == keep.sum()
    assert s["labels_support"] == bl.sum() + sl.sum()


def test_grouped_topk_on_large_chunks_matches_sort():
    """Banks wide enough for the grouped top-k path (> 2*k groups of 64 columns), with dense near-duplicates."""
    rng = np.random.default_rng(1)
    walk = rng.normal(scale=0.05, size=(5000, 16)).cumsum(0) + rng.normal(size=16)
    q = walk[::7][:400].astype(np.float32) + 0.01
    for precision in ("bf16", "fp32"):
        res = knn.knn_topk(q, walk, k=16, precision=precision)
        zq, zb = knn.normalize_rows(q).double(), knn.normalize_rows(walk).double()
        ref = (zq @ zb.T).clamp(-1, 1).topk(16, dim=1).values
        # bf16: certified bounds contain the truth; fp32: exact
        assert np.all(res.mean <= ref.mean(1).numpy() + 1e-5) and np.all(res.mean_upper >= ref.mean(1).numpy() - 1e-5)
        if precision == "fp32":
            np.testing.assert_allclose(res.mean, ref.mean(1).numpy(), atol=1e-5)
            np.testing.assert_allclose(res.max, ref[:, 0].numpy(), atol=1e-5)


def test_self_is_excluded_by_index_not_by_value():
    bank = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.6, 0.8]], np.float32)  # rows 0 and 1 identical
    res = knn.knn_topk(bank, bank, k=1, self_index=np.arange(4), precision="fp32")
    # row 0's nearest other sample is its duplicate (cos 1), never itself
    assert res.max[0] == pytest.approx(1.0) and res.max[1] == pytest.approx(1.0)
    assert res.max[2] == pytest.approx(0.8) and res.max[3] == pytest.approx(0.8)
    # a one-sample bank leaves its own member with no neighbour: sigma = -1
    one = knn.knn_topk(bank[:1], bank[:1], k=4, self_index=np.array([0]), precision="fp32")
    assert one.mean[0] == -1.0


def test_fewer_than_k_neighbours_average_what_is_there():
    bank = np.array([[1.0, 0.0], [0.0, 1.0]], np.float32)
    res = knn.knn_topk(np.array([[1.0, 0.0]], np.float32), bank, k=16, precision="bf16")
    assert res.mean[0] == pytest.approx(0.5)


def test_epsilon_semantics_of_the_appendix_table():
    base, support = _banks()
    assert knn.pseudo_label(base, support, epsilon=1.0).keep_base.all()  # 1.0 keeps every base latent
    # the definition: kept iff the max cosine to the support bank is <= epsilon
    got = knn.pseudo_label(base, support, epsilon=0.0, precision="fp32")
    zb, zs = knn.normalize_rows(base).double(), knn.normalize_rows(support).double()
    assert np.array_equal(got.keep_base, ((zb @ zs.T).max(1).values <= 0).numpy())
    # latents with a common positive component (post-GELU features): epsilon <= 0 empties the bank
    for eps in (0.0, -0.5, -1.0):
        with pytest.raises(ConfigError, match="epsilon"):
            knn.pseudo_label(base + 3.0, support + 3.0, epsilon=eps)


def test_filter_drops_base_latents_near_support():
    support = np.array([[1.0, 0.0, 0.0], [0.9, 0.1, 0.0], [0.95, 0.0, 0.1]], np.float32)
    base = np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.9, 0.3], [0.1, 0.0, 1.0]], np.float32)
    got = knn.pseudo_label(base, support, k=2, epsilon=0.75)
    assert got.keep_base.tolist() == [False, True, True, True]
    assert got.support_labels.all() and not got.base_labels.any()


def test_privileged_features_are_weighted_and_unit_norm():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(10, 8)).astype(np.float32)
    p = rng.normal(size=(10, 9)).astype(np.float32)
    f = knn.labelling_features(z, p, 1.0, (p.mean(0), p.std(0)))
    assert f.shape == (10, 17)
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, rtol=1e-5)
    # cos of the concatenation = mean of the two cosines at weight 1
    zu = z / np.linalg.norm(z, axis=1, keepdims=True)
    ps = (p - p.mean(0)) / p.std(0)
    pu = ps / np.linalg.norm(ps, axis=1, keepdims=True)
    np.testing.assert_allclose(f[0] @ f[1], 0.5 * (zu[0] @ zu[1] + pu[0] @ pu[1]), rtol=1e-4)
    # without privileged features: the unit-normalised latents
    np.testing.assert_allclose(knn.labelling_features(z), zu, rtol=1e-6, atol=1e-7)


def test_bad_precision_is_a_config_error():
    with pytest.raises(ConfigError, match="precision"):
        knn.knn_topk(np.ones((2, 2)), np.ones((2, 2)), precision="fp16")


@pytest.mark.parametrize("precision", ["bf16", "fp32"])
def test_a_bank_against_itself_from_half_the_blocks_equals_the_full_search(precision):
    """The symmetric scan (each off-diagonal block computed once, read both ways) finds what the
    query-by-query search finds, over several blocks and a ragged last one."""
    base, _ = _banks(n_base=700)
    z = knn.normalize_rows(base)
    full = knn.knn_topk(z, z, k=16, self_index=np.arange(700), precision=precision, chunk_bytes=64 << 10,
                        normalized=True)
    half = knn.knn_topk(z, z, k=16, symmetric=True, precision=precision, chunk_bytes=64 << 10, normalized=True)
    np.testing.assert_allclose(half.mean, full.mean, atol=1e-6)
    np.testing.assert_allclose(half.max, full.max, atol=1e-6)
    np.testing.assert_allclose(half.mean_upper, full.mean_upper, atol=1e-6)
    v, i = knn._scan_self(z, 16, torch.float32, 64 << 10)  # 128-row blocks: 6 of them, the last ragged
    assert (i != torch.arange(700)[:, None]).all() and (i >= 0).all()
    ref = (z @ z.T).fill_diagonal_(-np.inf).topk(16, dim=1).values
    torch.testing.assert_close(v, ref, atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="not the bank"):
        knn.knn_topk(z[:5], z, symmetric=True, normalized=True)


def test_auto_takes_faiss_where_the_cpu_has_no_native_bf16(monkeypatch):
    pytest.importorskip("faiss")
    calls = []
    real = knn._faiss_topk
    monkeypatch.setattr(knn, "_faiss_topk", lambda *a: calls.append(1) or real(*a))
    monkeypatch.setattr(knn, "resolve_precision", lambda p, device, what: "fp32")  # an AVX2-only CPU
    base, support = _banks(n_base=300, n_support=80)
    got = knn.pseudo_label(base, support, k=16, epsilon=0.75, precision="auto")
    keep, bl, sl = knn.reference_pseudo_labels(base, support, k=16, epsilon=0.75)
    assert calls and np.array_equal(got.keep_base, keep) and np.array_equal(got.base_labels, bl)
    assert np.array_equal(got.support_labels, sl)
    calls.clear()
    knn.pseudo_label(base, support, k=16, epsilon=0.75, precision="fp32")  # asked for: our own scan
    assert not calls
