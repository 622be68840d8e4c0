"""Normalization (transforms/normalization.py): one calibration rule for stored tables and
in-memory indexes, and normalization files with a version check."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mocap_retrieval.transforms.normalization import (
    MAX_CALIBRATION_CLIPS,
    NORMALIZATION_FORMAT_VERSION,
    NormalizationVersionError,
    calibrate,
    fit_normalization,
    load_normalization,
    normalization_from_tables,
    save_normalization,
)
from mocap_retrieval.transforms.retrieval import clip_distances
from mocap_retrieval.transforms.rows import signature_from_row
from mocap_retrieval.transforms.signature import N_FEATURES, SIGNATURE_FORMAT_VERSION
from mocap_retrieval.transforms.store import StoredIndex, read_tables


def _features(rng, rows: int, registered: bool) -> list[float]:
    f = rng.gamma(2.0, 1.0, size=(rows, N_FEATURES)).astype(np.float32)
    if registered:
        f = f[np.argsort(f[:, 0], kind="stable")]
    return f.reshape(-1).tolist()


def _rows(n: int, seed: int) -> list[dict]:
    """Signature-table rows in a shuffled clip-id order; every 5th clip has no canonical signature."""
    rng = np.random.default_rng(seed)
    out = []
    for i in rng.permutation(n):
        row = {"clip_id": f"clip-{i:04d}", "source_path": f"/data/{i}.bvh", "label": None, "performer": None,
               "signature_version": SIGNATURE_FORMAT_VERSION}
        for c, ok, rows in (("paper", True, int(rng.integers(8, 20))), ("generic", True, int(rng.integers(8, 20))),
                            ("canonical", i % 5 != 0, 120)):
            row[f"{c}_rows"] = rows if ok else None
            row[f"{c}_features"] = _features(rng, rows, c != "canonical") if ok else None
            row[f"{c}_histogram"] = (np.full(20, 0.05, np.float32).tolist()) if ok else None
        out.append(row)
    return out


def _schema(configs=("paper", "generic", "canonical")):
    fields = [pa.field("clip_id", pa.string()), pa.field("source_path", pa.string()), pa.field("label", pa.string()),
              pa.field("performer", pa.string()), pa.field("signature_version", pa.string())]
    for c in configs:
        fields += [pa.field(f"{c}_rows", pa.int32()), pa.field(f"{c}_features", pa.list_(pa.float32())),
                   pa.field(f"{c}_histogram", pa.list_(pa.float32()))]
    return pa.schema(fields)


@pytest.fixture(scope="module")
def table_files(tmp_path_factory):
    """A table of 70 clips (56 with both canonical and generic) in two Parquet files."""
    d = tmp_path_factory.mktemp("normtable")
    rows = _rows(70, seed=1)
    files = []
    for k, part in enumerate((rows[:33], rows[33:])):
        path = d / f"signatures-{k}.parquet"
        pq.write_table(pa.Table.from_pylist(part, schema=_schema()), path)
        files.append(str(path))
    return files


def test_one_calibration_rule_for_tables_and_indexes(table_files):
    norm = normalization_from_tables(table_files)
    cal = norm["calibration"]["default"]
    assert cal["n_pairs"] == MAX_CALIBRATION_CLIPS * (MAX_CALIBRATION_CLIPS - 1) // 2 and cal["factor"] > 0
    assert "paper" not in norm["calibration"]  # no fallback, no factor
    # the stored index of the table (ordered by clip id) with the table's scales: exactly the same entry
    stored = StoredIndex(read_tables(table_files), {"scale": norm["scale"]})
    assert calibrate(stored.index) == norm["calibration"]
    # in memory (scales as np.std, not streamed sums): the same clips, the same factor up to rounding
    fitted = fit_normalization(StoredIndex(read_tables(table_files), None).index)
    got = fitted["calibration"]["default"]
    assert got["n_pairs"] == cal["n_pairs"] and got["factor"] == pytest.approx(cal["factor"], rel=1e-9)
    for c in ("paper", "generic", "canonical"):
        np.testing.assert_allclose(fitted["scale"][c], norm["scale"][c], rtol=1e-9)
    assert fitted["n_clips"] == norm["n_clips"] == {"paper": 70, "generic": 70, "canonical": 56}


def test_calibration_uses_the_first_clips_in_index_order(table_files):
    """The factor of 2 clips is the median ratio over their one pair: the first two by clip id."""
    norm = normalization_from_tables(table_files, max_calibration_clips=2)
    cal = norm["calibration"]["default"]
    rows = sorted((r for r in read_tables(table_files).to_pylist() if r["canonical_rows"] is not None),
                  key=lambda r: r["clip_id"])[:2]
    stored = StoredIndex(read_tables(table_files), {"scale": norm["scale"]})
    q = {c: signature_from_row(rows[0], c) for c in ("canonical", "generic")}
    pos = int(np.flatnonzero(stored.clip_ids == rows[1]["clip_id"])[0])
    d_main = clip_distances(q, stored.index, "default")[pos]
    d_fb = clip_distances({"generic": q["generic"]}, stored.index, "default")[pos]  # no calibration given: factor 1
    assert cal["n_pairs"] == 1 and cal["factor"] == pytest.approx(d_main / d_fb, rel=1e-12)


def test_normalization_file_roundtrip_and_version_check(table_files, tmp_path):
    norm = normalization_from_tables(table_files)
    path = str(tmp_path / "normalization.json")
    save_normalization(path, norm)
    save_normalization(path, norm)  # replaces an existing file
    loaded = load_normalization(path)
    assert loaded["scale"] == norm["scale"] and loaded["calibration"] == norm["calibration"]
    assert loaded["format"] == NORMALIZATION_FORMAT_VERSION and "mocap_retrieval_version" in loaded
    assert [p.name for p in tmp_path.iterdir()] == ["normalization.json"]  # no temporary left

    stale = dict(loaded, signature_version="mocap-signature/0")
    (tmp_path / "old.json").write_text(json.dumps(stale))
    with pytest.raises(NormalizationVersionError, match=r"'mocap-signature/0'.*'mocap-signature/1'.*--incremental"):
        load_normalization(str(tmp_path / "old.json"))
    (tmp_path / "future.json").write_text(json.dumps(dict(loaded, format="mocap-normalization/9")))
    with pytest.raises(ValueError, match=r"'mocap-normalization/9'.*'mocap-normalization/1'"):
        load_normalization(str(tmp_path / "future.json"))
