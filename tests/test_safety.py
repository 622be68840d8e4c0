"""Issue 8: operator mistakes never destroy data; the commit path; the writer lock; readers
around commits; garbage of killed runs; broken files; options provenance; odd input entries."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main


def _clips(d, n=5):
    d.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        np.save(d / f"walk_{i}.npy", random_walk_clip(frames=60, joints=8, seed=i))
    return d


def _index(out, *inputs, extra=(), expect=0, capsys=None):
    argv = ["index", *sum((["--input", str(i)] for i in inputs), []), "--output", str(out), *extra]
    rc = cli_main(argv)
    assert rc == expect, (rc, argv)
    return rc


def _generation(out):
    return (tables.read_manifest(str(out)) or {}).get("generation")


def _paths(out):
    return sorted(os.path.basename(p) for p in tables.read_table(str(out)).column("source_path").to_pylist())


# --- data loss ---------------------------------------------------------------------------------


def test_mistyped_input_on_incremental_is_an_error_and_commits_nothing(tmp_path, capsys):
    clips = _clips(tmp_path / "mocap")
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    capsys.readouterr()
    _index(out, tmp_path / "mocpa" / "*.npy", extra=["--incremental"], expect=2)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mocpa" in err[0] and "no file" in err[0], err
    # with another pattern that matches: still an error (the CLI's check only warns), naming --allow-empty
    _index(out, clips / "*.npy", tmp_path / "mocpa" / "*.npy", extra=["--incremental"], expect=2)
    err = capsys.readouterr().err.strip().splitlines()
    assert "matched no file" in err[-1] and "--allow-empty" in err[-1], err
    assert _generation(out) == gen and len(_paths(out)) == 5
    assert not [n for n in os.listdir(out) if n.startswith((".staging", "_lock"))]


def test_allow_empty_accepts_a_pattern_that_matches_nothing(tmp_path):
    clips = _clips(tmp_path / "mocap", 2)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy", tmp_path / "nothing" / "*.bvh", extra=["--allow-empty"])
    assert len(_paths(out)) == 2


def test_a_listing_error_is_an_error_never_an_empty_match(tmp_path, monkeypatch, capsys):
    from mocap_retrieval.transforms.matching import InputMatchError, match_pattern

    clips = _clips(tmp_path / "mocap", 2)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    real = os.listdir

    def failing(path="."):
        if str(path).startswith(str(clips)):
            raise OSError(5, "Input/output error")
        return real(path)

    monkeypatch.setattr(os, "listdir", failing)
    with pytest.raises(InputMatchError, match="cannot list"):
        match_pattern(str(clips / "*.npy"), allow_empty=True)
    _index(out, clips / "*.npy", extra=["--incremental", "--allow-empty"], expect=2)
    assert "cannot list" in capsys.readouterr().err
    monkeypatch.setattr(os, "listdir", real)
    assert _generation(out) == gen and len(_paths(out)) == 2
    # a filesystem that cannot be listed at all (no such scheme here) is an error too
    with pytest.raises(InputMatchError, match="cannot list"):
        match_pattern("nosuchfs://bucket/*.bvh", allow_empty=True)


def test_incremental_refuses_to_drop_more_than_the_bound_unless_pruned(tmp_path, capsys):
    clips = _clips(tmp_path / "mocap")
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    os.remove(clips / "walk_0.npy")
    _index(out, clips / "*.npy", extra=["--incremental"])  # 1 of 5 = 20%: within the default bound
    assert len(_paths(out)) == 4
    gen = _generation(out)
    for i in (1, 2):
        os.remove(clips / f"walk_{i}.npy")
    capsys.readouterr()
    _index(out, clips / "*.npy", extra=["--incremental"], expect=2)  # 2 of 4 = 50%
    msg = capsys.readouterr().err
    assert "would drop 2 of 4 rows" in msg and "--prune" in msg, msg
    assert _generation(out) == gen and len(_paths(out)) == 4
    _index(out, clips / "*.npy", extra=["--incremental", "--max-delete-fraction", "0.6", "--keep-generations", "0"])
    assert len(_paths(out)) == 2
    os.remove(clips / "walk_3.npy")  # 1 of 2 = 50%
    _index(out, clips / "*.npy", extra=["--incremental", "--prune"])
    assert _paths(out) == ["walk_4.npy"]


def test_a_full_run_onto_a_table_is_bounded_too_unless_pruned(tmp_path, capsys):
    clips = _clips(tmp_path / "mocap")
    other = _clips(tmp_path / "other", 1)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    capsys.readouterr()
    # a non-incremental run with the wrong --input would replace 5 clips by 1
    _index(out, other / "*.npy", expect=2)
    err = [line for line in capsys.readouterr().err.strip().splitlines() if "error" in line]
    assert len(err) == 1 and "would drop 5 of 5 rows" in err[0] and "--prune" in err[0], err
    assert _generation(out) == gen and len(_paths(out)) == 5
    assert not [n for n in os.listdir(out) if n.startswith((".staging", "_lock"))]
    # within the bound (1 of 5): a full run commits without --prune
    os.remove(clips / "walk_0.npy")
    _index(out, clips / "*.npy")
    assert len(_paths(out)) == 4 and _generation(out) != gen
    # --prune confirms the replacement
    _index(out, other / "*.npy", extra=["--prune"])
    assert _paths(out) == ["walk_0.npy"] and "other" in tables.read_table(str(out)).column("source_path")[0].as_py()


def test_previous_generation_is_kept_and_can_be_restored(tmp_path):
    clips = _clips(tmp_path / "mocap", 3)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    first = _generation(out)
    os.remove(clips / "walk_0.npy")
    _index(out, clips / "*.npy", extra=["--incremental", "--prune"])
    assert [m["generation"] for m in tables.generations(str(out))][0] == first
    tables.rollback(str(out), first)
    assert _generation(out) == first and len(_paths(out)) == 3
    # --keep-generations 2: two previous generations stay (the first run drops the rolled-back walk_0)
    for _ in range(3):
        _index(out, clips / "*.npy", extra=["--keep-generations", "2", "--prune"])
    gens = tables.generations(str(out))
    assert len(gens) == 3 and gens[-1]["generation"] == _generation(out)
    for m in gens:  # every kept generation is complete
        for names in m["files"].values():
            assert all((out / n).exists() for n in names)


# --- the commit path: injected failures, the lock ------------------------------------------------


def _stage_generation(out, rows: int) -> str:
    """A staged generation holding the first `rows` signature rows of the current table."""
    import pyarrow.parquet as pq

    gen = tables.new_generation()
    stage = tables.staging_dir(str(out), gen)
    os.makedirs(stage)
    manifest = tables.read_manifest(str(out))
    for t in tables.TABLES:
        table = tables.read_table(str(out), t)
        pq.write_table(table.slice(0, rows) if t == "signatures" else table, os.path.join(stage, f"{t}-{gen}-00000-of-00001.parquet"))
    shutil.copy(out / manifest["normalization"], os.path.join(stage, f"normalization-{gen}.json"))
    return gen


class _Failing:
    """Wraps FileSystems.<op> so that its k-th call raises (a flaky remote filesystem)."""

    def __init__(self, monkeypatch, op, k):
        from apache_beam.io.filesystems import FileSystems

        self.real, self.k, self.calls, self.fired = getattr(FileSystems, op), k, 0, False

        def wrapper(*a, **kw):
            self.calls += 1
            if self.calls == self.k:
                self.fired = True
                raise OSError(f"injected {op} failure")
            return self.real(*a, **kw)

        monkeypatch.setattr(FileSystems, op, wrapper)


@pytest.mark.parametrize("op", ["match", "create", "rename", "delete", "open", "exists"])
def test_any_failure_on_the_commit_path_leaves_the_last_complete_table(op, tmp_path, monkeypatch):
    clips = _clips(tmp_path / "mocap", 4)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    _index(out, clips / "*.npy")  # a previous generation, which the next commit deletes
    committed = _paths(out)
    for k in range(1, 200):
        gen = _stage_generation(out, 2)
        with monkeypatch.context() as m:
            fail = _Failing(m, op, k)
            try:
                manifest = tables.commit_tables(str(out), gen, expected_base=_generation(out))
                raised = False
            except Exception:
                raised = True
        # readers (no injection) see exactly the last complete table
        assert len(_paths(out)) == (len(committed) if raised else 2), (op, k)
        if not raised:
            assert _generation(out) == gen
            if fail.fired:  # only deletion of old generations can fail after the switch
                assert manifest.get("cleanup_errors"), (op, k)
            committed = _paths(out)
        tables.clean_stale(str(out))  # what the next run does first
        names = set(os.listdir(out))
        referenced = {n for m in tables.generations(str(out)) for ns in m["files"].values() for n in ns}
        parquet = {n for n in names if n.endswith(".parquet")}
        assert parquet == referenced and not [n for n in names if n.startswith((".staging", "._table"))], (op, k, names)
        if not fail.fired:
            break
    else:
        pytest.fail("the commit never succeeded")
    assert k > 1, f"{op} is never called on the commit path"


def test_a_second_writer_gets_a_clear_error(tmp_path, capsys):
    clips = _clips(tmp_path / "mocap", 2)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    with tables.table_lock(str(out)):
        capsys.readouterr()
        _index(out, clips / "*.npy", expect=2)
        err = capsys.readouterr().err
        assert "is locked by index run" in err and f"pid {os.getpid()}" in err, err
    assert _generation(out) == gen
    _index(out, clips / "*.npy")  # released


def test_a_dead_runs_lock_is_taken_over(tmp_path):
    import socket
    import subprocess
    import sys

    clips = _clips(tmp_path / "mocap", 2)
    out = tmp_path / "idx"
    out.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True).stdout.strip()
    (out / tables.LOCK).write_text(json.dumps({"host": socket.gethostname(), "pid": int(dead), "time_s": 0 + __import__("time").time()}))
    _index(out, clips / "*.npy")
    assert not (out / tables.LOCK).exists()


def test_commit_refuses_when_the_table_moved_on(tmp_path):
    clips = _clips(tmp_path / "mocap", 3)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    gen = _generation(out)
    staged = _stage_generation(out, 1)
    with pytest.raises(tables.CommitRefused, match="changed during this run"):
        tables.commit_tables(str(out), staged, expected_base="g20000101T000000-aaaaaa")
    assert _generation(out) == gen and len(_paths(out)) == 3


def test_a_writer_that_commits_while_another_stages_wins_and_the_other_refuses(tmp_path, monkeypatch):
    """Two writers without a working lock (an object store has no exclusive create): B started
    from the same generation as A, and A switches `_table.json` while B moves its files in. B's
    check immediately before its own switch refuses; A's table stays current and complete."""
    clips = _clips(tmp_path / "mocap", 3)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    base = _generation(out)
    a, b = _stage_generation(out, 1), _stage_generation(out, 2)
    real = tables.write_durable
    state = {"a_committed": False}

    def write_durable(path, body):
        if os.path.basename(str(path)) == f".{tables.MANIFEST}.{b}" and not state["a_committed"]:
            state["a_committed"] = True
            tables.commit_tables(str(out), a, expected_base=base)  # A wins the race
        return real(path, body)

    monkeypatch.setattr(tables, "write_durable", write_durable)
    with pytest.raises(tables.CommitRefused, match="changed during this run"):
        tables.commit_tables(str(out), b, expected_base=base)
    assert state["a_committed"] and _generation(out) == a and len(_paths(out)) == 1
    monkeypatch.setattr(tables, "write_durable", real)
    tables.clean_stale(str(out))  # what the next run does first: B's moved-in files are gone
    referenced = {n for m in tables.generations(str(out)) for ns in m["files"].values() for n in ns}
    assert {n for n in os.listdir(out) if n.endswith(".parquet")} == referenced
    assert not [n for n in os.listdir(out) if b in n]


