"""Decoding less: frames off the sampling grid and frames the caller skips are grabbed, not
converted (decode.py); the sampled frames are the same ones as before."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.video import VideoLimits, decode_video
from mocap_retrieval.transforms.video.decode import VideoStream


def _numbered(path, n=60, fps=60.0):
    """A video whose frame i is a flat grey of value 4 * i (MJPG keeps flat frames ~exact)."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (64, 48))
    assert vw.isOpened()
    for i in range(n):
        vw.write(np.full((48, 64, 3), 4 * i, np.uint8))
    vw.release()


def _index(frame) -> int:
    return int(round(float(frame.mean()) / 4.0))


def test_sampled_frames_are_the_grid_frames(tmp_path):
    _numbered(tmp_path / "a.avi")
    every = decode_video(tmp_path / "a.avi", target_fps=0)
    assert [_index(f) for f in every.frames] == list(range(60))
    half = decode_video(tmp_path / "a.avi", target_fps=30)  # step 2: odd frames only grabbed
    assert [_index(f) for f in half.frames] == list(range(0, 60, 2)) and half.source_frames == 60
    odd = decode_video(tmp_path / "a.avi", target_fps=25)  # step 2.4: the time grid
    want = [int(np.ceil(k * 2.4 - 1e-6)) for k in range(25)]
    assert [_index(f) for f in odd.frames] == want
    np.testing.assert_allclose(odd.times, np.asarray(want) / 60.0)


def test_skip_next_yields_none_for_one_grid_frame(tmp_path):
    _numbered(tmp_path / "a.avi")
    vs = VideoStream(tmp_path / "a.avi", target_fps=30)
    got = []
    for k, (t, frame) in enumerate(vs):
        got.append((t, None if frame is None else _index(frame)))
        if k in (3, 10):
            vs.skip_next()
    assert len(got) == 30 and vs.source_frames == 60
    assert [g[1] for g in got] == [None if k in (4, 11) else 2 * k for k in range(30)]
    np.testing.assert_allclose([g[0] for g in got], np.arange(30) * 2 / 60.0)


def test_limits_still_count_skipped_frames(tmp_path):
    _numbered(tmp_path / "a.avi")
    with pytest.raises(MotionError) as e:  # frames off the grid still count as source frames
        list(VideoStream(tmp_path / "a.avi", target_fps=10, limits=VideoLimits(max_source_frames=40)))
    assert e.value.kind == "limit_exceeded"
    vs = VideoStream(tmp_path / "a.avi", target_fps=0, limits=VideoLimits(max_frames=20))
    with pytest.raises(MotionError) as e:  # skipped grid frames still count as sampled frames
        for _ in vs:
            vs.skip_next()
    assert e.value.kind == "limit_exceeded"
