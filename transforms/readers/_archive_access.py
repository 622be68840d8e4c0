"""Uniform, bounded access to one zip or tar (optionally gzip) archive: the container layer
under `archives.py` (which names, checks and walks members). Every read here is capped by the
limits described in archives.py's docstring (declared sizes, sizes while inflating, per-archive
budgets, the gzip stream cap)."""

from __future__ import annotations

import gzip
import io
import os
import tarfile
import zipfile
import zlib
from dataclasses import dataclass
from typing import Iterator

from ..motion import Limits, MotionError

CHUNK = 1 << 20
RATIO_FLOOR_BYTES = 1 << 20  # declared-ratio check only above this size
GZ_FLOOR_BYTES = 64 << 20  # a gzip stream may always inflate this far

def _norm(name: str) -> str:
    """Canonical member name: forward slashes, no '.' or empty components."""
    parts = [p for p in name.replace("\\", "/").split("/") if p not in ("", ".")]
    return "/".join(parts)




@dataclass
class _Entry:
    name: str  # as stored
    kind: str  # "file", "dir", "link", "special", "encrypted"
    size: int  # declared uncompressed size
    csize: int  # compressed size (zip), or size (tar)
    handle: object  # ZipInfo / TarInfo


class _Budget:
    """Decompressed member bytes (`left`) and inflated bytes of any read (`inflated_left`) left
    for one archive."""

    def __init__(self, total: int, inflated: int | None = None):
        self.left = total
        self.inflated_left = total if inflated is None else inflated
        self.inflated_limit = self.inflated_left


class _BoundedGzip(io.RawIOBase):
    """A seekable read-only view of a gzip stream that refuses to inflate past `cap` bytes."""

    def __init__(self, fileobj, cap: int, name: str):
        self._gz = gzip.GzipFile(fileobj=fileobj, mode="rb")
        self._cap = cap
        self._name = name

    def _guard(self, target: int):
        if target > self._cap:
            raise MotionError(
                "unsafe_archive",
                f"{self._name}: gzip stream inflates past {self._cap} bytes (compression bomb?)",
            )

    def readable(self):
        return True

    def seekable(self):
        return True

    def tell(self):
        return self._gz.tell()

    def seek(self, offset, whence=io.SEEK_SET):
        if whence == io.SEEK_CUR:
            offset = self._gz.tell() + offset
        elif whence == io.SEEK_END:
            raise io.UnsupportedOperation("SEEK_END on a gzip stream")
        self._guard(offset)
        return self._gz.seek(offset)

    def read(self, n=-1):
        pos = self._gz.tell()
        room = max(self._cap - pos, 0) + 1  # one byte past the cap, to detect crossing it
        if n is None or n < 0 or n > room:
            n = room
        out = self._gz.read(n)
        self._guard(self._gz.tell())
        return out

    def readinto(self, b):
        data = self.read(len(b))
        b[: len(data)] = data
        return len(data)


_ERRORS = (zipfile.BadZipFile, tarfile.TarError, gzip.BadGzipFile, zlib.error, EOFError, OSError, ValueError, KeyError, NotImplementedError, RuntimeError)


def _corrupt(name: str, exc: Exception) -> MotionError:
    if isinstance(exc, MotionError):
        return exc
    text = str(exc)
    if isinstance(exc, EOFError) or "unexpected end of data" in text or "truncated" in text:
        return MotionError("truncated", f"{name}: archive ends early ({exc})")
    return MotionError("parse_error", f"{name}: corrupt archive ({type(exc).__name__}: {exc})")


