"""Locomotion speed (transforms/locomotion.py) and the still-camera check (transforms/video/camera.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms.locomotion import image_track_speed, motion_speed, person_height, track_speed
from mocap_retrieval.transforms.motion import Motion


def _walker(speed_mps: float, height: float = 1.7, fps: float = 30.0, seconds: float = 3.0, up: str = "y",
            fixed_root: bool = False) -> Motion:
    """A stick figure of `height` translated along the floor at `speed_mps`, legs swinging."""
    t = np.arange(int(seconds * fps)) / fps
    f = t.size
    base = np.array([[0, 1.0, 0], [0, height, 0], [-0.1, 0.0, 0], [0.1, 0.0, 0], [0, 0.5, 0]], np.float64)
    pos = np.repeat(base[None], f, axis=0)
    swing = 0.3 * np.sin(2 * np.pi * 1.8 * t)
    pos[:, 2, 2] += swing
    pos[:, 3, 2] -= swing
    pos[:, :, 2] += speed_mps * t[:, None]  # travel along z
    names = ["hips", "head", "lfoot", "rfoot", "knee"]
    if fixed_root:  # a rig whose root joint stays at the origin while the body travels (Bandai)
        pos = np.concatenate([np.zeros((f, 1, 3)), pos], axis=1)
        names = ["root"] + names
    if up == "z":  # the same figure in a z-up world
        pos = pos[:, :, [0, 2, 1]]
    return Motion(pos.astype(np.float32), fps, tuple(names), root=0, up_axis=up, format="bvh")


@pytest.mark.parametrize("speed", [0.0, 1.0, 1.36, 3.4])
def test_walker_speed_is_its_speed_in_body_heights(speed):
    s = motion_speed(_walker(speed))
    assert s == pytest.approx(speed / 1.7, abs=1e-3)


def test_speed_follows_the_up_axis_and_ignores_a_fixed_root():
    assert motion_speed(_walker(1.36, up="z")) == pytest.approx(0.8, abs=1e-3)
    assert motion_speed(_walker(1.36, fixed_root=True)) == pytest.approx(0.8, abs=1e-3)
    # the same figure at a different scale (centimetres) has the same speed in body heights
    m = _walker(1.36)
    assert motion_speed(m.replace(positions=m.positions * 100)) == pytest.approx(0.8, abs=1e-3)


def test_speed_unknown_when_too_short_or_flat():
    assert motion_speed(_walker(1.0, seconds=0.5)) is None  # no 0.5 s window pairs
    assert track_speed(np.zeros((30, 2)), 0.0, 30.0) is None
    c = np.full((60, 2), np.nan)
    c[:8] = 0
    assert track_speed(c, 1.7, 30.0) is None  # fewer than MIN_PAIRS pairs with both ends


def test_speed_of_shared_mocap_files(mocap_dir):
    import glob

    from mocap_retrieval.transforms.readers import read_motion

    jog = sorted(glob.glob(str(mocap_dir / "hdm05/*/HDM_*_jog*LeftCircle*_120.amc"))) or \
        sorted(glob.glob(str(mocap_dir / "hdm05/**/*jog*.amc"), recursive=True))
    squat = sorted(glob.glob(str(mocap_dir / "hdm05/**/*squat*.amc"), recursive=True))
    if not jog or not squat:
        pytest.skip("no HDM05 jog / squat clip in ../shared")
    s_jog = motion_speed(read_motion(jog[0]))
    s_squat = motion_speed(read_motion(squat[0]))
    assert 0.7 < s_jog < 2.0  # a jog travels about one body height per second
    assert s_squat < 0.2  # a squat stays in place


def _image_track(speed_hps: float, height_px: float = 100.0, fps: float = 25.0, frames: int = 50, grow: float = 1.0):
    """BlazePose-like image landmarks [F, 33, 4] of a person crossing the image."""
    t = np.arange(frames) / fps
    img = np.zeros((frames, 33, 4), np.float32)
    scale = np.linspace(1.0, grow, frames)
    for j in range(33):  # points spread over the height, the hips (23, 24) at mid-height
        img[:, j, 1] = 200 - height_px * scale * (j / 32.0)
    img[:, :, 0] = 50 + speed_hps * height_px * t[:, None]
    img[:, 23, 1] = img[:, 24, 1] = 200 - 0.5 * height_px * scale
    img[:, :, 2:] = 1
    return img, np.ones(frames, bool), fps


def test_image_track_speed_and_unknowns():
    img, valid, fps = _image_track(1.4)
    s, why = image_track_speed(img, valid, fps)
    assert s == pytest.approx(1.4, rel=1e-3) and why == ""
    assert person_height(img, valid) == pytest.approx(100.0)
    s, why = image_track_speed(*_image_track(1.4, grow=1.6))  # walking towards the camera: unknown
    assert s is None and "camera axis" in why
    v = valid.copy()
    v[10:] = False
    s, why = image_track_speed(img, v, fps)
    assert s is None and "too few frames" in why


def _textured_frames(shift_px_per_frame: float, frames: int = 30, size=(120, 160), person=True, flat=False):
    """Grey-textured frames whose background shifts by `shift` px per frame (a panning camera),
    with a bright 'person' box moving across; boxes per frame."""
    rng = np.random.default_rng(0)
    h, w = size
    big = rng.integers(0, 255, size=(h, w * 4), dtype=np.uint8)
    import cv2

    big = cv2.GaussianBlur(big, (0, 0), 1.5)
    if flat:
        big[:] = 128
    out, boxes = [], []
    for t in range(frames):
        x0 = int(round(shift_px_per_frame * t))
        f = np.ascontiguousarray(big[:, x0:x0 + w])
        bx = 20 + 2 * t
        if person:
            f[30:100, bx:bx + 25] = 240
        out.append(np.repeat(f[:, :, None], 3, axis=2))
        boxes.append((bx, 30, bx + 25, 100))
    return out, boxes


def test_camera_still_moving_and_unknown():
    from mocap_retrieval.transforms.video.camera import camera_motion

    frames, boxes = _textured_frames(0.0)
    still = camera_motion(frames, boxes, 25.0, 70.0)
    assert still.verdict == "still" and still.speed < 0.02
    frames, boxes = _textured_frames(2.0)  # 2 px per frame at 25 fps on a 70 px person: 0.71 heights/s
    moving = camera_motion(frames, boxes, 25.0, 70.0)
    assert moving.verdict == "moving" and moving.speed == pytest.approx(50 / 70.0, rel=0.1)
    frames, boxes = _textured_frames(2.0, flat=True)  # nothing behind the person to tell by
    flat = camera_motion(frames, boxes, 25.0, 70.0)
    assert flat.verdict == "unknown" and flat.speed is None and "texture" in flat.why


def test_video_speed_needs_a_still_camera():
    from mocap_retrieval.transforms.video.camera import video_speed

    img, valid, fps = _image_track(0.5, height_px=70.0, frames=30)
    img[:, :, 0] = np.clip(img[:, :, 0], 0, 150)
    img[:, :, 1] += -90  # inside a 160 x 120 frame
    frames, _ = _textured_frames(0.0, frames=30, person=False)  # the background only: the camera is still
    s, why, cam = video_speed(img, valid, fps, frames)
    assert cam.verdict == "still" and s == pytest.approx(0.5, rel=0.05) and why == ""
    frames, _ = _textured_frames(3.0, frames=30, person=False)
    s, why, cam = video_speed(img, valid, fps, frames)
    assert s is None and cam.verdict == "moving" and why.startswith("camera moving")


def test_kth_walk_and_jog_speeds(shared_dir, landmark_model):
    """The real clips: a still camera; the jogger faster than the walker (bench/real_video_speed.py)."""
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator, VideoStream
    from mocap_retrieval.transforms.video.camera import video_speed

    root = shared_dir / "data/video/real_labelled"
    paths = [root / "kth_person01_walking_d1_seq1.avi", root / "kth_person01_jogging_d1_seq1.avi"]
    if not all(p.exists() for p in paths):
        pytest.skip("KTH clips absent from ../shared")
    est = VideoPoseEstimator(model=landmark_model, options=VideoOptions())
    speeds = []
    for p in paths:
        vp = est.poses_from_video(p)
        frames = [f for _, f in VideoStream(p, target_fps=est.options.target_fps)]
        s, why, cam = video_speed(vp.image, vp.valid, vp.fps, frames)
        assert cam.verdict == "still", (p.name, cam)
        speeds.append(s)
    assert 0.5 < speeds[0] < 1.1 < speeds[1] < 2.0, speeds
