"""Acclaim ASF/AMC reader (CMU, HDM05): skeleton from the ASF beside the AMC, vectorised FK.

Choices (each documented where it is made):
  * Finding the ASF: option "amc_asf" (a base name) first; else, when the folder can be listed,
    its only .asf, or the .asf whose stem is the longest prefix of the AMC's stem (HDM05
    `HDM_bd.asf` beside `HDM_bd_*.amc`, CMU `01.asf` beside `01_01.amc`); else the names made by
    cutting `_...` suffixes off the AMC stem are tried in turn. None -> MotionError("missing_sibling").
  * Units: metres = ASF length / `:units length` * 0.0254. The Acclaim `length` field is the factor
    that was applied to inches (CMU and HDM05 write 0.45: a stored 7.34 femur is 7.34 / 0.45 inch
    = 0.41 m); this makes the HDM05 actors ~1.7-1.8 m tall. AMC root translations use the same unit.
  * Angles: degrees when the ASF says `angle deg` or the AMC says `:DEGREES` (an AMC `:RADIANS`
    wins); `axis` angles follow the ASF unit.
  * Rotation order: a `dof`, `order` or `axis ... XYZ` list is applied first-listed-first, i.e.
    `axis a b c XYZ` is C = Rz(c) Ry(b) Rx(a) and `dof rx ry rz` is M = Rz Ry Rx.
    A bone's world rotation is L = L_parent C M C^-1; its end is parent_end + L (length * direction).
  * Joint positions: the root (AMC translation; the ASF `position` is the rest position only and
    is ignored) plus the END of every bone, named as the bone; parents follow `:hierarchy`.
  * Translation dofs (tx, ty, tz) and the length dof (l) of non-root bones are read and ignored
    (a note says so); no shared file uses them.
  * AMC frames: every frame normally lists the same bones in the same order (fast path, parsed in
    C). A bone missing from a frame keeps its previous frame's values (0 before the first); a
    frame that ends mid-way at the end of the file -> MotionError("truncated").
  * fps: option "amc_fps", else a `_<fps>.amc` suffix (HDM05 `_120.amc`), else 120 (CMU).
"""

from __future__ import annotations

import functools
import itertools
import math
import posixpath
import re

import numpy as np

from .._kernels import enabled as _compiled
from .._kernels import parse_decimals
from ..motion import Motion, MotionError
from .base import ReadContext
from .kinematics import euler_matrices, matmul_t

__all__ = ["read_amc", "parse_asf", "find_asf", "Skeleton", "INCH_M", "DEFAULT_FPS"]

INCH_M = 0.0254
DEFAULT_FPS = 120.0  # CMU and HDM05 capture rate
_ROT_DOFS = ("rx", "ry", "rz")
_ALL_DOFS = ("rx", "ry", "rz", "tx", "ty", "tz", "l")


class Bone:
    __slots__ = ("name", "direction", "length", "axis", "axis_order", "dof", "parent")

    def __init__(self, name: str):
        self.name = name
        self.direction = np.zeros(3)
        self.length = 0.0
        self.axis = np.zeros(3)
        self.axis_order = "xyz"
        self.dof: list[str] = []
        self.parent = -1  # index into Skeleton.bones; -1 = the root


class Skeleton:
    """A parsed ASF: root order/axis and bones in parent-before-child order."""

    def __init__(self):
        self.length_unit = 1.0
        self.angle_deg = True
        self.root_order: list[str] = ["tx", "ty", "tz", "rx", "ry", "rz"]
        self.root_axis_order = "xyz"
        self.root_orientation = np.zeros(3)
        self.bones: list[Bone] = []

    @property
    def scale(self) -> float:
        """Metres per ASF length unit (see the module doc)."""
        return INCH_M / self.length_unit


def _floats(tokens, what, name) -> np.ndarray:
    try:
        v = np.array([float(t.strip("()")) for t in tokens], dtype=np.float64)
    except ValueError:
        raise MotionError("parse_error", f"{name}: bad numbers in ASF {what}: {tokens[:4]}") from None
    if not np.isfinite(v).all():
        raise MotionError("parse_error", f"{name}: non-finite ASF {what}")
    return v


