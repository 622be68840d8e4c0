"""Video-query retrieval quality on the rendered HDM05 videos (issue 4).

Protocol (leave-one-actor-out, as FINDINGS.md P1/P3, but through the real video path):
for each actor A of bd, bk, dg, the index is the labelled HDM05 AMC clips of the OTHER two
actors (``shared/data/mocap/manifest.csv``; about 125 clips, 11 classes), with the per-feature
normalization (and the default config's generic->canonical calibration) fitted on that fold's
index only (`fit_normalization`). The queries are A's rendered videos
(``shared/data/video/rendered``: 11 labels x 4 viewpoints, decoded and run through
`VideoPoseEstimator` -> `compute_signatures`), and on the same split the MoCap clips the videos
were rendered from (manifest column ``source_clip``) as queries, so the modality gap is visible;
for reference also every labelled clip of A (the P1 protocol).

Score: README, The method 4 AP over the complete ranking of the index, macro MAP = mean over
classes of the class MAP, per fold, then averaged over the three folds (with one video per class,
actor and view, that equals the macro MAP pooled over folds). A query without a usable
signature counts as AP 0. Both retrieval configurations, "paper" and "default", with the
weights as shipped: nothing is tuned on these videos (they are evaluation data).

    python bench/video_quality.py [--limit N] [--viewpoints front,back] [--cache DIR] [--diagnose]

Per-video BlazePose outputs are cached under --cache (default ~/.cache/mocap-retrieval/bench):
the first full run decodes 132 videos / 8712 frames (~25-35 ms per frame on one core), later
runs take seconds. ``--diagnose`` adds a video-vs-source-MoCap comparison (pose error after
rigid alignment, scale, left/right swaps, which signature features differ) and a few
counterfactual MAPs that locate the modality gap; it changes no parameter.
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
from _common import cache_dir, cached_motion, cached_video_poses, default_shared  # noqa: E402

from mocap_retrieval.schemas.signatures import config_names  # noqa: E402

ACTORS = ("bd", "bk", "dg")
QUERY_ACTORS = list(ACTORS)  # --actors: the folds (query actors) to run
VIEWS = ("front", "back", "left", "right")
METRIC = "learned"  # the default config with the index's learned metric (transforms/metric.py), fitted per fold
CONFIGS = ["paper", "default", METRIC]  # --mirror appends the default config with RetrievalConfig.mirror toggled
SIG_CONFIGS = config_names()  # every registered signature configuration (schemas/signatures.py)
_EXTRA_CONFIGS: dict = {}  # name -> RetrievalConfig for bench-only variants (--mirror)
FUSE = [None]  # --fuse: the weight of the product's small-person video rule (default metric.VIDEO_FUSION_WEIGHT)
EXPAND = [None]  # --expand: the product's query expansion of other video queries (default metric.VIDEO_EXPANSION)


def noise_column(w) -> str:
    return f"learned+noise {w:g}"


def _cfg(name):
    return _EXTRA_CONFIGS.get(name, name)


def add_mirror_variant() -> str:
    """Register the default config with `mirror` toggled as an extra column; returns its name."""
    from dataclasses import replace

    from mocap_retrieval.transforms.retrieval import RETRIEVAL_CONFIGS

    d = RETRIEVAL_CONFIGS["default"]
    t = replace(d, name=f"default-mirror-{'on' if not d.mirror else 'off'}", mirror=not d.mirror)
    _EXTRA_CONFIGS[t.name] = t
    if t.name not in CONFIGS:
        CONFIGS.append(t.name)
    return t.name


def load_mocap(shared: Path, cache: Path):
    """Labelled HDM05 AMC clips of bd/bk/dg: list of dicts (path, rel, label, actor, sigs)."""
    from mocap_retrieval.transforms.signature import compute_signatures

    out = []
    with open(shared / "data/mocap/manifest.csv", newline="") as f:
        for r in csv.DictReader(f):
            actor = r["performer"].removeprefix("hdm05_")
            if r["source"] != "hdm05" or r["format"] != "amc" or actor not in ACTORS or not r["label"]:
                continue
            p = shared / "data/mocap" / r["path"]
            m = cached_motion(p, cache)
            out.append(dict(path=str(p.resolve()), rel=r["path"], label=r["label"], actor=actor, motion=m,
                            sigs=compute_signatures(m, SIG_CONFIGS)))  # fmt: skip
    return out


def load_whole_index(shared: Path, cache: Path):
    """Every labelled clip of shared/data/mocap/manifest.csv (the mixed archive a user would
    have): dicts (rel, label, performer, source, sigs), signatures from the bench cache."""
    from _clips import cached_signatures, read_manifest

    rows = read_manifest(shared)
    per = {c: cached_signatures(shared, rows, cache, c) for c in SIG_CONFIGS}
    return [dict(rel=r["path"], label=r["label"], performer=r["performer"], source=r["source"],
                 sigs={c: per[c][i] for c in SIG_CONFIGS}) for i, r in enumerate(rows)]


def load_videos(shared: Path, cache: Path, views, limit, log=print, options=None):
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.query import depth_smoothed
    from mocap_retrieval.transforms.signature import compute_signatures
    from mocap_retrieval.transforms.video import VideoPoseEstimator

    root = shared / "data/video/rendered"
    with open(root / "manifest.csv", newline="") as f:
        rows = sorted(csv.DictReader(f), key=lambda r: r["path"])
    per = defaultdict(int)
    chosen = []
    for r in rows:
        actor = r["performer"].removeprefix("hdm05_")
        if r["view"] not in views or actor not in QUERY_ACTORS:
            continue
        if limit is not None and per[(actor, r["view"])] >= limit:
            continue
        per[(actor, r["view"])] += 1
        chosen.append((r, actor))
    est = VideoPoseEstimator(options=options)
    out = []
    t0, frames, fresh_frames, fresh_s = time.perf_counter(), 0, 0, 0.0
    for i, (r, actor) in enumerate(chosen):
        p = root / r["path"]
        t1 = time.perf_counter()
        vp, hit = cached_video_poses(est, p, cache)
        frames += len(vp.valid)
        if not hit:
            fresh_frames += len(vp.valid)
            fresh_s += time.perf_counter() - t1
        try:
            motion = est.motion_from_poses(vp)
            sigs = compute_signatures(motion, SIG_CONFIGS)
        except MotionError as exc:
            motion, sigs = None, {c: exc for c in SIG_CONFIGS}
        out.append(dict(path=r["path"], label=r["label"], actor=actor, view=r["view"], poses=vp, motion=motion,
                        sigs=sigs, source=str((root / r["source_clip"]).resolve()),
                        video=True, depth_smoothed=motion is not None and depth_smoothed(
                            {"format": motion.format, "reader_notes": motion.notes})))  # fmt: skip
        if not hit and (i + 1) % 10 == 0:
            log(f"  videos {i + 1}/{len(chosen)}: {fresh_frames} frames decoded+posed, "
                f"{1000 * fresh_s / max(fresh_frames, 1):.1f} ms/frame")  # fmt: skip
    log(f"videos: {len(out)} ({frames} frames; {fresh_frames} newly processed in {fresh_s:.1f} s"
        + (f", {1000 * fresh_s / fresh_frames:.1f} ms/frame" if fresh_frames else ", all from cache") + ")")
    return out


class Fold:
    """Index of the MoCap clips of every actor except `actor` (or the given clips), normalised on
    those clips only; the learned metric (METRIC column) fitted on those clips' labels only, as
    `index --labels` does (transforms/metric.fit_metric + calibration), and applied by the
    product's MetricScorer."""

    def __init__(self, actor, mocap, clips=None, noise_weights=(), shared=None, cache=None):
        from mocap_retrieval.transforms.normalization import fit_normalization
        from mocap_retrieval.transforms.retrieval import RetrievalIndex
        from mocap_retrieval.transforms.metric import MetricScorer, calibration_factor, feature_matrix, fit_metric
        from mocap_retrieval.transforms.signature import Signature

        self.actor = actor
        self.clips = clips if clips is not None else [c for c in mocap if c["actor"] != actor]
        sigs = [{k: v for k, v in c["sigs"].items() if not isinstance(v, Exception)} for c in self.clips]
        self.labels = [c["label"] for c in self.clips]
        self.norm = fit_normalization(RetrievalIndex.from_signatures(sigs),
                                      configs=["default"] + [_cfg(c) for c in CONFIGS
                                                                if not c.startswith(METRIC) and c != "default"])
        self.index = RetrievalIndex.from_signatures(sigs, normalization=self.norm)
        have = [i for i, s in enumerate(sigs) if isinstance(s.get("canonical"), Signature)]
        x = feature_matrix([sigs[i]["canonical"] for i in have])
        y = [self.labels[i] for i in have]
        self.metric = fit_metric(x, y)
        self.metric.info["calibration"] = calibration_factor(self.metric, self.index, "default")
        self.scorers = {METRIC: MetricScorer(self.metric, self.index, "default")}
        if noise_weights:  # item 2: degraded views of the fold's own index clips (no labels, no video)
            from _degrade import product_noise_pairs

            # the product's noise pairs (transforms/metric.degraded_noise_pairs, NoiseOptions defaults)
            pairs, self.noise_info = product_noise_pairs(shared, [self.clips[i]["rel"] for i in have], x, cache)
            for w in noise_weights:
                m = fit_metric(x, y, noise=pairs, noise_weight=w)
                m.info["calibration"] = calibration_factor(m, self.index, "default")
                self.scorers[noise_column(w)] = MetricScorer(m, self.index, "default")

    def distances(self, sigs, config, depth_smoothed=False, video=False):
        """depth_smoothed: a video query of a person seen small; learned columns then fuse in the
        default distance as the product's query path does (metric.VIDEO_FUSION_WEIGHT, FUSE);
        other video queries are expanded as it does (metric.VIDEO_EXPANSION, EXPAND)."""
        from mocap_retrieval.transforms.retrieval import clip_distances

        q = {k: v for k, v in sigs.items() if not isinstance(v, Exception)}
        if config in self.scorers:
            return self.scorers[config].distances(q, fuse=FUSE[0] if depth_smoothed else 0.0,
                                                  expand=EXPAND[0] if video and not depth_smoothed else 0)
        return clip_distances(q, self.index, _cfg(config))

    def ranked(self, sigs, config, k=None, depth_smoothed=False, video=False):
        """Labels of the index clips best first (None for incomparable ones); ValueError if the
        query has no comparable signature."""
        from mocap_retrieval.transforms.distance import ranking_order

        d = self.distances(sigs, config, depth_smoothed, video)
        order = ranking_order(d, k)
        return [self.labels[i] if np.isfinite(d[i]) else None for i in order]

    def ap(self, sigs, label, config, depth_smoothed=False, video=False) -> float:
        try:
            ranked = self.ranked(sigs, config, depth_smoothed=depth_smoothed, video=video)
        except ValueError:  # no comparable signature: the query retrieves nothing
            return 0.0
        from mocap_retrieval.transforms.metrics import average_precision

        ap = average_precision([x == label for x in ranked], n_relevant=self.labels.count(label))
        return 0.0 if ap is None else ap


