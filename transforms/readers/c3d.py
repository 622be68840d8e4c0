"""C3D marker reader, written from the C3D format specification (c3d.org, "The C3D File
Format User Guide"); no C3D library at runtime.

Layout: 512-byte blocks. Block 1 is the header (word 1: parameter block number and the key
0x50; word 2: points; word 3: analog samples per 3D frame; words 4-5: first/last frame;
words 7-8: scale; word 9: data block; words 11-12: frame rate). The parameter section starts
with 4 bytes (.., .., block count, processor type 84 Intel / 85 DEC / 86 MIPS) followed by
group and parameter records. The data section holds, per frame, 4 words per point
(X, Y, Z, residual) and then the analog samples, as int16 (POINT:SCALE > 0, coordinates are
multiplied by the scale) or as float32 (scale < 0, coordinates stored as is).

Choices (open points of the format, or of this project):
- Processor types: Intel (little-endian IEEE), DEC (little-endian words, VAX F floats) and
  MIPS/SGI (big-endian IEEE) are all decoded. The five shared real files are Intel/float.
  An unknown processor byte is read as Intel, with a note.
- Frame count: header last - first + 1; when that overflows (header last frame or
  POINT:FRAMES at 65535) and TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD exist (two 16-bit
  words each, low word first), those give the count. The data block must hold every frame,
  else "truncated".
- Point count and frame layout come from the header (word 2), which is what writers size the
  data block by; POINT:USED, when it differs, is noted. Labels: POINT:LABELS, LABELS2, ...
  concatenated; a missing/blank label becomes "p<i>"; duplicates get a "#2" suffix.
- Invalid samples: residual word < 0 (int16 word, or the float value) -> NaN. Non-finite
  coordinates in float files are also missing. Then `gaps.fill_gaps` (see there) unless the
  option `marker_gaps="keep"` keeps the NaNs.
- Units: POINT:UNITS ("mm", "cm", "dm", "m", "in", "ft"; case- and blank-insensitive) -> metres.
  Missing or unknown units are read as millimetres (by far the most common), with a note.
- up_axis: C3D has no standard vertical axis. POINT:Y_SCREEN ("+Z", "+Y") names the axis
  drawn upwards when present; otherwise "z", which holds for the shared CMU and HDM05 files
  (mean marker height ~0.85-1.0 m along Z). A Y_SCREEN of X is reported as "z" with a note.
- Analog data is skipped (its words are part of each frame's stride), never decoded.
- Safety: every count is checked against `Limits` and the file length before any array is
  allocated; decoding is one `np.frombuffer` view over the data block (no per-frame loop).
- root is None (markers have no hierarchy), format "c3d".
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

import numpy as np

from ..motion import Limits, Motion, MotionError
from .base import ReadContext
from .formats import unit_scale as length_unit_scale
from .gaps import fill_gaps

__all__ = ["read_c3d", "decode_c3d", "C3DPoints"]

BLOCK = 512
PROC_INTEL, PROC_DEC, PROC_MIPS = 84, 85, 86


@dataclass
class C3DPoints:
    """Decoded point data before gap filling: positions float64 [F, P, 3] in metres, NaN = invalid."""

    positions: np.ndarray
    labels: list[str]
    fps: float
    unit_scale: float
    up_axis: str
    processor: str
    is_float: bool
    notes: list[str] = field(default_factory=list)
    parameters: dict = field(default_factory=dict)


def _dec_to_float(words: np.ndarray) -> np.ndarray:
    """VAX F floats, given as uint16 pairs [..., 2] (little-endian words), to float32.

    VAX F is IEEE single with the two 16-bit halves swapped, exponent bias 129 instead of 127
    (0.1f mantissa): value = IEEE(hi << 16 | lo) / 4. Exponent 0 means zero.
    """
    u = (words[..., 0].astype(np.uint32) << 16) | words[..., 1].astype(np.uint32)
    exp = (u >> 23) & 0xFF
    # exponent - 2 is exact division by 4 for exp >= 2 (and never overflows to inf).
    shifted = np.where(exp >= 2, u - np.uint32(2 << 23), u).view(np.float32)
    out = np.where(exp >= 2, shifted, shifted / np.float32(4.0))
    return np.where(exp == 0, np.float32(0.0), out).astype(np.float32)


class _Codec:
    """Scalar/array decoding for one processor type."""

    def __init__(self, proc: int):
        self.proc = proc
        self.end = ">" if proc == PROC_MIPS else "<"
        self.name = {PROC_INTEL: "intel", PROC_DEC: "dec", PROC_MIPS: "mips"}.get(proc, "intel")

    def i16(self, b: bytes) -> int:
        return struct.unpack(self.end + "h", b)[0]

    def u16(self, b: bytes) -> int:
        return struct.unpack(self.end + "H", b)[0]

    def floats(self, b: bytes) -> np.ndarray:
        if self.proc == PROC_DEC:
            return _dec_to_float(np.frombuffer(b, "<u2").reshape(-1, 2))
        return np.frombuffer(b, self.end + "f4")

    def f32(self, b: bytes) -> float:
        return float(self.floats(b)[0])


def _param_value(ptype: int, dims: tuple[int, ...], raw: bytes, codec: _Codec):
    """A parameter's value: str / list[str] for chars, else a flat numpy array."""
    if ptype == -1:
        if len(dims) <= 1:
            return raw.decode("latin-1").strip(" \x00")
        width = dims[0]
        if width == 0:
            return [""] * int(np.prod(dims[1:], dtype=np.int64))
        return [raw[i : i + width].decode("latin-1").strip(" \x00") for i in range(0, len(raw), width)]
    if ptype == 1:
        return np.frombuffer(raw, np.int8)
    if ptype == 2:
        return np.frombuffer(raw, codec.end + "i2")
    return codec.floats(raw)


