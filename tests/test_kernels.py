"""The compiled kernels (transforms/_kernels.py) against the pure-numpy path: same signatures
(to 1e-5 relative; in practice bit-identical) and the same distances / rankings, on synthetic
and real clips; the switch (MOCAP_RETRIEVAL_KERNELS) and the compile cache's location."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import numpy as np
import pytest

from mocap_retrieval.transforms import _kernels
from mocap_retrieval.transforms.motion import Motion
from mocap_retrieval.transforms.signature import compute_signature

needs_numba = pytest.mark.skipif(not _kernels.available(), reason="numba is not installed: only the numpy path exists")

KINECT = ["HipCenter", "Spine", "ShoulderCenter", "Head", "LShoulder", "LElbow", "LWrist", "LHand",
          "RShoulder", "RElbow", "RWrist", "RHand", "LHip", "LKnee", "LAnkle", "LFoot", "RHip", "RKnee", "RAnkle", "RFoot"]  # fmt: skip


def _both(fn, monkeypatch):
    monkeypatch.setenv(_kernels.ENV, "numpy")
    assert not _kernels.enabled()
    a = fn()
    monkeypatch.setenv(_kernels.ENV, "numba")
    assert _kernels.enabled()
    b = fn()
    return a, b


def _same_signature(a, b):
    assert a.features.shape == b.features.shape
    np.testing.assert_array_equal(a.pairs, b.pairs)  # same row order
    np.testing.assert_allclose(b.features, a.features, rtol=1e-5, atol=0)
    np.testing.assert_allclose(b.histogram, a.histogram, rtol=1e-5, atol=0)


def synthetic(frames, joints, fps, seed, coincident=False, names=None):
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / fps
    x = rng.normal(size=(1, joints, 3)) * 0.3 + rng.uniform(0.02, 0.2, (1, joints, 3)) * np.sin(
        2 * np.pi * rng.uniform(0.3, 2.0, (1, joints, 3)) * t + rng.uniform(0, 6, (1, joints, 3)))
    x += np.cumsum(rng.normal(size=x.shape) * 0.002, axis=0)
    if coincident:  # two points on top of each other: the 1e-12 guard of 1/|r|^2
        x[:, 1] = x[:, 0]
    return Motion(x.astype(np.float32), fps, names or [f"j{i}" for i in range(joints)], root=0)


@needs_numba
@pytest.mark.parametrize("config", ["paper", "generic", "canonical"])
@pytest.mark.parametrize("frames,joints,fps,seed,coincident", [
    (240, 12, 120.0, 0, False), (37, 20, 30.0, 1, True), (9, 5, 60.0, 2, False), (500, 20, 120.0, 3, False),
])  # fmt: skip
def test_signature_compiled_equals_numpy_synthetic(monkeypatch, config, frames, joints, fps, seed, coincident):
    names = KINECT if joints == 20 else None
    if config == "canonical" and names is None:
        pytest.skip("canonical needs named joints")
    m = synthetic(frames, joints, fps, seed, coincident, names)
    if config != "paper" and frames * 30 / fps < 8:
        pytest.skip("too short after resampling")
    a, b = _both(lambda: compute_signature(m, config), monkeypatch)
    _same_signature(a, b)


@needs_numba
def test_large_marker_set_many_chunks(monkeypatch):
    """The numpy path chunks pairs (pair_chunk_elements); the kernel does not: same result."""
    m = synthetic(300, 70, 100.0, 5)
    a, b = _both(lambda: compute_signature(m, "paper"), monkeypatch)
    _same_signature(a, b)


@needs_numba
def test_signature_compiled_equals_numpy_real(monkeypatch, mocap_dir):
    from mocap_retrieval.transforms import read_motion

    files = sorted(glob.glob(str(mocap_dir / "cmu" / "*.bvh")))[:2] + sorted(glob.glob(str(mocap_dir / "hdm05" / "*" / "*.amc")))[:2]
    assert len(files) == 4, "expected CMU BVH and HDM05 AMC files in ../shared"
    for f in files:
        m = read_motion(f)
        m = m.replace(positions=m.positions[:400])  # keep the test fast
        for config in ("paper", "canonical"):
            a, b = _both(lambda: compute_signature(m, config), monkeypatch)
            _same_signature(a, b)


def test_numpy_switch_and_bad_value(monkeypatch):
    monkeypatch.setenv(_kernels.ENV, "numpy")
    assert _kernels.enabled() is False
    monkeypatch.setenv(_kernels.ENV, "fast")
    with pytest.raises(ValueError):
        _kernels.enabled()
    monkeypatch.setenv(_kernels.ENV, "auto")
    assert _kernels.enabled() is _kernels.available()


@needs_numba
def test_compile_cache_outside_the_package(tmp_path):
    """A fresh process with an empty user cache compiles and writes the cache under
    $XDG_CACHE_HOME/mocap-retrieval/numba, nothing beside the package sources."""
    pkg = os.path.dirname(_kernels.__file__)
    before = set(glob.glob(os.path.join(pkg, "**", "*.nb*"), recursive=True))
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path), **{_kernels.ENV: "numba"})
    env.pop("NUMBA_CACHE_DIR", None)
    code = ("import numpy as np; from mocap_retrieval.transforms import _kernels as k; "
            "p = np.random.default_rng(0).normal(size=(3, 4, 20)).astype(np.float32); "
            "print(k.pair_statistics(p, p, p, np.array([[0, 1], [2, 3]])).shape)")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "(2, 21)" in r.stdout
    written = glob.glob(str(tmp_path / "mocap-retrieval" / "numba" / "**" / "*.nbi"), recursive=True)
    assert written, "no numba cache index written under the user cache"
    after = set(glob.glob(os.path.join(pkg, "**", "*.nb*"), recursive=True))
    assert after == before, f"cache files written beside the sources: {sorted(after - before)}"


# ------------------------------------------------------------------------------ distances


def _random_sig(rng, rows, layout="registered", dup_s=False, bins=20):
    from mocap_retrieval.transforms.signature import N_FEATURES, Signature

    f = rng.normal(size=(rows, N_FEATURES)) * rng.uniform(0.1, 5.0, size=N_FEATURES)
    s = rng.uniform(0, 1, size=rows)
    if dup_s:  # runs of equal s, as the MST weight floor produces
        s = np.round(s * 4) / 4
    f[:, 0] = np.sort(s) if layout == "registered" else s
    h = rng.uniform(0, 1, size=bins)
    return Signature(f.astype(np.float32), (h / h.sum()).astype(np.float32), np.zeros((rows, 2), np.int32), (),
                     "test", layout)


def _distances_both(monkeypatch, q, packed, **kw):
    from mocap_retrieval.transforms.distance import distances

    return _both(lambda: distances(q, packed, **kw), monkeypatch)


def _same_ranking(a, b):
    np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.argsort(a, kind="stable"), np.argsort(b, kind="stable"))


@needs_numba
@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("window", [0, 2, 7])
def test_registered_distance_compiled_equals_numpy(monkeypatch, seed, window):
    from mocap_retrieval.transforms.distance import PackedSignatures, feature_scale

    rng = np.random.default_rng(seed)
    dup = seed % 2 == 1
    clips = [_random_sig(rng, int(rng.integers(1, 40)), dup_s=dup) for _ in range(60)]
    clips += clips[:3]  # duplicates: exact ties in distance keep index order on both paths
    packed = PackedSignatures.from_signatures(clips)
    w = rng.choice([0.0, 0.5, 1.0, 2.0], size=22)
    w[1] = 1.0
    for q in (_random_sig(rng, 1), _random_sig(rng, 25, dup_s=dup), clips[5]):
        a, b = _distances_both(monkeypatch, q, packed, weights=w, scale=feature_scale(packed), window=window)
        _same_ranking(a, b)
    # a query identical to a clip is at distance 0 on the compiled path too (histogram term: rounding)
    assert abs(b[5]) < 1e-12


@needs_numba
def test_canonical_distance_compiled_equals_numpy(monkeypatch):
    from mocap_retrieval.transforms.distance import PackedSignatures, feature_scale
    from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS

    rng = np.random.default_rng(7)
    clips = [_random_sig(rng, 120, layout="canonical") for _ in range(300)]
    packed = PackedSignatures.from_signatures(clips)
    for q in (_random_sig(rng, 120, layout="canonical"), clips[17]):
        a, b = _distances_both(monkeypatch, q, packed, weights=DEFAULT_WEIGHTS, scale=feature_scale(packed),
                               window=0, histogram=False, registration=False)
        _same_ranking(a, b)
    assert b[17] == 0.0


@needs_numba
@pytest.mark.parametrize("layout", ["registered", "canonical"])
def test_distances_of_some_clips_equal_those_of_a_copy(monkeypatch, layout):
    """distances(..., clips=) (a shortlist read in place) gives bit for bit the values of the
    same clips packed as a copy, on both paths, with the histogram term and the mirror."""
    from mocap_retrieval.transforms.distance import PackedSignatures, distances, feature_scale

    rng = np.random.default_rng(11)
    rows = (lambda: 120) if layout == "canonical" else (lambda: int(rng.integers(1, 40)))
    clips = [_random_sig(rng, rows(), layout=layout, dup_s=True) for _ in range(80)]
    packed = PackedSignatures.from_signatures(clips)
    w = rng.choice([0.0, 0.5, 1.0, 2.0], size=22)
    kw = dict(weights=w, scale=feature_scale(packed))
    kws = [dict(kw, window=7), dict(kw, window=2, histogram=False)] if layout == "registered" else \
        [dict(kw, window=0, histogram=False, registration=False), dict(kw, histogram=True, registration=False, mirror=True)]
    for some in (np.array([3]), np.sort(rng.choice(80, 17, replace=False)), np.arange(80)):
        for q in (_random_sig(rng, rows(), layout=layout), clips[int(some[0])]):
            for k in kws:
                a, b = _both(lambda: (distances(q, packed, clips=some, **k), distances(q, packed.subset(some), **k)),
                             monkeypatch)
                for got, copy in (a, b):
                    assert got.shape == (some.size,)
                    np.testing.assert_array_equal(got, copy)
                _same_ranking(a[1], b[0])


@needs_numba
def test_float32_precision_keeps_the_numpy_path(monkeypatch):
    from mocap_retrieval.transforms.distance import PackedSignatures

    rng = np.random.default_rng(3)
    packed = PackedSignatures.from_signatures([_random_sig(rng, 12) for _ in range(20)])
    a, b = _distances_both(monkeypatch, _random_sig(rng, 9), packed, precision="float32")
    np.testing.assert_array_equal(a, b)


@needs_numba
def test_real_rankings_identical(monkeypatch, mocap_dir):
    """Paper (registered) and default (canonical + generic fallback) rankings of real clips."""
    from mocap_retrieval.transforms import read_motion
    from mocap_retrieval.transforms.retrieval import RetrievalIndex, rank
    from mocap_retrieval.transforms.signature import compute_signatures

    files = sorted(glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.amc")))[:6] + sorted(glob.glob(str(mocap_dir / "cmu" / "*.bvh")))[:4]
    files += sorted(glob.glob(str(mocap_dir / "utd_mhad" / "*.trc")))[:3]  # marker sets: generic fallback
    sigs = []
    for f in files:
        m = read_motion(f)
        m = m.replace(positions=m.positions[:300])
        d = compute_signatures(m)
        sigs.append({c: (s if not isinstance(s, Exception) else None) for c, s in d.items()})
    index = RetrievalIndex.from_signatures(sigs)
    for config in ("paper", "default"):
        for q in (sigs[0], sigs[7], sigs[-1]):
            (oa, da), (ob, db) = _both(lambda: rank(q, index, config), monkeypatch)
            np.testing.assert_array_equal(oa, ob)
            np.testing.assert_allclose(db, da, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------------ number parsing


@needs_numba
def test_parse_decimals_exact_against_float():
    """Plain decimals: bit-identical to float() (correctly rounded) for every digit count and
    exponent of the fast path; random tokens of the shapes MoCap exporters write."""
    rng = np.random.default_rng(0)
    toks = ["0", "-0", "-0.0000", "+1", "1.", ".5", "-.5", "7e3", "1E-3", "2.5e+04", "123456789012345",
            "9007199254740991", "0.1", "0.3", "1e22", "1e-22", "4.35", "-12.000001", "000012.5"]
    for _ in range(3000):
        digits = int(rng.integers(1, 16))
        m = str(int(rng.integers(0, 10 ** digits)))
        cut = int(rng.integers(0, len(m) + 1))
        t = (m[:cut] or "0") + "." + m[cut:]
        if rng.random() < 0.3:
            t += f"e{int(rng.integers(-8, 8))}"
        toks.append(("-" if rng.random() < 0.5 else "") + t)
    data = (" \n\t".join(toks) + "\r\n").encode()
    got = _kernels.parse_decimals(data)
    want = np.array([float(t) for t in toks])
    assert got is not None and got.shape == want.shape
    np.testing.assert_array_equal(got.view(np.int64), want.view(np.int64))  # bitwise, -0.0 included


@needs_numba
@pytest.mark.parametrize("data", [b"1 2 nan", b"1 inf", b"1,2", b"1 2 x", b"1.2.3", b"- 1", b"1e", b"1\x0b2",
                                  b"12345678901234567890", b"1e-30", b"1e23", b"0x1p3"])
def test_parse_decimals_leaves_the_rest_to_the_general_parser(data):
    assert _kernels.parse_decimals(data) is None


def _bvh_parse_both(path, monkeypatch):
    from mocap_retrieval.transforms.readers import bvh
    from mocap_retrieval.transforms.readers.base import ReadContext

    data = open(path, "rb").read()
    out = []
    for mode in ("numpy", "numba"):  # numpy: np.loadtxt as before; numba: parse_decimals first
        monkeypatch.setenv(_kernels.ENV, mode)
        out.append(bvh.parse_bvh(data, ReadContext(name=os.path.basename(path)))[3])
    return out


@needs_numba
def test_bvh_values_and_positions_identical_on_real_files(monkeypatch, mocap_dir):
    """Old (loadtxt) and new (compiled) parse: bit-identical motion values and positions."""
    from mocap_retrieval.transforms import read_motion

    files = sorted(glob.glob(str(mocap_dir / "cmu" / "*.bvh")))
    files = files[:: max(1, len(files) // 6)][:6] + sorted(glob.glob(str(mocap_dir / "**" / "*.bvh"), recursive=True))[-2:]
    assert files, "expected BVH files in ../shared"
    for f in files:
        a, b = _bvh_parse_both(f, monkeypatch)
        assert a.shape == b.shape
        np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))
        (ma, mb) = _both(lambda: read_motion(f), monkeypatch)
        np.testing.assert_array_equal(ma.positions, mb.positions)
        assert ma.notes == mb.notes


def _fk_both(joints, values):
    from mocap_retrieval.transforms.readers import bvh
    from mocap_retrieval.transforms.readers.kinematics import forward_kinematics

    rot, off = bvh._local_transforms(joints, values)
    a = forward_kinematics([j.parent for j in joints], rot, off, frames=len(values))
    return a, bvh._fk_compiled(joints, values)


SYNTH_BVH = b"""HIERARCHY
ROOT Hips
{ OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest { OFFSET 0 5.5 0.25 CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT Neck { OFFSET 0.1 4 0 CHANNELS 2 Yrotation Xrotation
      End Site { OFFSET 0 3 0 } }
    JOINT Arm { OFFSET 3 0 -0.5 CHANNELS 4 Yposition Zrotation Yrotation Xrotation
      End Site { OFFSET 2 0 0 } } }
  JOINT Fixed { OFFSET -1 -4 0 CHANNELS 0
    JOINT Leg { OFFSET 0 -5 0 CHANNELS 1 Xrotation } }
}
ROOT Prop
{ OFFSET 0 0 0 CHANNELS 3 Xposition Yposition Zposition
  JOINT Lid { OFFSET 0 1 0 CHANNELS 3 Yrotation Xrotation Zrotation } }
