"""read_stored_shard (a shard streamed straight into a StoredIndex) builds the index that
StoredIndex(read_shard(...)) builds, for every kind of table: rows out of clip order, shards that
cut row groups, configurations missing on some rows, non-finite values, stored coarse vectors
missing, of another version or of the wrong length, histograms of different lengths."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import random_walk_clip
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.transforms import store
from mocap_retrieval.transforms.index_table import IndexTable
from mocap_retrieval.transforms.query import query_from_row, rank_candidates


@pytest.fixture(scope="module")
def index(tmp_path_factory):
    root = tmp_path_factory.mktemp("stored-shard")
    clips = root / "clips"
    clips.mkdir()
    for i in range(14):
        np.save(clips / f"w{i:02d}.npy", random_walk_clip(frames=50 + 7 * i, joints=6 + i % 4, seed=i, scale=0.01 * (1 + i % 3)))
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(root / "index")))
    table = IndexTable(str(root / "index"))
    full = pq.read_table(table.signature_files[0])
    return root, table, full


def _assert_same(got: store.StoredIndex, want: store.StoredIndex):
    assert list(got.clip_ids) == list(want.clip_ids)
    assert list(got.paths) == list(want.paths) and list(got.labels) == list(want.labels)
    assert list(got.performers) == list(want.performers)
    assert got.index.n == want.index.n and set(got.index.packed) == set(want.index.packed)
    for c, w in want.index.packed.items():
        g = got.index.packed[c]
        assert g.features.dtype == w.features.dtype == np.float32 and g.features.flags.c_contiguous
        np.testing.assert_array_equal(g.features, w.features)
        np.testing.assert_array_equal(g.offsets, w.offsets)
        assert (g.histograms is None) == (w.histograms is None)
        if w.histograms is not None:
            assert g.histograms.dtype == w.histograms.dtype
            np.testing.assert_array_equal(g.histograms, w.histograms)
        assert (g.layout, g.config) == (w.layout, w.config)
        np.testing.assert_array_equal(got.index.members[c], want.index.members[c])
        np.testing.assert_array_equal(got.index.scales[c], want.index.scales[c])
    gc, wc = got.coarse.coarse, want.coarse.coarse
    assert set(gc) == set(wc)
    for c in wc:
        np.testing.assert_array_equal(gc[c], wc[c])


def _both(path, spec_size, configs, normalization):
    for spec in store.shard_specs([path], spec_size):
        for opener in (store._open, store.open_shard_file):
            want = store.StoredIndex(store.read_shard(spec, opener, configs), normalization)
            got = store.read_stored_shard(spec, normalization, opener, configs)
            yield spec, got, want


def test_the_same_index_as_the_general_path_across_row_groups(index, tmp_path, monkeypatch):
    _, table, full = index
    path = str(tmp_path / "small-groups.parquet")
    pq.write_table(full, path, row_group_size=5)
    monkeypatch.setattr(store, "SHARD_READ_BATCH", 2)
    order = np.argsort(np.array(full.column("clip_id").to_pylist()), kind="stable")
    assert not np.array_equal(order, np.arange(full.num_rows))  # stored by path, not in clip order
    for size in (1, 3, 4, 7, 14):
        for configs in (None, ["canonical", "generic"]):
            for spec, got, want in _both(path, size, configs, table.normalization):
                _assert_same(got, want)


def test_rankings_are_the_same(index, monkeypatch):
    _, table, full = index
    queries = [query_from_row(r) for r in full.to_pylist()[:4]]
    for spec, got, want in _both(table.signature_files[0], 6, ["canonical", "generic"], table.normalization):
        for q in queries:
            assert (rank_candidates(got, q, "default", 5, False, False, 3, None)
                    == rank_candidates(want, q, "default", 5, False, False, 3, None))


def test_a_table_in_clip_order_is_copied_in_blocks(index, tmp_path, monkeypatch):
    """Rows already in clip order (one block copy per batch) give the same index."""
    _, table, full = index
    order = pa.array(np.argsort(np.array(full.column("clip_id").to_pylist()), kind="stable"))
    path = str(tmp_path / "in-order.parquet")
    pq.write_table(full.take(order), path, row_group_size=4)
    monkeypatch.setattr(store, "SHARD_READ_BATCH", 3)
    calls = []
    real = store._ListTarget.take

    def take(self, arr, dest, stored=None):
        calls.append(np.all(np.diff(dest) == 1))
        return real(self, arr, dest, stored)

    monkeypatch.setattr(store._ListTarget, "take", take)
    for spec, got, want in _both(path, 5, None, table.normalization):
        _assert_same(got, want)
    assert calls and all(calls)


def _edited(full, tmp_path, name, edit):
    rows = full.to_pylist()
    edit(rows)
    path = str(tmp_path / f"{name}.parquet")
    pq.write_table(pa.Table.from_pylist(rows, schema=full.schema), path, row_group_size=4)
    return path


def test_configurations_missing_on_some_rows(index, tmp_path):
    _, table, full = index

    def edit(rows):
        for i in (1, 4, 5, 11):
            for col in ("generic_rows", "generic_features", "generic_histogram"):
                rows[i][col] = None
        for i in (0, 4):
            for col in ("canonical_rows", "canonical_features", "canonical_histogram"):
                rows[i][col] = None

    path = _edited(full, tmp_path, "missing", edit)
    for size in (3, 14):
        for spec, got, want in _both(path, size, ["canonical", "generic"], table.normalization):
            _assert_same(got, want)


def test_non_finite_rows_are_left_out_as_by_the_general_path(index, tmp_path, caplog):
    _, table, full = index

    def edit(rows):
        f = list(rows[3]["generic_features"])
        f[5] = float("nan")
        rows[3]["generic_features"] = f

    path = _edited(full, tmp_path, "nan", edit)
    for spec, got, want in _both(path, 14, ["canonical", "generic"], table.normalization):
        _assert_same(got, want)
        assert want.index.members["generic"].size == full.num_rows - 1


def test_stored_coarse_vectors_absent_old_or_irregular(index, tmp_path):
    _, table, full = index
    cases = {}
    cases["no-column"] = full.drop_columns([store.COARSE_COLUMN])
    field = full.schema.field(store.COARSE_COLUMN)
    old = full.schema.set(full.schema.get_field_index(store.COARSE_COLUMN), field.with_metadata({b"version": b"coarse/0"}))
    cases["old-version"] = full.cast(old)
    rows = full.to_pylist()
    rows[2][store.COARSE_COLUMN] = None
    cases["one-absent"] = pa.Table.from_pylist(rows, schema=full.schema)
    rows = full.to_pylist()
    rows[6][store.COARSE_COLUMN] = rows[6][store.COARSE_COLUMN][:-1]
    cases["wrong-length"] = pa.Table.from_pylist(rows, schema=full.schema)
    for name, t in cases.items():
        path = str(tmp_path / f"{name}.parquet")
        pq.write_table(t, path, row_group_size=5)
        for spec, got, want in _both(path, 7, ["canonical", "generic"], table.normalization):
            _assert_same(got, want)


def test_histograms_of_different_lengths_are_not_kept(index, tmp_path):
    _, table, full = index

    def edit(rows):
        rows[9]["generic_histogram"] = list(rows[9]["generic_histogram"]) + [0.0]

    path = _edited(full, tmp_path, "hist", edit)
    for spec, got, want in _both(path, 14, ["canonical", "generic"], table.normalization):
        _assert_same(got, want)
        assert got.index.packed["generic"].histograms is None


def test_rows_that_do_not_fit_their_lists_are_read_the_general_way(index, tmp_path, monkeypatch):
    _, table, full = index

    def edit(rows):
        rows[7]["generic_rows"] = rows[7]["generic_rows"] + 1

    path = _edited(full, tmp_path, "misfit", edit)
    spec = store.shard_specs([path], 14)[0]
    general = []
    real = store.read_shard
    monkeypatch.setattr(store, "read_shard", lambda *a, **k: general.append(1) or real(*a, **k))
    with pytest.raises(ValueError, match="offsets must rise"):  # the general path's own error, as before
        store.read_stored_shard(spec, table.normalization, store._open, ["canonical", "generic"])
    assert general == [1]


def test_real_index_shards(mocap_dir, tmp_path):
    """Shards of an index of real files (CMU BVH, HDM05 ASF/AMC, UTD-MHAD TRC, stored by path,
    not in clip order): the same index both ways."""
    import glob
    import os

    src = tmp_path / "in"
    src.mkdir()
    picks = (sorted(glob.glob(str(mocap_dir / "cmu" / "*.bvh")))[:4] + sorted(glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.amc")))[:4]
             + sorted(glob.glob(str(mocap_dir / "utd_mhad" / "*.trc")))[:4])
    for f in picks:
        os.symlink(f, src / os.path.basename(f))
    os.symlink(sorted(glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.asf")))[0], src / "HDM_bd.asf")
    run_index(IndexJob(inputs=[str(src / "*")], output=str(tmp_path / "index")))
    table = IndexTable(str(tmp_path / "index"))
    assert table.rows == len(picks)
    for path in table.signature_files:
        for spec, got, want in _both(path, 5, ["canonical", "generic"], table.normalization):
            _assert_same(got, want)


def test_prefetched_coarse_distances_are_the_ones_of_one_query_at_a_time(index):
    """CoarseIndex.prefetch scores many queries per block of coarse vectors: the values are
    bit for bit those of `distances` for one query (whole groups and row subsets, with and
    without the histogram term), each handed out once."""
    from mocap_retrieval.transforms.retrieval import scoring_groups
    from mocap_retrieval.transforms.shortlist import prefetch_shortlists

    _, table, full = index
    spec = store.shard_specs(table.signature_files, 14)[0]
    stored = store.read_stored_shard(spec, table.normalization)
    queries = [query_from_row(r) for r in full.to_pylist()[:9]]
    keep = np.ones(len(stored), bool)
    keep[[2, 5]] = False  # row subsets too
    for k in (None, keep):
        want = []
        for q in queries:
            for g in scoring_groups(q.signatures, stored.index, "default", k):
                rows = None if g.whole else g.rows
                for hist in (g.kwargs["histogram"], not g.kwargs["histogram"]):
                    want.append((g, rows, hist, stored.coarse.distances(g.query, stored.index, g.config, g.kwargs["weights"], hist, rows)))
        stored.coarse.prefetch([(g.query, g.config, g.kwargs["weights"], hist, rows) for g, rows, hist, _ in want], stored.index)
        for g, rows, hist, d in want:
            got = stored.coarse.distances(g.query, stored.index, g.config, g.kwargs["weights"], hist, rows)
            assert got.dtype == d.dtype and np.array_equal(got, d)
        assert all(not v for v in stored.coarse._local.memo.values())  # each used once
        prefetch_shortlists([q.signatures for q in queries], stored.index, stored.coarse, "default", k)
        assert sum(len(v) for v in stored.coarse._local.memo.values()) == sum(
            len(scoring_groups(q.signatures, stored.index, "default", k)) for q in queries)
        stored.coarse.clear_prefetch()


def test_batched_shard_scoring_gives_the_same_candidates(index, monkeypatch):
    """_ScoreShardFn with the coarse stage batched (PREFETCH_QUERIES at a time) and one query at
    a time: the same candidate lists."""
    from mocap_retrieval.transforms import query as query_mod
    from mocap_retrieval.transforms.shortlist import CoarseIndex

    _, table, full = index
    queries = [query_from_row(r) for r in full.to_pylist()]
    specs = store.shard_specs(table.signature_files, 6)

    def score(prefetch):
        if not prefetch:
            monkeypatch.setattr(query_mod, "PREFETCH_QUERIES", 1)
            monkeypatch.setattr(CoarseIndex, "prefetch", lambda self, items, index: None)
        else:
            monkeypatch.setattr(query_mod, "PREFETCH_QUERIES", 4)
        fn = query_mod._ScoreShardFn(table.normalization, "default", 5, False, False, shortlist=3)
        fn.setup()
        fn.start_bundle()
        for s in specs:
            fn.process((s, 0), queries)
        return sorted((wv.value[0], wv.value[1]) for wv in fn.finish_bundle())

    batched = score(True)
    assert score(False) == batched and len(batched) == len(queries)


def test_whole_tables_of_several_files(index, tmp_path, monkeypatch):
    """read_stored_files: the StoredIndex of read_tables over several files (rows of each out of
    clip order, files in any order); files of different columns go the general way."""
    _, table, full = index
    monkeypatch.setattr(store, "SHARD_READ_BATCH", 3)
    paths = []
    for i, (lo, hi) in enumerate(((9, 14), (0, 4), (4, 9))):
        paths.append(str(tmp_path / f"signatures-part-{i}.parquet"))
        pq.write_table(full.slice(lo, hi - lo), paths[-1], row_group_size=2)
    for files in (paths, paths[:1], paths[::-1]):
        for configs in (None, ["canonical", "generic"]):
            want = store.StoredIndex(store.read_tables(files, configs=configs), table.normalization)
            _assert_same(store.read_stored_files(files, table.normalization, configs=configs), want)
    odd = str(tmp_path / "signatures-part-old.parquet")
    pq.write_table(full.slice(0, 4).drop_columns([store.COARSE_COLUMN]), odd)
    general = []
    real = store.read_tables
    monkeypatch.setattr(store, "read_tables", lambda *a, **k: general.append(1) or real(*a, **k))
    mixed = [paths[0], paths[2], odd]
    got = store.read_stored_files(mixed, table.normalization)
    assert general == [1]
    _assert_same(got, store.StoredIndex(real(mixed), table.normalization))
    with pytest.raises(FileNotFoundError):  # a deleted file: the general path's error (load_stored moves on)
        store.read_stored_files([paths[0], str(tmp_path / "gone.parquet")], table.normalization)
