"""BVH (Biovision Hierarchy) reader: header parse, fast numeric motion block, vectorised FK.

Choices (each documented where it is made):
  * End Sites become joints named "<parent>_End" (their parent's bone tip: the head top, the
    toe and finger tips carry shape the retrieval signature uses). Option "bvh_end_sites":
    False drops them.
  * Position channels REPLACE the matching OFFSET component for that joint (as bvhio and most
    exporters do: Bandai files put position channels on every joint that repeat the offset;
    adding them would double every bone). Components without a channel keep the offset.
  * Rotation channels compose intrinsically in the listed order: "Zrotation Xrotation
    Yrotation" is Rz @ Rx @ Ry, whatever the joint (3- or 6-channel, root or not).
  * Several ROOT blocks are combined into one forest (each root gets parent -1; channels are
    consumed in declaration order); Motion.root is the first root, and a note says so.
  * Units: BVH declares none. Option "bvh_units" ("auto" | "m" | "cm" | "mm" | "inch" | "cmu")
    picks the factor to metres; "auto" is the rule in `infer_unit` below.
"""

from __future__ import annotations

import io
import math
import re
import warnings

import numpy as np

from .._kernels import bvh_forward_kinematics, parse_decimals
from .._kernels import enabled as _compiled
from ..motion import Motion, MotionError
from .base import ReadContext
from .formats import UNIT_SCALES as LENGTH_UNITS
from .kinematics import euler_matrices, forward_kinematics

__all__ = ["read_bvh", "parse_bvh", "infer_unit", "UNIT_SCALES", "TARGET_HEIGHT_M"]

# Metres per file unit. "cmu" is the Acclaim unit of the CMU ASF files (length 0.45 means
# 1 file unit = 1/0.45 inch), which the cgspeed BVH conversion of CMU keeps.
# The candidates of "auto" and the names the option takes (lengths from formats.UNIT_SCALES).
UNIT_SCALES = {**{u: LENGTH_UNITS[u] for u in ("m", "cm", "mm", "inch")}, "cmu": 0.0254 / 0.45}
TARGET_HEIGHT_M = 1.7  # a typical adult; the unit whose implied height is closest (log-ratio) wins

_MOTION_RE = re.compile(rb"\bMOTION\b")
_FRAMES_RE = re.compile(rb"\s*Frames\s*:\s*(\S+)\s+Frame\s+Time\s*:\s*(\S+)[^\S\n]*\r?\n?")
_CHANNELS = {
    "xposition": ("p", 0),
    "yposition": ("p", 1),
    "zposition": ("p", 2),
    "xrotation": ("r", "x"),
    "yrotation": ("r", "y"),
    "zrotation": ("r", "z"),
}


class _Joint:
    __slots__ = ("name", "parent", "offset", "channels", "is_end")

    def __init__(self, name: str, parent: int, is_end: bool = False):
        self.name = name
        self.parent = parent
        self.offset = (0.0, 0.0, 0.0)
        self.channels: list[str] = []
        self.is_end = is_end


