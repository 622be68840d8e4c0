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
--explore adds the variants tried and dropped (README, The learned metric), each on the shipped
noise pairs and rules: PCA x shrinkage, index-side expansion (each clip averaged with its nearest
clips), a per-source centring of the index before the fit, the nearly rigid pairs left out, and
mirror invariance (min over the query and its mirror; a mirror-augmented fit).

    python bench/video_metric_dev.py [--cache DIR] [--shared DIR] [--small 0,0.5,1] [--weights 0.3,1]
                                     [--fuse 0,0.5,1,2] [--expand 0,1,3,5,10,20] [--expand-small] [--explore]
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
        self.sources = np.array([clips[i].get("source") for i in have], dtype=object)
        self.complete = len(have) == len(clips)  # every clip embedded: rows of x are the index's rows
        self.sigs0 = sigs[have[0]]["canonical"]  # point names and pairs of the canonical layout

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


def explore(W, Wbd, shared, cache, noise, row):
    """The dropped variants (module doc), rendered bd and real half A as `row` prints them. Each
    ranks with the product's rules: small-person queries fuse in VIDEO_FUSION_WEIGHT x the
    calibrated default distance, the others are expanded by VIDEO_EXPANSION reference clips
    unless the variant replaces the expansion."""
    import itertools

    from _degrade import product_noise_pairs

    from mocap_retrieval.transforms.mirror import mirror_permutation
    from mocap_retrieval.transforms.metric import (N_STATS, VIDEO_EXPANSION, VIDEO_FUSION_WEIGHT, FEATURE_TRANSFORMS,
                                                   Metric, MetricScorer, calibration_factor, feature_matrix, fit_metric)
    from mocap_retrieval.transforms.retrieval import clip_distances
    from mocap_retrieval.transforms.signature import _CANONICAL_SEGMENTS, _RIGID_PAIRS

    ss = FEATURE_TRANSFORMS["ssqrt"]
    assert W.complete and Wbd.complete, "the variants need every index clip embedded"
    for D in (W, Wbd):
        D.pairs, _ = product_noise_pairs(shared, D.rels, D.x, cache, noise)
        m = fit_metric(D.x, D.y, noise=D.pairs, noise_weight=noise.weight)
        D.factor = calibration_factor(m, D.index, "default")["factor"]

    def ranker(D, m, index_x=None, query_x=None, index_emb=None, expand=VIDEO_EXPANSION, mirror=None):
        """index_x / query_x: the features the metric embeds (default: the raw rows)."""
        e_idx = index_emb if index_emb is not None else m.embed_matrix(D.x if index_x is None else index_x(D.x))

        def dist(s, small):
            q = feature_matrix([s["canonical"]])
            qs = [q] + ([mirror(q)] if mirror is not None else [])
            ds = []
            for x in qs:
                e = m.embed_matrix(x if query_x is None else query_x(x))[0]
                e = m.expand(e, 0 if small else expand)
                ds.append(Metric.distances(e, e_idx))
            d = np.min(ds, axis=0)
            if small:
                d = d + VIDEO_FUSION_WEIGHT * D.factor * clip_distances(s, D.index, "default")
            return d
        return dist

    def fitted(D, **kw):
        return fit_metric(D.x, D.y, noise=D.pairs, noise_weight=noise.weight, **kw)

    for pca, shr in itertools.product((100, 200, 400, 800), (0.03, 0.1, 0.3)):
        ms = {id(D): fitted(D, pca_dims=pca, shrinkage=shr) for D in (W, Wbd)}
        for D in (W, Wbd):
            ms[id(D)].info["calibration"] = calibration_factor(ms[id(D)], D.index, "default")
        sc = {i: MetricScorer(m, D.index, "default") for D in (W, Wbd) for i, m in [(id(D), ms[id(D)])]}
        rule = lambda c: (lambda s, small: c.distances(s, fuse=VIDEO_FUSION_WEIGHT if small else 0.0,  # noqa: E731
                                                       expand=0 if small else VIDEO_EXPANSION))
        row(f"explore: PCA {pca}, shrinkage {shr:g}", rule(sc[id(W)]), rule(sc[id(Wbd)]))

    def dba(e, k):  # each clip's embedding averaged with its k nearest clips', renormalised
        e = e.astype(np.float64)
        nn = np.argsort(-(e @ e.T), axis=1, kind="stable")[:, :k + 1]
        y = e[nn].sum(axis=1)
        return y / np.linalg.norm(y, axis=1, keepdims=True)

    for k in (1, 3, 5):
        f = {id(D): (lambda D, m: ranker(D, m, index_emb=dba(m.embed_matrix(D.x), k), expand=0))(D, fitted(D))
             for D in (W, Wbd)}
        row(f"explore: index-side expansion {k}, no query expansion", f[id(W)], f[id(Wbd)])

    def centred(D):  # each source's mean (signed-sqrt features) moved onto the archive's mean
        xt = ss(D.x)
        off = np.zeros_like(xt)
        for src in set(D.sources.tolist()):
            sel = D.sources == src
            off[sel] = xt[sel].mean(axis=0) - xt.mean(axis=0)
        m = fit_metric(xt - off, D.y, transform="none", noise=tuple(ss(a) for a in D.pairs), noise_weight=noise.weight)
        return ranker(D, m, index_emb=m.embed_matrix(xt - off), query_x=ss)

    row("explore: per-source centring of the index", centred(W), centred(Wbd))

    names = list(W.sigs0.point_names)
    rigid = {frozenset((names[a], names[b])) for a, b in _RIGID_PAIRS}
    for label, pset in (("17 nearly rigid pairs", rigid),
                        ("6 girdle pairs", {frozenset((names[a], names[b])) for a, b in _RIGID_PAIRS[len(_CANONICAL_SEGMENTS):]})):
        cols = np.repeat([frozenset((names[a], names[b])) in pset for a, b in W.sigs0.pairs], N_STATS)

        def masked(a, cols=cols):
            a = a.copy()
            a[:, cols] = 0.0
            return a

        f = {}
        for D in (W, Wbd):
            m = fit_metric(masked(D.x), D.y, noise=tuple(masked(a) for a in D.pairs), noise_weight=noise.weight)
            f[id(D)] = ranker(D, m)  # the mask's columns have zero projection rows: raw rows embed alike
        row(f"explore: {label} left out", f[id(W)], f[id(Wbd)])

    perm = mirror_permutation(W.sigs0)

    def mirror(x):
        return x.reshape(x.shape[0], len(perm), -1)[:, perm].reshape(x.shape)

    f = {id(D): ranker(D, fitted(D), mirror=mirror) for D in (W, Wbd)}
    row("explore: min over the query and its mirror", f[id(W)], f[id(Wbd)])
    f = {}
    for D in (W, Wbd):
        c, d = D.pairs
        m = fit_metric(np.concatenate([D.x, mirror(D.x)]), np.concatenate([D.y, D.y]),
                       noise=(np.concatenate([c, mirror(c)]), np.concatenate([d, mirror(d)])), noise_weight=noise.weight)
        f[id(D)] = ranker(D, m)
    row("explore: mirror-augmented fit", f[id(W)], f[id(Wbd)])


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
    ap.add_argument("--explore", action="store_true", help="also the variants tried and dropped (module doc)")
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
    if args.explore:
        explore(W, Wbd, shared, cache, ship, row)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
