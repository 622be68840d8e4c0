"""Beam transforms that turn MoCap files into signature-table and error-table rows.

    MatchInputFiles(patterns)            -> FileInfo per matched file (deduplicated; transforms/matching.py)
    ExpandClips(limits)                  -> ClipTask per clip (archive members expanded) | error
    IndexClips(labels, limits, ...)      -> ("signature", row) | ("error", row)
    IndexMotionFiles(patterns, ...)      -> the three above, composed
    IncrementalIndex(patterns, existing) -> only new/changed files recomputed (transforms/incremental.py)
    WriteIndexTables(staging_dir)        -> signatures-*.parquet and errors-*.parquet

Results and errors travel as ONE stream of (kind, row) pairs and are split only at the sink,
because some runners (the DaskRunner) do not separate tagged outputs.
"""

from __future__ import annotations

import dataclasses
import datetime
import hashlib
import logging
import posixpath
from dataclasses import dataclass
from typing import TYPE_CHECKING, Iterable

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.metrics import Metrics

from ..schemas import ERROR_SCHEMA, schema_with_metadata, signature_schema
from .matching import FileInfo, MatchInputFiles, file_info_from, glob_escape, match_literal, stat_literal
from .motion import Limits, MotionError
from .readers import format_for_name, is_archive_name, read_motion_bytes
from .readers.formats import SIBLING_SUFFIXES, needs_siblings
from .rows import LabelInfo, Provenance, content_hash, error_row, index_options, lookup_label, signature_row
from .signature import SIGNATURE_FORMAT_VERSION

if TYPE_CHECKING:
    from .readers.archives import MemberRef

__all__ = [
    "ClipTask",
    "ExpandClips",
    "IndexClips",
    "IndexMotionFiles",
    "WriteIndexTables",
    "IndexFiles",
    "SIGNATURE",
    "ERROR",
]

SIGNATURE = "signature"
ERROR = "error"
NAMESPACE = "mocap_retrieval.index"
OPEN_ARCHIVES = 4  # archives a clip worker keeps open for members read by reference

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClipTask:
    """One clip to read: a plain file (read by the worker), an archive member by reference
    (`member`: read by the worker from the archive `container`), or bytes in hand (`data`:
    members of gzip-compressed tars, which have no random access, and whole keypoint zips)."""

    source_path: str
    container: FileInfo
    data: bytes | None = None
    siblings: tuple[tuple[str, bytes], ...] = ()  # with `data`: archive members beside it (.asf, .urdf)
    member: MemberRef | None = None  # archive member name, size and the siblings it may read


def _provenance(task_or_file, source_path: str | None = None) -> Provenance:
    f = task_or_file.container if isinstance(task_or_file, ClipTask) else task_or_file
    src = source_path or (task_or_file.source_path if isinstance(task_or_file, ClipTask) else f.path)
    return Provenance(
        source_path=src, container_path=f.path, container_size=f.size, container_mtime=f.mtime, container_hash=f.sha256
    )


def _read_file(path: str, limit: int) -> bytes:
    with FileSystems.open(path, compression_type="uncompressed") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise MotionError("limit_exceeded", f"{path}: larger than the limit of {limit} bytes")
    return data


