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

__all__ = ["ShardSpec", "shard_specs", "read_shard", "read_stored_shard", "read_stored_files", "open_shard_file", "read_tables",
           "StoredIndex", "META_COLUMNS", "stored_coarse"]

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


def _shard_batches(pf, spec: ShardSpec, columns):
    """The shard's rows of `columns`, in file order, SHARD_READ_BATCH rows decoded at a time (only
    the row groups that overlap it; whole row groups held at once were 1.8x the shard's bytes)."""
    groups, first_row, row = [], None, 0
    for g in range(pf.metadata.num_row_groups):
        n = pf.metadata.row_group(g).num_rows
        if row + n > spec.start and row < spec.stop:
            groups.append(g)
            first_row = row if first_row is None else first_row
        row += n
    if not groups:
        return
    pos = first_row
    for batch in pf.iter_batches(batch_size=SHARD_READ_BATCH, row_groups=groups, columns=columns, use_threads=False):
        lo, hi = max(spec.start, pos), min(spec.stop, pos + batch.num_rows)
        if hi > lo:
            yield batch.slice(lo - pos, hi - lo)
        pos += batch.num_rows
        if pos >= spec.stop:
            break


def _read_shard(spec: ShardSpec, open_file: Callable, configs) -> pa.Table:
    with open_file(spec.path) as f:
        pf = pq.ParquetFile(f, pre_buffer=False)  # no Arrow pool threads (they can abort the process at exit)
        file_schema = pf.schema_arrow
        columns = [c for c in _columns(configs) if c in set(file_schema.names)]
        schema = pa.schema([file_schema.field(c) for c in columns], metadata=file_schema.metadata)
        return pa.Table.from_batches(list(_shard_batches(pf, spec, columns)), schema=schema)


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


FINITE_CHECK_ELEMENTS = 1 << 20  # values checked at a time (no whole-shard boolean temporary)


def flat_list_values(col, dtype) -> np.ndarray:
    """The values of a (chunked) list column, every chunk's in order, in ONE numpy array that numpy
    allocated (null lists contribute nothing, as with `pc.list_flatten`), cast to `dtype`.

    Not `pc.list_flatten(col).to_numpy(zero_copy_only=False)`: that concatenation comes from
    Arrow's C++ default pool (mimalloc), whose 1 GiB arenas are advised for huge pages, and on
    this kind of VM a huge page's first touch costs milliseconds (a 12,500-clip shard's
    features: 1.4-2.6 s of system time in a fresh worker, more when two workers do it at once;
    README, "Matching on 2 workers"); numpy's own memory comes in ordinary pages
    (`_worker_memory.use_small_pages`)."""
    chunks = col.chunks if isinstance(col, pa.ChunkedArray) else [col]
    parts = [pc.list_flatten(c) for c in chunks]  # each a zero-copy slice of its chunk's values
    out = np.empty(sum(len(p) for p in parts), dtype=dtype)
    pos = 0
    for p in parts:
        if len(p):
            out[pos : pos + len(p)] = p.to_numpy(zero_copy_only=False)  # a view where the values have no nulls
            pos += len(p)
    return out


def all_finite(x: np.ndarray, step: int = FINITE_CHECK_ELEMENTS) -> bool:
    """np.isfinite(x).all() a slice at a time (no boolean temporary of x's size)."""
    flat = x.reshape(-1)
    return all(bool(np.isfinite(flat[i : i + step]).all()) for i in range(0, flat.size, step))


