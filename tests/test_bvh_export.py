"""BVH export round trip through the project's own BVH reader."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_retrieval.transforms.motion import Motion
from mocap_retrieval.transforms.video import BLAZEPOSE_NAMES, H36M16, motion_to_bvh
from mocap_retrieval.transforms.video.bvh_export import skeleton_for
from mocap_retrieval.transforms.video.lift import H36M16_PARENTS

readers = pytest.importorskip("mocap_retrieval.transforms.readers", reason="the project's readers are not importable")


def read_back(text):
    try:
        return readers.read_motion_bytes(text.encode(), "x.bvh", bvh_units="m")
    except ImportError as exc:  # the BVH reader is written by another helper
        pytest.skip(f"BVH reader not available: {exc}")


def rigid_motion(names, frames=20, seed=0, parents=None, tree_positions=None):
    """A random point cloud moved rigidly (constant bone lengths), plus a per-frame sway."""
    rng = np.random.default_rng(seed)
    base = tree_positions if tree_positions is not None else rng.normal(size=(len(names), 3)) * 0.3
    pos = [Rotation.from_rotvec([0.05 * t, 0.2 * t, 0.03 * t]).apply(base) + [0.02 * t, 0.9, -0.01 * t] for t in range(frames)]
    return Motion(np.asarray(pos, np.float32), 30.0, tuple(names), parents=parents, root=0 if parents else None)


def errors(m, back):
    idx = {n: i for i, n in enumerate(back.joint_names)}
    return np.stack([np.linalg.norm(back.positions[:, idx[n]] - m.positions[:, j], axis=1) for j, n in enumerate(m.joint_names)])


def articulated_blazepose(frames=30):
    """Bone lengths fixed, joints rotating independently: each point moves on a sphere around
    its BlazePose-tree parent (one rotation per parent, so the virtual pelvis and neck stay the
    midpoints of the hips and shoulders)."""
    m0 = rigid_motion(BLAZEPOSE_NAMES, frames=1)
    names, parents, P0 = skeleton_for(m0)
    rng = np.random.default_rng(3)
    out = np.zeros((frames, len(names), 3))
    axes = rng.normal(size=(len(names), 3))
    for t in range(frames):
        for j, p in enumerate(parents):
            if p < 0:
                out[t, j] = P0[0, j] + [0.01 * t, 0, 0]
            else:
                rot = Rotation.from_rotvec(axes[p] * 0.5 * np.sin(t / frames * np.pi))
                out[t, j] = out[t, p] + rot.apply(P0[0, j] - P0[0, p])
    keep = [names.index(n) for n in BLAZEPOSE_NAMES]
    return Motion(out[:, keep].astype(np.float32), 30.0, BLAZEPOSE_NAMES)


@pytest.mark.parametrize("kind", ["blazepose_rigid", "blazepose_articulated", "star", "h36m_parents"])
def test_round_trip(kind):
    if kind == "blazepose_rigid":
        m = rigid_motion(BLAZEPOSE_NAMES)
    elif kind == "blazepose_articulated":
        m = articulated_blazepose()
    elif kind == "star":
        m = rigid_motion([f"marker {i}" for i in range(12)])
        m = m.replace(joint_names=tuple(f"marker_{i}" for i in range(12)))
    else:
        m = rigid_motion(H36M16, parents=H36M16_PARENTS)
    text = motion_to_bvh(m)
    assert text.startswith("HIERARCHY\nROOT ")
    back = read_back(text)
    assert back.frame_count == m.frame_count and back.fps == pytest.approx(30.0)
    err = errors(m, back)
    assert err.max() < 1e-3, (kind, err.max())  # constant bone lengths: exact up to print precision


def test_blazepose_hierarchy_and_video_like_jitter():
    m = articulated_blazepose()
    rng = np.random.default_rng(5)
    noisy = m.replace(positions=m.positions + rng.normal(scale=0.003, size=m.positions.shape).astype(np.float32))
    text = motion_to_bvh(noisy)
    back = read_back(text)
    names = set(back.joint_names)
    assert {"pelvis", "neck", "left_wrist", "right_foot_index"} <= names
    err = errors(noisy, back)
    # bone lengths are fixed to medians; 3 mm point jitter gives centimetre-level differences
    assert np.median(err) < 0.01 and err.max() < 0.05
