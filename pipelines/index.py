"""The index job: MoCap files -> signature table + error table (a Beam pipeline)."""

from __future__ import annotations

import datetime
import logging
import time
from dataclasses import dataclass, field

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.options.pipeline_options import PipelineOptions

from mocap_retrieval.transforms.index import (
    ERROR,
    SIGNATURE,
    IncrementalIndex,
    IndexMotionFiles,
    WriteIndexTables,
)
from mocap_retrieval.transforms.motion import Limits
from mocap_retrieval.transforms.rows import parse_labels

from . import tables

__all__ = ["IndexJob", "run_index", "load_labels", "read_existing_rows"]

log = logging.getLogger(__name__)


def load_labels(path: str | None):
    if not path:
        return None
    with FileSystems.open(path) as f:
        return parse_labels(f)  # streamed, line-bounded (a 1 GiB line costs 64 KiB)


@dataclass
class IndexJob:
    inputs: list[str]
    output: str
    labels: str | None = None
    incremental: bool = False
    limits: Limits = field(default_factory=Limits)
    reader_options: dict = field(default_factory=dict)
    indexed_at: datetime.datetime | None = None
    num_shards: int = 0
    metric: str = "auto"  # "auto": fit the learned metric when --labels cover enough classes; "none"


class ReadExistingRows(beam.PTransform):
    """The current signature and error tables of a directory as ("signature"|"error", row)."""

    def __init__(self, directory: str):
        super().__init__()
        self.directory = directory

    def expand(self, pbegin):
        from apache_beam.io.parquetio import ReadAllFromParquet

        parts = []
        for table, kind in (("signatures", SIGNATURE), ("errors", ERROR)):
            files = tables.current_files(self.directory, table)
            # Create + ReadAll rather than ReadFromParquet: works on runners without Read support.
            rows = (
                pbegin
                | f"{table}Files" >> beam.Create(files)
                | f"Read{table}" >> ReadAllFromParquet()
                | f"Tag{table}" >> beam.Map(lambda r, k=kind: (k, r))
            )
            parts.append(rows)
        return tuple(parts) | "AllExisting" >> beam.Flatten()


def read_existing_rows(directory: str):
    return ReadExistingRows(directory)


def build_index_pipeline(p: beam.Pipeline, job: IndexJob, generation: str):
    labels = load_labels(job.labels)
    indexed_at = job.indexed_at or datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    if job.incremental and tables.current_files(job.output, "signatures") + tables.current_files(job.output, "errors"):
        existing = p | "Existing" >> ReadExistingRows(job.output)
        rows = p | "Incremental" >> IncrementalIndex(job.inputs, existing, labels, job.limits, job.reader_options, indexed_at)
    else:
        rows = p | "Index" >> IndexMotionFiles(job.inputs, labels, job.limits, job.reader_options, indexed_at)
    rows | "Write" >> WriteIndexTables(tables.staging_dir(job.output, generation), num_shards=job.num_shards, generation=generation)
    return rows


def write_normalization(stage: str, generation: str, metric: str = "none") -> dict:
    """Per-feature scales (and the generic->canonical calibration) of the staged signature
    table, written beside it as normalization-<generation>.json; committed with the table.
    metric="auto": also the learned metric (transforms/metric.py) on the table's labelled rows,
    as metric-<generation>.npz, when the labels cover enough classes."""
    import json

    from mocap_retrieval.transforms.distance import normalization_from_tables

    files = sorted(m.path for m in FileSystems.match([FileSystems.join(stage, "signatures-*.parquet")])[0].metadata_list)
    norm = normalization_from_tables(files, open_file=FileSystems.open)
    norm["generation"] = generation
    if metric == "auto":
        from mocap_retrieval.transforms.metric import fit_metric_from_tables, metric_path, save_metric

        fitted, why = fit_metric_from_tables(files, FileSystems.open, norm)
        if why:
            norm["metric"] = why
        if fitted is not None:
            save_metric(fitted, metric_path(stage, generation), generation)
    with FileSystems.create(FileSystems.join(stage, f"normalization-{generation}.json")) as f:
        f.write(json.dumps(norm, indent=1, sort_keys=True).encode("utf-8"))
    return norm


def _counters(result) -> dict[str, int]:
    out: dict[str, int] = {}
    try:
        for c in result.metrics().query()["counters"]:
            out[c.key.metric.name] = out.get(c.key.metric.name, 0) + int(c.committed or c.attempted or 0)
    except Exception:
        pass
    return dict(sorted(out.items()))


def run_index(job: IndexJob, pipeline_options: PipelineOptions | None = None) -> dict:
    """Run the index job and commit its tables; returns a summary (counts, seconds, runner)."""
    FileSystems.mkdirs(job.output) if not FileSystems.exists(job.output) else None
    generation = tables.new_generation()
    options = pipeline_options or PipelineOptions()
    start = time.perf_counter()
    with beam.Pipeline(options=options) as p:
        build_index_pipeline(p, job, generation)
    result = p.result if hasattr(p, "result") else None
    # auto: fitted from the table's label column (set by --labels, kept by --incremental runs)
    write_normalization(tables.staging_dir(job.output, generation), generation, job.metric)
    manifest = tables.commit_tables(job.output, generation)
    seconds = time.perf_counter() - start
    sig = tables.read_table(job.output, "signatures")
    err = tables.read_table(job.output, "errors")
    summary = {
        "output": job.output,
        "generation": generation,
        "signatures": sig.num_rows,
        "errors": err.num_rows,
        "seconds": round(seconds, 2),
        "runner": options.get_all_options().get("runner") or "DirectRunner",
        "counters": _counters(result) if result is not None else {},
        "files": manifest["files"],
    }
    if err.num_rows:
        kinds: dict[str, int] = {}
        for k in err.column("error_kind").to_pylist():
            kinds[k] = kinds.get(k, 0) + 1
        summary["errors_by_kind"] = dict(sorted(kinds.items()))
    return summary