def _parse_hierarchy(header: str, ctx: ReadContext) -> tuple[list[_Joint], int]:
    """Joints (in declaration order: parents before children) and the number of ROOT blocks."""
    tokens = header.split()
    n = len(tokens)
    if n == 0 or tokens[0].upper() != "HIERARCHY":
        raise MotionError("parse_error", f"{ctx.name}: not a BVH file (no HIERARCHY at the start)")
    joints: list[_Joint] = []
    stack: list[int] = []  # indices of the joints whose braces are open
    pending: int | None = None  # a joint declared but whose "{" has not come yet
    roots = 0
    real_joints = 0
    i = 1

    def need(k: int) -> None:
        if i + k > n:
            raise MotionError("truncated", f"{ctx.name}: hierarchy ends inside a joint definition")

    while i < n:
        tok = tokens[i]
        key = tok.upper()
        if key in ("ROOT", "JOINT"):
            need(2)
            if key == "ROOT" and stack:
                raise MotionError("parse_error", f"{ctx.name}: ROOT inside another joint")
            if key == "JOINT" and not stack:
                raise MotionError("parse_error", f"{ctx.name}: JOINT outside any ROOT")
            parent = stack[-1] if stack else -1
            roots += key == "ROOT"
            joints.append(_Joint(tokens[i + 1], parent))
            real_joints += 1
            ctx.limits.check_joints(len(joints))  # checked as joints appear: no huge lists first
            pending = len(joints) - 1
            i += 2
        elif key == "END":
            need(2)
            if not stack:
                raise MotionError("parse_error", f"{ctx.name}: End Site outside any joint")
            parent = stack[-1]
            joints.append(_Joint(f"{joints[parent].name}_End", parent, is_end=True))
            ctx.limits.check_joints(len(joints))
            pending = len(joints) - 1
            i += 2  # "End Site"
        elif tok == "{":
            if pending is None:
                raise MotionError("parse_error", f"{ctx.name}: unexpected '{{'")
            stack.append(pending)
            pending = None
            i += 1
        elif tok == "}":
            if not stack:
                raise MotionError("parse_error", f"{ctx.name}: unbalanced '}}'")
            stack.pop()
            i += 1
        elif key == "OFFSET":
            need(4)
            if not stack:
                raise MotionError("parse_error", f"{ctx.name}: OFFSET outside a joint")
            try:
                off = tuple(float(v) for v in tokens[i + 1 : i + 4])
            except ValueError:
                raise MotionError("parse_error", f"{ctx.name}: bad OFFSET {tokens[i + 1:i + 4]}") from None
            if not all(math.isfinite(v) for v in off):
                raise MotionError("parse_error", f"{ctx.name}: non-finite OFFSET in {joints[stack[-1]].name}")
            joints[stack[-1]].offset = off
            i += 4
        elif key == "CHANNELS":
            need(2)
            if not stack:
                raise MotionError("parse_error", f"{ctx.name}: CHANNELS outside a joint")
            try:
                count = int(tokens[i + 1])
            except ValueError:
                raise MotionError("parse_error", f"{ctx.name}: bad channel count {tokens[i + 1]!r}") from None
            if count < 0 or count > 6:
                raise MotionError("parse_error", f"{ctx.name}: {count} channels on one joint (0..6 allowed)")
            need(2 + count)
            names = [c.lower() for c in tokens[i + 2 : i + 2 + count]]
            bad = [c for c in names if c not in _CHANNELS]
            if bad:
                raise MotionError("parse_error", f"{ctx.name}: unknown channel {bad[0]!r}")
            if len(set(names)) != len(names):
                raise MotionError("parse_error", f"{ctx.name}: repeated channel in {joints[stack[-1]].name}")
            joint = joints[stack[-1]]
            if joint.is_end:
                raise MotionError("parse_error", f"{ctx.name}: CHANNELS inside an End Site")
            joint.channels = names
            i += 2 + count
        else:
            raise MotionError("parse_error", f"{ctx.name}: unexpected token {tok[:40]!r} in the hierarchy")
    if stack or pending is not None:
        raise MotionError("truncated", f"{ctx.name}: hierarchy ends with unclosed braces")
    if real_joints == 0:
        raise MotionError("empty", f"{ctx.name}: no joints in the hierarchy")
    return joints, roots


_FK_FRAMES = 4096  # frames per forward-kinematics block
_VALUE_CHUNK = 4 << 20  # bytes of the motion block parsed at a time
_WS = re.compile(rb"\s")
_NON_WS = re.compile(rb"\S")


def _parse_values(data: bytes, start: int, frames: int, channels: int, ctx: ReadContext) -> tuple[np.ndarray, list[str]]:
    """The motion block (``data[start:]``) as [frames, channels] float64.

    Streamed: the block is parsed in C (np.fromstring, whitespace-separated tokens, so wrapped
    or ragged lines are fine) in ~4 MB pieces cut at whitespace, straight into the result
    array, so memory is the file plus frames x channels x 8 bytes (no token lists, no copy of
    the block). Values after the declared frames are ignored with a note."""
    notes: list[str] = []
    expected = frames * channels
    if channels == 0:
        return np.zeros((frames, 0)), notes
    size = len(data) - start
    # Every value takes at least one character and one separator: cheap truncation check
    # before any allocation proportional to the declared frame count.
    if size < 2 * expected - 1:
        raise MotionError("truncated", f"{ctx.name}: motion block too short for {frames} frames x {channels} channels")
    flat = np.empty(expected, dtype=np.float64)
    view = memoryview(data)
    n, pos, end_all = 0, start, len(data)
    trailing = False
    while pos < end_all and n < expected:
        end = min(pos + _VALUE_CHUNK, end_all)
        if end < end_all:  # cut after a line end (loadtxt needs whole lines), else at whitespace; never in a token
            nl = data.find(b"\n", end, end + _VALUE_CHUNK)
            if nl >= 0:
                end = nl + 1
            else:
                m = _WS.search(data, end)
                end = m.start() if m else end_all
        chunk = bytes(view[pos:end])
        pos = end
        if chunk.isspace():
            continue
        need = expected - n
        vals = _parse_chunk(chunk, need, ctx)
        if vals.size > need:
            trailing = True
        take = min(vals.size, need)
        flat[n : n + take] = vals[:take]
        n += take
    if n < expected:
        raise MotionError("truncated", f"{ctx.name}: motion block has {n} values, header promises {expected}")
    if trailing or _NON_WS.search(data, pos):
        notes.append(f"ignored what follows the declared {frames} frames")
    if not np.isfinite(flat).all():
        raise MotionError("parse_error", f"{ctx.name}: NaN or infinite channel values")
    return flat.reshape(frames, channels), notes


