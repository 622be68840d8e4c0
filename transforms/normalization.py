"""Normalization of an index (Beam-free core; files through Beam's `FileSystems`).

What it holds, per signature configuration: the per-feature scale sigma_l (std over all index
rows, ddof 0, floored: `distance.feature_scale` / `distance.floored_scale`), and per retrieval
configuration with a fallback the calibration factor that puts fallback distances on the
primary scale (`RetrievalIndex.calibration`).

The calibration rule (one rule, `calibrate`): over the first `max_calibration_clips` (40) clips
in index order that have both the primary and the fallback signature, the factor is
median(primary D) / median(fallback D) over their pairs (a < b). A stored table's index order
is (clip_id, source_path) (transforms/store.py sorts by it), so `normalization_from_tables` (the
index job, streamed over the Parquet files) and `fit_normalization` (an in-memory
`RetrievalIndex`, e.g. the benches' folds) give the same factors for the same clips.

Files: `save_normalization` / `load_normalization` read and write through `FileSystems` (any
Beam filesystem); loading checks the format and signature versions and names both on a mismatch.
"""

from __future__ import annotations

import json
import os
from typing import Iterable, Mapping, Sequence

import numpy as np

from ..schemas.signatures import config_names
from .distance import distances, feature_scale, floored_scale
from .retrieval import RETRIEVAL_CONFIGS, RetrievalConfig, RetrievalIndex, jsonable, resolve_config
from .signature import FEATURE_NAMES, N_FEATURES, SIGNATURE_FORMAT_VERSION

__all__ = [
    "NORMALIZATION_FORMAT_VERSION",
    "MAX_CALIBRATION_CLIPS",
    "NormalizationVersionError",
    "calibrate",
    "fit_normalization",
    "normalization_from_tables",
    "check_normalization",
    "save_normalization",
    "load_normalization",
    "package_version",
]

NORMALIZATION_FORMAT_VERSION = "mocap-normalization/1"
# 40 clips = 780 pairs: a stable median, and a few seconds of registered distances at index time.
MAX_CALIBRATION_CLIPS = 40
_SCALE_METHOD = "std over all index rows (ddof 0); < 1e-9 -> 1"
_CALIBRATION_METHOD = "median(primary distance) / median(fallback distance) over index pairs having both"


class NormalizationVersionError(ValueError):
    """A normalization written for another format or signature version (the message names both)."""


def package_version() -> str:
    try:
        from importlib.metadata import version

        return version("mocap-retrieval")
    except Exception:  # not installed (e.g. run from a source tree)
        return "0+unknown"


# --------------------------------------------------------------------------------------------
# The calibration


def calibrate(index: RetrievalIndex, configs: Iterable[str | RetrievalConfig] | None = None,
              max_calibration_clips: int = MAX_CALIBRATION_CLIPS) -> dict:
    """{retrieval config name: calibration entry} for the configs (None: every named one,
    `RETRIEVAL_CONFIGS`) with a fallback, by the rule of the module docstring, with the index's
    scales. A config whose clips do not give at least two clips with both signatures gets no
    entry (its factor is then 1)."""
    out = {}
    for config in RETRIEVAL_CONFIGS if configs is None else configs:
        cfg = resolve_config(config)
        if not cfg.fallback or cfg.signature not in index.packed or cfg.fallback not in index.packed:
            continue
        both = np.flatnonzero(index.has(cfg.signature) & index.has(cfg.fallback))[:max(int(max_calibration_clips), 0)]
        if both.size < 2:
            continue
        p_main, _ = index.restricted(cfg.signature, both)
        p_fb, _ = index.restricted(cfg.fallback, both)
        d_main, d_fb = [], []
        for a in range(both.size - 1):
            dm = distances(p_main.signature(a), p_main, scale=index.scales[cfg.signature], **cfg.primary_kwargs())
            df = distances(p_fb.signature(a), p_fb, scale=index.scales[cfg.fallback], **cfg.fallback_kwargs())
            d_main.append(dm[a + 1:])
            d_fb.append(df[a + 1:])
        med_m, med_f = float(np.median(np.concatenate(d_main))), float(np.median(np.concatenate(d_fb)))
        out[cfg.name] = {
            "primary": cfg.signature, "fallback": cfg.fallback, "n_pairs": int(sum(len(d) for d in d_main)),
            "median_primary": med_m, "median_fallback": med_f, "factor": (med_m / med_f) if med_f > 0 else None,
            "method": _CALIBRATION_METHOD,
        }
    return out