def _packed(table: pa.Table, config: str) -> tuple[PackedSignatures | None, np.ndarray]:
    if f"{config}_features" not in table.column_names:  # not read (read_shard's configs)
        return None, np.zeros(0, np.int64)
    rows_col = table.column(f"{config}_rows")
    valid = pc.is_valid(rows_col).to_numpy(zero_copy_only=False).copy()
    feat_col = table.column(f"{config}_features")
    # (one flattened copy of the features, kept when every row is valid: each copy of a shard's
    # features is fresh memory, slow on a VM and contended between workers)
    flat = flat_list_values(feat_col, np.float32) if len(feat_col) else np.zeros(0, np.float32)
    if not all_finite(flat):  # a row of an older table with NaN/inf: left out of this config, never in every distance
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
        flat = flat_list_values(sub.column(f"{config}_features"), np.float32)
    feats = flat.reshape(-1, N_FEATURES)  # float32 (flat_list_values)
    offsets = np.zeros(sizes.size + 1, np.int64)
    np.cumsum(sizes, out=offsets[1:])
    hist_col = sub.column(f"{config}_histogram")
    lengths = pc.list_value_length(hist_col).to_numpy(zero_copy_only=False)
    hists = None
    if lengths.size and np.all(lengths == lengths[0]) and lengths[0] > 0:
        hists = flat_list_values(hist_col, np.float32).reshape(sizes.size, int(lengths[0]))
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
        self._set(table, packed, members, normalization, stored_coarse(table))

    @classmethod
    def _from_parts(cls, meta: pa.Table, packed: dict, members: dict, normalization: dict | None,
                    coarse: dict | None) -> "StoredIndex":
        """From rows already in (clip_id, source_path) order: `meta` (the columns besides the
        signatures), the packed signatures and their members, the stored coarse segments."""
        self = cls.__new__(cls)
        self._set(meta, packed, members, normalization, coarse)
        return self

    def _set(self, table: pa.Table, packed: dict, members: dict, normalization: dict | None, coarse: dict | None):
        self.clip_ids = np.array(table.column("clip_id").to_pylist() if table.num_rows else [], dtype=object)
        self.paths = np.array(table.column("source_path").to_pylist() if table.num_rows else [], dtype=object)
        self.labels = table.column("label").to_pylist() if "label" in table.column_names else [None] * table.num_rows
        perf = table.column("performer").to_pylist() if "performer" in table.column_names else [None] * table.num_rows
        self.performers = np.array([p or "" for p in perf], dtype=object)
        self.index = RetrievalIndex(table.num_rows, packed, members, normalization, list(self.clip_ids))
        self._stored_coarse = coarse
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
            rows = segments[c]  # [table rows, length] float32 of this index alone: used in place when every row is a member
            seg = rows if members.size == rows.shape[0] else rows[members]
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


# ---------------------------------------------------------------------------------------------
# A shard straight into a StoredIndex


def read_stored_shard(spec: ShardSpec, normalization: dict | None, open_file: Callable = _open, configs=None) -> StoredIndex:
    """`StoredIndex(read_shard(spec, open_file, configs), normalization)`, the same index, without
    the shard ever held as an Arrow table.

    Two passes over the shard's row groups: the small columns first (ids, paths, labels, row
    counts: the clip order and where each clip's rows go), then the signatures and coarse
    vectors a few hundred rows at a time, each copied straight to its place in numpy arrays.
    The worker's peak is one copy of the shard's signatures instead of two or three (the Arrow
    table, its reordered copy for tables not stored in clip order, the packed arrays): a worker's
    first touch of fresh memory costs seconds per shard on a VM, more when two do it at once
    (README, "Matching on 2 workers"). A shard this does not cover (non-finite values, row counts
    that do not fit their lists) is read the general way."""
    configs = config_names() if configs is None else configs
    try:
        built = _stream_stored(open_file, [spec], configs, normalization)
    except Exception as exc:
        raise _named(spec.path, exc) from exc
    return built if built is not None else StoredIndex(read_shard(spec, open_file, configs), normalization)


def read_stored_files(files: Sequence[str], normalization: dict | None, open_file: Callable = _open, configs=None) -> StoredIndex:
    """`StoredIndex(read_tables(files, open_file, configs), normalization)` (a whole table, e.g. the
    whole-index query path's), streamed file after file as `read_stored_shard` streams a shard.
    Files whose columns differ (generations of older formats side by side), and any file the
    streamed build does not cover, are read the general way (which names a bad file)."""
    configs = config_names() if configs is None else configs
    specs = [ShardSpec(path, 0, -1) for path in sorted(files)]  # stop: the file's rows, from its footer
    try:
        built = _stream_stored(open_file, specs, configs, normalization) if specs else None
    except Exception:  # read again the general way: the same table, or the error naming the file
        built = None
    return built if built is not None else StoredIndex(read_tables(files, open_file, configs), normalization)


