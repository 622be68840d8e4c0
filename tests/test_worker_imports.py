"""What a fresh worker process loads: the index and match paths import no video runtime, and a
process that only ranks never loads scipy.ndimage / scipy.sparse (signature.py imports them where
a signature is computed: ~0.3-0.6 s per worker process)."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("cv2", "onnxruntime", "scipy.ndimage", "scipy.sparse")


def _loaded_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys, json\nprint(json.dumps(sorted(sys.modules)))"],
        capture_output=True, text=True, check=True, timeout=120)
    return set(json.loads(out.stdout.strip().splitlines()[-1]))


def test_match_and_index_modules_import_no_heavy_module():
    mods = _loaded_after("import mocap_retrieval.transforms.query, mocap_retrieval.transforms.index, "
                         "mocap_retrieval.pipelines.index, mocap_retrieval.pipelines.query, mocap_retrieval.transforms.store")
    assert not [m for m in HEAVY if m in mods]


_SIGN = (
        "import numpy as np\n"
        "from mocap_retrieval.transforms.motion import Motion\n"
        "from mocap_retrieval.transforms.signature import compute_signatures\n"
        "x = np.cumsum(np.random.default_rng(0).normal(size=(90, 6, 3)) * 0.01, axis=0).astype(np.float32)\n"
        "m = Motion(positions=x, fps=30.0, joint_names=tuple(f'j{i}' for i in range(6)), root=0)\n"
        "sigs = compute_signatures(m, ('paper', 'generic'))\n"
        "assert not any(isinstance(v, Exception) for v in sigs.values()), sigs\n")


def test_computing_a_signature_loads_scipy_where_it_is_used():
    mods = _loaded_after("import os\nos.environ['MOCAP_RETRIEVAL_KERNELS'] = 'numpy'\n" + _SIGN)
    assert "scipy.ndimage" in mods and "scipy.sparse.csgraph" in mods
    assert "cv2" not in mods and "onnxruntime" not in mods


def test_the_compiled_path_needs_no_scipy_csgraph():
    """The compiled shape function (transforms/_graph_kernels.py) replaces scipy's MST and
    shortest paths: a worker on the compiled path never imports scipy.sparse.csgraph."""
    from mocap_retrieval.transforms import _kernels

    if not _kernels.available():
        import pytest

        pytest.skip("numba is not installed: only the scipy path exists")
    mods = _loaded_after("import os\nos.environ['MOCAP_RETRIEVAL_KERNELS'] = 'numba'\n" + _SIGN)
    assert "scipy.sparse.csgraph" not in mods
