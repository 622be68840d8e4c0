"""The `fit-weights` job: learn the 22 feature weights W of a retrieval configuration on the
labelled clips of an index (Beam-free; reads the signature table directly).

    run_fit_weights(index_dir, labels_csv, output_json, config="default") -> dict

Objective (transforms/weights.py): leave-one-performer-out macro MAP on the index's own labelled
clips: each performer's clips in turn are the queries and the other performers' clips the
index, with the per-feature scale from that fold's index only. Nothing outside the index is
read, so the result is honest only for evaluation queries that are NOT in this index (fit on
training clips, evaluate elsewhere).

Labels and performers come from the labels CSV (matched by file name, as `index --labels`
does); where the CSV has no row (or no performer) for a clip, the table's own label / performer
columns are used. A clip without a label is left out; a clip without a performer too (it
cannot be assigned to a fold).

For the default configuration the primary ("canonical") weights are fitted on the clips that
have a canonical signature; the fallback ("generic", registered) weights are fitted too when
`fit_fallback` is True, or "auto" and some labelled clip lacks the canonical signature (the
fallback is then actually used for that archive). The registered fit is an approximation
(registration fixed at the starting weights, see transforms/weights.py).

The JSON written is what `pipelines.query.load_weights` reads ("config", "weights",
"fallback_weights") plus the fit's provenance.
"""

from __future__ import annotations

import datetime
import json
from collections import Counter

from apache_beam.io.filesystems import FileSystems

from mocap_retrieval.transforms.retrieval import DEFAULT_WEIGHTS, PAPER_WEIGHTS, resolve_config
from mocap_retrieval.transforms.rows import lookup_label, signature_from_row
from mocap_retrieval.transforms.signature import FEATURE_NAMES, SIGNATURE_FORMAT_VERSION
from mocap_retrieval.transforms.weights import DEFAULT_GRID, fit_weights

from ..transforms import tables
from .index import load_labels

__all__ = ["run_fit_weights", "WEIGHTS_FORMAT_VERSION"]

WEIGHTS_FORMAT_VERSION = "mocap-weights/1"

_COLUMNS = ["clip_id", "source_path", "label", "performer", "dataset", "signature_version",
            "paper_rows", "paper_features", "paper_histogram",
            "generic_rows", "generic_features", "generic_histogram",
            "canonical_rows", "canonical_features", "canonical_histogram"]  # fmt: skip


def _labelled_rows(index_dir: str, labels_csv: str | None) -> list[dict]:
    table = tables.read_table(index_dir, "signatures")
    cols = [c for c in _COLUMNS if c in table.column_names]
    rows = table.select(cols).to_pylist()
    labels = load_labels(labels_csv) if labels_csv else None
    out = []
    for r in sorted(rows, key=lambda r: (r["source_path"], r["clip_id"])):
        info = lookup_label(labels, r["source_path"])
        label = info.label or r.get("label")
        performer = info.performer or r.get("performer")
        if not label or not performer:
            continue
        out.append({**r, "_label": label, "_performer": performer, "_dataset": info.dataset or r.get("dataset")})
    return out


def _fit_one(rows, signature: str, cfg, grid, rounds, initial, average):
    sigs, labels, groups = [], [], []
    for r in rows:
        s = signature_from_row(r, signature)
        if s is None:
            continue
        sigs.append(s)
        labels.append(r["_label"])
        groups.append(r["_performer"])
    if len(set(groups)) < 2:
        raise ValueError(f"fitting {signature!r} weights needs labelled clips of at least two performers "
                         f"(have {len(set(groups))})")
    res = fit_weights(sigs, labels, groups, cfg, grid=grid, rounds=rounds, initial=initial, average=average)
    res["label_counts"] = dict(sorted(Counter(labels).items()))
    res["performer_counts"] = dict(sorted(Counter(groups).items()))
    return res


def run_fit_weights(index_dir: str, labels_csv: str | None, output_json: str, config: str = "default", *,
                    grid=DEFAULT_GRID, rounds: int = 2, initial=None, fit_fallback="auto",
                    average: str = "pooled") -> dict:
    """Fit W on the index's labelled clips (leave-one-performer-out macro MAP) and write the
    weights JSON. `initial`: starting weights (default: 1 on every fitted feature). Returns the
    JSON written (without the long trace of the fallback fit)."""
    cfg = resolve_config(config)
    rows = _labelled_rows(index_dir, labels_csv)
    if not rows:
        raise ValueError(f"no labelled clip with a performer in {index_dir} (labels: {labels_csv})")
    primary = _fit_one(rows, cfg.signature, cfg, grid, rounds, initial, average)
    result = {
        "format": WEIGHTS_FORMAT_VERSION,
        "config": cfg.name,
        "signature": cfg.signature,
        "weights": primary["weights"],
        "weights_by_name": primary["weights_by_name"],
        "objective": primary["objective"],
        "initial_objective": primary["initial_objective"],
        "objective_name": primary["objective_name"],
        "trace": primary["trace"],
        "n_clips": primary["n_clips"],
        "n_queries": primary["n_queries"],
        "groups": primary["groups"],
        "grid": list(primary["grid"]),
        "rounds": primary["rounds"],
        "signature_version": SIGNATURE_FORMAT_VERSION,
        "feature_names": ["histogram"] + list(FEATURE_NAMES[1:]),
        "shipped_weights": list(DEFAULT_WEIGHTS if cfg.name == "default" else PAPER_WEIGHTS),
        "fitted_on": {
            "index": index_dir,
            "labels": labels_csv,
            "label_counts": primary["label_counts"],
            "performer_counts": primary["performer_counts"],
            "labelled_clips_in_index": len(rows),
        },
        "fitted_at": datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0).isoformat(),
    }
    if cfg.fallback:
        lacking = sum(1 for r in rows if r.get(f"{cfg.signature}_rows") is None)
        do_fb = bool(fit_fallback) if fit_fallback != "auto" else lacking > 0
        result["fitted_on"]["labelled_clips_without_primary"] = lacking
        if do_fb:
            fb_cfg = resolve_config(cfg.name)
            from dataclasses import replace

            fb_cfg = replace(fb_cfg, signature=cfg.fallback, weights=fb_cfg.fallback_kwargs()["weights"],
                             window=cfg.fallback_window, histogram=cfg.fallback_histogram,
                             registration=cfg.fallback_registration, fallback=None)
            fb = _fit_one(rows, cfg.fallback, fb_cfg, grid, rounds, None, average)
            result["fallback_weights"] = fb["weights"]
            result["fallback"] = {k: fb[k] for k in ("objective", "initial_objective", "n_clips", "n_queries",
                                                     "groups", "registration_fixed", "weights_by_name")}
    with FileSystems.create(output_json) as f:
        f.write(json.dumps(result, indent=1, sort_keys=True).encode("utf-8"))
    return result