def parse_asf(data: bytes, name: str, limits) -> Skeleton:
    """Parse an ASF skeleton (line based; ASF files are a few KB)."""
    text = data.decode("latin-1")
    sk = Skeleton()
    section = None
    bones: dict[str, Bone] = {}
    order: list[str] = []
    current: Bone | None = None
    in_limits = False
    children: dict[str, list[str]] = {}
    saw_root = saw_bonedata = False
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        if tok[0].startswith(":"):
            section = tok[0][1:].lower()
            saw_root |= section == "root"
            saw_bonedata |= section == "bonedata"
            rest = tok[1:]
            if section == "units" or not rest:
                continue
            tok = rest  # e.g. ":name VICON" keeps its value on the same line
            if section in ("version", "name", "documentation"):
                continue
        key = tok[0].lower()
        if section == "units":
            if key == "length" and len(tok) > 1:
                unit = _floats(tok[1:2], "length unit", name)[0]
                if not unit > 0:
                    raise MotionError("parse_error", f"{name}: ASF length unit must be positive")
                sk.length_unit = float(unit)
            elif key == "angle" and len(tok) > 1:
                sk.angle_deg = tok[1].lower().startswith("deg")
        elif section == "root":
            if key == "order":
                sk.root_order = [t.lower() for t in tok[1:]]
                bad = [t for t in sk.root_order if t not in _ALL_DOFS[:6]]
                if bad or len(set(sk.root_order)) != len(sk.root_order):
                    raise MotionError("parse_error", f"{name}: bad ASF root order {tok[1:]}")
            elif key == "axis" and len(tok) > 1:
                sk.root_axis_order = tok[1].lower()
            elif key == "orientation":
                sk.root_orientation = _floats(tok[1:4], "root orientation", name)
        elif section == "bonedata":
            if key == "begin":
                current = Bone("")
                in_limits = False
            elif key == "end":
                if current is None or not current.name:
                    raise MotionError("parse_error", f"{name}: ASF bone without a name")
                if current.name in bones or current.name == "root":
                    raise MotionError("parse_error", f"{name}: ASF bone {current.name!r} defined twice")
                bones[current.name] = current
                order.append(current.name)
                limits.check_joints(len(order) + 1)
                current = None
            elif current is None:
                raise MotionError("parse_error", f"{name}: ASF bonedata outside begin/end")
            elif key == "name" and len(tok) > 1:
                current.name = tok[1]
            elif key == "direction":
                current.direction = _floats(tok[1:4], "direction", name)
            elif key == "length":
                current.length = float(_floats(tok[1:2], "length", name)[0])
            elif key == "axis":
                if len(tok) < 4:
                    raise MotionError("parse_error", f"{name}: short ASF axis line in {current.name}")
                current.axis = _floats(tok[1:4], "axis", name)
                current.axis_order = tok[4].lower() if len(tok) > 4 else "xyz"
            elif key == "dof":
                current.dof = [t.lower() for t in tok[1:]]
                bad = [t for t in current.dof if t not in _ALL_DOFS]
                if bad:
                    raise MotionError("parse_error", f"{name}: unknown dof {bad[0]!r} in {current.name}")
                in_limits = False
            elif key == "limits":
                in_limits = True
            elif key == "id" or in_limits:
                pass  # ids are redundant with names; limits are not enforced on recorded data
            elif key in ("bodymass", "cofmass"):
                pass
            else:
                raise MotionError("parse_error", f"{name}: unknown ASF bone field {key!r}")
        elif section == "hierarchy":
            if key in ("begin", "end"):
                continue
            children.setdefault(tok[0], []).extend(tok[1:])
    if not saw_root or not saw_bonedata:
        raise MotionError("parse_error", f"{name}: not an ASF skeleton (no :root / :bonedata)")
    for axis in [sk.root_axis_order] + [bones[b].axis_order for b in order]:
        if len(axis) != 3 or set(axis) != {"x", "y", "z"}:
            raise MotionError("parse_error", f"{name}: bad ASF axis order {axis!r}")
    # Bones in parent-before-child order (breadth-first from the root).
    parent_of: dict[str, str] = {}
    for parent, kids in children.items():
        for kid in kids:
            if kid not in bones:
                raise MotionError("parse_error", f"{name}: hierarchy names unknown bone {kid!r}")
            if kid in parent_of:
                raise MotionError("parse_error", f"{name}: bone {kid!r} has two parents")
            parent_of[kid] = parent
    index = {"root": -1}
    queue = ["root"]
    while queue:
        parent = queue.pop(0)
        for kid in children.get(parent, []):
            if kid in index:
                raise MotionError("parse_error", f"{name}: cycle in the ASF hierarchy at {kid!r}")
            bone = bones[kid]
            bone.parent = index[parent]
            index[kid] = len(sk.bones)
            sk.bones.append(bone)
            queue.append(kid)
    if len(sk.bones) != len(bones):
        missing = sorted(set(bones) - set(index))
        raise MotionError("parse_error", f"{name}: bones not connected to the root: {missing[:5]}")
    return sk


