"""The format registry (transforms/readers/formats.py) is the one place formats are declared."""

from __future__ import annotations

import numpy as np
import pytest

from mocap_retrieval.transforms import readers
from mocap_retrieval.transforms.readers import formats


def test_every_format_has_an_importable_reader():
    for spec in formats.FORMATS:
        fn = readers._reader(spec.name)
        assert callable(fn), spec
        for ext in spec.extensions:
            assert formats.format_for_name("a/B" + ext.upper()) == spec.name
    assert formats.CLIP_FORMATS == tuple(sorted(s.name for s in formats.FORMATS))
    assert formats.SIBLING_SUFFIXES == (".asf", ".urdf")
    assert formats.needs_siblings("x/walk.AMC") and formats.needs_siblings("humanoid3d_walk.txt")
    assert not formats.needs_siblings("a.bvh") and not formats.needs_siblings("skel.asf")


def test_a_format_added_in_the_registry_is_read(monkeypatch, tmp_path):
    """One FormatSpec line (plus its reader) makes a new extension readable everywhere."""
    spec = formats.FormatSpec("npy_alias", (".mynpy",), "arrays:read_array")
    monkeypatch.setattr(formats, "FORMATS", formats.FORMATS + (spec,))
    monkeypatch.setitem(formats._BY_EXTENSION, ".mynpy", spec)
    monkeypatch.setitem(formats._BY_NAME, "npy_alias", spec)
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(0, 0.01, (40, 5, 3)), axis=0)
    path = tmp_path / "clip.mynpy"
    np.save(open(path, "wb"), x)
    m = readers.read_motion(path)
    assert m.positions.shape == (40, 5, 3)
    assert formats.is_clip_name("clip.mynpy")


@pytest.mark.parametrize("name, metres", [("mm", 0.001), (" CM ", 0.01), ("Millimeters", 0.001), ("in", 0.0254),
                                          ("inch", 0.0254), ("ft", 0.3048), ("m", 1.0), ("metres", 1.0)])
def test_one_units_table(name, metres):
    assert formats.unit_scale(name) == metres


def test_unknown_units_are_none():
    assert formats.unit_scale("furlong") is None and formats.unit_scale("") is None and formats.unit_scale(None) is None
