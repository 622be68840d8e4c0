"""Marker readers: C3D (against ezc3d / c3d on the real files and on synthetic files in every
processor/number format), TRC (against an independent csv-module parse of the UTD-MHAD files),
.npy/.npz, and the shared gap rule."""

from __future__ import annotations

import csv
import io
import struct
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.readers import read_motion, read_motion_bytes
from mocap_retrieval.transforms.readers.c3d import _dec_to_float, decode_c3d
from mocap_retrieval.transforms.readers.gaps import fill_gaps

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MOCAP = SHARED / "data" / "mocap"
C3D_FILES = sorted((MOCAP / "c3d").glob("*.c3d")) if MOCAP.is_dir() else []
TRC_FILES = sorted((MOCAP / "utd_mhad").glob("*.trc")) if MOCAP.is_dir() else []


def need_shared():
    if not MOCAP.is_dir():
        pytest.skip(f"shared data not found at {MOCAP} (../shared beside the repository)")


# --------------------------------------------------------------------------- a C3D writer
# Written for the tests from the format spec, independently of the reader's code paths.


def _ieee_to_dec_bytes(values: np.ndarray) -> bytes:
    """float32 values -> VAX F bytes: value*4 as IEEE bits, 16-bit halves swapped."""
    u = (np.asarray(values, np.float32) * np.float32(4)).view(np.uint32)
    words = np.stack([(u >> 16).astype("<u2"), (u & 0xFFFF).astype("<u2")], axis=-1)
    return words.astype("<u2").tobytes()


