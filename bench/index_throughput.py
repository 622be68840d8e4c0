"""Index throughput, all measured in one run on the same files:

1. parse + forward kinematics, clips/s: ours vs the peer library bvhio (BVH files);
2. signature alone (all three stored configurations), clips/s;
3. the whole index pipeline (DirectRunner, multi_processing) at 1 and 2 workers, clips/s.

    python bench/index_throughput.py [--shared ../shared] [--clips 200]
"""

from __future__ import annotations

import argparse
import glob
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _files(mocap: Path, n: int) -> list[str]:
    """A mix of formats, n files in all (BVH first, for the peer comparison)."""
    groups = [
        sorted(glob.glob(str(mocap / "cmu" / "*.bvh"))),
        sorted(glob.glob(str(mocap / "hdm05" / "*" / "*.amc"))),
        sorted(glob.glob(str(mocap / "utd_mhad" / "*.trc"))),
        sorted(glob.glob(str(mocap / "deepmimic" / "*.txt"))),
    ]
    out, i = [], 0
    while len(out) < n and any(groups):
        g = groups[i % len(groups)]
        if g:
            out.append(g.pop(0))
        i += 1
    return out


def bench_parse(files: list[str]) -> None:
    from mocap_retrieval.transforms import read_motion

    bvh = [f for f in files if f.endswith(".bvh")]
    t = time.perf_counter()
    for f in bvh:
        read_motion(f)
    ours = time.perf_counter() - t
    print(f"parse+FK  BVH files            n={len(bvh):4d}  ours   {len(bvh) / ours:8.1f} clips/s")
    try:
        import bvhio
        import numpy as np
    except ImportError:
        print("parse+FK  peer (bvhio) not installed: pip install '.[test]'")
        return
    t = time.perf_counter()
    for f in bvh:
        root = bvhio.readAsHierarchy(f)
        joints = root.layout()
        frames = len(root.Keyframes) if hasattr(root, "Keyframes") else 0
        for frame in range(frames):  # bvhio computes world positions frame by frame
            root.loadPose(frame)
            np.array([j.PositionWorld for j, _, _ in joints])
    peer = time.perf_counter() - t
    print(f"parse+FK  BVH files            n={len(bvh):4d}  bvhio  {len(bvh) / peer:8.1f} clips/s   (ours {peer / ours:.1f}x faster)")
    allf = time.perf_counter()
    for f in files:
        read_motion(f)
    allf = time.perf_counter() - allf
    print(f"parse+FK  all formats          n={len(files):4d}  ours   {len(files) / allf:8.1f} clips/s")


def bench_signature(files: list[str]) -> None:
    from mocap_retrieval.transforms import read_motion
    from mocap_retrieval.transforms.signature import compute_signatures

    motions = [read_motion(f) for f in files]
    t = time.perf_counter()
    for m in motions:
        compute_signatures(m)
    dt = time.perf_counter() - t
    frames = sum(m.frame_count for m in motions)
    print(f"signature paper+generic+canonical n={len(motions):4d}        {len(motions) / dt:8.1f} clips/s  ({dt / len(motions) * 1000:.1f} ms/clip, mean {frames / len(motions):.0f} frames)")


def bench_pipeline(files: list[str], workers: list[int]) -> None:
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.pipelines.index import IndexJob, run_index

    tmp = tempfile.mkdtemp(prefix="mocap-bench-")
    try:
        src = Path(tmp) / "in"
        src.mkdir()
        for i, f in enumerate(files):  # one flat folder (AMC needs its ASF beside it)
            sub = src / f"{i:04d}"
            sub.mkdir()
            os.symlink(f, sub / os.path.basename(f))
            if f.endswith(".amc"):
                for asf in glob.glob(os.path.join(os.path.dirname(f), "*.asf")):
                    os.symlink(asf, sub / os.path.basename(asf))
        results = {}
        for n in workers:
            opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={n}"])
            out = Path(tmp) / f"out{n}"
            t = time.perf_counter()
            summary = run_index(IndexJob(inputs=[str(src / "**")], output=str(out)), opts)
            dt = time.perf_counter() - t
            results[n] = dt
            print(f"pipeline  DirectRunner multi_processing workers={n}  {summary['signatures'] / dt:8.1f} clips/s  ({summary['signatures']} clips, {dt:.1f} s)")
        if 1 in results and 2 in results:
            print(f"pipeline  2-worker speed-up: {results[1] / results[2]:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(REPO.parent / "shared"))
    ap.add_argument("--clips", type=int, default=200)
    args = ap.parse_args()
    mocap = Path(args.shared) / "data" / "mocap"
    if not mocap.is_dir():
        print(f"no shared data at {mocap}", file=sys.stderr)
        return 1
    files = _files(mocap, args.clips)
    print(f"{len(files)} files from {mocap}; {os.cpu_count()} cores")
    bench_parse(files)
    bench_signature(files)
    bench_pipeline(files, [1, 2])
    return 0


if __name__ == "__main__":
    sys.exit(main())
