"""Sharded matching: work units of (shard, query batch) give the results of whole shards."""

from __future__ import annotations

import apache_beam as beam
import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.transforms.index_table import IndexTable
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.transforms.query import (
    RESULT, Query, RankQueries, auto_query_batches, query_batch, work_units,
)  # fmt: skip


def _q(i):
    return Query(query_id=f"query-{i:024x}", query_path=f"/q/{i}.npy", clip_id=f"c{i}", label=None, performer=None)


def test_query_batch_is_stable_and_covers_all_batches():
    qs = [_q(i) for i in range(400)]
    b = [query_batch(q, 7) for q in qs]
    assert b == [query_batch(q, 7) for q in qs]  # deterministic (no salted hash)
    assert set(b) == set(range(7))
    counts = np.bincount(b, minlength=7)
    assert counts.min() > 400 / 7 * 0.5  # roughly even
    assert all(query_batch(q, 1) == 0 for q in qs)


def test_work_units_cover_every_shard_and_batch_once():
    units = work_units(["a", "b", "c"], 4)
    assert len(units) == 12 and len(set(units)) == 12
    assert {u[0] for u in units} == {"a", "b", "c"} and {u[1] for u in units} == set(range(4))
    assert auto_query_batches(8) == 4 and auto_query_batches(1) == 32 and auto_query_batches(100) == 1
    assert auto_query_batches(0) == 32


@pytest.fixture(scope="module")
def index_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("wu")
    clips = root / "clips"
    clips.mkdir()
    for i in range(12):
        np.save(clips / f"n{i:02d}.npy", random_walk_clip(frames=60, joints=8, seed=i, scale=0.01 * (1 + i % 3)))
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(root / "index")))
    return root


def _rank(index_dir, queries, batches, config, out_dir, options=None, name=None):
    """Sorted (query path, rank, clip id, distance) rows of a sharded ranking; `batches` None:
    the automatic units; `options`: the pipeline's options (None: in-process)."""
    import glob
    import json

    idx = str(index_dir / "index")
    prefix = str(out_dir / f"res-{name or batches}")
    with beam.Pipeline(options=options) as p:
        (p | beam.Create(queries, reshuffle=False)
         | RankQueries(IndexTable(idx), config=config, top_k=5, shard_size=5,
                       force_mode="sharded", query_batches=batches)
         | beam.Filter(lambda kr: kr[0] == RESULT)
         | beam.Map(lambda kr: json.dumps([kr[1]["query_path"], kr[1]["rank"], kr[1]["clip_id"], kr[1]["distance"]]))
         | beam.io.WriteToText(prefix))  # fmt: skip
    rows = []
    for f in glob.glob(prefix + "*"):
        with open(f) as fh:
            rows += [tuple(json.loads(line)) for line in fh if line.strip()]
    return sorted(rows)


@pytest.mark.parametrize("config", ["default", "paper"])
def test_batched_work_units_give_the_same_results(index_dir, config, tmp_path):
    from mocap_retrieval.transforms.query import query_from_row

    rows = tables.read_table(str(index_dir / "index"), "signatures").to_pylist()
    queries = [query_from_row(r) for r in rows[:7]]
    one = _rank(index_dir, queries, 1, config, tmp_path)
    assert len(one) == 7 * 5
    assert _rank(index_dir, queries, 3, config, tmp_path) == one
    assert _rank(index_dir, queries, None, config, tmp_path) == one  # auto: 3 shards x 11 batches


def test_batches_follow_the_runner_worker_count():
    # the fewest batches making the units a multiple of the workers, >= 2 per worker
    assert auto_query_batches(8, 2) == 1 and auto_query_batches(5, 2) == 2 and auto_query_batches(1, 2) == 4
    assert auto_query_batches(3, 3) == 2 and auto_query_batches(7, 4) == 4
    assert auto_query_batches(8, 1) == 1 and auto_query_batches(3, 1) == 1  # one worker: whole shards
    for shards in range(1, 30):
        for workers in range(2, 9):
            b = auto_query_batches(shards, workers)
            assert (shards * b) % workers == 0 and shards * b >= 2 * workers


def test_runner_workers_from_options():
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms.query import runner_workers

    assert runner_workers(PipelineOptions(["--direct_running_mode=multi_processing", "--direct_num_workers=2"])) == 2
    assert runner_workers(PipelineOptions([])) is None
    assert runner_workers(PipelineOptions(["--num_workers=5"])) == 5
    assert runner_workers(PipelineOptions(["--num_workers=2", "--max_num_workers=7"])) == 7
    assert runner_workers(None) is None


