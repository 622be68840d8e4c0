"""Sharded matching on 1 vs 2 workers (DirectRunner multi_processing), side by side in one run,
on the same replicated index and queries; the rankings of the two runs are compared row by row.

The index: the real signatures of ../shared/data/mocap (indexed once into the bench cache, as
bench/scale.py does), replicated to --clips N with 1 % feature noise (bench/scale.py
`write_replicated`), one Parquet file; shards of --shard-size clips (default max(1000, N // 8),
as scale.py section 4). Queries: --queries real clips with their own 1 % noise, "default"
configuration, coarse shortlist K (transforms/coarse.py DEFAULT_SHORTLIST), top 10. Work units
as RankQueries picks them for the run's worker count (`auto_query_batches`); `--batches B`
adds runs with B query batches per shard forced, for comparison.

The queries enter each pipeline from a pickle file read by the first stage (`queries_from_file`):
a `beam.Create` of the 200 Query objects (8.7 MB pickled) takes 26 s (1 worker) / 36 s (2
workers) in a pipeline of that Create and a Count alone on this runner (measured at load ~4),
which is not matching, and was in the wall times of the earlier version of this bench. Printed besides
each wall time: the CPU seconds of the worker processes (user + sys; 2 busy workers use about
twice the wall time), the shard reads and work units (the DoFn's counters), and, before each
run, the wall time of an empty pipeline at the same worker count (the runner's start-up: worker
processes, imports, stages), with the ratio of the times beyond it (a diagnostic; the target is
on the whole wall time). The load (`uptime`) is printed at start, with every run and at the end:
on a busy machine the 2-worker ratio is not the machine's.

With `--trace`, each run also prints per worker process its work units, when the first one
started and the last one ended (seconds after the pipeline was started) and their CPU seconds
(the query job's DoFn, subclassed here to time `_score`; the printed times come after the
run's line); `--profile-units` adds, per process, the functions its first unit spends more
self time in than its second (cProfile of both: what a worker process pays once).

    python bench/matching_workers.py [--clips 10000] [--queries 200] [--batches 4] [--trace] [--cache DIR]
"""

from __future__ import annotations

import argparse
import os
import pickle
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared, load_average  # noqa: E402
from scale import load_real, noisy_queries, queries_from_file, real_index, write_replicated  # noqa: E402


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def empty_pipeline(workers: int) -> float:
    import apache_beam as beam
    from apache_beam.options.pipeline_options import PipelineOptions

    opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={workers}"])
    t = time.perf_counter()
    with beam.Pipeline(options=opts) as p:
        p | beam.Create(list(range(10)), reshuffle=False) | beam.combiners.Count.Globally() | beam.Map(lambda c: None)
    return time.perf_counter() - t


def _traced_score_fn(trace_dir: str, profile: bool = False):
    """The query job's shard DoFn, writing one line per work unit (start, end, CPU seconds) to
    a file per worker process (made here so that it is pickled by value)."""
    from mocap_retrieval.transforms import query

    class _Traced(query._ScoreShardFn):
        def process(self, unit, queries):
            if not self._pending:  # when the bundle's first unit (with the side input) arrived
                with open(os.path.join(trace_dir, f"arrive-{os.getpid()}.txt"), "a") as f:
                    f.write(f"{time.time():.3f}\n")
            return super().process(unit, queries)

        def _score(self, spec, batch, queries):
            t0, r0 = time.time(), resource.getrusage(resource.RUSAGE_THREAD)
            prof = None
            done = getattr(self, "_profiled", 0)
            if profile and done < 2:  # the process's first two units, profiled
                import cProfile

                self._profiled, prof = done + 1, cProfile.Profile()
                prof.enable()
            out = list(super()._score(spec, batch, queries))
            if prof is not None:
                prof.disable()
                prof.dump_stats(os.path.join(trace_dir, f"unit-{done + 1}-{os.getpid()}.prof"))
            r1 = resource.getrusage(resource.RUSAGE_THREAD)  # this thread's: not the runner's gRPC threads
            user, system = r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime
            with open(os.path.join(trace_dir, f"worker-{os.getpid()}.txt"), "a") as f:
                f.write(f"{t0:.3f} {time.time():.3f} {user + system:.3f} {spec.start} {batch} {len(out)} {system:.3f}\n")
            yield from out

    return _Traced