_NAME_RE = re.compile(rb"[\x21-\x7e]+")  # group / parameter names: printable ASCII, no spaces inside


def _parse_parameters(data: bytes, start: int, codec: _Codec, name: str) -> dict[str, dict[str, object]]:
    """Group and parameter records -> {GROUP: {PARAM: value}} (upper-case names)."""
    end = len(data)
    groups: dict[int, str] = {}
    params: dict[int, dict[str, object]] = {}
    pos = start + 4
    seen = 0
    while pos + 2 <= end:
        nlen = abs(struct.unpack("b", data[pos : pos + 1])[0])
        gid = struct.unpack("b", data[pos + 1 : pos + 2])[0]
        if nlen == 0 or gid == 0:
            break  # end of the parameter section
        seen += 1
        if seen > 100_000:
            raise MotionError("parse_error", f"{name}: too many parameter records")
        off_pos = pos + 2 + nlen
        if off_pos + 2 > end:
            raise MotionError("truncated", f"{name}: parameter section ends inside a record")
        raw_name = data[pos + 2 : off_pos]
        if not _NAME_RE.fullmatch(raw_name.strip(b" \x00")):
            # Binary bytes where a name should be: the pointer (header word 1) is off, e.g. into the data.
            raise MotionError(
                "parse_error",
                f"{name}: no valid parameter record at byte {pos} (name bytes 0x{raw_name[:12].hex()}, not printable "
                f"ASCII); the parameter section pointer (block {start // 512 + 1}) does not point at parameters",
            )
        pname = raw_name.decode("ascii").strip(" \x00").upper()
        offset = codec.u16(data[off_pos : off_pos + 2])
        body = off_pos + 2
        if gid < 0:
            groups[-gid] = pname
        else:
            if body + 2 > end:
                raise MotionError("truncated", f"{name}: parameter section ends inside {pname}")
            ptype = struct.unpack("b", data[body : body + 1])[0]
            ndim = data[body + 1]
            if ptype not in (-1, 1, 2, 4):
                raise MotionError("parse_error", f"{name}: parameter {pname} has data type {ptype}")
            dims = tuple(data[body + 2 : body + 2 + ndim])
            if len(dims) != ndim:
                raise MotionError("truncated", f"{name}: parameter section ends inside {pname}")
            size = abs(ptype) * int(np.prod(dims, dtype=np.int64)) if ndim else abs(ptype)
            vstart = body + 2 + ndim
            if vstart + size > end:
                raise MotionError("truncated", f"{name}: parameter {pname} runs past the end of the file")
            params.setdefault(gid, {})[pname] = _param_value(ptype, dims, data[vstart : vstart + size], codec)
        if offset == 0:
            break
        pos = off_pos + offset
    return {groups.get(gid, f"GROUP{gid}"): p for gid, p in params.items()}


