"""2D keypoint queries: OpenPose JSON (folder, zip, list) and npz -> lifted Human3.6M motion."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocap_retrieval.transforms.canonical import canonical_family
from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.video import H36M16, KeypointLifter, Keypoints2D, motion_from_keypoint_file, read_keypoints
from mocap_retrieval.transforms.video.keypoints import _BODY25, _COCO17, _COCO18, to_h36m16
from mocap_retrieval.transforms.video.lift import H36M16_PARENTS

# A standing person, camera frame (x right, y DOWN, z away), metres, hip at the origin; facing
# the camera, so the subject's right is image left.
BODY = {
    "right_hip": (-0.13, 0, 0), "right_knee": (-0.13, 0.45, 0), "right_ankle": (-0.13, 0.89, 0),
    "left_hip": (0.13, 0, 0), "left_knee": (0.13, 0.45, 0), "left_ankle": (0.13, 0.89, 0),
    "neck": (0, -0.48, 0), "nose": (0, -0.62, -0.08), "left_eye": (0.03, -0.65, -0.07), "right_eye": (-0.03, -0.65, -0.07),
    "left_ear": (0.07, -0.63, 0), "right_ear": (-0.07, -0.63, 0),
    "left_shoulder": (0.17, -0.47, 0), "left_elbow": (0.19, -0.19, 0.02), "left_wrist": (0.2, 0.06, 0.05),
    "right_shoulder": (-0.17, -0.47, 0), "right_elbow": (-0.19, -0.19, 0.02), "right_wrist": (-0.2, 0.06, 0.05),
    "left_big_toe": (0.13, 0.93, -0.15), "left_small_toe": (0.17, 0.93, -0.12), "left_heel": (0.13, 0.93, 0.05),
    "right_big_toe": (-0.13, 0.93, -0.15), "right_small_toe": (-0.17, 0.93, -0.12), "right_heel": (-0.13, 0.93, 0.05),
}  # fmt: skip
W, H, FPS = 1000, 1000, 30.0


def body_sequence(frames=45):
    names = list(BODY)
    base = np.array([BODY[n] for n in names], np.float64)
    out = []
    for t in range(frames):
        p = base.copy()
        a = 0.7 * np.sin(2 * np.pi * t / frames)
        for side, sgn in (("left", 1), ("right", -1)):
            s = names.index(f"{side}_shoulder")
            for part in ("elbow", "wrist"):
                j = names.index(f"{side}_{part}")
                p[j] = base[s] + Rotation.from_rotvec([sgn * a, 0, 0]).apply(base[j] - base[s])
        out.append(Rotation.from_rotvec([0, 0.5 * np.sin(np.pi * t / frames), 0]).apply(p))
    return names, np.asarray(out)


def project(P, dist=5.0, f=1145.0):
    X = P + np.array([0.2, -0.1, dist])
    return np.stack([f * X[..., 0] / X[..., 2] + W / 2, f * X[..., 1] / X[..., 2] + H / 2], axis=-1)


@pytest.fixture(scope="module")
def lifter(shared_dir):
    p = shared_dir / "models" / "lifter" / "semgcn_poseaug_h36m16.onnx"
    if not p.is_file():
        pytest.skip(f"lifter model not found at {p}")
    return KeypointLifter(p)


@pytest.fixture(scope="module")
def seq():
    names, P = body_sequence()
    return names, P, project(P)


def layout_array(names, uv, layout):
    idx = {n: i for i, n in enumerate(names)}
    out = np.zeros((uv.shape[0], len(layout), 3))
    for j, n in enumerate(layout):
        if n == "mid_hip":
            out[:, j, :2] = uv[:, [idx["left_hip"], idx["right_hip"]]].mean(axis=1)
        else:
            out[:, j, :2] = uv[:, idx[n]]
        out[:, j, 2] = 0.9
    return out


def openpose_doc(frame_kps, extra_people=()):
    people = [{"person_id": [-1], "pose_keypoints_2d": [float(v) for v in k.reshape(-1)]} for k in (frame_kps, *extra_people)]
    return {"version": 1.3, "people": people}


def check_motion(m, frames, fps=FPS):
    assert m.joint_names == H36M16 and m.format == "keypoints" and m.root == 0
    assert m.parents == H36M16_PARENTS and m.positions.shape == (frames, 16, 3) and m.fps == fps
    assert canonical_family(m.joint_names)[0] == "human36m"
    p = m.positions.astype(np.float64)
    assert np.abs(p[:, 0]).max() < 1e-5  # hip-centred
    assert (p[:, 9, 1] > 0.4).all() and (p[:, 3, 1] < -0.6).all() and (p[:, 6, 1] < -0.6).all()  # y up
    idx = {n: i for i, n in enumerate(H36M16)}

    def bone(a, b):
        return float(np.median(np.linalg.norm(p[:, idx[a]] - p[:, idx[b]], axis=1)))

    for a, b, lo, hi in [("RHip", "RKnee", 0.3, 0.6), ("RKnee", "RFoot", 0.3, 0.6), ("LHip", "LKnee", 0.3, 0.6),
                         ("LShoulder", "LElbow", 0.18, 0.4), ("LElbow", "LWrist", 0.15, 0.4), ("Hip", "Thorax", 0.35, 0.65)]:  # fmt: skip
        assert lo < bone(a, b) < hi, (a, b, bone(a, b))
    # the subject's left is +x in a y-up, camera-facing (z towards camera) frame
    assert np.median(p[:, idx["LShoulder"], 0] - p[:, idx["RShoulder"], 0]) > 0.15


def test_openpose_folder_body25_with_gap(tmp_path, seq, lifter):
    names, P, uv = seq
    k = layout_array(names, uv, _BODY25)
    d = tmp_path / "op"
    d.mkdir()
    other = k[0].copy()
    other[:, 0] += 420  # a second, smaller-area person beside: must not be picked
    other[:, :2] = (other[:, :2] - other[0, :2]) * 0.5 + other[0, :2]
    for f in range(len(k)):
        doc = {"version": 1.3, "people": []} if f == 20 else openpose_doc(k[f], [other])
        (d / f"clip_{f:012d}_keypoints.json").write_text(json.dumps(doc))
    kp = read_keypoints(d)
    assert kp.layout == "body25" and kp.xy.shape == (45, 25, 2) and np.isnan(kp.xy[20]).all()
    assert np.allclose(kp.xy[0], k[0, :, :2])  # the tracked (largest) person
    m = motion_from_keypoint_file(d, lifter=lifter)
    check_motion(m, 45)
    assert any("interpolated" in n for n in m.notes)


def test_openpose_zip_coco18_and_list(tmp_path, seq, lifter):
    names, P, uv = seq
    k = layout_array(names, uv, _COCO18)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in range(len(k)):
            zf.writestr(f"frames/x_{f:06d}_keypoints.json", json.dumps(openpose_doc(k[f])))
    (tmp_path / "q.zip").write_bytes(buf.getvalue())
    m = motion_from_keypoint_file(tmp_path / "q.zip", lifter=lifter, fps=25.0)
    check_motion(m, 45, fps=25.0)
    items = [(f"{f:04d}_keypoints.json", json.dumps(openpose_doc(k[f])).encode()) for f in reversed(range(len(k)))]
    kp = read_keypoints(items)
    assert kp.layout == "coco18" and np.allclose(kp.xy[0], k[0, :, :2])  # sorted by name


def test_npz_coco17_and_image_normalisation(tmp_path, seq, lifter):
    names, P, uv = seq
    k = layout_array(names, uv, _COCO17)[:, :, :2]
    np.savez(tmp_path / "q.npz", keypoints=k, layout="coco17", fps=30.0, width=W, height=H)
    m = motion_from_keypoint_file(tmp_path / "q.npz", lifter=lifter)
    check_motion(m, 45)
    mi = motion_from_keypoint_file(tmp_path / "q.npz", lifter=lifter, normalize="image")
    check_motion(mi, 45)
    # named joints instead of a layout; NaN = missing sample, interpolated
    k2 = k.copy()
    k2[10, 3] = np.nan
    np.savez(tmp_path / "n.npz", keypoints=k2, joint_names=np.array(_COCO17))
    kp = read_keypoints(tmp_path / "n.npz")
    assert kp.fps == 30.0 and kp.width is None
    assert to_h36m16(kp).shape == (45, 16, 2)
    check_motion(motion_from_keypoint_file(tmp_path / "n.npz", lifter=lifter), 45)


def test_lifted_pose_close_to_truth(seq, lifter):
    names, P, uv = seq
    kp = Keypoints2D(uv, tuple(names), FPS, W, H, "synthetic")
    k16 = to_h36m16(kp)
    y = lifter.lift(k16)
    # truth in the lifter's joints (head top approximated the same way), y-up
    truth = to_h36m16(Keypoints2D(P[:, :, :2], tuple(names), FPS))
    assert y.shape == (45, 16, 3)
    # the 2D reprojection of the lifted pose (orthographic, x and y) matches the input shape
    y2 = y[:, :, :2] * np.array([1, -1])
    t2 = truth - truth[:, :1]
    scale = np.linalg.norm(t2, axis=2).mean() / np.linalg.norm(y2, axis=2).mean()
    assert 0.7 < scale < 1.4
    assert np.linalg.norm(y2 * scale - t2, axis=2).mean() < 0.08


def test_bad_keypoint_files(tmp_path, lifter):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "a_keypoints.json").write_text("{not json")
    (tmp_path / "none").mkdir()
    for f in range(5):
        (tmp_path / "none" / f"{f}_keypoints.json").write_text(json.dumps({"people": []}))
    (tmp_path / "wrong").mkdir()
    (tmp_path / "wrong" / "0_keypoints.json").write_text(json.dumps({"people": [{"pose_keypoints_2d": [1, 2, 3, 4]}]}))
    np.savez(tmp_path / "nokp.npz", points=np.zeros((3, 17, 2)))
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.npz").write_bytes(b"PK\x03\x04garbage")
    short = np.tile(layout_array(list(BODY), project(body_sequence(10)[1]), _COCO17)[:, :, :2], (1, 1, 1))
    np.savez(tmp_path / "short.npz", keypoints=short[:6], layout="coco17")  # 6 frames: under the 8-frame minimum
    cases = {
        "bad": "parse_error", "none": "no_motion", "wrong": "parse_error", "nokp.npz": "parse_error",
        "empty": "empty", "garbage.npz": "parse_error", "short.npz": "no_motion", "x.csv": "unsupported_format",
    }  # fmt: skip
    for name, kind in cases.items():
        with pytest.raises(MotionError) as e:
            motion_from_keypoint_file(tmp_path / name, lifter=lifter)
        assert e.value.kind == kind, (name, e.value.kind, e.value.message)
