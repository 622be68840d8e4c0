"""The index pipeline: transforms under TestPipeline, and the whole job with its tables."""

from __future__ import annotations

import datetime
import os
import time

import numpy as np
import pytest
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import BeamAssertException, assert_that

from conftest import RUNNERS, random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main
from mocap_retrieval.schemas import ERROR_SCHEMA, SIGNATURE_SCHEMA
from mocap_retrieval.transforms.index import ERROR, SIGNATURE, IndexMotionFiles

FIXED_TIME = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)


def accounted_for(expected_sources: dict[str, str]):
    """Matcher: every expected source appears exactly once, as the given kind."""

    def _check(actual):
        got = {}
        for kind, row in actual:
            src = os.path.basename(row["source_path"])
            if src in got:
                raise BeamAssertException(f"{src} appears twice")
            got[src] = kind
        if got != expected_sources:
            raise BeamAssertException(f"expected {expected_sources}, got {got}")

    return _check


def rows_follow_schema(actual):
    for kind, row in actual:
        schema = SIGNATURE_SCHEMA if kind == SIGNATURE else ERROR_SCHEMA
        missing = [f.name for f in schema if f.name not in row or (row[f.name] is None and not f.nullable)]
        if missing:
            raise BeamAssertException(f"{row['source_path']}: missing {missing}")


def test_index_transform_accounts_for_every_file(clip_dir):
    expected = {
        "walk_0.npy": SIGNATURE, "walk_1.npy": SIGNATURE, "walk_2.npy": SIGNATURE,
        "kinect_0.trc": SIGNATURE, "broken.bvh": ERROR, "notes.csv": ERROR,
    }  # fmt: skip
    with TestPipeline() as p:
        rows = p | IndexMotionFiles([str(clip_dir / "**")], indexed_at=FIXED_TIME)
        assert_that(rows, accounted_for(expected))
        assert_that(rows, rows_follow_schema, label="schema")


def _run(inputs, out, *extra, beam_args=()):
    argv = ["index", *sum((["--input", i] for i in inputs), []), "--output", str(out), *extra, *beam_args]
    assert cli_main(argv) == 0
    return tables.read_table(str(out), "signatures"), tables.read_table(str(out), "errors")


def _comparable(table, drop=("time_indexed",)):
    rows = table.drop_columns([c for c in drop if c in table.column_names]).to_pylist()
    return sorted(rows, key=lambda r: r["source_path"])


def test_index_job_tables_and_errors(clip_dir, tmp_path):
    sig, err = _run([str(clip_dir / "**")], tmp_path / "idx")
    assert sig.schema.names == SIGNATURE_SCHEMA.names
    assert sig.num_rows == 4 and err.num_rows == 2
    kinds = dict(zip([os.path.basename(p) for p in err.column("source_path").to_pylist()], err.column("error_kind").to_pylist()))
    assert kinds == {"broken.bvh": kinds["broken.bvh"], "notes.csv": "not_a_clip"}
    assert kinds["broken.bvh"] in ("truncated", "parse_error")
    row = [r for r in sig.to_pylist() if r["source_path"].endswith("walk_0.npy")][0]
    assert row["paper_rows"] == 15 * 14 // 2
    assert len(row["paper_features"]) == row["paper_rows"] * 22
    assert row["frame_count"] == 120 and row["joint_count"] == 15
    assert row["clip_id"].startswith("clip-") and row["content_hash"]
    assert row["canonical_rows"] is None and row["canonical_error"]  # unnamed points: no canonical signature


def test_same_input_twice_gives_identical_rows(clip_dir, tmp_path):
    a, _ = _run([str(clip_dir / "**")], tmp_path / "a")
    b, _ = _run([str(clip_dir / "**")], tmp_path / "b")
    assert _comparable(a) == _comparable(b)
    # and the same content elsewhere gets the same clip ids
    assert sorted(a.column("clip_id").to_pylist()) == sorted(b.column("clip_id").to_pylist())