def _scalar(params: dict, group: str, key: str):
    v = params.get(group, {}).get(key)
    if v is None or isinstance(v, (str, list)):
        return v
    return v[0] if len(v) else None


def _count(v) -> int | None:
    """An int16 count parameter read as unsigned (writers store counts up to 65535)."""
    if v is None:
        return None
    v = float(v)
    if not np.isfinite(v):
        return None
    v = int(v)
    return v + 65536 if v < 0 else v


def decode_c3d(data: bytes, name: str = "<c3d>", limits: Limits | None = None) -> C3DPoints:
    """Decode the points of a C3D file (metres, NaN for invalid samples); no gap filling."""
    limits = limits or Limits()
    limits.check_bytes(len(data))
    if len(data) == 0:
        raise MotionError("empty", f"{name}: file is empty")
    if len(data) < BLOCK:
        raise MotionError("truncated", f"{name}: {len(data)} bytes, shorter than the 512-byte C3D header")
    pblock, key = data[0], data[1]
    if key != 0x50:
        raise MotionError("parse_error", f"{name}: not a C3D file (header key {key:#x}, expected 0x50)")
    if pblock < 2:
        raise MotionError("parse_error", f"{name}: parameter section pointer {pblock} is invalid")
    pstart = (pblock - 1) * BLOCK
    if pstart + 4 > len(data):
        raise MotionError("truncated", f"{name}: parameter section (block {pblock}) lies past the end of the file")
    notes: list[str] = []
    proc = data[pstart + 3]
    if proc not in (PROC_INTEL, PROC_DEC, PROC_MIPS):
        notes.append(f"unknown processor type {proc}, read as Intel")
        proc = PROC_INTEL
    codec = _Codec(proc)
    params = _parse_parameters(data, pstart, codec, name)

    hdr = data[:BLOCK]
    h_points = codec.u16(hdr[2:4])
    h_analog = codec.u16(hdr[4:6])
    h_first = codec.u16(hdr[6:8])
    h_last = codec.u16(hdr[8:10])
    h_scale = codec.f32(hdr[12:16])
    h_data_block = codec.u16(hdr[16:18])
    h_rate = codec.f32(hdr[20:24])

    points = h_points
    used = _count(_scalar(params, "POINT", "USED"))
    if used is not None and used != points:
        notes.append(f"POINT:USED = {used} differs from the header's {points} points; header used")
    limits.check_joints(points)
    if points == 0:
        raise MotionError("empty", f"{name}: no 3D points")

    frames = h_last - h_first + 1 if h_last >= h_first else 0
    p_frames = _count(_scalar(params, "POINT", "FRAMES"))
    trial = params.get("TRIAL", {})
    ts, te = trial.get("ACTUAL_START_FIELD"), trial.get("ACTUAL_END_FIELD")
    if (h_last == 65535 or p_frames == 65535) and ts is not None and te is not None and len(ts) >= 2 and len(te) >= 2:
        start = (int(ts[0]) & 0xFFFF) | ((int(ts[1]) & 0xFFFF) << 16)
        stop = (int(te[0]) & 0xFFFF) | ((int(te[1]) & 0xFFFF) << 16)
        if stop >= start:
            frames = stop - start + 1
            notes.append(f"frame count {frames} from TRIAL:ACTUAL_START_FIELD/END_FIELD (header overflowed)")
    limits.check_frames(frames)
    if frames == 0:
        raise MotionError("empty", f"{name}: no frames")

    scale = _scalar(params, "POINT", "SCALE")
    scale = float(scale) if scale is not None else h_scale
    if not np.isfinite(scale):
        raise MotionError("parse_error", f"{name}: POINT:SCALE is not finite")
    is_float = scale < 0
    word = 4 if is_float else 2
    # Analog samples per 3D frame, as the header declares them (they share the frame stride).
    words_per_frame = 4 * points + h_analog
    data_block = h_data_block or _count(_scalar(params, "POINT", "DATA_START")) or 0
    if data_block < 2:
        raise MotionError("parse_error", f"{name}: data section pointer {data_block} is invalid")
    doff = (data_block - 1) * BLOCK
    need = frames * words_per_frame * word
    if doff + need > len(data):
        raise MotionError(
            "truncated",
            f"{name}: {frames} frames x {words_per_frame} words need {need} bytes from offset {doff}, "
            f"the file has {len(data)}",
        )

    rate = _scalar(params, "POINT", "RATE")
    rate = float(rate) if rate is not None else h_rate
    if not (np.isfinite(rate) and rate > 0):
        rate = h_rate
    if not (np.isfinite(rate) and rate > 0):
        raise MotionError("parse_error", f"{name}: frame rate {rate} is not positive")

    # One view over the data block; only the point words are copied/decoded.
    if is_float and proc == PROC_DEC:
        raw = np.frombuffer(data, "<u2", count=frames * words_per_frame * 2, offset=doff)
        block = raw.reshape(frames, words_per_frame, 2)[:, : 4 * points].reshape(frames, points, 4, 2)
        pts = _dec_to_float(block).astype(np.float64)
    else:
        dtype = codec.end + ("f4" if is_float else "i2")
        raw = np.frombuffer(data, dtype, count=frames * words_per_frame, offset=doff)
        pts = raw.reshape(frames, words_per_frame)[:, : 4 * points].reshape(frames, points, 4).astype(np.float64)
    xyz = pts[..., :3]
    invalid = pts[..., 3] < 0
    if not is_float:
        xyz *= scale
    else:
        invalid |= ~np.isfinite(xyz).all(axis=-1)

    units_v = params.get("POINT", {}).get("UNITS")
    units = (units_v[0] if isinstance(units_v, list) and units_v else units_v) or ""
    units_key = str(units).strip().lower()
    unit_scale = length_unit_scale(units_key)
    if unit_scale is None:
        unit_scale = 0.001
        notes.append(f"POINT:UNITS {units!r} {'unknown' if units_key else 'missing'}; read as millimetres")
    xyz *= unit_scale
    xyz[invalid] = np.nan

    labels: list[str] = []
    point = params.get("POINT", {})
    for key in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        v = point.get(key)
        if v is None:
            break
        labels.extend([v] if isinstance(v, str) else v)
    labels = [(labels[i] if i < len(labels) and labels[i] else f"p{i}") for i in range(points)]
    seen: dict[str, int] = {}
    for i, lab in enumerate(labels):
        if lab in seen:
            seen[lab] += 1
            labels[i] = f"{lab}#{seen[lab]}"
        else:
            seen[lab] = 1

    up_axis = "z"
    y_screen = point.get("Y_SCREEN")
    y_screen = (y_screen[0] if isinstance(y_screen, list) and y_screen else y_screen) or ""
    axis = str(y_screen).strip().lstrip("+-").lower()
    if axis in ("y", "z"):
        up_axis = axis
    elif axis:
        notes.append(f"POINT:Y_SCREEN {y_screen!r} is not Y or Z; up axis taken as z")

    return C3DPoints(
        positions=xyz,
        labels=labels,
        fps=float(rate),
        unit_scale=unit_scale,
        up_axis=up_axis,
        processor=codec.name,
        is_float=is_float,
        notes=notes,
        parameters=params,
    )


def read_c3d(data: bytes, ctx: ReadContext) -> Motion:
    """Reader entry point (see the module docstring for the rules)."""
    c = decode_c3d(data, ctx.name, ctx.limits)
    notes = list(c.notes)
    pos, names = c.positions.astype(np.float32), tuple(c.labels)
    if ctx.options.get("marker_gaps", "fill") != "keep":
        pos, names, gap_notes = fill_gaps(pos, c.fps, names, source=ctx.name)
        notes.extend(gap_notes)
    notes.append(f"C3D {c.processor}/{'float' if c.is_float else 'int16'}; units x{c.unit_scale:g} to metres")
    return Motion(
        positions=pos,
        fps=c.fps,
        joint_names=names,
        root=None,
        parents=None,
        source=ctx.name,
        format="c3d",
        up_axis=c.up_axis,
        unit_scale=c.unit_scale,
        notes=tuple(notes),
    )
