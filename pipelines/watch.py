"""`index --watch` and `query --watch`: keep indexing clips as they land, keep ranking queries as
they arrive.

Two forms (README "Streaming"):

* pipeline form (`--watch-form pipeline`, the default on every runner except the DirectRunner):
  ONE unbounded Beam pipeline, `PollFileSnapshots` (PeriodicImpulse) or `GcsNotificationEvents`
  (Pub/Sub) -> `SnapshotsToEvents` -> `WatchIndex` (transforms/streaming.py), run with
  `--streaming`; each fixed window of `--commit-interval` seconds commits one generation
  (`query --watch`: `WatchQueries`, one appended results/errors file set per window).
* driver form (`--watch-form driver`, the default on the DirectRunner, whose streaming mode runs
  neither PeriodicImpulse nor MatchContinuously in real time): this process lists the inputs
  every `--poll-interval` seconds and, when something changed and at least `--commit-interval`
  seconds have passed since the last commit, runs one bounded pass of the SAME transforms
  (`Create(events) | WatchIndex`) on the runner given, which commits one generation.

Both commit through `transforms.tables.commit_tables` (atomic `_table.json` switch) and resume
from the committed table after a crash or restart. Stopping (SIGINT/SIGTERM, or
`--max-duration`): the driver finishes the pass it is in, commits what the last listing shows,
and exits; a second signal discards the open pass (the committed table is untouched: a commit in
progress is completed first).
"""

from __future__ import annotations

import json
import logging
import os
import posixpath
import signal
import threading
import time
from dataclasses import dataclass

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions

from mocap_retrieval.transforms.streaming import (
    COMMITTING, CommitWindows, GcsNotificationEvents, IndexFileEvents, PollFileSnapshots, SnapshotsToEvents,
    committed_stats, list_files, snapshot_events,
)

from ..transforms import tables
from .index import load_labels
from .runner import make_pipeline

__all__ = ["WatchOptions", "run_watch_index", "run_watch_query", "Stopper", "add_watch_options", "watch_options"]

log = logging.getLogger(__name__)
DIRECT_RUNNERS = (None, "", "DirectRunner", "BundleBasedDirectRunner", "SwitchingDirectRunner", "FnApiRunner")


@dataclass
class WatchOptions:
    poll_interval: float = 10.0
    commit_interval: float = 60.0
    max_duration: float | None = None  # seconds; None = until stopped
    form: str = "auto"  # auto | driver | pipeline
    pubsub_subscription: str | None = None  # pipeline form: GCS notifications instead of listings


class _Discard(BaseException):
    """Raised in the main thread by a second stop signal: the open pass is discarded."""


class Stopper:
    """SIGINT/SIGTERM -> stop after the current pass (first signal) or at once (second signal,
    never inside a commit: that one is finished first)."""

    def __init__(self, deadline: float | None):
        self.deadline = deadline
        self.requested = threading.Event()
        self.signals = 0
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)
        return False

    def _handle(self, signum, frame):
        self.signals += 1
        self.requested.set()
        log.warning("signal %s: stopping%s", signum, " now (open pass discarded)" if self.signals > 1 else " after this pass")
        if self.signals > 1 and self.in_pass and not COMMITTING.is_set():  # (a switch-over in progress is finished)
            raise _Discard()

    in_pass = False

    def should_stop(self) -> bool:
        return self.requested.is_set() or (self.deadline is not None and time.time() >= self.deadline)

    def sleep(self, seconds: float) -> None:
        end = time.time() + seconds
        if self.deadline is not None:
            end = min(end, self.deadline)
        while not self.requested.is_set() and time.time() < end:
            self.requested.wait(min(0.1, max(0.0, end - time.time())))


def _is_direct(options: PipelineOptions) -> bool:
    runner = options.view_as(StandardOptions).runner
    name = runner if isinstance(runner, str) or runner is None else type(runner).__name__
    return name in DIRECT_RUNNERS


def _form(options: PipelineOptions, watch: WatchOptions) -> str:
    if watch.form != "auto":
        return watch.form
    if watch.pubsub_subscription:
        return "pipeline"
    return "driver" if _is_direct(options) else "pipeline"


