"""Signature speed on the same real clips, side by side in one run, CPU seconds
(time.process_time, one thread), for the signature alone and with read + forward kinematics
(the same reader for every path, timed once) added; the readers' own numpy path
(MOCAP_RETRIEVAL_KERNELS=numpy: np.loadtxt and the numpy forward kinematics) is timed beside
it, and one extra line adds it to the reference instead:

- reference: the faithful numpy implementation of the method (bench/_reference.py);
- numpy: the package's pure-numpy path (MOCAP_RETRIEVAL_KERNELS=numpy, what main shipped);
- compiled: the package's numba path (transforms/_kernels.py).

Clips: --clips N (default 30) files, half CMU BVH, half HDM05 ASF/AMC from ../shared/data/mocap,
evenly spread over the sorted file lists. Configurations: "paper" and "default" (= canonical).
Each path is timed --repeats times (interleaved), the minimum is reported. Also checked: the
compiled and numpy paths give the same signatures (max relative difference), and the reference
agrees (max difference relative to each feature's range over the clips, float32 rounding).

Cold start of the compiled path: a fresh Python process with an empty numba cache (import +
first signature: JIT compile), and a second fresh process with that cache filled (load only).

    python bench/signature_speed.py [--clips 30] [--repeats 3] [--shared ../shared]
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import glob  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared  # noqa: E402
from _reference import reference_signature  # noqa: E402

ENV = "MOCAP_RETRIEVAL_KERNELS"


def spread(items: list, n: int) -> list:
    if n >= len(items):
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]


def pick_files(mocap: Path, n: int) -> list[str]:
    bvh = sorted(glob.glob(str(mocap / "cmu" / "*.bvh")))
    amc = sorted(glob.glob(str(mocap / "hdm05" / "*" / "*.amc")))
    return spread(bvh, n - n // 2) + spread(amc, n // 2)


def run_path(motions, config, path):
    """CPU seconds of the signatures alone (motions already read), and the features."""
    from mocap_retrieval.transforms.signature import compute_signature

    os.environ[ENV] = "numpy" if path == "numpy" else "auto"
    out = []
    t = time.process_time()
    for m in motions:
        if path == "reference":
            r = reference_signature(m, config)
            out.append(None if r is None else r[0])
        else:
            out.append(compute_signature(m, config).features)
    return time.process_time() - t, out


COLD = r"""
import time, sys
c0, w0 = time.process_time(), time.perf_counter()
from mocap_retrieval.transforms import read_motion
from mocap_retrieval.transforms.signature import compute_signature
m = read_motion(sys.argv[1])
out = []
for config in ("paper", "canonical", "paper"):
    c, w = time.process_time(), time.perf_counter()
    compute_signature(m, config)
    out += [time.process_time() - c, time.perf_counter() - w]
