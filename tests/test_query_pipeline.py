"""The query job: ranked result rows, whole-index vs sharded scoring, runners, errors."""

from __future__ import annotations

import os

import numpy as np
import pytest
from apache_beam.options.pipeline_options import PipelineOptions

from conftest import KINECT, RUNNERS, random_walk_clip, write_keypoint_query, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.pipelines.query import QueryJob, run_query
from mocap_retrieval.schemas import RESULT_SCHEMA



@pytest.fixture(scope="module")
def small_index(tmp_path_factory):
    """20 clips: named Kinect-style TRC (canonical signature) and unnamed .npy (generic only)."""
    root = tmp_path_factory.mktemp("qidx")
    clips = root / "clips"
    clips.mkdir()
    labels = ["path,label,performer,source"]
    for i in range(10):
        write_trc(clips / f"k{i:02d}.trc", random_walk_clip(frames=90, joints=20, seed=i, scale=0.01 * (1 + i % 3)), names=KINECT)
        labels.append(f"k{i:02d}.trc,class{i % 3},p{i % 2},kinect")
        np.save(clips / f"n{i:02d}.npy", random_walk_clip(frames=100, joints=12, seed=100 + i, scale=0.01 * (1 + i % 3)))
        labels.append(f"n{i:02d}.npy,class{i % 3},p{i % 2},numpy")
    (root / "labels.csv").write_text("\n".join(labels) + "\n")
    (clips / "garbage.bvh").write_bytes(b"\x00\x01garbage")
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(root / "index"), labels=str(root / "labels.csv")))
    return root


def _query(small_index, out, beam_args=(), **kw):
    job = QueryJob(index=str(small_index / "index"), queries=[str(small_index / "clips" / "*")], output=str(out),
                   labels=str(small_index / "labels.csv"), **kw)
    summary = run_query(job, PipelineOptions(list(beam_args)))
    return summary, tables.read_table(str(out), "results"), tables.read_table(str(out), "errors")


def _rows(table):
    return sorted(table.to_pylist(), key=lambda r: (r["query_path"], r["rank"]))


def test_results_follow_schema_and_rank_order(small_index, tmp_path):
    summary, res, err = _query(small_index, tmp_path / "q", top_k=5)
    assert res.schema.names == RESULT_SCHEMA.names
    assert summary["queries"] == 20 and res.num_rows == 20 * 5
    assert err.num_rows == 1 and err.column("source_path").to_pylist()[0].endswith("garbage.bvh")
    by_query = {}
    for r in _rows(res):
        by_query.setdefault(r["query_path"], []).append(r)
    for q, rows in by_query.items():
        assert [r["rank"] for r in rows] == [1, 2, 3, 4, 5]
        d = [r["distance"] for r in rows]
        assert d == sorted(d)
        # a query that is in the index is not special-cased: it finds itself first, at distance ~0
        assert rows[0]["clip_path"] == q and rows[0]["distance"] == pytest.approx(0.0, abs=1e-9)


def test_exclusions(small_index, tmp_path):
    _, res, _ = _query(small_index, tmp_path / "q", top_k=0, exclude_self=True, exclude_same_performer=True)
    perf = {f"k{i:02d}.trc": f"p{i % 2}" for i in range(10)} | {f"n{i:02d}.npy": f"p{i % 2}" for i in range(10)}
    for r in res.to_pylist():
        assert r["clip_path"] != r["query_path"]
        assert perf[os.path.basename(r["clip_path"])] != perf[os.path.basename(r["query_path"])]
    # top_k = 0 ranks everything left: 10 clips of the other performer
    counts = {}
    for r in res.to_pylist():
        counts[r["query_path"]] = counts.get(r["query_path"], 0) + 1
    assert set(counts.values()) == {10}


@pytest.mark.parametrize("config", ["default", "paper"])
def test_whole_index_and_sharded_give_identical_results(small_index, tmp_path, config):
    _, a, _ = _query(small_index, tmp_path / "whole", top_k=7, config=config, force_mode="whole_index")
    _, b, _ = _query(small_index, tmp_path / "sharded", top_k=7, config=config, force_mode="sharded", shard_size=3)
    assert _rows(a) == _rows(b)


@pytest.mark.slow
def test_multiprocess_runner_gives_identical_results(small_index, tmp_path):
    _, a, _ = _query(small_index, tmp_path / "a", top_k=5, force_mode="sharded", shard_size=4)
    _, b, _ = _query(small_index, tmp_path / "b", top_k=5, force_mode="sharded", shard_size=4, beam_args=RUNNERS["direct-multiprocess"])
    _, c, _ = _query(small_index, tmp_path / "c", top_k=5, beam_args=RUNNERS["direct-multiprocess"])
    assert _rows(a) == _rows(b) == _rows(c)


def test_real_mocap_queries_find_their_class(mocap_dir, tmp_path):
    """HDM05 kicks of actor bd against an index of bk and dg: the top results are kicks."""
    idx = tmp_path / "idx"
    run_index(IndexJob(inputs=[str(mocap_dir / "hdm05" / a / "*") for a in ("bk", "dg")], output=str(idx), labels=str(mocap_dir / "manifest.csv")))
    job = QueryJob(index=str(idx), queries=[str(mocap_dir / "hdm05" / "bd" / "HDM_bd_kick*_00[1-3]_120.amc")], output=str(tmp_path / "q"),
                   labels=str(mocap_dir / "manifest.csv"), top_k=5)
    run_query(job)
    res = tables.read_table(str(tmp_path / "q"), "results").to_pylist()
    assert len(res) == 15
    top1 = [r for r in res if r["rank"] == 1]
    assert all(r["clip_label"] == "kick" for r in top1), top1


def test_video_and_keypoint_queries_with_bad_videos(shared_dir, small_index, tmp_path):
    """Videos, a keypoint .npz and broken videos in one query batch: every file is a result or an error row."""
    import cv2

    q = tmp_path / "queries"
    q.mkdir()
    src = shared_dir / "data" / "video" / "real" / "tfjs_pose_squats.mp4"
    os.symlink(src, q / "squats.mp4")
    (q / "garbage.mp4").write_bytes(os.urandom(4096))
    (q / "empty.avi").write_bytes(b"")
    w = cv2.VideoWriter(str(q / "nobody.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (160, 120))
    for i in range(60):
        w.write(np.full((120, 160, 3), 40 + i, np.uint8))
    w.release()
    write_keypoint_query(q / "openpose_like.npz")
    job = QueryJob(index=str(small_index / "index"), queries=[str(q / "*")], output=str(tmp_path / "out"), top_k=3,
                   export_skeletons=str(tmp_path / "bvh"), model_dir=str(shared_dir / "models"))
    run_query(job)
    res = tables.read_table(str(tmp_path / "out"), "results").to_pylist()
    err = {os.path.basename(r["source_path"]): r["error_kind"] for r in tables.read_table(str(tmp_path / "out"), "errors").to_pylist()}
    got = {os.path.basename(r["query_path"]) for r in res}
    assert got == {"squats.mp4", "openpose_like.npz"}, (got, err)
    assert err == {"garbage.mp4": err["garbage.mp4"], "empty.avi": "empty", "nobody.avi": "no_motion"}
    assert err["garbage.mp4"] in ("parse_error", "unsupported_format")
    exported = sorted(os.listdir(tmp_path / "bvh"))
    assert len(exported) == 2 and all(n.endswith(".bvh") for n in exported)
