"""Same positions and signatures from two builds on every MoCap file of the shared data: this
checkout's Python and another install's (e.g. main's venv) each read every BVH, AMC, TRC, C3D and
DeepMimic file under ../shared/data/mocap and compute every registered signature; the sha256 of
each file's positions and the bytes of each signature (features, histogram, pairs) or its error
must be equal. Run it with MOCAP_RETRIEVAL_KERNELS=numpy too for the numpy path (both builds
inherit the variable). Exit 1 on any difference (each is printed).

    python bench/signature_identity.py --other /work/main/.venv/bin/python [--every 1]
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared  # noqa: E402

_DUMP = r"""
import glob, hashlib, pickle, sys
from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.readers import read_motion
from mocap_retrieval.transforms.signature import compute_signatures
root, every, out_path = sys.argv[1], int(sys.argv[2]), sys.argv[3]
files = sorted(f for ext in ("bvh", "amc", "trc", "c3d", "txt") for f in glob.glob(f"{root}/**/*.{ext}", recursive=True))[::every]
out = {}
for f in files:
    try:
        m = read_motion(f)
    except MotionError as e:
        out[f] = ("read error", e.kind, e.message)
        continue
    sigs = compute_signatures(m)
    out[f] = (hashlib.sha256(m.positions.tobytes()).hexdigest(),
              {k: (v.features.tobytes(), v.histogram.tobytes(), v.pairs.tobytes()) if not isinstance(v, Exception)
               else (v.kind, v.message) for k, v in sigs.items()})
pickle.dump(out, open(out_path, "wb"))
"""


def _dump(python: str, mocap: Path, every: int, path: str) -> dict:
    subprocess.run([python, "-c", _DUMP, str(mocap), str(every), path], check=True, cwd=tempfile.gettempdir())
    with open(path, "rb") as f:
        return pickle.load(f)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--other", required=True, help="the other build's python executable")
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--every", type=int, default=1, help="every n-th file only (default: all)")
    args = ap.parse_args()
    mocap = Path(args.shared) / "data" / "mocap"
    with tempfile.TemporaryDirectory() as tmp:
        here = _dump(sys.executable, mocap, args.every, os.path.join(tmp, "here.pkl"))
        other = _dump(args.other, mocap, args.every, os.path.join(tmp, "other.pkl"))
    diff = sorted(k for k in here.keys() | other.keys() if here.get(k) != other.get(k))
    for k in diff:
        print(f"differs: {k}")
    mode = os.environ.get("MOCAP_RETRIEVAL_KERNELS", "auto")
    print(f"{len(here)} files, kernels={mode}: {'identical' if not diff else f'{len(diff)} differ'}")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