def fit_normalization(index: RetrievalIndex, configs: Iterable[str | RetrievalConfig] | None = None,
                      max_calibration_clips: int = MAX_CALIBRATION_CLIPS) -> dict:
    """Per-feature scales of every packed signature configuration of an in-memory index, and
    the calibration (`calibrate`) with those scales. Returns the dict `save_normalization` writes."""
    scales = {c: feature_scale(p) for c, p in index.packed.items()}
    norm = {
        "scale": {c: s.tolist() for c, s in scales.items()},
        "n_clips": {c: int(p.n) for c, p in index.packed.items()},
        "n_index_clips": index.n,
        "scale_method": _SCALE_METHOD,
    }
    scaled = RetrievalIndex(index.n, index.packed, index.members, {"scale": norm["scale"]}, index.clip_ids)
    norm["calibration"] = calibrate(scaled, configs, max_calibration_clips)
    return norm


_SUM_ROWS = 4096  # rows of float64 per step of _column_sums (~700 kB: stays in cache)


def _column_sums(x32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(x.sum(axis=0), (x * x).sum(axis=0)) of x = x32.astype(float64), bit for bit, without the
    full float64 copies (two arrays the size of the table's features, most of the commit's time
    in page faults): numpy sums axis 0 of a C-ordered array row after row, so carrying the
    running sum in as the first row of each step continues the same sequence of additions."""
    rows, cols = x32.shape
    s1, s2 = np.zeros(cols), np.zeros(cols)
    if rows == 0:
        return s1, s2
    step = min(_SUM_ROWS, rows)
    buf = np.empty((step + 1, cols))
    sq = np.empty((step + 1, cols))
    for start in range(0, rows, step):
        n = min(step, rows - start)
        buf[1:n + 1] = x32[start:start + n]  # float32 -> float64: exact
        np.multiply(buf[1:n + 1], buf[1:n + 1], out=sq[1:n + 1])
        if start == 0:
            s1 = buf[1:n + 1].sum(axis=0)
            s2 = sq[1:n + 1].sum(axis=0)
        else:
            buf[0], sq[0] = s1, s2
            s1 = buf[:n + 1].sum(axis=0)
            s2 = sq[:n + 1].sum(axis=0)
    return s1, s2


def normalization_from_tables(signature_files: Sequence[str], open_file=None, configs=None,
                              max_calibration_clips: int = MAX_CALIBRATION_CLIPS) -> dict:
    """`fit_normalization` for a stored signature table of any size: per-feature scales stream
    over the Parquet files (sums of x and x^2, one file in memory at a time); the calibration
    (`calibrate`) runs on the first `max_calibration_clips` clips by (clip_id, source_path) that
    have both signatures of each retrieval config, i.e. those a `StoredIndex` of the whole table
    would pick."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    open_file = open_file or (lambda p: open(p, "rb"))
    cfgs = [resolve_config(c) for c in (RETRIEVAL_CONFIGS if configs is None else configs)]
    pairs = sorted({(c.signature, c.fallback) for c in cfgs if c.fallback})
    sums: dict = {}
    samples: dict = {pair: [] for pair in pairs}
    # Only the columns read below (not the coarse vectors, provenance strings, ...).
    wanted = {"clip_id", "source_path", "signature_version"} | {
        f"{c}_{part}" for c in config_names() for part in ("rows", "features", "histogram")}
    for path in signature_files:
        with open_file(path) as f:
            pf = pq.ParquetFile(f, pre_buffer=False)
            table = pf.read(columns=[n for n in pf.schema_arrow.names if n in wanted],
                            use_threads=False)  # no Arrow pool threads left at exit
        for c in config_names():
            col = f"{c}_features"
            if col not in table.column_names:
                continue
            flat = pc.list_flatten(table.column(col)).to_numpy(zero_copy_only=False)
            if flat.size == 0:
                continue
            x = flat.reshape(-1, N_FEATURES)
            s = sums.setdefault(c, [np.zeros(N_FEATURES), np.zeros(N_FEATURES), 0, 0])
            s1, s2 = _column_sums(x)
            s[0] += s1
            s[1] += s2
            s[2] += x.shape[0]
            s[3] += int(pc.sum(pc.is_valid(table.column(f"{c}_rows"))).as_py() or 0)
        for primary, fallback in pairs:
            if f"{primary}_rows" not in table.column_names or f"{fallback}_rows" not in table.column_names:
                continue
            # only what the calibration reads (RetrievalIndex.from_rows), selected before the
            # filter and sort so that these copy only those columns: the other columns' lists
            # (the paper signature's above all) cost most of the commit as Python objects
            keep = {"clip_id", "source_path", "signature_version"} | {
                f"{c}_{part}" for c in (primary, fallback) for part in ("rows", "features", "histogram")}
            both = table.select([n for n in table.column_names if n in keep])
            both = both.filter(pc.and_(pc.is_valid(both.column(f"{primary}_rows")),
                                       pc.is_valid(both.column(f"{fallback}_rows"))))
            both = both.sort_by([("clip_id", "ascending"), ("source_path", "ascending")]).slice(0, max_calibration_clips)
            sample = samples[(primary, fallback)]
            sample.extend(both.to_pylist())
            sample.sort(key=lambda r: (r["clip_id"], r["source_path"]))
            del sample[max_calibration_clips:]
    scale = {}
    for c, (s1, s2, n, _) in sums.items():
        scale[c] = floored_scale(np.sqrt(np.maximum(s2 / n - (s1 / n) ** 2, 0.0))).tolist()
    norm = {
        "format": NORMALIZATION_FORMAT_VERSION,
        "signature_version": SIGNATURE_FORMAT_VERSION,
        "scale": scale,
        "n_clips": {c: int(v[3]) for c, v in sums.items()},
        "n_rows": {c: int(v[2]) for c, v in sums.items()},
        "scale_method": _SCALE_METHOD,
        "calibration": {},
    }
    for cfg in cfgs:
        sample = samples.get((cfg.signature, cfg.fallback)) if cfg.fallback else None
        if sample and len(sample) >= 2:
            idx = RetrievalIndex.from_rows(sample, configs=(cfg.signature, cfg.fallback), normalization={"scale": scale})
            norm["calibration"].update(calibrate(idx, (cfg,), max_calibration_clips))
    return norm


# --------------------------------------------------------------------------------------------
# Files


def check_normalization(data: Mapping, source: str = "normalization") -> Mapping:
    """Raises NormalizationVersionError unless `data` is of this format and signature version."""
    got = data.get("format")
    if got != NORMALIZATION_FORMAT_VERSION:
        raise NormalizationVersionError(
            f"{source}: normalization format {got!r}, this version of mocap-retrieval reads "
            f"{NORMALIZATION_FORMAT_VERSION!r}; re-run `mocap-retrieval index` to rebuild it")
    got = data.get("signature_version")
    if got != SIGNATURE_FORMAT_VERSION:
        raise NormalizationVersionError(
            f"{source}: made for signatures {got!r}, this version computes {SIGNATURE_FORMAT_VERSION!r}; "
            "re-run `mocap-retrieval index --incremental` to re-index")
    return data


def save_normalization(path: str, data: Mapping) -> None:
    """Write the normalization dict as JSON (any Beam filesystem), adding format / package /
    signature versions. Written to a temporary name and renamed, so a reader never sees half a file."""
    from apache_beam.io.filesystems import FileSystems

    out = dict(data)
    out["format"] = NORMALIZATION_FORMAT_VERSION
    out.setdefault("mocap_retrieval_version", package_version())
    out.setdefault("signature_version", SIGNATURE_FORMAT_VERSION)
    out.setdefault("feature_names", list(FEATURE_NAMES))
    text = json.dumps(jsonable(out), indent=1, sort_keys=True, allow_nan=False) + "\n"
    tmp = f"{path}.tmp-{os.getpid()}"
    with FileSystems.create(tmp) as fh:
        fh.write(text.encode("utf-8"))
    FileSystems.rename([tmp], [path])  # replaces an existing file (os.rename locally, copy + delete on object stores)


def load_normalization(path: str) -> dict:
    """Read a normalization JSON (any Beam filesystem); raises NormalizationVersionError (a
    ValueError) naming both versions on a different format or signature version."""
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(path) as fh:
        data = json.loads(fh.read().decode("utf-8"))
    return dict(check_normalization(data, path))