def find_asf(ctx: ReadContext) -> tuple[str, bytes]:
    """The ASF skeleton for this AMC (rule in the module doc): (base name, bytes)."""
    explicit = ctx.options.get("amc_asf")
    if explicit:
        return str(explicit), ctx.sibling(str(explicit))
    stem = posixpath.splitext(ctx.basename)[0]
    listed = [n for n in ctx.siblings() if n.lower().endswith(".asf")]
    if len(listed) == 1:
        return listed[0], ctx.sibling(listed[0])
    if listed:
        prefixed = [n for n in listed if stem.lower().startswith(posixpath.splitext(n)[0].lower())]
        if prefixed:
            best = max(prefixed, key=len)
            return best, ctx.sibling(best)
        raise MotionError("missing_sibling", f"{ctx.name}: {len(listed)} .asf files beside it and none prefixes its name")
    parts = stem.split("_")
    tried = []
    for k in range(len(parts), 0, -1):
        for cand in ("_".join(parts[:k]) + ".asf", "_".join(parts[:k]) + ".ASF"):
            tried.append(cand)
            try:
                return cand, ctx.sibling(cand)
            except MotionError as exc:
                if exc.kind != "missing_sibling":
                    raise
    raise MotionError("missing_sibling", f"{ctx.name}: no ASF skeleton beside it (tried {', '.join(tried[::2])})")


_FRAME_LINE = re.compile(rb"(?m)^[ \t]*(\d+)[ \t]*\r?$")
_NAME_AT_LINE_START = re.compile(rb"(?m)^[ \t]*([A-Za-z_][^\s]*)")


def _amc_fast(body: bytes, sizes: dict[str, int], limits):
    """All frames list the same bones in the same order (the normal case): split once, check
    that every name token sits where the first frame's layout puts it, convert the numbers in
    one call. Returns (layout, values [F, 1 + sum dofs]) or None for the general path."""
    first = _FRAME_LINE.search(body)
    second = _FRAME_LINE.search(body, first.end())
    chunk = body[first.end(): second.start()] if second else body[first.end():]
    layout = [m.decode("latin-1") for m in _NAME_AT_LINE_START.findall(chunk)]
    if not layout or any(n not in sizes for n in layout) or len(set(layout)) != len(layout):
        return None
    period = 1 + sum(1 + sizes[n] for n in layout)  # frame number + (name + values) per bone
    tokens = body.split()
    if len(tokens) % period:
        return None
    frames = len(tokens) // period
    limits.check_frames(frames)
    keep = [True] * period  # which tokens of a frame are numbers
    pos = 1
    for n in layout:
        # The name must be at this slot in every frame: this pins every line's value count.
        if tokens[pos::period] != [n.encode("latin-1")] * frames:
            return None
        keep[pos] = False
        pos += 1 + sizes[n]
    numbers = list(itertools.compress(tokens, itertools.cycle(keep)))
    values = None
    if _compiled():  # plain decimals in one compiled pass (exactly float()'s values), else numpy's parse
        values = parse_decimals(b" ".join(numbers))
        if values is not None and values.size != len(numbers):
            values = None
    if values is None:
        try:
            values = np.array(numbers, dtype=np.float64)
        except ValueError:
            raise MotionError("parse_error", "non-numeric AMC value") from None
    return layout, values.reshape(frames, period - len(layout))


