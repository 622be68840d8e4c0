"""Signature tables as search indexes (Beam-free: pyarrow + numpy).

Stored signatures go from Parquet straight into packed numpy arrays (no Python list per row),
either the whole table or one shard of it: a shard is a row range of one file, decoded from
the Parquet row groups that cover it a few hundred rows at a time (only its rows kept), so a
worker never holds more than its shard.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..schemas.signatures import coarse_bins, config_names, layout_of
from .distance import PackedSignatures
from .retrieval import RetrievalIndex
from .signature import N_FEATURES

__all__ = ["ShardSpec", "shard_specs", "read_shard", "open_shard_file", "read_tables", "StoredIndex", "META_COLUMNS", "stored_coarse"]

log = logging.getLogger(__name__)

META_COLUMNS = ("clip_id", "source_path", "label", "performer", "dataset")
COARSE_COLUMN = "coarse_vector"


def _open(path: str):
    return open(path, "rb")


def open_shard_file(path: str):
    """A table file opened for `read_shard` in a worker: a local file memory-mapped (Parquet reads
    its column chunks in place, no fresh copy of their bytes: a worker's first touch of fresh
    memory is slow on a VM, seconds per shard, and slower when both vCPUs do it at once: see
    README, "Matching on 2 workers"), any other through Beam's FileSystems (GCS, S3, ...)."""
    if "://" not in path:
        import pyarrow as pa

        return pa.memory_map(path, "r")
    from apache_beam.io.filesystems import FileSystems

    return FileSystems.open(path)


class TableFileError(IOError):
    """A file of a signature table that cannot be read; the message names it."""


def _named(path: str, exc: Exception) -> Exception:
    if isinstance(exc, (FileNotFoundError, TableFileError)):
        return exc
    return TableFileError(f"{path}: not a readable signature table file ({type(exc).__name__}: {exc}); "
                          "re-run `index --incremental` to repair the table")


@dataclass(frozen=True)
class ShardSpec:
    path: str
    start: int  # first row (in the file)
    stop: int  # one past the last row

    @property
    def rows(self) -> int:
        return self.stop - self.start


def shard_specs(files: Sequence[str], shard_size: int, open_file: Callable = _open) -> list[ShardSpec]:
    """Row ranges of at most `shard_size` rows covering every file (from the Parquet footers)."""
    specs = []
    for path in sorted(files):
        try:
            with open_file(path) as f:
                n = pq.ParquetFile(f, pre_buffer=False).metadata.num_rows
        except Exception as exc:
            raise _named(path, exc) from exc
        for start in range(0, n, shard_size):
            specs.append(ShardSpec(path, start, min(n, start + shard_size)))
    return specs


def _columns(configs) -> list[str]:
    cols = list(META_COLUMNS)
    for c in configs:
        cols += [f"{c}_rows", f"{c}_features", f"{c}_histogram"]
    # the other configurations' row counts only: which segments each stored coarse vector holds
    cols += [f"{c}_rows" for c in config_names() if c not in configs]
    return cols + [COARSE_COLUMN]


def read_shard(spec: ShardSpec, open_file: Callable = _open, configs=None) -> pa.Table:
    """Only the row groups that overlap the shard's rows, then the exact slice (the columns of
    `configs`, None = every registered configuration)."""
    configs = config_names() if configs is None else configs
    try:
        return _read_shard(spec, open_file, configs)
    except Exception as exc:
        raise _named(spec.path, exc) from exc


SHARD_READ_BATCH = 256  # rows decoded at a time by read_shard


