"""Is the camera still? Background motion outside the tracked person (Beam-free: numpy + OpenCV).

A person's image track measures how fast they travel only when the camera does not move: a
camera that pans after a runner, is handheld, or translates with the pelvis (the rendered
HDM05 videos) keeps them near the image centre. This module estimates the background's shift
between sampled frames by phase correlation (cv2.phaseCorrelate) on small grey frames in which
the person's box (both frames' boxes, enlarged by BOX_MARGIN) is filled with the background's
mean, so that only the background decides.

Verdict (`camera_motion`): "still" when the median background shift is under MAX_CAMERA_SPEED
body heights per second (the unit of transforms/locomotion.py) over at least MIN_PAIRS frame
pairs; "moving" when it is over; "unknown" when the background has too little texture to tell
(a plain studio backdrop: phase correlation finds nothing in it), when too few pairs have a box
or when the box covers most of the frame. Only "still" lets a video's speed be known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CameraMotion", "camera_motion", "landmark_boxes", "video_speed", "MAX_CAMERA_SPEED"]

SMALL_SIDE = 160  # frames are compared at this longer side (px)
PAIR_S = 0.2  # seconds between the frames of a pair
BOX_MARGIN = 0.15  # the person's box is enlarged by this share of its size on each side
MIN_BACKGROUND = 0.3  # share of the frame that must remain outside the boxes
MIN_TEXTURE = 2.0  # mean |gradient| (grey levels per px) of the background; below: cannot tell
MIN_RESPONSE = 0.05  # phase correlation peak; below: no consistent shift found
MIN_PAIRS = 3
MAX_CAMERA_SPEED = 0.1  # body heights per second


@dataclass(frozen=True)
class CameraMotion:
    """verdict: "still" | "moving" | "unknown"; speed: median background shift, body heights per
    second (None when unknown); pairs: frame pairs measured; why: the reason for "unknown"."""

    verdict: str
    speed: float | None
    pairs: int
    why: str = ""


def landmark_boxes(image: np.ndarray, valid: np.ndarray) -> list:
    """Per frame: the (x0, y0, x1, y1) box of the image landmarks [F, K, >=2], None where not valid."""
    out = []
    for f, ok in zip(np.asarray(image, np.float64), np.asarray(valid, bool)):
        xy = f[:, :2][np.isfinite(f[:, :2]).all(axis=1)]
        out.append((float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
                   if ok and xy.shape[0] else None)
    return out


def _small_grey(frame: np.ndarray, scale: float) -> np.ndarray:
    import cv2

    g = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)
    h, w = g.shape[:2]
    size = (max(8, int(round(w * scale))), max(8, int(round(h * scale))))
    return cv2.resize(g, size, interpolation=cv2.INTER_AREA).astype(np.float32)


def _box_mask(shape, boxes, scale: float) -> np.ndarray:
    """True outside every (enlarged, scaled) box."""
    m = np.ones(shape, bool)
    for x0, y0, x1, y1 in boxes:
        mx, my = BOX_MARGIN * (x1 - x0), BOX_MARGIN * (y1 - y0)
        a, b = int(np.floor((x0 - mx) * scale)), int(np.ceil((x1 + mx) * scale))
        c, d = int(np.floor((y0 - my) * scale)), int(np.ceil((y1 + my) * scale))
        m[max(0, c):max(0, d), max(0, a):max(0, b)] = False
    return m


def camera_motion(frames, boxes, fps: float, person_height_px: float) -> CameraMotion:
    """The camera's motion over sampled frames.

    Args:
      frames: a sequence of RGB (or grey) uint8 frames, one per sampled frame (None: not decoded).
      boxes: per frame the person's (x0, y0, x1, y1) box in pixels, or None (landmark_boxes).
      fps: sampled frames per second.
      person_height_px: the person's height in pixels (the unit of the returned speed).

    Returns:
      A CameraMotion.
    """
    import cv2

    frames = list(frames)
    if not frames or not (person_height_px > 0 and fps > 0):
        return CameraMotion("unknown", None, 0, "no frames or no person height")
    first = next((f for f in frames if f is not None), None)
    if first is None:
        return CameraMotion("unknown", None, 0, "no decoded frames")
    h, w = first.shape[:2]
    scale = min(1.0, SMALL_SIDE / float(max(h, w)))
    step = max(1, int(round(PAIR_S * fps)))
    window = None
    shifts, flat, covered = [], 0, 0
    for t in range(0, len(frames) - step, step):
        fa, fb = frames[t], frames[t + step]
        ba, bb = boxes[t] if t < len(boxes) else None, boxes[t + step] if t + step < len(boxes) else None
        if fa is None or fb is None or ba is None or bb is None:
            continue
        a, b = _small_grey(fa, scale), _small_grey(fb, scale)
        mask = _box_mask(a.shape, (ba, bb), scale)
        if mask.mean() < MIN_BACKGROUND:
            covered += 1
            continue
        gy, gx = np.gradient(a)
        if float(np.mean(np.hypot(gx, gy)[mask])) < MIN_TEXTURE:
            flat += 1
            continue
        if window is None:
            window = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_32F)
        a = np.where(mask, a, a[mask].mean()).astype(np.float32)
        b = np.where(mask, b, b[mask].mean()).astype(np.float32)
        (dx, dy), response = cv2.phaseCorrelate(a, b, window)
        if response < MIN_RESPONSE:
            flat += 1
            continue
        shifts.append(np.hypot(dx, dy) / scale)  # px of the source frame
    if len(shifts) < MIN_PAIRS:
        why = ("background without texture" if flat >= max(covered, 1) else
               "the person covers most of the frame" if covered else "too few frames with a person")
        return CameraMotion("unknown", None, len(shifts), why)
    speed = float(np.median(shifts)) / (step / float(fps)) / float(person_height_px)
    return CameraMotion("still" if speed < MAX_CAMERA_SPEED else "moving", speed, len(shifts))


def video_speed(image: np.ndarray, valid: np.ndarray, fps: float, frames) -> tuple[float | None, str, CameraMotion]:
    """A video's locomotion speed (transforms/locomotion.py), known only with a still camera.

    Args:
      image: [F, 33, 4] BlazePose image landmarks (VideoPoses.image), pixels.
      valid: [F] frames where the person was tracked.
      fps: sampled frames per second.
      frames: the F sampled frames (RGB uint8; None where not decoded).

    Returns:
      (body heights per second or None, why it is unknown ("" when known), the CameraMotion).
    """
    from ..locomotion import image_track_speed, person_height

    cam = camera_motion(frames, landmark_boxes(image, valid), fps, person_height(image, valid))
    if cam.verdict != "still":
        return None, f"camera {cam.verdict}" + (f" ({cam.why})" if cam.why else ""), cam
    speed, why = image_track_speed(image, valid, fps)
    return speed, why, cam
