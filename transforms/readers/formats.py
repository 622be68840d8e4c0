"""The one registry of file formats: clip readers, their extensions and siblings, archives,
videos, and length units (no heavy imports).

Adding a MoCap format is one `FormatSpec` line here plus its reader module: the dispatcher
(`readers.read_motion_bytes`), file matching, archive expansion and the streaming watcher all
ask this table which files are clips and which need files beside them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = [
    "FormatSpec",
    "FORMATS",
    "CLIP_FORMATS",
    "SIBLING_SUFFIXES",
    "UNIT_SCALES",
    "VIDEO_EXTENSIONS",
    "format_for_name",
    "format_spec",
    "is_archive_name",
    "is_clip_name",
    "is_video_name",
    "needs_siblings",
    "unit_scale",
]


@dataclass(frozen=True)
class FormatSpec:
    """One clip format.

    Args:
      name: the format's name (`Motion.format`, error messages, `manifest.csv`'s format column).
      extensions: lower-case file name endings that select it.
      reader: "module:function" inside `transforms.readers`, imported on first use (one broken
        optional reader never blocks the others); the function takes (bytes, ReadContext).
      siblings: endings of files the reader may open beside a clip (the ASF of an AMC, the URDF
        of a DeepMimic clip); such files are not clips themselves, and a change to one re-reads
        the clips beside it.
    """

    name: str
    extensions: tuple[str, ...]
    reader: str
    siblings: tuple[str, ...] = ()


FORMATS: tuple[FormatSpec, ...] = (
    FormatSpec("bvh", (".bvh",), "bvh:read_bvh"),
    FormatSpec("amc", (".amc",), "asf_amc:read_amc", siblings=(".asf",)),
    FormatSpec("c3d", (".c3d",), "c3d:read_c3d"),
    FormatSpec("trc", (".trc",), "trc:read_trc"),
    FormatSpec("npy", (".npy",), "arrays:read_array"),
    FormatSpec("npz", (".npz",), "arrays:read_array"),
    # DeepMimic motion JSON; other .txt content is a parse_error.
    FormatSpec("deepmimic", (".txt",), "deepmimic:read_deepmimic", siblings=(".urdf",)),
)
_BY_EXTENSION = {ext: spec for spec in FORMATS for ext in spec.extensions}
_BY_NAME = {spec.name: spec for spec in FORMATS}
CLIP_FORMATS = tuple(sorted(_BY_NAME))
SIBLING_SUFFIXES = tuple(sorted({s for spec in FORMATS for s in spec.siblings}))
_ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz")
# Query-only: videos decoded by OpenCV (transforms/video/decode.py). Listed here, beside the clip
# formats, so that every module asks one place without importing cv2.
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".gif", ".wmv", ".flv", ".ogv")

# Length unit names (lower case, as files and options spell them) -> metres. Readers look units
# up here; format-specific conventions (BVH's "cmu") stay in their reader.
UNIT_SCALES = {
    "m": 1.0, "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
    "dm": 0.1,
    "cm": 0.01, "centimeter": 0.01, "centimeters": 0.01,
    "mm": 0.001, "millimeter": 0.001, "millimeters": 0.001,
    "in": 0.0254, "inch": 0.0254, "inches": 0.0254,
    "ft": 0.3048, "feet": 0.3048,
}  # fmt: skip


def unit_scale(unit: str | None) -> float | None:
    """Metres per `unit` (case and blanks ignored), None for an unknown or missing name."""
    if unit is None:
        return None
    return UNIT_SCALES.get(str(unit).strip().lower())


def format_spec(name_or_format: str) -> FormatSpec | None:
    """The spec of a file name (by extension) or of a format name."""
    spec = _BY_NAME.get(name_or_format)
    if spec is not None:
        return spec
    return _BY_EXTENSION.get(os.path.splitext(str(name_or_format).lower())[1])


def format_for_name(name: str) -> str | None:
    spec = _BY_EXTENSION.get(os.path.splitext(name.lower())[1])
    return spec.name if spec else None


def needs_siblings(name: str) -> bool:
    """True for a clip whose reader may open files beside it (see `FormatSpec.siblings`)."""
    spec = _BY_EXTENSION.get(os.path.splitext(name.lower())[1])
    return bool(spec and spec.siblings)


def is_archive_name(name: str) -> bool:
    return name.lower().endswith(_ARCHIVE_SUFFIXES)


def is_clip_name(name: str) -> bool:
    return format_for_name(name) is not None


def is_video_name(name: str) -> bool:
    return os.path.splitext(str(name).lower())[1] in VIDEO_EXTENSIONS
