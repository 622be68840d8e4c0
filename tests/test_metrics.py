"""Retrieval metrics (README, The method 4), with hand-computed examples."""

import json

import numpy as np
import pytest

from mocap_retrieval.transforms.metrics import (
    PR_RECALL_LEVELS,
    average_precision,
    evaluate_rankings,
    interpolated_precision,
    mean_ap_matrix,
    precision_at,
)


def test_ap_hand_computed_truncated():
    # ranks 1..6 relevance 1 0 1 0 0 1; R = 4 (one relevant clip never retrieved)
    # AP = (1/4) * (1/1 + 2/3 + 3/6) = (1/4) * 2.1666... = 0.541666...
    assert average_precision([1, 0, 1, 0, 0, 1], n_relevant=4) == pytest.approx((1 + 2 / 3 + 3 / 6) / 4)
    assert average_precision([1, 0, 1, 0, 0, 1], n_relevant=4) == pytest.approx(0.5416666667)


def test_ap_hand_computed_complete():
    # 0 1 1 0, R = 2 from the ranking itself: (1/2) * (1/2 + 2/3) = 0.58333...
    assert average_precision([0, 1, 1, 0]) == pytest.approx(7 / 12)
    assert average_precision([1, 1, 0, 0]) == 1.0
    assert average_precision([0, 0, 0, 1]) == pytest.approx(0.25)


def test_ap_edge_cases():
    assert average_precision([0, 0, 0]) is None  # R = 0
    assert average_precision([], n_relevant=0) is None
    assert average_precision([], n_relevant=3) == 0.0  # nothing retrieved
    with pytest.raises(ValueError):
        average_precision([1, 1], n_relevant=1)


def test_precision_at_and_pr_curve():
    rel = [1, 0, 1, 0, 0, 1]
    assert precision_at(rel, 5) == pytest.approx(2 / 5)
    assert precision_at(rel, 10) == pytest.approx(3 / 10)  # short ranking: missing ranks not relevant
    # precision by rank 1, .5, .667, .5, .4, .5 ; recall .25 .25 .5 .5 .5 .75 (R = 4)
    pr = interpolated_precision(rel, 4)
    expected = [1, 1, 1, 2 / 3, 2 / 3, 2 / 3, 0.5, 0.5, 0, 0, 0]
    np.testing.assert_allclose(pr, expected)
    assert len(PR_RECALL_LEVELS) == 11 and PR_RECALL_LEVELS[-1] == 1.0
    np.testing.assert_allclose(interpolated_precision([1, 1]), [1.0] * 11)


def test_mean_ap_matrix_matches_scalar():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5, 12))
    rel = rng.uniform(size=(5, 12)) < 0.3
    rel[0] = False
    rel[1, 3] = True
    ap = mean_ap_matrix(d, rel)
    assert np.isnan(ap[0])
    for q in range(1, 5):
        order = np.argsort(d[q], kind="stable")
        ref = average_precision(rel[q, order])
        assert (np.isnan(ap[q]) and ref is None) or ap[q] == pytest.approx(ref)


def _toy():
    clip_labels = ["a", "a", "b", "b", "b", None]
    clip_sources = ["s1", "s1", "s1", "s2", "s2", "s2"]
    rankings = [
        [0, 2, 1, 3, 4, 5],  # query a: AP = (1/1 + 2/3)/2 = 0.8333
        [2, 3, 0, 4, 1, 5],  # query b: AP = (1 + 1 + 3/4)/3 = 0.9167
        [0, 1, 2, 3, 4, 5],  # query b: AP = (1/3 + 2/4 + 3/5)/3 = 0.4778
        [5, 4, 3, 2, 1, 0],  # query c: no relevant clip -> excluded
        [0, 1, 2, 3, 4, 5],  # unlabelled query -> excluded
    ]
    query_labels = ["a", "b", "b", "c", None]
    return rankings, query_labels, clip_labels, clip_sources


