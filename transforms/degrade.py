"""Degraded views of archive clips, the way a video query sees motion (issue 11, item 2; Beam-free).

No labels and no video are needed: an archive clip is turned into `n_views` degraded copies
whose canonical signatures, paired with the clip's own, model the video domain's noise; the
learned metric whitens that noise (`metric.fit_metric(noise=...)`, fitted at index time by
`metric.fit_metric_from_tables(noise=NoiseOptions(...))`).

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
- body size: positions scaled by U(0.85, 1.15);
- small person (`small_person`, the share of views; 0 draws nothing more): the view is made the
  way the video path sees a person under 128 px (estimator.VideoOptions.depth_smoothing_below_px,
  measured on the KTH clips: 100-240 mm depth jitter, 65-86 % of wrist motion along the camera
  axis), replacing the depth ingredient above: depth offsets scaled by U(0, 1), white depth noise of
  sigma U(0.10, 0.24) m, the depth axis then smoothed over DEPTH_SIGMA_FRAMES as the video path
  does, and a slow image-plane wander (white noise of sigma U(0.01, 0.02) m smoothed over 4 frames).

Deterministic: view i of a clip depends only on (seed, the clip's key), through a generator seeded
with a stable hash of the key (`view_rng`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Iterable

import numpy as np

__all__ = ["DEGRADE_VERSION", "NoiseOptions", "degraded_views", "view_rng", "noise_sample", "noise_signatures"]

DEGRADE_VERSION = "degrade/1"
H36M_NAMES = ("Hip", "Spine", "Thorax", "Head", "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
              "LHip", "LKnee", "LFoot", "RHip", "RKnee", "RFoot")  # canonical order, human36m family names
SWAP = (0, 1, 2, 3, 7, 8, 9, 4, 5, 6, 13, 14, 15, 10, 11, 12)


@dataclass(frozen=True)
class NoiseOptions:
    """The degraded-view noise term of the metric fit. max_clips bounds the work (clips read
    back from their source_path, n_views signatures each: about 17 ms CPU per clip,
    bench/noise_fit_time.py); weight: the noise covariance's weight next to the within-class one."""

    max_clips: int = 300
    n_views: int = 3
    seed: int = 0
    # Chosen on the development data only (bench/video_metric_dev.py: rendered fold bd vs the whole
    # index, real half A; bench/retrieval_quality.py: MoCap cross-source half A): small_person
    # 0 / 0.5 / 1 at weight 1: rendered 0.736 / 0.762 / 0.752; at 0.5 with the video rule
    # (metric.VIDEO_FUSION_WEIGHT), weight 0.3 / 1: rendered 0.753 / 0.759, real 10 / 10 of 16
    # (MAP 0.252 / 0.239), MoCap 0.830 / 0.812: 0.3 (see README)
    weight: float = 0.3
    depth_smoothing: float = 0.0  # share of views whose depth axis is smoothed as the video path does for
    #                               a small person (estimator.VideoOptions.depth_sigma_frames); 0: none
    small_person: float = 0.5  # share of views made as the video path sees a small person (module doc)


def _to_y_up(x: np.ndarray, up_axis: str) -> np.ndarray:
    if up_axis == "z":  # (x, y, z) z-up -> (x, z, -y) y-up
        return np.stack([x[..., 0], x[..., 2], -x[..., 1]], axis=-1)
    return x


def view_rng(key: str, seed: int = 0) -> np.random.Generator:
    """The generator of a clip's views: a stable hash of its key (e.g. the source path) and seed."""
    h = int(hashlib.sha1(f"{DEGRADE_VERSION}|{key}".encode()).hexdigest()[:8], 16)
    return np.random.default_rng([int(seed), h])


DEPTH_SIGMA_FRAMES = 8.0  # at 30 fps: the video path's depth smoothing (estimator.VideoOptions)


def degraded_views(motion, n_views: int, rng: np.random.Generator, depth_smoothing: float = 0.0,
                   small_person: float = 0.0):
    """Up to n_views degraded Motions (human36m names, y up, hip-centred) of `motion` (none when
    its joint names have no canonical mapping). depth_smoothing: the probability that a view's
    depth axis is also Gaussian-smoothed over time (DEPTH_SIGMA_FRAMES), as the video path does
    for a person seen small; small_person: the probability that a view is made as the video path
    sees a small person (module doc). With both 0 nothing more is drawn (the views are those of
    DEGRADE_VERSION 1 without these options)."""
    from scipy.ndimage import gaussian_filter1d

    from .canonical import canonical_points
    from .motion import Motion
    from .signature import resample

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
        if small_person > 0 and rng.random() < small_person:
            # depth mostly noise, then smoothed as the video path does; a slow wander in the image plane
            v[..., 2] = mean_z + rng.uniform(0.0, 1.0) * (v[..., 2] - mean_z)
            v[..., 2] += rng.normal(size=v.shape[:2]) * rng.uniform(0.10, 0.24)
            v[..., 2] = gaussian_filter1d(v[..., 2], DEPTH_SIGMA_FRAMES, axis=0, mode="nearest")
            v[..., :2] += gaussian_filter1d(rng.normal(size=v.shape[:2] + (2,)) * rng.uniform(0.01, 0.02), 4.0,
                                            axis=0, mode="nearest")
        else:
            v[..., 2] = mean_z + rng.uniform(0.4, 1.0) * (v[..., 2] - mean_z)
            v[..., 2] += rng.normal(size=v.shape[:2]) * rng.uniform(0.02, 0.06)
        v += rng.normal(size=v.shape) * rng.uniform(0.005, 0.03)
        if depth_smoothing > 0 and rng.random() < depth_smoothing:
            v[..., 2] = gaussian_filter1d(v[..., 2], DEPTH_SIGMA_FRAMES, axis=0, mode="nearest")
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


def noise_sample(keys: Iterable[str], max_clips: int, seed: int = 0) -> list[str]:
    """A deterministic sample of at most max_clips keys (the smallest hashes of key and seed):
    the same archive gives the same sample whatever the order its files were listed in."""
    uniq = sorted(set(keys))
    rank = sorted(uniq, key=lambda k: (hashlib.sha1(f"{seed}|{k}".encode()).hexdigest(), k))
    return sorted(rank[: max(0, int(max_clips))])


def noise_signatures(motion, key: str, n_views: int = 3, seed: int = 0, depth_smoothing: float = 0.0,
                     small_person: float = 0.0) -> list:
    """The canonical Signatures of a clip's degraded views (None where a view has none)."""
    from .motion import MotionError
    from .signature import compute_signature

    out = []
    for v in degraded_views(motion, n_views, view_rng(key, seed), depth_smoothing, small_person):
        try:
            out.append(compute_signature(v, "canonical"))
        except (MotionError, ValueError):
            out.append(None)
    return out