def _read_shard(spec: ShardSpec, open_file: Callable, configs) -> pa.Table:
    with open_file(spec.path) as f:
        pf = pq.ParquetFile(f, pre_buffer=False)  # no Arrow pool threads (they can abort the process at exit)
        groups, first_row, row = [], None, 0
        for g in range(pf.metadata.num_row_groups):
            n = pf.metadata.row_group(g).num_rows
            if row + n > spec.start and row < spec.stop:
                groups.append(g)
                first_row = row if first_row is None else first_row
            row += n
        file_schema = pf.schema_arrow
        columns = [c for c in _columns(configs) if c in set(file_schema.names)]
        schema = pa.schema([file_schema.field(c) for c in columns], metadata=file_schema.metadata)
        # Decoded in batches, keeping only the shard's rows: whole row groups (a shard boundary
        # inside one means two of them) held at once were 1.8x the shard's bytes, touched fresh
        # by every worker's first read (seconds on a VM where a page's first touch is slow)
        parts, pos = [], first_row or 0
        if groups:
            for batch in pf.iter_batches(batch_size=SHARD_READ_BATCH, row_groups=groups, columns=columns, use_threads=False):
                lo, hi = max(spec.start, pos), min(spec.stop, pos + batch.num_rows)
                if hi > lo:
                    parts.append(batch.slice(lo - pos, hi - lo))
                pos += batch.num_rows
                if pos >= spec.stop:
                    break
    return pa.Table.from_batches(parts, schema=schema)


def read_tables(files: Sequence[str], open_file: Callable = _open, configs=None) -> pa.Table:
    configs = config_names() if configs is None else configs
    parts = []
    for path in sorted(files):
        try:
            with open_file(path) as f:
                pf = pq.ParquetFile(f, pre_buffer=False)
                names = set(pf.schema_arrow.names)
                parts.append(pf.read(columns=[c for c in _columns(configs) if c in names], use_threads=False))
        except Exception as exc:
            raise _named(path, exc) from exc
    return pa.concat_tables(parts, promote_options="default") if parts else pa.table({c: [] for c in META_COLUMNS})


def _packed(table: pa.Table, config: str) -> tuple[PackedSignatures | None, np.ndarray]:
    if f"{config}_features" not in table.column_names:  # not read (read_shard's configs)
        return None, np.zeros(0, np.int64)
    rows_col = table.column(f"{config}_rows")
    valid = pc.is_valid(rows_col).to_numpy(zero_copy_only=False).copy()
    feat_col = table.column(f"{config}_features")
    # (one flattened copy of the features, kept when every row is valid: each copy of a shard's
    # features is fresh memory, slow on a VM and contended between workers)
    flat = pc.list_flatten(feat_col).to_numpy(zero_copy_only=False) if len(feat_col) else np.zeros(0, np.float32)
    if not np.isfinite(flat).all():  # a row of an older table with NaN/inf: left out of this config, never in every distance
        combined = feat_col.combine_chunks()
        rows_bad = np.unique(pc.list_parent_indices(combined).to_numpy(zero_copy_only=False)[~np.isfinite(flat)])
        valid[rows_bad] = False
        log.warning("%d %s signature(s) with non-finite values left out (re-run index --incremental)", rows_bad.size, config)
    members = np.flatnonzero(valid).astype(np.int64)
    if members.size == 0:
        return None, members
    sub = table.select([f"{config}_rows", f"{config}_features", f"{config}_histogram"])
    if members.size < table.num_rows:
        sub, flat = sub.filter(pa.array(valid)), None
    sizes = sub.column(f"{config}_rows").to_numpy(zero_copy_only=False).astype(np.int64)
    if flat is None:
        flat = pc.list_flatten(sub.column(f"{config}_features")).to_numpy(zero_copy_only=False)
    feats = flat.astype(np.float32, copy=False).reshape(-1, N_FEATURES)
    offsets = np.zeros(sizes.size + 1, np.int64)
    np.cumsum(sizes, out=offsets[1:])
    hist_col = sub.column(f"{config}_histogram")
    lengths = pc.list_value_length(hist_col).to_numpy(zero_copy_only=False)
    hists = None
    if lengths.size and np.all(lengths == lengths[0]) and lengths[0] > 0:
        hists = pc.list_flatten(hist_col).to_numpy(zero_copy_only=False).astype(np.float32).reshape(sizes.size, int(lengths[0]))
    layout = layout_of(config)
    packed = PackedSignatures(np.ascontiguousarray(feats), offsets, hists, layout, config)
    return packed, members


