"""Degraded views of archive clips, the way a video query sees motion (issue 11, item 2; bench
only, not part of the package). No labels and no video are needed: every index clip is turned
into `n_views` degraded copies whose canonical signatures, paired with the clip's own, model the
video domain's noise (transforms/metric.fit_metric(noise=...)).

One view of a clip (its 16 canonical points, resampled to 30 fps), each ingredient drawn per view:
- viewpoint: a random camera yaw about the vertical; the depth axis of that camera is the
  monocular estimator's weak axis: depth offsets from the body's mean depth are scaled by
  U(0.4, 1.0) and get extra per-joint noise (sigma 2-6 cm), as BlazePose world landmarks show;
- jitter: white per-joint noise of sigma U(0.5, 3) cm in all axes;
- left/right: for views from behind (yaw within 60 degrees of the back), with probability 0.5 a
  random stretch of 20-60 % of the frames has the body's left and right swapped;
- frame rate U(10, 30) fps (linear resampling; the signature resamples back to 30);
- duration: a random window of 50-100 % of the clip, at least 1.5 s where the clip has it;
- missing joints: 0-2 joints missing for a stretch of up to 0.5 s (NaN: the signature interpolates);
- body size: positions scaled by U(0.85, 1.15).
Views are cached under <cache>/degraded/ per clip, keyed on the clip, the seed, n_views and
DEGRADE_VERSION.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import numpy as np

DEGRADE_VERSION = "degrade/1"
H36M_NAMES = ("Hip", "Spine", "Thorax", "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
              "LHip", "LKnee", "LFoot", "RHip", "RKnee", "RFoot")  # canonical order, human36m family names
SWAP = (0, 1, 2, 3, 7, 8, 9, 4, 5, 6, 13, 14, 15, 10, 11, 12)


def _to_y_up(x: np.ndarray, up_axis: str) -> np.ndarray:
    if up_axis == "z":  # (x, y, z) z-up -> (x, z, -y) y-up
        return np.stack([x[..., 0], x[..., 2], -x[..., 1]], axis=-1)
    return x


def degraded_views(motion, n_views: int, rng: np.random.Generator):
    """Up to n_views degraded Motions (human36m names, y up, hip-centred) of `motion`."""
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.motion import Motion
    from mocap_retrieval.transforms.signature import resample

    x = canonical_points(motion.joint_names, motion.positions.astype(np.float64))
    if x is None:
        return []
    x = _to_y_up(resample(x, motion.fps, 30.0), motion.up_axis)
    x = x - x[:, :1]  # hip-centred, as world landmarks are
    out = []
    f = x.shape[0]
    for _ in range(n_views):
        yaw = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        v = x @ rot.T  # camera frame: x right, y up, z depth
        mean_z = v[..., 2].mean(axis=1, keepdims=True)
        v[..., 2] = mean_z + rng.uniform(0.4, 1.0) * (v[..., 2] - mean_z)
        v[..., 2] += rng.normal(size=v.shape[:2]) * rng.uniform(0.02, 0.06)
        v += rng.normal(size=v.shape) * rng.uniform(0.005, 0.03)
        # facing: the canonical body faces +z of its own frame only roughly; use the shoulder line
        sh = v[:, 7] - v[:, 4]  # right - left shoulder
        back = np.median(sh[:, 0]) > 0 and abs(np.median(sh[:, 2])) < abs(np.median(sh[:, 0])) * np.tan(np.pi / 3)
        if back and rng.random() < 0.5 and f > 10:
            n = int(rng.uniform(0.2, 0.6) * f)
            a = int(rng.integers(0, max(1, f - n)))
            v[a:a + n] = v[a:a + n][:, list(SWAP)]
        fps = float(rng.uniform(10, 30))
        v = resample(v, 30.0, fps)
        n_keep = max(int(round(v.shape[0] * rng.uniform(0.5, 1.0))), min(v.shape[0], int(1.5 * fps)))
        a = int(rng.integers(0, v.shape[0] - n_keep + 1))
        v = v[a:a + n_keep].copy()
        for _ in range(int(rng.integers(0, 3))):
            j = int(rng.integers(4, 16))
            n = int(rng.integers(1, max(2, int(0.5 * fps))))
            b = int(rng.integers(0, max(1, v.shape[0] - n)))
            v[b:b + n, j] = np.nan
        v *= rng.uniform(0.85, 1.15)
        if v.shape[0] < 8:
            continue
        out.append(Motion(positions=v.astype(np.float32), fps=fps, joint_names=H36M_NAMES, root=0, up_axis="y",
                          format="degraded", source=motion.source))
    return out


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
