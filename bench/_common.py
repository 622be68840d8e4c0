"""Small shared helpers for the bench scripts (not part of the package).

- `cache_dir(arg)`: the bench cache (``--cache``; default ``~/.cache/mocap-retrieval/bench``),
  never inside the repository.
- `cached_video_poses(est, path, cache)`: per-video BlazePose outputs (`VideoPoses`) stored as
  .npz, keyed on the file (name, size, mtime), the model file and the estimator options, so a
  re-run (or a diagnosis with other Motion options) never decodes / runs the model again.
- `cached_motion(path, cache)`: a MoCap file's `Motion` as .npz, keyed on file size and mtime.
AP and MAP come from the product's `transforms/metrics.py` (average_precision, macro_map).
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_CACHE = Path(os.path.expanduser("~/.cache/mocap-retrieval/bench"))


def default_shared() -> Path:
    for cand in (REPO.parent / "shared", Path("/work/shared")):
        if (cand / "data").is_dir():
            return cand
    return REPO.parent / "shared"


def cache_dir(arg: str | None) -> Path:
    p = Path(arg).expanduser().resolve() if arg else DEFAULT_CACHE
    try:
        p.relative_to(REPO)
    except ValueError:
        pass
    else:
        sys.exit(f"--cache {p} is inside the repository; choose a directory outside it")
    p.mkdir(parents=True, exist_ok=True)
    return p


def _file_key(path) -> str:
    st = os.stat(path)
    return f"{os.path.basename(path)}|{st.st_size}|{int(st.st_mtime)}"


def _digest(*parts) -> str:
    return hashlib.sha1("||".join(str(p) for p in parts).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------------
# Videos


def cached_video_poses(est, path, cache: Path):
    """`est.poses_from_video(path)`, cached as npz (returns (VideoPoses, from_cache))."""
    from mocap_retrieval.transforms.video import VideoPoses

    o = est.options
    opts = {k: v for k, v in o.__dict__.items() if k in ("target_fps", "presence_threshold", "refine_heatmap",
                                                          "hog_max_side", "first_frames", "miss_skip_max", "early_stop")}
    for k in ("mirror_below_px", "track_back_frames"):  # only when on: caches made before them stay valid
        if getattr(o, k):
            opts[k] = getattr(o, k)
    for k in ("roi_scale", "crop_interpolation"):  # only when not MediaPipe's: caches made before them stay valid
        if getattr(o, k) != getattr(type(o)(), k):
            opts[k] = getattr(o, k)
    if getattr(o, "single_person", False):  # track.py's main-actor rule: poses made before it are stale
        opts["single_person"] = "main-actor/3"
    model = _file_key(est.model_path) if est.model_path and os.path.exists(est.model_path) else est.model_path
    key = _digest(_file_key(path), model, json.dumps(opts, sort_keys=True), "poses/1")
    d = cache / "video_poses"
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{Path(path).stem}-{key}.npz"
    if f.exists():
        z = np.load(f, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        return VideoPoses(z["image"], z["world"], z["presence"], z["valid"], meta["fps"], meta["width"],
                          meta["height"], meta["source"], tuple(meta["notes"]), meta["timings"],
                          meta["detections"]), True  # fmt: skip
    vp = est.poses_from_video(path)
    meta = dict(fps=vp.fps, width=vp.width, height=vp.height, source=vp.source, notes=list(vp.notes),
                timings=vp.timings, detections=vp.detections)  # fmt: skip
    tmp = f.with_suffix(f".{os.getpid()}.tmp.npz")  # per process: benches share caches
    np.savez_compressed(tmp, image=vp.image, world=vp.world, presence=vp.presence, valid=vp.valid,
                        meta=np.asarray(json.dumps(meta)))  # fmt: skip
    os.replace(tmp, f)
    return vp, False


# ------------------------------------------------------------------------------------------------
# MoCap


def cached_motion(path, cache: Path):
    """`read_motion(path)` cached as npz (positions, fps, names, root, up axis)."""
    from mocap_retrieval.transforms.readers import read_motion

    key = _digest(_file_key(path), "motion/1")
    return motion_cached_as(cache, Path(path).stem, key, lambda: read_motion(path))


def motion_cached_as(cache: Path, stem: str, key: str, read):
    """The Motion cached in <cache>/motions/<stem>-<key>.npz, or read() once and stored there."""
    from mocap_retrieval.transforms.motion import Motion

    d = cache / "motions"
    d.mkdir(parents=True, exist_ok=True)
    f = d / f"{stem}-{key}.npz"
    if f.exists():
        z = np.load(f, allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        return Motion(positions=z["positions"], fps=meta["fps"], joint_names=tuple(meta["joint_names"]),
                      root=meta["root"], parents=None if meta["parents"] is None else tuple(meta["parents"]),
                      source=meta["source"], format=meta["format"], up_axis=meta["up_axis"],
                      unit_scale=meta["unit_scale"], notes=tuple(meta["notes"]))  # fmt: skip
    m = read()
    meta = dict(fps=m.fps, joint_names=list(m.joint_names), root=m.root,
                parents=None if m.parents is None else list(m.parents), source=m.source, format=m.format,
                up_axis=m.up_axis, unit_scale=m.unit_scale, notes=list(m.notes))  # fmt: skip
    tmp = f.with_suffix(f".{os.getpid()}.tmp.npz")  # per process: benches share caches
    np.savez_compressed(tmp, positions=m.positions, meta=np.asarray(json.dumps(meta)))
    os.replace(tmp, f)
    return m


def load_average() -> str:
    """The machine's 1/5/15-minute load average, printed beside every timing."""
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "unknown"
