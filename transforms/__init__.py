"""mocap_retrieval.transforms: Beam-free cores and the Beam transforms around them.

One public entry point. The cores (readers, signatures, distances) import numpy/scipy only;
the Beam names are loaded on first use, so `from mocap_retrieval.transforms import read_motion`
works in a notebook without Beam, and `from mocap_retrieval import transforms as mt` gives
`mt.IndexFiles`, `mt.IndexTable`, `mt.MotionsToQueries`, `mt.RankQueries`, ... in a pipeline.
"""

from __future__ import annotations

import importlib

from .motion import ERROR_KINDS, Limits, Motion, MotionError
from .readers import read_motion, read_motion_bytes

# Public name -> the module that is its one home (imported on first use).
_LAZY = {
    # Beam transforms: indexing
    "IndexFiles": "index",
    "IndexMotionFiles": "index",
    "IncrementalIndex": "incremental",
    "MatchInputFiles": "matching",
    "WriteIndexTables": "index",
    "FileInfo": "matching",
    # Beam transforms: queries and ranking
    "QueriesFromFiles": "query",
    "MotionsToQueries": "query",
    "RankQueries": "query",
    "Query": "query",
    "IndexTable": "index_table",
    # Beam-free cores
    "compute_signature": "signature",
    "compute_signatures": "signature",
    "Signature": "signature",
    "signature_distance": "distance",
    "RetrievalIndex": "retrieval",
    "RetrievalConfig": "retrieval",
    "rank": "retrieval",
    "evaluate_rankings": "metrics",
    "LabelInfo": "rows",
    "parse_labels": "rows",
}

__all__ = ["ERROR_KINDS", "Limits", "Motion", "MotionError", "read_motion", "read_motion_bytes", *sorted(_LAZY)]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
