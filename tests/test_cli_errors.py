"""Every mistake a new user made (issue 9) gets one line on stderr naming the option and the fix,
exit status 2 for usage errors (before any work starts) and 1 for failed jobs; no traceback
unless --verbose. Runs the real entry point in a subprocess, so stderr is what a user sees."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main


def cli(*argv, env=None, cwd=None):
    e = {**os.environ, **(env or {})}
    p = subprocess.run([sys.executable, "-m", "mocap_retrieval.pipelines.cli", *map(str, argv)], capture_output=True, text=True,
                       timeout=120, env=e, cwd=cwd)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Six clips, a labels CSV, a built index, and the bad inputs of the issue."""
    d = tmp_path_factory.mktemp("cli_errors")
    clips = d / "clips"
    clips.mkdir()
    rows = ["path,label"]
    for i in range(6):
        np.save(clips / f"c{i}.npy", random_walk_clip(frames=60, joints=8, seed=i, scale=0.005 * (1 + i % 2)))
        rows.append(f"c{i}.npy,{'slow' if i % 2 == 0 else 'fast'}")
    (d / "labels.csv").write_text("\n".join(rows) + "\n")
    (d / "nolabel.csv").write_text("file,class\nc0.npy,slow\n")
    (d / "badquote.csv").write_text('path,label\nc0.npy,"slow\nc1.npy,fast\n')
    (d / "twice.csv").write_text("path,label\nc0.npy,slow\nc0.npy,fast\nc1.npy,fast\n")
    (d / "weights.json").write_text("this is not json\n")
    (d / "a_file").write_text("x")
    (d / "empty_index").mkdir()
    (d / "models").mkdir()
    (d / "walk.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42 not really a video")
    assert cli_main(["index", "--input", str(clips / "*.npy"), "--output", str(d / "idx"), "--labels", str(d / "labels.csv")]) == 0
    return d


def _q(world, *extra):
    return ["query", "--index", world / "idx", "--queries", world / "clips" / "c0.npy", "--output", world / "q", *extra]


