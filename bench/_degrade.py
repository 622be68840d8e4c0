"""Cached degraded views of the shared archive's clips for the benches (issue 11, item 2). The
views themselves are the product's (transforms/degrade.py, where each ingredient is described);
this module caches their canonical features per clip (the bench's own per-clip seeds, so the
cached numbers of earlier runs stay valid).

Views are cached under <cache>/degraded/ per clip, keyed on the clip, the seed, n_views and
DEGRADE_VERSION.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

from mocap_retrieval.transforms.degrade import DEGRADE_VERSION, degraded_views  # noqa: F401  (the product's views)


def degraded_features(shared: Path, rows: list[dict], cache: Path, n_views: int = 3, seed: int = 0, log=None):
    """Per manifest row: float64 [n_views, 2520] canonical features of its degraded views (rows
    of NaN where a view has no canonical signature)."""
    from _clips import _digest, cached_motion

    from mocap_retrieval.transforms.metric import CANONICAL_PAIRS, N_STATS, feature_matrix
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.signature import compute_signature

    d = cache / "degraded"
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for n, r in enumerate(rows):
        key = _digest(r["path"], seed, n_views, DEGRADE_VERSION)
        f = d / f"{Path(r['path']).stem}-{key}.pkl"
        if f.exists():
            with open(f, "rb") as fh:
                out.append(pickle.load(fh))
            continue
        feats = np.full((n_views, CANONICAL_PAIRS * N_STATS), np.nan)
        try:
            m = cached_motion(shared, r["path"], cache)
            rng = np.random.default_rng([seed, int(key[:8], 16)])
            for i, v in enumerate(degraded_views(m, n_views, rng)):
                try:
                    feats[i] = feature_matrix([compute_signature(v, "canonical")])[0]
                except (MotionError, ValueError):
                    pass
        except MotionError:
            pass
        tmp = f.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            pickle.dump(feats, fh)
        os.replace(tmp, f)
        out.append(feats)
        if log and (n + 1) % 200 == 0:
            log(f"  degraded views {n + 1}/{len(rows)}")
    return np.stack(out)


_VIEWS: dict = {}


def product_noise_pairs(shared: Path, rels: list[str], x: np.ndarray, cache: Path, noise=None):
    """The noise pairs exactly as the product's index job makes them (transforms/metric.
    degraded_noise_pairs: its deterministic sample, views and seeds), the clips read through the
    bench's motion cache and their views memoised in this process (a clip's views never change,
    so folds sharing clips compute them once). rels: the manifest paths of the rows of x.
    Returns (pairs, info)."""
    from _clips import cached_motion

    from mocap_retrieval.transforms.degrade import NoiseOptions, noise_signatures
    from mocap_retrieval.transforms.metric import degraded_noise_pairs

    noise = noise or NoiseOptions()

    def views(rel):
        key = (rel, noise.n_views, noise.seed, noise.depth_smoothing, noise.small_person)
        if key not in _VIEWS:
            try:
                _VIEWS[key] = noise_signatures(cached_motion(shared, rel, cache), rel, noise.n_views, noise.seed,
                                               noise.depth_smoothing, noise.small_person)
            except Exception as exc:  # noqa: BLE001 - remembered, re-raised for the product's accounting
                _VIEWS[key] = exc
        if isinstance(_VIEWS[key], Exception):
            raise _VIEWS[key]
        return _VIEWS[key]

    return degraded_noise_pairs(x, rels, noise, view_signatures=views)