def _parse_chunk(chunk: bytes, need: int, ctx: ReadContext) -> np.ndarray:
    """The numbers of one piece of the motion block, in token order: np.loadtxt when its lines
    are even (fastest), else np.fromstring (any whitespace layout), else token by token (garbage
    after the last declared value is allowed; garbage before it is a parse_error). With the
    compiled kernels, plain decimals are read first by _kernels.parse_decimals (the same
    correctly rounded values, ~1.6x faster than loadtxt); anything else takes this path."""
    if _compiled():
        vals = parse_decimals(chunk)
        if vals is not None:
            return vals
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return np.loadtxt(io.BytesIO(chunk), dtype=np.float64, ndmin=2, comments=None).reshape(-1)
    except ValueError:
        pass
    try:
        return np.fromstring(chunk, dtype=np.float64, sep=" ")
    except ValueError:
        pass
    tokens = chunk.split(None, need)
    try:
        vals = np.array(tokens[:need], dtype=np.float64)
    except ValueError:
        bad = next((t for t in tokens[:need] if not _is_number(t)), b"?")
        raise MotionError("parse_error", f"{ctx.name}: non-numeric value {bad[:20]!r} in the motion block") from None
    if len(tokens) > need:  # something (ignored) follows the last declared value
        vals = np.append(vals, np.nan)
    return vals


def _is_number(token: bytes) -> bool:
    try:
        float(token)
        return True
    except ValueError:
        return False


def parse_bvh(data: bytes, ctx: ReadContext):
    """Header + motion block. Returns (joints, roots, fps, values[F, C], notes) in file units."""
    m = _MOTION_RE.search(data)
    if m is None:
        if data.lstrip()[:9].upper() == b"HIERARCHY":
            raise MotionError("truncated", f"{ctx.name}: no MOTION section")
        raise MotionError("parse_error", f"{ctx.name}: not a BVH file (no HIERARCHY/MOTION)")
    try:
        header = data[: m.start()].decode("utf-8")
    except UnicodeDecodeError:
        header = data[: m.start()].decode("latin-1")  # joint names in legacy encodings
    joints, roots = _parse_hierarchy(header, ctx)
    fm = _FRAMES_RE.match(data, m.end())
    if fm is None:
        raise MotionError("truncated" if len(data) - m.end() < 40 else "parse_error",
                          f"{ctx.name}: MOTION without 'Frames:' and 'Frame Time:'")
    try:
        frames = int(fm.group(1))
        frame_time = float(fm.group(2))
    except ValueError:
        raise MotionError("parse_error", f"{ctx.name}: bad Frames / Frame Time values") from None
    if frames < 0:
        raise MotionError("parse_error", f"{ctx.name}: negative frame count")
    ctx.limits.check_frames(frames)  # before anything is allocated for the frames
    if frames == 0:
        raise MotionError("empty", f"{ctx.name}: 0 frames")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise MotionError("parse_error", f"{ctx.name}: Frame Time must be positive, got {frame_time}")
    ctx.limits.check_fps(1.0 / frame_time, f"{ctx.name}: Frame Time {frame_time:g} s")
    channels = sum(len(j.channels) for j in joints)
    ctx.limits.check_pair_frames(len(joints), frames)  # the signature's cost, known from the header
    values, notes = _parse_values(data, fm.end(), frames, channels, ctx)
    return joints, roots, 1.0 / frame_time, values, notes