CASES = {
    # name: (argv(world), env(world), exit status, message parts)
    "input matches nothing": (lambda w: ["index", "--input", w / "nothing" / "*.bvh", "--output", w / "o1"], None, 2,
                              ["--input", "matches no file"]),
    "input is a directory": (lambda w: ["index", "--input", w / "clips", "--output", w / "o1"], None, 2,
                             ["--input", "is a directory", "**"]),
    "queries file missing": (lambda w: ["query", "--index", w / "idx", "--queries", w / "missing.bvh", "--output", w / "o2"], None, 2,
                             ["--queries", "missing.bvh", "matches no file"]),
    "index without a table": (lambda w: ["query", "--index", w / "empty_index", "--queries", w / "clips" / "c0.npy", "--output", w / "o3"], None, 2,
                              ["--index", "holds no signature table", "mocap-retrieval index"]),
    "index directory missing": (lambda w: ["evaluate", "--index", w / "nope", "--queries", w / "clips" / "*", "--labels", w / "labels.csv", "--output", w / "o3"], None, 2,
                                ["--index", "no such directory"]),
    "labels CSV missing": (lambda w: ["index", "--input", w / "clips" / "*.npy", "--output", w / "o4", "--labels", w / "missing.csv"], None, 2,
                           ["--labels", "missing.csv", "no such file"]),
    "labels CSV without label column": (lambda w: ["evaluate", "--index", w / "idx", "--queries", w / "clips" / "*", "--output", w / "o5", "--labels", w / "nolabel.csv"], None, 2,
                                        ["--labels", "nolabel.csv", "file,class", "path,label"]),
    "unknown option": (lambda w: _q(w, "--topk", "3"), None, 2, ["unknown option --topk", "did you mean --top-k?"]),
    "output is a file": (lambda w: ["query", "--index", w / "idx", "--queries", w / "clips" / "c0.npy", "--output", w / "a_file"], None, 2,
                         ["--output", "a_file", "is a file", "directory"]),
    "weights not JSON": (lambda w: _q(w, "--weights", w / "weights.json"), None, 2, ["--weights", "weights.json", "is not JSON", "fit-weights"]),
    "video query without a model": (lambda w: ["query", "--index", w / "idx", "--queries", w / "walk.mp4", "--output", w / "o6"],
                                    lambda w: {"MOCAP_RETRIEVAL_MODEL_DIR": str(w / "models")}, 2,
                                    ["--queries", "walk.mp4", "pose model", "mocap-retrieval models fetch"]),
    "missing required option": (lambda w: ["query", "--index", w / "idx", "--output", w / "o7"], None, 2, ["--queries", "required"]),
    "labels CSV with an unterminated quote": (lambda w: ["index", "--input", w / "clips" / "*.npy", "--output", w / "o4", "--labels", w / "badquote.csv"], None, 2,
                                              ["--labels", "badquote.csv", "line 2", "quote"]),
    "beam option on a job without a pipeline": (lambda w: ["fit-weights", "--index", w / "idx", "--labels", w / "labels.csv", "--output", w / "w.json", "--runner=DirectRunner"], None, 2,
                                                ["--runner", "runs no pipeline"]),
    "bad --indexed-at": (lambda w: ["index", "--input", w / "clips" / "*.npy", "--output", w / "o8", "--indexed-at", "yesterday"], None, 2,
                         ["--indexed-at", "yesterday", "ISO"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_mistake_gives_one_line_and_exit_status(world, case):
    argv, env, status, parts = CASES[case]
    rc, out, err = cli(*argv(world), env=env(world) if env else None)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == status, err
    assert "Traceback" not in err and len(lines) == 1, err
    for part in parts:
        assert part in lines[0], lines[0]
    assert lines[0].startswith("mocap-retrieval ")
    assert out == ""
    # checked before any work: nothing written
    for name in ("o1", "o2", "o3", "o4", "o5", "o6", "o7", "o8"):
        assert not (world / name).exists()


def test_labels_listed_twice_with_different_labels_are_named(world, tmp_path):
    """A file name with two labels is indexed without one, and the run says which (was silent)."""
    out = tmp_path / "idx2"
    rc, _, err = cli("index", "--input", world / "clips" / "*.npy", "--output", out, "--labels", world / "twice.csv")
    assert rc == 0, err
    warning = [ln for ln in err.splitlines() if ln.startswith("warning:")]
    assert warning == [f"warning: --labels {world / 'twice.csv'}: 1 file name(s) listed with different labels "
                       "(c0.npy: fast / slow); those files get no label"], err
    labels = {r["source_path"].rsplit("/", 1)[-1]: r["label"] for r in tables.read_table(str(out)).to_pylist()}
    assert labels["c0.npy"] is None and labels["c1.npy"] == "fast"


def test_top_k_with_underscore_and_a_space(world):
    rc, out, err = cli(*_q(world, "--top_k", "3"))
    assert rc == 0, err
    assert "Discarding unparseable" not in err and "Traceback" not in err
    ranks = sorted(r["rank"] for r in tables.read_table(str(world / "q"), "results").to_pylist())
    assert ranks == [1, 2, 3]


def test_verbose_shows_the_traceback(world):
    rc, _, err = cli("--verbose", "query", "--index", world / "empty_index", "--queries", world / "clips" / "c0.npy", "--output", world / "o9")
    assert rc == 2 and "Traceback" in err and "holds no signature table" in err.splitlines()[-1]
    rc, _, err = cli("query", "--index", world / "empty_index", "--queries", world / "clips" / "c0.npy", "--output", world / "o9", "-v")
    assert rc == 2 and "Traceback" in err


def test_a_failed_job_exits_1_with_one_line(world, monkeypatch, capsys):
    from mocap_retrieval.pipelines import index as index_job

    def boom(job, options=None):
        raise OSError("disk full\nsecond line of detail")

    monkeypatch.setattr(index_job, "run_index", boom)
    rc = cli_main(["index", "--input", str(world / "clips" / "*.npy"), "--output", str(world / "o10")])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    assert err.splitlines()[-1] == "mocap-retrieval index: failed: OSError: disk full (--verbose shows the traceback)"
    assert err.splitlines()[0].startswith("index: 6 files matched by --input")  # progress, then the failure


def test_video_error_row_names_the_command(world, monkeypatch):
    """Where no check can run first (the pipeline resolves the model on its workers), the error
    row tells the user the command to run, not a Python function."""
    from mocap_retrieval.pipelines.query import QueryJob, run_query

    monkeypatch.setenv("MOCAP_RETRIEVAL_MODEL_DIR", str(world / "models"))
    run_query(QueryJob(index=str(world / "idx"), queries=[str(world / "walk.mp4")], output=str(world / "qv")))
    (err,) = tables.read_table(str(world / "qv"), "errors").to_pylist()
    assert "mocap-retrieval models fetch" in err["message"] and "fetch_models()" not in err["message"]


def test_one_pattern_of_several_matching_nothing_is_a_warning(world, capsys):
    # issue 8: without --allow-empty such a run is refused (exit 2) before anything is committed
    argv = ["index", "--input", str(world / "clips" / "c1.npy"), "--input", str(world / "nothing" / "*.bvh"), "--output", str(world / "o11")]
    assert cli_main(argv) == 2 and "--allow-empty" in capsys.readouterr().err
    rc = cli_main([*argv, "--allow-empty"])
    err = capsys.readouterr().err
    assert rc == 0
    assert tables.read_table(str(world / "o11"), "signatures").num_rows == 1
