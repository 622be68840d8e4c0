"""The pose model's runtime: the pruned graph (runtime.prune_onnx) gives the outputs of the whole
graph, bit for bit."""

from __future__ import annotations

import numpy as np

from mocap_retrieval.transforms.video.pose import INPUT, LandmarkModel
from mocap_retrieval.transforms.video.runtime import _fields, onnx_session, prune_onnx

OUTPUTS = ["Identity", "Identity_1", "Identity_3", "Identity_4"]


def _graph_counts(model: bytes) -> dict:
    graph = next(p for num, _, p in _fields(model) if num == 7)
    counts = {}
    for num, _, _ in _fields(graph):
        counts[num] = counts.get(num, 0) + 1
    return counts


def test_pruned_landmark_model_gives_the_same_outputs(landmark_model_path):
    whole = onnx_session(landmark_model_path)
    cut = onnx_session(landmark_model_path, outputs=OUTPUTS)
    assert [o.name for o in whole.get_outputs()] == ["Identity", "Identity_1", "Identity_2", "Identity_3", "Identity_4"]
    assert [o.name for o in cut.get_outputs()] == OUTPUTS
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.random((1, INPUT, INPUT, 3), dtype=np.float32)
        for a, b in zip(whole.run(OUTPUTS, {"input_1": x}), cut.run(OUTPUTS, {"input_1": x})):
            np.testing.assert_array_equal(a, b)
    raw = landmark_model_path.read_bytes()
    before, after = _graph_counts(raw), _graph_counts(prune_onnx(raw, OUTPUTS))
    assert after[1] < before[1] and after[12] == 4 and before[12] == 5  # fewer nodes, one output less
    # the shipped model class uses the cut graph
    assert [o.name for o in LandmarkModel(landmark_model_path).session.get_outputs()] == OUTPUTS


def test_prune_leaves_a_model_whole_when_nothing_is_dropped_or_an_output_is_missing(landmark_model_path):
    raw = landmark_model_path.read_bytes()
    assert prune_onnx(raw, OUTPUTS + ["Identity_2"]) is raw
    assert prune_onnx(raw, ["Identity", "no_such_output"]) is raw
