"""Scale out unchanged: the same CLI job on several Beam runners gives the same tables, row for row.

Runner matrix (RUNNER_ARGS below; extend JOBS with another subcommand to put it on every runner):

    direct               DirectRunner in-process (the reference)
    direct-multiprocess  DirectRunner, --direct_running_mode=multi_processing --direct_num_workers=2
    dask                 DaskRunner on a dask.distributed.LocalCluster of 2 worker processes
    portable             PortableRunner, embedded job service, LOOPBACK workers

The DaskRunner of Beam 2.78 computes only the last applied transform (see deploy/README.md,
"Runner notes"); the tests below check that both tables are complete there and that a failure
anywhere upstream of the sink fails the job, and they pin down where a failure is NOT seen.
"""

from __future__ import annotations

import datetime
import os
from pathlib import Path

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions

from conftest import RUNNERS, SHARED, random_walk_clip, write_keypoint_query, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main
from mocap_retrieval.transforms.index import IndexMotionFiles, WriteIndexTables

FIXED_TIME = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)
DASK_RUNNER = "apache_beam.runners.dask.dask_runner.DaskRunner"

# Beam arguments per runner; "{dask}" is replaced by the LocalCluster's scheduler address.
RUNNER_ARGS = {
    "direct": RUNNERS["direct"],
    "direct-multiprocess": RUNNERS["direct-multiprocess"],
    # --dask_npartitions: the DaskRunner turns Reshuffle into a no-op, so the partitions of the
    # first Create (one element per --input pattern) are all the parallelism there is.
    "dask": [f"--runner={DASK_RUNNER}", "--dask_client_address={dask}", "--dask_npartitions=2"],
    "portable": ["--runner=PortableRunner", "--job_endpoint=embed", "--environment_type=LOOPBACK"],
}
SLOW = {"dask", "portable", "direct-multiprocess"}


def runner_params(names=tuple(RUNNER_ARGS), marks=None):
    marks = marks or {}
    return [pytest.param(n, id=n, marks=[*([pytest.mark.slow] if n in SLOW else []), *marks.get(n, [])]) for n in names]


# ---------------------------------------------------------------------------------------------
# Helpers (for any CLI subcommand that writes tables into --output)


