"""Table directories: staging, atomic replacement, kept generations, the writer lock, and
reading the current version.

A table directory holds `signatures-<generation>-SSSSS-of-NNNNN.parquet`,
`errors-<generation>-...parquet`, `normalization-<generation>.json`, `_table.json` (names the
current generation and its files) and `_table-<generation>.json` (the same manifest, kept per
generation: the rollback points). A run writes into `.staging-<generation>/`, moves the files
in under their new generation's names (invisible to readers), writes and fsyncs the manifest,
then replaces `_table.json` in one rename. Only then are generations older than the newest
`keep_generations` previous ones deleted: a reader (a query, an `--incremental` run) that
listed the previous generation's files before the switch still finds them, and a reader that
loses a file anyway re-reads `_table.json` and retries (`read_table`, `current_files`).

Every failure before the rename aborts the commit with the previous generation in place;
whatever a failed or killed run left behind (staging folders, moved-in files no manifest
names, temporary manifests) is deleted by the next run under the lock (`clean_stale`).

`table_lock` is the one-writer-per-directory lock (`_lock.json`: owner, host, pid, time),
taken by the index job; `commit_tables(expected_base=...)` also refuses to commit when the
table moved on since the run started (an optimistic check for writers that skipped the lock).

A plain glob `signatures-*.parquet` sees every kept generation; `current_files` (a table's
files) and `read_table` (its rows) are the way to read a table from outside, and
`transforms.index_table.IndexTable` the way a query resolves one generation of a signature
table (files, rows, normalization, metric, versions).
"""

from __future__ import annotations

import contextlib
import datetime
import json
import logging
import os
import posixpath
import socket
import time
import uuid

from apache_beam.io.filesystems import FileSystems

__all__ = [
    "new_generation", "staging_dir", "commit_tables", "current_files", "read_table", "read_manifest",
    "read_normalization", "read_metric", "table_rows", "TableError", "CommitRefused", "LockHeld", "table_lock", "clean_stale",
    "generations", "rollback", "list_paths", "retry_current", "read_json", "open_parquet",
]

MANIFEST = "_table.json"
HISTORY_PREFIX = "_table-"  # _table-<generation>.json: the manifest of every kept generation
LOCK = "_lock.json"
TABLES = ("signatures", "errors")
DEFAULT_KEEP_GENERATIONS = 1
LOCK_STALE_AFTER_S = 24 * 3600  # a lock older than this is a dead run's (the CronJob's deadline is 6 h)

log = logging.getLogger(__name__)
_UNSET = object()


class TableError(Exception):
    """A table directory problem with a one-line message that names the file and the fix."""


class CommitRefused(TableError):
    """The commit would lose data or interleave with another writer: nothing was committed."""


class ManifestCorrupt(TableError):
    """A manifest that was read but is not valid (torn by a kill, truncated)."""


class LockHeld(TableError):
    """Another run holds the directory's writer lock."""


