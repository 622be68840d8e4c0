"""The compiled minimum spanning tree + tree paths (transforms/_graph_kernels.py) give scipy's
result bit for bit: the same tree (scipy's Kruskal breaks ties by a stable sort of the CSR
order), the same total (same array summed) and the same path sums, on graphs with many tied
weights, coincident points, missing edges and disconnected parts; and the shape function of
real and synthetic clips is the same array on both paths."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from mocap_retrieval.transforms import _kernels, signature
from mocap_retrieval.transforms.motion import Motion, MotionError
from mocap_retrieval.transforms.readers import read_motion

needs_numba = pytest.mark.skipif(not _kernels.available(), reason="numba is not installed: only the scipy path exists")


def _scipy(graph, pairs):
    from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path

    tree = minimum_spanning_tree(graph)
    return tree.data, float(tree.sum()), shortest_path(tree, method="D", directed=False)[pairs[:, 0], pairs[:, 1]]


def _graphs(seed: int, count: int):
    rng = np.random.default_rng(seed)
    for trial in range(count):
        n = int(rng.integers(2, 50))
        pairs = np.stack(np.triu_indices(n, k=1), axis=1)
        if trial % 3 == 0:  # a subset of the pairs: missing edges, sometimes disconnected parts
            pairs = pairs[rng.random(len(pairs)) < 0.4]
            if not len(pairs):
                continue
        kind = trial % 5
        if kind == 0:
            w = rng.random(len(pairs))
        elif kind == 1:  # few distinct values: ties everywhere (the 1e-4 floor's multiples)
            w = rng.integers(1, 4, len(pairs)) * 1e-4
        elif kind == 2:  # every weight equal
            w = np.full(len(pairs), 1e-4)
        elif kind == 3:  # rounded: ties among otherwise ordered weights
            w = np.round(rng.random(len(pairs)), 2) + 1e-4
        else:  # some entries zero: "no edge" to scipy
            w = rng.random(len(pairs)) * (rng.random(len(pairs)) < 0.7)
        graph = np.zeros((n, n))
        graph[pairs[:, 0], pairs[:, 1]] = w
        yield graph, pairs


@needs_numba
def test_tree_paths_bit_identical_to_scipy_with_ties_and_missing_edges():
    from mocap_retrieval.transforms._graph_kernels import tree_paths

    checked = 0
    for graph, pairs in _graphs(0, 600):
        ref_w, ref_total, ref_len = _scipy(graph, pairs)
        tree_w, lengths = tree_paths(graph, pairs[:, 0], pairs[:, 1])
        np.testing.assert_array_equal(tree_w, ref_w)  # same edges, same (CSR) order
        assert float(np.sum(tree_w)) == ref_total
        np.testing.assert_array_equal(lengths, ref_len)  # inf where disconnected, as scipy
        checked += 1
    assert checked > 500


@needs_numba
def test_tree_paths_tie_breaking_is_scipys_not_any_mst():
    """Four points, every edge weight equal: any spanning tree is minimal, but scipy's is the
    star from point 0 (the first row-major edges); the kernel must pick the same one."""
    from mocap_retrieval.transforms._graph_kernels import tree_paths

    graph = np.triu(np.full((4, 4), 0.5), k=1)
    pairs = np.stack(np.triu_indices(4, k=1), axis=1)
    tree_w, lengths = tree_paths(graph, pairs[:, 0], pairs[:, 1])
    ref_w, _, ref_len = _scipy(graph, pairs)
    np.testing.assert_array_equal(lengths, ref_len)
    np.testing.assert_array_equal(lengths, [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])  # the star
    assert len(tree_w) == 3


def _duplicate_point_clip(seed=4):
    """Points 1 and 2 coincide with point 0 (a marker set with duplicated markers): their pair
    distances have zero std, so the MST weights hit the floor and tie."""
    rng = np.random.default_rng(seed)
    t = np.arange(120)[:, None, None] / 60.0
    x = rng.normal(size=(1, 10, 3)) * 0.3 + 0.1 * np.sin(2 * np.pi * rng.uniform(0.3, 2, (1, 10, 3)) * t)
    x[:, 1] = x[:, 0]
    x[:, 2] = x[:, 0]
    x[:, 5] = x[:, 4] + 0.05  # rigidly attached: another zero-std pair
    return Motion(x.astype(np.float32), 60.0, [f"m{i}" for i in range(10)], root=None)


@needs_numba
@pytest.mark.parametrize("config", ["paper", "generic"])
def test_shape_function_same_array_on_both_paths_with_duplicate_points(monkeypatch, config):
    motion = _duplicate_point_clip()
    cfg = signature._resolve(config)
    x, fps = signature.prepare_positions(motion.positions, motion.fps, cfg, motion.root)
    pairs = np.stack(np.triu_indices(x.shape[1], k=1), axis=1).astype(np.int32)
    monkeypatch.setenv(_kernels.ENV, "numba")
    stats = signature._pair_statistics(x, fps, pairs, cfg.pair_chunk_elements)
    weights = stats[:, signature._D_STD - 1]
    assert (np.maximum(weights, cfg.weight_floor_m) == cfg.weight_floor_m).sum() >= 3  # ties at the floor
    compiled = signature._shape_function(weights, pairs, x.shape[1], cfg.weight_floor_m)
    monkeypatch.setenv(_kernels.ENV, "numpy")
    reference = signature._shape_function(weights, pairs, x.shape[1], cfg.weight_floor_m)
    np.testing.assert_array_equal(compiled, reference)


@needs_numba
def test_shape_function_zero_tree_raises_on_both_paths(monkeypatch):
    pairs = np.stack(np.triu_indices(3, k=1), axis=1).astype(np.int32)
    for mode in ("numba", "numpy"):
        monkeypatch.setenv(_kernels.ENV, mode)
        with pytest.raises(MotionError):
            signature._shape_function(np.zeros(3), pairs, 3, 0.0)


@needs_numba
def test_shape_function_same_array_on_real_clips(monkeypatch, mocap_dir):
    files = sorted(glob.glob(os.path.join(mocap_dir, "cmu", "*.bvh")))[:2] + sorted(
        glob.glob(os.path.join(mocap_dir, "hdm05", "*", "*.amc")))[:2] + sorted(
        glob.glob(os.path.join(mocap_dir, "utd_mhad", "*.trc")))[:2]
    if not files:
        pytest.skip(f"no clips under {mocap_dir}")
    monkeypatch.setenv(_kernels.ENV, "numba")
    checked = 0
    for f in files:
        motion = read_motion(f)
        for config in ("paper", "generic"):
            cfg = signature._resolve(config)
            x, fps = signature.prepare_positions(motion.positions, motion.fps, cfg, motion.root)
            pairs = np.stack(np.triu_indices(x.shape[1], k=1), axis=1).astype(np.int32)
            weights = signature._pair_statistics(x, fps, pairs, cfg.pair_chunk_elements)[:, signature._D_STD - 1]
            got = signature._shape_function(weights, pairs, x.shape[1], cfg.weight_floor_m)
            monkeypatch.setenv(_kernels.ENV, "numpy")
            want = signature._shape_function(weights, pairs, x.shape[1], cfg.weight_floor_m)
            monkeypatch.setenv(_kernels.ENV, "numba")
            np.testing.assert_array_equal(got, want)
            checked += 1
    assert checked == 2 * len(files)


def test_everything_runs_without_numba():
    """With numba not importable the new kernel modules import and the numpy path (scipy's
    tree, np.gradient, the einsum FK) computes signatures of a synthetic clip."""
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['numba'] = None\n"
        "import numpy as np\n"
        "from mocap_retrieval.transforms import _kernels, _graph_kernels, _reader_kernels, _signature_kernels\n"
        "assert not _kernels.available() and not _kernels.enabled()\n"
        "from mocap_retrieval.transforms.motion import Motion\n"
        "from mocap_retrieval.transforms.signature import compute_signatures\n"
        "x = np.cumsum(np.random.default_rng(0).normal(size=(90, 6, 3)) * 0.01, axis=0).astype(np.float32)\n"
        "sigs = compute_signatures(Motion(x, 30.0, tuple(f'j{i}' for i in range(6)), root=0), ('paper', 'generic'))\n"
        "assert all(v.rows == 15 for v in sigs.values()), sigs\n"
        "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
