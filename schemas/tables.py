"""Arrow schemas of every table the project writes: the single source of truth.

Parquet files are written and read with these schemas (Beam's parquetio); the Beam row types
(`beam_row_type`) are derived from them, never declared twice. The signature table has one
column group per configuration of the registry (schemas/signatures.py): `signature_schema()` and
`signature_row_type()` follow it (`SIGNATURE_SCHEMA` / `SignatureRow` are the same objects, looked
up when imported: code that must see a configuration registered later calls the functions).

Signature matrices are stored row-major and flattened (`<config>_features`, `<config>_rows`
rows of 22 float32) rather than as fixed-size lists: Beam 2.78's `ReadFromParquet(as_rows=True)`
cannot read fixed-size-list columns, and flat lists convert to numpy without a Python loop.
"""

from __future__ import annotations

import typing

import pyarrow as pa

from .signatures import config_names

__all__ = [
    "SIGNATURE_SCHEMA",
    "ERROR_SCHEMA",
    "RESULT_SCHEMA",
    "SIGNATURE_CONFIG_NAMES",
    "TABLE_FORMAT_VERSION",
    "COARSE_FORMAT_VERSION",
    "signature_columns",
    "signature_schema",
    "signature_row_type",
    "beam_row_type",
    "schema_with_metadata",
    "SignatureRow",
    "ErrorRow",
    "ResultRow",
]

# 2: `index_options` in the signature and error tables (what --incremental compares).
TABLE_FORMAT_VERSION = "mocap-tables/2"
# Layout of the `coarse_vector` column (transforms/coarse.py); stored in that field's metadata
# ("version"), so a reader recomputes the vectors from the signatures when it differs.
COARSE_FORMAT_VERSION = "mocap-coarse/1"

def signature_columns(config: str) -> list[pa.Field]:
    return [
        pa.field(f"{config}_rows", pa.int32(), nullable=True, metadata={"doc": "rows P of the P x 22 matrix; null if not computed"}),
        pa.field(f"{config}_features", pa.list_(pa.float32()), nullable=True, metadata={"doc": "P x 22 signature, row-major"}),
        pa.field(f"{config}_histogram", pa.list_(pa.float32()), nullable=True, metadata={"doc": "shape distribution h"}),
        pa.field(f"{config}_error", pa.string(), nullable=True, metadata={"doc": "why this configuration has no signature"}),
    ]


_INDEX_OPTIONS = pa.field("index_options", pa.string(), nullable=True, metadata={
    "doc": "JSON of the reader options and input limits that shaped the row; --incremental re-indexes rows whose "
           "options differ from the run's (null in tables before mocap-tables/2)"})

_PROVENANCE = [
    pa.field("source_path", pa.string(), nullable=False, metadata={"doc": "file path, or <archive>/<member>"}),
    pa.field("container_path", pa.string(), nullable=False, metadata={"doc": "the file on the filesystem (the archive for members)"}),
    pa.field("container_size", pa.int64(), nullable=False),
    pa.field("container_mtime", pa.float64(), nullable=False, metadata={"doc": "seconds since the epoch"}),
    pa.field("container_hash", pa.string(), nullable=True, metadata={"doc": "sha256 of the whole container file, when it was read"}),
]


def _signature_schema(configs) -> pa.Schema:
    return pa.schema(
        [
            pa.field("clip_id", pa.string(), nullable=False, metadata={"doc": "stable id derived from the clip's content"}),
            *_PROVENANCE,
            pa.field("content_hash", pa.string(), nullable=False, metadata={"doc": "sha256 of the clip bytes and of the files it depends on"}),
            pa.field("dependencies", pa.list_(pa.string()), nullable=False, metadata={"doc": "other files read (e.g. the ASF of an AMC), as path|size|mtime"}),
            pa.field("format", pa.string(), nullable=False),
            pa.field("joint_count", pa.int32(), nullable=False),
            pa.field("joint_names", pa.list_(pa.string()), nullable=False),
            pa.field("root_joint", pa.string(), nullable=True),
            pa.field("frame_count", pa.int32(), nullable=False),
            pa.field("fps", pa.float64(), nullable=False),
            pa.field("duration_s", pa.float64(), nullable=False),
            pa.field("unit_scale", pa.float64(), nullable=False, metadata={"doc": "file units -> metres"}),
            pa.field("reader_notes", pa.list_(pa.string()), nullable=False),
            pa.field("label", pa.string(), nullable=True),
            pa.field("performer", pa.string(), nullable=True),
            pa.field("dataset", pa.string(), nullable=True, metadata={"doc": "the labels CSV's source column"}),
            pa.field("canonical_family", pa.string(), nullable=True, metadata={"doc": "skeleton family whose names gave the 16 canonical points"}),
            pa.field("signature_version", pa.string(), nullable=False),
            *[f for c in configs for f in signature_columns(c)],
            pa.field("time_indexed", pa.timestamp("us", tz="UTC"), nullable=False),
            pa.field("coarse_vector", pa.list_(pa.float32()), nullable=True, metadata={
                "doc": "fixed-length summary of the signatures for the coarse search stage (transforms/coarse.py); "
                       "null in tables written before it (then computed when the index is loaded)",
                "version": COARSE_FORMAT_VERSION,
            }),
            _INDEX_OPTIONS,
        ]
    )


