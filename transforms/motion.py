"""The `Motion` type every reader returns, the reader limits, and the error type.

Beam-free: numpy only. Everything downstream of a `Motion` (signatures, distances)
is shared by MoCap files, videos and 2D keypoint queries.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Motion", "Limits", "MotionError", "ERROR_KINDS", "DEPTH_SMOOTHED_NOTE"]

# The note a video motion carries when the video path smoothed its depth axis (a person seen
# small: estimator.smooth_depth); queries read it back from their row (query.depth_smoothed).
DEPTH_SMOOTHED_NOTE = "depth axis smoothed"

# Error kinds, so that error rows can be counted and filtered. Keep in sync with the README.
ERROR_KINDS = (
    "unsupported_format",  # no reader for this file name
    "not_a_clip",  # a file matched by the input glob that holds no clip (an ASF skeleton, a CSV, ...)
    "empty",  # zero bytes, or no frames / joints in it
    "truncated",  # the file ends before its own header says it should
    "parse_error",  # the content does not follow the format
    "limit_exceeded",  # file size, frames, joints, members or decompressed bytes over a Limits field
    "unsafe_archive",  # path traversal, absolute member names, links, zip bombs
    "missing_sibling",  # e.g. an AMC file without its ASF skeleton
    "no_motion",  # nothing moves (the signature's L == 0), or too few frames
    "io_error",  # the file could not be opened or read (also: not a regular file, e.g. a FIFO or a folder)
    "crashed",  # native code (video decoder, HOG, pose model) crashed on it, in an isolated child process
    "internal_error",  # a bug: an exception the reader did not anticipate
)


class MotionError(Exception):
    """A clip could not be turned into a motion or a signature; `kind` is one of ERROR_KINDS."""

    def __init__(self, kind: str, message: str):
        if kind not in ERROR_KINDS:
            raise ValueError(f"unknown error kind {kind!r}")
        super().__init__(message)
        self.kind = kind
        self.message = message

    def __reduce__(self):  # picklable across Beam workers
        return (MotionError, (self.kind, self.message))


@dataclass(frozen=True)
class Limits:
    """Explicit limits on untrusted input; every reader enforces them.

    Defaults are generous for real MoCap (the largest shared file is ~4 MB, ~20k frames)
    and small enough that a hostile header cannot make a worker allocate gigabytes.
    """

    max_file_bytes: int = 256 * 2**20  # one motion file, or one archive member, as stored
    max_frames: int = 200_000  # ~28 minutes at 120 fps
    max_joints: int = 512  # joints or markers
    max_archive_members: int = 20_000
    max_decompressed_bytes: int = 2 * 2**30  # sum over an archive's members
    max_compression_ratio: float = 200.0  # per member; a zip bomb is far above this
    # Total bytes inflated from ONE archive (members, siblings): bounded by what a worker can
    # hold, whatever the per-member ratio (2,047 members of 1 MiB zeros each pass the ratio floor).
    max_inflated_bytes: int = 256 * 2**20
    # Signature work: joint pairs x frames (the paper signature is O(J^2 F)): 512 joints x 2,000
    # frames = 2.6e8 took ~58 s (issue 8); bench/hostile_input.py measured 1.85M pair-frames/s
    # on the busy 2-core machine. The largest shared clip is 5.6e6.
    max_pair_frames: int = 100_000_000
    max_coordinate_m: float = 1e5  # |coordinate| in metres; far past any capture volume, below float overflow
    min_fps: float = 0.01  # a frame every 100 s
    max_fps: float = 100_000.0

    def check(self, what: str, value: int | float, limit: int | float) -> None:
        if value > limit:
            raise MotionError("limit_exceeded", f"{what} = {value} exceeds the limit {limit}")

    def check_frames(self, frames: int) -> None:
        self.check("frames", frames, self.max_frames)

    def check_joints(self, joints: int) -> None:
        self.check("joints", joints, self.max_joints)

    def check_bytes(self, nbytes: int) -> None:
        self.check("file bytes", nbytes, self.max_file_bytes)

    def check_pair_frames(self, joints: int, frames: int) -> None:
        pairs = joints * (joints - 1) // 2
        if pairs * frames > self.max_pair_frames:
            raise MotionError(
                "limit_exceeded",
                f"signature work = {pairs} joint pairs x {frames} frames = {pairs * frames} exceeds the limit "
                f"{self.max_pair_frames} (max_pair_frames; fewer joints or frames, or raise the limit)",
            )

    def check_fps(self, fps: float, what: str = "fps") -> None:
        if not (self.min_fps <= fps <= self.max_fps):  # also False for NaN
            raise MotionError(
                "limit_exceeded", f"{what}: frame rate {fps:g} fps is outside [{self.min_fps:g}, {self.max_fps:g}] (min_fps, max_fps)"
            )

    def check_motion(self, motion: "Motion") -> None:
        """What every reader's output must satisfy (frame rate, coordinates, signature work)."""
        name = motion.source or "<motion>"
        self.check_frames(motion.frame_count)
        self.check_joints(motion.joint_count)
        self.check_fps(motion.fps, name)
        pos = motion.positions
        if pos.size:
            with np.errstate(invalid="ignore"):
                big = float(np.nanmax(np.abs(pos))) if not np.isnan(pos).all() else 0.0
            if not np.isfinite(big):
                raise MotionError("parse_error", f"{name}: coordinates overflow to infinity (offsets or positions too large for float32)")
            if big > self.max_coordinate_m:
                raise MotionError(
                    "limit_exceeded",
                    f"{name}: a coordinate is {big:.3g} m, beyond max_coordinate_m = {self.max_coordinate_m:g} "
                    "(huge offsets or positions, or wrong units)",
                )
        self.check_pair_frames(motion.joint_count, motion.frame_count)

    def replace(self, **changes) -> "Limits":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Motion:
    """A skeleton or marker animation.

    positions: float32 [F, J, 3], metres, in the file's own world frame (NaN = missing sample;
      readers interpolate short gaps and drop mostly-missing markers, see `notes`).
    fps: frames per second.
    joint_names: J names (markers keep their labels; unnamed points get "p0", "p1", ...).
    root: index of the root joint for skeleton formats, None where no hierarchy exists.
    parents: parent index per joint (-1 for the root) when the format has a hierarchy.
    source: the path the clip came from; archive members are "<archive>/<member>".
    format: reader name ("bvh", "amc", "c3d", "trc", "npy", "npz", "deepmimic", "video", ...).
    up_axis: the vertical axis of the file's world frame ("y" or "z").
    unit_scale: the factor that turned file units into metres.
    notes: what the reader did that a user should know (unit rule, dropped markers, ...).
    """

    positions: np.ndarray
    fps: float
    joint_names: tuple[str, ...]
    root: int | None = None
    parents: tuple[int, ...] | None = None
    source: str = ""
    format: str = ""
    up_axis: str = "y"
    unit_scale: float = 1.0
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self):
        pos = np.asarray(self.positions)
        if pos.ndim != 3 or pos.shape[2] != 3:
            raise ValueError(f"positions must be [F, J, 3], got {pos.shape}")
        if pos.dtype != np.float32:
            pos = pos.astype(np.float32)
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "joint_names", tuple(str(n) for n in self.joint_names))
        if len(self.joint_names) != pos.shape[1]:
            raise ValueError(f"{len(self.joint_names)} joint names for {pos.shape[1]} joints")
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.root is not None and not (0 <= self.root < pos.shape[1]):
            raise ValueError(f"root index {self.root} out of range")
        if self.parents is not None:
            object.__setattr__(self, "parents", tuple(int(p) for p in self.parents))
            if len(self.parents) != pos.shape[1]:
                raise ValueError("parents must have one entry per joint")
        object.__setattr__(self, "notes", tuple(self.notes))

    @property
    def frame_count(self) -> int:
        return int(self.positions.shape[0])

    @property
    def joint_count(self) -> int:
        return int(self.positions.shape[1])

    @property
    def duration_s(self) -> float:
        return self.frame_count / float(self.fps)

    def replace(self, **changes) -> "Motion":
        return dataclasses.replace(self, **changes)

    def __repr__(self) -> str:
        return (
            f"Motion({self.source or '<memory>'}, format={self.format}, frames={self.frame_count}, "
            f"joints={self.joint_count}, fps={self.fps:g})"
        )