def _print_trace(trace_dir: str, t_start: float, t_end: float) -> None:
    for name in sorted(os.listdir(trace_dir)):
        if not name.startswith("worker-"):
            continue
        with open(os.path.join(trace_dir, name)) as f:
            units = [tuple(map(float, line.split())) for line in f if line.strip()]
        arrive = os.path.join(trace_dir, name.replace("worker-", "arrive-"))
        got = ""
        if os.path.exists(arrive):
            with open(arrive) as f:
                got = f"units with the queries received at +{float(f.readline()) - t_start:.1f} s, "
        if units:
            print(f"    {name}: {len(units)} units, {got}first starts at +{units[0][0] - t_start:.1f} s, last ends at "
                  f"+{max(u[1] for u in units) - t_start:.1f} s (pipeline done at +{t_end - t_start:.1f} s), "
                  f"scoring CPU {sum(u[2] for u in units):.1f} s (of it system {sum(u[6] for u in units):.1f} s)", flush=True)
            print("      units (shard start row/batch: CPU s (system), queries): " + ", ".join(
                f"{int(u[3])}/{int(u[4])}: {u[2]:.1f} s ({u[6]:.1f}), {int(u[5])}" for u in units), flush=True)


def _print_unit_profiles(trace_dir: str, top: int = 6) -> None:
    """Per worker process: the functions whose self time differs most between its first and
    second unit (cProfile of both; what a process pays once)."""
    import glob
    import pstats

    for first in sorted(glob.glob(os.path.join(trace_dir, "unit-1-*.prof"))):
        second = first.replace("unit-1-", "unit-2-")
        if not os.path.exists(second):
            continue
        a, b = ({f"{k[0].split('/')[-1]}:{k[2]}": v[2] for k, v in pstats.Stats(f).stats.items()} for f in (first, second))
        diff = sorted(((a.get(k, 0) - b.get(k, 0), k) for k in set(a) | set(b)), reverse=True)[:top]
        print(f"    {os.path.basename(first)[7:-5]}: first unit minus second, self seconds: "
              + ", ".join(f"{k} +{d:.2f}" for d, k in diff), flush=True)


_WARM = r"""
import pickle, sys
from mocap_retrieval.transforms.query import rank_candidates
from mocap_retrieval.transforms.store import StoredIndex, read_shard, shard_specs
path, qpath, K = sys.argv[1], sys.argv[2], int(sys.argv[3])
with open(sys.argv[4], "rb") as f:
    norm = pickle.load(f)
with open(qpath, "rb") as f:
    queries = pickle.load(f)[:3]
stored = StoredIndex(read_shard(shard_specs([path], 2 * K)[0], configs=["canonical", "generic"]), norm)
for q in queries:
    rank_candidates(stored, q, "default", 10, False, False, K, None)
"""


def warm_kernel_cache(path, qpath, norm, K) -> float:
    """Fills numba's on-disk cache in a separate process (the first run after an install or an
    edit of _kernels.py compiles for seconds, inside whichever timed run comes first; a nightly
    job finds the cache filled): a few queries ranked against a small shard. Wall seconds."""
    import subprocess

    npath = qpath + ".normalization"
    with open(npath, "wb") as f:
        pickle.dump(norm, f)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", _WARM, path, qpath, str(K), npath], check=True, capture_output=True)
    return time.perf_counter() - t


