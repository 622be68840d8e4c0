"""Left/right mirroring of a signature's rows (Beam-free).

A signature's rows are statistics of point pairs, each invariant to a reflection of the body
(distances, angles, path lengths), so the signature of the mirrored clip is exactly a row
permutation of the clip's own: the pair (a, b) becomes (mirror(a), mirror(b)), mirror swapping
`left_` / `right_` point names. `transforms/distance.py` (mirror=True) ranks by the smaller of the
query's and its mirror's distance (tests/test_distance.py checks the permutation against the
signature of a mirrored clip).
"""

from __future__ import annotations

import numpy as np

from .signature import Signature

__all__ = ["mirror_permutation"]

_MIRROR_CACHE: dict = {}


def _mirror_name(name: str) -> str:
    for a, b in (("left_", "right_"), ("right_", "left_")):
        if name.startswith(a):
            return b + name[len(a):]
    return name


def mirror_permutation(query: Signature) -> np.ndarray | None:
    """Row permutation perm [P] with mirror(q) = q.features[perm] (see the module docstring), or
    None when the rows cannot be mirrored (no point names and not the standard 120-pair layout, or
    a point whose mirror is missing / a mirrored pair that is not a row).

    Names: the signature's own `point_names` / `pairs` when it has them; a signature read back
    from the table has neither, and then P = 120 means the 16 CANONICAL_POINTS in
    np.triu_indices order (the only 120-row canonical layout, see signature.py)."""
    names = tuple(query.point_names or ())
    pairs = np.asarray(query.pairs) if query.pairs is not None else np.zeros((0, 2), np.int32)
    P = int(np.asarray(query.features).shape[0])
    if not names or pairs.shape != (P, 2):
        from .canonical import CANONICAL_POINTS

        n = len(CANONICAL_POINTS)
        if P != n * (n - 1) // 2:
            return None
        names = CANONICAL_POINTS
        pairs = np.stack(np.triu_indices(n, k=1), axis=1)
    key = (names, pairs.tobytes())
    if key in _MIRROR_CACHE:
        return _MIRROR_CACHE[key]
    pos = {nm: i for i, nm in enumerate(names)}
    m = [pos.get(_mirror_name(nm)) for nm in names]
    perm = None
    if all(x is not None for x in m):
        row = {(int(a), int(b)): r for r, (a, b) in enumerate(pairs)}
        row.update({(b, a): r for (a, b), r in list(row.items())})
        got = [row.get((m[int(a)], m[int(b)])) for a, b in pairs]
        if all(g is not None for g in got):
            perm = np.asarray(got, dtype=np.int64)
    _MIRROR_CACHE[key] = perm
    return perm