def fold_macro(results):
    """results: [(actor, label, AP)] -> (mean over folds of per-fold macro MAP, {actor: MAP}, {label: MAP})."""
    from mocap_retrieval.transforms.metrics import macro_map

    per_fold = {}
    for a in ACTORS:
        mine = [(lab, ap) for actor, lab, ap in results if actor == a]
        if mine:
            per_fold[a] = macro_map([ap for _, ap in mine], [lab for lab, _ in mine])[0]
    per_class = macro_map([ap for _, _, ap in results], [lab for _, lab, _ in results])[1]
    return (float(np.mean(list(per_fold.values()))) if per_fold else float("nan")), per_fold, per_class


def evaluate(folds, queries_by_set, configs=None):
    """queries_by_set: {set name: [query dict with actor, label, sigs]} -> {(set, config): (MAP, per fold, per class)}."""
    configs = CONFIGS if configs is None else configs
    out = {}
    for name, qs in queries_by_set.items():
        for cfg in configs:
            res = [(q["actor"], q["label"], folds[q["actor"]].ap(q["sigs"], q["label"], cfg, q.get("depth_smoothed", False),
                                                                q.get("video", False)))
                   for q in qs]
            out[(name, cfg)] = fold_macro(res) + (len(qs),)
    return out


def print_table(title, table, sets, configs=None):
    configs = CONFIGS if configs is None else configs
    print(f"\n{title}")
    head = f"{'queries':<26} {'n':>4}  " + "  ".join(f"{c + ' MAP':>11} {'(bd / bk / dg)':>22}" for c in configs)
    print(head)
    print("-" * len(head))
    for s in sets:
        cells = []
        n = None
        for c in configs:
            if (s, c) not in table:
                cells.append(f"{'-':>11} {'':>22}")
                continue
            m, pf, _, n = table[(s, c)]
            folds = " / ".join(f"{pf[a]:.3f}" if a in pf else "  -  " for a in ACTORS)
            cells.append(f"{m:>11.4f} {folds:>22}")
        print(f"{s:<26} {n if n is not None else '':>4}  " + "  ".join(cells))