def _channel_layout(joints: list[_Joint]):
    """The motion block's columns per joint: ([{axis: column}] of the position channels,
    {rotation order: [(joint, [columns])]} of the rotation channels)."""
    positions: list[dict[int, int]] = []
    groups: dict[str, list[tuple[int, list[int]]]] = {}
    col = 0
    for index, j in enumerate(joints):
        rot_axes, rot_cols, pos = "", [], {}
        for name in j.channels:
            kind, what = _CHANNELS[name]
            if kind == "r":
                rot_axes += what
                rot_cols.append(col)
            else:
                pos[what] = col
            col += 1
        if rot_axes:
            groups.setdefault(rot_axes, []).append((index, rot_cols))
        positions.append(pos)
    return positions, groups


def _local_transforms(joints: list[_Joint], values: np.ndarray):
    """Per joint: local rotation [3,3,F] (None without rotation channels) and offset ([3] or [F,3])."""
    frames = values.shape[0]
    rotations: list = [None] * len(joints)
    offsets: list = []
    positions, groups = _channel_layout(joints)  # rotation order -> (joint, columns)
    for j, pos in zip(joints, positions):
        if pos:
            off = np.empty((frames, 3))
            off[:] = j.offset
            for axis, c in pos.items():
                off[:, axis] = values[:, c]  # replaces the OFFSET component (see module doc)
            offsets.append(off)
        else:
            offsets.append(np.asarray(j.offset, dtype=np.float64))
    # One vectorised Euler evaluation per distinct channel order (usually one for the file).
    for axes, members in groups.items():
        cols = np.array([c for _, c in members])  # [Jg, k]
        angles = np.radians(values[:, cols])  # [F, Jg, k]
        mats = euler_matrices(angles.transpose(1, 0, 2).reshape(-1, len(axes)), axes)
        mats = mats.reshape(3, 3, len(members), frames)
        for g, (index, _) in enumerate(members):
            rotations[index] = mats[:, :, g]
    return rotations, offsets


def _fk_compiled(joints: list[_Joint], values: np.ndarray) -> np.ndarray:
    """World positions [F, J, 3] in file units, as _local_transforms + forward_kinematics give
    them, bit for bit: the angles' cos / sin are computed by numpy exactly as axis_rotations
    does (same arrays, same layout), the 3x3 products and sums in the compiled kernel in
    np.einsum's order (checked against the numpy path in tests/test_kernels.py). Frame by frame:
    no [3, 3, F] stacks."""
    frames = values.shape[0]
    J = len(joints)
    pos_cols = np.full((J, 3), -1, dtype=np.int64)
    offsets = np.array([j.offset for j in joints], dtype=np.float64).reshape(J, 3)
    rot_slot = np.full(J, -1, dtype=np.int64)
    positions, groups = _channel_layout(joints)
    for index, pos in enumerate(positions):
        for axis, c in pos.items():
            pos_cols[index, axis] = c
    n_rot = sum(len(m) for m in groups.values())
    cos = np.empty((n_rot, 3, frames))
    sin = np.empty((n_rot, 3, frames))
    n_axes = np.zeros(n_rot, dtype=np.int64)
    codes = np.zeros((n_rot, 3), dtype=np.int64)
    slot = 0
    for axes, members in groups.items():
        cols = np.array([c for _, c in members])
        angles = np.radians(values[:, cols]).transpose(1, 0, 2).reshape(-1, len(axes))  # as _local_transforms
        for k, axis in enumerate(axes):
            a = np.asarray(angles[:, k], dtype=np.float64).reshape(-1)  # as axis_rotations
            cos[slot:slot + len(members), k] = np.cos(a).reshape(len(members), frames)
            sin[slot:slot + len(members), k] = np.sin(a).reshape(len(members), frames)
        for g, (index, _) in enumerate(members):
            rot_slot[index] = slot + g
            n_axes[slot + g] = len(axes)
            codes[slot + g, : len(axes)] = ["xyz".index(x) for x in axes]
        slot += len(members)
    return bvh_forward_kinematics(values, [j.parent for j in joints], offsets, pos_cols, rot_slot, n_axes,
                                           codes, cos, sin)