def test_a_bundle_reads_each_shard_once_whatever_the_unit_order(index_dir, monkeypatch):
    """Units of 3 shards x 2 batches delivered interleaved in one bundle: 3 reads (one per
    shard, the configuration's columns only), and the same candidates as scoring unit by unit."""
    from mocap_retrieval.transforms import store
    from mocap_retrieval.transforms.query import _MergeTopK, _ScoreShardFn, query_from_row

    table = IndexTable(str(index_dir / "index"))
    specs = store.shard_specs(table.signature_files, 5)
    assert len(specs) == 3
    rows = tables.read_table(str(index_dir / "index"), "signatures").to_pylist()
    queries = [query_from_row(r) for r in rows[:6]]
    reads = []
    real = store.read_stored_shard
    monkeypatch.setattr(store, "read_stored_shard", lambda spec, norm, open_file, configs=None: reads.append((spec, tuple(configs))) or real(spec, norm, open_file, configs))

    def score(units, one_bundle):
        fn = _ScoreShardFn(table.normalization, "default", 4, False, False, query_batches=2)
        out = []
        for i, u in enumerate(units):
            if i == 0 or not one_bundle:
                fn.start_bundle()
            assert list(fn.process(u, queries) or []) == []  # nothing before the bundle ends
            if not one_bundle:
                out += [wv.value for wv in fn.finish_bundle()]
        if one_bundle:
            out += [wv.value for wv in fn.finish_bundle()]
        merged = {}
        for key, cands in out:
            merged.setdefault(key, []).append(cands)
        return {k: _MergeTopK(4).merge_accumulators(v) for k, v in merged.items()}

    interleaved = [(s, b) for b in range(2) for s in specs]  # s0 s1 s2 s0 s1 s2
    got = score(interleaved, one_bundle=True)
    assert len(reads) == 3 and {r[0] for r in reads} == set(specs)
    assert all(r[1] == ("canonical", "generic") for r in reads)
    reads.clear()
    assert score(interleaved, one_bundle=False) == got  # one unit per bundle: the same candidates
    assert len(reads) == 6
    assert len(got) == 6 and all(len(c) == 4 for c in got.values())


def test_two_worker_processes_rank_as_one(index_dir, tmp_path):
    """The multi-process runner with 2 workers (auto units) gives the rows of the in-process run."""
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms.query import query_from_row

    rows = tables.read_table(str(index_dir / "index"), "signatures").to_pylist()
    queries = [query_from_row(r) for r in rows[:7]]
    one = _rank(index_dir, queries, 1, "default", tmp_path)
    opts = PipelineOptions(["--direct_running_mode=multi_processing", "--direct_num_workers=2"])
    assert _rank(index_dir, queries, None, "default", tmp_path, options=opts, name="mp") == one


def test_a_shard_of_some_configurations_uses_the_stored_coarse_vectors(index_dir, monkeypatch):
    """read_shard(configs=...) keeps the other configurations' row counts, so the stored coarse
    vectors split as in a full read (no recomputation) and the packed signatures are the same."""
    from mocap_retrieval.transforms import coarse, store

    table = IndexTable(str(index_dir / "index"))
    spec = store.shard_specs(table.signature_files, 5)[1]
    full = store.StoredIndex(store.read_shard(spec), table.normalization)
    full_coarse = full.coarse.coarse
    monkeypatch.setattr(coarse, "coarse_segment", lambda *a, **k: pytest.fail("coarse vectors recomputed"))
    part = store.StoredIndex(store.read_shard(spec, configs=["canonical", "generic"]), table.normalization)
    assert set(part.index.packed) == set(full.index.packed) - {"paper"} and part.index.packed
    for c, p in part.index.packed.items():
        np.testing.assert_array_equal(p.features, full.index.packed[c].features)
        np.testing.assert_array_equal(part.coarse.coarse[c], full_coarse[c])
    assert list(part.clip_ids) == list(full.clip_ids)


def test_one_shard_in_memory_at_a_time(index_dir, monkeypatch):
    """When a worker moves to the next shard, the previous one is freed before the read."""
    import gc
    import weakref

    from mocap_retrieval.transforms import store
    from mocap_retrieval.transforms.query import _ScoreShardFn, query_from_row

    table = IndexTable(str(index_dir / "index"))
    specs = store.shard_specs(table.signature_files, 5)
    rows = tables.read_table(str(index_dir / "index"), "signatures").to_pylist()
    queries = [query_from_row(r) for r in rows[:3]]
    alive_at_read = []
    loaded = []
    real_set = store.StoredIndex._set

    def init(self, *a, **k):  # every StoredIndex, streamed or from a table, is set up here
        real_set(self, *a, **k)
        loaded.append(weakref.ref(self))

    real = store.read_stored_shard

    def read(spec, normalization, open_file, configs=None):
        gc.collect()
        alive_at_read.append(sum(r() is not None for r in loaded))
        return real(spec, normalization, open_file, configs)

    monkeypatch.setattr(store.StoredIndex, "_set", init)
    monkeypatch.setattr(store, "read_stored_shard", read)
    fn = _ScoreShardFn(table.normalization, "default", 3, False, False)
    fn.start_bundle()
    for s in specs:
        fn.process((s, 0), queries)
    assert len(list(fn.finish_bundle())) == 3  # one merged list per query and bundle
    assert alive_at_read == [0] * len(specs)
    gc.collect()
    assert all(r() is None for r in loaded)  # nothing kept after the bundle


