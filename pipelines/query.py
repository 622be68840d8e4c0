"""The query and evaluate jobs: query files -> ranked result rows (+ metrics and a report)."""

from __future__ import annotations

import datetime
import json
import time
from dataclasses import dataclass, field

import apache_beam as beam
from apache_beam.io.filesystems import FileSystems
from apache_beam.options.pipeline_options import PipelineOptions

from mocap_retrieval.transforms.retrieval import resolve_config
from mocap_retrieval.transforms.index import ERROR
from mocap_retrieval.transforms.index_table import IndexTable
from mocap_retrieval.transforms.motion import Limits
from mocap_retrieval.transforms.query import RESULT, QueriesFromFiles, RankQueries
from mocap_retrieval.transforms.weights import check_weights_file

from ..transforms import tables
from .index import _counters, load_labels
from .runner import make_pipeline

__all__ = ["QueryJob", "run_query", "run_evaluate", "load_weights"]

QUERY_TABLES = ("results", "errors")


@dataclass
class QueryJob:
    index: str
    queries: list[str]
    output: str
    top_k: int | None = 10
    config: str = "default"
    weights: str | None = None
    labels: str | None = None
    exclude_self: bool = False
    exclude_same_performer: bool = False
    shard_size: int = 20_000
    force_mode: str | None = None  # "whole_index" | "sharded" (tests compare both)
    limits: Limits = field(default_factory=Limits)
    reader_options: dict = field(default_factory=dict)
    num_shards: int = 0
    model_dir: str | None = None
    export_skeletons: str | None = None
    shortlist: int | None = None  # K of the coarse stage (transforms/coarse.py); None = exact search
    metric: str = "auto"  # "auto": the index's learned metric when it has one (transforms/metric.py); "none"


def load_weights(path: str | None, config):
    """A weights JSON written by `fit-weights` -> the retrieval config with those weights."""
    cfg = resolve_config(config)
    if not path:
        return cfg
    with FileSystems.open(path) as f:
        data = json.loads(f.read().decode("utf-8"))
    if data.get("config") not in (None, cfg.name):
        raise ValueError(f"{path} holds weights for config {data.get('config')!r}, not {cfg.name!r}")
    return cfg.with_weights(*check_weights_file(data, cfg))  # finite, bounded, not all zero


def build_query_pipeline(p: beam.Pipeline, job: QueryJob, generation: str, table: IndexTable | None = None):
    from mocap_retrieval.schemas import ERROR_SCHEMA, RESULT_SCHEMA, schema_with_metadata

    # One read of _table.json: the files, their row count, the normalization and the metric all
    # come from the same generation (a commit in between cannot mix two); a worker that finds
    # that generation deleted (two commits during the query) ranks against the current one.
    table = table or IndexTable(job.index)
    config = load_weights(job.weights, job.config)
    if job.metric not in ("auto", "none"):
        raise ValueError(f"metric must be 'auto' or 'none', not {job.metric!r}")
    now = datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)
    # Resolved on each worker (explicit dir, else $MOCAP_RETRIEVAL_MODEL_DIR, ../shared/models,
    # the user cache): the launcher's own paths need not exist on a distributed worker.
    model_dir = job.model_dir
    if job.export_skeletons and not FileSystems.exists(job.export_skeletons):
        FileSystems.mkdirs(job.export_skeletons)
    queries = p | "Queries" >> QueriesFromFiles(job.queries, load_labels(job.labels), job.limits, job.reader_options, now,
                                                model_dir=model_dir, export_skeletons=job.export_skeletons)
    ranked = queries | "Rank" >> RankQueries(
        table,
        top_k=job.top_k,
        config=config,
        metric=job.metric,
        shard_size=job.shard_size,
        shortlist=job.shortlist,
        exclude_self=job.exclude_self,
        exclude_same_performer=job.exclude_same_performer,
        indexed_at=now,
        force_mode=job.force_mode,
    )
    from mocap_retrieval.transforms.sinks import TableSpec, WriteTables

    stage = tables.staging_dir(job.output, generation)
    res_schema = schema_with_metadata(RESULT_SCHEMA, "results", config=config.name)
    err_schema = schema_with_metadata(ERROR_SCHEMA, "errors")
    # One terminal write stage for both tables (complete on runners that compute only the last transform).
    specs = {
        RESULT: TableSpec("results", res_schema, sort_by=("query_path", "rank")),
        ERROR: TableSpec("errors", err_schema, sort_by=("source_path", "stage", "error_kind", "message")),
    }
    ranked | "Write" >> WriteTables(stage, specs, generation=generation, num_shards=job.num_shards)
    return ranked


