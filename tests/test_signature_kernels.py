"""The compiled derivatives (transforms/_signature_kernels.py) are bit for bit the numpy path's
np.gradient twice + float32 casts, on synthetic and real clips and the shortest clips."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from mocap_retrieval.transforms import _kernels, signature
from mocap_retrieval.transforms.readers import read_motion

needs_numba = pytest.mark.skipif(not _kernels.available(), reason="numba is not installed: only the numpy path exists")


def _numpy(x, dt):
    p = np.ascontiguousarray(np.transpose(x, (2, 1, 0)))
    vel = np.gradient(p, dt, axis=2)
    acc = np.gradient(vel, dt, axis=2)
    return p.astype(np.float32), vel.astype(np.float32), acc.astype(np.float32)


def _same(x, dt):
    from mocap_retrieval.transforms._signature_kernels import derivatives

    for got, want in zip(derivatives(x, dt), _numpy(x, dt)):
        assert got.shape == want.shape and got.dtype == want.dtype == np.float32
        assert got.tobytes() == want.tobytes()


@needs_numba
@pytest.mark.parametrize("frames,joints,fps", [(2, 2, 30.0), (3, 5, 120.0), (8, 16, 30.0), (917, 38, 120.0), (64, 3, 29.97)])
def test_derivatives_bit_identical_synthetic(frames, joints, fps):
    rng = np.random.default_rng(frames)
    x = np.cumsum(rng.normal(size=(frames, joints, 3)), axis=0) * 10 ** rng.uniform(-3, 2)
    _same(x, 1.0 / fps)


@needs_numba
def test_derivatives_bit_identical_real(mocap_dir):
    files = sorted(glob.glob(os.path.join(mocap_dir, "cmu", "*.bvh")))[:2] + sorted(
        glob.glob(os.path.join(mocap_dir, "hdm05", "*", "*.amc")))[:2] + sorted(
        glob.glob(os.path.join(mocap_dir, "utd_mhad", "*.trc")))[:2]
    if not files:
        pytest.skip(f"no clips under {mocap_dir}")
    for f in files:
        m = read_motion(f)
        for config in ("paper", "generic"):
            cfg = signature._resolve(config)
            x, fps = signature.prepare_positions(m.positions, m.fps, cfg, m.root)
            _same(x, 1.0 / fps)


@needs_numba
def test_pair_statistics_same_on_both_preparations(monkeypatch):
    """The whole compiled _pair_statistics equals the compiled kernel fed numpy's arrays."""
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(size=(200, 12, 3)) * 0.01, axis=0)
    pairs = np.stack(np.triu_indices(12, k=1), axis=1).astype(np.int32)
    monkeypatch.setenv(_kernels.ENV, "numba")
    got = signature._pair_statistics(x, 120.0, pairs, 1 << 20)
    want = _kernels.pair_statistics(*_numpy(x, 1.0 / 120.0), pairs)
    assert got.tobytes() == want.tobytes()


@needs_numba
def test_one_frame_fails_alike_on_both_paths(monkeypatch):
    """A single frame (possible after resampling a very short clip) gets numpy's error on both."""
    x = np.zeros((1, 4, 3))
    pairs = np.stack(np.triu_indices(4, k=1), axis=1).astype(np.int32)
    errors = []
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_kernels.ENV, mode)
        with pytest.raises(ValueError) as info:
            signature._pair_statistics(x, 30.0, pairs, 1 << 20)
        errors.append(str(info.value))
    assert errors[0] == errors[1]


@needs_numba
@pytest.mark.parametrize("bins", [1, 7, 20, 64])
def test_unit_histogram_same_counts_as_numpy(bins):
    from mocap_retrieval.transforms._signature_kernels import unit_histogram

    rng = np.random.default_rng(bins)
    edges = np.linspace(0.0, 1.0, bins + 1)
    cases = [
        rng.random(500),
        np.concatenate([edges, np.nextafter(edges, -1), np.nextafter(edges, 2)]),  # on and beside every edge
        np.array([0.0, 1.0, -0.0, -1e-300, 1 + 1e-16, np.inf, -np.inf, np.nan, 0.5]),
        np.round(rng.random(300), 2) / 1.0000001,  # many ties
        np.array([]),
        rng.integers(0, bins + 1, 200) / bins,  # exact multiples of the bin width
    ]
    for a in cases:
        want, _ = np.histogram(a, bins=bins, range=(0.0, 1.0))
        got = unit_histogram(a, bins)
        assert got.dtype == want.dtype and np.array_equal(got, want), a