def test_rerun_into_same_directory_replaces_the_table(clip_dir, tmp_path):
    out = tmp_path / "idx"
    _run([str(clip_dir / "**")], out)
    first = set(os.listdir(out))
    _run([str(clip_dir / "**")], out)
    second = set(os.listdir(out))
    assert first <= second, "the previous generation is kept until the next commit (--keep-generations 1)"
    _run([str(clip_dir / "**")], out)
    third = set(os.listdir(out))
    parquet = [f for f in third if f.endswith(".parquet")]
    assert len([f for f in parquet if f.startswith("signatures-")]) >= 1
    assert not (first & third) - {"_table.json"}, "generations beyond the kept one must be gone"
    assert not [f for f in third if f.startswith((".staging", "._table", "_lock"))]


def test_incremental_touches_exactly_the_changed_files(clip_dir, tmp_path):
    out = tmp_path / "idx"
    t0 = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)
    _run([str(clip_dir / "**")], out, "--indexed-at", t0.isoformat())

    # no change: nothing recomputed, rows identical
    t1 = datetime.datetime(2026, 1, 2, tzinfo=datetime.timezone.utc)
    sig, err = _run([str(clip_dir / "**")], out, "--incremental", "--indexed-at", t1.isoformat())
    assert set(sig.column("time_indexed").to_pylist()) == {t0}
    assert set(err.column("time_indexed").to_pylist()) == {t0}

    # add one, change one, delete one, touch one (new mtime, same bytes)
    np.save(clip_dir / "new_clip.npy", random_walk_clip(seed=99))
    np.save(clip_dir / "walk_1.npy", random_walk_clip(seed=123))
    os.remove(clip_dir / "walk_2.npy")
    later = time.time() + 5
    os.utime(clip_dir / "walk_0.npy", (later, later))
    t2 = datetime.datetime(2026, 1, 3, tzinfo=datetime.timezone.utc)
    sig, err = _run([str(clip_dir / "**")], out, "--incremental", "--indexed-at", t2.isoformat())
    by_name = {os.path.basename(r["source_path"]): r for r in sig.to_pylist()}
    assert set(by_name) == {"walk_0.npy", "walk_1.npy", "new_clip.npy", "kinect_0.trc"}
    fresh = {n for n, r in by_name.items() if r["time_indexed"] == t2}
    assert fresh == {"walk_1.npy", "new_clip.npy"}
    assert by_name["walk_0.npy"]["container_mtime"] == pytest.approx(later, abs=1e-3)  # touched: reused, mtime updated

    # matches a full re-index of the same files, apart from time_indexed
    full, _ = _run([str(clip_dir / "**")], tmp_path / "full")
    assert _comparable(sig) == _comparable(full)


def test_labels_csv_fills_label_columns(clip_dir, tmp_path):
    labels = tmp_path / "labels.csv"
    labels.write_text("path,label,performer,source\nx/walk_0.npy,walk,p1,synthetic\nkinect_0.trc,wave,p2,kinect\n")
    sig, _ = _run([str(clip_dir / "**")], tmp_path / "idx", "--labels", str(labels))
    got = {os.path.basename(r["source_path"]): (r["label"], r["performer"], r["dataset"]) for r in sig.to_pylist()}
    assert got["walk_0.npy"] == ("walk", "p1", "synthetic")
    assert got["kinect_0.trc"] == ("wave", "p2", "kinect")
    assert got["walk_1.npy"] == (None, None, None)


@pytest.mark.slow
def test_multiprocess_direct_runner_gives_the_same_rows(clip_dir, tmp_path):
    a, ea = _run([str(clip_dir / "**")], tmp_path / "a", "--indexed-at", FIXED_TIME.isoformat())
    b, eb = _run([str(clip_dir / "**")], tmp_path / "b", "--indexed-at", FIXED_TIME.isoformat(), beam_args=RUNNERS["direct-multiprocess"])
    assert _comparable(a, drop=()) == _comparable(b, drop=())
    assert _comparable(ea, drop=()) == _comparable(eb, drop=())