# ------------------------------------------------------------------------------------------------
# Diagnosis: the video Motion against the MoCap clip it was rendered from.


def _kabsch(x, y, allow_reflection=False):
    """R minimising sum |x R^T - y|^2 over all rows (x, y [N, 3], centred)."""
    h = x.T @ y
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    if allow_reflection:
        d = 1.0
    return vt.T @ np.diag([1.0, 1.0, d]) @ u.T


_BONES = ((4, 5), (5, 6), (7, 8), (8, 9), (10, 11), (11, 12), (13, 14), (14, 15))  # canonical limb segments
_SWAP = (0, 1, 2, 3, 7, 8, 9, 4, 5, 6, 13, 14, 15, 10, 11, 12)  # left <-> right canonical points


def pose_diagnosis(videos, mocap_by_path):
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.signature import resample

    rows = []  # one per video
    for v in videos:
        if v["motion"] is None or v["source"] not in mocap_by_path:
            continue
        m = mocap_by_path[v["source"]]["motion"]
        first = int(np.flatnonzero(v["poses"].valid)[0])
        xv = canonical_points(v["motion"].joint_names, v["motion"].positions.astype(np.float64))
        xm = resample(canonical_points(m.joint_names, m.positions.astype(np.float64)), m.fps, 30.0)
        n = min(len(xv), len(xm) - first)
        xv, xm = xv[:n], xm[first : first + n]
        xv = xv - xv[:, :1]
        xm = xm - xm[:, :1]
        scale = _limb_length(xv) / _limb_length(xm)
        xs = xv / scale  # video at MoCap scale, so errors are in MoCap metres
        r = _kabsch(xs.reshape(-1, 3), xm.reshape(-1, 3))
        rr = _kabsch(xs.reshape(-1, 3), xm.reshape(-1, 3), allow_reflection=True)
        aligned = xs @ r.T
        err = np.linalg.norm(aligned - xm, axis=2)  # [n, 16]
        err_refl = np.linalg.norm(xs @ rr.T - xm, axis=2).mean()
        swapped = aligned[:, list(_SWAP)]
        limbs = [4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
        e_ok = np.linalg.norm(aligned[:, limbs] - xm[:, limbs], axis=2).mean(axis=1)
        e_sw = np.linalg.norm(swapped[:, limbs] - xm[:, limbs], axis=2).mean(axis=1)
        # per-frame best rotation (removes any orientation drift): a lower bound of the shape error
        pf = []
        for t in range(0, n, 3):
            rt = _kabsch(xs[t], xm[t])
            pf.append(np.linalg.norm(xs[t] @ rt.T - xm[t], axis=1).mean())
        rows.append(dict(view=v["view"], label=v["label"], actor=v["actor"], scale=scale, mpjpe=float(err.mean()),
                         mpjpe_reflect=float(err_refl), mpjpe_frame=float(np.mean(pf)),
                         swap=float((e_sw < e_ok).mean()), det=float(np.linalg.det(rr))))  # fmt: skip
    return rows


def feature_diagnosis(videos, mocap, mocap_by_path, folds):
    """Per canonical feature: mean |video - its source clip| / sigma against the same for two
    MoCap clips of the same class (other actors) and of different classes."""
    from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS
    from mocap_retrieval.transforms.signature import FEATURE_NAMES, Signature

    gap, same, diff = [], [], []
    for v in videos:
        sv = v["sigs"].get("canonical")
        src = mocap_by_path.get(v["source"])
        if not isinstance(sv, Signature) or src is None or not isinstance(src["sigs"].get("canonical"), Signature):
            continue
        fold = folds[v["actor"]]
        sigma = np.asarray(fold.norm["scale"]["canonical"])
        fm = src["sigs"]["canonical"].features
        gap.append(np.abs(sv.features - fm).mean(axis=0) / sigma)
        for c in fold.clips:
            sc = c["sigs"].get("canonical")
            if isinstance(sc, Signature):
                (same if c["label"] == v["label"] else diff).append(np.abs(fm - sc.features).mean(axis=0) / sigma)
    gap, same, diff = (np.mean(a, axis=0) for a in (gap, same, diff))
    w = np.asarray(DEFAULT_WEIGHTS)
    return [(FEATURE_NAMES[i], float(w[i]), float(gap[i]), float(same[i]), float(diff[i])) for i in range(1, 22)]


def _limb_length(x):
    """Sum over the 8 canonical limb segments of the median segment length; x [F, 16, 3]."""
    return float(np.median([np.linalg.norm(x[:, a] - x[:, b], axis=1) for a, b in _BONES], axis=1).sum())


def counterfactual_sets(videos, mocap_by_path, est):
    """Query sets that swap one ingredient of the video path at a time (diagnosis only; the
    evaluation above is unchanged)."""
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.signature import compute_signatures, resample
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    sets = defaultdict(list)
    relaxed = VideoPoseEstimator(model=est.model, options=VideoOptions(**{**est.options.__dict__, "min_valid_s": 0.0}))
    seen = set()
    for v in videos:
        src = mocap_by_path.get(v["source"])
        if src is None:
            continue
        m = src["motion"]
        xm = resample(canonical_points(m.joint_names, m.positions.astype(np.float64)), m.fps, 30.0)
        try:
            mr = relaxed.motion_from_poses(v["poses"])
        except MotionError:
            mr = None
        sets["video, min_valid_s 0"].append(v if mr is None else dict(v, sigs=compute_signatures(mr, SIG_CONFIGS)))
        if mr is not None:
            xv = canonical_points(mr.joint_names, mr.positions.astype(np.float64))
            k = _limb_length(xm) / _limb_length(xv)
            mv = mr.replace(positions=(mr.positions * k).astype(np.float32))
            sets["  + at source body size"].append(dict(v, sigs=compute_signatures(mv, SIG_CONFIGS)))
            mb = mr.replace(positions=(mr.positions * (REF_LIMBS / _limb_length(xv))).astype(np.float32))
            sets["  + body size norm. (both)"].append(dict(v, sigs=compute_signatures(mb, SIG_CONFIGS)))
        else:
            sets["  + at source body size"].append(v)
            sets["  + body size norm. (both)"].append(v)
        if v["source"] in seen:
            continue
        seen.add(v["source"])
        n_video = len(v["poses"].valid)
        n_keep = int(round((n_video - 1) * m.fps / 30.0)) + 1
        cut = m.replace(positions=m.positions[:n_keep])
        sets["mocap, cut to video span"].append(dict(src, sigs=compute_signatures(cut, SIG_CONFIGS)))
        if mr is not None:
            xc = resample(canonical_points(m.joint_names, cut.positions.astype(np.float64)), m.fps, 30.0)
            k = _limb_length(xv) / _limb_length(xc)
            ms = cut.replace(positions=(cut.positions * k).astype(np.float32))
            sets["mocap, cut, video body size"].append(dict(src, sigs=compute_signatures(ms, SIG_CONFIGS)))
        sets["mocap, body size norm. (both)"].append(dict(src, sigs=size_normalised_signatures(m)))
    return sets


REF_LIMBS = 3.0  # metres: sum of the 8 canonical limb segments of a ~1.75 m adult (0.3+0.27+0.45+0.43, x2)


def size_normalised_signatures(m):
    """Signatures of `m` scaled so that its 8 canonical limb segments sum to REF_LIMBS."""
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.signature import compute_signatures

    x = canonical_points(m.joint_names, m.positions.astype(np.float64))
    return compute_signatures(m.replace(positions=(m.positions * (REF_LIMBS / _limb_length(x))).astype(np.float32)),
                              SIG_CONFIGS)  # fmt: skip


def pair_diagnosis(videos, mocap_by_path, folds, top=12):
    """Per canonical pair: mean weighted default-config cost (sum_l W_l |f_q - f_k| / sigma_l) of a video
    against its own source clip, against the same for source clip vs same-class MoCap of other actors."""
    from mocap_retrieval.transforms.canonical import CANONICAL_POINTS
    from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS
    from mocap_retrieval.transforms.signature import Signature

    w = np.asarray(DEFAULT_WEIGHTS)
    gap, same, pairs = [], [], None
    for v in videos:
        sv, src = v["sigs"].get("canonical"), mocap_by_path.get(v["source"])
        if not isinstance(sv, Signature) or src is None:
            continue
        fold = folds[v["actor"]]
        sigma = np.asarray(fold.norm["scale"]["canonical"])
        fm = src["sigs"]["canonical"].features
        pairs = sv.pairs
        gap.append((np.abs(sv.features - fm) / sigma * w)[:, 1:].sum(axis=1))
        for c in fold.clips:
            sc = c["sigs"].get("canonical")
            if isinstance(sc, Signature) and c["label"] == v["label"]:
                same.append((np.abs(fm - sc.features) / sigma * w)[:, 1:].sum(axis=1))
    gap, same = np.mean(gap, axis=0), np.mean(same, axis=0)
    order = np.argsort(-(gap - same))
    rows = [(f"{CANONICAL_POINTS[pairs[i, 0]]}-{CANONICAL_POINTS[pairs[i, 1]]}", float(gap[i]), float(same[i]))
            for i in order[:top]]  # fmt: skip
    torso = {0, 1, 2, 3}
    kinds = {"torso-torso": [], "torso-limb": [], "limb-limb": []}
    for i, (a, b) in enumerate(pairs):
        k = "torso-torso" if a in torso and b in torso else ("torso-limb" if (a in torso) != (b in torso) else "limb-limb")
        kinds[k].append(i)
    summary = {k: (len(ix), float(gap[ix].sum()), float(same[ix].sum())) for k, ix in kinds.items()}
    return rows, summary, float(gap.sum()), float(same.sum())


def main(argv=None) -> int:
    from mocap_retrieval.transforms.video import VideoPoseEstimator

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None, help="cache dir (default ~/.cache/mocap-retrieval/bench)")
    ap.add_argument("--limit", type=int, default=None, help="videos per actor and viewpoint (quick run)")
    ap.add_argument("--viewpoints", default=",".join(VIEWS))
    ap.add_argument("--diagnose", action="store_true", help="video vs source MoCap diagnosis (no tuning)")
    ap.add_argument("--json", default=None, help="write all numbers to this JSON file")
    ap.add_argument("--lr-flip-ratio", type=float, default=None,
                    help="VideoOptions.lr_flip_ratio (left/right flip repair, 0 = off; default: as shipped)")
    ap.add_argument("--skeleton", default=None, help="VideoOptions.skeleton: world, lifted, fusion (default: as shipped)")
    ap.add_argument("--depth-sigma", type=float, default=None,
                    help="VideoOptions.depth_sigma_frames (default: as shipped)")
    ap.add_argument("--mirror", action="store_true",
                    help="add a column: the default config with RetrievalConfig.mirror toggled")
    ap.add_argument("--no-whole", action="store_true", help="skip the whole-shared-index table")
    ap.add_argument("--actors", default="", help="query actors (folds) to run, e.g. bd,bk (default all three)")
    ap.add_argument("--configs", default="", help=f"columns to run (default all: {','.join(CONFIGS)})")
    ap.add_argument("--noise-weights", default="",
                    help="comma-separated weights of the degraded-view noise covariance in the metric (the "
                         "product's pairs, transforms/degrade.py); one extra column each (choose on fold bd only)")
    ap.add_argument("--fuse", type=float, default=None,
                    help="weight of the default distance fused into learned columns for video queries of a person "
                         "seen small (the product's rule; default metric.VIDEO_FUSION_WEIGHT; 0: off)")
    ap.add_argument("--expand", type=int, default=None,
                    help="query expansion of the other video queries in learned columns (the product's rule; default "
                         "metric.VIDEO_EXPANSION; 0: off)")
    args = ap.parse_args(argv)
    from mocap_retrieval.transforms.metric import VIDEO_EXPANSION, VIDEO_FUSION_WEIGHT

    FUSE[0] = VIDEO_FUSION_WEIGHT if args.fuse is None else args.fuse
    EXPAND[0] = VIDEO_EXPANSION if args.expand is None else args.expand
    print(f"small-person video rule: fuse weight {FUSE[0]:g}; other video queries: expansion {EXPAND[0]}")
    if args.actors:  # before the videos are loaded: only these actors' videos are queries
        QUERY_ACTORS[:] = [a for a in ACTORS if a in args.actors.split(",")]
    if args.mirror:
        add_mirror_variant()
    shared, cache = Path(args.shared), cache_dir(args.cache)
    views = tuple(v.strip() for v in args.viewpoints.split(",") if v.strip())
    bad = set(views) - set(VIEWS)
    if bad:
        ap.error(f"unknown viewpoints {sorted(bad)}; known: {VIEWS}")

    t0 = time.perf_counter()
    mocap = load_mocap(shared, cache)
    mocap_by_path = {c["path"]: c for c in mocap}
    counts = ", ".join(f"{a} {sum(c['actor'] == a for c in mocap)}" for a in ACTORS)
    print(f"mocap: {len(mocap)} labelled HDM05 clips ({counts}), "
          f"{len({c['label'] for c in mocap})} classes; signatures in {time.perf_counter() - t0:.1f} s")  # fmt: skip
    from mocap_retrieval.transforms.video import VideoOptions

    over = {k: v for k, v in (("lr_flip_ratio", args.lr_flip_ratio), ("skeleton", args.skeleton),
                              ("depth_sigma_frames", args.depth_sigma)) if v is not None}
    vopts = VideoOptions(**over)
    print(f"video options: lr_flip_ratio {vopts.lr_flip_ratio:g}, skeleton {vopts.skeleton}, "
          f"depth_sigma_frames {vopts.depth_sigma_frames:g}")
    videos = load_videos(shared, cache, views, args.limit, options=vopts)
    failed = [v["path"] for v in videos if isinstance(v["sigs"].get("canonical"), Exception)]
    if args.configs:
        keep = [c.strip() for c in args.configs.split(",") if c.strip()]
        CONFIGS[:] = [c for c in CONFIGS if c in keep]
    nw = [float(v) for v in args.noise_weights.split(",") if v.strip()] if args.noise_weights else []
    CONFIGS.extend(noise_column(w) for w in nw)
    folds = {a: Fold(a, mocap, noise_weights=nw, shared=shared, cache=cache) for a in QUERY_ACTORS}
    for a in QUERY_ACTORS:
        cal = folds[a].norm["calibration"].get("default", {}).get("factor")
        print(f"fold {a}: index {len(folds[a].clips)} clips of the other two actors; default calibration factor {cal:.4g}")

    sets = {}
    for vw in views:
        sets[f"video {vw}"] = [v for v in videos if v["view"] == vw]
    sets["video all views"] = list(videos)
    srcs = sorted({v["source"] for v in videos})
    missing = [s for s in srcs if s not in mocap_by_path]
    if missing:
        print(f"warning: {len(missing)} source clips not among the labelled MoCap: {missing[:3]}")
    sets["mocap source clips"] = [mocap_by_path[s] for s in srcs if s in mocap_by_path]
    if args.limit is None:
        sets["mocap all clips (P1)"] = [c for c in mocap if c["actor"] in QUERY_ACTORS]
    table = evaluate(folds, sets)
    order = list(sets)
    print_table("Macro MAP, leave-one-actor-out (index: the other two actors' MoCap; mean of the 3 folds)",
                table, order)  # fmt: skip
    wsets = {k: v for k, v in sets.items() if k != "mocap all clips (P1)"}
    if not args.no_whole:
        whole = load_whole_index(shared, cache)
        wfolds = {a: Fold(a, None, clips=[c for c in whole if c["performer"] != f"hdm05_{a}"], noise_weights=nw,
                          shared=shared, cache=cache) for a in QUERY_ACTORS}
        wtable = evaluate(wfolds, wsets)
        print_table(f"Macro MAP against the WHOLE shared index (every labelled clip of {len(whole)} minus the query "
                    "actor's: a mixed archive; metric and normalization fitted on that index)", wtable, list(wsets))
        result_whole = {f"{s}|{c}": {"map": v[0], "folds": v[1], "classes": v[2], "n": v[3]}
                        for (s, c), v in wtable.items()}
    else:
        result_whole = None
    if failed:
        print(f"\n{len(failed)} videos without a signature (AP 0): {failed}")

    # per class, default config
    print("\nPer class MAP (all views; video = all views, mocap = source clips)")
    labels = sorted({v["label"] for v in videos})
    heads = [f"{k} {c}" for k in ("video", "mocap") for c in CONFIGS]
    print(f"{'class':<18} " + " ".join(f"{s:>{max(14, len(s))}}" for s in heads))
    for lab in labels:
        cells = [table[(s, c)][2].get(lab, float("nan")) for s in ("video all views", "mocap source clips")
                 for c in CONFIGS]  # fmt: skip
        print(f"{lab:<18} " + " ".join(f"{x:>{max(14, len(h))}.4f}" for x, h in zip(cells, heads)))

    print("\nExact numbers:")
    for s in order:
        for c in CONFIGS:
            m, pf, _, n = table[(s, c)]
            print(f"  {s} | {c}: macro MAP {m:.4f}  (folds {', '.join(f'{a} {pf[a]:.4f}' for a in pf)}; {n} queries)")

    result = {"table": {f"{s}|{c}": {"map": v[0], "folds": v[1], "classes": v[2], "n": v[3]}
                        for (s, c), v in table.items()}, "whole_index": result_whole}  # fmt: skip

    if args.diagnose:
        print("\n== Diagnosis: each video against the MoCap clip it was rendered from ==")
        rows = pose_diagnosis(videos, mocap_by_path)
        print("16 canonical points, time-aligned (frame k = t k/30 s), one rigid rotation per clip after scaling the "
              "video to the MoCap bone lengths; errors in MoCap metres")  # fmt: skip
        print(f"{'view':<7} {'n':>3} {'scale video/mocap':>18} {'MPJPE rigid':>12} {'w/ reflection':>14} "
              f"{'per-frame rot':>14} {'L/R swapped frames':>19} {'det(best incl. refl)':>21}")  # fmt: skip
        for vw in views + ("all",):
            rr = [r for r in rows if vw == "all" or r["view"] == vw]
            if not rr:
                continue
            print(f"{vw:<7} {len(rr):>3} {np.median([r['scale'] for r in rr]):>18.3f} "
                  f"{np.median([r['mpjpe'] for r in rr]):>12.3f} {np.median([r['mpjpe_reflect'] for r in rr]):>14.3f} "
                  f"{np.median([r['mpjpe_frame'] for r in rr]):>14.3f} {np.mean([r['swap'] for r in rr]):>19.3f} "
                  f"{np.mean([r['det'] > 0 for r in rr]):>21.2f}")  # fmt: skip
        print("(median over clips; 'L/R swapped' = share of frames where swapping left/right fits the MoCap better; "
              "'det' column = share of clips whose best orthogonal fit is a proper rotation)")  # fmt: skip
        by_label = defaultdict(list)
        for r in rows:
            by_label[r["label"]].append(r)
        print(f"{'class':<18} {'MPJPE':>7} {'L/R swap':>9} {'scale':>7}")
        for lab, rr in sorted(by_label.items()):
            print(f"{lab:<18} {np.median([r['mpjpe'] for r in rr]):>7.3f} {np.mean([r['swap'] for r in rr]):>9.3f} "
                  f"{np.median([r['scale'] for r in rr]):>7.3f}")  # fmt: skip
        result["pose_diagnosis"] = rows

        feats = feature_diagnosis(videos, mocap, mocap_by_path, folds)
        print("\nCanonical signature features, mean |difference| / sigma (fold's index std):")
        print(f"{'feature':<9} {'W':>5} {'video-vs-its-source':>20} {'mocap same class':>17} {'mocap other class':>18}")
        for name, w, g, s, d in feats:
            print(f"{name:<9} {w:>5.2f} {g:>20.3f} {s:>17.3f} {d:>18.3f}")
        result["feature_diagnosis"] = feats

        prs, summary, g_all, s_all = pair_diagnosis(videos, mocap_by_path, folds)
        print(f"\nDefault-config cost per canonical pair (sum over features of W |diff| / sigma), mean over queries: "
              f"video vs its source clip (total {g_all:.1f}) and source clip vs same-class MoCap (total {s_all:.1f})")
        for k, (n, g, sm) in summary.items():
            print(f"  {k:<12} {n:>3} pairs: video-vs-source {g:7.1f}   same-class mocap {sm:7.1f}")
        print("  pairs with the largest excess:")
        for name, g, sm in prs:
            print(f"    {name:<28} {g:6.2f}  {sm:6.2f}")
        result["pair_diagnosis"] = {"top": prs, "summary": summary}

        cf = counterfactual_sets(videos, mocap_by_path, est=VideoPoseEstimator())
        cf["video all views"] = sets["video all views"]
        cf["mocap source clips"] = sets["mocap source clips"]
        cft = evaluate(folds, cf)
        # body size normalised on both sides: a separate index of size-normalised MoCap signatures
        sized = [dict(c, sigs=size_normalised_signatures(c["motion"])) for c in mocap]
        folds_sized = {a: Fold(a, sized) for a in ACTORS}
        both = {k: cf.pop(k) for k in ("  + body size norm. (both)", "mocap, body size norm. (both)")}
        cft.update(evaluate(folds_sized, both))
        print_table("Counterfactuals (diagnosis only, nothing here is used above): one ingredient swapped at a time",
                    cft, ["video all views", "video, min_valid_s 0", "  + at source body size",
                          "  + body size norm. (both)", "mocap source clips", "mocap, cut to video span",
                          "mocap, cut, video body size", "mocap, body size norm. (both)"])  # fmt: skip
        print("('+' rows build on 'video, min_valid_s 0'; 'body size norm. (both)': every clip, index and query, scaled "
              f"so its 8 canonical limb segments sum to {REF_LIMBS} m, with its own fold index and normalization)")
        result["counterfactuals"] = {f"{k[0]}|{k[1]}": v[0] for k, v in cft.items()}

    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1, default=float)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
