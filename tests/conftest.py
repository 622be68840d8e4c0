"""Shared fixtures: where ../shared is, synthetic clips, and Beam runner options."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("MOCAP_RETRIEVAL_SHARED", REPO.parent / "shared"))
MOCAP = SHARED / "data" / "mocap"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "data").is_dir():
        pytest.skip(f"shared data not found at {SHARED} (tests that read real files need ../shared beside the repo)")
    return SHARED


@pytest.fixture(scope="session")
def mocap_dir(shared_dir) -> Path:
    return shared_dir / "data" / "mocap"


@pytest.fixture(scope="session")
def landmark_model_path(shared_dir) -> Path:
    """The BlazePose full landmark model of ../shared/models (skips when it is absent)."""
    path = shared_dir / "models" / "blazepose" / "pose_landmark_full.onnx"
    if not path.is_file():
        pytest.skip(f"BlazePose model not found at {path}")
    return path


@pytest.fixture(scope="session")
def landmark_model(landmark_model_path):
    """The landmark model loaded once for the session (its ONNX session is read-only)."""
    from mocap_retrieval.transforms.video import VideoPoseEstimator

    return VideoPoseEstimator(landmark_model_path).model


def random_walk_clip(frames=120, joints=15, seed=0, scale=0.01) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(frames, joints, 3)) * scale, axis=0).astype(np.float32)


def write_trc(path: Path, positions: np.ndarray, fps: float = 30.0, names=None, units="m") -> None:
    frames, joints, _ = positions.shape
    names = names or [f"M{i}" for i in range(joints)]
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{fps:.2f}\t{fps:.2f}\t{frames}\t{joints}\t{units}\t{fps:.2f}\t1\t{frames}",
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(joints)),
        "",
    ]
    for f in range(frames):
        vals = "\t".join(f"{v:.6f}" for v in positions[f].reshape(-1))
        lines.append(f"{f + 1}\t{f / fps:.5f}\t{vals}")
    path.write_text("\n".join(lines) + "\n")


# Kinect v1 joint names (a recognised skeleton family: clips get a canonical signature).
KINECT = ["HipCenter", "Spine", "ShoulderCenter", "Head", "LShoulder", "LElbow", "LWrist", "LHand",
          "RShoulder", "RElbow", "RWrist", "RHand", "LHip", "LKnee", "LAnkle", "LFoot", "RHip", "RKnee", "RAnkle", "RFoot"]  # fmt: skip


def write_keypoint_query(path: Path) -> None:
    """A synthetic OpenPose-style BODY_25 2D track, 90 frames at 30 fps, as a keypoint .npz query."""
    rng = np.random.default_rng(0)
    t = np.arange(90)[:, None] / 30.0
    base = np.array([[320, 100], [320, 160], [280, 160], [260, 220], [250, 280], [360, 160], [380, 220], [390, 280],
                     [320, 300], [300, 300], [300, 380], [300, 460], [340, 300], [340, 380], [340, 460],
                     [315, 95], [325, 95], [310, 100], [330, 100], [290, 470], [295, 470], [300, 470], [350, 470], [345, 470], [340, 470]], float)  # fmt: skip
    kp = base[None] + 20 * np.sin(2 * np.pi * t[..., None] + rng.uniform(0, 6, size=(1, 25, 1)))
    np.savez(path, keypoints=kp.astype(np.float32), layout="body25", fps=30.0, width=640, height=480)


@pytest.fixture
def clip_dir(tmp_path) -> Path:
    """A small archive: 4 good clips in two formats, one garbage file, one non-clip file."""
    d = tmp_path / "archive"
    (d / "sub").mkdir(parents=True)
    for i in range(3):
        np.save(d / f"walk_{i}.npy", random_walk_clip(seed=i))
    write_trc(d / "sub" / "kinect_0.trc", random_walk_clip(frames=90, joints=20, seed=10))
    (d / "broken.bvh").write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
    (d / "notes.csv").write_text("path,label\n")
    return d


RUNNERS = {
    "direct": [],
    "direct-multiprocess": ["--direct_running_mode=multi_processing", "--direct_num_workers=2"],
}


@pytest.fixture(params=["direct"])
def beam_args(request):
    return RUNNERS[request.param]
