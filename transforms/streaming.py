"""Streaming (unbounded) transforms: index clips as they land, commit one table generation per window.

    PollFileSnapshots(patterns, poll_interval, start, stop) -> (poll_time, (FileInfo, ...)) every poll
    SnapshotsToEvents(output_dir)                          -> FileEvent upsert | delete (stateful diff,
                                                              seeded from the committed table: resume)
    GcsNotificationEvents(subscription, patterns)          -> FileEvent from Pub/Sub GCS notifications
    IndexFileEvents(labels, limits, ...)                   -> ("event", FileEvent) | ("signature"|"error", row)
    CommitWindows(output_dir, commit_interval)             -> one commit (tables.commit_tables) per window
    WatchIndex(output_dir, commit_interval, ...)           -> IndexFileEvents + CommitWindows
    WatchQueries(index_dir, output, interval, ...)         -> ranked rows (the index's current
                                                              generation), appended per window

Windowing: every element keeps the event time of the file event it came from (the poll that saw
the file, or the notification's publish time), so a file's rows land in the same fixed window
(of `commit_interval` seconds) as its event; the window fires when the watermark passes its end,
i.e. after every row of that window has been computed. The commit of a window merges the
window's rows into the current committed table and calls `transforms.tables.commit_tables` (the
same atomic `_table.json` switch as `index` and `--incremental`), so readers see whole
generations only and a crash loses at most the uncommitted windows; on restart
`SnapshotsToEvents` diffs the first listing against the committed table (like `--incremental`).

Ordering: all commits go through one key, which the runners we target (Dataflow, Flink, the
DirectRunner) process serially, windows in watermark order. Within a window the event with the
latest time wins per path. An upsert never replaces committed rows of a newer file version
(container mtime), so a late window cannot overwrite a newer row; a delete removes the path's rows.
"""

from __future__ import annotations

import datetime
import json
import logging
import posixpath
import re
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Sequence

import apache_beam as beam
from apache_beam.coders import PickleCoder
from apache_beam.io.filesystems import FileSystems
from apache_beam.metrics import Metrics
from apache_beam.transforms import userstate, window

from . import tables
from .staged import write_normalization
from .index import ERROR, SIGNATURE, ExpandClips, IndexClips
from .matching import FileInfo, iter_matches
from .motion import Limits, MotionError
from .readers.formats import SIBLING_SUFFIXES, needs_siblings
from .signature import SIGNATURE_FORMAT_VERSION

__all__ = [
    "UPSERT", "DELETE", "EVENT", "FileEvent", "PollFileSnapshots", "SnapshotsToEvents", "snapshot_events",
    "gcs_notification_event", "GcsNotificationEvents", "IndexFileEvents", "CommitWindows", "WatchIndex",
    "merge_window", "committed_stats", "commit_window", "list_files", "COMMITTING", "WatchQueries", "WriteWindowedTables",
]

UPSERT, DELETE, EVENT = "upsert", "delete", "event"
NAMESPACE = "mocap_retrieval.streaming"
SIG_SORT = ("source_path", "clip_id")
ERR_SORT = ("source_path", "stage", "error_kind", "message")

log = logging.getLogger(__name__)
COMMITTING = threading.Event()  # set while this process switches a table in


@dataclass(frozen=True)
class FileEvent:
    kind: str  # UPSERT | DELETE
    path: str
    event_time: float  # seconds since the epoch (the poll, or the notification)
    file: FileInfo | None = None  # for upserts


# ---------------------------------------------------------------------------------------------
# Sources


def list_files(patterns: Sequence[str]) -> tuple[FileInfo, ...]:
    """Every distinct file the patterns match now (the same matching as the batch index)."""
    found: dict[str, FileInfo] = {}
    for pattern in patterns:
        for f in iter_matches(pattern):
            found.setdefault(f.path, f)
    return tuple(found[p] for p in sorted(found))


