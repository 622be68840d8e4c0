"""Distance between motion signatures (README, The method 3) and ranking (Beam-free, numpy only).

    D(S, S') = sum_l W[l] * D_F(S, S', l),   l = 1..22 (index 0..21 here)

- Index 0 (the shape function `s`): the histogram term D_H(h, h') = 1 / sum_b min(h_b, h'_b) - 1.
  The "- 1" makes D_H(h, h) = 0, so D(S, S) = 0 (histograms are renormalised to sum 1 in float64
  first, and D_H is clipped at 0 against rounding). The intersection is floored at
  `HISTOGRAM_MIN_INTERSECTION` (1e-3), i.e. D_H is capped at 999 for disjoint histograms: finite,
  so rankings stay defined, and far above every other term's typical size.
- Index 1..21: (1/P) sum_i |f_i[l] - f'_c(i)[l]| + (1/P') sum_j |f'_j[l] - f_c'(j)[l]|, on features
  divided by the per-feature scale sigma_l (`feature_scale`: std over the index rows).
- Registration (layout "registered", rows in ascending s): j_i is the row of S' whose s is closest
  to s_i; c(i) the row j of S' in [j_i - w, j_i + w] (clipped to 0..P'-1) that minimises the
  registration cost sum_{l>=1} W[l] |f_i[l] - f'_j[l]| / sigma_l; c'(j) the same the other way.
  Ties in j_i: rows of S' with equal s are common (the MST weight floor makes many s equal; the
  paper configuration of a CMU BVH clip has runs of 119 rows with equal s). Of the equally close
  rows (the run of the lowest such row) j_i is the one at the same relative position as row i in
  its own run of equal s in S (`_tie_position`): identical signatures then map row to row, so
  D(S, S) = 0. (Taking simply the lowest row made D(S, S) ~ 14 on real paper signatures, since
  a window of 2w+1 rows cannot cover a run of 119.) Ties in c(i): the lowest row index among equal
  costs. Because sum_l W[l] D_F(l) equals the mean of those minimal costs (both directions),
  the distance needs no second gather; `feature_distances` returns the per-feature split.
- registration=False (layout "canonical": the same 120 name-ordered pairs in every signature):
  c(i) = i, so D_F(l) = (2/P) sum_p |f_q[p, l] - f_k[p, l]| / sigma_l (FINDINGS.md, "best
  combination", step 5); the histogram term is off there.
- mirror=True (canonical layout only): D = min(D(q, k), D(mirror(q), k)), mirror(q) the query's
  rows permuted by the left/right swap of the canonical points (`mirror_permutation`): pair
  (i, j) -> (m(i), m(j)), as (min, max) in the canonical pair order. Every feature of a pair is
  invariant under the reflection x -> -x and under the swap of the pair's two ends (magnitudes
  of sums / differences / cross products; s is a tree path length), so the mirrored signature
  is exactly a row permutation of the signature of the mirrored clip (tests/test_distance.py
  checks it on a clip). Why: coarse labels merge left- and right-handed variants (HDM05
  kickLFront / kickRFront are both "kick"), and video pose estimators confuse the body's left
  and right on back views. Registered signatures (no names) are left as they are.
- Weights must be >= 0 (features with W = 0 are skipped, which is exact). Retrieval returns clips
  in ascending D; equal distances keep index order (stable sort).

Batched form: `PackedSignatures` holds N signatures as concatenated rows plus offsets; `distances`
scores one query against all N clips with array operations over chunks of clips (no Python loop
per clip): the window search is one `searchsorted` on (clip, s) keys, the window is scanned as
2w+1 shifted gathers. Arithmetic is float64 throughout.

This module is the kernel only. Weights, named retrieval configurations and the index that
applies them: transforms/retrieval.py; the per-feature scales of a stored table, the calibration
and the normalization file: transforms/normalization.py.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from . import _kernels
from .mirror import mirror_permutation
from .signature import N_FEATURES, Signature

__all__ = [
    "HISTOGRAM_MIN_INTERSECTION",
    "SCALE_FLOOR",
    "PackedSignatures",
    "histogram_distance",
    "signature_distance",
    "distances",
    "feature_distances",
    "top_k",
    "ranking_order",
    "feature_scale",
    "floored_scale",
    "check_weights",
    "check_scale",
    "check_precision",
]

HISTOGRAM_MIN_INTERSECTION = 1e-3  # D_H <= 1 / 1e-3 - 1 = 999
S_ORDER_TOLERANCE = 1e-6  # larger inversions of s in a registered signature are an error
SCALE_FLOOR = 1e-9  # a feature whose std over the index is below this gets scale 1 (see feature_scale)
_CHUNK_ELEMENTS = 1 << 18  # elements of the largest temporary per chunk (2 MiB in float64)


# --------------------------------------------------------------------------------------------
# Inputs: weights W (index 0 weights the histogram term D_H, 1..21 the kinematic statistics,
# FEATURE_NAMES; None = all 1, D as written) and scales sigma.

def check_weights(weights) -> np.ndarray:
    if weights is None:
        return np.ones(N_FEATURES)
    w = np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != (N_FEATURES,):
        raise ValueError(f"weights must have {N_FEATURES} values, not {w.shape[0]}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("weights must be finite and >= 0")
    return w


def check_scale(scale) -> np.ndarray:
    if scale is None:
        return np.ones(N_FEATURES)
    s = np.asarray(scale, dtype=np.float64).reshape(-1)
    if s.shape != (N_FEATURES,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"scale must be {N_FEATURES} finite positive values")
    return s


def feature_scale(packed_or_signatures) -> np.ndarray:
    """sigma [22]: the standard deviation (ddof 0) of each feature over all index rows.

    FINDINGS.md: std beat MAD and no scaling. A feature whose std is below 1e-9 (constant over
    the index, e.g. a degenerate test index) gets scale 1 rather than a division by ~0: it then
    carries only the query's raw deviation."""
    if isinstance(packed_or_signatures, PackedSignatures):
        feats = packed_or_signatures.features
    else:
        feats = np.concatenate([np.asarray(s.features) for s in packed_or_signatures], axis=0)
    return floored_scale(np.asarray(feats, dtype=np.float64).std(axis=0))


