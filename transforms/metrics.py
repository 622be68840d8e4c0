"""Retrieval metrics as in the paper (README, The method 4), Beam-free (numpy only).

For one query with a ranking of index clips (best first):

    AP = (1/R) * sum_{j=1..N} I_j * R_j / j

R: the relevant clips (same action label) in the index after the query's exclusions (the query
itself, its performer, ... whatever the caller excludes); I_j = 1 if rank j is relevant; R_j the
relevant clips among the top j. A ranking shorter than the index (a top-K result table) counts
the relevant clips it misses as never retrieved, so AP is then a lower bound. A query with R = 0
(its class is absent from the index) or without a label has no AP: it is left out of every mean
and listed in `excluded_queries` with the reason.

- macro MAP: the mean over classes of the class MAP (mean AP of that class's queries); the
  paper's headline "average MAP". micro MAP: the mean AP over all evaluated queries.
- P@n (n = 5, 10, 15, 20): relevant clips among the top n, divided by n (a shorter ranking counts
  the missing ranks as not relevant); mean over evaluated queries.
- PR curve: 11-point interpolated precision, p(r) = max precision at any recall >= r, for
  r = 0, 0.1, ..., 1 (0 where the recall is never reached), averaged over evaluated queries
  (overall) and over each class's queries (per class).
- Confusion: the label of the top-1 clip against the query's label, evaluated queries only;
  an unlabelled top-1 clip counts as "(unlabelled)", an empty ranking as "(none)".
- Own-source share of the top 10 (given sources): the fraction of the query's top 10 clips that
  come from the query's own source, per query and mean; with the share a random ranking would
  give (the own-source fraction of the query's index) for comparison.

`evaluate_rankings` returns all of it as a JSON-serialisable dict (metrics.json).
"""

from __future__ import annotations

import math
import os
from collections import Counter, defaultdict
from typing import Any, Collection, Mapping, Sequence

import numpy as np

__all__ = [
    "METRICS_FORMAT_VERSION",
    "PR_RECALL_LEVELS",
    "average_precision",
    "macro_map",
    "precision_at",
    "interpolated_precision",
    "own_source_share",
    "evaluate_rankings",
    "mean_ap_matrix",
    "leaky_queries",
    "leak_warning",
]

METRICS_FORMAT_VERSION = "mocap-metrics/1"
PR_RECALL_LEVELS = tuple(round(0.1 * i, 1) for i in range(11))
TOP_N = (5, 10, 15, 20)
UNLABELLED = "(unlabelled)"
NO_RESULT = "(none)"


def average_precision(relevant: Sequence[bool], n_relevant: int | None = None) -> float | None:
    """AP of one ranking given relevance flags in rank order; n_relevant = R (default: the
    relevant flags in the ranking, i.e. a complete ranking). None when R == 0."""
    rel = np.asarray(relevant, dtype=bool).reshape(-1)
    R = int(rel.sum()) if n_relevant is None else int(n_relevant)
    if R <= 0:
        return None
    if rel.sum() > R:
        raise ValueError("more relevant clips in the ranking than n_relevant")
    hits = np.flatnonzero(rel)  # 0-based ranks j-1 of the relevant clips
    return float(np.sum(np.arange(1, hits.size + 1) / (hits + 1)) / R)


def macro_map(aps: Sequence[float | None], labels: Sequence) -> tuple[float, dict]:
    """(macro MAP, {label: class MAP}) of per-query APs and the queries' labels: the mean over
    classes of the class mean AP; None APs (no relevant clip) are left out; nan when none is left."""
    by: dict = defaultdict(list)
    for ap, lab in zip(aps, labels):
        if ap is not None:
            by[lab].append(ap)
    per = {k: float(np.mean(v)) for k, v in sorted(by.items(), key=lambda kv: str(kv[0]))}
    return (float(np.mean(list(per.values()))) if per else float("nan")), per


def precision_at(relevant: Sequence[bool], n: int) -> float:
    rel = np.asarray(relevant, dtype=bool).reshape(-1)
    return float(rel[:n].sum()) / n


def interpolated_precision(relevant: Sequence[bool], n_relevant: int | None = None,
                           levels: Sequence[float] = PR_RECALL_LEVELS) -> np.ndarray:
    """Interpolated precision at each recall level: max precision over ranks with recall >= r."""
    rel = np.asarray(relevant, dtype=bool).reshape(-1)
    R = int(rel.sum()) if n_relevant is None else int(n_relevant)
    out = np.zeros(len(levels))
    if R <= 0 or rel.size == 0:
        return out
    cum = np.cumsum(rel)
    recall = cum / R
    precision = cum / np.arange(1, rel.size + 1)
    # running max from the end: best precision at this rank or any later one
    best_after = np.maximum.accumulate(precision[::-1])[::-1]
    for k, r in enumerate(levels):
        idx = np.searchsorted(recall, r - 1e-12, side="left")  # first rank with recall >= r
        out[k] = best_after[idx] if idx < rel.size else 0.0
    return out


def own_source_share(top: Sequence, clip_source: Mapping, query_source, n: int = 10) -> float | None:
    top = list(top)[:n]
    if not top or query_source is None:
        return None
    return sum(1 for c in top if clip_source.get(c) == query_source) / len(top)


