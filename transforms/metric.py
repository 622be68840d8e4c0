"""A learned, linear retrieval metric on the canonical signature (Beam-free, numpy/scipy only).

What is learned, from what: when the index is built with labels (`index --labels`, option
`--metric auto`), `fit_metric` learns a linear map of the canonical signature (the 120
name-matched pairs x 21 kinematic statistics = 2,520 numbers per clip; `s` is left out) from the
index's own labelled clips:

    x = features[:, 1:] flattened                       (2,520 values)
    z = (t(x) - mean) / std                              (per value; t = signed square root, see
                                                          FEATURE_TRANSFORMS; std floored)
    y = (z @ P) @ L                                      P: PCA to `pca_dims` (from the labelled
                                                          rows), L: shrinkage LDA (within-class
                                                          covariance shrunk towards its trace,
                                                          `shrinkage`), C - 1 directions
    e = y / |y|                                          the embedding (float32, unit length)
    D(q, k) = 1 - <e_q, e_k>                             cosine distance, in [0, 2]

P @ L is stored as one [2520, C-1] matrix, so a query costs one small matrix product and the
index one dot product per clip. Unlabelled clips are embedded by the same map (it is a function
of the signature only). Clips without a canonical signature (marker sets, unknown rigs) cannot
be embedded: they are scored with the configuration's fallback distance times a calibration
factor (median metric distance / median fallback distance over index pairs that have both,
the same rule `normalization.calibrate` uses for the canonical/generic pair).

Where it is stored: `metric-<generation>.npz` beside `normalization-<generation>.json` of the
same generation (written through apache_beam FileSystems, so any Beam filesystem), with a format
version, the signature version it was fitted on and a sha256 of its arrays
(transforms/metric_file.py); `load_metric` refuses a file of another format / signature version or whose checksum
does not match. How to turn it off: `query` / `evaluate --metric none` (the product's rankings
are then exactly those without a metric), `index --metric none` (none is fitted).

Why a linear LDA-type metric: the hand-made distance weights every pair and statistic the same
way for every source; statistics that differ between capture sources (marker placement, frame
rate, noise: Kinect bones jitter) but not between motions dominate it, so rankings cluster by
source. A metric learned from labels over several sources keeps the directions that separate
motions and whitens those that vary within a class (across performers and sources).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .degrade import NoiseOptions
from .signature import N_FEATURES, SIGNATURE_FORMAT_VERSION, Signature

__all__ = [
    "DEFAULT_PCA_DIMS",
    "DEFAULT_SHRINKAGE",
    "DEFAULT_TRANSFORM",
    "DEFAULT_NOISE",
    "MIN_CLASSES",
    "MIN_PER_CLASS",
    "FEATURE_TRANSFORMS",
    "Metric",
    "MetricError",
    "feature_matrix",
    "fit_metric",
    "metric_eligible",
    "degraded_noise_pairs",
    "VIDEO_FUSION_WEIGHT",
    "VIDEO_EXPANSION",
]

CANONICAL_PAIRS = 120
N_STATS = N_FEATURES - 1  # features 1..21
# Fixed on the development split only (bench/retrieval_quality.py --metric-dev): see README.
DEFAULT_PCA_DIMS = 400
DEFAULT_SHRINKAGE = 0.1
DEFAULT_TRANSFORM = "ssqrt"
# `--metric auto` fits only when the labels cover at least MIN_CLASSES classes with at least
# MIN_PER_CLASS labelled clips each (fewer: a within-class covariance cannot be estimated).
MIN_CLASSES = 3
# The degraded-view noise term of `index --metric auto` (transforms/degrade.py; None: off).
DEFAULT_NOISE: NoiseOptions | None = NoiseOptions()
MIN_PER_CLASS = 2
STD_FLOOR = 1e-9
# A video query whose person was seen small (the video path smoothed its depth: Query.depth_smoothed)
# is ranked by the metric distance plus this weight times the default configuration's distance (on
# the metric's scale: the stored calibration factor). Why: there the estimator's depth is mostly
# noise and the metric's nearest class takes the whole top 5 (real KTH clips: learned 5/16 vs
# default 9/16 hit@5 on the development half); the default distance keeps the ranking diverse.
# Fixed on the development data only (bench/video_metric_dev.py, shipped noise term: real half A
# hit@5 5 / 7 / 7 / 10 of 16 at 0 / 0.5 / 1 / 2, rendered fold bd vs the whole index 0.752-0.756);
# 0 turns it off.
VIDEO_FUSION_WEIGHT = 2.0
# Other video queries (not depth-smoothed) are expanded (Metric.expand) by their VIDEO_EXPANSION
# nearest reference clips (stored with the metric: every shard expands alike). Why: the video
# domain moves a query off the class clusters; its nearest clips pull it back. Fixed on the
# development data (bench/video_metric_dev.py --expand: rendered fold bd vs the whole index 0.753
# -> 0.796; expanding small-person queries too: real half A 10 -> 6 of 16); 0 turns it off.
VIDEO_EXPANSION = 10
_EXPANSION_CACHE = 4096  # expanded queries remembered per metric (per worker)
MAX_REFERENCE = 10_000  # at most this many reference embeddings are stored (evenly spaced rows)


class MetricError(ValueError):
    """A metric file that cannot be used (other format / signature version, bad checksum, shape)."""


def _ssqrt(x):
    return np.sign(x) * np.sqrt(np.abs(x))


FEATURE_TRANSFORMS = {"none": lambda x: x, "ssqrt": _ssqrt}


def feature_matrix(signatures: Sequence[Signature | np.ndarray]) -> np.ndarray:
    """Canonical signatures (or their [120, 22] feature arrays) -> float64 [N, 2520] (s dropped)."""
    out = []
    for s in signatures:
        f = np.asarray(s.features if isinstance(s, Signature) else s, dtype=np.float64)
        if f.shape != (CANONICAL_PAIRS, N_FEATURES):
            raise ValueError(f"a canonical signature is [{CANONICAL_PAIRS}, {N_FEATURES}], not {list(f.shape)}")
        out.append(f[:, 1:].reshape(-1))
    return np.stack(out) if out else np.zeros((0, CANONICAL_PAIRS * N_STATS))


@dataclass(eq=False)
class Metric:
    """mean, std: [D] of the transformed features over the fit rows; projection: [D, k] (PCA
    then LDA, one matrix); center: [k] subtracted before the cosine (the fit rows' mean
    embedding, so the cosine measures directions around the data, not around 0); reference:
    optional [R, k] unit embeddings of the labelled fit clips (query expansion, `expand`)."""

    mean: np.ndarray
    std: np.ndarray
    projection: np.ndarray
    center: np.ndarray
    transform: str = DEFAULT_TRANSFORM
    signature: str = "canonical"
    signature_version: str = SIGNATURE_FORMAT_VERSION
    info: dict = field(default_factory=dict)
    reference: np.ndarray | None = None

    def __post_init__(self):
        self.mean = np.asarray(self.mean, dtype=np.float64).reshape(-1)
        self.std = np.asarray(self.std, dtype=np.float64).reshape(-1)
        self.projection = np.asarray(self.projection, dtype=np.float64)
        self.center = np.asarray(self.center, dtype=np.float64).reshape(-1)
        d = CANONICAL_PAIRS * N_STATS
        if self.mean.shape != (d,) or self.std.shape != (d,) or self.projection.ndim != 2 \
                or self.projection.shape[0] != d or self.center.shape != (self.projection.shape[1],):
            raise MetricError("metric arrays have inconsistent shapes")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.projection))
                and np.all(np.isfinite(self.center)) and np.all(self.std > 0)):
            raise MetricError("metric arrays hold non-finite values or non-positive scales")
        if self.transform not in FEATURE_TRANSFORMS:
            raise MetricError(f"unknown feature transform {self.transform!r}")
        if self.reference is not None:
            self.reference = np.asarray(self.reference, dtype=np.float32)
            if self.reference.ndim != 2 or self.reference.shape[1] != self.dims or not np.isfinite(self.reference).all():
                raise MetricError("metric reference embeddings have a wrong shape or non-finite values")
        # query -> its expansion: every shard a worker scores ranks the same video query, and the
        # reference search (up to MAX_REFERENCE rows) would otherwise run once per shard
        self._expansions: dict = {}

    @property
    def dims(self) -> int:
        return int(self.projection.shape[1])

    def embed_matrix(self, x: np.ndarray) -> np.ndarray:
        """[N, 2520] raw features -> float32 [N, k] unit vectors (a zero vector stays zero)."""
        z = (FEATURE_TRANSFORMS[self.transform](np.asarray(x, dtype=np.float64)) - self.mean) / self.std
        y = z @ self.projection - self.center
        n = np.linalg.norm(y, axis=1, keepdims=True)
        return (y / np.where(n > 0, n, 1.0)).astype(np.float32)

    def embed(self, signatures: Sequence[Signature | np.ndarray]) -> np.ndarray:
        return self.embed_matrix(feature_matrix(signatures))

    def embed_packed(self, features: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """Packed canonical rows ([N*120, 22], PackedSignatures.features) -> [N, k]."""
        f = np.asarray(features)
        n = f.shape[0] // CANONICAL_PAIRS
        out = np.empty((n, self.dims), dtype=np.float32)
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            x = f[a * CANONICAL_PAIRS:b * CANONICAL_PAIRS, 1:].astype(np.float64).reshape(b - a, -1)
            out[a:b] = self.embed_matrix(x)
        return out

    def expand(self, e: np.ndarray, k: int) -> np.ndarray:
        """Average query expansion of an embedded query e: e + the mean of its k nearest reference
        embeddings (ties by reference order), renormalised; e itself without a reference or k <= 0."""
        if k <= 0 or self.reference is None or self.reference.shape[0] == 0:
            return e
        key = (k, np.asarray(e, np.float32).tobytes())
        hit = self._expansions.get(key)
        if hit is not None:
            return hit
        d = self.distances(e, self.reference)
        nn = np.argsort(d, kind="stable")[:k]
        y = np.asarray(e, np.float64) + self.reference[nn].astype(np.float64).mean(axis=0)
        n = np.linalg.norm(y)
        out = (y / n).astype(np.float32) if n > 0 else np.array(e, np.float32)
        out.flags.writeable = False  # shared by every shard's ranking of this query
        if len(self._expansions) >= _EXPANSION_CACHE:
            self._expansions.clear()
        self._expansions[key] = out
        return out

    @staticmethod
    def distances(query: np.ndarray, embedded: np.ndarray) -> np.ndarray:
        """1 - cosine of one embedded query [k] to embedded (unit) clips [N, k], float64 [N],
        computed as |e_k - e_q|^2 / 2 (equal for unit vectors; exactly 0 for identical ones)."""
        diff = np.asarray(embedded, dtype=np.float64) - np.asarray(query, dtype=np.float64).reshape(1, -1)
        return 0.5 * np.einsum("ij,ij->i", diff, diff)

    def arrays(self) -> dict[str, np.ndarray]:
        out = {"mean": self.mean, "std": self.std, "projection": self.projection, "center": self.center}
        if self.reference is not None:
            out["reference"] = self.reference
        return out

    def checksum(self) -> str:
        h = hashlib.sha256()
        for name, a in sorted(self.arrays().items()):
            a = np.ascontiguousarray(a, dtype="<f8")
            h.update(name.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(json.dumps([self.transform, self.signature, self.signature_version]).encode())
        return h.hexdigest()


def _principal_axes(xc: np.ndarray, k: int) -> np.ndarray:
    """The k leading principal axes [k, D] of centred rows xc [n, D] (through the n x n Gram
    matrix when n < D: the same axes as an SVD, much cheaper for n << D)."""
    from scipy.linalg import eigh

    n, d = xc.shape
    if n < d:
        g = xc @ xc.T
        evals, u = eigh(g)
        top = np.argsort(evals)[::-1][:k]
        sv = np.sqrt(np.maximum(evals[top], 1e-300))
        return (xc.T @ u[:, top] / sv).T
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    return vt[:k]


def metric_eligible(labels: Sequence[str | None], min_classes: int = MIN_CLASSES,
                    min_per_class: int = MIN_PER_CLASS) -> tuple[bool, str]:
    """Whether `--metric auto` fits: (yes/no, why)."""
    counts: dict = {}
    for l in labels:
        if l:
            counts[l] = counts.get(l, 0) + 1
    usable = sorted(c for c, n in counts.items() if n >= min_per_class)
    if len(usable) < min_classes:
        return False, (f"labels cover {len(usable)} classes with >= {min_per_class} clips "
                       f"(a metric needs >= {min_classes}); no metric fitted")
    return True, f"{len(usable)} classes with >= {min_per_class} labelled clips"


def fit_metric(x: np.ndarray | Sequence[Signature], labels: Sequence[str], *, pca_dims: int = DEFAULT_PCA_DIMS,
               shrinkage: float = DEFAULT_SHRINKAGE, transform: str = DEFAULT_TRANSFORM,
               min_per_class: int = MIN_PER_CLASS, extra: np.ndarray | None = None,
               noise: tuple[np.ndarray, np.ndarray] | None = None, noise_weight: float = 1.0) -> Metric:
    """Fit the metric on labelled clips: x [N, 2520] (feature_matrix) or canonical signatures,
    labels [N]. Classes with fewer than `min_per_class` clips are left out of the fit (they are
    still embedded). `extra` (optional [M, 2520]) adds unlabelled rows to the standardisation
    and the PCA only. `noise` (optional (clean [M, 2520], degraded [M, 2520]) raw features of
    clips and degraded views of them): the covariance of (degraded - clean) in the metric's
    standardised PCA space, times `noise_weight`, is added to the within-class covariance, so
    the metric also whitens the directions the degradation moves a clip along (and the
    degraded rows join the PCA). Deterministic (eigh / SVD, sign-fixed)."""
    from scipy.linalg import eigh

    if not isinstance(x, np.ndarray):
        x = feature_matrix(x)
    x = np.asarray(x, dtype=np.float64)
    labels = np.asarray([l if l else "" for l in labels], dtype=object)
    if x.ndim != 2 or x.shape[0] != labels.size:
        raise ValueError("x and labels differ in length")
    if not 0.0 <= shrinkage <= 1.0:
        raise ValueError("shrinkage must be in [0, 1]")
    if transform not in FEATURE_TRANSFORMS:
        raise ValueError(f"transform must be one of {sorted(FEATURE_TRANSFORMS)}")
    classes, counts = np.unique(labels[labels != ""], return_counts=True)
    classes = classes[counts >= min_per_class]
    keep = np.isin(labels, classes)
    if classes.size < 2:
        raise ValueError("fitting a metric needs at least two classes with enough labelled clips")
    xt = FEATURE_TRANSFORMS[transform](x[keep])
    y = labels[keep]
    tf = FEATURE_TRANSFORMS[transform]
    parts = [xt]
    if extra is not None:
        parts.append(tf(np.asarray(extra, np.float64)))
    if noise is not None:
        n_clean, n_deg = (tf(np.asarray(a, np.float64)) for a in noise)
        if n_clean.shape != n_deg.shape:
            raise ValueError("noise pairs differ in shape")
        parts.append(n_deg)
    base = np.concatenate(parts) if len(parts) > 1 else xt
    mean = base.mean(axis=0)
    std = base.std(axis=0)
    std = np.where(np.isfinite(std) & (std > STD_FLOOR), std, 1.0)
    z = (xt - mean) / std
    zb = (base - mean) / std
    # PCA (on all fit rows), deterministic signs
    k = int(min(pca_dims, zb.shape[0] - 1, zb.shape[1]))
    vt = _principal_axes(zb - zb.mean(axis=0), k)
    vt *= np.where(vt[np.arange(k), np.argmax(np.abs(vt), axis=1)] < 0, -1.0, 1.0)[:, None]
    p = z @ vt.T  # [n, k]
    # shrinkage LDA in PCA space
    n = p.shape[0]
    cls_index = np.searchsorted(classes, y)
    means = np.stack([p[cls_index == c].mean(axis=0) for c in range(classes.size)])
    priors = np.bincount(cls_index, minlength=classes.size) / n
    resid = p - means[cls_index]
    sw = resid.T @ resid / n
    if noise is not None and noise_weight > 0:
        dn = ((n_deg - n_clean) / std) @ vt.T
        sw = sw + noise_weight * (dn.T @ dn / dn.shape[0])
    # shrink the within-class covariance on its correlation scale (as scikit-learn's `shrinkage`)
    sd = np.sqrt(np.maximum(np.diag(sw), 1e-12))
    corr = sw / np.outer(sd, sd)
    corr = (1.0 - shrinkage) * corr + shrinkage * (np.trace(corr) / k) * np.eye(k)
    sw = corr * np.outer(sd, sd)
    mu = priors @ means
    dm = means - mu
    sb = (dm * priors[:, None]).T @ dm
    evals, evecs = eigh(sb, sw)
    order = np.argsort(evals)[::-1][: classes.size - 1]
    evecs = evecs[:, order]
    evecs *= np.where(evecs[np.argmax(np.abs(evecs), axis=0), np.arange(evecs.shape[1])] < 0, -1.0, 1.0)[None, :]
    projection = vt.T @ evecs  # [D, C-1]
    center = mu @ evecs
    info = {
        "method": "standardise, PCA, shrinkage LDA, cosine",
        "pca_dims": k, "shrinkage": float(shrinkage), "transform": transform,
        "n_clips": int(n), "n_extra": 0 if extra is None else int(np.asarray(extra).shape[0]),
        "n_noise_pairs": 0 if noise is None else int(n_clean.shape[0]),
        "noise_weight": float(noise_weight) if noise is not None else 0.0,
        "n_classes": int(classes.size), "classes": [str(c) for c in classes],
        "dims": int(projection.shape[1]), "min_per_class": int(min_per_class),
        "lda_eigenvalues": [float(v) for v in evals[order]],
    }
    m = Metric(mean, std, projection, center, transform=transform, info=info)
    lab = np.flatnonzero(labels != "")  # query expansion's reference: every labelled row, fitted class or not
    if lab.size > MAX_REFERENCE:
        lab = lab[np.linspace(0, lab.size - 1, MAX_REFERENCE).round().astype(np.int64)]
    m.reference = m.embed_matrix(x[lab])
    m.info["n_reference"] = int(lab.size)
    return m


# --------------------------------------------------------------------------------------------
# Ranking in metric space


def calibration_factor(metric: Metric, index, config="default", max_clips: int = 40) -> dict:
    """How fallback distances join the metric's scale: median(metric D) / median(the config's
    primary distance) over the pairs (a < b) of up to `max_clips` index clips that have the
    metric's signature (evenly spaced in index order: deterministic). The config's fallback
    distance is already calibrated onto its primary scale (`retrieval.clip_distances`), so this
    one factor puts it on the metric's scale."""
    from .distance import distances
    from .retrieval import resolve_config

    cfg = resolve_config(config)
    sig = metric.signature
    entry = {"factor": None, "n_pairs": 0,
             "method": "median(metric distance) / median(primary distance) over index pairs"}
    if sig not in index.packed or cfg.signature != sig:
        return entry
    p = index.packed[sig]
    pick = np.arange(p.n) if p.n <= max_clips else np.linspace(0, p.n - 1, max_clips).round().astype(np.int64)
    if pick.size < 2:
        return entry
    sub = p.subset(pick)
    emb = metric.embed_packed(sub.features)
    dm, dp = [], []
    for a in range(sub.n - 1):
        dm.append(Metric.distances(emb[a], emb[a + 1:]))
        dp.append(distances(sub.signature(a), sub, scale=index.scales[sig], **cfg.primary_kwargs())[a + 1:])
    med_m, med_p = float(np.median(np.concatenate(dm))), float(np.median(np.concatenate(dp)))
    entry.update(n_pairs=int(sum(len(x) for x in dm)), median_metric=med_m, median_primary=med_p,
                 factor=(med_m / med_p) if med_p > 0 else None)
    return entry


