"""Reading queries of any kind into a `Motion` (Beam-free).

A query is a MoCap file (every format the index reads), a video (decoded with OpenCV, person
box by HOG, 3D pose by BlazePose through onnxruntime), or a sequence of 2D keypoints lifted to
3D (an `.npz` with `keypoints` [F, J, 2], or OpenPose's per-frame `*_keypoints.json` files in a
`.zip`). The pose and lifter sessions are created on first use and then reused: hold one
`QueryMotionReader` per worker.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

from .motion import Limits, Motion, MotionError
from .readers import is_video_name, read_motion_bytes

__all__ = ["QueryMotionReader", "is_query_name"]


def _is_keypoint_npz(data: bytes) -> bool:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return "keypoints" in z.files and "positions" not in z.files
    except Exception:
        return False


def is_keypoint_zip(data: bytes) -> bool:
    """A zip whose files are all OpenPose-style JSON frames."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = [i.filename for i in z.infolist() if not i.is_dir()]
    except Exception:
        return False
    return bool(names) and all(n.lower().endswith(".json") for n in names)


def is_query_name(name: str) -> bool:
    from .readers import is_clip_name

    return is_video_name(name) or is_clip_name(name) or name.lower().endswith(".zip")


class QueryMotionReader:
    """MoCap, video and keypoint queries -> Motion, with model sessions made once."""

    def __init__(self, model_dir: str | None = None, video_options=None):
        self.model_dir = model_dir
        self.video_options = video_options
        self._estimator = None
        self._lifter = None

    @property
    def estimator(self):
        if self._estimator is None:
            from .video import VideoPoseEstimator

            try:
                self._estimator = VideoPoseEstimator(model_dir=self.model_dir, options=self.video_options)
            except FileNotFoundError as exc:
                raise MotionError("io_error", f"pose model not found ({exc}); run `mocap-retrieval models fetch` or pass --model-dir") from None
        return self._estimator

    @property
    def lifter(self):
        if self._lifter is None:
            from .video import KeypointLifter

            try:
                self._lifter = KeypointLifter(model_dir=self.model_dir)
            except FileNotFoundError as exc:
                raise MotionError("io_error", f"lifter model not found ({exc}); pass --model-dir") from None
        return self._lifter

    def read(self, data: bytes, name: str, *, limits: Limits | None = None, open_sibling=None, **options) -> Motion:
        limits = limits or Limits()
        if is_video_name(name):
            return self.estimator.motion_from_bytes(data, name)
        lower = name.lower()
        if lower.endswith(".npz") and _is_keypoint_npz(data):
            from .video.keypoints import read_keypoints_npz
            from .video.lift import keypoints_to_motion

            return keypoints_to_motion(read_keypoints_npz(data, name=name), self.lifter)
        if lower.endswith(".zip"):
            from .video.keypoints import read_openpose
            from .video.lift import keypoints_to_motion

            return keypoints_to_motion(read_openpose(_json_members(data, name, limits)), self.lifter)
        return read_motion_bytes(data, name, limits=limits, open_sibling=open_sibling, **options)


def _json_members(data: bytes, name: str, limits: Limits) -> list[tuple[str, bytes]]:
    """The JSON frames of a zip, read with the archive module's size and traversal checks."""
    from .readers import archives

    out = []
    for info in archives.list_members(data, name, limits):
        if not info.member:  # an archive-level problem (corrupt, too many members)
            raise info.error or MotionError("parse_error", f"{name}: unreadable archive")
        if not info.member.lower().endswith(".json"):
            continue
        if info.error is not None and info.error.kind != "not_a_clip":
            raise info.error
        out.append((info.source, archives.read_member_bytes(data, name, info.member, limits)[0]))
    if not out:
        raise MotionError("empty", f"{name}: no JSON keypoint frames in the archive")
    return out
