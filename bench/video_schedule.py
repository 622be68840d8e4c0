"""Detection schedule and early stop (transforms/video/track.py, estimator.py), side by side in
one run: the default options against `miss_skip_max=0, early_stop=False` (HOG + full-frame model
on every frame without a person, to the end of the video: what main shipped).

1. A video with nobody in it: --seconds (default 10) of the project's render background
   (../shared/tools/render_background.jpg, 640x480) with a little per-frame noise, written
   with OpenCV (mp4v) into a temp dir. Cost per frame of the video = (decode + detection +
   model) time / the video's frames, CPU seconds (time.process_time) and wall.
2. Real videos with a person (--videos, default the squats video with official landmarks and the
   sports2d demo): per video, the time ratio and whether the landmarks are the same (frames with
   a person in both runs, max |difference| in pixels, and how many frames differ in validity).

One thread (onnxruntime intra-op 1, OpenCV 1). Sampling: every source frame (target_fps 0), as
bench/video_throughput.py.

    python bench/video_schedule.py [--seconds 10] [--videos a.mp4,b.mp4]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared  # noqa: E402


def no_person_video(shared: Path, path: Path, seconds: float, fps: float = 30.0) -> int:
    import cv2

    bg = cv2.imread(str(shared / "tools" / "render_background.jpg"))
    bg = cv2.resize(bg, (640, 480)) if bg is not None else np.full((480, 640, 3), 120, np.uint8)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (640, 480))
    rng = np.random.default_rng(0)
    n = int(seconds * fps)
    for _ in range(n):
        w.write(np.clip(bg.astype(np.int16) + rng.integers(-6, 7, bg.shape), 0, 255).astype(np.uint8))
    w.release()
    return n


def timed(est, path):
    c, t = time.process_time(), time.perf_counter()
    vp = est.poses_from_video(path)
    return vp, time.process_time() - c, time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--videos", default="tfjs_pose_squats.mp4,sports2d_demo/demo.mp4")
    args = ap.parse_args(argv)
    shared = Path(args.shared) if args.shared else default_shared()
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    new = VideoPoseEstimator(options=VideoOptions(target_fps=0.0))
    old = VideoPoseEstimator(model=new.model, options=VideoOptions(target_fps=0.0, miss_skip_max=0, early_stop=False))
    new.model.infer(np.zeros((256, 256, 3), np.float32))  # session warm-up
    with tempfile.TemporaryDirectory(prefix="mocap-noperson-") as tmp:
        p = Path(tmp) / "nobody.mp4"
        n = no_person_video(shared, p, args.seconds)
        print(f"1. video with nobody in it: {n} frames 640x480 at 30 fps")
        res = {}
        for label, est in (("every frame (main)", old), ("schedule + early stop", new)):
            vp, cpu, wall = timed(est, p)
            res[label] = cpu
            print(f"  {label:22s}: {1e3 * cpu / n:6.1f} ms/frame CPU ({1e3 * wall / n:6.1f} wall); "
                  f"{len(vp.valid)} frames looked at, HOG {vp.detections} times; notes: {'; '.join(vp.notes[-1:])}")
        ms = 1e3 * res["schedule + early stop"] / n
        print(f"  target <= 15 ms per frame: {ms:.1f} ms -> {'met' if ms <= 15 else 'NOT met'}; "
              f"{res['every frame (main)'] / res['schedule + early stop']:.1f}x less CPU")
    print("2. videos with a person: schedule on vs off")
    for name in args.videos.split(","):
        path = shared / "data" / "video" / "real" / name
        if not path.exists():
            print(f"  {name}: not found, skipped")
            continue
        a, ca, _ = timed(old, path)
        b, cb, _ = timed(new, path)
        both = a.valid & b.valid
        diff = float(np.nanmax(np.abs(a.image[both, :, :2] - b.image[both, :, :2]))) if both.any() else float("nan")
        print(f"  {name}: {len(a.valid)} frames; person in {int(a.valid.sum())} (off) / {int(b.valid.sum())} (on); "
              f"validity differs on {int((a.valid != b.valid).sum())} frames; max landmark difference on common "
              f"frames {diff:.3g} px; HOG {a.detections} / {b.detections} times; CPU {ca:.1f} s / {cb:.1f} s "
              f"({ca / cb:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
