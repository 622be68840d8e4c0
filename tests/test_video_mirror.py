"""Mirror-averaged landmark inference for small people (pose.infer_mirror_averaged,
VideoOptions.mirror_below_px): the mirrored pass is mapped back before the mean."""

from __future__ import annotations

import numpy as np

from mocap_retrieval.transforms.video.pose import INPUT, N_POINTS, Roi, infer_mirror_averaged, run_pose
from mocap_retrieval.transforms.video.smoothing import BLAZEPOSE_NAMES

LEFT = [i for i, n in enumerate(BLAZEPOSE_NAMES) if n.startswith("left_")]
RIGHT = [BLAZEPOSE_NAMES.index("right_" + BLAZEPOSE_NAMES[i][5:]) for i in LEFT]


class _CentroidModel:
    """A mirror-equivariant fake: every landmark sits at the crop's brightness centroid, the
    person's left points `d` px to the image right of it, the right points `d` px to the left
    (as a person facing the camera), world x likewise; `bias` px is added to every x (a
    model error that the mirrored pass sees with the opposite sign)."""

    def __init__(self, d=10.0, bias=0.0):
        self.d, self.bias, self.calls = d, bias, 0

    def infer(self, crop):
        self.calls += 1
        g = crop.mean(axis=2)
        ys, xs = np.mgrid[0:INPUT, 0:INPUT] + 0.5
        cx, cy = (g * xs).sum() / g.sum(), (g * ys).sum() / g.sum()
        lm = np.zeros((N_POINTS, 5))
        lm[:, 0], lm[:, 1], lm[:, 3], lm[:, 4] = cx + self.bias, cy, 0.9, 0.9
        lm[LEFT, 0] += self.d
        lm[RIGHT, 0] -= self.d
        world = np.zeros((N_POINTS, 3))
        world[LEFT, 0], world[RIGHT, 0] = 0.1, -0.1
        world[:, 2] = 0.01 * np.arange(N_POINTS)
        world[RIGHT, 2] = world[LEFT, 2]  # a mirror keeps depth: partners share it
        return dict(landmarks=lm, world=world, presence=0.9, heatmap=np.full((64, 64, N_POINTS), -10.0))


def _image():
    img = np.zeros((120, 160, 3), np.uint8)
    img[30:100, 60:80] = 255  # a bright figure right of the frame centre
    return img


def test_an_equivariant_model_gives_the_same_answer_mirrored_or_not():
    crop = np.random.default_rng(0).uniform(size=(INPUT, INPUT, 3)).astype(np.float32)
    m = _CentroidModel()
    a = m.infer(crop)
    b = infer_mirror_averaged(m, crop, refine=False)
    assert m.calls == 3
    np.testing.assert_allclose(b["landmarks"], a["landmarks"], atol=1e-9)
    np.testing.assert_allclose(b["world"], a["world"], atol=1e-12)
    assert b["presence"] == a["presence"]


def test_a_left_right_biased_error_cancels_in_the_mean():
    crop = np.random.default_rng(1).uniform(size=(INPUT, INPUT, 3)).astype(np.float32)
    ref = _CentroidModel().infer(crop)
    got = infer_mirror_averaged(_CentroidModel(bias=6.0), crop, refine=False)
    np.testing.assert_allclose(got["landmarks"][:, 0], ref["landmarks"][:, 0], atol=1e-9)


def test_only_crops_smaller_than_the_threshold_are_mirrored():
    img = _image()
    small, large = Roi(80, 60, 100.0), Roi(80, 60, 200.0)
    for roi, mirrored in ((small, True), (large, False)):
        m = _CentroidModel()
        r = run_pose(m, img, roi, refine=False, mirror_below_px=160.0)
        assert m.calls == (2 if mirrored else 1)
        plain = run_pose(_CentroidModel(), img, roi, refine=False)
        np.testing.assert_allclose(r.image[:, :2], plain.image[:, :2], atol=1e-6)
        assert r.image[LEFT[0], 0] > r.image[RIGHT[0], 0]  # labels not exchanged by the mean
