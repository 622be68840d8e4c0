"""Degraded views (transforms/degrade.py) and the metric's noise term fitted from a table."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from conftest import KINECT, random_walk_clip, write_trc
from mocap_retrieval.transforms import tables
from mocap_retrieval.pipelines.index import IndexJob, run_index
from mocap_retrieval.transforms.degrade import NoiseOptions, degraded_views, noise_sample, noise_signatures, view_rng
from mocap_retrieval.transforms.metric import fit_metric_from_tables
from mocap_retrieval.transforms.metric_file import metric_bytes, metric_from_bytes
from mocap_retrieval.transforms.motion import Motion


def _motion(seed=0, frames=90):
    return Motion(positions=random_walk_clip(frames=frames, joints=20, seed=seed, scale=0.004), fps=30.0,
                  joint_names=tuple(KINECT), up_axis="y", source=f"clip{seed}")


def test_views_are_deterministic_per_key_and_seed():
    m = _motion()
    a = degraded_views(m, 3, view_rng("a.trc", 0))
    b = degraded_views(m, 3, view_rng("a.trc", 0))
    c = degraded_views(m, 3, view_rng("b.trc", 0))
    assert len(a) == 3 and all(v.joint_names[0] == "Hip" and v.up_axis == "y" for v in a)
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u.positions, v.positions)
        assert u.fps == v.fps
    assert any(u.positions.shape != v.positions.shape or not np.allclose(u.positions, v.positions, equal_nan=True)
               for u, v in zip(a, c))
    assert all(10 <= v.fps <= 30 for v in a)


def test_views_of_a_clip_without_canonical_names_are_none():
    m = Motion(positions=random_walk_clip(frames=60, joints=7, seed=1), fps=30.0,
               joint_names=tuple(f"j{i}" for i in range(7)), up_axis="y")
    assert degraded_views(m, 3, view_rng("x", 0)) == [] and noise_signatures(m, "x") == []


def test_noise_sample_is_bounded_deterministic_and_order_free():
    keys = [f"clip{i:03d}.bvh" for i in range(50)]
    s = noise_sample(keys, 10, seed=0)
    assert len(s) == 10 and s == sorted(s) and set(s) <= set(keys)
    assert noise_sample(list(reversed(keys)) + keys[:5], 10, seed=0) == s
    assert noise_sample(keys, 10, seed=1) != s
    assert noise_sample(keys, 100) == sorted(keys)


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    """12 labelled Kinect TRC clips in 3 classes, indexed with --metric none (signatures only)."""
    root = tmp_path_factory.mktemp("noiseidx")
    clips = root / "clips"
    clips.mkdir()
    labels = ["path,label"]
    for i in range(12):
        x = random_walk_clip(frames=80, joints=20, seed=i, scale=0.004)
        t = np.arange(80) / 30.0
        x[:, 6 + i % 3, 1] += (0.2 * np.sin(2 * np.pi * (1 + i % 3) * t)).astype(np.float32)
        write_trc(clips / f"k{i:02d}.trc", x, names=KINECT)
        labels.append(f"k{i:02d}.trc,class{i % 3}")
    (root / "labels.csv").write_text("\n".join(labels) + "\n")
    out = str(root / "index")
    run_index(IndexJob(inputs=[str(clips / "*")], output=out, labels=str(root / "labels.csv"), metric="none"))
    return SimpleNamespace(index=out, root=root)


def _files(t):
    return tables.current_files(t.index, "signatures")


def test_noise_fit_is_deterministic_recorded_and_changes_the_metric(table):
    opts = NoiseOptions(max_clips=8, n_views=2)
    a, _ = fit_metric_from_tables(_files(table), noise=opts)
    b, _ = fit_metric_from_tables(_files(table), noise=opts)
    plain, _ = fit_metric_from_tables(_files(table), noise=None)
    for k, v in a.arrays().items():
        np.testing.assert_array_equal(v, b.arrays()[k])
    assert a.checksum() == b.checksum() != plain.checksum()
    info = a.info["noise"]
    assert info["clips"] == 8 and info["unreadable"] == 0 and info["pairs"] == 16 and info["weight"] == opts.weight
    assert a.info["n_noise_pairs"] == 16 and "noise" not in plain.info
    # stored and loaded with its noise record
    back = metric_from_bytes(metric_bytes(a, "g1"), expect_generation="g1")
    assert back.checksum() == a.checksum() and back.info["noise"] == info


def test_unreadable_clips_are_left_out_not_fatal(table):
    def read(path):
        raise OSError("moved")

    m, why = fit_metric_from_tables(_files(table), noise=NoiseOptions(max_clips=5), read_clip=read)
    assert m is not None and m.info["noise"]["unreadable"] == 5 and m.info["noise"]["pairs"] == 0
    assert m.info["n_noise_pairs"] == 0  # no pairs: fitted as without the noise term
    plain, _ = fit_metric_from_tables(_files(table), noise=None)
    assert m.checksum() == plain.checksum()


def test_index_job_fits_the_shipped_noise_term(table, tmp_path):
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE

    root = table.root
    out = str(tmp_path / "auto")
    run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=out, labels=str(root / "labels.csv")))
    m = tables.read_metric(out)
    assert m is not None
    if DEFAULT_NOISE is None:
        assert "noise" not in m.info
    else:
        assert m.info["noise"]["clips"] == min(12, DEFAULT_NOISE.max_clips) and m.info["noise"]["unreadable"] == 0
        assert m.info["n_noise_pairs"] > 0


def test_index_metric_labels_only_fits_without_the_noise_term(table, tmp_path):
    """`index --metric labels-only`: the learned metric from the labels alone (no degraded views
    read back); the same labels give the same metric as the fit without noise."""
    root = table.root
    out = str(tmp_path / "labels_only")
    run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=out, labels=str(root / "labels.csv"), metric="labels-only"))
    m = tables.read_metric(out)
    assert m is not None and "noise" not in m.info and not m.info.get("n_noise_pairs")
    plain, _ = fit_metric_from_tables(tables.current_files(out, "signatures"), normalization=tables.read_normalization(out),
                                      noise=None)
    for name, arr in plain.arrays().items():
        np.testing.assert_array_equal(m.arrays()[name], arr, err_msg=name)
    with pytest.raises(ValueError, match="labels-only"):
        run_index(IndexJob(inputs=[str(root / "clips" / "*")], output=str(tmp_path / "bad"), labels=str(root / "labels.csv"),
                           metric="typo"))


def test_small_person_views_are_an_option_that_leaves_the_other_views_alone():
    m = _motion(frames=120)
    base = degraded_views(m, 3, view_rng("a.trc", 0))
    zero = degraded_views(m, 3, view_rng("a.trc", 0), small_person=0.0)
    for u, v in zip(base, zero):
        np.testing.assert_array_equal(u.positions, v.positions)
    small = degraded_views(m, 3, view_rng("a.trc", 0), small_person=1.0)
    again = degraded_views(m, 3, view_rng("a.trc", 0), small_person=1.0)
    assert len(small) == 3
    for u, v in zip(small, again):
        np.testing.assert_array_equal(u.positions, v.positions)
    assert any(u.positions.shape != v.positions.shape or not np.allclose(u.positions, v.positions, equal_nan=True)
               for u, v in zip(base, small))
    assert NoiseOptions().small_person > 0