def _heavy_batches(open_file: Callable, specs: Sequence[ShardSpec], columns):
    """(position of its first row among all the specs' rows, record batch), spec after spec."""
    pos = 0
    for spec in specs:
        with open_file(spec.path) as f:
            for batch in _shard_batches(pq.ParquetFile(f, pre_buffer=False), spec, columns):
                yield pos, batch
                pos += batch.num_rows


class _Irregular(Exception):
    """The streamed build does not cover this shard: read it the general way."""


class _ListTarget:
    """Rows of one list column copied to their places in one numpy array: sorted row r's values
    go to out[starts[r] : starts[r] + lengths[r]] (rows with lengths[r] < 0 are skipped)."""

    def __init__(self, total: int, starts: np.ndarray, lengths: np.ndarray):
        self.out = np.empty(total, np.float32)
        self.starts, self.lengths = starts, lengths

    def take(self, arr, dest: np.ndarray, stored: np.ndarray | None = None):
        """One batch: `arr` a list array of file rows whose sorted rows are `dest`; `stored`: the
        batch's rows that hold a list at all (None: every row with a length). Raises _Irregular
        when a row's list is not of its length."""
        offsets = arr.offsets.to_numpy(zero_copy_only=False).astype(np.int64)
        got = np.diff(offsets)
        want = self.lengths[dest]
        use = want >= 0 if stored is None else (want >= 0) & stored
        if not np.array_equal(got[use], want[use]):
            raise _Irregular()
        if not use.any():
            return
        vals = arr.values.to_numpy(zero_copy_only=False)  # a view: float lists without nulls
        starts = self.starts[dest]
        if use.all() and np.all(np.diff(dest) == 1) and np.all(np.diff(starts) == want[:-1]):
            lo, hi = int(offsets[0]), int(offsets[-1])  # rows in order, one block
            self.out[starts[0] : starts[0] + (hi - lo)] = vals[lo:hi]
            return
        for i in np.flatnonzero(use):
            lo, n = int(offsets[i]), int(want[i])
            self.out[starts[i] : starts[i] + n] = vals[lo : lo + n]