class PollFileSnapshots(beam.PTransform):
    """Lists the patterns every `poll_interval` seconds (Beam's PeriodicImpulse, the source under
    `fileio.MatchContinuously`): one element (poll_time, files) per poll, timestamped at the poll.
    Unlike MatchContinuously it emits whole listings, so files that vanish are seen too."""

    def __init__(self, patterns: Iterable[str], poll_interval: float, start: float | None = None, stop: float | None = None):
        super().__init__()
        self.patterns = list(patterns)
        self.poll_interval = float(poll_interval)
        self.start, self.stop = start, stop

    def expand(self, pbegin):
        from apache_beam.transforms.periodicsequence import PeriodicImpulse

        start = self.start if self.start is not None else time.time()
        kw = {"stop_timestamp": self.stop} if self.stop is not None else {}
        patterns = self.patterns
        return (
            pbegin
            | "Impulse" >> PeriodicImpulse(start_timestamp=start, fire_interval=self.poll_interval, **kw)
            | "List" >> beam.Map(lambda t: (float(t), list_files(patterns)))
        )


def committed_stats(directory: str) -> dict[str, tuple[int, float]]:
    """{container_path: (size, mtime)} of the committed table's rows of the current signature
    version (rows of another version are not counted: their files are indexed again)."""
    import pyarrow.parquet as pq

    out: dict[str, tuple[int, float]] = {}
    for table in ("signatures", "errors"):
        for path in tables.current_files(directory, table):
            with FileSystems.open(path) as f:
                t = pq.ParquetFile(f, pre_buffer=False).read(columns=["container_path", "container_size", "container_mtime", "signature_version"],
                                                            use_threads=False)  # no Arrow pool threads alive at exit
            for p, s, m, v in zip(*(t.column(c).to_pylist() for c in t.column_names)):
                if v == SIGNATURE_FORMAT_VERSION:
                    out[p] = (int(s), float(m))
    return out


SEEN = "*"  # a listing value: the path was handled, its stat is not known (seeded from query output)


def ranked_paths(directory: str) -> dict[str, str]:
    """{query path: SEEN} for every query with rows in an appended query output directory."""
    import pyarrow.parquet as pq

    out: dict[str, str] = {}
    for table, col in (("results", "query_path"), ("errors", "container_path")):
        for m in (FileSystems.match([FileSystems.join(directory, f"{table}-*.parquet")])[0].metadata_list if FileSystems.exists(directory) else []):
            with FileSystems.open(m.path) as f:
                out.update((p, SEEN) for p in pq.ParquetFile(f, pre_buffer=False).read(columns=[col], use_threads=False).column(0).to_pylist())
    return out


def snapshot_events(previous: dict[str, tuple[int, float]], files: Sequence[FileInfo], poll_time: float) -> list[FileEvent]:
    """The upserts and deletes that turn listing `previous` into `files`. A changed skeleton/URDF
    file also re-indexes the clips beside it that read it (AMC, DeepMimic)."""
    now = {f.path: f for f in files}
    events = [FileEvent(DELETE, p, poll_time) for p in sorted(set(previous) - set(now))]
    changed = {p for p, f in now.items() if previous.get(p) not in ((f.size, f.mtime), SEEN)}
    dirs = {posixpath.dirname(p) for p in changed if p.lower().endswith(SIBLING_SUFFIXES)}
    if dirs:
        changed |= {p for p in now if posixpath.dirname(p) in dirs and needs_siblings(p)}
    events += [FileEvent(UPSERT, p, poll_time, now[p]) for p in sorted(changed)]
    return events


class _SnapshotDiffFn(beam.DoFn):
    """(None, (poll_time, files)) -> FileEvent, keeping the last listing in state (one key)."""

    LISTING = userstate.ReadModifyWriteStateSpec("listing", PickleCoder())

    def __init__(self, output_dir: str | None, seed: str = "index"):
        self.output_dir, self.seed = output_dir, seed

    def process(self, element, listing=beam.DoFn.StateParam(LISTING)):
        _, (poll_time, files) = element
        previous = listing.read()
        if previous is None:  # first listing (or a restart): diff against what is committed
            if not self.output_dir:
                previous = {}
            else:
                previous = committed_stats(self.output_dir) if self.seed == "index" else ranked_paths(self.output_dir)
        events = snapshot_events(previous, files, poll_time)
        listing.write({f.path: (f.size, f.mtime) for f in files})
        for e in events:
            Metrics.counter(NAMESPACE, f"events_{e.kind}").inc()
            yield window.TimestampedValue(e, poll_time)