def floored_scale(std) -> np.ndarray:
    """The rule sigma_l = std_l, or 1 where std_l is not finite or below SCALE_FLOOR (shared by
    `feature_scale` and the streamed scales of a stored table, transforms/normalization.py)."""
    std = np.asarray(std, dtype=np.float64)
    return np.where(np.isfinite(std) & (std > SCALE_FLOOR), std, 1.0)


# --------------------------------------------------------------------------------------------
# Packed signatures


def _float_keys(s: np.ndarray) -> np.ndarray:
    """Order-preserving map float32 -> uint32 (as int64), exact; -0.0 is folded onto 0.0."""
    s = np.asarray(s, dtype=np.float32) + np.float32(0.0)
    u = s.view(np.uint32).astype(np.int64)
    neg = (u & 0x80000000) != 0
    return np.where(neg, u ^ 0xFFFFFFFF, u | 0x80000000)


@dataclass(eq=False)
class PackedSignatures:
    """N signatures of one layout as concatenated rows.

    features: float32 [R, 22] (rows of clip k are features[offsets[k]:offsets[k+1]], for the
    registered layout in ascending s); offsets: int64 [N+1]; histograms: float32 [N, B] or None
    when the signatures' histograms differ in length.
    """

    features: np.ndarray
    offsets: np.ndarray
    histograms: np.ndarray | None
    layout: str
    config: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_signatures(cls, signatures: Sequence[Signature]) -> "PackedSignatures":
        signatures = list(signatures)
        if not signatures:
            raise ValueError("no signatures to pack")
        layouts = {s.layout for s in signatures}
        if len(layouts) != 1:
            raise ValueError(f"signatures of different layouts cannot be packed together: {sorted(layouts)}")
        layout = layouts.pop()
        sizes = np.array([s.rows for s in signatures], dtype=np.int64)
        if np.any(sizes < 1):
            raise ValueError("a signature has no rows")
        offsets = np.zeros(len(signatures) + 1, dtype=np.int64)
        np.cumsum(sizes, out=offsets[1:])
        feats = np.concatenate([np.asarray(s.features, dtype=np.float32) for s in signatures], axis=0)
        if feats.shape[1] != N_FEATURES:
            raise ValueError(f"signature features must have {N_FEATURES} columns")
        bins = {int(np.asarray(s.histogram).size) for s in signatures}
        hists = None
        if len(bins) == 1 and bins.pop() > 0:
            hists = np.stack([np.asarray(s.histogram, dtype=np.float32) for s in signatures])
        configs = {s.config for s in signatures}
        return cls(feats, offsets, hists, layout, configs.pop() if len(configs) == 1 else "")

    def __post_init__(self):
        # Also run for direct construction (e.g. from Parquet columns in store.py): the batched
        # search relies on ascending s within each clip, so that is checked (and tiny float32
        # inversions repaired) here, once per index.
        self.features = np.asarray(self.features, dtype=np.float32)
        self.offsets = np.asarray(self.offsets, dtype=np.int64)
        if self.features.ndim != 2 or self.features.shape[1] != N_FEATURES:
            raise ValueError(f"features must be [R, {N_FEATURES}]")
        if self.offsets.ndim != 1 or self.offsets.size < 2 or self.offsets[0] != 0 \
                or self.offsets[-1] != self.features.shape[0] or np.any(np.diff(self.offsets) < 1):
            raise ValueError("offsets must rise from 0 to the row count, at least one row per clip")
        self._validate()

    def __getstate__(self):  # caches are derived: do not ship them to Beam workers
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def _validate(self):
        if self.layout == "canonical":
            if len(set(np.diff(self.offsets).tolist())) != 1:
                raise ValueError("canonical signatures must all have the same number of rows")
        elif self.layout == "registered":
            if not np.all(np.isfinite(self.features[:, 0])):
                raise ValueError("non-finite s values")
            d = np.diff(self.features[:, 0])
            inner = np.ones(d.shape, dtype=bool)
            inner[self.offsets[1:-1] - 1] = False  # differences across clip boundaries
            bad = np.flatnonzero(inner & (d < 0))
            if bad.size:
                if np.min(d[bad]) < -S_ORDER_TOLERANCE:
                    raise ValueError("registered signatures must have rows in ascending s")
                # The signature sorts by s rounded to 1e-9, so float32 s may invert by ~1e-9:
                # make s non-decreasing (running max) in the clips concerned (a loop over those only).
                feats = self.features if self.features.flags.writeable else self.features.copy()
                for k in np.unique(np.searchsorted(self.offsets, bad, side="right") - 1):
                    a, b = self.offsets[k], self.offsets[k + 1]
                    feats[a:b, 0] = np.maximum.accumulate(feats[a:b, 0])
                self.features = feats
        else:
            raise ValueError(f"unknown layout {self.layout!r}")

    @property
    def n(self) -> int:
        return int(self.offsets.size - 1)

    def __len__(self) -> int:
        return self.n

    @property
    def s(self) -> np.ndarray:
        """The s column of all rows (float32 [R])."""
        return self.features[:, 0]

    @property
    def sizes(self) -> np.ndarray:
        return np.diff(self.offsets)

    def signature(self, k: int) -> Signature:
        a, b = int(self.offsets[k]), int(self.offsets[k + 1])
        hist = self.histograms[k] if self.histograms is not None else np.zeros(0, np.float32)
        return Signature(self.features[a:b], hist, np.zeros((b - a, 2), np.int32), (), self.config, self.layout)

    def subset(self, clips: Sequence[int] | np.ndarray) -> "PackedSignatures":
        clips = np.asarray(clips, dtype=np.int64).reshape(-1)
        sizes = self.sizes[clips]
        offsets = np.zeros(clips.size + 1, dtype=np.int64)
        np.cumsum(sizes, out=offsets[1:])
        rows = np.repeat(self.offsets[clips] - offsets[:-1], sizes) + np.arange(offsets[-1])
        hists = self.histograms[clips] if self.histograms is not None else None
        return PackedSignatures(self.features[rows], offsets, hists, self.layout, self.config)

    # Cached derived arrays (the index is fixed while queries come and go).
    def _keys(self) -> np.ndarray:
        if "keys" not in self._cache:
            clip = np.repeat(np.arange(self.n, dtype=np.int64), self.sizes)
            self._cache["keys"] = (clip << 32) | _float_keys(self.features[:, 0])
        return self._cache["keys"]

    def _runs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row: rank inside its clip's run of equal s, and that run's length."""
        if "runs" not in self._cache:
            keys = self._keys()
            first = np.searchsorted(keys, keys, side="left")
            self._cache["runs"] = (np.arange(keys.size) - first, np.searchsorted(keys, keys, side="right") - first)
        return self._cache["runs"]

    def _s64(self) -> np.ndarray:
        if "s64" not in self._cache:
            self._cache["s64"] = self.features[:, 0].astype(np.float64)
        return self._cache["s64"]

    def _scaled(self, sigma: np.ndarray) -> np.ndarray:
        key = ("scaled", sigma.tobytes())
        hit = self._cache.get(key)
        if hit is None:
            for k in [k for k in list(self._cache) if isinstance(k, tuple) and k[0] == "scaled"]:
                self._cache.pop(k, None)
            hit = self.features.astype(np.float64) / sigma
            self._cache[key] = hit
        return hit

    def _windows(self, xw: np.ndarray, w: int) -> np.ndarray:
        key = ("win", id(xw), w)
        hit = self._cache.get(key)
        if hit is None or hit[0] is not xw:
            for k in [k for k in list(self._cache) if isinstance(k, tuple) and k[0] == "win"]:
                self._cache.pop(k, None)
            hit = (xw, _padded_windows(xw, w))
            self._cache[key] = hit
        return hit[1]

    def _weighted(self, active: np.ndarray, mult: np.ndarray, dtype=np.float64) -> np.ndarray:
        """Rows [R, len(active)] of features[:, active] * mult (mult = W / sigma), in `dtype`."""
        key = ("w", active.tobytes(), mult.tobytes(), np.dtype(dtype).str)
        hit = self._cache.get(key)
        if hit is None:
            for k in [k for k in list(self._cache) if isinstance(k, tuple) and k[0] == "w"]:
                self._cache.pop(k, None)  # keep one weighting: an index serves one configuration at a time
            # C order: features[:, active] comes out column-major, which made every per-clip
            # reshape / row access of the scoring a strided copy. A block of rows at a time:
            # whole-set temporaries (2.5x the result) were fresh memory, slow on a VM.
            hit = np.empty((self.features.shape[0], active.size), dtype=dtype)
            step = 1 << 14
            for a in range(0, hit.shape[0], step):
                b = min(hit.shape[0], a + step)
                hit[a:b] = (self.features[a:b, active].astype(np.float64) * mult).astype(dtype, copy=False)
            self._cache[key] = hit
        return hit


# --------------------------------------------------------------------------------------------
# Scoring


def histogram_distance(h: np.ndarray, hists: np.ndarray) -> np.ndarray:
    """D_H = 1 / max(sum_b min(h_b, h'_b), 1e-3) - 1, for one h against hists [N, B] (or [B]);
    each histogram renormalised to sum 1 first."""
    h = np.asarray(h, dtype=np.float64)
    hists = np.asarray(hists, dtype=np.float64)
    if hists.shape[-1] != h.shape[-1]:
        raise ValueError("histograms have different bin counts")
    # renormalised to sum 1 in float64 (stored float32 sums are 1 +- 1e-7): D_H(h, h) = 0
    h = h / max(float(h.sum()), 1e-300)
    hists = hists / np.maximum(hists.sum(axis=-1, keepdims=True), 1e-300)
    inter = np.minimum(hists, h).sum(axis=-1)
    # clipped at 0: float32 histograms may sum to 1 + 1e-7, which must not give D_H < 0
    return np.maximum(1.0 / np.maximum(inter, HISTOGRAM_MIN_INTERSECTION) - 1.0, 0.0)


def _nearest_first(sorted_s: np.ndarray, pos: np.ndarray, lo_bound: np.ndarray, hi_bound: np.ndarray,
                   target: np.ndarray, first_of) -> np.ndarray:
    """Index of the element closest to `target` in sorted_s[lo_bound:hi_bound] given pos = first
    index with sorted_s >= target (searchsorted left); ties -> lowest index (first_of(i) returns
    the first index holding the same value as i)."""
    has_right = pos < hi_bound
    has_left = pos > lo_bound
    right = np.minimum(pos, hi_bound - 1)
    left = np.maximum(pos - 1, lo_bound)
    d_right = np.where(has_right, np.abs(sorted_s[right] - target), np.inf)
    d_left = np.where(has_left, np.abs(target - sorted_s[left]), np.inf)
    take_left = d_left <= d_right
    out = np.where(take_left, left, right)
    if np.any(take_left):
        out = np.where(take_left, first_of(out), out)
    return out


def _split_weights(weights, scale, histogram: bool):
    w = check_weights(weights)
    sigma = check_scale(scale)
    active = np.flatnonzero(w[1:] > 0) + 1
    mult = w[active] / sigma[active]
    w_hist = float(w[0]) if histogram else 0.0
    return w, sigma, active, mult, w_hist


def check_precision(precision: str):
    if precision not in ("float64", "float32"):
        raise ValueError("precision must be 'float64' or 'float32'")
    return np.float64 if precision == "float64" else np.float32


def _query_arrays(query: Signature, active, mult, dtype=np.float64):
    qf = np.asarray(query.features)
    if qf.ndim != 2 or qf.shape[1] != N_FEATURES or qf.shape[0] < 1:
        raise ValueError(f"query features must be [P>=1, {N_FEATURES}]")
    qs = qf[:, 0].astype(np.float32)
    if qs.size > 1 and np.any(np.diff(qs) < 0):
        if np.min(np.diff(qs)) >= -S_ORDER_TOLERANCE:
            qs = np.maximum.accumulate(qs)  # tiny inversions from sorting by rounded s, as above
        # larger inversions: left as they are; the registered path rejects them
    qw = np.ascontiguousarray((qf[:, active].astype(np.float64) * mult).astype(dtype, copy=False))  # C order, as _weighted
    return qw, qs.astype(np.float64)


def _chunks(n: int, per_clip_elements: int):
    step = max(1, _CHUNK_ELEMENTS // max(per_clip_elements, 1))
    for a in range(0, n, step):
        yield a, min(n, a + step)


def _window_min(rows_win: np.ndarray, start: np.ndarray, span: np.ndarray, other: np.ndarray, want_args: bool):
    """Minimal L1 cost of each `other` row against the 2w+1 rows starting at `start`.

    rows_win: sliding-window view [R, 2w+1, L] of the (padded) rows searched; start: [...]
    window start rows; span: [...] hi - start (window positions beyond it are invalid);
    other: [..., L] the rows they are compared with. Returns (min [...], argmin offset [...]);
    np.argmin gives the first minimum, i.e. the lowest row index on ties."""
    block = rows_win[start]  # [..., 2w+1, L]: one contiguous copy per window
    block -= other[..., None, :]
    np.abs(block, out=block)
    cost = np.einsum("...tl->...t", block)
    width = cost.shape[-1]
    short = span < width - 1  # windows clipped at a signature's end: only those need the mask
    if short.any():
        sel = np.nonzero(short)
        part = cost[sel]
        part[np.arange(width)[None, :] > span[sel][:, None]] = np.inf
        cost[sel] = part
    if want_args:
        off = np.argmin(cost, axis=-1)
        return np.take_along_axis(cost, off[..., None], axis=-1)[..., 0], off
    best = cost[..., 0].copy()
    for k in range(1, width):  # elementwise minimum over the short last axis: faster than .min(-1)
        np.minimum(best, cost[..., k], out=best)
    return best, None


def _padded_windows(rows: np.ndarray, w: int) -> np.ndarray:
    """[R, 2w+1, L] view: window k holds rows k..k+2w (rows padded with 2w zero rows)."""
    pad = np.concatenate([rows, np.zeros((2 * w, rows.shape[1]), dtype=rows.dtype)], axis=0)
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * w + 1, axis=0).transpose(0, 2, 1)


def _tie_position(first: np.ndarray, stop: np.ndarray, rank: np.ndarray, run: np.ndarray) -> np.ndarray:
    """j_i when several rows of S' are equally close in s (a run first..stop-1 of equal s): the
    row at the same relative position as row i inside its own run of equal s in S (rank of
    `run` rows), cell-centred: first + floor((rank + 1/2) * n' / n), exact in integers. A row
    with a unique s lands in the middle of the run; identical signatures map row to row."""
    return first + ((2 * rank + 1) * (stop - first)) // (2 * run)


def _registered_core(qw, qs, packed: PackedSignatures, xw, window: int, want_args: bool):
    """Both registration directions for all clips.

    Returns (m1 [N] mean over query rows of the minimal cost, m2 [N] mean over clip rows, and if
    want_args: c1 [P, N] global clip row chosen for each query row, c2 [R] query row chosen for
    each clip row)."""
    P, L = qw.shape
    n = packed.n
    offsets, sizes = packed.offsets, packed.sizes
    s_all = packed._s64()
    w = int(window)
    if w < 0:
        raise ValueError("window must be >= 0")
    if not want_args and qw.dtype == np.float64 and xw.dtype == np.float64 and _kernels.enabled():
        # Compiled: the same windows, ties and clipping, one pass over each clip's rows
        # (transforms/_kernels.py); the numpy path below stays for float32 and want_args.
        q_first_row = np.searchsorted(qs, qs, side="left")
        x_rank, x_run = packed._runs()
        m1, m2 = _kernels.registered_costs(qw, qs, np.arange(P) - q_first_row,
                                           np.searchsorted(qs, qs, side="right") - q_first_row,
                                           xw, s_all, offsets, x_rank, x_run, w)
        return m1, m2, None, None
    keys = packed._keys()
    qkeys = _float_keys(qs.astype(np.float32))
    width = 2 * w + 1
    m1 = np.empty(n)
    m2 = np.empty(n)
    c1 = np.empty((P, n), dtype=np.int64) if want_args else None
    c2 = np.empty(packed.features.shape[0], dtype=np.int64) if want_args else None
    xwin = packed._windows(xw, w)
    qwin = _padded_windows(qw, w)
    q_first_row = np.searchsorted(qs, qs, side="left")
    q_rank = np.arange(P) - q_first_row  # rank of each query row inside its run of equal s
    q_run = np.searchsorted(qs, qs, side="right") - q_first_row
    x_rank, x_run = packed._runs()
    # ---- direction 1: each query row against a window of every clip ----
    for a, b in _chunks(n, P * width * max(L, 1)):
        clips = np.arange(a, b, dtype=np.int64)
        off = offsets[a:b][None, :]  # [1, C]
        end = offsets[a + 1 : b + 1][None, :]
        ra = int(offsets[a])
        local = keys[ra : int(offsets[b])]  # binary searches stay inside the chunk (cache-resident)
        pos = np.searchsorted(local, (clips[None, :] << 32) | qkeys[:, None], side="left") + ra  # [P, C]
        first_of = lambda g: np.searchsorted(local, keys[g], side="left") + ra  # noqa: E731
        j = _nearest_first(s_all, pos, off, end, qs[:, None], first_of)  # first row of the tied run
        stop = np.searchsorted(local, keys[j], side="right") + ra
        j = _tie_position(j, stop, q_rank[:, None], q_run[:, None])
        lo = np.maximum(j - w, off)
        span = np.minimum(j + w, end - 1) - lo
        best, arg = _window_min(xwin, lo, span, qw[:, None, :], want_args)
        m1[a:b] = best.mean(axis=0, dtype=np.float64)
        if want_args:
            c1[:, a:b] = lo + arg
    # ---- direction 2: each clip row against a window of the query ----
    q_first = lambda i: np.searchsorted(qs, qs[i], side="left")  # noqa: E731
    mean_rows = max(1, int(np.ceil(offsets[-1] / n)))
    for a, b in _chunks(n, mean_rows * width * max(L, 1)):
        ra, rb = int(offsets[a]), int(offsets[b])
        s = s_all[ra:rb]
        pos = np.searchsorted(qs, s, side="left")
        i = _nearest_first(qs, pos, 0, P, s, q_first)
        i = _tie_position(i, np.searchsorted(qs, qs[i], side="right"), x_rank[ra:rb], x_run[ra:rb])
        lo = np.maximum(i - w, 0)
        span = np.minimum(i + w, P - 1) - lo
        best, arg = _window_min(qwin, lo, span, xw[ra:rb], want_args)
        m2[a:b] = np.add.reduceat(best.astype(np.float64, copy=False), offsets[a:b] - ra) / sizes[a:b]
        if want_args:
            c2[ra:rb] = lo + arg
    return m1, m2, c1, c2


def _canonical_core(qw, packed: PackedSignatures, xw) -> np.ndarray:
    P = qw.shape[0]
    if packed.sizes[0] != P:
        raise ValueError(f"registration=False needs equal row counts: query {P}, index {int(packed.sizes[0])}")
    n = packed.n
    out = np.empty(n)
    if qw.shape[1] == 0:
        out[:] = 0.0
        return out
    x3 = xw.reshape(n, P * qw.shape[1])
    q = qw.reshape(-1)
    if q.dtype == np.float64 and x3.dtype == np.float64 and _kernels.enabled():
        return _kernels.canonical_l1(q, x3) * (2.0 / P)  # compiled: one pass, no temporaries
    for a, b in _chunks(n, q.size):
        out[a:b] = np.abs(x3[a:b] - q).sum(axis=1, dtype=np.float64)
    return out * (2.0 / P)


def distances(
    query: Signature,
    packed: PackedSignatures,
    *,
    weights=None,
    scale=None,
    window: int = 7,
    histogram: bool = True,
    registration: bool = True,
    precision: str = "float64",
    mirror: bool = False,
    clips: np.ndarray | None = None,
) -> np.ndarray:
    """D(query, clip k) for every clip of `packed`, float64 [N]. See the module docstring.

    precision: "float64" (default) or "float32" for the per-row costs (sums stay float64);
    float32 is about twice as fast on the registered path, relative error ~1e-6.
    mirror: canonical layout (registration=False) only: min over the query and its left/right
    mirror (ignored for registered signatures, and where `mirror_permutation` is None).
    clips: positions in `packed` (e.g. a shortlist): D of those only, [len(clips)], exactly
    `distances(query, packed.subset(clips), ...)`; the compiled float64 path reads their float32
    rows in place, weighted on the fly (such copies were most of a shortlisted query's time)."""
    w, sigma, active, mult, w_hist = _split_weights(weights, scale, histogram)
    dtype = check_precision(precision)
    if clips is not None:
        clips = np.asarray(clips, dtype=np.int64).reshape(-1)
        if dtype != np.float64 or not _kernels.enabled():
            return distances(query, packed.subset(clips), weights=weights, scale=scale, window=window,
                             histogram=histogram, registration=registration, precision=precision, mirror=mirror)
    qw, qs = _query_arrays(query, active, mult, dtype)
    xw = packed._weighted(active, mult, dtype) if clips is None else None
    if registration:
        if packed.layout != "registered":
            raise ValueError("registration needs the registered layout (rows in ascending s)")
        if np.any(np.diff(qs) < 0):
            raise ValueError("registration needs the query's rows in ascending s")
        if clips is None:
            m1, m2, _, _ = _registered_core(qw, qs, packed, xw, window, want_args=False)
        else:
            from ._shortlist_kernels import registered_at  # numba's: the compiled path only

            m1, m2 = registered_at(qw, qs, packed, active, mult, window, clips)
        d = m1 + m2
    else:
        def core(q):
            if clips is None:
                return _canonical_core(q, packed, xw)
            from ._shortlist_kernels import canonical_at  # numba's: the compiled path only

            return canonical_at(q, packed, active, mult, clips)

        d = core(qw)
        perm = mirror_permutation(query) if mirror else None
        if perm is not None:
            np.minimum(d, core(qw[perm]), out=d)
    if w_hist > 0:
        d = d + w_hist * _hist_term(query, packed, clips)
    return d


def _hist_term(query: Signature, packed: PackedSignatures, clips=None) -> np.ndarray:
    if packed.histograms is None:
        raise ValueError("the packed signatures have no (consistent) histograms")
    return histogram_distance(query.histogram, packed.histograms if clips is None else packed.histograms[clips])


def feature_distances(
    query: Signature,
    packed: PackedSignatures,
    *,
    weights=None,
    scale=None,
    window: int = 7,
    histogram: bool = True,
    registration: bool = True,
    mirror: bool = False,
) -> np.ndarray:
    """Per-feature terms [N, 22]: column 0 = D_H (0 when histogram=False), column l = D_F(l) on
    sigma-scaled features, with the registration chosen by `weights` (and `scale`); with mirror
    (canonical layout), per clip the terms of the orientation (query or its mirror) of lower
    weighted total. distances(...) == feature_distances(...) @ weights (up to rounding)."""
    w, sigma, active, mult, w_hist = _split_weights(weights, scale, histogram)
    qf = np.asarray(query.features, dtype=np.float64) / sigma
    xf = packed._scaled(sigma)
    n = packed.n
    out = np.zeros((n, N_FEATURES))
    if registration:
        qw, qs = _query_arrays(query, active, mult)
        if np.any(np.diff(qs) < 0):
            raise ValueError("registration needs the query's rows in ascending s")
        if packed.layout != "registered":
            raise ValueError("registration needs the registered layout (rows in ascending s)")
        xw = packed._weighted(active, mult)
        _, _, c1, c2 = _registered_core(qw, qs, packed, xw, window, want_args=True)
        P = qf.shape[0]
        # direction 1: mean over query rows of |q_i - x_c(i)|
        for a, b in _chunks(n, P * N_FEATURES):
            diff = np.abs(xf[c1[:, a:b], 1:] - qf[:, None, 1:])  # [P, C, 21]
            out[a:b, 1:] = diff.mean(axis=0)
        # direction 2: per clip, mean over its rows of |x_j - q_c'(j)|
        diff2 = np.abs(xf[:, 1:] - qf[c2, 1:])  # [R, 21]
        out[:, 1:] += np.add.reduceat(diff2, packed.offsets[:-1], axis=0) / packed.sizes[:, None]
    else:
        P = qf.shape[0]
        if packed.sizes[0] != P:
            raise ValueError("registration=False needs equal row counts")
        x3 = xf.reshape(n, P, N_FEATURES)
        perm = mirror_permutation(query) if mirror else None
        qm = qf[perm] if perm is not None else None
        for a, b in _chunks(n, P * N_FEATURES):
            out[a:b, 1:] = np.abs(x3[a:b, :, 1:] - qf[None, :, 1:]).sum(axis=1) * (2.0 / P)
            if qm is not None:
                alt = np.abs(x3[a:b, :, 1:] - qm[None, :, 1:]).sum(axis=1) * (2.0 / P)
                better = alt @ w[1:] < out[a:b, 1:] @ w[1:]
                out[a:b, 1:][better] = alt[better]
    if histogram and packed.histograms is not None:
        out[:, 0] = _hist_term(query, packed)
    return out


def signature_distance(
    q: Signature,
    k: Signature,
    *,
    weights=None,
    scale=None,
    window: int = 7,
    histogram: bool = True,
    registration: bool = True,
    mirror: bool = False,
) -> float:
    """D(q, k) of README, The method 3 (one pair; see `distances` for many)."""
    packed = PackedSignatures.from_signatures([k])
    return float(
        distances(q, packed, weights=weights, scale=scale, window=window, histogram=histogram,
                  registration=registration, mirror=mirror)[0]
    )


def ranking_order(d: np.ndarray, k: int | None = None) -> np.ndarray:
    """Ascending distance, ties by index (NaN treated as +inf)."""
    d = np.where(np.isnan(d), np.inf, d)
    n = d.size
    if k is None or k >= n:
        return np.argsort(d, kind="stable")
    k = max(int(k), 0)
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    part = np.argpartition(d, k - 1)[:k]
    kth = d[part].max()
    cand = np.flatnonzero(d <= kth)  # all ties of the k-th value, so the index tie-break is exact
    return cand[np.lexsort((cand, d[cand]))][:k]


def top_k(query: Signature, packed: PackedSignatures, k: int, **kw) -> tuple[np.ndarray, np.ndarray]:
    """The k nearest clips: (positions in `packed`, distances), ascending, ties by position."""
    d = distances(query, packed, **kw)
    idx = ranking_order(d, k)
    return idx, d[idx]
