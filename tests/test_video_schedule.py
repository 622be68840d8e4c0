"""Detection schedule and early stop of the video path (track.py / estimator.py)."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator
from mocap_retrieval.transforms.video.track import PoseTracker


def _nobody(path, frames=48, size=(320, 240)):
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, size)
    rng = np.random.default_rng(0)
    for _ in range(frames):
        w.write(rng.integers(100, 140, (size[1], size[0], 3)).astype(np.uint8))
    w.release()


class _Nobody:
    """A detector that finds nobody (counts its calls)."""

    calls = 0

    def detect(self, image, prefer=None):
        self.calls += 1
        return None

    def detect_all(self, image):
        self.calls += 1
        return np.zeros((0, 4)), np.zeros(0)


def test_schedule_backs_off_after_misses_and_zero_keeps_every_frame(landmark_model):
    img = np.full((64, 64, 3), 128, np.uint8)
    for skip_max, expected in ((0, 40), (15, None)):
        det = _Nobody()
        tr = PoseTracker(landmark_model, det, full_frame_fallback=False, miss_skip_max=skip_max)
        out = [tr.step(img) for _ in range(40)]
        assert all(o is None for o in out)
        if expected is not None:
            assert det.calls == expected and tr.skipped == 0
        else:  # tries at frames 1, 3, 6, 11, 20, 36: waits 1, 2, 4, 8, 15
            assert det.calls == 6 and tr.skipped == 34


def test_no_person_video_same_error_fewer_detections(landmark_model, tmp_path):
    p = tmp_path / "nobody.mp4"
    _nobody(p)
    old = VideoPoseEstimator(model=landmark_model, options=VideoOptions(miss_skip_max=0, early_stop=False))
    new = VideoPoseEstimator(model=landmark_model)
    a, b = old.poses_from_video(p), new.poses_from_video(p)
    assert a.detections == 48 and len(a.valid) == 48
    assert b.detections < 16 and len(b.valid) < 48  # (the full-frame model may see a 'person' in noise)
    assert any("stopped after" in n for n in b.notes)
    kinds = []
    for est, vp in ((old, a), (new, b)):
        with pytest.raises(MotionError) as e:
            est.motion_from_poses(vp)
        kinds.append(e.value.kind)
    assert kinds[0] == kinds[1] == "no_motion"


def test_person_video_landmarks_unchanged(landmark_model, shared_dir):
    path = shared_dir / "data" / "video" / "real" / "tfjs_pose_squats.mp4"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    opts = dict(first_frames=30)
    a = VideoPoseEstimator(model=landmark_model, options=VideoOptions(miss_skip_max=0, early_stop=False, **opts)).poses_from_video(path)
    b = VideoPoseEstimator(model=landmark_model, options=VideoOptions(**opts)).poses_from_video(path)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.image[a.valid], b.image[b.valid])


def test_a_runner_entering_the_frame_is_tracked_back_to_where_it_came_in(landmark_model, shared_dir):
    """KTH jogging: the runner enters during the detection back-off; tracking back from the
    first acquisition recovers the frames before it, and the clip passes the 50 % rule that it
    failed without (44 % of its frames)."""
    path = shared_dir / "data" / "video" / "real_labelled" / "kth_person01_jogging_d1_seq4.avi"
    if not path.is_file():
        pytest.skip(f"{path} not found")
    off = VideoPoseEstimator(model=landmark_model, options=VideoOptions(track_back_frames=0))
    on = VideoPoseEstimator(model=landmark_model)
    assert on.options.track_back_frames > 0
    a, b = off.poses_from_video(path), on.poses_from_video(path)
    assert len(a.valid) == len(b.valid)
    first_a, first_b = int(np.argmax(a.valid)), int(np.argmax(b.valid))
    assert first_b < first_a - 3  # earlier frames found
    assert b.valid[first_b:first_a].all() and b.detections == a.detections  # no extra detector runs
    # the forward pass is untouched: frames found without tracking back are bit-identical
    np.testing.assert_array_equal(a.image[a.valid], b.image[a.valid])
    np.testing.assert_array_equal(a.world[a.valid], b.world[a.valid])
    assert any("tracked backwards" in n for n in b.notes)
    with pytest.raises(MotionError) as e:
        off.motion_from_poses(a)
    assert e.value.kind == "no_motion"
    m = on.motion_from_poses(b)
    assert m.positions.shape[0] >= 0.5 * len(b.valid)  # (the first frames, half inside the image, are dropped)


def test_track_back_without_a_tracked_person_finds_nothing(landmark_model):
    tr = PoseTracker(landmark_model, _Nobody(), full_frame_fallback=False)
    img = np.full((64, 64, 3), 128, np.uint8)
    assert tr.step(img) is None
    assert tr.track_back([img, img]) == [None, None]
