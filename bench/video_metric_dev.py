"""The development grid behind the shipped video choices of the learned metric (issue 11).

Reads development data only: the rendered videos of actor bd (fold bd of video_quality.py)
against the whole shared index minus bd's clips, and the real videos of half A of
real_video_quality.py against the whole index. For each variant the metric is fitted as
`index --metric auto` does on that index (transforms/metric.fit_metric with the product's noise
pairs, metric.degraded_noise_pairs, views of transforms/degrade.py) and the queries are ranked
by the product's MetricScorer, with the small-person video rule (`fuse`) as the query job
applies it (videos whose depth the video path smoothed). Printed per variant: rendered fold bd
macro MAP vs the whole index, real half A hit@5 and macro MAP (transforms/metrics.py).

Variants: the share of small-person views (NoiseOptions.small_person) x the noise weight x
the fusion weight (metric.VIDEO_FUSION_WEIGHT) x the query expansion of the other video queries
(metric.VIDEO_EXPANSION; --expand-small also expands the small-person ones, on top of fusion).

    python bench/video_metric_dev.py [--cache DIR] [--shared DIR] [--small 0,0.5,1] [--weights 0.3,1]
                                     [--fuse 0,0.5,1,2] [--expand 0,1,3,5,10,20] [--expand-small]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared  # noqa: E402


class DevIndex:
    """Clips (dicts with rel, label, sigs) -> normalised RetrievalIndex and the canonical rows."""

    def __init__(self, clips):
        from mocap_retrieval.transforms.metric import feature_matrix
        from mocap_retrieval.transforms.normalization import fit_normalization
        from mocap_retrieval.transforms.retrieval import RetrievalIndex
        from mocap_retrieval.transforms.signature import Signature

        sigs = [{k: v for k, v in c["sigs"].items() if isinstance(v, Signature)} for c in clips]
        self.labels = np.array([c["label"] for c in clips], dtype=object)
        i0 = RetrievalIndex.from_signatures(sigs)
        self.index = RetrievalIndex(i0.n, i0.packed, i0.members, fit_normalization(i0, ("paper", "default")))
        have = [i for i, s in enumerate(sigs) if "canonical" in s]
        self.x = feature_matrix([sigs[i]["canonical"] for i in have])
        self.y = self.labels[have]
        self.rels = [clips[i]["rel"] for i in have]

    def scorer(self, shared, cache, noise):
        from _degrade import product_noise_pairs

        from mocap_retrieval.transforms.metric import MetricScorer, calibration_factor, fit_metric

        kw = {}
        if noise is not None:
            pairs, _ = product_noise_pairs(shared, self.rels, self.x, cache, noise)
            kw = dict(noise=pairs, noise_weight=noise.weight)
        m = fit_metric(self.x, self.y, **kw)
        m.info["calibration"] = calibration_factor(m, self.index, "default")
        return MetricScorer(m, self.index, "default")


def score(idx, queries, dist):
    """queries: (signatures or None, label, depth_smoothed) -> (APs, hits@5, labels)."""
    from mocap_retrieval.transforms.metrics import average_precision

    aps, hits = [], []
    for s, lab, small in queries:
        if not s:
            aps.append(0.0)
            hits.append(False)
            continue
        d = dist(s, small)
        order = np.lexsort((np.arange(d.size), np.where(np.isfinite(d), d, np.inf)))
        rel = idx.labels[order] == lab
        aps.append(average_precision(rel, int((idx.labels == lab).sum())) or 0.0)
        hits.append(bool(rel[:5].any()))
    return aps, hits, [q[1] for q in queries]


def main(argv=None) -> int:
    import real_video_quality as rq
    import video_quality as vq

    from mocap_retrieval.transforms.degrade import NoiseOptions
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE
    from mocap_retrieval.transforms.metrics import macro_map
    from mocap_retrieval.transforms.retrieval import clip_distances
    from mocap_retrieval.transforms.signature import Signature
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None)
    ap.add_argument("--small", default="0,0.5,1", help="NoiseOptions.small_person values")
    ap.add_argument("--weights", default="0.3,1", help="noise weights")
    ap.add_argument("--fuse", default="0,0.5,1,2", help="fusion weights of the small-person video rule")
    ap.add_argument("--expand", default="0,10", help="query expansion k of the other video queries")
    ap.add_argument("--expand-small", action="store_true", help="expand the small-person video queries too")
    args = ap.parse_args(argv)
    shared, cache = Path(args.shared), cache_dir(args.cache)
    t0 = time.perf_counter()
    whole = vq.load_whole_index(shared, cache)
    vq.QUERY_ACTORS[:] = ["bd"]
    videos = vq.load_videos(shared, cache, vq.VIEWS, None)
    rendered = [({k: v for k, v in x["sigs"].items() if isinstance(v, Signature)}, x["label"], x["depth_smoothed"])
                for x in videos if x["actor"] == "bd"]
    est = VideoPoseEstimator(options=VideoOptions())
    real = []
    for q in rq.real_queries(shared, {c["label"] for c in whole})[0]:
        if q["half"] == "A":
            s, _, _ = rq.video_signatures(est, q["path"], cache)
            real.append((s, q["label"], bool(getattr(s, "depth_smoothed", False))))
    W = DevIndex(whole)
    Wbd = DevIndex([c for c in whole if c["performer"] != "hdm05_bd"])
    print(f"development data: {len(rendered)} rendered videos of bd ({sum(q[2] for q in rendered)} small-person) vs "
          f"{Wbd.index.n} clips; {len(real)} real videos of half A ({sum(q[2] for q in real)} small-person) vs "
          f"{W.index.n} clips ({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| variant | rendered bd vs whole, macro MAP | real half A hit@5 | real half A macro MAP |")
    print("|---|---|---|---|")

    def row(name, fw, fb):
        a, h, lab = score(W, real, fw)
        b, _, blab = score(Wbd, rendered, fb)
        print(f"| {name} | {macro_map(b, blab)[0]:.3f} | {sum(h)}/{len(h)} | {macro_map(a, lab)[0]:.3f} |", flush=True)

    def rule(sc, w, x):
        return lambda s, small: sc.distances(s, fuse=w if small else 0.0, expand=x if args.expand_small or not small else 0)

    row("default configuration", lambda s, _: clip_distances(s, W.index, "default"),
        lambda s, _: clip_distances(s, Wbd.index, "default"))
    fuse = [float(v) for v in args.fuse.split(",") if v.strip()]
    expand = [int(v) for v in args.expand.split(",") if v.strip()]
    ship = DEFAULT_NOISE or NoiseOptions()
    for sp in (float(v) for v in args.small.split(",") if v.strip()):
        for w in (float(v) for v in args.weights.split(",") if v.strip()):
            n = NoiseOptions(**{**ship.__dict__, "small_person": sp, "weight": w})
            sw, sb = W.scorer(shared, cache, n), Wbd.scorer(shared, cache, n)
            for f in fuse:
                for x in expand:
                    row(f"small_person {sp:g}, weight {w:g}, fuse {f:g}, expand {x}"
                        + (" (small too)" if args.expand_small and x else ""), rule(sw, f, x), rule(sb, f, x))
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
