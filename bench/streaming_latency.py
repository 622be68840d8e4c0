"""Landing-to-committed latency of `index --watch`: seconds from a file landing in the watched
folder (an atomic rename, as a finished upload or `gsutil cp` appears) to the moment a reader that
goes through `_table.json` sees its row.

The real command runs in a subprocess (DirectRunner, driver form) on a temporary folder that
already holds --base real clips of ../shared/data/mocap (indexed before timing starts, so each
commit also carries the existing table along). Then --bursts bursts of --burst-size further
real clips land, --gap seconds apart. A reader polls `_table.json` every 20 ms and notes when
each landed file's rows first appear. For comparison, the same landing is timed with a
cron-style `index --incremental` run started right after the landing (its process start, the
incremental pass and the commit: the best case of a scheduled re-index, before any wait for
the schedule).

    python bench/streaming_latency.py [--poll-interval 1] [--commit-interval 5] [--bursts 4]
        [--burst-size 5] [--gap 7] [--base 40] [--clips 'cmu/*.bvh' | 'utd_mhad/*.trc'] [--shared DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared  # noqa: E402

CLI = [sys.executable, "-m", "mocap_retrieval.pipelines.cli"]


def _clips(shared: Path, n: int, pattern: str) -> list[Path]:
    """Real single-file clips matching `pattern` under data/mocap, in a fixed order."""
    mocap = shared / "data" / "mocap"
    found = sorted(mocap.glob(pattern))
    if len(found) < n:
        sys.exit(f"need {n} clips under {mocap}, found {len(found)}")
    return found[:n]


def _land(src: Path, dst_dir: Path, name: str) -> float:
    tmp = dst_dir / f".{name}.part"
    shutil.copyfile(src, tmp)
    os.replace(tmp, dst_dir / name)
    return time.time()


def _committed_paths(out: Path) -> tuple[str | None, set[str]]:
    import pyarrow.parquet as pq

    try:
        manifest = json.loads((out / "_table.json").read_text())
        paths: set[str] = set()
        for table in ("signatures", "errors"):
            for name in manifest["files"].get(table, []):
                paths |= set(pq.read_table(out / name, columns=["container_path"]).column(0).to_pylist())
        return manifest["generation"], {os.path.basename(p) for p in paths}
    except (FileNotFoundError, json.JSONDecodeError):
        return None, set()


def _summary(xs: list[float]) -> str:
    xs = sorted(xs)
    p90 = xs[min(len(xs) - 1, int(round(0.9 * (len(xs) - 1))))]
    return f"median {statistics.median(xs):.2f} s, p90 {p90:.2f} s, max {xs[-1]:.2f} s (n={len(xs)})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poll-interval", type=float, default=1.0)
    ap.add_argument("--commit-interval", type=float, default=5.0)
    ap.add_argument("--bursts", type=int, default=4)
    ap.add_argument("--burst-size", type=int, default=5)
    ap.add_argument("--gap", type=float, default=7.0, help="seconds between bursts")
    ap.add_argument("--base", type=int, default=40, help="clips already indexed before timing")
    ap.add_argument("--clips", default="cmu/*.bvh", help="glob under data/mocap (default %(default)s: 2-3.6 MB CMU BVH; "
                    "utd_mhad/*.trc: ~40 kB Kinect TRC)")
    ap.add_argument("--shared", default=None)
    args = ap.parse_args()
    shared = Path(args.shared) if args.shared else default_shared()
    clips = _clips(shared, args.base + args.bursts * args.burst_size + 1, args.clips)
    work = Path(tempfile.mkdtemp(prefix="mocap-stream-bench-"))
    src, out = work / "in", work / "index"
    src.mkdir()
    for i, c in enumerate(clips[: args.base]):
        _land(c, src, f"base{i:03d}{c.suffix}")
    proc = subprocess.Popen([*CLI, "index", "--watch", "--input", str(src / "**"), "--output", str(out),
                             "--poll-interval", str(args.poll_interval), "--commit-interval", str(args.commit_interval)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.time()
        while len(_committed_paths(out)[1]) < args.base:  # the base table is in
            if proc.poll() is not None or time.time() - t0 > 300:
                sys.exit(f"watcher did not index the base clips: {proc.stderr.read()[-2000:]}")
            time.sleep(0.1)
        print(f"base table: {args.base} clips committed {time.time() - t0:.1f} s after start (includes process start)")
        landed: dict[str, float] = {}
        seen: dict[str, float] = {}
        rest = clips[args.base:]
        next_burst, burst = time.time() + 1.0, 0
        deadline = None
        while True:
            now = time.time()
            if burst < args.bursts and now >= next_burst:
                for j in range(args.burst_size):
                    c = rest[burst * args.burst_size + j]
                    name = f"burst{burst}_{j}{c.suffix}"
                    landed[name] = _land(c, src, name)
                burst += 1
                next_burst = now + args.gap
                if burst == args.bursts:
                    deadline = now + 4 * args.commit_interval + 60
            _, paths = _committed_paths(out)
            t = time.time()
            for name in landed:
                if name not in seen and name in paths:
                    seen[name] = t
            if burst == args.bursts and len(seen) == len(landed):
                break
            if deadline is not None and t > deadline:
                print(f"not committed in time: {sorted(set(landed) - set(seen))}")
                break
            time.sleep(0.02)
        lat = [seen[n] - landed[n] for n in seen]
        print(f"clips: {args.clips}")
        print(f"index --watch --poll-interval {args.poll_interval:g} --commit-interval {args.commit_interval:g}: "
              f"landing -> committed row: {_summary(lat)}")
        by_burst = {}
        for n, x in zip(seen, lat):
            by_burst.setdefault(n.split("_")[0], []).append(x)
        print("  per burst (max):", ", ".join(f"{b}: {max(v):.2f} s" for b, v in sorted(by_burst.items())))
    finally:
        proc.terminate()
        stdout, _ = proc.communicate(timeout=120)
    passes = [json.loads(line) for line in stdout.splitlines() if line.startswith('{"event": "commit"')]
    if passes:
        secs = [p["seconds"] for p in passes if p["upserts"]]
        print(f"  driver passes with new files: {len(secs)}, pass seconds {_summary(secs) if secs else '-'}")
    # cron-style comparison: one `index --incremental` run right after one more file lands
    c = clips[-1]
    landed_at = _land(c, src, f"cron{c.suffix}")
    r = subprocess.run([*CLI, "index", "--incremental", "--input", str(src / "**"), "--output", str(out)], capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-2000:])
    print(f"load average at the end: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores)")
    print(f"index --incremental started at landing: landing -> committed row {time.time() - landed_at:.2f} s "
          f"(process start + pass + commit; a schedule adds its wait, up to the period)")
    shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
