"""The compiled ASF/AMC path (number parse via _kernels.parse_decimals, forward kinematics in
transforms/_reader_kernels.py) gives read_amc's numpy-path Motion bit for bit: every shared
HDM05 clip, and synthetic skeletons with a bone without rotation dofs, a root without
rotations, translation dofs, radians, exponents in the numbers and ragged frames."""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest

from mocap_retrieval.transforms import _kernels
from mocap_retrieval.transforms.motion import MotionError
from mocap_retrieval.transforms.readers import read_motion, read_motion_bytes

needs_numba = pytest.mark.skipif(not _kernels.available(), reason="numba is not installed: only the numpy path exists")


def _both(monkeypatch, read):
    out = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_kernels.ENV, mode)
        try:
            out[mode] = read()
        except MotionError as exc:
            out[mode] = (exc.kind, exc.message)
    return out["numpy"], out["numba"]


def _same_motion(a, b):
    if isinstance(a, tuple) or isinstance(b, tuple):
        assert a == b
        return
    assert a.positions.dtype == b.positions.dtype == np.float32
    assert a.positions.tobytes() == b.positions.tobytes()
    assert (a.joint_names, a.parents, a.fps, a.notes, a.unit_scale) == (b.joint_names, b.parents, b.fps, b.notes, b.unit_scale)


@needs_numba
def test_every_shared_amc_bit_identical(monkeypatch, mocap_dir):
    files = sorted(glob.glob(os.path.join(mocap_dir, "hdm05", "*", "*.amc")))
    if not files:
        pytest.skip(f"no AMC files under {mocap_dir}")
    for f in files:
        _same_motion(*_both(monkeypatch, lambda: read_motion(f)))


_ASF = b"""# test skeleton
:version 1.10
:name T
:units
  mass 1.0
  length 0.45
  angle %(angle)s
:root
   order %(root_order)s
   axis ZYX
   position 0 0 0
   orientation 10 -20 30
:bonedata
  begin
     id 1
     name up
     direction 0.6 0.8 0
     length 9
     axis 5 10 -15 XZY
    dof rz rx ry
  end
  begin
     id 2
     name fixed
     direction 1 0 0
     length 4.5
     axis 0 0 90 XYZ
  end
  begin
     id 3
     name tip
     direction 0 0 1
     length 3
     axis 30 0 0 YXZ
    dof ry tx
  end
  begin
     id 4
     name side
     direction 0 -1 0
     length 2
     axis 0 45 0 XYZ
    dof rx rz
  end
:hierarchy
  begin
    root up side
    up fixed
    fixed tip
  end
"""


def _amc(frames: int, root_dofs: int, units: bytes = b":DEGREES", exp: bool = False) -> bytes:
    rng = np.random.default_rng(frames + root_dofs)
    lines = [b":FULLY-SPECIFIED", units]
    for f in range(1, frames + 1):
        vals = lambda n: " ".join((f"{v:.3e}" if exp else f"{v:.6f}") for v in rng.uniform(-90, 90, n))  # noqa: E731
        lines += [str(f).encode(), f"root {vals(root_dofs)}".encode(), f"up {vals(3)}".encode(),
                  f"tip {vals(2)}".encode(), f"side {vals(2)}".encode()]
    return b"\n".join(lines) + b"\n"


def _opener(files):
    def open_sibling(name):
        if name not in files:
            raise MotionError("missing_sibling", f"{name} not found")
        return files[name]

    open_sibling.list = lambda: sorted(files)
    return open_sibling


@needs_numba
@pytest.mark.parametrize("root_order,angle,units,exp", [
    ("TX TY TZ RZ RX RY", "deg", b":DEGREES", False),
    ("TX TY TZ", "deg", b":DEGREES", False),  # a root without rotations: identity M
    ("RY TX RX TZ", "rad", b":RADIANS", False),
    ("TX TY TZ RX RY RZ", "deg", b":DEGREES", True),  # exponents: numpy's parse, not the fast one
])  # fmt: skip
def test_synthetic_skeletons_bit_identical(monkeypatch, root_order, angle, units, exp):
    asf = _ASF % {b"angle": angle.encode(), b"root_order": root_order.encode()}
    files = {"T.asf": asf}
    data = _amc(40, len(root_order.split()), units, exp)
    a, b = _both(monkeypatch, lambda: read_motion_bytes(data, "T_01_120.amc", open_sibling=_opener(files)))
    _same_motion(a, b)
    assert not isinstance(a, tuple) and a.joint_names == ("root", "up", "side", "fixed", "tip")
    assert any("ignored non-rotational dofs" in n for n in a.notes)
    lines = data.split(b"\n")
    ragged = b"\n".join(ln for i, ln in enumerate(lines) if not (ln.startswith(b"side") and i < 20))  # frames differ
    _same_motion(*_both(monkeypatch, lambda: read_motion_bytes(ragged, "T_01_120.amc", open_sibling=_opener(files))))


@needs_numba
def test_bad_numbers_same_error_on_both_paths(monkeypatch):
    asf = _ASF % {b"angle": b"deg", b"root_order": b"TX TY TZ RX RY RZ"}
    data = _amc(5, 6)
    bad = data.replace(b"tip ", b"tip abc ", 1)
    for d in (data, bad, data.replace(b"tip ", b"tip 1_5 ", 1)):
        _same_motion(*_both(monkeypatch, lambda: read_motion_bytes(d, "T_01_120.amc", open_sibling=_opener({"T.asf": asf}))))
