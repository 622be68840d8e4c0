"""What the jobs print: the rankings on screen equal the result table, errors with their
message (first 5, then a count), evaluate's evaluated / left-out counts and report path; the
report shows only what the index can fill; the sample's video crop; no Beam import noise."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """8 clips in 3 classes (one class with a single clip), a labels CSV; index built."""
    d = tmp_path_factory.mktemp("cli_output")
    clips = d / "clips"
    clips.mkdir()
    classes = ["slow"] * 4 + ["fast"] * 3 + ["lonely"]
    rows = ["path,label,performer,source"]
    for i, c in enumerate(classes):
        scale = {"slow": 0.002, "fast": 0.02, "lonely": 0.008}[c]
        np.save(clips / f"{c}_{i}.npy", random_walk_clip(frames=60, joints=8, seed=i, scale=scale))
        rows.append(f"{c}_{i}.npy,{c},p{i % 2},src")
    (d / "labels.csv").write_text("\n".join(rows) + "\n")
    np.save(d / "unlabelled.npy", random_walk_clip(frames=60, joints=8, seed=99, scale=0.002))
    bad = d / "bad"
    bad.mkdir()
    for i in range(7):
        (bad / f"broken_{i}.bvh").write_bytes(b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0")
    assert cli_main(["index", "--input", str(clips / "*.npy"), "--output", str(d / "idx"), "--labels", str(d / "labels.csv")]) == 0
    return d


def test_query_prints_the_ranking_of_the_results_table(labelled, capsys):
    out_dir = labelled / "q"
    rc = cli_main(["query", "--index", str(labelled / "idx"), "--queries", str(labelled / "clips" / "slow_0.npy"),
                   "--queries", str(labelled / "clips" / "fast_4.npy"), "--output", str(out_dir), "--top-k", "4",
                   "--labels", str(labelled / "labels.csv"), "--exclude-self"])
    out = capsys.readouterr().out
    assert rc == 0
    table = tables.read_table(str(out_dir), "results").to_pylist()
    printed = re.findall(r"^\s+(\d+)\s+([0-9.]+)\s+(\S+)\s+(\S+)$", out, re.M)
    assert len(printed) == len(table) == 8
    by_key = {(r["query_path"].split("/")[-1], r["rank"]): r for r in table}
    query = None
    for line in out.splitlines():
        if line.startswith("query "):
            query = line.split()[1].split("/")[-1]
            assert ("[label: slow]" in line) == (query == "slow_0.npy")
        m = re.match(r"^\s+(\d+)\s+([0-9.]+)\s+(\S+)\s+(\S+)$", line)
        if m:
            r = by_key[(query, int(m.group(1)))]
            assert m.group(2) == f"{r['distance']:.3f}" and m.group(3) == r["clip_label"] and r["clip_path"].endswith(m.group(4))
    assert "rank   distance  label" in out and "2 queries ranked, 0 error rows" in out and str(out_dir.name) in out


def test_query_errors_are_printed_with_their_message_first_five(labelled, capsys):
    rc = cli_main(["query", "--index", str(labelled / "idx"), "--queries", str(labelled / "bad" / "*.bvh"), "--output", str(labelled / "qe")])
    out = capsys.readouterr().out
    assert rc == 0
    errors = tables.read_table(str(labelled / "qe"), "errors").to_pylist()
    assert len(errors) == 7
    assert "7 query errors (" in out
    shown = [ln for ln in out.splitlines() if re.match(r"^\s+\S*broken_\d\.bvh: ", ln)]
    assert len(shown) == 5 and all(errors[0]["error_kind"] in ln for ln in shown)
    assert errors[0]["message"].splitlines()[0] in out
    assert "... and 2 more" in out


def test_evaluate_says_what_was_evaluated_and_why_others_were_left_out(labelled, capsys):
    out_dir = labelled / "ev"
    rc = cli_main(["evaluate", "--index", str(labelled / "idx"), "--queries", str(labelled / "clips" / "*.npy"),
                   "--queries", str(labelled / "unlabelled.npy"), "--queries", str(labelled / "bad" / "broken_0.bvh"),
                   "--labels", str(labelled / "labels.csv"), "--exclude-self", "--output", str(out_dir)])
    out = capsys.readouterr().out
    assert rc == 0
    metrics = json.loads((out_dir / "metrics.json").read_text())
    assert metrics["n_evaluated"] == 7  # 4 slow + 3 fast; lonely has no other clip of its class
    assert ("evaluated 7 of 10 queries; left out: 1 that could not be read (see the query errors); "
            "1 with no clip of their class in the index (after the exclusions); 1 without a label in --labels") in out
    assert f"macro MAP {metrics['macro_map']:.3f}" in out
    assert re.search(r"^report: \S*ev/report\.html$", out, re.M)
    assert (out_dir / "report.html").exists()
    # 7 index clips in every ranking (8 minus the query itself): P@5 is shown, P@10 is not
    assert metrics["ranking_length"] == 7 and "P@5" in out and "P@10" not in out
    html = (out_dir / "report.html").read_text()
    assert "P@5" in html and "P@10" not in html and "P@15" not in html
    assert "own-source share" not in html  # one source in the index


def test_json_summary(labelled, capsys):
    rc = cli_main(["query", "--index", str(labelled / "idx"), "--queries", str(labelled / "clips" / "slow_0.npy"), "--output", str(labelled / "qj"), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert rc == 0 and summary["queries"] == 1 and summary["results"] == 8


def test_report_drops_empty_confusion_rows_and_shows_sources_only_when_several():
    from mocap_retrieval.transforms.metrics import evaluate_rankings
    from mocap_retrieval.transforms.report import render_report

    labels = ["a", "a", "b", "b", "c"]  # c: predicted but never a query class with R > 0
    rankings = [[1, 4, 2], [0, 4, 3], [4, 3, 0], [2, 0, 1]]  # query 2 (b) finds c first
    m = evaluate_rankings(rankings, ["a", "a", "b", "b"], labels, clip_sources=["x", "x", "y", "y", "x"],
                          query_sources=["x", "x", "y", "y"], excluded=[{0}, {1}, {2}, {3}])
    assert "c" in m["confusion"]["labels"]
    m["ranking_length"], m["n_sources"] = 3, 2
    html = render_report(m)
    svg = html[html.index('aria-label="confusion matrix"'):]
    svg = svg[: svg.index("</svg>")]
    rows = re.findall(r'<text x="[0-9.]+" y="[0-9.]+" font-size="\d+" text-anchor="end"[^>]*>([^<]*)</text>', svg)
    assert rows == ["a", "b"]  # no empty row for c
    assert re.findall(r'text-anchor="start"[^>]*>([^<]*)</text>', svg) == ["a", "b", "c"]
    assert "own-source share" in html and "P@5" not in html  # rankings of 3 cannot fill P@5
    m["n_sources"] = 1
    assert "own-source share" not in render_report(m)


def test_sample_video_crop(tmp_path):
    import cv2

    from mocap_retrieval.pipelines.sample import crop_video

    src = tmp_path / "src.mp4"
    w = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48))
    for i in range(20):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, :, 1] = i * 10  # frame number in the green channel
        w.write(frame)
    w.release()
    out = crop_video(src, tmp_path / "crop.mp4", frames=(5, 15), rows=(8, 40), cols=(16, 48))
    cap = cv2.VideoCapture(str(out))
    got = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        got.append((f.shape, int(round(f[:, :, 1].mean() / 10))))
    assert [g[0] for g in got] == [(32, 32, 3)] * 10 and [g[1] for g in got] == list(range(5, 15))
    with pytest.raises(RuntimeError, match="expected frames 5-29"):
        crop_video(src, tmp_path / "short.mp4", frames=(5, 30), rows=(0, 48), cols=(0, 64))
    assert not (tmp_path / "short.mp4").exists()


def test_no_beam_import_noise():
    p = subprocess.run([sys.executable, "-m", "mocap_retrieval.pipelines.cli", "models", "where"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and p.stderr == "" and len(p.stdout.splitlines()) == 1


def test_sample_labels_merge_by_column_name(tmp_path):
    from mocap_retrieval.pipelines.index import load_labels
    from mocap_retrieval.pipelines.sample import merge_labels

    (tmp_path / "s.csv").write_text("path,label,performer,source\nhumanoid3d_walk.txt,walk,deepmimic,deepmimic\n")
    (tmp_path / "m.csv").write_text("path,label,fine_label,source,format,performer\n"
                                    "deepmimic/humanoid3d_walk.txt,walk,walk,deepmimic,txt,deepmimic_x\n"
                                    "cmu/01_01.bvh,jump,jump_up,cmu,bvh,cmu01\n")
    labels = load_labels(str(merge_labels(tmp_path / "s.csv", tmp_path / "m.csv", tmp_path / "all.csv")))
    assert labels["humanoid3d_walk.txt"].label == "walk"  # one row, not ambiguous
    assert (labels["01_01.bvh"].label, labels["01_01.bvh"].performer, labels["01_01.bvh"].dataset) == ("jump", "cmu01", "cmu")
