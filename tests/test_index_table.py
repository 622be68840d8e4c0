"""IndexTable: one generation of a signature table (files, rows, normalization, metric,
versions), RankQueries(table) as issue 10 writes it, version checks at query time, and a query
that loses its generation to two commits (issue 8) completing on the current one."""

from __future__ import annotations

import os
import pickle

import apache_beam as beam
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from apache_beam.io import fileio
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import assert_that, equal_to

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval import transforms as mt
from mocap_retrieval.pipelines.cli import main as cli_main
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.pipelines.query import QueryJob, run_query
from mocap_retrieval.transforms import tables
from mocap_retrieval.transforms.normalization import NORMALIZATION_FORMAT_VERSION
from mocap_retrieval.transforms.index_table import IndexTable, TableVersionError
from mocap_retrieval.transforms.rows import parse_labels
from mocap_retrieval.transforms.signature import SIGNATURE_FORMAT_VERSION


def _clip(i):
    # three classes that differ in the speed of one body part (enough for the learned metric)
    x = random_walk_clip(frames=80, joints=20, seed=i, scale=0.004)
    t = np.arange(80)[:, None] / 30.0
    x[:, 6 + i % 3, 1] += (0.2 * np.sin(2 * np.pi * (1 + i % 3) * t)).astype(np.float32)[:, 0]
    return x


def _write_clips(folder, n):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["path,label,performer"]
    for i in range(n):
        write_trc(folder / f"k{i:02d}.trc", _clip(i), names=KINECT)
        lines.append(f"k{i:02d}.trc,class{i % 3},p{i % 4}")
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """12 labelled Kinect clips, indexed with labels (normalization + learned metric)."""
    root = tmp_path_factory.mktemp("indextable")
    (root / "labels.csv").write_text(_write_clips(root / "clips", 12))
    run_index(IndexJob(inputs=[str(root / "clips" / "*.trc")], output=str(root / "index"), labels=str(root / "labels.csv")))
    return root


def _copy_index(world, tmp_path):
    import shutil

    shutil.copytree(world / "index", tmp_path / "index")
    return tmp_path / "index"


def test_index_table_is_one_generation_of_the_table(world):
    d = str(world / "index")
    table = IndexTable(d)
    manifest = tables.read_manifest(d)
    assert table.generation == manifest["generation"]
    assert list(table.signature_files) == tables.current_files(d, "signatures")
    assert list(table.error_files) == tables.current_files(d, "errors")
    assert table.rows == tables.table_rows(d) == 12
    assert table.normalization == tables.read_normalization(d)
    assert table.metric is not None and table.metric.checksum() == tables.read_metric(d).checksum()
    assert table.signature_version == SIGNATURE_FORMAT_VERSION
    assert table.normalization_format == NORMALIZATION_FORMAT_VERSION
    # cheap to ship: file names, scales and a small metric
    blob = pickle.dumps(table)
    back = pickle.loads(blob)
    assert len(blob) < 200_000 and back.token == table.token and back.metric.checksum() == table.metric.checksum()
    assert mt.IndexTable is IndexTable


def test_no_table_is_a_table_error(tmp_path):
    with pytest.raises(tables.TableError, match="run `mocap-retrieval index` first"):
        IndexTable(str(tmp_path))


def _motions(world, names):
    out = []
    for n in names:
        m = mt.read_motion(str(world / "clips" / n))
        out.append(mt.Motion(positions=m.positions, fps=m.fps, joint_names=list(m.joint_names), source=f"mine/{n}"))
    return out


def _top1(ranked):
    return (ranked | beam.Filter(lambda kr: kr[0] == "result" and kr[1]["rank"] == 1)
            | beam.Map(lambda kr: (kr[1]["query_path"], kr[1]["clip_path"].rsplit("/", 1)[-1])))


def test_the_issue_snippet_runs_as_written(world):
    """Issue 10's snippet, literally: Beam's MatchFiles -> IndexFiles(labels=...); an IndexTable
    of an index directory; Motions -> MotionsToQueries -> RankQueries(table, top_k=10)."""
    labels = parse_labels((world / "labels.csv").read_text())
    motions_in = _motions(world, ["k03.trc", "k07.trc"])
    with TestPipeline() as p:
        files = p | fileio.MatchFiles(str(world / "clips" / "*.trc"))
        indexed = files | mt.IndexFiles(labels=labels)
        assert_that(indexed.signatures | beam.Map(lambda r: r.label), equal_to([f"class{i % 3}" for i in range(12)]), label="labels")
        assert_that(indexed.errors, equal_to([]), label="errors")
        table = mt.IndexTable(str(world / "index"))
        motions = p | beam.Create(motions_in)
        ranked = motions | mt.MotionsToQueries() | mt.RankQueries(table, top_k=10)
        assert_that(_top1(ranked), equal_to([("mine/k03.trc", "k03.trc"), ("mine/k07.trc", "k07.trc")]), label="top1")
        counts = ranked | beam.Map(lambda kr: (kr[1]["query_path"], kr[0])) | beam.combiners.Count.PerElement()
        assert_that(counts, equal_to([(("mine/k03.trc", "result"), 10), (("mine/k07.trc", "result"), 10)]), label="k")