class MetricScorer:
    """A metric bound to one RetrievalIndex (or a shard of it): the index's clips that have the
    metric's signature are embedded once; `distances` scores a query against every clip.

    - query with the metric's signature: metric distance (1 - cosine) to the embedded clips;
      the other clips (no canonical signature) get the configuration's own distance
      (`retrieval.clip_distances`: fallback, calibrated) times `factor` (metric.info
      ["calibration"], else computed on this index);
    - query without it: the configuration's own distances unchanged (the metric cannot embed
      it). The metric applies to configurations whose primary signature is the metric's
      ("default"); others (e.g. "paper") are scored as without a metric."""

    def __init__(self, metric: Metric, index, config="default"):
        from .retrieval import resolve_config

        self.metric, self.index, self.config = metric, index, resolve_config(config)
        sig = metric.signature
        # Whether the metric applies depends on the configuration only, never on whether this
        # shard happens to hold embedded clips (shards must score alike).
        self.active = self.config.signature == sig
        if self.active and sig in index.packed:
            self.members = index.members[sig]
            self.embedded = metric.embed_packed(index.packed[sig].features)
        else:
            self.members = np.zeros(0, np.int64)
            self.embedded = np.zeros((0, metric.dims), np.float32)
        self.others = np.setdiff1d(np.arange(index.n), self.members)
        self._others = None
        cal = (metric.info.get("calibration") or {}).get("factor")
        self._factor = float(cal) if cal else None

    @property
    def factor(self) -> float:
        if self._factor is None:
            f = calibration_factor(self.metric, self.index, self.config).get("factor")
            self._factor = float(f) if f else 1.0
        return self._factor

    def embed_query(self, query_signatures: Mapping) -> np.ndarray | None:
        q = query_signatures.get(self.metric.signature)
        if not isinstance(q, Signature) or q.layout != "canonical" or q.rows != CANONICAL_PAIRS:
            return None
        return self.metric.embed([q])[0]

    def distances(self, query_signatures: Mapping, keep: np.ndarray | None = None, shortlist: int | None = None,
                  coarse=None, min_per_group: int = 10, fuse: float = 0.0, expand: int = 0) -> np.ndarray:
        """float64 [n]; +inf where incomparable. keep/shortlist/coarse: with a shortlist K, the
        clips scored by the fallback distance are first narrowed to their coarse shortlist
        (transforms/coarse.py) among `keep`; embedded clips are always scored exactly (one dot
        product each: cheaper than the coarse stage).

        fuse: w > 0 ranks by the metric distance + w x factor x the configuration's own distance
        (VIDEO_FUSION_WEIGHT, for video queries of a person seen small); the clips without the
        metric's signature are then scored (1 + w) x factor x their fallback distance, so both
        stay on one scale. With a shortlist the configuration's distances are computed for its
        coarse shortlist only; an embedded clip outside it gets the largest of them (it is ranked
        by its metric distance on top of a shared worst case). A query the metric cannot embed
        is ranked as without a metric whatever fuse is. expand: k > 0 expands the embedded query by its k nearest reference clips first
        (`Metric.expand`, VIDEO_EXPANSION: video queries of a person not seen small)."""
        from .retrieval import clip_distances

        e = self.embed_query(query_signatures) if self.active else None
        if e is None:
            return _config_distances(query_signatures, self.index, self.config, keep, shortlist, coarse, min_per_group)
        e = self.metric.expand(e, int(expand or 0))
        out = np.full(self.index.n, np.inf)
        out[self.members] = Metric.distances(e, self.embedded)
        fuse = float(fuse or 0.0)
        if fuse > 0 and self.members.size:
            dd = _config_distances(query_signatures, self.index, self.config, keep, shortlist, coarse,
                                   min_per_group)[self.members]
            fin = np.isfinite(dd)
            if fin.any():
                dd = np.where(fin, dd, dd[fin].max())
                out[self.members] += fuse * self.factor * dd
            else:  # nothing comparable by the configuration's distance: the metric alone
                fuse = 0.0
        if self.others.size:
            allowed = np.zeros(self.index.n, dtype=bool)
            allowed[self.others] = True
            if keep is not None:
                allowed &= keep
            if allowed.any():
                if shortlist and coarse is not None:
                    d = _config_distances(query_signatures, self.index, self.config, allowed, shortlist, coarse,
                                          min_per_group)[self.others]
                else:  # only the clips without the metric's signature: a cached sub-index of them
                    d = clip_distances(query_signatures, self._others_index(), self.config)
                out[self.others] = d * self.factor * (1.0 + fuse)
        return out

    def _others_index(self):
        if self._others is None:
            from .shortlist import subset_index

            self._others = subset_index(self.index, self.others)
        return self._others


