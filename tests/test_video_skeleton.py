"""The video path's skeleton choices (VideoOptions.skeleton, depth_sigma_frames; estimator.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocap_retrieval.transforms.video import H36M16, VideoOptions, VideoPoseEstimator, VideoPoses
from mocap_retrieval.transforms.video.estimator import fuse_world_and_lifted, person_height_px, world_to_h36m16
from mocap_retrieval.transforms.video.smoothing import BLAZEPOSE_NAMES, poses_to_motion


class _NoModel:
    model_path = ""


class _FakeLifter:
    """Pixels -> metres (y-up, as KeypointLifter.lift answers), z from x: the plumbing only."""

    def lift(self, k16, normalize="auto", width=None, height=None):
        k = np.asarray(k16, np.float64) / 100.0
        y = np.concatenate([k, 0.5 * k[..., :1]], axis=-1)
        return (y - y[:, :1]) * np.array([1.0, -1.0, -1.0])


def _poses(frames=40, seed=0, fps=25.0, px_per_m=600.0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(1, 33, 3)) * 0.3
    t = np.arange(frames)[:, None, None] / fps
    world = (base + 0.1 * np.sin(2 * np.pi * t + rng.uniform(0, 6, size=(1, 33, 3)))).astype(np.float32)
    world[..., 2] += 0.05 * rng.normal(size=world[..., 2].shape)  # depth jitter
    image = np.zeros((frames, 33, 4), np.float32)
    image[..., :2] = 320 + px_per_m * world[..., :2]
    image[..., 2:] = 1.0
    valid = np.ones(frames, bool)
    return VideoPoses(image, world, np.ones(frames, np.float32), valid, fps, 640, 480, "synthetic.mp4")


def _est(**kw):
    return VideoPoseEstimator(model=_NoModel(), options=VideoOptions(**kw), lifter=_FakeLifter())


def test_a_large_person_keeps_the_world_skeleton_as_before():
    vp = _poses(px_per_m=600.0)
    assert person_height_px(vp) > VideoOptions().depth_smoothing_below_px
    o = VideoOptions()
    assert o.skeleton == "world"
    m = _est().motion_from_poses(vp)
    ref = poses_to_motion(vp.world, vp.valid, vp.fps, sigma_frames=o.sigma_frames, joint_names=BLAZEPOSE_NAMES)
    assert m.joint_names == BLAZEPOSE_NAMES
    np.testing.assert_array_equal(m.positions, ref.positions)


def test_depth_of_a_small_person_is_smoothed_and_nothing_else():
    small = _poses(px_per_m=120.0)
    assert person_height_px(small) < VideoOptions().depth_smoothing_below_px
    a = _est(depth_sigma_frames=0).motion_from_poses(small).positions
    b = _est().motion_from_poses(small).positions
    np.testing.assert_array_equal(a[..., :2], b[..., :2])
    jit = lambda x: np.abs(np.diff(x[..., 2], 2, axis=0)).mean()  # noqa: E731
    assert jit(b) < 0.5 * jit(a)
    # the threshold decides: 0 never smooths, inf always does (the large person too)
    np.testing.assert_array_equal(_est(depth_smoothing_below_px=0).motion_from_poses(small).positions, a)
    large = _poses(px_per_m=600.0)
    c = _est(depth_smoothing_below_px=float("inf")).motion_from_poses(large).positions
    assert jit(c) < 0.5 * jit(_est().motion_from_poses(large).positions)


def test_lifted_and_fusion_give_human36m_joints():
    vp = _poses()
    for sk in ("lifted", "fusion"):
        m = _est(skeleton=sk).motion_from_poses(vp)
        assert m.joint_names == tuple(H36M16) and m.root == 0 and m.positions.shape == (len(vp.valid), 16, 3)
        assert np.isfinite(m.positions).all()
        np.testing.assert_allclose(m.positions[:, 0], 0.0, atol=1e-6)  # hip-centred
        # y up like the world skeleton: the head is above the hip where the image has it above
        head = H36M16.index("Head")
        assert np.median(m.positions[:, head, 1]) * np.median(vp.image[:, 0, 1] - vp.image[:, 23, 1]) < 0


def test_fusion_of_a_scaled_copy_is_the_lifted_skeleton():
    vp = _poses()
    w16 = world_to_h36m16(vp.world)
    w16 = w16 - w16[:, :1]
    valid = np.ones(len(w16), bool)
    np.testing.assert_allclose(fuse_world_and_lifted(w16, 2.5 * w16, valid), 2.5 * w16, atol=1e-9)


def test_unknown_skeleton_is_refused():
    with pytest.raises(ValueError, match="skeleton"):
        _est(skeleton="stereo")


def test_real_lifter_on_reference_landmarks(shared_dir):
    """The shipped lifter on the official BlazePose 2D landmarks of a real squat clip."""
    ref_path = shared_dir / "data/video/real/reference_landmarks/pose_squats.full.json"
    lifter_dir = shared_dir / "models"
    if not ref_path.is_file():
        pytest.skip(f"no reference landmarks at {ref_path}")
    from mocap_retrieval.transforms.video import KeypointLifter, lifter_model_path

    try:
        lifter = KeypointLifter(model_dir=lifter_dir)
    except Exception as exc:  # no model there
        pytest.skip(f"no lifter model under {lifter_dir} ({lifter_model_path.__name__}: {exc})")
    ref = np.asarray(json.loads(ref_path.read_text()), np.float32)  # [65, 33, 3] x px, y px, z
    f = len(ref)
    image = np.concatenate([ref[..., :2], np.ones((f, 33, 2), np.float32)], axis=-1)
    vp = VideoPoses(image, np.full((f, 33, 3), np.nan, np.float32), np.ones(f, np.float32), np.ones(f, bool), 5.0,
                    720, 1280, "pose_squats.mp4")
    m = VideoPoseEstimator(model=_NoModel(), options=VideoOptions(skeleton="lifted"), lifter=lifter).motion_from_poses(vp)
    p = m.positions
    assert p.shape == (f, 16, 3) and np.isfinite(p).all()
    head_y = p[:, H36M16.index("Head"), 1] - p[:, 0, 1]  # y up: the head is above the hip
    assert np.median(head_y) > 0.3


def test_a_runner_seen_for_0_7_s_is_kept_and_0_4_s_is_not():
    from mocap_retrieval.transforms.motion import MotionError

    vp = _poses(frames=36, fps=30.0)  # a 1.2 s clip
    for seen, ok in ((21, True), (12, False)):  # 0.7 s / 0.4 s of it with a person (>= 50 % / < 50 %)
        valid = np.zeros(36, bool)
        valid[:seen] = True
        if seen < 18:  # keep the 50 % rule satisfied so the seconds decide: a 0.8 s clip, 0.4 s seen
            vp2 = VideoPoses(vp.image[:24], vp.world[:24], vp.presence[:24], valid[:24], 30.0, 640, 480, "s.mp4")
        else:
            vp2 = VideoPoses(vp.image, vp.world, vp.presence, valid, 30.0, 640, 480, "s.mp4")
        if ok:
            assert _est().motion_from_poses(vp2).frame_count == seen
        else:
            with pytest.raises(MotionError, match=">= 0.50 s"):
                _est().motion_from_poses(vp2)
