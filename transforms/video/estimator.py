"""Video file -> `Motion` of 33 BlazePose world landmarks (Beam-free).

    est = VideoPoseEstimator(model_path)        # once per worker process (DoFn.setup / Shared)
    motion = est.motion_from_video("clip.mp4")  # per element
    motion = video_to_motion("clip.mp4")        # one-shot convenience (builds a session)

Pipeline: decode + sample to `target_fps` (decode.py) -> HOG person box, then BlazePose
tracking from the alignment points (track.py, pose.py) -> gaps, light smoothing, y-up axes
(smoothing.py). `VideoPoses` keeps the per-frame raw outputs (image keypoints, world
landmarks, presence) for inspection and tests.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..motion import DEPTH_SMOOTHED_NOTE, Motion, MotionError
from .decode import VideoLimits, VideoStream, is_video_name
from .detect import HogPersonDetector
from .models import landmark_model_path
from .pose import CROP_INTERPOLATION, ROI_SCALE, load_landmark_model
from .keypoints import H36M16, Keypoints2D, to_h36m16
from .lift import H36M16_PARENTS
from .smoothing import BLAZEPOSE_NAMES, LIMB_GROUPS, MEDIAPIPE_TO_Y_UP, MIN_VALID_S, fix_limb_swaps, poses_to_motion, smooth
from .track import PoseTracker

SKELETONS = ("world", "lifted", "fusion")
TRACK_BACK_BYTES = 64 << 20  # decoded frames kept for VideoOptions.track_back_frames


def world_to_h36m16(world: np.ndarray) -> np.ndarray:
    """BlazePose world landmarks [F, 33, 3] -> the Human3.6M-16 joints [F, 16, 3] (the same
    mapping as the 2D one, keypoints.to_h36m16, applied per coordinate pair)."""
    w = np.asarray(world, np.float64)
    xy = to_h36m16(Keypoints2D(w[..., :2], BLAZEPOSE_NAMES, 30.0))
    yz = to_h36m16(Keypoints2D(w[..., 1:], BLAZEPOSE_NAMES, 30.0))
    return np.concatenate([xy, yz[..., 1:]], axis=-1)


def _bone_scale(x: np.ndarray, valid: np.ndarray) -> float:
    d = np.linalg.norm(x[valid][:, 1:] - x[valid][:, list(H36M16_PARENTS[1:])], axis=-1)
    return float(np.nanmedian(d.sum(axis=1))) if d.size else float("nan")


def fuse_world_and_lifted(w16: np.ndarray, lifted: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean of the two hip-centred skeletons [F, 16, 3], the world one scaled to the lifted
    one's median total bone length (the lifter's Human3.6M scale)."""
    w16 = w16 - w16[:, :1]
    ok = valid & np.isfinite(w16).all(axis=(1, 2))
    sw, sl = _bone_scale(w16, ok), _bone_scale(lifted, ok)
    k = sl / sw if np.isfinite(sw) and sw > 1e-9 and np.isfinite(sl) else 1.0
    return 0.5 * (k * w16 + lifted)


def person_height_px(vp: "VideoPoses") -> float:
    """Median over valid frames of the image distance from the nose to the ankles' midpoint
    (BlazePose image landmarks; inf when no frame is valid: nothing is then smoothed)."""
    img = np.asarray(vp.image)[np.asarray(vp.valid, bool), :, :2].astype(np.float64)
    if img.shape[0] == 0:
        return float("inf")
    h = np.linalg.norm(img[:, 0] - 0.5 * (img[:, 27] + img[:, 28]), axis=1)
    h = h[np.isfinite(h)]
    return float(np.median(h)) if h.size else float("inf")


def smooth_depth(m: Motion, sigma_frames: float) -> Motion:
    """The Motion with its z axis (towards the camera) smoothed over time (Gaussian, frames)."""
    p = np.array(m.positions, np.float64, copy=True)
    p[..., 2] = smooth(p[..., 2], sigma_frames)
    return m.replace(positions=p.astype(np.float32),
                     notes=tuple(m.notes) + (f"{DEPTH_SMOOTHED_NOTE}, sigma {sigma_frames:g} frames",))