def _amc_general(body: bytes, sizes: dict[str, int], frame_count: int, name: str):
    """Line-by-line path for AMC files whose frames differ in bone lists (rare)."""
    columns: dict[str, int] = {}
    col = 0
    for bone, size in sizes.items():
        columns[bone] = col
        col += size
    values = np.zeros((frame_count, col))
    frame = -1
    seen_in_frame: set[str] = set()
    first_layout: list[str] | None = None
    lines = body.decode("latin-1").splitlines()
    for line_no, raw in enumerate(lines):
        tok = raw.split()
        if not tok or tok[0].startswith("#"):
            continue
        if len(tok) == 1 and tok[0].isdigit():
            if frame == 0:
                first_layout = sorted(seen_in_frame)
            frame += 1
            if frame > 0:
                values[frame] = values[frame - 1]  # missing bones hold their previous values
            seen_in_frame = set()
            continue
        if frame < 0:
            raise MotionError("parse_error", f"{name}: AMC data before the first frame number")
        bone = tok[0]
        if bone not in sizes:
            raise MotionError("parse_error", f"{name}: AMC names unknown bone {bone!r}")
        size = sizes[bone]
        if len(tok) - 1 != size:
            last = line_no == len(lines) - 1 or not "".join(lines[line_no + 1:]).strip()
            if last and len(tok) - 1 < size:
                raise MotionError("truncated", f"{name}: last AMC line ends early")
            raise MotionError("parse_error", f"{name}: {bone} has {len(tok) - 1} values, its dof says {size}")
        try:
            values[frame, columns[bone]: columns[bone] + size] = [float(t) for t in tok[1:]]
        except ValueError:
            raise MotionError("parse_error", f"{name}: non-numeric AMC value for {bone}") from None
        seen_in_frame.add(bone)
    if frame_count > 1 and first_layout is not None and len(seen_in_frame) < len(first_layout):
        raise MotionError("truncated", f"{name}: the last AMC frame ends after {len(seen_in_frame)} bones")
    return columns, values


def _conjugate(c: np.ndarray, m: np.ndarray) -> np.ndarray:
    """C M C^-1 for a constant rotation C [3, 3] and a stack M [3, 3, F]."""
    return np.einsum("ikn,kl->iln", np.einsum("ij,jkn->ikn", c, m), c.T)


def _fps(ctx: ReadContext) -> tuple[float, str]:
    opt = ctx.options.get("amc_fps")
    if opt is not None:
        fps = float(opt)
        if not (fps > 0 and math.isfinite(fps)):
            raise MotionError("parse_error", f"{ctx.name}: amc_fps option must be positive")
        return fps, f"fps {fps:g} (amc_fps option)"
    m = re.search(r"_(\d{2,4})\.amc$", ctx.basename, re.IGNORECASE)
    if m and 10 <= int(m.group(1)) <= 1000:
        return float(m.group(1)), f"fps {m.group(1)} from the '_<fps>.amc' file name"
    return DEFAULT_FPS, f"fps {DEFAULT_FPS:g} (AMC stores none; the CMU/HDM05 default)"


@functools.lru_cache(maxsize=8)
def _skeleton(asf_bytes: bytes, asf_name: str, limits) -> tuple[Skeleton, np.ndarray, tuple[np.ndarray, ...]]:
    """parse_asf and the skeleton's constant axis rotations C (root, then per bone), once per
    ASF: an archive's clips share a few skeletons (one per actor / subject), which each clip
    used to re-parse. Read-only for the callers."""
    sk = parse_asf(asf_bytes, asf_name, limits)
    axis_to_rad = math.pi / 180.0 if sk.angle_deg else 1.0
    c_root = euler_matrices((sk.root_orientation * axis_to_rad)[None, ::-1], sk.root_axis_order[::-1])[:, :, 0]
    cs = tuple(euler_matrices((b.axis * axis_to_rad)[None, ::-1], b.axis_order[::-1])[:, :, 0] for b in sk.bones)
    return sk, c_root, cs


