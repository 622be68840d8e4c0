"""Archives (.zip, .tar, .tar.gz / .tgz) read in place: members are never extracted to disk.

A member's source name is "<archive path>/<member>", e.g. "data/bandai1.zip/a.bvh"; member
names keep their folders ("x.tar/sub/dir/a.bvh").

    split_archive_path(path)                  -> (archive_path, member) | None
    read_member(archive_path, member, limits) -> (bytes, open_sibling)      (local archive)
    iter_members(data, archive_name, limits)  -> (source, (bytes, open_sibling) | MotionError)...
    list_members(data, archive_name, limits)  -> [MemberInfo]  (no decompression; for indexing)
    iter_member_refs(data, archive_name, limits) -> (source, MemberRef | MotionError)...  (checked, not held)
    ArchiveReader(fileobj, size, name, limits).read(ref) -> (bytes, open_sibling)  (on the worker)
    read_member_bytes(data, archive_name, member, limits) -> (bytes, open_sibling)

Rules (the open choices are marked "choice"):
- Directories are skipped (no entry). Every other member is one entry, in archive order.
- Unsafe members -> MotionError("unsafe_archive"), without reading them: absolute names
  ("/etc/x.bvh", "\\\\x"), drive letters ("C:x"), ".." components, NUL bytes, and, in tar,
  symlinks, hard links, devices and fifos; in zip, members whose Unix mode is a symlink or a
  device. Encrypted zip members -> "parse_error".
- Nested archives are not recursed (choice): "unsupported_format", because they may well
  hold clips that this reader does not reach; the message says so.
- Other non-clip members (by `is_clip_name`: README.md, the .asf skeletons beside AMC files,
  .urdf, ...) -> "not_a_clip". Note that ".txt" is a clip name (DeepMimic), so a README.txt
  goes to the DeepMimic reader and comes back as its parse error.
- Member count: at most `Limits.max_archive_members` non-directory members get entries;
  the rest are summarised by ONE "limit_exceeded" entry named after the archive itself,
  saying how many were skipped (for tar the count stops at 10x the limit: "at least N").
- Zip bomb defence, in three layers:
  1. declared sizes: a member declaring more than `max_file_bytes` -> "limit_exceeded";
     a declared compression ratio above `max_compression_ratio` -> "unsafe_archive"
     (choice: only for members declaring more than 1 MiB, since small text files can
     legitimately compress very well and cannot hurt);
  2. while decompressing, in 1 MiB chunks: the member stops at min(max_file_bytes, the
     archive's remaining budget) and at the ratio limit relative to its compressed size,
     whatever it declared (and CPython's zipfile stops at the declared size and checks the
     CRC, so a lying size header becomes a "parse_error");
  3. per archive, the members read add up to at most `max_decompressed_bytes`; past it,
     "limit_exceeded" for that member and the rest are skipped with one entry;
  4. per archive, EVERY byte inflated (members, and siblings read for them: one ASF read for
     each of 2,000 AMC members counts 2,000 times) adds up to at most `max_inflated_bytes`,
     the bound on what one worker holds (2,047 members of 1 MiB zeros each pass the ratio
     floor of layer 1; together they would be 2 GiB, many times over once Beam copies them).
  For .tar.gz the gzip stream as a whole is capped at
  min(max_decompressed_bytes, max(64 MiB, compressed size x max_compression_ratio)), because
  tar headers between members are decompressed too; past it -> "unsafe_archive".
- Compression inside tar is recognised by content (gzip magic), not by the name; bz2/xz
  tarballs -> "unsupported_format".
- The `open_sibling` of a member reads members of the SAME folder of the same archive (an
  AMC finds its ASF inside the zip), with the same safety and size checks; exact name first,
  then a case-insensitive match. It also has `.list()` giving the folder's file names.
"""

from __future__ import annotations

import contextlib
import os
import posixpath
import re
from dataclasses import dataclass
from typing import Callable, Iterator

from ..motion import Limits, MotionError
from ._archive_access import (  # noqa: F401  (_Budget, _open_bytes: tests reach the container layer here)
    _Archive,
    _Budget,
    _Entry,
    _close,
    _new_budget,
    _norm,
    _open_bytes,
    _open_path,
)
from .formats import is_archive_name, is_clip_name

__all__ = [
    "split_archive_path",
    "read_member",
    "read_member_bytes",
    "iter_members",
    "list_members",
    "MemberInfo",
    "MemberRef",
    "iter_member_refs",
    "ArchiveReader",
    "is_gzip_archive",
    "unsafe_member_reason",
]