def inside_fraction(vp: "VideoPoses") -> np.ndarray:
    """[F]: the share of the 33 image landmarks inside the frame (NaN landmarks count as outside)."""
    x, y = np.asarray(vp.image[..., 0], np.float64), np.asarray(vp.image[..., 1], np.float64)
    with np.errstate(invalid="ignore"):
        ok = (x >= 0) & (x <= vp.width) & (y >= 0) & (y <= vp.height)
    return ok.mean(axis=1)


def trim_partly_outside(vp: "VideoPoses", ratio: float) -> tuple[np.ndarray, int]:
    """(valid, frames dropped): the valid frames at the START and END of the tracked span whose
    landmarks are less inside the image than `ratio` x the clip's median share (someone
    entering or leaving the frame: the model guesses the part outside) are no longer valid;
    frames inside the span are kept, so a clip framed tighter throughout (a webcam's upper
    body) keeps all of its frames."""
    valid = np.asarray(vp.valid, bool).copy()
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return valid, 0
    frac = inside_fraction(vp)
    low = frac < ratio * float(np.median(frac[idx]))
    cut = 0
    for order in (idx, idx[::-1]):
        for t in order:
            if not low[t]:
                break
            valid[t] = False
            cut += 1
    return valid, cut


__all__ = ["VideoPoses", "VideoPoseEstimator", "video_to_motion", "VideoOptions"]