class _ExpandClipsFn(beam.DoFn):
    def __init__(self, limits: Limits, indexed_at=None, query_mode: bool = False):
        self.limits = limits
        self.indexed_at = indexed_at
        self.query_mode = query_mode  # videos and keypoint archives are clips too
        self.files = Metrics.counter(NAMESPACE, "files")
        self.archives = Metrics.counter(NAMESPACE, "archives")

    def _now(self):
        return self.indexed_at or _NOW()

    def process(self, f: FileInfo):
        self.files.inc()
        # Which query files are one query as they are: the query modalities' home decides.
        from .query_reader import is_whole_file_query

        if f.problem is not None:
            yield (ERROR, error_row(_provenance(f), "match", MotionError(*f.problem), self._now()))
        elif self.query_mode and is_whole_file_query(f.path):
            yield ClipTask(source_path=f.path, container=f)
        elif is_archive_name(f.path):
            self.archives.inc()
            yield from self._expand_archive(f)
        elif format_for_name(f.path) is None:
            kind = "not_a_clip" if f.path.lower().endswith(SIBLING_SUFFIXES + (".csv", ".json", ".md")) else "unsupported_format"
            what = "a skeleton or auxiliary file, read only beside the clips that need it" if kind == "not_a_clip" else "no reader for this file type"
            yield (ERROR, error_row(_provenance(f), "match", MotionError(kind, f"{f.path}: {what}"), self._now()))
        else:
            yield ClipTask(source_path=f.path, container=f)

    def _expand_archive(self, f: FileInfo):
        from .readers import archives

        try:
            f_limit = max(self.limits.max_file_bytes, self.limits.max_decompressed_bytes)
            self.limits.check("archive bytes", f.size, f_limit)
            data = _read_file(f.path, f_limit)
            f = dataclasses.replace(f, sha256=hashlib.sha256(data).hexdigest())
            if self.query_mode:
                from .query_reader import is_whole_archive_query

                if is_whole_archive_query(f.path, data):  # e.g. OpenPose frames: one query
                    yield ClipTask(source_path=f.path, container=f, data=data)
                    return
            if not archives.is_gzip_archive(data):
                # Members by reference: checked here one chunk at a time, read again by the worker
                # that indexes them, so this worker never holds more than the archive's bytes.
                refs = list(archives.iter_member_refs(data, f.path, self.limits, sibling_suffixes=SIBLING_SUFFIXES,
                                                      wants_siblings=_wants_siblings))
                members = None
            else:
                members = list(archives.iter_members(data, f.path, self.limits))
            del data
        except MotionError as exc:
            yield (ERROR, error_row(_provenance(f), "archive", exc, self._now()))
            return
        except Exception as exc:
            yield (ERROR, error_row(_provenance(f), "archive", MotionError("parse_error", f"{f.path}: {exc}"), self._now()))
            return
        if members is None:
            for name, ref in refs:
                if isinstance(ref, MotionError):
                    yield (ERROR, error_row(_provenance(f, name), "archive", ref, self._now()))
                else:
                    yield ClipTask(source_path=name, container=f, member=ref)
            return
        for name, member in members:
            if isinstance(member, MotionError):
                yield (ERROR, error_row(_provenance(f, name), "archive", member, self._now()))
                continue
            member_bytes, opener = member
            siblings = ()
            if _wants_siblings(name):
                siblings = tuple(_archive_siblings(opener))
            yield ClipTask(source_path=name, container=f, data=member_bytes, siblings=siblings)


def _wants_siblings(name: str) -> bool:
    # Inside archives the files a reader may need beside a clip travel with the member.
    return needs_siblings(name)


def _archive_siblings(opener) -> Iterable[tuple[str, bytes]]:
    lister = getattr(opener, "list", None)
    for n in (lister() if lister else []):
        if n.lower().endswith(SIBLING_SUFFIXES):
            try:
                yield n, opener(n)
            except MotionError:
                continue


class ExpandClips(beam.PTransform):
    """FileInfo -> ClipTask per clip (archive members read in place) or an ("error", row)."""

    def __init__(self, limits: Limits | None = None, indexed_at=None, query_mode: bool = False):
        super().__init__()
        self.limits = limits or Limits()
        self.indexed_at = indexed_at
        self.query_mode = query_mode

    def expand(self, files):
        return files | "Expand" >> beam.ParDo(_ExpandClipsFn(self.limits, self.indexed_at, self.query_mode))


