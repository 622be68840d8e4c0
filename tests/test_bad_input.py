"""Bad input for the marker / array formats and archives: every case is a MotionError with a
sensible kind, raised fast (< 1 s), before any large allocation. (BVH / AMC specific cases
live with their readers' tests.)"""

from __future__ import annotations

import importlib.util
import io
import struct
import tarfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mocap_retrieval.transforms.motion import Limits, MotionError
from mocap_retrieval.transforms.readers import archives, read_motion_bytes

_HERE = Path(__file__).resolve().parent


def _sibling(module: str):
    spec = importlib.util.spec_from_file_location(f"_bad_input_{module}", _HERE / f"{module}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_markers = _sibling("test_readers_markers")
_arch = _sibling("test_archives")
write_c3d = _markers.write_c3d
BVH = _arch.BVH


@pytest.fixture(autouse=True)
def fast():
    # CPU time of this process: the bound is about work done, which a loaded machine does not change.
    t = time.process_time()
    yield
    assert time.process_time() - t < 1.0, "bad input must be rejected in under a CPU second"


def expect(kind: str | tuple[str, ...], data: bytes, name: str, **kw) -> MotionError:
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(data, name, **kw)
    kinds = (kind,) if isinstance(kind, str) else kind
    assert ei.value.kind in kinds, (name, ei.value.kind, ei.value.message)
    return ei.value


GARBAGE = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes()


def _good_c3d() -> bytes:
    pts = np.random.default_rng(0).uniform(-1000, 1000, size=(200, 10, 3))
    return write_c3d(pts, fmt="int", analog_per_frame=4)


def _good_trc() -> bytes:
    lines = [
        "PathFileType\t4\t(X/Y/Z)\tx.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits",
        "30\t30\t20\t2\tm",
        "Frame#\tTime\tA\t\t\tB\t\t",
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2",
        "",
    ] + [f"{i + 1}\t{i / 30:.4f}\t{i}\t1\t2\t3\t4\t{i}" for i in range(20)]
    return "\n".join(lines).encode()


def _npy(arr) -> bytes:
    b = io.BytesIO()
    np.save(b, arr)
    return b.getvalue()


def _npz(**arrays) -> bytes:
    b = io.BytesIO()
    np.savez(b, **arrays)
    return b.getvalue()


GOOD = {
    "c3d": _good_c3d(),
    "trc": _good_trc(),
    "npy": _npy(np.random.default_rng(1).normal(size=(20, 3, 3))),
    "npz": _npz(positions=np.random.default_rng(1).normal(size=(20, 3, 3))),
}


def test_good_inputs_read():
    for ext, data in GOOD.items():
        assert read_motion_bytes(data, f"ok.{ext}").frame_count == 20 or ext == "c3d"


# --------------------------------------------------------------------------- each format


@pytest.mark.parametrize("ext", ["c3d", "trc", "npy", "npz"])
def test_empty(ext):
    expect("empty", b"", f"x.{ext}")


@pytest.mark.parametrize("ext", ["c3d", "trc", "npy", "npz"])
def test_garbage(ext):
    expect("parse_error", GARBAGE, f"x.{ext}")


@pytest.mark.parametrize("ext", ["c3d", "trc", "npy", "npz"])
@pytest.mark.parametrize("keep", [0.02, 0.3, 0.9])
def test_truncated(ext, keep):
    data = GOOD[ext]
    cut = data[: max(1, int(len(data) * keep))]
    expect(("truncated", "parse_error", "empty"), cut, f"x.{ext}")


def test_truncated_kinds_are_specific():
    c3d = GOOD["c3d"]
    expect("truncated", c3d[:300], "x.c3d")  # inside the header
    expect("truncated", c3d[: len(c3d) - 100], "x.c3d")  # inside the data block
    expect("truncated", GOOD["npy"][:-50], "x.npy")
    expect("truncated", GOOD["trc"][:60], "x.trc")  # inside the header lines


def test_whitespace_and_text_as_binary_formats():
    expect("empty", b"  \n\n ", "x.trc")
    expect("parse_error", b"hello world, not a motion\n" * 40, "x.c3d")
    expect("parse_error", b"PK\x03\x04 broken", "x.npz")


# --------------------------------------------------------------------------- hostile C3D headers


def _patch(data: bytes, offset: int, fmt: str, *values) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, *values)
    return bytes(b)


def test_c3d_absurd_point_count():
    expect("limit_exceeded", _patch(GOOD["c3d"], 2, "<H", 65535), "x.c3d")


def test_c3d_absurd_frame_count():
    # Within Limits but more than the file holds -> truncated, still before allocating.
    expect("truncated", _patch(GOOD["c3d"], 8, "<H", 60000), "x.c3d")
    # Header last frame 65535 and a TRIAL end field of ~2^31: limit_exceeded from the counts alone.
    huge = write_c3d(np.zeros((5, 2, 3)), trial_overflow=True)
    b = bytearray(huge)
    i = b.find(b"ACTUAL_END_FIELD")
    struct.pack_into("<HH", b, i + len("ACTUAL_END_FIELD") + 2 + 3, 0xFFFF, 0x7FFF)  # ~2^31 frames
    expect("limit_exceeded", bytes(b), "x.c3d")


