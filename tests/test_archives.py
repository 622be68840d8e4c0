"""Archives read in place: the real Bandai zips, and synthetic zip / tar / tar.gz files with
nested folders, siblings, unsafe members and compression bombs (all built in memory or in
tmp dirs; nothing large is written to disk)."""

from __future__ import annotations

import csv
import io
import struct
import tarfile
import time
import zipfile
import zlib
from pathlib import Path

import pytest

from mocap_retrieval.transforms.motion import Limits, MotionError
from mocap_retrieval.transforms.readers import archives, read_motion

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MOCAP = SHARED / "data" / "mocap"

BVH = b"HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n End Site\n {\n  OFFSET 0 1 0\n }\n}\nMOTION\nFrames: 2\nFrame Time: 0.033333\n0 0 0\n1 0 0\n"


def need_shared():
    if not MOCAP.is_dir():
        pytest.skip(f"shared data not found at {MOCAP} (../shared beside the repository)")


# --------------------------------------------------------------------------- builders


def make_zip(members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            z.writestr(zipfile.ZipInfo(name), data, compress_type=zipfile.ZIP_DEFLATED)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.create_system = 3
            info.external_attr = (0o120777 << 16)
            z.writestr(info, target)
    return b.getvalue()


def make_tar(members: dict[str, bytes], *, gz: bool = False, special: list[tarfile.TarInfo] = ()) -> bytes:
    b = io.BytesIO()
    with tarfile.open(fileobj=b, mode="w:gz" if gz else "w") as t:
        for name, data in members.items():
            if name.endswith("/"):
                ti = tarfile.TarInfo(name.rstrip("/"))
                ti.type = tarfile.DIRTYPE
                t.addfile(ti)
                continue
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            t.addfile(ti, io.BytesIO(data))
        for ti in special:
            t.addfile(ti)
    return b.getvalue()


def link(name: str, target: str, kind=tarfile.SYMTYPE) -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.type = kind
    ti.linkname = target
    return ti


def raw_zip(name: str, raw_deflate: bytes, crc: int, usize: int) -> bytes:
    """A one-member zip from a raw deflate stream, with whatever sizes we declare."""
    nb = name.encode()
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(raw_deflate), usize, len(nb), 0) + nb
    central = struct.pack(
        "<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(raw_deflate), usize, len(nb), 0, 0, 0, 0, 0, 0
    ) + nb
    body = local + raw_deflate
    eocd = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(body), 0)
    return body + central + eocd


def zeros_deflate(gib_chunks: int = 64) -> tuple[bytes, int, int]:
    """Raw deflate of 64 x 16 MiB = 1 GiB of zeros (~1 MB), built by repeating one full-flushed
    segment: (stream, crc32, size). Nothing of that size is ever held in memory."""
    chunk = bytes(1 << 24)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    seg = c.compress(chunk) + c.flush(zlib.Z_FULL_FLUSH)
    tail = zlib.compressobj(9, zlib.DEFLATED, -15).flush()
    crc = 0
    for _ in range(gib_chunks):
        crc = zlib.crc32(chunk, crc)
    return seg * gib_chunks + tail, crc, gib_chunks * len(chunk)


@pytest.fixture(scope="module")
def zip_bomb() -> bytes:
    stream, crc, size = zeros_deflate()
    assert size == 2**30 and len(stream) < 2_000_000
    return stream, crc, size


def entries(data: bytes, name="a.zip", limits=None):
    return list(archives.iter_members(data, name, limits or Limits()))


def kinds(result) -> dict[str, str]:
    return {n: (r.kind if isinstance(r, MotionError) else "ok") for n, r in result}


# --------------------------------------------------------------------------- real archives


