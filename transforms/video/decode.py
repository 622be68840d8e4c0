"""Decode a video with OpenCV and sample it to a target frame rate (Beam-free).

Whatever OpenCV's FFmpeg backend reads (mp4/h264, avi/mjpeg, mkv, webm, animated GIF, ...).
Animated GIF: cv2.VideoCapture reads it with OpenCV 5's FFmpeg build; if it yields nothing,
``cv2.imreadanimation`` (OpenCV >= 4.11) is tried, which also gives per-frame durations.

Sampling: frames are kept on a time grid of 1 / target_fps from the first frame (nearest
earlier source frame); a source slower than the target keeps every frame at its own rate. The
returned fps is the effective sampled rate (source_fps / step when the step is integral, else
target_fps). Frames off the grid are only grabbed (FFmpeg decodes them, OpenCV does not convert
them to BGR), and so is a frame on the grid that the caller will not look at
(`VideoStream.skip_next`, used by the pose path's detection schedule): it is yielded as None.

Limits (`VideoLimits`): file bytes, sampled frames, pixels per frame, source frames read
(so a hostile stream cannot make a worker decode forever). The pixel limit is checked from the
declared size before decoding (a GIF's logical screen from its header; other containers from
OpenCV's reported frame size before the first frame is read), then on every frame; the source
frame limit from the container's declared frame count before the first read, then while reading. Only
regular files are opened (a FIFO is an io_error, not a blocking open). Failures are `MotionError`s:
  empty            zero-byte file, or no frame decodes
  parse_error      OpenCV cannot open / decode the content (garbage, unknown container)
  unsupported_format  a file name whose extension is not a video we accept (by name, bytes API)
  limit_exceeded   a limit above
  io_error         the path cannot be read
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ..motion import MotionError
from ..readers import VIDEO_EXTENSIONS, is_video_name

__all__ = ["VideoLimits", "VideoFrames", "VideoStream", "VIDEO_EXTENSIONS", "is_video_name", "iter_frames", "decode_video", "decode_video_bytes"]



@dataclass(frozen=True)
class VideoLimits:
    max_file_bytes: int = 2 * 2**30
    max_frames: int = 18_000  # sampled frames: 10 minutes at 30 fps
    max_pixels: int = 3840 * 2160  # per frame (4K UHD)
    max_source_frames: int = 200_000  # frames decoded from the source, sampled or not
    min_fps: float = 0.5
    max_fps: float = 1000.0

    def replace(self, **changes) -> "VideoLimits":
        return replace(self, **changes)


@dataclass
class VideoFrames:
    frames: list  # uint8 RGB arrays [H, W, 3]
    fps: float  # sampled rate
    source_fps: float
    width: int
    height: int
    source_frames: int  # frames decoded from the source
    times: np.ndarray  # seconds of each kept frame
    notes: tuple = ()


_SKIPPED = object()  # a frame grabbed but not decoded to pixels (VideoStream.skip_next, off-grid frames)


def _check(what, value, limit):
    if value > limit:
        raise MotionError("limit_exceeded", f"{what} = {value} exceeds the limit {limit}")


def _sanitize_fps(fps: float, limits: VideoLimits) -> tuple[float, str | None]:
    if not (fps and math.isfinite(fps)) or fps < limits.min_fps or fps > limits.max_fps:
        return 30.0, f"source fps {fps!r} not usable; assumed 30"
    return float(fps), None


def _gif_screen(head: bytes) -> tuple[int, int] | None:
    """(width, height) of a GIF's logical screen, from its 13-byte header; None if not a GIF."""
    if len(head) >= 10 and head[:6] in (b"GIF87a", b"GIF89a"):
        return int.from_bytes(head[6:8], "little"), int.from_bytes(head[8:10], "little")
    return None


