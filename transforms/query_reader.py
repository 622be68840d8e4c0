"""Reading queries of any kind into a `Motion` (Beam-free).

A query is a MoCap file (every format the index reads), a video (decoded with OpenCV, person
box by HOG, 3D pose by BlazePose through onnxruntime), or a sequence of 2D keypoints lifted to
3D (an `.npz` with `keypoints` [F, J, 2], or OpenPose's per-frame `*_keypoints.json` files in a
`.zip`). The pose and lifter sessions are created on first use and then reused: hold one
`QueryMotionReader` per worker.

Videos are decoded and posed in a child process (`isolate_video=True`, the default; see
transforms/isolate.py): OpenCV's decoders and HOG are native code, and a crash there (SIGSEGV)
becomes MotionError("crashed") for that one video instead of killing the worker and every
query on it. The child lives as long as the reader and holds the pose session; the parent
writes the video's bytes to a temporary file that the child decodes. Cost, measured by
`bench/video_isolation.py`: one child start per worker, and a few milliseconds per video.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

from .motion import Limits, Motion, MotionError
from .readers import is_video_name, read_motion_bytes

__all__ = ["QueryMotionReader", "is_query_name", "is_whole_file_query", "is_whole_archive_query"]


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


def is_whole_file_query(name: str) -> bool:
    """A query file that is one query as it is, never expanded (a video)."""
    return is_video_name(name)


def is_whole_archive_query(name: str, data: bytes) -> bool:
    """An archive that is ONE query, not a folder of clips (OpenPose JSON frames in a zip)."""
    return name.lower().endswith(".zip") and is_keypoint_zip(data)


def is_query_name(name: str) -> bool:
    from .readers import is_clip_name

    return is_video_name(name) or is_clip_name(name) or name.lower().endswith(".zip")


class _VideoWorker:
    """What runs in the isolated child: one pose estimator, made on first use."""

    def __init__(self, model_dir, video_options):
        self.model_dir, self.video_options = model_dir, video_options
        self._estimator = None

    def motion_from_file(self, path: str, name: str) -> Motion:
        if self._estimator is None:
            from .video import VideoPoseEstimator

            try:
                self._estimator = VideoPoseEstimator(model_dir=self.model_dir, options=self.video_options)
            except FileNotFoundError as exc:
                raise MotionError("io_error", f"pose model not found ({exc}); run `mocap-retrieval models fetch` or pass --model-dir") from None
        try:
            return self._estimator.motion_from_video(path, source=name)
        except MotionError as exc:
            raise MotionError(exc.kind, exc.message.replace(str(path), name)) from None


def _make_video_worker(model_dir, video_options) -> _VideoWorker:
    return _VideoWorker(model_dir, video_options)


class QueryMotionReader:
    """MoCap, video and keypoint queries -> Motion, with model sessions made once.

    isolate_video: decode and pose videos in a child process (module doc); False runs them in
    this process (a native crash then ends it). video_timeout_s: bound on one video there."""

    def __init__(self, model_dir: str | None = None, video_options=None, *, isolate_video: bool = True,
                 video_timeout_s: float | None = None):
        self.model_dir = model_dir
        self.video_options = video_options
        self.isolate_video = isolate_video
        self.video_timeout_s = video_timeout_s
        self._estimator = None
        self._lifter = None
        self._pool = None

    @property
    def video_pool(self):
        if self._pool is None:
            import functools

            from .isolate import IsolatedPool
            from .video.models import local_model_dir

            # A model dir on a Beam filesystem is copied to the local model cache here, so the child
            # (which has no Beam filesystem registrations of its own to rely on) opens local files.
            self._pool = IsolatedPool(functools.partial(_make_video_worker, str(local_model_dir(self.model_dir)),
                                                        self.video_options),
                                      timeout_s=self.video_timeout_s, what="video decoder / pose estimator")
        return self._pool

    def _video_motion(self, data: bytes, name: str) -> Motion:
        if not self.isolate_video:
            return self.estimator.motion_from_bytes(data, name)
        import os
        import tempfile

        from .video.decode import VideoLimits

        limits = VideoLimits()
        if not is_video_name(name):
            raise MotionError("unsupported_format", f"{name}: not a video file name")
        if len(data) == 0:
            raise MotionError("empty", f"{name}: file is empty")
        if len(data) > limits.max_file_bytes:
            raise MotionError("limit_exceeded", f"{name}: file bytes = {len(data)} exceeds {limits.max_file_bytes}")
        with tempfile.TemporaryDirectory(prefix="mocap-video-") as tmp:
            path = os.path.join(tmp, "clip" + os.path.splitext(name)[1].lower())
            with open(path, "wb") as f:
                f.write(data)
            return self.video_pool.call("motion_from_file", path, name, source=name)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()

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
            return self._video_motion(data, name)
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
    """The JSON frames of a zip, read in one pass with the archive module's size, traversal and
    inflated-bytes checks. (JSON members are not motion clips by name: reading them through the
    clip-member API refused every one as "not a motion clip", so OpenPose zips never worked
    through the query job.)"""
    from .readers import archives

    out = []
    for source, member in archives.iter_members(data, name, limits, accept=lambda n: n.lower().endswith(".json")):
        if isinstance(member, MotionError):
            if member.kind == "not_a_clip":  # a non-JSON file beside the frames (README, ...)
                continue
            raise member
        out.append((source, member[0]))
    if not out:
        raise MotionError("empty", f"{name}: no JSON keypoint frames in the archive")
    return out
