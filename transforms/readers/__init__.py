"""Motion readers (Beam-free): one function per format, one dispatcher.

    read_motion(path)                      -> Motion  (local file, or "<archive>/<member>")
    read_motion_bytes(data, name, ...)     -> Motion  (what the Beam transforms call)

Archives (.zip, .tar, .tar.gz/.tgz) are read in place; their members are named
"<archive>/<member>". Every failure is a `MotionError` with a kind from `ERROR_KINDS`.
"""

from __future__ import annotations

import os
import posixpath
from typing import Callable, Iterator

from ..motion import Limits, Motion, MotionError
from .base import ReadContext, local_sibling_opener
from .formats import CLIP_FORMATS, VIDEO_EXTENSIONS, format_for_name, format_spec, is_archive_name, is_clip_name, is_video_name

__all__ = [
    "read_motion",
    "read_motion_bytes",
    "format_for_name",
    "is_archive_name",
    "is_clip_name",
    "CLIP_FORMATS",
    "VIDEO_EXTENSIONS",
    "is_video_name",
    "ReadContext",
]

def _reader(fmt: str):
    import importlib

    spec = format_spec(fmt)
    if spec is None:
        raise MotionError("unsupported_format", f"no reader for format {fmt!r}")
    module, function = spec.reader.split(":")
    return getattr(importlib.import_module(f".{module}", __name__), function)


def read_motion_bytes(
    data: bytes,
    name: str,
    *,
    limits: Limits | None = None,
    open_sibling: Callable[[str], bytes] | None = None,
    **options,
) -> Motion:
    """Parse one clip from its bytes. `name` picks the format (by extension) and becomes
    `Motion.source`; `open_sibling` fetches files beside it (the ASF of an AMC)."""
    limits = limits or Limits()
    fmt = format_for_name(name)
    if fmt is None:
        raise MotionError("unsupported_format", f"{name}: not a supported motion file (by extension)")
    limits.check_bytes(len(data))
    if len(data) == 0:
        raise MotionError("empty", f"{name}: file is empty")
    ctx = ReadContext(name=name, limits=limits, open_sibling=open_sibling, options=options)
    try:
        motion = _reader(fmt)(data, ctx)
    except MotionError:
        raise
    except (MemoryError, RecursionError) as exc:
        raise MotionError("limit_exceeded", f"{name}: {type(exc).__name__} while parsing") from exc
    except Exception as exc:  # a reader bug or an unanticipated malformation: never crash the caller
        raise MotionError("parse_error", f"{name}: {type(exc).__name__}: {exc}") from exc
    if motion.frame_count == 0 or motion.joint_count == 0:
        raise MotionError("empty", f"{name}: no frames or no joints")
    limits.check_motion(motion)
    return motion


def read_motion(path: str | os.PathLike, *, limits: Limits | None = None, **options) -> Motion:
    """Read a local motion file, or a member of a local archive given as "<archive>/<member>"."""
    from . import archives

    limits = limits or Limits()
    path = os.fspath(path)
    split = archives.split_archive_path(path)
    if split is not None:
        archive_path, member = split
        data, opener = archives.read_member(archive_path, member, limits)
        return read_motion_bytes(data, path, limits=limits, open_sibling=opener, **options)
    from .base import read_regular_file

    data = read_regular_file(path, limits.max_file_bytes)
    return read_motion_bytes(data, path, limits=limits, open_sibling=local_sibling_opener(path, limits), **options)


def iter_archive_motions(path: str, *, limits: Limits | None = None, **options) -> Iterator[tuple[str, Motion | MotionError]]:
    """Every clip member of a local archive, as (source name, Motion or the MotionError)."""
    from . import archives

    from .base import read_regular_file

    limits = limits or Limits()
    data = read_regular_file(path, max(limits.max_file_bytes, limits.max_decompressed_bytes))
    for member_name, member in archives.iter_members(data, path, limits):
        if isinstance(member, MotionError):
            yield member_name, member
            continue
        member_bytes, opener = member
        try:
            yield member_name, read_motion_bytes(member_bytes, member_name, limits=limits, open_sibling=opener, **options)
        except MotionError as exc:
            yield member_name, exc
