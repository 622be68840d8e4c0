"""Signature distance: the batched implementation against an obviously-correct loop version."""

import json

import numpy as np
import pytest

from mocap_retrieval.transforms.distance import (
    HISTOGRAM_MIN_INTERSECTION,
    PackedSignatures,
    distances,
    feature_distances,
    feature_scale,
    histogram_distance,
    signature_distance,
    top_k,
)
from mocap_retrieval.transforms.normalization import fit_normalization, load_normalization, save_normalization
from mocap_retrieval.transforms.retrieval import (
    DEFAULT_WEIGHTS,
    PAPER_WEIGHTS,
    RETRIEVAL_CONFIGS,
    RetrievalIndex,
    clip_distances,
    pack_rows,
    rank,
)
from mocap_retrieval.transforms.signature import N_FEATURES, SIGNATURE_FORMAT_VERSION, Signature


# ---------------------------------------------------------------- naive reference (README, The method 3)


def naive_distance(q, k, weights, scale, window=7, histogram=True, registration=True):
    """Python loops straight from the formula; float64."""
    W = np.asarray(weights, dtype=np.float64)
    sig = np.asarray(scale, dtype=np.float64)
    F = np.asarray(q.features, dtype=np.float64)
    G = np.asarray(k.features, dtype=np.float64)
    P, Pk = F.shape[0], G.shape[0]

    def cost(a, b):  # registration cost, features 2..22 (index 1..21)
        return sum(W[l] * abs(a[l] / sig[l] - b[l] / sig[l]) for l in range(1, N_FEATURES))

    def register(A, B):
        c = []
        for i in range(A.shape[0]):
            gaps = [abs(B[j, 0] - A[i, 0]) for j in range(B.shape[0])]
            first = int(np.argmin(gaps))  # lowest of the equally close rows
            run_b = [j for j in range(B.shape[0]) if B[j, 0] == B[first, 0]]  # its run of equal s
            run_a = [k for k in range(A.shape[0]) if A[k, 0] == A[i, 0]]  # row i's own run
            pos = run_a.index(i)
            ji = run_b[int(np.floor((pos + 0.5) * len(run_b) / len(run_a)))]  # same relative position
            lo, hi = max(ji - window, 0), min(ji + window, B.shape[0] - 1)
            best, arg = np.inf, None
            for j in range(lo, hi + 1):
                cj = cost(A[i], B[j])
                if cj < best:  # strict: lowest index on ties
                    best, arg = cj, j
            c.append(arg)
        return c

    if registration:
        c, cp = register(F, G), register(G, F)
    else:
        assert P == Pk
        c, cp = list(range(P)), list(range(P))
    D = 0.0
    if histogram:
        hq = [float(x) / sum(map(float, q.histogram)) for x in q.histogram]  # renormalised to sum 1
        hk = [float(x) / sum(map(float, k.histogram)) for x in k.histogram]
        inter = sum(min(a, b) for a, b in zip(hq, hk))
        D += W[0] * max(1.0 / max(inter, HISTOGRAM_MIN_INTERSECTION) - 1.0, 0.0)  # >= 0 despite float32 sums
    for l in range(1, N_FEATURES):
        t1 = sum(abs(F[i, l] / sig[l] - G[c[i], l] / sig[l]) for i in range(P)) / P
        t2 = sum(abs(G[j, l] / sig[l] - F[cp[j], l] / sig[l]) for j in range(Pk)) / Pk
        D += W[l] * (t1 + t2)
    return D


def random_signature(rng, rows, bins=20, layout="registered", dup_s=False):
    f = rng.normal(size=(rows, N_FEATURES)) * rng.uniform(0.1, 5.0, size=N_FEATURES)
    s = rng.uniform(0, 1, size=rows)
    if dup_s:  # runs of equal s, as the MST weight floor produces
        s = np.round(s * 5) / 5
    f[:, 0] = np.sort(s) if layout == "registered" else s
    h = rng.uniform(0, 1, size=bins) * (rng.uniform(size=bins) < 0.6)
    h = h / max(h.sum(), 1e-9)
    return Signature(f.astype(np.float32), h.astype(np.float32), np.zeros((rows, 2), np.int32), (), "test", layout)


def rand_weights(rng):
    w = rng.choice([0.0, 0.25, 1.0, 2.0], size=N_FEATURES)
    w[1] = 1.0  # at least one active feature
    return w


