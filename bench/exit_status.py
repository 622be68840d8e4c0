"""Exit status of committed index runs: the intermittent exit 134 of issue 8, side by side.

`terminate called without an active exception` (exit 134) after a run had committed and
printed its summary came from Arrow pool threads alive at interpreter exit (apache/arrow#34314):
Parquet reads with `use_threads=True` start them. Mode "threads" runs the CLI with every
`pyarrow.parquet.ParquetFile` read forced to `use_threads=True` (the reads before the fix);
mode "fixed" runs it as shipped. Each run: `index` of 6 labelled CMU clips (the learned metric
is fitted, which read the staged table with threads) into a fresh folder, in a subprocess.
Runs of the two modes alternate, `--parallel` at a time, so both see the same load.

    python bench/exit_status.py [--runs 30] [--parallel 2]
"""

from __future__ import annotations

import argparse
import collections
import shutil
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data" / "mocap" / "cmu"
CLIPS = ["01_01", "01_02", "01_04", "01_05", "01_07", "01_08"]

CHILD = r"""
import sys
import pyarrow.parquet as pq
if sys.argv[1] == "threads":
    for name in ("read", "read_row_groups", "iter_batches"):
        real = getattr(pq.ParquetFile, name)
        def patched(self, *a, _real=real, **kw):
            kw["use_threads"] = True
            return _real(self, *a, **kw)
        setattr(pq.ParquetFile, name, patched)
from mocap_retrieval.pipelines.cli import main
sys.exit(main(sys.argv[2:]))
"""


def one_run(mode: str, i: int, data: Path, labels: Path, tmp: Path) -> tuple[str, int, str]:
    out = tmp / f"idx-{mode}-{i}"
    r = subprocess.run([sys.executable, "-c", CHILD, mode, "index", "--input", str(data / "*.bvh"), "--labels", str(labels),
                        "--output", str(out)], capture_output=True, text=True, cwd=REPO)
    committed = (out / "_table.json").exists()
    shutil.rmtree(out, ignore_errors=True)
    tail = [ln for ln in r.stderr.splitlines() if "terminate" in ln or "Error" in ln][-1:]
    return mode, r.returncode, f"committed={committed} {tail[0] if tail else ''}".strip()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=30, help="runs per mode")
    ap.add_argument("--parallel", type=int, default=2)
    a = ap.parse_args(argv)
    if not SHARED.is_dir():
        sys.exit(f"bench/exit_status.py: needs the CMU clips in {SHARED}")
    with tempfile.TemporaryDirectory(prefix="exit-status-") as t:
        tmp = Path(t)
        data = tmp / "data"
        data.mkdir()
        for c in CLIPS:
            shutil.copy(SHARED / f"{c}.bvh", data)
        labels = tmp / "labels.csv"
        labels.write_text("path,label\n" + "".join(f"{c}.bvh,{'abc'[k // 2]}\n" for k, c in enumerate(CLIPS)))
        jobs = [(mode, i) for i in range(a.runs) for mode in ("threads", "fixed")]
        counts: dict[str, collections.Counter] = {"threads": collections.Counter(), "fixed": collections.Counter()}
        with ThreadPoolExecutor(a.parallel) as pool:
            for mode, rc, note in pool.map(lambda j: one_run(j[0], j[1], data, labels, tmp), jobs):
                counts[mode][rc] += 1
                if rc != 0:
                    print(f"  {mode}: exit {rc} ({note})", flush=True)
    for mode, c in counts.items():
        print(f"{mode:8s} {sum(c.values())} runs: " + ", ".join(f"exit {rc}: {n}" for rc, n in sorted(c.items())))


if __name__ == "__main__":
    main()
