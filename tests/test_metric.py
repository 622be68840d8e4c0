"""The learned metric (transforms/metric.py): fitting, embedding, storage, version checks."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from mocap_retrieval.transforms import metric as M
from mocap_retrieval.transforms import metric_file as MF
from mocap_retrieval.transforms.signature import N_FEATURES, Signature

D = M.CANONICAL_PAIRS * M.N_STATS


def synthetic(n_classes=5, per_class=12, n_sources=3, seed=0, source_shift=0.3):
    """Classes differ in a few directions; sources shift every clip along a larger direction
    (what makes the hand-made distance cluster by source)."""
    rng = np.random.default_rng(seed)
    centres = np.zeros((n_classes, D))
    centres[:, :40] = rng.normal(size=(n_classes, 40)) * 3.0
    shifts = rng.normal(size=(n_sources, D)) * source_shift
    x, y, s = [], [], []
    for c in range(n_classes):
        for i in range(per_class):
            src = i % n_sources
            x.append(5.0 + centres[c] + shifts[src] + rng.normal(size=D) * 0.8)
            y.append(f"c{c}")
            s.append(src)
    return np.abs(np.array(x)), np.array(y, dtype=object), np.array(s)


def as_signature(row):
    f = np.zeros((M.CANONICAL_PAIRS, N_FEATURES), np.float32)
    f[:, 1:] = row.reshape(M.CANONICAL_PAIRS, M.N_STATS)
    return Signature(f, np.zeros(0, np.float32), np.zeros((M.CANONICAL_PAIRS, 2), np.int32), (), "canonical", "canonical")


def test_feature_matrix_drops_s_and_checks_shape():
    rng = np.random.default_rng(1)
    f = rng.normal(size=(M.CANONICAL_PAIRS, N_FEATURES)).astype(np.float32)
    x = M.feature_matrix([f])
    assert x.shape == (1, D)
    assert np.array_equal(x[0], f[:, 1:].astype(np.float64).reshape(-1))
    with pytest.raises(ValueError):
        M.feature_matrix([np.zeros((10, N_FEATURES))])


def test_fit_embed_is_deterministic_unit_and_separates_classes():
    x, y, s = synthetic()
    m1 = M.fit_metric(x, y, pca_dims=30, shrinkage=0.1)
    m2 = M.fit_metric(x.copy(), list(y), pca_dims=30, shrinkage=0.1)
    assert m1.checksum() == m2.checksum()
    e = m1.embed_matrix(x)
    assert e.shape == (x.shape[0], 4) and e.dtype == np.float32  # C - 1 directions
    assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    # nearest neighbour (leave-one-out) is of the same class, across sources
    dd = 1 - e.astype(np.float64) @ e.T.astype(np.float64)
    np.fill_diagonal(dd, np.inf)
    assert np.mean(y[np.argmin(dd, axis=1)] == y) > 0.95
    # signatures and raw rows embed the same
    assert np.allclose(m1.embed([as_signature(r) for r in x[:3]]), e[:3], atol=1e-5)
    # packed rows too
    packed = np.concatenate([np.asarray(as_signature(r).features) for r in x[:5]])
    assert np.allclose(m1.embed_packed(packed, chunk=2), e[:5], atol=1e-5)
    assert m1.info["n_classes"] == 5 and m1.info["pca_dims"] == 30


def test_learned_metric_beats_raw_distance_across_sources():
    """The metric removes the source direction the raw (standardised L1) distance is dominated by."""
    x, y, s = synthetic(source_shift=1.5, seed=3)
    train = np.arange(x.shape[0]) % 2 == 0
    m = M.fit_metric(x[train], y[train], pca_dims=40)
    q, k = np.flatnonzero(~train), np.flatnonzero(train)
    e = m.embed_matrix(x)
    learned = m.distances(e[q[0]], e[k])
    z = (x - x[train].mean(0)) / x[train].std(0)

    def acc(dist_fn):
        return np.mean([y[k][np.argmin(dist_fn(i))] == y[i] for i in q])

    raw_acc = acc(lambda i: np.abs(z[k] - z[i]).sum(axis=1))
    learned_acc = acc(lambda i: m.distances(e[i], e[k]))
    assert learned.shape == (k.size,) and np.all(learned >= 0)
    assert learned_acc > raw_acc + 0.1 and learned_acc >= 0.85


def test_small_classes_are_left_out_of_the_fit_but_embedded():
    x, y, _ = synthetic(n_classes=4, per_class=6)
    y = y.copy()
    y[0] = "single"
    y[1] = None
    m = M.fit_metric(x, y, pca_dims=10)
    assert "single" not in m.info["classes"] and m.info["n_clips"] == x.shape[0] - 2
    assert m.embed_matrix(x[:2]).shape == (2, m.dims)
    with pytest.raises(ValueError):
        M.fit_metric(x[:6], ["a"] * 6)


def test_eligibility():
    assert not M.metric_eligible(["a", "a", "b", "b"])[0]
    assert not M.metric_eligible(["a", "b", "c", None, ""])[0]
    ok, why = M.metric_eligible(["a", "a", "b", "b", "c", "c"])
    assert ok and "3 classes" in why


def test_save_load_roundtrip_through_filesystems(tmp_path):
    x, y, _ = synthetic(n_classes=3, per_class=6)
    m = M.fit_metric(x, y, pca_dims=8)
    path = MF.metric_path(str(tmp_path), "g1")
    assert path.endswith("metric-g1.npz")
    MF.save_metric(m, path, generation="g1")
    back = MF.load_metric(path, expect_generation="g1")
    assert back.checksum() == m.checksum()
    assert np.array_equal(back.embed_matrix(x), m.embed_matrix(x))
    assert back.info["classes"] == m.info["classes"]
    with pytest.raises(M.MetricError, match="generation"):
        MF.load_metric(path, expect_generation="g2")


def _rewrite(data: bytes, edit) -> bytes:
    z = np.load(io.BytesIO(data), allow_pickle=False)
    arrays = {k: z[k] for k in z.files if k != "meta"}
    meta = json.loads(str(z["meta"]))
    edit(meta, arrays)
    buf = io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(meta)), **arrays)
    return buf.getvalue()


def test_version_and_checksum_checks():
    x, y, _ = synthetic(n_classes=3, per_class=6)
    data = MF.metric_bytes(M.fit_metric(x, y, pca_dims=8))
    MF.metric_from_bytes(data)  # fine as written

    def fmt(meta, arrays):
        meta["format"] = "mocap-metric/0"

    def sigv(meta, arrays):
        meta["signature_version"] = "mocap-signature/0"

    def tamper(meta, arrays):
        arrays["projection"] = arrays["projection"] * 1.001

    for edit, msg in ((fmt, "format"), (sigv, "re-index"), (tamper, "checksum")):
        with pytest.raises(M.MetricError, match=msg):
            MF.metric_from_bytes(_rewrite(data, edit))
    with pytest.raises(M.MetricError):
        MF.metric_from_bytes(b"not an npz")


def test_noise_covariance_makes_the_metric_ignore_the_degradation_direction():
    """Degraded views that move every clip along one direction: with the noise term the metric
    maps a clip and its degraded view close together (the direction is whitened)."""
    x, y, _ = synthetic(n_classes=4, per_class=10, n_sources=1, seed=5)
    rng = np.random.default_rng(6)
    direction = np.zeros(D)
    direction[:40] = rng.normal(size=40) * 20.0  # inside the class-separating subspace
    degraded = x + rng.uniform(0.5, 1.5, size=(x.shape[0], 1)) * direction
    plain = M.fit_metric(x, y, pca_dims=30)
    robust = M.fit_metric(x, y, pca_dims=30, noise=(x, degraded), noise_weight=1.0)
    assert robust.info["n_noise_pairs"] == x.shape[0] and robust.info["noise_weight"] == 1.0

    def gap(m):
        e, ed = m.embed_matrix(x), m.embed_matrix(degraded)
        return float(np.mean([M.Metric.distances(ed[i], e[i:i + 1])[0] for i in range(x.shape[0])]))

    assert gap(robust) < 0.5 * gap(plain)
    with pytest.raises(ValueError):
        M.fit_metric(x, y, pca_dims=30, noise=(x, degraded[:3]))


def test_query_expansion_pulls_a_displaced_query_to_its_class_and_is_stored():
    """The reference (the labelled fit clips' embeddings) is stored with the metric, expansion
    by k reference clips is e + their mean, renormalised, and it survives storage; k 0 or a
    metric without a reference (a mocap-metric/1 file) leaves the query as it is."""
    x, y, _ = synthetic(n_classes=4, per_class=10, seed=3)
    m = M.fit_metric(x, y, pca_dims=30)
    assert m.reference is not None and m.reference.shape == (x.shape[0], m.dims)
    assert m.info["n_reference"] == x.shape[0]
    np.testing.assert_array_equal(m.reference, m.embed_matrix(x))
    e = m.embed_matrix(x[:1])[0]
    assert m.expand(e, 0) is e
    k = 3
    nn = np.argsort(M.Metric.distances(e, m.reference), kind="stable")[:k]
    want = e.astype(np.float64) + m.reference[nn].astype(np.float64).mean(axis=0)
    got = m.expand(e, k)
    np.testing.assert_allclose(got, want / np.linalg.norm(want), rtol=1e-6)
    assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-6)
    # a query halfway between two classes: expansion moves it towards the nearer class's clips
    c0, c1 = (m.reference[np.asarray(y) == c].mean(axis=0) for c in ("c0", "c1"))
    q = (0.6 * c0 + 0.4 * c1).astype(np.float32)
    q /= np.linalg.norm(q)
    own = m.reference[np.asarray(y) == "c0"]
    assert M.Metric.distances(m.expand(q, 5), own).mean() < M.Metric.distances(q, own).mean()
    back = MF.metric_from_bytes(MF.metric_bytes(m))
    np.testing.assert_array_equal(back.reference, m.reference)
    assert back.checksum() == m.checksum()
    np.testing.assert_array_equal(back.expand(e, k), got)


def test_an_expanded_query_is_computed_once_per_metric():
    """Every shard a worker scores expands the same video query: the metric remembers the
    expansion (same values, read-only), per k and per query."""
    x, y, _ = synthetic(n_classes=4, per_class=10, seed=3)
    m = M.fit_metric(x, y, pca_dims=30)
    e = m.embed_matrix(x[:1])[0]
    first = m.expand(e, 3)
    assert m.expand(e.copy(), 3) is first and not first.flags.writeable
    assert m.expand(e, 5) is not first
    np.testing.assert_array_equal(MF.metric_from_bytes(MF.metric_bytes(m)).expand(e, 3), first)


def test_a_version_1_metric_file_without_reference_still_reads():
    x, y, _ = synthetic(n_classes=3, per_class=6)
    m = M.fit_metric(x, y, pca_dims=8)
    old = M.Metric(m.mean, m.std, m.projection, m.center, transform=m.transform, info=m.info)  # no reference

    def v1(meta, arrays):
        meta["format"] = "mocap-metric/1"

    back = MF.metric_from_bytes(_rewrite(MF.metric_bytes(old), v1))
    assert back.reference is None and back.checksum() == old.checksum()
    e = back.embed_matrix(x[:1])[0]
    assert back.expand(e, 10) is e
    with pytest.raises(M.MetricError, match="reference"):
        M.Metric(m.mean, m.std, m.projection, m.center, reference=np.zeros((3, m.dims + 1)))
