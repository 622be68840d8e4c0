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
the same rule `distance.fit_normalization` uses for the canonical/generic pair).

Where it is stored: `metric-<generation>.npz` beside `normalization-<generation>.json` of the
same generation (written through apache_beam FileSystems, so any Beam filesystem), with a format
version (`METRIC_FORMAT_VERSION`), the signature version it was fitted on and a sha256 of its
arrays; `load_metric` refuses a file of another format / signature version or whose checksum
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
import io
import json
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from .signature import N_FEATURES, SIGNATURE_FORMAT_VERSION, Signature

__all__ = [
    "METRIC_FORMAT_VERSION",
    "DEFAULT_PCA_DIMS",
    "DEFAULT_SHRINKAGE",
    "DEFAULT_TRANSFORM",
    "MIN_CLASSES",
    "MIN_PER_CLASS",
    "FEATURE_TRANSFORMS",
    "Metric",
    "MetricError",
    "feature_matrix",
    "fit_metric",
    "metric_eligible",
    "save_metric",
    "load_metric",
    "metric_bytes",
    "metric_from_bytes",
    "metric_path",
]

METRIC_FORMAT_VERSION = "mocap-metric/1"
CANONICAL_PAIRS = 120
N_STATS = N_FEATURES - 1  # features 1..21
# Fixed on the development split only (bench/retrieval_quality.py --metric-dev): see README.
DEFAULT_PCA_DIMS = 200
DEFAULT_SHRINKAGE = 0.1
DEFAULT_TRANSFORM = "ssqrt"
# `--metric auto` fits only when the labels cover at least MIN_CLASSES classes with at least
# MIN_PER_CLASS labelled clips each (fewer: a within-class covariance cannot be estimated).
MIN_CLASSES = 3
MIN_PER_CLASS = 2
STD_FLOOR = 1e-9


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
    embedding, so the cosine measures directions around the data, not around 0)."""

    mean: np.ndarray
    std: np.ndarray
    projection: np.ndarray
    center: np.ndarray
    transform: str = DEFAULT_TRANSFORM
    signature: str = "canonical"
    signature_version: str = SIGNATURE_FORMAT_VERSION
    info: dict = field(default_factory=dict)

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

    @staticmethod
    def distances(query: np.ndarray, embedded: np.ndarray) -> np.ndarray:
        """1 - cosine of one embedded query [k] to embedded clips [N, k], float64 [N]."""
        d = 1.0 - embedded.astype(np.float64) @ np.asarray(query, dtype=np.float64).reshape(-1)
        return np.maximum(d, 0.0)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"mean": self.mean, "std": self.std, "projection": self.projection, "center": self.center}

    def checksum(self) -> str:
        h = hashlib.sha256()
        for name, a in sorted(self.arrays().items()):
            a = np.ascontiguousarray(a, dtype="<f8")
            h.update(name.encode())
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(json.dumps([self.transform, self.signature, self.signature_version]).encode())
        return h.hexdigest()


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
               min_per_class: int = MIN_PER_CLASS, extra: np.ndarray | None = None) -> Metric:
    """Fit the metric on labelled clips: x [N, 2520] (feature_matrix) or canonical signatures,
    labels [N]. Classes with fewer than `min_per_class` clips are left out of the fit (they are
    still embedded). `extra` (optional [M, 2520]) adds unlabelled rows to the standardisation
    and the PCA only. Deterministic (SVD / eigh, sign-fixed)."""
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
    base = xt if extra is None else np.concatenate([xt, FEATURE_TRANSFORMS[transform](np.asarray(extra, np.float64))])
    mean = base.mean(axis=0)
    std = base.std(axis=0)
    std = np.where(np.isfinite(std) & (std > STD_FLOOR), std, 1.0)
    z = (xt - mean) / std
    zb = (base - mean) / std
    # PCA (on all fit rows), deterministic signs
    k = int(min(pca_dims, zb.shape[0] - 1, zb.shape[1]))
    _, sv, vt = np.linalg.svd(zb - zb.mean(axis=0), full_matrices=False)
    vt = vt[:k]
    vt *= np.where(vt[np.arange(k), np.argmax(np.abs(vt), axis=1)] < 0, -1.0, 1.0)[:, None]
    p = z @ vt.T  # [n, k]
    # shrinkage LDA in PCA space
    n = p.shape[0]
    cls_index = np.searchsorted(classes, y)
    means = np.stack([p[cls_index == c].mean(axis=0) for c in range(classes.size)])
    priors = np.bincount(cls_index, minlength=classes.size) / n
    resid = p - means[cls_index]
    sw = resid.T @ resid / n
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
        "n_classes": int(classes.size), "classes": [str(c) for c in classes],
        "dims": int(projection.shape[1]), "min_per_class": int(min_per_class),
        "lda_eigenvalues": [float(v) for v in evals[order]],
    }
    return Metric(mean, std, projection, center, transform=transform, info=info)


# --------------------------------------------------------------------------------------------
# Storage


def metric_path(directory: str, generation: str) -> str:
    from apache_beam.io.filesystems import FileSystems

    return FileSystems.join(directory, f"metric-{generation}.npz")


def metric_bytes(metric: Metric, generation: str | None = None) -> bytes:
    meta = {
        "format": METRIC_FORMAT_VERSION,
        "signature": metric.signature,
        "signature_version": metric.signature_version,
        "transform": metric.transform,
        "checksum": metric.checksum(),
        "generation": generation,
        "info": metric.info,
    }
    buf = io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(meta, sort_keys=True)),
             **{k: np.ascontiguousarray(v, dtype="<f8") for k, v in metric.arrays().items()})
    return buf.getvalue()


def metric_from_bytes(data: bytes, expect_generation: str | None = None) -> Metric:
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in ("mean", "std", "projection", "center")}
    except MetricError:
        raise
    except Exception as exc:
        raise MetricError(f"not a metric file: {exc}") from None
    if meta.get("format") != METRIC_FORMAT_VERSION:
        raise MetricError(f"metric format {meta.get('format')!r}, this version reads {METRIC_FORMAT_VERSION!r}")
    if meta.get("signature_version") != SIGNATURE_FORMAT_VERSION:
        raise MetricError(f"metric fitted on signatures {meta.get('signature_version')!r}, the index has "
                          f"{SIGNATURE_FORMAT_VERSION!r}: re-index with --labels to refit")
    if expect_generation is not None and meta.get("generation") not in (None, expect_generation):
        raise MetricError(f"metric of generation {meta.get('generation')!r}, the table is {expect_generation!r}")
    m = Metric(**arrays, transform=meta.get("transform", "none"), signature=meta.get("signature", "canonical"),
               signature_version=meta["signature_version"], info=meta.get("info", {}))
    if m.checksum() != meta.get("checksum"):
        raise MetricError("metric checksum does not match its contents (corrupt or edited file)")
    return m


def save_metric(metric: Metric, path: str, generation: str | None = None) -> None:
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.create(path) as f:
        f.write(metric_bytes(metric, generation))


def load_metric(path: str, expect_generation: str | None = None) -> Metric:
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(path) as f:
        return metric_from_bytes(f.read(), expect_generation)