def _config_distances(query_signatures, index, config, keep, shortlist, coarse, min_per_group) -> np.ndarray:
    """The configuration's own distances (as without a metric), optionally through the coarse
    shortlist among `keep` (+inf outside it)."""
    from .retrieval import clip_distances

    if not shortlist or coarse is None:
        return clip_distances(query_signatures, index, config)
    from .shortlist import shortlist as coarse_shortlist
    from .shortlist import subset_index

    keep = np.ones(index.n, dtype=bool) if keep is None else keep
    picked = coarse_shortlist(query_signatures, index, coarse, config, int(shortlist), keep, min_per_group=min_per_group)
    if picked.size >= np.count_nonzero(keep):
        return clip_distances(query_signatures, index, config)
    d = np.full(index.n, np.inf)
    if picked.size:
        d[picked] = clip_distances(query_signatures, subset_index(index, picked), config)
    return d


# --------------------------------------------------------------------------------------------
# Fitting on a stored signature table (the index job)


def fit_metric_from_tables(signature_files: Sequence[str], open_file=None, normalization: dict | None = None,
                           noise: NoiseOptions | None = DEFAULT_NOISE, read_clip=None, **params) -> tuple[Metric | None, str]:
    """Fit the metric on the labelled rows of a signature table (their `label` column, set by
    `index --labels`) that have a canonical signature: (metric or None, why). The calibration
    of fallback distances (`calibration_factor`, on up to 40 canonical clips of the table, with
    the table's normalization) is stored in metric.info["calibration"]. Reads only the label and
    canonical columns; holds the labelled rows' features in memory ([N, 2520] float64).

    noise: a `degrade.NoiseOptions` (None: no noise term): a deterministic sample of at most
    noise.max_clips labelled clips is read back from its source_path (`read_clip(path)` ->
    Motion; default: the product's reader for local files), noise.n_views degraded views of each
    are made (transforms/degrade.py) and the covariance of (view - clip) in the metric's space
    is whitened too (`fit_metric(noise=...)`, weight noise.weight). A clip that cannot be read
    is left out of the sample (counted in metric.info["noise"])."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from .retrieval import RetrievalIndex
    from .signature import N_FEATURES as NF

    open_file = open_file or (lambda p: open(p, "rb"))
    xs, ys, sample, paths = [], [], [], []
    for path in sorted(signature_files):
        with open_file(path) as f:
            pf = pq.ParquetFile(f, pre_buffer=False)  # and use_threads=False: no Arrow pool threads alive at exit
            names = set(pf.schema_arrow.names)
            if not {"label", "canonical_rows", "canonical_features"} <= names:
                continue
            cols = [c for c in ("clip_id", "source_path", "label", "canonical_rows", "canonical_features",
                                "canonical_histogram") if c in names]
            t = pf.read(columns=cols, use_threads=False)
        t = t.filter(pc.equal(t.column("canonical_rows"), CANONICAL_PAIRS))
        if t.num_rows == 0:
            continue
        if "clip_id" in t.column_names:
            sample.extend(t.sort_by([("clip_id", "ascending")]).slice(0, 40).to_pylist())
            sample.sort(key=lambda r: (r["clip_id"], r.get("source_path") or ""))
            del sample[40:]
        lab = t.filter(pc.and_(pc.is_valid(t.column("label")), pc.not_equal(t.column("label"), "")))
        if lab.num_rows == 0:
            continue
        flat = pc.list_flatten(lab.column("canonical_features")).to_numpy(zero_copy_only=False)
        f3 = flat.astype(np.float64).reshape(lab.num_rows, CANONICAL_PAIRS, NF)
        xs.append(f3[:, :, 1:].reshape(lab.num_rows, -1))
        ys.extend(lab.column("label").to_pylist())
        paths.extend(lab.column("source_path").to_pylist() if "source_path" in lab.column_names else [None] * lab.num_rows)
    if not ys:  # an unlabelled table: nothing to say (its normalization stays as without a metric)
        return None, ""
    ok, why = metric_eligible(ys)
    if not ok:
        return None, why
    x = np.concatenate(xs)
    noise_info = None
    if noise is not None:
        params = dict(params)
        pairs, noise_info = degraded_noise_pairs(x, paths, noise, read_clip, open_file)
        if pairs is not None:
            params.update(noise=pairs, noise_weight=noise.weight)
    metric = fit_metric(x, ys, **params)
    if noise_info is not None:
        metric.info["noise"] = noise_info
    if len(sample) >= 2:
        idx = RetrievalIndex.from_rows(sample, configs=(metric.signature,),
                                       normalization={"scale": (normalization or {}).get("scale", {})})
        metric.info["calibration"] = calibration_factor(metric, idx, "default")
    return metric, why


def _clip_reader(open_file):
    """source_path -> Motion: local files (and "<archive>/<member>") by the product's reader,
    other URLs through open_file (bytes; an AMC's ASF sibling is then not found: left out)."""
    from .readers import read_motion, read_motion_bytes

    def read(path: str):
        if "://" not in path:
            return read_motion(path)
        with open_file(path) as f:
            return read_motion_bytes(f.read(), path)

    return read


def degraded_noise_pairs(x: np.ndarray, paths: Sequence[str | None], noise, read_clip=None, open_file=None,
                         view_signatures=None):
    """((clean [M, 2520], degraded [M, 2520]) or None, info): the noise pairs of a deterministic
    sample of the rows (x [N, 2520] their features, paths their source_path) for `fit_metric`.
    view_signatures(path) -> the degraded views' canonical signatures (default: read_clip, then
    degrade.noise_signatures; a bench passes a memoised one: the views of a clip never change)."""
    import time

    from .degrade import DEGRADE_VERSION, noise_sample, noise_signatures

    t0 = time.perf_counter()
    read_clip = read_clip or _clip_reader(open_file or (lambda p: open(p, "rb")))
    row_of = {}
    for i, p in enumerate(paths):
        if p:
            row_of.setdefault(p, i)
    chosen = noise_sample(row_of, noise.max_clips, noise.seed)
    clean, deg, unread = [], [], 0
    views = view_signatures or (lambda p: noise_signatures(read_clip(p), p, noise.n_views, noise.seed,
                                                           noise.depth_smoothing, noise.small_person))
    for p in chosen:
        try:
            sigs = views(p)
        except Exception:  # noqa: BLE001 - moved, unreadable or remote without siblings: the fit goes on without it
            unread += 1
            continue
        for sig in sigs:
            if sig is not None and sig.features.shape[0] == CANONICAL_PAIRS:
                clean.append(x[row_of[p]])
                deg.append(feature_matrix([sig])[0])
    info = {"version": DEGRADE_VERSION,
            "clips": len(chosen) - unread, "unreadable": unread, "pairs": len(deg), "n_views": noise.n_views,
            "seed": noise.seed, "weight": noise.weight, "depth_smoothing": noise.depth_smoothing,
            "small_person": noise.small_person, "seconds": round(time.perf_counter() - t0, 2)}
    if len(deg) < 2:
        return None, info
    return (np.stack(clean), np.stack(deg)), info
