"""`IndexTable`: a handle on one generation of a signature table directory (Beam-free).

    table = IndexTable("path/to/index")      # reads _table.json (and the Parquet footers) once
    table.signature_files, table.rows, table.normalization, table.metric, table.generation

The handle resolves the current generation of the directory written by `index` (transforms/
tables.py): its signature and error files, their row count (from the footers), the
normalization and the learned metric of the same generation, and the versions they were
written with. It is small (file names, a few hundred floats) and picklable, so a pipeline ships
it to its workers as it is.

Versions are checked when the handle is made: signatures written by another signature version,
or a normalization of another format version, raise `TableVersionError` naming both versions
(distances between signatures of two versions are meaningless). `index --incremental` re-indexes
rows of another signature version.

Readers around commits: a commit deletes generations beyond `--keep-generations` (default: one
previous one is kept). A reader that loses a file of its generation anyway (a query spanning
two commits) re-resolves the current `_table.json` and loads that generation (`load_stored`).
"""

from __future__ import annotations

import logging
import posixpath
from typing import Callable, Sequence

from apache_beam.io.filesystems import FileSystems

from . import tables
from .normalization import NORMALIZATION_FORMAT_VERSION
from .signature import SIGNATURE_FORMAT_VERSION

__all__ = ["IndexTable", "TableVersionError", "load_stored"]

log = logging.getLogger(__name__)

SIGNATURE_VERSION_KEY = b"mocap_retrieval.signature_version"  # schema metadata of a signature file (schemas.schema_with_metadata)
_RELOADS = 3  # generations a reader tries in a row before it gives up (each try follows a commit)


class TableVersionError(tables.TableError):
    """The table was written by another signature or normalization format version."""


class IndexTable:
    """One generation of a signature table: what a query needs to rank against it.

    Args:
      directory: the table directory written by `mocap-retrieval index` (any Beam filesystem).
      check_versions: raise `TableVersionError` when the table's signature version or its
        normalization's format version is not this package's (default True).

    Attributes:
      directory, generation: where and which generation (None for a table without `_table.json`).
      signature_files, error_files: the generation's Parquet files (full paths).
      rows: signature rows in those files (from the Parquet footers).
      normalization: the per-feature scales and calibration (dict), None for older tables.
      metric: the learned metric (`transforms.metric.Metric`) of the generation, or None.
      signature_version: the version the signatures were written with (None: not recorded).
      normalization_format: the normalization file's format version (None: no normalization).
    """

    def __init__(self, directory: str, check_versions: bool = True):
        self.directory = directory
        self.check_versions = check_versions
        try:
            tables.retry_current(directory, self._resolve)
        except FileNotFoundError as exc:
            raise tables.TableError(f"{exc.args[0] if exc.args else directory}: a file named in "
                                    f"{FileSystems.join(directory, tables.MANIFEST)} is missing; "
                                    "re-run `index --incremental` to repair the table") from exc
        if check_versions:
            self.check()

    @classmethod
    def from_files(cls, signature_files: Sequence[str], normalization: dict | None = None, metric=None,
                   check_versions: bool = True) -> "IndexTable":
        """A handle on signature Parquet files that are not a table directory (no `_table.json`:
        benchmarks, hand-written tables). Such a handle cannot re-resolve a newer generation.

        Args:
          signature_files: the Parquet files (SIGNATURE_SCHEMA).
          normalization: the normalization dict to rank with (None: unit scales).
          metric: a `transforms.metric.Metric` (None: the configuration's own distance).
          check_versions: as for `IndexTable(directory)`.
        """
        self = cls.__new__(cls)
        self.directory, self.check_versions = None, check_versions
        self.generation, self.manifest = None, {}
        self.signature_files = tuple(signature_files)
        self.error_files = ()
        self.rows, self.signature_version = _footers(self.signature_files)
        self.normalization = normalization
        self.normalization_format = (normalization or {}).get("format")
        self.metric = metric
        if check_versions:
            self.check()
        return self

    def _resolve(self) -> None:
        manifest = tables.read_manifest(self.directory)
        if manifest is None:  # tables written before _table.json: every signatures-*.parquet
            files = tables.list_paths(FileSystems.join(self.directory, "signatures-*.parquet"))
            if not files:
                raise tables.TableError(f"no signature table in {self.directory} (no {tables.MANIFEST}); "
                                        "run `mocap-retrieval index` first")
            manifest = {"files": {"signatures": [posixpath.basename(p) for p in files]}}
        names = manifest.get("files") or {}
        sig = tuple(FileSystems.join(self.directory, n) for n in names.get("signatures", []))
        if not sig:
            raise tables.TableError(f"{FileSystems.join(self.directory, tables.MANIFEST)} names no signature files; re-run index")
        rows, version = _footers(sig)
        norm = None
        if manifest.get("normalization"):
            path = FileSystems.join(self.directory, manifest["normalization"])
            if not FileSystems.exists(path):
                raise FileNotFoundError(path)
            norm = tables.read_json(path)
        metric = None
        if manifest.get("metric"):
            if not FileSystems.exists(FileSystems.join(self.directory, manifest["metric"])):
                raise FileNotFoundError(FileSystems.join(self.directory, manifest["metric"]))
            metric = tables.read_metric(self.directory, manifest)
        # assigned together: the handle never mixes two generations
        self.manifest, self.generation = manifest, manifest.get("generation")
        self.signature_files, self.error_files = sig, tuple(FileSystems.join(self.directory, n) for n in names.get("errors", []))
        self.rows, self.signature_version = rows, version
        self.normalization, self.metric = norm, metric
        self.normalization_format = (norm or {}).get("format")

    def check(self) -> None:
        """Raises TableVersionError when the table cannot be ranked against with this package."""
        where = self.directory or (self.signature_files[0] if self.signature_files else "the index")
        if self.signature_version not in (None, SIGNATURE_FORMAT_VERSION):
            raise TableVersionError(
                f"{where}: the index holds signatures of version {self.signature_version!r}, this mocap-retrieval computes "
                f"{SIGNATURE_FORMAT_VERSION!r} (their distances do not compare); re-index it: "
                f"mocap-retrieval index --incremental --input ... --output {where}")
        norm = self.normalization
        if norm is None or (self.directory is None and "format" not in norm):  # a hand-made dict (from_files)
            return
        if self.normalization_format != NORMALIZATION_FORMAT_VERSION:
            raise TableVersionError(
                f"{where}: the index's normalization has format version {self.normalization_format!r}, this mocap-retrieval "
                f"reads {NORMALIZATION_FORMAT_VERSION!r}; re-index it: mocap-retrieval index --input ... --output {where}")
        if norm.get("signature_version") not in (None, SIGNATURE_FORMAT_VERSION):
            raise TableVersionError(
                f"{where}: the index's normalization was computed on signatures of version {norm.get('signature_version')!r}, "
                f"this mocap-retrieval computes {SIGNATURE_FORMAT_VERSION!r}; re-index it: "
                f"mocap-retrieval index --input ... --output {where}")

    @property
    def token(self) -> str:
        """Names this generation (the per-process cache key of its loaded index)."""
        if self.directory is None:
            return "files:" + "|".join(self.signature_files)
        return f"{self.directory}@{self.generation}"

    def current(self) -> "IndexTable":
        """The handle on the directory's current generation (self when it is still current, or
        when the handle is not of a table directory)."""
        if self.directory is None:
            return self
        latest = IndexTable(self.directory, self.check_versions)
        return self if latest.generation == self.generation and self.generation is not None else latest

    def __repr__(self) -> str:
        where = self.directory or list(getattr(self, "signature_files", ()))
        return (f"IndexTable({where!r}, generation={getattr(self, 'generation', None)!r}, "
                f"rows={getattr(self, 'rows', None)}, signature_version={getattr(self, 'signature_version', None)!r})")


