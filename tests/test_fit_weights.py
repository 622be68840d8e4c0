"""The fit-weights job on a small real index (HDM05, two actors, four classes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.fit import run_fit_weights
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.pipelines.query import QueryJob, load_weights, run_query

CLASSES = ("kickLFront1Reps", "squat1Reps", "rotateArmsBothBackward1Reps", "depositFloorR")


@pytest.fixture(scope="module")
def hdm_index(mocap_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("fitidx")
    inputs = [str(p) for a in ("bd", "bk") for c in CLASSES
              for p in sorted((mocap_dir / "hdm05" / a).glob(f"HDM_{a}_{c}_*.amc"))[:3]]
    run_index(IndexJob(inputs=inputs, output=str(root / "index"), labels=str(mocap_dir / "manifest.csv")))
    assert tables.table_rows(str(root / "index")) == 24
    return root


def test_fit_weights_job_writes_weights_that_query_accepts(hdm_index, mocap_dir, tmp_path):
    out = tmp_path / "weights.json"
    res = run_fit_weights(str(hdm_index / "index"), str(mocap_dir / "manifest.csv"), str(out), "default",
                          grid=(0.0, 1.0, 4.0), rounds=1, fit_fallback=True)
    data = json.loads(out.read_text())
    assert data["config"] == "default" and len(data["weights"]) == 22 and len(data["fallback_weights"]) == 22
    assert data["objective"] >= data["initial_objective"]
    assert data["fallback"]["objective"] >= data["fallback"]["initial_objective"]
    assert data["weights"][0] == 0.0  # the default's canonical distance has no histogram term
    assert all(w >= 0 for w in data["weights"])
    assert data["n_clips"] == 24 and sorted(data["groups"]) == ["hdm05_bd", "hdm05_bk"]
    assert sum(data["fitted_on"]["label_counts"].values()) == 24 and len(data["fitted_on"]["label_counts"]) == 4
    assert data["signature_version"] and data["trace"][0]["objective"] == data["initial_objective"]
    accepted = [t["objective"] for t in data["trace"] if t["accepted"]]
    assert accepted == sorted(accepted)  # every accepted step keeps or raises the objective
    assert res["weights"] == data["weights"]

    cfg = load_weights(str(out), "default")
    assert np.allclose(cfg.weights, data["weights"]) and np.allclose(cfg.fallback_weights, data["fallback_weights"])
    q = tmp_path / "q"
    run_query(QueryJob(index=str(hdm_index / "index"), queries=[str(mocap_dir / "hdm05" / "bd" / f"HDM_bd_squat1Reps_00{i}_120.amc") for i in (1, 2)],
                       output=str(q), labels=str(mocap_dir / "manifest.csv"), top_k=3, weights=str(out), exclude_self=True))
    res_rows = tables.read_table(str(q), "results").to_pylist()
    assert len(res_rows) == 6 and all(r["distance"] >= 0 for r in res_rows)
    top1 = [r for r in res_rows if r["rank"] == 1]
    assert all(r["clip_label"] == "squat" for r in top1), top1


def test_fit_weights_paper_config_and_validation(hdm_index, mocap_dir, tmp_path):
    out = tmp_path / "paper.json"
    res = run_fit_weights(str(hdm_index / "index"), str(mocap_dir / "manifest.csv"), str(out), "paper",
                          grid=(0.0, 1.0), rounds=1)
    assert res["config"] == "paper" and "fallback_weights" not in res
    assert res["objective"] >= res["initial_objective"]
    assert load_weights(str(out), "paper").weights == tuple(res["weights"])
    with pytest.raises(ValueError):
        load_weights(str(out), "default")  # weights of another configuration are refused
    # performers from the table's own columns when the CSV has none for the clips
    empty = tmp_path / "labels.csv"
    empty.write_text("path,label\n")
    res2 = run_fit_weights(str(hdm_index / "index"), str(empty), str(tmp_path / "w2.json"), "default",
                           grid=(0.0, 1.0), rounds=1)
    assert res2["n_clips"] == 24