def mean_ap_matrix(dist: np.ndarray, relevant: np.ndarray, n_relevant: np.ndarray | None = None) -> np.ndarray:
    """Vectorised AP for many queries over complete rankings: dist [Q, M] (ascending = better,
    ties by column index), relevant [Q, M] bool. Returns AP [Q] (NaN where R == 0)."""
    order = np.argsort(dist, axis=1, kind="stable")
    rel = np.take_along_axis(relevant, order, axis=1)
    R = rel.sum(axis=1) if n_relevant is None else np.asarray(n_relevant)
    cum = np.cumsum(rel, axis=1)
    ranks = np.arange(1, dist.shape[1] + 1)
    s = np.where(rel, cum / ranks, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(R > 0, s / np.maximum(R, 1), np.nan)


def _f(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _as_mapping(values, name) -> tuple[dict, list]:
    """A per-clip sequence (keys 0..n-1) or mapping -> (dict, key list in order)."""
    if values is None:
        return {}, []
    if isinstance(values, Mapping):
        return dict(values), list(values.keys())
    values = list(values)
    return {i: v for i, v in enumerate(values)}, list(range(len(values)))


def _key(k):
    return int(k) if isinstance(k, (np.integer,)) else k


def evaluate_rankings(
    rankings: Sequence[Sequence],
    query_labels: Sequence[str | None],
    clip_labels: Sequence[str | None] | Mapping[Any, str | None],
    clip_sources: Sequence | Mapping | None = None,
    query_sources: Sequence | None = None,
    *,
    query_ids: Sequence[str] | None = None,
    clip_ids: Sequence[str] | None = None,
    distances: Sequence[Sequence[float]] | None = None,
    excluded: Sequence[Collection] | None = None,
    n_relevant: Sequence[int | None] | None = None,
    top_n: Sequence[int] = TOP_N,
) -> dict:
    """All metrics of a set of rankings, JSON-serialisable.

    rankings[q]: clip keys best first (positions 0..n-1 when clip_labels is a sequence, else
    keys of the clip_labels mapping, e.g. clip ids); complete or truncated (top-K).
    query_labels[q]: the query's action label (None: unlabelled, excluded).
    clip_sources / query_sources: the source (data set) of each clip / query, for the
    own-source share of the top 10. excluded[q]: clip keys removed from the index for query q
    (dropped from its ranking and from R). n_relevant[q]: overrides R (e.g. computed elsewhere).
    query_ids / clip_ids: names used in the per-query listing (default: positions / keys).
    distances[q]: distances aligned with rankings[q] (shown in top5).
    """
    nq = len(rankings)
    if len(query_labels) != nq:
        raise ValueError("query_labels and rankings differ in length")
    labels_of, clip_keys = _as_mapping(clip_labels, "clip_labels")
    sources_of, _ = _as_mapping(clip_sources, "clip_sources")
    name_of = {k: (clip_ids[i] if clip_ids is not None else k) for i, k in enumerate(clip_keys)}
    label_count = Counter(v for v in labels_of.values() if v is not None)
    source_count = Counter(sources_of.get(k) for k in clip_keys) if clip_sources is not None else Counter()
    qids = list(query_ids) if query_ids is not None else [str(i) for i in range(nq)]

    per_query, excluded_list = [], []
    aps_by_class: dict[str, list[float]] = defaultdict(list)
    pr_by_class: dict[str, list[np.ndarray]] = defaultdict(list)
    pn_by_class: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
    all_aps, all_pr, all_pn = [], [], defaultdict(list)
    confusion: Counter = Counter()
    own_shares, own_random = [], []
    for q in range(nq):
        label = query_labels[q]
        ex = set(_key(k) for k in excluded[q]) if excluded is not None and excluded[q] is not None else set()
        ranking = [_key(k) for k in rankings[q]]
        dist = list(distances[q]) if distances is not None else None
        if ex:
            keep = [i for i, k in enumerate(ranking) if k not in ex]
            ranking = [ranking[i] for i in keep]
            dist = [dist[i] for i in keep] if dist is not None else None
        unknown = [k for k in ranking if k not in labels_of]
        if unknown:
            raise ValueError(f"query {qids[q]}: ranking holds clips not in the index, e.g. {unknown[:3]}")
        rel = np.array([label is not None and labels_of.get(k) == label for k in ranking], dtype=bool)
        if n_relevant is not None and n_relevant[q] is not None:
            R = int(n_relevant[q])
        elif label is None:
            R = 0
        else:
            R = label_count.get(label, 0) - sum(1 for k in ex if labels_of.get(k) == label)
        entry: dict[str, Any] = {"query_id": qids[q], "label": label, "ap": None, "n_relevant": R}
        top5 = []
        for i, k in enumerate(ranking[:5]):
            item = {"clip": name_of.get(k, k), "label": labels_of.get(k), "relevant": bool(rel[i])}
            if dist is not None:
                item["distance"] = _f(dist[i])
            top5.append(item)
        entry["top5"] = top5
        if query_sources is not None and clip_sources is not None:
            qs = query_sources[q]
            share = own_source_share(ranking, sources_of, qs)
            entry["source"] = qs
            entry["own_source_top10"] = share
            if share is not None:
                own_shares.append(share)
                n_index = len(clip_keys) - len(ex)
                own_random.append((source_count.get(qs, 0) - sum(1 for k in ex if sources_of.get(k) == qs))
                                  / max(n_index, 1))
        if label is None or R <= 0:
            entry["excluded_reason"] = "unlabelled" if label is None else "no relevant clip in the index"
            excluded_list.append({"query_id": qids[q], "label": label, "reason": entry["excluded_reason"]})
            per_query.append(entry)
            continue
        ap = average_precision(rel, R)
        entry["ap"] = ap
        first = np.flatnonzero(rel)
        entry["first_relevant_rank"] = int(first[0]) + 1 if first.size else None
        pr = interpolated_precision(rel, R)
        all_aps.append(ap)
        all_pr.append(pr)
        aps_by_class[label].append(ap)
        pr_by_class[label].append(pr)
        for n in top_n:
            p = precision_at(rel, n)
            all_pn[n].append(p)
            pn_by_class[label][n].append(p)
        pred = (labels_of.get(ranking[0]) or UNLABELLED) if ranking else NO_RESULT
        confusion[(label, pred)] += 1
        per_query.append(entry)

    classes = sorted(aps_by_class)
    per_class_map = {c: float(np.mean(aps_by_class[c])) for c in classes}
    conf_labels = sorted(set(classes) | {p for (_, p) in confusion})
    pos = {c: i for i, c in enumerate(conf_labels)}
    matrix = [[0] * len(conf_labels) for _ in conf_labels]
    for (t, p), v in confusion.items():
        matrix[pos[t]][pos[p]] = int(v)
    per_class = {}
    for c in classes:
        row = matrix[pos[c]]
        per_class[c] = {
            "map": per_class_map[c],
            "n_queries": len(aps_by_class[c]),
            "n_index_clips": int(label_count.get(c, 0)),
            "p_at_n": {str(n): float(np.mean(pn_by_class[c][n])) for n in top_n},
            "top1_accuracy": row[pos[c]] / max(sum(row), 1),
        }
    out = {
        "format": METRICS_FORMAT_VERSION,
        "macro_map": _f(np.mean(list(per_class_map.values()))) if classes else None,
        "micro_map": _f(np.mean(all_aps)) if all_aps else None,
        "per_class_map": per_class_map,
        "per_class": per_class,
        "p_at_n": {str(n): (_f(np.mean(all_pn[n])) if all_pn[n] else None) for n in top_n},
        "pr_curve": {
            "recall": list(PR_RECALL_LEVELS),
            "precision": [float(x) for x in np.mean(all_pr, axis=0)] if all_pr else [0.0] * len(PR_RECALL_LEVELS),
        },
        "per_class_pr": {c: [float(x) for x in np.mean(pr_by_class[c], axis=0)] for c in classes},
        "confusion": {"labels": conf_labels, "matrix": matrix, "rows": "query label", "columns": "top-1 clip label"},
        "top1_accuracy": _f(sum(matrix[pos[c]][pos[c]] for c in classes) / max(len(all_aps), 1)) if all_aps else None,
        "n_queries": nq,
        "n_evaluated": len(all_aps),
        "n_excluded": len(excluded_list),
        "excluded_queries": excluded_list,
        "n_index_clips": len(clip_keys),
        "n_classes": len(classes),
        "index_class_counts": dict(sorted(label_count.items())),
        "per_query": per_query,
    }
    if query_sources is not None and clip_sources is not None:
        out["own_source_top10"] = {
            "mean": _f(np.mean(own_shares)) if own_shares else None,
            "random_ranking": _f(np.mean(own_random)) if own_random else None,
            "per_query": [{"query_id": e["query_id"], "source": e.get("source"), "share": e.get("own_source_top10")}
                          for e in per_query],
        }
    return out


# Queries that helped fit the index's learned metric (transforms/metric.py): evaluating on them leaks labels


def _path_key(p: str) -> str:
    p = str(p)
    return p if "://" in p else os.path.normpath(os.path.abspath(p))


def leaky_queries(query_paths: Sequence[str], labelled_index_paths: Sequence[str]) -> list[str]:
    """The queries that are themselves labelled clips of the index (same path, normalised for
    local files): with a learned metric their labels helped fit it, so an evaluation on them is
    optimistic (the benches refit the metric without the query's fold instead)."""
    labelled = {_path_key(p) for p in labelled_index_paths}
    return [q for q in query_paths if _path_key(q) in labelled]


def leak_warning(n_leaky: int, n_queries: int) -> str | None:
    """The one-line warning `evaluate` prints when queries are labelled index clips and the
    index's learned metric ranks them (None when there is nothing to warn about)."""
    if not n_leaky:
        return None
    return (f"warning: {n_leaky} of {n_queries} evaluated queries are labelled clips of the index, whose learned "
            "metric was fitted on their labels: the metrics are optimistic; evaluate clips the index was built "
            "without, or use --metric none")
