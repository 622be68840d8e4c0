"""Streaming transforms (transforms/streaming.py) on the DirectRunner in streaming mode, driven
by Beam's TestStream: listings in bursts -> events -> rows -> one committed generation per window."""

from __future__ import annotations

import datetime
import json
import shutil

import numpy as np
import apache_beam as beam
from apache_beam.options.pipeline_options import PipelineOptions, StandardOptions
from apache_beam.testing.test_stream import TestStream as _TestStream
from apache_beam.transforms.window import TimestampedValue

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.transforms.matching import FileInfo
from mocap_retrieval.transforms.streaming import (
    DELETE, EVENT, UPSERT, FileEvent, SnapshotsToEvents, WatchIndex, gcs_notification_event, list_files, merge_window,
    snapshot_events,
)

T = datetime.datetime(2026, 1, 2, 3, 4, 5, tzinfo=datetime.timezone.utc)
SIG_KEY = ("source_path", "clip_id")


def _sorted(rows, key=("source_path", "clip_id", "stage", "message")):
    return sorted(rows, key=lambda r: tuple(str(r.get(k)) for k in key))


def _streaming_options():
    opts = PipelineOptions([])
    opts.view_as(StandardOptions).streaming = True
    return opts


def _stream_of_listings(listings, commit_interval):
    """TestStream: listing i at event time i*commit_interval + 1, the watermark past each window."""
    ts = _TestStream()
    for i, files in enumerate(listings):
        t = i * commit_interval + 1
        ts = ts.add_elements([TimestampedValue((float(t), files), t)]).advance_watermark_to((i + 1) * commit_interval)
    return ts.advance_watermark_to_infinity()


def _run_stream(out, listings, commit_interval=10.0):
    log = out.parent / f"{out.name}-commits-{len(list(out.parent.glob(out.name + '-commits-*')))}.jsonl"
    log.touch()

    def record(summary, path=str(log)):
        with open(path, "a") as f:
            f.write(json.dumps(summary) + "\n")

    with beam.Pipeline(options=_streaming_options()) as p:
        (
            p
            | "Listings" >> _stream_of_listings(listings, commit_interval)
            | "Events" >> SnapshotsToEvents(str(out))
            | "Watch" >> WatchIndex(str(out), commit_interval, indexed_at=T)
            | "Record" >> beam.Map(record)
        )
    summaries = [json.loads(line) for line in log.read_text().splitlines()]
    return sorted(summaries, key=lambda s: s["window_end"])


def _bursts(tmp_path):
    src = tmp_path / "watched"
    (src / "sub").mkdir(parents=True)
    bursts = [
        {"a0.npy": 0, "a1.npy": 1, "broken.bvh": None},
        {"sub/b0.npy": 2, "sub/b1.npy": 3},
        {"c0.npy": 4, "notes.csv": "csv"},
    ]
    return src, bursts


def _land(src, burst):
    for name, seed in burst.items():
        path = src / name
        if seed is None:
            path.write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
        elif seed == "csv":
            path.write_text("path,label\n")
        else:
            np.save(path, random_walk_clip(seed=seed))


def test_three_bursts_commit_per_window_and_equal_a_batch_index(tmp_path):
    src, bursts = _bursts(tmp_path)
    listings = []
    for burst in bursts:  # a listing after each burst (what the poller sees)
        _land(src, burst)
        listings.append(list_files([str(src / "**")]))
    out = tmp_path / "index"
    summaries = _run_stream(out, listings)
    # one commit per window, each holding exactly the files landed before its listing
    assert [s["window_end"] for s in summaries] == [10.0, 20.0, 30.0]
    assert [s["upserts"] for s in summaries] == [3, 2, 2]
    assert [s["signatures"] + s["errors"] for s in summaries] == [3, 5, 7]
    manifest = tables.read_manifest(str(out))
    assert manifest["generation"] == summaries[-1]["generation"] and manifest["watch"]["window_end"] == 30.0
    batch = tmp_path / "batch"
    run_index(IndexJob(inputs=[str(src / "**")], output=str(batch), indexed_at=T))
    for table in ("signatures", "errors"):
        assert _sorted(tables.read_table(str(out), table).to_pylist()) == _sorted(tables.read_table(str(batch), table).to_pylist())
    norm = {k: v for k, v in tables.read_normalization(str(out)).items() if k != "generation"}
    assert norm == {k: v for k, v in tables.read_normalization(str(batch)).items() if k != "generation"}