def run(path, qpath, n_queries, norm, shard_size, K, workers, batches, out, trace_dir=None, profile=False):
    """(wall s, worker CPU s, {counter: value}); the result rows go to `out` as a sorted list;
    with `trace_dir`, per-worker unit times are printed."""
    import apache_beam as beam
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms import query
    from mocap_retrieval.transforms.index_table import IndexTable
    from mocap_retrieval.transforms.query import NAMESPACE, RESULT, RankQueries

    def dump(rows):
        with open(out, "wb") as f:
            pickle.dump(sorted(rows), f)

    opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={workers}"])
    cpu, t, t_epoch = _children_cpu(), time.perf_counter(), time.time()
    p = beam.Pipeline(options=opts)
    real = query._ScoreShardFn
    if trace_dir:
        for name in os.listdir(trace_dir):
            os.remove(os.path.join(trace_dir, name))
        query._ScoreShardFn = _traced_score_fn(trace_dir, profile)
    try:
        (queries_from_file(p, qpath, n_queries)
         | RankQueries(IndexTable.from_files([path], normalization=norm), config="default", top_k=10, shard_size=shard_size,
                       shortlist=K, force_mode="sharded", query_batches=batches)
         | beam.Filter(lambda kr: kr[0] == RESULT)
         | beam.Map(lambda kr: (kr[1]["query_id"], kr[1]["rank"], kr[1]["clip_id"], kr[1]["clip_path"], kr[1]["distance"]))
         | beam.combiners.ToList() | beam.Map(dump))  # fmt: skip
    finally:
        query._ScoreShardFn = real
    result = p.run()
    result.wait_until_finish()
    dt, dcpu = time.perf_counter() - t, _children_cpu() - cpu
    if trace_dir:
        _print_trace(trace_dir, t_epoch, t_epoch + dt)
        if profile:
            _print_unit_profiles(trace_dir)
    counters = {}
    for c in result.metrics().query(beam.metrics.MetricsFilter().with_namespace(NAMESPACE))["counters"]:
        counters[c.key.metric.name] = counters.get(c.key.metric.name, 0) + c.committed
    return dt, dcpu, counters


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", help="an index directory of the real data (default: built once into the cache)")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--clips", type=int, default=10_000)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--shard-size", type=int, default=None)
    ap.add_argument("--batches", type=int, action="append", default=[], help="also run with B query batches per shard forced")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--trace", action="store_true",
                    help="per worker process: work units, when the first started, when the last ended, scoring CPU seconds")
    ap.add_argument("--profile-units", action="store_true",
                    help="with --trace: cProfile each worker process's first two units, print what the first costs more")
    args = ap.parse_args(argv)
    from mocap_retrieval.transforms.coarse import DEFAULT_SHORTLIST
    from mocap_retrieval.transforms.query import auto_query_batches
    from mocap_retrieval.transforms.store import shard_specs

    print(f"load average at start: {load_average()} ({os.cpu_count()} cores)", flush=True)
    t_all = time.perf_counter()
    index_dir = real_index(args)
    _, norm, table, _ = load_real(index_dir)
    qs = noisy_queries(table, args.queries, seed=4)
    qs = [q.__class__(**{**q.__dict__, "signatures": {c: s for c, s in q.signatures.items() if c != "paper"}}) for q in qs]
    shard_size = args.shard_size or max(1000, args.clips // 8)
    with tempfile.TemporaryDirectory(prefix="mocap-workers-", dir=str(cache_dir(args.cache))) as tmp:
        path = os.path.join(tmp, "signatures-0.parquet")
        write_replicated(table, args.clips, path)
        qpath = os.path.join(tmp, "queries.pickle")
        with open(qpath, "wb") as f:
            pickle.dump(qs, f)
        n_shards = len(shard_specs([path], shard_size))
        print(f"numba cache filled in a separate process ({warm_kernel_cache(path, qpath, norm, DEFAULT_SHORTLIST):.1f} s)",
              flush=True)
        print(f"{args.queries} queries x {args.clips} clips, {n_shards} shards of <= {shard_size}, K = {DEFAULT_SHORTLIST}; "
              f"wall seconds, best of {args.repeats}", flush=True)
        empty = {}
        variants = [(None, "auto units")] + [(b, f"{b} query batches") for b in args.batches]
        times, rows = {}, {}
        for _ in range(args.repeats):
            for batches, label in variants:
                for w in (1, 2):
                    e = empty_pipeline(w)
                    empty[w] = min(empty.get(w, float("inf")), e)
                    print(f"  empty pipeline     workers={w}: {e:6.1f} s wall (worker start-up and stages)", flush=True)
                    out = os.path.join(tmp, f"rows-{w}-{batches}.pickle")
                    trace_dir = None
                    if args.trace:
                        trace_dir = os.path.join(tmp, "trace")
                        os.makedirs(trace_dir, exist_ok=True)
                    dt, cpu, counters = run(path, qpath, args.queries, norm, shard_size, DEFAULT_SHORTLIST, w, batches, out,
                                            trace_dir, args.profile_units)
                    with open(out, "rb") as f:
                        rows[(label, w)] = pickle.load(f)
                    times[(label, w)] = min(times.get((label, w), float("inf")), dt)
                    b = batches or auto_query_batches(n_shards, w)
                    print(f"  {label:18s} workers={w}: {dt:6.1f} s wall, {cpu:6.1f} s worker CPU, {b} batch(es), "
                          f"{counters.get('work_units', 0)} units, {counters.get('shards', 0)} shard reads, "
                          f"{len(rows[(label, w)])} result rows (load {load_average()})", flush=True)
        first = rows[(variants[0][1], 1)]
        same = all(r == first for r in rows.values())
        for _, label in variants:
            t1, t2 = times[(label, 1)], times[(label, 2)]
            print(f"{label:18s}: 1 worker {t1:6.1f} s, 2 workers {t2:6.1f} s -> 2-worker speed-up {t1 / t2:.2f}x "
                  f"(target >= 1.85x: {'met' if t1 / t2 >= 1.85 else 'NOT met'}); beyond the empty pipeline's "
                  f"{empty[1]:.1f} / {empty[2]:.1f} s: {(t1 - empty[1]) / max(1e-9, t2 - empty[2]):.2f}x")
        print(f"rankings identical across every run: {same} ({len(first)} rows)")
    print(f"load average at end: {load_average()}; whole bench {time.perf_counter() - t_all:.0f} s")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
