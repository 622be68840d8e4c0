"""The composable Beam API: a user's own pipeline, Beam's FileMetadata or path strings in,
typed rows out; Motion objects as queries; one index load per process."""

from __future__ import annotations

import datetime

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.io import fileio
from apache_beam.options.pipeline_options import PipelineOptions
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import assert_that, equal_to

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval import transforms as mt
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.schemas import ErrorRow, SignatureRow

NOW = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)


def test_index_files_from_beam_file_metadata(clip_dir):
    with TestPipeline() as p:
        files = p | fileio.MatchFiles(str(clip_dir / "**"))
        indexed = files | mt.IndexFiles(indexed_at=NOW)
        names = (indexed.signatures, indexed.errors) | beam.Flatten() | beam.Map(lambda r: (type(r).__name__, r.source_path.rsplit("/", 1)[-1]))
        assert_that(names, equal_to([
            ("SignatureRow", "walk_0.npy"), ("SignatureRow", "walk_1.npy"), ("SignatureRow", "walk_2.npy"),
            ("SignatureRow", "kinect_0.trc"), ("ErrorRow", "broken.bvh"), ("ErrorRow", "notes.csv"),
        ]))
        # typed rows carry the schema's fields, numpy arrays as lists (Beam's row coder)
        feats = indexed.signatures | beam.Map(lambda r: (isinstance(r, SignatureRow), isinstance(r.paper_features, list), r.frame_count))
        assert_that(feats, equal_to([(True, True, 120)] * 3 + [(True, True, 90)]), label="typed")
        kinds = indexed.errors | beam.Map(lambda r: (isinstance(r, ErrorRow), r.error_kind))
        assert_that(kinds, equal_to([(True, "truncated"), (True, "not_a_clip")]), label="errors")


def test_index_files_from_path_strings(clip_dir):
    paths = [str(clip_dir / "walk_0.npy"), str(clip_dir / "sub" / "kinect_0.trc"), str(clip_dir / "missing.bvh")]
    with TestPipeline() as p:
        indexed = p | beam.Create(paths) | mt.IndexFiles(indexed_at=NOW)
        ok = indexed.signatures | "ok" >> beam.Map(lambda r: r.source_path.rsplit("/", 1)[-1])
        bad = indexed.errors | "bad" >> beam.Map(lambda r: (r.source_path.rsplit("/", 1)[-1], r.error_kind))
        assert_that(ok, equal_to(["walk_0.npy", "kinect_0.trc"]), label="ok")
        assert_that(bad, equal_to([("missing.bvh", "io_error")]), label="bad")


def test_index_files_pairs_equal_the_index_job_rows(clip_dir, tmp_path):
    """as_pairs gives exactly the rows the index job writes (same clip ids and signatures)."""
    run_index(IndexJob(inputs=[str(clip_dir / "**")], output=str(tmp_path / "idx")))
    stored = {r["clip_id"]: r["paper_features"] for r in tables.read_table(str(tmp_path / "idx"), "signatures").to_pylist()}
    with TestPipeline() as p:
        pairs = p | beam.Create([str(clip_dir / "walk_1.npy")]) | mt.IndexFiles(as_pairs=True)
        got = pairs | beam.Map(lambda kr: (kr[0], kr[1]["clip_id"], bool(np.allclose(kr[1]["paper_features"], stored[kr[1]["clip_id"]]))))
        assert_that(got | beam.Map(lambda g: (g[0], g[1] in stored, g[2])), equal_to([("signature", True, True)]))


@pytest.fixture(scope="module")
def kinect_index(tmp_path_factory):
    root = tmp_path_factory.mktemp("apiidx")
    clips = root / "clips"
    clips.mkdir()
    for i in range(8):
        write_trc(clips / f"k{i}.trc", random_walk_clip(frames=90, joints=20, seed=i), names=KINECT)
    run_index(IndexJob(inputs=[str(clips / "*.trc")], output=str(root / "index")))
    return root


def _rank_queries(index_dir, **kw):
    return mt.RankQueries(mt.IndexTable(index_dir), **{"index_token": index_dir, **kw})


def test_motions_to_queries_rank_against_an_index(kinect_index):
    """A user's own Motion objects (here: the same positions as two index clips) find those clips first."""
    index_dir = str(kinect_index / "index")
    stored = tables.read_table(index_dir, "signatures").to_pylist()
    by_name = {r["source_path"].rsplit("/", 1)[-1]: r["clip_id"] for r in stored}
    motions = [
        mt.Motion(positions=random_walk_clip(frames=90, joints=20, seed=s), fps=30.0, joint_names=list(KINECT), source=f"mine/q{s}.npy")
        for s in (2, 5)
    ]
    with TestPipeline() as p:
        ranked = p | beam.Create(motions) | mt.MotionsToQueries() | _rank_queries(index_dir, top_k=3)
        top = ranked | beam.Filter(lambda kr: kr[0] == "result" and kr[1]["rank"] == 1) | beam.Map(lambda kr: (kr[1]["query_path"], kr[1]["clip_id"]))
        assert_that(top, equal_to([("mine/q2.npy", by_name["k2.trc"]), ("mine/q5.npy", by_name["k5.trc"])]))


def test_motion_without_a_signature_is_an_error_row():
    bad = mt.Motion(positions=np.zeros((1, 2, 3), np.float32), fps=30.0, joint_names=["a", "b"], source="mine/tiny.npy")
    with TestPipeline() as p:
        out = p | beam.Create([bad]) | mt.MotionsToQueries()
        assert_that(out | beam.Map(lambda x: (x[0], x[1]["source_path"], x[1]["stage"])), equal_to([("error", "mine/tiny.npy", "query:signature")]))


def test_one_index_load_per_process_under_multi_threading(kinect_index):
    index_dir = str(kinect_index / "index")
    motions = [mt.Motion(positions=random_walk_clip(frames=90, joints=20, seed=100 + s), fps=30.0, joint_names=list(KINECT),
                         source=f"mine/m{s}.npy") for s in range(24)]
    options = PipelineOptions(["--direct_running_mode=multi_threading", "--direct_num_workers=4"])
    p = beam.Pipeline(options=options)
    ranked = (p | beam.Create(motions) | beam.Reshuffle() | mt.MotionsToQueries()
              | _rank_queries(index_dir, top_k=1, index_token=index_dir + "-mt"))
    result = p.run()
    result.wait_until_finish()
    from apache_beam.metrics.metric import MetricsFilter

    loads = result.metrics().query(MetricsFilter().with_name("index_loads"))["counters"]
    assert sum(c.committed for c in loads) == 1