def add_watch_options(sp, pubsub: bool = False) -> None:
    """The streaming options of `index` / `query` (README: Streaming)."""
    g = sp.add_argument_group("streaming (--watch)")
    g.add_argument("--watch", action="store_true", help="keep running: pick up new and changed files as they land")
    g.add_argument("--poll-interval", type=float, default=10.0, metavar="S", help="seconds between listings (default %(default)s)")
    g.add_argument("--commit-interval", type=float, default=60.0, metavar="S", help="at most one commit (index) or append (query) per S seconds (default %(default)s)")
    g.add_argument("--max-duration", type=float, default=None, metavar="S", help="stop after S seconds, committing what was seen (default: until SIGINT/SIGTERM)")
    g.add_argument("--watch-form", default="auto", choices=["auto", "driver", "pipeline"], help="driver: bounded passes from this process (DirectRunner default); pipeline: one unbounded pipeline (other runners)")
    if pubsub:
        g.add_argument("--pubsub-subscription", default=None, metavar="SUB", help="pipeline form: Cloud Storage notifications of this subscription instead of listings")


def watch_options(args) -> WatchOptions:
    return WatchOptions(args.poll_interval, args.commit_interval, args.max_duration, args.watch_form,
                        getattr(args, "pubsub_subscription", None))


def _print(summary: dict) -> None:
    print(json.dumps(summary, default=str), flush=True)


# ---------------------------------------------------------------------------------------------
# index --watch


def run_watch_index(job, watch: WatchOptions, options: PipelineOptions | None = None) -> dict:
    """`job`: a pipelines.index.IndexJob (inputs, output, labels, limits, reader options)."""
    options = options or PipelineOptions([])
    if not FileSystems.exists(job.output):
        FileSystems.mkdirs(job.output)
    if _form(options, watch) == "pipeline":
        return _index_pipeline_form(job, watch, options)
    return _index_driver_form(job, watch, options)


def _index_pipeline_form(job, watch: WatchOptions, options: PipelineOptions) -> dict:
    options.view_as(StandardOptions).streaming = True
    start = time.time()
    stop = start + watch.max_duration if watch.max_duration else None
    labels = load_labels(job.labels)
    p = make_pipeline(options)
    if watch.pubsub_subscription:
        events = p | "Notifications" >> GcsNotificationEvents(watch.pubsub_subscription, job.inputs)
    else:
        events = (
            p
            | "Poll" >> PollFileSnapshots(job.inputs, watch.poll_interval, start=start, stop=stop)
            | "Events" >> SnapshotsToEvents(job.output)
        )
    (
        events
        | "Index" >> IndexFileEvents(labels, job.limits, job.reader_options, job.indexed_at)
        | "Commit" >> CommitWindows(job.output, watch.commit_interval, _metric(job))
        | "Log" >> beam.Map(lambda s: _print(dict(s, event="commit")))
    )
    result = p.run()
    if stop is None and not _is_direct(options):
        # A service runs the unbounded job (commits happen in its workers): do not wait for it.
        summary = {"event": "submitted", "output": job.output, "form": "pipeline", "job": str(getattr(result, "job_id", lambda: "")() or "")}
        _print(summary)
        return summary
    result.wait_until_finish()
    summary = _index_summary(job.output, form="pipeline", seconds=time.time() - start)
    _print(summary)
    return summary


def _metric(job) -> str:
    """The learned metric is fitted at each commit exactly as the batch job fits it (its --metric)."""
    return getattr(job, "metric", "auto")


def _index_summary(output: str, **kw) -> dict:
    manifest = tables.read_manifest(output) or {}
    return {"event": "stopped", "output": output, "generation": manifest.get("generation"),
            "signatures": tables.table_rows(output, "signatures") if manifest else 0,
            "errors": tables.table_rows(output, "errors") if manifest else 0, **{k: round(v, 2) if isinstance(v, float) else v for k, v in kw.items()}}


def _index_pass(job, events, labels, options: PipelineOptions, commit_interval: float) -> None:
    """One bounded pass of the streaming transforms over `events` (all in one window: one commit)."""
    from apache_beam.transforms.window import TimestampedValue

    from mocap_retrieval.transforms.streaming import commit_window

    if not events:  # nothing listed yet: an empty table, so that readers find one
        commit_window(job.output, [], metric=_metric(job))
        return
    options.view_as(StandardOptions).streaming = False
    with make_pipeline(options) as p:
        (
            p
            | "Events" >> beam.Create([TimestampedValue(e, 0) for e in events])
            | "Index" >> IndexFileEvents(labels, job.limits, job.reader_options, job.indexed_at)
            | "Commit" >> CommitWindows(job.output, max(commit_interval, 1.0), _metric(job))
        )