class SnapshotsToEvents(beam.PTransform):
    """(poll_time, files) listings -> FileEvent upsert (new or changed size/mtime) | delete (gone).

    A stateful DoFn on one key (listings are small: path and stat per file); the first listing
    is compared with the committed table in `output_dir`, so a restart resumes (files committed
    and unchanged are not indexed again, files that vanished meanwhile are deleted).
    seed="query": `output_dir` is an appended query output; queries with rows there are not
    ranked again (whatever their stat)."""

    def __init__(self, output_dir: str | None = None, seed: str = "index"):
        super().__init__()
        self.output_dir, self.seed = output_dir, seed

    def expand(self, snapshots):
        return (
            snapshots
            | "OneKey" >> beam.Map(lambda s: ("listing", s)).with_output_types(tuple[str, object])
            | "Diff" >> beam.ParDo(_SnapshotDiffFn(self.output_dir, self.seed))
        )


def _rfc3339(value: str) -> float:
    return datetime.datetime.fromisoformat(value.replace("Z", "+00:00")).timestamp()


def gcs_notification_event(data: bytes, attributes: dict, patterns: Sequence[str] = ()) -> FileEvent | None:
    """A Cloud Storage Pub/Sub notification (JSON_API_V1 payload) -> FileEvent, or None for
    other event types and objects outside `patterns` (Beam glob patterns, e.g. gs://b/mocap/**)."""
    kind = {"OBJECT_FINALIZE": UPSERT, "OBJECT_DELETE": DELETE, "OBJECT_ARCHIVE": DELETE}.get(attributes.get("eventType", ""))
    if kind is None:
        return None
    if kind == DELETE and attributes.get("overwrittenByGeneration"):
        return None  # replaced by a newer version: its OBJECT_FINALIZE is the event that counts
    path = f"gs://{attributes['bucketId']}/{attributes['objectId']}"
    if patterns and not any(re.match(_pattern_regex(p), path) for p in patterns):
        return None
    meta = json.loads(data.decode("utf-8")) if data else {}
    updated = meta.get("updated") or meta.get("timeCreated")
    t = _rfc3339(attributes["eventTime"]) if attributes.get("eventTime") else (_rfc3339(updated) if updated else time.time())
    if kind == DELETE:
        return FileEvent(DELETE, path, t)
    mtime = _rfc3339(updated) if updated else t
    return FileEvent(UPSERT, path, t, FileInfo(path=path, size=int(meta.get("size", 0)), mtime=mtime))


def _pattern_regex(pattern: str) -> str:
    from apache_beam.io.filesystem import FileSystem

    return FileSystem.translate_pattern(pattern)


class GcsNotificationEvents(beam.PTransform):
    """Pub/Sub subscription of a bucket's notifications -> FileEvent (the Dataflow deployment's
    source; needs apache-beam[gcp]). Elements are timestamped with the notification's event time."""

    def __init__(self, subscription: str, patterns: Sequence[str] = ()):
        super().__init__()
        self.subscription = subscription
        self.patterns = list(patterns)

    def expand(self, pbegin):
        from apache_beam.io.gcp.pubsub import ReadFromPubSub

        patterns = self.patterns

        def to_event(msg):
            e = gcs_notification_event(msg.data, dict(msg.attributes or {}), patterns)
            if e is not None:
                yield window.TimestampedValue(e, e.event_time)

        return (
            pbegin
            | "ReadNotifications" >> ReadFromPubSub(subscription=self.subscription, with_attributes=True)
            | "ToEvents" >> beam.FlatMap(to_event)
        )


# ---------------------------------------------------------------------------------------------
# Indexing and committing