print(" ".join(f"{x:.3f}" for x in [time.process_time() - c0 - sum(out[0::2]), 0.0] + out))
"""


def cold_start(file: str) -> None:
    with tempfile.TemporaryDirectory(prefix="mocap-numba-cold-") as tmp:
        env = dict(os.environ, XDG_CACHE_HOME=tmp, **{ENV: "auto"})
        env.pop("NUMBA_CACHE_DIR", None)
        for label in ("empty cache (JIT compile)", "filled cache (load)"):
            r = subprocess.run([sys.executable, "-c", COLD, file], env=env, capture_output=True, text=True, check=True)
            imp, _, first, first_w, canon, canon_w, again, again_w = (float(x) for x in r.stdout.split())
            print(f"  fresh process, {label:26s}: import+read {imp:6.3f} CPU s; first paper signature {first:6.3f} CPU s "
                  f"({first_w:.3f} s wall), first canonical {canon:6.3f} CPU s, next paper {again:6.3f} CPU s")
        n_files = sum(len(fs) for _, _, fs in os.walk(tmp))
        print(f"  cache written under {tmp}/mocap-retrieval/numba ({n_files} files); none in site-packages")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--clips", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--configs", default="paper,default")
    ap.add_argument("--no-cold", action="store_true")
    args = ap.parse_args(argv)
    shared = Path(args.shared) if args.shared else default_shared()
    mocap = shared / "data" / "mocap"
    if not mocap.is_dir():
        print(f"no shared data at {mocap}", file=sys.stderr)
        return 1
    from mocap_retrieval.transforms import _kernels, read_motion

    if not _kernels.available():
        print("numba is not importable here: only the numpy path exists", file=sys.stderr)
        return 1
    files = pick_files(mocap, args.clips)
    frames = [read_motion(f).positions.shape for f in files]
    print(f"{len(files)} clips ({sum(f.endswith('.bvh') for f in files)} CMU BVH, "
          f"{sum(f.endswith('.amc') for f in files)} HDM05 ASF/AMC), frames mean {np.mean([s[0] for s in frames]):.0f}, "
          f"joints {min(s[1] for s in frames)}-{max(s[1] for s in frames)}; CPU s = time.process_time, 1 thread")
    # warm-up (JIT compile / cache load, file cache) outside the timings
    t = time.process_time()
    motions = [read_motion(f) for f in files]
    read_s = time.process_time() - t
    # the readers' pure-numpy path (np.loadtxt and the numpy FK: the readers before the
    # compiled parser / FK), timed in the same run, for the "old reader" line below
    os.environ[ENV] = "numpy"
    t = time.process_time()
    old_motions = [read_motion(f) for f in files]
    read_numpy_s = time.process_time() - t
    os.environ[ENV] = "auto"
    same = all(np.array_equal(a.positions, b.positions) for a, b in zip(motions, old_motions))
    for c in args.configs.split(","):
        run_path(motions[:1], c, "compiled")
    print(f"read + forward kinematics alone: {read_s:.2f} CPU s (the same for every path; added below); "
          f"the readers' numpy path: {read_numpy_s:.2f} CPU s ({read_numpy_s / read_s:.1f}x; "
          f"positions {'identical' if same else 'DIFFERENT'})")
    paths = ("reference", "numpy", "compiled")
    for config in args.configs.split(","):
        best = {p: np.inf for p in paths}
        outs = {}
        for _ in range(args.repeats):
            for p in paths:
                dt, out = run_path(motions, config, p)
                best[p] = min(best[p], dt)
                outs[p] = out
        pairs = [(a, b) for a, b in zip(outs["compiled"], outs["numpy"])]
        rel = max(float(np.max(np.abs(a.astype(np.float64) - b) / np.maximum(np.abs(b), 1e-30))) for a, b in pairs)
        allc = np.concatenate(outs["compiled"])
        rng = allc.max(axis=0) - allc.min(axis=0) + 1e-12
        ref = max(float(np.max(np.abs(np.sort(a[:, 1:], axis=0) - np.sort(r[:, 1:], axis=0)) / rng[1:]))
                  for a, r in zip(outs["compiled"], outs["reference"]) if r is not None)
        print(f"\n[{config}] {len(files)} clips, best of {args.repeats}, CPU s: signature alone | read + FK + signature")
        for p in paths:
            print(f"  {p:9s} {best[p]:7.2f} ({best[p] / len(files) * 1e3:6.1f} ms/clip) | {read_s + best[p]:7.2f}")
        for a, b in (("reference", "compiled"), ("numpy", "compiled"), ("reference", "numpy")):
            print(f"  {b} vs {a}: signature {best[a] / best[b]:5.1f}x | with read {(read_s + best[a]) / (read_s + best[b]):5.1f}x")
        print(f"  compiled vs numpy path: max relative difference {rel:.2e} (target <= 1e-5)")
        print(f"  compiled vs reference: max difference / feature range {ref:.2e} (per-column sorted values)")
        r3 = (read_numpy_s + best["reference"]) / (read_s + best["compiled"])
        print(f"  compiled (compiled reader) vs reference (readers' numpy path): with read {r3:5.1f}x")
        r1, r2 = best["reference"] / best["compiled"], (read_s + best["reference"]) / (read_s + best["compiled"])
        print(f"  target >= 10x the reference: signature {r1:.1f}x -> {'met' if r1 >= 10 else 'NOT met'}; "
              f"read + FK + signature {r2:.1f}x -> {'met' if r2 >= 10 else 'NOT met'}")
    if not args.no_cold:
        print("\ncold start of the compiled path (first call on a fresh worker):")
        cold_start(files[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
