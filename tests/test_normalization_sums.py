"""normalization._column_sums (the commit's streamed feature sums) is bit-identical to the
float64 copy it replaces, across its step boundaries and with signed zeros."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms import normalization


@pytest.mark.parametrize("rows", [1, 2, 7, 4095, 4096, 4097, 8193, 12000])
def test_column_sums_bit_identical(rows):
    rng = np.random.default_rng(rows)
    x = (rng.normal(size=(rows, 22)) * 10 ** rng.uniform(-4, 4, size=(rows, 22))).astype(np.float32)
    x[rng.random(x.shape) < 0.05] = -0.0
    s1, s2 = normalization._column_sums(x)
    xx = x.astype(np.float64)
    want1, want2 = xx.sum(axis=0), (xx * xx).sum(axis=0)
    assert s1.tobytes() == want1.tobytes() and s2.tobytes() == want2.tobytes()


def test_column_sums_small_steps_same(monkeypatch):
    """Many steps (3 rows each): the running sum carried in keeps numpy's order of additions."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(100, 22)).astype(np.float32) * np.float32(1e3)
    monkeypatch.setattr(normalization, "_SUM_ROWS", 3)
    s1, s2 = normalization._column_sums(x)
    xx = x.astype(np.float64)
    assert s1.tobytes() == xx.sum(axis=0).tobytes() and s2.tobytes() == (xx * xx).sum(axis=0).tobytes()


def test_column_sums_empty():
    s1, s2 = normalization._column_sums(np.zeros((0, 22), np.float32))
    assert s1.shape == s2.shape == (22,) and not s1.any() and not s2.any()