def read_amc(data: bytes, ctx: ReadContext) -> Motion:
    """Parse an AMC clip with its ASF skeleton into world-frame positions in metres."""
    asf_name, asf_bytes = find_asf(ctx)
    sk, c_root, c_bones = _skeleton(asf_bytes, asf_name, ctx.limits)
    ctx.limits.check_joints(len(sk.bones) + 1)

    first = _FRAME_LINE.search(data)
    header = data[: first.start()] if first else data
    header_ok = all(not ln.strip() or ln.lstrip()[:1] in (b":", b"#") for ln in header.splitlines())
    if not header_ok:
        raise MotionError("parse_error", f"{ctx.name}: not an AMC file (text before the first frame number)")
    if first is None:
        raise MotionError("empty", f"{ctx.name}: AMC file without frames")
    body = data[first.start():]
    header_up = header.upper()
    degrees = sk.angle_deg
    if b":RADIANS" in header_up:
        degrees = False
    elif b":DEGREES" in header_up:
        degrees = True
    if b"#" in body:
        body = re.sub(rb"(?m)^[ \t]*#[^\n]*\n?", b"", body)
    sizes = {"root": len(sk.root_order)}
    for b in sk.bones:
        sizes[b.name] = len(b.dof)
    notes = [f"skeleton {asf_name}"]
    try:
        fast = _amc_fast(body, sizes, ctx.limits)
    except MotionError as exc:
        if exc.kind == "parse_error":
            raise MotionError("parse_error", f"{ctx.name}: {exc.message}") from None
        raise
    if fast is not None:
        layout, raw = fast
        columns, col = {}, 1
        for bone in layout:
            columns[bone] = col
            col += sizes[bone]
        values = raw
        missing = [b for b in sizes if b not in columns and sizes[b] > 0]
    else:
        frame_count = len(_FRAME_LINE.findall(body))
        ctx.limits.check_frames(frame_count)
        columns, values = _amc_general(body, sizes, frame_count, ctx.name)
        missing = []
        notes.append("AMC frames list different bones: missing bones hold their previous values")
    if not np.isfinite(values).all():
        raise MotionError("parse_error", f"{ctx.name}: NaN or infinite AMC values")
    frames = values.shape[0]
    to_rad = math.pi / 180.0 if degrees else 1.0

    def channel(bone: str, k: int) -> np.ndarray:
        if bone not in columns:
            return np.zeros(frames)  # a bone the AMC never lists stays at its rest pose
        return values[:, columns[bone] + k]

    # Root: translation + rotation in the `order` line's sequence, applied first-listed-first.
    root_t = np.zeros((frames, 3))
    rot_axes, rot_vals = "", []
    for k, d in enumerate(sk.root_order):
        if d[0] == "t":
            root_t[:, "xyz".index(d[1])] = channel("root", k)
        else:
            rot_axes += d[1]
            rot_vals.append(channel("root", k) * to_rad)
    ignored: set = set()
    if _compiled():
        positions = _fk_compiled(sk, c_root, c_bones, channel, to_rad, root_t, rot_axes, rot_vals, ignored)
    else:
        positions = _fk_numpy(sk, c_root, c_bones, channel, to_rad, root_t, rot_axes, rot_vals, ignored)
    if ignored:
        notes.append(f"ignored non-rotational dofs {sorted(ignored)}")
    if missing:
        notes.append(f"bones never listed in the AMC stay at rest: {missing[:5]}")
    fps, fps_note = _fps(ctx)
    notes.append(fps_note)
    notes.append(f"units: ASF length unit {sk.length_unit:g} -> metres = value / {sk.length_unit:g} * 0.0254")
    scale = sk.scale
    return Motion(
        positions=(positions.transpose(2, 1, 0) * scale).astype(np.float32),
        fps=fps,
        joint_names=("root",) + tuple(b.name for b in sk.bones),
        root=0,
        parents=(-1,) + tuple(b.parent + 1 for b in sk.bones),
        source=ctx.name,
        format="amc",
        up_axis="y",
        unit_scale=scale,
        notes=tuple(notes),
    )


