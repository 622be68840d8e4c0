"""Cost of isolating video decoding + pose in a child process (transforms/isolate.py).

Reads the same videos with `QueryMotionReader(isolate_video=False)` (in process) and with
`isolate_video=True` (one long-lived child per reader), alternating per video, and reports the
per-video times, the child's start-up (first isolated call minus its steady cost), and whether
the motions are identical.

    python bench/video_isolation.py [--videos N] [--frames F] [--model-dir DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--videos", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60, help="sampled frames per video (VideoOptions.first_frames)")
    ap.add_argument("--model-dir", default=str(SHARED / "models"))
    a = ap.parse_args(argv)
    from mocap_retrieval.transforms.query_reader import QueryMotionReader
    from mocap_retrieval.transforms.video import VideoOptions

    vids = sorted((SHARED / "data" / "video" / "real").glob("*.mp4"))[: a.videos]
    if not vids:
        sys.exit("no videos in ../shared/data/video/real")
    opts = VideoOptions(first_frames=a.frames)
    inproc = QueryMotionReader(a.model_dir, opts, isolate_video=False)
    iso = QueryMotionReader(a.model_dir, opts, isolate_video=True)
    t = time.perf_counter()
    inproc.estimator  # model load, outside the per-video times (the child loads its own on its first call)
    print(f"in-process model load: {time.perf_counter() - t:.2f} s")
    rows = []
    try:
        for v in vids:
            data = v.read_bytes()
            t = time.perf_counter()
            m1 = inproc.read(data, v.name)
            t_in = time.perf_counter() - t
            t = time.perf_counter()
            m2 = iso.read(data, v.name)
            t_iso = time.perf_counter() - t
            same = np.array_equal(m1.positions, m2.positions, equal_nan=True)
            rows.append((v.name, m1.frame_count, t_in, t_iso, same))
            print(f"{v.name:45s} frames {m1.frame_count:4d}  in-process {t_in:6.2f} s  isolated {t_iso:6.2f} s  identical {same}",
                  flush=True)
    finally:
        iso.close()
    steady = rows[1:]
    if steady:
        over = [r[3] - r[2] for r in steady]
        print(f"first isolated call (child start + model load + video): {rows[0][3]:.2f} s vs {rows[0][2]:.2f} s in process")
        print(f"steady overhead per video (videos 2..{len(rows)}): median {np.median(over) * 1000:.0f} ms, "
              f"relative {np.median([r[3] / r[2] for r in steady]):.3f}x")
    print(f"children started: {iso.video_pool.started}, all identical: {all(r[4] for r in rows)}")


if __name__ == "__main__":
    main()