@dataclass(frozen=True)
class VideoOptions:
    target_fps: float = 30.0
    presence_threshold: float = 0.5
    sigma_frames: float = 1.0
    lr_flip_ratio: float = 0.5  # smoothing.fix_left_right_flips threshold; 0 disables
    max_gap_s: float = 0.5
    min_valid_s: float = MIN_VALID_S  # smoothing.py: why 0.5 s
    min_valid_fraction: float = 0.5
    refine_heatmap: bool = True
    hog_max_side: int = 640
    first_frames: int | None = None  # process only the first N sampled frames (previews, tests)
    # Detection schedule (track.py): after an acquisition finds nobody, wait 1, 2, 4, ... up to
    # this many sampled frames before the next one (0: acquire on every frame without a person).
    miss_skip_max: int = 15
    # Stop decoding once so many frames have no person that the clip must fail the
    # min_valid_fraction test whatever follows (from the container's frame count, with a 10 %
    # + 1 s margin; only when the container declares a count). The error is the same.
    early_stop: bool = True
    # Which 3D skeleton the Motion holds (issue 11, item 3; bench/real_video_quality.py --skeleton):
    # "world"  - BlazePose's world landmarks (33 points);
    # "lifted" - BlazePose's 2D image landmarks lifted by the SemGCN lifter (Human3.6M-16, lift.py);
    # "fusion" - the mean of the two on the Human3.6M-16 joints, the world skeleton scaled to the
    #            lifted one's size (both hip-centred, same camera axes).
    skeleton: str = "world"
    # Extra Gaussian smoothing (frames) of the depth axis only, for a person seen SMALL: the
    # median image height (nose to ankles) under `depth_smoothing_below_px`. BlazePose's depth
    # from a person a few dozen pixels tall (a 256-px model crop upsampled 2-4x) is mostly noise:
    # in the 160 x 120 KTH clips (people 58-78 px) 65-86 % of the wrists' frame-to-frame motion
    # is along the camera axis for punch / wave / jog (bench/real_video_diagnosis.py), and
    # smoothing it took the development half's hit@5 from 5/16 to 9/16; people of 184-633 px
    # (rendered HDM05, the tfjs / sports2d clips) keep their depth, which carries motion there
    # (smoothing it cost rendered videos 0.742 -> 0.714 on the development fold). sigma 0, or
    # a threshold of 0, disables it; a threshold of inf applies it to every clip.
    depth_sigma_frames: float = 8.0
    depth_smoothing_below_px: float = 128.0
    # A crop (the tracking ROI, ~1.25 x the person's height) smaller than this many image pixels
    # goes through the landmark model twice, as is and mirrored, and the two answers are
    # averaged (pose.infer_mirror_averaged): 0 = never. Off by default: on the 24 KTH clips
    # (crops of ~75-100 px) 160 took the wrists' world jitter from a median 95 to 74 mm
    # (bench/real_video_diagnosis.py), but hit@5 of the development half stayed 9/16 (default)
    # and 5/16 (learned metric), for twice the model time on those frames
    # (bench/real_video_quality.py --variants world:8:128:0,world:8:128:160).
    mirror_below_px: float = 0.0
    # When a person is found after frames without one, up to this many of those frames (kept
    # decoded, at most TRACK_BACK_BYTES of them) are tracked backwards from that person
    # (track.PoseTracker.track_back): the detection back-off (miss_skip_max) and HOG's misses
    # of a person half inside the frame otherwise lose the first 0.3-0.5 s of someone entering
    # it. In the KTH jogging clips (a runner crossing the frame in ~1.5 s) the runner was found
    # at frame 19 of 51 and two of four clips failed the 50 % rule (44-49 % of the frames);
    # acquiring on every frame found them at frames 11-14 (52-66 %). 0 = off.
    track_back_frames: int = 15
    # Frames at the start / end of the tracked span in which less of the body is inside the
    # image than this x the clip's median share (estimator.trim_partly_outside: someone entering
    # or leaving the frame, their outside part guessed by the model) are dropped; 0 = keep all.
    # Development half A (bench/real_video_quality.py --noise), macro MAP default / learned
    # metric with the noise term: neither 0.154 / 0.222, tracking back alone 0.154 / 0.188 (the
    # frames it adds are mostly of a person half inside the image), both 0.160 / 0.237; hit@5
    # 9/16 and 5/16 in all three. Rendered videos: no frame of the 132 is dropped.
    edge_inside_ratio: float = 0.9
    # Tried for the people of 58-78 px in the KTH clips (issue 11) and left at MediaPipe's
    # behaviour, because none was better on the real development half A with the query job's
    # ranking (bench/real_video_quality.py --option-variants; learned metric + noise term + the
    # small-person rule, hit@5 of 16 and MAP: shipped 10/16 0.266):
    # - crop_interpolation, how the tracking crop is resampled to 256 x 256 (pose.CROP_INTERPOLATION):
    #   "cubic" 9/16 0.263, "lanczos" 7/16 0.246;
    # - roi_scale, the tracking crop's side over twice the alignment-point distance (MediaPipe's
    #   1.25): 1.1 (the person larger in the crop) 9/16 0.276, 1.4 7/16 0.226;
    # - limb_swaps, the legs' and / or arms' left/right labels re-assigned per frame where a side
    #   view exchanged the near and far limb (smoothing.fix_limb_swaps; legs exchanged in 7-17 of
    #   36-38 frames per KTH jogging clip, 20-23 of 61-65 per walking clip): "legs" 10/16 0.233,
    #   "arms" 8/16 0.247, "legs,arms" 7/16 0.216;
    # - the lite landmark model (bench only, model=lite): 8/16 0.229.
    crop_interpolation: str = "linear"
    roi_scale: float = ROI_SCALE
    limb_swaps: str = ""  # comma-separated LIMB_GROUPS names; "" = off
    # Follow the main actor only (track.py, "Several people"): the largest person at the first
    # acquisition, re-acquired only where they were lost and at their size; nobody else is ever
    # switched to (issue 11: the sports2d demo switched from the man on the roof to a walker at
    # frame 169). False: the first person found, and after a loss whoever HOG scores best.
    single_person: bool = True


