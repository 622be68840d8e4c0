"""Compiled (numba) preparation of the signature's curves: positions and their first and
second time derivatives in the component-first float32 layout _pair_statistics uses.

    derivatives(x, dt) -> (p, vel, acc)   float32 [3, J, F] each, from float64 x [F, J, 3]

Bit for bit what signature._pair_statistics computes with numpy (checked in
tests/test_signature_kernels.py): np.gradient(., dt, axis=2) twice on the float64 array
(interior (f[i+1] - f[i-1]) / (2 dt), ends (f[1] - f[0]) / dt and (f[-1] - f[-2]) / dt,
acceleration from the float64 velocity), then each cast to float32; one pass, no [3, J, F]
float64 temporaries. Selection follows _kernels.enabled(); cached like _kernels.
"""

from __future__ import annotations

import numpy as np

from . import _kernels

__all__ = ["derivatives"]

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
