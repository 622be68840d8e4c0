"""The index job: MoCap files -> signature table + error table (a Beam pipeline)."""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import time
from dataclasses import dataclass, field

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.options.pipeline_options import PipelineOptions

from mocap_retrieval.transforms.incremental import IncrementalIndex
from mocap_retrieval.transforms.index import (
    ERROR,
    SIGNATURE,
    IndexMotionFiles,
    WriteIndexTables,
)
from mocap_retrieval.transforms.motion import Limits
from mocap_retrieval.transforms.rows import parse_labels

from ..transforms import tables
from ..transforms.staged import write_normalization  # noqa: F401 - the job calls it (tests patch it here)
from .runner import make_pipeline

__all__ = ["IndexJob", "run_index", "load_labels", "read_existing_rows", "commit_index_generation", "check_inputs",
           "deletion_check", "DEFAULT_MAX_DELETE_FRACTION"]

DEFAULT_MAX_DELETE_FRACTION = 0.2

log = logging.getLogger(__name__)


def load_labels(path: str | None):
    if not path:
        return None
    with FileSystems.open(path) as f:
        return parse_labels(f)  # streamed, line-bounded (a 1 GiB line costs 64 KiB)


@dataclass
class IndexJob:
    inputs: list[str]
    output: str
    labels: str | None = None
    incremental: bool = False
    limits: Limits = field(default_factory=Limits)
    reader_options: dict = field(default_factory=dict)
    indexed_at: datetime.datetime | None = None
    num_shards: int = 0
    metric: str = "auto"  # "auto" | "labels-only" | "none": the learned metric (transforms/staged.py)
    allow_empty: bool = False  # a pattern that matches nothing is an error unless this is set
    max_delete_fraction: float = DEFAULT_MAX_DELETE_FRACTION  # a run refuses to drop more of the table's rows than this share
    prune: bool = False  # confirms a larger drop
    keep_generations: int = tables.DEFAULT_KEEP_GENERATIONS  # previous generations kept for readers and rollback


class ReadExistingRows(beam.PTransform):
    """The current signature and error tables of a directory as ("signature"|"error", row).

    files: {table: [paths]} to read (default: the current manifest's); `readable_files`
    leaves out the files that cannot be read, so that --incremental re-indexes their clips."""

    def __init__(self, directory: str, files: dict[str, list[str]] | None = None):
        super().__init__()
        self.directory = directory
        self.files = files

    def expand(self, pbegin):
        parts = []
        for table, kind in (("signatures", SIGNATURE), ("errors", ERROR)):
            files = self.files[table] if self.files is not None else tables.current_files(self.directory, table)
            # Create + a FlatMap rather than ReadFromParquet: works on runners without Read support,
            # and reads without Arrow's thread pools (tables.read_parquet says why).
            rows = (
                pbegin
                | f"{table}Files" >> beam.Create(files)
                | f"Read{table}" >> beam.FlatMap(_read_rows)
                | f"Tag{table}" >> beam.Map(lambda r, k=kind: (k, r))
            )
            parts.append(rows)
        return tuple(parts) | "AllExisting" >> beam.Flatten()


def _read_rows(path: str):
    import pyarrow.parquet as pq

    with FileSystems.open(path) as f:
        pf = pq.ParquetFile(f, pre_buffer=False)
        for batch in pf.iter_batches(batch_size=256, use_threads=False):
            yield from batch.to_pylist()


def read_existing_rows(directory: str):
    return ReadExistingRows(directory)


def readable_files(directory: str, manifest: dict | None) -> tuple[dict[str, list[str]], list[str]]:
    """({table: files whose Parquet footer reads}, [problems]) of a manifest's tables."""
    import pyarrow.parquet as pq

    out, problems = {}, []
    for table in tables.TABLES:
        names = ((manifest or {}).get("files") or {}).get(table, [])
        ok = []
        for name in names:
            path = FileSystems.join(directory, name)
            try:
                with FileSystems.open(path) as f:
                    pq.ParquetFile(f, pre_buffer=False).metadata  # noqa: B018 (reads the footer)
                ok.append(path)
            except Exception as exc:
                problems.append(f"{path}: {type(exc).__name__}: {exc}")
        out[table] = ok
    return out, problems


