"""Query latency: milliseconds per query against N = 1k, 10k and 100k stored clips, one thread.

Index: the real signatures ("paper", "generic", "canonical") of the labelled clips of
../shared/data/mocap (cached, see bench/_clips.py), replicated up to N with small multiplicative
perturbations of the kinematic features (1 + 0.01 * N(0, 1); the s column and the row order are
kept, so registered signatures stay in ascending s). Queries: real signatures of clips of the
shared data (their originals are in the index).

Two paths, in the same run, for the "default" and the "paper" retrieval configurations:

- naive reference: a Python loop over the index clips calling `signature_distance(q, k, ...)`
  once per clip (the obvious implementation; the per-feature scale is computed once). For N
  above --naive-max (default 1000) it is timed on the first --naive-max clips and extrapolated
  linearly to N (marked "extrapolated").
- fast path: `RetrievalIndex` (built once, not timed) + `rank(query, index, config)`: the whole
  ranking of all N clips per query, including the argsort.

Single thread: OMP / OpenBLAS / MKL / numexpr thread counts are set to 1 before numpy is
imported. Timings: median over the queries of each query's CPU time (time.process_time; the machine is
shared, CPU time of this one-thread process is what the code costs), after one warm-up query.
The fast path runs twice per query, interleaved: compiled kernels (MOCAP_RETRIEVAL_KERNELS=auto)
and the pure-numpy path (=numpy).

    python bench/query_latency.py [--sizes 1000,10000,100000] [--queries 10] [--cache DIR]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

KERNEL_ENV = "MOCAP_RETRIEVAL_KERNELS"  # "numpy": the pure-numpy path; "auto": compiled kernels (transforms/_kernels.py)
clock = time.process_time  # CPU seconds of this (single-threaded) process: robust to other jobs on the machine

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _clips import cached_signatures, read_manifest  # noqa: E402
from _common import cache_dir, default_shared  # noqa: E402

from mocap_retrieval.schemas.signatures import config_names  # noqa: E402

SIG_CONFIGS = config_names()  # every registered signature configuration (schemas/signatures.py)


def perturbed(sig, rng, eps=0.01):
    from mocap_retrieval.transforms.signature import Signature

    f = np.array(sig.features, dtype=np.float32, copy=True)
    f[:, 1:] *= (1.0 + eps * rng.standard_normal(f[:, 1:].shape)).astype(np.float32)
    return Signature(f, sig.histogram, sig.pairs, sig.point_names, sig.config, sig.layout)


def build_clips(base: list[dict], n: int, seed=0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        src = base[k % len(base)]
        out.append(src if k < len(base) else {c: (perturbed(s, rng) if s is not None else None) for c, s in src.items()})
    return out


def _median_query_seconds(scorer, queries, clock, **kw) -> float:
    """Median per query of the learned metric's distances plus the job's complete ascending order."""
    times = []
    for q in queries:
        t = clock()
        d = scorer.distances(q, **kw)
        np.lexsort((np.arange(d.size), d))
        times.append(clock() - t)
    return float(np.median(times))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,100000")
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--naive-max", type=int, default=1000)
    ap.add_argument("--configs", default="default,paper")
    ap.add_argument("--registered-max", type=int, default=10000,
                    help="largest N for which the registered (paper) fast path is run; above it, its time is "
                         "extrapolated linearly from the largest N run (a 100k paper index needs ~8 GB; default %(default)s)")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--no-metric", action="store_true", help="skip the default config with the learned metric")
    args = ap.parse_args(argv)

    from mocap_retrieval.transforms.distance import signature_distance
    from mocap_retrieval.transforms.normalization import fit_normalization
    from mocap_retrieval.transforms.retrieval import RetrievalIndex, rank, resolve_config
    from mocap_retrieval.transforms.signature import SIGNATURE_FORMAT_VERSION, Signature

    shared = Path(args.shared) if args.shared else default_shared()
    cache = cache_dir(args.cache)
    rows = read_manifest(shared)
    sigs = {c: cached_signatures(shared, rows, cache, c) for c in SIG_CONFIGS}
    base = [{c: (sigs[c][i] if isinstance(sigs[c][i], Signature) else None) for c in SIG_CONFIGS}
            for i in range(len(rows))]
    labels = [r["label"] for r, b in zip(rows, base) if b["paper"] is not None]
    base = [b for b in base if b["paper"] is not None]
    metric = None
    if not args.no_metric:  # the learned metric (transforms/metric.py) as `index --labels` fits it
        from mocap_retrieval.transforms.metric import feature_matrix, fit_metric

        have = [i for i, b in enumerate(base) if b["canonical"] is not None]
        metric = fit_metric(feature_matrix([base[i]["canonical"] for i in have]), [labels[i] for i in have])
    qrng = np.random.default_rng(1)
    queries = [base[i] for i in qrng.choice(len(base), size=args.queries, replace=False)]
    sizes = [int(x) for x in args.sizes.split(",")]
    configs = args.configs.split(",")
    print(f"query latency: {len(base)} real clips ({SIGNATURE_FORMAT_VERSION}), replicated with 1% feature "
          f"perturbations; {args.queries} queries; 1 thread (OMP/OPENBLAS/MKL = 1)")
    mean_rows = {c: np.mean([b[c].rows for b in base if b[c] is not None]) for c in SIG_CONFIGS}
    print("mean signature rows: " + ", ".join(f"{c} {mean_rows[c]:.0f}" for c in SIG_CONFIGS))
    results = []
    for n in sizes:
        clips = build_clips(base, n)
        t = time.perf_counter()
        keep = SIG_CONFIGS if n <= args.registered_max else ("canonical",)
        index = RetrievalIndex.from_signatures([{c: d[c] for c in keep} for d in clips])
        sample = RetrievalIndex.from_signatures(clips[: min(n, 300)])
        norm = fit_normalization(sample, configs=configs)  # scales from a sample: latency only
        index = RetrievalIndex(index.n, index.packed, index.members, norm)
        build_s = time.perf_counter() - t
        for cname in configs:
            cfg = resolve_config(cname)
            if cfg.signature not in index.packed:  # registered config above --registered-max
                prev = [r for r in results if r["config"] == cname]
                if prev:
                    p = prev[-1]
                    r = dict(n=n, config=cname, fast_ms=p["fast_ms"] * n / p["n"], naive_ms=p["naive_ms"] * n / p["n"],
                             extrapolated=True, naive_sub=p["naive_sub"], fast_extrapolated=p["n"], build_s=0.0)
                    results.append(r)
                    print(f"  N={n:>6d} {cname:8s} fast {r['fast_ms']:9.2f} ms/query   naive {r['naive_ms']:11.1f} ms/query"
                          f" (both extrapolated linearly from N={p['n']})", flush=True)
                continue
            # fast path, compiled kernels and pure-numpy path side by side (interleaved per query)
            fast, npy = [], []
            for mode, store in (("numpy", npy), ("auto", fast)):
                os.environ[KERNEL_ENV] = mode
                rank(queries[0], index, cfg)  # warm-up (caches of the weighted rows, JIT cache load)
            same = 0  # queries whose whole ranking is identical on both paths
            for q in queries:
                orders = []
                for mode, store in (("numpy", npy), ("auto", fast)):
                    os.environ[KERNEL_ENV] = mode
                    t = clock()
                    order, _ = rank(q, index, cfg)
                    store.append(clock() - t)
                    orders.append(order)
                same += int(np.array_equal(orders[0], orders[1]))
            os.environ[KERNEL_ENV] = "auto"
            # naive reference: one signature_distance call per clip
            sub = min(n, args.naive_max)
            sig_name = cfg.signature
            kw = dict(weights=cfg.weights, window=cfg.window, histogram=cfg.histogram, registration=cfg.registration)
            scale = index.scales[sig_name]
            naive = []
            os.environ[KERNEL_ENV] = "numpy"  # the naive loop as it was (no compiled kernels)
            for q in queries[: max(2, args.queries // 3)]:
                t = clock()
                d = np.empty(sub)
                for k in range(sub):
                    d[k] = signature_distance(q[sig_name], clips[k][sig_name], scale=scale, **kw)
                np.argsort(d, kind="stable")
                naive.append((clock() - t) * n / sub)
            os.environ[KERNEL_ENV] = "auto"
            r = dict(n=n, config=cname, fast_ms=1e3 * float(np.median(fast)), naive_ms=1e3 * float(np.median(naive)),
                     numpy_ms=1e3 * float(np.median(npy)), extrapolated=sub < n, naive_sub=sub, build_s=build_s)
            results.append(r)
            print(f"  N={n:>6d} {cname:8s} compiled {r['fast_ms']:9.2f} ms/query ({r['fast_ms'] / n * 1e3:.1f} us/clip)"
                  f"   numpy path {r['numpy_ms']:9.2f} ms/query ({r['numpy_ms'] / n * 1e3:.1f} us/clip)"
                  f"   compiled vs numpy {r['numpy_ms'] / r['fast_ms']:.1f}x (identical rankings {same}/{len(queries)})"
                  f"   naive {r['naive_ms']:11.1f} ms/query"
                  + (f" (extrapolated from {sub} clips)" if r["extrapolated"] else ""), flush=True)
            if cname == "default" and metric is not None:
                # the query job's path with the metric: MetricScorer (clips embedded once, not
                # timed) + the same complete ascending order the job takes
                from mocap_retrieval.transforms.metric import VIDEO_EXPANSION, VIDEO_FUSION_WEIGHT, MetricScorer

                scorer = MetricScorer(metric, index, cfg)
                scorer.distances(queries[0], fuse=1.0)  # warm-up, and the calibration factor computed once
                # the plain metric (MoCap queries); a video query of a person seen small: the metric
                # plus the default distance (metric.VIDEO_FUSION_WEIGHT); another video query:
                # expanded by its nearest reference clips first (metric.VIDEO_EXPANSION)
                base = dict(n=n, naive_ms=r["naive_ms"], extrapolated=r["extrapolated"], naive_sub=sub, build_s=build_s)
                for label, kw in (("default + learned metric", {}),
                                  ("default + learned metric, small-person video rule", {"fuse": VIDEO_FUSION_WEIGHT}),
                                  ("default + learned metric, video query expansion", {"expand": VIDEO_EXPANSION})):
                    r = dict(base, config=label, fast_ms=1e3 * _median_query_seconds(scorer, queries, clock, **kw))
                    results.append(r)
                    print(f"  N={n:>6d} {label} {r['fast_ms']:9.2f} ms/query", flush=True)
        del index, clips
    print("\n| N clips | config | compiled (RetrievalIndex + rank) ms/query | numpy path ms/query | compiled vs numpy | naive loop (signature_distance per clip) ms/query |")
    print("|---|---|---|---|---|---|")
    for r in results:
        ext = f" (extrapolated from {r['naive_sub']} clips)" if r["extrapolated"] else ""
        fext = f" (extrapolated from N={r['fast_extrapolated']})" if r.get("fast_extrapolated") else ""
        num = r.get("numpy_ms")
        num_s = "" if num is None else f"{num:.2f}"
        ratio = "" if num is None else f"{num / r['fast_ms']:.1f}x"
        print(f"| {r['n']} | {r['config']} | {r['fast_ms']:.2f}{fext} | {num_s} | {ratio} | {r['naive_ms']:.1f}{ext} |")
    ok = [r for r in results if r["n"] == 1000 and r["config"] == "default"]
    if ok:
        print(f"\ntarget: default config <= 2 ms per query against 1k clips on one core: "
              f"{ok[0]['fast_ms']:.2f} ms -> {'met' if ok[0]['fast_ms'] <= 2 else 'NOT met'}")
    paper = [r for r in results if r["n"] == 1000 and r["config"] == "paper"]
    if paper:
        x = paper[0]["numpy_ms"] / paper[0]["fast_ms"]
        print(f"target: paper config >= 10x the numpy path per index clip: {x:.1f}x -> {'met' if x >= 10 else 'NOT met'}")
    lm = [r for r in results if r["n"] == 1000 and r["config"] == "default + learned metric"]
    ok = [r for r in results if r["n"] == 1000 and r["config"] == "default"]
    if ok and lm:
        ratio = lm[0]["fast_ms"] / ok[0]["fast_ms"]
        print(f"target: with the learned metric within 2x of the default config (1k clips, one core): "
              f"{lm[0]['fast_ms']:.2f} ms vs {ok[0]['fast_ms']:.2f} ms = {ratio:.2f}x -> {'met' if ratio <= 2 else 'NOT met'}")


if __name__ == "__main__":
    main()
