"""Compiled (numba) preparation of the signature's curves: positions and their first and
second time derivatives in the component-first float32 layout _pair_statistics uses.

    derivatives(x, dt) -> (p, vel, acc)   float32 [3, J, F] each, from float64 x [F, J, 3]
    unit_histogram(s, bins) -> counts      np.histogram(s, bins, range=(0, 1))[0]

Bit for bit what signature._pair_statistics computes with numpy (checked in
tests/test_signature_kernels.py): np.gradient(., dt, axis=2) twice on the float64 array
(interior (f[i+1] - f[i-1]) / (2 dt), ends (f[1] - f[0]) / dt and (f[-1] - f[-2]) / dt,
acceleration from the float64 velocity), then each cast to float32; one pass, no [3, J, F]
float64 temporaries. The shape distribution's histogram: numpy's equal-bin algorithm (the
same index arithmetic, the same +-1 corrections against np.linspace's edges, values outside
[0, 1], NaN and inf left out), without its per-call Python overhead (~0.1 ms).
Selection follows _kernels.enabled(); cached like _kernels.
"""

from __future__ import annotations

import numpy as np

from . import _kernels

__all__ = ["derivatives", "unit_histogram"]

if _kernels.available():

    @_kernels._jit
    def _derivatives_nb(x, dt, p, vel, acc, v, a):  # pragma: no cover - compiled
        frames, joints = x.shape[0], x.shape[1]
        two_dt = 2.0 * dt
        last = frames - 1
        for c in range(3):
            for j in range(joints):
                v[0] = (x[1, j, c] - x[0, j, c]) / dt
                for i in range(1, last):
                    v[i] = (x[i + 1, j, c] - x[i - 1, j, c]) / two_dt
                v[last] = (x[last, j, c] - x[last - 1, j, c]) / dt
                a[0] = (v[1] - v[0]) / dt
                for i in range(1, last):
                    a[i] = (v[i + 1] - v[i - 1]) / two_dt
                a[last] = (v[last] - v[last - 1]) / dt
                for i in range(frames):
                    p[c, j, i] = np.float32(x[i, j, c])
                    vel[c, j, i] = np.float32(v[i])
                    acc[c, j, i] = np.float32(a[i])


    @_kernels._jit
    def _unit_histogram_nb(a, edges, nbins, out):  # pragma: no cover - compiled
        # numpy.histogram's uniform-bin path with range (0.0, 1.0): first_edge 0, last_edge 1
        for k in range(nbins):
            out[k] = 0
        for x in a:
            if x >= 0.0 and x <= 1.0:
                i = int(((x - 0.0) / 1.0) * nbins)
                if i == nbins:
                    i -= 1
                if x < edges[i]:
                    i -= 1
                if x >= edges[i + 1] and i != nbins - 1:
                    i += 1
                out[i] += 1
        return out


_EDGES: dict = {}


def unit_histogram(s: np.ndarray, bins: int) -> np.ndarray:
    """np.histogram(s, bins=bins, range=(0.0, 1.0))[0], the same counts (np.intp).

    Args:
        s: float64 values.
        bins: number of equal bins on [0, 1].
    """
    if bins not in _EDGES:
        _EDGES[bins] = np.linspace(0.0, 1.0, bins + 1, endpoint=True, dtype=np.float64)
    return _unit_histogram_nb(np.ascontiguousarray(s, dtype=np.float64), _EDGES[bins], int(bins),
                              np.empty(bins, dtype=np.intp))


def derivatives(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(positions, velocities, accelerations), float32 [3, J, F], of x (see the module doc).

    Args:
        x: float64 [F, J, 3] positions, F >= 2.
        dt: seconds per frame.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    frames, joints = x.shape[0], x.shape[1]
    if frames < 2:
        raise ValueError("derivatives need at least two frames")
    out = [np.empty((3, joints, frames), dtype=np.float32) for _ in range(3)]
    _derivatives_nb(x, float(dt), out[0], out[1], out[2], np.empty(frames), np.empty(frames))
    return out[0], out[1], out[2]