def test_c3d_pointers_out_of_range():
    expect("truncated", _patch(GOOD["c3d"], 0, "B", 250), "x.c3d")  # parameter block past EOF
    expect("parse_error", _patch(GOOD["c3d"], 0, "B", 0), "x.c3d")
    expect("truncated", _patch(GOOD["c3d"], 16, "<H", 60000), "x.c3d")  # data block past EOF


def test_c3d_absurd_analog_count():
    expect("truncated", _patch(GOOD["c3d"], 4, "<H", 65535), "x.c3d")


def test_c3d_parameter_record_past_end():
    data = GOOD["c3d"]
    b = bytearray(data[:1024 + 60])  # header + a bit of the parameter section only
    expect(("truncated", "parse_error"), bytes(b), "x.c3d")


# --------------------------------------------------------------------------- hostile arrays


def _npy_header(shape, dtype="<f4") -> bytes:
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (118 - len(header)) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def test_npy_declaring_a_billion_frames():
    expect("limit_exceeded", _npy_header((10**9, 20, 3)) + bytes(1024), "x.npy")
    expect("limit_exceeded", _npy_header((100, 10**6, 3)) + bytes(1024), "x.npy")
    # Within the frame/joint limits but more bytes than present -> truncated.
    expect("truncated", _npy_header((20_000, 100, 3)) + bytes(1024), "x.npy")
    expect("parse_error", _npy_header((10, 4, 3), "|O") + bytes(1024), "x.npy")


def test_npz_member_declaring_huge_array():
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w") as z:
        z.writestr("positions.npy", _npy_header((10**9, 20, 3)) + bytes(64))
    expect("limit_exceeded", b.getvalue(), "x.npz")


# --------------------------------------------------------------------------- hostile archives


def _first(data: bytes, name: str, limits=None) -> list[tuple[str, str]]:
    out = []
    for src, r in archives.iter_members(data, name, limits or Limits()):
        out.append((src, r.kind if isinstance(r, MotionError) else "ok"))
    return out


@pytest.mark.parametrize("name", ["x.zip", "x.tar", "x.tar.gz"])
def test_archive_empty_garbage_truncated(name):
    assert _first(b"", name) == [(name, "empty")]
    assert _first(GARBAGE, name)[0][1] == "parse_error"
    good = _arch.make_zip({"a.bvh": BVH}) if name.endswith("zip") else _arch.make_tar({"a.bvh": BVH * 40}, gz=name.endswith("gz"))
    # Cuts inside the member header and inside the member data (a plain tar is mostly padding).
    cuts = (100, 512 + 1000, 512 + 4000) if name.endswith(".tar") else [int(len(good) * k) for k in (0.1, 0.5, 0.9)]
    for cut in cuts:
        res = _first(good[:cut], name)
        assert res and all(k == "truncated" for _, k in res), (cut, res)


def test_zip_path_traversal():
    res = _first(_arch.make_zip({"../evil.bvh": BVH, "/etc/x.bvh": BVH}), "t.zip")
    assert res == [("t.zip/../evil.bvh", "unsafe_archive"), ("t.zip//etc/x.bvh", "unsafe_archive")]
    with pytest.raises(MotionError) as ei:
        archives.read_member_bytes(_arch.make_zip({"../evil.bvh": BVH}), "t.zip", "../evil.bvh")
    assert ei.value.kind == "unsafe_archive"


def test_zip_bomb():
    stream, crc, size = _arch.zeros_deflate(16)  # 256 MiB of zeros in ~250 KB
    res = _first(_arch.raw_zip("bomb.c3d", stream, crc, size), "bomb.zip", Limits(max_file_bytes=2**31))
    assert res == [("bomb.zip/bomb.c3d", "unsafe_archive")]


def test_tar_with_symlink():
    data = _arch.make_tar({}, special=[_arch.link("a.bvh", "/etc/passwd")])
    assert _first(data, "s.tar") == [("s.tar/a.bvh", "unsafe_archive")]
    data = _arch.make_tar({}, gz=True, special=[_arch.link("x/../../a.bvh", "b", tarfile.LNKTYPE)])
    assert _first(data, "s.tgz") == [("s.tgz/a.bvh", "unsafe_archive")] or _first(data, "s.tgz")[0][1] == "unsafe_archive"


def test_bz2_tarball_is_unsupported():
    b = io.BytesIO()
    with tarfile.open(fileobj=b, mode="w:bz2") as t:
        ti = tarfile.TarInfo("a.bvh")
        ti.size = len(BVH)
        t.addfile(ti, io.BytesIO(BVH))
    assert _first(b.getvalue(), "x.tar.bz2") == [("x.tar.bz2", "unsupported_format")]