@pytest.fixture(scope="module")
def dask_cluster():
    distributed = pytest.importorskip("dask.distributed", reason="apache-beam[dask] is not installed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    client = distributed.Client(cluster, set_as_default=False)
    yield cluster, client
    client.close()
    cluster.close()


@pytest.fixture
def beam_args_for(request):
    """runner name -> its Beam arguments (starts the Dask cluster only when a Dask case asks)."""

    def _args(runner: str) -> list[str]:
        args = RUNNER_ARGS[runner]
        if runner == "dask":
            cluster, _ = request.getfixturevalue("dask_cluster")
            args = [a.replace("{dask}", cluster.scheduler_address) for a in args]
        return list(args)

    return _args


def _close_dask_clients():
    """The DaskRunner opens a Client per run and never closes it; close them so that the
    cluster shuts down without 30 s of reconnect attempts."""
    try:
        from distributed.client import _global_clients
    except ImportError:
        return
    for c in list(_global_clients.values()):
        c.close()


def run_cli_job(argv: list[str], beam_args: list[str], output: str, table_names=("signatures", "errors")) -> dict[str, list[dict]]:
    """Runs `mocap-retrieval <argv> <beam_args>` in-process; returns {table: rows sorted canonically}."""
    try:
        assert cli_main([*argv, *beam_args]) == 0
    finally:
        if any(a.startswith(f"--runner={DASK_RUNNER}") for a in beam_args):
            _close_dask_clients()
    return {t: sorted_rows(tables.read_table(output, t).to_pylist()) for t in table_names}


def sorted_rows(rows: list[dict]) -> list[dict]:
    return sorted(rows, key=lambda r: repr(sorted(r.items())))


# ---------------------------------------------------------------------------------------------
# Data and jobs


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """Two folders (two --input patterns, so two Dask partitions): 7 clips, 2 error rows."""
    d = tmp_path_factory.mktemp("runners") / "archive"
    for sub, seed in (("a", 0), ("b", 10)):
        (d / sub).mkdir(parents=True)
        for i in range(3):
            np.save(d / sub / f"walk_{sub}{i}.npy", random_walk_clip(seed=seed + i))
    write_trc(d / "a" / "kinect_0.trc", random_walk_clip(frames=90, joints=20, seed=7))
    (d / "b" / "broken.bvh").write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
    (d / "a" / "notes.csv").write_text("path,label\n")
    return d


EXPECTED_COUNTS = {"signatures": 7, "errors": 2}


def index_argv(archive: Path, out: Path) -> list[str]:
    return ["index", "--input", str(archive / "a" / "**"), "--input", str(archive / "b" / "**"), "--output", str(out), "--indexed-at", FIXED_TIME.isoformat()]


def index_incremental_argv(archive: Path, out: Path) -> list[str]:
    """--incremental over a table of folder a only: a's rows are reused, b's are new (existing
    rows come in through Create(paths) | ReadAllFromParquet, the join through CoGroupByKey)."""
    import shutil

    base = archive.parent / "base-index"
    if not base.exists():
        run_cli_job(["index", "--input", str(archive / "a" / "**"), "--output", str(base), "--indexed-at", FIXED_TIME.isoformat()], [], str(base))
    shutil.copytree(base, out)
    later = (FIXED_TIME + datetime.timedelta(days=1)).isoformat()
    return ["index", "--incremental", "--input", str(archive / "a" / "**"), "--input", str(archive / "b" / "**"), "--output", str(out), "--indexed-at", later]


LIFTER = SHARED / "models" / "lifter"
HAS_LIFTER = LIFTER.is_dir() and any(LIFTER.glob("*.onnx"))
NO_LIFTER = f"no lifter model at {LIFTER} (../shared absent): the keypoint query is left out of the query job"




def query_argv(archive: Path, out: Path) -> list[str]:
    """MoCap queries (the 4 clips of folder a) and, where the lifter model is
    there, a 2D keypoint .npz, against the index of the whole archive; sharded (3 clips per
    shard: Reshuffle, side input, CombinePerKey, CoGroupByKey) with the coarse stage (K=2 < shard)."""
    idx = archive.parent / "query-index"
    if not idx.exists():
        run_cli_job(index_argv(archive, idx), [], str(idx))
    # (no non-clip query files: a query's error rows carry the time of the run, the query CLI has no --indexed-at)
    argv = ["query", "--index", str(idx), "--queries", str(archive / "a" / "*.npy"), "--queries", str(archive / "a" / "*.trc"), "--output", str(out),
            "--top-k", "3", "--shard-size", "3", "--shortlist", "2"]
    if HAS_LIFTER:
        kp = archive.parent / "keypoint-queries"
        if not kp.exists():
            kp.mkdir()
            write_keypoint_query(kp / "openpose_like.npz")
        argv += ["--queries", str(kp / "*.npz")]
    return argv


QUERY_COUNTS = {"results": 3 * (4 + HAS_LIFTER), "errors": 0}

# job name -> (argv builder(archive, output dir), output tables, expected row counts).
# The lead adds "query" here; every runner in RUNNER_ARGS then runs it too.
JOBS = {
    "index": (index_argv, ("signatures", "errors"), EXPECTED_COUNTS),
    "index-incremental": (index_incremental_argv, ("signatures", "errors"), EXPECTED_COUNTS),
    "query": (query_argv, ("results", "errors"), QUERY_COUNTS),
}


@pytest.fixture(scope="module")
def reference(archive, tmp_path_factory):
    """The in-process DirectRunner's tables, per job."""
    out = {}
    for name, (argv, table_names, counts) in JOBS.items():
        d = tmp_path_factory.mktemp(f"ref-{name}") / "out"
        out[name] = run_cli_job(argv(archive, d), [], str(d), table_names)
        assert {t: len(rows) for t, rows in out[name].items()} == counts, "the reference run itself is incomplete"
    return out


# ---------------------------------------------------------------------------------------------
# Same rows on every runner


@pytest.mark.parametrize("runner", runner_params([n for n in RUNNER_ARGS if n != "direct"]))
@pytest.mark.parametrize("job", list(JOBS))
def test_same_tables_on_every_runner(job, runner, archive, reference, beam_args_for, tmp_path):
    argv, table_names, counts = JOBS[job]
    out = tmp_path / "out"
    got = run_cli_job(argv(archive, out), beam_args_for(runner), str(out), table_names)
    # counts first: a table silently left unwritten (the DaskRunner's last-transform-only
    # behaviour with two sinks) shows up here as 0 rows
    assert {t: len(rows) for t, rows in got.items()} == counts
    for t in table_names:
        assert got[t] == reference[job][t], f"{t} differs on {runner}"
    manifest = tables._read_manifest(str(out))
    for t in table_names:
        assert manifest["files"][t], f"no {t} file committed"
        assert all(n.startswith(f"{t}-{manifest['generation']}-") for n in manifest["files"][t])
    assert not [p for p in os.listdir(out) if p.startswith(".")], "staging or temporary files left behind"


@pytest.mark.slow
def test_dask_work_runs_in_more_than_one_worker_process(archive, beam_args_for, dask_cluster, tmp_path):
    """The scheduler's task stream says which worker ran each task; client.run maps workers to
    PIDs. The DoFn tasks (apply_dofn_to_bundle) must have run in >= 2 worker processes, none of
    them this test's process."""
    from distributed import get_task_stream

    cluster, client = dask_cluster
    out = tmp_path / "out"
    with get_task_stream(client) as ts:
        got = run_cli_job(index_argv(archive, out), beam_args_for("dask"), str(out))
    assert {t: len(r) for t, r in got.items()} == EXPECTED_COUNTS
    pids = client.run(os.getpid)  # {worker address: pid}
    dofn_tasks = [t for t in ts.data if "apply_dofn_to_bundle" in str(t["key"])]
    assert dofn_tasks, sorted({str(t["key"]).split("-")[0] for t in ts.data})
    used = {pids[t["worker"]] for t in dofn_tasks}
    assert len(used) >= 2, f"all DoFn tasks ran in one process: {used}"
    assert os.getpid() not in used


# ---------------------------------------------------------------------------------------------
# A failing transform is detected (or, where a runner cannot, the test says so)


def _failing_on(name: str):
    """A Map function raising on the row of `name`; a closure, so cloudpickle ships it by value
    (subprocess workers cannot import this test module)."""

    def fail(kind_row):
        if os.path.basename(kind_row[1]["source_path"]) == name:
            raise ValueError(f"deliberate failure on {name}")
        return kind_row

    return fail


def _run_pipeline(archive, stage, beam_args, build):
    options = PipelineOptions(beam_args)
    try:
        with beam.Pipeline(options=options) as p:
            rows = p | IndexMotionFiles([str(archive / "a" / "**"), str(archive / "b" / "**")], indexed_at=FIXED_TIME)
            build(rows, str(stage))
    finally:
        if any(a.startswith(f"--runner={DASK_RUNNER}") for a in beam_args):
            _close_dask_clients()


@pytest.mark.parametrize("runner", runner_params())
def test_failure_upstream_of_the_sink_fails_the_job(runner, archive, beam_args_for, tmp_path):
    def build(rows, stage):
        rows | "Fail" >> beam.Map(_failing_on("walk_b2.npy")) | "Write" >> WriteIndexTables(stage, generation="g1")

    with pytest.raises(Exception, match="deliberate failure on walk_b2.npy"):
        _run_pipeline(archive, tmp_path / "stage", beam_args_for(runner), build)
    staged = os.listdir(tmp_path / "stage") if (tmp_path / "stage").exists() else []
    assert not [f for f in staged if f.endswith(".parquet")], "a failed job must not leave final table files"


DASK_SIDE_BRANCH = (
    "DaskRunner (Beam 2.78) computes only the last applied transform: a failing transform on a branch "
    "that does not feed it is never run (deploy/README.md, Runner notes)"
)


@pytest.mark.parametrize("runner", runner_params(marks={"dask": [pytest.mark.xfail(strict=True, reason=DASK_SIDE_BRANCH)]}))
def test_failure_on_a_side_branch_fails_the_job(runner, archive, beam_args_for, tmp_path):
    """Strict xfail on Dask: if a Beam upgrade fixes this, the test turns red and the notes must change."""

    def build(rows, stage):
        rows | "SideBranch" >> beam.Map(_failing_on("walk_a1.npy"))  # feeds nothing
        rows | "Write" >> WriteIndexTables(stage, generation="g1")

    with pytest.raises(Exception, match="deliberate failure on walk_a1.npy"):
        _run_pipeline(archive, tmp_path / "stage", beam_args_for(runner), build)


def test_query_reference_has_mocap_and_keypoint_queries(reference):
    rows = reference["query"]["results"]
    names = {os.path.basename(r["query_path"]) for r in rows}
    assert {"walk_a0.npy", "walk_a1.npy", "walk_a2.npy", "kinect_0.trc"} <= names
    top = {os.path.basename(r["query_path"]): r for r in rows if r["rank"] == 1}
    assert top["walk_a0.npy"]["clip_path"].endswith("walk_a0.npy") and top["walk_a0.npy"]["distance"] == 0.0
    if not HAS_LIFTER:
        pytest.skip(NO_LIFTER)
    assert "openpose_like.npz" in names


def test_incremental_reference_reuses_and_adds(reference):
    """The incremental reference itself: folder a's rows keep the base run's time, b's are new."""
    rows = reference["index-incremental"]["signatures"]
    times = {os.path.basename(r["source_path"])[:6]: r["time_indexed"] for r in rows}
    assert times["walk_a"] == FIXED_TIME and times["walk_b"] == FIXED_TIME + datetime.timedelta(days=1)


# ---------------------------------------------------------------------------------------------
# The sink itself: exact shard counts, and a table with no rows still gets its (empty) file


@pytest.mark.parametrize("runner", runner_params(["direct", "dask"]))
def test_sink_num_shards_and_empty_table(runner, archive, beam_args_for, tmp_path):
    from mocap_retrieval.transforms.index import SIGNATURE

    def build(rows, stage):
        only_sigs = rows | "OnlySignatures" >> beam.Filter(lambda kr: kr[0] == SIGNATURE)
        only_sigs | "Write" >> WriteIndexTables(stage, num_shards=3, generation="g1")

    _run_pipeline(archive, tmp_path / "stage", beam_args_for(runner), build)
    names = sorted(os.listdir(tmp_path / "stage"))
    assert names == [f"errors-g1-{i:05d}-of-00003.parquet" for i in range(3)] + [f"signatures-g1-{i:05d}-of-00003.parquet" for i in range(3)]
    import pyarrow.parquet as pq

    counts = {n: pq.read_metadata(tmp_path / "stage" / n).num_rows for n in names}
    assert sum(v for n, v in counts.items() if n.startswith("signatures")) == 7
    assert sum(v for n, v in counts.items() if n.startswith("errors")) == 0


def test_sink_splits_large_bundles(archive, tmp_path):
    """A bundle over max_rows_per_file is written as several files; nothing lost or doubled."""
    from mocap_retrieval.transforms.index import ERROR, SIGNATURE
    from mocap_retrieval.transforms.sinks import TableSpec, WriteTables
    from mocap_retrieval.schemas import ERROR_SCHEMA, SIGNATURE_SCHEMA

    specs = {SIGNATURE: TableSpec("signatures", SIGNATURE_SCHEMA, ("source_path",)), ERROR: TableSpec("errors", ERROR_SCHEMA, ("source_path",))}

    def build(rows, stage):
        rows | "Write" >> WriteTables(stage, specs, generation="g1", max_rows_per_file=2)

    _run_pipeline(archive, tmp_path / "stage", [], build)
    import pyarrow.parquet as pq

    files = sorted((tmp_path / "stage").glob("signatures-g1-*.parquet"))
    assert len(files) >= 4
    paths = [p for f in files for p in pq.read_table(f).column("source_path").to_pylist()]
    assert len(paths) == len(set(paths)) == 7