_DRIVE = re.compile(r"^[A-Za-z]:")


def unsafe_member_reason(name: str) -> str | None:
    """Why a member name is unsafe to use as a path, or None."""
    if not name:
        return "empty member name"
    if "\x00" in name:
        return "NUL byte in member name"
    n = name.replace("\\", "/")
    if n.startswith("/"):
        return "absolute member name"
    if _DRIVE.match(n):
        return "drive letter in member name"
    if ".." in n.split("/"):
        return "'..' in member name (path traversal)"
    return None


def split_archive_path(path) -> tuple[str, str] | None:
    """("x/bandai1.zip", "sub/a.bvh") for "x/bandai1.zip/sub/a.bvh" when "x/bandai1.zip" is an
    existing file with an archive suffix; None otherwise (also when `path` itself is a file)."""
    p = os.fspath(path)
    if os.path.isfile(p):
        return None
    if os.sep != "/":
        p = p.replace(os.sep, "/")
    parts = p.split("/")
    for i in range(1, len(parts)):
        prefix = "/".join(parts[:i])
        if prefix and is_archive_name(prefix) and os.path.isfile(prefix):
            member = "/".join(parts[i:])
            if member:
                return prefix, member
            return None
    return None


def _precheck(entry: _Entry, source: str, accept: Callable[[str], bool] | None = None) -> MotionError | None:
    """The error a member gets before any byte of it is read, or None if it is readable."""
    reason = unsafe_member_reason(entry.name)
    if reason:
        return MotionError("unsafe_archive", f"{source}: {reason}")
    if entry.kind == "link":
        return MotionError("unsafe_archive", f"{source}: links are not followed in archives")
    if entry.kind == "special":
        return MotionError("unsafe_archive", f"{source}: device, fifo or other special member")
    if entry.kind == "encrypted":
        return MotionError("parse_error", f"{source}: encrypted member")
    if is_archive_name(entry.name):
        return MotionError("unsupported_format", f"{source}: nested archive, not expanded (extract it to read its clips)")
    if not (accept(entry.name) if accept is not None else is_clip_name(entry.name)):
        return MotionError("not_a_clip", f"{source}: not a motion clip (by extension)")
    return None


def _sibling_opener(get_archive: Callable[[], _Archive], member: str, limits: Limits,
                    budget: _Budget | None = None, keep: bool = True) -> Callable[[str], bytes]:
    folder = posixpath.dirname(_norm(member))
    if budget is None:
        budget = _Budget(limits.max_decompressed_bytes, limits.max_inflated_bytes)

    def open_sibling(basename: str) -> bytes:
        arch = get_archive()
        if "/" in basename or "\\" in basename or basename in ("", ".", ".."):
            raise MotionError("missing_sibling", f"bad sibling name {basename!r}")
        target = posixpath.join(folder, basename) if folder else basename
        entry = arch.find(target)
        if entry is None:
            raise MotionError("missing_sibling", f"{basename} not found beside {arch.name}/{_norm(member)}")
        source = f"{arch.name}/{_norm(entry.name)}"
        reason = unsafe_member_reason(entry.name)
        if reason or entry.kind != "file":
            raise MotionError("unsafe_archive", f"{source}: {reason or 'not a regular file'}")
        return arch.read(entry, budget, sibling=True, keep=keep)

    def listing() -> list[str]:
        arch = get_archive()
        names = []
        for e in arch.entries():
            n = _norm(e.name)
            if e.kind == "file" and posixpath.dirname(n) == folder and not unsafe_member_reason(e.name):
                names.append(posixpath.basename(n))
        return sorted(names)

    open_sibling.list = listing  # type: ignore[attr-defined]
    return open_sibling


# --------------------------------------------------------------------------- public API

def _read_one(arch: _Archive, member: str, budget: _Budget) -> bytes:
    entry = arch.find(member)
    source = f"{arch.name}/{_norm(member)}"
    if entry is None:
        reason = unsafe_member_reason(member)
        if reason:
            raise MotionError("unsafe_archive", f"{source}: {reason}")
        raise MotionError("io_error", f"{source}: no such member in the archive")
    err = _precheck(entry, source)
    if err is not None:
        raise err
    return arch.read(entry, budget)