class IndexFileEvents(beam.PTransform):
    """FileEvent -> ("event", FileEvent) for every event, plus the ("signature" | "error", row)s
    of each upserted file (the batch index's ExpandClips + IndexClips, so rows equal a batch
    index's). Rows keep their event's timestamp, hence its window."""

    def __init__(self, labels=None, limits: Limits | None = None, reader_options=None, indexed_at=None):
        super().__init__()
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits or Limits(), reader_options or {}, indexed_at

    def expand(self, events):
        rows = (
            events
            | "Upserts" >> beam.Filter(lambda e: e.kind == UPSERT)
            | "Files" >> beam.Map(lambda e: e.file)
            | "ExpandClips" >> ExpandClips(self.limits, self.indexed_at)
            | "Spread" >> beam.Reshuffle()
            | "IndexClips" >> IndexClips(self.labels, self.limits, self.reader_options, self.indexed_at)
        )
        tagged = events | "TagEvents" >> beam.Map(lambda e: (EVENT, e))
        return (tagged, rows) | "EventsAndRows" >> beam.Flatten()


def merge_window(old: dict[str, list[dict]], items: Iterable[tuple[str, object]]) -> tuple[dict[str, list[dict]], dict]:
    """The committed rows ({"signatures": rows, "errors": rows}; rows: a list of row dicts or a
    pyarrow.Table) with one window's events and rows applied; returns (the same kind of rows,
    stats). See the module docstring for ordering."""
    latest: dict[str, FileEvent] = {}
    fresh: dict[str, list[tuple[str, dict]]] = {}
    for kind, payload in items:
        if kind == EVENT:
            e = payload
            cur = latest.get(e.path)
            # latest time wins; at equal times an upsert (a listing saw the file) beats a delete
            if cur is None or (e.event_time, e.kind == UPSERT) > (cur.event_time, cur.kind == UPSERT):
                latest[e.path] = e
        else:
            fresh.setdefault(payload["container_path"], []).append((kind, payload))
    new_rows: dict[str, list[tuple[str, dict]]] = {}
    for path, e in latest.items():
        if e.kind != UPSERT:
            continue
        got = fresh.get(path, [])
        match = [kr for kr in got if (kr[1]["container_size"], kr[1]["container_mtime"]) == (e.file.size, e.file.mtime)]
        if not match and got:  # (a notification's stat can differ from the listing's by rounding)
            newest = max(kr[1]["container_mtime"] for kr in got)
            match = [kr for kr in got if kr[1]["container_mtime"] == newest]
        new_rows[path] = match
    out: dict[str, object] = {}
    stats = {"upserts": 0, "deletes": 0, "kept": 0, "dropped": 0}
    for table, rows in old.items():  # a list of row dicts, or a pyarrow.Table (only two columns read)
        arrow = not isinstance(rows, list)
        paths = rows.column("container_path").to_pylist() if arrow else [r["container_path"] for r in rows]
        mtimes = rows.column("container_mtime").to_pylist() if arrow else [r["container_mtime"] for r in rows]
        keep = []
        for path, old_mtime in zip(paths, mtimes):
            e = latest.get(path)
            if e is None:
                keep.append(True)
            elif e.kind == DELETE or (old_mtime or 0.0) <= e.file.mtime:  # deleted, or replaced by the window's rows
                keep.append(False)
            else:  # the committed row is newer than this (late) window's: keep it, drop the window's
                keep.append(True)
                new_rows[e.path] = []
        stats["kept"] += sum(keep)
        stats["dropped"] += len(keep) - sum(keep)
        if arrow:
            import pyarrow as pa

            out[table] = rows.filter(pa.array(keep, type=pa.bool_())) if rows.num_rows else rows
        else:
            out[table] = [r for r, k in zip(rows, keep) if k]
    added: dict[str, list[dict]] = {"signatures": [], "errors": []}
    for path, rows in new_rows.items():
        for kind, r in rows:
            added["signatures" if kind == SIGNATURE else "errors"].append(r)
        stats["upserts"] += 1 if rows else 0
    for table, rows in added.items():
        base = out.get(table, [])
        if isinstance(base, list):
            out[table] = base + rows
        elif rows:
            import pyarrow as pa

            schema = base.schema
            out[table] = pa.concat_tables([base, pa.Table.from_pylist([{k: r.get(k) for k in schema.names} for r in rows], schema=schema)])
    stats["deletes"] = sum(1 for e in latest.values() if e.kind == DELETE)
    stats["changed"] = bool(stats["dropped"] or stats["upserts"])
    return out, stats