class _RecordingOpener:
    """Opens files beside a clip and remembers what it read, for the content hash and provenance."""

    def __init__(self, task: ClipTask, limits: Limits, member_opener=None, listings: dict | None = None):
        self.task = task
        self.limits = limits
        self.read: list[tuple[str, bytes, str]] = []  # (name, bytes, "path|size|mtime")
        self._archive = dict(task.siblings)
        self._member_opener = member_opener  # a member by reference: reads the siblings its MemberRef names
        # {folder: {basename: FileMetadata}} shared by the clips of one bundle: every AMC of a
        # folder of hundreds lists the folder to find its ASF, and each listing matched every
        # name in it (quadratic in the folder's size; 1.2 ms per clip with two names)
        self._listings = {} if listings is None else listings

    def _folder(self, folder: str) -> dict:
        got = self._listings.get(folder)
        if got is None:
            try:
                found = match_literal(FileSystems.join(glob_escape(folder), "*"))
            except Exception as exc:  # a listing failure is not "no siblings"
                raise MotionError("io_error", f"cannot list {folder}: {exc}") from exc
            got = self._listings[folder] = {posixpath.basename(m.path): m for m in found}
        return got

    def list(self) -> list[str]:
        if self.task.member is not None:
            return sorted(self.task.member.siblings)
        if self.task.data is not None:
            return sorted(self._archive)
        return sorted(self._folder(posixpath.dirname(self.task.source_path)))

    def __call__(self, basename: str) -> bytes:
        if "/" in basename or basename in ("", ".", ".."):
            raise MotionError("missing_sibling", f"bad sibling name {basename!r}")
        if self.task.member is not None or self.task.data is not None:  # archive member
            known = self.task.member.siblings if self.task.member is not None else self._archive
            if basename not in known:
                raise MotionError("missing_sibling", f"{basename} not found beside {self.task.source_path}")
            data = self._member_opener(basename) if self.task.member is not None else self._archive[basename]
            path = posixpath.join(posixpath.dirname(self.task.source_path), basename)
            self.read.append((basename, data, f"{path}|{len(data)}|0"))
            return data
        folder = posixpath.dirname(self.task.source_path)
        path = FileSystems.join(folder, basename)
        listed = self._listings.get(folder)  # the bundle listed this folder already: its entry, not another match
        meta = ([listed[basename]] if basename in listed else []) if listed is not None else stat_literal(path)
        if not meta:
            raise MotionError("missing_sibling", f"{basename} not found beside {self.task.source_path}")
        self.limits.check_bytes(meta[0].size_in_bytes)
        from .readers.base import check_regular_file

        check_regular_file(path, f"{path} (needed beside {posixpath.basename(self.task.source_path)})")  # a FIFO would block
        data = _read_file(path, self.limits.max_file_bytes)
        self.read.append((basename, data, f"{path}|{meta[0].size_in_bytes}|{float(meta[0].last_updated_in_seconds or 0.0)!r}"))
        return data


def _NOW() -> datetime.datetime:
    from .rows import utc_now

    return utc_now()


