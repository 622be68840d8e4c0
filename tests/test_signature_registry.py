"""One registry of signature configurations (schemas/signatures.py): a configuration registered in
that one place is computed, written into the signature table by the index transforms, read back
with its normalization and coarse vectors, and ranked by a RetrievalConfig over it. Every module
that spelled the list of configurations out would miss it, and this test would fail there."""

from __future__ import annotations

import datetime
import glob

import apache_beam as beam
import numpy as np
import pytest
from apache_beam.testing.test_pipeline import TestPipeline
from apache_beam.testing.util import assert_that, equal_to

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval import schemas
from mocap_retrieval import transforms as mt
from mocap_retrieval.schemas.signatures import SignatureConfig, config_names, register, registered, unregister
from mocap_retrieval.transforms.coarse import coarse_layout
from mocap_retrieval.transforms.index import WriteIndexTables
from mocap_retrieval.transforms.normalization import normalization_from_tables
from mocap_retrieval.transforms.retrieval import PAPER_WEIGHTS, RetrievalConfig, rank
from mocap_retrieval.transforms.rows import signature_from_row
from mocap_retrieval.transforms.signature import compute_signatures
from mocap_retrieval.transforms.store import StoredIndex, read_tables, stored_coarse

NOW = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)
BUILTIN = ("paper", "generic", "canonical")
# Unlike every built-in one: 15 fps, light smoothing, 10 histogram bins, 8 coarse bins.
PROBE = SignatureConfig("probe", resample_fps=15.0, smooth_sigma_frames=2.0, d_location="cv", histogram_bins=10)
PROBE_RANK = RetrievalConfig("probe-rank", signature="probe", weights=PAPER_WEIGHTS, window=3, histogram=True)
# A canonical-layout one (12 of the 16 points, rigid pairs dropped: neither 120 rows nor the
# built-in pairs), ranked without registration, and falling back to "probe" where it is missing.
PROBE_C = SignatureConfig("probe_c", layout="canonical", resample_fps=30.0, smooth_sigma_frames=3.0, drop_rigid_pairs=True,
                          points=("pelvis", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
                                  "left_wrist", "right_wrist", "left_knee", "right_knee", "left_ankle", "right_ankle"))
PROBE_C_RANK = RetrievalConfig("probe-c-rank", signature="probe_c", weights=PAPER_WEIGHTS, window=0, histogram=False,
                               registration=False, fallback="probe", fallback_window=3)


@pytest.fixture
def probe():
    with registered(PROBE, coarse_bins=8) as cfg, registered(PROBE_C, coarse_bins=4):
        yield cfg
    assert config_names() == BUILTIN


@pytest.fixture
def trc_clips(tmp_path):
    clips = tmp_path / "clips"
    clips.mkdir()
    for i in range(5):
        write_trc(clips / f"k{i}.trc", random_walk_clip(frames=90, joints=20, seed=i), names=KINECT)
    return clips


def test_register_and_unregister_change_every_derived_name():
    assert config_names() == BUILTIN
    before = schemas.signature_schema()
    with registered(PROBE, coarse_bins=8):
        assert config_names() == (*BUILTIN, "probe")
        names = schemas.SIGNATURE_SCHEMA.names
        assert {"probe_rows", "probe_features", "probe_histogram", "probe_error"} <= set(names)
        assert "probe_features" in schemas.SignatureRow._fields
        assert coarse_layout()[-1] == ("probe", 8 * 21)
        with pytest.raises(ValueError, match="already registered"):
            register(PROBE)
    assert schemas.signature_schema() is before and "probe_rows" not in schemas.SIGNATURE_SCHEMA.names
    assert "probe_features" not in schemas.SignatureRow._fields
    with pytest.raises(ValueError, match="built-in"):
        unregister("paper")
    with pytest.raises(ValueError, match="identifier"):
        register(SignatureConfig("no spaces"))