def test_sharded_query_without_a_comparable_signature_is_an_error_row(index_dir):
    """The join carries the queries without their signatures (`_JoinedQuery`); a query with no
    signature the configuration compares still becomes one "query" error row, the others rank."""
    from apache_beam.testing.test_pipeline import TestPipeline
    from apache_beam.testing.util import assert_that, equal_to

    from mocap_retrieval.transforms.query import ERROR, _joined, query_from_row

    rows = tables.read_table(str(index_dir / "index"), "signatures").to_pylist()
    good = query_from_row(rows[0])
    bare = _q(99)  # no signatures at all
    assert not _joined(bare, "default").comparable and _joined(good, "default").comparable
    assert not hasattr(_joined(good, "default"), "signatures")
    with TestPipeline() as p:
        out = (p | beam.Create([good, bare], reshuffle=False)
               | RankQueries(IndexTable(str(index_dir / "index")), top_k=3, shard_size=5, force_mode="sharded"))
        summary = out | beam.Map(lambda kr: (kr[0], kr[1].get("query_path") or kr[1].get("source_path"),
                                             kr[1].get("rank") or kr[1].get("error_kind")))
        assert_that(summary, equal_to([(RESULT, good.query_path, r) for r in (1, 2, 3)]
                                      + [(ERROR, bare.query_path, "unsupported_format")]))


def test_shard_read_is_the_exact_slice_across_row_groups(index_dir, tmp_path, monkeypatch):
    """read_shard decodes in batches and keeps the shard's rows only: the same table (values,
    schema and its metadata) as slicing a full read, for shards that cut row groups."""
    import pyarrow.parquet as pq

    from mocap_retrieval.transforms import store

    src = tables.current_files(str(index_dir / "index"), "signatures")[0]
    full = pq.read_table(src)
    path = str(tmp_path / "signatures-small-groups.parquet")
    pq.write_table(full, path, row_group_size=5)  # 12 rows: groups of 5, 5, 2
    monkeypatch.setattr(store, "SHARD_READ_BATCH", 2)
    for size in (1, 3, 4, 7, 12):
        specs = store.shard_specs([path], size)
        assert sum(s.rows for s in specs) == full.num_rows
        for spec in specs:
            for configs in (None, ["canonical", "generic"]):
                cols = [c for c in store._columns(configs or store.config_names()) if c in full.column_names]
                want = full.select(cols).slice(spec.start, spec.rows)
                # a worker memory-maps a local file (store.open_shard_file): the same table either way
                for opener in (store._open, store.open_shard_file):
                    got = store.read_shard(spec, opener, configs=configs)
                    assert got.equals(want) and got.schema.equals(want.schema, check_metadata=True), (size, spec, opener)


def test_a_worker_memory_maps_local_shards_and_names_a_missing_one(tmp_path):
    """open_shard_file: a local path is memory-mapped (no copy of the column chunks' bytes), a
    missing one raises FileNotFoundError, which the scoring DoFn turns into its one-line
    "generation deleted while it ran" error."""
    import pyarrow as pa

    from mocap_retrieval.transforms import store

    path = tmp_path / "t.parquet"
    path.write_bytes(b"PAR1")
    with store.open_shard_file(str(path)) as f:
        assert isinstance(f, pa.MemoryMappedFile) and f.read(4) == b"PAR1"
    with pytest.raises(FileNotFoundError):
        store.open_shard_file(str(tmp_path / "gone.parquet"))


def test_a_scoring_worker_turns_numpy_huge_pages_off(index_dir):
    """setup() switches numpy's huge-page advice off in the worker process (where memory comes
    from, see _ScoreShardFn.numpy_huge_pages); a subclass may leave it on."""
    from mocap_retrieval.transforms._worker_memory import set_numpy_huge_pages as _set_numpy_huge_pages
    from mocap_retrieval.transforms.query import _ScoreShardFn

    import pyarrow as pa

    table = IndexTable(str(index_dir / "index"))
    before = _set_numpy_huge_pages(True)
    if before is None:
        pytest.skip("this numpy has no huge-page switch")
    pool = pa.default_memory_pool()
    try:
        _ScoreShardFn(table.normalization, "default", 3, False, False).setup()
        assert _set_numpy_huge_pages(True) is False
        assert pa.default_memory_pool().backend_name == "system"  # Arrow's buffers too

        class KeepsThem(_ScoreShardFn):
            numpy_huge_pages = True

        KeepsThem(table.normalization, "default", 3, False, False).setup()
        assert _set_numpy_huge_pages(True) is True
    finally:
        _set_numpy_huge_pages(before)
        pa.set_memory_pool(pool)
