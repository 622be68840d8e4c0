"""Real-video retrieval quality against the whole shared index (issue 11, item 4).

Queries: the labelled real videos of ``shared/data/video/real_labelled`` (KTH person01 punch /
wave / clap / walk / jog at 160x120 greyscale, one HMDB51 jump) and the labelled clips of
``shared/data/video/real`` whose class the index has (squat, dance, walk); the other real clips
(basketball_dunk, drink_water, tai_chi, clean_and_jerk) have no class in the index and are
listed, not scored. Index: every labelled clip of ``shared/data/mocap/manifest.csv`` (the mixed
archive a user has), with its normalization and the learned metric fitted on that index (the
videos are never in it, so nothing is nested here).

Halves: the queries of each class, sorted by path, alternate between the development half (A)
and the report half (B); a class with one clip is in A. Choices about the video path are to be
made on A only; B is what to report (both are printed, and the total).

Per query: hit@5 (a clip of the query's class among the top 5) and AP over the complete ranking
(transforms/metrics.py); per class and overall (hit@5 share; macro MAP over classes). A video
the product rejects (no person, too short: VideoOptions.min_valid_s, 0.5 s, or the 50 % rule) counts
as a miss with AP 0, and is listed. ``--min-valid-s S`` evaluates the video path with another
minimum (a diagnosis of that choice; the shipped value is VideoOptions().min_valid_s).

    python bench/real_video_quality.py [--cache DIR] [--shared DIR] [--min-valid-s S] [--json FILE] [--noise]
        [--variants ...] [--option-variants ...] [--track-back-frames N] [--edge-inside-ratio R]
        [--mirror-below-px PX]

BlazePose outputs are cached per video under --cache (default ~/.cache/mocap-retrieval/bench).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, cached_video_poses, default_shared  # noqa: E402

from mocap_retrieval.schemas.signatures import config_names  # noqa: E402

SIG_CONFIGS = config_names()  # every registered signature configuration (schemas/signatures.py)
CONFIGS = ["paper", "default", "learned"]
FUSE = [0.0]  # --fuse (default metric.VIDEO_FUSION_WEIGHT): the product's small-person video rule


def real_queries(shared: Path, index_classes) -> tuple[list[dict], list[dict]]:
    """(scored queries, unscored ones) as dicts path, label, dataset, half."""
    rows = []
    for sub in ("real_labelled", "real"):
        root = shared / "data/video" / sub
        with open(root / "manifest.csv", newline="") as f:
            for r in csv.DictReader(f):
                if r.get("label"):
                    rows.append(dict(path=str(root / r["path"]), name=r["path"], label=r["label"],
                                     dataset=r.get("dataset") or r.get("source", "").split(":")[0]))
    scored = [r for r in rows if r["label"] in index_classes]
    unscored = [r for r in rows if r["label"] not in index_classes]
    by = defaultdict(list)
    for r in sorted(scored, key=lambda r: r["name"]):
        by[r["label"]].append(r)
    for lab, rs in by.items():
        for i, r in enumerate(rs):
            r["half"] = "A" if i % 2 == 0 else "B"
    return sorted(scored, key=lambda r: r["name"]), unscored


class WholeIndex:
    def __init__(self, shared: Path, cache: Path, noise=None):
        """noise: {column name: degrade.NoiseOptions} metrics with the index job's noise term."""
        from _clips import cached_signatures, read_manifest

        from mocap_retrieval.transforms.normalization import fit_normalization
        from mocap_retrieval.transforms.retrieval import RetrievalIndex
        from mocap_retrieval.transforms.metric import MetricScorer, calibration_factor, feature_matrix, fit_metric
        from mocap_retrieval.transforms.signature import Signature

        rows = read_manifest(shared)
        per = {c: cached_signatures(shared, rows, cache, c) for c in SIG_CONFIGS}
        sigs = [{c: per[c][i] for c in SIG_CONFIGS if isinstance(per[c][i], Signature)} for i in range(len(rows))]
        self.labels = np.array([r["label"] for r in rows], dtype=object)
        self.sources = np.array([r["source"] for r in rows], dtype=object)
        index = RetrievalIndex.from_signatures(sigs)
        self.index = RetrievalIndex(index.n, index.packed, index.members, fit_normalization(index, ("paper", "default")))
        have = [i for i, s in enumerate(sigs) if "canonical" in s]
        self.metric = fit_metric(feature_matrix([sigs[i]["canonical"] for i in have]), self.labels[have])
        self.metric.info["calibration"] = calibration_factor(self.metric, self.index, "default")
        self.scorers = {"learned": MetricScorer(self.metric, self.index, "default")}
        if noise:
            from _degrade import product_noise_pairs

            x = feature_matrix([sigs[i]["canonical"] for i in have])
            for name, opts in noise.items():
                pairs, _ = product_noise_pairs(shared, [rows[i]["path"] for i in have], x, cache, opts)
                m = fit_metric(x, self.labels[have], noise=pairs, noise_weight=opts.weight)
                m.info["calibration"] = calibration_factor(m, self.index, "default")
                self.scorers[name] = MetricScorer(m, self.index, "default")

    def distances(self, q, config):
        from mocap_retrieval.transforms.retrieval import clip_distances

        if config in self.scorers:  # a small-person video fuses in the default distance, as the query path does
            from mocap_retrieval.transforms.metric import VIDEO_EXPANSION  # the product's rule for the other videos

            small = getattr(q, "depth_smoothed", False)
            return self.scorers[config].distances(q, fuse=FUSE[0] if small else 0.0, expand=0 if small else VIDEO_EXPANSION)
        return clip_distances(q, self.index, config)