class _IndexClipFn(beam.DoFn):
    def __init__(self, labels: dict[str, LabelInfo] | None, limits: Limits, reader_options: dict, indexed_at,
                 query_mode: bool = False, model_dir: str | None = None, export_skeletons: str | None = None):
        self.labels = labels or {}
        self.limits = limits
        self.reader_options = dict(reader_options or {})
        self.indexed_at = indexed_at
        self.query_mode = query_mode
        self.model_dir = model_dir
        self.export_skeletons = export_skeletons
        self.clips = Metrics.counter(NAMESPACE, "clips")
        self.errors = Metrics.counter(NAMESPACE, "errors")
        self._reader = None
        self._archives: dict = {}  # (path, size, mtime) -> ArchiveReader, least recently used first
        self._listings: dict = {}  # folder -> {name: FileMetadata}, per bundle (_RecordingOpener)
        # Made here, not in setup(): the key travels with the pickled DoFn, so the copies of it
        # on one process's threads share one pose/lifter session (as RunInference does).
        from apache_beam.utils.shared import Shared

        self._shared = Shared()

    def setup(self):
        if self.query_mode:
            from .query_reader import QueryMotionReader

            self._reader = self._shared.acquire(lambda: QueryMotionReader(self.model_dir), tag=f"query-reader-{self.model_dir}")

    def _read_member(self, task: ClipTask):
        """A member by reference: from this worker's open archives (a few kept open, so that the
        members of one archive do not re-parse its directory each)."""
        from .readers.archives import ArchiveReader

        f = task.container
        key = (f.path, f.size, f.mtime)
        reader = self._archives.pop(key, None)
        if reader is None:
            fileobj = FileSystems.open(f.path, compression_type="uncompressed")
            try:
                reader = ArchiveReader(fileobj, f.size, f.path, self.limits)
            except BaseException:
                fileobj.close()
                raise
        self._archives[key] = reader  # most recently used last
        while len(self._archives) > OPEN_ARCHIVES:
            self._archives.pop(next(iter(self._archives))).close()
        return reader.read(task.member)

    def start_bundle(self):
        self._listings = {}  # folder listings of this bundle only (a nightly run sees each folder as it is then)

    def finish_bundle(self):
        self._close_archives()
        self._listings = {}

    def teardown(self):
        self._close_archives()

    def _close_archives(self):
        while self._archives:
            self._archives.pop(next(iter(self._archives))).close()

    def _read(self, data: bytes, name: str, opener):
        if self._reader is not None:
            return self._reader.read(data, name, limits=self.limits, open_sibling=opener, **self.reader_options)
        return read_motion_bytes(data, name, limits=self.limits, open_sibling=opener, **self.reader_options)

    def _export(self, motion) -> None:
        """Writes a reconstructed (video / keypoint) animation as BVH for Blender and friends."""
        if not self.export_skeletons or motion.format not in ("video", "keypoints"):
            return
        from .video.bvh_export import motion_to_bvh

        stem = posixpath.splitext(posixpath.basename(motion.source))[0]
        digest = hashlib.sha256(motion.source.encode()).hexdigest()[:8]
        path = FileSystems.join(self.export_skeletons, f"{stem}-{digest}.bvh")
        with FileSystems.create(path) as f:
            f.write(motion_to_bvh(motion).encode("utf-8"))

    def _error(self, prov: Provenance, stage: str, exc: MotionError):
        self.errors.inc()
        Metrics.counter(NAMESPACE, f"errors_{exc.kind}").inc()
        return (ERROR, error_row(prov, stage, exc, self.indexed_at or _NOW()))

    def process(self, item):
        if not isinstance(item, ClipTask):  # an error row from an earlier stage passes through
            if isinstance(item, tuple) and item[0] == ERROR:
                self.errors.inc()
                Metrics.counter(NAMESPACE, f"errors_{item[1]['error_kind']}").inc()
            yield item
            return
        task = item
        prov = _provenance(task)
        member_opener = None
        data_hash = None  # sha256 of `data` when already computed (a plain file's is its container's)
        stage = "archive" if task.member is not None else "read"  # as when members were read at expansion
        try:
            if task.member is not None:
                data, member_opener = self._read_member(task)
            elif task.data is not None:
                data = task.data
            else:
                data = _read_file(task.source_path, self.limits.max_file_bytes)
                data_hash = hashlib.sha256(data)
                task = dataclasses.replace(task, container=dataclasses.replace(task.container, sha256=data_hash.hexdigest()))
                prov = _provenance(task)
        except MotionError as exc:
            yield self._error(prov, stage, exc)
            return
        except Exception as exc:
            yield self._error(prov, stage, MotionError("io_error", f"{task.source_path}: {exc}"))
            return
        opener = _RecordingOpener(task, self.limits, member_opener, self._listings)
        try:
            motion = self._read(data, task.source_path, opener)
        except MotionError as exc:
            yield self._error(prov, "read", exc)
            return
        except Exception as exc:  # never crash the pipeline on a reader bug; say so instead
            yield self._error(prov, "read", MotionError("internal_error", f"{type(exc).__name__}: {exc}"))
            return
        prov = dataclasses.replace(
            prov,
            content_hash=content_hash(data, [b for _, b, _ in opener.read], data_hash=data_hash),
            dependencies=tuple(d for _, _, d in opener.read),
        )
        try:
            self._export(motion)
        except Exception as exc:  # an export problem must not lose the query's results
            log.warning("could not export %s as BVH: %s", task.source_path, exc)
        try:
            row = signature_row(motion, prov, lookup_label(self.labels, task.source_path), self.indexed_at or _NOW())
        except MotionError as exc:
            yield self._error(prov, "signature", exc)
            return
        except Exception as exc:
            yield self._error(prov, "signature", MotionError("internal_error", f"{type(exc).__name__}: {exc}"))
            return
        self.clips.inc()
        yield (SIGNATURE, row)