def write_c3d(
    points_mm: np.ndarray,
    *,
    rate: float = 120.0,
    labels: list[str] | None = None,
    invalid: np.ndarray | None = None,
    fmt: str = "float",
    proc: str = "intel",
    scale: float = 0.1,
    analog_per_frame: int = 0,
    units: str | None = "mm",
    trial_overflow: bool = False,
    y_screen: str | None = None,
    labels_per_param: int = 255,
) -> bytes:
    """A C3D file: points [F, P, 3] in file units; `invalid` [F, P] bool -> residual -1."""
    pts = np.asarray(points_mm, np.float64)
    frames, npts = pts.shape[:2]
    labels = labels if labels is not None else [f"M{i:02d}" for i in range(npts)]
    invalid = np.zeros((frames, npts), bool) if invalid is None else invalid
    end = ">" if proc == "mips" else "<"
    proc_code = {"intel": 84, "dec": 85, "mips": 86}[proc]
    is_float = fmt == "float"
    stored_scale = -abs(scale) if is_float else abs(scale)

    def f32(v) -> bytes:
        if proc == "dec":
            return _ieee_to_dec_bytes(np.array([v], np.float32))
        return struct.pack(end + "f", v)

    def i16(v) -> bytes:
        return struct.pack(end + "h", v)

    def param(gid, pname, ptype, dims, payload, last=False):
        nb = pname.encode()
        rest = struct.pack("bB", ptype, len(dims)) + bytes(dims) + payload + b"\x00"
        off = 0 if last else 2 + len(rest)
        return struct.pack("bb", len(nb), gid) + nb + i16(off) + rest

    def group(gid, gname):
        nb = gname.encode()
        return struct.pack("bb", len(nb), -gid) + nb + i16(3) + b"\x00"

    def chars(strings, width=None):
        width = width or max(1, max(len(s) for s in strings))
        return [width, len(strings)], b"".join(s.ljust(width).encode() for s in strings)

    recs = [group(1, "POINT"), group(2, "TRIAL"), group(3, "ANALOG")]
    recs.append(param(1, "USED", 2, [], i16(npts)))
    recs.append(param(1, "SCALE", 4, [], f32(stored_scale)))
    recs.append(param(1, "RATE", 4, [], f32(rate)))
    recs.append(param(1, "FRAMES", 2, [], i16(-1 if trial_overflow else frames)))
    if units is not None:
        recs.append(param(1, "UNITS", -1, [len(units)], units.encode()))
    if y_screen is not None:
        recs.append(param(1, "Y_SCREEN", -1, [len(y_screen)], y_screen.encode()))
    for k in range(0, max(len(labels), 1), labels_per_param):
        chunk = labels[k : k + labels_per_param]
        if not chunk:
            break
        dims, payload = chars(chunk, 8)
        recs.append(param(1, "LABELS" if k == 0 else f"LABELS{k // labels_per_param + 1}", -1, dims, payload))
    # One analog channel sampled `analog_per_frame` times per 3D frame.
    recs.append(param(3, "USED", 2, [], i16(1 if analog_per_frame else 0)))
    recs.append(param(3, "RATE", 4, [], f32(rate * max(analog_per_frame, 1))))
    if analog_per_frame:
        recs.append(param(3, "GEN_SCALE", 4, [], f32(1.0)))
        recs.append(param(3, "SCALE", 4, [1], f32(1.0)))
        recs.append(param(3, "OFFSET", 2, [1], i16(0)))
        recs.append(param(3, "LABELS", -1, [4, 1], b"A001"))
        recs.append(param(3, "UNITS", -1, [1, 1], b"V"))
    start, stop = 1, frames
    recs.append(param(2, "ACTUAL_START_FIELD", 2, [2], i16(start & 0xFFFF) + i16(start >> 16)))
    recs.append(param(2, "ACTUAL_END_FIELD", 2, [2], struct.pack(end + "HH", stop & 0xFFFF, stop >> 16), last=True))
    pbody = b"".join(recs)
    nblocks = (4 + len(pbody) + 511) // 512
    psec = (bytes([1, 0x50, nblocks, proc_code]) + pbody).ljust(nblocks * 512, b"\x00")
    data_block = 2 + nblocks

    hdr = bytearray(512)
    hdr[0], hdr[1] = 2, 0x50
    last = 65535 if trial_overflow else frames
    hdr[2:12] = struct.pack(end + "HHHHH", npts, analog_per_frame, 1, last, 0)
    hdr[12:16] = f32(stored_scale)
    hdr[16:20] = struct.pack(end + "HH", data_block, analog_per_frame)
    hdr[20:24] = f32(rate)

    rng = np.random.default_rng(0)
    if is_float:
        words = np.concatenate([pts, np.where(invalid, -1.0, 0.25)[..., None]], axis=2).reshape(frames, -1)
        analog = rng.normal(size=(frames, analog_per_frame)) * 1000
        frame = np.concatenate([words, analog], axis=1).astype(np.float32)
        body = _ieee_to_dec_bytes(frame) if proc == "dec" else frame.astype(end + "f4").tobytes()
    else:
        q = np.round(pts / abs(scale))
        words = np.concatenate([q, np.where(invalid, -1, 3)[..., None]], axis=2).reshape(frames, -1)
        analog = rng.integers(-2000, 2000, size=(frames, analog_per_frame))
        body = np.concatenate([words, analog], axis=1).astype(end + "i2").tobytes()
    return bytes(hdr) + psec + body


def _random_markers(frames=240, npts=7, seed=1):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1500, 1500, size=(1, npts, 3))
    t = np.linspace(0, 4 * np.pi, frames)[:, None, None]
    return base + 300 * np.sin(t + rng.uniform(0, 6, size=(1, npts, 3)))


# --------------------------------------------------------------------------- C3D, real files


@pytest.fixture(scope="module")
def real_c3d():
    need_shared()
    ezc3d = pytest.importorskip("ezc3d")
    out = []
    for f in C3D_FILES:
        e = ezc3d.c3d(str(f))
        ref = e["data"]["points"][:3].transpose(2, 1, 0).astype(np.float64)
        units = e["parameters"]["POINT"]["UNITS"]["value"][0].strip().lower()
        ref = ref * {"mm": 0.001, "cm": 0.01, "m": 1.0}[units]
        labels = [s.strip() for s in e["parameters"]["POINT"]["LABELS"]["value"]]
        out.append((f, f.read_bytes(), ref, labels, float(e["parameters"]["POINT"]["RATE"]["value"][0])))
    return out


