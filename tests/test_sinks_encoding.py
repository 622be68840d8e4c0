"""(And the content hash of the index rows, last test.) The sink writes float-list columns without dictionary encoding and statistics (a write-speed
choice, transforms/sinks.py): the table read back is the same as with pyarrow's defaults,
values, nulls, schema and metadata, for signature rows of synthetic and real clips and for
error rows."""

from __future__ import annotations

import datetime
import glob
import io
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mocap_retrieval.schemas.tables import ERROR_SCHEMA, schema_with_metadata, signature_schema
from mocap_retrieval.transforms.motion import Motion
from mocap_retrieval.transforms.readers import read_motion
from mocap_retrieval.transforms.rows import LabelInfo, Provenance, signature_row
from mocap_retrieval.transforms.sinks import TableSpec, _float_list_columns, _parquet_bytes

NOW = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)


def _default_bytes(rows, spec) -> bytes:
    table = pa.Table.from_pylist([{k: r.get(k) for k in spec.schema.names} for r in rows], schema=spec.schema)
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def _same_read_back(rows, spec):
    ours = pq.read_table(io.BytesIO(_parquet_bytes(rows, spec)))
    ref = pq.read_table(io.BytesIO(_default_bytes(rows, spec)))
    assert ours.schema.equals(ref.schema, check_metadata=True)
    for name in ref.column_names:
        assert ours.column(name).equals(ref.column(name)), name
    assert ours.equals(ref)


def _row(motion: Motion, name: str) -> dict:
    prov = Provenance(source_path=name, container_path=name, container_size=1, container_mtime=0.0,
                      content_hash=f"h-{name}")
    return signature_row(motion, prov, LabelInfo(label="walk" if len(name) % 2 else None), NOW)


def _spec():
    return TableSpec("signatures", schema_with_metadata(signature_schema(), "signatures", signature_version="x"),
                     ("source_path",))


def test_float_list_columns_are_the_signature_arrays():
    cols = _float_list_columns(signature_schema())
    assert "coarse_vector" in cols and "paper_features" in cols and "canonical_histogram" in cols
    assert not {"joint_names", "dependencies", "reader_notes", "clip_id"} & cols


def test_signature_rows_read_back_identical_synthetic():
    rng = np.random.default_rng(0)
    rows = []
    for k in range(5):
        x = np.cumsum(rng.normal(size=(60 + 10 * k, 6, 3)) * 0.01, axis=0).astype(np.float32)
        rows.append(_row(Motion(x, 30.0, tuple(f"j{i}" for i in range(6)), root=0), f"clip{k}.bvh"))
    assert rows[0]["canonical_features"] is None  # a null float list (unknown joint names)
    _same_read_back(rows, _spec())


def test_signature_and_error_rows_read_back_identical_real(mocap_dir):
    files = sorted(glob.glob(os.path.join(mocap_dir, "cmu", "*.bvh")))[:2] + sorted(
        glob.glob(os.path.join(mocap_dir, "utd_mhad", "*.trc")))[:2]
    if not files:
        pytest.skip(f"no clips under {mocap_dir}")
    _same_read_back([_row(read_motion(f), os.path.basename(f)) for f in files], _spec())
    errors = [{"source_path": f"bad{i}", "container_path": f"bad{i}", "container_size": i, "container_mtime": 0.5,
               "container_hash": None, "stage": "read", "error_kind": "parse_error", "message": "x" * i,
               "signature_version": "v", "time_indexed": NOW} for i in range(3)]
    spec = TableSpec("errors", schema_with_metadata(ERROR_SCHEMA, "errors", signature_version="x"), ("source_path",))
    _same_read_back([{k: r.get(k) for k in spec.schema.names} for r in errors], spec)


def test_content_hash_with_a_precomputed_data_hash_is_the_same():
    """The index hashes a plain file once (its container sha256) and hands that hash to
    content_hash; the result equals hashing afresh, and the given hash is left unchanged."""
    import hashlib

    from mocap_retrieval.transforms.rows import content_hash

    data = bytes(range(256)) * 300
    h = hashlib.sha256(data)
    before = h.hexdigest()
    for deps in ([], [b"asf bytes"], [b"a", b"b"]):
        assert content_hash(data, deps, data_hash=h) == content_hash(data, deps)
    assert h.hexdigest() == before == content_hash(data)
