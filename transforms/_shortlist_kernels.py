"""Compiled kernels (numba) for exact distances on a shortlist: the clips at some positions of a
packed set, read in place from its float32 rows and weighted on the fly.

    registered_at(qw, qs, packed, active, mult, window, clips) -> (m1, m2)   (distance.distances(clips=))
    canonical_at(qw, packed, active, mult, clips) -> [len(clips)]            (the same, canonical)
    registered_costs_at(qw, qs, q_rank, q_run, features, active, mult, offsets, window, clips)
    canonical_l1_at(qw, features, active, mult, rows, clips) -> [len(clips)]

The same values as transforms/_kernels.py's registered_costs / canonical_l1 on a copy of those
clips with their weighted float64 rows (distance.PackedSignatures.subset / _weighted): the
per-clip rows, s and runs of equal s are made here as the packed set derives them, and the
window search and sums are _kernels.py's own functions. Only imported where numba is
(distance.distances(clips=) checks `_kernels.enabled()` first); cached like _kernels.py.
"""

from __future__ import annotations

import numpy as np

from ._kernels import (_REGISTERED_SEEN, _canonical_nb, _dir_windows, _jit, _lane_scratch, _slp_compile, _transpose_rows,
                       _windows_sum)

__all__ = ["registered_at", "canonical_at", "registered_costs_at", "canonical_l1_at"]


@_jit
def _clip_rows(feat, active, mult, off, R, xc, sc, rank, run):  # pragma: no cover - compiled
    # One clip's rows as distance.PackedSignatures derives them for the whole set, made
    # where they are needed: xc[r] = float64(features[off + r, active]) * mult (_weighted),
    # sc = float64 s (_s64), rank / run = the row's rank inside its run of equal s and that
    # run's length (_runs: float32 equality of s, which keys compare, -0 == 0)
    for r in range(R):
        for l in range(active.shape[0]):
            xc[r, l] = np.float64(feat[off + r, active[l]]) * mult[l]
        sc[r] = np.float64(feat[off + r, 0])
    a = 0
    while a < R:
        b = a + 1
        while b < R and feat[off + b, 0] == feat[off + a, 0]:
            b += 1
        for r in range(a, b):
            rank[r] = r - a
            run[r] = b - a
        a = b

@_jit
def _registered_rows_nb(qw, qs, q_rank, q_run, feat, active, mult, offsets, w, clips, m1, m2):  # pragma: no cover
    # _registered_lanes_nb for the clips in `clips` straight from the float32 features (no
    # weighted float64 copy, s, keys or runs of the whole set: a shortlist of a few hundred
    # clips of a shard needs them for those clips only). The same values (_clip_rows).
    P = qw.shape[0]
    L = qw.shape[1]
    n = clips.shape[0]
    max_r = 1
    for i in range(n):
        k = clips[i]
        max_r = max(max_r, offsets[k + 1] - offsets[k])
    sx, sq, xt, qt, out, lo1, hi1, lo2, hi2 = _lane_scratch(qw, w, max_r)
    xc = np.empty((max_r, L))
    sc = np.empty(max_r)
    rank = np.empty(max_r, dtype=np.int64)
    run = np.empty(max_r, dtype=np.int64)
    for i in range(n):
        k = clips[i]
        off = offsets[k]
        R = offsets[k + 1] - off
        _clip_rows(feat, active, mult, off, R, xc, sc, rank, run)
        _transpose_rows(xc, 0, R, xt, sx)
        _dir_windows(qs, q_rank, q_run, sc, rank, run, 0, R, w, lo1, hi1)
        _dir_windows(sc[:R], rank[:R], run[:R], qs, q_rank, q_run, 0, P, w, lo2, hi2)
        m1[i] = _windows_sum(xt, sx, lo1, hi1, P, qw, 0, out) / P
        m2[i] = _windows_sum(qt, sq, lo2, hi2, R, xc, 0, out) / R
    return m1, m2


