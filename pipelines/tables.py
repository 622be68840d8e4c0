"""Table directories: staging, atomic replacement, and reading the current version.

A table directory holds `signatures-<generation>-SSSSS-of-NNNNN.parquet`,
`errors-<generation>-...parquet` and `_table.json`, which names the current generation and
its files. A run writes into `.staging-<generation>/`, moves the files in, then replaces
`_table.json` in one rename, then deletes the previous generation: a reader that goes through
`_table.json` (everything in this package does) never sees a half-written table. A plain glob
`signatures-*.parquet` can see two generations for the moment between the rename and the
delete; `current_files` is the way to read a table from outside.
"""

from __future__ import annotations

import datetime
import json
import posixpath
import uuid

from apache_beam.io.filesystems import FileSystems

__all__ = [
    "new_generation", "staging_dir", "commit_tables", "current_files", "read_table", "read_manifest",
    "read_normalization", "read_metric", "table_rows",
]

MANIFEST = "_table.json"
TABLES = ("signatures", "errors")


def new_generation() -> str:
    now = datetime.datetime.now(datetime.timezone.utc)
    return now.strftime("g%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]


def staging_dir(directory: str, generation: str) -> str:
    return FileSystems.join(directory, f".staging-{generation}")


def _match(pattern: str) -> list[str]:
    try:
        return sorted(m.path for m in FileSystems.match([pattern])[0].metadata_list)
    except Exception:
        return []


def _read_manifest(directory: str) -> dict | None:
    path = FileSystems.join(directory, MANIFEST)
    if not FileSystems.exists(path):
        return None
    with FileSystems.open(path) as f:
        return json.loads(f.read().decode("utf-8"))


def current_files(directory: str, table: str = "signatures") -> list[str]:
    """The Parquet files of the current version of `table` in `directory` ([] if none)."""
    manifest = _read_manifest(directory)
    if manifest is not None:
        return [FileSystems.join(directory, name) for name in manifest["files"].get(table, [])]
    return _match(FileSystems.join(directory, f"{table}-*.parquet"))


def commit_tables(directory: str, generation: str, extra: dict | None = None, table_names=TABLES) -> dict:
    """Move the staged files of `generation` into `directory` and make them the current table.

    Staged `normalization-<generation>.json` (the per-feature scales of a signature table) moves
    in too and is named in the manifest."""
    TABLES = tuple(table_names)
    stage = staging_dir(directory, generation)
    previous = {t: set(current_files(directory, t)) | set(_match(FileSystems.join(directory, f"{t}-*.parquet"))) for t in TABLES}
    files: dict[str, list[str]] = {}
    for table in TABLES:
        staged = _match(FileSystems.join(stage, f"{table}-*.parquet"))
        names = [posixpath.basename(p) for p in staged]
        if staged:
            FileSystems.rename(staged, [FileSystems.join(directory, n) for n in names])
        files[table] = names
    manifest = {"generation": generation, "files": files, "committed": datetime.datetime.now(datetime.timezone.utc).isoformat()}
    old_manifest = _read_manifest(directory) or {}
    norm_name = f"normalization-{generation}.json"
    staged_norm = FileSystems.join(stage, norm_name)
    if FileSystems.exists(staged_norm):
        FileSystems.rename([staged_norm], [FileSystems.join(directory, norm_name)])
        manifest["normalization"] = norm_name
    metric_name = f"metric-{generation}.npz"  # the learned metric of the same generation (transforms/metric.py)
    if FileSystems.exists(FileSystems.join(stage, metric_name)):
        FileSystems.rename([FileSystems.join(stage, metric_name)], [FileSystems.join(directory, metric_name)])
        manifest["metric"] = metric_name
    manifest.update(extra or {})
    tmp = FileSystems.join(directory, f".{MANIFEST}.{generation}")
    with FileSystems.create(tmp) as f:
        f.write(json.dumps(manifest, indent=2, sort_keys=True).encode("utf-8"))
    FileSystems.rename([tmp], [FileSystems.join(directory, MANIFEST)])  # the switch-over
    new = {FileSystems.join(directory, n) for names in files.values() for n in names}
    stale = sorted(p for t in TABLES for p in previous[t] if p not in new)
    old_norm = old_manifest.get("normalization")
    if old_norm and old_norm != manifest.get("normalization"):
        stale.append(FileSystems.join(directory, old_norm))
    old_metric = old_manifest.get("metric")
    if old_metric and old_metric != manifest.get("metric"):
        stale.append(FileSystems.join(directory, old_metric))
    if stale:
        FileSystems.delete(stale)
    try:
        FileSystems.delete([stage])
    except Exception:
        pass
    return manifest


def read_manifest(directory: str) -> dict | None:
    return _read_manifest(directory)


def read_normalization(directory: str) -> dict | None:
    """The normalization JSON committed with the signature table (None for older tables)."""
    manifest = _read_manifest(directory) or {}
    name = manifest.get("normalization")
    if not name:
        return None
    with FileSystems.open(FileSystems.join(directory, name)) as f:
        return json.loads(f.read().decode("utf-8"))


def read_metric(directory: str):
    """The learned metric committed with the signature table (transforms/metric.py), or None
    when the table has none (indexed without labels, or --metric none)."""
    manifest = _read_manifest(directory) or {}
    name = manifest.get("metric")
    if not name:
        return None
    from mocap_retrieval.transforms.metric import load_metric

    return load_metric(FileSystems.join(directory, name), expect_generation=manifest.get("generation"))


def table_rows(directory: str, table: str = "signatures") -> int:
    """Row count of the current table from the Parquet footers (reads no data pages)."""
    import pyarrow.parquet as pq

    total = 0
    for path in current_files(directory, table):
        with FileSystems.open(path) as f:
            total += pq.ParquetFile(f).metadata.num_rows
    return total


def read_table(directory: str, table: str = "signatures"):
    """The current table as one pyarrow.Table (for notebooks, tests and small indexes)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mocap_retrieval.schemas import ERROR_SCHEMA, SIGNATURE_SCHEMA

    from mocap_retrieval.schemas import RESULT_SCHEMA

    schema = {"signatures": SIGNATURE_SCHEMA, "results": RESULT_SCHEMA}.get(table, ERROR_SCHEMA)
    parts = []
    for path in current_files(directory, table):
        with FileSystems.open(path) as f:
            parts.append(pq.read_table(f))
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts, promote_options="default")
