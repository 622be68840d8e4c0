"""DeepMimic humanoid3d motion reader (JSON `.txt` with "Frames").

Each frame row: [duration, root position (3), root rotation quaternion (w, x, y, z), then per
joint in the DeepMimic order below: a quaternion (w, x, y, z) for a spherical joint, one angle
(radians, about the urdf joint axis) for a revolute joint]. 44 numbers for humanoid3d.

Choices (each documented where it is made):
  * Skeleton: `humanoid.urdf` beside the clip (ctx.sibling) when present, else the built-in
    layout `BUILTIN_HUMANOID`, whose constants were read off pybullet's humanoid.urdf.
  * Scale: pybullet's humanoid.urdf is DeepMimic's humanoid at 4x (pybullet loads it with
    globalScaling=0.25), while the motion's root translation is in metres. Option
    "deepmimic_urdf_scale" sets the factor; "auto" (default) takes 0.25 when the urdf's leg
    (hip-knee-ankle offsets) is longer than 2 units, which no human leg in metres is, else 1.
  * Points: the root link origin, every urdf joint of the humanoid (wrists are fixed joints) and
    "head": the centre of the neck link's collision sphere (0.7 urdf units above the neck joint),
    so that the head top is represented as in BVH/ASF skeletons.
  * fps = 1 / median duration of all frames but the last (DeepMimic writes 0 for the last one);
    a note says when durations vary by more than 1 %.
  * Units metres, up axis y (DeepMimic's convention).
"""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np

from ..motion import Motion, MotionError
from .base import ReadContext
from .kinematics import euler_matrices, forward_kinematics, quaternion_matrices

__all__ = ["read_deepmimic", "MOTION_JOINTS", "BUILTIN_HUMANOID", "load_urdf_skeleton"]

# Joint order of the humanoid3d motion rows (after duration, root position and root rotation).
MOTION_JOINTS = (
    "chest", "neck",
    "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
    "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow",
)
HEAD_OFFSET_URDF = (0.0, 0.7, 0.0)  # neck link's collision sphere centre, urdf units

# (name, parent, type, offset in urdf units, revolute axis); from pybullet's humanoid.urdf
# (joint <origin xyz>, all rpy zero). Units: urdf (x 0.25 = metres, see the module doc).
BUILTIN_HUMANOID = (
    ("chest", "root", "spherical", (0.0, 0.944604, 0.0), None),
    ("neck", "chest", "spherical", (0.0, 0.895576, 0.0), None),
    ("right_hip", "root", "spherical", (0.0, 0.0, 0.339548), None),
    ("right_knee", "right_hip", "revolute", (0.0, -1.686184, 0.0), (0.0, 0.0, 1.0)),
    ("right_ankle", "right_knee", "spherical", (0.0, -1.63948, 0.0), None),
    ("right_shoulder", "chest", "spherical", (-0.0962, 0.974, 0.73244), None),
    ("right_elbow", "right_shoulder", "revolute", (0.0, -1.099152, 0.0), (0.0, 0.0, 1.0)),
    ("right_wrist", "right_elbow", "fixed", (0.0, -1.035788, 0.0), None),
    ("left_hip", "root", "spherical", (0.0, 0.0, -0.339548), None),
    ("left_knee", "left_hip", "revolute", (0.0, -1.686184, 0.0), (0.0, 0.0, 1.0)),
    ("left_ankle", "left_knee", "spherical", (0.0, -1.63948, 0.0), None),
    ("left_shoulder", "chest", "spherical", (-0.0962, 0.974, -0.73244), None),
    ("left_elbow", "left_shoulder", "revolute", (0.0, -1.099152, 0.0), (0.0, 0.0, 1.0)),
    ("left_wrist", "left_elbow", "fixed", (0.0, -1.035788, 0.0), None),
)
_DOF = {"spherical": 4, "revolute": 1, "continuous": 1, "fixed": 0}


class _UrdfJoint:
    __slots__ = ("name", "parent", "type", "offset", "rpy", "axis")

    def __init__(self, name, parent, jtype, offset, rpy=(0.0, 0.0, 0.0), axis=None):
        self.name, self.parent, self.type = name, parent, jtype
        self.offset = np.asarray(offset, dtype=np.float64)
        self.rpy = np.asarray(rpy, dtype=np.float64)
        self.axis = None if axis is None else np.asarray(axis, dtype=np.float64)


