"""Video pose output of this checkout against another git revision's, on the real videos.

The other revision's tree is extracted (``git archive``) into a temporary directory and imported
as ``mocap_retrieval`` in a child process (PYTHONPATH first, ahead of the editable install); both
sides run `VideoPoseEstimator.poses_from_video` with the same options on every video of
``shared/data/video/real/manifest.csv`` (``--labelled``: and of ``real_labelled/manifest.csv``)
and the per-frame image / world landmarks, presence and validity are compared: speed work must
leave them bit for bit as they were.

    python bench/video_identity.py [--ref main] [--target-fps 0] [--videos a.mp4,b.avi] [--labelled]

``--options-vs k=v,...`` compares instead, within this checkout, the shipped VideoOptions with
those overrides (e.g. ``single_person=false``), at the product's sampling (30 fps), through the
bench pose cache (--cache), on the same videos and (``--rendered``) the rendered ones:

    python bench/video_identity.py --options-vs single_person=false --labelled --rendered
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
FIELDS = ("image", "world", "presence", "valid")


def dump(videos, target_fps: float, out: str) -> None:
    """Child side (and this side): poses of each video into one .npz."""
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    est = VideoPoseEstimator(options=VideoOptions(target_fps=target_fps))
    arrays = {}
    for k, v in enumerate(videos):
        vp = est.poses_from_video(v)
        for f in FIELDS:
            arrays[f"{k}_{f}"] = getattr(vp, f)
    np.savez(out, **arrays)


def options_vs(videos, spec: str, cache) -> int:
    """The shipped VideoOptions against `spec`'s overrides ('k=v,k=v'), video by video."""
    from dataclasses import fields

    from _common import cache_dir, cached_video_poses
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    types = {f.name: type(getattr(VideoOptions(), f.name)) for f in fields(VideoOptions)}
    kw = {}
    for item in filter(None, spec.split(",")):
        k, _, v = item.partition("=")
        if k not in types:
            sys.exit(f"--options-vs: {k!r} is not a VideoOptions field")
        kw[k] = (v.lower() in ("1", "true", "yes")) if types[k] is bool else types[k](v)
    cache = cache_dir(cache)
    shipped = VideoPoseEstimator()
    other = VideoPoseEstimator(model=shipped.model, options=VideoOptions(**kw))
    changed = []
    for v in videos:
        a, _ = cached_video_poses(shipped, v, cache)
        b, _ = cached_video_poses(other, v, cache)
        if not all(np.array_equal(getattr(a, f), getattr(b, f), equal_nan=True) for f in FIELDS):
            changed.append(f"{Path(v).name} (valid frames {int(a.valid.sum())} shipped / {int(b.valid.sum())} {spec})")
    print(f"poses, shipped options vs {spec}: {len(videos)} videos, {len(changed)} different" +
          "".join(f"\n  {c}" for c in changed))
    return 0


def main(argv=None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from _common import default_shared

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--ref", default="main", help="the git revision to compare with (default main)")
    ap.add_argument("--target-fps", type=float, default=0.0, help="sampling (0: every source frame; 30: the product's)")
    ap.add_argument("--videos", default=None, help="comma-separated manifest paths (default: all)")
    ap.add_argument("--labelled", action="store_true", help="also the videos of real_labelled/ (KTH, HMDB)")
    ap.add_argument("--options-vs", default=None, help="VideoOptions overrides compared with the shipped options")
    ap.add_argument("--rendered", action="store_true", help="with --options-vs: also data/video/rendered/*.mp4")
    ap.add_argument("--cache", default=None, help="with --options-vs: the bench pose cache")
    args = ap.parse_args(argv)
    real = Path(args.shared) / "data/video"
    rows = []
    for sub in ("real",) + (("real_labelled",) if args.labelled else ()):
        with open(real / sub / "manifest.csv", newline="") as f:
            rows += [f"{sub}/{r['path']}" if sub != "real" else r["path"] for r in csv.DictReader(f)]
    if args.videos:
        want = {v.strip() for v in args.videos.split(",")}
        rows = [r for r in rows if r in want]
    videos = [str(real / (r if r.startswith("real_labelled/") else f"real/{r}")) for r in rows]
    if args.options_vs:
        if args.rendered:
            videos += [str(p) for p in sorted((real / "rendered").glob("*.mp4"))]
        return options_vs(videos, args.options_vs, args.cache)
    with tempfile.TemporaryDirectory(prefix="mocap-video-identity-") as tmp:
        tree = Path(tmp) / "pkg" / "mocap_retrieval"
        tree.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", args.ref], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        # the extracted tree has no ../shared beside it: both sides get the model dir explicitly
        env = dict(os.environ, PYTHONPATH=str(tree.parent), MOCAP_RETRIEVAL_MODEL_DIR=str(Path(args.shared) / "models"))
        os.environ["MOCAP_RETRIEVAL_MODEL_DIR"] = env["MOCAP_RETRIEVAL_MODEL_DIR"]
        code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parent)!r}); import video_identity as m; "
                f"import mocap_retrieval.transforms as t; assert t.__file__.startswith({str(tree)!r}), t.__file__; "
                f"m.dump({videos!r}, {args.target_fps!r}, {str(Path(tmp) / 'ref.npz')!r})")  # fmt: skip
        subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=tmp)
        dump(videos, args.target_fps, str(Path(tmp) / "here.npz"))
        ref, here = np.load(Path(tmp) / "ref.npz"), np.load(Path(tmp) / "here.npz")
        same_all = True
        print(f"poses of this checkout vs {args.ref} (target_fps {args.target_fps:g}):")
        for k, name in enumerate(rows):
            same = all(np.array_equal(ref[f"{k}_{f}"], here[f"{k}_{f}"], equal_nan=True) for f in FIELDS)
            same_all &= same
            a, b = ref[f"{k}_image"], here[f"{k}_image"]
            diff = float(np.nanmax(np.abs(a - b))) if a.shape == b.shape and np.isfinite(a - b).any() else float("nan")
            print(f"  {name:<42} {len(here[f'{k}_valid']):>4} frames: {'identical' if same else f'DIFFERENT (max {diff:.3g} px)'}")
        print(f"all identical: {same_all}")
    return 0 if same_all else 1


if __name__ == "__main__":
    sys.exit(main())