def test_evaluate_rankings_toy():
    rankings, qlab, clab, csrc = _toy()
    m = evaluate_rankings(rankings, qlab, clab, clip_sources=csrc, query_sources=["s1", "s2", "s2", "s1", "s1"],
                          query_ids=["qa", "qb1", "qb2", "qc", "qx"],
                          distances=[list(np.arange(6.0))] * 5)
    json.dumps(m, allow_nan=False)
    ap_a, ap_b1, ap_b2 = (1 + 2 / 3) / 2, (1 + 1 + 3 / 4) / 3, (1 / 3 + 2 / 4 + 3 / 5) / 3
    assert m["per_class_map"]["a"] == pytest.approx(ap_a)
    assert m["per_class_map"]["b"] == pytest.approx((ap_b1 + ap_b2) / 2)
    assert m["macro_map"] == pytest.approx((ap_a + (ap_b1 + ap_b2) / 2) / 2)
    assert m["micro_map"] == pytest.approx((ap_a + ap_b1 + ap_b2) / 3)
    assert m["n_queries"] == 5 and m["n_evaluated"] == 3 and m["n_excluded"] == 2
    assert {e["reason"] for e in m["excluded_queries"]} == {"unlabelled", "no relevant clip in the index"}
    assert m["n_index_clips"] == 6
    # P@5: qa 2/5, qb1 3/5, qb2 3/5
    assert m["p_at_n"]["5"] == pytest.approx((2 / 5 + 3 / 5 + 3 / 5) / 3)
    assert m["p_at_n"]["20"] == pytest.approx((2 + 3 + 3) / 20 / 3)
    # confusion: qa top1 a; qb1 top1 b; qb2 top1 a
    labels = m["confusion"]["labels"]
    assert labels == ["a", "b"]
    assert m["confusion"]["matrix"] == [[1, 0], [1, 1]]
    assert m["top1_accuracy"] == pytest.approx(2 / 3)
    # own source share of top 10 (all 6 clips): qa s1 -> 3/6; qb1 s2 -> 3/6
    own = m["own_source_top10"]
    assert own["per_query"][0]["share"] == pytest.approx(0.5)
    assert own["mean"] == pytest.approx(0.5)
    assert own["random_ranking"] == pytest.approx(0.5)
    top5 = m["per_query"][0]["top5"]
    assert [t["clip"] for t in top5] == [0, 2, 1, 3, 4] and top5[0]["relevant"] and not top5[1]["relevant"]
    assert top5[1]["distance"] == 1.0
    # interpolated precision at recall 0: qa 1, qb1 1, qb2 3/5 (its best precision, at rank 5)
    assert len(m["pr_curve"]["precision"]) == 11 and m["pr_curve"]["precision"][0] == pytest.approx(2.6 / 3)


def test_exclusions_and_clip_id_mapping():
    labels = {"c1": "a", "c2": "a", "c3": "b", "q": "a"}
    # the query clip itself is in the index and excluded: R = 2, not 3
    m = evaluate_rankings([["q", "c3", "c1", "c2"]], ["a"], labels, excluded=[{"q"}])
    assert m["per_query"][0]["n_relevant"] == 2
    assert m["micro_map"] == pytest.approx((1 / 2 + 2 / 3) / 2)
    assert m["per_query"][0]["top5"][0]["clip"] == "c3"
    # truncated ranking: R from the index, missing relevant clips never retrieved
    m2 = evaluate_rankings([["c3", "c1"]], ["a"], labels, excluded=[{"q"}])
    assert m2["micro_map"] == pytest.approx((1 / 2) / 2)
    with pytest.raises(ValueError):
        evaluate_rankings([["nope"]], ["a"], labels)


def test_empty_and_all_excluded():
    m = evaluate_rankings([[0, 1]], [None], ["a", "b"])
    assert m["macro_map"] is None and m["micro_map"] is None and m["n_evaluated"] == 0
    json.dumps(m, allow_nan=False)


def test_macro_map_is_the_mean_of_class_means_and_skips_missing_aps():
    from mocap_retrieval.transforms.metrics import macro_map

    m, per = macro_map([1.0, 0.0, 0.5, None], ["a", "a", "b", "c"])
    assert per == {"a": 0.5, "b": 0.5}
    assert m == 0.5
    m, per = macro_map([1.0, 1.0, 1.0, 0.0], ["a", "a", "a", "b"])
    assert m == 0.5  # per class, not per query (micro would be 0.75)
    assert np.isnan(macro_map([None], ["a"])[0])
