"""TRC reader (OpenSim / Motion Analysis marker text).

Layout (tab-separated):
    PathFileType  4  (X/Y/Z)  <file name>
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30.00     30.00       76         20          m      30.00         1                   76
    Frame#  Time  Head  <tab> <tab> ShoulderCenter ...      (one name per 3 columns)
            X1    Y1    Z1  X2 ...
    <optional blank line>
    1       0.000 -0.12 0.49 2.87 ...                       (blank cell = missing)

Choices:
- The header keys are matched by name (line 2 gives the keys, line 3 the values), not by
  position. NumMarkers and NumFrames are checked against `Limits` before the data is parsed;
  so is the number of data lines.
- Marker names: the non-empty cells of line 4 from column 3 on; missing/short name rows give
  "p<i>". The marker count is NumMarkers (or, when absent, what the column header implies).
- Numbers: one vectorised parse (`np.loadtxt` on the whole data section after turning blank
  cells into "nan" with one regex, run only when a blank cell is there). Rows with fewer cells are padded with NaN (missing
  trailing markers); extra cells are ignored. The Frame# column is ignored (row order is used).
  Infinite values -> "parse_error". Then `gaps.fill_gaps` (option `marker_gaps="keep"` keeps NaN).
- Fewer data rows than NumFrames -> "truncated"; more rows -> all are used, with a note.
- fps: DataRate, else CameraRate, else the median step of the Time column.
- Units ("mm", "cm", "m", "in", "ft") -> metres. Missing or unknown units are read as
  millimetres (the OpenSim default), with a note.
- up_axis "y": the OpenSim convention (and UTD-MHAD's Kinect skeletons: Y up, Z depth).
  The option `trc_up_axis` overrides it.
- root None, format "trc"; joint names are the marker names.
"""

from __future__ import annotations

import io
import re

import numpy as np

from ..motion import Motion, MotionError
from .base import ReadContext
from .formats import unit_scale as length_unit_scale
from .gaps import fill_gaps

__all__ = ["read_trc", "parse_trc"]

_EMPTY_CELL = re.compile(r"(?<![^\t\n])(?![^\t\n])")  # zero-width: a cell with nothing in it


def _has_empty_cell(body: str) -> bool:
    """Whether _EMPTY_CELL matches anywhere in `body`: a position whose neighbours are both a
    tab, a newline or the text's start / end, i.e. one of these substrings or ends."""
    return (any(pair in body for pair in ("\t\t", "\t\n", "\n\t", "\n\n"))
            or body[:1] in ("", "\t", "\n") or body[-1:] in ("\t", "\n"))


def _num(v: str | None) -> float | None:
    try:
        x = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return x if np.isfinite(x) else None


