"""Invariants of the motion signature (small synthetic motions)."""

import numpy as np
import pytest

from mocap_retrieval.transforms.motion import Motion, MotionError
from mocap_retrieval.schemas.signatures import SIGNATURE_CONFIGS
from mocap_retrieval.transforms.signature import (
    FEATURE_NAMES,
    N_FEATURES,
    compute_signature,
    resample,
)


def smooth_motion(frames=240, joints=12, fps=120.0, seed=0):
    """Joints on a rigid-ish chain, each moving on its own smooth sinusoid."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / fps
    base = rng.normal(size=(1, joints, 3)) * 0.3
    amp = rng.uniform(0.02, 0.2, size=(1, joints, 3))
    freq = rng.uniform(0.3, 2.0, size=(1, joints, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(1, joints, 3))
    x = base + amp * np.sin(2 * np.pi * freq * t + phase)
    return Motion(x.astype(np.float32), fps, [f"j{i}" for i in range(joints)], root=0)


def rot_y(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@pytest.mark.parametrize("config", ["paper", "generic"])
def test_shape_and_features(config):
    m = smooth_motion()
    sig = compute_signature(m, config)
    t = m.joint_count * (m.joint_count - 1) // 2
    assert sig.features.shape == (t, N_FEATURES) == (66, 22)
    assert len(FEATURE_NAMES) == 22
    assert sig.features.dtype == np.float32
    assert np.all(np.diff(sig.s) >= 0), "rows must be in ascending s"
    assert 0 <= sig.s.min() and sig.s.max() <= 1.0 + 1e-6
    assert sig.histogram.shape == (SIGNATURE_CONFIGS[config].histogram_bins,)
    assert abs(float(sig.histogram.sum()) - 1.0) < 1e-5
    assert np.isfinite(sig.features).all()


@pytest.mark.parametrize("config", ["paper", "generic"])
def test_translation_and_vertical_rotation_invariance(config):
    m = smooth_motion()
    moved = m.replace(positions=(m.positions.astype(np.float64) @ rot_y(1.1).T + [3.0, 0.5, -2.0]).astype(np.float32))
    a, b = compute_signature(m, config).features, compute_signature(moved, config).features
    scale = np.abs(a).max(axis=0) + 1e-6
    assert np.max(np.abs(a - b) / scale) < 1e-3


def test_joint_order_invariance():
    m = smooth_motion(joints=10)
    perm = np.r_[0, np.random.default_rng(3).permutation(np.arange(1, 10))]  # root stays the root
    shuffled = Motion(m.positions[:, perm], m.fps, [m.joint_names[i] for i in perm], root=0)
    a, b = compute_signature(m, "paper"), compute_signature(shuffled, "paper")
    np.testing.assert_allclose(a.features, b.features, rtol=1e-4, atol=1e-6)
    np.testing.assert_array_equal(a.histogram, b.histogram)


def test_frame_rate_stability():
    """The same motion sampled at 120 and 60 fps gives nearly the same per-second statistics."""
    hi = smooth_motion(frames=480, fps=120.0)
    lo = hi.replace(positions=hi.positions[::2], fps=60.0)
    for config in ("paper", "generic"):
        a, b = compute_signature(hi, config).features, compute_signature(lo, config).features
        # Relative to each feature's spread over pairs: the scale the distance sees.
        rel = np.abs(a - b).mean(axis=0) / (a.std(axis=0) + 1e-9)
        assert rel.max() < 0.1, (config, dict(zip(FEATURE_NAMES, rel.round(3))))


def test_resample_linear():
    x = np.arange(13, dtype=np.float64)[:, None, None] * np.ones((1, 2, 3))
    y = resample(x, 120.0, 30.0)
    np.testing.assert_allclose(y[:, 0, 0], [0, 4, 8, 12])


def test_no_motion_is_an_error():
    x = np.ones((100, 5, 3), np.float32) * np.arange(5)[None, :, None]
    with pytest.raises(MotionError) as e:
        compute_signature(Motion(x, 30.0, list("abcde"), root=0), "paper")
    assert e.value.kind == "no_motion"


def test_too_few_frames_is_an_error():
    m = smooth_motion(frames=4)
    with pytest.raises(MotionError) as e:
        compute_signature(m, "paper")
    assert e.value.kind == "no_motion"


def test_rigid_skeleton_floor_makes_s_topological():
    """Constant bone lengths: all MST weights hit the floor, s = hop count / (J - 1)."""
    frames, fps = 120, 30.0
    t = np.arange(frames) / fps
    chain = np.zeros((frames, 4, 3))
    ang = np.zeros(frames)
    for k in range(1, 4):  # a chain of unit bones, each joint bending on its own rhythm
        ang = ang + 0.6 * np.sin(2 * np.pi * (0.5 + 0.4 * k) * t + k)
        chain[:, k, 0] = chain[:, k - 1, 0] + np.cos(ang)
        chain[:, k, 1] = chain[:, k - 1, 1] + np.sin(ang)
    m = Motion(chain.astype(np.float32), fps, list("abcd"), root=0)
    sig = compute_signature(m, "paper")
    np.testing.assert_allclose(np.sort(sig.s), np.sort([1, 2, 3, 1, 2, 1]) / 3.0, atol=1e-6)


def test_canonical_layout_by_names():
    names = ["HipCenter", "Spine", "ShoulderCenter", "Head", "LShoulder", "LElbow", "LWrist", "LHand",
             "RShoulder", "RElbow", "RWrist", "RHand", "LHip", "LKnee", "LAnkle", "LFoot", "RHip", "RKnee", "RAnkle", "RFoot"]  # fmt: skip
    m = smooth_motion(joints=len(names))
    m = Motion(m.positions, m.fps, names, root=None)
    sig = compute_signature(m, "canonical")
    assert sig.features.shape == (120, 22)
    unnamed = Motion(m.positions, m.fps, [f"m{i}" for i in range(len(names))])
    with pytest.raises(MotionError):
        compute_signature(unnamed, "canonical")


def test_large_marker_set_is_chunked_and_finite():
    m = smooth_motion(frames=300, joints=60)
    sig = compute_signature(m, SIGNATURE_CONFIGS["paper"].__class__("small-chunks", pair_chunk_elements=5000))
    ref = compute_signature(m, "paper")
    np.testing.assert_allclose(sig.features, ref.features, rtol=1e-5, atol=1e-6)