def test_the_snippet_from_path_strings(world):
    """The variant from path strings: IndexFiles over a PCollection of paths, RankQueries over
    the index directory's path (resolved to an IndexTable)."""
    labels = parse_labels((world / "labels.csv").read_text())
    paths = [str(world / "clips" / f"k{i:02d}.trc") for i in (1, 2)]
    with TestPipeline() as p:
        indexed = p | beam.Create(paths) | mt.IndexFiles(labels=labels)
        assert_that(indexed.signatures | beam.Map(lambda r: (r.source_path.rsplit("/", 1)[-1], r.label)),
                    equal_to([("k01.trc", "class1"), ("k02.trc", "class2")]), label="indexed")
        ranked = p | "Motions" >> beam.Create(_motions(world, ["k05.trc"])) | mt.MotionsToQueries() | mt.RankQueries(str(world / "index"), top_k=3)
        assert_that(_top1(ranked), equal_to([("mine/k05.trc", "k05.trc")]), label="top1")


def test_rank_queries_takes_the_metric_from_the_table(world):
    """metric="auto" (default) ranks with the table's learned metric, "none" without it (the
    distances rank_candidates gives with and without the table's metric)."""
    from mocap_retrieval.transforms.query import query_from_row, rank_candidates
    from mocap_retrieval.transforms.store import StoredIndex, read_tables

    d = str(world / "index")
    table = mt.IndexTable(d)
    stored = StoredIndex(read_tables(table.signature_files), table.normalization)
    row = next(r for r in tables.read_table(d).to_pylist() if r["source_path"].endswith("k04.trc"))
    q = query_from_row(row)
    expected = {mode: sorted((c[2].rsplit("/", 1)[-1], round(c[0], 9))
                             for c in rank_candidates(stored, q, "default", None, False, False, None, metric))
                for mode, metric in (("auto", table.metric), ("none", None))}
    assert expected["auto"] != expected["none"] and len(expected["auto"]) == 12
    for mode in ("auto", "none"):
        with TestPipeline() as p:
            ranked = p | beam.Create([q]) | mt.RankQueries(table, top_k=None, metric=mode, index_token=f"metric-{mode}")
            out = ranked | beam.Map(lambda kr: (kr[1]["clip_path"].rsplit("/", 1)[-1], round(kr[1]["distance"], 9)))
            assert_that(out, equal_to(expected[mode]))
    with pytest.raises(ValueError, match="metric must be"):
        mt.RankQueries(table, metric="learned")
    with pytest.raises(TypeError, match="IndexTable"):
        mt.RankQueries(tables.current_files(d))


# --- readers across commits (issue 8) ------------------------------------------------------------


def _commit_subset(index_dir, names) -> str:
    """Commits a generation holding only the signature rows of the clips `names` (what an
    incremental run after deletions commits); returns it."""
    import shutil

    gen = tables.new_generation()
    stage = tables.staging_dir(str(index_dir), gen)
    os.makedirs(stage)
    manifest = tables.read_manifest(str(index_dir))
    for t in tables.TABLES:
        table = tables.read_table(str(index_dir), t)
        if t == "signatures":
            keep = [os.path.basename(p) in names for p in table.column("source_path").to_pylist()]
            table = table.filter(pa.array(keep))
        pq.write_table(table, os.path.join(stage, f"{t}-{gen}-00000-of-00001.parquet"))
    shutil.copy(os.path.join(index_dir, manifest["normalization"]), os.path.join(stage, f"normalization-{gen}.json"))
    tables.commit_tables(str(index_dir), gen)  # keeps one previous generation: the one before is deleted
    return gen


@pytest.mark.parametrize("mode", ["whole_index", "sharded"])
def test_a_handle_whose_generation_was_deleted_ranks_on_the_current_one(world, tmp_path, mode):
    d = _copy_index(world, tmp_path)
    table = IndexTable(str(d))  # the query starts
    first = set(table.signature_files)
    _commit_subset(d, {"k00.trc", "k01.trc", "k02.trc", "k03.trc", "k04.trc"})
    newest = _commit_subset(d, {"k00.trc", "k03.trc"})
    assert not any(os.path.exists(f) for f in first)  # the handle's generation is gone
    with TestPipeline() as p:
        ranked = (p | beam.Create(_motions(world, ["k03.trc"])) | mt.MotionsToQueries()
                  | mt.RankQueries(table, top_k=10, force_mode=mode, shard_size=1, index_token=f"gone-{mode}"))
        got = ranked | beam.Map(lambda kr: (kr[0], kr[1]["clip_path"].rsplit("/", 1)[-1] if kr[0] == "result" else kr[1]))
        assert_that(got, equal_to([("result", "k03.trc"), ("result", "k00.trc")]))
    assert IndexTable(str(d)).generation == newest