def test_a_registered_configuration_is_indexed_stored_and_ranked(probe, trc_clips, tmp_path):
    motion = mt.read_motion(str(trc_clips / "k0.trc"))
    sigs = compute_signatures(motion)
    assert set(sigs) == {*BUILTIN, "probe", "probe_c"} and sigs["probe"].histogram.shape == (10,)
    assert sigs["probe_c"].layout == "canonical" and sigs["probe_c"].rows not in (0, 120)

    stage = tmp_path / "stage"
    paths = sorted(str(p) for p in trc_clips.glob("*.trc"))
    with TestPipeline() as p:
        files = p | beam.Create(paths)
        typed = files | "Typed" >> mt.IndexFiles(indexed_at=NOW)
        got = typed.signatures | beam.Map(lambda r: (r.source_path.rsplit("/", 1)[-1], r.probe_rows is not None,
                                                     len(r.probe_histogram or ())))
        assert_that(got, equal_to([(f"k{i}.trc", True, 10) for i in range(5)]))
        files | "Pairs" >> mt.IndexFiles(indexed_at=NOW, as_pairs=True) | WriteIndexTables(str(stage), generation="g1")

    files = sorted(glob.glob(str(stage / "signatures-*.parquet")))
    table = read_tables(files).sort_by([("clip_id", "ascending"), ("source_path", "ascending")])  # StoredIndex's order
    assert table.num_rows == 5 and table.column("probe_rows").null_count == 0 and table.column("probe_c_rows").null_count == 0
    coarse = stored_coarse(table)  # the stored vectors fit the registry's layout (not recomputed)
    assert coarse is not None and coarse["probe"].shape == (5, 8 * 21) and np.isfinite(coarse["probe"]).all()
    assert coarse["probe_c"].shape == (5, 4 * 21)

    norm = normalization_from_tables(files, configs=("paper", "default", PROBE_RANK, PROBE_C_RANK))
    assert norm["n_clips"]["probe"] == 5 and len(norm["scale"]["probe"]) == 22
    assert norm["calibration"]["probe-c-rank"]["n_pairs"] == 10 and norm["calibration"]["probe-c-rank"]["factor"] > 0
    stored = StoredIndex(table, norm)
    assert stored.index.members["probe"].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_array_equal(stored.coarse.coarse["probe"], coarse["probe"])

    q = {c: signature_from_row(table.slice(3, 1).to_pylist()[0], c) for c in config_names()}
    assert q["probe"] is not None and q["probe"].layout == "registered"
    order, d = rank(q, stored.index, PROBE_RANK)
    assert order[0] == 3 and d[0] == 0.0 and np.isfinite(d).all() and np.all(np.diff(d) >= 0)
    order, d = rank(q, stored.index, PROBE_C_RANK)
    assert stored.index.packed["probe_c"].layout == "canonical"
    assert order[0] == 3 and d[0] == 0.0 and np.isfinite(d).all()
    for c in ("probe", "probe_c"):  # the query's coarse vector is the stored one: coarse distance 0 to itself
        dc = stored.coarse.distances(q[c], stored.index, c, PAPER_WEIGHTS, histogram=False)
        assert dc[3] == 0.0 and np.count_nonzero(dc == 0.0) == 1
    # a query without probe_c: the calibrated probe fallback for every clip
    order, d = rank(dict(q, probe_c=None), stored.index, PROBE_C_RANK)
    assert order[0] == 3 and d[0] == 0.0 and np.isfinite(d).all()

    # the Beam ranking, exact and through the coarse shortlist, from a user's Motion
    for label, shortlist in (("exact", None), ("coarse", 2)):
        with TestPipeline() as p:
            ranked = (p | beam.Create([mt.read_motion(str(trc_clips / "k3.trc"))]) | mt.MotionsToQueries()
                      | mt.RankQueries(mt.IndexTable.from_files(files, normalization=norm), config=PROBE_RANK, top_k=2,
                                       index_token=f"{stage}-{label}", shortlist=shortlist))
            top = ranked | beam.Filter(lambda kr: kr[0] == "result" and kr[1]["rank"] == 1) | beam.Map(
                lambda kr: (kr[1]["clip_path"].rsplit("/", 1)[-1], kr[1]["distance"], kr[1]["config"]))
            assert_that(top, equal_to([("k3.trc", 0.0, "probe-rank")]))