def read_member(archive_path: str, member: str, limits: Limits | None = None) -> tuple[bytes, Callable[[str], bytes]]:
    """One member of a local archive, and an opener for its siblings in the same archive folder.

    The opener re-opens the archive on each call, so no file handle outlives this function."""
    limits = limits or Limits()
    arch = _open_path(archive_path, limits)
    budget = _new_budget(limits)
    try:
        data = _read_one(arch, member, budget)
    finally:
        _close(arch)

    def get_archive() -> _Archive:
        return _open_path(archive_path, limits)

    return data, _sibling_opener(get_archive, member, limits, budget)


def read_member_bytes(
    data: bytes, archive_name: str, member: str, limits: Limits | None = None
) -> tuple[bytes, Callable[[str], bytes]]:
    """One member of an archive held in memory (e.g. read by a Beam worker), and its sibling opener."""
    limits = limits or Limits()
    arch = _open_bytes(data, archive_name, limits)
    budget = _new_budget(limits)
    return _read_one(arch, member, budget), _sibling_opener(lambda: arch, member, limits, budget)


@dataclass(frozen=True)
class MemberInfo:
    """One member as listed (nothing decompressed): source = "<archive>/<member>"; error is the
    MotionError it would yield without reading (unsafe, not a clip, too big, ...), else None."""

    source: str
    member: str
    size: int
    error: MotionError | None = None


def _walk(arch: _Archive, limits: Limits, accept: Callable[[str], bool] | None = None
          ) -> Iterator[tuple[_Entry | None, str, MotionError | None]]:
    """(entry, source, pre-read error) per member, then (None, archive, error) for skipped ones."""
    count = 0
    skipped = 0
    cap_count = 10 * limits.max_archive_members
    try:
        for entry in arch.iter_entries():
            if entry.kind == "dir":
                continue
            count += 1
            if count > limits.max_archive_members:
                skipped += 1
                if arch.kind == "tar" and skipped >= cap_count:
                    break
                continue
            # Unsafe names keep their raw spelling in the source, so the report shows them as stored.
            shown = entry.name if unsafe_member_reason(entry.name) else _norm(entry.name)
            source = f"{arch.name}/{shown}"
            err = _precheck(entry, source, accept)
            if err is None and entry.size > limits.max_file_bytes:
                err = MotionError("limit_exceeded", f"{source}: member declares {entry.size} bytes, limit {limits.max_file_bytes}")
            yield entry, source, err
    except MotionError as exc:
        yield None, arch.name, exc
        return
    if skipped:
        at_least = "at least " if arch.kind == "tar" and skipped >= cap_count else ""
        yield None, arch.name, MotionError(
            "limit_exceeded",
            f"{arch.name}: more than {limits.max_archive_members} members; {at_least}{skipped} members skipped",
        )


def list_members(data: bytes, archive_name: str, limits: Limits | None = None) -> list[MemberInfo]:
    """The members an index pipeline would expand, without decompressing any (Beam-free).

    Read the good ones with `read_member_bytes`; the archive-level problems (corrupt archive,
    too many members) come as a MemberInfo whose member is "" and source is the archive."""
    limits = limits or Limits()
    try:
        arch = _open_bytes(data, archive_name, limits)
    except MotionError as exc:
        return [MemberInfo(archive_name, "", 0, exc)]
    out = []
    for entry, source, err in _walk(arch, limits):
        if entry is None:
            out.append(MemberInfo(source, "", 0, err))
        else:
            out.append(MemberInfo(source, entry.name if unsafe_member_reason(entry.name) else _norm(entry.name), entry.size, err))
    return out


def _read_members(data: bytes, archive_name: str, limits: Limits, accept: Callable[[str], bool] | None, keep: bool
                  ) -> Iterator[tuple[str, _Entry | None, bytes | MotionError, Callable[[str], bytes] | None]]:
    """(source, entry, bytes, open_sibling) per member read under the archive's budget, or
    (source, None, MotionError, None); members are read one at a time, as the iteration goes."""
    try:
        arch = _open_bytes(data, archive_name, limits)
    except MotionError as exc:
        yield archive_name, None, exc, None
        return
    budget = _new_budget(limits)
    exhausted = 0
    for entry, source, err in _walk(arch, limits, accept):
        if entry is None or err is not None:
            yield source, None, err, None
            continue
        if budget.left <= 0 or budget.inflated_left <= 0:
            exhausted += 1
            continue
        try:
            member_bytes = arch.read(entry, budget, keep=keep)
        except MotionError as exc:
            if exc.kind == "limit_exceeded" and "inflated-bytes" in exc.message:
                budget.inflated_left = 0  # the rest are skipped, summarised below
            elif exc.kind == "limit_exceeded" and "decompressed-bytes" in exc.message:
                budget.left = 0
            yield source, None, exc, None
            continue
        yield source, entry, member_bytes, _sibling_opener(lambda: arch, entry.name, limits, budget, keep=keep)
    if exhausted:
        which = (f"inflated-bytes limit {limits.max_inflated_bytes} (max_inflated_bytes)" if budget.inflated_left <= 0
                 else f"decompressed-bytes limit {limits.max_decompressed_bytes}")
        yield archive_name, None, MotionError("limit_exceeded", f"{archive_name}: {which} reached; {exhausted} members skipped"), None


