"""The coarse stage (transforms/coarse.py) and `--shortlist K` in the query job."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.pipelines.query import QueryJob, run_query
from mocap_retrieval.transforms.coarse import COARSE_VERSION, DEFAULT_SHORTLIST
from mocap_retrieval.transforms.shortlist import CoarseIndex, shortlist
from mocap_retrieval.transforms.distance import distances
from mocap_retrieval.transforms.retrieval import resolve_config
from mocap_retrieval.transforms.query import rank_candidates, query_from_row
from mocap_retrieval.transforms.store import StoredIndex, read_tables, stored_coarse



@pytest.fixture(scope="module")
def index_dir(tmp_path_factory):
    """14 clips: 8 named Kinect-style TRC (canonical + generic) and 6 unnamed .npy (generic only)."""
    root = tmp_path_factory.mktemp("shortlist")
    clips = root / "clips"
    clips.mkdir()
    for i in range(8):
        write_trc(clips / f"k{i:02d}.trc", random_walk_clip(frames=80, joints=20, seed=i, scale=0.01 * (1 + i % 3)), names=KINECT)
    for i in range(6):
        np.save(clips / f"n{i:02d}.npy", random_walk_clip(frames=80, joints=10, seed=50 + i, scale=0.01 * (1 + i % 2)))
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(root / "index")))
    return root


@pytest.fixture(scope="module")
def loaded(index_dir):
    d = str(index_dir / "index")
    table = read_tables(tables.current_files(d, "signatures"))
    full = tables.read_table(d, "signatures").to_pylist()
    norm = tables.read_normalization(d)
    return table, norm, StoredIndex(table, norm), [query_from_row(r) for r in full]


def test_coarse_vectors_are_stored_and_equal_the_recomputed_ones(loaded):
    table, norm, stored, _ = loaded
    assert table.schema.field("coarse_vector").metadata[b"version"].decode() == COARSE_VERSION
    assert stored_coarse(table) is not None
    recomputed = CoarseIndex.from_packed(stored.index.packed)
    assert set(stored.coarse.coarse) == set(recomputed.coarse) == {"paper", "generic", "canonical"}
    for c, v in recomputed.coarse.items():
        np.testing.assert_allclose(stored.coarse.coarse[c], v, rtol=1e-6, atol=1e-6)
    # an index written before the column existed: the vectors are computed when it is loaded
    old = StoredIndex(table.drop_columns(["coarse_vector"]), norm)
    for c, v in recomputed.coarse.items():
        np.testing.assert_array_equal(old.coarse.coarse[c], v)


def test_canonical_coarse_distance_is_a_lower_bound(loaded):
    _, _, stored, queries = loaded
    cfg = resolve_config("default")
    ix = stored.index
    for q in queries:
        sig = q.signatures["canonical"]
        if sig is None:
            continue
        coarse = stored.coarse.distances(sig, ix, "canonical", cfg.weights, cfg.histogram)
        exact = distances(sig, ix.packed["canonical"], scale=ix.scales["canonical"], **cfg.primary_kwargs())
        assert np.all(coarse <= exact * (1 + 1e-5) + 1e-9)  # float32 coarse vectors
        assert coarse.max() > 0


@pytest.mark.parametrize("config", ["default", "paper"])
def test_shortlist_covering_every_clip_equals_exact(loaded, config):
    _, _, stored, queries = loaded
    for q in queries:
        for kw in ({}, {"exclude_self": True}):
            args = (kw.get("exclude_self", False), False)
            exact = rank_candidates(stored, q, config, 5, *args, None)
            assert rank_candidates(stored, q, config, 5, *args, len(stored)) == exact
            assert rank_candidates(stored, q, config, None, *args, len(stored)) == rank_candidates(stored, q, config, None, *args, None)


def test_small_shortlist_keeps_exact_distances(loaded):
    """K < N: fewer clips are scored, but every distance returned is the exact one, and each
    scoring group (canonical / generic fallback) contributes its own candidates."""
    _, _, stored, queries = loaded
    for q in queries:
        exact = {c[1]: c[0] for c in rank_candidates(stored, q, "default", None, False, False, None)}
        got = rank_candidates(stored, q, "default", 3, False, False, 3)
        assert 0 < len(got) <= 3
        assert all(c[0] == pytest.approx(exact[c[1]], rel=1e-12, abs=1e-12) for c in got)
        assert got[0][1] == q.clip_id  # the query itself (in the index) is found, at distance 0
        picked = shortlist(q.signatures, stored.index, stored.coarse, "default", 3, min_per_group=3)
        if q.signatures["canonical"] is not None:  # both groups: canonical clips and the generic-only ones
            has = stored.index.has("canonical")
            assert has[picked].sum() == 3 and (~has[picked]).sum() == 3


@pytest.mark.parametrize("kernels", ["numba", "numpy"])
@pytest.mark.parametrize("config", ["default", "paper"])
def test_shortlist_distances_equal_those_of_the_subset_index(loaded, monkeypatch, config, kernels):
    """Exact distances on a shortlist, scored in place (shortlist_distances), equal bit for bit
    those of the shortlist copied into its own index (subset_index), for queries with and
    without the primary signature and with exclusions."""
    from mocap_retrieval.transforms import _kernels
    from mocap_retrieval.transforms.retrieval import clip_distances
    from mocap_retrieval.transforms.shortlist import shortlist_distances, subset_index

    if kernels == "numba" and not _kernels.available():
        pytest.skip("numba is not installed: only the numpy path exists")
    monkeypatch.setenv(_kernels.ENV, kernels)
    _, _, stored, queries = loaded
    index = stored.index
    keep = np.ones(index.n, dtype=bool)
    keep[1::5] = False
    checked = 0
    for q in queries:
        for sigs in (q.signatures, dict(q.signatures, canonical=None)):
            try:
                picked = shortlist(sigs, index, stored.coarse, config, 3, keep, min_per_group=3)
            except ValueError:
                continue
            assert 0 < picked.size < index.n
            want = np.full(index.n, np.inf)
            want[picked] = clip_distances(sigs, subset_index(index, picked), config)
            got = shortlist_distances(sigs, index, config, picked)
            np.testing.assert_array_equal(got, want)
            assert np.isfinite(got[picked]).all() and np.isinf(np.delete(got, picked)).all()
            checked += 1
    assert checked >= len(queries)


def test_a_stored_signature_with_nan_is_left_out_of_its_configuration(loaded):
    """A table row whose features hold NaN (an older table) is no member of that configuration;
    every other clip packs exactly as before (the packing keeps one flat copy when all rows are
    valid and filters otherwise: both give the same arrays)."""
    import pyarrow as pa

    table, norm, stored, _ = loaded
    col = table.column("generic_features")
    values = col.to_pylist()
    bad = 2
    values[bad] = [float("nan")] + values[bad][1:]
    broken = StoredIndex(table.set_column(table.column_names.index("generic_features"), "generic_features",
                                          pa.array(values, type=col.type)), norm)
    ids = list(stored.clip_ids)
    bad_id = table.column("clip_id")[bad].as_py()
    a, b = stored.index, broken.index
    assert bad_id in [ids[i] for i in a.members["generic"]] and b.members["generic"].size == a.members["generic"].size - 1
    assert [ids[i] for i in b.members["generic"]] == [ids[i] for i in a.members["generic"] if ids[i] != bad_id]
    keep = np.flatnonzero(np.array([ids[i] != bad_id for i in a.members["generic"]]))
    np.testing.assert_array_equal(b.packed["generic"].features, a.packed["generic"].subset(keep).features)
    np.testing.assert_array_equal(b.packed["generic"].offsets, a.packed["generic"].subset(keep).offsets)
    np.testing.assert_array_equal(b.packed["canonical"].features, a.packed["canonical"].features)


def _run(index_dir, out, **kw):
    job = QueryJob(index=str(index_dir / "index"), queries=[str(index_dir / "clips" / "*")], output=str(out), **kw)
    run_query(job)
    return sorted(tables.read_table(str(out), "results").to_pylist(), key=lambda r: (r["query_path"], r["rank"]))


def test_query_job_with_shortlist(index_dir, tmp_path):
    exact = _run(index_dir, tmp_path / "exact", top_k=4)
    assert len(exact) == 14 * 4
    # sharded, K >= shard size: every shard scores all its clips exactly -> identical to exact
    assert _run(index_dir, tmp_path / "sharded", top_k=4, force_mode="sharded", shard_size=4, shortlist=4) == exact
    # K < shard size: the distances returned are still the exact ones
    everything = _run(index_dir, tmp_path / "all", top_k=0)
    dist = {(r["query_path"], r["clip_path"]): r["distance"] for r in everything}
    small = _run(index_dir, tmp_path / "small", top_k=4, force_mode="sharded", shard_size=7, shortlist=2)
    assert len(small) == 14 * 4
    assert all(r["distance"] == pytest.approx(dist[(r["query_path"], r["clip_path"])], rel=1e-12, abs=1e-12) for r in small)


def test_cli_shortlist_option():
    from mocap_retrieval.pipelines.cli import build_parser

    base = ["query", "--index", "i", "--queries", "q", "--output", "o"]
    p = build_parser()
    assert p.parse_args(base).shortlist is None
    assert p.parse_args([*base, "--shortlist", "50"]).shortlist == 50
    assert p.parse_args([*base, "--shortlist"]).shortlist == DEFAULT_SHORTLIST


def test_shortlist_and_exact_ranking_score_the_same_groups(loaded):
    """One `scoring_groups`: with K >= the candidates the shortlist is exactly the clips exact
    ranking gives a finite distance, for queries with and without the primary signature."""
    from mocap_retrieval.transforms.retrieval import clip_distances, scoring_groups

    _, _, stored, queries = loaded
    index = stored.index
    keep = np.ones(index.n, dtype=bool)
    keep[::4] = False
    for q in queries[:3] + [q for q in queries if q.signatures.get("canonical") is None][:2]:
        for sigs in (q.signatures, dict(q.signatures, canonical=None)):
            groups = scoring_groups(sigs, index, "default", keep)
            positions = np.concatenate([g.positions for g in groups])
            assert np.unique(positions).size == positions.size  # a clip is in one group at most
            d = clip_distances(sigs, index, "default")
            np.testing.assert_array_equal(np.sort(positions), np.flatnonzero(np.isfinite(d) & keep))
            picked = shortlist(sigs, index, stored.coarse, "default", k=index.n, keep=keep)
            np.testing.assert_array_equal(picked, np.sort(positions))
            fb = [g for g in groups if g.config == "generic"]
            assert all(g.factor == index.calibration(resolve_config("default")) for g in fb)
