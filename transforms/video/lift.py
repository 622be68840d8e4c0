"""2D keypoints -> 3D with the SemGCN (PoseAug) Human3.6M lifter, -> `Motion` (Beam-free).

Model contract (../shared/models/README.md): input [1, 16, 2] = pixels normalised as
``X / w * 2 - [1, h / w]``; output [1, 16, 3] metres relative to the hip, in Human3.6M's camera
frame (x right, y DOWN, z away from the camera). The exported graph has a fixed batch of 1, so
frames are run one by one (~0.3 ms each).

Normalisation (`normalize`):
  "image" - the contract, with the true image width/height (needs them);
  "fit"   - the sequence is placed in a virtual 1000 x 1000 image (Human3.6M's frames are
            1000 x 1002) with its median hip at the centre and its median 2D hip-to-head-top
            length scaled to 170 px, about what a Human3.6M subject measures there; for files
            without an image size (OpenPose JSON) or people far from H36M's framing;
  "auto"  - "fit" (default: the lifter is sensitive to the person's size in the frame).

Output Motion: names H36M16 (Hip, RHip, ..., RWrist; canonical family "human36m"), root 0,
parents the Human3.6M tree, format "keypoints", axes converted to y-up (x right, y up, z towards
the camera: a 180-degree rotation about x of the camera frame), hip-centred (no translation).
Gaps (frames missing a needed 2D point) and smoothing follow smoothing.poses_to_motion.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..motion import Motion, MotionError
from .keypoints import H36M16, Keypoints2D, read_keypoints, to_h36m16
from .models import lifter_model_path
from .smoothing import MIN_VALID_S, poses_to_motion

__all__ = ["H36M16_PARENTS", "KeypointLifter", "keypoints_to_motion", "motion_from_keypoint_file", "normalise_2d"]

H36M16_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 8, 10, 11, 8, 13, 14)
CAMERA_TO_Y_UP = np.diag([1.0, -1.0, -1.0])
FIT_SIZE = 1000.0
FIT_HIP_TO_HEAD_PX = 170.0


def normalise_2d(k16: np.ndarray, mode: str = "auto", width=None, height=None) -> np.ndarray:
    """k16 [F, 16, 2] pixels -> the lifter's normalised input [F, 16, 2]."""
    k16 = np.asarray(k16, np.float64)
    if mode == "image":
        if not (width and height):
            raise ValueError("normalize='image' needs the image width and height")
        w, h = float(width), float(height)
        return k16 / w * 2 - np.array([1.0, h / w])
    if mode not in ("fit", "auto"):
        raise ValueError(f"unknown normalize mode {mode!r}")
    with np.errstate(all="ignore"):
        hip = np.nanmedian(k16[:, 0, :], axis=0)
        length = np.nanmedian(np.linalg.norm(k16[:, 9, :] - k16[:, 0, :], axis=1))
    if not (np.isfinite(length) and length > 1e-6):
        raise MotionError("no_motion", "2D keypoints have no usable hip-to-head length")
    s = FIT_HIP_TO_HEAD_PX / length
    px = (k16 - hip) * s + FIT_SIZE / 2
    return px / FIT_SIZE * 2 - np.array([1.0, 1.0])


class KeypointLifter:
    """ONE onnxruntime session of the lifter (single intra-op thread); reuse it."""

    def __init__(self, model_path=None, *, model_dir=None, intra_op_threads: int = 1):
        from .runtime import onnx_session

        path = Path(model_path) if model_path else lifter_model_path(model_dir)
        self.model_path = str(path)
        self.session = onnx_session(self.model_path, intra_op_threads)
        self.input_name = self.session.get_inputs()[0].name
        shape = self.session.get_inputs()[0].shape
        self.batch = shape[0] if isinstance(shape[0], int) else None  # None: dynamic batch

    def lift_normalised(self, x: np.ndarray) -> np.ndarray:
        """x [F, 16, 2] normalised -> [F, 16, 3] metres, hip-relative, H36M camera axes."""
        x = np.ascontiguousarray(x, np.float32)
        if self.batch is None:
            return self.session.run(None, {self.input_name: x})[0].astype(np.float64)
        out = np.empty((x.shape[0], 16, 3))
        for f in range(x.shape[0]):
            out[f] = self.session.run(None, {self.input_name: x[f : f + 1]})[0][0]
        return out

    def lift(self, k16: np.ndarray, *, normalize: str = "auto", width=None, height=None) -> np.ndarray:
        """k16 [F, 16, 2] pixels (finite) -> [F, 16, 3] metres, y-up, hip at the origin."""
        y = self.lift_normalised(normalise_2d(k16, normalize, width, height))
        y = y - y[:, :1, :]
        return y @ CAMERA_TO_Y_UP.T


def _fill_2d(k16: np.ndarray):
    """Frame validity (all 16 points seen) and per-joint interpolation of lone missing points
    when a frame misses only a few (<= 3) of them."""
    ok_pts = np.isfinite(k16).all(axis=2)
    k = k16.copy()
    t = np.arange(k.shape[0])
    for j in range(16):
        good = ok_pts[:, j]
        if good.sum() >= 2 and not good.all():
            for c in range(2):
                k[~good, j, c] = np.interp(t[~good], t[good], k16[good, j, c])
    few_missing = (~ok_pts).sum(axis=1) <= 3
    valid = few_missing & np.isfinite(k).all(axis=(1, 2))
    return k, valid


def keypoints_to_motion(kp: Keypoints2D, lifter: KeypointLifter, *, normalize: str = "auto", sigma_frames: float = 1.0,
                        max_gap_s: float = 0.5, min_valid_s: float = MIN_VALID_S, min_valid_fraction: float = 0.5) -> Motion:  # fmt: skip
    k16 = to_h36m16(kp)
    k, valid = _fill_2d(k16)
    if not valid.any():
        raise MotionError("no_motion", f"{kp.source}: no frame has the 2D joints the lifter needs")
    if normalize == "image" and not (kp.width and kp.height):
        raise MotionError("parse_error", f"{kp.source}: normalize='image' but the image size is unknown")
    k_lift = k.copy()
    k_lift[~valid] = k[valid][0]  # placeholders; these frames are gaps for poses_to_motion
    y = lifter.lift(k_lift, normalize=normalize, width=kp.width, height=kp.height)
    notes = list(kp.notes) + [
        f"2D keypoints ({kp.layout or 'named'}) lifted with SemGCN/PoseAug (Human3.6M-16), normalize={normalize}",
        "axes: x right, y up, z towards the camera; hip-centred (no translation)",
    ]
    return poses_to_motion(
        y, valid, kp.fps, source=kp.source, sigma_frames=sigma_frames, max_gap_s=max_gap_s, min_valid_s=min_valid_s,
        min_valid_fraction=min_valid_fraction, joint_names=H36M16, fmt="keypoints", notes=notes, to_y_up=None,
        root=0, parents=H36M16_PARENTS,
    )  # fmt: skip


def motion_from_keypoint_file(path, *, lifter: KeypointLifter | None = None, model_dir=None, **kw) -> Motion:
    """OpenPose JSON (folder / zip / file / list) or .npz -> lifted Motion."""
    read_kw = {k: kw.pop(k) for k in ("fps", "width", "height", "limits") if k in kw}
    kp = read_keypoints(path, **read_kw)
    return keypoints_to_motion(kp, lifter or KeypointLifter(model_dir=model_dir), **kw)
