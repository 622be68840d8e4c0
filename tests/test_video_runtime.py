"""The pose model's runtime: the pruned graph (runtime.prune_onnx) and the vectorised heat-map
refinement give the outputs of the whole graph / the per-point loop."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms.video.pose import INPUT, LandmarkModel, _sigmoid, refine_from_heatmap
from mocap_retrieval.transforms.video.runtime import _fields, onnx_session, prune_onnx

OUTPUTS = ["Identity", "Identity_1", "Identity_3", "Identity_4"]


@pytest.fixture(scope="module")
def model_path(shared_dir):
    p = shared_dir / "models" / "blazepose" / "pose_landmark_full.onnx"
    if not p.is_file():
        pytest.skip(f"BlazePose model not found at {p}")
    return p


def _graph_counts(model: bytes) -> dict:
    graph = next(p for num, _, p in _fields(model) if num == 7)
    counts = {}
    for num, _, _ in _fields(graph):
        counts[num] = counts.get(num, 0) + 1
    return counts


def test_pruned_landmark_model_gives_the_same_outputs(model_path):
    whole = onnx_session(model_path)
    cut = onnx_session(model_path, outputs=OUTPUTS)
    assert [o.name for o in whole.get_outputs()] == ["Identity", "Identity_1", "Identity_2", "Identity_3", "Identity_4"]
    assert [o.name for o in cut.get_outputs()] == OUTPUTS
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.random((1, INPUT, INPUT, 3), dtype=np.float32)
        for a, b in zip(whole.run(OUTPUTS, {"input_1": x}), cut.run(OUTPUTS, {"input_1": x})):
            np.testing.assert_array_equal(a, b)
    raw = model_path.read_bytes()
    before, after = _graph_counts(raw), _graph_counts(prune_onnx(raw, OUTPUTS))
    assert after[1] < before[1] and after[12] == 4 and before[12] == 5  # fewer nodes, one output less
    # the shipped model class uses the cut graph
    assert [o.name for o in LandmarkModel(model_path).session.get_outputs()] == OUTPUTS


def test_prune_leaves_a_model_whole_when_nothing_is_dropped_or_an_output_is_missing(model_path):
    raw = model_path.read_bytes()
    assert prune_onnx(raw, OUTPUTS + ["Identity_2"]) is raw
    assert prune_onnx(raw, ["Identity", "no_such_output"]) is raw


def _refine_loop(landmarks, heatmap, kernel=7, min_conf=0.5):
    """The former per-point implementation (MediaPipe's calculator, written point by point)."""
    out = landmarks.copy()
    hm_h, hm_w, ch = heatmap.shape
    off = (kernel - 1) // 2
    conf_all = _sigmoid(heatmap)
    for i in range(min(ch, out.shape[0])):
        col, row = int(out[i, 0] / INPUT * hm_w), int(out[i, 1] / INPUT * hm_h)
        if col < 0 or col >= hm_w or row < 0 or row >= hm_h:
            continue
        r0, r1 = max(0, row - off), min(hm_h, row + off + 1)
        c0, c1 = max(0, col - off), min(hm_w, col + off + 1)
        conf = conf_all[r0:r1, c0:c1, i]
        total = float(conf.sum())
        if conf.max() >= min_conf and total > 0:
            rows, cols = np.mgrid[r0:r1, c0:c1]
            out[i, 0] = float((cols * conf).sum()) / total / hm_w * INPUT
            out[i, 1] = float((rows * conf).sum()) / total / hm_h * INPUT
    return out


def test_vectorised_heatmap_refinement_matches_the_loop():
    rng = np.random.default_rng(3)
    changed = 0
    for _ in range(50):
        # points inside, on the border and outside the crop; heat maps with and without confident peaks
        lm = (rng.random((39, 5)) * 300 - 22).astype(np.float32)
        hm = (rng.normal(size=(64, 64, 39)) * 3 - rng.uniform(0, 4)).astype(np.float32)
        a, b = _refine_loop(lm, hm), refine_from_heatmap(lm, hm)
        np.testing.assert_allclose(b, a, atol=1e-4, rtol=0)  # float32 rounding of sums up to 256 px
        changed += int((np.abs(a - lm) > 1e-3).any(axis=1).sum())
    assert changed > 100  # the refinement really moved points
    lm = np.full((39, 5), np.nan, np.float32)  # a non-finite point is left as it is
    np.testing.assert_array_equal(refine_from_heatmap(lm, hm), lm)