# --- readers around commits -----------------------------------------------------------------------


def _small_index(tmp_path, n=4):
    clips = _clips(tmp_path / "mocap", n)
    out = tmp_path / "idx"
    _index(out, clips / "*.npy")
    return clips, out


def test_a_query_running_across_a_commit_completes(tmp_path, monkeypatch):
    """The query lists the index's files, then (delayed open) a commit replaces the table before
    the worker opens them: the query still ranks against the generation it started on."""
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.pipelines.query import QueryJob, run_query
    from mocap_retrieval.transforms import store

    clips, out = _small_index(tmp_path)
    _index(out, clips / "*.npy")  # an older generation, deleted by the commit below
    started_on = _generation(out)
    real = store.read_stored_files  # the query worker's read of the whole table
    commits = []

    def delayed(files, *a, **kw):
        if not commits:
            gen = _stage_generation(out, 1)
            commits.append(tables.commit_tables(str(out), gen))
        return real(files, *a, **kw)

    monkeypatch.setattr(store, "read_stored_files", delayed)
    job = QueryJob(index=str(out), queries=[str(clips / "walk_0.npy")], output=str(tmp_path / "q"), top_k=10,
                   force_mode="whole_index")
    summary = run_query(job, PipelineOptions([]))
    assert commits and _generation(out) != started_on
    assert summary["results"] == 4 and summary["errors"] == 0  # the 4 clips of the generation it started on


