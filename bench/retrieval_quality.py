"""Retrieval quality of the "paper" and "default" configurations on ../shared/data/mocap.

Protocols (labels: the manifest's `label`; performer: its `performer` column; source: `source`):

- (a) P1: HDM05 leave-one-actor-out among bd, bk, dg: queries = one actor's labelled clips,
  index = the other two actors' labelled clips; macro MAP (mean over classes of the class MAP)
  and P@10 per fold, averaged over the 3 folds.
- (b) P2: cross-source leave-one-performer-out: each performer's labelled clips (CMU subject,
  HDM05 actor, UTD subject, Bandai set, DeepMimic) queried against all labelled clips of the
  other performers; queries whose class is absent from their fold's index have no AP and are
  left out. Macro MAP pooled over all folds' queries (per class, then over classes); P@10 mean
  over queries.
- (c) for (b): the mean share of each query's top 10 that comes from its own source, next to
  a label-only oracle (all same-label clips first, ties broken by a seeded random order, then
  the rest in random order) and a random ranking (its expectation: the own-source fraction of
  the query's index).

In every fold the per-feature scale (and the default config's generic->canonical calibration)
comes from that fold's index only (`fit_normalization` on the fold's `RetrievalIndex`), and the
ranking is the product's own `rank` path. Weights: the paper config with its weights (all 1);
the default config with DEFAULT_WEIGHTS as shipped and with weights fitted NESTED: per fold,
`fit_weights` on that fold's index clips only (groups = performers; leave-one-performer-out
inside the index), never on the fold's queries. The default's canonical signature is also
reported name-free ("generic", registered, w = 7), i.e. what a skeleton without usable joint
names gets.

    python bench/retrieval_quality.py [--cache DIR] [--shared DIR] [--no-nested] [--experiments]

``--experiments`` prints the variant table of the quality study (signature / distance
variants, see EXPERIMENTS below) instead of the final table. Signatures are cached under
--cache (default ~/.cache/mocap-retrieval/bench), keyed by SIGNATURE_FORMAT_VERSION, the
signature configuration and the file.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _clips import cached_signatures, read_manifest  # noqa: E402
from _common import cache_dir, default_shared  # noqa: E402

from mocap_retrieval.schemas.signatures import config_names  # noqa: E402
from mocap_retrieval.transforms.metrics import average_precision, macro_map  # noqa: E402

HDM = ("hdm05_bd", "hdm05_bk", "hdm05_dg")
SIG_CONFIGS = config_names()  # every registered signature configuration (schemas/signatures.py)


# ------------------------------------------------------------------------------------------------
# Data


class Data:
    def __init__(self, shared: Path, cache: Path, log=print):
        self.shared, self.cache, self.log = shared, cache, log
        self.rows = read_manifest(shared)
        self.labels = np.array([r["label"] for r in self.rows], dtype=object)
        self.performers = np.array([r["performer"] for r in self.rows], dtype=object)
        self.sources = np.array([r["source"] for r in self.rows], dtype=object)
        self._sigs: dict = {}

    def sigs(self, config):
        from mocap_retrieval.transforms.signature import _resolve

        cfg = _resolve(config)
        key = repr(cfg)
        if key not in self._sigs:
            t = time.perf_counter()
            self._sigs[key] = cached_signatures(self.shared, self.rows, self.cache, cfg, log=self.log)
            dt = time.perf_counter() - t
            if dt > 5:
                self.log(f"  signatures {cfg.name}: {dt:.0f} s")
        return self._sigs[key]


def folds_p1(data: Data):
    hdm = np.isin(data.performers, HDM)
    for a in HDM:
        yield a, np.flatnonzero(hdm & (data.performers == a)), np.flatnonzero(hdm & (data.performers != a))


def folds_p2(data: Data):
    for p in sorted(set(data.performers.tolist())):
        yield p, np.flatnonzero(data.performers == p), np.flatnonzero(data.performers != p)


# ------------------------------------------------------------------------------------------------
# Scoring one fold


def _macro(aps, labels):
    return macro_map(aps, labels)[0]


class FoldResult:
    def __init__(self):
        self.aps, self.labels, self.p10, self.own, self.oracle_own, self.random_own = [], [], [], [], [], []
        self.query_perf = []


def score_fold(d: np.ndarray, q: np.ndarray, idx: np.ndarray, data: Data, res: FoldResult, rng) -> None:
    """d [len(q), len(idx)] distances; appends AP, P@10 and top-10 source shares of every query
    that has a relevant clip in the index."""
    labels, sources = data.labels, data.sources
    for r, qi in enumerate(q):
        rel = labels[idx] == labels[qi]
        R = int(rel.sum())
        if R == 0:
            continue
        dd = np.where(np.isnan(d[r]), np.inf, d[r])
        order = np.argsort(dd, kind="stable")
        res.aps.append(average_precision(rel[order], R))
        res.labels.append(labels[qi])
        res.p10.append(float(rel[order[:10]].mean()))
        same = sources[idx] == sources[qi]
        res.own.append(float(same[order[:10]].mean()))
        res.random_own.append(float(same.mean()))
        key = rng.random(idx.size)
        oracle = np.lexsort((key, ~rel))  # relevant first, each group in a seeded random order
        res.oracle_own.append(float(same[oracle[:10]].mean()))
        res.query_perf.append(data.performers[qi])


def summarise(folds: list[FoldResult], pooled: bool) -> dict:
    if pooled:
        aps = [a for f in folds for a in f.aps]
        labs = [l for f in folds for l in f.labels]
        mmap = _macro(aps, labs)
        p10 = float(np.mean([p for f in folds for p in f.p10]))
    else:
        mmap = float(np.mean([_macro(f.aps, f.labels) for f in folds if f.aps]))
        p10 = float(np.mean([np.mean(f.p10) for f in folds if f.p10]))
    own = [x for f in folds for x in f.own]
    return {
        "macro_map": mmap, "p10": p10, "n_queries": sum(len(f.aps) for f in folds),
        "n_classes": len({l for f in folds for l in f.labels}),
        "own": float(np.mean(own)) if own else float("nan"),
        "oracle_own": float(np.mean([x for f in folds for x in f.oracle_own])) if own else float("nan"),
        "random_own": float(np.mean([x for f in folds for x in f.random_own])) if own else float("nan"),
    }


def summarise_subset(folds: list[FoldResult], performers) -> float:
    """Pooled macro MAP over the queries of the given performers only."""
    aps, labs = [], []
    for f in folds:
        for a, l, p in zip(f.aps, f.labels, f.query_perf):
            if p in performers:
                aps.append(a)
                labs.append(l)
    return _macro(aps, labs)


# ------------------------------------------------------------------------------------------------
# The product path: RetrievalIndex + fit_normalization + rank, per fold


def product_distances(data: Data, config, q, idx, sig_configs=SIG_CONFIGS, max_calibration_clips=None):
    from mocap_retrieval.transforms.normalization import MAX_CALIBRATION_CLIPS, fit_normalization
    from mocap_retrieval.transforms.retrieval import RetrievalIndex, clip_distances, resolve_config
    from mocap_retrieval.transforms.signature import Signature

    cfg = resolve_config(config)
    all_sigs = {c: data.sigs(c) for c in sig_configs}

    def clip(i):
        return {c: (s[i] if isinstance(s[i], Signature) else None) for c, s in all_sigs.items()}

    index = RetrievalIndex.from_signatures([clip(i) for i in idx])
    norm = fit_normalization(index, configs=(cfg,), max_calibration_clips=max_calibration_clips or MAX_CALIBRATION_CLIPS)
    index = RetrievalIndex(index.n, index.packed, index.members, norm)
    return np.stack([clip_distances(clip(i), index, cfg) for i in q])


def metric_fold_distances(data: Data, q, idx, params=None, sig_configs=SIG_CONFIGS, return_metric=False, noise=None):
    """The learned metric, NESTED: fitted (transforms/metric.fit_metric, the shipped defaults
    unless `params`) on the fold's index clips only (their labels), calibrated on the fold's
    index as the index job does, and the queries ranked by the product's MetricScorer (the
    path `query` / `evaluate` take) against a RetrievalIndex of the fold's index with its own
    normalization."""
    from mocap_retrieval.transforms.normalization import fit_normalization
    from mocap_retrieval.transforms.retrieval import RetrievalIndex
    from mocap_retrieval.transforms.metric import MetricScorer, calibration_factor, feature_matrix, fit_metric
    from mocap_retrieval.transforms.signature import Signature

    all_sigs = {c: data.sigs(c) for c in sig_configs}

    def clip(i):
        return {c: (s[i] if isinstance(s[i], Signature) else None) for c, s in all_sigs.items()}

    canon = all_sigs["canonical"]
    have = np.array([isinstance(canon[i], Signature) for i in idx])
    x = feature_matrix([canon[i] for i in idx[have]])
    params = dict(params or {})
    if noise is not None:  # the index job's degraded-view noise term (transforms/degrade.py), on the fold's index
        from _degrade import product_noise_pairs

        pairs, _ = product_noise_pairs(data.shared, [data.rows[i]["path"] for i in idx[have]], x, data.cache, noise)
        if pairs is not None:
            params.update(noise=pairs, noise_weight=noise.weight)
    metric = fit_metric(x, data.labels[idx[have]], **params)
    index = RetrievalIndex.from_signatures([clip(i) for i in idx])
    norm = fit_normalization(index, configs=("default",))
    index = RetrievalIndex(index.n, index.packed, index.members, norm)
    metric.info["calibration"] = calibration_factor(metric, index, "default")
    scorer = MetricScorer(metric, index, "default")
    d = np.stack([scorer.distances(clip(i)) for i in q])
    return (d, metric) if return_metric else d


def score_other_sources(d, q, idx, data: Data, res: FoldResult, rng) -> None:
    """As score_fold, each query ranked among the index clips of OTHER sources only."""
    for r, qi in enumerate(q):
        sel = data.sources[idx] != data.sources[qi]
        if sel.any():
            score_fold(d[r:r + 1, sel], q[r:r + 1], idx[sel], data, res, rng)


# ------------------------------------------------------------------------------------------------
# Canonical planes: D_F(l) between all clip pairs, exact for the unregistered layout


def canonical_planes(sigs) -> np.ndarray:
    """[22, N, N] float32, plane l = (2/P) sum_p |f_a[p, l] - f_b[p, l]| (unscaled); plane 0 zero."""
    from scipy.spatial.distance import cdist

    feats = np.stack([np.asarray(s.features, dtype=np.float64) for s in sigs])  # [N, P, 22]
    n, P, L = feats.shape
    out = np.zeros((L, n, n), dtype=np.float32)
    for l in range(1, L):
        out[l] = cdist(feats[:, :, l], feats[:, :, l], "cityblock") * (2.0 / P)
    return out


def mirror_planes(sigs) -> np.ndarray:
    """As canonical_planes, with the first clip of each pair left/right mirrored (rows permuted by
    `mirror_permutation`): plane l [a, b] = (2/P) sum_p |f_a[m(p), l] - f_b[p, l]| (symmetric,
    since the permutation is an involution)."""
    from scipy.spatial.distance import cdist

    from mocap_retrieval.transforms.mirror import mirror_permutation

    perm = mirror_permutation(sigs[0])
    feats = np.stack([np.asarray(s.features, dtype=np.float64) for s in sigs])  # [N, P, 22]
    n, P, L = feats.shape
    out = np.zeros((L, n, n), dtype=np.float32)
    for l in range(1, L):
        out[l] = cdist(feats[:, perm, l], feats[:, :, l], "cityblock") * (2.0 / P)
    return out


def planes_distances(planes, feats, q, idx, weights, mplanes=None):
    """D for queries q against index idx with the fold's std scale (index rows only); with
    mplanes (mirror_planes) the minimum over the query and its left/right mirror."""
    sigma = feats[idx].reshape(-1, feats.shape[-1]).astype(np.float64).std(axis=0)
    sigma = np.where(sigma > 1e-9, sigma, 1.0)
    coef = np.asarray(weights, dtype=np.float64) / sigma
    coef[0] = 0.0
    block = planes[:, q][:, :, idx]
    d = np.tensordot(coef.astype(np.float32), block, axes=(0, 0))
    if mplanes is not None:
        d = np.minimum(d, np.tensordot(coef.astype(np.float32), mplanes[:, q][:, :, idx], axes=(0, 0)))
    return d


def nested_fit(sigs, planes, data: Data, idx, cfg, grid, rounds):
    from mocap_retrieval.transforms.weights import fit_weights

    sub = planes[:, idx][:, :, idx]
    res = fit_weights([sigs[i] for i in idx], list(data.labels[idx]), list(data.performers[idx]), cfg,
                      grid=grid, rounds=rounds, planes=sub)
    return np.asarray(res["weights"])


# ------------------------------------------------------------------------------------------------
# Final table


def run_final(data: Data, nested: bool, grid, rounds, log=print, full=False, mirror=False, paper=True,
              use_metric=True, noise=None, only=None, speed_terms=()):
    """mirror: also the default config with `mirror` toggled (RetrievalConfig.mirror), with
    DEFAULT_WEIGHTS and with the SAME nested weights per fold as the shipped setting (the weight
    fit itself scores without mirror); paper=False skips the paper config. speed_terms: (e, w)
    pairs: the learned metric + noise term with w x |log(s_q + e) - log(s_c + e)| added where
    both clips' locomotion speeds are known (transforms/locomotion.py; measured, not shipped:
    bench/real_video_speed.py)."""
    from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS, RETRIEVAL_CONFIGS
    from mocap_retrieval.transforms.signature import Signature

    default = RETRIEVAL_CONFIGS["default"]
    toggled = replace(default, mirror=not default.mirror)
    tag = f"default, mirror {'on' if toggled.mirror else 'off'}"
    name_free = replace(default, name="default-namefree", signature="generic", weights=default.fallback_weights
                        or default.weights, window=default.fallback_window, histogram=default.fallback_histogram,
                        registration=default.fallback_registration, fallback=None)  # fmt: skip
    canon = data.sigs("canonical")
    have_canon = all(isinstance(s, Signature) for s in canon)
    planes = feats = None
    if nested and have_canon:
        t = time.perf_counter()
        planes = canonical_planes(canon)
        feats = np.stack([s.features for s in canon])
        log(f"  canonical planes {planes.shape}: {time.perf_counter() - t:.1f} s")
    mplanes = mirror_planes(canon) if (mirror and planes is not None) else None
    variants = [("paper", "paper weights", RETRIEVAL_CONFIGS["paper"]),
                ("default", "DEFAULT_WEIGHTS", default),
                ("default", "nested fit", "nested"),
                ("default + learned metric", "nested metric fit", "metric"),
                ("default + learned metric + noise", "nested metric fit", "metric+noise"),
                ("default, name-free (generic)", "DEFAULT_WEIGHTS", name_free)]  # fmt: skip
    if not paper:
        variants = variants[1:]
    if mirror:
        variants[-1:-1] = [(tag, "DEFAULT_WEIGHTS", toggled), (tag, "nested fit (same W)", "nested-toggled")]
    speeds = None
    if speed_terms and noise is not None and use_metric:
        from real_video_speed import index_speeds

        speeds = index_speeds(data.shared, data.cache, data.rows)
        at = next(i for i, v in enumerate(variants) if v[2] == "metric+noise") + 1
        variants[at:at] = [(f"learned + noise + speed e {e:g} w {w:g}", "nested metric fit", ("speed", e, w))
                           for e, w in speed_terms]
    noise_d: dict = {}  # (protocol, fold) -> the metric + noise distances, shared by the speed rows
    fitted: dict = {}  # (protocol, fold) -> nested weights, shared by both mirror settings
    table = []
    for proto, folds_fn, pooled in (("(a) P1 HDM05 LOAO", folds_p1, False), ("(b) P2 cross-source LOPO", folds_p2, True)):
        for cname, wname, cfg in variants:
            if cfg == "metric+noise" and noise is not None:
                wname = f"nested, noise w {noise.weight:g}"
            if isinstance(cfg, str) and not cfg.startswith("metric") and (not nested or planes is None):
                continue
            if cfg == "metric+noise" and (not use_metric or noise is None):
                continue
            if only is not None and cfg not in only and not isinstance(cfg, tuple):
                continue
            if cfg == "metric" and not use_metric:
                continue
            if cname.startswith("default, name-free") and proto.startswith("(b)") and not full:
                continue  # registered, ~1 s per query against 900 clips: P1 only unless --full
            t = time.perf_counter()
            rng = np.random.default_rng(0)
            results, others = [], []
            for g, q, idx in folds_fn(data):
                fr, fo = FoldResult(), FoldResult()
                if cfg == "metric":
                    d = metric_fold_distances(data, q, idx)
                elif cfg == "metric+noise" or isinstance(cfg, tuple):
                    if (proto, g) not in noise_d:
                        noise_d[(proto, g)] = metric_fold_distances(data, q, idx, noise=noise)
                    d = noise_d[(proto, g)]
                    if isinstance(cfg, tuple):
                        _, e, w = cfg
                        sq, sc = speeds[q], speeds[idx]
                        term = w * np.abs(np.log(sq[:, None] + e) - np.log(sc[None, :] + e))
                        d = d + np.where(np.isfinite(term), term, 0.0)  # unknown speed: no term
                elif isinstance(cfg, str):
                    use = toggled if cfg == "nested-toggled" else default
                    if (proto, g) not in fitted:
                        fitted[(proto, g)] = nested_fit(canon, planes, data, idx, default, grid, rounds)
                    w = fitted[(proto, g)]
                    d = planes_distances(planes, feats, q, idx, w, mplanes if use.mirror else None)
                    # the product path with those weights (checks the planes against rank())
                    d2 = product_distances(data, replace(use.with_weights(w), fallback=None), q[:3], idx,
                                           sig_configs=("canonical",))
                    assert np.allclose(d[:3], d2, rtol=1e-4, atol=1e-6), "planes and rank() disagree"
                else:
                    d = product_distances(data, cfg, q, idx)
                score_fold(d, q, idx, data, fr, rng)
                results.append(fr)
                if pooled:
                    score_other_sources(d, q, idx, data, fo, np.random.default_rng(1))
                    others.append(fo)
            s = summarise(results, pooled)
            s.update(protocol=proto, config=cname, weights=wname, seconds=time.perf_counter() - t)
            if pooled:
                perfs = set(data.performers.tolist())
                s["other_map"] = summarise(others, True)["macro_map"]
                s["map_dev"] = summarise_subset(results, set(SPLIT_A))
                s["map_heldout"] = summarise_subset(results, perfs - set(SPLIT_A))
                s["other_map_heldout"] = summarise_subset(others, perfs - set(SPLIT_A))
            table.append(s)
            extra = (f"  other-source-only {s['other_map']:.3f}  dev half {s['map_dev']:.3f}  held-out half "
                     f"{s['map_heldout']:.3f}" if pooled else "")
            log(f"  {proto:26s} {cname:30s} {wname:16s} MAP {s['macro_map']:.3f}  P@10 {s['p10']:.3f}  "
                f"own {s['own']:.2f}{extra}  ({s['seconds']:.0f} s)", flush=True)
    return table


def print_table(table, out=sys.stdout):
    out.write("\n| protocol | config | weights | macro MAP | P@10 | own-source top10 | label-only oracle | random "
              "| other-source-only MAP | MAP dev half (A) | MAP held-out half (B) | other-only held-out (B) "
              "| queries | classes |\n")
    out.write("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    for s in table:
        b = s["protocol"].startswith("(b)")
        own = (f"{s['own']:.3f} | {s['oracle_own']:.3f} | {s['random_own']:.3f}" if b else "- | - | -")
        halves = (f"{s['other_map']:.3f} | {s['map_dev']:.3f} | {s['map_heldout']:.3f} | {s['other_map_heldout']:.3f}"
                  if b else "- | - | - | -")
        out.write(f"| {s['protocol']} | {s['config']} | {s['weights']} | {s['macro_map']:.3f} | {s['p10']:.3f} | "
                  f"{own} | {halves} | {s['n_queries']} | {s['n_classes']} |\n")


def run_metric_dev(data: Data, log=print) -> list[dict]:
    """How the metric's hyper-parameters were chosen: cross-source leave-one-performer-out
    INSIDE the development half only (the performers of SPLIT_A: queries, index and metric fit
    all from split A, the metric fitted per fold without the query's performer). Split B is
    never read here."""
    import itertools

    from mocap_retrieval.transforms.metric import feature_matrix, fit_metric

    canon = data.sigs("canonical")
    x = feature_matrix(canon)
    dev = np.isin(data.performers, SPLIT_A)
    rows = []
    for tr, pca, shr in itertools.product(("none", "ssqrt"), (100, 200, 300, 400), (0.03, 0.1, 0.2, 0.4)):
        rng = np.random.default_rng(0)
        res = []
        for p in sorted(set(data.performers[dev].tolist())):
            q = np.flatnonzero(dev & (data.performers == p))
            idx = np.flatnonzero(dev & (data.performers != p))
            m = fit_metric(x[idx], data.labels[idx], pca_dims=pca, shrinkage=shr, transform=tr)
            e = m.embed_matrix(x)
            d = np.stack([m.distances(e[i], e[idx]) for i in q])
            fr = FoldResult()
            score_fold(d, q, idx, data, fr, rng)
            res.append(fr)
        s = summarise(res, True)
        rows.append({"transform": tr, "pca": pca, "shrinkage": shr, **s})
        log(f"  dev  {tr:6s} pca {pca:4d} shrinkage {shr:.2f}  MAP {s['macro_map']:.3f}  own {s['own']:.3f}", flush=True)
    return rows


# ------------------------------------------------------------------------------------------------
# Experiments (the quality study): canonical-layout variants scored with exact planes


SPLIT_A = ("bandai1", "utd_1", "utd_5", "hdm05_bd", "hdm05_dg", "cmu01", "cmu05", "cmu07")


def experiments(log=print):
    from mocap_retrieval.schemas.signatures import SIGNATURE_CONFIGS

    base = SIGNATURE_CONFIGS["canonical"]
    no_spine = tuple(n for n in base_points() if n not in ("spine", "neck"))
    return [
        ("canonical sigma6 (shipped)", base),
        ("sigma 3", replace(base, smooth_sigma_frames=3.0)),
        ("sigma 9", replace(base, smooth_sigma_frames=9.0)),
        ("body scale: limbs", replace(base, body_scale="limbs")),
        ("body scale: gyration", replace(base, body_scale="gyration")),
        ("limbs + no spine/neck points", replace(base, body_scale="limbs", points=no_spine)),
        ("limbs + sigma 9", replace(base, body_scale="limbs", smooth_sigma_frames=9.0)),
    ]


def base_points():
    from mocap_retrieval.transforms.canonical import CANONICAL_POINTS

    return CANONICAL_POINTS


def run_experiments(data: Data, variants, grid, rounds, nested=True, log=print, mirror=False):
    """Every variant with DEFAULT_WEIGHTS and with nested weights. Nested here: P1 per fold on
    the fold's two index actors; P2 by 2-fold cross-fitting over performers (weights fitted,
    leave-one-performer-out, on the clips of split A's performers score the queries of split
    B's performers, and vice versa): the weights never see the queries they score. mirror: every
    weight set also scored with the left/right mirror minimum (RetrievalConfig.mirror; the same
    weights, fitted without it)."""
    from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS, RETRIEVAL_CONFIGS

    default = RETRIEVAL_CONFIGS["default"]
    perfs = set(data.performers.tolist())
    halves = (set(SPLIT_A), perfs - set(SPLIT_A))
    rows = []
    for name, scfg in variants:
        sigs = data.sigs(scfg)
        bad = [i for i, s in enumerate(sigs) if isinstance(s, Exception)]
        if bad:
            log(f"  {name}: {len(bad)} clips without signature; skipped variant")
            continue
        planes = canonical_planes(sigs)
        feats = np.stack([s.features for s in sigs])
        mplanes = mirror_planes(sigs) if mirror else None
        wsets = [("DEFAULT_WEIGHTS", np.asarray(DEFAULT_WEIGHTS))] + ([("nested", None)] if nested else [])
        fitted: dict = {}
        for (wname, w0), mir in [(ws, m) for ws in wsets for m in ((False, True) if mirror else (False,))]:
            out = {"variant": name + (" + mirror" if mir else ""), "weights": wname}
            t = time.perf_counter()
            cross = {}
            if w0 is None:  # P2 cross-fitting: weights for the queries of each half
                for h, other in ((0, 1), (1, 0)):
                    if ("P2", h) not in fitted:
                        train = np.flatnonzero(np.isin(data.performers, list(halves[other])))
                        fitted[("P2", h)] = nested_fit(sigs, planes, data, train, default, grid, rounds)
                    cross[h] = fitted[("P2", h)]
            for proto, folds_fn, pooled in (("P1", folds_p1, False), ("P2", folds_p2, True)):
                rng = np.random.default_rng(0)
                results = []
                for g, q, idx in folds_fn(data):
                    if w0 is not None:
                        w = w0
                    elif proto == "P1":
                        if ("P1", g) not in fitted:
                            fitted[("P1", g)] = nested_fit(sigs, planes, data, idx, default, grid, rounds)
                        w = fitted[("P1", g)]
                    else:
                        w = cross[0 if g in halves[0] else 1]
                    fr = FoldResult()
                    score_fold(planes_distances(planes, feats, q, idx, w, mplanes if mir else None), q, idx, data,
                               fr, rng)
                    results.append(fr)
                s = summarise(results, pooled)
                out[proto] = s
                if proto == "P2":
                    out["P2_A"] = summarise_subset(results, halves[0])
                    out["P2_B"] = summarise_subset(results, halves[1])
            out["seconds"] = time.perf_counter() - t
            rows.append(out)
            log(f"  {out['variant']:42s} {wname:15s} P1 {out['P1']['macro_map']:.3f}  P2 {out['P2']['macro_map']:.3f} "
                f"(A {out['P2_A']:.3f} B {out['P2_B']:.3f})  own {out['P2']['own']:.2f}  ({out['seconds']:.0f} s)", flush=True)
    return rows


def print_experiments(rows, out=sys.stdout):
    out.write("\n| variant | weights | P1 MAP | P2 MAP | P2 MAP split A | P2 MAP split B | P2 own-source top10 |\n")
    out.write("|---|---|---|---|---|---|---|\n")
    for r in rows:
        out.write(f"| {r['variant']} | {r['weights']} | {r['P1']['macro_map']:.3f} | {r['P2']['macro_map']:.3f} | "
                  f"{r['P2_A']:.3f} | {r['P2_B']:.3f} | {r['P2']['own']:.3f} |\n")


def _noise(args):
    if not args.noise:
        return None
    from mocap_retrieval.transforms.degrade import NoiseOptions
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE

    n = DEFAULT_NOISE or NoiseOptions()
    return n if args.noise_weight is None else NoiseOptions(**{**n.__dict__, "weight": args.noise_weight})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--no-nested", action="store_true", help="skip the nested weight fits")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--experiments", action="store_true")
    ap.add_argument("--full", action="store_true", help="also the name-free (generic) default on protocol (b)")
    ap.add_argument("--mirror", action="store_true",
                    help="also the default config with RetrievalConfig.mirror toggled (final table and --experiments)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper config in the final table")
    ap.add_argument("--no-metric", action="store_true", help="skip the learned metric (transforms/metric.py)")
    ap.add_argument("--noise", action="store_true",
                    help="also the metric with the index job's degraded-view noise term (metric.DEFAULT_NOISE)")
    ap.add_argument("--noise-weight", type=float, default=None, help="with --noise: that weight instead")
    ap.add_argument("--noise-only", action="store_true", help="with --noise: only the noise-term rows")
    ap.add_argument("--speed-terms", default="",
                    help="with --noise: also the metric + noise term with a locomotion-speed term, comma-separated "
                         "e:w pairs (e.g. 0.3:0.5,1:1; bench/real_video_speed.py; not shipped)")
    ap.add_argument("--metric-dev", action="store_true",
                    help="the development-half grid that fixed the metric's hyper-parameters (split A only)")
    args = ap.parse_args(argv)
    from mocap_retrieval.transforms.signature import SIGNATURE_FORMAT_VERSION
    from mocap_retrieval.transforms.weights import DEFAULT_GRID

    shared = Path(args.shared) if args.shared else default_shared()
    cache = cache_dir(args.cache)
    data = Data(shared, cache)
    print(f"retrieval quality: {len(data.rows)} labelled clips, {len(set(data.performers))} performers, "
          f"{len(set(data.labels))} classes; signatures {SIGNATURE_FORMAT_VERSION}; cache {cache}")
    t = time.perf_counter()
    if args.metric_dev:
        rows = run_metric_dev(data)
        best = max(rows, key=lambda r: r["macro_map"])
        print(f"\nbest on the development half: transform {best['transform']}, pca {best['pca']}, "
              f"shrinkage {best['shrinkage']} (MAP {best['macro_map']:.3f})")
    elif args.experiments:
        variants = experiments()[:1] if args.mirror else experiments()  # --mirror: the shipped variant only
        rows = run_experiments(data, variants, DEFAULT_GRID, args.rounds, nested=not args.no_nested,
                               mirror=args.mirror)
        print_experiments(rows)
    else:
        table = run_final(data, not args.no_nested, DEFAULT_GRID, args.rounds, full=args.full, mirror=args.mirror,
                          paper=not args.no_paper, use_metric=not args.no_metric, noise=_noise(args),
                          only=("metric+noise",) if args.noise_only else None,
                          speed_terms=[tuple(float(v) for v in it.split(":")) for it in filter(None, args.speed_terms.split(","))])
        print_table(table)
    print(f"\ntotal {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
