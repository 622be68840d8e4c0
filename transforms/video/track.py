"""Single-person BlazePose tracking over a frame sequence (MediaPipe's scheme, HOG detector).

Per frame:
  * tracking: the crop comes from the previous frame's alignment points 33/34
    (`roi_from_alignment`); if the model's person-present score is below
    `presence_threshold` (0.5, MediaPipe's min_tracking_confidence), tracking is lost and the
    person is re-acquired on the SAME frame;
  * acquiring: HOG box (`HogPersonDetector`) -> upright square crop -> landmark model -> a
    second pass on the crop from that result's alignment points (the HOG box is only a rough
    crop; the second pass gives MediaPipe's crop). When HOG finds nobody, a square crop of the
    whole frame is tried (HOG misses wide or small poses; the model's presence score decides).
  * a frame whose person-present score stays below the threshold is a gap (None).

Detection schedule (`miss_skip_max`, default 15 sampled frames = 0.5 s at 30 fps): when an
acquisition finds nobody, the next acquisitions wait 1, 2, 4, 8, then `miss_skip_max` frames
(those frames are gaps, as a failed acquisition's would be); any found person resets it. A
video with nobody in it then costs one HOG + full-frame model run per ~half second instead of
per frame; frames with a tracked person are untouched (tracking never waits). 0 = acquire on
every frame (the former behaviour). The frames the schedule waits on are not even converted to
pixels (`looks_at_next`; the estimator then asks the stream to only grab them).

Several people: one is followed. Tracking sticks to the person it has (its crop follows that
person); on re-acquisition the HOG box overlapping the last tracked person's box most is
preferred, else the highest-scoring box. So the followed person is the first one found and kept
while visible; it is not re-chosen as "largest" later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .detect import HogPersonDetector
from .pose import ROI_SCALE, PoseResult, Roi, roi_from_alignment, roi_from_box, run_pose

__all__ = ["FramePose", "PoseTracker"]


@dataclass
class FramePose:
    image: np.ndarray  # [33, 4] x, y (image pixels), visibility, presence
    world: np.ndarray  # [33, 3] metres, MediaPipe axes (x right, y down, z away from camera)
    presence: float
    roi: Roi
    acquired: bool  # True when this frame needed (re-)detection
    box: tuple | None  # the HOG box used when acquired


class PoseTracker:
    def __init__(self, model, detector: HogPersonDetector | None = None, *, presence_threshold: float = 0.5,
                 refine: bool = True, full_frame_fallback: bool = True, min_roi_px: float = 24.0,
                 miss_skip_max: int = 15, mirror_below_px: float = 0.0, roi_scale: float = ROI_SCALE,
                 crop_interpolation: str = "linear"):  # fmt: skip
        self.model = model
        self.detector = detector or HogPersonDetector()
        self.presence_threshold = float(presence_threshold)
        self.refine = bool(refine)
        self.full_frame_fallback = bool(full_frame_fallback)
        self.min_roi_px = float(min_roi_px)
        self.miss_skip_max = max(0, int(miss_skip_max))
        self.mirror_below_px = float(mirror_below_px)  # pose.run_pose
        self.roi_scale = float(roi_scale)  # pose.roi_from_alignment
        self.crop_interpolation = crop_interpolation  # pose.crop_roi
        self.reset()

    def reset(self) -> None:
        self.roi: Roi | None = None
        self.last_box = None
        self.detections = 0  # HOG runs
        self.frames = 0
        self.misses = 0  # consecutive acquisitions that found nobody
        self.wait = 0  # frames left before the next acquisition (detection schedule)
        self.skipped = 0  # frames not searched because of the schedule

    def looks_at_next(self) -> bool:
        """Whether `step` will look at the next frame's pixels (False while the detection
        schedule waits with nobody tracked: `step(None)` is then all it needs)."""
        return self.roi is not None or self.wait == 0

    def _ok(self, r: PoseResult) -> bool:
        return r.presence >= self.presence_threshold

    def _next_roi(self, r: PoseResult, shape) -> Roi | None:
        roi = roi_from_alignment(r.image[33, :2], r.image[34, :2], self.roi_scale)
        h, w = shape[:2]
        if not (roi.size >= self.min_roi_px and -w < roi.cx < 2 * w and -h < roi.cy < 2 * h):
            return None
        return roi

    def _acquire(self, image):
        self.detections += 1
        box = self.detector.detect(image, prefer=self.last_box)
        candidates = []
        if box is not None:
            candidates.append(roi_from_box(box))
        if self.full_frame_fallback:
            h, w = image.shape[:2]
            candidates.append(Roi(w / 2.0, h / 2.0, float(max(h, w)), 0.0))
        for roi in candidates:
            r = run_pose(self.model, image, roi, refine=self.refine, mirror_below_px=self.mirror_below_px,
                         interpolation=self.crop_interpolation)
            if not self._ok(r):
                continue
            nxt = self._next_roi(r, image.shape)
            if nxt is not None:
                r2 = run_pose(self.model, image, nxt, refine=self.refine, mirror_below_px=self.mirror_below_px,
                              interpolation=self.crop_interpolation)
                if self._ok(r2):
                    r = r2
            return r, box
        return None, box

    def track_back(self, frames) -> list[FramePose | None]:
        """Frames that came just before the one `step` has just found a person in (time order,
        no person found in them) -> their poses, tracked backwards from that person: each
        earlier frame is cropped from the later one's alignment points until the presence score
        fails; None from there on (and for every frame when no person is tracked now). Neither
        the tracking state nor the detection schedule changes; no detector runs."""
        out: list[FramePose | None] = [None] * len(frames)
        roi = self.roi
        for k in range(len(frames) - 1, -1, -1):
            if roi is None:
                break
            r = run_pose(self.model, frames[k], roi, refine=self.refine, mirror_below_px=self.mirror_below_px,
                         interpolation=self.crop_interpolation)
            if not self._ok(r):
                break
            out[k] = self._frame_pose(r, False, None)
            roi = self._next_roi(r, frames[k].shape)
        return out

    @staticmethod
    def _frame_pose(r: PoseResult, acquired: bool, box) -> FramePose:
        img = r.image[:33][:, [0, 1, 3, 4]].astype(np.float32)
        return FramePose(img, r.world[:33].astype(np.float32), float(r.presence), r.roi, acquired, box)

    def step(self, image_rgb: np.ndarray | None) -> FramePose | None:
        """The pose in this frame, or None. `image_rgb` may be None when `looks_at_next()` was False."""
        self.frames += 1
        r, acquired, box = None, False, None
        if self.roi is not None:
            r = run_pose(self.model, image_rgb, self.roi, refine=self.refine, mirror_below_px=self.mirror_below_px,
                         interpolation=self.crop_interpolation)
            if not self._ok(r):
                r = None
        if r is None:
            if self.wait > 0:  # nobody found lately: this frame is not searched (schedule)
                self.wait -= 1
                self.skipped += 1
                self.roi = None
                return None
            acquired = True
            r, box = self._acquire(image_rgb)
        if r is None:
            self.roi = None
            if self.miss_skip_max > 0:
                self.misses += 1
                self.wait = min(1 << min(self.misses - 1, 16), self.miss_skip_max)
            return None
        self.misses = 0
        self.wait = 0
        self.roi = self._next_roi(r, image_rgb.shape)
        pts = r.image[:33, :2]
        x0, y0 = pts.min(axis=0)
        x1, y1 = pts.max(axis=0)
        self.last_box = (float(x0), float(y0), float(x1 - x0), float(y1 - y0))
        return self._frame_pose(r, acquired, box)
