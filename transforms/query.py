"""Beam transforms that rank index clips for queries.

    QueriesFromFiles(patterns, ...)          -> Query | ("error", row)
    MotionsToQueries()                       Motion -> Query | ("error", row)
    RankQueries(table, top_k=10, ...)        -> ("result", row) | ("error", row)
                                                (table: an IndexTable or an index directory)

Two ways to score, with identical results (ties broken by clip id, then clip path):
- whole index (at most `shard_size` clips): the packed index is loaded once per worker
  (`apache_beam.utils.shared.Shared`, straight from Parquet into numpy) and every query is
  ranked against it;
- sharded: the table is split into row ranges of at most `shard_size` clips; the work units are
  (shard, query batch) pairs (queries split into batches by a stable hash of their key; as few
  batches as make the units a multiple of the runner's workers, `auto_query_batches`), so that
  2 or more workers get even shares; each unit scores its batch of the queries (the queries
  are the side input: one copy per worker and bundle) against its shard and keeps the top K per
  query; the lists are merged per query where they are joined with the query. A worker scores
  its bundle's units ordered by shard (each shard read once per bundle) and holds one shard of
  the index at a time.

Exclusions for evaluation (`exclude_self`, `exclude_same_performer`) are applied before top K.

Coarse stage (`shortlist=K`, transforms/coarse.py): a cheap distance on fixed-length vectors
stored with the table picks K candidates per shard (per scoring group), exact distances are
computed on those only. Results equal exact search whenever the true top-k is inside every
shard's shortlist (always when K >= the shard's clips).
"""

from __future__ import annotations

import hashlib
import heapq
import threading
import weakref
from dataclasses import dataclass, field

import apache_beam as beam
import numpy as np
from apache_beam.metrics import Metrics

from ..schemas.signatures import config_names
from .retrieval import clip_distances, resolve_config
from .index import ERROR, SIGNATURE, IndexMotionFiles
from .index_table import IndexTable, load_stored
from .motion import DEPTH_SMOOTHED_NOTE, MotionError
from ._worker_memory import use_small_pages
from .rows import Provenance, error_row, signature_from_row

__all__ = ["Query", "QueriesFromFiles", "MotionsToQueries", "RankQueries", "RESULT", "query_from_row"]

RESULT = "result"
NAMESPACE = "mocap_retrieval.query"


@dataclass(frozen=True, eq=False)
class Query:
    query_id: str
    query_path: str
    clip_id: str  # content id, the same as an index clip with the same bytes
    label: str | None
    performer: str | None
    signatures: dict = field(default_factory=dict)  # config -> Signature | None
    provenance: dict = field(default_factory=dict)  # container path/size/mtime, for error rows
    # a video whose person was seen small: the video path smoothed its depth (mostly noise there);
    # a learned metric then fuses in the default distance (metric.VIDEO_FUSION_WEIGHT)
    depth_smoothed: bool = False
    # a video query (format "video"): a learned metric expands it when not depth_smoothed
    # (metric.VIDEO_EXPANSION)
    video: bool = False


def depth_smoothed(row: dict) -> bool:
    """Whether a signature row is a video query whose depth the video path smoothed."""
    return row.get("format") == "video" and any(str(n).startswith(DEPTH_SMOOTHED_NOTE)
                                                for n in (row.get("reader_notes") or ()))


def query_from_row(row: dict) -> Query:
    return Query(
        query_id="query-" + row["content_hash"][:24],
        query_path=row["source_path"],
        clip_id=row["clip_id"],
        label=row.get("label"),
        performer=row.get("performer"),
        signatures={c: signature_from_row(row, c) for c in config_names()},
        provenance={k: row[k] for k in ("container_path", "container_size", "container_mtime", "container_hash") if k in row},
        depth_smoothed=depth_smoothed(row),
        video=row.get("format") == "video",
    )