def _schemas():
    from ..schemas import ERROR_SCHEMA, SIGNATURE_SCHEMA, schema_with_metadata
    from ..schemas.tables import COARSE_FORMAT_VERSION

    sig = schema_with_metadata(SIGNATURE_SCHEMA, "signatures", signature_version=SIGNATURE_FORMAT_VERSION, coarse_version=COARSE_FORMAT_VERSION)
    err = schema_with_metadata(ERROR_SCHEMA, "errors", signature_version=SIGNATURE_FORMAT_VERSION)
    return {"signatures": (sig, SIG_SORT), "errors": (err, ERR_SORT)}


def _read_committed(directory: str) -> dict[str, object]:
    """The committed tables as pyarrow Tables in the current schemas (row dicts for a table of an
    older layout, which is then rewritten in the current one)."""
    out: dict[str, object] = {}
    for table, (schema, _) in _schemas().items():
        t = tables.read_table(directory, table)
        try:
            out[table] = t.select(schema.names).cast(schema)
        except Exception:
            out[table] = t.to_pylist()
    return out


def _write_staged(stage: str, generation: str, rows: dict[str, object]) -> None:
    """One Parquet file per table (rows sorted by the batch sink's sort columns), into the stage."""
    import io

    import pyarrow as pa
    import pyarrow.parquet as pq

    for table, (schema, sort_by) in _schemas().items():
        t = rows[table]
        if isinstance(t, list):
            rs = sorted(t, key=lambda r: tuple("" if r.get(c) is None else str(r.get(c)) for c in sort_by))
            t = pa.Table.from_pylist([{k: r.get(k) for k in schema.names} for r in rs], schema=schema)
        elif t.num_rows:
            t = t.sort_by([(c, "ascending") for c in sort_by])
        buf = io.BytesIO()
        pq.write_table(t, buf)
        with FileSystems.create(FileSystems.join(stage, f"{table}-{generation}-00000-of-00001.parquet")) as f:
            f.write(buf.getvalue())


def commit_window(directory: str, items: Sequence[tuple[str, object]], window_end: float | None = None, metric: str = "auto") -> dict:
    """Merge one window's events and rows into the committed table of `directory` and commit a
    new generation through `transforms.tables.commit_tables` (nothing is written when the window
    changes nothing and a table exists). metric="auto": also fit the learned metric on the
    table's labelled rows, as the batch `index --labels` does. Returns a summary."""
    merged, stats = merge_window(_read_committed(directory), items)
    if not stats["changed"] and tables.read_manifest(directory) is not None:
        return dict(stats, generation=None)
    if not FileSystems.exists(directory):
        FileSystems.mkdirs(directory)
    generation = tables.new_generation()
    stage = tables.staging_dir(directory, generation)
    FileSystems.mkdirs(stage)
    _write_staged(stage, generation, merged)
    write_normalization(stage, generation, metric)
    extra = {"watch": {"window_end": window_end, "upserts": stats["upserts"], "deletes": stats["deletes"]}}
    COMMITTING.set()  # (a stop signal waits for the switch-over instead of interrupting it)
    try:
        tables.commit_tables(directory, generation, extra=extra)
    finally:
        COMMITTING.clear()
    Metrics.counter(NAMESPACE, "commits").inc()
    n = {t: len(v) if isinstance(v, list) else v.num_rows for t, v in merged.items()}
    return dict(stats, generation=generation, signatures=n["signatures"], errors=n["errors"])


class _CommitWindowFn(beam.DoFn):
    def __init__(self, directory: str, metric: str = "auto"):
        self.directory, self.metric = directory, metric

    def process(self, element, w=beam.DoFn.WindowParam):
        _, items = element
        end = float(w.end) if hasattr(w, "end") and w.end.micros < 2**62 else None
        summary = commit_window(self.directory, list(items), end, self.metric)
        summary["window_end"] = end
        log.info("window ending %s: %s", end, summary)
        yield summary