def test_vanished_and_changed_files_and_restart_resumes(tmp_path):
    src, bursts = _bursts(tmp_path)
    _land(src, bursts[0])
    _land(src, bursts[1])
    out = tmp_path / "index"
    first = _run_stream(out, [list_files([str(src / "**")])])
    assert first[0]["upserts"] == 5
    committed = tables.read_manifest(str(out))["generation"]
    # "restart": a new pipeline sees a file gone, one changed and one new; unchanged files are not re-read
    shutil.move(src / "a1.npy", tmp_path / "a1.npy")
    np.save(src / "sub" / "b0.npy", random_walk_clip(seed=42))
    _land(src, bursts[2])
    second = _run_stream(out, [list_files([str(src / "**")])])
    assert second[0]["upserts"] == 3 and second[0]["deletes"] == 1  # b0 changed, c0 and notes.csv new
    assert tables.read_manifest(str(out))["generation"] != committed
    batch = tmp_path / "batch"
    run_index(IndexJob(inputs=[str(src / "**")], output=str(batch), indexed_at=T))
    for table in ("signatures", "errors"):
        assert _sorted(tables.read_table(str(out), table).to_pylist()) == _sorted(tables.read_table(str(batch), table).to_pylist())
    # nothing changed: the next run commits nothing (no new generation)
    third = _run_stream(out, [list_files([str(src / "**")])])
    assert third == [] or third[0]["generation"] is None


def _row(path, mtime, clip="c"):
    return {"container_path": path, "container_size": 1, "container_mtime": mtime, "source_path": path, "clip_id": clip}


def test_merge_window_latest_event_wins_and_late_upserts_do_not_overwrite():
    f = lambda p, m: FileInfo(p, 1, m)  # noqa: E731
    w1 = [(EVENT, FileEvent(UPSERT, "/x", 10.0, f("/x", 5.0))), ("signature", _row("/x", 5.0, "old")),
          (EVENT, FileEvent(UPSERT, "/y", 10.0, f("/y", 6.0))), ("signature", _row("/y", 6.0))]
    w2 = [(EVENT, FileEvent(UPSERT, "/x", 20.0, f("/x", 15.0))), ("signature", _row("/x", 15.0, "new")),
          (EVENT, FileEvent(DELETE, "/y", 20.0))]
    empty = {"signatures": [], "errors": []}
    one, stats = merge_window(empty, w1)
    assert stats["upserts"] == 2 and len(one["signatures"]) == 2
    two, stats = merge_window(one, w2)
    assert two["signatures"] == [_row("/x", 15.0, "new")] and stats["deletes"] == 1
    late, _ = merge_window(two, w1[:2])  # window 1's /x arriving after window 2: the newer row stays
    assert late["signatures"] == [_row("/x", 15.0, "new")]
    # within one window: seen, then gone -> no rows; gone, then seen again -> the rows
    both = w1[:2] + [(EVENT, FileEvent(DELETE, "/x", 11.0))]
    assert merge_window(empty, both)[0]["signatures"] == []
    again = [(EVENT, FileEvent(DELETE, "/x", 9.0))] + w1[:2]
    assert merge_window(empty, again)[0]["signatures"] == [_row("/x", 5.0, "old")]


def test_snapshot_events_sibling_change_reindexes_its_folder():
    prev = {"/d/s.asf": (1, 1.0), "/d/01.amc": (1, 1.0), "/d/v.mp4": (1, 1.0), "/e/02.amc": (1, 1.0)}
    now = [FileInfo("/d/s.asf", 2, 2.0), FileInfo("/d/01.amc", 1, 1.0), FileInfo("/d/v.mp4", 1, 1.0), FileInfo("/e/02.amc", 1, 1.0),
           FileInfo("/e/n.bvh", 1, 1.0)]
    ev = snapshot_events(prev, now, 7.0)
    assert {(e.kind, e.path) for e in ev} == {(UPSERT, "/d/s.asf"), (UPSERT, "/d/01.amc"), (UPSERT, "/e/n.bvh")}
    assert {(e.kind, e.path) for e in snapshot_events(prev, now[1:], 8.0)} >= {(DELETE, "/d/s.asf")}


def test_gcs_notifications_become_events():
    attrs = {"eventType": "OBJECT_FINALIZE", "bucketId": "b", "objectId": "mocap/x/walk.bvh", "eventTime": "2026-01-02T03:04:05.5Z"}
    data = b'{"size": "123", "updated": "2026-01-02T03:04:05.250Z"}'
    e = gcs_notification_event(data, attrs, ["gs://b/mocap/**"])
    assert e.kind == UPSERT and e.path == "gs://b/mocap/x/walk.bvh" and e.file.size == 123
    assert e.event_time == T.timestamp() + 0.5 and e.file.mtime == T.timestamp() + 0.25
    assert gcs_notification_event(data, attrs, ["gs://b/other/**"]) is None
    assert gcs_notification_event(data, dict(attrs, eventType="OBJECT_METADATA_UPDATE")) is None
    d = gcs_notification_event(b"", dict(attrs, eventType="OBJECT_DELETE"))
    assert d.kind == DELETE and d.file is None
    assert gcs_notification_event(b"", dict(attrs, eventType="OBJECT_DELETE", overwrittenByGeneration="7")) is None