def _vec(text: str | None, name: str, default=(0.0, 0.0, 0.0)) -> tuple[float, ...]:
    if text is None:
        return default
    try:
        v = tuple(float(t) for t in text.split())
    except ValueError:
        raise MotionError("parse_error", f"{name}: bad urdf vector {text[:40]!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise MotionError("parse_error", f"{name}: bad urdf vector {text[:40]!r}")
    return v


def load_urdf_skeleton(data: bytes, name: str = "humanoid.urdf") -> tuple[list[_UrdfJoint], tuple[float, ...]]:
    """Joints (name -> parent link name, type, origin) and the head offset from a urdf.

    Joint names are taken to equal their child link names, as in DeepMimic's humanoid."""
    try:
        # pybullet's copy ends with a NUL byte, which expat rejects.
        root = ET.fromstring(data.rstrip(b"\0 \t\r\n"))
    except ET.ParseError as exc:
        raise MotionError("parse_error", f"{name}: not a urdf ({exc})") from None
    joints = []
    for j in root.findall("joint"):
        parent = j.find("parent")
        child = j.find("child")
        if parent is None or child is None:
            raise MotionError("parse_error", f"{name}: urdf joint {j.get('name')!r} without parent/child")
        if child.get("link") == "root":
            continue  # pybullet's "base" -> "root" link: the motion's root transform sits here
        origin = j.find("origin")
        axis = j.find("axis")
        joints.append(
            _UrdfJoint(
                child.get("link"),
                parent.get("link"),
                j.get("type", "fixed"),
                _vec(origin.get("xyz") if origin is not None else None, name),
                _vec(origin.get("rpy") if origin is not None else None, name),
                _vec(axis.get("xyz"), name) if axis is not None else (1.0, 0.0, 0.0),
            )
        )
    head = HEAD_OFFSET_URDF
    for link in root.findall("link"):
        if link.get("name") == "neck":
            origin = link.find("collision/origin")
            if origin is not None:
                head = _vec(origin.get("xyz"), name)
    return joints, head


def _builtin() -> tuple[list[_UrdfJoint], tuple[float, ...]]:
    return [_UrdfJoint(n, p, t, o, axis=a) for n, p, t, o, a in BUILTIN_HUMANOID], HEAD_OFFSET_URDF


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    # URDF rpy: fixed-axis roll (x), pitch (y), yaw (z) -> R = Rz(yaw) Ry(pitch) Rx(roll).
    return euler_matrices(rpy[None, ::-1], "zyx")[:, :, 0]


def _skeleton(ctx: ReadContext):
    try:
        urdf = ctx.sibling("humanoid.urdf")
    except MotionError as exc:
        if exc.kind != "missing_sibling":
            raise
        joints, head = _builtin()
        return joints, head, "skeleton: built-in DeepMimic humanoid (no humanoid.urdf beside the clip)"
    joints, head = load_urdf_skeleton(urdf)
    return joints, head, "skeleton: humanoid.urdf beside the clip"


def _urdf_scale(ctx: ReadContext, by_name: dict) -> tuple[float, str]:
    opt = ctx.options.get("deepmimic_urdf_scale", "auto")
    if opt != "auto":
        scale = float(opt)
        return scale, f"urdf lengths x {scale:g} (deepmimic_urdf_scale option)"
    leg = sum(float(np.linalg.norm(by_name[n].offset)) for n in ("right_knee", "right_ankle") if n in by_name)
    scale = 0.25 if leg > 2.0 else 1.0
    return scale, f"urdf lengths x {scale:g} (auto: leg {leg:.3g} urdf units; pybullet's copy is 4x DeepMimic's)"


def _parse_frames(data: bytes, ctx: ReadContext) -> np.ndarray:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise MotionError("parse_error", f"{ctx.name}: not UTF-8 text (DeepMimic motions are JSON)") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        stripped = text.rstrip()
        if stripped[:1] in ("{", "[") and exc.pos >= len(stripped) - 1:
            raise MotionError("truncated", f"{ctx.name}: JSON ends early ({exc.msg})") from None
        raise MotionError("parse_error", f"{ctx.name}: not JSON ({exc.msg} at {exc.pos})") from None
    except RecursionError:
        raise MotionError("parse_error", f"{ctx.name}: JSON nested too deeply") from None
    if not isinstance(doc, dict) or "Frames" not in doc:
        raise MotionError("parse_error", f"{ctx.name}: JSON without a 'Frames' list (not a DeepMimic motion)")
    frames = doc["Frames"]
    if not isinstance(frames, list):
        raise MotionError("parse_error", f"{ctx.name}: 'Frames' is not a list")
    ctx.limits.check_frames(len(frames))
    if not frames:
        raise MotionError("empty", f"{ctx.name}: no frames")
    try:
        values = np.array(frames, dtype=np.float64)
    except (ValueError, TypeError):
        raise MotionError("parse_error", f"{ctx.name}: frames are not equal-length lists of numbers") from None
    if values.ndim != 2:
        raise MotionError("parse_error", f"{ctx.name}: frames are not lists of numbers")
    if not np.isfinite(values).all():
        raise MotionError("parse_error", f"{ctx.name}: NaN or infinite values in the frames")
    return values


def read_deepmimic(data: bytes, ctx: ReadContext) -> Motion:
    """Parse a DeepMimic humanoid3d motion into world-frame positions in metres."""
    values = _parse_frames(data, ctx)
    joints, head, skel_note = _skeleton(ctx)
    by_name = {j.name: j for j in joints}
    missing = [n for n in MOTION_JOINTS if n not in by_name]
    if missing or "root" in by_name:
        raise MotionError("parse_error", f"{ctx.name}: urdf lacks humanoid joints {missing[:4]}")
    for n in MOTION_JOINTS:
        if by_name[n].type not in _DOF or _DOF[by_name[n].type] == 0:
            raise MotionError("parse_error", f"{ctx.name}: urdf joint {n} has unsupported type {by_name[n].type!r}")
    width = 8 + sum(_DOF[by_name[n].type] for n in MOTION_JOINTS)
    if values.shape[1] != width:
        raise MotionError("parse_error", f"{ctx.name}: {values.shape[1]} numbers per frame, the humanoid needs {width}")
    scale, scale_note = _urdf_scale(ctx, by_name)
    frames = values.shape[0]
    ctx.limits.check_joints(len(joints) + 2)

    # Motion columns per joint.
    cols, c = {}, 8
    for n in MOTION_JOINTS:
        cols[n] = c
        c += _DOF[by_name[n].type]

    # Points in parent-before-child order: the root link, then a breadth-first walk of the urdf
    # joints below it (the "base" -> "root" fixed joint is where the motion's root transform sits).
    names, parents, rotations, offsets = ["root"], [-1], [quaternion_matrices(values[:, 4:8])], [values[:, 1:4]]
    index = {"root": 0}
    queue = ["root"]
    while queue:
        link = queue.pop(0)
        for j in joints:
            if j.parent != link or j.name in index:
                continue
            if j.type in ("spherical",):
                local = quaternion_matrices(values[:, cols[j.name]: cols[j.name] + 4]) if j.name in cols else None
            elif j.type in ("revolute", "continuous") and j.name in cols:
                axis = j.axis / (np.linalg.norm(j.axis) or 1.0)
                angle = values[:, cols[j.name]]
                local = _axis_angle(axis, angle)
            else:
                local = None  # fixed joints (wrists) follow their parent
            if np.any(j.rpy):
                r0 = _rpy_matrix(j.rpy)
                local = np.repeat(r0[:, :, None], frames, axis=2) if local is None else np.einsum("ij,jkn->ikn", r0, local)
            index[j.name] = len(names)
            names.append(j.name)
            parents.append(index[link])
            rotations.append(local)
            offsets.append(j.offset * scale)
            queue.append(j.name)
            if j.name == "neck":  # the head point rides on the neck joint
                index["head"] = len(names)
                names.append("head")
                parents.append(index["neck"])
                rotations.append(None)
                offsets.append(np.asarray(head, dtype=np.float64) * scale)
    positions = forward_kinematics(parents, rotations, offsets)
    if not np.isfinite(positions).all():
        raise MotionError("parse_error", f"{ctx.name}: a zero quaternion in the frames")

    durations = values[:-1, 0] if frames > 1 else values[:, 0]
    durations = durations[durations > 0]
    if durations.size == 0:
        raise MotionError("parse_error", f"{ctx.name}: no positive frame duration")
    step = float(np.median(durations))
    notes = [skel_note, scale_note, "head = neck link's collision sphere centre", "units: metres (DeepMimic)"]
    if durations.max() - durations.min() > 0.01 * step:
        notes.append(f"frame durations vary ({durations.min():.4g}..{durations.max():.4g} s); fps from the median")
    return Motion(
        positions=positions.astype(np.float32),
        fps=1.0 / step,
        joint_names=tuple(names),
        root=0,
        parents=tuple(parents),
        source=ctx.name,
        format="deepmimic",
        up_axis="y",
        unit_scale=1.0,
        notes=tuple(notes),
    )


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """[3, 3, F] rotations by `angle` about a unit `axis` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    s, c = np.sin(angle), np.cos(angle)
    return (np.eye(3)[:, :, None] + k[:, :, None] * s + (k @ k)[:, :, None] * (1.0 - c))
