"""Hostile input (issue 8): native crashes, memory far beyond the file size, hangs on special
files, silent skips, unclear messages. Every case is small; the memory cases run in a child
process that reports its peak RSS (VmHWM) above its own baseline, under an RLIMIT_AS cap so a
regression cannot take the shared machine down."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from mocap_retrieval.transforms.motion import Limits, MotionError
from mocap_retrieval.transforms.readers import archives, read_motion, read_motion_bytes

REPO = Path(__file__).resolve().parents[1]
MiB = 2**20

# --------------------------------------------------------------------------- helpers


def run_measured(body: str, *, cap_bytes: int = 6 * 2**30, timeout: float = 60) -> dict:
    """Runs `body` (Python; may `print(json.dumps(...))` a dict as its last line) in a child
    process capped at `cap_bytes` of address space. `setup` code before the line `#--measure--`
    is excluded from the peak: the child reports peak_mb = VmHWM after - VmRSS before the body."""
    setup, _, measured = body.partition("#--measure--")
    code = textwrap.dedent(
        """
        import json, resource, sys
        resource.setrlimit(resource.RLIMIT_AS, ({cap}, {cap}))
        def _status(key):
            for line in open("/proc/self/status"):
                if line.startswith(key + ":"):
                    return int(line.split()[1]) * 1024
        """
    ).format(cap=cap_bytes) + textwrap.dedent(setup) + textwrap.dedent(
        """
        import gc; gc.collect()
        _base = _status("VmRSS")
        # the peak so far must not count: reset it (Linux >= 4.0)
        try:
            open("/proc/self/clear_refs", "w").write("5")
        except OSError:
            pass
        _hwm0 = _status("VmHWM")
        _out = {}
        """
    ) + textwrap.dedent(measured) + textwrap.dedent(
        """
        _out["peak_mb"] = (_status("VmHWM") - _base) / 2**20
        _out["reset"] = _hwm0 <= _base * 1.05 + 2**20
        print(json.dumps(_out))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert r.returncode == 0, f"child failed (rc {r.returncode}):\n{r.stderr[-3000:]}"
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["reset"], "could not reset VmHWM in the child (needs /proc/self/clear_refs)"
    return out