def iter_members(
    data: bytes, archive_name: str, limits: Limits | None = None, *, accept: Callable[[str], bool] | None = None
) -> Iterator[tuple[str, tuple[bytes, Callable[[str], bytes]] | MotionError]]:
    """Every non-directory member of an archive in memory: (source, (bytes, open_sibling)) or
    (source, MotionError). A corrupt archive gives one error entry named after the archive.
    Members are read one at a time, as the iteration reaches them. `accept(member name)`
    says which names are read (default: motion clip names; others are "not_a_clip")."""
    for source, entry, got, opener in _read_members(data, archive_name, limits or Limits(), accept, keep=True):
        yield source, (got if entry is None else (got, opener))


# --------------------------------------------------------------------------- members by reference


@dataclass(frozen=True)
class MemberRef:
    """A member to be read later, on the worker that indexes it: `member` as stored, its size,
    and the basenames of the files beside it (`.asf`, ...) that it may read (those that passed
    the archive's checks and budget when it was listed)."""

    member: str
    size: int
    siblings: tuple[str, ...] = ()


def is_gzip_archive(data: bytes) -> bool:
    """A gzip-compressed tar: no random access (reading one member inflates the stream up to
    it), so its members are read where it is listed, not by reference."""
    return data[:2] == b"\x1f\x8b"


def iter_member_refs(
    data: bytes, archive_name: str, limits: Limits | None = None, *,
    sibling_suffixes: tuple[str, ...] = (), wants_siblings: Callable[[str], bool] = lambda name: False,
) -> Iterator[tuple[str, MemberRef | MotionError]]:
    """`iter_members` without holding member bytes: every member is inflated and checked as
    `iter_members` does (same errors, same per-archive budget, siblings counted for each member
    that `wants_siblings`), one chunk at a time, and comes out as (source, MemberRef) or
    (source, MotionError), in the same order. Read the refs with `ArchiveReader`."""
    for source, entry, got, opener in _read_members(data, archive_name, limits or Limits(), None, keep=False):
        if entry is None:
            yield source, got
            continue
        siblings: list[str] = []
        if wants_siblings(entry.name):
            for n in opener.list():
                if n.lower().endswith(sibling_suffixes):
                    try:
                        opener(n)  # inflated and counted, not held
                        siblings.append(n)
                    except MotionError:
                        continue
        yield source, MemberRef(entry.name, entry.size, tuple(siblings))


class ArchiveReader:
    """Members of one zip or plain tar read by reference from a seekable binary file object
    (e.g. `FileSystems.open`): the directory is parsed once, each `read` inflates one member
    under the member limits. Close it (or use it as a context manager)."""

    def __init__(self, fileobj, size: int, archive_name: str, limits: Limits | None = None):
        self.limits = limits or Limits()
        self._arch = _Archive(fileobj, size, archive_name, self.limits)
        self._fileobj = fileobj

    def read(self, ref: MemberRef) -> tuple[bytes, Callable[[str], bytes]]:
        """(bytes, open_sibling) of a member; open_sibling reads only the siblings in `ref`."""
        budget = _new_budget(self.limits)
        data = _read_one(self._arch, ref.member, budget)
        source = f"{self._arch.name}/{_norm(ref.member)}"
        if len(data) != ref.size:
            raise MotionError("io_error", f"{source}: {len(data)} bytes, {ref.size} when listed (the archive changed?)")
        opener = _sibling_opener(lambda: self._arch, ref.member, self.limits, budget)

        def open_sibling(basename: str) -> bytes:
            if basename not in ref.siblings:
                raise MotionError("missing_sibling", f"{basename} not found beside {source}")
            return opener(basename)

        open_sibling.list = lambda: sorted(ref.siblings)  # type: ignore[attr-defined]
        return data, open_sibling

    def close(self) -> None:
        _close(self._arch)
        with contextlib.suppress(Exception):
            self._fileobj.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
