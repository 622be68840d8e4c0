"""Same tables from two builds: index (and query) a sample of the shared MoCap data with this
checkout's CLI and with another install's CLI (e.g. main's venv), then compare the committed
signature tables, error tables, normalization and query results cell by cell.

    python bench/index_identity.py --other /work/main/.venv/bin/mocap-retrieval

Both runs get the same inputs, labels and --indexed-at, so every column must be equal; the
normalization JSON must be equal except its `generation` (named after the run). Exit 1 on any
difference (each is printed). Queries: the first `--queries` inputs against each index, top 5,
both retrieval configs, exact and with the coarse shortlist.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared  # noqa: E402

HERE_CLI = [sys.executable, "-m", "mocap_retrieval.pipelines.cli"]
NOW = "2026-01-01T00:00:00+00:00"
# 20 clips over every local format of the shared data (no archive: their members are many)
SAMPLE = ("c3d/85_02.c3d", "c3d/85_12.c3d", "c3d/HDM_bd_05-01_01_120.c3d", "cmu/06_04.bvh", "cmu/06_08.bvh",
          "cmu/07_12.bvh", "cmu/09_12.bvh", "deepmimic/humanoid3d_backflip.txt", "deepmimic/humanoid3d_jump.txt",
          "deepmimic/humanoid3d_spinkick.txt", "hdm05/bd/HDM_bd_depositFloorR_001_120.amc",
          "hdm05/bd/HDM_bd_depositFloorR_002_120.amc", "hdm05/bd/HDM_bd_elbowToKnee1RepsLelbowStart_001_120.amc",
          "hdm05/bk/HDM_bk_squat1Reps_015_120.amc", "hdm05/bk/HDM_bk_throwBasketball_004_120.amc",
          "utd_mhad/a4_s1_t4.trc", "utd_mhad/a26_s5_t1.trc", "utd_mhad/a15_s3_t1.trc", "utd_mhad/a27_s3_t1.trc",
          "utd_mhad/a1_s1_t1.trc")  # fmt: skip


def run(cmd: list[str]) -> None:
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"failed ({done.returncode}): {' '.join(cmd)}\n{done.stderr[-3000:]}")


def table(directory: Path, name: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    manifest = json.loads((directory / "_table.json").read_text())
    files = [directory / f for f in manifest["files"].get(name, [])]
    parts = [pq.read_table(f) for f in files]
    if not parts:
        return None
    t = pa.concat_tables(parts)
    keys = [k for k in ("query_path", "rank", "source_path", "stage", "message") if k in t.column_names]
    return t.sort_by([(k, "ascending") for k in keys])


def compare_tables(a, b, what: str) -> list[str]:
    if a is None or b is None:
        return [] if a is None and b is None else [f"{what}: present in one build only"]
    out = []
    if a.schema.names != b.schema.names:
        out.append(f"{what}: columns differ: {sorted(set(a.schema.names) ^ set(b.schema.names))}")
    if a.num_rows != b.num_rows:
        out.append(f"{what}: {a.num_rows} rows vs {b.num_rows}")
        return out
    for name in a.schema.names:
        if name in b.schema.names and not a.column(name).equals(b.column(name)):
            out.append(f"{what}: column {name} differs")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", required=True, help="the other build's mocap-retrieval executable")
    ap.add_argument("--shared", default=None)
    ap.add_argument("--work", default=None, help="directory for the two indexes (default: a temporary one)")
    ap.add_argument("--queries", type=int, default=4)
    args = ap.parse_args(argv)
    mocap = (Path(args.shared) if args.shared else default_shared()) / "data" / "mocap"
    work = Path(args.work or tempfile.mkdtemp(prefix="index-identity-"))
    inputs = [str(mocap / p) for p in SAMPLE]
    missing = [p for p in inputs if not Path(p).exists()]
    if missing:
        sys.exit(f"missing inputs: {missing}")
    common = [a for p in inputs for a in ("--input", p)] + ["--labels", str(mocap / "manifest.csv"), "--indexed-at", NOW,
                                                             "--num-shards", "1"]
    problems = []
    builds = {"here": HERE_CLI, "other": [args.other]}
    for tag, cli in builds.items():
        run(cli + ["index", "--output", str(work / tag / "index"), *common])
        for config in ("default", "paper"):
            for shortlist in ([], ["--shortlist", "3"]):
                out = work / tag / f"q-{config}-{len(shortlist)}"
                qs = [a for p in inputs[: args.queries] for a in ("--queries", p)]
                run(cli + ["query", "--index", str(work / tag / "index"), *qs, "--output", str(out), "--top-k", "5",
                           "--config", config, *shortlist, "--num-shards", "1"])
    here, other = work / "here", work / "other"
    for name in ("signatures", "errors"):
        problems += compare_tables(table(here / "index", name), table(other / "index", name), f"index {name}")
    norm = []
    for d in (here, other):
        manifest = json.loads((d / "index" / "_table.json").read_text())
        data = json.loads((d / "index" / manifest["normalization"]).read_text())
        data.pop("generation", None)
        norm.append(data)
    if norm[0] != norm[1]:
        keys = sorted(k for k in set(norm[0]) | set(norm[1]) if norm[0].get(k) != norm[1].get(k))
        problems.append(f"normalization differs in {keys}")
    n_results = 0
    for q in sorted(p.name for p in here.iterdir() if p.name.startswith("q-")):
        for name in ("results", "errors"):
            a, b = table(here / q, name), table(other / q, name)
            n_results += 0 if a is None or name != "results" else a.num_rows
            problems += compare_tables(a, b, f"{name} {q}")
    sig = table(here / "index", "signatures")
    print(f"work dir: {work}")
    print(f"signature rows {sig.num_rows if sig is not None else 0}, columns {len(sig.schema.names) if sig is not None else 0}; "
          f"normalization keys {len(norm[0])}, calibration {json.dumps(norm[0].get('calibration', {}).get('default', {}).get('factor'))}; "
          f"result rows compared {n_results}")
    for p in problems:
        print("DIFFERENCE:", p)
    print("identical" if not problems else f"{len(problems)} difference(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
