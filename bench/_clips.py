"""Shared data loading for bench/retrieval_quality.py and bench/query_latency.py (not part of
the package): every clip of ``shared/data/mocap/manifest.csv`` read once (Motion cached as
.npz, keyed on the container file's name, size and mtime) and its signatures cached per
signature configuration, keyed on SIGNATURE_FORMAT_VERSION + the configuration's full
parameter set + the file. Everything lives under ``--cache`` (default
``~/.cache/mocap-retrieval/bench``), never inside the repository.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import pickle
from pathlib import Path



def _digest(*parts) -> str:
    return hashlib.sha1("||".join(str(p) for p in parts).encode()).hexdigest()[:16]


def _container(path: str) -> str:
    """The file on disk for a manifest path (archive members: the archive)."""
    parts = path.split("/")
    for i, p in enumerate(parts):
        if p.lower().endswith((".zip", ".tar", ".tgz", ".tar.gz")):
            return "/".join(parts[: i + 1])
    return path


def _file_key(p: str) -> str:
    st = os.stat(p)
    return f"{os.path.basename(p)}|{st.st_size}|{int(st.st_mtime)}"


def read_manifest(shared: Path, labelled_only: bool = True) -> list[dict]:
    with open(shared / "data/mocap/manifest.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f)]
    if labelled_only:
        rows = [r for r in rows if r["label"]]
    return sorted(rows, key=lambda r: r["path"])


def cached_motion(shared: Path, rel: str, cache: Path):
    from _common import motion_cached_as  # bench/ is on sys.path for every bench script

    from mocap_retrieval.transforms.readers import read_motion

    full = str(shared / "data/mocap" / rel)
    key = _digest(_file_key(_container(full)), rel, "motion/1")
    return motion_cached_as(cache, Path(rel).stem, key, lambda: read_motion(full))


def _config_key(cfg) -> str:
    from dataclasses import asdict

    from mocap_retrieval.transforms.signature import SIGNATURE_FORMAT_VERSION

    return _digest(SIGNATURE_FORMAT_VERSION, json.dumps(asdict(cfg), sort_keys=True, default=str))


def cached_signatures(shared: Path, rows: list[dict], cache: Path, config, log=None) -> list:
    """Per manifest row: the Signature of `config` (a SignatureConfig or a name) or the
    MotionError. One pickle per (config, clip) under cache/signatures/<config key>/."""
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.signature import _resolve, compute_signature

    cfg = _resolve(config)
    d = cache / "signatures" / f"{cfg.name}-{_config_key(cfg)}"
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for n, r in enumerate(rows):
        full = str(shared / "data/mocap" / r["path"])
        key = _digest(_file_key(_container(full)), r["path"])
        f = d / f"{Path(r['path']).stem}-{key}.pkl"
        if f.exists():
            with open(f, "rb") as fh:
                out.append(pickle.load(fh))
            continue
        try:
            m = cached_motion(shared, r["path"], cache)
            sig = compute_signature(m, cfg)
        except MotionError as exc:
            sig = exc
        tmp = f.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as fh:
            pickle.dump(sig, fh)
        os.replace(tmp, f)
        out.append(sig)
        if log and (n + 1) % 200 == 0:
            log(f"  [{cfg.name}] {n + 1}/{len(rows)} signatures")
    return out