def _index_driver_form(job, watch: WatchOptions, options: PipelineOptions) -> dict:
    start = time.time()
    labels = load_labels(job.labels)
    state = committed_stats(job.output)  # resume: what is committed is not indexed again
    last_commit = float("-inf")
    commits = 0
    deadline = start + watch.max_duration if watch.max_duration else None
    with Stopper(deadline) as stopper:
        while True:
            stopping = stopper.should_stop()
            files = list_files(job.inputs)
            events = snapshot_events(state, files, time.time())
            first = tables.read_manifest(job.output) is None
            due = time.time() - last_commit >= watch.commit_interval
            if (events or first) and (due or stopping):
                generation_before = (tables.read_manifest(job.output) or {}).get("generation")
                t0 = time.time()
                stopper.in_pass = True
                try:
                    _index_pass(job, events, labels, options, watch.commit_interval)
                except _Discard:
                    log.warning("pass discarded; the committed table is unchanged")
                    break
                except Exception as exc:  # e.g. a transient filesystem error: retried at the next poll
                    log.error("index pass failed (retried at the next poll): %s", exc)
                    stopper.sleep(watch.poll_interval)
                    continue
                finally:
                    stopper.in_pass = False
                last_commit = t0
                state = {f.path: (f.size, f.mtime) for f in files}
                manifest = tables.read_manifest(job.output) or {}
                if manifest.get("generation") != generation_before:
                    commits += 1
                    _print({"event": "commit", "generation": manifest.get("generation"), "upserts": sum(e.kind == "upsert" for e in events),
                            "deletes": sum(e.kind == "delete" for e in events), "listed_at": round(t0, 3),
                            "committed_at": round(time.time(), 3), "seconds": round(time.time() - t0, 2)})
            if stopping:
                break
            stopper.sleep(watch.poll_interval)
    summary = _index_summary(job.output, form="driver", commits=commits, seconds=time.time() - start)
    _print(summary)
    return summary


# ---------------------------------------------------------------------------------------------
# query --watch

STATE = "_watch_state.json"


def _read_state(output: str) -> dict:
    path = FileSystems.join(output, STATE)
    if not FileSystems.exists(path):
        return {"files": {}, "appends": []}
    with FileSystems.open(path) as f:
        return json.loads(f.read().decode("utf-8"))


def _write_state(output: str, state: dict) -> None:
    tmp = FileSystems.join(output, f".{STATE}.{os.getpid()}")
    with FileSystems.create(tmp) as f:
        f.write(json.dumps(state, indent=1, sort_keys=True).encode("utf-8"))
    FileSystems.rename([tmp], [FileSystems.join(output, STATE)])


def _query_pass(job, paths: list[str], options: PipelineOptions) -> dict:
    """Ranks `paths` against the index's current generation; appends its results-/errors- files."""
    from dataclasses import replace

    from .query import build_query_pipeline

    generation = tables.new_generation()
    index_generation = (tables.read_manifest(job.index) or {}).get("generation")
    options.view_as(StandardOptions).streaming = False
    with make_pipeline(options) as p:
        build_query_pipeline(p, replace(job, queries=list(paths)), generation)
    stage = tables.staging_dir(job.output, generation)
    staged = sorted(m.path for m in FileSystems.match([FileSystems.join(stage, "*.parquet")])[0].metadata_list)
    names = [posixpath.basename(s) for s in staged]
    # results files first, errors next: each rename is one complete file (an append-only table)
    order = sorted(range(len(staged)), key=lambda i: (not names[i].startswith("results-"), names[i]))
    while COMMITTING.is_set():
        time.sleep(0.01)
    COMMITTING.set()
    try:
        FileSystems.rename([staged[i] for i in order], [FileSystems.join(job.output, names[i]) for i in order])
    finally:
        COMMITTING.clear()
    try:
        FileSystems.delete([stage])
    except Exception:
        pass
    return {"generation": generation, "index_generation": index_generation, "files": names}


