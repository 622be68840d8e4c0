"""NumPy array clips: `.npy` holding positions [F, J, 3], or `.npz` with named arrays.

.npz keys: `positions` (required, [F, J, 3]), optional `fps` (scalar), `joint_names`
([J] strings), `units` (string: "m", "mm", "cm", "in", "ft"), `up_axis` ("y" or "z").

Choices:
- Precedence for each property: the .npz key, else the reader option (`array_fps`,
  `array_units`, `array_up_axis`), else the default: 30 fps, metres, "y" up. A default that
  was used is reported in `Motion.notes` (30 fps matches the shared TRC/BVH material, but
  an array file cannot tell; pass `array_fps` when it is known).
- Safety: `allow_pickle=False` always. The .npy header (magic, version, shape, dtype) is
  parsed first, from a stream, and the frame/joint counts, the dtype, and the byte count are
  checked (against `Limits` and against the bytes actually present) BEFORE any data array is
  allocated. A .npy declaring 10^9 frames is rejected from its 128-byte header. In .npz the
  members' declared sizes and compression ratio are checked too (it is a zip file).
- dtype: real integer or floating types only (any byte order); object, string, complex,
  structured and boolean arrays -> "parse_error". Positions are converted to float32.
- NaN = missing sample (passed to `gaps.fill_gaps`, unless `marker_gaps="keep"`); +-inf ->
  "parse_error". Joint names missing or not [J] strings -> "p<i>".
- root None, parents None (an array carries no hierarchy); format "npy" / "npz".
"""

from __future__ import annotations

import io
import zipfile
import zlib

import numpy as np

from ..motion import Limits, Motion, MotionError
from .base import ReadContext
from .formats import UNIT_SCALES, unit_scale as length_unit_scale
from .gaps import fill_gaps

__all__ = ["read_array", "read_npy_header", "DEFAULT_FPS"]

DEFAULT_FPS = 30.0
_SMALL_MEMBER = 1 << 20  # fps / units / joint_names members must be smaller than this
_RATIO_FLOOR = 1 << 20


def read_npy_header(f, name: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """(shape, fortran_order, dtype) from a .npy stream positioned at its start; no data read."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            return fmt.read_array_header_1_0(f)
        if version == (2, 0):
            return fmt.read_array_header_2_0(f)
        return fmt._read_array_header(f, version)  # (3, 0): utf-8 header, no public reader
    except EOFError:
        raise MotionError("truncated", f"{name}: ends inside the .npy header") from None
    except MotionError:
        raise
    except Exception as exc:  # the header is a Python literal from an untrusted file: any failure is its fault
        raise MotionError("parse_error", f"{name}: not a valid .npy header ({type(exc).__name__}: {exc})") from None


def _check_positions_header(shape, dtype: np.dtype, name: str, limits: Limits) -> int:
    """Validate the positions array's header; returns its data size in bytes."""
    if dtype.hasobject or dtype.fields is not None or dtype.kind not in "iuf":
        raise MotionError("parse_error", f"{name}: positions dtype {dtype} is not a real number type")
    if len(shape) != 3 or shape[2] != 3:
        raise MotionError("parse_error", f"{name}: positions must be [frames, joints, 3], got {list(shape)}")
    limits.check_frames(int(shape[0]))
    limits.check_joints(int(shape[1]))
    if shape[0] == 0 or shape[1] == 0:
        raise MotionError("empty", f"{name}: positions has shape {list(shape)}")
    nbytes = int(shape[0]) * int(shape[1]) * 3 * dtype.itemsize
    limits.check_bytes(nbytes)
    return nbytes


def _load_positions(stream_factory, name: str, limits: Limits, available: int | None) -> np.ndarray:
    """Header check, then the data. `stream_factory()` opens a fresh stream at the array start."""
    with stream_factory() as f:
        shape, fortran, dtype = read_npy_header(f, name)
        nbytes = _check_positions_header(shape, dtype, name, limits)
        header_len = f.tell() if available is not None else None
    if available is not None and header_len is not None and available - header_len < nbytes:
        raise MotionError("truncated", f"{name}: header says {nbytes} data bytes, {available - header_len} present")
    with stream_factory() as f:
        try:
            arr = np.lib.format.read_array(f, allow_pickle=False)
        except (ValueError, EOFError, OSError, zipfile.BadZipFile, zlib.error) as exc:
            kind = "truncated" if "EOF" in str(exc) or "read" in str(exc).lower() else "parse_error"
            raise MotionError(kind, f"{name}: {exc}") from None
    return arr


def _units_scale(units, name: str) -> float:
    scale = length_unit_scale(units)
    if scale is None:
        raise MotionError("parse_error", f"{name}: unknown units {units!r} (use one of {sorted(UNIT_SCALES)})")
    return scale


def _scalar_str(arr: np.ndarray) -> str | None:
    if arr.dtype.kind in "US" and arr.size == 1:
        v = arr.reshape(()).item()
        return v.decode("latin-1") if isinstance(v, bytes) else str(v)
    return None


def _read_npz(data: bytes, name: str, limits: Limits):
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise MotionError("parse_error", f"{name}: not a valid .npz (zip) file ({exc})") from None
    members = {i.filename: i for i in zf.infolist()}
    info = members.get("positions.npy")
    if info is None:
        raise MotionError("parse_error", f"{name}: .npz has no 'positions' array (keys: {sorted(k[:-4] for k in members)})")
    limits.check_bytes(info.file_size)
    if info.file_size > _RATIO_FLOOR and info.file_size / max(info.compress_size, 1) > limits.max_compression_ratio:
        raise MotionError("unsafe_archive", f"{name}: positions compression ratio above {limits.max_compression_ratio:g}")
    try:
        positions = _load_positions(lambda: zf.open(info), f"{name}:positions", limits, info.file_size)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError, NotImplementedError) as exc:
        raise MotionError("parse_error", f"{name}: corrupt .npz member ({exc})") from None

    extras: dict[str, np.ndarray] = {}
    for key in ("fps", "joint_names", "units", "up_axis"):
        mi = members.get(key + ".npy")
        if mi is None:
            continue
        if mi.file_size > _SMALL_MEMBER:
            raise MotionError("limit_exceeded", f"{name}: '{key}' member is {mi.file_size} bytes")
        try:
            with zf.open(mi) as f:
                extras[key] = np.lib.format.read_array(f, allow_pickle=False)
        except ValueError as exc:  # e.g. an object array (would need pickle)
            raise MotionError("parse_error", f"{name}: '{key}' cannot be read without pickle ({exc})") from None
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError, RuntimeError, NotImplementedError) as exc:
            raise MotionError("parse_error", f"{name}: corrupt .npz member '{key}' ({exc})") from None
    return positions, extras