# ---------------------------------------------------------------- tests


@pytest.mark.parametrize("seed", range(4))
def test_batched_matches_naive_registered(seed):
    rng = np.random.default_rng(seed)
    q = random_signature(rng, int(rng.integers(3, 30)), dup_s=seed % 2 == 1)
    clips = [random_signature(rng, int(r), dup_s=seed % 2 == 1) for r in rng.integers(1, 30, size=9)]
    w, scale = rand_weights(rng), rng.uniform(0.5, 3.0, size=N_FEATURES)
    window = [7, 0, 2, 40][seed]
    fast = distances(q, PackedSignatures.from_signatures(clips), weights=w, scale=scale, window=window)
    ref = [naive_distance(q, k, w, scale, window) for k in clips]
    np.testing.assert_allclose(fast, ref, rtol=1e-6, atol=1e-9)
    # the single-pair form agrees too
    assert abs(signature_distance(q, clips[0], weights=w, scale=scale, window=window) - ref[0]) <= 1e-6 * max(1, ref[0])


def test_float32_precision_close():
    rng = np.random.default_rng(9)
    q = random_signature(rng, 25)
    clips = [random_signature(rng, int(r)) for r in rng.integers(1, 40, size=8)]
    w, scale = rand_weights(rng), rng.uniform(0.5, 3.0, size=N_FEATURES)
    packed = PackedSignatures.from_signatures(clips)
    d64 = distances(q, packed, weights=w, scale=scale)
    d32 = distances(q, packed, weights=w, scale=scale, precision="float32")
    np.testing.assert_allclose(d32, d64, rtol=1e-5)
    with pytest.raises(ValueError):
        distances(q, packed, precision="float16")


def test_batched_matches_naive_canonical():
    rng = np.random.default_rng(7)
    q = random_signature(rng, 120, layout="canonical")
    clips = [random_signature(rng, 120, layout="canonical") for _ in range(6)]
    w, scale = np.asarray(DEFAULT_WEIGHTS), rng.uniform(0.5, 3.0, size=N_FEATURES)
    fast = distances(q, PackedSignatures.from_signatures(clips), weights=w, scale=scale, histogram=False,
                     registration=False)
    ref = [naive_distance(q, k, w, scale, histogram=False, registration=False) for k in clips]
    np.testing.assert_allclose(fast, ref, rtol=1e-6)
    # closed form of FINDINGS step 5
    k = clips[2]
    direct = sum(w[l] * (2 / 120) * np.abs(q.features[:, l].astype(float) - k.features[:, l]).sum() / scale[l]
                 for l in range(1, 22))
    assert fast[2] == pytest.approx(direct, rel=1e-6)


def test_feature_split_sums_to_distance():
    rng = np.random.default_rng(3)
    q = random_signature(rng, 15)
    clips = [random_signature(rng, int(r)) for r in (4, 15, 22, 1)]
    packed = PackedSignatures.from_signatures(clips)
    w, scale = rand_weights(rng), rng.uniform(0.5, 2.0, size=N_FEATURES)
    F = feature_distances(q, packed, weights=w, scale=scale)
    assert F.shape == (4, N_FEATURES)
    np.testing.assert_allclose(F @ w, distances(q, packed, weights=w, scale=scale), rtol=1e-9)
    # the naive per-feature split of one clip (weights only on feature 3 -> D == W3 * D_F(3) only
    # if registration is unchanged, so check the histogram column instead, which is exact)
    assert F[1, 0] == pytest.approx(histogram_distance(q.histogram, clips[1].histogram))


def test_symmetry_and_self_distance_zero():
    rng = np.random.default_rng(11)
    w, scale = rand_weights(rng), rng.uniform(0.5, 2.0, size=N_FEATURES)
    for _ in range(5):
        a, b = random_signature(rng, int(rng.integers(2, 40))), random_signature(rng, int(rng.integers(2, 40)))
        dab = signature_distance(a, b, weights=w, scale=scale)
        dba = signature_distance(b, a, weights=w, scale=scale)
        assert dab == pytest.approx(dba, rel=1e-9)
        assert dab > 0
        assert signature_distance(a, a, weights=w, scale=scale) == pytest.approx(0.0, abs=1e-12)
    c = random_signature(rng, 120, layout="canonical")
    assert signature_distance(c, c, weights=w, histogram=False, registration=False) == 0.0
    # long runs of equal s (longer than the window): still D(S, S) = 0 (tie rule of j_i)
    d = random_signature(rng, 60, dup_s=True)
    assert np.unique(d.s, return_counts=True)[1].max() > 2 * 2 + 1
    assert signature_distance(d, d, weights=w, scale=scale, window=2) == pytest.approx(0.0, abs=1e-12)


