"""Hostile input at the sizes of issue 8: peak memory above the worker's baseline, and time.

Each case builds its file in a temporary folder, then runs the read in a child process under an
address-space cap (RLIMIT_AS, --cap-gb) and reports the child's peak RSS (VmHWM, reset after the
imports) above its baseline, the error kind and the seconds taken. The target: no input under
the file-size limit makes a worker exceed ~1 GB above its baseline.

    python bench/hostile_input.py [--cases zip,zip_index,zip_index_by_value,npz,bvh,bvh_wrapped,gif,labels,sibling,pairs,shared] [--cap-gb 4]
"""

from __future__ import annotations

import argparse
import io
import json
import struct
import subprocess
import sys
import tempfile
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MiB = 2**20

CHILD = """
import json, resource, sys, time
resource.setrlimit(resource.RLIMIT_AS, ({cap}, {cap}))
def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key + ":"):
            return int(line.split()[1]) * 1024
{setup}
import gc; gc.collect()
base = status("VmRSS")
open("/proc/self/clear_refs", "w").write("5")
out = {{}}
t0 = time.perf_counter()
try:
{body}
except MemoryError:
    out["kind"] = "MemoryError (hit the RLIMIT_AS cap)"
except Exception as exc:
    out["kind"] = getattr(exc, "kind", type(exc).__name__)
    out["message"] = str(getattr(exc, "message", exc))[:200]
out["seconds"] = round(time.perf_counter() - t0, 2)
out["peak_above_baseline_mb"] = round((status("VmHWM") - base) / 2**20, 1)
print(json.dumps(out))
"""


def run_child(setup: str, body: str, cap_gb: float) -> dict:
    code = CHILD.format(cap=int(cap_gb * 2**30), setup=textwrap.dedent(setup), body=textwrap.indent(textwrap.dedent(body), "    "))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    if r.returncode != 0:
        return {"kind": f"child died rc={r.returncode}", "stderr": r.stderr[-400:]}
    return json.loads(r.stdout.strip().splitlines()[-1])


def case_zip(tmp: Path, cap):
    p = tmp / "zeros.zip"
    chunk = bytes(MiB)
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as z:
        for i in range(2047):
            z.writestr(f"m{i:04d}.bvh", chunk)
    size = p.stat().st_size
    # the index job's expansion step (ExpandClips holds the members it yields), in process
    res = run_child(
        "from mocap_retrieval.transforms.readers import archives\nfrom mocap_retrieval.transforms.motion import Limits",
        f"""
        data = open({str(p)!r}, "rb").read()
        got = list(archives.iter_members(data, "zeros.zip", Limits()))
        out["members_read"] = sum(not isinstance(m, Exception) for _, m in got)
        last = got[-1][1]
        out["kind"], out["message"] = last.kind, last.message[:160]
        """,
        cap,
    )
    return f"zip of 2,047 x 1 MiB zeros ({size / MiB:.1f} MiB)", res


def case_zip_index(tmp: Path, cap, by_value: bool = False):
    p = tmp / "zeros.zip"
    if not p.exists():
        case_zip(tmp, cap)
    out_dir = tmp / ("idx_by_value" if by_value else "idx")
    # by_value: every archive takes the path gzip tars take (members' bytes in the tasks, as
    # ExpandClips did before members travelled by reference): the old behaviour, side by side.
    old = "\nfrom mocap_retrieval.transforms.readers import archives\narchives.is_gzip_archive = lambda data: True" if by_value else ""
    res = run_child(
        "from mocap_retrieval.pipelines.index import IndexJob, run_index" + old,
        f"""
        s = run_index(IndexJob(inputs=[{str(p)!r}], output={str(out_dir)!r}))
        out["kind"] = "job finished"
        out["message"] = json.dumps({{k: s[k] for k in ("signatures", "errors", "errors_by_kind") if k in s}})
        """,
        cap,
    )
    how = "members' bytes in the tasks (before)" if by_value else "members by reference (now)"
    return f"the same zip through the index job (DirectRunner, in process), {how}", res


