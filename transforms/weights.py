"""Fitting the 22 feature weights W by coordinate search (FINDINGS.md, "best combination" step 6).

    fit_weights(signatures_by_clip, labels, groups, config, grid, rounds) -> dict

Objective: leave-one-group-out macro MAP on the TRAINING clips given (groups = performers): for
each group g, the clips of g are the queries and all other clips the index; the per-feature
scale sigma is the std over that fold's index only (as FINDINGS.md does). APs of all folds are
pooled, then averaged per class and over classes (`average="pooled"`, stable with many small
folds); `average="folds"` takes the mean of the per-fold macro MAPs instead (FINDINGS P1).
The caller must pass training data only: clips used here must never be evaluation queries.

Search: start from `initial` (default: 1 on every fitted feature, so no prior from FINDINGS
leaks in); for `rounds` passes, for each fitted feature in index order, try every grid value
and keep the best (strict improvement only, earliest grid value on ties): deterministic.
Fitted features: 1..21, plus 0 (the histogram weight) when the configuration uses D_H.

Efficiency: the per-feature distances D_F(l) between all clip pairs are computed once
(`feature_distance_matrix`, [22, N, N] float32, on unscaled features). A fold's distance is
then sum_l (W_l / sigma_fold,l) * D_F(l), and changing one weight is a single plane update; the
cost per evaluated weight vector is one argsort per fold.

- Canonical layout (no registration): D_F(l) scales exactly as 1/sigma_l, so this is exact.
- Registered layouts: the registration c(i) depends on W (and sigma). It is fixed once, computed
  with the initial weights and the sigma of all given clips, and not recomputed as W changes:
  an approximation. Re-run with `initial=<fitted weights>` to refresh the registration.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Mapping, Sequence

import numpy as np

from .distance import PackedSignatures, feature_distances, feature_scale
from .retrieval import RetrievalConfig, resolve_config
from .metrics import mean_ap_matrix
from .signature import FEATURE_NAMES, N_FEATURES, Signature

__all__ = ["DEFAULT_GRID", "fit_weights", "feature_distance_matrix", "logo_objective", "check_weights", "check_weights_file", "MAX_WEIGHT"]

DEFAULT_GRID = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)


def feature_distance_matrix(signatures: Sequence[Signature], config: RetrievalConfig,
                            weights=None, scale=None) -> np.ndarray:
    """[22, N, N] float32: plane 0 = D_H (zeros without histogram), plane l = D_F(l) on UNSCALED
    features (registration, if any, chosen with `weights` / `scale`: default the config's weights
    and the std over all given clips)."""
    packed = PackedSignatures.from_signatures(signatures)
    w = np.asarray(config.weights if weights is None else weights, dtype=np.float64)
    sigma = feature_scale(packed) if scale is None else np.asarray(scale, dtype=np.float64)
    n = packed.n
    out = np.empty((N_FEATURES, n, n), dtype=np.float32)
    for a in range(n):
        f = feature_distances(packed.signature(a), packed, weights=w, scale=sigma, window=config.window,
                              histogram=config.histogram, registration=config.registration)
        f[:, 1:] *= sigma[1:]  # back to unscaled features (registration stays as chosen)
        out[:, a, :] = f.T
    return out


class _Folds:
    """Per-fold blocks of the feature planes, queries x index, and the bookkeeping for AP."""

    def __init__(self, planes, labels, groups, packed_features, offsets, fitted):
        self.folds = []
        labels = np.asarray(labels, dtype=object)
        groups = np.asarray(groups, dtype=object)
        for g in sorted(set(groups.tolist()), key=str):
            q = np.flatnonzero((groups == g) & np.array([x is not None for x in labels]))
            idx = np.flatnonzero(groups != g)
            if q.size == 0 or idx.size == 0:
                continue
            rel = labels[q][:, None] == labels[idx][None, :]
            R = rel.sum(axis=1)
            keep = R > 0  # queries whose class is absent from the fold's index have no AP
            q, rel = q[keep], rel[keep]
            if q.size == 0:
                continue
            rows = np.concatenate([np.arange(offsets[i], offsets[i + 1]) for i in idx])
            sigma = packed_features[rows].astype(np.float64).std(axis=0)
            sigma = np.where(sigma > 1e-9, sigma, 1.0)
            sigma[0] = 1.0  # plane 0 is D_H, not scaled
            block = planes[:, q][:, :, idx]  # [22, q, m]
            self.folds.append({"group": g, "q": q, "labels": labels[q], "rel": rel, "block": block,
                               "inv_sigma": 1.0 / sigma})
        if not self.folds:
            raise ValueError("no fold has a labelled query with a relevant clip in its index")

    def distances(self, w):
        out = []
        for f in self.folds:
            coef = (w * f["inv_sigma"]).astype(np.float32)
            out.append(np.tensordot(coef, f["block"], axes=(0, 0)))  # [q, m] float32
        return out

    def objective(self, dists, average):
        aps, labs, per_fold = [], [], []
        for f, d in zip(self.folds, dists):
            ap = mean_ap_matrix(d, f["rel"])
            aps.append(ap)
            labs.append(f["labels"])
            per_fold.append(_macro(ap, f["labels"]))
        if average == "folds":
            return float(np.mean(per_fold))
        return _macro(np.concatenate(aps), np.concatenate(labs))


def _macro(ap, labels) -> float:
    by = defaultdict(list)
    for a, l in zip(ap.tolist(), labels.tolist()):
        by[l].append(a)
    return float(np.mean([np.mean(v) for v in by.values()]))


def logo_objective(planes, labels, groups, signatures, weights, average="pooled") -> float:
    """Leave-one-group-out macro MAP of `weights` given precomputed planes (for checks)."""
    packed = PackedSignatures.from_signatures(signatures)
    folds = _Folds(planes, labels, groups, packed.features, packed.offsets, None)
    return folds.objective(folds.distances(np.asarray(weights, dtype=np.float64)), average)


def fit_weights(
    signatures_by_clip: Sequence[Signature] | Mapping[str, Signature],
    labels: Sequence[str | None] | Mapping[str, str | None],
    groups: Sequence | Mapping,
    config: str | RetrievalConfig = "default",
    grid: Sequence[float] = DEFAULT_GRID,
    rounds: int = 2,
    *,
    initial: Sequence[float] | None = None,
    average: str = "pooled",
    planes: np.ndarray | None = None,
) -> dict:
    """Coordinate search of W maximising leave-one-group-out macro MAP (see module docstring).

    signatures_by_clip: the training clips' signatures of `config.signature` (a sequence, or a
    mapping clip id -> Signature, then labels / groups are mappings too or in the same order).
    Returns {"weights": [22], "objective", "initial_objective", "trace": [...], ...} (JSON-ready).
    """
    cfg = resolve_config(config)
    if isinstance(signatures_by_clip, Mapping):
        ids = list(signatures_by_clip.keys())
        sigs = [signatures_by_clip[i] for i in ids]
        labels = [labels[i] for i in ids] if isinstance(labels, Mapping) else list(labels)
        groups = [groups[i] for i in ids] if isinstance(groups, Mapping) else list(groups)
    else:
        sigs, labels, groups = list(signatures_by_clip), list(labels), list(groups)
    if not (len(sigs) == len(labels) == len(groups)):
        raise ValueError("signatures, labels and groups differ in length")
    if average not in ("pooled", "folds"):
        raise ValueError("average must be 'pooled' or 'folds'")
    grid = tuple(float(g) for g in grid)
    if any(g < 0 for g in grid):
        raise ValueError("grid values must be >= 0")
    fitted = list(range(0 if cfg.histogram else 1, N_FEATURES))
    w = np.zeros(N_FEATURES)
    if initial is None:
        w[fitted] = 1.0
    else:
        w[:] = np.asarray(initial, dtype=np.float64)
        if not cfg.histogram:
            w[0] = 0.0
    packed = PackedSignatures.from_signatures(sigs)
    if planes is None:
        planes = feature_distance_matrix(sigs, cfg, weights=w)
    folds = _Folds(planes, labels, groups, packed.features, packed.offsets, fitted)

    dists = folds.distances(w)
    best = folds.objective(dists, average)
    initial_objective = best
    trace = [{"round": 0, "feature": None, "weight": None, "objective": best, "accepted": True}]
    for r in range(1, int(rounds) + 1):
        changed = False
        for l in fitted:
            current = w[l]
            best_v, best_obj = current, best
            for v in grid:
                if v == current:
                    continue
                delta = v - current
                trial = [d + np.float32(delta * f["inv_sigma"][l]) * f["block"][l] for d, f in zip(dists, folds.folds)]
                obj = folds.objective(trial, average)
                trace.append({"round": r, "feature": FEATURE_NAMES[l] if l else "histogram", "weight": v,
                              "objective": obj, "accepted": False})
                if obj > best_obj + 1e-12:
                    best_v, best_obj = v, obj
            if best_v != current:
                w[l] = best_v
                best = best_obj
                dists = folds.distances(w)  # recompute exactly (no drift from plane updates)
                changed = True
                trace.append({"round": r, "feature": FEATURE_NAMES[l] if l else "histogram", "weight": best_v,
                              "objective": best, "accepted": True})
        if not changed:
            break
    return {
        "weights": [float(x) for x in w],
        "weights_by_name": {("histogram" if i == 0 else FEATURE_NAMES[i]): float(w[i]) for i in range(N_FEATURES)},
        "objective": best,
        "initial_objective": initial_objective,
        "objective_name": f"leave-one-group-out macro MAP ({average})",
        "config": cfg.name,
        "signature": cfg.signature,
        "grid": list(grid),
        "rounds": int(rounds),
        "n_clips": len(sigs),
        "n_queries": int(sum(f["q"].size for f in folds.folds)),
        "groups": [str(f["group"]) for f in folds.folds],
        "registration_fixed": bool(cfg.registration),
        "trace": trace,
    }


MAX_WEIGHT = 1e6  # weights are relative; past this, distances lose precision and then overflow to inf


def check_weights(weights, *, histogram: bool = True, what: str = "weights") -> list[float]:
    """A weight vector from a user's file, or ValueError saying what is wrong with it.

    22 real numbers, each finite, >= 0 and <= MAX_WEIGHT (1e308 made every distance inf, and
    the clips silently dropped out of the ranking), and at least one > 0 among the features
    the configuration uses (all zeros made every distance 0: an arbitrary ranking). Weight 0
    (the histogram's) is not used when `histogram` is False."""
    if isinstance(weights, (str, bytes)) or not hasattr(weights, "__len__"):
        raise ValueError(f"{what}: a list of {N_FEATURES} numbers is expected, got {type(weights).__name__}")
    if len(weights) != N_FEATURES:
        raise ValueError(f"{what}: {N_FEATURES} values are expected, got {len(weights)}")
    out = []
    for i, v in enumerate(weights):
        name = "histogram" if i == 0 else FEATURE_NAMES[i]
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"{what}[{i}] ({name}) = {v!r} is not a number")
        v = float(v)
        if not np.isfinite(v) or v < 0:
            raise ValueError(f"{what}[{i}] ({name}) = {v!r}: weights must be finite and >= 0")
        if v > MAX_WEIGHT:
            raise ValueError(f"{what}[{i}] ({name}) = {v:g} exceeds {MAX_WEIGHT:g}: weights are relative, scale them down "
                             "(larger ones overflow the distances)")
        out.append(v)
    used = out if histogram else out[1:]
    if not any(v > 0 for v in used):
        raise ValueError(f"{what}: every weight the configuration uses is 0, so every distance would be 0 "
                         "and the ranking arbitrary")
    return out


def check_weights_file(data, config) -> tuple[list[float], list[float] | None]:
    """(weights, fallback_weights) of a parsed `fit-weights` JSON for `config`, validated with
    `check_weights` (ValueError otherwise)."""
    cfg = resolve_config(config)
    if not isinstance(data, dict) or "weights" not in data:
        raise ValueError("a weights file is a JSON object with a 'weights' list (as `fit-weights` writes)")
    weights = check_weights(data["weights"], histogram=cfg.histogram)
    fallback = data.get("fallback_weights")
    if fallback is not None:
        fallback = check_weights(fallback, histogram=cfg.fallback_histogram, what="fallback_weights")
    return weights, fallback