def new_generation() -> str:
    now = datetime.datetime.now(datetime.timezone.utc)
    return now.strftime("g%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]


def staging_dir(directory: str, generation: str) -> str:
    return FileSystems.join(directory, f".staging-{generation}")


def _is_local(path: str) -> bool:
    return "://" not in path


def fsync_path(path: str, directory: bool = False) -> None:
    """Makes a local file (or a folder's entries) durable; a no-op on object stores and on
    filesystems that cannot fsync a folder."""
    if not _is_local(path):
        return
    try:
        fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_durable(path: str, data: bytes) -> None:
    """Writes a whole file and fsyncs it (where the filesystem allows)."""
    with FileSystems.create(path) as f:
        f.write(data)
    fsync_path(path)


def list_paths(pattern: str) -> list[str]:
    """Paths matching `pattern`; [] when nothing matches; a listing failure raises (never an
    empty match: an empty answer here decides what gets deleted)."""
    try:
        return sorted(m.path for m in FileSystems.match([pattern])[0].metadata_list)
    except Exception as exc:
        raise TableError(f"cannot list {pattern}: {exc}") from exc


def read_json(path: str) -> dict:
    """A JSON object file (manifest, normalization); FileNotFoundError when it is gone,
    ManifestCorrupt when torn, TableError naming it otherwise."""
    try:
        with FileSystems.open(path) as f:
            data = f.read()
    except FileNotFoundError:
        raise
    except Exception as exc:
        if "No such file" in str(exc) or "not found" in str(exc).lower():
            raise FileNotFoundError(path) from exc
        raise TableError(f"{path}: cannot be read ({exc})") from exc
    try:
        value = json.loads(data.decode("utf-8"))
        if not isinstance(value, dict):
            raise ValueError("not a JSON object")
        return value
    except ValueError as exc:
        raise ManifestCorrupt(f"{path}: truncated or not a table manifest ({exc}); restore a kept generation "
                         f"(copy a {HISTORY_PREFIX}<generation>.json over it) or re-run index") from exc


def _read_manifest(directory: str) -> dict | None:
    path = FileSystems.join(directory, MANIFEST)
    try:
        if not FileSystems.exists(path):
            return None
        return read_json(path)
    except FileNotFoundError:
        return None


def read_manifest(directory: str) -> dict | None:
    return _read_manifest(directory)


def usable_manifest(directory: str) -> tuple[dict | None, str | None]:
    """(manifest, problem): the current manifest, or when `_table.json` is unreadable the newest
    kept generation's (with the problem said), so that an incremental run can repair the table."""
    try:
        manifest = _read_manifest(directory)
        if manifest is not None:
            return manifest, None
        problem = f"{FileSystems.join(directory, MANIFEST)} is missing"
    except ManifestCorrupt as exc:  # torn; an I/O error is raised as it is
        problem = str(exc)
        manifest = None
    history = generations(directory)
    if not history:
        if manifest is None and problem.endswith("is missing"):
            return None, None
        raise TableError(problem)
    return history[-1], problem


def _legacy_files(directory: str, table: str) -> list[str]:
    return list_paths(FileSystems.join(directory, f"{table}-*.parquet"))


def current_files(directory: str, table: str = "signatures") -> list[str]:
    """The Parquet files of the current version of `table` in `directory` ([] if none)."""
    manifest = _read_manifest(directory)
    if manifest is not None:
        return [FileSystems.join(directory, name) for name in manifest["files"].get(table, [])]
    return _legacy_files(directory, table)


def _history_path(directory: str, generation: str) -> str:
    return FileSystems.join(directory, f"{HISTORY_PREFIX}{generation}.json")


def generations(directory: str) -> list[dict]:
    """The kept generations' manifests, oldest first (the current one last). Torn history
    manifests are skipped (logged); one that cannot be read raises (deciding what to delete
    on a partial answer would delete kept generations)."""
    out = []
    for path in list_paths(FileSystems.join(directory, f"{HISTORY_PREFIX}*.json")):
        try:
            out.append(read_json(path))
        except FileNotFoundError:
            continue
        except ManifestCorrupt as exc:
            log.warning("skipping a kept generation: %s", exc)
    return sorted(out, key=lambda m: (m.get("committed", ""), m.get("generation", "")))


def rollback(directory: str, generation: str) -> dict:
    """Makes a kept generation the current table again (one rename, as a commit)."""
    manifest = read_json(_history_path(directory, generation))
    missing = [n for names in manifest["files"].values() for n in names if not FileSystems.exists(FileSystems.join(directory, n))]
    if missing:
        raise TableError(f"generation {generation} in {directory} is incomplete (missing {missing[0]}); choose another")
    tmp = FileSystems.join(directory, f".{MANIFEST}.{generation}.rollback")
    write_durable(tmp, json.dumps(manifest, indent=2, sort_keys=True).encode("utf-8"))
    FileSystems.rename([tmp], [FileSystems.join(directory, MANIFEST)])
    fsync_path(directory, directory=True)
    return manifest


def _kept(current: dict | None, history: list[dict], keep_generations: int) -> list[dict]:
    """The current manifest and up to `keep_generations` of its predecessors (following each
    manifest's "previous"; by commit time where that chain breaks)."""
    if current is None:
        return []
    by_gen = {m.get("generation"): m for m in history}
    kept, m = [current], current
    while len(kept) <= keep_generations and m.get("previous") in by_gen and by_gen[m["previous"]] not in kept:
        m = by_gen[m["previous"]]
        kept.append(m)
    if len(kept) <= keep_generations:  # older tables: no chain
        rest = sorted((h for h in history if h not in kept and h.get("committed", "") < kept[-1].get("committed", "")),
                      key=lambda h: h.get("committed", ""))
        kept += rest[len(rest) - (keep_generations + 1 - len(kept)):] if rest else []
    return kept


def _referenced(manifests) -> set[str]:
    names = set()
    for m in manifests:
        for files in (m.get("files") or {}).values():
            names.update(files)
        for key in ("normalization", "metric"):  # files of the generation beside its tables
            if m.get(key):
                names.add(m[key])
    return names


def _delete(paths: list[str], errors: list[str]) -> None:
    for p in paths:
        try:
            FileSystems.delete([p])
        except Exception as exc:  # the table is committed; this is garbage for the next run
            log.warning("could not delete %s: %s", p, exc)
            errors.append(f"{p}: {exc}")


def clean_stale(directory: str, keep_generations: int = DEFAULT_KEEP_GENERATIONS, current_run: str | None = None,
                table_names=TABLES) -> list[str]:
    """Deletes what no kept generation needs: table files and normalization files that no kept
    manifest names (moved in by a run killed before its switch, or of generations beyond
    `keep_generations`), history manifests beyond that, staging folders and temporary
    manifests of other runs. Call it only while holding the writer lock (or right after a
    commit). Returns the problems it met (logged; nothing to fail on: the table is intact)."""
    errors: list[str] = []
    history = generations(directory)
    try:
        current = _read_manifest(directory)
    except ManifestCorrupt as exc:  # torn _table.json: the newest kept generation stands in (see usable_manifest)
        log.warning("%s", exc)
        current = history[-1] if history else None
    if current is None and not history:
        return errors
    if current is None:  # _table.json deleted by hand: keep the newest generation, never delete everything
        current = history[-1]
    kept = _kept(current, history, keep_generations)
    keep_names = _referenced(kept)
    kept_gens = {m.get("generation") for m in kept}
    stale = []
    for t in table_names:
        stale += [p for p in _legacy_files(directory, t) if posixpath.basename(p) not in keep_names]
    stale += [p for p in list_paths(FileSystems.join(directory, "normalization-*.json")) if posixpath.basename(p) not in keep_names]
    stale += [p for p in list_paths(FileSystems.join(directory, "metric-*.npz")) if posixpath.basename(p) not in keep_names]
    stale += [p for p in list_paths(FileSystems.join(directory, f"{HISTORY_PREFIX}*.json"))
              if posixpath.basename(p)[len(HISTORY_PREFIX):-len(".json")] not in kept_gens
              and posixpath.basename(p)[len(HISTORY_PREFIX):-len(".json")] != current_run]
    stale += [p for p in list_paths(FileSystems.join(directory, f".{MANIFEST}.*")) if current_run is None or current_run not in p]
    _delete(stale, errors)
    for stage in _staging_folders(directory):
        if current_run is not None and stage == staging_dir(directory, current_run):
            continue
        delete_tree(stage, errors)
    return errors


def _staging_folders(directory: str) -> list[str]:
    found = set()
    for p in list_paths(FileSystems.join(directory, ".staging-*")) + list_paths(FileSystems.join(directory, ".staging-*/**")):
        rel = p[len(directory.rstrip("/")) + 1:]
        found.add(FileSystems.join(directory, rel.split("/", 1)[0]))
    if _is_local(directory) and os.path.isdir(directory):  # empty local folders are not listed by match
        found.update(os.path.join(directory, n) for n in os.listdir(directory) if n.startswith(".staging-"))
    return sorted(found)


def delete_tree(folder: str, errors: list[str] | None = None) -> None:
    """Deletes a folder and everything under it; problems are logged (and appended to errors)."""
    errors = [] if errors is None else errors
    if _is_local(folder):
        import shutil

        if os.path.isdir(folder):
            try:
                shutil.rmtree(folder)
            except OSError as exc:
                log.warning("could not delete %s: %s", folder, exc)
                errors.append(f"{folder}: {exc}")
        return
    try:
        leftovers = list_paths(FileSystems.join(folder, "**"))
    except TableError as exc:
        log.warning("%s", exc)
        errors.append(str(exc))
        return
    _delete(leftovers, errors)
    with contextlib.suppress(Exception):  # object stores have no folder object to delete
        if FileSystems.exists(folder):
            FileSystems.delete([folder])


def commit_tables(directory: str, generation: str, extra: dict | None = None, table_names=TABLES,
                  keep_generations: int = DEFAULT_KEEP_GENERATIONS, expected_base=_UNSET) -> dict:
    """Move the staged files of `generation` into `directory` and make them the current table.

    Staged `normalization-<generation>.json` (the per-feature scales of a signature table) moves
    in too and is named in the manifest. `expected_base`: the generation the run started from
    (None: no table); when the current one differs, CommitRefused and nothing changes.
    Any exception before the switch leaves the previous generation current; generations beyond
    the newest `keep_generations` previous ones are deleted after it. The returned manifest
    has "cleanup_errors" when some of that deletion failed (the next run retries it)."""
    table_names = tuple(table_names)
    stage = staging_dir(directory, generation)
    old_manifest, _ = usable_manifest(directory)  # a torn _table.json: the newest kept generation
    base = (old_manifest or {}).get("generation")
    if expected_base is not _UNSET:
        _refuse_if_moved_on(directory, expected_base, base)
    moved: list[str] = []
    files: dict[str, list[str]] = {}
    try:
        for table in table_names:
            staged = list_paths(FileSystems.join(stage, f"{table}-*.parquet"))
            names = [posixpath.basename(p) for p in staged]
            if not staged:
                raise CommitRefused(f"{stage}: no staged {table} files for generation {generation}; nothing committed")
            for p in staged:
                fsync_path(p)
            dests = [FileSystems.join(directory, n) for n in names]
            FileSystems.rename(staged, dests)
            moved += dests
            files[table] = names
        manifest = {"generation": generation, "files": files, "committed": datetime.datetime.now(datetime.timezone.utc).isoformat()}
        if base:
            manifest["previous"] = base
        # the generation's normalization and learned metric (transforms/metric.py), when staged
        for key, name in (("normalization", f"normalization-{generation}.json"), ("metric", f"metric-{generation}.npz")):
            staged_file = FileSystems.join(stage, name)
            if FileSystems.exists(staged_file):
                fsync_path(staged_file)
                FileSystems.rename([staged_file], [FileSystems.join(directory, name)])
                moved.append(FileSystems.join(directory, name))
                manifest[key] = name
        manifest.update(extra or {})
        body = json.dumps(manifest, indent=2, sort_keys=True).encode("utf-8")
        write_durable(_history_path(directory, generation), body)
        moved.append(_history_path(directory, generation))
        tmp = FileSystems.join(directory, f".{MANIFEST}.{generation}")
        write_durable(tmp, body)
        fsync_path(directory, directory=True)
        if expected_base is not _UNSET:
            # Again just before the switch: on object stores the lock is best effort (no
            # exclusive create), so another writer may have committed while this one staged.
            _refuse_if_moved_on(directory, expected_base, _base_besides(directory, generation))
        FileSystems.rename([tmp], [FileSystems.join(directory, MANIFEST)])  # the switch-over
    except BaseException as exc:
        current = _is_current(directory, generation)  # a rename that failed after copying did switch
        if current is not True:
            if current is False:  # unreferenced: delete (what fails, or what we cannot tell, clean_stale removes)
                _delete(moved, [])
            raise
        log.warning("the switch to %s reported %s but took place", generation, exc)
    # Committed. What follows only removes what no kept generation needs: it never fails the
    # commit (the next run's clean_stale retries it).
    errors: list[str] = []
    try:
        fsync_path(directory, directory=True)
        errors += clean_stale(directory, keep_generations, current_run=generation, table_names=table_names)
        delete_tree(stage, errors)
    except Exception as exc:
        log.warning("committed %s; cleaning up failed: %s", generation, exc)
        errors.append(f"{type(exc).__name__}: {exc}")
    if errors:
        manifest["cleanup_errors"] = errors
    return manifest


def _base_besides(directory: str, generation: str):
    """The current generation as `usable_manifest` tells it, not counting `generation`'s own
    history manifest (written before the switch)."""
    try:
        manifest = _read_manifest(directory)
    except ManifestCorrupt:
        manifest = None
    if manifest is not None:
        return manifest.get("generation")
    history = [m for m in generations(directory) if m.get("generation") != generation]
    return history[-1].get("generation") if history else None


def _refuse_if_moved_on(directory: str, expected_base, base) -> None:
    if base != expected_base:
        raise CommitRefused(f"the table in {directory} changed during this run (generation {expected_base} -> {base}): "
                            "another writer? nothing committed; run again")


def _is_current(directory: str, generation: str) -> bool | None:
    """Whether `generation` is the current one (None: cannot tell)."""
    try:
        return (_read_manifest(directory) or {}).get("generation") == generation
    except Exception:
        return None


# ---------------------------------------------------------------------------------------------
# The writer lock


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock_is_stale(info: dict | None, mtime: float | None) -> bool:
    now = time.time()
    if info is None:  # empty or torn: a run killed while taking the lock
        return mtime is not None and now - mtime > 60
    if info.get("host") == socket.gethostname() and isinstance(info.get("pid"), int) and not _pid_alive(info["pid"]):
        return True
    return now - float(info.get("time_s", now)) > float(info.get("stale_after_s", LOCK_STALE_AFTER_S))


def _read_lock(path: str) -> tuple[dict | None, float | None]:
    mtime = None
    try:
        meta = FileSystems.match([path])[0].metadata_list
        mtime = float(meta[0].last_updated_in_seconds) if meta else None
        with FileSystems.open(path) as f:
            info = json.loads(f.read().decode("utf-8"))
        return (info if isinstance(info, dict) else None), mtime
    except FileNotFoundError:
        raise
    except Exception:
        if not FileSystems.exists(path):
            raise FileNotFoundError(path)
        return None, mtime


def _try_create_lock(path: str, body: bytes) -> bool:
    if _is_local(path):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, body)
            os.fsync(fd)
        finally:
            os.close(fd)
        return True
    if FileSystems.exists(path):  # object stores: create, then check that our token won
        return False
    with FileSystems.create(path) as f:
        f.write(body)
    with FileSystems.open(path) as f:
        return f.read() == body