def test_histogram_term():
    h = np.array([0.5, 0.5, 0.0])
    assert histogram_distance(h, h) == pytest.approx(0.0)
    # intersection 0.5 -> 1/0.5 - 1 = 1
    assert histogram_distance(h, np.array([0.0, 0.5, 0.5])) == pytest.approx(1.0)
    # disjoint -> capped
    assert histogram_distance(h, np.array([0.0, 0.0, 1.0])) == pytest.approx(1 / HISTOGRAM_MIN_INTERSECTION - 1)


def test_ties_lowest_row_and_top_k():
    rng = np.random.default_rng(5)
    base = random_signature(rng, 10)
    clips = [base, base, random_signature(rng, 10), base]
    packed = PackedSignatures.from_signatures(clips)
    idx, d = top_k(base, packed, 3)
    assert idx.tolist() == [0, 1, 3] and np.allclose(d, 0)
    idx_all, _ = top_k(base, packed, 10)
    assert idx_all.tolist() == [0, 1, 3, 2]
    # all-zero kinematic weights: every registration cost ties, c(i) is the window's first row;
    # the distance is then the histogram term only
    w = np.zeros(N_FEATURES); w[0] = 1
    np.testing.assert_allclose(distances(base, packed, weights=w),
                               [naive_distance(base, k, w, np.ones(22)) for k in clips], atol=1e-12)


def test_validation():
    rng = np.random.default_rng(0)
    a = random_signature(rng, 5)
    bad = Signature(a.features[::-1].copy(), a.histogram, a.pairs, (), "x", "registered")
    with pytest.raises(ValueError):
        PackedSignatures.from_signatures([bad])
    with pytest.raises(ValueError):
        signature_distance(a, a, weights=-np.ones(22))
    c = random_signature(rng, 120, layout="canonical")
    with pytest.raises(ValueError):
        PackedSignatures.from_signatures([a, c])
    with pytest.raises(ValueError):
        distances(random_signature(rng, 100, layout="canonical"), PackedSignatures.from_signatures([c]),
                  registration=False)


def test_tiny_s_inversions_tolerated():
    # the signature sorts by s rounded to 1e-9; stored float32 s may then invert by ~1e-9
    rng = np.random.default_rng(8)
    a = random_signature(rng, 12)
    f = a.features.copy()
    f[5, 0], f[6, 0] = np.float32(0.3000001), np.float32(0.3)
    f[7:, 0] = np.maximum(f[7:, 0], 0.31)
    f[:5, 0] = np.minimum(f[:5, 0], 0.29)
    b = Signature(f, a.histogram, a.pairs, (), "t", "registered")
    assert signature_distance(b, b) == pytest.approx(0.0, abs=1e-12)
    assert np.isfinite(signature_distance(b, a))
    assert b.features[5, 0] > b.features[6, 0]  # the caller's signature is not modified


def test_feature_scale_std_and_floor():
    rng = np.random.default_rng(1)
    sigs = [random_signature(rng, 7) for _ in range(3)]
    sigs[1].features[:, 5] = sigs[0].features[:, 5] = sigs[2].features[:, 5] = 2.5  # constant feature
    s = feature_scale(sigs)
    allf = np.concatenate([x.features for x in sigs]).astype(np.float64)
    assert s[5] == 1.0
    assert s[3] == pytest.approx(allf[:, 3].std())
    assert np.allclose(feature_scale(PackedSignatures.from_signatures(sigs)), s)


def _row(i, rng, canonical=True, generic=True, paper=True):
    row = {"clip_id": f"clip-{i}", "signature_version": SIGNATURE_FORMAT_VERSION}
    for cfg, ok, layout, rows in (("paper", paper, "registered", int(rng.integers(10, 40))),
                                  ("generic", generic, "registered", int(rng.integers(10, 40))),
                                  ("canonical", canonical, "canonical", 120)):
        if ok:
            s = random_signature(rng, rows, layout=layout)
            row.update({f"{cfg}_rows": rows, f"{cfg}_features": s.features.reshape(-1).tolist(),
                        f"{cfg}_histogram": s.histogram.tolist(), f"{cfg}_error": None})
        else:
            row.update({f"{cfg}_rows": None, f"{cfg}_features": None, f"{cfg}_histogram": None,
                        f"{cfg}_error": "unsupported_format: test"})
    return row


