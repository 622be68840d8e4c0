"""The learned metric in the jobs: fitted by `index --labels`, stored beside the normalization of
the same generation, used by `query` / `evaluate` unless `--metric none`, consistent with
`--shortlist`, and `--metric none` reproducing the rankings without a metric exactly."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.pipelines.query import QueryJob, run_query
from mocap_retrieval.transforms.metric import MetricError, MetricScorer
from mocap_retrieval.transforms.metric_file import load_metric
from mocap_retrieval.transforms.query import rank_candidates, query_from_row
from mocap_retrieval.transforms.store import StoredIndex, read_tables


def _clip(i):
    # three "classes" that differ in speed of one body part, seeded per clip
    x = random_walk_clip(frames=80, joints=20, seed=i, scale=0.004)
    cls = i % 3
    t = np.arange(80)[:, None] / 30.0
    x[:, 6 + cls, 1] += (0.2 * np.sin(2 * np.pi * (1 + cls) * t)).astype(np.float32)[:, 0]
    return x


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """15 named Kinect TRC clips (canonical + generic) in 3 classes and 5 unnamed .npy clips
    (generic only), indexed three ways: with labels (metric auto), with labels and --metric
    none, and without labels."""
    root = tmp_path_factory.mktemp("metricidx")
    clips = root / "clips"
    clips.mkdir()
    labels = ["path,label,performer,source"]
    for i in range(15):
        write_trc(clips / f"k{i:02d}.trc", _clip(i), names=KINECT)
        labels.append(f"k{i:02d}.trc,class{i % 3},p{i % 3 + i // 9},kinect")
    for i in range(5):
        np.save(clips / f"n{i:02d}.npy", random_walk_clip(frames=90, joints=12, seed=100 + i, scale=0.01 * (1 + i % 3)))
        labels.append(f"n{i:02d}.npy,class{i % 3},p{i % 2},numpy")
    (root / "labels.csv").write_text("\n".join(labels) + "\n")
    out = {}
    for name, kw in (("auto", dict(labels=str(root / "labels.csv"))),
                     ("none", dict(labels=str(root / "labels.csv"), metric="none")),
                     ("nolabels", {})):
        out[name] = str(root / f"index-{name}")
        run_index(IndexJob(inputs=[str(clips / "*")], output=out[name], **kw))
    out["root"] = root
    return out


def _run(index, root, out, **kw):
    job = QueryJob(index=index, queries=[str(root / "clips" / "*")], output=str(out), **kw)
    run_query(job)
    return sorted(tables.read_table(str(out), "results").to_pylist(), key=lambda r: (r["query_path"], r["rank"]))


def test_metric_is_stored_beside_the_normalization_of_its_generation(dirs):
    m = tables.read_manifest(dirs["auto"])
    gen = m["generation"]
    assert m["metric"] == f"metric-{gen}.npz" and m["normalization"] == f"normalization-{gen}.json"
    metric = tables.read_metric(dirs["auto"])
    assert metric is not None and metric.info["n_clips"] == 15 and metric.info["n_classes"] == 3
    assert metric.info["calibration"]["factor"] > 0
    norm = tables.read_normalization(dirs["auto"])
    assert "classes" in norm["metric"]
    # none fitted with --metric none or without labels
    for name in ("none", "nolabels"):
        assert "metric" not in tables.read_manifest(dirs[name]) and tables.read_metric(dirs[name]) is None


def test_metric_none_reproduces_the_rankings_without_a_metric_exactly(dirs, tmp_path):
    root = dirs["root"]
    today = _run(dirs["none"], root, tmp_path / "today", top_k=0)
    off = _run(dirs["auto"], root, tmp_path / "off", top_k=0, metric="none")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "query_id"} for r in rows]  # noqa: E731
    assert strip(off) == strip(today)
    # an unlabelled archive: auto finds no metric, so it is today's ranking too
    key = lambda rows: [(r["query_path"], r["rank"], r["clip_path"], r["distance"]) for r in rows]  # noqa: E731
    assert key(_run(dirs["nolabels"], root, tmp_path / "unl", top_k=0)) == key(today)


def test_query_uses_the_metric_and_it_matches_the_scorer(dirs, tmp_path):
    root = dirs["root"]
    on = _run(dirs["auto"], root, tmp_path / "on", top_k=0)
    off = _run(dirs["auto"], root, tmp_path / "off", top_k=0, metric="none")
    assert [r["clip_path"] for r in on] != [r["clip_path"] for r in off]
    d = dirs["auto"]
    stored = StoredIndex(read_tables(tables.current_files(d, "signatures")), tables.read_normalization(d))
    scorer = MetricScorer(tables.read_metric(d), stored.index, "default")
    rows = tables.read_table(d, "signatures").to_pylist()
    got = {(r["query_path"], r["clip_path"]): r["distance"] for r in on}
    for row in rows[:6]:
        q = query_from_row(row)
        dist = scorer.distances(q.signatures)
        for i, path in enumerate(stored.paths):
            assert got[(row["source_path"], path)] == pytest.approx(dist[i], rel=1e-12, abs=1e-12)
    # a query in the index finds itself first at distance 0 (embedded or fallback-scored)
    firsts = {r["query_path"]: r for r in on if r["rank"] == 1}
    assert all(r["clip_path"] == q and r["distance"] == pytest.approx(0.0, abs=1e-9) for q, r in firsts.items())


def test_shortlist_and_shards_stay_consistent_with_the_metric(dirs, tmp_path):
    root, d = dirs["root"], dirs["auto"]
    exact = _run(d, root, tmp_path / "exact", top_k=5)
    # sharded with a shortlist smaller than a shard: clips with a canonical signature are always
    # scored exactly in metric space (one dot product each), so every one of them that exact
    # search ranks in the top 5 is found; only fallback-scored clips (.npy here) go through the
    # coarse stage, and the distances returned are the exact ones
    short = _run(d, root, tmp_path / "short", top_k=5, force_mode="sharded", shard_size=10, shortlist=2)
    by = lambda rows: {q: [r["clip_path"] for r in rows if r["query_path"] == q] for q in {r["query_path"] for r in rows}}  # noqa: E731
    e, s = by(exact), by(short)
    for q in e:  # queries with a canonical signature (the .npy queries are ranked as without a metric)
        if q.endswith(".trc"):
            assert {c for c in e[q] if c.endswith(".trc")} <= set(s[q])
    everything = {(r["query_path"], r["clip_path"]): r["distance"] for r in _run(d, root, tmp_path / "all", top_k=0)}
    assert all(r["distance"] == pytest.approx(everything[(r["query_path"], r["clip_path"])], rel=1e-9, abs=1e-12)
               for r in short)
    assert _run(d, root, tmp_path / "whole", top_k=5, force_mode="whole_index", shortlist=200) == exact


def test_candidates_with_metric_and_exclusions(dirs):
    d = dirs["auto"]
    stored = StoredIndex(read_tables(tables.current_files(d, "signatures")), tables.read_normalization(d))
    metric = tables.read_metric(d)
    rows = tables.read_table(d, "signatures").to_pylist()
    q = query_from_row(rows[0])
    c = rank_candidates(stored, q, "default", None, True, False, None, metric)
    assert len(c) == len(rows) - 1 and all(p != q.query_path for _, _, p, _ in c)
    assert [x[0] for x in c] == sorted(x[0] for x in c)
    # the paper configuration is scored as without a metric
    a = rank_candidates(stored, q, "paper", 5, False, False, None, metric)
    b = rank_candidates(stored, q, "paper", 5, False, False, None, None)
    assert a == b


def test_a_corrupt_metric_file_is_refused(dirs, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(dirs["auto"], copy)
    name = tables.read_manifest(str(copy))["metric"]
    data = bytearray((copy / name).read_bytes())
    data[-200] ^= 0xFF
    (copy / name).write_bytes(bytes(data))
    with pytest.raises(MetricError):
        tables.read_metric(str(copy))
    with pytest.raises(MetricError):
        load_metric(str(copy / name))


def test_reindexing_replaces_the_metric(dirs, tmp_path):
    import shutil

    copy = tmp_path / "again"
    shutil.copytree(dirs["auto"], copy)
    old = tables.read_manifest(str(copy))["metric"]
    root = dirs["root"]
    run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=str(copy), labels=str(root / "labels.csv"),
                       incremental=True))
    new = tables.read_manifest(str(copy))["metric"]
    # the previous generation (its metric too) is kept until the next commit (--keep-generations 1)
    assert new != old and (copy / new).exists() and (copy / old).exists()
    # an incremental run without --labels keeps the table's labels, so the metric is refitted
    run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=str(copy), incremental=True))
    newer = tables.read_manifest(str(copy))["metric"]
    assert newer != new and tables.read_metric(str(copy)).info["n_clips"] == 15
    new = newer
    run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=str(copy), labels=str(root / "labels.csv"),
                       incremental=True, metric="none", keep_generations=0))
    assert "metric" not in tables.read_manifest(str(copy)) and not (copy / new).exists() and not (copy / old).exists()


def test_cli_metric_option():
    from mocap_retrieval.pipelines.cli import build_parser

    p = build_parser()
    for cmd in (["query", "--index", "i", "--queries", "q", "--output", "o"],
                ["evaluate", "--index", "i", "--queries", "q", "--output", "o", "--labels", "l"],
                ["index", "--input", "x", "--output", "o"]):
        assert p.parse_args(cmd).metric == "auto"
        assert p.parse_args([*cmd, "--metric", "none"]).metric == "none"


def test_evaluate_warns_when_the_queries_fitted_the_metric(dirs, tmp_path, capsys):
    from mocap_retrieval.pipelines.query import run_evaluate

    root = dirs["root"]
    kw = dict(queries=[str(root / "clips" / "k0*.trc")], labels=str(root / "labels.csv"), exclude_self=True)
    s = run_evaluate(QueryJob(index=dirs["auto"], output=str(tmp_path / "on"), **kw))
    assert len(s["warnings"]) == 1 and "10 of 10 evaluated queries are labelled clips" in s["warnings"][0]
    assert s["warnings"][0] in capsys.readouterr().err
    for name, extra in (("auto", dict(metric="none")), ("none", {})):  # no metric ranks them: nothing to warn about
        s = run_evaluate(QueryJob(index=dirs[name], output=str(tmp_path / f"off-{name}"), **kw, **extra))
        assert s["warnings"] == []


def test_leaky_queries_match_normalised_paths(tmp_path):
    from mocap_retrieval.transforms.metrics import leak_warning, leaky_queries

    a = str(tmp_path / "a.bvh")
    assert leaky_queries([str(tmp_path / "x" / ".." / "a.bvh"), str(tmp_path / "b.bvh")], [a]) == \
        [str(tmp_path / "x" / ".." / "a.bvh")]
    assert leaky_queries(["gs://b/a.bvh"], ["gs://b/a.bvh"]) == ["gs://b/a.bvh"]
    assert leak_warning(0, 5) is None and leak_warning(2, 5).startswith("warning: 2 of 5")


def test_small_person_video_queries_fuse_the_default_distance(dirs):
    from mocap_retrieval.transforms.metric import VIDEO_FUSION_WEIGHT
    from mocap_retrieval.transforms.retrieval import clip_distances

    d = dirs["auto"]
    stored = StoredIndex(read_tables(tables.current_files(d, "signatures")), tables.read_normalization(d))
    metric = tables.read_metric(d)
    scorer = MetricScorer(metric, stored.index, "default")
    rows = tables.read_table(d, "signatures").to_pylist()
    row = next(r for r in rows if r["source_path"].endswith(".trc"))
    plain = query_from_row(row)
    video = query_from_row(dict(row, format="video", reader_notes=["depth axis smoothed, sigma 8 frames"]))
    assert video.depth_smoothed and not plain.depth_smoothed
    assert VIDEO_FUSION_WEIGHT > 0
    dl, dd = scorer.distances(plain.signatures), clip_distances(plain.signatures, stored.index, "default")
    want = dl.copy()
    want[scorer.members] += VIDEO_FUSION_WEIGHT * scorer.factor * dd[scorer.members]
    want[scorer.others] *= 1.0 + VIDEO_FUSION_WEIGHT
    got = {p: x for x, _, p, _ in rank_candidates(stored, video, "default", None, False, False, None, metric)}
    assert got == pytest.approx({p: want[i] for i, p in enumerate(stored.paths)}, rel=1e-12, abs=1e-12)
    assert got != {p: x for x, _, p, _ in rank_candidates(stored, plain, "default", None, False, False, None, metric)}
    # without a metric (--metric none) the flag changes nothing
    assert rank_candidates(stored, video, "default", None, False, False, None, None) == \
        rank_candidates(stored, plain, "default", None, False, False, None, None)
    # a shortlist covering every clip gives the exact fused ranking; a short one keeps every clip
    # scored (embedded clips outside the default's shortlist get its worst distance), sorted
    full = rank_candidates(stored, video, "default", None, False, False, len(rows) + 5, metric)
    assert [p for _, _, p, _ in full] == [p for _, _, p, _ in
                                           rank_candidates(stored, video, "default", None, False, False, None, metric)]
    short = rank_candidates(stored, video, "default", 5, False, False, 3, metric)
    assert len(short) == 5 and [x[0] for x in short] == sorted(x[0] for x in short)
    assert short[0][2] == row["source_path"]


def test_the_video_paths_depth_note_is_recognised():
    from mocap_retrieval.transforms.motion import Motion
    from mocap_retrieval.transforms.query import depth_smoothed
    from mocap_retrieval.transforms.video.estimator import smooth_depth

    m = Motion(positions=random_walk_clip(frames=40, joints=20, seed=3, scale=0.004), fps=30.0,
               joint_names=tuple(KINECT), up_axis="y", format="video")
    notes = list(smooth_depth(m, 8.0).notes)
    assert depth_smoothed({"format": "video", "reader_notes": notes})
    assert not depth_smoothed({"format": "video", "reader_notes": list(m.notes)})
    assert not depth_smoothed({"format": "trc", "reader_notes": notes})


def test_other_video_queries_are_expanded_alike_in_every_shard(dirs):
    """A video query whose depth was not smoothed is ranked after query expansion by the
    metric's stored reference (metric.VIDEO_EXPANSION); MoCap and small-person video queries
    are not expanded; a shard of the index scores its clips exactly as the whole index does."""
    from mocap_retrieval.transforms.metric import VIDEO_EXPANSION, VIDEO_FUSION_WEIGHT
    from mocap_retrieval.transforms.shortlist import subset_index

    d = dirs["auto"]
    stored = StoredIndex(read_tables(tables.current_files(d, "signatures")), tables.read_normalization(d))
    metric = tables.read_metric(d)
    assert metric.reference is not None and VIDEO_EXPANSION > 0
    scorer = MetricScorer(metric, stored.index, "default")
    rows = tables.read_table(d, "signatures").to_pylist()
    row = next(r for r in rows if r["source_path"].endswith(".trc"))
    plain = query_from_row(row)
    video = query_from_row(dict(row, format="video"))
    small = query_from_row(dict(row, format="video", reader_notes=["depth axis smoothed, sigma 8 frames"]))
    assert video.video and not video.depth_smoothed and not plain.video
    want = scorer.distances(plain.signatures, expand=VIDEO_EXPANSION)
    assert not np.allclose(want[scorer.members], scorer.distances(plain.signatures)[scorer.members])

    def ranked(q):
        return {p: x for x, _, p, _ in rank_candidates(stored, q, "default", None, False, False, None, metric)}

    assert ranked(video) == pytest.approx({p: want[i] for i, p in enumerate(stored.paths)}, rel=1e-12, abs=1e-12)
    fused = scorer.distances(plain.signatures, fuse=VIDEO_FUSION_WEIGHT)
    assert ranked(small) == pytest.approx({p: fused[i] for i, p in enumerate(stored.paths)}, rel=1e-12, abs=1e-12)
    assert ranked(plain) == pytest.approx({p: x for p, x in zip(stored.paths, scorer.distances(plain.signatures))})
    half = np.arange(0, stored.index.n, 2)
    shard = MetricScorer(metric, subset_index(stored.index, half), "default")
    np.testing.assert_allclose(shard.distances(plain.signatures, expand=VIDEO_EXPANSION), want[half], rtol=1e-12)
    # without a metric (--metric none) the video flag changes nothing
    assert rank_candidates(stored, video, "default", None, False, False, None, None) == \
        rank_candidates(stored, plain, "default", None, False, False, None, None)
