"""Frames of someone entering / leaving the image are dropped at the clip's ends
(estimator.trim_partly_outside, VideoOptions.edge_inside_ratio)."""

from __future__ import annotations

import numpy as np

from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator, VideoPoses
from mocap_retrieval.transforms.video.estimator import inside_fraction, trim_partly_outside


class _NoModel:
    model_path = ""


def _walker(frames=40, width=160, height=120, legs_out=False, seed=0):
    """33 landmarks spread over a 40 x 70 px body whose centre crosses the image from x = 190
    (outside, right) to x = -30 (outside, left); `legs_out`: the 10 leg points below the frame throughout."""
    rng = np.random.default_rng(seed)
    off = np.column_stack([rng.uniform(-20, 20, 33), rng.uniform(-35, 35, 33)])
    cx = np.linspace(190, -30, frames)
    image = np.zeros((frames, 33, 4), np.float32)
    image[..., 0] = cx[:, None] + off[None, :, 0]
    image[..., 1] = 60 + off[None, :, 1]
    if legs_out:
        image[:, 23:, 1] = height + 15
    image[..., 2:] = 1.0
    world = np.zeros((frames, 33, 3), np.float32)
    world[..., :2] = off[None] / 40.0
    world += 0.02 * np.sin(np.arange(frames) / 3.0)[:, None, None]
    return VideoPoses(image, world, np.ones(frames, np.float32), np.ones(frames, bool), 25.0, width, height, "walk.avi")


def test_entering_and_leaving_frames_are_dropped_the_middle_kept():
    vp = _walker()
    frac = inside_fraction(vp)
    valid, cut = trim_partly_outside(vp, 0.9)
    assert cut > 0 and not valid[0] and not valid[-1]
    first, last = np.flatnonzero(valid)[[0, -1]]
    assert frac[first] >= 0.9 and frac[last] >= 0.9
    assert (frac[:first] < 0.9).all() and (frac[last + 1:] < 0.9).all()
    assert valid[first:last + 1].all()


def test_an_interior_frame_partly_outside_is_kept():
    vp = _walker(frames=60)
    vp.image[30, :, 0] += 500  # one frame way off: inside the span, so left to gap handling
    valid, _ = trim_partly_outside(vp, 0.9)
    assert valid[30]


def test_a_clip_framed_tight_throughout_keeps_its_frames():
    vp = _walker(legs_out=True)
    vp.image[..., 0] = 80 + (vp.image[..., 0] - vp.image[..., 0].mean(axis=1, keepdims=True))  # stays centred
    assert np.median(inside_fraction(vp)) < 0.9
    valid, cut = trim_partly_outside(vp, 0.9)
    assert cut == 0 and valid.all()


def test_the_option_reaches_the_motion_and_zero_turns_it_off():
    vp = _walker()
    on = VideoPoseEstimator(model=_NoModel(), options=VideoOptions()).motion_from_poses(vp)
    off = VideoPoseEstimator(model=_NoModel(), options=VideoOptions(edge_inside_ratio=0)).motion_from_poses(vp)
    assert VideoOptions().edge_inside_ratio > 0
    _, cut = trim_partly_outside(vp, VideoOptions().edge_inside_ratio)
    assert off.positions.shape[0] == 40 and on.positions.shape[0] == 40 - cut
    assert any("partly outside the image" in n for n in on.notes)
