"""Archive-scale search: exact vs shortlisted (coarse stage) ranking from 10^3 to 10^6 clips.

    python bench/scale.py [--index DIR] [--cache DIR] [--max-n 1000000] [--queries 10]

Real signatures come from ../shared/data/mocap, indexed once with `mocap-retrieval index`
(into the bench cache, or --index DIR). Larger N replicate them: replica r > 0 of clip i has its
features 1..21 multiplied by 1 + 0.01 * N(0, 1) (s and the histogram are kept, so the rows stay in
ascending s); queries are real clips with their own fresh 1 % noise (not in the index).

1. recall@10 of the shortlist against exact search on the real index (default and paper
   configurations), for several K: picks the default K (transforms/coarse.py DEFAULT_SHORTLIST).
2. per N: ms/query on one core, exact and shortlisted, with the sharded layout of the query job
   (shards of --shard-size clips, each its own shortlist of K; per-query time = sum over shards),
   recall@10 of the shortlisted against exact. Shards are generated on the fly, one at a time.
   Uses the "default" retrieval configuration (canonical signatures, generic fallback; a shard
   holds generic signatures only for the clips without a canonical one, the only ones that
   configuration compares them for).
3. Parquet bytes per N (the real schema, coarse vectors included) and build time; peak memory of
   a worker scoring shards with the query job's DoFn (`_ScoreShardFn`, one bundle of 3 shards;
   a subprocess, VmHWM), per N.
4. DirectRunner multi_processing, 1 vs 2 workers: indexing 2,000 clips (symlinked real files),
   and ranking 1,000 queries against 10^5 clips (RankQueries with --shortlist).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pickle
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared  # noqa: E402

NOISE = 0.01


# ------------------------------------------------------------------------------------------------
# Real index


def real_index(args) -> str:
    if args.index:
        return args.index
    out = cache_dir(args.cache) / "scale-real-index"
    if (out / "_table.json").exists():
        return str(out)
    mocap = Path(args.shared) / "data" / "mocap"
    from mocap_retrieval.pipelines.sample import shared_inputs

    patterns, labels = shared_inputs(Path(args.shared))
    argv = [sys.executable, "-m", "mocap_retrieval.pipelines.cli", "index", *sum((["--input", p] for p in patterns), []),
            "--labels", labels, "--output", str(out), "--direct_running_mode=multi_processing", "--direct_num_workers=2"]
    print(f"building the real index of {mocap} into {out} ...", flush=True)
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return str(out)


def load_real(index_dir: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mocap_retrieval.transforms import tables
    from mocap_retrieval.transforms.store import StoredIndex

    files = tables.current_files(index_dir, "signatures")
    norm = tables.read_normalization(index_dir)
    table = pa.concat_tables([pq.read_table(f) for f in files], promote_options="default")
    return files, norm, table, StoredIndex(table, norm)


def noisy_queries(table, n: int, seed: int):
    """n real clips (evenly spaced) as Query objects, features 1..21 times 1 + 1 % noise."""
    import dataclasses

    from mocap_retrieval.transforms.query import query_from_row

    rows = table.sort_by([("clip_id", "ascending"), ("source_path", "ascending")]).to_pylist()
    pick = np.linspace(0, len(rows) - 1, n).round().astype(int)
    rng = np.random.default_rng(seed)
    out, seen = [], {}
    for i in pick:
        # n > clips repeats clips (with their own noise): ids stay unique (q<i>, q<i>.1, ...)
        k = seen[i] = seen.get(i, -1) + 1
        name = f"{i}" if k == 0 else f"{i}.{k}"
        q = query_from_row(rows[i])
        sigs = {}
        for c, s in q.signatures.items():
            if s is not None:
                f = s.features.copy()
                f[:, 1:] *= (1 + NOISE * rng.standard_normal(f[:, 1:].shape)).astype(np.float32)
                s = dataclasses.replace(s, features=f)
            sigs[c] = s
        out.append(dataclasses.replace(q, query_id=f"q{name}", query_path=f"query-{name}", clip_id=f"query-{name}",
                                       signatures=sigs))
    return out


def queries_from_file(p, path: str, n: int):
    """A PCollection of the n Query objects pickled at `path`, read by the worker that runs the
    first stage (the DoFn class is made here so that it is pickled by value: workers cannot
    import bench/)."""
    import apache_beam as beam

    class _Load(beam.DoFn):
        def setup(self):
            with open(path, "rb") as f:
                self.queries = pickle.load(f)

        def process(self, i):
            yield self.queries[i]

    return p | "QueryIds" >> beam.Create(list(range(n)), reshuffle=False) | "LoadQueries" >> beam.ParDo(_Load())


# ------------------------------------------------------------------------------------------------
# Replicated shards (numpy, no Parquet)


class BenchShard:
    """What transforms.query.rank_candidates reads from a StoredIndex, built from arrays."""

    def __init__(self, index, clip_ids, coarse):
        from mocap_retrieval.transforms.shortlist import CoarseIndex

        self.index = index
        self.clip_ids = clip_ids
        self.paths = clip_ids
        self.labels = [None] * len(clip_ids)
        self.performers = np.array([""] * len(clip_ids), dtype=object)
        self.coarse = CoarseIndex(coarse)

    def __len__(self):
        return self.index.n


def make_shard(base, start: int, stop: int, configs=("canonical", "generic")):
    """Clips start..stop-1 of the replicated archive: clip i is replica i // n0 of real clip i % n0."""
    from mocap_retrieval.schemas.signatures import coarse_bins
    from mocap_retrieval.transforms.coarse import coarse_segment
    from mocap_retrieval.transforms.distance import PackedSignatures
    from mocap_retrieval.transforms.retrieval import RetrievalIndex

    ix = base.index
    n0 = ix.n
    ids = np.arange(start, stop)
    src, rep = ids % n0, ids // n0
    rng = np.random.default_rng(start)
    packed, members, coarse = {}, {}, {}
    for c in configs:
        if c not in ix.packed:
            continue
        has = ix.has(c)[src]
        if c == "generic":  # the default configuration compares generic signatures only where canonical is missing
            has &= ~ix.has("canonical")[src]
        pos = np.flatnonzero(has)
        if not pos.size:
            continue
        p = ix.packed[c]
        inv = np.full(n0, -1)
        inv[ix.members[c]] = np.arange(ix.members[c].size)
        sub = p.subset(inv[src[pos]])
        f = sub.features.copy()
        rows_rep = np.repeat(rep[pos], sub.sizes) > 0
        noise = 1 + np.float32(NOISE) * rng.standard_normal((int(rows_rep.sum()), f.shape[1] - 1), dtype=np.float32)
        f[rows_rep, 1:] *= noise
        q = PackedSignatures(f, sub.offsets, sub.histograms, sub.layout, c)
        packed[c], members[c] = q, pos
        coarse[c] = coarse_segment(q.features, q.offsets, q.layout, coarse_bins(c))
    clip_ids = np.array([f"clip-{i:08d}" for i in ids], dtype=object)
    norm = dict(ix.normalization)
    norm["scale"] = {c: np.asarray(s).tolist() for c, s in ix.scales.items()}
    return BenchShard(RetrievalIndex(stop - start, packed, members, norm), clip_ids, coarse)