def bvh_text(joints: int, frames: int, *, offset: str = "0 1 0", frame_time: str = "0.0333333", values=None) -> bytes:
    """A chain of `joints` joints (root with 6 channels, the others 3), `frames` frames."""
    lines = ["HIERARCHY", "ROOT j0", "{", " OFFSET 0 0 0", " CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(1, joints):
        lines += [f"JOINT j{i}", "{", f" OFFSET {offset}", " CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", f" OFFSET {offset}", "}"] + ["}"] * joints
    channels = 6 + 3 * (joints - 1)
    lines += ["MOTION", f"Frames: {frames}", f"Frame Time: {frame_time}"]
    head = ("\n".join(lines) + "\n").encode()
    if values is None:
        rng = np.random.default_rng(0)
        vals = rng.uniform(-30, 30, size=(frames, channels))
        body = "\n".join(" ".join(f"{v:.4f}" for v in row) for row in vals)
        return head + body.encode() + b"\n"
    return head + values


# --------------------------------------------------------------------------- segfault: HOG


SMALL_FRAMES = [(64, 64), (90, 160), (96, 160), (40, 300), (300, 20), (1, 3000), (110, 64)]


def test_hog_detector_survives_small_frames():
    """OpenCV's detectMultiScale segfaults (rc 139) on frames much smaller than its 64x128
    window (64x64, 160x90). One child process runs every shape and prints each as it goes."""
    code = textwrap.dedent(
        f"""
        import numpy as np
        from mocap_retrieval.transforms.video.detect import HogPersonDetector
        d = HogPersonDetector()
        for shape in {SMALL_FRAMES!r}:
            print(shape, flush=True)
            img = np.random.default_rng(0).integers(0, 255, tuple(shape) + (3,), dtype=np.uint8)
            d.detect_all(img)
            d.detect_all(img[..., 0])
        print("done")
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=REPO)
    last = (r.stdout.strip().splitlines() or ["?"])[-1]
    assert r.returncode == 0 and last == "done", f"detector crashed on a {last} frame (rc {r.returncode}): {r.stderr[-500:]}"


def test_hog_small_frame_is_upscaled_not_skipped():
    from mocap_retrieval.transforms.video.detect import MIN_HEIGHT, WIN_HEIGHT, HogPersonDetector

    d = HogPersonDetector()
    s = d.scale_for((64, 64))
    assert 64 * s >= MIN_HEIGHT > WIN_HEIGHT
    assert d.scale_for((120, 160)) == 1.0  # frames that hold a window are treated as before
    assert d.scale_for((720, 1280)) == 0.5


# --------------------------------------------------------------------------- memory: archives


def _zeros_zip(members: int, size: int, name_fmt="m{:04d}.bvh") -> bytes:
    b = io.BytesIO()
    chunk = bytes(size)
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for i in range(members):
            z.writestr(name_fmt.format(i), chunk)
    return b.getvalue()


def test_zip_of_many_small_zero_members_is_bounded_per_archive(tmp_path):
    """Each 1 MiB member of zeros is under the ratio floor; together they are bounded by
    max_inflated_bytes (what a worker holds), not only by max_decompressed_bytes."""
    p = tmp_path / "zeros.zip"
    p.write_bytes(_zeros_zip(200, MiB))
    assert p.stat().st_size < 2 * MiB
    out = run_measured(
        f"""
        from mocap_retrieval.transforms.motion import Limits
        from mocap_retrieval.transforms.readers import archives
        data = open({str(p)!r}, "rb").read()
        lim = Limits(max_inflated_bytes=40 * 2**20)
        #--measure--
        got = list(archives.iter_members(data, "zeros.zip", lim))  # held at once, as ExpandClips does
        ok = [n for n, m in got if not isinstance(m, Exception)]
        errs = [(n, m.kind, m.message) for n, m in got if isinstance(m, Exception)]
        _out.update(ok=len(ok), errs=errs[-1:], n_err=len(errs))
        """
    )
    assert out["ok"] == 40, out
    name, kind, message = out["errs"][-1]
    assert name == "zeros.zip" and kind == "limit_exceeded" and "max_inflated_bytes" in message and "members skipped" in message
    assert out["peak_mb"] < 90, out  # 40 MiB held (+ slack), not 200 MiB


def test_archive_siblings_count_against_the_inflated_budget():
    """One 2 MiB ASF read beside each of 40 AMC members: 80 MiB, over a 16 MiB budget."""
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("skel.asf", np.random.default_rng(0).bytes(2 * MiB))  # incompressible
        for i in range(40):
            z.writestr(f"c{i:02d}.amc", b"1\n")
    lim = Limits(max_inflated_bytes=16 * MiB)
    reads, refused = 0, []
    for name, member in archives.iter_members(b.getvalue(), "a.zip", lim):
        if isinstance(member, MotionError):
            continue
        _, opener = member
        try:
            opener("skel.asf")
            reads += 1
        except MotionError as exc:
            refused.append(exc)
    assert reads <= 8 and refused, (reads, len(refused))
    assert refused[0].kind == "limit_exceeded" and "inflated-bytes" in refused[0].message


def test_real_archives_fit_the_inflated_budget(mocap_dir):
    for p in sorted(mocap_dir.glob("*.zip")):
        got = list(archives.iter_members(p.read_bytes(), str(p), Limits()))
        assert not [m for _, m in got if isinstance(m, MotionError) and m.kind == "limit_exceeded"], p


# --------------------------------------------------------------------------- memory: BVH


def test_bvh_motion_block_memory_is_proportional(tmp_path):
    """A 30 MB motion block: the old tokenising fallback held a Python bytes object per value
    (~24x the file); now the file + frames x channels x 8 bytes + FK blocks."""
    frames, joints = 20_000, 60  # 183 channels
    channels = 6 + 3 * (joints - 1)
    # wrapped lines (10 values each) defeat a line-based fast path
    vals = np.random.default_rng(1).uniform(-30, 30, size=frames * channels)
    body = "\n".join(" ".join(f"{v:.3f}" for v in vals[i : i + 10]) for i in range(0, vals.size, 10)).encode() + b"\n"
    data = bvh_text(joints, frames, values=body)
    p = tmp_path / "big.bvh"
    p.write_bytes(data)
    mb = len(data) / MiB
    out = run_measured(
        f"""
        from mocap_retrieval.transforms.readers import read_motion_bytes
        from mocap_retrieval.transforms.readers import bvh  # module imports (numba: ~70 MB) are fixed costs, not measured
        data = open({str(p)!r}, "rb").read()
        #--measure--
        m = read_motion_bytes(data, "big.bvh")
        _out.update(frames=m.frame_count, joints=m.joint_count)
        """
    )
    assert out["frames"] == frames and out["joints"] == joints + 1
    values_mb = frames * channels * 8 / MiB  # 28 MiB
    positions_mb = frames * (joints + 1) * 3 * (8 + 4) / MiB  # float64 + the float32 copy
    assert out["peak_mb"] < values_mb + positions_mb + 120, (out, mb)


def test_bvh_streamed_values_match_and_notes():
    frames, joints = 50, 4
    data = bvh_text(joints, frames)
    m = read_motion_bytes(data, "a.bvh")
    # the same numbers, wrapped 7 per line and with trailing extra values
    head, _, body = data.partition(b"Frame Time: 0.0333333\n")
    toks = body.split()
    wrapped = b"\n".join(b" ".join(toks[i : i + 7]) for i in range(0, len(toks), 7)) + b"\n1 2 3 junk\n"
    m2 = read_motion_bytes(head + b"Frame Time: 0.0333333\n" + wrapped, "b.bvh")
    np.testing.assert_array_equal(m.positions, m2.positions)
    assert any("ignored what follows" in n for n in m2.notes)
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(head + b"Frame Time: 0.0333333\n" + body.replace(toks[7], b"1.2.3", 1), "c.bvh")
    assert ei.value.kind == "parse_error" and "1.2.3" in ei.value.message
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(head + b"Frame Time: 0.0333333\n" + b" ".join(toks[:-5]), "d.bvh")
    assert ei.value.kind == "truncated"


def test_bvh_fk_in_blocks_equals_one_block(monkeypatch):
    from mocap_retrieval.transforms.readers import bvh

    data = bvh_text(5, 300)
    whole = read_motion_bytes(data, "a.bvh").positions
    monkeypatch.setattr(bvh, "_FK_FRAMES", 7)
    np.testing.assert_array_equal(read_motion_bytes(data, "a.bvh").positions, whole)


# --------------------------------------------------------------------------- CPU: signature work


def test_joint_pair_frame_budget():
    """512 joints x 2,000 frames took ~58 s for one paper signature: refused from the header
    (before any value is parsed: the motion block here is 10 values)."""
    data = bvh_text(500, 2000, values=b"0 " * 10)  # the header alone decides; no values needed
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(data, "wide.bvh")
    assert ei.value.kind == "limit_exceeded" and "max_pair_frames" in ei.value.message
    # any reader: checked on the Motion too
    arr = io.BytesIO()
    np.save(arr, np.zeros((2000, 400, 3), np.float32))
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(arr.getvalue(), "wide.npy")
    assert ei.value.kind == "limit_exceeded" and "max_pair_frames" in ei.value.message


def test_real_clips_are_far_below_the_pair_frame_budget():
    # the largest shared clip (HDM_bd_05-01_01_120.c3d, 44 markers x 5,920 frames) is 5.6e6
    assert 44 * 43 // 2 * 5920 * 10 < Limits().max_pair_frames


# --------------------------------------------------------------------------- messages


def test_bvh_frame_time_and_offsets_out_of_range():
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(bvh_text(3, 10, frame_time="1e308"), "slow.bvh")
    assert ei.value.kind == "limit_exceeded" and "Frame Time" in ei.value.message and "min_fps" in ei.value.message
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(bvh_text(3, 10, frame_time="1e-300"), "fast.bvh")
    assert ei.value.kind == "limit_exceeded" and "max_fps" in ei.value.message
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(bvh_text(3, 10, offset="1e308 1e308 1e308"), "huge.bvh")
    assert ei.value.kind == "parse_error" and "overflow" in ei.value.message
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(bvh_text(3, 10, offset="0 1e20 0"), "far.bvh")
    assert ei.value.kind == "limit_exceeded" and "max_coordinate_m" in ei.value.message


# --------------------------------------------------------------------------- native crashes: isolation


class _Crashy:
    """Built in the isolated child (pickled by reference: this module is importable there)."""

    def double(self, x):
        return 2 * x

    def segfault(self):
        import ctypes

        ctypes.string_at(0)  # SIGSEGV in native code, as OpenCV's HOG did

    def motion_error(self):
        raise MotionError("parse_error", "bad bytes")

    def bug(self):
        raise KeyError("oops")

    def sleep(self, s):
        import time

        time.sleep(s)

    def motion_from_file(self, path, name):
        if "crash" in name:
            self.segfault()
        with open(path, "rb") as f:
            n = len(f.read())
        from mocap_retrieval.transforms.motion import Motion

        return Motion(np.zeros((n, 2, 3), np.float32), 30.0, ("a", "b"), source=name, format="video")


def _crashy():
    return _Crashy()


def test_isolated_pool_turns_a_native_crash_into_an_error():
    from mocap_retrieval.transforms.isolate import IsolatedPool

    pool = IsolatedPool(_crashy, what="test worker")
    try:
        assert pool.call("double", 21) == 42
        with pytest.raises(MotionError) as ei:
            pool.call("segfault", source="v.mp4")
        assert ei.value.kind == "crashed" and "SIGSEGV" in ei.value.message and ei.value.message.startswith("v.mp4")
        assert pool.call("double", 2) == 4  # a fresh child took over
        assert (pool.started, pool.crashes) == (2, 1)
        with pytest.raises(MotionError) as ei:
            pool.call("motion_error")
        assert (ei.value.kind, ei.value.message) == ("parse_error", "bad bytes")
        with pytest.raises(MotionError) as ei:
            pool.call("bug", source="x")
        assert ei.value.kind == "internal_error" and "KeyError" in ei.value.message
        assert pool.started == 2  # Python exceptions do not cost the child
    finally:
        pool.close()
    timed = IsolatedPool(_crashy, timeout_s=0.5)
    try:
        with pytest.raises(MotionError) as ei:
            timed.call("sleep", 30, source="slow.mp4")
        assert ei.value.kind == "limit_exceeded" and "0.5 s" in ei.value.message
        assert timed.call("double", 1) == 2
    finally:
        timed.close()


def test_query_reader_isolates_each_video(monkeypatch):
    """A video whose decoding crashes gets MotionError("crashed"); the next video is read."""
    import mocap_retrieval.transforms.query_reader as qr

    monkeypatch.setattr(qr, "_make_video_worker", _crashy_worker)  # the partial pickles this by reference
    reader = qr.QueryMotionReader()
    try:
        with pytest.raises(MotionError) as ei:
            reader.read(b"x" * 10, "crash.mp4")
        assert ei.value.kind == "crashed" and "crash.mp4" in ei.value.message
        m = reader.read(b"x" * 12, "fine.mp4")
        assert m.frame_count == 12 and m.source == "fine.mp4"
    finally:
        reader.close()


def _crashy_worker(model_dir, options):
    return _Crashy()


def _downscaled_video(src: Path, dst: Path, size=(64, 64), frames=75):
    import cv2

    cap = cv2.VideoCapture(str(src))
    w = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"MJPG"), 30, size)
    for _ in range(frames):
        ok, f = cap.read()
        if not ok:
            break
        w.write(cv2.resize(f, size, interpolation=cv2.INTER_AREA))
    w.release()
    cap.release()


def test_query_job_survives_tiny_videos(shared_dir, tmp_path):
    """64x64 and 160x90 videos of a real person (which crashed HOG, exit 139, killing the job)
    beside a MoCap query: every query comes out as a query or an error row, none 'crashed'."""
    import apache_beam as beam
    from apache_beam.testing.test_pipeline import TestPipeline
    from apache_beam.testing.util import assert_that, equal_to

    from conftest import random_walk_clip
    from mocap_retrieval.transforms.query import QueriesFromFiles

    q = tmp_path / "q"
    q.mkdir()
    src = shared_dir / "data" / "video" / "real" / "tfjs_pose_squats.mp4"
    _downscaled_video(src, q / "tiny.avi", (64, 64), frames=45)
    _downscaled_video(src, q / "wide.avi", (160, 90), frames=45)
    np.save(q / "mocap.npy", random_walk_clip(frames=90, joints=12, seed=0))

    def outcome(x):
        if isinstance(x, tuple):
            return os.path.basename(x[1]["source_path"]), x[1]["error_kind"] == "crashed"
        return os.path.basename(x.query_path), False

    with TestPipeline() as p:
        got = p | QueriesFromFiles([str(q / "*")], model_dir=str(shared_dir / "models")) | beam.Map(outcome)
        assert_that(got, equal_to([("mocap.npy", False), ("tiny.avi", False), ("wide.avi", False)]))


# --------------------------------------------------------------------------- hangs: special files


def _with_timeout(fn, seconds=10):
    """fn() in a thread; fails the test (instead of hanging it) if it blocks."""
    import threading

    box = {}

    def run():
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001
            box["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), "blocked (a FIFO opened for reading?)"
    if "error" in box:
        raise box["error"]
    return box.get("value")


def _mini_amc() -> bytes:
    return b":FULLY-SPECIFIED\n:DEGREES\n1\nroot 0 0 0 0 0 0\n2\nroot 1 0 0 0 0 0\n"


@pytest.mark.parametrize("kind", ["fifo", "dir"])
def test_asf_sibling_that_is_not_a_regular_file(tmp_path, kind):
    (tmp_path / "walk.amc").write_bytes(_mini_amc())
    target = tmp_path / "walk.asf"
    os.mkfifo(target) if kind == "fifo" else target.mkdir()
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: read_motion(tmp_path / "walk.amc"))
    assert ei.value.kind == "io_error", ei.value
    assert ("FIFO" if kind == "fifo" else "directory") in ei.value.message and "walk.asf" in ei.value.message


def test_urdf_sibling_fifo_and_pipeline_sibling_fifo(tmp_path):
    (tmp_path / "run.txt").write_text('{"Loop": "wrap", "Frames": [[0.1' + ", 0" * 43 + "]]}")
    os.mkfifo(tmp_path / "humanoid.urdf")
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: read_motion(tmp_path / "run.txt"))
    assert ei.value.kind == "io_error" and "FIFO" in ei.value.message
    # the Beam pipeline's own sibling opener (FileSystems) too
    from mocap_retrieval.transforms.index import ClipTask, _RecordingOpener
    from mocap_retrieval.transforms.matching import FileInfo

    amc = tmp_path / "walk.amc"
    amc.write_bytes(_mini_amc())
    os.mkfifo(tmp_path / "walk.asf")
    task = ClipTask(source_path=str(amc), container=FileInfo(str(amc), amc.stat().st_size, 0.0))
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: _RecordingOpener(task, Limits())("walk.asf"))
    assert ei.value.kind == "io_error" and "FIFO" in ei.value.message


def test_query_files_that_are_fifos(tmp_path):
    from mocap_retrieval.transforms.video.decode import VideoStream
    from mocap_retrieval.transforms.video.keypoints import read_keypoints

    for name in ("q.npz", "q.zip", "q.json"):
        os.mkfifo(tmp_path / name)
        with pytest.raises(MotionError) as ei:
            _with_timeout(lambda: read_keypoints(tmp_path / name))
        assert ei.value.kind == "io_error" and "FIFO" in ei.value.message, (name, ei.value)
    frames = tmp_path / "frames"
    frames.mkdir()
    os.mkfifo(frames / "f_000000000000_keypoints.json")
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: read_keypoints(frames))
    assert ei.value.kind == "io_error"
    os.mkfifo(tmp_path / "v.mp4")
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: VideoStream(tmp_path / "v.mp4"))
    assert ei.value.kind == "io_error" and "FIFO" in ei.value.message
    os.mkfifo(tmp_path / "a.zip")
    with pytest.raises(MotionError) as ei:
        _with_timeout(lambda: archives.read_member(str(tmp_path / "a.zip"), "x.bvh"))
    assert ei.value.kind == "io_error"


# --------------------------------------------------------------------------- memory: GIF, keypoints, labels


def test_gif_declaring_a_huge_screen_is_refused_from_its_header(tmp_path):
    import struct

    gif = (b"GIF89a" + struct.pack("<HHBBB", 16000, 16000, 0x80, 0, 0) + b"\x00\x00\x00\xff\xff\xff"
           + b"\x2c" + struct.pack("<HHHHB", 0, 0, 16000, 16000, 0) + b"\x02\x02\x44\x01\x00\x3b")
    p = tmp_path / "huge.gif"
    p.write_bytes(gif)
    out = run_measured(
        f"""
        from mocap_retrieval.transforms.motion import MotionError
        from mocap_retrieval.transforms.video.decode import VideoStream
        import cv2
        #--measure--
        try:
            VideoStream({str(p)!r})
            _out["kind"] = None
        except MotionError as exc:
            _out["kind"], _out["message"] = exc.kind, exc.message
        """
    )
    assert out["kind"] == "limit_exceeded" and "16000 x 16000" in out["message"], out
    assert out["peak_mb"] < 50, out


class _RecordingCapture:
    """cv2.VideoCapture that records whether any frame was decoded (read/grab/retrieve)."""

    reads: list = []
    real = None  # cv2.VideoCapture, set before patching

    def __init__(self, path):
        self._cap = _RecordingCapture.real(path)

    def __getattr__(self, name):
        attr = getattr(self._cap, name)
        if name in ("read", "grab", "retrieve"):
            _RecordingCapture.reads.append(name)
        return attr


def test_video_declared_size_and_length_are_refused_before_decoding(tmp_path, monkeypatch):
    """Non-GIF containers: the frame size (a 4 kB YUV4MPEG2 stream in an .avi name declaring
    8000 x 8000, whose first decode would allocate ~96 MB per frame) and the declared frame count
    are checked from the opened container, before any frame is read."""
    import cv2

    from mocap_retrieval.transforms.video import decode
    from mocap_retrieval.transforms.video.decode import VideoLimits, VideoStream

    p = tmp_path / "huge.avi"
    p.write_bytes(b"YUV4MPEG2 W8000 H8000 F30:1 Ip A1:1 C420jpeg\n" + b"FRAME\n" + b"\x80" * 4096)
    probe = cv2.VideoCapture(str(p))
    if not probe.isOpened() or probe.get(cv2.CAP_PROP_FRAME_WIDTH) != 8000:
        pytest.skip("this OpenCV build does not read YUV4MPEG2 streams")
    probe.release()
    _RecordingCapture.real = cv2.VideoCapture
    monkeypatch.setattr(decode.cv2, "VideoCapture", _RecordingCapture)
    _RecordingCapture.reads = []
    with pytest.raises(MotionError) as ei:
        VideoStream(p)
    assert ei.value.kind == "limit_exceeded" and "8000 x 8000" in ei.value.message, ei.value.message
    assert _RecordingCapture.reads == []
    # the declared length: 40 frames against a limit of 10 source frames
    writer = cv2.VideoWriter(str(tmp_path / "long.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for i in range(40):
        writer.write(np.full((48, 64, 3), i, np.uint8))
    writer.release()
    with pytest.raises(MotionError) as ei:
        VideoStream(tmp_path / "long.avi", limits=VideoLimits(max_source_frames=10))
    assert ei.value.kind == "limit_exceeded" and "declares 40 frames" in ei.value.message, ei.value.message
    assert _RecordingCapture.reads == []
    assert len(list(VideoStream(tmp_path / "long.avi", limits=VideoLimits(max_source_frames=40)))) == 40


def test_keypoint_npz_shapes_are_checked_before_loading(tmp_path):
    """A few hundred kB of compressed zeros declaring 18M keypoint values (the 4.2 MB file of
    the issue declared 4.3 GB): refused from the .npy header, nothing loaded."""
    p = tmp_path / "big.npz"
    np.savez_compressed(p, keypoints=np.zeros((90_000, 100, 2), np.float32), layout="body25")
    assert p.stat().st_size < 2 * MiB
    out = run_measured(
        f"""
        from mocap_retrieval.transforms.motion import MotionError
        from mocap_retrieval.transforms.video.keypoints import read_keypoints
        #--measure--
        try:
            read_keypoints({str(p)!r})
            _out["kind"] = None
        except MotionError as exc:
            _out["kind"], _out["message"] = exc.kind, exc.message
        """
    )
    assert out["kind"] == "limit_exceeded" and "max_array_values" in out["message"], out
    assert out["peak_mb"] < 30, out


def test_keypoint_npz_with_pickled_arrays_is_a_parse_error(tmp_path):
    from mocap_retrieval.transforms.video.keypoints import read_keypoints

    p = tmp_path / "pickled.npz"
    np.savez(p, keypoints=np.array([[[1.0, 2.0]]], dtype=object), layout="body25")
    with pytest.raises(MotionError) as ei:
        read_keypoints(p)
    assert ei.value.kind == "parse_error" and "pickled" in ei.value.message
    p2 = tmp_path / "pickled_names.npz"
    kp = np.zeros((40, 25, 2), np.float32)
    np.savez(p2, keypoints=kp, joint_names=np.array([object()] * 25, dtype=object))
    with pytest.raises(MotionError) as ei:
        read_keypoints(p2)
    assert ei.value.kind == "parse_error" and "joint_names" in ei.value.message and "pickled" in ei.value.message


def test_labels_csv_long_line_is_bounded(tmp_path):
    p = tmp_path / "labels.csv"
    with open(p, "wb") as f:
        f.write(b"path,label\na.bvh,walk\n")
        f.write(b"b.bvh," + b"x" * (48 * MiB) + b"\n")
    out = run_measured(
        f"""
        from mocap_retrieval.pipelines.index import load_labels
        #--measure--
        try:
            load_labels({str(p)!r})
            _out["error"] = None
        except ValueError as exc:
            _out["error"] = str(exc)
        """
    )
    assert out["error"] and "line 3 is longer than" in out["error"], out
    assert out["peak_mb"] < 16, out  # the whole file was read, decoded and split before: >3x 48 MiB


def test_labels_csv_unterminated_quote_and_missing_paths_are_errors():
    from mocap_retrieval.transforms.rows import parse_labels

    good = parse_labels('path,label,performer\n"a, b.bvh",walk,p1\r\nc.bvh,run,p2\n')
    assert set(good) == {"a, b.bvh", "c.bvh"} and good["c.bvh"].performer == "p2"
    with pytest.raises(ValueError, match="line 2"):
        parse_labels('path,label\na.bvh,"walk\nb.bvh,run\nc.bvh,jump\n')  # swallowed b and c before
    with pytest.raises(ValueError, match="line 3: no file name"):
        parse_labels("path,label\na.bvh,walk\n,run\n")
    with pytest.raises(ValueError, match="line 2: 3 fields"):
        parse_labels("path,label\na.bvh,walk,extra\n")
    with pytest.raises(ValueError, match="columns"):
        parse_labels("file,class\na.bvh,walk\n")


def test_real_manifest_parses_as_before(mocap_dir):
    import csv

    from mocap_retrieval.transforms.rows import parse_labels

    with open(mocap_dir / "manifest.csv", encoding="utf-8-sig") as f:
        rows = list(csv.DictReader(f))
    got = parse_labels(open(mocap_dir / "manifest.csv", "rb"))
    assert len(got) == len({os.path.basename(r["path"]) for r in rows}) == 948
    r = rows[0]
    assert got[os.path.basename(r["path"])].label == r["label"]


# --------------------------------------------------------------------------- weights, C3D message


@pytest.mark.parametrize(
    "weights, match",
    [
        ([1e308] * 22, "exceeds"),
        ([0.0] * 22, "every weight"),
        ([1.0] * 21 + [float("nan")], "finite"),
        ([1.0] * 21 + [-1.0], ">= 0"),
        ([1.0] * 21, "22 values"),
        ([1.0] * 21 + ["2"], "not a number"),
    ],
)
def test_weights_file_is_validated(tmp_path, weights, match):
    from mocap_retrieval.pipelines.query import load_weights

    p = tmp_path / "w.json"
    p.write_text(json.dumps({"config": "default", "weights": weights}))
    with pytest.raises(ValueError, match=match):
        load_weights(str(p), "default")


def test_weights_file_valid_and_histogram_only_rule(tmp_path):
    from mocap_retrieval.pipelines.query import load_weights
    from mocap_retrieval.transforms.weights import check_weights

    p = tmp_path / "w.json"
    p.write_text(json.dumps({"config": "default", "weights": [0.0] + [2.0] * 21}))
    assert load_weights(str(p), "default").weights[1] == 2.0
    with pytest.raises(ValueError, match="every weight"):
        check_weights([1.0] + [0.0] * 21, histogram=False)  # only the unused histogram weight is > 0
    assert check_weights([1.0] + [0.0] * 21, histogram=True)[0] == 1.0


def test_c3d_parameter_pointer_into_the_data_names_the_problem():
    import struct

    from test_readers_markers import write_c3d

    d = bytearray(write_c3d(np.random.default_rng(0).uniform(-1000, 1000, (50, 5, 3))))
    d[0] = struct.unpack("<H", d[16:18])[0]  # parameter block pointer -> the data block
    with pytest.raises(MotionError) as ei:
        read_motion_bytes(bytes(d), "x.c3d")
    msg = ei.value.message
    assert ei.value.kind == "parse_error" and "does not point at parameters" in msg
    assert msg.isprintable(), msg  # no binary garbage printed as a name


# --------------------------------------------------------------------------- OpenPose zip queries


def openpose_zip(frames=60, extra: dict | None = None) -> bytes:
    base = np.array([[320, 100], [320, 160], [280, 160], [260, 220], [250, 280], [360, 160], [380, 220], [390, 280],
                     [320, 300], [300, 300], [300, 380], [300, 460], [340, 300], [340, 380], [340, 460],
                     [315, 95], [325, 95], [310, 100], [330, 100], [290, 470], [295, 470], [300, 470], [350, 470],
                     [345, 470], [340, 470]], float)  # fmt: skip
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", zipfile.ZIP_DEFLATED) as z:
        for f in range(frames):
            kp = base + 20 * np.sin(2 * np.pi * f / 30 + np.arange(25)[:, None])
            flat = np.concatenate([kp, np.ones((25, 1))], 1).reshape(-1).tolist()
            z.writestr(f"clip/walk_{f:012d}_keypoints.json", json.dumps({"version": 1.3, "people": [{"pose_keypoints_2d": flat}]}))
        for k, v in (extra or {}).items():
            z.writestr(k, v)
    return b.getvalue()


def test_openpose_zip_members_are_read_as_frames():
    from mocap_retrieval.transforms.query_reader import _json_members, is_keypoint_zip

    data = openpose_zip(40)
    assert is_keypoint_zip(data)
    frames = _json_members(data, "q/walk.zip", Limits())  # was: not_a_clip for every member
    assert len(frames) == 40 and frames[0][0] == "q/walk.zip/clip/walk_000000000000_keypoints.json"
    with pytest.raises(MotionError) as ei:  # the archive checks still apply
        _json_members(openpose_zip(2, {"../evil.json": "{}"}), "e.zip", Limits())
    assert ei.value.kind == "unsafe_archive"


def test_openpose_zip_query_is_lifted(shared_dir, tmp_path):
    from mocap_retrieval.transforms.query_reader import QueryMotionReader

    if not (shared_dir / "models" / "lifter").is_dir():
        pytest.skip("no lifter model in ../shared/models")
    m = QueryMotionReader(model_dir=str(shared_dir / "models")).read(openpose_zip(60), "walk.zip")
    assert m.format == "keypoints" and m.frame_count >= 30 and m.joint_count == 16


# --------------------------------------------------------------------------- archive members by reference


def _dump_row(kind_row, folder):
    import pickle
    import uuid

    kind, row = kind_row
    with open(os.path.join(folder, uuid.uuid4().hex), "wb") as f:
        pickle.dump((kind, {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in row.items()}), f)


def _index_rows(patterns, folder, limits=None):
    """(kind, row) of IndexMotionFiles, collected through files (DoFns run on pickled copies)."""
    import datetime
    import pickle

    import apache_beam as beam
    from apache_beam.testing.test_pipeline import TestPipeline

    from mocap_retrieval.transforms.index import IndexMotionFiles

    os.makedirs(folder)
    at = datetime.datetime(2026, 1, 1, tzinfo=datetime.timezone.utc)
    with TestPipeline() as p:
        rows = p | IndexMotionFiles([str(x) for x in patterns], limits=limits, indexed_at=at)
        rows | beam.Map(_dump_row, str(folder))
    got = []
    for name in os.listdir(folder):
        with open(os.path.join(folder, name), "rb") as f:
            got.append(pickle.load(f))
    return sorted(got, key=lambda kr: (kr[0], kr[1]["source_path"], kr[1].get("message") or "", kr[1].get("clip_id") or ""))


def test_archive_members_by_reference_give_the_rows_of_members_in_hand(mocap_dir, tmp_path, monkeypatch):
    """Members travel as references (archive path, member, size) and the indexing worker reads
    them; the rows (signatures, clip ids, provenance, content hashes, dependencies, errors and
    their stages and messages) are the ones of the by-value path (members' bytes in the task)."""
    hdm = mocap_dir / "hdm05" / "bd"
    amcs = sorted(hdm.glob("*.amc"))[:2]
    with zipfile.ZipFile(tmp_path / "mixed.zip", "w", zipfile.ZIP_DEFLATED) as z:
        for p in sorted((mocap_dir / "cmu").glob("*.bvh"))[:2]:
            z.write(p, f"cmu/{p.name}")
        z.write(hdm / "HDM_bd.asf", "hdm/HDM_bd.asf")
        for p in amcs:
            z.write(p, f"hdm/{p.name}")
        z.writestr("hdm/lonely/x.amc", b"1\n")  # no ASF beside it
        z.writestr("README.md", b"readme")
        z.writestr("inner.zip", b"PK")
        z.writestr("bad.bvh", b"HIERARCHY\nROOT")
        z.writestr("../evil.bvh", b"x")
    (tmp_path / "zeros.zip").write_bytes(_zeros_zip(30, MiB))  # past a 12 MiB inflated budget
    limits = Limits(max_inflated_bytes=12 * MiB)
    by_ref = _index_rows([tmp_path / "*.zip"], tmp_path / "by_ref", limits)
    from mocap_retrieval.transforms.readers import archives as arch_mod

    monkeypatch.setattr(arch_mod, "is_gzip_archive", lambda data: True)  # every archive by value, as before
    by_value = _index_rows([tmp_path / "*.zip"], tmp_path / "by_value", limits)
    assert by_ref == by_value
    sig = [r for k, r in by_ref if k == "signature"]
    assert len(sig) >= 4 and any(r["dependencies"] for r in sig), [r["source_path"] for r in sig]
    kinds = {(r["stage"], r["error_kind"]) for k, r in by_ref if k == "error"}
    assert ("archive", "limit_exceeded") in kinds and ("archive", "unsafe_archive") in kinds, kinds


def test_a_member_read_by_reference_checks_the_archive_did_not_change(tmp_path):
    from mocap_retrieval.transforms.readers.archives import ArchiveReader, MemberRef

    data = _zeros_zip(2, 1000)
    refs = [r for _, r in archives.iter_member_refs(data, "z.zip")]
    assert refs == [MemberRef("m0000.bvh", 1000), MemberRef("m0001.bvh", 1000)]
    with ArchiveReader(io.BytesIO(data), len(data), "z.zip") as reader:
        got, opener = reader.read(refs[1])
        assert got == bytes(1000) and opener.list() == []
        with pytest.raises(MotionError) as ei:
            reader.read(MemberRef("m0001.bvh", 999))
        assert ei.value.kind == "io_error" and "changed" in ei.value.message


@pytest.mark.parametrize("by_value", [False, True], ids=["by_reference", "members_in_hand"])
def test_zip_bomb_through_the_index_job_holds_the_archive_not_its_members(tmp_path, by_value):
    """200 members of 1 MiB zeros under a 64 MiB inflated budget, through the whole index job
    (DirectRunner, in process): with members by reference the job holds the 0.2 MiB archive, not
    64 MiB of members and Beam's copies of them; members in hand (the path before, and still
    the path of .tar.gz members) is measured beside it."""
    p = tmp_path / "zeros.zip"
    p.write_bytes(_zeros_zip(200, MiB))
    patch = "archives.is_gzip_archive = lambda data: True" if by_value else ""
    out = run_measured(
        f"""
        from mocap_retrieval.pipelines.index import IndexJob, run_index
        from mocap_retrieval.transforms.motion import Limits
        from mocap_retrieval.transforms.readers import archives
        {patch}
        #--measure--
        s = run_index(IndexJob(inputs=[{str(p)!r}], output={str(tmp_path / "idx")!r}, limits=Limits(max_inflated_bytes=64 * 2**20)))
        _out.update(errors=s["errors"], kinds=s.get("errors_by_kind"))
        """,
        timeout=240,
    )
    assert out["errors"] == 65 and out["kinds"] == {"limit_exceeded": 1, "parse_error": 64}, out
    if by_value:
        assert out["peak_mb"] > 64, out  # what members in hand cost: the reference path's bound means something
    else:
        assert out["peak_mb"] < 48, out
