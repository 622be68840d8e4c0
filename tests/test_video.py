"""Video queries: decoding, HOG, BlazePose tracking vs the official reference, bad inputs."""

from __future__ import annotations

import csv
import json
import time

import cv2
import numpy as np
import pytest

from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.video import (
    BLAZEPOSE_NAMES,
    HogPersonDetector,
    VideoLimits,
    VideoOptions,
    VideoPoseEstimator,
    decode_video,
    decode_video_bytes,
    default_model_dir,
    video_to_motion,
)
from mocap_retrieval.transforms.video.models import ENV_VAR, user_cache_dir

cv2.setNumThreads(1)


@pytest.fixture(scope="module")
def real_dir(shared_dir):
    d = shared_dir / "data" / "video" / "real"
    if not (d / "manifest.csv").is_file():
        pytest.skip(f"no real videos at {d}")
    return d


@pytest.fixture(scope="module")
def estimator(landmark_model_path):
    return VideoPoseEstimator(landmark_model_path)


def write_video(path, frames, fps=10.0, fourcc="MJPG"):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


# ---------------------------------------------------------------- model dir resolution


def test_default_model_dir_order(monkeypatch, tmp_path):
    assert default_model_dir(tmp_path) == tmp_path
    monkeypatch.setenv(ENV_VAR, str(tmp_path / "env"))
    assert default_model_dir() == tmp_path / "env"
    monkeypatch.delenv(ENV_VAR)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert user_cache_dir() == tmp_path / "xdg" / "mocap-retrieval" / "models"


# ---------------------------------------------------------------- decoding


def test_decode_sampling(tmp_path):
    frames = [np.full((48, 64, 3), i * 4, np.uint8) for i in range(60)]
    write_video(tmp_path / "a.avi", frames, fps=60.0)
    v = decode_video(tmp_path / "a.avi", target_fps=30)
    assert v.fps == pytest.approx(30.0) and len(v.frames) == 30 and v.source_frames == 60
    assert v.frames[0].shape == (48, 64, 3)
    slow = decode_video(tmp_path / "a.avi", target_fps=120)  # slower source: every frame kept
    assert slow.fps == pytest.approx(60.0) and len(slow.frames) == 60
    odd = decode_video(tmp_path / "a.avi", target_fps=25)  # non-integral step: the time grid
    assert odd.fps == 25.0 and len(odd.frames) == 25
    with pytest.raises(MotionError) as e:
        decode_video(tmp_path / "a.avi", limits=VideoLimits(max_frames=10))
    assert e.value.kind == "limit_exceeded"
    with pytest.raises(MotionError) as e:
        decode_video(tmp_path / "a.avi", limits=VideoLimits(max_pixels=1000))
    assert e.value.kind == "limit_exceeded"
    with pytest.raises(MotionError) as e:
        decode_video(tmp_path / "a.avi", limits=VideoLimits(max_file_bytes=100))
    assert e.value.kind == "limit_exceeded"


def test_decode_gif(tmp_path):
    if not hasattr(cv2, "imwriteanimation"):
        pytest.skip("this OpenCV cannot write animations")
    anim = cv2.Animation()
    anim.frames = [np.full((40, 30, 3), i * 20, np.uint8) for i in range(10)]
    anim.durations = [100] * 10
    assert cv2.imwriteanimation(str(tmp_path / "a.gif"), anim)
    v = decode_video(tmp_path / "a.gif")
    assert len(v.frames) == 10 and v.fps == pytest.approx(10.0)


def test_bad_files(tmp_path):
    (tmp_path / "garbage.mp4").write_bytes(np.random.default_rng(0).bytes(5000))
    (tmp_path / "zero.mp4").write_bytes(b"")
    cases = {"garbage.mp4": "parse_error", "zero.mp4": "empty", "missing.mp4": "io_error"}
    for name, kind in cases.items():
        with pytest.raises(MotionError) as e:
            decode_video(tmp_path / name)
        assert e.value.kind == kind, (name, e.value)
        assert name in e.value.message
    with pytest.raises(MotionError) as e:
        decode_video_bytes(b"abc", "notes.txt")
    assert e.value.kind == "unsupported_format"
    with pytest.raises(MotionError) as e:
        decode_video_bytes(b"\x00" * 100, "clip.mp4")
    assert e.value.kind == "parse_error" and "clip.mp4" in e.value.message


def test_no_person_video(tmp_path, estimator):
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 255, (120, 160, 3), dtype=np.uint8) for _ in range(12)]
    frames += [np.full((120, 160, 3), 128, np.uint8)] * 12
    write_video(tmp_path / "noise.avi", frames, fps=10.0)
    with pytest.raises(MotionError) as e:
        estimator.motion_from_video(tmp_path / "noise.avi")
    assert e.value.kind == "no_motion" and "person" in e.value.message