@contextlib.contextmanager
def table_lock(directory: str, purpose: str = "index", stale_after_s: float = LOCK_STALE_AFTER_S):
    """Exclusive writer lock on a table directory for the duration of the block. A second
    run gets LockHeld naming the owner; a lock left by a dead process on this host, or older
    than `stale_after_s`, is taken over (logged)."""
    path = FileSystems.join(directory, LOCK)
    token = uuid.uuid4().hex
    info = {"owner": os.environ.get("USER") or os.environ.get("HOSTNAME") or "?", "host": socket.gethostname(),
            "pid": os.getpid(), "time": datetime.datetime.now(datetime.timezone.utc).isoformat(), "time_s": time.time(),
            "purpose": purpose, "token": token, "stale_after_s": stale_after_s}
    body = json.dumps(info, sort_keys=True).encode("utf-8")
    for _ in range(3):
        if _try_create_lock(path, body):
            break
        try:
            held, mtime = _read_lock(path)
        except FileNotFoundError:
            continue
        if not _lock_is_stale(held, mtime):
            who = f"{held.get('purpose')} run of {held.get('owner')} on {held.get('host')} pid {held.get('pid')} since {held.get('time')}" if held else "a run"
            raise LockHeld(f"{directory} is locked by {who} ({path}); wait for it to finish, or delete {path} if that run is dead")
        log.warning("taking over the stale lock %s (%s)", path, held)
        with contextlib.suppress(Exception):
            FileSystems.delete([path])
    else:
        raise LockHeld(f"could not take the lock {path}; retry")
    try:
        yield info
    finally:
        release_lock(directory, info)


