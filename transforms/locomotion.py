"""Locomotion speed of a clip: how fast the body travels, in body heights per second (Beam-free).

The signature root-centres every frame, so how fast a performer travels reaches no signature:
a jog and a walk seen small differ there only by the limbs. This module measures it apart, per
clip, in one unit shared by MoCap and video:

    speed = median over t of |c(t + w) - c(t)| / w / H          (body heights per second)

c: the body's centre on the ground plane (MoCap: the floor-plane mean of the points that move;
video: the hips' midpoint in the image of a still camera); w: `WINDOW_S` (0.5 s, about a step,
so the sway within a stride averages out); H: the body's height (the 90th percentile over frames
of the points' vertical extent: metres for MoCap, pixels for the image landmarks). Measured on
the shared archive (bench/real_video_speed.py): walks 0.4-1.2, HDM05 jogs ~1.1, runs 1.3-2.8,
standing motions 0.0-0.1; UTD's walk and jog are performed in place (~0.03-0.05).

Unknown (None) when the clip cannot tell: fewer than `MIN_PAIRS` window pairs or no height; for
an image track also a person whose image size changes by more than `MAX_SIZE_CHANGE` (travel
along the camera axis, which the track does not see) or who is tracked in under half the
frames. Whether the camera is still is checked apart (transforms/video/camera.py): a moving
camera makes any image track meaningless.

Not used by the ranking: a term w x |log(s_q + e) - log(s_c + e)| on the learned metric did not
help on the real development half (README, "Locomotion speed"); the measurement stays so that
the result can be re-run.
"""

from __future__ import annotations

import warnings

import numpy as np

from .motion import Motion

__all__ = ["SPEED_UNITS", "WINDOW_S", "MIN_PAIRS", "MAX_SIZE_CHANGE", "track_speed", "motion_speed",
           "image_track_speed", "person_height"]

SPEED_UNITS = "body heights per second"
WINDOW_S = 0.5
MIN_PAIRS = 5  # window pairs needed (at 10 fps: 0.5 s of track beyond the window)
MAX_SIZE_CHANGE = 0.25  # |log(height at the end / height at the start)|: travel along the camera axis
MIN_VALID_SHARE = 0.5  # a video's tracked frames over its sampled ones
HEIGHT_PERCENTILE = 90.0


def track_speed(centre: np.ndarray, height: float, fps: float, window_s: float = WINDOW_S) -> float | None:
    """Median travel speed of a centre track.

    Args:
      centre: [F, 2] positions (NaN = missing frame), in the units of `height`.
      height: the body's height in those units.
      fps: frames per second of the track.
      window_s: the displacement window in seconds.

    Returns:
      Body heights per second, or None when fewer than MIN_PAIRS window pairs have both ends.
    """
    c = np.asarray(centre, np.float64)
    if c.ndim != 2 or not (np.isfinite(height) and height > 0 and fps > 0):
        return None
    w = max(1, int(round(window_s * fps)))
    if c.shape[0] <= w:
        return None
    d = np.linalg.norm(c[w:] - c[:-w], axis=1)
    d = d[np.isfinite(d)]
    if d.size < MIN_PAIRS:
        return None
    return float(np.median(d) / (w / float(fps)) / height)


def _up_index(motion: Motion) -> int:
    return {"x": 0, "y": 1, "z": 2}.get(str(motion.up_axis).lower(), 1)


def motion_speed(motion: Motion, window_s: float = WINDOW_S) -> float | None:
    """The locomotion speed of a MoCap motion (world positions), body heights per second, or None.

    Args:
      motion: the clip; its `up_axis` names the vertical axis.
      window_s: the displacement window in seconds.
    """
    p = np.asarray(motion.positions, np.float64)
    if p.shape[0] < 2 or p.shape[1] < 2:
        return None
    up = _up_index(motion)
    ground = [a for a in range(3) if a != up]
    with np.errstate(invalid="ignore"):
        extent = np.nanmax(p[:, :, up], axis=1) - np.nanmin(p[:, :, up], axis=1) if np.isfinite(p).any() else None
    if extent is None:
        return None
    extent = extent[np.isfinite(extent)]
    if extent.size == 0:
        return None
    height = float(np.percentile(extent, HEIGHT_PERCENTILE))
    # the body's centre: the mean of the points that move (a root joint some rigs keep fixed at
    # the origin while the hips travel, e.g. Bandai's joint_Root, would hide the travel)
    with np.errstate(invalid="ignore"):
        moving = np.nanmax(np.abs(p - p[:1]), axis=(0, 2)) > 1e-6 if np.isfinite(p).any() else None
    if moving is None or not moving.any():
        return 0.0 if height > 0 else None
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN frames stay NaN
        centre = np.nanmean(p[:, moving][:, :, ground], axis=1)
    return track_speed(centre, height, motion.fps, window_s)


def _extents(img: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """[F] vertical image extent of the landmarks (NaN where not ok)."""
    y = np.where(ok[:, None], img[:, :, 1], 0.0)
    return np.where(ok, y.max(axis=1) - y.min(axis=1), np.nan)


def person_height(image: np.ndarray, valid: np.ndarray) -> float:
    """The person's height in pixels (the speed's unit for an image track): the 90th percentile
    over valid frames whose landmarks are all finite of their vertical extent; 0 when none."""
    img = np.asarray(image, np.float64)[..., :2]
    ok = np.asarray(valid, bool) & np.isfinite(img).all(axis=(1, 2))
    return float(np.percentile(_extents(img, ok)[ok], HEIGHT_PERCENTILE)) if ok.any() else 0.0


def image_track_speed(image: np.ndarray, valid: np.ndarray, fps: float, *, left_hip: int = 23, right_hip: int = 24,
                      window_s: float = WINDOW_S) -> tuple[float | None, str]:
    """The speed of a person across the image of a still camera, from tracked image landmarks.

    Args:
      image: [F, K, >=2] landmarks in pixels (x right, y down); NaN where missing.
      valid: [F] frames where the person was tracked.
      fps: sampled frames per second.
      left_hip, right_hip: the landmarks whose midpoint is the body's centre (BlazePose 23, 24).
      window_s: the displacement window in seconds.

    Returns:
      (body heights per second or None, why: "" when known, else the reason it is unknown).
      The camera's stillness is the caller's to check (video.camera); this measures the person.
    """
    img = np.asarray(image, np.float64)[..., :2]
    ok = np.asarray(valid, bool) & np.isfinite(img).all(axis=(1, 2))
    if img.shape[0] == 0 or ok.mean() < MIN_VALID_SHARE:
        return None, "person tracked in too few frames"
    ext = _extents(img, ok)
    idx = np.flatnonzero(ok)
    height = float(np.percentile(ext[idx], HEIGHT_PERCENTILE))
    if not height > 0:
        return None, "no person height"
    # travel along the camera axis shows as a change of size, not of position: unknown
    k = max(1, min(idx.size // 4, int(round(fps * window_s))))
    h0, h1 = np.median(ext[idx[:k]]), np.median(ext[idx[-k:]])
    if h0 > 0 and h1 > 0 and abs(np.log(h1 / h0)) > MAX_SIZE_CHANGE:
        return None, f"person's image size changes {h1 / h0:.2f}x (travel along the camera axis)"
    centre = np.where(ok[:, None], 0.5 * (img[:, left_hip] + img[:, right_hip]), np.nan)
    s = track_speed(centre, height, fps, window_s)
    return (s, "") if s is not None else (None, "track too short")
