"""Left/right flip repair of BlazePose landmarks (transforms/video/smoothing.py)."""

import numpy as np

from mocap_retrieval.transforms.video.smoothing import (
    BLAZEPOSE_NAMES,
    fix_left_right_flips,
    left_right_permutation,
    poses_to_motion,
)


def _walk(frames=60, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(1, 33, 3)) * 0.3
    base[0, [i for i, n in enumerate(BLAZEPOSE_NAMES) if n.startswith("left_")], 0] += 0.2  # left side at +x
    base[0, [i for i, n in enumerate(BLAZEPOSE_NAMES) if n.startswith("right_")], 0] -= 0.2
    t = np.arange(frames)[:, None, None] / 30.0
    return base + 0.05 * np.sin(2 * np.pi * 1.0 * t + rng.uniform(0, 6, size=(1, 33, 3)))


def test_left_right_permutation():
    perm = left_right_permutation(BLAZEPOSE_NAMES)
    assert np.array_equal(perm[perm], np.arange(33))
    ix = BLAZEPOSE_NAMES.index
    assert perm[ix("nose")] == ix("nose") and perm[ix("left_wrist")] == ix("right_wrist")
    assert np.array_equal(left_right_permutation(("Hip", "LHip", "RHip")), [0, 1, 2])  # only left_/right_ names


def test_flipped_frames_are_swapped_back():
    x = _walk()
    perm = left_right_permutation(BLAZEPOSE_NAMES)
    bad = x.copy()
    flipped = [10, 11, 12, 30, 45]
    bad[flipped] = bad[flipped][:, perm]
    valid = np.ones(len(x), bool)
    valid[20] = False  # an invalid frame is skipped
    bad[20] = np.nan
    fixed, n = fix_left_right_flips(bad, valid)
    assert n == len(flipped)
    ok = valid.copy()
    np.testing.assert_allclose(fixed[ok], x[ok])
    # clean input is left alone; ratio 0 disables
    same, n0 = fix_left_right_flips(x, np.ones(len(x), bool))
    assert n0 == 0 and np.array_equal(same, x)
    _, off = fix_left_right_flips(bad, valid, ratio=0)
    assert off == 0
    # through poses_to_motion (smoothing off): the flips are gone and noted
    m = poses_to_motion(bad, valid, 30.0, sigma_frames=0.0, to_y_up=None)
    np.testing.assert_allclose(m.positions[12], x[12], atol=1e-6)
    assert any("left/right" in s for s in m.notes)
