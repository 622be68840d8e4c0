"""What every format reader receives: the clip's bytes and a `ReadContext`."""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field
from typing import Callable, Mapping

from ..motion import Limits, MotionError

__all__ = ["ReadContext", "ReaderFn", "local_sibling_opener", "read_regular_file", "check_regular_file"]


@dataclass(frozen=True)
class ReadContext:
    """name: the clip's source path ("<archive>/<member>" inside archives).
    limits: explicit limits the reader must enforce (frames, joints, bytes).
    open_sibling: returns the bytes of a file in the same folder (or archive folder) as the clip,
      by base name, e.g. the ASF beside an AMC; raises MotionError("missing_sibling") if absent.
    options: reader options (e.g. {"bvh_units": "auto"}); readers ignore keys they do not know.
    """

    name: str
    limits: Limits = field(default_factory=Limits)
    open_sibling: Callable[[str], bytes] | None = None
    options: Mapping[str, object] = field(default_factory=dict)

    @property
    def basename(self) -> str:
        return posixpath.basename(self.name.replace("\\", "/"))

    def sibling(self, basename: str) -> bytes:
        if self.open_sibling is None:
            raise MotionError("missing_sibling", f"{self.name}: needs {basename} beside it, and no folder to look in")
        return self.open_sibling(basename)

    def siblings(self) -> list[str]:
        """Base names of the files beside the clip, when the opener can list them."""
        lister = getattr(self.open_sibling, "list", None)
        return list(lister()) if lister else []


ReaderFn = Callable[[bytes, ReadContext], "Motion"]  # noqa: F821


def _not_regular(mode: int) -> str | None:
    import stat

    if stat.S_ISREG(mode):
        return None
    for test, what in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISSOCK, "a socket"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device")):
        if test(mode):
            return what
    return "not a regular file"


def check_regular_file(path: str, what: str = "") -> None:
    """MotionError("io_error") unless the local `path` is a regular file (symlinks followed).
    Paths with a URL scheme (gs://, s3://, ...) are left to their filesystem."""
    import os

    if "://" in str(path):
        return
    try:
        st = os.stat(path)
    except OSError as exc:
        raise MotionError("io_error", f"{what or path}: {exc.strerror or exc}") from None
    kind = _not_regular(st.st_mode)
    if kind:
        raise MotionError("io_error", f"{what or path}: is {kind}; only regular files are read")


def read_regular_file(path: str, limit: int, what: str = "") -> bytes:
    """The bytes of a local regular file of at most `limit` bytes. Opened non-blocking and
    checked with fstat on the open descriptor, so a FIFO (or a folder, a device) is an
    io_error at once, never a read that blocks forever."""
    import os

    label = what or path
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except IsADirectoryError:
        raise MotionError("io_error", f"{label}: is a directory; only regular files are read") from None
    except OSError as exc:
        raise MotionError("io_error", f"{label}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        kind = _not_regular(st.st_mode)
        if kind:
            raise MotionError("io_error", f"{label}: is {kind}; only regular files are read")
        if st.st_size > limit:
            raise MotionError("limit_exceeded", f"{label}: file bytes = {st.st_size} exceeds the limit {limit}")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = -1
            data = f.read(limit + 1)
    except OSError as exc:
        raise MotionError("io_error", f"{label}: {exc.strerror or exc}") from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(data) > limit:
        raise MotionError("limit_exceeded", f"{label}: grew past the limit of {limit} bytes while read")
    return data


def local_sibling_opener(path: str, limits: Limits) -> Callable[[str], bytes]:
    """Sibling opener for a plain local file (regular files only: a FIFO or a folder named like
    the sibling is an io_error, never a blocking open)."""
    import os

    folder = os.path.dirname(os.path.abspath(path))

    def open_sibling(basename: str) -> bytes:
        if "/" in basename or "\\" in basename or basename in ("", ".", ".."):
            raise MotionError("missing_sibling", f"bad sibling name {basename!r}")
        candidate = os.path.join(folder, basename)
        if not os.path.lexists(candidate):
            raise MotionError("missing_sibling", f"{basename} not found beside {path}")
        return read_regular_file(candidate, limits.max_file_bytes, f"{candidate} (needed beside {os.path.basename(path)})")

    open_sibling.list = lambda: sorted(os.listdir(folder))  # type: ignore[attr-defined]
    return open_sibling