def build_index_pipeline(p: beam.Pipeline, job: IndexJob, generation: str, existing_files: dict[str, list[str]] | None = None):
    labels = load_labels(job.labels)
    indexed_at = job.indexed_at or datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    if existing_files is None and job.incremental:
        existing_files = {t: tables.current_files(job.output, t) for t in tables.TABLES}
    if job.incremental and any(existing_files.values()):
        existing = p | "Existing" >> ReadExistingRows(job.output, existing_files)
        rows = p | "Incremental" >> IncrementalIndex(job.inputs, existing, labels, job.limits, job.reader_options, indexed_at,
                                                     allow_empty=job.allow_empty)
    else:
        rows = p | "Index" >> IndexMotionFiles(job.inputs, labels, job.limits, job.reader_options, indexed_at, allow_empty=job.allow_empty)
    rows | "Write" >> WriteIndexTables(tables.staging_dir(job.output, generation), num_shards=job.num_shards, generation=generation)
    return rows


def _container_counts(files: list[str]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for path in files:
        with FileSystems.open(path) as f:
            for p in tables.read_parquet(f, columns=["container_path"]).column("container_path").to_pylist():
                counts[p] = counts.get(p, 0) + 1
    return counts


def deletion_check(old_files: dict[str, list[str]], stage: str, max_delete_fraction: float, prune: bool) -> dict:
    """Rows of the previous table whose file is not in the staged one: {"dropped", "of"}.
    Raises CommitRefused when more than `max_delete_fraction` of the rows would go, unless prune."""
    old: dict[str, int] = {}
    for files in old_files.values():
        for p, n in _container_counts(files).items():
            old[p] = old.get(p, 0) + n
    new = set()
    for t in tables.TABLES:
        new.update(_container_counts(tables.list_paths(FileSystems.join(stage, f"{t}-*.parquet"))))
    total = sum(old.values())
    dropped = sum(n for p, n in old.items() if p not in new)
    gone = sorted(p for p in old if p not in new)
    if total and dropped / total > max_delete_fraction and not prune:
        raise tables.CommitRefused(
            f"this run would drop {dropped} of {total} rows ({dropped / total:.0%}; files no longer matched, e.g. {gone[0]}), "
            f"more than --max-delete-fraction {max_delete_fraction:g}; nothing committed: check --input, or pass --prune to confirm")
    return {"dropped": dropped, "of": total}


def commit_index_generation(directory: str, generation: str, *, expected_base=None, previous_files=None,
                            max_delete_fraction: float | None = None, prune: bool = False,
                            keep_generations: int = tables.DEFAULT_KEEP_GENERATIONS, metric: str = "none") -> dict:
    """Commit a staged index generation (`.staging-<generation>/` holding the signature and
    error tables): the normalization file, the deletion bound (when max_delete_fraction is
    set: rows of `previous_files` whose file is gone), the optimistic base check, the switch.
    Call it while holding `tables.table_lock(directory)`. Returns the manifest, with
    "deletions" when the bound was checked. Raises (nothing committed) on any failure."""
    stage = tables.staging_dir(directory, generation)
    deletions = None
    if max_delete_fraction is not None and previous_files:
        deletions = deletion_check(previous_files, stage, max_delete_fraction, prune)
    write_normalization(stage, generation, metric)
    manifest = tables.commit_tables(directory, generation, keep_generations=keep_generations, expected_base=expected_base)
    if deletions is not None:
        manifest["deletions"] = deletions
    return manifest


def check_inputs(patterns: list[str], allow_empty: bool) -> None:
    """Fails before any work when an input pattern matches nothing (or cannot be listed)."""
    from mocap_retrieval.transforms.matching import match_pattern

    for pattern in patterns:
        match_pattern(pattern, allow_empty)


def _counters(result) -> dict[str, int]:
    out: dict[str, int] = {}
    try:
        for c in result.metrics().query()["counters"]:
            out[c.key.metric.name] = out.get(c.key.metric.name, 0) + int(c.committed or c.attempted or 0)
    except Exception:
        pass
    return dict(sorted(out.items()))


DEAD_WORKER_GRACE_S = 5.0


@contextlib.contextmanager
def fail_fast_on_dead_worker(on_abort=None, grace_s: float = DEAD_WORKER_GRACE_S):
    """The multi-process DirectRunner waits forever when a worker process is killed (its
    watcher thread raises `RuntimeError: Worker subprocess exited with return code 137` and
    nothing tells the main thread). Inside this block such an error ends the process with
    exit status 1 unless the pipeline finishes within `grace_s` (a worker stopped at
    teardown): `on_abort()` runs first (removes the run's staging folder; nothing was
    committed, and the lock of a dead process is taken over by the next run)."""
    import sys
    import threading

    state = {"finished": False}
    previous = threading.excepthook

    def hook(args):
        if isinstance(args.exc_value, RuntimeError) and "Worker subprocess exited" in str(args.exc_value):
            def abort():
                time.sleep(grace_s)
                if state["finished"]:
                    return
                sys.stderr.write(f"mocap-retrieval: a worker process died ({args.exc_value}); the job failed, nothing was committed\n")
                sys.stderr.flush()
                try:
                    if on_abort:
                        on_abort()
                finally:
                    os._exit(1)

            threading.Thread(target=abort, daemon=True, name="dead-worker-abort").start()
        previous(args)

    threading.excepthook = hook
    try:
        yield state
    finally:
        state["finished"] = True
        threading.excepthook = previous


def run_index(job: IndexJob, pipeline_options: PipelineOptions | None = None) -> dict:
    """Run the index job and commit its tables; returns a summary (counts, seconds, runner).

    Under the directory's writer lock: cleans what killed runs left, checks the inputs, runs
    the pipeline into a staging folder, then `commit_index_generation`. Any failure leaves
    the previous generation current (and removes this run's staging folder)."""
    if not FileSystems.exists(job.output):
        FileSystems.mkdirs(job.output)
    generation = tables.new_generation()
    options = pipeline_options or PipelineOptions()
    start = time.perf_counter()
    repaired: list[str] = []
    with tables.table_lock(job.output) as lock:
        cleanup = tables.clean_stale(job.output, job.keep_generations, current_run=generation)
        base_manifest, problem = tables.usable_manifest(job.output)
        if problem:
            log.warning("%s: repairing from the kept generation %s", problem, base_manifest.get("generation"))
            repaired.append(problem)
        existing, unreadable = readable_files(job.output, base_manifest)
        repaired += unreadable
        if unreadable and job.incremental:
            log.warning("unreadable table files (their clips are re-indexed): %s", "; ".join(unreadable))
        check_inputs(job.inputs, job.allow_empty)
        try:
            def abort():
                tables.delete_tree(tables.staging_dir(job.output, generation))
                tables.release_lock(job.output, lock)

            with fail_fast_on_dead_worker(abort), make_pipeline(options) as p:
                build_index_pipeline(p, job, generation, existing)
            result = p.result if hasattr(p, "result") else None
            manifest = commit_index_generation(
                job.output, generation, expected_base=(base_manifest or {}).get("generation"),
                # The bound protects full runs too: a non-incremental index onto an existing table
                # replaces it, so a mistyped --input would drop its clips just the same.
                previous_files=existing, max_delete_fraction=job.max_delete_fraction, prune=job.prune,
                keep_generations=job.keep_generations,
                # auto: fitted from the table's label column (set by --labels, kept by --incremental runs)
                metric=job.metric,
            )
        except BaseException:
            tables.delete_tree(tables.staging_dir(job.output, generation))
            raise
    seconds = time.perf_counter() - start
    sig = tables.read_table(job.output, "signatures")
    err = tables.read_table(job.output, "errors")
    summary = {
        "output": job.output,
        "generation": generation,
        "previous_generation": (base_manifest or {}).get("generation"),
        "signatures": sig.num_rows,
        "errors": err.num_rows,
        "seconds": round(seconds, 2),
        "runner": options.get_all_options().get("runner") or "DirectRunner",
        "counters": _counters(result) if result is not None else {},
        "files": manifest["files"],
    }
    if manifest.get("deletions"):
        summary["deletions"] = manifest["deletions"]
    if repaired:
        summary["repaired"] = repaired
    if cleanup or manifest.get("cleanup_errors"):
        summary["cleanup_errors"] = cleanup + manifest.get("cleanup_errors", [])
    if err.num_rows:
        kinds: dict[str, int] = {}
        for k in err.column("error_kind").to_pylist():
            kinds[k] = kinds.get(k, 0) + 1
        summary["errors_by_kind"] = dict(sorted(kinds.items()))
    return summary