def test_pack_rows_and_default_rank_with_fallback(tmp_path):
    rng = np.random.default_rng(2)
    rows = [_row(i, rng, canonical=(i % 3 != 0)) for i in range(12)]
    packed, kept = pack_rows(rows, "canonical")
    assert kept.tolist() == [i for i in range(12) if i % 3 != 0] and packed.n == 8
    index = RetrievalIndex.from_rows(rows)
    norm = fit_normalization(index, max_calibration_clips=6)
    cal = norm["calibration"]["default"]
    assert cal["n_pairs"] == 15 and cal["factor"] > 0
    path = tmp_path / "normalization.json"
    save_normalization(str(path), norm)
    loaded = load_normalization(str(path))
    assert loaded["signature_version"] == SIGNATURE_FORMAT_VERSION and "mocap_retrieval_version" in loaded
    index = RetrievalIndex.from_rows(rows, normalization=loaded)
    f = cal["factor"]
    from mocap_retrieval.transforms.rows import signature_from_row

    q = {c: signature_from_row(rows[4], c) for c in ("paper", "generic", "canonical")}
    order, d = rank(q, index, "default")
    assert order[0] == 4 and d[0] == 0.0 and sorted(order.tolist()) == list(range(12))
    full = clip_distances(q, index, "default")
    cfg = RETRIEVAL_CONFIGS["default"]
    for i in range(12):
        kc = signature_from_row(rows[i], "canonical")
        if kc is not None:
            ref = naive_distance(q["canonical"], kc, cfg.weights, index.scales["canonical"], histogram=False,
                                 registration=False)
        else:
            ref = f * naive_distance(q["generic"], signature_from_row(rows[i], "generic"), cfg.fallback_weights,
                                     index.scales["generic"], window=7, histogram=False)
        assert full[i] == pytest.approx(ref, rel=1e-6)
    # a query without canonical signature: generic everywhere
    q2 = {"generic": q["generic"], "canonical": None}
    d2 = clip_distances(q2, index, "default")
    assert d2[4] == 0.0 and np.isfinite(d2).all()
    # paper config: histogram + registration with all weights 1
    op, dp = rank(q, index, "paper", k=3)
    assert op[0] == 4 and len(op) == 3 and np.all(np.diff(dp) >= 0)
    json.dumps(RETRIEVAL_CONFIGS["default"].to_dict())


def test_rank_missing_signature_is_inf():
    rng = np.random.default_rng(4)
    rows = [_row(i, rng, canonical=(i != 1), generic=(i != 1)) for i in range(4)]
    index = RetrievalIndex.from_rows(rows)
    from mocap_retrieval.transforms.rows import signature_from_row

    q = {"canonical": signature_from_row(rows[0], "canonical"), "generic": None}
    order, d = rank(q, index, "default")
    assert order[-1] == 1 and np.isinf(d[-1])


# ---------------------------------------------------------------- weight fitting (weights.py)


def _class_signatures(rng, layout, n_per=6, classes=3, groups=3):
    """Class signal only in feature 7 (d_mean slot), noise elsewhere; one performer offset."""
    sigs, labels, grp = [], [], []
    for c in range(classes):
        for k in range(n_per):
            rows = 120 if layout == "canonical" else int(rng.integers(10, 20))
            s = random_signature(rng, rows, layout=layout)
            s.features[:, 7] = c * 3.0 + rng.normal(size=rows) * 0.3
            s.features[:, 8] = rng.normal(size=rows) * 50  # loud noise feature
            sigs.append(s)
            labels.append(f"c{c}")
            grp.append(f"p{k % groups}")
    return sigs, labels, grp