def test_too_short_video(tmp_path, real_dir, estimator):
    v = decode_video(real_dir / "tfjs_pose_squats.mp4")  # 5 fps
    small = [cv2.cvtColor(cv2.resize(f, (360, 640)), cv2.COLOR_RGB2BGR) for f in v.frames[:4]]
    write_video(tmp_path / "short.avi", small, fps=5.0)  # 0.8 s, a person in every frame
    with pytest.raises(MotionError) as e:
        estimator.motion_from_video(tmp_path / "short.avi")
    assert e.value.kind == "no_motion" and "need >= 8 frames" in e.value.message


# ---------------------------------------------------------------- HOG


def _ref_squats(real_dir):
    ref = np.asarray(json.loads((real_dir / "reference_landmarks" / "pose_squats.full.json").read_text()))
    assert ref.shape == (65, 33, 3)  # per frame, 33 x (x px, y px, z)
    return ref


def test_hog_on_real_frames(real_dir):
    rows = {r["path"]: r for r in csv.DictReader(open(real_dir / "manifest.csv"))}
    det = HogPersonDetector()
    times = []
    found = {}
    for name in ["tfjs_pose_squats.mp4", "torchvision_gallery_basketball.mp4", "sports2d_demo/demo.mp4"]:
        v = decode_video(real_dir / name, target_fps=2)
        assert (v.width, v.height) == (int(rows[name]["width"]), int(rows[name]["height"]))
        hits = 0
        for f in v.frames[:3]:
            t = time.perf_counter()
            box = det.detect(f)
            times.append(time.perf_counter() - t)
            hits += box is not None
        found[name] = hits
    assert all(h >= 2 for h in found.values()), found
    # the squats box holds the reference person's hip centre
    ref = _ref_squats(real_dir)
    v = decode_video(real_dir / "tfjs_pose_squats.mp4")
    x, y, w, h = det.detect(v.frames[0])
    hip = ref[0, 23:25, :2].mean(axis=0)
    assert x <= hip[0] <= x + w and y <= hip[1] <= y + h
    print(f"HOG median {1000 * np.median(times):.0f} ms/frame")


# ---------------------------------------------------------------- pose + tracking


def test_pose_vs_official_reference(real_dir, estimator):
    ref = _ref_squats(real_dir)
    vp = estimator.poses_from_video(real_dir / "tfjs_pose_squats.mp4")
    assert vp.image.shape == (65, 33, 4) and vp.world.shape == (65, 33, 3) and vp.valid.all()
    assert (vp.presence > 0.5).all()
    height = float((ref[:, :, 1].max(axis=1) - ref[:, :, 1].min(axis=1)).max())
    d = np.linalg.norm(vp.image[:, :, :2] - ref[:, :, :2], axis=2)
    frac = float(np.median(d)) / height
    print(f"median landmark difference {np.median(d):.2f} px = {frac:.4f} of the person height "
          f"({height:.0f} px); pose {vp.timings['pose_ms_per_frame']:.1f} ms/frame; HOG runs {vp.detections}")  # fmt: skip
    assert frac <= 0.02
    # tracking: HOG ran once (first frame), the model's own points did the rest
    assert vp.detections == 1
    m = estimator.motion_from_poses(vp)
    assert m.format == "video" and m.joint_names == BLAZEPOSE_NAMES and m.root is None and m.fps == 5.0
    p = m.positions
    assert p.shape == (65, 33, 3) and p.dtype == np.float32 and m.up_axis == "y"
    # y up: the nose is above the ankles; hip-centred
    assert (p[:, 0, 1] > p[:, 27, 1] + 0.5).all()
    assert np.abs(p[:, 23:25].mean(axis=1)).max() < 0.05


def test_tracking_keeps_one_person(real_dir, estimator):
    est = VideoPoseEstimator(model=estimator.model, options=VideoOptions(first_frames=60))
    vp = est.poses_from_video(real_dir / "sports2d_demo" / "demo.mp4")
    assert len(vp.valid) == 60 and vp.valid.mean() > 0.9
    hip = vp.image[:, 23:25, :2].mean(axis=1)
    ok = vp.valid[1:] & vp.valid[:-1]
    jumps = np.linalg.norm(np.diff(hip, axis=0), axis=1)[ok]
    # the other person is far away in the frame; a switch would jump by hundreds of pixels
    assert jumps.max() < 0.05 * vp.width, jumps.max()
    size = np.ptp(vp.image[vp.valid, :, 1], axis=1)
    assert np.median(size) > 100
    print(f"sports2d: valid {vp.valid.mean():.2f}, max hip jump {jumps.max():.1f} px, HOG runs {vp.detections}")


def test_video_to_motion_api(real_dir, estimator, tmp_path):
    src = real_dir / "tfjs_pose_squats.mp4"
    m = video_to_motion(src, session=estimator, target_fps=2.5)
    assert m.fps == pytest.approx(2.5) and m.frame_count == 33 and m.joint_count == 33
    m2 = estimator.motion_from_bytes(src.read_bytes()[:], "query.mp4")
    assert m2.source == "query.mp4" and m2.frame_count == 65
