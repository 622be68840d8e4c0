"""A faithful numpy implementation of the motion signature (README, The method 2), the speed
reference of bench/signature_speed.py (not part of the package).

It is the method as specified, vectorised the obvious way: float64 throughout, the seven curves
of every pair in the [frames, pairs, 3] layout with np.cross / np.linalg.norm (chunked over
pairs), moments with np.mean, MST and tree paths with scipy. It makes the same open choices as
transforms/signature.py (documented there: 1e-4 m weight floor, second-order central
differences, analytic angular velocity/acceleration of the relative vector, cube root of the
third central moment, 20 bins, ascending s with ties by mean then std of d), so its output
agrees with the package's to float32 rounding; the resampling, smoothing and canonical point
selection (not the hot part) are the package's own functions.

    reference_signature(motion, config="paper") -> (features [P, 22] float32, histogram [20])
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path


def _curves_stats(x: np.ndarray, fps: float, pairs: np.ndarray, chunk: int = 64) -> np.ndarray:
    dt = 1.0 / fps
    vel = np.gradient(x, dt, axis=0)  # [F, J, 3]
    acc = np.gradient(vel, dt, axis=0)
    out = np.empty((len(pairs), 21))
    for a in range(0, len(pairs), chunk):
        i, j = pairs[a : a + chunk, 0], pairs[a : a + chunk, 1]
        r = x[:, i] - x[:, j]  # [F, C, 3]
        rv = vel[:, i] - vel[:, j]
        ra = acc[:, i] - acc[:, j]
        cv = 0.5 * (vel[:, i] + vel[:, j])
        ca = 0.5 * (acc[:, i] + acc[:, j])
        d = np.linalg.norm(r, axis=-1)
        d2 = np.maximum(d * d, 1e-12)[..., None]
        rxv = np.cross(r, rv)
        w = rxv / d2  # angular velocity of the relative vector
        dw = np.cross(r, ra) / d2 - 2.0 * (r * rv).sum(-1, keepdims=True) * rxv / (d2 * d2)
        curves = np.stack([
            np.linalg.norm(cv, axis=-1), np.linalg.norm(ca, axis=-1), d,
            np.linalg.norm(rv, axis=-1), np.linalg.norm(ra, axis=-1),
            np.linalg.norm(w, axis=-1), np.linalg.norm(dw, axis=-1),
        ])  # [7, F, C]
        mean = curves.mean(axis=1)
        cen = curves - mean[:, None]
        var = (cen ** 2).mean(axis=1)
        third = (cen ** 3).mean(axis=1)
        st = np.stack([mean, np.sqrt(var), np.cbrt(third)], axis=-1)  # [7, C, 3]
        out[a : a + len(i)] = st.transpose(1, 0, 2).reshape(len(i), 21)
    return out


def _signature(x: np.ndarray, fps: float, pairs: np.ndarray, registered: bool, cv: bool, bins=20, floor=1e-4):
    n = x.shape[1]
    stats = _curves_stats(x, fps, pairs)
    graph = np.zeros((n, n))
    graph[pairs[:, 0], pairs[:, 1]] = np.maximum(stats[:, 7], floor)  # weight: std of d
    tree = minimum_spanning_tree(graph)
    s = shortest_path(tree, method="D", directed=False)[pairs[:, 0], pairs[:, 1]] / float(tree.sum())
    feats = np.concatenate([s[:, None], stats], axis=1)
    if cv:
        feats[:, 7] = stats[:, 7] / np.maximum(stats[:, 6], 1e-6)
    if registered:
        feats = feats[np.lexsort((stats[:, 7], stats[:, 6], np.round(s, 9)))]
    hist = np.histogram(s, bins=bins, range=(0.0, 1.0))[0].astype(np.float64)
    return feats.astype(np.float32), (hist / hist.sum()).astype(np.float32)


def reference_signature(motion, config: str = "paper"):
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.signature import _fill_nan, _resolve, prepare_positions

    cfg = _resolve(config)
    pos = _fill_nan(motion.positions)
    if cfg.layout == "canonical":
        pts = canonical_points(motion.joint_names, pos)
        if pts is None:
            return None
        x, fps = prepare_positions(pts, motion.fps, cfg, root=0, canonical=True)
    else:
        x, fps = prepare_positions(pos, motion.fps, cfg, motion.root)
    pairs = np.stack(np.triu_indices(x.shape[1], k=1), axis=1)
    return _signature(x, fps, pairs, cfg.layout == "registered", cfg.d_location == "cv", cfg.histogram_bins,
                      cfg.weight_floor_m)