def test_fit_weights_canonical_exact_and_deterministic():
    from mocap_retrieval.transforms.metrics import mean_ap_matrix
    from mocap_retrieval.transforms.weights import feature_distance_matrix, fit_weights, logo_objective

    rng = np.random.default_rng(0)
    sigs, labels, groups = _class_signatures(rng, "canonical")
    cfg = RETRIEVAL_CONFIGS["default"]
    res = fit_weights(sigs, labels, groups, cfg, grid=(0, 1, 4), rounds=2)
    res2 = fit_weights(sigs, labels, groups, cfg, grid=(0, 1, 4), rounds=2)
    assert res["weights"] == res2["weights"] and res["trace"] == res2["trace"]
    assert res["objective"] >= res["initial_objective"]
    w = np.asarray(res["weights"])
    assert w[7] == 4 and w[0] == 0 and res["objective"] > res["initial_objective"]
    json.dumps(res)
    # the plane objective equals direct distances with per-fold std scale (exact for canonical)
    planes = feature_distance_matrix(sigs, cfg, weights=w)
    obj = logo_objective(planes, labels, groups, sigs, w)
    aps, labs = [], []
    for g in sorted(set(groups)):
        q = [i for i in range(len(sigs)) if groups[i] == g]
        idx = [i for i in range(len(sigs)) if groups[i] != g]
        packed = PackedSignatures.from_signatures([sigs[i] for i in idx])
        sc = feature_scale(packed)
        d = np.stack([distances(sigs[i], packed, weights=w, scale=sc, histogram=False, registration=False)
                      for i in q])
        rel = np.array([[labels[i] == labels[j] for j in idx] for i in q])
        aps += mean_ap_matrix(d, rel).tolist()
        labs += [labels[i] for i in q]
    per = {c: np.mean([a for a, l in zip(aps, labs) if l == c]) for c in set(labs)}
    assert obj == pytest.approx(np.mean(list(per.values())), abs=1e-6)
    assert res["objective"] == pytest.approx(obj, abs=1e-6)


def test_fit_weights_registered_runs():
    from mocap_retrieval.transforms.weights import fit_weights

    rng = np.random.default_rng(1)
    sigs, labels, groups = _class_signatures(rng, "registered", n_per=4, classes=2, groups=2)
    res = fit_weights(sigs, labels, groups, "paper", grid=(0, 1), rounds=1)
    assert res["registration_fixed"] and len(res["weights"]) == 22
    assert res["objective"] >= res["initial_objective"]


# ---------------------------------------------------------------- mirror-invariant canonical matching

_DEEPMIMIC_NAMES = ("root", "chest", "neck", "head",
                    "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
                    "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle")  # fmt: skip


def _synthetic_motion(rng, frames=90):
    from mocap_retrieval.transforms.motion import Motion

    t = np.arange(frames)[:, None, None] / 30.0
    base = rng.normal(size=(1, 16, 3)) * 0.4
    amp, freq, phase = rng.normal(size=(1, 16, 3)) * 0.2, rng.uniform(0.3, 2.0, (1, 16, 3)), rng.uniform(0, 6, (1, 16, 3))
    pos = (base + amp * np.sin(2 * np.pi * freq * t + phase)).astype(np.float32)
    return Motion(positions=pos, fps=30.0, joint_names=_DEEPMIMIC_NAMES, root=0)


def _mirrored_motion(m):
    from dataclasses import replace as dc_replace

    from mocap_retrieval.transforms.mirror import _mirror_name

    perm = [m.joint_names.index(_mirror_name(n)) for n in m.joint_names]
    pos = np.array(m.positions)
    pos[..., 0] *= -1  # reflection x -> -x, then left and right exchanged
    return dc_replace(m, positions=pos[:, perm, :])