def _footers(files: Sequence[str]) -> tuple[int, str | None]:
    """(rows, signature version) from the files' Parquet footers (no data pages read). Files of
    two versions in one table raise TableVersionError."""
    rows, versions = 0, set()
    for path in files:
        f, pf = tables.open_parquet(path)
        with f:
            rows += pf.metadata.num_rows
            version = (pf.schema_arrow.metadata or {}).get(SIGNATURE_VERSION_KEY)
        if version is not None:
            versions.add(version.decode("utf-8", "replace"))
    if len(versions) > 1:
        raise TableVersionError(f"{files[0]}: the table mixes signature versions {sorted(versions)}; re-index it")
    return rows, next(iter(versions), None)


def load_stored(table: IndexTable, read: Callable[[IndexTable], object]):
    """(read(table), table): `read` loads what it needs of the table's files; when one of them
    vanished (a commit deleted the generation while this reader was on its way), the current
    generation is resolved and read instead, and returned with it.

    Args:
      table: the handle the reader started with.
      read: IndexTable -> the loaded value (e.g. a StoredIndex); raises FileNotFoundError (or a
        store.TableFileError) when a file is gone.

    A file missing from the current generation is not a commit: the error (a TableError from
    resolving the current generation, or read's own) names the file.
    """
    from .store import TableFileError

    for attempt in range(_RELOADS):
        try:
            return read(table), table
        except (FileNotFoundError, TableFileError) as exc:
            latest = table.current()
            if latest is table or attempt == _RELOADS - 1:  # not a commit: a broken table
                raise
            log.warning("generation %s of %s went away under this reader (%s); reading generation %s",
                        table.generation, table.directory, exc, latest.generation)
            table = latest
    raise AssertionError("unreachable")
