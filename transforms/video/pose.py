"""BlazePose GHUM 3D landmark model: one inference session, the crop geometry, the decoding.

`LandmarkModel` (onnxruntime) and `TFLitePoseModel` (OpenCV 5 ``cv2.dnn.readNetFromTFLite``)
share one interface: ``infer(crop)`` with ``crop`` float32 [256, 256, 3] RGB in [0, 1] returns

  landmarks [39, 5]  x, y, z in crop pixels (0..256), visibility, presence (sigmoid applied,
                     as MediaPipe's TensorsToLandmarksCalculator does)
  world     [39, 3]  metres, hip-centred, MediaPipe axes (x right, y DOWN, z towards camera is -)
  presence  float    person-present score (already a probability in the model)
  heatmap   [64, 64, 39] raw logits (for the heat-map refinement)

Hold ONE model per process (a worker builds it in DoFn.setup / beam Shared): the session is the
expensive part (~0.3 s to build, ~20 MB).

Crop geometry (`Roi`): a square of side `size` image pixels centred on (cx, cy), rotated by
`rotation` radians (MediaPipe's NormalizedRect convention: positive = the crop's "up" turned
clockwise on screen). `crop_roi` warps it to 256 x 256 with BORDER_REPLICATE (MediaPipe's
ImageToTensorCalculator default); `Roi.to_image` maps crop pixels back to image pixels.
`roi_from_alignment` is MediaPipe's landmarks-to-ROI rule: centre = point 33 (hip centre),
side = 2 x |p33 - p34| x 1.25 (AlignmentPointsRectsCalculator + RectTransformation scale 1.25,
square_long), rotation = pi/2 - atan2(-(y34 - y33), x34 - x33).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .smoothing import BLAZEPOSE_NAMES, left_right_permutation

__all__ = [
    "Roi",
    "LandmarkModel",
    "TFLitePoseModel",
    "load_landmark_model",
    "crop_roi",
    "roi_from_alignment",
    "roi_from_box",
    "refine_from_heatmap",
    "PoseResult",
    "run_pose",
    "infer_mirror_averaged",
]

INPUT = 256
HEATMAP = 64
N_POINTS = 39


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80, 80)))


def _decode(raw_lm: np.ndarray, presence: float, world: np.ndarray, heat: np.ndarray) -> dict:
    lm = np.asarray(raw_lm, np.float32).reshape(N_POINTS, 5).copy()
    lm[:, 3:5] = _sigmoid(lm[:, 3:5])
    return {
        "landmarks": lm,
        "world": np.asarray(world, np.float32).reshape(N_POINTS, 3),
        "presence": float(np.asarray(presence).reshape(-1)[0]),
        "heatmap": np.asarray(heat, np.float32).reshape(HEATMAP, HEATMAP, N_POINTS),
    }


class LandmarkModel:
    """The BlazePose landmark model through onnxruntime (one session, single intra-op thread:
    two threads were slower than one for this small model on the development machine)."""

    def __init__(self, model_path, *, intra_op_threads: int = 1):
        from .runtime import onnx_session

        self.model_path = str(model_path)
        # Outputs as the contract names them (Identity, Identity_1, Identity_3, Identity_4); the
        # segmentation head (Identity_2) is cut from the graph (runtime.prune_onnx).
        self._outputs = ["Identity", "Identity_1", "Identity_3", "Identity_4"]
        self.session = onnx_session(self.model_path, intra_op_threads, outputs=self._outputs)
        self.input_name = self.session.get_inputs()[0].name
        names = [o.name for o in self.session.get_outputs()]
        if not all(n in names for n in self._outputs):
            raise ValueError(f"{model_path}: unexpected outputs {names}")

    def infer(self, crop: np.ndarray) -> dict:
        x = np.ascontiguousarray(crop, np.float32).reshape(1, INPUT, INPUT, 3)
        lm, pres, heat, world = self.session.run(self._outputs, {self.input_name: x})
        return _decode(lm, pres, world, heat)


class TFLitePoseModel:
    """The same model from the official .tflite through OpenCV 5's TFLite importer (input NCHW).

    The fallback when no ONNX conversion is available (`fetch_models(method="tflite")`)."""

    def __init__(self, model_path):
        if not hasattr(cv2.dnn, "readNetFromTFLite"):
            raise RuntimeError("this OpenCV has no TFLite importer (needs OpenCV >= 5)")
        self.model_path = str(model_path)
        self.net = cv2.dnn.readNetFromTFLite(self.model_path)
        names = list(self.net.getUnconnectedOutLayersNames())
        self._names = names
        self._order = None

    def infer(self, crop: np.ndarray) -> dict:
        x = np.ascontiguousarray(np.transpose(np.asarray(crop, np.float32).reshape(INPUT, INPUT, 3), (2, 0, 1))[None])
        self.net.setInput(x)
        outs = self.net.forward(self._names)
        by_size = {}
        for o in outs:
            by_size.setdefault(int(np.prod(o.shape)), o)
        try:
            lm = by_size[N_POINTS * 5]
            pres = by_size[1]
            world = by_size[N_POINTS * 3]
            heat = by_size[HEATMAP * HEATMAP * N_POINTS]
        except KeyError as exc:
            raise RuntimeError(f"{self.model_path}: unexpected outputs {[o.shape for o in outs]}") from exc
        heat = np.asarray(heat, np.float32)
        if heat.ndim == 4 and heat.shape[1] == N_POINTS:  # NCHW -> NHWC
            heat = np.transpose(heat, (0, 2, 3, 1))
        return _decode(lm, pres, world, heat)


def load_landmark_model(path, **kw):
    p = Path(path)
    if p.suffix.lower() == ".tflite":
        return TFLitePoseModel(p)
    return LandmarkModel(p, **kw)


@dataclass(frozen=True)
class Roi:
    cx: float
    cy: float
    size: float
    rotation: float = 0.0

    def crop_to_image_matrix(self) -> np.ndarray:
        """2x3 affine: continuous crop pixel coords (0..256) -> continuous image pixel coords."""
        s = self.size / INPUT
        c, n = math.cos(self.rotation), math.sin(self.rotation)
        # p_img = centre + R(rot) @ ((p_crop - 128) * s)
        a = np.array([[c * s, -n * s], [n * s, c * s]])
        t = np.array([self.cx, self.cy]) - a @ np.array([INPUT / 2, INPUT / 2])
        return np.hstack([a, t[:, None]])

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        m = self.crop_to_image_matrix()
        return xy @ m[:, :2].T + m[:, 2]

    def rotate_world(self, world: np.ndarray) -> np.ndarray:
        """MediaPipe's WorldLandmarkProjectionCalculator: rotate x, y by the crop rotation."""
        c, n = math.cos(self.rotation), math.sin(self.rotation)
        out = world.copy()
        out[:, 0] = c * world[:, 0] - n * world[:, 1]
        out[:, 1] = n * world[:, 0] + c * world[:, 1]
        return out