class IndexClips(beam.PTransform):
    """ClipTask (or a passing error) -> ("signature", row) | ("error", row).

    labels: {file name: LabelInfo} (see rows.parse_labels); indexed_at: the time written into
    time_indexed (pass a fixed value for byte-identical re-runs); reader_options: e.g.
    {"bvh_units": "cm"}.
    """

    def __init__(self, labels=None, limits: Limits | None = None, reader_options=None, indexed_at=None,
                 query_mode: bool = False, model_dir: str | None = None, export_skeletons: str | None = None):
        super().__init__()
        self.labels = labels
        self.limits = limits or Limits()
        self.reader_options = reader_options or {}
        self.indexed_at = indexed_at
        self.query_mode, self.model_dir, self.export_skeletons = query_mode, model_dir, export_skeletons

    def expand(self, tasks):
        return (
            tasks
            | "Index" >> beam.ParDo(_IndexClipFn(self.labels, self.limits, self.reader_options, self.indexed_at,
                                                 self.query_mode, self.model_dir, self.export_skeletons))
            # the options that shaped every row (incremental runs compare them)
            | "StampOptions" >> beam.Map(_stamp_options, index_options(self.reader_options, self.limits))
        )


class IndexMotionFiles(beam.PTransform):
    """File patterns -> ("signature", row) | ("error", row), every matched file accounted for.

    query_mode: also read videos (BlazePose) and 2D keypoint files (lifted), with the models in
    `model_dir`; `export_skeletons`: a directory where those reconstructions are written as BVH.
    """

    def __init__(self, patterns, labels=None, limits=None, reader_options=None, indexed_at=None,
                 query_mode: bool = False, model_dir: str | None = None, export_skeletons: str | None = None,
                 allow_empty: bool = False):
        super().__init__()
        self.patterns = list(patterns)
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits or Limits(), reader_options, indexed_at
        self.query_mode, self.model_dir, self.export_skeletons = query_mode, model_dir, export_skeletons
        self.allow_empty = allow_empty

    def expand(self, pbegin):
        files = pbegin | "MatchFiles" >> MatchInputFiles(self.patterns, self.allow_empty)
        return files | "FromFiles" >> _IndexFiles(self.labels, self.limits, self.reader_options, self.indexed_at,
                                                  self.query_mode, self.model_dir, self.export_skeletons)


class _IndexFiles(beam.PTransform):
    def __init__(self, labels, limits, reader_options, indexed_at, query_mode=False, model_dir=None, export_skeletons=None):
        super().__init__()
        self.labels, self.limits, self.reader_options, self.indexed_at = labels, limits, reader_options, indexed_at
        self.query_mode, self.model_dir, self.export_skeletons = query_mode, model_dir, export_skeletons

    def expand(self, files):
        return (
            files
            | "ExpandClips" >> ExpandClips(self.limits, self.indexed_at, self.query_mode)
            # Archive members come out of one DoFn call: spread them over workers.
            | "Spread" >> beam.Reshuffle()
            | "IndexClips" >> IndexClips(self.labels, self.limits, self.reader_options, self.indexed_at,
                                         self.query_mode, self.model_dir, self.export_skeletons)
        )


def _stamp_options(kind_row, options: str):
    kind, row = kind_row
    return kind, dict(row, index_options=options)


# ---------------------------------------------------------------------------------------------
# Sinks


class WriteIndexTables(beam.PTransform):
    """("signature" | "error", row) -> signatures-<generation>-*.parquet and errors-<generation>-*.parquet.

    Writes into `directory` (a staging directory; `transforms.tables.commit_tables` swaps it in).
    Both tables go through ONE terminal stage (`sinks.WriteTables`) whose last step depends on
    every row: the DaskRunner computes only the last applied transform, and two separate
    WriteToParquet sinks would leave one table unwritten there. Returns the PCollection of the
    write summary ({"signatures": {"files", "rows"}, "errors": {...}}).
    """

    def __init__(self, directory: str, num_shards: int = 0, generation: str = ""):
        super().__init__()
        self.directory = directory
        self.num_shards = num_shards
        self.generation = generation

    def expand(self, rows):
        from .sinks import TableSpec, WriteTables

        from ..schemas.tables import COARSE_FORMAT_VERSION

        sig_schema = schema_with_metadata(
            signature_schema(), "signatures", signature_version=SIGNATURE_FORMAT_VERSION, coarse_version=COARSE_FORMAT_VERSION
        )
        err_schema = schema_with_metadata(ERROR_SCHEMA, "errors", signature_version=SIGNATURE_FORMAT_VERSION)
        specs = {
            SIGNATURE: TableSpec("signatures", sig_schema, sort_by=("source_path", "clip_id")),
            ERROR: TableSpec("errors", err_schema, sort_by=("source_path", "stage", "error_kind", "message")),
        }
        return rows | "WriteTables" >> WriteTables(self.directory, specs, generation=self.generation, num_shards=self.num_shards)


