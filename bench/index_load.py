"""Loading a whole signature table for ranking, the whole-index query path's one load per worker
(`RankQueries` when the table has at most --shard-size rows, and the streaming ranker), side by
side in fresh processes, alternated --repeats times:

- general: `StoredIndex(read_tables(files))`, how the query workers loaded it before (the Arrow
  table of every column, then its reordered copy for tables not stored in clip order, then the
  packed arrays);
- streamed: `store.read_stored_files(files)`, how they load it now (the small columns, then the
  signatures and coarse vectors copied to their places; tests/test_stored_shard.py checks that
  both give the same index).

Each in the memory setting the query DoFn gives its worker (`_worker_memory.use_small_pages`,
`--huge-pages` leaves numpy's and Arrow's defaults). Printed: wall, user and system CPU seconds,
peak RSS. The table: the real signatures of ../shared/data/mocap (indexed once into the bench
cache, as bench/scale.py does) replicated to --clips with 1 % feature noise, one Parquet file in
the cache (kept for later runs); stored in clip order, as bench/scale.py writes it, so the
general path's reorder copy is not even needed here.

    python bench/index_load.py [--clips 20000] [--repeats 2] [--cache DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pickle
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared, load_average  # noqa: E402
from scale import load_real, real_index, write_replicated  # noqa: E402

_LOAD = r"""
import pickle, resource, sys, time
from mocap_retrieval.transforms import store
from mocap_retrieval.transforms._worker_memory import use_small_pages
mode, path, npath, small = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "small"
if small:
    use_small_pages()
norm = pickle.load(open(npath, "rb"))
r0, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
if mode == "general":
    stored = store.StoredIndex(store.read_tables([path]), norm)
else:
    stored = store.read_stored_files([path], norm)
dt, r1 = time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF)
print(dt, r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime, r1.ru_maxrss / 1024, len(stored))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--index", help="an index directory of the real data (default: built once into the cache)")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--clips", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--huge-pages", action="store_true", help="leave numpy's and Arrow's allocators as they are")
    args = ap.parse_args(argv)
    print(f"load average at start: {load_average()} ({os.cpu_count()} cores)", flush=True)
    index_dir = real_index(args)
    _, norm, table, _ = load_real(index_dir)
    with open(os.path.join(index_dir, "_table.json"), "rb") as f:
        key = hashlib.sha1(f.read() + f"{args.clips}".encode()).hexdigest()[:12]
    path = str(cache_dir(args.cache) / f"index-load-{args.clips}-{key}.parquet")
    if not os.path.exists(path):
        seconds, size = write_replicated(table, args.clips, path + ".part")
        os.replace(path + ".part", path)
        print(f"replicated table of {args.clips} clips written ({seconds:.0f} s, {size / 2**30:.2f} GiB)", flush=True)
    npath = path + ".normalization.pickle"
    with open(npath, "wb") as f:
        pickle.dump(norm, f)
    with open(path, "rb") as f:  # the file in the page cache for both (reading it from disk is not the load)
        while f.read(1 << 24):
            pass
    memory = "huge" if args.huge_pages else "small"
    print(f"{args.clips} clips, {os.path.getsize(path) / 2**30:.2f} GiB; worker memory: "
          f"{'numpy/Arrow defaults' if args.huge_pages else 'use_small_pages (as the query DoFns)'}", flush=True)
    got = {"general": [], "streamed": []}
    for r in range(args.repeats):
        for mode in ("general", "streamed"):
            out = subprocess.run([sys.executable, "-c", _LOAD, mode, path, npath, memory], capture_output=True, text=True)
            if out.returncode:
                raise SystemExit(f"{mode} load failed: {out.stderr.strip().splitlines()[-1:]}")
            dt, user, system, rss, n = out.stdout.split()
            got[mode].append(float(dt))
            print(f"  repeat {r + 1} {mode:8s}: {float(dt):6.2f} s wall, {float(user):5.2f} user + {float(system):5.2f} system CPU s, "
                  f"peak RSS {float(rss):6.0f} MB, {n} clips (load {load_average()})", flush=True)
    print("streamed vs general, wall: " + ", ".join(f"{g / s:.1f}x" for g, s in zip(got["general"], got["streamed"])))
    os.remove(npath)
    return 0


if __name__ == "__main__":
    sys.exit(main())