def read_array(data: bytes, ctx: ReadContext) -> Motion:
    """Reader entry point for .npy and .npz (see the module docstring for the rules)."""
    name, limits, opts = ctx.name, ctx.limits, ctx.options
    fmt = "npz" if name.lower().endswith(".npz") else "npy"
    notes: list[str] = []
    if fmt == "npy":
        positions = _load_positions(lambda: io.BytesIO(data), name, limits, len(data))
        extras: dict[str, np.ndarray] = {}
    else:
        positions, extras = _read_npz(data, name, limits)

    pos = positions.astype(np.float64)
    if np.isinf(pos).any():
        raise MotionError("parse_error", f"{name}: positions contain infinite values")

    # fps: key > option > default
    fps = None
    if "fps" in extras:
        try:
            fps = float(np.asarray(extras["fps"], dtype=np.float64).reshape(-1)[0])
        except (ValueError, TypeError, IndexError):
            fps = None
        if fps is None or not (np.isfinite(fps) and fps > 0):
            raise MotionError("parse_error", f"{name}: 'fps' is not a positive number")
    elif opts.get("array_fps") is not None:
        fps = float(opts["array_fps"])  # type: ignore[arg-type]
        if not (np.isfinite(fps) and fps > 0):
            raise MotionError("parse_error", f"{name}: option array_fps={opts['array_fps']!r} is not positive")
    else:
        fps = DEFAULT_FPS
        notes.append(f"fps not given; {DEFAULT_FPS:g} assumed (pass array_fps)")

    units = _scalar_str(extras["units"]) if "units" in extras else None
    if units is None:
        units = str(opts.get("array_units", "m"))
        if "array_units" not in opts:
            notes.append("units not given; metres assumed")
    unit_scale = _units_scale(units, name)
    pos *= unit_scale

    up = _scalar_str(extras["up_axis"]) if "up_axis" in extras else None
    up = (up or str(opts.get("array_up_axis", "y"))).strip().lower()
    if up not in ("y", "z"):
        raise MotionError("parse_error", f"{name}: up_axis must be 'y' or 'z', got {up!r}")

    j = pos.shape[1]
    names = [f"p{i}" for i in range(j)]
    if "joint_names" in extras:
        jn = extras["joint_names"]
        if jn.dtype.kind in "US" and jn.shape == (j,):
            names = [v.decode("latin-1") if isinstance(v, bytes) else str(v) for v in jn.tolist()]
        else:
            notes.append(f"joint_names ignored (dtype {jn.dtype}, shape {list(jn.shape)}; want [{j}] strings)")

    pos32 = pos.astype(np.float32)
    kept = tuple(names)
    if opts.get("marker_gaps", "fill") != "keep":
        pos32, kept, gap_notes = fill_gaps(pos32, fps, kept, source=name)
        notes.extend(gap_notes)
    return Motion(
        positions=pos32,
        fps=fps,
        joint_names=kept,
        root=None,
        parents=None,
        source=name,
        format=fmt,
        up_axis=up,
        unit_scale=unit_scale,
        notes=tuple(notes),
    )