def parse_trc(data: bytes, name: str, limits) -> tuple[np.ndarray, list[str], float, float, list[str]]:
    """-> (positions float64 [F, M, 3] in metres with NaN for blanks, names, fps, unit scale, notes)."""
    text = data.decode("utf-8", errors="replace").replace("\r\n", "\n").replace("\r", "\n")
    if not text.strip():
        raise MotionError("empty", f"{name}: file is empty")
    lines = text.split("\n")
    if not lines[0].lstrip("\ufeff").startswith("PathFileType"):
        raise MotionError("parse_error", f"{name}: not a TRC file (first line does not start with PathFileType)")
    if len(lines) < 5:
        raise MotionError("truncated", f"{name}: the TRC header needs 5 lines, the file has {len(lines)}")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    header = dict(zip(keys, vals))
    notes: list[str] = []

    n_markers = _num(header.get("NumMarkers"))
    n_frames = _num(header.get("NumFrames"))
    if n_markers is not None:
        limits.check_joints(int(n_markers))
    if n_frames is not None:
        limits.check_frames(int(n_frames))

    name_cells = lines[3].split("\t")
    if not name_cells or name_cells[0].strip() != "Frame#":
        raise MotionError("parse_error", f"{name}: line 4 must start with Frame#")
    names = [c.strip() for c in name_cells[2:] if c.strip()]
    m = int(n_markers) if n_markers is not None else len(names)
    if m <= 0:
        raise MotionError("empty", f"{name}: no markers")
    limits.check_joints(m)
    if len(names) != m:
        notes.append(f"{len(names)} marker names for {m} markers")
    names = [(names[i] if i < len(names) else f"p{i}") for i in range(m)]

    body_lines = [ln for ln in lines[5:] if ln.strip()]
    if n_frames is None:
        notes.append("NumFrames missing; all data rows used")
    limits.check_frames(len(body_lines))
    if not body_lines:
        raise MotionError("truncated" if (n_frames or 0) > 0 else "empty", f"{name}: no data rows")
    if n_frames is not None:
        if len(body_lines) < int(n_frames):
            raise MotionError("truncated", f"{name}: {len(body_lines)} data rows, NumFrames says {int(n_frames)}")
        if len(body_lines) > int(n_frames):
            notes.append(f"{len(body_lines)} data rows, NumFrames says {int(n_frames)}; all rows used")

    width = 2 + 3 * m
    tabbed = "\t" in body_lines[0]
    if tabbed:
        # Pad short rows (trailing markers left out) so that every row has `width` cells.
        counts = [ln.count("\t") + 1 for ln in body_lines]
        if min(counts) < width:
            body_lines = [ln + "\t" * (width - c) if c < width else ln for ln, c in zip(body_lines, counts)]
        body = "\n".join(body_lines)
        if _has_empty_cell(body):  # the regex scans every position: most of the read when run always
            body = _EMPTY_CELL.sub("nan", body)
    else:
        body = "\n".join(body_lines)
    try:
        table = np.loadtxt(
            io.StringIO(body),
            delimiter="\t" if tabbed else None,
            usecols=range(width),
            dtype=np.float64,
            ndmin=2,
            comments=None,
        )
    except ValueError as exc:
        raise MotionError("parse_error", f"{name}: bad number in the data rows ({exc})") from None
    if np.isinf(table).any():
        raise MotionError("parse_error", f"{name}: infinite values in the data rows")

    units = header.get("Units", "")
    key = units.strip().lower()
    unit_scale = length_unit_scale(key)
    if unit_scale is None:
        unit_scale = 0.001
        notes.append(f"Units {units!r} {'unknown' if key else 'missing'}; read as millimetres")

    fps = _num(header.get("DataRate"))
    if not fps or fps <= 0:
        fps = _num(header.get("CameraRate"))
    if not fps or fps <= 0:
        t = table[:, 1]
        steps = np.diff(t[np.isfinite(t)])
        step = float(np.median(steps)) if steps.size else 0.0
        if not step > 0:
            raise MotionError("parse_error", f"{name}: no DataRate and no usable Time column")
        fps = 1.0 / step
        notes.append(f"fps {fps:g} from the Time column")

    positions = table[:, 2:].reshape(len(table), m, 3) * unit_scale
    return positions, names, float(fps), unit_scale, notes


def read_trc(data: bytes, ctx: ReadContext) -> Motion:
    """Reader entry point (see the module docstring for the rules)."""
    positions, names, fps, unit_scale, notes = parse_trc(data, ctx.name, ctx.limits)
    pos = positions.astype(np.float32)
    kept = tuple(names)
    if ctx.options.get("marker_gaps", "fill") != "keep":
        pos, kept, gap_notes = fill_gaps(pos, fps, kept, source=ctx.name)
        notes.extend(gap_notes)
    up = str(ctx.options.get("trc_up_axis", "y"))
    return Motion(
        positions=pos,
        fps=fps,
        joint_names=kept,
        root=None,
        parents=None,
        source=ctx.name,
        format="trc",
        up_axis=up if up in ("y", "z") else "y",
        unit_scale=unit_scale,
        notes=tuple(notes),
    )