def test_real_bandai_zips():
    need_shared()
    with open(MOCAP / "manifest.csv", newline="") as fh:
        rows = [r["path"] for r in csv.DictReader(fh) if r["path"].split("/")[0] in ("bandai1.zip", "bandai2.zip")]
    assert len(rows) == 241
    seen = []
    for zname in ("bandai1.zip", "bandai2.zip"):
        path = MOCAP / zname
        result = entries(path.read_bytes(), f"{zname}")
        assert all(not isinstance(r, MotionError) for _, r in result), kinds(result)
        seen += [n for n, _ in result]
        listed = archives.list_members(path.read_bytes(), zname)
        assert [m.source for m in listed] == [n for n, _ in result] and all(m.error is None for m in listed)
    assert sorted(seen) == sorted(rows)
    # Path form, as the manifest and `read_motion` use it.
    member_path = str(MOCAP / rows[0])
    assert archives.split_archive_path(member_path) == (str(MOCAP / "bandai1.zip"), rows[0].split("/", 1)[1])
    data, opener = archives.read_member(str(MOCAP / "bandai1.zip"), rows[0].split("/", 1)[1])
    assert data.startswith(b"HIERARCHY")
    assert rows[1].split("/", 1)[1] in opener.list() and opener(rows[1].split("/", 1)[1]).startswith(b"HIERARCHY")


def test_real_bandai_member_through_read_motion():
    need_shared()
    pytest.importorskip("mocap_retrieval.transforms.readers.bvh", reason="BVH reader not written yet")
    m = read_motion(MOCAP / "bandai1.zip" / "dataset-1_bow_active_001.bvh")
    assert m.frame_count == 128 and m.source.endswith("bandai1.zip/dataset-1_bow_active_001.bvh")


# --------------------------------------------------------------------------- layout, siblings


LAYOUT = {
    "clips/": b"",
    "clips/walk/a.bvh": BVH,
    "clips/walk/b.amc": b":FULLY-SPECIFIED\n",
    "clips/walk/HDM_bd.asf": b"# asf",
    "clips/other.asf": b"# other folder",
    "README.md": b"hello",
    "inner.zip": make_zip({"x.bvh": BVH}),
    "notes.txt": b"not deepmimic",
}


@pytest.mark.parametrize("kind", ["zip", "tar", "tgz"])
def test_layout_and_siblings(tmp_path, kind):
    data = make_zip(LAYOUT) if kind == "zip" else make_tar(LAYOUT, gz=kind == "tgz")
    name = f"arch.{ 'tar.gz' if kind == 'tgz' else kind}"
    result = entries(data, name)
    assert kinds(result) == {
        f"{name}/clips/walk/a.bvh": "ok",
        f"{name}/clips/walk/b.amc": "ok",
        f"{name}/clips/walk/HDM_bd.asf": "not_a_clip",
        f"{name}/clips/other.asf": "not_a_clip",
        f"{name}/README.md": "not_a_clip",
        f"{name}/inner.zip": "unsupported_format",
        f"{name}/notes.txt": "ok",  # .txt is a clip name (DeepMimic); its reader decides
    }
    got = dict(result)
    amc_bytes, opener = got[f"{name}/clips/walk/b.amc"]
    assert amc_bytes == LAYOUT["clips/walk/b.amc"]
    assert opener("HDM_bd.asf") == b"# asf"
    assert opener("hdm_BD.ASF") == b"# asf"  # case-insensitive fallback
    assert opener.list() == ["HDM_bd.asf", "a.bvh", "b.amc"]
    for bad in ("other.asf", "../other.asf", "walk/HDM_bd.asf"):
        with pytest.raises(MotionError) as ei:
            opener(bad)
        assert ei.value.kind == "missing_sibling"
    # Same from a local archive file, by path.
    path = tmp_path / name
    path.write_bytes(data)
    member_path = f"{path}/clips/walk/b.amc"
    assert archives.split_archive_path(member_path) == (str(path), "clips/walk/b.amc")
    member, opener2 = archives.read_member(str(path), "clips/walk/b.amc")
    assert member == LAYOUT["clips/walk/b.amc"] and opener2("HDM_bd.asf") == b"# asf"
    for missing, kind_ in (("clips/walk/zzz.bvh", "io_error"), ("README.md", "not_a_clip"), ("../x.bvh", "unsafe_archive")):
        with pytest.raises(MotionError) as ei:
            archives.read_member(str(path), missing)
        assert ei.value.kind == kind_
    # In-memory single-member API, as an index pipeline would use after list_members.
    infos = {m.member: m for m in archives.list_members(data, name)}
    assert infos["clips/walk/a.bvh"].error is None and infos["README.md"].error.kind == "not_a_clip"
    b, _ = archives.read_member_bytes(data, name, "clips/walk/a.bvh")
    assert b == BVH


