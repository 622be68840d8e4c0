"""Vectorised rotation and forward-kinematics helpers shared by the skeletal readers.

Everything works on whole clips at once: arrays carry a leading frame axis F, and the
only Python loops are over joints (tens), never over frames (thousands).

Layout: rotation stacks are [3, 3, N] ("components first"), because numpy's batched 3x3
products are 3-10x faster as einsum over a trailing axis than as matmul over a leading one.

Conventions (column vectors, right-handed):
  * `axis_rotations("x", a)` is the active rotation by angle `a` (radians) about x.
  * `euler_matrices(angles, "ZXY")` is Rz @ Rx @ Ry: the first listed axis is the outermost
    factor, i.e. intrinsic rotations in the listed order. That is how BVH channel order and
    Acclaim "axis ... XYZ" strings are read (for Acclaim the string is reversed by the caller).
  * a joint's world rotation is parent_world @ local, its world position is
    parent_position + parent_world @ local_offset.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "axis_rotations",
    "matmul_t",
    "euler_matrices",
    "quaternion_matrices",
    "forward_kinematics",
    "topological_order_ok",
]


def axis_rotations(axis: str, angles: np.ndarray) -> np.ndarray:
    """[3, 3, N] rotation matrices about one principal axis ("x", "y" or "z"), angles [N] in radians."""
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((3, 3, a.size), dtype=np.float64)
    axis = axis.lower()
    # (i, j) is the plane the axis rotates; k is the axis itself (diagonal entry 1).
    if axis == "x":
        i, j, k = 1, 2, 0
    elif axis == "y":
        i, j, k = 2, 0, 1
    elif axis == "z":
        i, j, k = 0, 1, 2
    else:
        raise ValueError(f"unknown rotation axis {axis!r}")
    out[k, k] = 1.0
    out[i, i] = c
    out[j, j] = c
    out[i, j] = -s
    out[j, i] = s
    return out


def matmul_t(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched product of [3, 3, N] stacks."""
    return np.einsum("ijn,jkn->ikn", a, b)


def euler_matrices(angles: np.ndarray, order: str) -> np.ndarray:
    """Rotation stack [3, 3, N] from angles [N, len(order)] (radians).

    R = R_order[0] @ R_order[1] @ ... (intrinsic rotations in the listed order). An empty order
    gives identities.
    """
    angles = np.asarray(angles, dtype=np.float64)
    n = angles.shape[0]
    if not order:
        return np.repeat(np.eye(3)[:, :, None], n, axis=2)
    result = axis_rotations(order[0], angles[:, 0])
    for col, axis in enumerate(order[1:], start=1):
        result = matmul_t(result, axis_rotations(axis, angles[:, col]))
    return result


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """Rotation stack [3, 3, N] from quaternions [N, 4] given as (w, x, y, z).

    Quaternions are normalised first (files store them rounded to ~6 digits); a zero quaternion
    yields NaN so that the caller's finiteness check rejects it.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.where(norm > 0, norm, np.nan)
    w, x, y, z = q.T
    out = np.empty((3, 3, q.shape[0]), dtype=np.float64)
    out[0, 0] = 1 - 2 * (y * y + z * z)
    out[0, 1] = 2 * (x * y - w * z)
    out[0, 2] = 2 * (x * z + w * y)
    out[1, 0] = 2 * (x * y + w * z)
    out[1, 1] = 1 - 2 * (x * x + z * z)
    out[1, 2] = 2 * (y * z - w * x)
    out[2, 0] = 2 * (x * z - w * y)
    out[2, 1] = 2 * (y * z + w * x)
    out[2, 2] = 1 - 2 * (x * x + y * y)
    return out


def topological_order_ok(parents) -> bool:
    """True when every joint's parent comes before it (what `forward_kinematics` needs)."""
    return all(p < j for j, p in enumerate(parents) if p >= 0)


def forward_kinematics(parents, local_rotations, local_offsets, frames: int | None = None) -> np.ndarray:
    """World joint positions [F, J, 3] of a kinematic forest.

    parents: J parent indices, -1 for a root; parents come before children.
    local_rotations: J entries, each a [3, 3, F] stack or None (identity: end sites, fixed joints).
    local_offsets: J entries, each [3] (constant) or [F, 3] (animated translation), in the
      parent's frame; a root's offset is its world position.
    frames: F, when no entry carries it (all constant).

    Loops over joints only; every operation is vectorised over frames.
    """
    n_joints = len(parents)
    if frames is None:
        frames = 1
        for r in local_rotations:
            if r is not None:
                frames = r.shape[2]
                break
        else:
            for o in local_offsets:
                if np.ndim(o) == 2:
                    frames = np.shape(o)[0]
                    break
    world_rot: list = [None] * n_joints
    out = np.empty((3, n_joints, frames), dtype=np.float64)  # [xyz, J, F]: contiguous per joint
    for j in range(n_joints):
        p = parents[j]
        offset = np.asarray(local_offsets[j], dtype=np.float64)
        rot = local_rotations[j]
        off_t = offset[:, None] if offset.ndim == 1 else offset.T  # [3, 1] or [3, F]
        if p < 0:
            out[:, j] = off_t
            world_rot[j] = rot
            continue
        prot = world_rot[p]
        if prot is None:  # no rotation anywhere above: a plain translation
            out[:, j] = out[:, p] + off_t
            world_rot[j] = rot
        else:
            if offset.ndim == 1:
                out[:, j] = out[:, p] + np.einsum("ijn,j->in", prot, offset)
            else:
                out[:, j] = out[:, p] + np.einsum("ijn,jn->in", prot, off_t)
            world_rot[j] = prot if rot is None else matmul_t(prot, rot)
    return np.ascontiguousarray(out.transpose(2, 1, 0))