def infer_unit(rest_positions: np.ndarray, frame_positions: np.ndarray | None = None) -> tuple[str, float, float]:
    """The "auto" unit rule. Returns (unit, height in file units, implied height in metres).

    Height in file units = the vertical (y) extent of the rest pose (all rotations zero), unless
    that pose is not upright (its y extent smaller than its x or z extent, as in Bandai files whose
    bones run along local x and only the rotations stand the figure up): then the 95th percentile
    over frames of the per-frame y extent of the animated skeleton (a crouch or a fall in some
    frames does not pull it down; arms above the head push it up by ~25 % at most).
    The unit among UNIT_SCALES whose implied height is closest to TARGET_HEIGHT_M in |log ratio|
    wins. The candidates are >= 2.2x apart, so a figure from ~1.1 m to ~2.5 m tall maps right.
    """
    ext = rest_positions.max(axis=0) - rest_positions.min(axis=0)
    height = float(ext[1])
    if (height < ext[0] or height < ext[2]) and frame_positions is not None and len(frame_positions):
        y = frame_positions[..., 1]
        height = float(np.percentile(y.max(axis=1) - y.min(axis=1), 95))
    if not (height > 0 and math.isfinite(height)):
        return "m", height, height
    unit = min(UNIT_SCALES, key=lambda u: abs(math.log(height * UNIT_SCALES[u] / TARGET_HEIGHT_M)))
    return unit, height, height * UNIT_SCALES[unit]


def read_bvh(data: bytes, ctx: ReadContext) -> Motion:
    """Parse a BVH clip into world-frame joint positions in metres (see the module doc)."""
    joints, roots, fps, values, notes = parse_bvh(data, ctx)
    parents = [j.parent for j in joints]
    # FK in blocks of frames: the per-joint rotation stacks (9 doubles per joint and frame, and
    # as many again for the world rotations) exist for one block at a time.
    frames = values.shape[0]
    positions = np.empty((frames, len(joints), 3), dtype=np.float64)  # file units
    with np.errstate(over="ignore", invalid="ignore"):  # overflow (1e308 offsets) is reported by Limits.check_motion
        for a in range(0, frames, _FK_FRAMES):
            block = values[a : a + _FK_FRAMES]
            if len(block) > 1 and _compiled():
                # compiled, the same numbers (einsum sums a 1-frame block in another order)
                positions[a : a + len(block)] = _fk_compiled(joints, block)
                continue
            rotations, offsets = _local_transforms(joints, block)
            positions[a : a + len(block)] = forward_kinematics(parents, rotations, offsets, frames=len(block))

    unit_opt = str(ctx.options.get("bvh_units", "auto")).lower()
    if unit_opt == "auto":
        with np.errstate(over="ignore", invalid="ignore"):
            rest = forward_kinematics([j.parent for j in joints], [None] * len(joints),
                                      [np.asarray(j.offset, dtype=np.float64) for j in joints], frames=1)[0]
            unit, height, implied = infer_unit(rest, positions)
        notes.append(
            f"units: auto -> {unit} (figure {height:.4g} file units tall; {unit} makes it {implied:.2f} m, "
            f"the candidate closest to {TARGET_HEIGHT_M} m by log ratio among {'/'.join(UNIT_SCALES)})"
        )
    elif unit_opt in UNIT_SCALES:
        unit = unit_opt
        notes.append(f"units: {unit} (bvh_units option)")
    else:
        raise MotionError("parse_error", f"{ctx.name}: unknown bvh_units option {unit_opt!r}")
    keep_end = bool(ctx.options.get("bvh_end_sites", True))
    if not keep_end:
        keep = np.array([not j.is_end for j in joints])
        remap = np.cumsum(keep) - 1
        positions = positions[:, keep]
        parents = [int(remap[p]) if p >= 0 else -1 for p, k in zip(parents, keep) if k]
        joints = [j for j in joints if not j.is_end]
    else:
        notes.append("End Sites are joints named '<parent>_End'")

    scale = UNIT_SCALES[unit]
    if roots > 1:
        notes.append(f"{roots} ROOT hierarchies combined into one forest; root = the first")
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is reported by Limits.check_motion
        positions *= scale
        positions = positions.astype(np.float32)
    return Motion(
        positions=positions,
        fps=float(fps),
        joint_names=tuple(j.name for j in joints),
        root=0,
        parents=tuple(parents),
        source=ctx.name,
        format="bvh",
        up_axis="y",
        unit_scale=scale,
        notes=tuple(notes),
    )