class _Archive:
    """Uniform access to a zip or tar (optionally gzip) archive held in a binary file object."""

    def __init__(self, fileobj, size: int, name: str, limits: Limits):
        self.name = name
        self.limits = limits
        head = fileobj.read(4)
        fileobj.seek(0)
        try:
            if head[:2] == b"PK":
                self.kind = "zip"
                try:
                    self._zip = zipfile.ZipFile(fileobj)
                except zipfile.BadZipFile as exc:
                    if head == b"PK\x03\x04" and "not a zip file" in str(exc):
                        # Starts like a zip but has no central directory at the end: cut short.
                        raise MotionError("truncated", f"{name}: zip without its central directory (truncated?)") from None
                    raise
            elif head[:2] == b"\x1f\x8b":
                self.kind = "tar"
                cap = min(limits.max_decompressed_bytes, max(GZ_FLOOR_BYTES, int(size * limits.max_compression_ratio)))
                self._tar = tarfile.open(fileobj=_BoundedGzip(fileobj, cap, name), mode="r:")
            elif head[:3] == b"BZh" or head[:4] == b"\xfd7zX":
                raise MotionError("unsupported_format", f"{name}: bz2/xz compressed archives are not supported")
            else:
                if size == 0:
                    raise MotionError("empty", f"{name}: archive is empty")
                self.kind = "tar"
                self._tar = tarfile.open(fileobj=fileobj, mode="r:")
        except MotionError:
            raise
        except _ERRORS as exc:
            if size == 0:
                raise MotionError("empty", f"{name}: archive is empty") from None
            raise _corrupt(name, exc) from None
        self._all: list[_Entry] | None = None
        self._by_name: dict[str, _Entry] | None = None

    # -- entries
    def _zip_entry(self, info: zipfile.ZipInfo) -> _Entry:
        mode = (info.external_attr >> 16) & 0o170000
        if info.is_dir() or mode == 0o040000:
            kind = "dir"
        elif mode == 0o120000:
            kind = "link"
        elif mode not in (0, 0o100000):
            kind = "special"
        elif info.flag_bits & 0x1:
            kind = "encrypted"
        else:
            kind = "file"
        return _Entry(info.filename, kind, info.file_size, info.compress_size, info)

    @staticmethod
    def _tar_entry(ti: tarfile.TarInfo) -> _Entry:
        if ti.isdir():
            kind = "dir"
        elif ti.issym() or ti.islnk():
            kind = "link"
        elif ti.isreg():
            kind = "file"
        else:
            kind = "special"
        return _Entry(ti.name, kind, ti.size, ti.size, ti)

    def iter_entries(self) -> Iterator[_Entry]:
        """Entries in archive order, lazily for tar (so a huge tar is never listed in full)."""
        try:
            if self.kind == "zip":
                for info in self._zip.infolist():
                    yield self._zip_entry(info)
            else:
                for ti in self._tar:
                    yield self._tar_entry(ti)
        except MotionError:
            raise
        except _ERRORS as exc:
            raise _corrupt(self.name, exc) from None

    def entries(self) -> list[_Entry]:
        if self._all is None:
            self._all = list(self.iter_entries())
        return self._all

    # -- reading
    def read(self, entry: _Entry, budget: _Budget | None = None, *, sibling: bool = False, keep: bool = True) -> bytes:
        """A regular member's bytes, under every size and ratio limit. `sibling`: a file read for
        another member (counts against the inflated-bytes budget only). `keep=False`: inflate and
        check it, holding one chunk at a time, and return b"" (listing by reference)."""
        src = f"{self.name}/{_norm(entry.name)}"
        lim = self.limits
        lim_bytes = lim.max_file_bytes
        if entry.size > lim_bytes:
            raise MotionError("limit_exceeded", f"{src}: member declares {entry.size} bytes, limit {lim_bytes}")
        if self.kind == "zip" and entry.size > RATIO_FLOOR_BYTES:
            ratio = entry.size / max(entry.csize, 1)
            if ratio > lim.max_compression_ratio:
                raise MotionError(
                    "unsafe_archive",
                    f"{src}: compression ratio {ratio:.0f} exceeds {lim.max_compression_ratio:g} (zip bomb?)",
                )
        if budget is None:
            budget = _Budget(lim.max_decompressed_bytes, lim.max_inflated_bytes)
        if entry.size > budget.inflated_left:
            raise MotionError(
                "limit_exceeded",
                f"{src}: archive inflated-bytes limit {budget.inflated_limit} (max_inflated_bytes) reached",
            )
        if not sibling and entry.size > budget.left:
            raise MotionError(
                "limit_exceeded",
                f"{src}: archive decompressed-bytes limit {lim.max_decompressed_bytes} reached",
            )
        room = budget.inflated_left if sibling else min(budget.left, budget.inflated_left)
        cap = min(lim_bytes, room)
        ratio_cap = max(RATIO_FLOOR_BYTES, int(entry.csize * lim.max_compression_ratio)) if self.kind == "zip" else None
        chunks: list[bytes] = []
        total = 0
        try:
            f = self._zip.open(entry.handle) if self.kind == "zip" else self._tar.extractfile(entry.handle)
            if f is None:
                raise MotionError("unsafe_archive", f"{src}: not a regular file")
            with f:
                while True:
                    chunk = f.read(CHUNK)
                    if not chunk:
                        break
                    total += len(chunk)
                    # Enforced while inflating: declared sizes can lie.
                    if ratio_cap is not None and total > ratio_cap:
                        raise MotionError(
                            "unsafe_archive",
                            f"{src}: inflates past {ratio_cap} bytes from {entry.csize} compressed (zip bomb?)",
                        )
                    if total > cap:
                        kind_msg = ("member size limit" if cap == lim_bytes else "archive inflated-bytes limit"
                                    if cap == budget.inflated_left else "archive decompressed-bytes limit")
                        raise MotionError("limit_exceeded", f"{src}: inflates past the {kind_msg} ({cap} bytes)")
                    if keep:
                        chunks.append(chunk)
        except MotionError:
            raise
        except RuntimeError as exc:  # zipfile: encrypted member without password
            raise MotionError("parse_error", f"{src}: {exc}") from None
        except _ERRORS as exc:
            raise _corrupt(src, exc) from None
        budget.inflated_left -= total
        if not sibling:
            budget.left -= total
        if entry.kind == "file" and self.kind == "tar" and total < entry.size:
            raise MotionError("truncated", f"{src}: member ends after {total} of {entry.size} bytes")
        return b"".join(chunks)

    def find(self, member: str) -> _Entry | None:
        want = _norm(member)
        entries = self.entries()
        if self._by_name is None:  # one member looked up per call on a worker: O(1), not O(members)
            self._by_name = {}
            for e in entries:
                if e.kind != "dir":
                    self._by_name.setdefault(_norm(e.name), e)
        if want in self._by_name:
            return self._by_name[want]
        low = want.lower()
        for e in entries:
            if _norm(e.name).lower() == low and e.kind != "dir":
                return e
        return None




def _open_bytes(data: bytes, archive_name: str, limits: Limits) -> _Archive:
    if len(data) == 0:
        raise MotionError("empty", f"{archive_name}: archive is empty")
    return _Archive(io.BytesIO(data), len(data), archive_name, limits)


def _open_path(archive_path: str, limits: Limits) -> _Archive:
    from .base import check_regular_file

    check_regular_file(archive_path)  # a FIFO named x.zip would block in open
    try:
        size = os.path.getsize(archive_path)
        f = open(archive_path, "rb")
    except OSError as exc:
        raise MotionError("io_error", f"{archive_path}: {exc.strerror or exc}") from None
    try:
        return _Archive(f, size, archive_path, limits)
    except BaseException:
        f.close()
        raise


def _new_budget(limits: Limits) -> _Budget:
    return _Budget(limits.max_decompressed_bytes, limits.max_inflated_bytes)


def _close(arch: _Archive) -> None:
    try:
        (arch._zip if arch.kind == "zip" else arch._tar).close()
        fobj = arch._zip.fp if arch.kind == "zip" else arch._tar.fileobj
        if fobj is not None:
            fobj.close()
    except Exception:
        pass
