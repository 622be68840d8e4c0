"""Tracking that stays on the main actor (track.py "Several people", VideoOptions.single_person)."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator
from mocap_retrieval.transforms.video.decode import decode_video
from mocap_retrieval.transforms.video.pose import Roi
from mocap_retrieval.transforms.video.track import PoseTracker


class _NoDetector:
    def detect_all(self, image):
        return np.zeros((0, 4)), np.zeros(0)


def test_consistency_gate_size_and_distance_growing_with_time_lost():
    tr = PoseTracker(None, _NoDetector(), fps=10.0)
    assert tr.consistent(Roi(0, 0, 100))  # nobody followed yet: anyone
    tr.followed, tr.max_size = Roi(500, 300, 200), 200.0
    assert tr.consistent(Roi(560, 300, 210), lost=1)
    assert not tr.consistent(Roi(500, 300, 320), lost=1)  # 1.6x the size
    assert not tr.consistent(Roi(500, 300, 120), lost=1)
    assert not tr.consistent(Roi(650, 300, 200), lost=1)  # 0.75 sides away after 0.1 s
    assert tr.consistent(Roi(650, 300, 200), lost=4)  # ... fine after 0.4 s
    assert not tr.consistent(Roi(720, 300, 200), lost=1000)  # never more than one side away
    tr.max_size = 400.0  # seen larger before (standing; now lying down): up to 1.5x that
    assert tr.consistent(Roi(500, 300, 580), lost=1) and not tr.consistent(Roi(500, 300, 620), lost=1)


@pytest.fixture(scope="module")
def squat_frames(shared_dir):
    path = shared_dir / "data" / "video" / "real" / "tfjs_pose_squats.mp4"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    return decode_video(path).frames  # 720 x 1280 portrait, one person, 5 fps


def _two_people(frames, n, a_absent=()):
    """Synthetic two-person frames (1280 x 720): the squatter at half size on the left (A, the
    larger one) and the same clip 8 frames later at 0.35 size on the right (B); A is replaced
    by the background grey in the frames `a_absent`."""
    import cv2

    out = []
    for k in range(n):
        canvas = np.full((720, 1280, 3), 120, np.uint8)
        a = cv2.resize(frames[k % len(frames)], (360, 640), interpolation=cv2.INTER_AREA)
        b = cv2.resize(frames[(k + 8) % len(frames)], (252, 448), interpolation=cv2.INTER_AREA)
        if k not in a_absent:
            canvas[40:680, 40:400] = a
        canvas[200:648, 980:1232] = b
        out.append(canvas)
    return out


def _hip_x(fp):
    return float(fp.image[[23, 24], 0].mean())


def test_two_people_the_larger_is_followed_and_never_switched_to_the_other(landmark_model, squat_frames):
    absent = set(range(10, 20))
    frames = _two_people(squat_frames, 26, absent)
    poses = {}
    for rule in (True, False):
        tr = PoseTracker(landmark_model, fps=5.0, single_person=rule)
        poses[rule] = [tr.step(f) for f in frames]
    new, old = poses[True], poses[False]
    assert all(new[k] is not None and _hip_x(new[k]) < 400 for k in range(10))  # A from the first frame
    assert all(new[k] is None for k in absent)  # A gone: gaps, not B
    back = [k for k in range(20, 26) if new[k] is not None]
    assert back and all(_hip_x(new[k]) < 400 for k in back)  # A re-acquired where they were lost
    # the former rule takes B while A is away (what the main-actor rule prevents)
    assert any(old[k] is not None and _hip_x(old[k]) > 900 for k in absent)


def test_sports2d_demo_stays_on_the_first_person(landmark_model, shared_dir):
    """The sports2d demo: a man on a roof from the first frame (arms, a back flip at ~frame 165),
    a woman walking through the lower half from ~frame 50. The former rule switched to the
    walker after the flip (frame 169); the main-actor rule keeps the man and leaves the rest
    of the clip as gaps."""
    path = shared_dir / "data" / "video" / "real" / "sports2d_demo" / "demo.mp4"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    opts = dict(first_frames=185, early_stop=False)
    new = VideoPoseEstimator(model=landmark_model, options=VideoOptions(**opts)).poses_from_video(path)
    old = VideoPoseEstimator(model=landmark_model, options=VideoOptions(single_person=False, **opts)).poses_from_video(path)
    hip_y = lambda vp: vp.image[vp.valid][:, [23, 24], 1].mean(axis=1)  # noqa: E731
    assert new.valid[:150].all() and (hip_y(new) < 500).all()  # the roof (the walker's hips are at y ~740)
    assert (hip_y(old) > 600).sum() >= 10  # the former rule's switch
    np.testing.assert_array_equal(old.image[:150], new.image[:150])  # the same person, the same poses before it
