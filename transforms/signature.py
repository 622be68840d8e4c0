"""The motion signature of README, The method 2 (Beam-free, numpy/scipy).

    compute_signature(motion, config="default")  -> Signature
    compute_signatures(motion, configs)          -> {config name: Signature | MotionError}

A signature is a P x 22 matrix, one row per joint pair: the shape function `s` and 21 kinematic
statistics (mean, sqrt of variance, cube root of the third central moment) of seven curves
(v1, a1, d, v2, a2, v3, a3). Everything is vectorised over frames and pairs: the only Python
loop is over chunks of pairs, which bounds memory for large marker sets.

Named configurations (registered in `schemas/signatures.py`, the one registry); each is stored in the signature table so that any
of them can be selected at query time:

- "paper": as faithful to the paper as its open points allow: all joints, native frame rate,
  no smoothing, rows in ascending `s`, mean(d).
- "generic": the project's treatment for skeletons without usable joint names (marker sets,
  unknown rigs): all points, resampled to 30 fps, Gaussian smoothing (sigma 6 frames at 30 fps)
  before differentiation, CV(d) instead of mean(d). Rows still in ascending `s` (registration).
- "canonical": 16 canonical body points found by joint name (see `canonical.py`), 30 fps,
  same smoothing, the 120 pairs in a fixed name order so distances compare corresponding pairs.

Open choices and why (numbers: ../shared/reference/FINDINGS.md, and bench/ here):
- MST edge weights are floored at 1e-4 m: bone lengths are constant on skeleton data, so
  weights collapse to ~0 (and scipy treats a zero as "no edge"); 1e-4 beat 1 cm.
- Ties in `s` (common with the floor: path sums are multiples of it) are broken by the pair's
  mean distance, then by std of distance, so the order depends on content, not on joint order.
- Derivatives: analytic in the joint velocities/accelerations from second-order central
  differences (np.gradient), in units per second, so 120 fps MoCap and 30 fps video compare.
- v3 is the magnitude of the angular velocity w = (r x r') / |r|^2 of the vector r between the
  two joints; a3 the magnitude of dw/dt. v1/a1 use the pair's centroid, v2/a2 the relative vector.
- Skewness statistic: cube root of the third central moment (keeps the curve's units).
- Histogram: 20 equal bins on [0, 1], normalised to sum 1.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..schemas.signatures import SIGNATURE_CONFIGS, SignatureConfig, config_names
from . import _kernels
from .motion import Motion, MotionError

__all__ = [
    "SIGNATURE_FORMAT_VERSION",
    "FEATURE_NAMES",
    "CURVES",
    "Signature",
    "compute_signature",
    "compute_signatures",
    "prepare_positions",
    "resample",
]

# Bump when stored signatures would change for the same input (the index re-computes then).
SIGNATURE_FORMAT_VERSION = "mocap-signature/1"

CURVES = ("v1", "a1", "d", "v2", "a2", "v3", "a3")
STATS = ("mean", "std", "skew")
FEATURE_NAMES = ("s",) + tuple(f"{c}_{st}" for c in CURVES for st in STATS)
N_FEATURES = len(FEATURE_NAMES)  # 22
_D_MEAN = FEATURE_NAMES.index("d_mean")
_D_STD = FEATURE_NAMES.index("d_std")

MIN_FRAMES = 8  # fewer frames than this carry no usable second derivative statistics


@dataclass(frozen=True, eq=False)
class Signature:
    """features: float32 [P, 22] (column 0 is s); histogram: float32 [bins] (sums to 1);
    pairs: int32 [P, 2] indices into `point_names` for each row; config: the config name."""

    features: np.ndarray
    histogram: np.ndarray
    pairs: np.ndarray
    point_names: tuple[str, ...]
    config: str
    layout: str
    version: str = SIGNATURE_FORMAT_VERSION
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def rows(self) -> int:
        return int(self.features.shape[0])

    @property
    def s(self) -> np.ndarray:
        return self.features[:, 0]


def resample(positions: np.ndarray, fps: float, target_fps: float) -> np.ndarray:
    """Linear interpolation in time to `target_fps` (vectorised over frames and joints)."""
    frames = positions.shape[0]
    if frames < 2 or abs(fps - target_fps) < 1e-9:
        return positions
    duration = (frames - 1) / fps
    n_out = int(np.floor(duration * target_fps + 1e-9)) + 1
    t = np.arange(n_out) * (fps / target_fps)  # in input-frame units
    i0 = np.minimum(np.floor(t).astype(np.int64), frames - 1)
    i1 = np.minimum(i0 + 1, frames - 1)
    w = (t - i0)[:, None, None]
    return positions[i0] * (1.0 - w) + positions[i1] * w


def _fill_nan(x: np.ndarray) -> np.ndarray:
    """Readers interpolate gaps already; this is a last guard so NaN never reaches the statistics."""
    if not np.isnan(x).any():
        return x
    x = x.copy()
    frames = np.arange(x.shape[0])
    flat = x.reshape(x.shape[0], -1)
    for col in np.flatnonzero(np.isnan(flat).any(axis=0)):  # only broken columns, usually none
        good = ~np.isnan(flat[:, col])
        flat[:, col] = np.interp(frames, frames[good], flat[good, col])
    return x


def prepare_positions(
    positions: np.ndarray, fps: float, config: SignatureConfig, root: int | None, canonical: bool = False
) -> tuple[np.ndarray, float]:
    """Float64 positions after resampling, smoothing and root-centring; returns (X, fps)."""
    x = np.asarray(positions, dtype=np.float64)
    if config.resample_fps:
        x = resample(x, fps, config.resample_fps)
        fps = config.resample_fps
    if config.smooth_sigma_frames > 0 and x.shape[0] > 1:
        from scipy.ndimage import gaussian_filter1d  # here: a process that only ranks never loads scipy.ndimage

        x = gaussian_filter1d(x, config.smooth_sigma_frames, axis=0, mode="nearest")
    centre = x[:, root : root + 1, :] if root is not None else x.mean(axis=1, keepdims=True)
    x = x - centre
    if config.body_scale != "none":
        x = x / body_size(x, config.body_scale if canonical else "gyration")
    return x, fps


# Segments of the canonical points (CANONICAL_POINTS order) summed by body_size("limbs").
_CANONICAL_SEGMENTS = ((0, 1), (1, 2), (2, 3), (4, 5), (5, 6), (7, 8), (8, 9), (10, 11), (11, 12), (13, 14), (14, 15))
# Nearly rigid on every skeleton: the segments, plus the shoulder girdle and the hip girdle.
_RIGID_PAIRS = _CANONICAL_SEGMENTS + ((2, 4), (2, 7), (4, 7), (0, 10), (0, 13), (10, 13))
BODY_SIZE_FLOOR = 1e-3  # metres; a degenerate clip keeps its scale instead of exploding


def body_size(x: np.ndarray, method: str) -> float:
    """A robust body size of positions x [F, J, 3] (median over frames, floored)."""
    if method == "limbs":
        seg = np.array(_CANONICAL_SEGMENTS)
        size = np.linalg.norm(x[:, seg[:, 0]] - x[:, seg[:, 1]], axis=-1).sum(axis=1)
    else:
        c = x - x.mean(axis=1, keepdims=True)
        size = np.sqrt((c * c).sum(axis=-1).mean(axis=1))
    v = float(np.median(size))
    return v if np.isfinite(v) and v > BODY_SIZE_FLOOR else 1.0


def _pair_statistics(x: np.ndarray, fps: float, pairs: np.ndarray, chunk_elements: int) -> np.ndarray:
    """[P, 21] statistics of the seven curves for each pair (i, j) of points in x [F, J, 3]."""
    dt = 1.0 / fps
    # Component-first layout [3, J, F]: gathering pairs picks whole rows, and every elementwise
    # operation runs on contiguous [pairs, F] planes (several times faster than [F, pairs, 3]
    # with np.cross / np.linalg.norm). Curves in float32 (positions are float32 to begin with),
    # moments accumulated in float64.
    if _kernels.enabled() and x.shape[0] >= 2:  # compiled: the same float32 arithmetic per pair and frame (see _kernels.py)
        from ._signature_kernels import derivatives

        p, vel, acc = derivatives(x, dt)  # the three lines below, bit for bit, in one pass
        return _kernels.pair_statistics(p, vel, acc, pairs)
    p = np.ascontiguousarray(np.transpose(x, (2, 1, 0)))
    vel = np.gradient(p, dt, axis=2)  # one frame: numpy's error, on both paths
    acc = np.gradient(vel, dt, axis=2)
    p, vel, acc = p.astype(np.float32), vel.astype(np.float32), acc.astype(np.float32)
    if _kernels.enabled():
        return _kernels.pair_statistics(p, vel, acc, pairs)
    return _pair_statistics_numpy(p, vel, acc, pairs, chunk_elements)


def _pair_statistics_numpy(p, vel, acc, pairs, chunk_elements: int) -> np.ndarray:
    """The pure-numpy path of _pair_statistics (float32 [3, J, F] inputs), chunked over pairs."""
    frames = p.shape[2]
    out = np.empty((len(pairs), 21), dtype=np.float64)
    step = max(1, chunk_elements // max(frames, 1))
    for start in range(0, len(pairs), step):
        i, j = pairs[start : start + step, 0], pairs[start : start + step, 1]
        rx, ry, rz = p[:, i] - p[:, j]
        vx, vy, vz = vel[:, i] - vel[:, j]
        ax, ay, az = acc[:, i] - acc[:, j]
        cvx, cvy, cvz = vel[:, i] + vel[:, j]
        cax, cay, caz = acc[:, i] + acc[:, j]
        d2 = rx * rx + ry * ry + rz * rz
        inv = 1.0 / np.maximum(d2, np.float32(1e-12))  # coincident points: no defined direction
        # w = (r x r') / |r|^2 ;  dw/dt = (r x r'') / |r|^2 - 2 (r . r') (r x r') / |r|^4
        wx, wy, wz = (ry * vz - rz * vy) * inv, (rz * vx - rx * vz) * inv, (rx * vy - ry * vx) * inv
        k = 2 * (rx * vx + ry * vy + rz * vz) * inv
        bx = (ry * az - rz * ay) * inv - k * wx
        by = (rz * ax - rx * az) * inv - k * wy
        bz = (rx * ay - ry * ax) * inv - k * wz
        c = np.empty((7,) + d2.shape, dtype=np.float32)
        np.sqrt(cvx * cvx + cvy * cvy + cvz * cvz, out=c[0]); c[0] *= 0.5  # v1: centroid speed
        np.sqrt(cax * cax + cay * cay + caz * caz, out=c[1]); c[1] *= 0.5  # a1: centroid acceleration
        np.sqrt(d2, out=c[2])  # d: distance
        np.sqrt(vx * vx + vy * vy + vz * vz, out=c[3])  # v2: relative velocity
        np.sqrt(ax * ax + ay * ay + az * az, out=c[4])  # a2: relative acceleration
        np.sqrt(wx * wx + wy * wy + wz * wz, out=c[5])  # v3: relative angular velocity
        np.sqrt(bx * bx + by * by + bz * bz, out=c[6])  # a3: relative angular acceleration
        mean = c.mean(axis=2, dtype=np.float64)  # [7, chunk]
        c -= mean[:, :, None].astype(np.float32)
        sq = c * c
        var = sq.mean(axis=2, dtype=np.float64)
        sq *= c
        third = sq.mean(axis=2, dtype=np.float64)
        stats = np.stack([mean, np.sqrt(var), np.cbrt(third)], axis=-1)  # [7, chunk, 3]
        out[start : start + len(i)] = stats.transpose(1, 0, 2).reshape(len(i), 21)
    return out


def _shape_function(weights: np.ndarray, pairs: np.ndarray, n_points: int, floor: float) -> np.ndarray:
    """s(i, j) = (tree path length between i and j) / (total tree length), on the MMST."""
    graph = np.zeros((n_points, n_points))
    w = np.maximum(weights, floor)  # floor: zero weight means "no edge" to scipy
    graph[pairs[:, 0], pairs[:, 1]] = w
    if _kernels.enabled():  # compiled: scipy's tree and path sums bit for bit (_graph_kernels.py)
        from ._graph_kernels import tree_paths

        tree_w, lengths = tree_paths(graph, pairs[:, 0], pairs[:, 1])
        total = float(np.sum(tree_w))  # the tree's CSR data in scipy's order: tree.sum()
        if not total > 0:
            raise MotionError("no_motion", "motion graph has zero total tree weight")
        return lengths / total
    from scipy.sparse.csgraph import minimum_spanning_tree, shortest_path  # here: see prepare_positions

    tree = minimum_spanning_tree(graph)
    total = float(tree.sum())
    if not total > 0:
        raise MotionError("no_motion", "motion graph has zero total tree weight")
    path = shortest_path(tree, method="D", directed=False)
    return path[pairs[:, 0], pairs[:, 1]] / total


def _signature_from_points(
    x: np.ndarray, fps: float, names: tuple[str, ...], config: SignatureConfig, pairs: np.ndarray | None
) -> Signature:
    n_points = x.shape[1]
    if n_points < 2:
        raise MotionError("empty", "a signature needs at least two joints")
    if pairs is None:
        pairs = np.stack(np.triu_indices(n_points, k=1), axis=1).astype(np.int32)
    stats = _pair_statistics(x, fps, pairs, config.pair_chunk_elements)
    if not np.isfinite(stats).all():
        raise MotionError("parse_error", "non-finite positions reached the signature")
    weights = stats[:, _D_STD - 1]  # edge weight: std over frames of the pair distance
    if float(np.max(stats[:, [0, 1, 3, 4]])) < 1e-9:  # nothing moves at all: the paper's L == 0
        raise MotionError("no_motion", "no joint moves relative to any other (L == 0)")
    s = _shape_function(weights, pairs, n_points, config.weight_floor_m)
    feats = np.empty((len(pairs), N_FEATURES), dtype=np.float64)
    feats[:, 0] = s
    feats[:, 1:] = stats
    if config.d_location == "cv":
        feats[:, _D_MEAN] = stats[:, _D_STD - 1] / np.maximum(stats[:, _D_MEAN - 1], 1e-6)
    if config.layout == "registered":
        # Ascending s; ties (common, see module doc) by mean then std of the pair distance.
        order = np.lexsort((stats[:, _D_STD - 1], stats[:, _D_MEAN - 1], np.round(s, 9)))
        feats, pairs = feats[order], pairs[order]
    if _kernels.enabled():  # the same counts without np.histogram's per-call overhead
        from ._signature_kernels import unit_histogram

        hist = unit_histogram(s, config.histogram_bins)
    else:
        hist, _ = np.histogram(s, bins=config.histogram_bins, range=(0.0, 1.0))
    hist = hist.astype(np.float64) / max(hist.sum(), 1)
    return Signature(
        features=feats.astype(np.float32),
        histogram=hist.astype(np.float32),
        pairs=pairs.astype(np.int32),
        point_names=names,
        config=config.name,
        layout=config.layout,
    )


def _resolve(config: str | SignatureConfig) -> SignatureConfig:
    if isinstance(config, SignatureConfig):
        return config
    if config == "default":  # the default retrieval uses canonical where names allow, else generic
        config = "canonical"
    try:
        return SIGNATURE_CONFIGS[config]
    except KeyError:
        raise ValueError(f"unknown signature config {config!r}; known: {sorted(SIGNATURE_CONFIGS)}") from None


def compute_signature(motion: Motion, config: str | SignatureConfig = "paper") -> Signature:
    """The signature of one motion under one configuration (see SIGNATURE_CONFIGS).

    Raises MotionError: "no_motion" for clips too short or without motion, "not_a_clip"... never
    for well-formed input. The canonical layout raises MotionError("unsupported_format") when the
    joint names do not identify the 16 canonical body points.
    """
    cfg = _resolve(config)
    if motion.frame_count < MIN_FRAMES:
        raise MotionError("no_motion", f"{motion.frame_count} frames; a signature needs at least {MIN_FRAMES}")
    positions = _fill_nan(motion.positions)
    if cfg.layout == "canonical":
        from .canonical import canonical_points, CANONICAL_POINTS

        points = canonical_points(motion.joint_names, positions)
        if points is None:
            raise MotionError("unsupported_format", "joint names do not identify the 16 canonical body points")
        x, fps = prepare_positions(points, motion.fps, cfg, root=0, canonical=True)  # point 0: pelvis
        names = CANONICAL_POINTS
        if cfg.points is not None:
            keep = [CANONICAL_POINTS.index(n) for n in cfg.points]
            x, names = x[:, keep], tuple(cfg.points)
        pairs = _canonical_pairs(len(names))
        if cfg.drop_rigid_pairs:
            rigid = {frozenset((CANONICAL_POINTS[a], CANONICAL_POINTS[b])) for a, b in _RIGID_PAIRS}
            pairs = pairs[[frozenset((names[a], names[b])) not in rigid for a, b in pairs]]
        return _signature_from_points(x, fps, names, cfg, pairs)
    x, fps = prepare_positions(positions, motion.fps, cfg, motion.root)
    if x.shape[0] < MIN_FRAMES:
        raise MotionError("no_motion", f"{x.shape[0]} frames after resampling; need {MIN_FRAMES}")
    return _signature_from_points(x, fps, motion.joint_names, cfg, None)


def compute_signatures(motion: Motion, configs=None) -> dict:
    """Every requested configuration (None: every registered one, schemas/signatures.py); a
    failure of one is returned as its MotionError."""
    out = {}
    for name in config_names() if configs is None else configs:
        try:
            out[name] = compute_signature(motion, name)
        except MotionError as exc:
            out[name] = exc
    return out


_CANONICAL_PAIRS: dict = {}


def _canonical_pairs(n: int = 16) -> np.ndarray:
    if n not in _CANONICAL_PAIRS:
        _CANONICAL_PAIRS[n] = np.stack(np.triu_indices(n, k=1), axis=1).astype(np.int32)
    return _CANONICAL_PAIRS[n]