def _bone_rotations(b, channel, to_rad, ignored) -> tuple[str, list]:
    """A bone's rotation axes (as its DOF order names them) and their angle channels in radians;
    its other DOFs are added to `ignored`."""
    axes, vals = "", []
    for k, d in enumerate(b.dof):
        if d in _ROT_DOFS:
            axes += d[1]
            vals.append(channel(b.name, k) * to_rad)
        else:
            ignored.add(d)
    return axes, vals


def _fk_numpy(sk, c_root, c_bones, channel, to_rad, root_t, rot_axes, rot_vals, ignored) -> np.ndarray:
    """Positions [3, J, F] in ASF units: the vectorised FK of the module doc ([3, 3, F] stacks)."""
    frames = root_t.shape[0]
    m_root = euler_matrices(np.stack(rot_vals[::-1], axis=1) if rot_vals else np.zeros((frames, 0)), rot_axes[::-1])
    world = [_conjugate(c_root, m_root)]
    positions = np.empty((3, len(sk.bones) + 1, frames))
    positions[:, 0] = root_t.T
    for i, b in enumerate(sk.bones, start=1):
        c = c_bones[i - 1]
        axes, vals = _bone_rotations(b, channel, to_rad, ignored)
        parent_world = world[b.parent + 1]
        if axes:
            m = euler_matrices(np.stack(vals[::-1], axis=1), axes[::-1])
            w = matmul_t(parent_world, _conjugate(c, m))
        else:
            w = parent_world  # a fixed bone inherits its parent's rotation
        world.append(w)
        bone_vec = b.direction * b.length
        positions[:, i] = positions[:, b.parent + 1] + np.einsum("ijn,j->in", w, bone_vec)
    return positions


def _fk_compiled(sk, c_root, c_bones, channel, to_rad, root_t, rot_axes, rot_vals, ignored) -> np.ndarray:
    """_fk_numpy's positions bit for bit, frame by frame in a compiled kernel
    (transforms/_reader_kernels.py): the angles' cos / sin come from numpy on the same arrays
    euler_matrices would give them (same stacking, same layout), the products in einsum's order."""
    from .._reader_kernels import amc_forward_kinematics

    frames = root_t.shape[0]
    J = len(sk.bones) + 1
    parents = np.empty(J, dtype=np.int64)
    rot_slot = np.full(J, -1, dtype=np.int64)
    c = np.empty((J, 9))
    c_t = np.empty((J, 9))
    bone_vec = np.zeros((J, 3))
    slots = [(rot_axes[::-1], np.stack(rot_vals[::-1], axis=1) if rot_vals else None)]  # the root: slot 0
    parents[0], rot_slot[0] = -1, 0
    c[0], c_t[0] = c_root.reshape(9), c_root.T.reshape(9)
    for i, b in enumerate(sk.bones, start=1):
        axes, vals = _bone_rotations(b, channel, to_rad, ignored)
        parents[i] = b.parent + 1
        cb = c_bones[i - 1]
        c[i], c_t[i] = cb.reshape(9), cb.T.reshape(9)
        bone_vec[i] = b.direction * b.length
        if axes:
            rot_slot[i] = len(slots)
            slots.append((axes[::-1], np.stack(vals[::-1], axis=1)))
    cos = np.zeros((len(slots), 3, frames))
    sin = np.zeros((len(slots), 3, frames))
    n_axes = np.zeros(len(slots), dtype=np.int64)
    codes = np.zeros((len(slots), 3), dtype=np.int64)
    for r, (order, angles) in enumerate(slots):
        n_axes[r] = len(order)
        for k, axis in enumerate(order):
            a = np.asarray(angles[:, k], dtype=np.float64).reshape(-1)  # as kinematics.axis_rotations
            cos[r, k], sin[r, k] = np.cos(a), np.sin(a)
            codes[r, k] = "xyz".index(axis.lower())
    return amc_forward_kinematics(parents, rot_slot, n_axes, codes, cos, sin, c, c_t, bone_vec, root_t)