# ---------------------------------------------------------------------------------------------
# Composable, typed API: a PCollection of files in, typed signature and error rows out


class _ToFileInfoFn(beam.DoFn):
    def __init__(self, indexed_at=None):
        self.indexed_at = indexed_at

    def process(self, element):
        try:
            yield file_info_from(element)
        except MotionError as exc:
            path = str(element)
            prov = Provenance(source_path=path, container_path=path, container_size=0, container_mtime=0.0)
            yield (ERROR, error_row(prov, "match", exc, self.indexed_at or _NOW()))


def _to_typed_row(row_type):
    fields = row_type._fields

    def convert(row: dict):
        return row_type(**{k: (v.tolist() if hasattr(v, "tolist") and not isinstance(v, (str, bytes)) else v) for k, v in ((f, row.get(f)) for f in fields)})

    return convert


class _SplitKindsFn(beam.DoFn):
    def __init__(self, typed: bool):
        self.typed = typed
        self._convert = None

    def setup(self):
        from ..schemas import ErrorRow, SignatureRow

        self._convert = {SIGNATURE: _to_typed_row(SignatureRow), ERROR: _to_typed_row(ErrorRow)}

    def process(self, kind_row):
        kind, row = kind_row
        tag = "signatures" if kind == SIGNATURE else "errors"
        if self.typed:
            if self._convert is None:
                self.setup()
            row = self._convert[kind](row)
        yield beam.pvalue.TaggedOutput(tag, row)


class IndexFiles(beam.PTransform):
    """Files -> typed signature rows and typed error rows (every input file ends up in one).

    The composable form of the index job's core: a PCollection of Beam `FileMetadata` (as
    `fileio.MatchFiles` emits), `fileio.ReadableFile`, `FileInfo` or path strings goes in; the
    result has two outputs, like `RunInference.with_exception_handling()`:
    `result.signatures` (`schemas.SignatureRow`, one per clip; archive members expanded) and
    `result.errors` (`schemas.ErrorRow`). Use `as_pairs=True` for the single
    ("signature" | "error", row dict) stream that the project's sinks write (one output for
    runners that do not separate tagged outputs, e.g. the DaskRunner).

    Args:
      labels: {file name: LabelInfo} (`rows.parse_labels`), or None.
      limits: input limits (`motion.Limits`).
      reader_options: per-format reader options, e.g. {"bvh_units": "cm"}.
      indexed_at: the `time_indexed` written into rows (fix it for byte-identical re-runs).
      typed: rows as the schemas' NamedTuple row types (True) or as dicts (False).
      as_pairs: return the single (kind, row dict) stream instead of two outputs.
    """

    def __init__(self, labels=None, limits: Limits | None = None, reader_options=None, indexed_at=None,
                 typed: bool = True, as_pairs: bool = False):
        super().__init__()
        self.labels, self.limits, self.reader_options = labels, limits or Limits(), reader_options or {}
        self.indexed_at, self.typed, self.as_pairs = indexed_at, typed, as_pairs

    def expand(self, files):
        infos = files | "ToFileInfo" >> beam.ParDo(_ToFileInfoFn(self.indexed_at))
        found = infos | "Found" >> beam.Filter(lambda x: isinstance(x, FileInfo))
        missing = infos | "Missing" >> beam.Filter(lambda x: not isinstance(x, FileInfo))
        indexed = found | "Index" >> _IndexFiles(self.labels, self.limits, self.reader_options, self.indexed_at)
        pairs = (indexed, missing) | "WithMissing" >> beam.Flatten()
        if self.as_pairs:
            return pairs
        return pairs | "SplitKinds" >> beam.ParDo(_SplitKindsFn(self.typed)).with_outputs("signatures", "errors")