class StoredIndex:
    """A signature table (or a shard of it) ready to rank against: the RetrievalIndex plus the
    columns result rows and exclusions need. Rows are ordered by (clip_id, source_path) so that
    ties are broken the same way however the table was split."""

    def __init__(self, table: pa.Table, normalization: dict | None):
        if table.num_rows:
            order = pc.sort_indices(table.select(["clip_id", "source_path"]),
                                    sort_keys=[("clip_id", "ascending"), ("source_path", "ascending")])
            if not np.array_equal(order.to_numpy(zero_copy_only=False), np.arange(table.num_rows)):
                table = table.take(order)  # (a copy of every column: skipped when the rows are in order)
        packed, members = {}, {}
        for c in config_names():
            p, m = _packed(table, c)
            if p is not None:
                packed[c], members[c] = p, m
        self.clip_ids = np.array(table.column("clip_id").to_pylist() if table.num_rows else [], dtype=object)
        self.paths = np.array(table.column("source_path").to_pylist() if table.num_rows else [], dtype=object)
        self.labels = table.column("label").to_pylist() if "label" in table.column_names else [None] * table.num_rows
        perf = table.column("performer").to_pylist() if "performer" in table.column_names else [None] * table.num_rows
        self.performers = np.array([p or "" for p in perf], dtype=object)
        self.index = RetrievalIndex(table.num_rows, packed, members, normalization, list(self.clip_ids))
        self._stored_coarse = stored_coarse(table)
        self._coarse = None

    def __len__(self) -> int:
        return self.index.n

    @property
    def coarse(self):
        """The CoarseIndex (transforms/coarse.py): the stored `coarse_vector`s where the table has
        them in the current layout, computed from the signatures for the other clips."""
        if self._coarse is None:
            self._coarse = _coarse_index(self.index, self._stored_coarse)
            self._stored_coarse = None
        return self._coarse


def stored_coarse(table: pa.Table) -> dict | None:
    """{config: [n, length] float32 (NaN rows where absent)} of the stored coarse vectors, or None
    when the table has no such column, one of another layout version, or lengths that do not fit."""
    from .coarse import COARSE_VERSION, coarse_layout, split_coarse

    if COARSE_COLUMN not in table.column_names or table.num_rows == 0:
        return None
    meta = table.schema.field(COARSE_COLUMN).metadata or {}
    if meta.get(b"version", b"").decode() != COARSE_VERSION:
        return None
    col = table.column(COARSE_COLUMN).combine_chunks()
    present = {}
    for c, _ in coarse_layout():
        name = f"{c}_rows"
        present[c] = (pc.is_valid(table.column(name)).to_numpy(zero_copy_only=False) if name in table.column_names
                      else np.zeros(table.num_rows, bool))
    valid = pc.is_valid(col).to_numpy(zero_copy_only=False)
    anyp = np.any(np.stack(list(present.values())), axis=0)
    if not np.array_equal(valid, anyp):  # some rows lack the vector (e.g. reused from an older table)
        for c in present:
            present[c] = present[c] & valid
    offsets = col.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
    flat = col.values.to_numpy(zero_copy_only=False).astype(np.float32, copy=False)
    return split_coarse(flat, offsets, present) if offsets.size else None  # raw offsets into .values (slices too)


def _coarse_index(index: RetrievalIndex, stored: np.ndarray | None):
    from .coarse import coarse_segment
    from .shortlist import CoarseIndex

    segments = stored or {}
    out = {}
    for c, p in index.packed.items():
        members = index.members[c]
        if c in segments:
            seg = np.array(segments[c][members], dtype=np.float32)
            missing = np.flatnonzero(~np.all(np.isfinite(seg), axis=1))
        else:
            seg, missing = None, np.arange(members.size)
        if missing.size == members.size:
            seg = coarse_segment(p.features, p.offsets, p.layout, coarse_bins(c))
        elif missing.size:
            sub = p.subset(missing)
            seg[missing] = coarse_segment(sub.features, sub.offsets, sub.layout, coarse_bins(c))
        out[c] = seg
    return CoarseIndex(out)
