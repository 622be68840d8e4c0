"""Matching on 1 vs 2 workers (DirectRunner multi_processing): work units of whole shards (one
query batch, what main shipped) against (shard x query batch) units (`auto_query_batches`), side
by side in one run, on the same replicated index and queries.

The index: the real signatures of ../shared/data/mocap (indexed once into the bench cache, as
bench/scale.py does), replicated to --clips N with 1 % feature noise (bench/scale.py
`write_replicated`), one Parquet file; shards of --shard-size clips (default max(1000, N // 8),
as scale.py section 4). Queries: --queries real clips with their own 1 % noise, "default"
configuration, coarse shortlist K (transforms/coarse.py DEFAULT_SHORTLIST), top 10.

    python bench/matching_workers.py [--clips 20000] [--queries 400] [--cache DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared  # noqa: E402
from scale import load_real, noisy_queries, real_index, write_replicated  # noqa: E402


def run(path, n_clips, queries, norm, shard_size, K, workers, batches):
    import apache_beam as beam
    from apache_beam.options.pipeline_options import PipelineOptions

    from mocap_retrieval.transforms.index_table import IndexTable
    from mocap_retrieval.transforms.query import RankQueries

    opts = PipelineOptions(["--direct_running_mode=multi_processing", f"--direct_num_workers={workers}"])
    t = time.perf_counter()
    with beam.Pipeline(options=opts) as p:
        (p | beam.Create(queries, reshuffle=False)
         | RankQueries(IndexTable.from_files([path], normalization=norm), config="default", top_k=10, shard_size=shard_size,
                       shortlist=K, force_mode="sharded", query_batches=batches)
         | beam.combiners.Count.Globally() | beam.Map(lambda c: None))  # fmt: skip
    return time.perf_counter() - t


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", help="an index directory of the real data (default: built once into the cache)")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--clips", type=int, default=20_000)
    ap.add_argument("--queries", type=int, default=400)
    ap.add_argument("--shard-size", type=int, default=None)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args(argv)
    from mocap_retrieval.transforms.coarse import DEFAULT_SHORTLIST
    from mocap_retrieval.transforms.query import auto_query_batches
    from mocap_retrieval.transforms.store import shard_specs

    index_dir = real_index(args)
    _, norm, table, _ = load_real(index_dir)
    qs = noisy_queries(table, args.queries, seed=4)
    qs = [q.__class__(**{**q.__dict__, "signatures": {c: s for c, s in q.signatures.items() if c != "paper"}}) for q in qs]
    shard_size = args.shard_size or max(1000, args.clips // 8)
    with tempfile.TemporaryDirectory(prefix="mocap-workers-", dir=str(cache_dir(args.cache))) as tmp:
        path = os.path.join(tmp, "signatures-0.parquet")
        write_replicated(table, args.clips, path)
        n_shards = len(shard_specs([path], shard_size))
        auto = auto_query_batches(n_shards)
        print(f"{args.queries} queries x {args.clips} clips, {n_shards} shards of <= {shard_size}, K = {DEFAULT_SHORTLIST}, "
              f"{os.cpu_count()} cores; wall seconds, best of {args.repeats}")
        times = {}
        for _ in range(args.repeats):
            for batches, label in ((1, "whole shards (main)"), (auto, f"shard x {auto} query batches")):
                for w in (1, 2):
                    dt = run(path, args.clips, qs, norm, shard_size, DEFAULT_SHORTLIST, w, batches)
                    key = (label, w)
                    times[key] = min(times.get(key, float("inf")), dt)
                    print(f"  {label:28s} workers={w}: {dt:6.1f} s", flush=True)
        for label in dict.fromkeys(k[0] for k in times):
            t1, t2 = times[(label, 1)], times[(label, 2)]
            print(f"{label:28s}: 1 worker {t1:6.1f} s, 2 workers {t2:6.1f} s -> 2-worker speed-up {t1 / t2:.2f}x "
                  f"(target >= 1.85x: {'met' if t1 / t2 >= 1.85 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