def test_pipeline_form_on_the_direct_runner_runs_the_unbounded_graph(tmp_path):
    """`index --watch --watch-form pipeline`: PeriodicImpulse listings -> events -> commits, the
    whole unbounded graph, bounded by --max-duration (the DirectRunner runs it, but commits its
    windows only when the impulse ends: see README, Streaming)."""
    from mocap_retrieval.pipelines.watch import WatchOptions, run_watch_index

    src, bursts = _bursts(tmp_path)
    for b in bursts:
        _land(src, b)
    out = tmp_path / "index"
    job = IndexJob(inputs=[str(src / "**")], output=str(out), indexed_at=T)
    summary = run_watch_index(job, WatchOptions(poll_interval=0.5, commit_interval=1.0, max_duration=2.0, form="pipeline"))
    assert summary["form"] == "pipeline" and summary["signatures"] == 5 and summary["errors"] == 2
    batch = tmp_path / "batch"
    run_index(IndexJob(inputs=[str(src / "**")], output=str(batch), indexed_at=T))
    for table in ("signatures", "errors"):
        assert _sorted(tables.read_table(str(out), table).to_pylist()) == _sorted(tables.read_table(str(batch), table).to_pylist())


def test_dataflow_streaming_template_parameters_select_the_pipeline_form():
    import importlib.util
    from pathlib import Path

    from mocap_retrieval.pipelines.cli import build_parser
    from mocap_retrieval.pipelines.watch import _form, watch_options

    spec = importlib.util.spec_from_file_location("launcher", Path(__file__).resolve().parents[1] / "deploy" / "dataflow" / "launcher.py")
    launcher = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launcher)
    argv = launcher.build_argv(["--input=gs://b/mocap/**", "--output=gs://b/index", "--watch=true", "--commit_interval=300",
                                "--pubsub_subscription=projects/p/subscriptions/mocap-landing"], environ={"MOCAP_RETRIEVAL_COMMAND": "index"})
    args, beam_args = build_parser().parse_known_args(argv)
    assert args.watch and args.commit_interval == 300 and args.pubsub_subscription == "projects/p/subscriptions/mocap-landing"
    assert _form(PipelineOptions(beam_args), watch_options(args)) == "pipeline"
    local = build_parser().parse_args(["index", "--input=x", "--output=y", "--watch"])
    assert _form(PipelineOptions([]), watch_options(local)) == "driver"
    assert _form(PipelineOptions(["--runner=FlinkRunner"]), watch_options(local)) == "pipeline"


def _query_index(tmp_path, n=6):
    clips = tmp_path / "clips"
    clips.mkdir()
    for i in range(n):
        np.save(clips / f"k{i}.npy", random_walk_clip(seed=100 + i, scale=0.01 * (1 + i % 3)))
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(tmp_path / "index"), indexed_at=T))
    return clips, tmp_path / "index"


def test_watch_queries_appends_ranked_rows_per_window_equal_to_a_batch_query(tmp_path):
    from mocap_retrieval.pipelines.query import QueryJob, run_query
    from mocap_retrieval.transforms.streaming import WatchQueries

    clips, index = _query_index(tmp_path)
    q = tmp_path / "queries"
    q.mkdir()
    listings = []
    for names in (["q0.npy", "q1.npy"], ["q2.npy", "bad.bvh"]):
        for n in names:
            if n.endswith(".bvh"):
                (q / n).write_bytes(b"HIERARCHY\nROOT")
            else:
                np.save(q / n, random_walk_clip(seed=int(n[1]) + 7))
        listings.append(list_files([str(q / "*")]))
    out = tmp_path / "matches"
    out.mkdir()
    with beam.Pipeline(options=_streaming_options()) as p:
        (
            p
            | _stream_of_listings(listings, 10.0)
            | SnapshotsToEvents()
            | WatchQueries(str(index), str(out), 10.0, top_k=3, indexed_at=T)
        )
    files = sorted(x.name for x in out.glob("*.parquet"))
    assert [f.split("-")[0] + "-" + f.split("-")[1] for f in files] == ["errors-w10", "results-w0", "results-w10"], files
    batch = tmp_path / "batch"
    run_query(QueryJob(index=str(index), queries=[str(q / "*")], output=str(batch), top_k=3))
    key = lambda r: (r["query_path"], r["rank"])  # noqa: E731
    got = sorted(tables.read_table(str(out), "results").to_pylist(), key=key)
    assert got == sorted(tables.read_table(str(batch), "results").to_pylist(), key=key) and len(got) == 9
    assert [e["error_kind"] for e in tables.read_table(str(out), "errors").to_pylist()] == \
        [e["error_kind"] for e in tables.read_table(str(batch), "errors").to_pylist()]


