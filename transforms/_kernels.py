"""Compiled kernels (numba) for the hot loops of the readers, the signature and the distance.

    enabled() -> bool          # the compiled path is used (numba importable and not switched off)
    pair_statistics(p, vel, acc, pairs) -> [P, 21]       (signature.py: _pair_statistics)
    registered_costs(qw, qs, q_rank, q_run, xw, s, offsets, x_rank, x_run, window) -> (m1, m2)
    canonical_l1(qw, xw3) -> [N]                          (distance.py: _canonical_core)
    parse_decimals(data) -> [n] float64 or None           (readers/bvh.py: _parse_chunk)
    bvh_forward_kinematics(values, parents, ...) -> [F, J, 3]   (readers/bvh.py: _fk_compiled)

Selection: the environment variable MOCAP_RETRIEVAL_KERNELS = "auto" (default: numba when it
imports, else numpy), "numba" (numba required: an ImportError if it is missing) or "numpy"
(the pure-numpy path everywhere). It is read at every call, so a test or a worker can switch.

Same results as the numpy path: the signature kernel repeats the numpy path's float32 curve
arithmetic operation by operation (same operand order, no fused multiply-add, no fast-math) and
accumulates the moments in float64, so the two paths differ only by float64 summation order
(~1e-12 relative). The distance kernels compute the same per-row L1 costs in float64 (sums of
21 terms in another order: ~1e-16 relative) with the same window, tie and clipping rules. The
reader kernels are bit-identical to the numpy path (see parse_decimals, _bvh_fk_nb).

Compile cache: numba's on-disk cache (`cache=True`), kept in the user cache
($XDG_CACHE_HOME or ~/.cache)/mocap-retrieval/numba, never beside the installed sources (a
read-only or shared site-packages, Dataflow / Dask worker images): a locator for this module
only is put in front of numba's own. NUMBA_CACHE_DIR, when set, is honoured (numba's own
locator). When the user cache is not writable, a per-user folder in the temp dir is used. The
cache is keyed by numba on the source file's content, the numba version and the CPU, so a stale
or foreign entry is recompiled, never loaded.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

ENV = "MOCAP_RETRIEVAL_KERNELS"
_MODES = ("auto", "numba", "numpy")

try:  # numba is optional: the numpy path remains for platforms without it
    import numba as _numba
except Exception as _exc:  # pragma: no cover - depends on the platform
    _numba = None
    _IMPORT_ERROR: Exception | None = _exc
else:
    _IMPORT_ERROR = None


def mode() -> str:
    m = os.environ.get(ENV, "auto").strip().lower() or "auto"
    if m not in _MODES:
        raise ValueError(f"{ENV}={m!r}: expected one of {_MODES}")
    return m


def available() -> bool:
    return _numba is not None


def enabled() -> bool:
    """True when the compiled kernels are used (see the module docstring)."""
    m = mode()
    if m == "numpy":
        return False
    if _numba is None:
        if m == "numba":
            raise ImportError(f"{ENV}=numba but numba cannot be imported: {_IMPORT_ERROR}")
        return False
    return True


def cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mocap-retrieval", "numba")


if _numba is not None:
    from numba.core import caching as _caching
    from numba.core import config as _nconfig

    _HERE = os.path.dirname(os.path.abspath(__file__))

    # Names differ across numba versions (0.68: public; older: leading underscore).
    _Base = getattr(_caching, "UserProvidedCacheLocator", None) or getattr(_caching, "_UserProvidedCacheLocator")
    _Impl = getattr(_caching, "CacheImpl", None) or getattr(_caching, "_CacheImpl")

    class _MocapCacheLocator(_Base):
        """This module's functions only: cache in the user cache dir (never site-packages)."""

        def __init__(self, py_func, py_file, root=None):
            super().__init__(py_func, py_file)
            self._cache_path = os.path.join(root or cache_dir(), self.get_suitable_cache_subpath(py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if _nconfig.CACHE_DIR:  # NUMBA_CACHE_DIR: numba's own locator
                return None
            if os.path.dirname(os.path.abspath(py_file)) != _HERE:
                return None
            for root in (cache_dir(), os.path.join(tempfile.gettempdir(), f"mocap-retrieval-numba-{os.getuid()}")):
                self = cls(py_func, py_file, root)
                try:
                    self.ensure_cache_path()
                except OSError:
                    continue
                return self
            return None  # pragma: no cover - nowhere writable: numba decides (uncached)

    if not any(c.__name__ == "_MocapCacheLocator" for c in _Impl._locator_classes):
        _Impl._locator_classes.insert(0, _MocapCacheLocator)

    _jit = _numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)
    # The L1 sums of the distance: reassociation lets LLVM vectorise the 21-term sums.
    _jit_sum = _numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False,
                           fastmath={"reassoc", "nsz"})

    @_jit
    def _pair_curves(X, i, j, buf):  # pragma: no cover - compiled
        # The seven float32 curves of pair (i, j) over all frames, exactly as the numpy path
        # computes them (same operations, same order; no reductions here, so LLVM vectorises
        # over frames without changing a single rounding). X: [9, J, F] = p, vel, acc (x, y, z).
        F = X.shape[2]
        half = np.float32(0.5)
        two = np.float32(2.0)
        one = np.float32(1.0)
        tiny = np.float32(1e-12)
        # Three loops with few output rows each: LLVM vectorises a loop only when its runtime
        # aliasing checks (output rows x input rows) stay few.
        for t in range(F):  # centroid speed and acceleration
            cvx = X[3, i, t] + X[3, j, t]
            cvy = X[4, i, t] + X[4, j, t]
            cvz = X[5, i, t] + X[5, j, t]
            cax = X[6, i, t] + X[6, j, t]
            cay = X[7, i, t] + X[7, j, t]
            caz = X[8, i, t] + X[8, j, t]
            buf[0, t] = np.sqrt(cvx * cvx + cvy * cvy + cvz * cvz) * half
            buf[1, t] = np.sqrt(cax * cax + cay * cay + caz * caz) * half
        for t in range(F):  # distance, relative velocity, relative angular velocity
            rx = X[0, i, t] - X[0, j, t]
            ry = X[1, i, t] - X[1, j, t]
            rz = X[2, i, t] - X[2, j, t]
            vx = X[3, i, t] - X[3, j, t]
            vy = X[4, i, t] - X[4, j, t]
            vz = X[5, i, t] - X[5, j, t]
            d2 = rx * rx + ry * ry + rz * rz
            inv = one / max(d2, tiny)
            wx = (ry * vz - rz * vy) * inv
            wy = (rz * vx - rx * vz) * inv
            wz = (rx * vy - ry * vx) * inv
            buf[2, t] = np.sqrt(d2)
            buf[3, t] = np.sqrt(vx * vx + vy * vy + vz * vz)
            buf[5, t] = np.sqrt(wx * wx + wy * wy + wz * wz)
        for t in range(F):  # relative acceleration, relative angular acceleration
            rx = X[0, i, t] - X[0, j, t]
            ry = X[1, i, t] - X[1, j, t]
            rz = X[2, i, t] - X[2, j, t]
            vx = X[3, i, t] - X[3, j, t]
            vy = X[4, i, t] - X[4, j, t]
            vz = X[5, i, t] - X[5, j, t]
            ax = X[6, i, t] - X[6, j, t]
            ay = X[7, i, t] - X[7, j, t]
            az = X[8, i, t] - X[8, j, t]
            d2 = rx * rx + ry * ry + rz * rz
            inv = one / max(d2, tiny)
            wx = (ry * vz - rz * vy) * inv
            wy = (rz * vx - rx * vz) * inv
            wz = (rx * vy - ry * vx) * inv
            kk = two * (rx * vx + ry * vy + rz * vz) * inv
            bx = (ry * az - rz * ay) * inv - kk * wx
            by = (rz * ax - rx * az) * inv - kk * wy
            bz = (rx * ay - ry * ax) * inv - kk * wz
            buf[4, t] = np.sqrt(ax * ax + ay * ay + az * az)
            buf[6, t] = np.sqrt(bx * bx + by * by + bz * bz)

    @_jit_sum
    def _moments(c, out, k, col):  # pragma: no cover - compiled
        # mean (float64 sum of the float32 values), then central moments of the float32
        # deviations from the float32 mean, as the numpy path; float64 sums reassociated.
        F = c.shape[0]
        acc = 0.0
        for t in range(F):
            acc += c[t]
        mean = acc / F
        m32 = np.float32(mean)
        v = 0.0
        th = 0.0
        for t in range(F):
            d = c[t] - m32
            sq = d * d
            v += sq
            th += sq * d
        out[k, col] = mean
        out[k, col + 1] = np.sqrt(v / F)
        out[k, col + 2] = np.cbrt(th / F)

    @_jit
    def _pair_statistics_nb(p, vel, acc, pairs, out):  # pragma: no cover - compiled
        # p, vel, acc: float32 [3, J, F]; pairs: int [P, 2]; out: float64 [P, 21].
        F = p.shape[2]
        X = np.empty((9, p.shape[1], F), dtype=np.float32)
        X[0:3] = p
        X[3:6] = vel
        X[6:9] = acc
        buf = np.empty((7, F), dtype=np.float32)
        for k in range(pairs.shape[0]):
            _pair_curves(X, pairs[k, 0], pairs[k, 1], buf)
            for c in range(7):
                _moments(buf[c], out, k, 3 * c)
        return out

    @_jit
    def _dir_windows(ts, t_rank, t_run, s, s_rank, s_run, lo, hi, w, wlo, whi):  # pragma: no cover - compiled
        # For each target row a (values ts ascending, its rank / run length inside its run of
        # equal values): the window [wlo[a], whi[a]] of rows of s[lo:hi] (ascending) it is
        # compared with, positions relative to lo. The same nearest / tie / clipping rules as
        # _nearest + _run_stop + distance._tie_position, found by one forward walk (ts and s
        # are both ascending, so the first row >= the target only moves forward) instead of
        # two binary searches per row.
        pos = lo
        for a in range(ts.shape[0]):
            t = ts[a]
            while pos < hi and s[pos] < t:
                pos += 1
            has_right = pos < hi
            has_left = pos > lo
            d_right = abs(s[pos] - t) if has_right else np.inf
            d_left = abs(t - s[pos - 1]) if has_left else np.inf
            if has_left and d_left <= d_right:
                j = pos - 1 - s_rank[pos - 1]  # first row of the run holding s[pos - 1]
            else:
                j = pos  # s[pos - 1] < t <= s[pos]: pos starts its run
            stop = j + s_run[j]
            if t_run[a] == 1:  # the usual unique s: the same integer without a division
                j = j + ((stop - j) >> 1)
            else:
                j = j + ((2 * t_rank[a] + 1) * (stop - j)) // (2 * t_run[a])
            wlo[a] = (j - w if j - w > lo else lo) - lo
            whi[a] = (j + w if j + w < hi - 1 else hi - 1) - lo

    @_jit
    def _lanes16(src, stride, u, rows, row, out):  # pragma: no cover - compiled
        # out[t] = sum over l of |src[l * stride + u + t] - rows[row, l]|, t = 0..15: the costs
        # of one row against 16 consecutive rows of the other side, stored transposed in src
        # (flat [L * stride]). 16 independent sums, each sequential in feature order (the same
        # float64 value whichever side is transposed: |a - b| = |b - a|); LLVM's SLP
        # vectoriser makes them vector operations (see _slp_compile). Unsigned indices, no
        # array views: numba's negative-index wraparound and view reference counting would
        # each defeat the vectoriser.
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = a11 = a12 = a13 = a14 = a15 = 0.0
        at = np.uint64(u)
        step = np.uint64(stride)
        for l in range(rows.shape[1]):
            v = rows[row, l]
            a0 += abs(src[at + np.uint64(0)] - v); a1 += abs(src[at + np.uint64(1)] - v); a2 += abs(src[at + np.uint64(2)] - v); a3 += abs(src[at + np.uint64(3)] - v)
            a4 += abs(src[at + np.uint64(4)] - v); a5 += abs(src[at + np.uint64(5)] - v); a6 += abs(src[at + np.uint64(6)] - v); a7 += abs(src[at + np.uint64(7)] - v)
            a8 += abs(src[at + np.uint64(8)] - v); a9 += abs(src[at + np.uint64(9)] - v); a10 += abs(src[at + np.uint64(10)] - v); a11 += abs(src[at + np.uint64(11)] - v)
            a12 += abs(src[at + np.uint64(12)] - v); a13 += abs(src[at + np.uint64(13)] - v); a14 += abs(src[at + np.uint64(14)] - v); a15 += abs(src[at + np.uint64(15)] - v)
            at += step
        out[np.uint64(0)] = a0; out[np.uint64(1)] = a1; out[np.uint64(2)] = a2; out[np.uint64(3)] = a3
        out[np.uint64(4)] = a4; out[np.uint64(5)] = a5; out[np.uint64(6)] = a6; out[np.uint64(7)] = a7
        out[np.uint64(8)] = a8; out[np.uint64(9)] = a9; out[np.uint64(10)] = a10; out[np.uint64(11)] = a11
        out[np.uint64(12)] = a12; out[np.uint64(13)] = a13; out[np.uint64(14)] = a14; out[np.uint64(15)] = a15

    @_jit
    def _window_best(src, stride, lo, span, rows, row, out):  # pragma: no cover - compiled
        # min of the costs of `row` against the other side's rows lo..lo+span (16 at a time)
        best = np.inf
        for b in range(0, span + 1, 16):
            _lanes16(src, stride, lo + b, rows, row, out)
            for t in range(min(16, span + 1 - b)):
                best = min(best, out[t])
        return best

    @_jit
    def _lanes16x2(src, stride, u, rows, row, u2, row2, out):  # pragma: no cover - compiled
        # _lanes16 for two rows at once (out[0:16]: row against u.., out[16:32]: row2 against
        # u2..): two independent chains of additions in one loop, so the adds' latency overlaps.
        a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = a10 = a11 = a12 = a13 = a14 = a15 = 0.0
        b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = b8 = b9 = b10 = b11 = b12 = b13 = b14 = b15 = 0.0
        at = np.uint64(u)
        bt = np.uint64(u2)
        step = np.uint64(stride)
        for l in range(rows.shape[1]):
            v = rows[row, l]
            y = rows[row2, l]
            a0 += abs(src[at + np.uint64(0)] - v); a1 += abs(src[at + np.uint64(1)] - v); a2 += abs(src[at + np.uint64(2)] - v); a3 += abs(src[at + np.uint64(3)] - v)
            a4 += abs(src[at + np.uint64(4)] - v); a5 += abs(src[at + np.uint64(5)] - v); a6 += abs(src[at + np.uint64(6)] - v); a7 += abs(src[at + np.uint64(7)] - v)
            a8 += abs(src[at + np.uint64(8)] - v); a9 += abs(src[at + np.uint64(9)] - v); a10 += abs(src[at + np.uint64(10)] - v); a11 += abs(src[at + np.uint64(11)] - v)
            a12 += abs(src[at + np.uint64(12)] - v); a13 += abs(src[at + np.uint64(13)] - v); a14 += abs(src[at + np.uint64(14)] - v); a15 += abs(src[at + np.uint64(15)] - v)
            b0 += abs(src[bt + np.uint64(0)] - y); b1 += abs(src[bt + np.uint64(1)] - y); b2 += abs(src[bt + np.uint64(2)] - y); b3 += abs(src[bt + np.uint64(3)] - y)
            b4 += abs(src[bt + np.uint64(4)] - y); b5 += abs(src[bt + np.uint64(5)] - y); b6 += abs(src[bt + np.uint64(6)] - y); b7 += abs(src[bt + np.uint64(7)] - y)
            b8 += abs(src[bt + np.uint64(8)] - y); b9 += abs(src[bt + np.uint64(9)] - y); b10 += abs(src[bt + np.uint64(10)] - y); b11 += abs(src[bt + np.uint64(11)] - y)
            b12 += abs(src[bt + np.uint64(12)] - y); b13 += abs(src[bt + np.uint64(13)] - y); b14 += abs(src[bt + np.uint64(14)] - y); b15 += abs(src[bt + np.uint64(15)] - y)
            at += step
            bt += step
        out[np.uint64(0)] = a0; out[np.uint64(1)] = a1; out[np.uint64(2)] = a2; out[np.uint64(3)] = a3
        out[np.uint64(4)] = a4; out[np.uint64(5)] = a5; out[np.uint64(6)] = a6; out[np.uint64(7)] = a7
        out[np.uint64(8)] = a8; out[np.uint64(9)] = a9; out[np.uint64(10)] = a10; out[np.uint64(11)] = a11
        out[np.uint64(12)] = a12; out[np.uint64(13)] = a13; out[np.uint64(14)] = a14; out[np.uint64(15)] = a15
        out[np.uint64(16)] = b0; out[np.uint64(17)] = b1; out[np.uint64(18)] = b2; out[np.uint64(19)] = b3
        out[np.uint64(20)] = b4; out[np.uint64(21)] = b5; out[np.uint64(22)] = b6; out[np.uint64(23)] = b7
        out[np.uint64(24)] = b8; out[np.uint64(25)] = b9; out[np.uint64(26)] = b10; out[np.uint64(27)] = b11
        out[np.uint64(28)] = b12; out[np.uint64(29)] = b13; out[np.uint64(30)] = b14; out[np.uint64(31)] = b15

    @_jit
    def _windows_sum(src, stride, lo, hi, count, rows, row0, out):  # pragma: no cover - compiled
        # sum over a < count of the minimal cost of rows[row0 + a] against the other side's
        # rows lo[a]..hi[a]; windows of at most 16 rows go two at a time (_lanes16x2).
        tot = 0.0
        a = 0
        while a < count:
            span = hi[a] - lo[a]
            if span < 16 and a + 1 < count and hi[a + 1] - lo[a + 1] < 16:
                _lanes16x2(src, stride, lo[a], rows, row0 + a, lo[a + 1], row0 + a + 1, out)
                best = np.inf
                for t in range(span + 1):
                    best = min(best, out[t])
                best2 = np.inf
                for t in range(16, 17 + hi[a + 1] - lo[a + 1]):
                    best2 = min(best2, out[t])
                tot += best
                tot += best2
                a += 2
            else:
                tot += _window_best(src, stride, lo[a], span, rows, row0 + a, out)
                a += 1
        return tot

    @_jit
    def _transpose_rows(xw, off, R, xt, sx):  # pragma: no cover - compiled
        # xt[l * sx + r] = xw[off + r, l] for r < R (unsigned flat indices: no wraparound checks)
        L = xw.shape[1]
        xf = xw.reshape(-1)
        src = np.uint64(off * L)
        step = np.uint64(sx)
        for r in range(R):
            dst = np.uint64(r)
            for l in range(L):
                xt[dst] = xf[src]
                dst += step
                src += np.uint64(1)

    @_jit
    def _lane_scratch(qw, w, max_r):  # pragma: no cover - compiled
        # The window search's buffers for clips of at most max_r rows: strides sx / sq of the
        # transposed clip / query rows (padded: a window's last block may run past the last row),
        # the query transposed once, and the window bounds of both directions.
        P = qw.shape[0]
        L = qw.shape[1]
        pad = 16 * ((2 * w + 16) // 16)
        sx = max_r + pad
        sq = P + pad
        xt = np.zeros(L * sx)
        qt = np.zeros(L * sq)
        for l in range(L):
            for i in range(P):
                qt[l * sq + i] = qw[i, l]
        return (sx, sq, xt, qt, np.empty(32), np.empty(P, dtype=np.int64), np.empty(P, dtype=np.int64),
                np.empty(max_r, dtype=np.int64), np.empty(max_r, dtype=np.int64))

    @_jit
    def _registered_lanes_nb(qw, qs, q_rank, q_run, xw, s, offsets, x_rank, x_run, w, m1, m2):  # pragma: no cover
        # (m1, m2) of distance._registered_core: for each clip, each query row's minimal cost
        # over its window of clip rows (direction 1), each clip row's over its window of query
        # rows (direction 2). The other side's rows are transposed (query: once; clip: per
        # clip) so that one row is compared with 16 consecutive rows at once (_lanes16); the
        # windows come from one forward walk per direction (_dir_windows).
        P = qw.shape[0]
        n = offsets.shape[0] - 1
        max_r = 1
        for k in range(n):
            max_r = max(max_r, offsets[k + 1] - offsets[k])
        sx, sq, xt, qt, out, lo1, hi1, lo2, hi2 = _lane_scratch(qw, w, max_r)
        for k in range(n):
            off = offsets[k]
            end = offsets[k + 1]
            R = end - off
            _transpose_rows(xw, off, R, xt, sx)
            _dir_windows(qs, q_rank, q_run, s, x_rank, x_run, off, end, w, lo1, hi1)
            _dir_windows(s[off:end], x_rank[off:end], x_run[off:end], qs, q_rank, q_run, 0, P, w, lo2, hi2)
            m1[k] = _windows_sum(xt, sx, lo1, hi1, P, qw, 0, out) / P
            m2[k] = _windows_sum(qt, sq, lo2, hi2, R, xw, off, out) / R
        return m1, m2

    _POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles: 10^0 .. 10^22

    @_jit
    def _decimals_nb(buf, out, pow10):  # pragma: no cover - compiled
        # Whitespace-separated decimal numbers ([+-]digits[.digits][(e|E)[+-]digits]) of buf
        # (uint8) into out; returns the count, or -1 when anything else is there or a number
        # is outside the exact fast path (then the caller's general parser decides).
        # Exact: a mantissa m < 2^53 and a power 10^k with |k| <= 22 are both exact doubles,
        # so m * 10^k or m / 10^-k is one correctly rounded operation: the value strtod (and
        # np.loadtxt) gives for the token (Clinger's fast path).
        n = buf.shape[0]
        count = 0
        p = 0
        limit = 1 << 53
        while True:
            while p < n and (buf[p] == 32 or buf[p] == 10 or buf[p] == 9 or buf[p] == 13):
                p += 1
            if p >= n:
                return count
            neg = False
            if buf[p] == 45 or buf[p] == 43:  # - +
                neg = buf[p] == 45
                p += 1
            m = 0
            digits = 0
            frac = 0
            while p < n and 48 <= buf[p] <= 57:
                m = m * 10 + (buf[p] - 48)
                digits += 1
                if m >= limit:
                    return -1
                p += 1
            if p < n and buf[p] == 46:  # .
                p += 1
                while p < n and 48 <= buf[p] <= 57:
                    m = m * 10 + (buf[p] - 48)
                    digits += 1
                    frac += 1
                    if m >= limit:
                        return -1
                    p += 1
            if digits == 0:
                return -1
            e = 0
            if p < n and (buf[p] == 101 or buf[p] == 69):  # e E
                p += 1
                eneg = False
                if p < n and (buf[p] == 45 or buf[p] == 43):
                    eneg = buf[p] == 45
                    p += 1
                ed = 0
                while p < n and 48 <= buf[p] <= 57:
                    e = e * 10 + (buf[p] - 48)
                    ed += 1
                    if ed > 4:
                        return -1
                    p += 1
                if ed == 0:
                    return -1
                if eneg:
                    e = -e
            if p < n and not (buf[p] == 32 or buf[p] == 10 or buf[p] == 9 or buf[p] == 13):
                return -1  # a token that is not a plain decimal
            k = e - frac
            v = float(m)
            if m != 0:
                if 0 <= k <= 22:
                    v = v * pow10[k]
                elif -22 <= k < 0:
                    v = v / pow10[-k]
                else:
                    return -1
            out[count] = -v if neg else v
            count += 1

    @_jit
    def _axis_matrix(code, c, s):  # pragma: no cover - compiled
        # readers/kinematics.axis_rotations for one angle (code 0/1/2 = x/y/z): 9 entries, row-major
        if code == 0:
            return 1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c
        if code == 1:
            return c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c
        return c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0

    @_jit
    def _matmul3(a, b):  # pragma: no cover - compiled
        # a @ b (9-tuples, row-major), each entry (a0 b0 + a1 b1) + a2 b2: np.einsum's order, no FMA
        return ((a[0] * b[0] + a[1] * b[3]) + a[2] * b[6], (a[0] * b[1] + a[1] * b[4]) + a[2] * b[7],
                (a[0] * b[2] + a[1] * b[5]) + a[2] * b[8], (a[3] * b[0] + a[4] * b[3]) + a[5] * b[6],
                (a[3] * b[1] + a[4] * b[4]) + a[5] * b[7], (a[3] * b[2] + a[4] * b[5]) + a[5] * b[8],
                (a[6] * b[0] + a[7] * b[3]) + a[8] * b[6], (a[6] * b[1] + a[7] * b[4]) + a[8] * b[7],
                (a[6] * b[2] + a[7] * b[5]) + a[8] * b[8])

    @_jit
    def _bvh_fk_nb(values, parents, offsets, pos_cols, rot_slot, n_axes, axis_codes, cos, sin, out):  # pragma: no cover
        # readers/bvh.py _local_transforms + kinematics.forward_kinematics, frame by frame, with
        # the same operations in the same order (cos / sin come from numpy: bit-identical).
        # out: [F, J, 3] world positions in file units.
        F = values.shape[0]
        J = parents.shape[0]
        world = np.empty((J, 9))
        has_world = np.zeros(J, dtype=np.bool_)
        for n in range(F):
            for j in range(J):
                o0 = values[n, pos_cols[j, 0]] if pos_cols[j, 0] >= 0 else offsets[j, 0]
                o1 = values[n, pos_cols[j, 1]] if pos_cols[j, 1] >= 0 else offsets[j, 1]
                o2 = values[n, pos_cols[j, 2]] if pos_cols[j, 2] >= 0 else offsets[j, 2]
                r = rot_slot[j]
                loc = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
                if r >= 0:
                    loc = _axis_matrix(axis_codes[r, 0], cos[r, 0, n], sin[r, 0, n])
                    for a in range(1, n_axes[r]):
                        loc = _matmul3(loc, _axis_matrix(axis_codes[r, a], cos[r, a, n], sin[r, a, n]))
                p = parents[j]
                if p < 0 or not has_world[p]:
                    if p < 0:
                        out[n, j, 0] = o0
                        out[n, j, 1] = o1
                        out[n, j, 2] = o2
                    else:  # no rotation anywhere above: a plain translation
                        out[n, j, 0] = out[n, p, 0] + o0
                        out[n, j, 1] = out[n, p, 1] + o1
                        out[n, j, 2] = out[n, p, 2] + o2
                    wj = loc
                    has_world[j] = r >= 0
                else:
                    pw = (world[p, 0], world[p, 1], world[p, 2], world[p, 3], world[p, 4], world[p, 5],
                          world[p, 6], world[p, 7], world[p, 8])
                    out[n, j, 0] = out[n, p, 0] + ((pw[0] * o0 + pw[1] * o1) + pw[2] * o2)
                    out[n, j, 1] = out[n, p, 1] + ((pw[3] * o0 + pw[4] * o1) + pw[5] * o2)
                    out[n, j, 2] = out[n, p, 2] + ((pw[6] * o0 + pw[7] * o1) + pw[8] * o2)
                    wj = _matmul3(pw, loc) if r >= 0 else pw
                    has_world[j] = True
                for a in range(9):
                    world[j, a] = wj[a]
        return out

    @_jit_sum
    def _canonical_nb(q, x, out):  # pragma: no cover - compiled
        # q: [M] flattened weighted query rows; x: [N, M]; out[k] = sum |x[k] - q|
        M = q.shape[0]
        for k in range(x.shape[0]):
            acc = 0.0
            for m in range(M):
                acc += abs(x[k, m] - q[m])
            out[k] = acc
        return out


def pair_statistics(p: np.ndarray, vel: np.ndarray, acc: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """[P, 21] statistics (see signature._pair_statistics) from float32 [3, J, F] arrays."""
    out = np.empty((len(pairs), 21), dtype=np.float64)
    return _pair_statistics_nb(np.ascontiguousarray(p, dtype=np.float32), np.ascontiguousarray(vel, dtype=np.float32),
                               np.ascontiguousarray(acc, dtype=np.float32),
                               np.ascontiguousarray(pairs, dtype=np.int64), out)


def _slp_compile(dispatcher, args) -> None:
    """Compile `dispatcher` for `args` with LLVM's SLP vectoriser on (numba leaves it off by
    default, config.SLP_VECTORIZE): the band kernel's 24 independent per-lane sums are
    straight-line code, which only the SLP vectoriser turns into vector operations (~3x).
    Under numba's global compiler lock, so no other compilation sees the switch; a compiled or
    cached signature is used as it is."""
    from numba.core.compiler_lock import global_compiler_lock

    sig = tuple(_numba.typeof(a) for a in args)  # per signature: read-only arrays are another one
    if sig in dispatcher.overloads:
        return
    with global_compiler_lock:
        if sig in dispatcher.overloads:
            return
        old = _nconfig.SLP_VECTORIZE
        _nconfig.SLP_VECTORIZE = 1
        try:
            dispatcher.compile(sig)
        finally:
            _nconfig.SLP_VECTORIZE = old


def registered_costs(qw, qs, q_rank, q_run, xw, s, offsets, x_rank, x_run, window: int):
    """(m1 [N], m2 [N]) of distance._registered_core (want_args=False) for float64 rows."""
    n = offsets.shape[0] - 1
    f64 = np.float64
    args = (np.ascontiguousarray(qw, dtype=f64), np.ascontiguousarray(qs, dtype=f64),
            np.ascontiguousarray(q_rank, dtype=np.int64), np.ascontiguousarray(q_run, dtype=np.int64),
            np.ascontiguousarray(xw, dtype=f64), np.ascontiguousarray(s, dtype=f64),
            np.ascontiguousarray(offsets, dtype=np.int64), np.ascontiguousarray(x_rank, dtype=np.int64),
            np.ascontiguousarray(x_run, dtype=np.int64), int(window), np.empty(n), np.empty(n))
    # numba's typeof of the 12 arguments (to look the signature up) cost ~0.3 ms, a tenth of a
    # shortlisted query: this cheap key remembers what _slp_compile has already seen
    key = tuple((a.dtype.str, a.ndim, a.flags.writeable) if isinstance(a, np.ndarray) else type(a) for a in args)
    if key not in _REGISTERED_SEEN:
        _slp_compile(_registered_lanes_nb, args)
        _REGISTERED_SEEN.add(key)
    return _registered_lanes_nb(*args)


_REGISTERED_SEEN: set = set()  # also transforms/_shortlist_kernels.py's


def parse_decimals(data: bytes) -> np.ndarray | None:
    """The whitespace-separated numbers of `data` (float64, token order), exactly as np.loadtxt
    / float() read them, or None when `data` holds anything but plain decimals within the exact
    fast path (see _decimals_nb): the caller's general parser handles those."""
    buf = np.frombuffer(data, dtype=np.uint8)
    out = np.empty(buf.size // 2 + 1)
    k = _decimals_nb(buf, out, _POW10)
    return None if k < 0 else out[:k]


def bvh_forward_kinematics(values, parents, offsets, pos_cols, rot_slot, n_axes, axis_codes, cos, sin):
    """World positions [F, J, 3] (file units) of a BVH block: see readers/bvh.py _fk_compiled."""
    out = np.empty((values.shape[0], len(parents), 3))
    return _bvh_fk_nb(np.ascontiguousarray(values, dtype=np.float64), np.asarray(parents, dtype=np.int64),
                      np.ascontiguousarray(offsets, dtype=np.float64), np.ascontiguousarray(pos_cols, dtype=np.int64),
                      np.asarray(rot_slot, dtype=np.int64), np.asarray(n_axes, dtype=np.int64),
                      np.ascontiguousarray(axis_codes, dtype=np.int64), np.ascontiguousarray(cos, dtype=np.float64),
                      np.ascontiguousarray(sin, dtype=np.float64), out)


def canonical_l1(q: np.ndarray, x: np.ndarray) -> np.ndarray:
    """sum_m |x[k, m] - q[m]| for every k (float64 [N])."""
    out = np.empty(x.shape[0])
    return _canonical_nb(np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(x, dtype=np.float64), out)