@dataclass
class VideoPoses:
    """Per sampled frame: image [F, 33, 4] (x, y px, visibility, presence), world [F, 33, 3]
    (metres, MediaPipe axes: y down), presence [F] (0 where no person), valid [F]."""

    image: np.ndarray
    world: np.ndarray
    presence: np.ndarray
    valid: np.ndarray
    fps: float
    width: int
    height: int
    source: str
    notes: tuple = ()
    timings: dict = field(default_factory=dict)
    detections: int = 0


class VideoPoseEstimator:
    """Holds ONE landmark-model session and one HOG detector; reuse it across videos."""

    def __init__(self, model_path=None, *, model_dir=None, variant: str = "full", options: VideoOptions | None = None,
                 limits: VideoLimits | None = None, model=None, lifter=None):  # fmt: skip
        import cv2

        cv2.setNumThreads(1)
        self.options = options or VideoOptions()
        self.limits = limits or VideoLimits()
        if model is not None:
            self.model = model
            self.model_path = getattr(model, "model_path", "")
        else:
            path = Path(model_path) if model_path else landmark_model_path(model_dir, variant)
            self.model_path = str(path)
            self.model = load_landmark_model(path)
        self.detector = HogPersonDetector(max_side=self.options.hog_max_side)
        if self.options.skeleton not in SKELETONS:
            raise ValueError(f"VideoOptions.skeleton {self.options.skeleton!r}: use one of {', '.join(SKELETONS)}")
        if self.options.crop_interpolation not in CROP_INTERPOLATION:
            raise ValueError(f"VideoOptions.crop_interpolation {self.options.crop_interpolation!r}: use one of "
                             f"{', '.join(CROP_INTERPOLATION)}")
        bad = [g for g in self._limb_groups() if g not in LIMB_GROUPS]
        if bad:
            raise ValueError(f"VideoOptions.limb_swaps {self.options.limb_swaps!r}: use names of {', '.join(LIMB_GROUPS)}")
        self._lifter = lifter

    def _limb_groups(self) -> tuple[str, ...]:
        return tuple(g.strip() for g in self.options.limb_swaps.split(",") if g.strip())

    @property
    def lifter(self):
        """The SemGCN lifter (built on first use: only the "lifted" / "fusion" skeletons need it)."""
        if self._lifter is None:
            from .lift import KeypointLifter

            self._lifter = KeypointLifter()
        return self._lifter

    def poses_from_video(self, path, *, source: str | None = None) -> VideoPoses:
        o = self.options
        src = source or str(path)
        vs = VideoStream(path, target_fps=o.target_fps, limits=self.limits)
        tracker = PoseTracker(self.model, self.detector, presence_threshold=o.presence_threshold, refine=o.refine_heatmap,
                              miss_skip_max=o.miss_skip_max, mirror_below_px=o.mirror_below_px, roi_scale=o.roi_scale,
                              crop_interpolation=o.crop_interpolation, single_person=o.single_person,
                              fps=vs.fps)  # fmt: skip
        img, wld, pres, val = [], [], [], []
        give_up = self._give_up_after(path, vs) if o.early_stop else None
        missing = 0
        pending: deque = deque()  # (position, frame) of the latest frames without a person
        stopped = False
        t0 = time.perf_counter()
        t_decode = 0.0
        it = iter(vs)
        keep_back, back = max(0, int(o.track_back_frames)), 0
        while True:
            if not tracker.looks_at_next() and not keep_back:
                # the schedule waits: the frame need not be converted to pixels (unless it may be
                # tracked backwards later: someone entering during the back-off)
                vs.skip_next()
            td = time.perf_counter()
            nxt = next(it, None)
            t_decode += time.perf_counter() - td
            if keep_back and nxt is not None and len(val) == 0:
                # frames kept for tracking back: bounded in bytes as well as in number
                keep_back = max(1, min(keep_back, TRACK_BACK_BYTES // max(1, nxt[1].nbytes)))
            if nxt is None or (o.first_frames is not None and len(val) >= o.first_frames):
                break
            fp = tracker.step(nxt[1])
            if fp is None:
                img.append(np.full((33, 4), np.nan, np.float32))
                wld.append(np.full((33, 3), np.nan, np.float32))
                pres.append(0.0)
                val.append(False)
                missing += 1
                if keep_back:
                    pending.append((len(val) - 1, np.array(nxt[1], copy=True)))  # the decoder may reuse buffers
                    if len(pending) > keep_back:
                        pending.popleft()
                if give_up is not None and missing > give_up:
                    stopped = True
                    break
            else:
                if pending:  # a person found after frames without one: track them backwards
                    for (pos, _), bp in zip(pending, tracker.track_back([f for _, f in pending])):
                        if bp is not None:
                            img[pos], wld[pos], pres[pos], val[pos] = bp.image, bp.world, bp.presence, True
                            missing -= 1
                            back += 1
                    pending.clear()
                img.append(fp.image)
                wld.append(fp.world)
                pres.append(fp.presence)
                val.append(True)
        total = time.perf_counter() - t0
        n = len(val)
        if n == 0:
            raise MotionError("empty", f"{src}: no frames")
        notes = tuple(vs.notes) + ((f"stopped after {n} frames: {missing} without a person, more than "
                                    f"{1 - o.min_valid_fraction:.0%} of the declared length",) if stopped else ()) \
            + ((f"{back} frames before a (re)acquisition tracked backwards",) if back else ())
        return VideoPoses(
            np.stack(img), np.stack(wld), np.asarray(pres, np.float32), np.asarray(val, bool), vs.fps, vs.width,
            vs.height, src, notes,
            {"frames": n, "total_s": total, "decode_s": t_decode, "pose_ms_per_frame": 1000 * (total - t_decode) / n},
            tracker.detections,
        )  # fmt: skip

    def _give_up_after(self, path, vs) -> int | None:
        """Frames without a person after which the clip cannot reach min_valid_fraction (None if
        the container declares no frame count)."""
        count = vs.declared_frames  # read when the stream was opened (no second open of the file)
        if not count > 0 or not vs.step or count > self.limits.max_source_frames \
                or count / float(vs.step) > self.limits.max_frames:
            return None  # no count, or over a limit: decoding goes on and the limit decides
        expected = 1.1 * count / float(vs.step) + vs.fps  # sampled frames, 10 % + 1 s margin
        return int((1.0 - self.options.min_valid_fraction) * expected) + 1

    def motion_from_poses(self, vp: VideoPoses) -> Motion:
        o = self.options
        notes = list(vp.notes) + [
            f"person found in {int(vp.valid.sum())} of {len(vp.valid)} frames; HOG ran {vp.detections} times",
        ]
        if o.edge_inside_ratio > 0:
            valid, cut = trim_partly_outside(vp, o.edge_inside_ratio)
            if cut:
                notes.append(f"{cut} frames at the start/end with the person partly outside the image dropped")
                vp = replace(vp, valid=valid)
        if self._limb_groups():
            image, world, counts = fix_limb_swaps(vp.image, vp.world, vp.valid, self._limb_groups())
            vp = replace(vp, image=image, world=world)
            notes.append("left/right labels re-assigned per limb: " + ", ".join(f"{g} {n} frames" for g, n in counts.items()))
        common = dict(source=vp.source, sigma_frames=o.sigma_frames, max_gap_s=o.max_gap_s, min_valid_s=o.min_valid_s,
                      min_valid_fraction=o.min_valid_fraction, fmt="video", lr_flip_ratio=o.lr_flip_ratio)  # fmt: skip
        if o.skeleton == "world":
            notes.insert(len(vp.notes), "BlazePose GHUM world landmarks (hip-centred, no global translation); "
                                        "x image-right, y up, z towards camera")  # fmt: skip
            m = poses_to_motion(vp.world, vp.valid, vp.fps, joint_names=BLAZEPOSE_NAMES, notes=notes, **common)
        else:
            lifted, valid = self._lifted_raw(vp)
            x = lifted
            what = "BlazePose 2D image landmarks lifted by SemGCN (Human3.6M-16)"
            if o.skeleton == "fusion":
                x = fuse_world_and_lifted(world_to_h36m16(vp.world), lifted, valid)
                what = "mean of BlazePose world landmarks (as Human3.6M-16, scaled) and its lifted 2D landmarks"
            notes.insert(len(vp.notes), what + "; hip-centred; x image-right, y up, z towards camera")
            # Both skeletons share MediaPipe's / Human3.6M's camera axes (x right, y down, z away).
            m = poses_to_motion(x, valid, vp.fps, joint_names=H36M16, notes=notes, root=0, parents=H36M16_PARENTS,
                                **common)  # fmt: skip
        if o.depth_sigma_frames and o.depth_sigma_frames > 0 and person_height_px(vp) < o.depth_smoothing_below_px:
            m = smooth_depth(m, o.depth_sigma_frames)
        return m

    def _lifted_raw(self, vp: VideoPoses) -> tuple[np.ndarray, np.ndarray]:
        """Lifted 3D [F, 16, 3] (camera axes, y down) of the valid frames' 2D landmarks, and the
        frames that had all the points the lifter needs."""
        xy = np.where(vp.valid[:, None, None], vp.image[:, :, :2], np.nan).astype(np.float64)
        kp = Keypoints2D(xy, BLAZEPOSE_NAMES, vp.fps, vp.width, vp.height, vp.source, "blazepose33")
        k16 = to_h36m16(kp)
        valid = np.isfinite(k16).all(axis=(1, 2))
        out = np.full(k16.shape[:2] + (3,), np.nan)
        if valid.any():
            k = k16.copy()
            k[~valid] = k16[valid][0]  # placeholders for gaps; poses_to_motion interpolates them
            # lift() answers y-up; back to the camera axes the world landmarks use (y down, z away)
            out = self.lifter.lift(k, normalize="auto") @ MEDIAPIPE_TO_Y_UP.T.astype(np.float64)
            out[~valid] = np.nan
        return out, valid

    def motion_from_video(self, path, *, source: str | None = None) -> Motion:
        return self.motion_from_poses(self.poses_from_video(path, source=source))

    def motion_from_bytes(self, data: bytes, name: str) -> Motion:
        """Bytes (e.g. from Beam's fileio): written to a temp file that OpenCV can open."""
        import tempfile

        if not is_video_name(name):
            raise MotionError("unsupported_format", f"{name}: not a video file name")
        if len(data) == 0:
            raise MotionError("empty", f"{name}: file is empty")
        if len(data) > self.limits.max_file_bytes:
            raise MotionError("limit_exceeded", f"{name}: file bytes = {len(data)} exceeds {self.limits.max_file_bytes}")
        with tempfile.TemporaryDirectory(prefix="mocap-video-") as tmp:
            p = Path(tmp) / ("clip" + os.path.splitext(name)[1].lower())
            p.write_bytes(data)
            try:
                return self.motion_from_video(p, source=name)
            except MotionError as exc:
                raise MotionError(exc.kind, exc.message.replace(str(p), name)) from None


def video_to_motion(path, *, model_dir=None, target_fps: float = 30.0, limits: VideoLimits | None = None,
                    session=None, options: VideoOptions | None = None) -> Motion:  # fmt: skip
    """One video -> Motion. `session`: a VideoPoseEstimator (or a landmark model) to reuse."""
    opts = options or VideoOptions(target_fps=target_fps)
    if target_fps != opts.target_fps:
        opts = VideoOptions(**{**opts.__dict__, "target_fps": target_fps})
    if isinstance(session, VideoPoseEstimator):
        est = session
        if est.options != opts or (limits is not None and limits != est.limits):
            est = VideoPoseEstimator(model=est.model, options=opts, limits=limits or est.limits)
    else:
        est = VideoPoseEstimator(model_dir=model_dir, options=opts, limits=limits, model=session)
    return est.motion_from_video(path)