def _stream_stored(open_file: Callable, specs: Sequence[ShardSpec], configs, normalization) -> StoredIndex | None:
    """The streamed build of the rows of `specs` (row ranges of files of one schema; a stop < 0:
    to the file's end), in that order before the sort by clip; None where it does not apply."""
    from .coarse import COARSE_VERSION, coarse_layout, coarse_segments

    file_schema, parts, resolved = None, [], []
    for spec in specs:
        with open_file(spec.path) as f:
            pf = pq.ParquetFile(f, pre_buffer=False)
            if file_schema is None:
                file_schema = pf.schema_arrow
                names = set(file_schema.names)
                wanted = [c for c in _columns(configs) if c in names]
                heavy = [c for c in wanted if c.endswith(("_features", "_histogram")) or c == COARSE_COLUMN]
                light = [c for c in wanted if c not in heavy]
                light_schema = pa.schema([file_schema.field(c) for c in light], metadata=file_schema.metadata)
            else:
                here = pf.schema_arrow
                if ([c for c in _columns(configs) if c in set(here.names)] != wanted
                        or any(not here.field(c).equals(file_schema.field(c), check_metadata=True) for c in wanted)):
                    return None  # files of different columns: the general path concatenates them
            if spec.stop < 0:
                spec = ShardSpec(spec.path, 0, pf.metadata.num_rows)
            resolved.append(spec)
            parts.append(pa.Table.from_batches(list(_shard_batches(pf, spec, light)), schema=light_schema))
    meta = parts[0] if len(parts) == 1 else pa.concat_tables(parts)
    n = meta.num_rows
    order = np.arange(n)
    if n:
        got = pc.sort_indices(meta.select(["clip_id", "source_path"]),
                              sort_keys=[("clip_id", "ascending"), ("source_path", "ascending")]).to_numpy(zero_copy_only=False)
        if not np.array_equal(got, order):
            meta, order = meta.take(got), got
    dest = np.empty(n, np.int64)
    dest[order] = np.arange(n)  # file row i (of the shard) -> its row in clip order

    targets, packs = {}, {}
    for c in configs:
        if f"{c}_features" not in names or f"{c}_rows" not in names:
            continue
        rows_col = meta.column(f"{c}_rows")
        valid = pc.is_valid(rows_col).to_numpy(zero_copy_only=False)
        members = np.flatnonzero(valid).astype(np.int64)
        if members.size == 0:
            continue
        sizes = rows_col.fill_null(0).to_numpy(zero_copy_only=False).astype(np.int64)
        offsets = np.zeros(members.size + 1, np.int64)
        np.cumsum(sizes[members], out=offsets[1:])
        starts = np.zeros(n, np.int64)
        starts[members] = offsets[:-1] * N_FEATURES
        lengths = np.where(valid, sizes * N_FEATURES, -1)
        targets[f"{c}_features"] = _ListTarget(int(offsets[-1]) * N_FEATURES, starts, lengths)
        packs[c] = (members, offsets, valid)
        if f"{c}_histogram" in names:
            targets[f"{c}_histogram"] = None  # made at the first member's histogram (its length)

    coarse_field = file_schema.field(COARSE_COLUMN) if COARSE_COLUMN in names else None
    coarse_ok = (coarse_field is not None and n > 0
                 and (coarse_field.metadata or {}).get(b"version", b"").decode() == COARSE_VERSION)
    layout = coarse_layout()
    if coarse_ok:
        present = {c: (pc.is_valid(meta.column(f"{c}_rows")).to_numpy(zero_copy_only=False) if f"{c}_rows" in meta.column_names
                       else np.zeros(n, bool)) for c, _ in layout}
        row_len = sum(length * present[c].astype(np.int64) for c, length in layout)
        coarse_starts = np.zeros(n, np.int64)
        np.cumsum(row_len[:-1], out=coarse_starts[1:])
        coarse_has = np.zeros(n, bool)  # rows whose vector is stored
        coarse_target = _ListTarget(int(row_len.sum()), coarse_starts, row_len)

    hist_len = {}
    read_cols = [c for c in heavy if c in targets or (c == COARSE_COLUMN and coarse_ok)]
    try:
        for pos, batch in _heavy_batches(open_file, resolved, read_cols):
            d = dest[pos : pos + batch.num_rows]
            for name in read_cols:
                arr = batch.column(name)
                if name == COARSE_COLUMN:
                    if not coarse_ok:
                        continue
                    ok = pc.is_valid(arr).to_numpy(zero_copy_only=False)
                    try:
                        coarse_target.take(arr, d, ok)
                    except _Irregular:  # lengths that do not fit the layout: no stored vectors (as stored_coarse)
                        coarse_ok = False
                        continue
                    coarse_has[d] = ok
                    continue
                if name.endswith("_histogram"):
                    c = name[: -len("_histogram")]
                    members, _, valid = packs[c]
                    lens = np.diff(arr.offsets.to_numpy(zero_copy_only=False))[valid[d]]
                    if targets[name] is None and lens.size:
                        hist_len[c] = int(lens[0])
                        rank = np.zeros(n, np.int64)
                        rank[members] = np.arange(members.size)
                        targets[name] = _ListTarget(members.size * hist_len[c], rank * hist_len[c],
                                                    np.where(valid, hist_len[c], -1))
                    if targets[name]:
                        try:
                            targets[name].take(arr, d)
                        except _Irregular:  # histograms of different lengths: none kept (as _packed)
                            targets[name] = False
                    continue
                targets[name].take(arr, d)
    except _Irregular:
        return None

    packed, members_out = {}, {}
    for c, (members, offsets, _) in packs.items():
        feats = targets[f"{c}_features"].out.reshape(-1, N_FEATURES)
        if not all_finite(feats):
            return None  # rows of an older table with NaN/inf: left out by the general path
        h = targets.get(f"{c}_histogram")
        hists = h.out.reshape(members.size, hist_len[c]) if h and hist_len.get(c, 0) > 0 else None
        packed[c] = PackedSignatures(feats, offsets, hists, layout_of(c), c)
        members_out[c] = members
    coarse = None
    if coarse_ok:  # as stored_coarse: rows without a stored vector have none of its segments
        coarse = coarse_segments(coarse_target.out, coarse_starts, {c: present[c] & coarse_has for c, _ in layout}, packed)
    return StoredIndex._from_parts(meta, packed, members_out, normalization, coarse)
