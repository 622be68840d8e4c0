"""Kill -9 sweep: an `index` run is killed at the N-th call of a FileSystems operation (every
rename / create / delete / match of the run, in-process and with the multi-process
DirectRunner); after each kill the table readers see must be the last complete one, and the
next (unkilled) run must converge to the same rows as a full re-index.

    python bench/kill_sweep.py [--clips 6] [--ops rename,create,delete] [--max-points 40] [--multiprocess]

Prints one line per kill point and a summary. The kill is injected with a sitecustomize.py on
PYTHONPATH (no hook in the package).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SITECUSTOMIZE = '''
import os
spec = os.environ.get("MOCAP_KILL_AT")
main_pid = os.environ.setdefault("MOCAP_KILL_MAIN_PID", str(os.getpid()))  # workers inherit the launcher's
if spec and (os.environ.get("MOCAP_KILL_SCOPE") == "workers") == (main_pid != str(os.getpid())):
    op, n = spec.split(":")
    from apache_beam.io.filesystems import FileSystems
    real = getattr(FileSystems, op)
    count = [0]
    def wrapper(*a, **kw):
        count[0] += 1
        if count[0] == int(n):
            os.kill(os.getpid(), 9)
        return real(*a, **kw)
    setattr(FileSystems, op, staticmethod(wrapper))
'''


def run_cli(args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "mocap_retrieval.pipelines.cli", *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def rows(out: Path):
    from mocap_retrieval.transforms import tables

    t = tables.read_table(str(out))
    e = tables.read_table(str(out), "errors")
    return sorted(t.column("clip_id").to_pylist()), sorted(e.column("source_path").to_pylist())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clips", type=int, default=6)
    ap.add_argument("--ops", default="rename,create,delete")
    ap.add_argument("--max-points", type=int, default=40)
    ap.add_argument("--multiprocess", action="store_true")
    a = ap.parse_args(argv)
    import numpy as np

    work = Path(tempfile.mkdtemp(prefix="kill-sweep-"))
    inject = work / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(SITECUSTOMIZE)
    clips = work / "clips"
    clips.mkdir()
    rng = np.random.default_rng(0)
    for i in range(a.clips):
        np.save(clips / f"c{i}.npy", np.cumsum(rng.normal(size=(60, 8, 3)) * 0.01, axis=0).astype(np.float32))
    beam = ["--direct_running_mode=multi_processing", "--direct_num_workers=2"] if a.multiprocess else []
    ref = work / "ref"
    assert run_cli(["index", "--input", str(clips / "*.npy"), "--output", str(ref)]).returncode == 0
    full = rows(ref)
    points = bad = 0
    for op in a.ops.split(","):
        for n in range(1, a.max_points + 1):
            out = work / f"idx-{op}-{n}"
            r = run_cli(["index", "--input", str(clips / "*.npy"), "--output", str(out), *beam])  # generation 1
            assert r.returncode == 0, r.stderr[-2000:]
            os.remove(clips / "c0.npy")  # generation 2 differs: one file fewer (within the bound)
            env = dict(os.environ, PYTHONPATH=f"{inject}:{os.environ.get('PYTHONPATH', '')}", MOCAP_KILL_AT=f"{op}:{n}")
            r = run_cli(["index", "--incremental", "--input", str(clips / "*.npy"), "--output", str(out), *beam], env=env)
            killed = r.returncode == -9
            try:
                seen = rows(out)
                readable = True
            except Exception as exc:
                readable, seen = False, str(exc)
            # readers see generation 1 (all clips) or generation 2 (one fewer), nothing else
            first_gen_ok = readable and (seen[0] == full[0] or len(seen[0]) == a.clips - 1)
            r2 = run_cli(["index", "--incremental", "--input", str(clips / "*.npy"), "--output", str(out), *beam])
            np.save(clips / "c0.npy", np.cumsum(np.random.default_rng(0).normal(size=(60, 8, 3)) * 0.01, axis=0).astype(np.float32))
            conv = r2.returncode == 0 and len(rows(out)[0]) == a.clips - 1
            garbage = [p.name for p in out.iterdir() if p.name.startswith((".staging", "._table", "_lock"))]
            ok = readable and first_gen_ok and conv and not garbage
            points += 1
            bad += not ok
            print(f"{op}:{n:3d} killed={killed!s:5} readable={readable!s:5} rows_after_kill={len(seen[0]) if readable else '-'} "
                  f"next_run_converged={conv!s:5} garbage={garbage} {'OK' if ok else 'FAIL ' + r2.stderr[-300:]}", flush=True)
            shutil.rmtree(out)
            if not killed:
                break  # the run got past the last call of this op
    print(f"{points} kill points, {bad} failures ({'multi-process' if a.multiprocess else 'in-process'})")
    shutil.rmtree(work)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