class QueriesFromFiles(beam.PTransform):
    """Query files (MoCap of any format the index reads, videos, 2D keypoint files) -> Query, or
    ("error", row) for unreadable ones (no person, too short, unsupported codec, ...)."""

    def __init__(self, patterns, labels=None, limits=None, reader_options=None, indexed_at=None, model_dir=None, export_skeletons=None):
        super().__init__()
        self.patterns = list(patterns)
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits, reader_options, indexed_at
        self.model_dir, self.export_skeletons = model_dir, export_skeletons

    def expand(self, pbegin):
        rows = pbegin | "SignQueries" >> IndexMotionFiles(
            self.patterns, self.labels, self.limits, self.reader_options, self.indexed_at,
            query_mode=True, model_dir=self.model_dir, export_skeletons=self.export_skeletons,
        )
        return rows | "ToQuery" >> beam.Map(lambda kr: query_from_row(kr[1]) if kr[0] == SIGNATURE else (ERROR, dict(kr[1], stage="query:" + kr[1]["stage"])))


def _metric_scorer(stored, metric, config):
    """The MetricScorer (transforms/metric.py) of this stored index, built once per (metric, config)."""
    from .metric import MetricScorer

    key = (metric.checksum(), resolve_config(config).name)
    cache = stored.__dict__.setdefault("_metric_scorers", {})
    if key not in cache:
        cache[key] = MetricScorer(metric, stored.index, config)
    return cache[key]


def rank_candidates(stored, q: Query, config, k: int | None, exclude_self: bool, exclude_same_performer: bool,
                    shortlist: int | None = None, metric=None) -> list[tuple]:
    """The best clips of a loaded index for one query (Beam-free; every ranking path uses it).

    Args:
      stored: a `store.StoredIndex` (the whole table or one shard).
      q: the Query.
      config: retrieval configuration (name or RetrievalConfig).
      k: most candidates (None: all).
      exclude_self: drop clips with the query's content id or path.
      exclude_same_performer: drop clips of the query's performer.
      shortlist: K of the coarse stage (transforms/coarse.py): exact distances only for the K
        candidates (per scoring group) nearest by the coarse distance; None = exact on every clip.
      metric: a learned `transforms.metric.Metric` (None: the configuration's distance).

    Returns [(distance, clip_id, clip_path, clip_label)] best first, ties by (clip_id, path);
    raises ValueError when the query has no signature comparable to `config`."""
    if len(stored) == 0:
        return []
    keep = np.ones(len(stored), dtype=bool)
    if exclude_self:
        keep &= (stored.clip_ids != q.clip_id) & (stored.paths != q.query_path)
    if exclude_same_performer and q.performer:
        keep &= stored.performers != q.performer
    if metric is not None:  # learned metric (transforms/metric.py); exact on embedded clips
        from .metric import VIDEO_EXPANSION, VIDEO_FUSION_WEIGHT

        small = getattr(q, "depth_smoothed", False)
        d = _metric_scorer(stored, metric, config).distances(
            q.signatures, keep, shortlist if shortlist and shortlist > 0 else None,
            stored.coarse if shortlist and shortlist > 0 else None,
            min_per_group=k if k is not None else int(shortlist or 10),
            fuse=VIDEO_FUSION_WEIGHT if small else 0.0,
            expand=VIDEO_EXPANSION if getattr(q, "video", False) and not small else 0)
    elif shortlist is not None and shortlist > 0:
        from .shortlist import shortlist as coarse_shortlist
        from .shortlist import shortlist_distances

        picked = coarse_shortlist(q.signatures, stored.index, stored.coarse, config, int(shortlist), keep,
                                  min_per_group=k if k is not None else int(shortlist))
        if picked.size >= np.count_nonzero(keep):  # every candidate is in: score them as exact search does
            d = clip_distances(q.signatures, stored.index, config)
        else:  # (the same distances, up to the last bit: the batched arithmetic depends on the batch)
            d = shortlist_distances(q.signatures, stored.index, config, picked) if picked.size else np.full(len(stored), np.inf)
    else:
        d = clip_distances(q.signatures, stored.index, config)
    keep &= np.isfinite(d)
    idx = np.flatnonzero(keep)
    # StoredIndex rows are sorted by (clip_id, source_path): position order is the tie-break
    order = idx[_ascending(d[idx], k)]
    return [(float(d[i]), stored.clip_ids[i], stored.paths[i], stored.labels[i]) for i in order]