class _VideoSigs(dict):
    """A query's signatures and whether the video path smoothed its depth (query.depth_smoothed)."""

    depth_smoothed = False


def video_signatures(est, path, cache):
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.signature import Signature, compute_signatures

    vp, _ = cached_video_poses(est, path, cache)
    try:
        m = est.motion_from_poses(vp)
    except MotionError as exc:
        return None, f"{exc.kind}: {exc.message}", vp
    from mocap_retrieval.transforms.query import depth_smoothed

    s = _VideoSigs({c: v for c, v in compute_signatures(m, SIG_CONFIGS).items() if isinstance(v, Signature)})
    s.depth_smoothed = depth_smoothed({"format": m.format, "reader_notes": m.notes})
    return s, None, vp


def score(index: WholeIndex, queries, sigs, config):
    from mocap_retrieval.transforms.metrics import average_precision

    out = []
    for q in queries:
        s = sigs[q["name"]]
        if s is None:
            out.append(dict(q, ap=0.0, hit5=False, top5=[], rejected=True))
            continue
        try:
            d = index.distances(s, config)
        except ValueError:
            out.append(dict(q, ap=0.0, hit5=False, top5=[], rejected=True))
            continue
        order = np.lexsort((np.arange(d.size), np.where(np.isfinite(d), d, np.inf)))
        rel = index.labels[order] == q["label"]
        ap = average_precision(rel, int((index.labels == q["label"]).sum())) or 0.0
        out.append(dict(q, ap=ap, hit5=bool(rel[:5].any()), top5=list(index.labels[order[:5]]), rejected=False))
    return out


def summary(rows):
    by = defaultdict(list)
    for r in rows:
        by[r["label"]].append(r)
    from mocap_retrieval.transforms.metrics import macro_map

    mmap, class_map = macro_map([r["ap"] for r in rows], [r["label"] for r in rows])
    per = {lab: (sum(r["hit5"] for r in rs), len(rs), class_map[lab]) for lab, rs in sorted(by.items())}
    hits = sum(r["hit5"] for r in rows)
    return dict(hit5=hits, n=len(rows), hit5_share=hits / max(len(rows), 1), macro_map=mmap, per_class=per)


def compare_variants(index, queries, est, cache, variants, title):
    """Side by side: hit@5 and macro MAP per half for each (label, VideoOptions overrides, model
    variant) of `variants`."""
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    print(f"\nVideo-path variants ({title}), hit@5 (share) | macro MAP:")
    print("| variant | half | " + " | ".join(CONFIGS) + " | rejected |")
    print("|---|---|" + "---|" * len(CONFIGS) + "---|")
    models = {None: est}
    for label, kw, model in variants:
        o = VideoOptions(**kw)
        if model not in models:
            models[model] = VideoPoseEstimator(variant=model, options=o)
        base = models[model]
        e = VideoPoseEstimator(model=base.model, options=o, lifter=est.lifter if o.skeleton != "world" else None)
        sigs = {q["name"]: video_signatures(e, q["path"], cache)[0] for q in queries}
        res = {c: score(index, queries, sigs, c) for c in CONFIGS}
        n_rej = sum(s is None for s in sigs.values())
        for name, sel in (("A", "A"), ("B", "B"), ("all", None)):
            cells = []
            for c in CONFIGS:
                s = summary([r for r in res[c] if sel is None or r["half"] == sel])
                cells.append(f"{s['hit5']}/{s['n']} ({s['hit5_share']:.2f}), {s['macro_map']:.3f}")
            print(f"| {label} | {name} | " + " | ".join(cells) + f" | {n_rej} |", flush=True)
    print()