def test_a_query_spanning_two_commits_completes_on_the_current_generation(world, tmp_path, monkeypatch):
    """The query job resolves the index, then (a hook on the worker's read) two commits delete
    that generation before the worker opens its files: the query completes, with the clips of
    the generation current when the worker read the table."""
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms import store

    d = _copy_index(world, tmp_path)
    started_on = tables.read_manifest(str(d))["generation"]
    real = store.read_stored_files  # the query worker's read of the whole table
    commits = []

    def two_commits_first(files, *a, **kw):
        if not commits:
            commits.append(_commit_subset(d, {f"k{i:02d}.trc" for i in range(6)}))
            commits.append(_commit_subset(d, {"k01.trc", "k02.trc", "k05.trc"}))
        return real(files, *a, **kw)

    monkeypatch.setattr(store, "read_stored_files", two_commits_first)
    job = QueryJob(index=str(d), queries=[str(world / "clips" / "k05.trc")], output=str(tmp_path / "q"), top_k=10,
                   force_mode="whole_index", metric="none")
    summary = run_query(job, PipelineOptions([]))
    assert len(commits) == 2 and started_on not in {m["generation"] for m in tables.generations(str(d))}
    assert summary["errors"] == 0 and summary["results"] == 3
    res = sorted(tables.read_table(str(tmp_path / "q"), "results").to_pylist(), key=lambda r: r["rank"])
    assert {os.path.basename(r["clip_path"]) for r in res} == {"k01.trc", "k02.trc", "k05.trc"}
    assert os.path.basename(res[0]["clip_path"]) == "k05.trc"


def test_a_broken_file_of_the_current_generation_is_not_retried_away(world, tmp_path):
    """Only a generation that moved on is re-read: a file missing from the current generation
    stays an error naming it."""
    d = _copy_index(world, tmp_path)
    table = IndexTable(str(d))
    os.remove(table.signature_files[0])
    with pytest.raises(tables.TableError, match=os.path.basename(table.signature_files[0])):
        IndexTable(str(d))
    from mocap_retrieval.transforms.index_table import load_stored
    from mocap_retrieval.transforms.store import read_tables

    with pytest.raises(tables.TableError, match=os.path.basename(table.signature_files[0])):
        load_stored(table, lambda t: read_tables(t.signature_files))


# --- version checks -----------------------------------------------------------------------------


def _rewrite_signature_version(index_dir, version):
    """Rewrites the signature files in place as if written by another signature version (the
    rows' signature_version and the schema metadata)."""
    for path in tables.current_files(str(index_dir)):
        t = pq.read_table(path)
        meta = dict(t.schema.metadata or {})
        meta[b"mocap_retrieval.signature_version"] = version.encode()
        col = t.schema.get_field_index("signature_version")
        t = t.set_column(col, t.schema.field(col), pa.array([version] * t.num_rows, pa.string())).replace_schema_metadata(meta)
        pq.write_table(t, path)


def test_an_index_of_another_signature_version_is_refused_naming_both(world, tmp_path, capsys):
    d = _copy_index(world, tmp_path)
    _rewrite_signature_version(d, "mocap-signature/0")
    with pytest.raises(TableVersionError) as exc:
        IndexTable(str(d))
    assert "'mocap-signature/0'" in str(exc.value) and repr(SIGNATURE_FORMAT_VERSION) in str(exc.value)
    capsys.readouterr()
    rc = cli_main(["query", "--index", str(d), "--queries", str(world / "clips" / "k00.trc"), "--output", str(tmp_path / "q")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "mocap-signature/0" in err[0] and SIGNATURE_FORMAT_VERSION in err[0] and "--incremental" in err[0]
    assert not (tmp_path / "q").exists() or not os.listdir(tmp_path / "q")  # before the pipeline started


def test_a_normalization_of_another_format_version_is_refused_naming_both(world, tmp_path, capsys):
    import json

    d = _copy_index(world, tmp_path)
    path = d / tables.read_manifest(str(d))["normalization"]
    data = json.loads(path.read_text())
    data["format"] = "mocap-normalization/0"
    path.write_text(json.dumps(data))
    with pytest.raises(TableVersionError, match="mocap-normalization/0.*" + NORMALIZATION_FORMAT_VERSION):
        IndexTable(str(d))
    capsys.readouterr()
    rc = cli_main(["evaluate", "--index", str(d), "--queries", str(world / "clips" / "k00.trc"), "--output", str(tmp_path / "e"),
                   "--labels", str(world / "labels.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "mocap-normalization/0" in err[0] and NORMALIZATION_FORMAT_VERSION in err[0], err


def test_incremental_reindexes_rows_of_another_signature_version(world, tmp_path):
    d = _copy_index(world, tmp_path)
    _rewrite_signature_version(d, "mocap-signature/0")
    assert cli_main(["index", "--input", str(world / "clips" / "*.trc"), "--output", str(d), "--incremental",
                     "--labels", str(world / "labels.csv")]) == 0
    table = IndexTable(str(d))
    assert table.signature_version == SIGNATURE_FORMAT_VERSION and table.rows == 12
    assert set(tables.read_table(str(d)).column("signature_version").to_pylist()) == {SIGNATURE_FORMAT_VERSION}
