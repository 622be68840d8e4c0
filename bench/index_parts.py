"""The index pipeline's parts that issue 12's last stop cut, each timed side by side on the same
clips (best of --repeats, CPU seconds, one thread): the compiled path's kernel against the numpy
path it replaces (shape function: scipy's MST + shortest paths; derivatives: np.gradient twice +
casts; shape histogram: np.histogram; ASF/AMC read), the TRC read with its blank-cell regex
run on every file (as before) and only where a blank cell is, the Parquet write of the signature rows with
pyarrow's defaults against the sink's (no dictionary / statistics on float lists), and the
commit's normalization of the written table.

    python bench/index_parts.py [--clips 200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import glob
import io
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import default_shared, load_average  # noqa: E402
from index_throughput import _files  # noqa: E402


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def _both(label: str, fn, repeats: int, unit: str) -> None:
    from mocap_retrieval.transforms import _kernels

    times = {}
    for mode in ("numpy", "numba"):
        os.environ[_kernels.ENV] = mode
        fn()  # first call: cache loads, imports
        times[mode] = _best(fn, repeats)
    os.environ[_kernels.ENV] = "auto"
    print(f"{label:46s} numpy path {times['numpy']:7.3f} s   compiled {times['numba']:7.3f} s   "
          f"{times['numpy'] / max(times['numba'], 1e-9):6.1f}x   ({unit})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    mocap = Path(args.shared) / "data" / "mocap"
    if not mocap.is_dir():
        print(f"no shared data at {mocap}", file=sys.stderr)
        return 1
    from mocap_retrieval.schemas.signatures import config_names
    from mocap_retrieval.transforms import signature as sg
    from mocap_retrieval.transforms.readers import read_motion
    from mocap_retrieval.transforms.rows import LabelInfo, Provenance, signature_row

    files = _files(mocap, args.clips)
    print(f"{len(files)} files from {mocap}; load average {load_average()}")
    motions = [read_motion(f) for f in files]
    # the inputs of each part, prepared once, as compute_signature prepares them
    prepared = []
    for m in motions:
        for name in config_names():
            cfg = sg._resolve(name)
            if cfg.layout == "canonical":
                continue  # its 16 points need the names; the all-point configurations suffice here
            x, fps = sg.prepare_positions(sg._fill_nan(m.positions), m.fps, cfg, m.root)
            if x.shape[0] < sg.MIN_FRAMES:
                continue
            pairs = np.stack(np.triu_indices(x.shape[1], k=1), axis=1).astype(np.int32)
            stats = sg._pair_statistics(x, fps, pairs, cfg.pair_chunk_elements)
            w = stats[:, sg._D_STD - 1]
            s = sg._shape_function(w, pairs, x.shape[1], cfg.weight_floor_m)
            prepared.append((x, fps, pairs, w, s, cfg))
    n = len(prepared)
    _both("shape function (MST + tree paths)", lambda: [sg._shape_function(w, p, x.shape[1], c.weight_floor_m)
                                                     for x, _, p, w, _, c in prepared], args.repeats, f"{n} signatures")

    def derivs():
        from mocap_retrieval.transforms import _kernels

        for x, fps, *_ in prepared:
            if _kernels.enabled():
                from mocap_retrieval.transforms._signature_kernels import derivatives

                derivatives(x, 1.0 / fps)
            else:
                p = np.ascontiguousarray(np.transpose(x, (2, 1, 0)))
                v = np.gradient(p, 1.0 / fps, axis=2)
                a = np.gradient(v, 1.0 / fps, axis=2)
                p.astype(np.float32), v.astype(np.float32), a.astype(np.float32)

    _both("derivatives (positions, velocity, acceleration)", derivs, args.repeats, f"{n} signatures")

    def hists():
        from mocap_retrieval.transforms import _kernels

        for *_, s, c in prepared:
            if _kernels.enabled():
                from mocap_retrieval.transforms._signature_kernels import unit_histogram

                unit_histogram(s, c.histogram_bins)
            else:
                np.histogram(s, bins=c.histogram_bins, range=(0.0, 1.0))

    _both("shape histogram", hists, args.repeats, f"{n} signatures")
    amc = [f for f in files if f.endswith(".amc")]
    if amc:
        _both("ASF/AMC read + forward kinematics", lambda: [read_motion(f) for f in amc], args.repeats, f"{len(amc)} clips")

    trc = [f for f in files if f.endswith(".trc")]
    if trc:
        from mocap_retrieval.transforms.readers import trc as trc_reader

        check = trc_reader._has_empty_cell
        t_check = _best(lambda: [read_motion(f) for f in trc], args.repeats)
        trc_reader._has_empty_cell = lambda body: True  # the blank-cell regex on every file, as before
        try:
            t_always = _best(lambda: [read_motion(f) for f in trc], args.repeats)
        finally:
            trc_reader._has_empty_cell = check
        print(f"{'TRC read':46s} regex always {t_always:7.3f} s   only with a blank cell {t_check:7.3f} s   "
              f"{t_always / max(t_check, 1e-9):6.1f}x   ({len(trc)} clips)")

    import pyarrow as pa
    import pyarrow.parquet as pq

    from mocap_retrieval.schemas.tables import schema_with_metadata, signature_schema
    from mocap_retrieval.transforms.normalization import normalization_from_tables
    from mocap_retrieval.transforms.sinks import TableSpec, _parquet_bytes, _write_options

    spec = TableSpec("signatures", schema_with_metadata(signature_schema(), "signatures", signature_version="x"))
    rows = []
    for f, m in zip(files, motions):
        prov = Provenance(source_path=f, container_path=f, container_size=1, container_mtime=0.0, content_hash=f"h{len(rows)}")
        try:
            rows.append(signature_row(m, prov, LabelInfo(), __import__("datetime").datetime(2026, 1, 1, tzinfo=__import__("datetime").timezone.utc)))
        except Exception:
            pass
    table = pa.Table.from_pylist([{k: r.get(k) for k in spec.schema.names} for r in rows], schema=spec.schema)

    def default_write():
        buf = io.BytesIO()
        pq.write_table(table, buf)
        return buf.getvalue()

    def sink_write():
        buf = io.BytesIO()
        pq.write_table(table, buf, **_write_options(spec.schema))
        return buf.getvalue()

    t_default, t_ours = _best(default_write, args.repeats), _best(sink_write, args.repeats)
    same = pq.read_table(io.BytesIO(_parquet_bytes(rows, spec))).equals(pq.read_table(io.BytesIO(default_write())))
    print(f"{'Parquet write of the signature rows':46s} pyarrow defaults {t_default:7.3f} s ({len(default_write()) / 1e6:.1f} MB)   "
          f"sink's options {t_ours:7.3f} s ({len(sink_write()) / 1e6:.1f} MB)   {t_default / max(t_ours, 1e-9):.1f}x   "
          f"same table read back: {same}   ({len(rows)} rows)")
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "signatures.parquet")
        with open(path, "wb") as f:
            f.write(_parquet_bytes(rows, spec))
        normalization_from_tables([path])
        print(f"{'commit normalization of that table':46s} {_best(lambda: normalization_from_tables([path]), args.repeats):7.3f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