def test_read_table_retries_on_the_current_manifest_when_a_file_vanished(tmp_path, monkeypatch):
    clips, out = _small_index(tmp_path, 3)
    stale = tables.current_files(str(out))
    _index(out, clips / "*.npy")
    _index(out, clips / "*.npy")  # `stale` is gone now
    assert not os.path.exists(stale[0])
    real = tables.current_files
    calls = []

    def first_stale(directory, table="signatures"):
        calls.append(table)
        return stale if len(calls) == 1 else real(directory, table)

    monkeypatch.setattr(tables, "current_files", first_stale)
    assert tables.read_table(str(out)).num_rows == 3 and len(calls) == 2


# --- garbage of killed runs, durability ---------------------------------------------------------


def test_the_next_run_removes_what_killed_runs_left(tmp_path):
    clips, out = _small_index(tmp_path, 3)
    gen = _generation(out)
    dead = "g20000101T000000-dead00"
    (out / f".staging-{dead}" / f".tmp-{dead}").mkdir(parents=True)
    (out / f".staging-{dead}" / f".tmp-{dead}" / "signatures-partial.parquet").write_bytes(b"\0" * 100_000)
    (out / f".staging-{dead}" / f"signatures-{dead}-00000-of-00001.parquet").write_bytes(b"PAR1")
    (out / f"._table.json.{dead}").write_text("{")
    (out / f"normalization-{dead}.json").write_text("{}")
    (out / f"signatures-{dead}-00000-of-00001.parquet").write_bytes(b"PAR1")  # moved in, never switched
    (out / f"{tables.HISTORY_PREFIX}{dead}.json").write_text('{"generation": "' + dead)  # torn
    _index(out, clips / "*.npy", extra=["--incremental"])
    names = set(os.listdir(out))
    assert not [n for n in names if dead in n], names
    assert tables.read_table(str(out)).num_rows == 3 and gen in {m["generation"] for m in tables.generations(str(out))}


