"""Coarse search (Beam-free): `CoarseIndex` scores a query against the stored coarse vectors
(transforms/coarse.py explains them), `shortlist` picks about K candidates per scoring group, and
the exact distance (transforms/retrieval.py) ranks those; both split the clips into scoring
groups by `retrieval.scoring_groups`.

Kept apart from coarse.py so that the coarse vectors (which the row codec computes at index time)
do not depend on the distance module: imports run signature -> coarse -> rows and
distance -> retrieval -> shortlist.
"""

from __future__ import annotations

import threading
from typing import Mapping, Sequence

import numpy as np

from ..schemas.signatures import coarse_bins
from .coarse import coarse_segment
from .distance import distances, histogram_distance
from .retrieval import RetrievalIndex, scoring_groups
from .signature import Signature

__all__ = ["CoarseIndex", "prefetch_shortlists", "shortlist", "shortlist_distances", "subset_index"]


def _query_segment(sig: Signature, config: str) -> np.ndarray:
    f = np.asarray(sig.features, dtype=np.float32)
    return coarse_segment(f, np.array([0, f.shape[0]]), sig.layout, coarse_bins(config))[0]


class CoarseIndex:
    """The coarse vectors of one RetrievalIndex: coarse[c] is [len(members[c]), length], row r
    belonging to index position members[c][r]. Weighted copies (active features only, times
    W_l / sigma_l, float32) are cached per (config, weights), one at a time."""

    def __init__(self, coarse: Mapping[str, np.ndarray]):
        self.coarse = {c: np.asarray(v, dtype=np.float32) for c, v in coarse.items()}
        self._cache: dict = {}
        self._local = threading.local()  # each thread's `prefetch` results (threads may share one index)

    @classmethod
    def from_packed(cls, packed: Mapping) -> "CoarseIndex":
        return cls({c: coarse_segment(p.features, p.offsets, p.layout, coarse_bins(c)) for c, p in packed.items()})

    def _weighted(self, config: str, mult: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = (config, mult.tobytes())
        hit = self._cache.get(key)
        if hit is None:
            for k in [k for k in self._cache if k[0] == config]:
                del self._cache[k]
            full = np.tile(mult, coarse_bins(config))  # bin-major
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
        mine = getattr(self._local, "memo", {}).get(id(query), [])
        for got in mine:  # `prefetch`ed (the same values), each handed out once: the caller owns it
            if got[0] is query and got[1] == (config, w.tobytes(), bool(histogram)) and _same_rows(got[2], rows):
                mine.remove(got)
                return got[3]
        return self._many([query], index, config, w, histogram, rows)[0]

    def prefetch(self, items: Sequence[tuple], index) -> None:
        """Computes, for the calls of `distances` that follow in this thread, the coarse
        distances of many queries at once: items are (query signature, config, weights,
        histogram, rows) as `distances` will be called with. Queries that share a config,
        weights and rows are scored together, each block of the weighted coarse vectors read
        from memory once for all of them instead of once per query (the coarse stage streams
        the whole shard per query: memory-bound, and slower still when two workers share the
        memory); the values are those of one query at a time, bit for bit (the same operations
        on the same blocks, only the loops swapped). Replaces the previous prefetch."""
        memo: dict = {}
        self._local.memo = memo
        groups: dict = {}
        for query, config, weights, histogram, rows in items:
            w = np.asarray(weights, dtype=np.float64)
            key = (config, w.tobytes(), bool(histogram), None if rows is None else np.asarray(rows).tobytes())
            groups.setdefault(key, (w, rows, []))[2].append(query)
        for (config, wkey, histogram, _), (w, rows, queries) in groups.items():
            for query, d in zip(queries, self._many(queries, index, config, w, histogram, rows)):
                memo.setdefault(id(query), []).append((query, (config, wkey, histogram), rows, d))

    def clear_prefetch(self) -> None:
        self._local.memo = {}

    def _many(self, queries, index, config: str, w: np.ndarray, histogram: bool, rows) -> list[np.ndarray]:
        sigma = np.asarray(index.scales[config], dtype=np.float64)
        mult = w[1:] / sigma[1:]
        x, cols, m = self._weighted(config, mult)
        if rows is not None:
            x = x[rows]
        qs = [(_query_segment(query, config)[cols].astype(np.float64) * m).astype(np.float32) for query in queries]
        bins = coarse_bins(config)
        out = np.empty((len(qs), x.shape[0]), dtype=np.float32)
        step = max(1, (1 << 16) // max(1, x.shape[1]))  # float32 blocks that stay in cache
        buf = np.empty((min(step, x.shape[0]), x.shape[1]), dtype=np.float32)
        for a in range(0, x.shape[0], step):
            b = min(x.shape[0], a + step)
            blk = buf[: b - a]
            xa = x[a:b]
            for i, q in enumerate(qs):  # a row's sum depends on that row alone: the same value in any block
                np.subtract(xa, q, out=blk)
                np.abs(blk, out=blk)
                blk.sum(axis=1, out=out[i, a:b])
        got = []
        for i, query in enumerate(queries):
            d = out[i].astype(np.float64) * (2.0 / bins)
            if histogram and w[0] > 0:
                p = index.packed[config]
                if p.histograms is not None and query.histogram is not None and np.asarray(query.histogram).size == p.histograms.shape[1]:
                    h = p.histograms if rows is None else p.histograms[rows]
                    d += w[0] * histogram_distance(query.histogram, h)
            got.append(d)
        return got


def _same_rows(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return a is b or (a.shape == b.shape and np.array_equal(a, b))


def prefetch_shortlists(query_signatures: Sequence[Mapping[str, object]], index, coarse: CoarseIndex, config,
                        keep: np.ndarray | None = None) -> None:
    """`coarse.prefetch` of the coarse distances `shortlist` will ask for, for each of these
    queries (their scoring groups under `config` and `keep`); a query with no usable signature
    is left to `shortlist` (which raises for it)."""
    items = []
    for sigs in query_signatures:
        try:
            groups = scoring_groups(sigs, index, config, keep)
        except ValueError:
            continue
        for g in groups:
            items.append((g.query, g.config, g.kwargs["weights"], g.kwargs["histogram"], None if g.whole else g.rows))
    coarse.prefetch(items, index)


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
    signature and those scored with the fallback one (`retrieval.scoring_groups`, as exact
    ranking does); each group gets its share of k in proportion to its size, at least
    `min_per_group` (the top-k asked for), and contributes its clips with the smallest coarse distances (ties by position).
    With k >= the number of candidates every candidate is in. Raises ValueError if the query has
    no usable signature."""
    keep = np.ones(index.n, dtype=bool) if keep is None else keep
    groups = scoring_groups(query_signatures, index, config, keep)  # the exact ranking's groups
    total = sum(g.rows.size for g in groups)
    picked = []
    for g in groups:
        share = max(-(-int(k) * g.rows.size // max(total, 1)), min(int(k), int(min_per_group)))
        d = coarse.distances(g.query, index, g.config, g.kwargs["weights"], g.kwargs["histogram"],
                             None if g.whole else g.rows)
        picked.append(g.members[g.rows[_smallest(d, share)]])
    return np.unique(np.concatenate(picked)) if picked else np.zeros(0, np.int64)


def shortlist_distances(query_signatures: Mapping[str, object], index, config, positions: np.ndarray) -> np.ndarray:
    """Exact distances of the clips at `positions` (ascending; e.g. a `shortlist`), float64
    [index.n], +inf elsewhere and where no signature pair is comparable: the values of
    `retrieval.clip_distances` on `subset_index(index, positions)`, scored in place (each
    group's clips are `distance.distances(..., clips=...)` of the index's own packed set, whose
    weighted rows are cached once per index, not copied per query).

    Args:
      query_signatures: {config: Signature or None} of the query.
      index: the RetrievalIndex (a whole table or one shard).
      config: retrieval configuration (name or RetrievalConfig).
      positions: index positions to score (ascending, unique)."""
    chosen = np.zeros(index.n, dtype=bool)
    chosen[np.asarray(positions, dtype=np.int64)] = True
    out = np.full(index.n, np.inf)
    # the groups of the subset index are those of the whole index restricted to `positions`
    for g in scoring_groups(query_signatures, index, config, chosen):
        d = distances(g.query, index.packed[g.config], scale=index.scales[g.config],
                      clips=None if g.whole else g.rows, **g.kwargs)
        out[g.positions] = d if g.factor == 1.0 else g.factor * d
    return out


def subset_index(index, positions: np.ndarray):
    """A RetrievalIndex of the clips at `positions` (ascending) with the parent's scales and
    calibration, so exact distances on it equal the parent's for those clips."""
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
