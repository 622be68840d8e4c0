"""The learned metric's file: `metric-<generation>.npz` beside the normalization of the same
generation, read and written through apache_beam FileSystems (any Beam filesystem).

An npz of the metric's arrays (float64; the reference embeddings float32) and a JSON `meta`: the
format version (`METRIC_FORMAT_VERSION`), the signature kind and version it was fitted on, its
feature transform, the generation it belongs to, its fitting info and a sha256 of its arrays
(`Metric.checksum`). `metric_from_bytes` / `load_metric` refuse another format, another
signature version, another generation or a checksum that does not match (MetricError).
"""

from __future__ import annotations

import io
import json

import numpy as np

from .metric import Metric, MetricError
from .signature import SIGNATURE_FORMAT_VERSION

__all__ = ["METRIC_FORMAT_VERSION", "READABLE_FORMATS", "metric_path", "metric_bytes", "metric_from_bytes",
           "save_metric", "load_metric"]

METRIC_FORMAT_VERSION = "mocap-metric/2"  # /2: the optional reference embeddings (query expansion)
READABLE_FORMATS = ("mocap-metric/1", METRIC_FORMAT_VERSION)  # a /1 file has no reference: no expansion


def metric_path(directory: str, generation: str) -> str:
    from apache_beam.io.filesystems import FileSystems

    return FileSystems.join(directory, f"metric-{generation}.npz")


def metric_bytes(metric: Metric, generation: str | None = None) -> bytes:
    meta = {
        "format": METRIC_FORMAT_VERSION,
        "signature": metric.signature,
        "signature_version": metric.signature_version,
        "transform": metric.transform,
        "checksum": metric.checksum(),
        "generation": generation,
        "info": metric.info,
    }
    buf = io.BytesIO()
    np.savez(buf, meta=np.asarray(json.dumps(meta, sort_keys=True)),
             **{k: np.ascontiguousarray(v, dtype="<f4" if k == "reference" else "<f8")
                for k, v in metric.arrays().items()})
    return buf.getvalue()


def metric_from_bytes(data: bytes, expect_generation: str | None = None) -> Metric:
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in ("mean", "std", "projection", "center")}
        arrays["reference"] = z["reference"] if "reference" in z.files else None
    except MetricError:
        raise
    except Exception as exc:
        raise MetricError(f"not a metric file: {exc}") from None
    if meta.get("format") not in READABLE_FORMATS:
        raise MetricError(f"metric format {meta.get('format')!r}, this version reads {' / '.join(READABLE_FORMATS)}")
    if meta.get("signature_version") != SIGNATURE_FORMAT_VERSION:
        raise MetricError(f"metric fitted on signatures {meta.get('signature_version')!r}, the index has "
                          f"{SIGNATURE_FORMAT_VERSION!r}: re-index with --labels to refit")
    if expect_generation is not None and meta.get("generation") not in (None, expect_generation):
        raise MetricError(f"metric of generation {meta.get('generation')!r}, the table is {expect_generation!r}")
    m = Metric(**arrays, transform=meta.get("transform", "none"), signature=meta.get("signature", "canonical"),
               signature_version=meta["signature_version"], info=meta.get("info", {}))
    if m.checksum() != meta.get("checksum"):
        raise MetricError("metric checksum does not match its contents (corrupt or edited file)")
    return m


def save_metric(metric: Metric, path: str, generation: str | None = None) -> None:
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.create(path) as f:
        f.write(metric_bytes(metric, generation))


def load_metric(path: str, expect_generation: str | None = None) -> Metric:
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(path) as f:
        return metric_from_bytes(f.read(), expect_generation)