def test_split_archive_path(tmp_path):
    z = tmp_path / "x" / "bandai1.zip"
    z.parent.mkdir()
    z.write_bytes(make_zip({"a.bvh": BVH}))
    assert archives.split_archive_path(f"{z}/a.bvh") == (str(z), "a.bvh")
    assert archives.split_archive_path(f"{z}/deep/er/a.bvh") == (str(z), "deep/er/a.bvh")
    assert archives.split_archive_path(str(z)) is None
    assert archives.split_archive_path(f"{z}/") is None
    assert archives.split_archive_path(f"{tmp_path}/nope.zip/a.bvh") is None
    (tmp_path / "plain.bvh").write_bytes(BVH)
    assert archives.split_archive_path(tmp_path / "plain.bvh") is None
    (tmp_path / "dir.zip").mkdir()  # a folder named like an archive is not one
    assert archives.split_archive_path(f"{tmp_path}/dir.zip/a.bvh") is None


# --------------------------------------------------------------------------- unsafe members

UNSAFE = ["../evil.bvh", "/etc/x.bvh", "C:/x.bvh", "a/../../b.bvh", "..\\win.bvh"]


def test_unsafe_names_zip_and_tar():
    for data, name in ((make_zip({n: BVH for n in UNSAFE} | {"ok.bvh": BVH}), "u.zip"),
                       (make_tar({n: BVH for n in UNSAFE} | {"ok.bvh": BVH}), "u.tar"),
                       (make_tar({n: BVH for n in UNSAFE} | {"ok.bvh": BVH}, gz=True), "u.tgz")):
        k = kinds(entries(data, name))
        assert k.pop(f"{name}/ok.bvh") == "ok"
        assert len(k) == len(UNSAFE) and set(k.values()) == {"unsafe_archive"}, (name, k)


def test_tar_links_and_devices():
    dev = tarfile.TarInfo("dev.bvh")
    dev.type = tarfile.CHRTYPE
    fifo = tarfile.TarInfo("fifo.bvh")
    fifo.type = tarfile.FIFOTYPE
    data = make_tar(
        {"real.bvh": BVH},
        special=[link("sym.bvh", "/etc/passwd"), link("hard.bvh", "real.bvh", tarfile.LNKTYPE), dev, fifo],
    )
    assert kinds(entries(data, "l.tar")) == {
        "l.tar/real.bvh": "ok",
        "l.tar/sym.bvh": "unsafe_archive",
        "l.tar/hard.bvh": "unsafe_archive",
        "l.tar/dev.bvh": "unsafe_archive",
        "l.tar/fifo.bvh": "unsafe_archive",
    }


def test_zip_symlink_member():
    k = kinds(entries(make_zip({"a.bvh": BVH}, symlinks={"link.bvh": "/etc/passwd"})))
    assert k == {"a.zip/a.bvh": "ok", "a.zip/link.bvh": "unsafe_archive"}


# --------------------------------------------------------------------------- bombs and limits


def test_zip_bomb_declared_ratio(zip_bomb):
    stream, crc, size = zip_bomb
    data = raw_zip("bomb.bvh", stream, crc, size)
    t = time.process_time()
    result = entries(data, "bomb.zip", Limits(max_file_bytes=2**31))
    assert kinds(result) == {"bomb.zip/bomb.bvh": "unsafe_archive"}
    # With the default limits it is also too big by declaration.
    assert kinds(entries(data, "bomb.zip")) == {"bomb.zip/bomb.bvh": "limit_exceeded"}
    assert time.process_time() - t < 3.0  # caught early (CPU s: load does not change it)


