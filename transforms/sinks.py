"""One terminal sink for several Parquet tables: (kind, row) -> <table>-<generation>-SSSSS-of-NNNNN.parquet.

    WriteTables(directory, tables, generation, num_shards) -> one summary dict per table set

Why not one WriteToParquet per table: the DaskRunner (Beam 2.78) computes only the LAST applied
transform of a pipeline, so with two sinks one table is silently never written. Here every
table goes through the same two stages, and the last one depends on all rows of all tables:

1. WriteBundles: each bundle (a Dask partition, a Dataflow/Flink bundle) buffers its rows per
   table (up to max_rows_per_file or about max_bytes_per_file per file), writes them with
   pyarrow to `<directory>/.tmp-<generation>/<table>-<digest>-<uuid>.parquet`, and emits one
   record per file written. A retried or zombie attempt writes under another
   uuid, and only the records of successful attempts reach stage 2, so nothing is counted twice.
   With num_shards > 0 rows are grouped by a stable hash into exactly that many files instead.
2. Finalize (a single element, after a GroupByKey on one key): sorts the records by (table,
   content digest), renames them to `<table>-<generation>-SSSSS-of-NNNNN.parquet`, writes an
   empty file for a table that got no rows (as WriteToParquet does), deletes the temporary
   folder with any orphans, and emits the summary {table: {"files": [...], "rows": n}}.

Rows inside a file are sorted by the table's sort columns, and file names come from the rows'
content, so the same rows in the same bundles give the same files on every runner.
"""

from __future__ import annotations

import hashlib
import uuid
import zlib
from dataclasses import dataclass
from typing import Mapping, Sequence

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.transforms.window import GlobalWindows

__all__ = ["TableSpec", "WriteTables"]

_MARKER = "__finalize__"


@dataclass(frozen=True)
class TableSpec:
    """Where rows of one kind go: `<name>-<generation>-*.parquet` with `schema`, sorted by `sort_by`."""

    name: str
    schema: object  # pyarrow.Schema (kept untyped so this module imports without pyarrow at parse time)
    sort_by: tuple[str, ...] = ()


def _sort_key(row: dict, columns: Sequence[str]):
    return tuple("" if row.get(c) is None else str(row.get(c)) for c in columns)