def test_mirror_permutation_is_the_signature_of_the_mirrored_clip():
    from mocap_retrieval.transforms.canonical import CANONICAL_POINTS
    from mocap_retrieval.transforms.mirror import mirror_permutation
    from mocap_retrieval.transforms.signature import compute_signature

    m = _synthetic_motion(np.random.default_rng(3))
    a, b = compute_signature(m, "canonical"), compute_signature(_mirrored_motion(m), "canonical")
    perm = mirror_permutation(a)
    assert perm is not None and sorted(perm.tolist()) == list(range(120))
    assert np.array_equal(perm[perm], np.arange(120))  # an involution
    np.testing.assert_allclose(a.features[perm][:, 1:], b.features[:, 1:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.features[perm][:, 0], b.features[:, 0], atol=1e-6)
    # a stored row (no names, no pairs) gets the same permutation from the 120-row layout
    bare = Signature(a.features, a.histogram, np.zeros((120, 2), np.int32), (), "canonical", "canonical")
    assert np.array_equal(mirror_permutation(bare), perm)
    # pair (left_wrist, right_hip) -> (right_wrist, left_hip)
    pairs = [tuple(p) for p in np.stack(np.triu_indices(16, k=1), axis=1).tolist()]
    ix = CANONICAL_POINTS.index
    r = pairs.index((ix("left_wrist"), ix("right_hip")))
    assert pairs[perm[r]] == (ix("right_wrist"), ix("left_hip"))
    # rows that cannot be mirrored: None (the distance then ignores mirror)
    assert mirror_permutation(random_signature(np.random.default_rng(0), 100, layout="canonical")) is None


def test_mirror_distance_is_min_of_both_orientations():
    from mocap_retrieval.transforms.mirror import mirror_permutation

    rng = np.random.default_rng(5)
    q = random_signature(rng, 120, layout="canonical")
    clips = [random_signature(rng, 120, layout="canonical") for _ in range(5)]
    perm = mirror_permutation(q)
    clips.append(Signature(q.features[perm], q.histogram, q.pairs, (), "test", "canonical"))  # q mirrored
    packed = PackedSignatures.from_signatures(clips)
    sc = feature_scale(packed)
    w = np.asarray(DEFAULT_WEIGHTS)
    kw = dict(weights=w, scale=sc, histogram=False, registration=False)
    plain = distances(q, packed, **kw)
    qm = Signature(q.features[perm], q.histogram, q.pairs, (), "test", "canonical")
    other = distances(qm, packed, **kw)
    mir = distances(q, packed, mirror=True, **kw)
    np.testing.assert_allclose(mir, np.minimum(plain, other), rtol=1e-12)
    assert plain[-1] > 0 and mir[-1] == pytest.approx(0.0, abs=1e-9)
    fd = feature_distances(q, packed, mirror=True, **kw)
    np.testing.assert_allclose(fd @ w, mir, rtol=1e-9)
    # registered signatures: mirror has no effect
    rq = random_signature(rng, 30)
    rp = PackedSignatures.from_signatures([random_signature(rng, 25) for _ in range(3)])
    np.testing.assert_array_equal(distances(rq, rp, mirror=True), distances(rq, rp))


def test_retrieval_config_mirror_through_rank():
    from dataclasses import replace as dc_replace

    rng = np.random.default_rng(7)
    m = _synthetic_motion(rng)
    from mocap_retrieval.transforms.signature import compute_signatures

    q = compute_signatures(m, ("canonical", "generic"))
    mirrored = compute_signatures(_mirrored_motion(m), ("canonical", "generic"))
    others = [compute_signatures(_synthetic_motion(rng), ("canonical", "generic")) for _ in range(4)]
    index = RetrievalIndex.from_signatures(others + [mirrored])
    off = dc_replace(RETRIEVAL_CONFIGS["default"], mirror=False)
    on = dc_replace(RETRIEVAL_CONFIGS["default"], mirror=True)
    d_off, d_on = clip_distances(q, index, off), clip_distances(q, index, on)
    assert np.all(d_on <= d_off + 1e-12)
    assert d_on[-1] == pytest.approx(0.0, abs=1e-4) and d_off[-1] > 0.1
    assert on.primary_kwargs()["mirror"] and not on.fallback_kwargs().get("mirror", False)


def test_weighted_rows_built_in_blocks_equal_the_whole_array_product():
    """PackedSignatures._weighted fills its rows a block at a time (no whole-set temporaries):
    the same values as the one-shot product, across block boundaries."""
    from mocap_retrieval.transforms.distance import PackedSignatures

    rng = np.random.default_rng(5)
    rows = 40_000  # more than one block
    f = rng.normal(size=(rows, 22)).astype(np.float32)
    f[:, 0] = np.sort(f[:, 0])
    p = PackedSignatures(f, np.array([0, rows]), None, "registered")
    active = np.array([1, 4, 5, 9, 21])
    mult = rng.uniform(0.1, 3.0, size=active.size)
    got = p._weighted(active, mult)
    assert got.flags.c_contiguous and got.dtype == np.float64
    np.testing.assert_array_equal(got, f[:, active].astype(np.float64) * mult)
    np.testing.assert_array_equal(p._weighted(active, mult, np.float32), (f[:, active].astype(np.float64) * mult).astype(np.float32))