def release_lock(directory: str, info: dict) -> None:
    """Deletes the lock if it is still the one `info` (from table_lock) took."""
    path = FileSystems.join(directory, LOCK)
    try:
        held, _ = _read_lock(path)
        if held and held.get("token") == info.get("token"):
            FileSystems.delete([path])
    except FileNotFoundError:
        pass
    except Exception as exc:
        log.warning("could not release the lock %s: %s", path, exc)


# ---------------------------------------------------------------------------------------------
# Readers


def retry_current(directory: str, read):
    """Runs read() (which reads `_table.json` and the files it names); when a file of the
    table vanished (a commit removed an old generation in between), runs it again on the
    current `_table.json`, up to 3 times in all."""
    for attempt in range(3):
        try:
            return read()
        except FileNotFoundError:
            if attempt == 2:
                raise
            log.info("a file of %s vanished under a commit; reading the current generation", directory)


def read_normalization(directory: str) -> dict | None:
    """The normalization JSON committed with the signature table (None for older tables)."""

    def read():
        manifest = _read_manifest(directory) or {}
        name = manifest.get("normalization")
        if not name:
            return None
        path = FileSystems.join(directory, name)
        if not FileSystems.exists(path):
            raise FileNotFoundError(path)
        return read_json(path)

    try:
        return retry_current(directory, read)
    except FileNotFoundError as exc:
        raise TableError(f"{exc.args[0] if exc.args else directory}: the normalization file named in {MANIFEST} is missing; "
                         "re-run index to rebuild the table") from exc


