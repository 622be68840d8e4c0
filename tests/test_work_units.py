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


def _rank(index_dir, queries, batches, config, out_dir):
    import glob
    import json

    idx = str(index_dir / "index")
    prefix = str(out_dir / f"res-{batches}")
    with beam.Pipeline() as p:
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