def test_real_c3d_matches_ezc3d(real_c3d):
    assert len(real_c3d) == 5, "expected the 5 shared C3D files"
    for f, data, ref, labels, rate in real_c3d:
        c = decode_c3d(data, f.name)
        assert c.positions.shape == ref.shape, f.name
        assert np.array_equal(np.isnan(c.positions), np.isnan(ref)), f.name
        err = np.nanmax(np.abs(c.positions - ref))
        assert err < 1e-4, (f.name, err)
        assert c.labels == labels[: len(c.labels)]
        assert c.fps == rate == 120.0
        assert c.processor == "intel" and c.is_float


def test_real_c3d_matches_c3d_library():
    need_shared()
    c3d = pytest.importorskip("c3d")
    for f in C3D_FILES:
        with open(f, "rb") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = c3d.Reader(fh)
            frames = np.stack([p for _, p, _ in reader.read_frames()])
        ref = frames[:, :, :3] * 0.001
        ref[frames[:, :, 3] < 0] = np.nan
        ours = decode_c3d(f.read_bytes(), f.name).positions
        assert np.array_equal(np.isnan(ours), np.isnan(ref))
        assert np.nanmax(np.abs(ours - ref)) < 1e-4, f.name


def test_real_c3d_motion_and_speed():
    need_shared()
    for f in C3D_FILES:
        m = read_motion(f)
        assert m.format == "c3d" and m.root is None and m.parents is None
        assert m.up_axis == "z" and m.unit_scale == 0.001 and m.fps == 120.0
        assert np.isfinite(m.positions).all() and m.positions.dtype == np.float32
        assert m.joint_count in (41, 44)
        # Z is up: markers sit on average 0.6-1.2 m above the floor.
        assert 0.5 < float(np.mean(m.positions[..., 2])) < 1.3, f.name
    biggest = max(C3D_FILES, key=lambda p: p.stat().st_size)
    data = biggest.read_bytes()
    best = min(_timed(lambda: decode_c3d(data, biggest.name)) for _ in range(3))
    assert best < 0.25, f"{biggest.name} ({len(data) / 1e6:.1f} MB) decoded in {best * 1e3:.0f} ms"


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


# --------------------------------------------------------------------------- C3D, synthetic