def test_real_files_of_every_format(mocap_dir, tmp_path):
    """A few real files per format, the archive member naming, and labels from the manifest."""
    inputs = [
        str(mocap_dir / "cmu" / "01_01.bvh"),
        str(mocap_dir / "hdm05" / "bd" / "HDM_bd_depositFloorR*_001_120.amc"),
        str(mocap_dir / "hdm05" / "bd" / "HDM_bd.asf"),
        str(mocap_dir / "utd_mhad" / "a1_s1_t1.trc"),
        str(mocap_dir / "c3d" / "85_02.c3d"),
        str(mocap_dir / "deepmimic" / "humanoid3d_walk.txt"),
    ]
    sig, err = _run(inputs, tmp_path / "idx", "--labels", str(mocap_dir / "manifest.csv"))
    formats = sorted(set(sig.column("format").to_pylist()))
    assert {"bvh", "c3d", "trc"} <= set(formats), (formats, err.to_pylist())
    assert all(r["label"] for r in sig.to_pylist() if r["format"] in ("bvh", "trc"))
    assert set(err.column("error_kind").to_pylist()) <= {"not_a_clip"}


def test_hostile_files_become_error_rows(clip_dir, tmp_path):
    """A path-traversal zip, a zip bomb and a BVH declaring 10^9 frames: error rows, the rest indexed."""
    import io
    import zipfile

    with zipfile.ZipFile(clip_dir / "evil.zip", "w") as z:
        z.writestr("../escape.bvh", b"HIERARCHY")
        buf = io.BytesIO()
        np.save(buf, random_walk_clip(seed=5))
        z.writestr("good/inside.npy", buf.getvalue())
    with zipfile.ZipFile(clip_dir / "bomb.zip", "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr("bomb.npy", b"\0" * (64 * 2**20))  # 64 MiB of zeros, ~64 KiB compressed
    (clip_dir / "huge.bvh").write_text(
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
        " End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 1000000000\nFrame Time: 0.0083333\n0 0 0 0 0 0\n"
    )
    t = time.perf_counter()
    sig, err = _run([str(clip_dir / "**")], tmp_path / "idx", "--max-file-bytes", str(8 * 2**20))
    assert time.perf_counter() - t < 120
    kinds = {os.path.basename(r["source_path"]): r["error_kind"] for r in err.to_pylist()}
    assert kinds["escape.bvh"] == "unsafe_archive"
    assert kinds["bomb.npy"] in ("limit_exceeded", "unsafe_archive")
    assert kinds["huge.bvh"] in ("limit_exceeded", "truncated")
    assert any(r["source_path"].endswith("evil.zip/good/inside.npy") for r in sig.to_pylist())


def test_a_bundle_lists_a_folder_once_for_its_clips_siblings(mocap_dir, tmp_path, monkeypatch):
    """The AMC clips of one folder find their ASF through one listing per bundle (each clip used
    to list the folder, matching every name in it: quadratic in the folder's size), and every
    clip still records the ASF it read (content hash and dependencies) as before."""
    import glob
    import os

    from mocap_retrieval.transforms import index as index_mod
    from mocap_retrieval.transforms.motion import Limits

    amcs = sorted(glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.amc")))[:5]
    for f in amcs + glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.asf")):
        os.symlink(f, tmp_path / os.path.basename(f))
    ex = index_mod._ExpandClipsFn(Limits())
    tasks = [t for f in sorted(glob.glob(str(tmp_path / "*.amc"))) for t in ex.process(index_mod.file_info_from(f))]
    patterns = []
    real = index_mod.match_literal
    monkeypatch.setattr(index_mod, "match_literal", lambda p: patterns.append(p) or real(p))

    def run(one_bundle):
        fn = index_mod._IndexClipFn(None, Limits(), {}, "2026-01-01T00:00:00+00:00")
        out = []
        for i, t in enumerate(tasks):
            if one_bundle and i == 0 or not one_bundle:
                fn.start_bundle()
            out += list(fn.process(t))
            if not one_bundle:
                fn.finish_bundle()
        fn.finish_bundle()
        return out

    bundled = run(True)
    assert len(patterns) == 1 and patterns[0].endswith("/*")  # one listing, no per-clip stat of the ASF
    patterns.clear()
    separate = run(False)
    assert len(patterns) == len(tasks)
    assert [k for k, _ in bundled] == ["signature"] * len(tasks)
    for (_, a), (_, b) in zip(bundled, separate):
        assert a["content_hash"] == b["content_hash"] and a["dependencies"] == b["dependencies"]
        assert any(d.endswith("HDM_bd.asf") or "HDM_bd.asf|" in d for d in a["dependencies"])