def run_query(job: QueryJob, pipeline_options: PipelineOptions | None = None, table: IndexTable | None = None) -> dict:
    if not FileSystems.exists(job.output):
        FileSystems.mkdirs(job.output)
    generation = tables.new_generation()
    options = pipeline_options or PipelineOptions()
    start = time.perf_counter()
    with make_pipeline(options) as p:
        build_query_pipeline(p, job, generation, table)
    manifest = tables.commit_tables(job.output, generation, extra={"index": job.index, "config": job.config}, table_names=QUERY_TABLES)
    results = tables.read_table(job.output, "results")
    errors = tables.read_table(job.output, "errors")
    return {
        "output": job.output,
        "results": results.num_rows,
        "queries": len(set(results.column("query_path").to_pylist())),
        "errors": errors.num_rows,
        "seconds": round(time.perf_counter() - start, 2),
        "config": job.config,
        "counters": _counters(p.result),
        "files": manifest["files"],
    }


def run_evaluate(job: QueryJob, pipeline_options: PipelineOptions | None = None) -> dict:
    """Rank the whole index for every labelled query, then metrics.json and report.html."""
    from mocap_retrieval.transforms.metrics import evaluate_rankings
    from mocap_retrieval.transforms.report import render_report

    if not job.labels:
        raise ValueError("evaluate needs --labels")
    job = QueryJob(**{**job.__dict__, "top_k": None})  # AP needs the whole ranking
    # The clips' labels and sources come from the generation the queries are ranked against,
    # read before the query runs (a commit during it cannot give them another generation's).
    table = IndexTable(job.index)
    from mocap_retrieval.transforms.store import read_tables

    index = read_tables(table.signature_files, FileSystems.open, configs=()).select(
        ["clip_id", "source_path", "label", "dataset"]).to_pylist()
    summary = run_query(job, pipeline_options, table)
    results = tables.read_table(job.output, "results").to_pylist()
    labels = load_labels(job.labels) or {}
    by_query: dict[str, list[dict]] = {}
    for r in sorted(results, key=lambda r: (r["query_path"], r["rank"])):
        by_query.setdefault(r["query_path"], []).append(r)
    clip_labels = {r["source_path"]: r["label"] for r in index}
    clip_sources = {r["source_path"]: r["dataset"] for r in index}
    import posixpath

    queries = sorted(q for q, rows in by_query.items() if rows[0]["query_label"])
    rankings = [[r["clip_path"] for r in by_query[q]] for q in queries]
    query_labels = [by_query[q][0]["query_label"] for q in queries]
    # The ranking holds every clip left after the exclusions, so R is counted on it.
    n_relevant = [sum(clip_labels.get(c) == lab for c in rk) for rk, lab in zip(rankings, query_labels)]
    query_sources = [getattr(labels.get(posixpath.basename(q)), "dataset", None) for q in queries]
    metrics = evaluate_rankings(
        rankings, query_labels, clip_labels, clip_sources=clip_sources, query_sources=query_sources,
        query_ids=queries, distances=[[r["distance"] for r in by_query[q]] for q in queries], n_relevant=n_relevant,
    )
    # What the report may show: P@n only for n every ranking can fill; the own-source share
    # only when the index has more than one source.
    metrics["ranking_length"] = min((len(rk) for rk in rankings), default=0)
    metrics["n_sources"] = len({s for s in clip_sources.values() if s})
    metrics["config"] = job.config
    metrics["index"] = job.index
    metrics["exclusions"] = {"exclude_self": job.exclude_self, "exclude_same_performer": job.exclude_same_performer}
    metrics["query_errors"] = summary["errors"]
    from mocap_retrieval.transforms.metrics import leak_warning, leaky_queries

    used_metric = job.metric == "auto" and table.metric is not None
    leaky = leaky_queries(queries, [r["source_path"] for r in index if r["label"]]) if used_metric else []
    warning = leak_warning(len(leaky), len(queries))
    metrics["warnings"] = [warning] if warning else []
    if warning:
        import sys

        print(warning, file=sys.stderr)
    with FileSystems.create(FileSystems.join(job.output, "metrics.json")) as f:
        f.write(json.dumps(metrics, indent=1, sort_keys=True, default=str).encode("utf-8"))
    html = render_report(metrics, title=f"mocap-retrieval evaluation ({job.config})")
    with FileSystems.create(FileSystems.join(job.output, "report.html")) as f:
        f.write(html.encode("utf-8"))
    summary.update(macro_map=metrics.get("macro_map"), micro_map=metrics.get("micro_map"), p_at_n=metrics.get("p_at_n"),
                   warnings=metrics["warnings"])
    return summary
