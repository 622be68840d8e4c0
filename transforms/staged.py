"""The files written beside a staged signature table and committed with it (Beam-free):
`normalization-<generation>.json` (per-feature scales, calibration) and, from labelled rows,
the learned metric `metric-<generation>.npz`. The batch index job and the streaming commits
both write them here, so both kinds of generation carry the same files.
"""

from __future__ import annotations

import json

from apache_beam.io.filesystems import FileSystems

from . import tables
from .metric import DEFAULT_NOISE, fit_metric_from_tables
from .metric_file import metric_path, save_metric
from .normalization import normalization_from_tables

__all__ = ["METRIC_MODES", "write_normalization"]

METRIC_MODES = ("auto", "labels-only", "none")  # index --metric


def write_normalization(stage: str, generation: str, metric: str = "none") -> dict:
    """Per-feature scales (and the generic->canonical calibration) of the staged signature
    table, written beside it as normalization-<generation>.json; committed with the table.
    metric="auto": also the learned metric (transforms/metric.py) on the table's labelled rows,
    as metric-<generation>.npz, when the labels cover enough classes, with the noise of degraded
    video views of index clips whitened (transforms/degrade.py); "labels-only": the same metric
    without that noise term (archives queried by MoCap files only); "none": no metric."""
    files = tables.list_paths(FileSystems.join(stage, "signatures-*.parquet"))
    norm = normalization_from_tables(files, open_file=FileSystems.open)
    norm["generation"] = generation
    if metric not in METRIC_MODES:
        raise ValueError(f"metric must be one of {', '.join(METRIC_MODES)}, not {metric!r}")
    if metric != "none":
        noise = DEFAULT_NOISE if metric == "auto" else None
        fitted, why = fit_metric_from_tables(files, FileSystems.open, norm, noise=noise)
        if why:
            norm["metric"] = why
        if fitted is not None:
            save_metric(fitted, metric_path(stage, generation), generation)
    tables.write_durable(FileSystems.join(stage, f"normalization-{generation}.json"),
                         json.dumps(norm, indent=1, sort_keys=True).encode("utf-8"))
    return norm
