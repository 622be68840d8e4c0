"""`index --watch` / `query --watch` end to end: the real command in a subprocess watching a real
folder (DirectRunner, driver form), files copied in bursts, SIGKILL between commits, SIGTERM."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index

INDEXED_AT = "2026-01-02T03:04:05+00:00"
POLL, COMMIT = 0.5, 4.0


def _sorted(rows):
    return sorted(rows, key=lambda r: tuple(str(r.get(k)) for k in ("source_path", "clip_id", "stage", "message")))


def _start(*args) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "mocap_retrieval.pipelines.cli", *args]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _watch_index(src: Path, out: Path, max_duration=60) -> subprocess.Popen:
    return _start("index", "--watch", "--input", str(src / "**"), "--output", str(out), "--poll-interval", str(POLL),
                  "--commit-interval", str(COMMIT), "--max-duration", str(max_duration), "--indexed-at", INDEXED_AT)


def _paths(out: Path) -> set[str]:
    found = set()
    for table in ("signatures", "errors"):
        try:
            found |= {os.path.basename(p) for p in tables.read_table(str(out), table).column("container_path").to_pylist()}
        except FileNotFoundError:  # the generation switched under the read: read again
            return _paths(out)
    return found


def _wait(pred, timeout, proc=None, what=""):
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return time.time()
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"watcher exited ({proc.returncode}) while waiting for {what}: {proc.stderr.read()[-3000:]}")
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _land(src: Path, names_seeds: dict) -> float:
    for name, seed in names_seeds.items():
        tmp = src / f".{name}.part"  # written beside, then renamed in: the file lands whole
        if seed is None:
            tmp.write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
        else:
            with open(tmp, "wb") as f:
                np.save(f, random_walk_clip(seed=seed))
        os.replace(tmp, src / name)
    return time.time()


def _batch(src: Path, out: Path):
    run_index(IndexJob(inputs=[str(src / "**")], output=str(out),
                       indexed_at=__import__("datetime").datetime.fromisoformat(INDEXED_AT)))
    return {t: _sorted(tables.read_table(str(out), t).to_pylist()) for t in ("signatures", "errors")}


def _table(out: Path):
    return {t: _sorted(tables.read_table(str(out), t).to_pylist()) for t in ("signatures", "errors")}


BURSTS = [{"a0.npy": 0, "a1.npy": 1, "broken.bvh": None}, {"b0.npy": 2, "b1.npy": 3}, {"c0.npy": 4, "c1.npy": 5}]


def test_watch_index_three_bursts_within_two_commit_intervals_equals_batch(tmp_path):
    src, out = tmp_path / "in", tmp_path / "index"
    src.mkdir()
    proc = _watch_index(src, out)
    try:
        _wait(lambda: tables.read_manifest(str(out)) is not None, 30, proc, "the first (empty) commit")
        latencies = []
        for burst in BURSTS:
            landed = _land(src, burst)
            seen = _wait(lambda: set(burst) <= _paths(out), 2 * COMMIT + 2, proc, f"burst {sorted(burst)}")
            latencies.append(seen - landed)
            assert seen - landed <= 2 * COMMIT, latencies
        (src / "a1.npy").unlink()  # a file that vanishes is dropped at the next commit
        _wait(lambda: "a1.npy" not in _paths(out), 2 * COMMIT + 2, proc, "a1.npy dropped")
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    lines = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    assert lines[-1]["event"] == "stopped" and lines[-1]["signatures"] == 5 and lines[-1]["errors"] == 1
    commits = [line for line in lines if line["event"] == "commit"]
    gaps = [b["listed_at"] - a["listed_at"] for a, b in zip(commits, commits[1:])]
    assert all(g >= COMMIT - 0.01 for g in gaps), gaps  # at most one commit per interval
    print("landing -> committed (s):", [round(x, 2) for x in latencies])
    assert _table(out) == _batch(src, tmp_path / "batch")


def test_watch_index_killed_between_commits_restart_converges(tmp_path):
    src, out = tmp_path / "in", tmp_path / "index"
    src.mkdir()
    _land(src, BURSTS[0])
    proc = _watch_index(src, out)
    try:
        _wait(lambda: set(BURSTS[0]) <= _paths(out), 30, proc, "burst 1 committed")
        committed = _table(out)
        _land(src, BURSTS[1])
        proc.send_signal(signal.SIGKILL)  # no chance to commit burst 2
        proc.wait(timeout=10)
    finally:
        proc.kill()
    assert _table(out) == committed  # nothing committed is lost; the table is whole
    _land(src, BURSTS[2])
    restart = _watch_index(src, out, max_duration=8)  # resumes from the committed table
    stdout, stderr = restart.communicate(timeout=60)
    assert restart.returncode == 0, stderr[-3000:]
    commits = [json.loads(line) for line in stdout.splitlines() if '"commit"' in line]
    assert sum(c["upserts"] for c in commits) == 4  # only the 4 uncommitted files were indexed
    assert _table(out) == _batch(src, tmp_path / "batch")


@pytest.fixture
def hdm05_index(mocap_dir, tmp_path):
    """A small index of real HDM05 clips (ASF/AMC) and the folder it was built from."""
    clips = tmp_path / "clips"
    clips.mkdir()
    bd = mocap_dir / "hdm05" / "bd"
    names = ["HDM_bd.asf"] + sorted(p.name for p in bd.glob("HDM_bd_*_001_120.amc"))[:8]
    for n in names:
        os.symlink(bd / n, clips / n)
    run_index(IndexJob(inputs=[str(clips / "*")], output=str(tmp_path / "index")))
    return tmp_path / "index", clips, bd


def test_watch_query_ranks_a_dropped_video_and_picks_up_new_generations(shared_dir, hdm05_index, tmp_path):
    index, clips, bd = hdm05_index
    queries, out = tmp_path / "queries", tmp_path / "matches"
    queries.mkdir()
    proc = _start("query", "--watch", "--index", str(index), "--queries", str(queries / "*"), "--output", str(out),
                  "--top-k", "3", "--model-dir", str(shared_dir / "models"), "--poll-interval", str(POLL),
                  "--commit-interval", "1", "--max-duration", "120")
    try:
        time.sleep(1.0)
        shutil.copy(shared_dir / "data" / "video" / "rendered" / "bd_grab_high_001_front.mp4", queries / ".v.part")
        os.replace(queries / ".v.part", queries / "grab_high.mp4")
        (queries / "garbage.mp4").write_bytes(b"\x00" * 512)

        def ranked(name):
            return lambda: any(os.path.basename(p) == name for p in tables.read_table(str(out), "results").column("query_path").to_pylist())

        _wait(ranked("grab_high.mp4"), 60, proc, "the video's ranked rows")
        first_gen = tables.read_manifest(str(index))["generation"]
        # a new index generation (more clips) is used by the next query without a restart
        for p in sorted(bd.glob("HDM_bd_*_002_120.amc"))[:3]:
            os.symlink(p, clips / p.name)
        run_index(IndexJob(inputs=[str(clips / "*")], output=str(index), incremental=True))
        assert tables.read_manifest(str(index))["generation"] != first_gen
        os.symlink(clips / "HDM_bd.asf", queries / "HDM_bd.asf")  # the skeleton first, then the clip
        os.symlink(clips / sorted(p.name for p in bd.glob("HDM_bd_*_002_120.amc"))[0], queries / "mocap_query.amc")
        _wait(ranked("mocap_query.amc"), 60, proc, "the MoCap query's ranked rows")
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    res = tables.read_table(str(out), "results").to_pylist()
    video = sorted((r for r in res if r["query_path"].endswith("grab_high.mp4")), key=lambda r: r["rank"])
    assert [r["rank"] for r in video] == [1, 2, 3] and all(np.isfinite(r["distance"]) for r in video)
    mocap = sorted((r for r in res if r["query_path"].endswith("mocap_query.amc")), key=lambda r: r["rank"])
    assert mocap[0]["distance"] < 1e-6 and mocap[0]["clip_path"].endswith("_002_120.amc")  # a clip of the new generation
    errors = {os.path.basename(e["source_path"]): e["error_kind"] for e in tables.read_table(str(out), "errors").to_pylist()}
    assert "garbage.mp4" in errors and errors.get("HDM_bd.asf") == "not_a_clip"
    state = json.loads((out / "_watch_state.json").read_text())
    gens = [a["index_generation"] for a in state["appends"]]
    assert gens[0] == first_gen and gens[-1] == tables.read_manifest(str(index))["generation"]
