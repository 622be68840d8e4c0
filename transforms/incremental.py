"""Incremental re-indexing: rows of unchanged files are reused, new and changed files indexed.

    IncrementalIndex(patterns, existing) -> ("signature" | "error", row), only new/changed files recomputed

A file is unchanged when its size and mtime (then, for a new mtime alone, its content hash)
match its stored rows, the files it depended on (an AMC's ASF) are unchanged, and its rows were
made with the current signature version and the same reader options and limits.
"""

from __future__ import annotations

import hashlib

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.metrics import Metrics

from .index import NAMESPACE, SIGNATURE, IndexFiles
from .matching import MatchInputFiles, stat_literal
from .motion import Limits, MotionError
from .rows import index_options, lookup_label, row_is_finite
from .signature import SIGNATURE_FORMAT_VERSION

__all__ = ["IncrementalIndex"]



def _sha256_file(path: str, limit: int) -> str:
    h = hashlib.sha256()
    total = 0
    with FileSystems.open(path, compression_type="uncompressed") as f:
        while chunk := f.read(1 << 20):
            total += len(chunk)
            if total > limit:
                raise MotionError("limit_exceeded", f"{path}: larger than {limit} bytes")
            h.update(chunk)
    return h.hexdigest()


def _dependencies_unchanged(rows: list[dict]) -> bool:
    for row in rows:
        for dep in row.get("dependencies") or []:
            path, size, mtime = dep.rsplit("|", 2)
            if mtime == "0":  # inside the same archive: covered by the container's own check
                continue
            try:
                meta = stat_literal(path)
            except MotionError:
                return False  # cannot tell: re-index
            if not meta or meta[0].size_in_bytes != int(size) or repr(float(meta[0].last_updated_in_seconds or 0.0)) != mtime:
                return False
    return True


class _DecideFn(beam.DoFn):
    """Per container path: reuse stored rows, or send the file to be (re)indexed."""

    def __init__(self, limits: Limits, options: str | None = None, labels=None):
        self.limits = limits
        self.options = options
        self.labels = labels
        self.counters = {k: Metrics.counter(NAMESPACE, f"incremental_{k}")
                         for k in ("new", "changed", "unchanged", "touched", "deleted", "options_changed", "non_finite")}

    def _relabel(self, kind_row):
        """A reused signature row gets the current run's labels (--labels may have changed); a run
        without --labels keeps the labels the table has (a nightly run need not repeat them)."""
        kind, row = kind_row
        if kind != SIGNATURE or self.labels is None:
            return kind_row
        info = lookup_label(self.labels, row["source_path"])
        return kind, dict(row, label=info.label, performer=info.performer, dataset=info.dataset)

    def process(self, element):
        path, grouped = element
        files, old = list(grouped["files"]), list(grouped["old"])
        if not files:
            self.counters["deleted"].inc()
            return
        f = files[0]
        if not old or f.problem is not None:
            self.counters["new"].inc()
            yield ("process", f)
            return
        rows = [r for _, r in old]
        if self.options is not None and any(r.get("index_options") != self.options for r in rows):
            self.counters["options_changed"].inc()  # other --bvh-units, limits, ...: re-index
            yield ("process", f)
            return
        if not all(row_is_finite(r) for k, r in old if k == SIGNATURE):
            self.counters["non_finite"].inc()
            yield ("process", f)
            return
        current_version = all(r.get("signature_version") == SIGNATURE_FORMAT_VERSION for r in rows)
        same_stat = all(r["container_size"] == f.size and r["container_mtime"] == f.mtime for r in rows)
        if current_version and same_stat and _dependencies_unchanged(rows):
            self.counters["unchanged"].inc()
            for kind_row in old:
                yield ("reuse", self._relabel(kind_row))
            return
        if current_version and _dependencies_unchanged(rows) and all(r["container_size"] == f.size for r in rows):
            # Same size, new mtime: compare content before recomputing anything.
            stored = {r.get("container_hash") for r in rows}
            try:
                now = _sha256_file(f.path, max(self.limits.max_file_bytes, self.limits.max_decompressed_bytes))
            except Exception:
                now = None
            if now is not None and stored == {now}:
                self.counters["touched"].inc()
                for kind, r in old:
                    yield ("reuse", self._relabel((kind, dict(r, container_mtime=f.mtime))))
                return
        self.counters["changed"].inc()
        yield ("process", f)


class IncrementalIndex(beam.PTransform):
    """Like IndexMotionFiles, but rows of files whose size and mtime (then content hash) are
    unchanged since `existing` are reused; rows of files that are gone are dropped.

    existing: PCollection of ("signature" | "error", row) from the current tables.
    """

    def __init__(self, patterns, existing, labels=None, limits=None, reader_options=None, indexed_at=None,
                 allow_empty: bool = False):
        super().__init__()
        self.patterns = list(patterns)
        self.existing = existing
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits or Limits(), reader_options, indexed_at
        self.allow_empty = allow_empty

    def expand(self, pbegin):
        files = pbegin | "MatchFiles" >> MatchInputFiles(self.patterns, self.allow_empty)
        keyed_files = files | "KeyFiles" >> beam.Map(lambda f: (f.path, f))
        keyed_old = self.existing | "KeyOld" >> beam.Map(lambda kr: (kr[1]["container_path"], kr))
        decisions = (
            {"files": keyed_files, "old": keyed_old}
            | "Join" >> beam.CoGroupByKey()
            | "Decide" >> beam.ParDo(_DecideFn(self.limits, index_options(self.reader_options, self.limits), self.labels)).with_input_types(tuple)
        )
        # Two Filters rather than tagged outputs: some runners do not separate tags.
        reused = decisions | "Reused" >> beam.Filter(lambda d: d[0] == "reuse") | "ReusedRows" >> beam.Map(lambda d: d[1])
        to_index = decisions | "ToIndex" >> beam.Filter(lambda d: d[0] == "process") | "Files" >> beam.Map(lambda d: d[1])
        fresh = to_index | "IndexChanged" >> IndexFiles(self.labels, self.limits, self.reader_options, self.indexed_at, as_pairs=True)
        return (reused, fresh) | "All" >> beam.Flatten()
