"""The coarse stage of archive-scale search (Beam-free, numpy only).

Every clip gets one fixed-length vector per stored signature configuration, computed from its
signature at index time and stored with the signature table (column `coarse_vector`, layout
`COARSE_LAYOUT`, version `COARSE_VERSION` in the field's metadata). A query is scored against all
coarse vectors first (a weighted L1, vectorised, float32); the exact distance
(`distance.clip_distances`) is then computed on the K best candidates only (the shortlist).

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

Shortlist (`shortlist`): the candidate clips (exclusions applied) fall into two groups, the clips
scored with the primary signature and those scored with the fallback one (see
`distance.clip_distances`; their coarse distances are not on one scale); each group gets its
share of K in proportion to its size (at least the top-k asked for) and contributes its best
coarse distances (ties by position). Exact distances on the shortlist, then the usual ranking.
So whenever the true top-k of every group is inside its shortlist -- in particular whenever
K >= the number of candidates -- the results equal exact search.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..schemas.tables import COARSE_FORMAT_VERSION, SIGNATURE_CONFIG_NAMES
from .signature import N_FEATURES, Signature

__all__ = [
    "COARSE_VERSION",
    "COARSE_BINS",
    "COARSE_LAYOUT",
    "DEFAULT_SHORTLIST",
    "coarse_segment",
    "coarse_vector",
    "split_coarse",
    "CoarseIndex",
    "shortlist",
    "subset_index",
]

COARSE_VERSION = COARSE_FORMAT_VERSION
COARSE_BINS = {"paper": 16, "generic": 16, "canonical": 16}
_L = N_FEATURES - 1  # features 1..21
COARSE_LAYOUT = tuple((c, COARSE_BINS[c] * _L) for c in SIGNATURE_CONFIG_NAMES)  # (config, length), in order
COARSE_LENGTH = sum(n for _, n in COARSE_LAYOUT)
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


def coarse_vector(signatures: Mapping[str, object]) -> list[float] | None:
    """The `coarse_vector` column of one clip: the segments of COARSE_LAYOUT of the
    configurations the clip has a signature of (its non-null `<config>_rows`), concatenated in
    that order (no NaN placeholders, so rows compare equal); None if it has none at all."""
    parts = []
    for config, _ in COARSE_LAYOUT:
        sig = signatures.get(config)
        if isinstance(sig, Signature):
            f = np.asarray(sig.features, dtype=np.float32)
            parts.append(coarse_segment(f, np.array([0, f.shape[0]]), sig.layout, COARSE_BINS[config])[0])
    return np.concatenate(parts).tolist() if parts else None


def split_coarse(flat_values: np.ndarray, row_offsets: np.ndarray, present: Mapping[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """Stored vectors (the list column's flat values and offsets) -> {config: [n, length]
    float32, NaN rows where the clip has no such signature}; present[config]: bool [n] (the
    non-null `<config>_rows`). None when the lengths do not fit the layout."""
    n = row_offsets.size - 1
    lengths = np.zeros(n, np.int64)
    for config, length in COARSE_LAYOUT:
        lengths += length * present[config].astype(np.int64)
    if not np.array_equal(np.diff(row_offsets), lengths):
        return None
    out, start = {}, row_offsets[:-1].astype(np.int64).copy()
    for config, length in COARSE_LAYOUT:
        seg = np.full((n, length), np.nan, np.float32)
        has = np.flatnonzero(present[config])
        if has.size:
            seg[has] = flat_values[start[has, None] + np.arange(length)[None, :]]
        start += length * present[config].astype(np.int64)
        out[config] = seg
    return out


def _query_segment(sig: Signature, config: str) -> np.ndarray:
    f = np.asarray(sig.features, dtype=np.float32)
    return coarse_segment(f, np.array([0, f.shape[0]]), sig.layout, COARSE_BINS[config])[0]


class CoarseIndex:
    """The coarse vectors of one RetrievalIndex: coarse[c] is [len(members[c]), length], row r
    belonging to index position members[c][r]. Weighted copies (active features only, times
    W_l / sigma_l, float32) are cached per (config, weights), one at a time."""

    def __init__(self, coarse: Mapping[str, np.ndarray]):
        self.coarse = {c: np.asarray(v, dtype=np.float32) for c, v in coarse.items()}
        self._cache: dict = {}

    @classmethod
    def from_packed(cls, packed: Mapping) -> "CoarseIndex":
        return cls({c: coarse_segment(p.features, p.offsets, p.layout, COARSE_BINS[c]) for c, p in packed.items()})

    def _weighted(self, config: str, mult: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = (config, mult.tobytes())
        hit = self._cache.get(key)
        if hit is None:
            for k in [k for k in self._cache if k[0] == config]:
                del self._cache[k]
            full = np.tile(mult, COARSE_BINS[config])  # bin-major
            cols = np.flatnonzero(full > 0)
            # the same rounding as the query's vector below: identical clips get coarse distance 0
            x = (self.coarse[config][:, cols].astype(np.float64) * full[cols]).astype(np.float32)
            hit = (np.ascontiguousarray(x), cols, full[cols])
            self._cache[key] = hit
        return hit[0], hit[1], hit[2]

    def distances(self, query: Signature, index, config: str, weights, histogram: bool, rows=None) -> np.ndarray:
        """Coarse distance of the query to the clips of configuration `config` (rows of
        coarse[config], all or those in `rows`), float64."""
        w = np.asarray(weights, dtype=np.float64)
        sigma = np.asarray(index.scales[config], dtype=np.float64)
        mult = w[1:] / sigma[1:]
        x, cols, m = self._weighted(config, mult)
        if rows is not None:
            x = x[rows]
        q = (_query_segment(query, config)[cols].astype(np.float64) * m).astype(np.float32)
        bins = COARSE_BINS[config]
        out = np.empty(x.shape[0], dtype=np.float32)
        step = max(1, (1 << 16) // max(1, x.shape[1]))  # float32 blocks that stay in cache
        buf = np.empty((min(step, x.shape[0]), x.shape[1]), dtype=np.float32)
        for a in range(0, x.shape[0], step):
            b = min(x.shape[0], a + step)
            blk = buf[: b - a]
            np.subtract(x[a:b], q, out=blk)
            np.abs(blk, out=blk)
            blk.sum(axis=1, out=out[a:b])
        out = out.astype(np.float64) * (2.0 / bins)
        if histogram and w[0] > 0:
            from .distance import histogram_distance

            p = index.packed[config]
            if p.histograms is not None and query.histogram is not None and np.asarray(query.histogram).size == p.histograms.shape[1]:
                h = p.histograms if rows is None else p.histograms[rows]
                out += w[0] * histogram_distance(query.histogram, h)
        return out


def _smallest(d: np.ndarray, k: int) -> np.ndarray:
    """Positions of the k smallest values, ties by position; sorted by position."""
    if k >= d.size:
        return np.arange(d.size)
    part = np.argpartition(d, k - 1)[:k]
    kth = d[part].max()
    cand = np.flatnonzero(d <= kth)
    if cand.size > k:
        cand = cand[np.lexsort((cand, d[cand]))][:k]
    return np.sort(cand)


def shortlist(query_signatures: Mapping[str, object], index, coarse: CoarseIndex, config, k: int,
              keep: np.ndarray | None = None, min_per_group: int = 10) -> np.ndarray:
    """Index positions (ascending) of the shortlist of about k candidates: the candidates (keep:
    bool [n] of the clips allowed, default all) split into the clips scored with the primary
    signature and those scored with the fallback one (as `distance.clip_distances` does); each
    group gets its share of k in proportion to its size, at least `min_per_group` (the top-k
    asked for), and contributes its clips with the smallest coarse distances (ties by position).
    With k >= the number of candidates every candidate is in. Raises ValueError if the query has
    no usable signature."""
    from .distance import query_signature_pair, resolve_config

    cfg = resolve_config(config)
    keep = np.ones(index.n, dtype=bool) if keep is None else keep
    q_main, q_fb = query_signature_pair(query_signatures, cfg)
    groups = []  # (query signature, config name, weights, histogram, members, rows of the group)
    if q_main is not None and cfg.signature in index.packed:
        members = index.members[cfg.signature]
        groups.append((q_main, cfg.signature, cfg.weights, cfg.histogram, members, np.flatnonzero(keep[members])))
        need = ~index.has(cfg.signature)
    else:
        need = np.ones(index.n, dtype=bool)
    if q_fb is not None and cfg.fallback in index.packed:
        members = index.members[cfg.fallback]
        fw = cfg.fallback_weights if cfg.fallback_weights is not None else cfg.weights
        groups.append((q_fb, cfg.fallback, fw, cfg.fallback_histogram, members, np.flatnonzero(keep[members] & need[members])))
    total = sum(g[5].size for g in groups)
    picked = []
    for q, name, weights, histogram, members, rows in groups:
        if not rows.size:
            continue
        share = max(-(-int(k) * rows.size // max(total, 1)), min(int(k), int(min_per_group)))
        d = coarse.distances(q, index, name, weights, histogram, rows if rows.size < members.size else None)
        picked.append(members[rows[_smallest(d, share)]])
    return np.unique(np.concatenate(picked)) if picked else np.zeros(0, np.int64)


def subset_index(index, positions: np.ndarray):
    """A RetrievalIndex of the clips at `positions` (ascending) with the parent's scales and
    calibration, so exact distances on it equal the parent's for those clips."""
    from .distance import RetrievalIndex

    positions = np.asarray(positions, dtype=np.int64)
    packed, members = {}, {}
    for c, p in index.packed.items():
        m = index.members[c]
        sel = np.flatnonzero(np.isin(m, positions))
        if sel.size:
            packed[c] = p.subset(sel)
            members[c] = np.searchsorted(positions, m[sel])
    norm = dict(index.normalization)
    norm["scale"] = {c: np.asarray(s).tolist() for c, s in index.scales.items()}
    return RetrievalIndex(positions.size, packed, members, norm)
