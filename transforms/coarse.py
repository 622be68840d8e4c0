"""The coarse stage of archive-scale search (Beam-free, numpy only).

Every clip gets one fixed-length vector per stored signature configuration, computed from its
signature at index time and stored with the signature table (column `coarse_vector`, layout
`coarse_layout()`: one segment per registered configuration, schemas/signatures.py, version `COARSE_VERSION` in the field's metadata). A query is scored against all
coarse vectors first (a weighted L1, vectorised, float32); the exact distance
(`retrieval.clip_distances`) is then computed on the K best candidates only (the shortlist).

Segments (features 1..21 only: feature 0, `s`, is never compared as a feature):
- registered layouts ("paper", "generic", rows in ascending s): the s-ordered rows cut into
  `B = 16` consecutive bins of (nearly) equal row count, the mean of each feature per bin (a
  clip with P < B rows repeats rows). Registration pairs rows of similar s; the bins pair rows of
  similar s-rank.
- canonical layout (the 120 name-ordered pairs): the mean over the 15 pairs that share each of the
  16 canonical points (every pair counts for its two points), so `B = 16`. By the triangle
  inequality the coarse distance of the canonical layout is a lower bound of the exact one.

Unscaled values are stored: the per-feature scale sigma_l is known only once the whole table
is indexed (the normalization JSON), and a per-feature factor W_l / sigma_l commutes with both the
bin means and L1, so it is applied at query time (`CoarseIndex`).

Coarse distance of one configuration: 2 / B * sum_b sum_l (W_l / sigma_l) |q_bl - x_bl|, plus
W_0 * D_H when the configuration uses the histogram (D_H is cheap and exact).

Shortlist (`transforms/shortlist.py`, which also needs the exact distance): the candidate clips (exclusions applied) fall into two groups, the clips
scored with the primary signature and those scored with the fallback one (see
`retrieval.clip_distances`; their coarse distances are not on one scale); each group gets its
share of K in proportion to its size (at least the top-k asked for) and contributes its best
coarse distances (ties by position). Exact distances on the shortlist, then the usual ranking.
So whenever the true top-k of every group is inside its shortlist -- in particular whenever
K >= the number of candidates -- the results equal exact search.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..schemas.signatures import coarse_bins, config_names
from ..schemas.tables import COARSE_FORMAT_VERSION
from .signature import N_FEATURES, Signature

__all__ = [
    "COARSE_VERSION",
    "coarse_layout",
    "DEFAULT_SHORTLIST",
    "coarse_segment",
    "coarse_vector",
    "split_coarse",
    "coarse_segments",
]

COARSE_VERSION = COARSE_FORMAT_VERSION
_L = N_FEATURES - 1  # features 1..21
# Default K of --shortlist when a job asks for the coarse stage without a number (bench/scale.py
# measures recall@10 against exact search for it).
DEFAULT_SHORTLIST = 200
_CHUNK_ROWS = 1 << 18


def _canonical_pool() -> np.ndarray:
    """[16, 120] pooling matrix: row k averages the 15 pairs that contain canonical point k."""
    from .signature import _canonical_pairs

    pairs = _canonical_pairs()
    n = int(pairs.max()) + 1
    a = np.zeros((n, pairs.shape[0]))
    a[pairs[:, 0], np.arange(pairs.shape[0])] = 1.0
    a[pairs[:, 1], np.arange(pairs.shape[0])] = 1.0
    return a / a.sum(axis=1, keepdims=True)


_POOL = None


def coarse_segment(features: np.ndarray, offsets: np.ndarray, layout: str, bins: int) -> np.ndarray:
    """Coarse vectors of N packed signatures (rows features[offsets[k]:offsets[k+1]]) ->
    float32 [N, bins * 21] (bin-major). Computed in float64 from the float32 features, so the
    stored vector and one recomputed from the stored signature are the same."""
    global _POOL
    feats = np.asarray(features, dtype=np.float32)
    offsets = np.asarray(offsets, dtype=np.int64)
    n = offsets.size - 1
    out = np.empty((n, bins * _L), dtype=np.float32)
    sizes = np.diff(offsets)
    if layout == "canonical" and n and np.all(sizes == 120) and bins == 16:
        if _POOL is None:
            _POOL = _canonical_pool()
        step = max(1, _CHUNK_ROWS // 120)
        for a in range(0, n, step):
            b = min(n, a + step)
            x = feats[offsets[a]:offsets[b], 1:].astype(np.float64).reshape(b - a, 120, _L)
            out[a:b] = np.einsum("gp,npl->ngl", _POOL, x).reshape(b - a, -1)
        return out
    # registered (and any other row count): equal-count bins along the row order
    j = np.arange(bins, dtype=np.int64)
    a = 0
    while a < n:
        b = min(n, max(a + 1, int(np.searchsorted(offsets, offsets[a] + _CHUNK_ROWS, side="right")) - 1))
        ra, rb = int(offsets[a]), int(offsets[b])
        prefix = np.zeros((rb - ra + 1, _L))
        np.cumsum(feats[ra:rb, 1:], axis=0, dtype=np.float64, out=prefix[1:])
        p = sizes[a:b, None]
        lo = (j[None, :] * p) // bins
        hi = np.maximum(((j[None, :] + 1) * p) // bins, lo + 1)
        base = offsets[a:b, None] - ra
        sums = prefix[base + hi] - prefix[base + lo]  # [C, bins, L]
        out[a:b] = (sums / (hi - lo)[..., None]).reshape(b - a, -1)
        a = b
    return out


def coarse_layout() -> tuple[tuple[str, int], ...]:
    """((config, segment length), ...) of the `coarse_vector` column, in the registry's order
    (bins per configuration: schemas/signatures.py `coarse_bins`)."""
    return tuple((c, coarse_bins(c) * _L) for c in config_names())


def coarse_vector(signatures: Mapping[str, object]) -> list[float] | None:
    """The `coarse_vector` column of one clip: the segments of `coarse_layout()` of the
    configurations the clip has a signature of (its non-null `<config>_rows`), concatenated in
    that order (no NaN placeholders, so rows compare equal); None if it has none at all."""
    parts = []
    for config, _ in coarse_layout():
        sig = signatures.get(config)
        if isinstance(sig, Signature):
            f = np.asarray(sig.features, dtype=np.float32)
            parts.append(coarse_segment(f, np.array([0, f.shape[0]]), sig.layout, coarse_bins(config))[0])
    return np.concatenate(parts).tolist() if parts else None


def split_coarse(flat_values: np.ndarray, row_offsets: np.ndarray, present: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Stored vectors (the list column's flat values and offsets) -> {config: [n, length]
    float32, NaN rows where the clip has no such signature}; present[config]: bool [n] (the
    non-null `<config>_rows`). None when the lengths do not fit the layout."""
    n = row_offsets.size - 1
    layout = coarse_layout()
    lengths = np.zeros(n, np.int64)
    for config, length in layout:
        lengths += length * present[config].astype(np.int64)
    if not np.array_equal(np.diff(row_offsets), lengths):
        return None
    return coarse_segments(flat_values, row_offsets[:-1], present)


def coarse_segments(flat_values: np.ndarray, starts: np.ndarray, present: Mapping[str, np.ndarray],
                    configs=None) -> dict[str, np.ndarray]:
    """{config: [n, length] float32} of stored vectors whose row r starts at flat_values[starts[r]]
    and holds the segments of the configs present for it, in `coarse_layout()` order; NaN rows
    where present[config] is False. configs: only these segments (None: all)."""
    n = starts.size
    out, start = {}, np.asarray(starts, dtype=np.int64).copy()
    for config, length in coarse_layout():
        if configs is None or config in configs:
            seg = np.full((n, length), np.nan, np.float32)
            has = np.flatnonzero(present[config])
            if has.size:
                seg[has] = flat_values[start[has, None] + np.arange(length)[None, :]]
            out[config] = seg
        start += length * present[config].astype(np.int64)
    return out