_SIGNATURE_SCHEMAS: dict[tuple, pa.Schema] = {}


def signature_schema() -> pa.Schema:
    """The signature table's schema: one column group per registered configuration."""
    configs = config_names()
    if configs not in _SIGNATURE_SCHEMAS:
        _SIGNATURE_SCHEMAS[configs] = _signature_schema(configs)
    return _SIGNATURE_SCHEMAS[configs]


ERROR_SCHEMA = pa.schema(
    [
        *_PROVENANCE,
        pa.field("stage", pa.string(), nullable=False, metadata={"doc": "match | archive | read | signature | query"}),
        pa.field("error_kind", pa.string(), nullable=False, metadata={"doc": "one of transforms.motion.ERROR_KINDS"}),
        pa.field("message", pa.string(), nullable=False),
        pa.field("signature_version", pa.string(), nullable=False),
        pa.field("time_indexed", pa.timestamp("us", tz="UTC"), nullable=False),
        _INDEX_OPTIONS,
    ]
)

RESULT_SCHEMA = pa.schema(
    [
        pa.field("query_id", pa.string(), nullable=False, metadata={"doc": "stable id of the query's content"}),
        pa.field("query_path", pa.string(), nullable=False),
        pa.field("rank", pa.int32(), nullable=False, metadata={"doc": "1 = best"}),
        pa.field("clip_id", pa.string(), nullable=False),
        pa.field("clip_path", pa.string(), nullable=False),
        pa.field("distance", pa.float64(), nullable=False),
        pa.field("clip_label", pa.string(), nullable=True),
        pa.field("query_label", pa.string(), nullable=True),
        pa.field("config", pa.string(), nullable=False),
    ]
)


def schema_with_metadata(schema: pa.Schema, table: str, **extra: str) -> pa.Schema:
    meta = {"mocap_retrieval.table": table, "mocap_retrieval.format": TABLE_FORMAT_VERSION}
    meta.update({f"mocap_retrieval.{k}": str(v) for k, v in extra.items()})
    return schema.with_metadata(meta)


def _python_type(t: pa.DataType):
    if pa.types.is_string(t):
        return str
    if pa.types.is_integer(t):
        return int
    if pa.types.is_floating(t):
        return float
    if pa.types.is_boolean(t):
        return bool
    if pa.types.is_timestamp(t):
        import datetime

        return datetime.datetime
    if pa.types.is_list(t):
        return typing.List[_python_type(t.value_type)]  # noqa: UP006 (Beam's typehints want typing.List)
    raise TypeError(f"no Beam row type for {t}")


_ROW_TYPES: dict[str, type] = {}


def beam_row_type(schema: pa.Schema, name: str) -> type:
    """A NamedTuple with the schema's fields (Optional where nullable), for Beam schema-aware PCollections."""
    if name not in _ROW_TYPES:
        _ROW_TYPES[name] = _row_type(schema, name)
    return _ROW_TYPES[name]


def _row_type(schema: pa.Schema, name: str) -> type:
    fields = []
    for f in schema:
        t = _python_type(f.type)
        fields.append((f.name, typing.Optional[t] if f.nullable else t))
    row_type = typing.NamedTuple(name, fields)
    row_type.__module__ = __name__  # picklable by reference on every worker (module __getattr__ below)
    return row_type


_SIGNATURE_ROWS: dict[tuple, type] = {}


def signature_row_type() -> type:
    """The Beam row type of `signature_schema()`: one type per set of registered configurations."""
    configs = config_names()
    if configs not in _SIGNATURE_ROWS:
        _SIGNATURE_ROWS[configs] = _row_type(signature_schema(), "SignatureRow")
    return _SIGNATURE_ROWS[configs]


def __getattr__(name: str):
    # The registry-derived names, current when looked up (module constants would freeze them).
    if name == "SIGNATURE_SCHEMA":
        return signature_schema()
    if name == "SignatureRow":
        return signature_row_type()
    if name == "SIGNATURE_CONFIG_NAMES":
        return config_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


ErrorRow = beam_row_type(ERROR_SCHEMA, "ErrorRow")
ResultRow = beam_row_type(RESULT_SCHEMA, "ResultRow")