def skeleton_variants(spec, over):
    """--variants skeleton:depth_sigma[:below_px[:mirror_px]],... -> compare_variants' list."""
    from mocap_retrieval.transforms.video import VideoOptions

    out = []
    for item in spec.split(","):
        sk, ds, below, mirror = (item.split(":") + ["", "", ""])[:4]
        kw = {**over, "skeleton": sk, "depth_sigma_frames": float(ds or 0),
              **({"depth_smoothing_below_px": float(below)} if below else {}),
              **({"mirror_below_px": float(mirror)} if mirror else {})}
        o = VideoOptions(**kw)
        out.append((f"{sk}:{float(ds or 0):g}:{o.depth_smoothing_below_px:g}:{o.mirror_below_px:g}", kw, None))
    return out


def option_variants(spec, over):
    """--option-variants 'k=v+k=v|k=v|...' (VideoOptions fields; model=lite picks the landmark
    model variant) -> compare_variants' list, the shipped options first."""
    from dataclasses import fields

    from mocap_retrieval.transforms.video import VideoOptions

    types = {f.name: type(getattr(VideoOptions(), f.name)) for f in fields(VideoOptions)}
    out = [("shipped", dict(over), None)]
    for item in filter(None, spec.split("|")):
        kw, model = dict(over), None
        for setting in item.split("+"):
            k, _, v = setting.partition("=")
            if k == "model":
                model = v
            elif k in types:
                kw[k] = (v.lower() in ("1", "true", "yes")) if types[k] is bool else types[k](v)
            else:
                sys.exit(f"--option-variants: {k!r} is not a VideoOptions field (nor 'model')")
        out.append((item, kw, model))
    return out