def _check_declared_size(path: str, limits: VideoLimits) -> None:
    """Frame sizes a container declares in its first bytes, checked before decoding (a 62-byte
    GIF declaring a 16000 x 16000 screen made the decoder allocate gigabytes). GIF: the logical
    screen; other containers are checked from OpenCV's reported size before the first read."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise MotionError("io_error", f"{path}: {exc.strerror or exc}") from None
    screen = _gif_screen(head)
    if screen is not None:
        w, h = screen
        _check(f"pixels per frame (GIF screen {w} x {h})", w * h, limits.max_pixels)


def _capture_frames(path: str, limits: VideoLimits | None = None) -> tuple[Iterator[np.ndarray], float, str | None, float]:
    """(frames, fps, error or None, the frame count the container declares or 0)."""
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        cap.release()
        return iter(()), 0.0, "VideoCapture could not open it", 0.0
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    declared = float(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0.0)
    if limits is not None:
        # The container's declared size and length, checked before the first frame is decoded:
        # the decoder allocates frame buffers of the declared size on the first read.
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        if w * h > limits.max_pixels:
            cap.release()
            raise MotionError("limit_exceeded", f"{path}: pixels per frame = {w} x {h} = {w * h} exceeds the limit {limits.max_pixels}")
        n = float(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0.0)
        if math.isfinite(n) and n > limits.max_source_frames:
            cap.release()
            raise MotionError("limit_exceeded", f"{path}: the container declares {int(n)} frames, more than the limit of "
                                                f"{limits.max_source_frames} source frames (max_source_frames)")

    def gen():
        # send(False): the next frame is only grabbed (demuxed and decoded by FFmpeg, but not
        # converted to BGR): _SKIPPED is yielded in its place
        try:
            decode = True
            while True:
                if decode:
                    ok, frame = cap.read()
                    if not ok or frame is None:
                        break
                elif cap.grab():
                    frame = _SKIPPED
                else:
                    break
                decode = (yield frame) is not False
        finally:
            cap.release()

    return gen(), fps, None, declared


def _listed(frames):
    """A list of frames as a generator that accepts (and ignores) send(decode)."""
    for f in frames:
        yield f


def _gif_frames(path: str) -> tuple[list[np.ndarray], float] | None:
    fn = getattr(cv2, "imreadanimation", None)
    if fn is None:
        return None
    try:
        res = fn(path)
    except cv2.error:
        return None
    ok, anim = (res if isinstance(res, tuple) else (True, res))
    if not ok or anim is None or not getattr(anim, "frames", None):
        return None
    durs = [d for d in (getattr(anim, "durations", None) or []) if d and d > 0]
    fps = 1000.0 / float(np.median(durs)) if durs else 10.0
    frames = []
    for f in anim.frames:
        if f.ndim == 2:
            f = cv2.cvtColor(f, cv2.COLOR_GRAY2BGR)
        elif f.shape[2] == 4:
            f = cv2.cvtColor(f, cv2.COLOR_BGRA2BGR)
        frames.append(f)
    return frames, fps


class VideoStream:
    """A sampled video, decoded lazily (frames are not all held in memory).

    Opening reads the first frame (so errors and the metadata come at once); iterating yields
    (time_s, rgb uint8 [H, W, 3]) on the sampling grid, enforcing the limits as it goes."""

    def __init__(self, path, *, target_fps: float | None = 30.0, limits: VideoLimits | None = None):
        self.limits = limits = limits or VideoLimits()
        self.name = name = str(path)
        import stat

        try:
            st = os.stat(name)
        except OSError as exc:
            raise MotionError("io_error", f"{name}: {exc.strerror or exc}") from None
        if not stat.S_ISREG(st.st_mode):  # a FIFO would block OpenCV's open forever
            what = "a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else "not a regular file"
            raise MotionError("io_error", f"{name}: is {what}; only regular files are read")
        size = st.st_size
        if size == 0:
            raise MotionError("empty", f"{name}: file is empty")
        _check("file bytes", size, limits.max_file_bytes)
        _check_declared_size(name, limits)  # before any decoder allocates a frame
        notes = []
        frames_iter, src_fps, err, declared = _capture_frames(name, limits)
        # the container's frame count (0 when it declares none), for callers' early stops
        self.declared_frames = declared if math.isfinite(declared) and declared > 0 else 0.0
        first = next(frames_iter, None) if err is None else None
        if first is None and name.lower().endswith(".gif"):
            got = _gif_frames(name)
            if got:
                frames_iter, src_fps = _listed(got[0]), got[1]
                first = next(frames_iter, None)
                notes.append("decoded with cv2.imreadanimation")
        if first is None:
            why = err or "no frame could be decoded"
            raise MotionError(
                "parse_error",
                f"{name}: not a readable video ({why}; unknown container, unsupported codec or corrupt data)",
            )
        src_fps, note = _sanitize_fps(src_fps, limits)
        if note:
            notes.append(note)
        self.height, self.width = (int(v) for v in first.shape[:2])
        _check("pixels per frame", self.height * self.width, limits.max_pixels)
        if target_fps is None or target_fps <= 0 or src_fps <= target_fps * 1.01:
            step, out_fps = 1.0, src_fps
        else:
            step = src_fps / float(target_fps)
            r = round(step)
            if abs(step - r) < 0.02:  # 60 -> 30; 29.97 stays 29.97
                step, out_fps = float(r), src_fps / r
            else:
                out_fps = float(target_fps)
        if step != 1.0:
            notes.append(f"sampled {src_fps:g} fps -> {out_fps:g} fps")
        self.source_fps, self.fps, self.step = float(src_fps), float(out_fps), step
        self.notes = notes
        self.source_frames = 0
        self._first, self._rest = first, frames_iter
        self._skip = False

    def skip_next(self) -> None:
        """The next frame on the sampling grid is yielded as (time_s, None): grabbed, not converted
        (a caller that will not look at it saves the colour conversions)."""
        self._skip = True

    def __iter__(self):
        if self._first is None:
            raise RuntimeError("a VideoStream can be iterated once")
        frame, self._first = self._first, None
        lim, h, w = self.limits, self.height, self.width
        next_t, i, kept = 0.0, 0, 0
        while frame is not None:
            _check("source frames", i + 1, lim.max_source_frames)
            skipped = frame is _SKIPPED
            if not skipped and frame.shape[:2] != (h, w):
                raise MotionError("parse_error", f"{self.name}: frame {i} changes size {frame.shape[:2]} != {(h, w)}")
            if i + 1e-6 >= next_t:
                kept += 1
                _check("frames", kept, lim.max_frames)
                if skipped:
                    yield i / self.source_fps, None
                else:
                    if frame.ndim == 2:
                        frame = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
                    yield i / self.source_fps, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                next_t += self.step
            i += 1
            self.source_frames = i
            # a frame off the sampling grid is only grabbed; one on it too when skip_next() asked
            on_grid = i + 1e-6 >= next_t
            decode = on_grid and not self._skip
            if on_grid:
                self._skip = False
            try:
                frame = self._rest.send(decode)
            except StopIteration:
                frame = None


def iter_frames(path, *, target_fps: float | None = 30.0, limits: VideoLimits | None = None):
    """Yield (time_s, rgb_frame) on the sampling grid."""
    yield from VideoStream(path, target_fps=target_fps, limits=limits)


def decode_video(path, *, target_fps: float | None = 30.0, limits: VideoLimits | None = None) -> VideoFrames:
    """Decode and sample a whole local video file into memory; frames are RGB uint8."""
    vs = VideoStream(path, target_fps=target_fps, limits=limits)
    times, frames = [], []
    for t, f in vs:
        times.append(t)
        frames.append(f)
    if not frames:
        raise MotionError("empty", f"{vs.name}: no frames")
    return VideoFrames(frames, vs.fps, vs.source_fps, vs.width, vs.height, vs.source_frames, np.asarray(times), tuple(vs.notes))


def decode_video_bytes(data: bytes, name: str, *, target_fps: float | None = 30.0, limits: VideoLimits | None = None) -> VideoFrames:
    """OpenCV decodes files only: the bytes go to a temp file inside a TemporaryDirectory."""
    limits = limits or VideoLimits()
    if not is_video_name(name):
        raise MotionError("unsupported_format", f"{name}: not a video file name ({', '.join(VIDEO_EXTENSIONS)})")
    if len(data) == 0:
        raise MotionError("empty", f"{name}: file is empty")
    _check("file bytes", len(data), limits.max_file_bytes)
    suffix = os.path.splitext(name)[1].lower()
    with tempfile.TemporaryDirectory(prefix="mocap-video-") as tmp:
        p = Path(tmp) / f"clip{suffix}"
        p.write_bytes(data)
        try:
            return decode_video(p, target_fps=target_fps, limits=limits)
        except MotionError as exc:
            raise MotionError(exc.kind, exc.message.replace(str(p), name)) from None