class CommitWindows(beam.PTransform):
    """("event", FileEvent) | ("signature"|"error", row) -> one committed generation per fixed
    window of `commit_interval` seconds that changes the table; emits each commit's summary."""

    def __init__(self, directory: str, commit_interval: float, metric: str = "auto"):
        super().__init__()
        self.directory, self.metric = directory, metric
        self.commit_interval = float(commit_interval)

    def expand(self, items):
        return (
            items
            | "Window" >> beam.WindowInto(window.FixedWindows(self.commit_interval))
            | "OneKey" >> beam.Map(lambda kr: ("commit", kr))
            | "PerWindow" >> beam.GroupByKey()
            | "Commit" >> beam.ParDo(_CommitWindowFn(self.directory, self.metric))
        )


class WatchIndex(beam.PTransform):
    """FileEvent -> committed table generations in `directory` (IndexFileEvents + CommitWindows)."""

    def __init__(self, directory: str, commit_interval: float, labels=None, limits=None, reader_options=None, indexed_at=None,
                 metric: str = "auto"):
        super().__init__()
        self.directory, self.commit_interval, self.metric = directory, commit_interval, metric
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits, reader_options, indexed_at

    def expand(self, events):
        return (
            events
            | "Index" >> IndexFileEvents(self.labels, self.limits, self.reader_options, self.indexed_at)
            | "Commit" >> CommitWindows(self.directory, self.commit_interval, self.metric)
        )


# ---------------------------------------------------------------------------------------------
# Queries: rank as they arrive, against the index's current generation; windowed appends


class _RankLatestIndexFn(beam.DoFn):
    """Query | ("error", row) -> ("result", row)s | ("error", row), against the generation that
    `index_dir/_table.json` names when the query arrives (reloaded when it changes, so index
    commits are picked up without a restart). Whole index per worker (as RankQueries' whole-index
    mode). metric="auto": the learned metric of that generation, as the batch query uses it."""

    def __init__(self, index_dir: str, config="default", top_k: int | None = 10, exclude_self=False,
                 exclude_same_performer=False, shortlist: int | None = None, indexed_at=None, metric: str = "auto"):
        self.index_dir, self.metric_mode, self.metric = index_dir, metric, None
        self.config, self.top_k, self.shortlist, self.indexed_at = config, top_k if top_k and top_k > 0 else None, shortlist, indexed_at
        self.exclude_self, self.exclude_same_performer = exclude_self, exclude_same_performer
        self.generation = None
        self._stored = None

    def setup(self):
        from ._worker_memory import use_small_pages  # the loaded index from ordinary pages (as RankQueries' workers)

        use_small_pages()

    def _load(self):
        from .index_table import IndexTable, load_stored
        from .store import read_stored_files

        gen = (tables.read_manifest(self.index_dir) or {}).get("generation")
        if gen is not None and gen == self.generation:
            return
        # IndexTable reads one generation (versions checked); load_stored moves on to the current
        # one when a commit deletes it before its files are read
        stored, table = load_stored(IndexTable(self.index_dir),
                                    lambda t: read_stored_files(t.signature_files, t.normalization, FileSystems.open))
        self.metric = table.metric if self.metric_mode == "auto" else None
        self._stored, self.generation = stored, table.generation
        Metrics.counter(NAMESPACE, "index_loads").inc()

    def process(self, item):
        from .retrieval import resolve_config
        from .query import Query, query_error_row, rank_candidates, result_rows

        if not isinstance(item, Query):
            yield item
            return
        self._load()
        cfg = resolve_config(self.config)
        try:
            cands = rank_candidates(self._stored, item, cfg, self.top_k, self.exclude_self, self.exclude_same_performer, self.shortlist,
                                self.metric)
        except ValueError as exc:
            yield query_error_row(item, MotionError("unsupported_format", str(exc)), self.indexed_at)
            return
        Metrics.counter(NAMESPACE, "queries").inc()
        yield from result_rows(item, cands, cfg.name)