def _parquet_bytes(rows: list[dict], spec: TableSpec):
    """The Parquet file of `rows`, as a bytes-like pyarrow Buffer (not copied into a bytes object)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist([{k: r.get(k) for k in spec.schema.names} for r in rows], schema=spec.schema)
    sink = pa.BufferOutputStream()
    # Float lists (signatures, ~10^4 distinct values a row) gain nothing from dictionary encoding
    # or min/max statistics and cost most of the write (0.12 -> 0.03 s per 200 signature rows);
    # the table read back is the same (tests/test_sinks_encoding.py).
    pq.write_table(table, sink, **_write_options(spec.schema))
    return sink.getvalue()


def _write_options(schema) -> dict:
    """pq.write_table options: dictionary encoding and statistics on all but the float lists."""
    plain = _float_list_columns(schema)
    keep = [n for n in schema.names if n not in plain]
    return {"use_dictionary": keep if plain else True, "write_statistics": keep if plain else True}


def _float_list_columns(schema) -> set[str]:
    import pyarrow as pa

    return {f.name for f in schema if pa.types.is_list(f.type) and pa.types.is_floating(f.type.value_type)}


def _write_tmp(tmp_dir: str, spec: TableSpec, rows: list[dict]) -> dict:
    rows = sorted(rows, key=lambda r: _sort_key(r, spec.sort_by))
    data = _parquet_bytes(rows, spec)
    digest = hashlib.sha256(data).hexdigest()
    path = FileSystems.join(tmp_dir, f"{spec.name}-{digest[:20]}-{uuid.uuid4().hex[:8]}.parquet")
    with FileSystems.create(path) as f:
        f.write(memoryview(data))
    return {"table": spec.name, "path": path, "digest": digest, "rows": len(rows)}


class _WriteBundlesFn(beam.DoFn):
    """(kind, row) -> one record per Parquet file written (one per table per bundle, or more
    when a bundle exceeds max_rows_per_file)."""

    def __init__(self, tmp_dir: str, tables: Mapping[str, TableSpec], max_rows_per_file: int, max_bytes_per_file: int):
        self.tmp_dir = tmp_dir
        self.tables = dict(tables)
        self.max_rows_per_file = max_rows_per_file
        self.max_bytes_per_file = max_bytes_per_file

    def setup(self):
        # The table and its Parquet bytes (tens of MB a bundle) from ordinary pages, not huge
        # pages of Arrow's mimalloc arenas: a fresh worker's first write cost about twice the
        # system time with them (transforms/_worker_memory.py)
        from ._worker_memory import use_small_pages

        use_small_pages()

    def start_bundle(self):
        self.buffers: dict[str, list[dict]] = {k: [] for k in self.tables}
        self.sizes: dict[str, int] = {k: 0 for k in self.tables}

    def _flush(self, kind: str):
        rows, self.buffers[kind], self.sizes[kind] = self.buffers[kind], [], 0
        return _write_tmp(self.tmp_dir, self.tables[kind], rows) if rows else None

    def process(self, kind_row):
        kind, row = kind_row
        if kind not in self.tables:
            raise ValueError(f"row of unknown kind {kind!r}: expected one of {sorted(self.tables)}")
        self.buffers[kind].append(row)
        self.sizes[kind] += _approx_bytes(row)
        if len(self.buffers[kind]) >= self.max_rows_per_file or self.sizes[kind] >= self.max_bytes_per_file:
            yield self._flush(kind)

    def finish_bundle(self):
        for kind in self.tables:
            record = self._flush(kind)
            if record is not None:
                yield GlobalWindows.windowed_value(record)


def _approx_bytes(row: dict) -> int:
    """Rough in-memory size of a row (signature rows carry float lists of ~10^4 values)."""
    n = 64
    for v in row.values():
        n += 8 * len(v) if isinstance(v, (list, tuple, bytes, str)) else 8
    return n


def _shard_of(kind_row, tables: Mapping[str, TableSpec], num_shards: int):
    kind, row = kind_row
    if kind not in tables:
        raise ValueError(f"row of unknown kind {kind!r}: expected one of {sorted(tables)}")
    key = "\x1f".join(_sort_key(row, tables[kind].sort_by) or (repr(sorted(row.items())),))
    return (kind, zlib.crc32(key.encode("utf-8")) % num_shards), row


class _WriteShardFn(beam.DoFn):
    """((kind, shard), rows) -> the record of the one file holding that shard."""

    def __init__(self, tmp_dir: str, tables: Mapping[str, TableSpec]):
        self.tmp_dir = tmp_dir
        self.tables = dict(tables)

    def setup(self):
        from ._worker_memory import use_small_pages  # as _WriteBundlesFn

        use_small_pages()

    def process(self, element):
        (kind, shard), rows = element
        record = _write_tmp(self.tmp_dir, self.tables[kind], list(rows))
        record["shard"] = shard
        yield record


class _FinalizeFn(beam.DoFn):
    """(key, [records]) -> renames the temporary files to their final names; the summary."""

    def __init__(self, directory: str, tmp_dir: str, tables: Mapping[str, TableSpec], generation_part: str, num_shards: int):
        self.directory = directory
        self.tmp_dir = tmp_dir
        self.tables = dict(tables)
        self.generation_part = generation_part
        self.num_shards = num_shards

    def process(self, element):
        _, records = element
        records = [r for r in records if r != _MARKER]
        summary = {}
        for spec in self.tables.values():
            mine = sorted((r for r in records if r["table"] == spec.name), key=lambda r: (r.get("shard", 0), r["digest"], r["path"]))
            if self.num_shards:
                present = {r["shard"] for r in mine}
                for shard in range(self.num_shards):  # exactly num_shards files, as WriteToParquet(num_shards=N)
                    if shard not in present:
                        mine.append(dict(_write_tmp(self.tmp_dir, spec, []), shard=shard))
                mine.sort(key=lambda r: r["shard"])
            elif not mine:  # no rows: one empty file, so the table exists with its schema
                mine = [_write_tmp(self.tmp_dir, spec, [])]
            n = len(mine)
            finals = [FileSystems.join(self.directory, f"{spec.name}{self.generation_part}-{i:05d}-of-{n:05d}.parquet") for i in range(n)]
            sources, dests = [], []
            for record, final in zip(mine, finals):
                if FileSystems.exists(record["path"]):
                    sources.append(record["path"])
                    dests.append(final)
                elif not FileSystems.exists(final):  # a retried finalize finds it already moved
                    raise IOError(f"{record['path']}: a written {spec.name} file is missing")
            if sources:
                FileSystems.rename(sources, dests)
            summary[spec.name] = {"files": finals, "rows": sum(r["rows"] for r in mine)}
        _delete_tree(self.tmp_dir)  # orphans of failed or duplicate bundle attempts
        yield summary


def _delete_tree(folder: str) -> None:
    """Deletes the temporary folder. Not fatal when it fails (the rows are written; the folder
    lies inside the run's staging folder, which the commit or the next run removes), but said."""
    import logging

    log = logging.getLogger(__name__)
    try:
        leftovers = [m.path for m in FileSystems.match([FileSystems.join(folder, "*")])[0].metadata_list]
    except Exception as exc:  # a listing failure is not "nothing there": keep the folder, say so
        log.warning("could not list %s to delete it: %s", folder, exc)
        return
    for paths in (leftovers, [folder]):  # object stores have no folders: delete the objects first
        try:
            if paths and (paths is leftovers or FileSystems.exists(folder)):
                FileSystems.delete(paths)
        except Exception as exc:
            log.warning("could not delete %s: %s", paths[0] if len(paths) == 1 else folder, exc)


class WriteTables(beam.PTransform):
    """(kind, row) -> one set of Parquet tables in `directory`, in a single terminal stage.

    tables: {kind: TableSpec}; a row of any other kind fails the pipeline. Returns a
    PCollection holding one summary dict, {table name: {"files": [...], "rows": n}}, produced
    by the last step, which depends on every row (so the DaskRunner computes everything).
    """

    def __init__(
        self,
        directory: str,
        tables: Mapping[str, TableSpec],
        generation: str = "",
        num_shards: int = 0,
        max_rows_per_file: int = 100_000,
        max_bytes_per_file: int = 64 << 20,
    ):
        super().__init__()
        self.directory = directory
        self.tables = dict(tables)
        self.generation = generation
        self.num_shards = int(num_shards or 0)
        self.max_rows_per_file = max_rows_per_file
        self.max_bytes_per_file = max_bytes_per_file

    def expand(self, rows):
        gen_part = f"-{self.generation}" if self.generation else ""
        tmp_dir = FileSystems.join(self.directory, f".tmp{gen_part or '-' + uuid.uuid4().hex[:12]}")
        if self.num_shards:
            records = (
                rows
                | "Shard" >> beam.Map(_shard_of, self.tables, self.num_shards)
                | "GroupShards" >> beam.GroupByKey()
                | "WriteShards" >> beam.ParDo(_WriteShardFn(tmp_dir, self.tables))
            )
        else:
            records = rows | "WriteBundles" >> beam.ParDo(_WriteBundlesFn(tmp_dir, self.tables, self.max_rows_per_file, self.max_bytes_per_file))
        # The marker makes Finalize run once even when there are no rows at all.
        marker = rows.pipeline | "Marker" >> beam.Create([_MARKER])
        return (
            (records, marker)
            | "AllFiles" >> beam.Flatten()
            | "OneKey" >> beam.Map(lambda r: (None, r))
            | "Gather" >> beam.GroupByKey()
            | "Finalize" >> beam.ParDo(_FinalizeFn(self.directory, tmp_dir, self.tables, gen_part, self.num_shards))
        )