def rank_shard(shard, queries, config, k, shortlist):
    from mocap_retrieval.transforms.query import rank_candidates

    return [rank_candidates(shard, q, config, k, False, False, shortlist) for q in queries]


def merge(lists, k=10):
    import heapq

    return [list(heapq.merge(*ls, key=lambda c: (c[0], c[1], c[2])))[:k] for ls in zip(*lists)]


def recall(exact, approx, k=10):
    r = [len({c[1] for c in e[:k]} & {c[1] for c in a[:k]}) / max(1, min(k, len(e))) for e, a in zip(exact, approx)]
    return float(np.mean(r)), float(np.min(r))


# ------------------------------------------------------------------------------------------------
# 1. recall on the real index


def bench_real_recall(base, table, n_queries: int):
    from mocap_retrieval.transforms.query import rank_candidates

    print("\n== 1. recall@10 of the shortlist against exact search, real index "
          f"({len(base)} clips, {n_queries} noisy real queries; K per shard and scoring group)")
    out = {}
    for config, nq in (("default", n_queries), ("paper", max(10, n_queries // 3))):
        qs = noisy_queries(table, nq, seed=1)
        t = time.perf_counter()
        exact = [rank_candidates(base, q, config, 10, False, False, None) for q in qs]
        te = (time.perf_counter() - t) / len(qs) * 1000
        line = [f"  {config:8s} exact {te:7.1f} ms/q |"]
        for K in (25, 50, 100, 200, 400):
            t = time.perf_counter()
            got = [rank_candidates(base, q, config, 10, False, False, K) for q in qs]
            ts = (time.perf_counter() - t) / len(qs) * 1000
            m, lo = recall(exact, got)
            out[(config, K)] = m
            line.append(f" K={K}: {m:.3f} (min {lo:.1f}, {ts:.0f} ms)")
        print("".join(line), flush=True)
    return out


# ------------------------------------------------------------------------------------------------
# 2. latency and recall per N


def bench_sweep(base, table, ns, n_queries, shard_size, K, exact_budget_s):
    print(f"\n== 2. one core, config default, shards of {shard_size} clips, shortlist K={K} per shard, "
          f"{n_queries} queries, top-10")
    print(f"  {'N':>9s} {'shards':>6s} {'exact ms/q':>12s} {'shortlist ms/q':>15s} {'recall@10':>10s}  notes")
    # queries with a canonical signature: the bench shards hold generic signatures only where a
    # clip has no canonical one, which is all the default configuration compares for such queries
    qs = [q for q in noisy_queries(table, 3 * n_queries, seed=2) if q.signatures.get("canonical") is not None][:n_queries]
    res = {}
    for n in ns:
        starts = list(range(0, n, shard_size))
        n_shards = len(starts)
        # exact on every shard while the estimate fits the budget, else on a sample (extrapolated)
        est_exact = 0.04e-3 * n * n_queries
        exact_shards = starts if est_exact <= exact_budget_s else starts[:: max(1, n_shards // 2)][:2]
        t_ex = t_sl = t_build = 0.0
        ex_lists, sl_lists, sl_sampled = [], [], []
        for a in starts:
            t = time.perf_counter()
            shard = make_shard(base, a, min(n, a + shard_size))
            t_build += time.perf_counter() - t
            t = time.perf_counter()
            sl = rank_shard(shard, qs, "default", 10, K)
            t_sl += time.perf_counter() - t
            sl_lists.append(sl)
            if a in exact_shards:
                t = time.perf_counter()
                ex = rank_shard(shard, qs, "default", 10, None)
                t_ex += time.perf_counter() - t
                ex_lists.append(ex)
                sl_sampled.append(sl)
            del shard
        sampled = len(exact_shards) < n_shards
        ms_ex = t_ex / len(qs) * 1000 * (n_shards / len(exact_shards))
        ms_sl = t_sl / len(qs) * 1000
        if sampled:
            rec = [recall(e, s) for e, s in zip(ex_lists, sl_sampled)]
            r, note = float(np.mean([x[0] for x in rec])), (f"exact timed on {len(exact_shards)} of {n_shards} shards, "
                                                             f"extrapolated linearly; recall per sampled shard (shard-local top-10)")
        else:
            r, lo = recall(merge(ex_lists), merge(sl_lists))
            note = f"min recall {lo:.1f}"
        res[n] = (ms_ex, ms_sl, r)
        print(f"  {n:9d} {n_shards:6d} {ms_ex:12.1f} {ms_sl:15.1f} {r:10.3f}  {note}; shard generation {t_build:.1f} s", flush=True)
        if n == 100_000 and n_shards > 1:  # the same N as one shard (--shard-size >= N: whole index per worker)
            shard = make_shard(base, 0, n)
            t = time.perf_counter()
            whole = rank_shard(shard, qs, "default", 10, K)
            ms_w = (time.perf_counter() - t) / len(qs) * 1000
            del shard
            r_w = recall(merge(ex_lists), whole)[0] if not sampled else float("nan")
            print(f"  {n:9d} {1:6d} {'-':>12s} {ms_w:15.1f} {r_w:10.3f}  one shard of {n} clips (shard size >= N), shortlist only", flush=True)
    return res


# ------------------------------------------------------------------------------------------------
# 3. Parquet size, build time, worker memory


def _table_chunk(base_table, start, stop, n0):
    """Rows start..stop-1 of the replicated signature table (real schema, coarse vectors
    recomputed from the perturbed signatures), as an Arrow table."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from mocap_retrieval.schemas import SIGNATURE_SCHEMA, schema_with_metadata
    from mocap_retrieval.schemas.signatures import coarse_bins, layout_of
    from mocap_retrieval.transforms.coarse import coarse_layout, coarse_segment

    ids = np.arange(start, stop)
    src, rep = ids % n0, ids // n0
    t = base_table.take(pa.array(src))
    rng = np.random.default_rng(start)
    cols = {name: t.column(name) for name in t.column_names}
    segs = {}
    for c, _ in coarse_layout():
        rows = t.column(f"{c}_rows")
        valid = pc.is_valid(rows).to_numpy(zero_copy_only=False)
        col = t.column(f"{c}_features").combine_chunks()
        sizes = rows.to_numpy(zero_copy_only=False)
        sizes = np.where(valid, np.nan_to_num(sizes.astype(float)), 0).astype(np.int64)
        offs = np.zeros(len(ids) + 1, np.int64)
        np.cumsum(sizes, out=offs[1:])
        vals = pc.list_flatten(col).to_numpy(zero_copy_only=False).astype(np.float32).reshape(-1, 22)
        noisy = np.repeat(rep > 0, sizes)
        vals[noisy, 1:] *= (1 + NOISE * rng.standard_normal((int(noisy.sum()), 21))).astype(np.float32)
        arr = pa.ListArray.from_arrays(pa.array(offs * 22, pa.int32()), pa.array(vals.reshape(-1)), mask=pa.array(~valid))
        cols[f"{c}_features"] = arr
        seg = np.zeros((len(ids), coarse_bins(c) * 21), np.float32)
        vi = np.flatnonzero(valid)
        if vi.size:
            seg[vi] = coarse_segment(vals, np.concatenate([[0], np.cumsum(sizes[vi])]), layout_of(c), coarse_bins(c))
        segs[c] = (valid, seg)
    parts = [np.where(segs[c][0][:, None], segs[c][1], np.nan) for c, _ in coarse_layout()]
    flat, offs = [], [0]
    full = np.concatenate(parts, axis=1)
    keep = np.isfinite(full)
    flat = full[keep]
    offs = np.concatenate([[0], np.cumsum(keep.sum(axis=1))])
    anyv = keep.any(axis=1)
    cols["coarse_vector"] = pa.ListArray.from_arrays(pa.array(offs, pa.int32()), pa.array(flat, pa.float32()), mask=pa.array(~anyv))
    cols["clip_id"] = pa.array([f"clip-{i:08d}" for i in ids])
    cols["source_path"] = pa.array([f"/archive/replica{r}/{p}" for r, p in zip(rep, t.column("source_path").to_pylist())])
    schema = schema_with_metadata(SIGNATURE_SCHEMA, "signatures")
    for f in schema:  # an index cached before a nullable column was added (e.g. index_options): nulls
        if f.name not in cols and f.nullable:
            cols[f.name] = pa.nulls(len(ids), f.type)
    return pa.table([cols[f.name].cast(f.type) if not isinstance(cols[f.name], pa.ChunkedArray) else cols[f.name].cast(f.type)
                     for f in schema], schema=schema)


def write_replicated(base_table, n, path, rows_per_group=1000):
    import pyarrow.parquet as pq

    n0 = base_table.num_rows
    t = time.perf_counter()
    schema = None
    with pq.ParquetWriter(path, _table_chunk(base_table, 0, 1, n0).schema) as w:
        for a in range(0, n, rows_per_group):
            chunk = _table_chunk(base_table, a, min(n, a + rows_per_group), n0)
            schema = chunk.schema
            w.write_table(chunk, row_group_size=rows_per_group)
    return time.perf_counter() - t, os.path.getsize(path)


def writer_seconds_per_clip(base_table, n=300):
    """The sink's own writer (transforms/sinks.py: row dicts -> Parquet bytes) on n replicated rows."""
    from mocap_retrieval.schemas import SIGNATURE_SCHEMA, schema_with_metadata
    from mocap_retrieval.transforms.sinks import TableSpec, _parquet_bytes

    rows = _table_chunk(base_table, 0, n, base_table.num_rows).to_pylist()
    spec = TableSpec("signatures", schema_with_metadata(SIGNATURE_SCHEMA, "signatures"), sort_by=("source_path", "clip_id"))
    t = time.perf_counter()
    data = _parquet_bytes(rows, spec)
    return (time.perf_counter() - t) / n, len(data) / n


_MEM_CHILD = r"""
import json, resource, sys, time
import numpy as np
from mocap_retrieval.transforms.store import shard_specs
from mocap_retrieval.transforms.query import _ScoreShardFn
sys.path.insert(0, sys.argv[4])
from scale import noisy_queries
path, shard_size, norm = sys.argv[1], int(sys.argv[2]), json.load(open(sys.argv[3]))
import pyarrow.parquet as pq
specs = shard_specs([path], shard_size)
pick = sorted({0, len(specs) // 2, len(specs) - 1})
qs = noisy_queries(pq.ParquetFile(path).read_row_group(0), 5, seed=3)
t = time.perf_counter()
fn = _ScoreShardFn(norm, "default", 10, False, False, shortlist=200)  # the query job's DoFn, one bundle
fn.start_bundle()
for i in pick:
    fn.process((specs[i], 0), qs)
assert len(list(fn.finish_bundle())) == len(qs)  # one merged list per query and bundle
# VmHWM, not ru_maxrss: Linux carries the parent's ru_maxrss over fork + exec
hwm = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM:")][0]
print(json.dumps({"maxrss_mb": hwm / 1024, "shards": len(specs),
                  "scored": len(pick), "seconds": time.perf_counter() - t}))
"""


def bench_storage(base_table, norm, ns, shard_size, tmp):
    print(f"\n== 3. index size and build time; peak memory of one worker scoring shards of {shard_size} clips "
          "(subprocess, VmHWM; shards first, middle, last; 5 queries, K=200)")
    sec_clip, bytes_clip = writer_seconds_per_clip(base_table)
    print(f"  our sink's writer (row dicts -> Parquet, transforms/sinks.py): {sec_clip * 1000:.2f} ms/clip, {bytes_clip / 1e3:.1f} kB/clip")
    npath = os.path.join(tmp, "norm.json")
    with open(npath, "w") as f:
        json.dump(norm, f)
    written = {}
    print(f"  {'N':>9s} {'Parquet bytes':>14s} {'write s':>8s} {'writer est. s':>14s} {'worker peak MB':>15s}  notes")
    for n in ns:
        if n <= 100_000:
            path = os.path.join(tmp, f"sig-{n}.parquet")
            ws, size = write_replicated(base_table, n, path)
            written[n] = path
            out = subprocess.run([sys.executable, "-c", _MEM_CHILD, path, str(shard_size), npath, str(Path(__file__).parent)],
                                 capture_output=True, text=True, check=True)
            m = json.loads(out.stdout.strip().splitlines()[-1])
            note = f"measured ({m['shards']} shards, {m['scored']} scored in {m['seconds']:.0f} s)"
            print(f"  {n:9d} {size:14d} {ws:8.1f} {sec_clip * n:14.0f} {m['maxrss_mb']:15.0f}  {note}", flush=True)
            last = (n, size)
        else:
            size = last[1] / last[0] * n
            print(f"  {n:9d} {size:14.0f} {'-':>8s} {sec_clip * n:14.0f} {'-':>15s}  size extrapolated linearly from N={last[0]}", flush=True)
            if n > 100_000 and os.path.exists(written.get(last[0], "")) and last[0] < 100_000:
                pass
    return written


# ------------------------------------------------------------------------------------------------
# 4. 1 vs 2 workers


def _mocap_files(mocap: Path, n: int) -> list[str]:
    groups = [sorted(glob.glob(str(mocap / "cmu" / "*.bvh"))), sorted(glob.glob(str(mocap / "hdm05" / "*" / "*.amc"))),
              sorted(glob.glob(str(mocap / "utd_mhad" / "*.trc"))), sorted(glob.glob(str(mocap / "c3d" / "*.c3d")))]
    files = sorted(f for g in groups for f in g)  # the real mix (only 5 C3D marker files, the costly ones)
    return [files[i % len(files)] for i in range(n)]


def bench_workers_index(mocap: Path, n: int, tmp: str):
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.pipelines.index import IndexJob, run_index

    src = Path(tmp) / "in"
    for i, f in enumerate(_mocap_files(mocap, n)):
        sub = src / f"{i:05d}"
        sub.mkdir(parents=True)
        os.symlink(f, sub / os.path.basename(f))
        if f.endswith(".amc"):
            for asf in glob.glob(os.path.join(os.path.dirname(f), "*.asf")):
                os.symlink(asf, sub / os.path.basename(asf))
    times = {}
    for w in (1, 2):
        opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={w}"])
        t = time.perf_counter()
        s = run_index(IndexJob(inputs=[str(src / "**")], output=str(Path(tmp) / f"out{w}")), opts)
        times[w] = time.perf_counter() - t
        print(f"  index {s['signatures']} clips, {w} worker(s): {times[w]:.1f} s ({s['signatures'] / times[w]:.1f} clips/s)", flush=True)
    print(f"  index 2-worker speed-up: {times[1] / times[2]:.2f}x")
    return times, s["signatures"]


def bench_workers_query(base_table, norm, path, n_clips, n_queries, shard_size, K):
    import apache_beam as beam
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms.index_table import IndexTable
    from mocap_retrieval.transforms.query import RankQueries

    qs = noisy_queries(base_table, n_queries, seed=4)
    qs = [q.__class__(**{**q.__dict__, "signatures": {c: s for c, s in q.signatures.items() if c != "paper"}}) for q in qs]
    times = {}
    qpath = os.path.join(os.path.dirname(path), "queries.pickle")
    with open(qpath, "wb") as f:
        pickle.dump(qs, f)
    for w in (1, 2):
        opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={w}"])
        t = time.perf_counter()
        with beam.Pipeline(options=opts) as p:
            (queries_from_file(p, qpath, len(qs)) | RankQueries(IndexTable.from_files([path], normalization=norm), config="default",
                                                                 top_k=10, shard_size=shard_size, shortlist=K)
             | beam.combiners.Count.Globally() | beam.Map(lambda c: None))
        times[w] = time.perf_counter() - t
        print(f"  rank {n_queries} queries x {n_clips} clips (shards of {shard_size}, K={K}), {w} worker(s): {times[w]:.1f} s", flush=True)
    print(f"  query 2-worker speed-up: {times[1] / times[2]:.2f}x")
    return times


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", help="an index directory of the real data (default: built once into the cache)")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--max-n", type=int, default=1_000_000)
    ap.add_argument("--queries", type=int, default=10, help="queries for the latency / recall sweep")
    ap.add_argument("--recall-queries", type=int, default=60)
    ap.add_argument("--shard-size", type=int, default=20_000)
    ap.add_argument("--shortlist", type=int, default=None, help="K (default: DEFAULT_SHORTLIST)")
    ap.add_argument("--exact-budget", type=float, default=60.0, help="seconds of exact scoring per N before sampling shards")
    ap.add_argument("--skip-workers", action="store_true")
    ap.add_argument("--worker-queries", type=int, default=1000)
    ap.add_argument("--index-clips", type=int, default=2000)
    args = ap.parse_args()
    from mocap_retrieval.transforms.coarse import DEFAULT_SHORTLIST

    K = args.shortlist or DEFAULT_SHORTLIST
    t0 = time.perf_counter()
    index_dir = real_index(args)
    files, norm, table, base = load_real(index_dir)
    ns = [n for n in (1_000, 10_000, 100_000, 1_000_000) if n <= args.max_n]
    print(f"real index {index_dir}: {len(base)} clips; {os.cpu_count()} cores; numpy {np.__version__}; default K = {K}")
    bench_real_recall(base, table, args.recall_queries)
    bench_sweep(base, table, ns, args.queries, args.shard_size, K, args.exact_budget)
    tmp = tempfile.mkdtemp(prefix="mocap-scale-", dir=str(cache_dir(args.cache)))
    try:
        written = bench_storage(table, norm, [n for n in ns if n <= 100_000] + [n for n in ns if n > 100_000], 1000, tmp)
        if not args.skip_workers:
            print("\n== 4. DirectRunner multi_processing, --direct_num_workers=1 vs 2")
            with tempfile.TemporaryDirectory(dir=tmp) as t2:
                bench_workers_index(Path(args.shared) / "data" / "mocap", args.index_clips, t2)
            nq = max(written) if written else None
            if nq:
                bench_workers_query(table, norm, written[nq], nq, args.worker_queries, max(1000, nq // 8), K)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s; peak memory of this process "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
