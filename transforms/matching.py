"""Input file matching (Beam-free apart from `FileSystems` and one thin PTransform).

    match_pattern(pattern, allow_empty)  -> [FileInfo]   (odd entries carry a `problem`)
    iter_matches(pattern, allow_empty)   -> the same as a generator (streaming listings)
    MatchInputFiles(patterns)            -> FileInfo per distinct matched file (a PTransform)
    file_info_from(element)              -> FileInfo from FileMetadata / ReadableFile / a path
    glob_escape(path), match_literal(pattern), stat_literal(path)  -> literal-path look-ups

Local patterns follow Beam's glob semantics but follow symlinked folders and report FIFOs,
dangling or looping links and undecodable names as problems; a pattern that matches nothing
is an InputMatchError unless allowed, and a listing failure always is one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Iterable

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems

from .motion import MotionError

__all__ = [
    "FileInfo",
    "InputMatchError",
    "MatchInputFiles",
    "find_matches",
    "match_pattern",
    "iter_matches",
    "match_local",
    "could_match",
    "escape_name",
    "odd_entry",
    "glob_escape",
    "match_literal",
    "stat_literal",
    "file_info_from",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FileInfo:
    path: str
    size: int
    mtime: float
    sha256: str | None = None  # set once the file's bytes have been read
    problem: tuple[str, str] | None = None  # (error kind, message): not a regular file, odd name, ...



class InputMatchError(ValueError):
    """An input pattern matched nothing (without allow_empty), or could not be listed."""


def escape_name(path: str) -> str:
    """A path that can be written to a table: undecodable bytes of a file name become \\xNN."""
    try:
        path.encode("utf-8")
        return path
    except UnicodeEncodeError:
        return path.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


def odd_entry(path: str, message: str) -> FileInfo:
    return FileInfo(path=escape_name(path), size=0, mtime=0.0, problem=("io_error", f"{escape_name(path)}: {message}"))


def match_local(pattern: str) -> list[FileInfo]:
    """Local patterns with Beam's glob semantics (`*` within a name, `**` across folders), but
    following symlinked folders (once: loops are reported), reporting dangling links, FIFOs,
    devices and sockets as problems (never opened), and undecodable names escaped."""
    import os
    import re
    import stat as st

    from apache_beam.io.filesystem import FileSystem

    if not any(c in pattern for c in "*?["):
        roots, regex = [pattern], None
    else:
        first = min(i for i in (pattern.find(c) for c in "*?[") if i >= 0)
        root = pattern[: pattern.rfind("/", 0, first) + 1] or "."
        roots, regex = [root], re.compile(FileSystem.translate_pattern(pattern))
    bare = roots == ["."]  # "*.bvh": names in the working folder are matched as "a.bvh", "./*.bvh" as "./a.bvh"
    out: list[FileInfo] = []

    def visit(path: str, real_seen: frozenset):
        try:
            lst = os.lstat(path)
        except FileNotFoundError:
            return
        if st.S_ISLNK(lst.st_mode):
            try:
                target = os.stat(path)
            except FileNotFoundError:
                if regex is None or regex.match(path):
                    out.append(odd_entry(path, "a dangling symbolic link"))
                return
            except OSError as exc:  # ELOOP
                if regex is None or regex.match(path):
                    out.append(odd_entry(path, f"a symbolic link that cannot be followed ({exc.strerror})"))
                return
        else:
            target = lst
        if st.S_ISDIR(target.st_mode):
            real = os.path.realpath(path)
            if real in real_seen:
                if regex is None or regex.match(path + "/x") or regex.match(path):
                    out.append(odd_entry(path, "a symbolic link loop (a folder that contains itself)"))
                return
            try:
                names = sorted(os.listdir(path))
            except OSError as exc:
                raise InputMatchError(f"cannot list {path} (pattern {pattern}): {exc}") from exc
            for name in names:
                child = name if path == "." and bare else path.rstrip("/") + "/" + name
                if regex is not None and not could_match(pattern, child):
                    continue
                visit(child, real_seen | {real})
            return
        if regex is not None and not regex.match(path):
            return
        if path != escape_name(path):
            out.append(odd_entry(path, "a file name that is not valid UTF-8 (shown escaped); rename it"))
        elif not st.S_ISREG(target.st_mode):
            kind = "a FIFO" if st.S_ISFIFO(target.st_mode) else "a socket" if st.S_ISSOCK(target.st_mode) else "a device or special file"
            out.append(odd_entry(path, f"{kind}, not a regular file (not opened)"))
        else:
            out.append(FileInfo(path=path, size=int(target.st_size), mtime=float(target.st_mtime)))

    for r in roots:
        if regex is None:
            if os.path.lexists(r) and not os.path.isdir(r):
                visit(r, frozenset())
            elif os.path.isdir(r):  # a folder named as it is: its files (Beam matches nothing here)
                pass
        else:
            if os.path.isdir(r):
                visit(r if r == "." else (r.rstrip("/") or "/"), frozenset())
    return out


def could_match(pattern: str, path: str) -> bool:
    """Whether files under the folder `path` can match `pattern` (prunes the walk)."""
    import fnmatch

    p_parts, parts = pattern.split("/"), path.split("/")
    for i, part in enumerate(parts):
        if i >= len(p_parts):
            return False
        if "**" in p_parts[i]:
            return True
        if not fnmatch.fnmatchcase(part, p_parts[i]):
            return False
    return True


def find_matches(pattern: str) -> list[FileInfo]:
    """One input pattern -> FileInfo per entry (odd entries carry a `problem`), possibly none;
    a listing failure is an InputMatchError."""
    if "://" not in pattern:
        return match_local(pattern)
    try:
        results = FileSystems.match([pattern])
    except Exception as exc:
        raise InputMatchError(f"cannot list input pattern {pattern}: {exc}") from exc
    return [FileInfo(path=m.path, size=int(m.size_in_bytes), mtime=float(m.last_updated_in_seconds or 0.0))
            for m in results[0].metadata_list if not m.path.endswith("/")]


def match_pattern(pattern: str, allow_empty: bool = False) -> list[FileInfo]:
    """`find_matches`, where nothing matched is an InputMatchError unless allow_empty; a listing
    failure is always one."""
    found = find_matches(pattern)
    if not found and not allow_empty:
        import os

        if "://" not in pattern and os.path.isdir(pattern):
            raise InputMatchError(f"input pattern {pattern} is a folder, not a file pattern; use {pattern.rstrip('/')}/** for every file under it")
        raise InputMatchError(f"input pattern {pattern} matched no file; check --input (or pass --allow-empty)")
    if not found:
        log.warning("input pattern %s matched nothing", pattern)
    return found


def iter_matches(pattern: str, allow_empty: bool = True) -> Iterable[FileInfo]:
    """match_pattern as a generator; empty allowed by default (streaming listings start empty),
    a listing failure still raises."""
    yield from match_pattern(pattern, allow_empty)


class MatchInputFiles(beam.PTransform):
    """File patterns (any Beam filesystem) -> one FileInfo per distinct matched file.

    A pattern that matches nothing fails the pipeline (InputMatchError) unless allow_empty;
    entries that are not regular files (FIFOs, dangling links, ...) come out with a
    `problem` and become error rows downstream."""

    def __init__(self, patterns: Iterable[str], allow_empty: bool = False):
        super().__init__()
        self.patterns = list(patterns)
        self.allow_empty = allow_empty

    def expand(self, pbegin):
        return (
            pbegin
            | "Patterns" >> beam.Create(self.patterns)
            | "Match" >> beam.FlatMap(iter_matches, self.allow_empty)
            | "ByPath" >> beam.Map(lambda f: (f.path, f))
            | "Dedupe" >> beam.CombinePerKey(lambda fs: min(fs, key=lambda f: (f.size, f.mtime)) if fs else None)
            | "Values" >> beam.Values()
        )



def glob_escape(path: str) -> str:
    """A literal path as a Beam match pattern (`*`, `?` and `[` of folder or file names)."""
    return "".join(f"[{c}]" if c in "*?[" else c for c in path)


def match_literal(pattern: str):
    import warnings

    with warnings.catch_warnings():  # "[[]" is a valid class; re warns about nested sets
        warnings.simplefilter("ignore", FutureWarning)
        return FileSystems.match([pattern])[0].metadata_list


def stat_literal(path: str) -> list:
    """Metadata of one literal path ([] if absent); a listing failure raises an io_error."""
    try:
        return [m for m in match_literal(glob_escape(path)) if m.path == path]
    except Exception as exc:
        raise MotionError("io_error", f"cannot look up {path}: {exc}") from exc



def file_info_from(element) -> FileInfo:
    """A `FileInfo` from what a user's pipeline holds: Beam's `FileMetadata` (what
    `fileio.MatchFiles` emits), a `fileio.ReadableFile`, a `FileInfo`, or a path string
    (stat'ed through `FileSystems`). Raises MotionError("io_error") for a path that is not there."""
    if isinstance(element, FileInfo):
        return element
    meta = getattr(element, "metadata", None)  # fileio.ReadableFile
    if meta is not None and hasattr(meta, "size_in_bytes"):
        element = meta
    if hasattr(element, "size_in_bytes") and hasattr(element, "path"):
        return FileInfo(path=element.path, size=int(element.size_in_bytes), mtime=float(element.last_updated_in_seconds or 0.0))
    if isinstance(element, str):
        try:
            listed = FileSystems.match([element])[0].metadata_list
        except Exception as exc:
            raise MotionError("io_error", f"{element}: {exc}") from None
        found = [m for m in listed if m.path == element] or listed[:1]
        if not found:
            raise MotionError("io_error", f"{element}: no such file")
        return FileInfo(path=found[0].path, size=int(found[0].size_in_bytes), mtime=float(found[0].last_updated_in_seconds or 0.0))
    raise TypeError(f"IndexFiles takes FileMetadata, ReadableFile, FileInfo or path strings, not {type(element).__name__}")