def test_a_failed_run_removes_its_own_staging(tmp_path, monkeypatch):
    from mocap_retrieval.pipelines import index as index_pipeline

    clips, out = _small_index(tmp_path, 2)
    gen = _generation(out)

    def boom(*a, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(index_pipeline, "write_normalization", boom)
    with pytest.raises(OSError, match="disk full"):
        index_pipeline.run_index(index_pipeline.IndexJob(inputs=[str(clips / "*.npy")], output=str(out)))
    assert _generation(out) == gen
    assert not [n for n in os.listdir(out) if n.startswith((".staging", "_lock", "._table"))]


def test_commit_fsyncs_files_and_the_directory(tmp_path, monkeypatch):
    clips, out = _small_index(tmp_path, 2)
    synced = []
    real = os.fsync

    def record(fd):
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        return real(fd)

    monkeypatch.setattr(os, "fsync", record)
    gen = _stage_generation(out, 1)
    tables.commit_tables(str(out), gen)
    names = {os.path.basename(p) for p in synced}
    assert f"._table.json.{gen}" in names and f"{tables.HISTORY_PREFIX}{gen}.json" in names
    assert any(n.startswith(f"signatures-{gen}") for n in names) and f"normalization-{gen}.json" in names
    assert str(out) in synced, "the directory entry of the renamed manifest"


# --- broken files -------------------------------------------------------------------------------


def _truncate(path, keep=100):
    data = open(path, "rb").read()
    open(path, "wb").write(data[:keep])


def test_a_truncated_parquet_file_is_named_and_incremental_repairs_it(tmp_path, capsys):
    clips, out = _small_index(tmp_path, 3)
    full = _paths(out)
    broken = tables.current_files(str(out))[0]
    _truncate(broken)
    capsys.readouterr()
    assert cli_main(["query", "--index", str(out), "--queries", str(clips / "walk_0.npy"), "--output", str(tmp_path / "q")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert os.path.basename(broken) in err[-1] and not [e for e in err if "Traceback" in e], err  # one line names it
    with pytest.raises(tables.TableError, match=os.path.basename(broken)):
        tables.read_table(str(out))
    _index(out, clips / "*.npy", extra=["--incremental"])
    assert _paths(out) == full


def test_a_truncated_manifest_is_named_and_incremental_repairs_it(tmp_path, capsys):
    clips, out = _small_index(tmp_path, 3)
    _truncate(out / "_table.json", 20)
    capsys.readouterr()
    assert cli_main(["query", "--index", str(out), "--queries", str(clips / "walk_0.npy"), "--output", str(tmp_path / "q")]) != 0
    assert "_table.json" in capsys.readouterr().err
    _index(out, clips / "*.npy", extra=["--incremental"])
    assert len(_paths(out)) == 3 and json.loads((out / "_table.json").read_text())["generation"]


def test_a_missing_normalization_file_is_named(tmp_path, capsys):
    clips, out = _small_index(tmp_path, 2)
    norm = tables.read_manifest(str(out))["normalization"]
    os.remove(out / norm)
    assert cli_main(["query", "--index", str(out), "--queries", str(clips / "walk_0.npy"), "--output", str(tmp_path / "q")]) != 0
    assert norm in capsys.readouterr().err
    _index(out, clips / "*.npy", extra=["--incremental"])
    assert tables.read_normalization(str(out))


def test_a_nan_signature_never_gets_into_a_table(monkeypatch):
    from mocap_retrieval.transforms import rows as rows_mod
    from mocap_retrieval.transforms.motion import Motion, MotionError
    from mocap_retrieval.transforms.rows import LabelInfo, Provenance, signature_row

    real = rows_mod.compute_signatures

    def poisoned(motion, configs):
        sigs = real(motion, configs)
        for s in sigs.values():
            if not isinstance(s, MotionError):
                s.features[0, 0] = np.nan
        return sigs

    monkeypatch.setattr(rows_mod, "compute_signatures", poisoned)
    m = Motion(positions=random_walk_clip(frames=60, joints=8), fps=30.0, joint_names=tuple(f"j{i}" for i in range(8)), source="x.npy", format="npy")
    with pytest.raises(MotionError, match="non-finite"):
        signature_row(m, Provenance("x.npy", "x.npy", 1, 0.0, "ab" * 32), LabelInfo(), tables.datetime.datetime.now(tables.datetime.timezone.utc))


def test_incremental_reindexes_a_stored_nan_row(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    clips, out = _small_index(tmp_path, 3)
    path = tables.current_files(str(out))[0]
    t = pq.read_table(path)
    col = t.column("generic_features").to_pylist()
    col[0] = [float("nan")] * len(col[0])
    t = t.set_column(t.schema.get_field_index("generic_features"), t.schema.field("generic_features"), pa.array(col, pa.list_(pa.float32())))
    pq.write_table(t, path)
    _index(out, clips / "*.npy", extra=["--incremental"])
    from mocap_retrieval.transforms.rows import row_is_finite

    assert all(row_is_finite(r) for r in tables.read_table(str(out)).to_pylist())


# --- options provenance ---------------------------------------------------------------------------


def _write_bvh(path, frames=60, seed=0):
    rng = np.random.default_rng(seed)
    head = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 20 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Head
    {
      OFFSET 0 20 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 10 0
      }
    }
  }
  JOINT Leg
  {
    OFFSET 10 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
"""
    vals = np.cumsum(rng.normal(size=(frames, 15)), axis=0)
    body = f"Frames: {frames}\nFrame Time: 0.033333\n" + "\n".join(" ".join(f"{v:.4f}" for v in row) for row in vals) + "\n"
    path.write_text(head + body)


def test_incremental_reindexes_rows_made_with_other_reader_options_or_limits(tmp_path):
    d = tmp_path / "mocap"
    d.mkdir()
    for i in range(2):
        _write_bvh(d / f"b{i}.bvh", seed=i)
    out = tmp_path / "idx"
    _index(out, d / "*.bvh", extra=["--bvh-units", "cm"])
    assert set(tables.read_table(str(out)).column("unit_scale").to_pylist()) == {0.01}
    _index(out, d / "*.bvh", extra=["--incremental", "--bvh-units", "m"])
    assert set(tables.read_table(str(out)).column("unit_scale").to_pylist()) == {1.0}
    # a limit that made error rows: raising it re-indexes them
    _index(out, d / "*.bvh", extra=["--incremental", "--bvh-units", "m", "--max-frames", "10"])
    assert tables.read_table(str(out)).num_rows == 0 and tables.read_table(str(out), "errors").num_rows == 2
    _index(out, d / "*.bvh", extra=["--incremental", "--bvh-units", "m"])
    assert tables.read_table(str(out)).num_rows == 2 and tables.read_table(str(out), "errors").num_rows == 0


def test_incremental_relabels_reused_rows_when_the_labels_change(tmp_path):
    clips, out = _small_index(tmp_path, 2)
    before = {r["source_path"]: r["time_indexed"] for r in tables.read_table(str(out)).to_pylist()}
    labels = tmp_path / "labels.csv"
    labels.write_text("path,label,performer\nwalk_0.npy,walk,p1\n")
    _index(out, clips / "*.npy", extra=["--incremental", "--labels", str(labels)])
    rows = {os.path.basename(r["source_path"]): r for r in tables.read_table(str(out)).to_pylist()}
    assert rows["walk_0.npy"]["label"] == "walk" and rows["walk_0.npy"]["performer"] == "p1" and rows["walk_1.npy"]["label"] is None
    assert {r["source_path"]: r["time_indexed"] for r in rows.values()} == before, "relabelled, not re-read"


# --- odd input entries ------------------------------------------------------------------------------


@pytest.fixture
def hang_guard():
    import signal

    def fail(*_):
        raise TimeoutError("hung (opened a FIFO?)")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(120)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def test_odd_entries_become_error_rows_and_the_job_goes_on(tmp_path, hang_guard):
    d = _clips(tmp_path / "mocap", 2)
    os.mkfifo(d / "pipe.bvh")
    os.mkfifo(d / "pipe.zip")
    os.symlink(d / "nowhere.npy", d / "dangling.npy")
    os.symlink("loop.npy", d / "loop.npy")
    os.symlink(".", d / "up")  # a folder that contains itself
    bad = os.fsencode(str(d)) + b"/bad\xff.npy"
    with open(bad, "wb") as f:
        np.save(f, random_walk_clip(frames=60, joints=8, seed=7))
    linked = tmp_path / "more"
    _clips(linked, 1)
    os.rename(linked / "walk_0.npy", linked / "other.npy")
    os.symlink(linked, d / "linked")
    out = tmp_path / "idx"
    _index(out, d / "**")
    sig = sorted(p.replace(str(d) + "/", "") for p in tables.read_table(str(out)).column("source_path").to_pylist())
    err = {r["source_path"].replace(str(d) + "/", ""): r for r in tables.read_table(str(out), "errors").to_pylist()}
    assert sig == ["linked/other.npy", "walk_0.npy", "walk_1.npy"]
    assert {"pipe.bvh", "pipe.zip", "dangling.npy", "loop.npy", "up", "bad\\xff.npy"} <= set(err), sorted(err)
    assert all(r["stage"] == "match" and r["error_kind"] == "io_error" for r in err.values())
    assert "FIFO" in err["pipe.bvh"]["message"] and "not valid UTF-8" in err["bad\\xff.npy"]["message"]


def test_glob_characters_in_folder_names_do_not_hide_a_skeleton(mocap_dir, tmp_path):
    d = tmp_path / "glob[1]" / "HDM_[bd]"
    d.mkdir(parents=True)
    shutil.copy(mocap_dir / "hdm05" / "bd" / "HDM_bd.asf", d)
    shutil.copy(mocap_dir / "hdm05" / "bd" / "HDM_bd_depositFloorR_001_120.amc", d)
    out = tmp_path / "idx"
    _index(out, tmp_path / "glob*" / "**.amc")
    assert tables.read_table(str(out)).num_rows == 1, tables.read_table(str(out), "errors").to_pylist()


# --- kill -9, dead workers ------------------------------------------------------------------------


def _kill_env(tmp_path, spec, scope="main"):
    import importlib.util
    import sys

    from conftest import REPO

    mod_spec = importlib.util.spec_from_file_location("kill_sweep", REPO / "bench" / "kill_sweep.py")
    kill_sweep = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(kill_sweep)
    inject = tmp_path / "inject"
    inject.mkdir(exist_ok=True)
    (inject / "sitecustomize.py").write_text(kill_sweep.SITECUSTOMIZE)
    env = dict(os.environ, PYTHONPATH=f"{inject}:{os.environ.get('PYTHONPATH', '')}", MOCAP_KILL_AT=spec, MOCAP_KILL_SCOPE=scope)
    env.pop("MOCAP_KILL_MAIN_PID", None)
    return env, [sys.executable, "-m", "mocap_retrieval.pipelines.cli"]


@pytest.mark.parametrize("spec", ["rename:1", "rename:3", "create:4"])
def test_kill_9_during_a_run_leaves_a_readable_table_and_the_next_run_converges(spec, tmp_path):
    import subprocess

    clips, out = _small_index(tmp_path, 3)
    first = _paths(out)
    os.remove(clips / "walk_0.npy")
    env, cli = _kill_env(tmp_path, spec)
    r = subprocess.run([*cli, "index", "--incremental", "--input", str(clips / "*.npy"), "--output", str(out), "--max-delete-fraction", "0.5"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == -9, (spec, r.returncode, r.stderr[-1500:])
    assert _paths(out) in (first, first[1:])  # the last complete generation, whichever it is
    _index(out, clips / "*.npy", extra=["--incremental", "--max-delete-fraction", "0.5"])
    assert _paths(out) == first[1:]
    assert not [n for n in os.listdir(out) if n.startswith((".staging", "._table", "_lock"))]


def test_a_worker_killed_in_finalize_fails_the_job_within_seconds(tmp_path):
    import subprocess
    import time

    clips, out = _small_index(tmp_path, 2)
    gen = _generation(out)
    env, cli = _kill_env(tmp_path, "rename:1", scope="workers")  # the first rename in a worker: Finalize
    t0 = time.monotonic()
    try:
        r = subprocess.run([*cli, "index", "--input", str(clips / "*.npy"), "--output", str(out),
                            "--direct_running_mode=multi_processing", "--direct_num_workers=2"],
                           env=env, capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("the job hangs after a worker died")
    assert r.returncode == 1, (r.returncode, r.stderr[-1500:])
    assert "worker process died" in r.stderr
    assert time.monotonic() - t0 < 200
    assert _generation(out) == gen and not (out / tables.LOCK).exists()
    assert not [n for n in os.listdir(out) if n.startswith(".staging")]


def test_a_stored_nan_row_does_not_break_queries():
    import pyarrow as pa

    from mocap_retrieval.transforms.store import StoredIndex

    rows = []
    for i in range(3):
        feats = np.random.default_rng(i).uniform(0.1, 1, size=(4, 22)).astype(np.float32)
        feats = feats[np.argsort(feats[:, 0])]
        if i == 1:
            feats[2, 5] = np.nan
        rows.append({"clip_id": f"c{i}", "source_path": f"p{i}", "label": None, "performer": None, "dataset": None,
                     "generic_rows": 4, "generic_features": feats.reshape(-1).tolist(), "generic_histogram": [0.05] * 20})
    t = pa.Table.from_pylist(rows)
    idx = StoredIndex(t, None)
    assert list(idx.index.members["generic"]) == [0, 2]


def test_a_fifo_in_the_query_pattern_is_an_error_row(tmp_path, hang_guard):
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.pipelines.query import QueryJob, run_query

    clips, out = _small_index(tmp_path, 2)
    q = tmp_path / "queries"
    q.mkdir()
    shutil.copy(clips / "walk_0.npy", q)
    os.mkfifo(q / "cam.mp4")
    os.mkfifo(q / "frames.zip")
    summary = run_query(QueryJob(index=str(out), queries=[str(q / "*")], output=str(tmp_path / "res")), PipelineOptions([]))
    errors = {os.path.basename(r["source_path"]): r for r in tables.read_table(str(tmp_path / "res"), "errors").to_pylist()}
    assert summary["queries"] == 1 and set(errors) == {"cam.mp4", "frames.zip"}
    assert all("FIFO" in r["message"] for r in errors.values())


def test_a_folder_given_as_input_says_how_to_match_its_files(tmp_path):
    from mocap_retrieval.transforms.matching import InputMatchError, match_pattern

    d = _clips(tmp_path / "mocap", 1)
    with pytest.raises(InputMatchError, match=r"is a folder.*mocap/\*\*"):
        match_pattern(str(d))
    assert [os.path.basename(f.path) for f in match_pattern(str(d / "**"))] == ["walk_0.npy"]



# --- exit status: no native pool thread outlives main ---------------------------------------------

_THREADS_CHILD = r"""
import json, os, sys
import numpy, scipy.linalg, scipy.special, pyarrow, pyarrow.parquet  # native libraries and their own threads
from mocap_retrieval.pipelines.cli import main

def native_threads():
    return sorted(os.listdir("/proc/self/task"), key=int)

before = native_threads()
rc = main(sys.argv[1:])
after = native_threads()
new = [t for t in after if t not in before]
print(json.dumps({"rc": rc, "before": len(before), "new": len(new)}))
"""


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc to count native threads")
def test_no_native_pool_thread_outlives_the_index_command(tmp_path):
    """Arrow's pool threads started by a threaded Parquet read (the learned metric's fit read the
    staged table that way) were alive when main returned, and a joinable std::thread torn down
    at exit aborts the process: `terminate called without an active exception`, exit 134 after
    a committed run (apache/arrow#34314). Every native thread the run starts must be gone
    (gRPC's and Beam's are; OpenBLAS and jemalloc threads start at import, before the count)."""
    import subprocess
    import sys

    clips = _clips(tmp_path / "mocap", 6)
    labels = tmp_path / "labels.csv"
    labels.write_text("path,label\n" + "".join(f"walk_{i}.npy,{'abc'[i // 2]}\n" for i in range(6)))
    out = tmp_path / "idx"
    runs = {
        "index": ["index", "--input", str(clips / "*.npy"), "--labels", str(labels), "--output", str(out)],
        # a watcher started on a committed table reads it first (its listing state)
        "index --watch": ["index", "--watch", "--input", str(clips / "*.npy"), "--output", str(out), "--poll-interval", "0.5",
                          "--max-duration", "2"],
    }
    for what, argv in runs.items():
        r = subprocess.run([sys.executable, "-c", _THREADS_CHILD, *argv], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (what, r.stderr[-2000:])
        got = json.loads(r.stdout.strip().splitlines()[-1])
        assert got["rc"] == 0 and len(_paths(out)) == 6, (what, got)  # committed; --metric auto read the staged table to fit
        assert got["new"] == 0, f"{what}: {got['new']} native threads started by the run are alive when main returns: {got}"


def test_relative_patterns_match_as_the_job_does(tmp_path, monkeypatch):
    """`--input '*.npy'` (no folder) was refused by the CLI's check ("matches no file") and
    `./*.npy` passed the check but the job matched nothing: both spellings match, and the
    check uses the job's own matching."""
    from mocap_retrieval.pipelines.cli import UsageError, check_patterns
    from mocap_retrieval.transforms.matching import match_pattern

    d = _clips(tmp_path / "mocap", 2)
    monkeypatch.chdir(d)
    assert [f.path for f in match_pattern("*.npy")] == ["walk_0.npy", "walk_1.npy"]
    assert [f.path for f in match_pattern("./*.npy")] == ["./walk_0.npy", "./walk_1.npy"]
    assert check_patterns("--input", ["*.npy"]) == ["walk_0.npy", "walk_1.npy"]
    assert check_patterns("--input", ["./*.npy"]) == ["./walk_0.npy", "./walk_1.npy"]
    with pytest.raises(UsageError, match="matches no file"):
        check_patterns("--input", ["*.bvh"])
