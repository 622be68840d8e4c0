"""Compiled (numba) forward kinematics of Acclaim ASF/AMC clips (readers/asf_amc.py).

    amc_forward_kinematics(parents, rot_slot, n_axes, axis_codes, cos, sin, c, c_t, bone_vec, root_t)
        -> positions [3, J, F] in ASF units

Bit for bit read_amc's numpy path (checked in tests/test_reader_kernels.py on every shared
AMC): per frame, a bone's rotation stack M = R(order[0]) R(order[1]) ... from numpy's cos / sin
(computed by the caller exactly as kinematics.axis_rotations does), C M C^T, the parent's world
rotation times that (a bone without rotation dofs inherits its parent's), and the bone end
parent_end + W (length * direction); every 3x3 product and 3-term sum in np.einsum's order
(_kernels._matmul3: (a0 b0 + a1 b1) + a2 b2, no fused multiply-add). Index 0 is the root: its
end is the AMC translation, its rotation C_root M_root C_root^T (identity M without rotation
dofs, as euler_matrices("")). Selection follows _kernels.enabled(); cached like _kernels.
"""

from __future__ import annotations

import numpy as np

from . import _kernels

__all__ = ["amc_forward_kinematics"]

if _kernels.available():
    from ._kernels import _axis_matrix, _matmul3

    @_kernels._jit
    def _amc_fk_nb(parents, rot_slot, n_axes, axis_codes, cos, sin, c, c_t, bone_vec, root_t, out):  # pragma: no cover
        J = parents.shape[0]
        F = root_t.shape[0]
        world = np.empty((J, 9))
        for n in range(F):
            for j in range(J):
                r = rot_slot[j]
                local = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
                if r >= 0:
                    if n_axes[r] > 0:
                        m = _axis_matrix(axis_codes[r, 0], cos[r, 0, n], sin[r, 0, n])
                        for a in range(1, n_axes[r]):
                            m = _matmul3(m, _axis_matrix(axis_codes[r, a], cos[r, a, n], sin[r, a, n]))
                    else:
                        m = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
                    cj = (c[j, 0], c[j, 1], c[j, 2], c[j, 3], c[j, 4], c[j, 5], c[j, 6], c[j, 7], c[j, 8])
                    ctj = (c_t[j, 0], c_t[j, 1], c_t[j, 2], c_t[j, 3], c_t[j, 4], c_t[j, 5], c_t[j, 6], c_t[j, 7],
                           c_t[j, 8])
                    local = _matmul3(_matmul3(cj, m), ctj)
                p = parents[j]
                if p < 0:
                    wj = local
                    out[0, j, n] = root_t[n, 0]
                    out[1, j, n] = root_t[n, 1]
                    out[2, j, n] = root_t[n, 2]
                else:
                    pw = (world[p, 0], world[p, 1], world[p, 2], world[p, 3], world[p, 4], world[p, 5],
                          world[p, 6], world[p, 7], world[p, 8])
                    wj = _matmul3(pw, local) if r >= 0 else pw
                    b0, b1, b2 = bone_vec[j, 0], bone_vec[j, 1], bone_vec[j, 2]
                    out[0, j, n] = out[0, p, n] + ((wj[0] * b0 + wj[1] * b1) + wj[2] * b2)
                    out[1, j, n] = out[1, p, n] + ((wj[3] * b0 + wj[4] * b1) + wj[5] * b2)
                    out[2, j, n] = out[2, p, n] + ((wj[6] * b0 + wj[7] * b1) + wj[8] * b2)
                for a in range(9):
                    world[j, a] = wj[a]
        return out


def amc_forward_kinematics(parents, rot_slot, n_axes, axis_codes, cos, sin, c, c_t, bone_vec, root_t) -> np.ndarray:
    """Joint positions [3, J, F] (ASF units) of an AMC clip; see the module docstring.

    Args:
        parents: int [J]; -1 for the root (index 0), else the parent's index (< j).
        rot_slot: int [J]; the joint's row in cos / sin / n_axes / axis_codes, -1 for a bone
            without rotation dofs (it inherits its parent's world rotation; never the root).
        n_axes: int [R] rotation axes per slot (0: identity, the root only).
        axis_codes: int [R, 3] axes in product order (0/1/2 = x/y/z).
        cos, sin: float64 [R, 3, F] of each axis angle, from numpy.
        c, c_t: float64 [J, 9] the constant axis rotation C and its transpose, row-major.
        bone_vec: float64 [J, 3] length * direction (unused for the root).
        root_t: float64 [F, 3] the root translation.
    """
    root_t = np.ascontiguousarray(root_t, dtype=np.float64)
    out = np.empty((3, len(parents), root_t.shape[0]))
    i64, f64 = np.int64, np.float64
    return _amc_fk_nb(np.asarray(parents, dtype=i64), np.asarray(rot_slot, dtype=i64), np.asarray(n_axes, dtype=i64),
                      np.ascontiguousarray(axis_codes, dtype=i64), np.ascontiguousarray(cos, dtype=f64),
                      np.ascontiguousarray(sin, dtype=f64), np.ascontiguousarray(c, dtype=f64),
                      np.ascontiguousarray(c_t, dtype=f64), np.ascontiguousarray(bone_vec, dtype=f64), root_t, out)
