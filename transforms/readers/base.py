"""What every format reader receives: the clip's bytes and a `ReadContext`."""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field
from typing import Callable, Mapping

from ..motion import Limits, MotionError

__all__ = ["ReadContext", "ReaderFn", "local_sibling_opener"]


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


def local_sibling_opener(path: str, limits: Limits) -> Callable[[str], bytes]:
    """Sibling opener for a plain local file."""
    import os

    folder = os.path.dirname(os.path.abspath(path))

    def open_sibling(basename: str) -> bytes:
        if "/" in basename or "\\" in basename or basename in ("", ".", ".."):
            raise MotionError("missing_sibling", f"bad sibling name {basename!r}")
        candidate = os.path.join(folder, basename)
        try:
            size = os.path.getsize(candidate)
        except OSError:
            raise MotionError("missing_sibling", f"{basename} not found beside {path}") from None
        limits.check_bytes(size)
        with open(candidate, "rb") as f:
            return f.read()

    open_sibling.list = lambda: sorted(os.listdir(folder))  # type: ignore[attr-defined]
    return open_sibling