def test_ranking_picks_up_a_new_index_generation_without_restart(tmp_path):
    from mocap_retrieval.transforms.query import query_from_row
    from mocap_retrieval.transforms.streaming import _RankLatestIndexFn

    clips, index = _query_index(tmp_path)
    fn = _RankLatestIndexFn(str(index), top_k=None)
    fn.setup()
    q0 = query_from_row(tables.read_table(str(index), "signatures").to_pylist()[0])
    first = list(fn.process(q0))
    gen1 = fn.generation
    assert len(first) == 6 and gen1 == tables.read_manifest(str(index))["generation"]
    np.save(clips / "new.npy", random_walk_clip(seed=999))
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(index), incremental=True, indexed_at=T))
    second = list(fn.process(q0))
    assert fn.generation != gen1 and len(second) == 7
    assert any(r["clip_path"].endswith("new.npy") for _, r in second)


def test_query_pipeline_form_and_restart_does_not_rank_again(tmp_path):
    from mocap_retrieval.pipelines.query import QueryJob
    from mocap_retrieval.pipelines.watch import WatchOptions, run_watch_query

    clips, index = _query_index(tmp_path)
    q = tmp_path / "queries"
    q.mkdir()
    for i in range(2):
        np.save(q / f"q{i}.npy", random_walk_clip(seed=50 + i))
    job = QueryJob(index=str(index), queries=[str(q / "*")], output=str(tmp_path / "out"), top_k=2)
    opts = WatchOptions(poll_interval=0.5, commit_interval=1.0, max_duration=1.5, form="pipeline")
    first = run_watch_query(job, opts)
    assert first["form"] == "pipeline" and first["queries"] == 2 and first["results"] == 4
    np.save(q / "q2.npy", random_walk_clip(seed=52))
    second = run_watch_query(job, opts)  # q0, q1 have rows already: only q2 is ranked
    assert second["queries"] == 3 and second["results"] == 6


def test_stop_signals_first_finishes_the_pass_second_discards_it_but_never_a_switch_over():
    import pytest

    from mocap_retrieval.pipelines.watch import Stopper, _Discard
    from mocap_retrieval.transforms.streaming import COMMITTING

    s = Stopper(deadline=None)
    s.in_pass = True
    s._handle(15, None)  # SIGTERM: stop after this pass
    assert s.should_stop()
    COMMITTING.set()
    try:
        s._handle(2, None)  # a second signal during the _table.json switch: the switch completes
    finally:
        COMMITTING.clear()
    with pytest.raises(_Discard):
        s._handle(2, None)  # a second signal while rows are computed: the pass is discarded
    s.in_pass = False
    s._handle(2, None)  # between passes: just stop


def test_streaming_commit_fits_the_learned_metric_as_the_batch_index_does(tmp_path):
    from mocap_retrieval.pipelines.index import load_labels

    src = tmp_path / "watched"
    src.mkdir()
    lines = ["path,label,performer"]
    for i in range(12):
        write_trc(src / f"c{i:02d}.trc", random_walk_clip(frames=90, joints=20, seed=200 + i, scale=0.01 * (1 + i % 3)), names=KINECT)
        lines.append(f"c{i:02d}.trc,class{i % 3},p{i % 4}")
    (tmp_path / "labels.csv").write_text("\n".join(lines) + "\n")
    labels = str(tmp_path / "labels.csv")
    out = tmp_path / "index"
    with beam.Pipeline(options=_streaming_options()) as p:
        (
            p
            | _stream_of_listings([list_files([str(src / "*")])], 10.0)
            | SnapshotsToEvents(str(out))
            | WatchIndex(str(out), 10.0, labels=load_labels(labels), indexed_at=T, metric="auto")
        )
    batch = tmp_path / "batch"
    run_index(IndexJob(inputs=[str(src / "*")], output=str(batch), labels=labels, indexed_at=T))
    norm = {k: v for k, v in tables.read_normalization(str(out)).items() if k != "generation"}
    assert norm == {k: v for k, v in tables.read_normalization(str(batch)).items() if k != "generation"}
    assert ("metric" in tables.read_manifest(str(out))) == ("metric" in tables.read_manifest(str(batch)))
    assert tables.read_manifest(str(out)).get("metric")  # fitted: 3 classes of 4 clips
    assert tables.read_metric(str(out)).checksum() == tables.read_metric(str(batch)).checksum()