def main(argv=None) -> int:
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None)
    ap.add_argument("--min-valid-s", type=float, default=None, help="VideoOptions.min_valid_s (default: as shipped)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--noise", action="store_true",
                    help="also the metric with the index job's degraded-view noise term (metric.DEFAULT_NOISE)")
    ap.add_argument("--noise-variants", default="",
                    help="more noise-term columns, as weight:depth_smoothing pairs, e.g. 1:0.5,3:0.5")
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--variants", default="",
                    help="video-path variants compared side by side before the main table, as "
                         "skeleton:depth_sigma[:below_px[:mirror_px]], e.g. world:0,world:8:inf,lifted:8,world:8:128:160 "
                         "(VideoOptions skeleton / depth_sigma_frames / depth_smoothing_below_px / mirror_below_px)")
    ap.add_argument("--option-variants", default="",
                    help="more video-path variants side by side, '|'-separated, each '+'-joined VideoOptions "
                         "field=value settings (model=lite: the lite landmark model), e.g. "
                         "'crop_interpolation=cubic|roi_scale=1.1|limb_swaps=legs,arms|model=lite'")
    ap.add_argument("--skeleton", default=None, help="VideoOptions.skeleton of the main table (default: as shipped)")
    ap.add_argument("--depth-sigma", type=float, default=None,
                    help="VideoOptions.depth_sigma_frames of the main table (default: as shipped)")
    ap.add_argument("--fuse", type=float, default=None,
                    help="weight of the default distance fused into the learned columns for videos of a person "
                         "seen small (the product's rule; default metric.VIDEO_FUSION_WEIGHT; 0: off)")
    ap.add_argument("--mirror-below-px", type=float, default=None,
                    help="VideoOptions.mirror_below_px of the main table (default: as shipped)")
    ap.add_argument("--miss-skip-max", type=int, default=None,
                    help="VideoOptions.miss_skip_max (the detection back-off) of every table (default: as shipped)")
    ap.add_argument("--track-back-frames", type=int, default=None,
                    help="VideoOptions.track_back_frames of every table (0: off; default: as shipped)")
    ap.add_argument("--edge-inside-ratio", type=float, default=None,
                    help="VideoOptions.edge_inside_ratio of every table (0: off; default: as shipped)")
    args = ap.parse_args(argv)
    from mocap_retrieval.transforms.metric import VIDEO_FUSION_WEIGHT

    FUSE[0] = VIDEO_FUSION_WEIGHT if args.fuse is None else args.fuse
    print(f"small-person video rule: fuse weight {FUSE[0]:g}")
    shared, cache = Path(args.shared), cache_dir(args.cache)
    t0 = time.perf_counter()
    from mocap_retrieval.transforms.degrade import NoiseOptions
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE

    noise = {}
    if args.noise:
        noise["learned+noise"] = DEFAULT_NOISE or NoiseOptions()
    for item in filter(None, args.noise_variants.split(",")):
        w, _, ds = item.partition(":")
        noise[f"learned+noise {w}:{ds or 0}"] = NoiseOptions(weight=float(w), depth_smoothing=float(ds or 0))
    CONFIGS.extend(noise)
    if args.no_paper:
        CONFIGS.remove("paper")
    index = WholeIndex(shared, cache, noise=noise)
    queries, unscored = real_queries(shared, set(index.labels.tolist()))
    over = {k: v for k, v in (("min_valid_s", args.min_valid_s), ("skeleton", args.skeleton),
                              ("depth_sigma_frames", args.depth_sigma), ("mirror_below_px", args.mirror_below_px),
                              ("miss_skip_max", args.miss_skip_max), ("track_back_frames", args.track_back_frames),
                              ("edge_inside_ratio", args.edge_inside_ratio)) if v is not None}
    opts = VideoOptions(**over)
    est = VideoPoseEstimator(options=opts)
    if args.variants:
        compare_variants(index, queries, est, cache, skeleton_variants(args.variants, over),
                         "VideoOptions skeleton : depth_sigma_frames : depth_smoothing_below_px : mirror_below_px")
    if args.option_variants:
        compare_variants(index, queries, est, cache, option_variants(args.option_variants, over),
                         "VideoOptions overrides; model=lite: the lite landmark model")
    print(f"index: {index.index.n} labelled clips, {len(set(index.labels))} classes; metric {index.metric.dims} dims "
          f"(fitted on the index's labels); video min_valid_s {opts.min_valid_s:g}")
    print(f"queries: {len(queries)} labelled real videos of index classes "
          f"(A {sum(q['half'] == 'A' for q in queries)}, B {sum(q['half'] == 'B' for q in queries)}); not scored "
          f"(class absent from the index): {', '.join(sorted(u['name'] + ' [' + u['label'] + ']' for u in unscored))}")
    sigs, rejected = {}, {}
    for q in queries:
        s, why, vp = video_signatures(est, q["path"], cache)
        sigs[q["name"]] = s
        if why:
            rejected[q["name"]] = why
    for n, why in sorted(rejected.items()):
        print(f"  rejected by the video path (counts as a miss): {n}: {why}")
    results = {c: score(index, queries, sigs, c) for c in CONFIGS}
    out = {}
    print("\n| queries | " + " | ".join(f"{c} hit@5 | {c} MAP" for c in CONFIGS) + " |")
    print("|---|" + "---|---|" * len(CONFIGS))
    for name, sel in (("development half A", "A"), ("report half B", "B"), ("all", None)):
        cells = []
        for c in CONFIGS:
            s = summary([r for r in results[c] if sel is None or r["half"] == sel])
            out[f"{name}|{c}"] = s
            cells.append(f"{s['hit5']}/{s['n']} ({s['hit5_share']:.2f}) | {s['macro_map']:.3f}")
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("\nPer class, all queries (hit@5 hits/n, MAP):")
    print("| class | " + " | ".join(CONFIGS) + " |")
    print("|---|" + "---|" * len(CONFIGS))
    labels = sorted({q["label"] for q in queries})
    for lab in labels:
        cells = []
        for c in CONFIGS:
            h, n, m = out[f"all|{c}"]["per_class"][lab]
            cells.append(f"{h}/{n}, {m:.3f}")
        print(f"| {lab} | " + " | ".join(cells) + " |")
    shown = CONFIGS[-1]  # the query job's ranking when --noise (learned + noise term + the small-person rule)
    print(f"\nTop 5 labels per query ({shown} | default):")
    for rl, rd in zip(results[shown], results["default"]):
        print(f"  [{rl['half']}] {rl['name']:<58} {rl['label']:<6} {'HIT ' if rl['hit5'] else 'miss'} "
              f"{','.join(rl['top5'])}  |  {'HIT ' if rd['hit5'] else 'miss'} {','.join(rd['top5'])}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": out, "per_query": {c: results[c] for c in CONFIGS}}, f, indent=1, default=str)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