def _ascending(d: np.ndarray, k: int | None) -> np.ndarray:
    """Positions into d by ascending value, ties by position; the first k (all if None)."""
    if k is not None and k < d.size:
        if k <= 0:
            return np.zeros(0, np.int64)
        part = np.argpartition(d, k - 1)[:k]
        cand = np.flatnonzero(d <= d[part].max())  # every tie of the k-th value
        return cand[np.lexsort((cand, d[cand]))][:k]
    return np.lexsort((np.arange(d.size), d))


def result_rows(q: Query, candidates: list[tuple], config_name: str):
    """("result", row) per candidate of `rank_candidates`, ranked from 1 (RESULT_SCHEMA rows)."""
    for rank, (dist, clip_id, path, label) in enumerate(candidates, start=1):
        yield (
            RESULT,
            {
                "query_id": q.query_id,
                "query_path": q.query_path,
                "rank": rank,
                "clip_id": clip_id,
                "clip_path": path,
                "distance": dist,
                "clip_label": label,
                "query_label": q.label,
                "config": config_name,
            },
        )


def query_error_row(q: Query, exc: MotionError, indexed_at):
    """("error", row) of stage "query" for a query that cannot be ranked (ERROR_SCHEMA row)."""
    p = q.provenance
    prov = Provenance(q.query_path, p.get("container_path", q.query_path), p.get("container_size", 0), p.get("container_mtime", 0.0), container_hash=p.get("container_hash"))
    from .rows import utc_now

    return (ERROR, error_row(prov, "query", exc, indexed_at or utc_now()))


class _RankWholeIndexFn(beam.DoFn):
    """Ranks each query against the whole index, loaded once per worker (`Shared`) straight
    from the Parquet files into numpy (no per-row Python objects). When the table's generation
    was deleted before the worker read it (a query spanning two commits), the worker loads the
    directory's current generation (index_table.load_stored) and ranks with its normalization
    and metric."""

    def __init__(self, table, config, top_k, exclude_self, exclude_same_performer, indexed_at, index_token,
                 shortlist=None, use_metric=True):
        self.table = table
        self.shortlist = shortlist
        self.use_metric = use_metric
        self.index_token = index_token
        self.config = resolve_config(config)
        self.top_k = top_k
        self.exclude_self, self.exclude_same_performer = exclude_self, exclude_same_performer
        self.indexed_at = indexed_at
        # Made here, not in setup(): the handle's key is pickled with the DoFn, so every copy
        # of it in one process (one per thread) shares one loaded index, as RunInference does.
        from apache_beam.utils.shared import Shared

        self._shared = Shared()
        self._stored = None

    def setup(self):
        # The index from ordinary pages (transforms/_worker_memory.py); loading a 20,000-clip
        # table: bench/index_load.py
        use_small_pages()

    def _load(self):
        Metrics.counter(NAMESPACE, "index_loads").inc()
        from apache_beam.io.filesystems import FileSystems

        from . import store

        stored, table = load_stored(self.table, lambda t: store.read_stored_files(t.signature_files, t.normalization, FileSystems.open))
        return _Holder((stored, table.metric if self.use_metric else None))

    def process(self, q):
        if self._stored is None:  # one copy per worker process, shared by its threads
            self._stored = self._shared.acquire(self._load, tag=f"mocap-index-{self.index_token}")
        stored, metric = self._stored.value
        try:
            cands = rank_candidates(stored, q, self.config, self.top_k, self.exclude_self, self.exclude_same_performer,
                                    self.shortlist, metric)
        except ValueError as exc:
            yield query_error_row(q, MotionError("unsupported_format", str(exc)), self.indexed_at)
            return
        Metrics.counter(NAMESPACE, "queries").inc()
        yield from result_rows(q, cands, self.config.name)


class _Holder:
    """Shared.acquire needs a weak-referenceable object."""

    def __init__(self, value):
        self.value = value


