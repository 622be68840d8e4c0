"""16 canonical body points found by joint name (Beam-free).

When a file's joint names identify the body, comparing *corresponding* point pairs beats the
signature's own s-registration by a wide margin (FINDINGS.md: 0.707 -> 0.894 macro MAP on HDM05
leave-one-actor-out, 0.401 -> 0.503 cross-source). Names are matched exactly (case and
separators ignored) against one skeleton family at a time, so that a name never means two
different body points; a point may also be the mean of several named joints (video keypoints
have no pelvis, neck or spine).

Clips whose names match no family (marker sets, unknown rigs) have no canonical signature and
are compared through the generic, registered signature instead.
"""

from __future__ import annotations

import functools
import re

import numpy as np

__all__ = ["CANONICAL_POINTS", "FAMILIES", "canonical_points", "canonical_family"]

CANONICAL_POINTS = (
    "pelvis", "spine", "neck", "head",
    "left_shoulder", "left_elbow", "left_wrist",
    "right_shoulder", "right_elbow", "right_wrist",
    "left_hip", "left_knee", "left_ankle",
    "right_hip", "right_knee", "right_ankle",
)  # fmt: skip

# Per family, per canonical point: alternatives in order of preference. An alternative is a
# name, or a tuple of names whose mean is the point. In ASF a bone's joint is the bone's end
# (so "lhumerus" is the elbow); CMU BVH's head top is the end site of "Head".
FAMILIES: dict[str, tuple] = {
    "acclaim_asf": (
        "root", "upperback", "thorax", "head",
        "lclavicle", "lhumerus", "lradius", "rclavicle", "rhumerus", "rradius",
        "lhipjoint", "lfemur", "ltibia", "rhipjoint", "rfemur", "rtibia",
    ),
    "cmu_bvh": (
        "Hips", "Spine", "Spine1", ("Head_End", "HeadEnd", "Head"),
        "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
        "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
    ),
    "bandai_bvh": (
        "Hips", "Chest", "Neck", "Head",
        "UpperArm_L", "LowerArm_L", "Hand_L", "UpperArm_R", "LowerArm_R", "Hand_R",
        "UpperLeg_L", "LowerLeg_L", "Foot_L", "UpperLeg_R", "LowerLeg_R", "Foot_R",
    ),
    "kinect_v1": (
        "HipCenter", "Spine", "ShoulderCenter", "Head",
        "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
        "LHip", "LKnee", "LAnkle", "RHip", "RKnee", "RAnkle",
    ),
    "human36m": (
        "Hip", "Spine", "Thorax", "Head",
        "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
        "LHip", "LKnee", "LFoot", "RHip", "RKnee", "RFoot",
    ),
    "deepmimic": (
        "root", "chest", "neck", ("neck_End", "neckEnd", "head"),
        "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
        "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle",
    ),
    # BlazePose / COCO-style keypoints: no pelvis, spine, neck; head from the ears.
    "keypoints": (
        (("left_hip", "right_hip"),),
        (("left_hip", "right_hip", "left_shoulder", "right_shoulder"),),
        (("left_shoulder", "right_shoulder"),),
        (("left_ear", "right_ear"), "nose"),
        "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
        "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee", "right_ankle",
    ),
}  # fmt: skip


@functools.lru_cache(maxsize=4096)  # the same few hundred names, twice per clip: the index's hot path
def _norm(name: str) -> str:
    return re.sub(r"[^0-9a-z]", "", name.lower())


def _resolve(family: tuple, index: dict[str, int]):
    """Per canonical point, a tuple of joint indices to average; None if the family does not fit."""
    chosen = []
    for entry in family:
        alternatives = entry if isinstance(entry, tuple) else (entry,)
        for alt in alternatives:
            names = alt if isinstance(alt, tuple) else (alt,)
            idx = [index.get(_norm(n)) for n in names]
            if all(i is not None for i in idx):
                chosen.append(tuple(idx))
                break
        else:
            return None
    return chosen


def canonical_family(joint_names) -> tuple[str, list] | None:
    index: dict[str, int] = {}
    for i, n in enumerate(joint_names):
        index.setdefault(_norm(n), i)
    for fam, table in FAMILIES.items():
        chosen = _resolve(table, index)
        if chosen is not None:
            return fam, chosen
    return None


def canonical_points(joint_names, positions: np.ndarray) -> np.ndarray | None:
    """positions [F, J, 3] -> [F, 16, 3] in CANONICAL_POINTS order, or None if names don't fit."""
    found = canonical_family(joint_names)
    if found is None:
        return None
    _, chosen = found
    if all(len(c) == 1 for c in chosen):
        return positions[:, [c[0] for c in chosen], :]
    return np.stack([positions[:, list(c), :].mean(axis=1) for c in chosen], axis=1)