def read_parquet(f, columns=None):
    """A whole Parquet file from an open (Python) file object without Arrow's thread pools:
    pool threads started by a read outlive the pipeline and can abort the process at exit
    (`terminate called without an active exception`, exit 134; apache/arrow#34314)."""
    import pyarrow.parquet as pq

    return pq.ParquetFile(f, pre_buffer=False).read(columns=columns, use_threads=False)


def read_metric(directory: str, manifest: dict | None = None):
    """The learned metric committed with the signature table (transforms/metric.py), or None
    when the table has none (indexed without labels, or --metric none). `manifest`: the one
    the caller read (so that the metric is of the same generation as its files)."""
    manifest = manifest if manifest is not None else (_read_manifest(directory) or {})
    name = manifest.get("metric")
    if not name:
        return None
    from mocap_retrieval.transforms.metric_file import load_metric

    path = FileSystems.join(directory, name)
    if not FileSystems.exists(path):
        raise TableError(f"{path}: the metric file named in {MANIFEST} is missing; re-run index (or query --metric none)")
    return load_metric(path, expect_generation=manifest.get("generation"))


def open_parquet(path: str):
    """(open file, pyarrow ParquetFile) of a table file; FileNotFoundError when it is gone,
    TableError naming it when it is not readable Parquet. Close the file when done."""
    import pyarrow.parquet as pq

    try:
        f = FileSystems.open(path)
    except Exception as exc:
        if not FileSystems.exists(path):
            raise FileNotFoundError(path) from exc
        raise TableError(f"{path}: cannot be opened ({exc})") from exc
    try:
        return f, pq.ParquetFile(f, pre_buffer=False)
    except Exception as exc:
        f.close()
        raise TableError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {exc}); "
                         "re-run index --incremental to repair the table") from exc


def table_rows(directory: str, table: str = "signatures") -> int:
    """Row count of the current table from the Parquet footers (reads no data pages)."""

    def read():
        total = 0
        for path in current_files(directory, table):
            f, pf = open_parquet(path)
            with f:
                total += pf.metadata.num_rows
        return total

    return retry_current(directory, read)


def read_table(directory: str, table: str = "signatures"):
    """The current table as one pyarrow.Table (for notebooks, tests and small indexes)."""
    import pyarrow as pa

    from mocap_retrieval.schemas import ERROR_SCHEMA, RESULT_SCHEMA, SIGNATURE_SCHEMA

    schema = {"signatures": SIGNATURE_SCHEMA, "results": RESULT_SCHEMA}.get(table, ERROR_SCHEMA)

    def read():
        parts = []
        for path in current_files(directory, table):
            f, pf = open_parquet(path)
            with f:
                try:
                    parts.append(pf.read(use_threads=False))
                except Exception as exc:
                    raise TableError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {exc})") from exc
        return parts

    parts = retry_current(directory, read)
    if not parts:
        return schema.empty_table()
    return pa.concat_tables(parts, promote_options="default")
