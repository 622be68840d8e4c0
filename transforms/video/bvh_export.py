"""`Motion` (joint positions) -> BVH text with a proper hierarchy and per-frame rotations.

Hierarchy (`skeleton_for`):
  * the motion's own `parents` when it has them (e.g. the lifted Human3.6M-16 motion);
  * for the 33 BlazePose names: a tree rooted at a virtual ``pelvis`` (mid-hips) with a virtual
    ``neck`` (mid-shoulders): pelvis -> hips -> knees -> ankles -> {heel, foot_index};
    pelvis -> neck -> {shoulders -> elbows -> wrists -> {pinky, index, thumb}; nose -> eyes,
    ears, mouth};
  * otherwise a star: a virtual ``root`` at the centroid with every point as its child.

Bones: each bone's OFFSET is its rest direction (from the first frame) times its MEDIAN length
over the clip, so BVH bone lengths are fixed (video landmarks' bone lengths jitter from frame to
frame; the exported positions then differ from the input by that jitter, and agree exactly when
the input's bone lengths are constant).

Rotations: every bone is oriented by the joint at its start. A joint with one child carries the
swing rotation (shortest arc from the rest direction to the frame's direction; twist is not
observable from points and is left at zero). A joint with several children gets, per child,
an extra zero-OFFSET joint named ``<joint>__<child>`` that orients that child, and keeps an
identity rotation itself. Leaves get a zero End Site. The root has 6 channels (position +
rotation); others 3; all rotations "Zrotation Xrotation Yrotation" (R = Rz Rx Ry, degrees).
Units: metres times `scale` (default 1: metres; read back with ``bvh_units="m"``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..motion import Motion

__all__ = ["motion_to_bvh", "skeleton_for", "BLAZEPOSE_TREE"]

BLAZEPOSE_TREE = {  # child -> parent, over the 33 names plus virtual "pelvis" (root) and "neck"
    "left_hip": "pelvis", "right_hip": "pelvis", "neck": "pelvis",
    "left_knee": "left_hip", "left_ankle": "left_knee", "left_heel": "left_ankle", "left_foot_index": "left_ankle",
    "right_knee": "right_hip", "right_ankle": "right_knee", "right_heel": "right_ankle",
    "right_foot_index": "right_ankle",
    "left_shoulder": "neck", "right_shoulder": "neck", "nose": "neck",
    "left_elbow": "left_shoulder", "left_wrist": "left_elbow",
    "left_pinky": "left_wrist", "left_index": "left_wrist", "left_thumb": "left_wrist",
    "right_elbow": "right_shoulder", "right_wrist": "right_elbow",
    "right_pinky": "right_wrist", "right_index": "right_wrist", "right_thumb": "right_wrist",
    "left_eye_inner": "nose", "left_eye": "nose", "left_eye_outer": "nose",
    "right_eye_inner": "nose", "right_eye": "nose", "right_eye_outer": "nose",
    "left_ear": "nose", "right_ear": "nose", "mouth_left": "nose", "mouth_right": "nose",
}  # fmt: skip


def _clean(name: str) -> str:
    return "".join(c if (c.isalnum() or c in "_-.") else "_" for c in str(name)) or "joint"


def skeleton_for(motion: Motion) -> tuple[list[str], list[int], np.ndarray]:
    """(names, parents, positions [F, N, 3]) of the tree to export, virtual joints included;
    parents come before children."""
    P = np.asarray(motion.positions, np.float64)
    names = [str(n) for n in motion.joint_names]
    idx = {n: i for i, n in enumerate(names)}
    if motion.parents is not None and sum(1 for p in motion.parents if p < 0) == 1:
        par = list(motion.parents)
        nodes, parents, pos = list(names), par, P
    elif all(n in idx for n in BLAZEPOSE_TREE if n not in ("neck",)) and "pelvis" not in idx and "neck" not in idx:
        pelvis = 0.5 * (P[:, idx["left_hip"]] + P[:, idx["right_hip"]])
        neck = 0.5 * (P[:, idx["left_shoulder"]] + P[:, idx["right_shoulder"]])
        nodes = ["pelvis", "neck"] + names
        pos = np.concatenate([pelvis[:, None], neck[:, None], P], axis=1)
        where = {n: i for i, n in enumerate(nodes)}
        parents = [-1] + [where[BLAZEPOSE_TREE.get(n, "pelvis")] for n in nodes[1:]]
    else:
        nodes = ["root"] + names
        pos = np.concatenate([np.nanmean(P, axis=1, keepdims=True), P], axis=1)
        parents = [-1] + [0] * len(names)
    # order parents before children (depth-first from the root)
    children = {i: [] for i in range(len(nodes))}
    roots = [i for i, p in enumerate(parents) if p < 0]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)
    order, stack = [], list(reversed(roots))
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(children[i]))
    if len(order) != len(nodes):
        raise ValueError("parents do not form a tree")
    remap = {old: new for new, old in enumerate(order)}
    return ([nodes[i] for i in order], [remap[parents[i]] if parents[i] >= 0 else -1 for i in order], pos[:, order])


def _arc(a: np.ndarray, b: np.ndarray) -> Rotation:
    """Shortest-arc rotations taking unit vectors a [3] to b [F, 3]."""
    a = np.broadcast_to(a, b.shape)
    cross = np.cross(a, b)
    s = np.linalg.norm(cross, axis=1)
    c = np.einsum("ij,ij->i", a, b)
    ang = np.arctan2(s, c)
    axis = np.zeros_like(b)
    ok = s > 1e-9
    axis[ok] = cross[ok] / s[ok, None]
    anti = (~ok) & (c < 0)
    if anti.any():  # 180 degrees: any axis perpendicular to a
        perp = np.cross(a[anti], np.array([1.0, 0.0, 0.0]))
        bad = np.linalg.norm(perp, axis=1) < 1e-6
        perp[bad] = np.cross(a[anti][bad], np.array([0.0, 1.0, 0.0]))
        axis[anti] = perp / np.linalg.norm(perp, axis=1, keepdims=True)
    return Rotation.from_rotvec(axis * ang[:, None])


def motion_to_bvh(motion: Motion, *, scale: float = 1.0, precision: int = 6) -> str:
    names, parents, P = skeleton_for(motion)
    F, N = P.shape[0], P.shape[1]
    if F == 0:
        raise ValueError("motion has no frames")
    P = np.where(np.isfinite(P), P, 0.0) * float(scale)
    children = [[] for _ in range(N)]
    for i, p in enumerate(parents):
        if p >= 0:
            children[p].append(i)

    # BVH joints: (name, bvh_parent, offset [3], local rotations Rotation[F] or None, is_root, node)
    bj_names, bj_parent, bj_offset, bj_world, bj_node = [], [], [], [], []

    def rest(j, c):
        d = P[:, c] - P[:, j]
        length = float(np.median(np.linalg.norm(d, axis=1)))
        d0 = d[0]
        n0 = np.linalg.norm(d0)
        if n0 < 1e-9:
            nz = np.flatnonzero(np.linalg.norm(d, axis=1) > 1e-9)
            d0 = d[nz[0]] if len(nz) else np.array([0.0, 1.0, 0.0])
            n0 = np.linalg.norm(d0)
        return d0 / n0, length

    def unit(v):
        n = np.linalg.norm(v, axis=1, keepdims=True)
        return np.where(n > 1e-9, v / np.maximum(n, 1e-12), 0.0)

    ident = Rotation.identity(F)
    # bvh index of each node; world rotation per BVH joint
    node_bj = {}

    def add(name, parent_bj, offset, world, node):
        bj_names.append(name)
        bj_parent.append(parent_bj)
        bj_offset.append(np.asarray(offset, np.float64))
        bj_world.append(world)
        bj_node.append(node)
        return len(bj_names) - 1

    def world_for_single(j, c):
        u0, length = rest(j, c)
        d = unit(P[:, c] - P[:, j])
        d[np.linalg.norm(d, axis=1) < 0.5] = u0  # degenerate frames: keep the rest direction
        return _arc(u0, d), u0 * length

    pending_offset = {}  # node -> offset of its BVH joint (set by whoever orients it)
    for j in range(N):
        parent_bj = -1 if parents[j] < 0 else node_bj[j]
        if parents[j] < 0:
            off = np.zeros(3)
        else:
            off = pending_offset[j]
        kids = children[j]
        if len(kids) == 1:
            world, child_off = world_for_single(j, kids[0])
            pending_offset[kids[0]] = child_off
        else:
            world = ident if parent_bj < 0 else bj_world[parent_bj]
        b = add(_clean(names[j]), parent_bj, off, world, j)
        if len(kids) == 1:
            node_bj[kids[0]] = b
        elif len(kids) > 1:
            for c in kids:
                w, child_off = world_for_single(j, c)
                bi = add(_clean(f"{names[j]}__{names[c]}"), b, np.zeros(3), w, None)
                pending_offset[c] = child_off
                node_bj[c] = bi

    # local rotations -> Euler ZXY degrees
    n_bj = len(bj_names)
    eulers = []
    for b in range(n_bj):
        pw = ident if bj_parent[b] < 0 else bj_world[bj_parent[b]]
        local = pw.inv() * bj_world[b]
        eulers.append(local.as_euler("ZXY", degrees=True))
    bj_children = [[] for _ in range(n_bj)]
    for b, p in enumerate(bj_parent):
        if p >= 0:
            bj_children[p].append(b)

    fmt = f"{{:.{precision}f}}"
    lines = ["HIERARCHY"]
    emitted = []  # BVH channel data follow the declaration order

    def emit(b, depth):
        emitted.append(b)
        ind = "  " * depth
        if bj_parent[b] < 0:
            lines.append(f"ROOT {bj_names[b]}")
        else:
            lines.append(f"{ind}JOINT {bj_names[b]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}  OFFSET " + " ".join(fmt.format(v) for v in bj_offset[b]))
        if bj_parent[b] < 0:
            lines.append(f"{ind}  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation")
        else:
            lines.append(f"{ind}  CHANNELS 3 Zrotation Xrotation Yrotation")
        if bj_children[b]:
            for c in bj_children[b]:
                emit(c, depth + 1)
        else:
            lines.append(f"{ind}  End Site")
            lines.append(f"{ind}  {{")
            lines.append(f"{ind}    OFFSET 0.0 0.0 0.0")
            lines.append(f"{ind}  }}")
        lines.append(f"{ind}}}")

    emit(0, 0)
    lines.append("MOTION")
    lines.append(f"Frames: {F}")
    lines.append(f"Frame Time: {1.0 / float(motion.fps):.8f}")
    cols = [P[:, 0, :]] + [eulers[b] for b in emitted]
    data = np.concatenate(cols, axis=1)
    data[np.abs(data) < 10 ** (-precision)] = 0.0
    row_fmt = " ".join([fmt] * data.shape[1])
    lines.extend(row_fmt.format(*row) for row in data)
    return "\n".join(lines) + "\n"
