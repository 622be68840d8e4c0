"""File names -> formats: the one table of clip, archive and video extensions (no heavy imports)."""

from __future__ import annotations

import os

__all__ = ["CLIP_FORMATS", "VIDEO_EXTENSIONS", "format_for_name", "is_archive_name", "is_clip_name", "is_video_name"]

# Extension -> format. Skeleton-only and auxiliary files (.asf, .urdf) are not clips.
_EXTENSIONS = {
    ".bvh": "bvh",
    ".amc": "amc",
    ".c3d": "c3d",
    ".trc": "trc",
    ".npy": "npy",
    ".npz": "npz",
    ".txt": "deepmimic",  # DeepMimic motion JSON; other .txt content is a parse_error
}
_ARCHIVE_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz")
CLIP_FORMATS = tuple(sorted(set(_EXTENSIONS.values())))
# Query-only: videos decoded by OpenCV (transforms/video/decode.py). Listed here, beside the clip
# formats, so that every module asks one place without importing cv2.
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".gif", ".wmv", ".flv", ".ogv")


def format_for_name(name: str) -> str | None:
    lower = name.lower()
    return _EXTENSIONS.get(os.path.splitext(lower)[1])


def is_archive_name(name: str) -> bool:
    return name.lower().endswith(_ARCHIVE_SUFFIXES)


def is_clip_name(name: str) -> bool:
    return format_for_name(name) is not None


def is_video_name(name: str) -> bool:
    return os.path.splitext(str(name).lower())[1] in VIDEO_EXTENSIONS