def test_zip_bomb_lying_size_is_caught(zip_bomb):
    stream, crc, _ = zip_bomb
    data = raw_zip("bomb.bvh", stream, crc, 1000)  # declares 1000 bytes, inflates to 1 GiB
    t = time.process_time()
    result = entries(data, "liar.zip")
    err = dict(result)["liar.zip/bomb.bvh"]
    assert isinstance(err, MotionError) and err.kind in ("parse_error", "unsafe_archive")
    assert time.process_time() - t < 3.0  # caught early (CPU s: load does not change it)


def test_zip_bomb_cap_enforced_while_inflating(zip_bomb):
    """If a zip library did not stop at the declared size, our own chunked read still stops."""
    stream, crc, size = zip_bomb
    lim = Limits(max_file_bytes=4 * 2**20, max_compression_ratio=1e9)
    arch = archives._open_bytes(raw_zip("bomb.bvh", stream, crc, size), "b.zip", lim)
    entry = arch.entries()[0]
    entry.size = 100  # the declared size lies; zipfile still inflates to its own (1 GiB) size
    t = time.process_time()
    with pytest.raises(MotionError) as ei:
        arch.read(entry, archives._Budget(lim.max_decompressed_bytes))
    assert ei.value.kind == "limit_exceeded" and "inflates past" in ei.value.message
    lim2 = Limits(max_file_bytes=2**31, max_compression_ratio=10)
    arch = archives._open_bytes(raw_zip("bomb.bvh", stream, crc, size), "b.zip", lim2)
    entry = arch.entries()[0]
    entry.size = 100  # below the declared-ratio floor, so only the inflating check can catch it
    with pytest.raises(MotionError) as ei:
        arch.read(entry)
    assert ei.value.kind == "unsafe_archive"
    assert time.process_time() - t < 3.0  # caught early (CPU s: load does not change it)


def test_tgz_bomb_stream_cap():
    # A tar.gz whose first member is 96 MiB of zeros, then a clip: the gzip stream cap
    # (64 MiB floor here, since the archive is small) stops it; nothing hangs.
    b = io.BytesIO()
    with tarfile.open(fileobj=b, mode="w:gz", compresslevel=1) as t:
        ti = tarfile.TarInfo("big.bvh")
        ti.size = 96 * 2**20

        class Zeros(io.RawIOBase):
            left = ti.size

            def readable(self):
                return True

            def readinto(self, buf):
                n = min(len(buf), self.left)
                buf[:n] = bytes(n)
                self.left -= n
                return n

        t.addfile(ti, io.BufferedReader(Zeros()))
        after = tarfile.TarInfo("after.bvh")
        after.size = len(BVH)
        t.addfile(after, io.BytesIO(BVH))
    data = b.getvalue()
    assert len(data) < 1_000_000
    t0 = time.process_time()
    k = kinds(entries(data, "bomb.tgz"))
    assert k["bomb.tgz/big.bvh"] in ("unsafe_archive", "limit_exceeded")
    assert "unsafe_archive" in k.values()
    assert time.process_time() - t0 < 2.0  # CPU s


def test_member_count_limit_and_total_budget():
    members = {f"m{i:03d}.bvh": BVH for i in range(30)}
    for data, name in ((make_zip(members), "n.zip"), (make_tar(members), "n.tar")):
        result = entries(data, name, Limits(max_archive_members=10))
        assert len(result) == 11
        assert all(not isinstance(r, MotionError) for _, r in result[:10])
        last_name, last = result[-1]
        assert last_name == name and last.kind == "limit_exceeded" and "20 members skipped" in last.message
        # Total decompressed bytes: room for 5 members.
        result = entries(data, name, Limits(max_decompressed_bytes=5 * len(BVH) + 10))
        k = [r.kind if isinstance(r, MotionError) else "ok" for _, r in result]
        assert k[:5] == ["ok"] * 5 and k[5] == "limit_exceeded"
        assert result[-1][0] == name and "24 members skipped" in result[-1][1].message