def _query_pipeline_form(job, watch: WatchOptions, options: PipelineOptions) -> dict:
    """One unbounded pipeline: listings -> new query files -> ranked against the index's current
    generation -> rows appended per window of --commit-interval seconds."""
    from mocap_retrieval.transforms.streaming import WatchQueries

    from .query import load_weights

    if watch.pubsub_subscription:
        raise ValueError("query --watch takes no --pubsub-subscription")
    options.view_as(StandardOptions).streaming = True
    start = time.time()
    stop = start + watch.max_duration if watch.max_duration else None
    p = make_pipeline(options)
    (
        p
        | "Poll" >> PollFileSnapshots(job.queries, watch.poll_interval, start=start, stop=stop)
        | "Events" >> SnapshotsToEvents(job.output, seed="query")
        | "Queries" >> WatchQueries(job.index, job.output, watch.commit_interval, load_weights(job.weights, job.config), job.top_k,
                                    load_labels(job.labels), job.limits, job.reader_options, job.model_dir, job.exclude_self,
                                    job.exclude_same_performer, job.shortlist, metric=getattr(job, "metric", "auto"))
        | "Log" >> beam.Map(lambda s: _print(dict(s, event="append")))
    )
    result = p.run()
    if stop is None and not _is_direct(options):
        summary = {"event": "submitted", "output": job.output, "form": "pipeline"}
        _print(summary)
        return summary
    result.wait_until_finish()
    res = tables.read_table(job.output, "results")
    summary = {"event": "stopped", "output": job.output, "form": "pipeline", "results": res.num_rows,
               "queries": len(set(res.column("query_path").to_pylist())), "errors": tables.read_table(job.output, "errors").num_rows,
               "seconds": round(time.time() - start, 2)}
    _print(summary)
    return summary


def run_watch_query(job, watch: WatchOptions, options: PipelineOptions | None = None) -> dict:
    """`job`: a pipelines.query.QueryJob. Appends results-<gen>-*.parquet / errors-<gen>-*.parquet
    per pass to job.output (no _table.json there: the table is every such file; read it with
    transforms.tables.read_table). `_watch_state.json` records what was ranked (restart resumes)."""
    options = options or PipelineOptions([])
    if not FileSystems.exists(job.output):
        FileSystems.mkdirs(job.output)
    if tables.read_manifest(job.output) is not None:
        raise ValueError(f"{job.output} holds a batch query table (_table.json); give query --watch its own output directory")
    if _form(options, watch) == "pipeline":
        return _query_pipeline_form(job, watch, options)
    start = time.time()
    state = _read_state(job.output)
    from mocap_retrieval.transforms.streaming import ranked_paths

    # queries with rows in the output but not in the state (killed between an append and the
    # state write) are not ranked again
    for path, v in ranked_paths(job.output).items():
        state["files"].setdefault(path, v)
    deadline = start + watch.max_duration if watch.max_duration else None
    appends = 0
    last = float("-inf")
    with Stopper(deadline) as stopper:
        while True:
            stopping = stopper.should_stop()
            files = list_files(job.queries)
            seen = {p: tuple(v) if isinstance(v, list) else v for p, v in state["files"].items()}
            new = [e for e in snapshot_events(seen, files, time.time()) if e.kind == "upsert"]
            has_index = bool(tables.current_files(job.index, "signatures"))
            if new and has_index and (time.time() - last >= watch.commit_interval or stopping):
                t0 = time.time()
                stopper.in_pass = True
                try:
                    done = _query_pass(job, [e.path for e in new], options)
                except _Discard:
                    log.warning("pass discarded; nothing appended")
                    break
                except Exception as exc:  # e.g. the index switched generation under the pass: retried
                    log.error("query pass failed (retried at the next poll): %s", exc)
                    if stopping:
                        break
                    stopper.sleep(watch.poll_interval)
                    continue
                finally:
                    stopper.in_pass = False
                last = t0
                for e in new:
                    state["files"][e.path] = [e.file.size, e.file.mtime]
                state["appends"].append(dict(done, at=round(time.time(), 3), queries=len(new)))
                _write_state(job.output, state)
                appends += 1
                _print({"event": "append", **done, "queries": len(new), "listed_at": round(t0, 3),
                        "committed_at": round(time.time(), 3)})
            elif new and not has_index:
                log.warning("no signature table in %s yet: waiting", job.index)
            if stopping:
                break
            stopper.sleep(watch.poll_interval)
    res = tables.read_table(job.output, "results")
    summary = {"event": "stopped", "output": job.output, "appends": appends, "results": res.num_rows,
               "queries": len(set(res.column("query_path").to_pylist())), "errors": tables.read_table(job.output, "errors").num_rows,
               "seconds": round(time.time() - start, 2)}
    _print(summary)
    return summary