def query_batch(q: "Query", batches: int) -> int:
    """The query batch (0..batches-1) of a query: a stable hash of its key, the same in every
    worker process (not Python's salted hash())."""
    if batches <= 1:
        return 0
    digest = hashlib.blake2b(f"{q.query_id}\0{q.query_path}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % batches


def work_units(specs, batches: int) -> list[tuple]:
    """(shard spec, query batch) pairs: every query meets every shard exactly once."""
    return [(spec, b) for spec in specs for b in range(max(1, batches))]


def auto_query_batches(n_shards: int, workers: int | None = None, target_units: int = 32, most: int = 64) -> int:
    """Query batches per shard.

    Every extra batch costs a re-read of the shard on each worker that gets one of its units
    (reading and packing a shard costs about as much as scoring 50 queries against it), so when
    the runner names its worker count the batches are the fewest that make the units a multiple
    of the workers, at least 2 per worker (8 shards on 2 workers: 1 batch, 4 whole shards each;
    5 shards: 2 batches). Otherwise about `target_units` units (a runner that does not say how
    many workers it has: whole shards alone split unevenly when there are few of them).

    Args:
      n_shards: shards of the index.
      workers: worker processes of the runner (None: unknown; 1: whole shards).
      target_units: the units aimed at when `workers` is unknown.
      most: the most batches."""
    n = max(1, n_shards)
    if workers == 1:
        return 1
    if workers and workers > 1:
        for b in range(1, most + 1):
            if (n * b) % workers == 0 and n * b >= 2 * workers:
                return b
        return most
    return int(min(most, max(1, -(-target_units // n))))


def runner_workers(options) -> int | None:
    """Worker processes a pipeline's options ask for: the DirectRunner's multi-process workers
    (``--direct_num_workers``, 0 = one per core), else ``--max_num_workers`` / ``--num_workers``
    (Dataflow); None when the options do not say."""
    import os

    from apache_beam.options.pipeline_options import DirectOptions, WorkerOptions

    if options is None:
        return None
    d = options.view_as(DirectOptions)
    if d.direct_running_mode in ("multi_processing", "multi_threading"):
        return int(d.direct_num_workers) or os.cpu_count() or 1
    w = options.view_as(WorkerOptions)
    return w.max_num_workers or w.num_workers or None


# The shards held by this process's _ScoreShardFn instances (one per thread), by shard and
# columns: threads scoring the same shard share one copy. Weak values, not Beam's Shared: Shared
# keeps the last object it handed out alive, so the previous shard would live on while the next
# one is read (two shards at a time).
_SHARDS: "weakref.WeakValueDictionary" = weakref.WeakValueDictionary()
_SHARDS_LOCK = threading.Lock()


# Queries whose coarse distances a scoring worker computes together (shortlist.CoarseIndex.prefetch):
# each block of a shard's coarse vectors is read once per this many queries; their distances
# (float64, one vector per query and scoring group) are held meanwhile.
PREFETCH_QUERIES = 32


class _ScoreShardFn(beam.DoFn):
    """Work units: an index shard (a row range of one Parquet file) against one batch of the
    queries (all queries when there is one batch).

    The units of a bundle are collected and scored at its end, ordered by shard, so that a
    worker reads each shard once per bundle whatever order the runner delivers them in (the
    DirectRunner's multi-process workers get one bundle each per stage); one shard is held at a
    time (memory flat in N), and threads of one worker process scoring the same shard hold one
    copy (`_SHARDS`). Only the columns of the configuration are read (its primary and
    fallback signatures: the paper columns alone are half a shard's bytes)."""

    # Large arrays and Arrow buffers from ordinary pages (transforms/_worker_memory.py): numpy's
    # huge-page advice and Arrow's mimalloc made a fresh worker's first shard cost seconds of
    # system time on a VM, more when both vCPUs fault at once. One switch per process, set in
    # setup() (only where memory comes from, never a value); a subclass may keep them.
    numpy_huge_pages = False

    def __init__(self, normalization, config, top_k, exclude_self, exclude_same_performer, shortlist=None, metric=None,
                 query_batches: int = 1):
        self.shortlist = shortlist
        self.metric = metric
        self.normalization = normalization
        self.config = resolve_config(config)
        self.top_k = top_k
        self.exclude_self, self.exclude_same_performer = exclude_self, exclude_same_performer
        self.query_batches = max(1, int(query_batches))
        self.configs = [c for c in (self.config.signature, self.config.fallback) if c]
        self._norm_key = hashlib.blake2b(repr(normalization).encode(), digest_size=8).hexdigest()
        self._held = None  # (spec, _Holder) of the shard this instance scores now
        self._pending = []

    def _stored(self, spec):
        from .store import open_shard_file, read_stored_shard

        if self._held is not None and self._held[0] == spec:
            return self._held[1].value
        self._held = None  # drop the previous shard before reading the next: memory flat in N
        tag = (spec.path, spec.start, spec.stop, tuple(self.configs), self._norm_key)
        with _SHARDS_LOCK:
            holder = _SHARDS.get(tag)
        if holder is None:
            try:
                stored = read_stored_shard(spec, self.normalization, open_shard_file, self.configs)
            except FileNotFoundError as exc:
                # Shards of two generations cannot be merged into one ranking: no retry here.
                raise IOError(f"{spec.path}: the index generation this sharded query started on was deleted while it ran "
                              "(more commits than --keep-generations keeps); run the query again") from exc
            Metrics.counter(NAMESPACE, "shards").inc()
            loaded = _Holder(stored)
            with _SHARDS_LOCK:  # another thread may have loaded it meanwhile: keep one copy
                holder = _SHARDS.setdefault(tag, loaded)
        self._held = (spec, holder)
        return holder.value

    def setup(self):
        if not self.numpy_huge_pages:
            use_small_pages()

    def start_bundle(self):
        self._pending = []

    def process(self, unit, queries):
        self._pending.append((unit, queries))

    def finish_bundle(self):
        from apache_beam.transforms.window import GlobalWindows

        pending, self._pending = self._pending, []
        pending.sort(key=lambda uq: (uq[0][0].path, uq[0][0].start, uq[0][0].stop, uq[0][1]))
        # One list per query and bundle: a query's lists from the bundle's shards merged here as
        # the join merges them (top K of a total order: the same result), so the shuffle after
        # the last unit carries one per query and worker, not one per shard (40,000 lists for
        # 1,000 queries x 40 shards; the 2-worker run's tail after its last unit was 7.9 s)
        merge, got = _MergeTopK(self.top_k), {}
        for (spec, batch), queries in pending:
            for key, cands in self._score(spec, batch, queries):
                prev = got.get(key)
                got[key] = cands if prev is None else prev if cands is None else merge.merge_accumulators([prev, cands])
        self._held = None
        for kv in got.items():
            yield GlobalWindows.windowed_value(kv)

    def _score(self, spec, batch, queries):
        todo = [q for q in queries if query_batch(q, self.query_batches) == batch]
        if not todo:
            return
        stored = self._stored(spec)
        Metrics.counter(NAMESPACE, "work_units").inc()
        batched = bool(self.shortlist and self.shortlist > 0 and self.metric is None and not self.exclude_self
                       and not self.exclude_same_performer)
        from .shortlist import prefetch_shortlists

        for start in range(0, len(todo), PREFETCH_QUERIES):
            part = todo[start : start + PREFETCH_QUERIES]
            if batched:  # the coarse stage of these queries at once (the same values: shortlist.CoarseIndex.prefetch)
                prefetch_shortlists([q.signatures for q in part], stored.index, stored.coarse, self.config)
            for q in part:
                try:
                    cands = rank_candidates(stored, q, self.config, self.top_k, self.exclude_self, self.exclude_same_performer,
                                            self.shortlist, self.metric)
                except ValueError:
                    cands = None  # the query has no comparable signature; reported once, below
                yield ((q.query_id, q.query_path), cands)
        if batched:
            stored.coarse.clear_prefetch()


class _MergeTopK(beam.CombineFn):
    """Merges per-shard candidate lists (each sorted) into the global top K."""

    def __init__(self, top_k):
        self.top_k = top_k

    def create_accumulator(self):
        return []

    def add_input(self, acc, cands):
        return acc if cands is None else self.merge_accumulators([acc, cands])

    def merge_accumulators(self, accs):
        merged = list(heapq.merge(*[a for a in accs if a], key=lambda c: (c[0], c[1], c[2])))
        return merged[: self.top_k] if self.top_k is not None else merged

    def extract_output(self, acc):
        return acc


@dataclass(eq=False)
class RankQueries(beam.PTransform):
    """Queries (plus passing error rows) -> ("result", row) per (query, rank) | ("error", row).

    Scores whole-index (the table loaded once per worker process) when the table has at most
    `shard_size` rows, else sharded: each shard takes its own candidates and exact distances on
    them, and a per-query merge keeps the top K (with `shortlist` >= shard_size the results are
    those of exact search).

    Args:
      table: the index: an `IndexTable`, or a table directory (resolved to one here). Its files,
        row count, normalization and learned metric are of one generation.
      top_k: results per query (None or 0: every clip).
      config: retrieval configuration: "default", "paper", or a RetrievalConfig (e.g. with the
        weights of `fit-weights`).
      metric: "auto": the table's learned metric when it has one; "none": the configuration's
        own distance.
      shard_size: most clips a worker scores at once (and the whole-index threshold).
      shortlist: K of the coarse stage (transforms/coarse.py); None: exact on every clip.
      exclude_self: drop index clips with the query's content or path.
      exclude_same_performer: drop index clips of the query's performer.
      indexed_at: the time written into error rows (fix it for byte-identical re-runs).
      force_mode: "whole_index" or "sharded" instead of the choice by size.
      query_batches: sharded scoring's query batches per shard (None: auto_query_batches).
      index_token: the per-process cache key of the loaded index (default: the table's
        directory and generation).
    """

    table: IndexTable | str
    top_k: int | None = 10
    config: object = "default"
    metric: str = "auto"
    shard_size: int = 20_000
    shortlist: int | None = None
    exclude_self: bool = False
    exclude_same_performer: bool = False
    indexed_at: object = None
    force_mode: str | None = None
    query_batches: int | None = None
    index_token: str | None = None

    def __post_init__(self):
        super().__init__()
        if isinstance(self.table, str):
            self.table = IndexTable(self.table)
        if not isinstance(self.table, IndexTable):
            raise TypeError(f"RankQueries takes an IndexTable or an index directory, not {type(self.table).__name__}")
        if self.metric not in ("auto", "none"):
            raise ValueError(f"metric must be 'auto' or 'none', not {self.metric!r}")
        self.query_batches = int(self.query_batches) if self.query_batches else None
        self.shortlist = int(self.shortlist) if self.shortlist else None
        self.config = resolve_config(self.config)
        self.top_k = self.top_k if self.top_k and self.top_k > 0 else None
        self.shard_size = max(1, int(self.shard_size))
        self.index_token = self.index_token or self.table.token
        self.mode = self.force_mode or ("whole_index" if self.table.rows <= self.shard_size else "sharded")

    def expand(self, items: beam.PCollection) -> beam.PCollection:
        errors = items | "PassErrors" >> beam.Filter(lambda x: isinstance(x, tuple) and x[0] == ERROR)
        queries = items | "Queries" >> beam.Filter(lambda x: isinstance(x, Query))
        if self.mode == "whole_index":
            ranked = queries | "RankWholeIndex" >> beam.ParDo(
                _RankWholeIndexFn(self.table, self.config, self.top_k, self.exclude_self, self.exclude_same_performer,
                                  self.indexed_at, self.index_token, self.shortlist, self.metric == "auto")
            )
        else:
            from apache_beam.io.filesystems import FileSystems

            from .store import shard_specs

            # the footers are read here: a generation deleted since the handle was made is replaced by the current one
            specs, table = load_stored(self.table, lambda t: shard_specs(t.signature_files, self.shard_size, FileSystems.open))
            batches = self.query_batches or auto_query_batches(len(specs), runner_workers(items.pipeline.options))
            units = work_units(specs, batches)
            shards = items.pipeline | "ShardSpecs" >> beam.Create(units, reshuffle=False) | "SpreadShards" >> beam.Reshuffle()
            per_shard = shards | "ScoreShards" >> beam.ParDo(
                _ScoreShardFn(table.normalization, self.config, self.top_k, self.exclude_self, self.exclude_same_performer,
                              self.shortlist, table.metric if self.metric == "auto" else None, batches),
                beam.pvalue.AsList(queries),
            )
            config_name, indexed_at = self.config.name, self.indexed_at
            # Into the join goes what the result and error rows need, not the signatures (tens of
            # kB per query, decoded and re-encoded by the runner's shuffle after the last unit)
            by_key = queries | "KeyQueries" >> beam.Map(lambda q: ((q.query_id, q.query_path), _joined(q, config_name)))
            merge = _MergeTopK(self.top_k)

            def emit(element):
                _, grouped = element
                qs = list(grouped["query"])
                if not qs:
                    return
                q = qs[0]
                # the per-shard lists merged here, in the join: a separate per-key combine was
                # one more stage (and barrier) per run for lists of top_k rows
                got = merge.merge_accumulators([c for c in grouped["cands"] if c])
                if not got and not q.comparable:
                    yield query_error_row(q, MotionError("unsupported_format", "the query has no signature comparable to this configuration"), indexed_at)
                    return
                Metrics.counter(NAMESPACE, "queries").inc()
                yield from result_rows(q, got, config_name)

            ranked = {"query": by_key, "cands": per_shard} | "JoinQueries" >> beam.CoGroupByKey() | "Emit" >> beam.FlatMap(emit)
        return (ranked, errors) | "ResultsAndErrors" >> beam.Flatten()


def _comparable(q: Query, config_name: str) -> bool:
    cfg = resolve_config(config_name)
    return any(q.signatures.get(c) is not None for c in (cfg.signature, cfg.fallback) if c)


@dataclass(frozen=True)
class _JoinedQuery:
    """A Query without its signatures (what `result_rows` and `query_error_row` read), plus
    whether it has a signature the configuration compares."""

    query_id: str
    query_path: str
    label: str | None
    provenance: dict
    comparable: bool


def _joined(q: Query, config_name: str) -> _JoinedQuery:
    return _JoinedQuery(q.query_id, q.query_path, q.label, dict(q.provenance), _comparable(q, config_name))


# ---------------------------------------------------------------------------------------------
# Queries from motions a user's pipeline already holds (their own reader or pose estimator)


def motion_content_hash(motion) -> str:
    """A content hash of a Motion (positions, fps, joint names): equal motions give equal query ids."""
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(motion.positions, dtype=np.float32).tobytes())
    h.update(repr((round(float(motion.fps), 6), tuple(motion.joint_names))).encode("utf-8"))
    return h.hexdigest()


class _MotionToQueryFn(beam.DoFn):
    def __init__(self, labels, indexed_at):
        self.labels = labels or {}
        self.indexed_at = indexed_at

    def process(self, motion):
        from .rows import lookup_label, signature_row, utc_now

        now = self.indexed_at or utc_now()
        source = motion.source or "motion"
        prov = Provenance(source, source, 0, 0.0, content_hash=motion_content_hash(motion))
        try:
            row = signature_row(motion, prov, lookup_label(self.labels, source), now)
        except MotionError as exc:
            yield (ERROR, error_row(prov, "query:signature", exc, now))
            return
        except Exception as exc:  # never crash the pipeline on one motion
            yield (ERROR, error_row(prov, "query:signature", MotionError("internal_error", f"{type(exc).__name__}: {exc}"), now))
            return
        yield query_from_row(row)


class MotionsToQueries(beam.PTransform):
    """`Motion` objects -> `Query` (all signature configurations computed), or ("error", row)
    for a motion no signature can be computed from. Feed the result to `RankQueries`.

    For users with their own reader or pose estimator: anything that yields `Motion`
    (positions [F, J, 3] in metres, fps, joint names) can be ranked against an index.

    Args:
      labels: {file name: LabelInfo} for query labels (matched on `motion.source`'s file name).
      indexed_at: the time written into error rows (fix it for byte-identical re-runs).
    """

    def __init__(self, labels=None, indexed_at=None):
        super().__init__()
        self.labels, self.indexed_at = labels, indexed_at

    def expand(self, motions):
        return motions | "SignMotions" >> beam.ParDo(_MotionToQueryFn(self.labels, self.indexed_at))
