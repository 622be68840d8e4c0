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
on a busy machine the 2-worker ratio is not the machine's. The table's file is read through once
before the runs, so that they read it from the page cache (a run after a pause otherwise reads
part of a 7 GB table from disk, which this VM's page cache does not keep).

With `--trace`, each run also prints per worker process its work units, when the first one
started and the last one ended (seconds after the pipeline was started) and their CPU seconds
(the query job's DoFn, subclassed here to time `_score`; the printed times come after the
run's line); `--profile-units` adds, per process, the functions its first unit spends more
self time in than its second (cProfile of both: what a worker process pays once).

With `--contention SHARDS` the pipelines are not run: instead one process scores SHARDS shards
against every query alone, then two such processes at once (the scoring calls the DoFn makes,
no Beam), and a fresh process first-touches 256 MiB alone and two at once, with numpy's
huge-page advice (madvise) on and off; user and system CPU seconds apart, --repeats times.
Whether the same work costs more CPU when both vCPUs run it, and in user or in system time.

    python bench/matching_workers.py [--clips 10000] [--queries 200] [--batches 4] [--trace] [--cache DIR]
    python bench/matching_workers.py --queries 1000 --contention 3 --repeats 2
    python bench/matching_workers.py --queries 1000 --compare-with /work/main/.venv/bin/python --repeats 2

`--compare-with PYTHON` scores the same shards x queries (the DoFn's calls, no Beam) with this
checkout and with another installation's Python, alternately: results compared exactly, CPU
seconds of each side by side.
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


def _traced_score_fn(trace_dir: str, profile: bool = False, huge_pages: bool = False):
    """The query job's shard DoFn, writing one line per work unit (start, end, CPU seconds) to
    a file per worker process (made here so that it is pickled by value)."""
    from mocap_retrieval.transforms import query

    class _Traced(query._ScoreShardFn):
        numpy_huge_pages = huge_pages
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


_UNIT = r"""
import os, pickle, resource, sys
import numpy as np
if sys.argv[5] == "off":  # numpy's madvise(MADV_HUGEPAGE) of large arrays
    np._core.multiarray._set_madvise_hugepage(False)
from mocap_retrieval.transforms.query import rank_candidates
from mocap_retrieval.transforms.store import StoredIndex, read_shard, shard_specs
path, qpath, shard_size, shards = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
with open(qpath, "rb") as f:
    queries = pickle.load(f)
with open(qpath + ".normalization", "rb") as f:
    norm = pickle.load(f)
r0 = resource.getrusage(resource.RUSAGE_SELF)
from mocap_retrieval.transforms import store
for spec in shard_specs([path], shard_size)[:shards]:
    if hasattr(store, "read_stored_shard"):  # as the scoring DoFn builds a shard (installations before it: the general path)
        stored = store.read_stored_shard(spec, norm, store.open_shard_file, ["canonical", "generic"])
    else:
        stored = StoredIndex(read_shard(spec, configs=["canonical", "generic"]), norm)
    for q in queries:
        rank_candidates(stored, q, "default", 10, False, False, int(sys.argv[6]), None)
    del stored
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime, r1.ru_minflt - r0.ru_minflt)
"""

# One scoring process's results and CPU seconds, for --compare-with (any installed version:
# only rank_candidates, read_shard and StoredIndex, whose signatures have not changed)
_RESULTS = _UNIT.replace("    for q in queries:\n        rank_candidates(", "    for q in queries:\n        got.append(rank_candidates(") \
    .replace(", int(sys.argv[6]), None)\n", ", int(sys.argv[6]), None))\n") \
    .replace("r0 = resource.getrusage", "got = []\nr0 = resource.getrusage") \
    .replace("print(r1.ru_utime", "pickle.dump(got, open(sys.argv[7], 'wb'))\nprint(r1.ru_utime")


def compare_with(python: str, path, qpath, shard_size, K, shards: int, repeats: int, tmp: str) -> bool:
    """The same scoring (shards x every query, the DoFn's calls) by this checkout and by another
    installation's Python (e.g. the main branch's venv), alternated `repeats` times: results
    compared exactly (distances, ids, order), CPU seconds side by side."""
    import subprocess

    outs = {}
    for r in range(repeats):
        for name, exe in (("this", sys.executable), ("other", python)):
            out = os.path.join(tmp, f"results-{name}.pickle")
            got = subprocess.run([exe, "-c", _RESULTS, path, qpath, str(shard_size), str(shards), "off", str(K), out],
                                 capture_output=True, text=True, cwd=tmp)
            if got.returncode:
                raise SystemExit(f"{exe}: scoring failed: {got.stderr.strip().splitlines()[-1:]}")
            u, st, _ = got.stdout.split()
            with open(out, "rb") as f:
                outs[name] = pickle.load(f)
            print(f"  repeat {r + 1} {name:5s} ({exe}): {float(u):.2f} user + {float(st):.2f} system CPU s "
                  f"(load {load_average()})", flush=True)
    same = outs["this"] == outs["other"]
    print(f"results identical to {python}'s: {same} ({len(outs['this'])} query x shard lists, "
          f"{sum(len(c or ()) for c in outs['this'])} rows)")
    return same


_TOUCH = r"""
import resource, sys
import numpy as np
if sys.argv[1] == "off":
    np._core.multiarray._set_madvise_hugepage(False)
r0 = resource.getrusage(resource.RUSAGE_SELF)
x = np.ones(256 << 17)  # 256 MiB, touched for the first time by this process
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime, r1.ru_minflt - r0.ru_minflt)
"""


def _children(script: str, args: list[str], copies: int) -> list[tuple[float, float, int]]:
    """(user s, system s, minor faults) of `copies` processes of `script` started at once."""
    import subprocess

    procs = [subprocess.Popen([sys.executable, "-c", script, *args], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                              text=True) for _ in range(copies)]
    out = []
    for proc in procs:
        got, _ = proc.communicate()
        if proc.returncode:
            raise SystemExit(f"contention child failed (exit {proc.returncode})")
        u, st, flt = got.split()
        out.append((float(u), float(st), int(flt)))
    return out


def contention(path, qpath, shard_size, K, shards: int, repeats: int) -> None:
    """Is the same scoring work dearer when both vCPUs run it? One process scoring `shards`
    shards against every query alone, then two such processes at once (no Beam: the DoFn's
    own calls), user and system CPU seconds apart; then a fresh process first touching 256 MiB
    alone and two at once, with numpy's huge-page advice on and off. Alternated `repeats`
    times; every run printed with the load."""
    print(f"contention: {shards} shard(s) x every query per process, then 256 MiB first touched; user / system CPU s, "
          "minor faults", flush=True)
    for r in range(repeats):
        for huge in ("on", "off"):
            solo = _children(_UNIT, [path, qpath, str(shard_size), str(shards), huge, str(K)], 1)
            pair = _children(_UNIT, [path, qpath, str(shard_size), str(shards), huge, str(K)], 2)
            print(f"  scoring, huge pages {huge:3s} (load {load_average()}): alone " + _fmt(solo) + "; two at once "
                  + ", ".join(_fmt([p]) for p in pair) + f"; CPU two/alone {_ratio(pair, solo):.2f}x", flush=True)
        for huge in ("on", "off"):
            solo, pair = _children(_TOUCH, [huge], 1), _children(_TOUCH, [huge], 2)
            print(f"  first touch of 256 MiB, huge pages {huge:3s} (load {load_average()}): alone " + _fmt(solo)
                  + "; two at once " + ", ".join(_fmt([p]) for p in pair), flush=True)


def _fmt(runs) -> str:
    u, st, flt = runs[0]
    return f"{u:.2f} / {st:.2f} s ({flt} faults)"


def _ratio(pair, solo) -> float:
    return sum(u + st for u, st, _ in pair) / 2 / max(1e-9, sum(u + st for u, st, _ in solo))


def run(path, qpath, n_queries, norm, shard_size, K, workers, batches, out, trace_dir=None, profile=False, huge_pages=False):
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
        query._ScoreShardFn = _traced_score_fn(trace_dir, profile, huge_pages)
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
    ap.add_argument("--keep-table", action="store_true",
                    help="keep the replicated table in the cache (~75 kB per clip) and reuse it in later runs of the same --clips")
    ap.add_argument("--trace", action="store_true",
                    help="per worker process: work units, when the first started, when the last ended, scoring CPU seconds")
    ap.add_argument("--profile-units", action="store_true",
                    help="with --trace: cProfile each worker process's first two units, print what the first costs more")
    ap.add_argument("--numpy-huge-pages", action="store_true",
                    help="with --trace: the scoring workers leave numpy's huge-page advice on (as before it was turned off)")
    ap.add_argument("--compare-with", metavar="PYTHON",
                    help="instead of the pipelines: score --contention SHARDS (default 2) shards x every query with this "
                         "checkout and with PYTHON (another installation, e.g. /work/main/.venv/bin/python): results "
                         "compared exactly, CPU seconds side by side (--repeats times)")
    ap.add_argument("--contention", type=int, default=0, metavar="SHARDS",
                    help="instead of the pipelines: SHARDS shards x every query scored in one process alone and in two "
                         "at once (no Beam), and a fresh 256 MiB first touch, user and system CPU apart (--repeats times)")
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
        if args.keep_table:  # the replicated table kept in the cache, keyed by N and the real index's generation
            import hashlib

            with open(os.path.join(index_dir, "_table.json"), "rb") as f:
                key = hashlib.sha1(f.read() + f"{args.clips}".encode()).hexdigest()[:12]
            path = str(cache_dir(args.cache) / f"matching-workers-{args.clips}-{key}.parquet")
        if not os.path.exists(path):
            t_write = time.perf_counter()
            write_replicated(table, args.clips, path + ".part")
            os.replace(path + ".part", path)
            print(f"replicated table of {args.clips} clips written ({time.perf_counter() - t_write:.0f} s, "
                  f"{os.path.getsize(path) / 2**30:.1f} GiB)", flush=True)
        t_cache = time.perf_counter()
        with open(path, "rb") as f:  # the table's file into the page cache: every run reads it from memory, not disk
            while f.read(1 << 24):
                pass
        print(f"table file read through once ({os.path.getsize(path) / 2**30:.2f} GiB, {time.perf_counter() - t_cache:.1f} s: "
              "the page cache holds it for the runs)", flush=True)
        qpath = os.path.join(tmp, "queries.pickle")
        with open(qpath, "wb") as f:
            pickle.dump(qs, f)
        n_shards = len(shard_specs([path], shard_size))
        print(f"numba cache filled in a separate process ({warm_kernel_cache(path, qpath, norm, DEFAULT_SHORTLIST):.1f} s)",
              flush=True)
        if args.compare_with:
            same = compare_with(args.compare_with, path, qpath, shard_size, DEFAULT_SHORTLIST, args.contention or 2,
                                args.repeats, tmp)
            print(f"load average at end: {load_average()}; whole bench {time.perf_counter() - t_all:.0f} s")
            return 0 if same else 1
        if args.contention:
            contention(path, qpath, shard_size, DEFAULT_SHORTLIST, args.contention, args.repeats)
            print(f"load average at end: {load_average()}; whole bench {time.perf_counter() - t_all:.0f} s")
            return 0
        print(f"{args.queries} queries x {args.clips} clips, {n_shards} shards of <= {shard_size}, K = {DEFAULT_SHORTLIST}; "
              f"wall seconds; {args.repeats} repeat(s), each 1 then 2 workers, every one reported", flush=True)
        empty = {}
        variants = [(None, "auto units")] + [(b, f"{b} query batches") for b in args.batches]
        times, cpus, rows, same = {}, {}, {}, True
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
                                            trace_dir, args.profile_units, args.numpy_huge_pages)
                    with open(out, "rb") as f:
                        rows[(label, w)] = pickle.load(f)
                    same = same and rows[(label, w)] == rows.setdefault("first", rows[(label, w)])
                    times.setdefault((label, w), []).append(dt)
                    cpus.setdefault((label, w), []).append(cpu)
                    b = batches or auto_query_batches(n_shards, w)
                    print(f"  {label:18s} workers={w}: {dt:6.1f} s wall, {cpu:6.1f} s worker CPU, {b} batch(es), "
                          f"{counters.get('work_units', 0)} units, {counters.get('shards', 0)} shard reads, "
                          f"{len(rows[(label, w)])} result rows (load {load_average()})", flush=True)
        first = rows["first"]
        for _, label in variants:
            met = 0
            for r, (t1, t2, c1, c2) in enumerate(zip(times[(label, 1)], times[(label, 2)], cpus[(label, 1)], cpus[(label, 2)])):
                met += t1 / t2 >= 1.85
                print(f"{label:18s} repeat {r + 1}: 1 worker {t1:6.1f} s, 2 workers {t2:6.1f} s -> 2-worker speed-up "
                      f"{t1 / t2:.2f}x (target >= 1.85x: {'met' if t1 / t2 >= 1.85 else 'NOT met'}); worker CPU {c1:.1f} vs "
                      f"{c2:.1f} s ({c2 / max(1e-9, c1):.2f}x); beyond the empty pipeline's {empty[1]:.1f} / {empty[2]:.1f} s: "
                      f"{(t1 - empty[1]) / max(1e-9, t2 - empty[2]):.2f}x")
            print(f"{label:18s}: target met in {met} of {len(times[(label, 1)])} repeat(s)")
        print(f"rankings identical across every run: {same} ({len(first)} rows)")
    print(f"load average at end: {load_average()}; whole bench {time.perf_counter() - t_all:.0f} s")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