MOTION
"""


@needs_numba
def test_bvh_compiled_fk_bit_identical_synthetic():
    """Every joint kind (6/4/3/2/1/0 channels, position channels off the root, End Sites, a
    fixed joint under the root, a second ROOT without rotation): float64 positions bitwise."""
    from mocap_retrieval.transforms.readers import bvh
    from mocap_retrieval.transforms.readers.base import ReadContext

    rng = np.random.default_rng(4)
    channels = 6 + 3 + 2 + 4 + 1 + 3 + 3
    for frames in (2, 3, 17, 300):
        vals = rng.uniform(-400, 400, size=(frames, channels))
        text = SYNTH_BVH + f"Frames: {frames}\nFrame Time: 0.01\n".encode()
        text += b"\n".join(b" ".join(b"%.6f" % v for v in row) for row in vals) + b"\n"
        joints, roots, _, values, _ = bvh.parse_bvh(text, ReadContext(name="synth.bvh"))
        assert roots == 2
        a, b = _fk_both(joints, values)
        np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))


@needs_numba
def test_bvh_compiled_fk_bit_identical_real(mocap_dir):
    from mocap_retrieval.transforms.readers import bvh
    from mocap_retrieval.transforms.readers.base import ReadContext

    files = sorted(glob.glob(str(mocap_dir / "**" / "*.bvh"), recursive=True))
    assert files, "expected BVH files in ../shared"
    for f in files[:: max(1, len(files) // 8)]:
        joints, _, _, values, _ = bvh.parse_bvh(open(f, "rb").read(), ReadContext(name=f))
        a, b = _fk_both(joints, values[:500])
        np.testing.assert_array_equal(a.view(np.int64), b.view(np.int64))


@needs_numba
def test_slp_switch_is_local_to_the_kernel_compile():
    """The registered kernel is compiled with numba's SLP vectoriser on; the global setting is
    restored (other numba code in the process compiles as configured)."""
    from numba.core import config

    from mocap_retrieval.transforms.distance import PackedSignatures, distances

    before = config.SLP_VECTORIZE
    rng = np.random.default_rng(9)
    packed = PackedSignatures.from_signatures([_random_sig(rng, 30) for _ in range(5)])
    distances(_random_sig(rng, 20), packed)
    assert config.SLP_VECTORIZE == before
    assert _kernels._registered_lanes_nb.signatures  # compiled (or loaded from the cache)


def test_amc_skeleton_cache_same_positions(mocap_dir):
    """The parsed ASF (and its constant axis rotations) is cached per ASF content: a clip read
    with the cache cold and warm gives identical positions, and a second clip of the same
    skeleton does not re-parse it."""
    from mocap_retrieval.transforms import read_motion
    from mocap_retrieval.transforms.readers import asf_amc

    files = sorted(glob.glob(str(mocap_dir / "hdm05" / "bd" / "*.amc")))[:2]
    assert len(files) == 2, "expected HDM05 AMC files in ../shared"
    asf_amc._skeleton.cache_clear()
    cold = read_motion(files[0]).positions
    warm = read_motion(files[0]).positions
    np.testing.assert_array_equal(cold, warm)
    read_motion(files[1])
    info = asf_amc._skeleton.cache_info()
    assert info.hits == 2 and info.misses == 1