class _WriteWindowFn(beam.DoFn):
    """One window's rows -> `<table>-w<window start>-<uuid>.parquet` per table with rows, each
    written beside and renamed in whole (an append-only table)."""

    def __init__(self, directory: str, specs: dict):
        self.directory, self.specs = directory, specs

    def process(self, element, w=beam.DoFn.WindowParam):
        import io
        import uuid

        import pyarrow as pa
        import pyarrow.parquet as pq

        _, items = element
        start = int(float(w.start)) if hasattr(w, "start") and abs(w.start.micros) < 2**62 else 0
        by_kind: dict[str, list[dict]] = {}
        for kind, row in items:
            by_kind.setdefault(kind, []).append(row)
        written = {}
        for kind, rows in sorted(by_kind.items()):
            name, schema, sort_by = self.specs[kind]
            rows.sort(key=lambda r: tuple("" if r.get(c) is None else str(r.get(c)) for c in sort_by))
            t = pa.Table.from_pylist([{k: r.get(k) for k in schema.names} for r in rows], schema=schema)
            buf = io.BytesIO()
            pq.write_table(t, buf)
            final = f"{name}-w{start:d}-{uuid.uuid4().hex[:8]}.parquet"
            tmp = FileSystems.join(self.directory, f".{final}.tmp")
            with FileSystems.create(tmp) as f:
                f.write(buf.getvalue())
            FileSystems.rename([tmp], [FileSystems.join(self.directory, final)])
            written[name] = {"file": final, "rows": len(rows)}
        yield {"window_start": start, **written}


class WriteWindowedTables(beam.PTransform):
    """("result" | "error", row) -> per fixed window of `interval` seconds, one results and one
    errors Parquet file appended to `directory`; emits each window's summary."""

    def __init__(self, directory: str, interval: float, config_name: str = "default"):
        super().__init__()
        self.directory, self.interval, self.config_name = directory, float(interval), config_name

    def expand(self, rows):
        from ..schemas import ERROR_SCHEMA, RESULT_SCHEMA, schema_with_metadata
        from .query import RESULT

        specs = {
            RESULT: ("results", schema_with_metadata(RESULT_SCHEMA, "results", config=self.config_name), ("query_path", "rank")),
            ERROR: ("errors", schema_with_metadata(ERROR_SCHEMA, "errors"), ERR_SORT),
        }
        return (
            rows
            | "Window" >> beam.WindowInto(window.FixedWindows(self.interval))
            | "OneKey" >> beam.Map(lambda kr: ("append", kr))
            | "PerWindow" >> beam.GroupByKey()
            | "Write" >> beam.ParDo(_WriteWindowFn(self.directory, specs))
        )


class WatchQueries(beam.PTransform):
    """FileEvent -> ranked rows appended per window to `output` (upserted query files are read
    like QueriesFromFiles reads them: MoCap, video, 2D keypoints; deletes are ignored)."""

    def __init__(self, index_dir: str, output: str, interval: float, config="default", top_k=10, labels=None, limits=None,
                 reader_options=None, model_dir=None, exclude_self=False, exclude_same_performer=False, shortlist=None, indexed_at=None,
                 metric: str = "auto"):
        super().__init__()
        self.metric = metric
        self.index_dir, self.output, self.interval = index_dir, output, interval
        self.config, self.top_k, self.shortlist = config, top_k, shortlist
        self.labels, self.limits, self.reader_options, self.model_dir = labels, limits or Limits(), reader_options or {}, model_dir
        self.exclude_self, self.exclude_same_performer, self.indexed_at = exclude_self, exclude_same_performer, indexed_at

    def expand(self, events):
        from .retrieval import resolve_config
        from .query import query_from_row

        def to_query(kr):
            return query_from_row(kr[1]) if kr[0] == SIGNATURE else (ERROR, dict(kr[1], stage="query:" + kr[1]["stage"]))

        return (
            events
            | "Upserts" >> beam.Filter(lambda e: e.kind == UPSERT)
            | "Files" >> beam.Map(lambda e: e.file)
            | "ExpandClips" >> ExpandClips(self.limits, self.indexed_at, query_mode=True)
            | "Spread" >> beam.Reshuffle()
            | "ReadQueries" >> IndexClips(self.labels, self.limits, self.reader_options, self.indexed_at, query_mode=True, model_dir=self.model_dir)
            | "ToQuery" >> beam.Map(to_query)
            | "Rank" >> beam.ParDo(_RankLatestIndexFn(self.index_dir, self.config, self.top_k, self.exclude_self,
                                                      self.exclude_same_performer, self.shortlist, self.indexed_at, self.metric))
            | "Append" >> WriteWindowedTables(self.output, self.interval, resolve_config(self.config).name)
        )
