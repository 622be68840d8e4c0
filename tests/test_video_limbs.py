"""Per-limb left/right label repair (smoothing.fix_limb_swaps, VideoOptions.limb_swaps) and the
tracking-crop options (VideoOptions.crop_interpolation / roi_scale): off by default, validated,
and doing what they say."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator, VideoPoses
from mocap_retrieval.transforms.video.pose import ROI_SCALE, Roi, crop_roi, roi_from_alignment
from mocap_retrieval.transforms.video.smoothing import LIMB_GROUPS, fix_limb_swaps, limb_swap_frames


class _NoModel:
    model_path = ""


def _side_walker(frames=60):
    """Image landmarks of someone seen side-on: the two legs' points swing in antiphase about the
    hips (1.6 strides/s at 25 fps), the arms likewise, the rest still; world = image / 100."""
    t = np.arange(frames) / 25.0
    image = np.zeros((frames, 33, 4), np.float32)
    image[..., 0] = 80.0
    image[..., 1] = np.linspace(20, 100, 33)[None]
    image[:, 23, 0], image[:, 24, 0] = 78.0, 82.0  # hips
    swing = 15.0 * np.sin(2 * np.pi * 1.6 * t)
    for g, amp in (("legs", 1.0), ("arms", 0.6)):
        left, right = LIMB_GROUPS[g]
        for k, (a, b) in enumerate(zip(left, right)):
            image[:, a, 0] = 80 + amp * (k + 1) / len(left) * swing
            image[:, b, 0] = 80 - amp * (k + 1) / len(left) * swing
    image[..., 2:] = 1.0
    world = np.zeros((frames, 33, 3), np.float32)
    world[..., :2] = (image[..., :2] - 60.0) / 100.0
    return VideoPoses(image, world, np.ones(frames, np.float32), np.ones(frames, bool), 25.0, 160, 120, "side.avi")


def _exchange(vp, group, frames):
    left, right = (list(s) for s in LIMB_GROUPS[group])
    for a in (vp.image, vp.world):
        part = a[frames]
        part[:, left + right] = part[:, right + left]
        a[frames] = part


def test_exchanged_leg_labels_are_found_and_put_back():
    clean = _side_walker()
    vp = _side_walker()
    swapped = [5, 6, 7, 21, 40, 41]  # frames where legs are apart (not crossing)
    _exchange(vp, "legs", swapped)
    vp.valid[30] = False  # an invalid frame is skipped, neither changed nor compared
    got = limb_swap_frames(vp.image, vp.valid, LIMB_GROUPS["legs"])
    assert sorted(np.flatnonzero(got)) == swapped
    image, world, counts = fix_limb_swaps(vp.image, vp.world, vp.valid, ("legs", "arms"))
    assert counts == {"legs": len(swapped), "arms": 0}
    ok = vp.valid
    np.testing.assert_allclose(image[ok], clean.image[ok])
    np.testing.assert_allclose(world[ok], clean.world[ok])
    assert not np.shares_memory(image, vp.image)  # copies: the VideoPoses is left as it was


def test_clean_limbs_are_left_alone_and_a_whole_clip_swap_keeps_the_models_labels():
    vp = _side_walker()
    for g in LIMB_GROUPS:
        assert not limb_swap_frames(vp.image, vp.valid, LIMB_GROUPS[g]).any()
    _exchange(vp, "arms", slice(None))  # every frame: nothing to compare with, the model's labels stay
    assert not limb_swap_frames(vp.image, vp.valid, LIMB_GROUPS["arms"]).any()


def test_the_option_is_off_by_default_and_reaches_the_motion():
    assert VideoOptions().limb_swaps == ""
    vp = _side_walker()
    _exchange(vp, "legs", [10, 11, 12])
    plain = VideoPoseEstimator(model=_NoModel(), options=VideoOptions(sigma_frames=0)).motion_from_poses(vp)
    fixed = VideoPoseEstimator(model=_NoModel(), options=VideoOptions(sigma_frames=0, limb_swaps="legs")) \
        .motion_from_poses(vp)
    assert not any("re-assigned per limb" in n for n in plain.notes)
    assert any("legs 3 frames" in n for n in fixed.notes)
    knee_l, knee_r = LIMB_GROUPS["legs"][0][0], LIMB_GROUPS["legs"][1][0]
    np.testing.assert_allclose(fixed.positions[11, knee_l], plain.positions[11, knee_r], atol=1e-6)
    np.testing.assert_allclose(fixed.positions[20], plain.positions[20], atol=1e-6)  # untouched frames


def test_unknown_option_values_are_refused():
    with pytest.raises(ValueError, match="limb_swaps"):
        VideoPoseEstimator(model=_NoModel(), options=VideoOptions(limb_swaps="legs,tail"))
    with pytest.raises(ValueError, match="crop_interpolation"):
        VideoPoseEstimator(model=_NoModel(), options=VideoOptions(crop_interpolation="nearest"))


def test_crop_options_default_to_mediapipe_and_change_what_they_say():
    assert VideoOptions().crop_interpolation == "linear" and VideoOptions().roi_scale == ROI_SCALE == 1.25
    p33, p34 = np.array([50.0, 60.0]), np.array([50.0, 20.0])
    assert roi_from_alignment(p33, p34).size == pytest.approx(2 * 40 * 1.25)
    assert roi_from_alignment(p33, p34, 1.1).size == pytest.approx(2 * 40 * 1.1)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(60, 80, 3), dtype=np.uint8)  # a small person's crop is upsampled ~4x
    roi = Roi(40.0, 30.0, 64.0)
    lin, cub = crop_roi(img, roi), crop_roi(img, roi, "cubic")
    assert np.array_equal(lin, crop_roi(img, roi, "linear"))
    assert lin.shape == cub.shape == (256, 256, 3) and 0.0 <= cub.min() and cub.max() <= 1.0
    assert not np.array_equal(lin, cub)
    assert abs(float(lin.mean()) - float(cub.mean())) < 0.01  # same picture, resampled differently
