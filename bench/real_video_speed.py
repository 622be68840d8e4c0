"""Locomotion speed (issue 11): measured per clip, and whether a speed term would help the ranking.

The signature root-centres every frame, so how fast a body travels reaches no signature; KTH
jog and walk then differ only by a knee flexion BlazePose reconstructs small at 58-78 px. This
bench measures the travel speed in body heights per second (transforms/locomotion.py) of

1. every labelled clip of the shared index (from its Motion: floor-plane centre track / height),
   summarised per (class, source);
2. the real labelled videos of bench/real_video_quality.py (their image-space hip track, only
   where the camera is still: transforms/video/camera.py), per clip with the camera's verdict;
3. with --rendered, the rendered HDM05 videos of travelling classes (jog, sneak, jump) beside
   the speed of the MoCap clip each was rendered from (their camera translates with the pelvis
   over a static backdrop: see ../shared/tools/render_mocap_video.py); for 2. and 3. also an
   exploratory camera cue (`stance_foot_speed`, not in the product);

and then ranks the real development half A (never half B: nothing is chosen on it) with a term
added to the distances of a query whose speed is known, against the clips whose speed is known:

    D' = D + w x (1 + fuse) x |log(s_q + e) - log(s_c + e)|

(fuse: the small-person rule's weight for a query the product fuses, else 0, so that the term is
on the fused distance's scale), for the default configuration and the shipped ranking (learned
metric + noise term + small-person rule + query expansion), over a grid of w and e: hit@5 and
macro MAP of half A (transforms/metrics.py), and the rank of the first right clip of its jog and
walk queries. w = 0 is the ranking of bench/real_video_quality.py.

    nice -n 10 python bench/real_video_speed.py --cache /tmp/quality-cache [--rendered]
        [--weights 0,0.25,0.5,1,2] [--eps 0.1,0.3,1]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, cached_video_poses, default_shared  # noqa: E402


def index_speeds(shared: Path, cache: Path, rows) -> np.ndarray:
    from _clips import cached_motion

    from mocap_retrieval.transforms.locomotion import motion_speed

    out = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        try:
            s = motion_speed(cached_motion(shared, r["path"], cache))
        except Exception:  # noqa: BLE001 - an unreadable clip has no speed (the index has an error row for it)
            s = None
        if s is not None:
            out[i] = s
    return out


def video_speed_of(est, path, cache):
    """(speed or None, why, CameraMotion) of one video through the pose cache and one decode."""
    from mocap_retrieval.transforms.video import VideoStream
    from mocap_retrieval.transforms.video.camera import video_speed

    vp, _ = cached_video_poses(est, path, cache)
    frames = [f for _, f in VideoStream(path, target_fps=est.options.target_fps, limits=est.limits)]
    if len(frames) != len(vp.valid):  # the poses' sampling grid is the stream's
        frames = (frames + [None] * len(vp.valid))[:len(vp.valid)]
    return video_speed(vp.image, vp.valid, vp.fps, frames)


def stance_foot_speed(vp) -> float:
    """Exploratory camera cue, not in the product: the 20th percentile over frames of the slower
    foot's image speed (mean of ankle, heel and toe; 0.1 s windows), body heights per second. A
    planted foot is still in the image of a still camera, and moves with a following one."""
    from mocap_retrieval.transforms.locomotion import person_height

    img = np.asarray(vp.image, np.float64)[..., :2]
    h = person_height(vp.image, vp.valid)
    feet = np.stack([img[:, [27, 29, 31]].mean(axis=1), img[:, [28, 30, 32]].mean(axis=1)], axis=1)
    feet[~np.asarray(vp.valid, bool)] = np.nan
    w = max(1, int(round(0.1 * vp.fps)))
    v = np.linalg.norm(feet[w:] - feet[:-w], axis=2) / (w / vp.fps) / max(h, 1e-9)
    ok = np.isfinite(v).all(axis=1)
    return float(np.percentile(v[ok].min(axis=1), 20)) if ok.any() and h > 0 else float("nan")


def _fmt(s) -> str:
    return "unknown" if s is None or not np.isfinite(s) else f"{s:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None)
    ap.add_argument("--rendered", action="store_true", help="also the rendered videos of jog / sneak / jump")
    ap.add_argument("--weights", default="0,0.25,0.5,0.75,1,1.5,2", help="w grid (comma-separated)")
    ap.add_argument("--eps", default="0.1,0.3,0.5,1", help="e grid (body heights per second)")
    args = ap.parse_args(argv)
    shared, cache = Path(args.shared), cache_dir(args.cache)
    if not (shared / "data/mocap/manifest.csv").exists():
        sys.exit(f"no shared data at {shared}: pass --shared DIR")
    t0 = time.perf_counter()
    import real_video_quality as rvq
    from _clips import read_manifest

    from mocap_retrieval.transforms.metric import DEFAULT_NOISE, VIDEO_FUSION_WEIGHT
    from mocap_retrieval.transforms.metrics import average_precision, macro_map
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    rows = read_manifest(shared)
    cs = index_speeds(shared, cache, rows)
    print(f"1. index clips: speed (body heights per second) per class and source, 10th / 50th / 90th percentile "
          f"({np.isfinite(cs).sum()} of {len(rows)} known)")
    by = defaultdict(list)
    for r, s in zip(rows, cs):
        by[(r["label"], r["source"])].append(s)
    print("| class | source | clips | p10 | p50 | p90 |\n|---|---|---|---|---|---|")
    for (lab, src), v in sorted(by.items()):
        v = np.asarray(v)
        k = v[np.isfinite(v)]
        p = np.percentile(k, [10, 50, 90]) if k.size else [np.nan] * 3
        print(f"| {lab} | {src} | {v.size} | " + " | ".join(_fmt(x) for x in p) + " |")

    est = VideoPoseEstimator(options=VideoOptions())
    classes = set(r["label"] for r in rows)
    queries, _ = rvq.real_queries(shared, classes)
    print("\n2. real labelled videos: camera verdict (background shift, body heights/s) and speed")
    print("| half | class | video | camera | speed | why unknown | stance foot |\n|---|---|---|---|---|---|---|")
    vs = {}
    for q in queries:
        s, why, cam = video_speed_of(est, q["path"], cache)
        vs[q["name"]] = s
        vp, _ = cached_video_poses(est, q["path"], cache)
        print(f"| {q['half']} | {q['label']} | {q['name']} | {cam.verdict} ({_fmt(cam.speed)}, {cam.pairs} pairs) | "
              f"{_fmt(s)} | {why} | {_fmt(stance_foot_speed(vp))} |")

    if args.rendered:
        import csv

        root = shared / "data/video/rendered"
        row_of = {r["path"]: i for i, r in enumerate(rows)}
        print("\n3. rendered videos of travelling classes: camera verdict, speed of the video's image track "
              "(without the camera check) and of the MoCap clip it was rendered from")
        print("| video | camera | image track | MoCap clip | stance foot |\n|---|---|---|---|---|")
        from mocap_retrieval.transforms.locomotion import image_track_speed

        with open(root / "manifest.csv", newline="") as f:
            rendered = [r for r in csv.DictReader(f) if r["label"] in ("jog", "sneak", "jump")]
        for r in sorted(rendered, key=lambda r: r["path"]):
            p = str(root / r["path"])
            _, _, cam = video_speed_of(est, p, cache)
            vp, _ = cached_video_poses(est, p, cache)
            raw, _ = image_track_speed(vp.image, vp.valid, vp.fps)
            src = r["source_clip"].replace("../../mocap/", "")
            mocap = cs[row_of[src]] if src in row_of else np.nan
            print(f"| {r['path']} | {cam.verdict} ({_fmt(cam.speed)}) | {_fmt(raw)} | {_fmt(mocap)} | "
                  f"{_fmt(stance_foot_speed(vp))} |")

    print("\n4. the speed term on the real development half A (half B is not ranked here: nothing is chosen on it)")
    rvq.FUSE[0] = VIDEO_FUSION_WEIGHT
    index = rvq.WholeIndex(shared, cache, noise={"shipped": DEFAULT_NOISE})
    if index.index.n != len(rows):
        sys.exit("index rows differ from the manifest's labelled rows")
    half = [q for q in queries if q["half"] == "A"]
    sigs = {q["name"]: rvq.video_signatures(est, q["path"], cache)[0] for q in half}
    base = {}
    for c in ("default", "shipped"):
        for q in half:
            s = sigs[q["name"]]
            try:
                base[(c, q["name"])] = None if s is None else index.distances(s, c)
            except ValueError:
                base[(c, q["name"])] = None
    known = np.isfinite(cs)
    print(f"queries of half A with a known speed: {sum(vs[q['name']] is not None for q in half)} of {len(half)}")
    print("| ranking | e | w | hit@5 | macro MAP | first right clip: jog / walk queries |\n|---|---|---|---|---|---|")
    for c in ("default", "shipped"):
        for eps in [float(x) for x in args.eps.split(",")]:
            for w in [float(x) for x in args.weights.split(",")]:
                aps, labs, hits, firsts = [], [], 0, []
                for q in half:
                    d = base[(c, q["name"])]
                    labs.append(q["label"])
                    if d is None:
                        aps.append(0.0)
                        continue
                    d = d.copy()
                    sq = vs[q["name"]]
                    if sq is not None and w > 0:
                        small = c == "shipped" and getattr(sigs[q["name"]], "depth_smoothed", False)
                        d[known] += w * (1.0 + (VIDEO_FUSION_WEIGHT if small else 0.0)) * \
                            np.abs(np.log(sq + eps) - np.log(cs[known] + eps))
                    order = np.lexsort((np.arange(d.size), np.where(np.isfinite(d), d, np.inf)))
                    rel = index.labels[order] == q["label"]
                    hits += bool(rel[:5].any())
                    aps.append(average_precision(rel, int((index.labels == q["label"]).sum())) or 0.0)
                    if q["label"] in ("jog", "walk"):
                        firsts.append(f"{q['label']} {int(np.flatnonzero(rel)[0]) + 1}")
                mmap = macro_map(aps, labs)[0]
                print(f"| {c} | {eps:g} | {w:g} | {hits}/{len(half)} | {mmap:.3f} | {', '.join(firsts)} |", flush=True)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
