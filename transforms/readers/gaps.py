"""Missing-sample handling shared by the marker readers (C3D, TRC, arrays).

Marker data has holes: occluded markers (C3D invalid samples, TRC blank cells, NaN in
arrays). A signature needs finite positions for every frame, so the readers call
`fill_gaps` once, after decoding, and the rule is the same for every format:

1. A sample (frame, marker) is missing when any of its three coordinates is NaN
   (readers turn flagged/invalid samples into NaN first). Infinite values are not
   "missing": the readers reject them as a parse error before this point.
2. A marker missing in more than `max_missing_fraction` (default 0.5) of the frames is
   dropped: whatever we would put there would be mostly invented.
3. If no marker is left, `MotionError("empty")`.
4. Every interior gap of a kept marker is filled by linear interpolation between the valid
   samples on either side. Gaps up to `short_gap_s` (default 0.25 s, i.e. 30 frames at
   120 fps; at least one frame) are the ordinary case; longer interior gaps are bridged the
   same way but counted separately, because a straight line over a long gap is a guess.
5. Leading and trailing gaps (before the first / after the last valid sample) are filled
   with the nearest valid sample (held constant): extrapolating a line would fly away.
6. Everything done is reported in `Motion.notes`, e.g.
   "dropped 3 of 41 markers missing >50% of frames: LFHD, RFHD, C7",
   "interpolated 12 short gaps (<= 0.25 s)", "bridged 2 long gaps linearly, longest 0.40 s",
   "held 1 leading/trailing gaps at the nearest sample, longest 0.10 s".
   Nothing is noted when nothing was missing.

Vectorised per marker: one `np.interp` per marker and axis (markers <= Limits.max_joints),
gap lengths from a diff over the missing mask.
"""

from __future__ import annotations

import numpy as np

from ..motion import MotionError

__all__ = ["fill_gaps", "SHORT_GAP_S", "MAX_MISSING_FRACTION"]

SHORT_GAP_S = 0.25
MAX_MISSING_FRACTION = 0.5


def _runs(missing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) of the runs of True in a 1-D bool array."""
    padded = np.concatenate(([False], missing, [False])).astype(np.int8)
    d = np.diff(padded)
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def fill_gaps(
    positions: np.ndarray,
    fps: float,
    names: list[str] | tuple[str, ...],
    *,
    source: str = "",
    short_gap_s: float = SHORT_GAP_S,
    max_missing_fraction: float = MAX_MISSING_FRACTION,
) -> tuple[np.ndarray, tuple[str, ...], list[str]]:
    """Apply the module's rule. Returns (finite float32 [F, J', 3], kept names, notes)."""
    pos = np.asarray(positions, dtype=np.float32)
    frames, joints = pos.shape[0], pos.shape[1]
    if frames == 0 or joints == 0:
        raise MotionError("empty", f"{source}: no frames or no markers")
    missing = np.isnan(pos).any(axis=2)  # [F, J]
    if not missing.any():
        return pos, tuple(names), []

    notes: list[str] = []
    frac = missing.mean(axis=0)
    keep = frac <= max_missing_fraction
    if not keep.any():
        raise MotionError(
            "empty", f"{source}: all {joints} markers are missing in more than {max_missing_fraction:.0%} of the frames"
        )
    dropped = [str(names[j]) for j in np.flatnonzero(~keep)]
    if dropped:
        shown = ", ".join(dropped[:10]) + (", ..." if len(dropped) > 10 else "")
        notes.append(f"dropped {len(dropped)} of {joints} markers missing >{max_missing_fraction:.0%} of frames: {shown}")
    pos = pos[:, keep].copy()  # copy: never write into a caller's (possibly read-only) buffer
    missing = missing[:, keep]
    kept_names = tuple(str(n) for n, k in zip(names, keep) if k)

    short_limit = max(1, int(round(short_gap_s * fps)))
    n_short = n_long = n_edge = 0
    longest_long = longest_edge = 0
    t = np.arange(frames, dtype=np.float64)
    for j in np.flatnonzero(missing.any(axis=0)):
        m = missing[:, j]
        starts, ends = _runs(m)
        lengths = ends - starts
        edge = (starts == 0) | (ends == frames)
        interior = lengths[~edge]
        n_short += int((interior <= short_limit).sum())
        long_ = interior[interior > short_limit]
        n_long += int(long_.size)
        if long_.size:
            longest_long = max(longest_long, int(long_.max()))
        if edge.any():
            n_edge += int(edge.sum())
            longest_edge = max(longest_edge, int(lengths[edge].max()))
        valid = ~m
        tv = t[valid]
        for axis in range(3):
            # np.interp holds the end values outside [tv[0], tv[-1]]: exactly rule 5.
            pos[m, j, axis] = np.interp(t[m], tv, pos[valid, j, axis].astype(np.float64))
    if n_short:
        notes.append(f"interpolated {n_short} short gaps (<= {short_gap_s:g} s)")
    if n_long:
        notes.append(f"bridged {n_long} long gaps linearly, longest {longest_long / fps:.2f} s")
    if n_edge:
        notes.append(f"held {n_edge} leading/trailing gaps at the nearest sample, longest {longest_edge / fps:.2f} s")
    return pos, kept_names, notes
