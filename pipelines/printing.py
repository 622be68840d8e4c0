"""What the jobs print on screen: compact, readable tables read back from the tables the job
committed (so the screen shows exactly what the Parquet tables hold).

    print_rankings(result_rows, out)      a table per query: rank, distance, label, clip
    print_errors(error_rows, out)         the first few error rows with their message, then a count
    print_index_summary / print_query_summary / print_evaluate_summary / print_fit_summary
"""

from __future__ import annotations

import json
import os
from collections import Counter

__all__ = ["print_rankings", "print_errors", "print_index_summary", "print_query_summary", "print_evaluate_summary",
           "print_fit_summary", "show_path", "FIRST_ERRORS"]

FIRST_ERRORS = 5


def show_path(path: str | None) -> str:
    """A path relative to the working directory when it lies below it (shorter on screen)."""
    if not path:
        return "-"
    if "://" in path:
        return path
    try:
        rel = os.path.relpath(path)
    except ValueError:
        return path
    return path if rel.startswith("..") else rel


def _plural(n: int, word: str, plural: str | None = None) -> str:
    return f"{n} {word if n == 1 else (plural or word + 's')}"


def print_rankings(rows: list[dict], out, *, per_query: int = 10, max_queries: int = 20) -> None:
    """A compact table per query (rank, distance, label, clip), best first."""
    by_query: dict[str, list[dict]] = {}
    for r in sorted(rows, key=lambda r: (r["query_path"], r["rank"])):
        by_query.setdefault(r["query_path"], []).append(r)
    for i, (query, ranked) in enumerate(by_query.items()):
        if i == max_queries:
            out.write(f"\n... and {_plural(len(by_query) - max_queries, 'more query', 'more queries')} (all rankings are in the results table)\n")
            break
        label = ranked[0].get("query_label")
        out.write(f"\nquery {show_path(query)}" + (f"  [label: {label}]" if label else "") + "\n")
        shown = ranked[:per_query]
        width = max([5] + [len(r.get("clip_label") or "-") for r in shown])
        out.write(f"  {'rank':>4}  {'distance':>9}  {'label':<{width}}  clip\n")
        for r in shown:
            out.write(f"  {r['rank']:>4}  {r['distance']:>9.3f}  {(r.get('clip_label') or '-'):<{width}}  {show_path(r['clip_path'])}\n")
        if len(ranked) > per_query:
            out.write(f"  ... {len(ranked) - per_query} more ranked clips in the results table\n")


def print_errors(rows: list[dict], out, *, what: str = "error", first: int = FIRST_ERRORS) -> None:
    """The first error rows with their message, then how many more (by kind)."""
    if not rows:
        return
    rows = sorted(rows, key=lambda r: (r.get("source_path") or "", r.get("stage") or ""))
    kinds = Counter(r.get("error_kind") for r in rows)
    by_kind = ", ".join(f"{k} {n}" for k, n in sorted(kinds.items(), key=lambda kv: str(kv[0])))
    out.write(f"\n{_plural(len(rows), what)} ({by_kind}):\n")
    for r in rows[:first]:
        msg = (r.get("message") or "").strip().splitlines()
        out.write(f"  {show_path(r.get('source_path'))}: {r.get('error_kind')}: {msg[0] if msg else ''}\n")
    if len(rows) > first:
        out.write(f"  ... and {len(rows) - first} more (the errors table holds every one)\n")


def _read(directory: str, table: str) -> list[dict]:
    from ..transforms import tables

    return tables.read_table(directory, table).to_pylist()


def print_index_summary(summary: dict, out) -> None:
    errors = _read(summary["output"], "errors")
    out.write(f"indexed {_plural(summary['signatures'], 'clip')} ({_plural(summary['errors'], 'error row')}) in {summary['seconds']} s "
              f"-> {show_path(summary['output'])}\n")
    print_errors(errors, out, what="error row")


def print_query_summary(summary: dict, out, *, per_query: int = 10) -> None:
    results = _read(summary["output"], "results")
    errors = _read(summary["output"], "errors")
    print_rankings(results, out, per_query=per_query)
    print_errors(errors, out, what="query error")
    out.write(f"\n{_plural(summary['queries'], 'query', 'queries')} ranked, {_plural(summary['errors'], 'error row')} "
              f"in {summary['seconds']} s; tables (results, errors) in {show_path(summary['output'])}\n")


def left_out_reasons(summary: dict, metrics: dict) -> dict[str, int]:
    """Why queries were not evaluated: {reason: count}."""
    reasons: Counter = Counter()
    results = _read(summary["output"], "results")
    by_query = {}
    for r in results:
        by_query.setdefault(r["query_path"], r.get("query_label"))
    for _, label in by_query.items():
        if not label:
            reasons["without a label in --labels"] += 1
    for q in metrics.get("excluded_queries") or []:
        reasons["with no clip of their class in the index (after the exclusions)" if q.get("reason") == "no relevant clip in the index"
                else f"({q.get('reason')})"] += 1
    errors = _read(summary["output"], "errors")
    if errors:
        reasons["that could not be read (see the query errors)"] += len({e.get("source_path") for e in errors})
    return dict(reasons)


def print_evaluate_summary(summary: dict, out, *, per_query: int = 5, max_queries: int = 10) -> None:
    results = _read(summary["output"], "results")
    errors = _read(summary["output"], "errors")
    print_rankings(results, out, per_query=per_query, max_queries=max_queries)
    print_errors(errors, out, what="query error")
    from apache_beam.io.filesystems import FileSystems

    with FileSystems.open(FileSystems.join(summary["output"], "metrics.json")) as f:
        metrics = json.loads(f.read().decode("utf-8"))
    n_eval = metrics.get("n_evaluated") or 0
    reasons = left_out_reasons(summary, metrics)
    n_left = sum(reasons.values())
    out.write(f"\nevaluated {n_eval} of {n_eval + n_left} queries")
    if reasons:
        out.write("; left out: " + "; ".join(f"{n} {why}" for why, n in sorted(reasons.items())))
    out.write("\n")

    def num(x):
        return "-" if x is None else f"{x:.3f}"

    if n_eval:
        pn = metrics.get("p_at_n") or {}
        fill = metrics.get("ranking_length")
        shown = [n for n in sorted(pn, key=int) if pn[n] is not None and (fill is None or int(n) <= fill)]
        out.write(f"macro MAP {num(metrics.get('macro_map'))}, micro MAP {num(metrics.get('micro_map'))}, "
                  f"top-1 accuracy {num(metrics.get('top1_accuracy'))}"
                  + "".join(f", P@{n} {num(pn[n])}" for n in shown) + "\n")
    out.write(f"report: {show_path(FileSystems.join(summary['output'], 'report.html'))}\n"
              f"metrics and tables (results, errors) in {show_path(summary['output'])}\n")


def print_fit_summary(summary: dict, out, output: str) -> None:
    obj, init = summary.get("objective"), summary.get("initial_objective")
    line = f"fitted {summary.get('config')} weights on {summary.get('n_clips')} clips"
    if obj is not None and init is not None:
        line += f": leave-one-performer-out MAP {init:.3f} -> {obj:.3f}"
    out.write(line + f"\nweights: {show_path(output)}\n")
