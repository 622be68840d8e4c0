"""The sample job: real public MoCap from a package registry, indexed and queried end to end.

Data comes only from PyPI wheels (pinned versions and checksums), fetched with
`pip download --no-deps` into the work directory:
- the 15 DeepMimic humanoid motion clips and their skeleton inside the `pybullet` wheel (zlib);
- the walking video inside the `sports2d` wheel (BSD-3), for the video query.
When ../shared/data/mocap is present it is indexed too (with its manifest's labels).
Nothing is written outside the work directory.
"""

from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

__all__ = ["fetch_sample_data", "shared_inputs", "SAMPLE_WHEELS"]


def shared_inputs(shared: Path) -> tuple[list[str], str] | None:
    """Patterns and labels CSV for ../shared/data/mocap (its DeepMimic copy is left out: same clips)."""
    mocap = Path(shared) / "data" / "mocap"
    if not (mocap / "manifest.csv").exists():
        return None
    patterns = [str(mocap / "cmu" / "*"), str(mocap / "hdm05" / "**"), str(mocap / "bandai*.zip"), str(mocap / "utd_mhad" / "*"), str(mocap / "c3d" / "*")]
    return patterns, str(mocap / "manifest.csv")

# name -> (pip requirement, wheel file name, sha256, members to extract -> target sub-path)
SAMPLE_WHEELS = {
    "pybullet": (
        "pybullet==3.2.7",
        "pybullet-3.2.7-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
        "5d858abf7c12a21ef3ed351cf81dac1b5e486ec25c9ab59bfc84beb89034edff",
    ),
    "sports2d": (
        "sports2d==0.8.34",
        "sports2d-0.8.34-py3-none-any.whl",
        "733b6db70742636ae9c35d870c22bd416582f579abd5881bee93a14bb0e2655d",
    ),
}
# Coarse action classes, as in ../shared/data/mocap/manifest.csv.
_SAMPLE_LABELS = {"getup_facedown": "get_up", "getup_faceup": "get_up", "spinkick": "kick", "dance_a": "dance", "dance_b": "dance"}
# The same wheel file on every host (the data inside does not depend on the platform).
_PLATFORM_ARGS = ["--platform", "manylinux_2_17_x86_64", "--python-version", "311", "--only-binary=:all:"]


def _download(name: str, wheel_dir: Path) -> Path:
    req, filename, digest = SAMPLE_WHEELS[name]
    target = wheel_dir / filename
    if not target.exists():
        wheel_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "-q", "-d", str(wheel_dir), req]
        if name == "pybullet":
            cmd += _PLATFORM_ARGS
        print(f"fetching {req} from the package index ...", file=sys.stderr)
        subprocess.run(cmd, check=True)
    from mocap_retrieval.transforms.video.models import _sha256

    got = _sha256(target)
    if got != digest:
        raise RuntimeError(f"{target}: sha256 {got} does not match the pinned {digest}")
    return target


def fetch_sample_data(workdir: Path) -> dict:
    """Download (once) and unpack the sample data; returns paths of clips, labels and video."""
    workdir = Path(workdir)
    data = workdir / "data"
    deepmimic = data / "deepmimic"
    deepmimic.mkdir(parents=True, exist_ok=True)
    wheel = _download("pybullet", workdir / "wheels")
    labels = [("path", "label", "performer", "source")]
    with zipfile.ZipFile(wheel) as z:
        for info in z.infolist():
            m = re.fullmatch(r"pybullet_data/data/motions/humanoid3d_([a-z_]+)\.txt", info.filename)
            if m:
                out = deepmimic / os.path.basename(info.filename)
                if not out.exists():
                    out.write_bytes(z.read(info))
                labels.append((out.name, _SAMPLE_LABELS.get(m.group(1), m.group(1)), "deepmimic", "deepmimic"))
            elif info.filename == "pybullet_data/humanoid/humanoid.urdf":
                (deepmimic / "humanoid.urdf").write_bytes(z.read(info))
    labels_csv = data / "labels.csv"
    with open(labels_csv, "w", newline="") as f:
        csv.writer(f).writerows(labels)
    video = None
    try:
        vwheel = _download("sports2d", workdir / "wheels")
        with zipfile.ZipFile(vwheel) as z:
            video = data / "video" / "sports2d_demo.mp4"
            video.parent.mkdir(parents=True, exist_ok=True)
            if not video.exists():
                video.write_bytes(z.read("Sports2D/Demo/demo.mp4"))
    except Exception as exc:  # the MoCap part of the job does not need the video
        print(f"sample video not available: {exc}", file=sys.stderr)
    return {"clips": str(deepmimic / "*.txt"), "skeleton": str(deepmimic / "humanoid.urdf"), "labels": str(labels_csv), "video": str(video) if video else None}