# Resampling of the crop (VideoOptions.crop_interpolation): MediaPipe's ImageToTensorCalculator is
# bilinear; bicubic / Lanczos upsample a small person less blurred (measured, not better: estimator.py).
CROP_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}
ROI_SCALE = 1.25  # MediaPipe's RectTransformation scale of the tracking crop


def crop_roi(image_rgb: np.ndarray, roi: Roi, interpolation: str = "linear") -> np.ndarray:
    """float32 [256, 256, 3] in [0, 1] from a uint8 RGB image (interpolation: CROP_INTERPOLATION)."""
    m = roi.crop_to_image_matrix()
    # cv2 works on pixel-centre (index) coordinates: index = continuous - 0.5.
    a = m[:, :2]
    t = m[:, 2] + a @ np.array([0.5, 0.5]) - 0.5
    m_idx = np.hstack([a, t[:, None]])
    crop = cv2.warpAffine(
        image_rgb, m_idx, (INPUT, INPUT), flags=CROP_INTERPOLATION[interpolation] | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    return crop.astype(np.float32) * (1.0 / 255.0)


def roi_from_alignment(p33: np.ndarray, p34: np.ndarray, scale: float = ROI_SCALE) -> Roi:
    """MediaPipe's tracking ROI from the alignment points (image pixel coords); `scale` is
    MediaPipe's 1.25 unless VideoOptions.roi_scale says otherwise."""
    dx, dy = float(p34[0] - p33[0]), float(p34[1] - p33[1])
    r = math.hypot(dx, dy)
    rot = math.pi / 2 - math.atan2(-dy, dx)
    rot = rot - 2 * math.pi * math.floor((rot + math.pi) / (2 * math.pi))
    return Roi(float(p33[0]), float(p33[1]), 2.0 * r * float(scale), rot)


def roi_from_box(box) -> Roi:
    """An upright square crop around a HOG person box (x, y, w, h). HOG's default people
    detector puts the person in roughly the middle ~75 % of the box height; the square side is
    1.15 x the box height, a first guess that the second (alignment-point) pass corrects."""
    x, y, w, h = (float(v) for v in box)
    return Roi(x + w / 2, y + h / 2, 1.15 * h, 0.0)


def refine_from_heatmap(landmarks: np.ndarray, heatmap: np.ndarray, kernel: int = 7, min_conf: float = 0.5):
    """MediaPipe's RefineLandmarksFromHeatmapCalculator (kernel 7, min confidence 0.5): replace
    x, y by the sigmoid-heat-weighted mean position in a window around the regressed point."""
    out = landmarks.copy()
    hm_h, hm_w, ch = heatmap.shape
    off = (kernel - 1) // 2
    conf_all = _sigmoid(heatmap)
    for i in range(min(ch, out.shape[0])):
        col = int(out[i, 0] / INPUT * hm_w)
        row = int(out[i, 1] / INPUT * hm_h)
        if col < 0 or col >= hm_w or row < 0 or row >= hm_h:
            continue
        r0, r1 = max(0, row - off), min(hm_h, row + off + 1)
        c0, c1 = max(0, col - off), min(hm_w, col + off + 1)
        conf = conf_all[r0:r1, c0:c1, i]
        total = float(conf.sum())
        if conf.max() >= min_conf and total > 0:
            rows, cols = np.mgrid[r0:r1, c0:c1]
            out[i, 0] = float((cols * conf).sum()) / total / hm_w * INPUT
            out[i, 1] = float((rows * conf).sum()) / total / hm_h * INPUT
    return out


@dataclass
class PoseResult:
    """One frame's pose. image [39, 5]: x, y (image pixels), z (image-pixel scale),
    visibility, presence; world [39, 3] metres (MediaPipe axes, y down); the crop used."""

    image: np.ndarray
    world: np.ndarray
    presence: float
    roi: Roi


def _mirror_partners() -> np.ndarray:
    """perm [39]: each landmark's left/right partner (BlazePose's 33 points in pairs after the
    nose: eyes, ears, mouth, then shoulders ... foot index; the 6 auxiliary points 33-38
    (alignment and ROI points on the body's midline) keep their index)."""
    return np.concatenate([left_right_permutation(BLAZEPOSE_NAMES), np.arange(33, N_POINTS)])


_MIRROR = None


def infer_mirror_averaged(model, crop: np.ndarray, refine: bool = True) -> dict:
    """The model's outputs on `crop` averaged with those on its mirror image (crop pixels /
    metres as `model.infer`; landmarks already heat-map refined when `refine`). The mirrored
    pass is mapped back (x -> 256 - x, world x -> -x, left/right labels exchanged) before the
    mean: the two passes see different pixels of the same person, so their errors are partly
    independent, and the mean halves the part that is (used for people smaller than the crop,
    whose landmarks are regressed from upsampled pixels; estimator.VideoOptions)."""
    global _MIRROR
    if _MIRROR is None:
        _MIRROR = _mirror_partners()
    a = model.infer(crop)
    b = model.infer(np.ascontiguousarray(crop[:, ::-1]))
    la, lb = a["landmarks"], b["landmarks"]
    if refine:
        la, lb = refine_from_heatmap(la, a["heatmap"]), refine_from_heatmap(lb, b["heatmap"])
    lb = lb[_MIRROR].copy()
    lb[:, 0] = INPUT - lb[:, 0]
    wb = np.asarray(b["world"])[_MIRROR].copy()
    wb[:, 0] = -wb[:, 0]
    return dict(landmarks=0.5 * (la + lb), world=0.5 * (np.asarray(a["world"]) + wb),
                presence=0.5 * (float(a["presence"]) + float(b["presence"])), heatmap=None)


def run_pose(model, image_rgb: np.ndarray, roi: Roi, *, refine: bool = True, mirror_below_px: float = 0.0,
             interpolation: str = "linear") -> PoseResult:
    """One crop through the model. mirror_below_px: a crop of fewer image pixels than this
    (an upsampled small person) is averaged with its mirror image (`infer_mirror_averaged`);
    interpolation: how the crop is resampled (CROP_INTERPOLATION)."""
    crop = crop_roi(image_rgb, roi, interpolation)
    if roi.size < mirror_below_px:
        out = infer_mirror_averaged(model, crop, refine)
        lm = out["landmarks"]
    else:
        out = model.infer(crop)
        lm = out["landmarks"]
        if refine:
            lm = refine_from_heatmap(lm, out["heatmap"])
    img = lm.copy()
    img[:, :2] = roi.to_image(lm[:, :2])
    img[:, 2] = lm[:, 2] * (roi.size / INPUT)
    return PoseResult(img, roi.rotate_world(out["world"]), out["presence"], roi)
