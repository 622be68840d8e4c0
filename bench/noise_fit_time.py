"""What the index job's degraded-view noise term costs (transforms/metric.degraded_noise_pairs).

The labelled clips of ``shared/data/mocap/manifest.csv`` stand for an index's labelled rows: the
product's deterministic sample of at most NoiseOptions.max_clips of them is read back from the
files with the product's own reader (no bench cache), its degraded views made and their canonical
signatures computed, exactly as `index --metric auto` does; the wall time and CPU time of that
step, and of the metric fit with and without the pairs, are printed (one process, one thread).

    python bench/noise_fit_time.py [--shared DIR] [--cache DIR] [--max-clips N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, default_shared  # noqa: E402


def main(argv=None) -> int:
    from _clips import cached_signatures, read_manifest

    from mocap_retrieval.transforms.degrade import NoiseOptions
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE, degraded_noise_pairs, feature_matrix, fit_metric
    from mocap_retrieval.transforms.signature import Signature

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None, help="bench cache (clean signatures only; the timed step reads files)")
    ap.add_argument("--max-clips", type=int, default=None)
    args = ap.parse_args(argv)
    shared, cache = Path(args.shared), cache_dir(args.cache)
    noise = DEFAULT_NOISE or NoiseOptions()
    if args.max_clips is not None:
        noise = NoiseOptions(**{**noise.__dict__, "max_clips": args.max_clips})
    rows = read_manifest(shared)
    sigs = cached_signatures(shared, rows, cache, "canonical")
    have = [i for i, s in enumerate(sigs) if isinstance(s, Signature)]
    x = feature_matrix([sigs[i] for i in have])
    labels = [rows[i]["label"] for i in have]
    paths = [str(shared / "data/mocap" / rows[i]["path"]) for i in have]
    print(f"{len(have)} labelled clips with a canonical signature; noise {noise}")
    t0, c0 = time.perf_counter(), time.process_time()
    pairs, info = degraded_noise_pairs(x, paths, noise)
    t1, c1 = time.perf_counter(), time.process_time()
    fit_metric(x, labels)
    t2, c2 = time.perf_counter(), time.process_time()
    fit_metric(x, labels, noise=pairs, noise_weight=noise.weight)
    t3, c3 = time.perf_counter(), time.process_time()
    print(f"noise pairs: {info}")
    print(f"  read + degrade + signatures: {t1 - t0:.1f} s wall, {c1 - c0:.1f} s CPU "
          f"({1000 * (c1 - c0) / max(info['clips'], 1):.0f} ms CPU per clip)")
    print(f"  metric fit without the pairs: {t2 - t1:.1f} s wall, {c2 - c1:.1f} s CPU; with them: "
          f"{t3 - t2:.1f} s wall, {c3 - c2:.1f} s CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