@_jit
def _weigh_clips(feat, active, mult, P, clips, x):  # pragma: no cover - compiled
    # x[i, p * L + l] = float64(features[clips[i] * P + p, active[l]]) * mult[l]: the rows
    # of the canonical x3 (distance._canonical_core) of those clips only, as _weighted
    # makes them for the whole set; _canonical_nb then sums them (the same compiled loop,
    # so the same values)
    L = active.shape[0]
    for i in range(clips.shape[0]):
        off = clips[i] * P
        for p in range(P):
            for l in range(L):
                x[i, p * L + l] = np.float64(feat[off + p, active[l]]) * mult[l]


def canonical_l1_at(q, features, active, mult, rows: int, clips) -> np.ndarray:
    """canonical_l1 of the clips in `clips` ([len(clips)]) from the float32 features [N * rows,
    22] (clip k = rows k * rows ..), weighted on the fly: features[:, active] * mult, the values
    of distance.PackedSignatures._weighted, without that copy of the whole set."""
    clips = np.ascontiguousarray(clips, dtype=np.int64)
    active = np.ascontiguousarray(active, dtype=np.int64)
    x = np.empty((clips.shape[0], int(rows) * active.shape[0]))  # the shortlist's rows only (a few MB)
    _weigh_clips(np.ascontiguousarray(features, dtype=np.float32), active, np.ascontiguousarray(mult, dtype=np.float64),
                 int(rows), clips, x)
    return _canonical_nb(np.ascontiguousarray(q, dtype=np.float64), x, np.empty(x.shape[0]))


def registered_costs_at(qw, qs, q_rank, q_run, features, active, mult, offsets, window: int, clips):
    """registered_costs of the clips in `clips` ([len(clips)] each) from the float32 features,
    weighted on the fly (the same values, no whole-set copies: see _registered_rows_nb)."""
    clips = np.ascontiguousarray(clips, dtype=np.int64)
    n = clips.shape[0]
    f64 = np.float64
    args = (np.ascontiguousarray(qw, dtype=f64), np.ascontiguousarray(qs, dtype=f64),
            np.ascontiguousarray(q_rank, dtype=np.int64), np.ascontiguousarray(q_run, dtype=np.int64),
            np.ascontiguousarray(features, dtype=np.float32), np.ascontiguousarray(active, dtype=np.int64),
            np.ascontiguousarray(mult, dtype=f64), np.ascontiguousarray(offsets, dtype=np.int64), int(window), clips,
            np.empty(n), np.empty(n))
    key = ("at",) + tuple((a.dtype.str, a.ndim, a.flags.writeable) if isinstance(a, np.ndarray) else type(a) for a in args)
    if key not in _REGISTERED_SEEN:
        _slp_compile(_registered_rows_nb, args)
        _REGISTERED_SEEN.add(key)
    return _registered_rows_nb(*args)


def registered_at(qw, qs, packed, active, mult, window: int, clips):
    """(m1, m2) of distance._registered_core for the clips in `clips` of a PackedSignatures."""
    if int(window) < 0:
        raise ValueError("window must be >= 0")
    first = np.searchsorted(qs, qs, side="left")
    return registered_costs_at(qw, qs, np.arange(qs.size) - first, np.searchsorted(qs, qs, side="right") - first,
                               packed.features, active, mult, packed.offsets, int(window), clips)


def canonical_at(qw, packed, active, mult, clips) -> np.ndarray:
    """distance._canonical_core for the clips in `clips` of a PackedSignatures."""
    P = qw.shape[0]
    if packed.sizes[0] != P:
        raise ValueError(f"registration=False needs equal row counts: query {P}, index {int(packed.sizes[0])}")
    if qw.shape[1] == 0:
        return np.zeros(np.asarray(clips).size)
    return canonical_l1_at(qw.reshape(-1), packed.features, active, mult, P, clips) * (2.0 / P)