@pytest.mark.parametrize("proc", ["intel", "dec", "mips"])
@pytest.mark.parametrize("fmt", ["float", "int"])
def test_synthetic_c3d_formats_against_c3d_library(tmp_path, proc, fmt):
    c3d = pytest.importorskip("c3d")
    pts = _random_markers()
    invalid = np.zeros(pts.shape[:2], bool)
    invalid[10:14, 2] = True
    invalid[100:103, 5] = True
    data = write_c3d(pts, invalid=invalid, fmt=fmt, proc=proc, analog_per_frame=6, scale=0.1)
    c = decode_c3d(data, "syn.c3d")
    assert c.processor == proc and c.is_float == (fmt == "float")
    expected = (np.round(pts / 0.1) * 0.1 if fmt == "int" else pts.astype(np.float32)) * 0.001
    expected[invalid] = np.nan
    assert np.array_equal(np.isnan(c.positions).any(-1), invalid)
    assert np.nanmax(np.abs(c.positions - expected)) < 1e-6
    # Peer: the `c3d` package reads the same file identically.
    path = tmp_path / "syn.c3d"
    path.write_bytes(data)
    with open(path, "rb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        frames = np.stack([p for _, p, _ in c3d.Reader(fh).read_frames()])
    ref = frames[:, :, :3] * 0.001
    ref[frames[:, :, 3] < 0] = np.nan
    assert np.array_equal(np.isnan(ref), np.isnan(c.positions))
    assert np.nanmax(np.abs(ref - c.positions)) < 1e-4


def test_synthetic_c3d_against_ezc3d_nan_pattern(tmp_path):
    ezc3d = pytest.importorskip("ezc3d")
    pts = _random_markers(frames=120, npts=5)
    invalid = np.zeros(pts.shape[:2], bool)
    invalid[5:9, 1] = invalid[50, 3] = invalid[:, 4] = True
    for fmt in ("float", "int"):
        data = write_c3d(pts, invalid=invalid, fmt=fmt, analog_per_frame=3)
        path = tmp_path / f"{fmt}.c3d"
        path.write_bytes(data)
        e = ezc3d.c3d(str(path))
        ref = e["data"]["points"][:3].transpose(2, 1, 0) * 0.001
        ours = decode_c3d(data, path.name).positions
        assert np.array_equal(np.isnan(ours), np.isnan(ref)), fmt
        assert np.nanmax(np.abs(ours - ref)) < 1e-4


def test_dec_float_known_bit_patterns():
    # VAX F: 1.0 is stored as bytes 80 40 00 00; -2.5 as 20 C1 00 00; 0 as zeros.
    raw = bytes([0x80, 0x40, 0, 0, 0x20, 0xC1, 0, 0, 0, 0, 0, 0])
    got = _dec_to_float(np.frombuffer(raw, "<u2").reshape(-1, 2))
    assert got.tolist() == [1.0, -2.5, 0.0]


def test_c3d_frames_beyond_65535_use_trial_fields():
    frames = 70_000
    pts = np.zeros((frames, 1, 3))
    pts[:, 0, 0] = np.arange(frames) % 1000
    data = write_c3d(pts, trial_overflow=True, fmt="int", scale=1.0)
    c = decode_c3d(data, "long.c3d")
    assert c.positions.shape == (frames, 1, 3)
    assert c.positions[-1, 0, 0] == pytest.approx(((frames - 1) % 1000) * 0.001)


def test_c3d_units_labels_and_axes():
    pts = _random_markers(frames=30, npts=300)
    labels = [f"L{i}" for i in range(299)] + ["L0"]  # LABELS + LABELS2, with a duplicate
    c = decode_c3d(write_c3d(pts, units="m", labels=labels, y_screen="+Y"), "u.c3d")
    assert c.unit_scale == 1.0 and c.up_axis == "y"
    assert c.labels[254:257] == ["L254", "L255", "L256"] and c.labels[-1] == "L0#2"
    assert np.allclose(c.positions, pts.astype(np.float32), atol=1e-3)
    c = decode_c3d(write_c3d(pts[:, :3], units="cm"), "u.c3d")
    assert c.unit_scale == 0.01
    c = decode_c3d(write_c3d(pts[:, :3], units=None), "u.c3d")
    assert c.unit_scale == 0.001 and any("missing" in n for n in c.notes)


def test_c3d_invalid_samples_are_filled_and_reported():
    pts = _random_markers(frames=240, npts=6)
    invalid = np.zeros(pts.shape[:2], bool)
    invalid[20:25, 0] = True  # short interior gap
    invalid[:200, 5] = True  # mostly missing -> dropped
    m = read_motion_bytes(write_c3d(pts, invalid=invalid), "gappy.c3d")
    assert m.joint_count == 5 and "M05" not in m.joint_names
    assert np.isfinite(m.positions).all()
    assert any("dropped 1 of 6" in n for n in m.notes)
    assert any("interpolated 1 short gaps" in n for n in m.notes)
    kept = read_motion_bytes(write_c3d(pts, invalid=invalid), "gappy.c3d", marker_gaps="keep")
    assert np.isnan(kept.positions).any() and kept.joint_count == 6


# --------------------------------------------------------------------------- TRC


def naive_trc(path: Path):
    """Independent parse with the csv module: (positions in file units, names, rate, units)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh, delimiter="\t"))
    header = dict(zip(rows[1], rows[2]))
    n = int(header["NumMarkers"])
    names = [c for c in rows[3][2:] if c]
    data = []
    for r in rows[5:]:
        if not r or not any(c.strip() for c in r):
            continue
        vals = [float(c) if c.strip() else float("nan") for c in r[2 : 2 + 3 * n]]
        vals += [float("nan")] * (3 * n - len(vals))
        data.append(vals)
    return np.array(data).reshape(len(data), n, 3), names, float(header["DataRate"]), header["Units"]


def test_trc_matches_naive_parser_on_utd():
    need_shared()
    assert len(TRC_FILES) >= 20
    worst = 0.0
    for f in TRC_FILES:  # all 431 (about a second)
        ref, names, rate, units = naive_trc(f)
        assert units == "m"
        m = read_motion(f)
        assert m.format == "trc" and m.root is None and m.up_axis == "y"
        assert list(m.joint_names) == names and m.fps == rate
        assert m.positions.shape == ref.shape
        worst = max(worst, float(np.max(np.abs(m.positions - ref))))
    assert worst < 1e-6


def test_trc_blanks_units_and_rows():
    names = ["A", "B", "C"]
    frames = 60
    rng = np.random.default_rng(3)
    vals = rng.uniform(-1000, 1000, size=(frames, 3, 3))
    lines = [
        "PathFileType\t4\t(X/Y/Z)\tsyn.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"60.00\t60.00\t{frames}\t3\tmm\t60.00\t1\t{frames}",
        "Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t",
        "\t\t" + "\t".join(f"{a}{i + 1}" for i in range(3) for a in "XYZ"),
        "",
    ]
    for i in range(frames):
        cells = [f"{v:.6f}" for v in vals[i].reshape(-1)]
        if 10 <= i < 13:
            cells[3:6] = ["", "", ""]  # B missing for 3 frames
        row = "\t".join([str(i + 1), f"{i / 60:.5f}"] + cells)
        if i == 40:
            row = "\t".join([str(i + 1), f"{i / 60:.5f}"] + cells[:6])  # C left out entirely
        lines.append(row)
    text = "\r\n".join(lines) + "\r\n"
    m = read_motion_bytes(text.encode(), "syn.trc")
    assert m.joint_names == ("A", "B", "C") and m.fps == 60.0 and m.unit_scale == 0.001
    assert np.isfinite(m.positions).all()
    expected_b = (vals[9, 1] + (vals[13, 1] - vals[9, 1]) * np.array([1, 2, 3])[:, None] / 4) * 0.001
    assert np.allclose(m.positions[10:13, 1], expected_b, atol=1e-6)
    assert any("interpolated 2 short gaps" in n for n in m.notes)
    keep = read_motion_bytes(text.encode(), "syn.trc", marker_gaps="keep")
    assert np.isnan(keep.positions[10:13, 1]).all() and np.isnan(keep.positions[40, 2]).all()
    assert np.allclose(keep.positions[0], vals[0] * 0.001, atol=1e-6)
    # Fewer rows than NumFrames: truncated.
    with pytest.raises(MotionError) as ei:
        read_motion_bytes("\r\n".join(lines[:-5]).encode(), "short.trc")
    assert ei.value.kind == "truncated"


# --------------------------------------------------------------------------- arrays


def _npy(arr) -> bytes:
    b = io.BytesIO()
    np.save(b, arr, allow_pickle=False)
    return b.getvalue()


def _npz(**arrays) -> bytes:
    b = io.BytesIO()
    np.savez_compressed(b, **arrays)
    return b.getvalue()


def test_npy_and_npz():
    rng = np.random.default_rng(5)
    pos = rng.normal(size=(50, 4, 3))
    m = read_motion_bytes(_npy(pos), "clip.npy")
    assert m.format == "npy" and m.fps == 30.0 and m.unit_scale == 1.0 and m.up_axis == "y"
    assert np.allclose(m.positions, pos, atol=1e-6) and m.joint_names == ("p0", "p1", "p2", "p3")
    assert any("30 assumed" in n for n in m.notes)
    m = read_motion_bytes(_npy(pos.astype(">f8") * 1000), "clip.npy", array_units="mm", array_fps=120)
    assert m.fps == 120 and np.allclose(m.positions, pos, atol=1e-5)
    m = read_motion_bytes(_npy((pos * 100).astype(np.int32)), "clip.npy")
    assert m.positions.dtype == np.float32
    names = np.array(["a", "b", "c", "d"])
    m = read_motion_bytes(_npz(positions=pos * 100, fps=np.float64(60), joint_names=names, units="cm", up_axis="z"), "c.npz")
    assert m.format == "npz" and m.fps == 60 and m.joint_names == ("a", "b", "c", "d") and m.up_axis == "z"
    assert np.allclose(m.positions, pos, atol=1e-5) and m.notes == ()
    # NaN = missing -> the shared gap rule.
    gappy = pos.copy()
    gappy[5:8, 1] = np.nan
    m = read_motion_bytes(_npy(gappy), "g.npy", array_fps=30)
    assert np.isfinite(m.positions).all() and any("interpolated 1" in n for n in m.notes)


@pytest.mark.parametrize(
    "payload, kind",
    [
        (_npy(np.zeros((10, 4, 2))), "parse_error"),
        (_npy(np.zeros((10, 12))), "parse_error"),
        (_npy(np.array([["x"] * 3] * 4)), "parse_error"),
        (_npy(np.zeros((10, 4, 3), complex)), "parse_error"),
        (_npy(np.full((10, 4, 3), np.inf)), "parse_error"),
        (_npy(np.zeros((0, 4, 3))), "empty"),
        (_npz(fps=np.float64(30)), "parse_error"),
        (_npz(positions=np.zeros((5, 2, 3)), fps=np.float64(-1)), "parse_error"),
        (_npz(positions=np.zeros((5, 2, 3)), units="furlong"), "parse_error"),
    ],
)
def test_array_errors(payload, kind):
    name = "x.npz" if payload[:2] == b"PK" else "x.npy"
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(payload, name)
    assert ei.value.kind == kind


def test_npy_object_array_needs_pickle_and_is_refused():
    b = io.BytesIO()
    np.save(b, np.array([[[1, 2, 3]]], dtype=object), allow_pickle=True)
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(b.getvalue(), "obj.npy")
    assert ei.value.kind == "parse_error"


# --------------------------------------------------------------------------- gaps


def test_gap_rule():
    frames, fps = 100, 20.0
    t = np.arange(frames, dtype=np.float32)
    pos = np.stack([np.stack([t, 2 * t, -t], -1)] * 4, axis=1).astype(np.float32)
    pos[10:13, 0] = np.nan  # short gap (<= 0.25 s = 5 frames)
    pos[30:50, 1] = np.nan  # long gap (1 s), bridged linearly
    pos[:4, 2] = np.nan  # leading gap, held
    pos[-2:, 2] = np.nan  # trailing gap, held
    pos[:60, 3] = np.nan  # >50% missing, dropped
    out, names, notes = fill_gaps(pos, fps, ["a", "b", "c", "d"])
    assert names == ("a", "b", "c")
    assert np.allclose(out[:, 0], np.stack([t, 2 * t, -t], -1))  # exact for linear motion
    assert np.allclose(out[:, 1], np.stack([t, 2 * t, -t], -1))
    assert np.allclose(out[:4, 2, 0], 4.0) and np.allclose(out[-2:, 2, 0], 97.0)
    assert notes == [
        "dropped 1 of 4 markers missing >50% of frames: d",
        "interpolated 1 short gaps (<= 0.25 s)",
        "bridged 1 long gaps linearly, longest 1.00 s",
        "held 2 leading/trailing gaps at the nearest sample, longest 0.20 s",
    ]
    clean, _, none = fill_gaps(np.ones((5, 2, 3)), 30, ["x", "y"])
    assert none == [] and np.isfinite(clean).all()
    with pytest.raises(MotionError) as ei:
        fill_gaps(np.full((5, 2, 3), np.nan), 30, ["x", "y"])
    assert ei.value.kind == "empty"


def test_trc_empty_cell_check_agrees_with_the_regex():
    """The quick check that skips the blank-cell regex says yes exactly where it matches."""
    import itertools

    from mocap_retrieval.transforms.readers.trc import _EMPTY_CELL, _has_empty_cell

    alphabet = ("\t", "\n", "1", "-2.5")
    texts = ["".join(t) for n in range(0, 6) for t in itertools.product(alphabet, repeat=n)]
    for text in texts:
        assert _has_empty_cell(text) == bool(_EMPTY_CELL.search(text)), repr(text)
    for f in TRC_FILES[:20]:
        body = f.read_text(encoding="utf-8", errors="replace")
        assert _has_empty_cell(body) == bool(_EMPTY_CELL.search(body))
