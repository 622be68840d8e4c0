"""Person detection with HOG + linear SVM (Dalal & Triggs; OpenCV's default people detector).

One box per frame, as the paper does. The detector runs on a downscaled copy of the frame (the
longer side at most `max_side` = 640 px, i.e. half scale for 720x1280 / 810x1080 frames, the
measured ~50-80 ms on this 2-core machine; small frames are never shrunk below 256 px on the
shorter side, since a person must fill HOG's 64x128 window), then boxes are scaled back.
Overlapping windows are merged with non-maximum suppression (IoU > `nms_iou`), and the box
with the highest SVM score wins, or, when `prefer` (a previous box) is given, the one that
overlaps it most (so a re-detection after a tracking loss stays on the same person).

Small frames (guard): OpenCV's `detectMultiScale` crashes the process (SIGSEGV) when the image
plus padding is smaller than the 64x128 window by more than one stride (e.g. 64x64, 160x90).
A frame that cannot hold one window at scale 1 is upscaled until it holds the window with a
margin (`MIN_HEIGHT` x `MIN_WIDTH`), so a small person can still be found; if that upscaled
copy would be absurdly large (a sliver frame, over `max_upscaled_pixels`), HOG is skipped for
the frame (no box). Frames that already hold a window are treated exactly as before.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["HogPersonDetector", "nms", "iou", "WIN_WIDTH", "WIN_HEIGHT"]

WIN_WIDTH, WIN_HEIGHT = 64, 128  # cv2.HOGDescriptor() default people-detector window
MIN_WIDTH, MIN_HEIGHT = WIN_WIDTH + 32, WIN_HEIGHT + 32  # what a too-small frame is upscaled to


def iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    x0, y0 = max(ax, bx), max(ay, by)
    x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = aw * ah + bw * bh - inter
    return float(inter / union) if union > 0 else 0.0


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float = 0.4) -> list[int]:
    """Greedy non-maximum suppression; indices of the kept boxes, best first."""
    order = list(np.argsort(-np.asarray(scores)))
    keep = []
    while order:
        i = order.pop(0)
        keep.append(int(i))
        order = [j for j in order if iou(boxes[i], boxes[j]) <= iou_threshold]
    return keep


class HogPersonDetector:
    def __init__(self, *, max_side: int = 640, hit_threshold: float = 0.0, win_stride=(8, 8),
                 padding=(8, 8), pyramid_scale: float = 1.05, nms_iou: float = 0.4,
                 max_upscaled_pixels: int = 4 * 640 * 640):  # fmt: skip
        self.hog = cv2.HOGDescriptor()
        self.hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
        self.max_side = int(max_side)
        self.hit_threshold = float(hit_threshold)
        self.win_stride = tuple(win_stride)
        self.padding = tuple(padding)
        self.pyramid_scale = float(pyramid_scale)
        self.nms_iou = float(nms_iou)
        self.max_upscaled_pixels = int(max_upscaled_pixels)

    def scale_for(self, shape) -> float:
        h, w = shape[:2]
        s = min(1.0, self.max_side / float(max(h, w)))
        # a person must stay at least the 128-px window tall after scaling: never shrink a
        # small frame below 256 px on its shorter side
        s = max(s, min(1.0, 256.0 / float(min(h, w))))
        if not self._holds_window(h * s, w * s):  # guard: see the module doc
            s = max(MIN_HEIGHT / float(h), MIN_WIDTH / float(w), s)
        return s

    def _holds_window(self, h: float, w: float) -> bool:
        px, py = self.padding
        return int(h) + 2 * py >= WIN_HEIGHT and int(w) + 2 * px >= WIN_WIDTH

    def detect_all(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All boxes (x, y, w, h, image pixels) after NMS and their SVM scores, best first."""
        h, w = image.shape[:2]
        if h <= 0 or w <= 0:
            return np.zeros((0, 4)), np.zeros(0)
        s = self.scale_for(image.shape)
        if s > 1.0 and h * w * s * s > self.max_upscaled_pixels:
            return np.zeros((0, 4)), np.zeros(0)  # a sliver frame: no person at HOG's window size
        small = image if s == 1.0 else cv2.resize(image, None, fx=s, fy=s,
                                                  interpolation=cv2.INTER_AREA if s < 1.0 else cv2.INTER_LINEAR)
        if not self._holds_window(*small.shape[:2]):  # never hand OpenCV a frame it crashes on
            return np.zeros((0, 4)), np.zeros(0)
        return self._detect_scaled(small, s)

    def _detect_scaled(self, small: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
        if small.ndim == 3:
            small = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
        rects, weights = self.hog.detectMultiScale(
            small, hitThreshold=self.hit_threshold, winStride=self.win_stride, padding=self.padding,
            scale=self.pyramid_scale, groupThreshold=0,
        )  # fmt: skip
        if len(rects) == 0:
            return np.zeros((0, 4)), np.zeros(0)
        rects = np.asarray(rects, np.float64) / s
        weights = np.asarray(weights, np.float64).reshape(-1)
        keep = nms(rects, weights, self.nms_iou)
        return rects[keep], weights[keep]

    def detect(self, image: np.ndarray, prefer=None):
        """One person box (x, y, w, h) or None."""
        boxes, scores = self.detect_all(image)
        if len(boxes) == 0:
            return None
        if prefer is not None:
            ov = [iou(b, prefer) for b in boxes]
            if max(ov) > 0.1:
                return tuple(float(v) for v in boxes[int(np.argmax(ov))])
        return tuple(float(v) for v in boxes[0])
