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

Several people: the main actor is followed, and only them (`single_person`, default on).
  * choosing: while no one is established, an acquisition takes the former rule's person (the
    HOG box overlapping the last tracked person's most, else the best-scoring box, else the
    full-frame crop), unless another of the best `max_candidates` HOG boxes holds a LARGER
    person, distinct from it (landmark boxes not overlapping, neither hip centre inside the
    other's box): the one nearest the camera is taken to be the one the clip is about. Not
    "present longest" (that needs the future of a stream), not "most central" (a user steps
    aside, a bystander walks through the middle). Size = the tracking crop's side (2.5 x the
    alignment-point distance).
  * established: a person tracked for 0.5 s (at least 3 frames) is the main actor from then on
    (before that, a first crop on part of a person may still converge, its size changing
    several-fold within a few frames);
  * keeping: a tracked pose of the established person that jumps (`consistent` with 0 frames
    lost fails: hip centre moved over half a crop side in one frame, or a crop size outside the
    range below) is someone else the crop slid onto: tracking counts as lost on that frame;
  * re-acquiring: after a loss only a person consistent with the followed one is taken: crop
    size within 1.5x of the sizes they were seen at (their last crop to their largest: someone
    lying down or bending shrinks the crop, standing up restores it), hip centre within
    (0.5 + 1.0 / s lost) of their last crop's side, at most one side, of where they were last
    seen (HOG boxes are pre-filtered by the same rule, nearest first; the full-frame crop's
    answer is tested likewise). Anyone else leaves the frames as gaps: the followed person's
    segment ends there instead of switching to someone else.
  `single_person=False` is the former rule: the highest-scoring box first, on re-acquisition the
  box overlapping the last tracked person's most, with no consistency test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .detect import HogPersonDetector, iou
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
    """One person's BlazePose landmarks frame by frame (the module doc).

    Args:
        model: the landmark model (pose.LandmarkModel interface).
        detector: the person detector (`detect_all`; `detect` for single_person=False).
        presence_threshold: the model's person-present score below which tracking is lost.
        miss_skip_max: the detection schedule's longest wait (frames); 0 = acquire every frame.
        single_person: follow the main actor only (module doc, "Several people").
        fps: the sampled frame rate (the re-acquisition gate widens per second lost).
        max_candidates: HOG boxes confirmed by the landmark model per acquisition.
        Others: pose.run_pose / roi_from_alignment settings (VideoOptions).
    """

    def __init__(self, model, detector: HogPersonDetector | None = None, *, presence_threshold: float = 0.5,
                 refine: bool = True, full_frame_fallback: bool = True, min_roi_px: float = 24.0,
                 miss_skip_max: int = 15, mirror_below_px: float = 0.0, roi_scale: float = ROI_SCALE,
                 crop_interpolation: str = "linear", single_person: bool = True, fps: float = 30.0,
                 max_candidates: int = 3):  # fmt: skip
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
        self.single_person = bool(single_person)  # the module doc: the main actor only
        self.fps = float(fps) if fps and fps > 0 else 30.0  # frames -> seconds lost
        self.max_candidates = max(1, int(max_candidates))
        self.reset()

    def reset(self) -> None:
        self.roi: Roi | None = None
        self.last_box = None
        self.detections = 0  # HOG runs
        self.frames = 0
        self.misses = 0  # consecutive acquisitions that found nobody
        self.wait = 0  # frames left before the next acquisition (detection schedule)
        self.skipped = 0  # frames not searched because of the schedule
        self.followed: Roi | None = None  # the followed person's last crop (single_person)
        self.lost = 0  # frames since the followed person was last seen
        self.run = 0  # consecutive frames with a pose
        self.max_size = 0.0  # the followed person's largest crop
        self.established = False  # the followed person tracked long enough to be the main actor
        self.rejected = 0  # people found but not taken: inconsistent with the followed one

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

    def _person_roi(self, r: PoseResult) -> Roi:
        return roi_from_alignment(r.image[33, :2], r.image[34, :2], self.roi_scale)

    def consistent(self, roi: Roi, lost: int | None = None, slack: float = 0.0, ratio: float = 1.5) -> bool:
        """Whether a person with crop `roi` can be the followed one, `lost` frames after they were
        last seen (module doc): size within `ratio` of the sizes they were seen at (from their
        last crop to the largest one: lying down or bending shrinks the crop, standing up
        restores it), centre within (0.5 + 1.0 / s) of their last crop's side, at most
        1 + `slack`, of where they were last seen. True while nobody is followed."""
        f = self.followed
        if f is None:
            return True
        lost = self.lost if lost is None else lost
        lo, hi = min(f.size, self.max_size) / ratio, max(f.size, self.max_size) * ratio
        if not (f.size > 0 and lo <= roi.size <= hi):
            return False
        tol = min(0.5 + lost / self.fps, 1.0) + slack
        return math.hypot(roi.cx - f.cx, roi.cy - f.cy) <= tol * f.size

    def _confirm(self, image, roi: Roi) -> PoseResult | None:
        """Landmark model on a crop, then on the crop from its alignment points; None if no person."""
        r = run_pose(self.model, image, roi, refine=self.refine, mirror_below_px=self.mirror_below_px,
                     interpolation=self.crop_interpolation)
        if not self._ok(r):
            return None
        nxt = self._next_roi(r, image.shape)
        if nxt is not None:
            r2 = run_pose(self.model, image, nxt, refine=self.refine, mirror_below_px=self.mirror_below_px,
                          interpolation=self.crop_interpolation)
            if self._ok(r2):
                r = r2
        return r

    def _fallback(self, image) -> Roi | None:
        if not self.full_frame_fallback:
            return None
        h, w = image.shape[:2]
        return Roi(w / 2.0, h / 2.0, float(max(h, w)), 0.0)

    def _acquire(self, image):
        self.detections += 1
        if not self.single_person:
            return self._acquire_first_found(image)
        boxes = [tuple(float(v) for v in b) for b in self.detector.detect_all(image)[0]]
        if not self.established:
            return self._choose(image, boxes)
        # re-acquisition: boxes near where the followed person was (roi_from_box is a rough crop:
        # a looser size ratio and half a side of slack), nearest first
        f = self.followed
        near = [b for b in boxes if self.consistent(roi_from_box(b), slack=0.5, ratio=2.0)]
        near.sort(key=lambda b: math.hypot(b[0] + b[2] / 2 - f.cx, b[1] + b[3] / 2 - f.cy))
        tries = [(roi_from_box(b), b) for b in near[: self.max_candidates]]
        fb = self._fallback(image)
        if fb is not None:
            tries.append((fb, None))
        for roi, b in tries:
            r = self._confirm(image, roi)
            if r is None:
                continue
            if self.consistent(self._person_roi(r)):
                return r, b
            self.rejected += 1
        return None, (near[0] if near else None)

    @staticmethod
    def _landmark_box(r: PoseResult) -> tuple:
        pts = r.image[:33, :2]
        (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
        return float(x0), float(y0), float(x1 - x0), float(y1 - y0)

    @classmethod
    def _same_person(cls, a: PoseResult, b: PoseResult) -> bool:
        """Two answers of the model on the same person (from two crops of them): their landmark
        boxes overlap, or one's hip centre is inside the other's box."""
        ba, bb = cls._landmark_box(a), cls._landmark_box(b)
        if iou(ba, bb) > 0.2:
            return True
        for box, r in ((ba, b), (bb, a)):
            cx, cy = r.image[33, :2]
            if box[0] <= cx <= box[0] + box[2] and box[1] <= cy <= box[1] + box[3]:
                return True
        return False

    def _choose(self, image, boxes):
        """Acquisition while no one is established (module doc): the former rule's person (the
        box overlapping the last one, else the best-scoring box, else the full-frame crop),
        displaced by a larger, distinct person that another of the best HOG boxes holds."""
        pick = None
        if boxes:
            ov = [iou(b, self.last_box) for b in boxes] if self.last_box is not None else [0.0]
            pick = boxes[int(np.argmax(ov))] if max(ov) > 0.1 else boxes[0]
        r = self._confirm(image, roi_from_box(pick)) if pick is not None else None
        if r is None:
            fb = self._fallback(image)
            return (self._confirm(image, fb) if fb is not None else None), pick
        best, best_box, size = r, pick, self._person_roi(r).size
        for b in boxes[: self.max_candidates]:
            if b == pick:
                continue
            c = self._confirm(image, roi_from_box(b))
            if c is not None and self._person_roi(c).size > size and not self._same_person(c, r):
                best, best_box, size = c, b, self._person_roi(c).size
        return best, best_box

    def _acquire_first_found(self, image):
        """The former rule (single_person=False): highest score, or the box overlapping the last one."""
        box = self.detector.detect(image, prefer=self.last_box)
        candidates = []
        if box is not None:
            candidates.append(roi_from_box(box))
        fb = self._fallback(image)
        if fb is not None:
            candidates.append(fb)
        for roi in candidates:
            r = self._confirm(image, roi)
            if r is not None:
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
            elif self.established and not self.consistent(self._person_roi(r), lost=0):
                r = None  # the crop slid onto someone else: lost (module doc)
        if self.followed is not None:
            self.lost += 1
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
            self.run = 0
            if self.miss_skip_max > 0:
                self.misses += 1
                self.wait = min(1 << min(self.misses - 1, 16), self.miss_skip_max)
            return None
        self.misses = 0
        self.wait = 0
        if self.single_person:
            self.followed, self.lost, self.run = self._person_roi(r), 0, self.run + 1
            grow = self.established or self.run > 1  # the largest crop of the current run, kept once established
            self.max_size = max(self.max_size, self.followed.size) if grow else self.followed.size
            # a person tracked for half a second (at least 3 frames) is the main actor from then on
            self.established = self.established or self.run >= max(3, round(0.5 * self.fps))
        self.roi = self._next_roi(r, image_rgb.shape)
        pts = r.image[:33, :2]
        x0, y0 = pts.min(axis=0)
        x1, y1 = pts.max(axis=0)
        self.last_box = (float(x0), float(y0), float(x1 - x0), float(y1 - y0))
        return self._frame_pose(r, acquired, box)
