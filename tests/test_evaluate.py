"""The evaluate job: metrics.json agrees with AP computed by hand from its own result rows."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import random_walk_clip
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.cli import main as cli_main


def hand_ap(labels_in_rank_order, label):
    """README, The method 4: AP = (1/R) sum_j I_j R_j / j over the whole ranking."""
    rel = [lab == label for lab in labels_in_rank_order]
    R = sum(rel)
    if R == 0:
        return None
    hits, total = 0, 0.0
    for j, r in enumerate(rel, start=1):
        if r:
            hits += 1
            total += hits / j
    return total / R


def test_hand_ap_example():
    # ranking: rel, not, rel, not, rel ; R = 3 -> (1/1 + 2/3 + 3/5) / 3
    assert hand_ap(["a", "b", "a", "c", "a"], "a") == pytest.approx((1 + 2 / 3 + 3 / 5) / 3)


def test_evaluate_writes_metrics_and_report(tmp_path):
    clips = tmp_path / "clips"
    clips.mkdir()
    rows = ["path,label,performer,source"]
    for i in range(12):
        # three classes that differ in how fast the joints move; two performers
        np.save(clips / f"c{i:02d}.npy", random_walk_clip(frames=90, joints=10, seed=i, scale=0.005 * (1 + i % 3)))
        rows.append(f"c{i:02d}.npy,class{i % 3},p{i % 2},synthetic")
    labels = tmp_path / "labels.csv"
    labels.write_text("\n".join(rows) + "\n")
    assert cli_main(["index", "--input", str(clips / "*"), "--output", str(tmp_path / "idx"), "--labels", str(labels)]) == 0
    out = tmp_path / "eval"
    assert cli_main(["evaluate", "--index", str(tmp_path / "idx"), "--queries", str(clips / "*"), "--labels", str(labels),
                     "--output", str(out), "--exclude-same-performer", "--config", "paper"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("macro_map", "micro_map", "per_class_map", "p_at_n", "pr_curve", "confusion", "n_queries", "n_index_clips", "own_source_top10"):
        assert key in metrics, key
    assert set(metrics["p_at_n"]) == {"5", "10", "15", "20"}
    assert metrics["n_queries"] == 12 and metrics["n_index_clips"] == 12
    html = (out / "report.html").read_text()
    assert html.startswith("<!DOCTYPE html>") and "<svg" in html
    assert 'src="http' not in html and 'href="http' not in html and "<script src" not in html  # self-contained

    # AP per query, recomputed by hand from the result rows the job wrote
    results = tables.read_table(str(out), "results").to_pylist()
    by_query = {}
    for r in sorted(results, key=lambda r: (r["query_path"], r["rank"])):
        by_query.setdefault(r["query_path"], []).append(r)
    aps = {}
    for q, rs in by_query.items():
        assert len(rs) == 6  # the other performer's six clips: the whole ranking after exclusion
        aps[q] = hand_ap([r["clip_label"] for r in rs], rs[0]["query_label"])
    per_query = {p["query_id"]: p["ap"] for p in metrics["per_query"]}
    for q, ap in aps.items():
        assert per_query[q] == pytest.approx(ap, abs=1e-12)
    classes = {}
    for q, rs in by_query.items():
        classes.setdefault(rs[0]["query_label"], []).append(aps[q])
    assert metrics["macro_map"] == pytest.approx(np.mean([np.mean(v) for v in classes.values()]), abs=1e-12)