def case_zip_index_by_value(tmp: Path, cap):
    return case_zip_index(tmp, cap, by_value=True)


def case_npz(tmp: Path, cap):
    p = tmp / "big.npz"
    shape = (100_000, 2_700, 2)  # float64: 4.3 GB declared
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        with z.open("keypoints.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": shape})
            zeros = bytes(64 * MiB)
            left = int(np.prod(shape)) * 8
            while left:
                n = min(left, len(zeros))
                f.write(zeros[:n])
                left -= n
        z.writestr("layout.npy", _npy(np.array("body25")))
    size = p.stat().st_size
    res = run_child(
        "from mocap_retrieval.transforms.video.keypoints import read_keypoints",
        f"read_keypoints({str(p)!r})",
        cap,
    )
    return f"keypoints .npz declaring {np.prod(shape) * 8 / 1e9:.1f} GB ({size / MiB:.1f} MiB)", res


def _npy(a) -> bytes:
    b = io.BytesIO()
    np.save(b, a)
    return b.getvalue()


def case_bvh_wrapped(tmp: Path, cap):
    return case_bvh(tmp, cap, wrap=10)


def case_bvh(tmp: Path, cap, wrap: int | None = None):
    joints, frames = 28, 200_000  # 29 joints with the end site: 406 pairs x 200k frames, inside max_pair_frames
    channels = 6 + 3 * (joints - 1)
    lines = ["HIERARCHY", "ROOT j0", "{", " OFFSET 0 0 0", " CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(1, joints):
        lines += [f"JOINT j{i}", "{", " OFFSET 0 1 0", " CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", " OFFSET 0 1 0", "}"] + ["}"] * joints + ["MOTION", f"Frames: {frames}", "Frame Time: 0.008333"]
    rng = np.random.default_rng(0)
    vals = rng.uniform(-99, 99, (1000, channels))
    if wrap:  # ten values per line: lines no longer match frames (the old reader fell back to a token list)
        flat = vals.reshape(-1)
        block = "\n".join(" ".join(f"{v:.6f}" for v in flat[i : i + wrap]) for i in range(0, flat.size, wrap)) + "\n"
    else:
        block = "\n".join(" ".join(f"{v:.6f}" for v in row) for row in vals) + "\n"
    p = tmp / "big.bvh"
    with open(p, "w") as f:
        f.write("\n".join(lines) + "\n")
        for _ in range(frames // 1000):
            f.write(block)
    size = p.stat().st_size
    res = run_child(
        "from mocap_retrieval.transforms.readers import read_motion",
        f"""
        m = read_motion({str(p)!r})
        out["kind"] = f"read: {{m.frame_count}} frames x {{m.joint_count}} joints"
        """,
        cap,
    )
    how = f", {wrap} values per line" if wrap else ""
    return f"BVH, {frames} frames x {channels} channels ({size / MiB:.0f} MiB motion block{how})", res


def case_gif(tmp: Path, cap):
    gif = (b"GIF89a" + struct.pack("<HHBBB", 16000, 16000, 0x80, 0, 0) + b"\x00\x00\x00\xff\xff\xff"
           + b"\x2c" + struct.pack("<HHHHB", 0, 0, 16000, 16000, 0) + b"\x02\x02\x44\x01\x00\x3b")
    p = tmp / "huge.gif"
    p.write_bytes(gif)
    res = run_child("from mocap_retrieval.transforms.video.decode import VideoStream\nimport cv2", f"VideoStream({str(p)!r})", cap)
    return f"GIF of {len(gif)} bytes declaring a 16000 x 16000 screen", res


def case_labels(tmp: Path, cap):
    p = tmp / "labels.csv"
    with open(p, "wb") as f:
        f.write(b"path,label\na.bvh,")
        chunk = b"x" * (64 * MiB)
        for _ in range(16):
            f.write(chunk)
        f.write(b"\n")
    res = run_child("from mocap_retrieval.pipelines.index import load_labels", f"load_labels({str(p)!r})", cap)
    return "labels CSV with a 1 GiB line", res


def case_sibling(tmp: Path, cap):
    """One 200 MiB (incompressible) ASF beside 50 AMC members in a zip: each AMC carries its ASF."""
    p = tmp / "amc.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as z:
        z.writestr("skel.asf", np.random.default_rng(0).bytes(200 * MiB))
        for i in range(50):
            z.writestr(f"c{i:02d}.amc", b"1\n")
    res = run_child(
        "from mocap_retrieval.transforms.readers import archives\nfrom mocap_retrieval.transforms.index import _archive_siblings\n"
        "from mocap_retrieval.transforms.motion import Limits",
        f"""
        data = open({str(p)!r}, "rb").read()
        held = []
        for n, m in archives.iter_members(data, "amc.zip", Limits()):
            if not isinstance(m, Exception):
                held.append(tuple(_archive_siblings(m[1])))  # what ExpandClips attaches to each AMC task
        out["kind"] = f"{{sum(len(h) for h in held)}} ASF copies attached to {{len(held)}} AMC members"
        """,
        cap,
    )
    return "zip: a 200 MiB ASF beside 50 AMC members", res


def case_pairs(tmp: Path, cap):
    """Paper-signature time per joint pair and frame (the budget max_pair_frames is set from it)."""
    res = run_child(
        "import numpy as np\nfrom mocap_retrieval.transforms.motion import Motion\nfrom mocap_retrieval.transforms.signature import compute_signature",
        """
        rng = np.random.default_rng(0)
        j, f = 128, 2000
        m = Motion(np.cumsum(rng.normal(size=(f, j, 3)) * 0.01, axis=0).astype(np.float32), 120.0, tuple(f"p{i}" for i in range(j)))
        t = time.perf_counter()
        compute_signature(m, "paper")
        dt = time.perf_counter() - t
        pf = j * (j - 1) // 2 * f
        out["kind"] = f"paper signature, {j} joints x {f} frames = {pf:.3g} pair-frames: {dt:.1f} s, {pf / dt / 1e6:.2f} M pair-frames/s"
        """,
        cap,
    )
    return "signature cost", res


def case_shared(tmp: Path, cap):
    """The largest joint pairs x frames among the shared clips (what max_pair_frames must admit)."""
    res = run_child(
        "import os\nfrom mocap_retrieval.transforms.readers import read_motion, is_archive_name\n"
        "from mocap_retrieval.transforms.readers.archives import list_members\nfrom mocap_retrieval.transforms.motion import MotionError",
        f"""
        best, n = (0, ""), 0
        for dp, _, fn in os.walk({str(REPO.parent / "shared" / "data" / "mocap")!r}):
            for f in sorted(fn):
                p = os.path.join(dp, f)
                srcs = [m.source for m in list_members(open(p, "rb").read(), p) if m.error is None] if is_archive_name(p) else [p]
                for s in srcs:
                    try:
                        m = read_motion(s)
                    except MotionError:
                        continue
                    n += 1
                    best = max(best, (m.joint_count * (m.joint_count - 1) // 2 * m.frame_count, f"{{s}} ({{m.joint_count}} x {{m.frame_count}})"))
        out["kind"] = f"{{n}} clips; largest pairs x frames {{best[0]:.3g}}: {{best[1]}}"
        """,
        cap,
    )
    return "shared clips", res


CASES = {"zip": case_zip, "zip_index": case_zip_index, "zip_index_by_value": case_zip_index_by_value, "npz": case_npz, "bvh": case_bvh, "bvh_wrapped": case_bvh_wrapped, "gif": case_gif,
         "labels": case_labels, "sibling": case_sibling, "pairs": case_pairs, "shared": case_shared}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--cap-gb", type=float, default=4.0, help="RLIMIT_AS of each child (default %(default)s)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="hostile-") as tmp:
        for name in a.cases.split(","):
            t = time.perf_counter()
            what, res = CASES[name](Path(tmp), a.cap_gb)
            print(f"{name:9s} {what}\n          -> {json.dumps(res)}  (case built + run in {time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
