"""One self-contained HTML report of a metrics dict (`metrics.evaluate_rankings`), Beam-free.

    render_report(metrics, title) -> str

Inline CSS and inline SVG only: no scripts, no external fonts, images or style sheets, so the
file opens anywhere (and offline). Sections: summary, precision-recall curve (overall and per
class), P@n bars, top-1 confusion heat map, per-class table, worst queries with their top 5,
excluded queries. Every text from the data is HTML-escaped.
"""

from __future__ import annotations

import html
import math
from typing import Any, Mapping, Sequence

__all__ = ["render_report", "write_report"]

_CSS = """
* { box-sizing: border-box; }
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 0; padding: 24px 32px;
       color: #1f2933; background: #fafbfc; font-size: 14px; line-height: 1.4; }
h1 { font-size: 22px; margin: 0 0 4px; }
h2 { font-size: 17px; margin: 28px 0 10px; border-bottom: 1px solid #d9dee3; padding-bottom: 4px; }
.sub { color: #616e7c; margin-bottom: 16px; }
.cards { display: flex; flex-wrap: wrap; gap: 12px; }
.card { background: #fff; border: 1px solid #d9dee3; border-radius: 6px; padding: 10px 14px; min-width: 130px; }
.card .v { font-size: 22px; font-weight: 600; }
.card .k { color: #616e7c; font-size: 12px; }
.row { display: flex; flex-wrap: wrap; gap: 24px; align-items: flex-start; }
.panel { background: #fff; border: 1px solid #d9dee3; border-radius: 6px; padding: 10px; }
.grid { display: flex; flex-wrap: wrap; gap: 8px; }
table { border-collapse: collapse; background: #fff; }
th, td { border: 1px solid #d9dee3; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #eef1f4; font-weight: 600; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
.bar { display: inline-block; height: 9px; background: #3b82c4; vertical-align: middle; margin-right: 6px; }
.rel { color: #17703a; font-weight: 600; }
.irr { color: #b42318; }
.tag { display: inline-block; padding: 0 5px; margin: 1px 2px; border-radius: 3px; font-size: 12px; }
.tag.rel { background: #dcf5e4; }
.tag.irr { background: #fde4e1; }
.muted { color: #8a96a3; }
svg text { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; }
"""

_PALETTE = ("#3b82c4", "#e07b39", "#3a9b5c", "#c4453b", "#8561b8", "#8c6d4f", "#d46fb3", "#6b7280",
            "#b8ad2e", "#2eb8b8")


def _e(x: Any) -> str:
    return html.escape("" if x is None else str(x), quote=True)


def _num(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, int):
        return str(x)
    return f"{float(x):.{digits}f}"


def _line_chart(series: Sequence[tuple[str, Sequence[float], Sequence[float], str]], width=360, height=260,
                title: str = "", small=False) -> str:
    """Lines on [0,1] x [0,1]: series = (name, xs, ys, colour)."""
    ml, mr, mt, mb = (34, 8, 20, 28) if small else (44, 12, 26, 38)
    pw, ph = width - ml - mr, height - mt - mb
    X = lambda v: ml + pw * float(v)  # noqa: E731
    Y = lambda v: mt + ph * (1 - float(v))  # noqa: E731
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}"'
           f' role="img" aria-label="{_e(title)}">']
    out.append(f'<rect x="0" y="0" width="{width}" height="{height}" fill="#ffffff"/>')
    fs = 9 if small else 11
    for k in range(0, 11, 2 if small else 1):
        v = k / 10
        out.append(f'<line x1="{X(0):.1f}" y1="{Y(v):.1f}" x2="{X(1):.1f}" y2="{Y(v):.1f}" stroke="#edf0f3"/>')
        out.append(f'<line x1="{X(v):.1f}" y1="{Y(0):.1f}" x2="{X(v):.1f}" y2="{Y(1):.1f}" stroke="#edf0f3"/>')
        if k % 2 == 0:
            out.append(f'<text x="{ml - 4}" y="{Y(v) + 3:.1f}" font-size="{fs}" text-anchor="end" fill="#616e7c">{v:.1f}</text>')
            out.append(f'<text x="{X(v):.1f}" y="{Y(0) + fs + 3:.1f}" font-size="{fs}" text-anchor="middle" fill="#616e7c">{v:.1f}</text>')
    out.append(f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#9aa5b1"/>')
    if title:
        out.append(f'<text x="{ml}" y="{mt - 7}" font-size="{fs + 1}" font-weight="600" fill="#1f2933">{_e(title)}</text>')
    if not small:
        out.append(f'<text x="{ml + pw / 2:.1f}" y="{height - 4}" font-size="11" text-anchor="middle" fill="#1f2933">recall</text>')
        out.append(f'<text x="12" y="{mt + ph / 2:.1f}" font-size="11" text-anchor="middle" fill="#1f2933"'
                   f' transform="rotate(-90 12 {mt + ph / 2:.1f})">interpolated precision</text>')
    for name, xs, ys, colour in series:
        pts = " ".join(f"{X(x):.1f},{Y(y):.1f}" for x, y in zip(xs, ys) if y is not None)
        if not pts:
            continue
        out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="{1.5 if small else 2}">'
                   f'<title>{_e(name)}</title></polyline>')
        if not small:
            for x, y in zip(xs, ys):
                if y is not None:
                    out.append(f'<circle cx="{X(x):.1f}" cy="{Y(y):.1f}" r="2.5" fill="{colour}"><title>'
                               f'{_e(name)}: recall {x:.1f}, precision {y:.3f}</title></circle>')
    out.append("</svg>")
    return "".join(out)


def _bar_chart(items: Sequence[tuple[str, float | None]], width=360, height=260, title="") -> str:
    ml, mr, mt, mb = 44, 12, 26, 38
    pw, ph = width - ml - mr, height - mt - mb
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}"'
           f' role="img" aria-label="{_e(title)}">', f'<rect width="{width}" height="{height}" fill="#ffffff"/>']
    for k in range(0, 11, 2):
        v = k / 10
        y = mt + ph * (1 - v)
        out.append(f'<line x1="{ml}" y1="{y:.1f}" x2="{ml + pw}" y2="{y:.1f}" stroke="#edf0f3"/>')
        out.append(f'<text x="{ml - 4}" y="{y + 3:.1f}" font-size="11" text-anchor="end" fill="#616e7c">{v:.1f}</text>')
    n = max(len(items), 1)
    slot = pw / n
    bw = slot * 0.6
    for i, (name, v) in enumerate(items):
        x = ml + slot * i + (slot - bw) / 2
        val = 0.0 if v is None else max(0.0, min(1.0, float(v)))
        h = ph * val
        out.append(f'<rect x="{x:.1f}" y="{mt + ph - h:.1f}" width="{bw:.1f}" height="{h:.1f}" fill="#3b82c4">'
                   f'<title>{_e(name)}: {_num(v)}</title></rect>')
        out.append(f'<text x="{x + bw / 2:.1f}" y="{mt + ph - h - 4:.1f}" font-size="11" text-anchor="middle"'
                   f' fill="#1f2933">{_num(v)}</text>')
        out.append(f'<text x="{x + bw / 2:.1f}" y="{mt + ph + 15:.1f}" font-size="11" text-anchor="middle"'
                   f' fill="#1f2933">{_e(name)}</text>')
    out.append(f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="none" stroke="#9aa5b1"/>')
    if title:
        out.append(f'<text x="{ml}" y="{mt - 7}" font-size="12" font-weight="600" fill="#1f2933">{_e(title)}</text>')
    out.append("</svg>")
    return "".join(out)


def _heat(frac: float) -> str:
    """White -> dark blue."""
    f = max(0.0, min(1.0, frac))
    r = round(255 + (23 - 255) * f)
    g = round(255 + (84 - 255) * f)
    b = round(255 + (150 - 255) * f)
    return f"rgb({r},{g},{b})"


def _confusion_svg(labels: Sequence[str], matrix: Sequence[Sequence[int]]) -> str:
    """Rows: query labels that have evaluated queries (rows without any are dropped); columns:
    every label that is a row or some query's top-1 label."""
    keep_rows = [i for i, row in enumerate(matrix) if sum(row)]
    keep_cols = [j for j in range(len(labels)) if j in keep_rows or any(matrix[i][j] for i in keep_rows)]
    if not keep_rows:
        return '<p class="muted">no evaluated queries</p>'
    rows = [labels[i] for i in keep_rows]
    cols = [labels[j] for j in keep_cols]
    n = max(len(rows), len(cols))
    cell = max(10, min(30, int(720 / n)))
    longest = max(len(str(l)) for l in rows + cols)
    label_px = min(200, 7 * longest + 10)
    ml, mt = label_px, int(label_px * 0.9)
    # column labels are rotated -60 degrees: they reach right by about half their length
    width, height = ml + cell * len(cols) + int(label_px * 0.55) + 10, mt + cell * len(rows) + 10
    fs = max(8, min(12, cell - 3))
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}"'
           f' role="img" aria-label="confusion matrix">', f'<rect width="{width}" height="{height}" fill="#ffffff"/>']
    for i, lab in enumerate(rows):
        y = mt + cell * i + cell / 2 + fs / 3
        out.append(f'<text x="{ml - 4}" y="{y:.1f}" font-size="{fs}" text-anchor="end" fill="#1f2933">{_e(lab)}</text>')
    for j, lab in enumerate(cols):
        x = ml + cell * j + cell / 2 + fs / 3
        out.append(f'<text x="{x:.1f}" y="{mt - 4}" font-size="{fs}" text-anchor="start" fill="#1f2933"'
                   f' transform="rotate(-60 {x:.1f} {mt - 4})">{_e(lab)}</text>')
    for i, ri in enumerate(keep_rows):
        row = matrix[ri]
        total = sum(row) or 1
        for j, cj in enumerate(keep_cols):
            v = row[cj]
            x, y = ml + cell * j, mt + cell * i
            diag = labels[ri] == labels[cj]
            colour = _heat(v / total) if v else "#ffffff"
            stroke = "#c4453b" if diag else "#e4e7eb"
            out.append(f'<rect x="{x}" y="{y}" width="{cell}" height="{cell}" fill="{colour}" stroke="{stroke}"'
                       f' stroke-width="{1.5 if diag else 0.5}"><title>{_e(labels[ri])} → {_e(labels[cj])}: {v}'
                       f' ({v / total:.0%} of row)</title></rect>')
            if v and cell >= 16:
                txt = "#ffffff" if v / total > 0.55 else "#1f2933"
                out.append(f'<text x="{x + cell / 2:.1f}" y="{y + cell / 2 + fs / 3:.1f}" font-size="{fs - 1}"'
                           f' text-anchor="middle" fill="{txt}">{v}</text>')
    out.append("</svg>")
    return "".join(out)


def fillable_n(metrics: Mapping) -> list[str]:
    """The n of P@n that every ranking can fill (n <= the shortest ranking; without that
    number, the index size), as the metrics' string keys in ascending order."""
    fill = metrics.get("ranking_length")
    if fill is None:
        fill = metrics.get("n_index_clips")
    pn = metrics.get("p_at_n") or {}
    return [n for n in sorted(pn, key=int) if fill is None or int(n) <= int(fill)]


def _several_sources(metrics: Mapping) -> bool:
    own = metrics.get("own_source_top10") or {}
    if own.get("mean") is None:
        return False
    n_src = metrics.get("n_sources")
    if n_src is not None:
        return int(n_src) > 1
    return own.get("random_ranking") is not None and float(own["random_ranking"]) < 1.0


def _card(value: str, key: str) -> str:
    return f'<div class="card"><div class="v">{value}</div><div class="k">{_e(key)}</div></div>'


def render_report(metrics: Mapping, title: str = "Retrieval report", *, worst: int = 15,
                  notes: Sequence[str] = ()) -> str:
    """The HTML text of the report (UTF-8, self-contained)."""
    m = metrics
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">',
             f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{_e(title)}</h1>"]
    sub = (f"{_num(m.get('n_queries'))} queries, {_num(m.get('n_evaluated'))} evaluated, "
           f"{_num(m.get('n_index_clips'))} index clips, {_num(m.get('n_classes'))} classes")
    parts.append(f'<div class="sub">{_e(sub)}</div>')
    for note in notes:
        parts.append(f'<div class="sub">{_e(note)}</div>')

    # ---- summary
    cards = [_card(_num(m.get("macro_map")), "macro MAP (mean of class MAPs)"),
             _card(_num(m.get("micro_map")), "micro MAP (mean over queries)"),
             _card(_num(m.get("top1_accuracy")), "top-1 accuracy")]
    pn = m.get("p_at_n") or {}
    fillable = fillable_n(m)
    for n in ("5", "10"):
        if n in fillable:
            cards.append(_card(_num(pn[n]), f"P@{n}"))
    own = m.get("own_source_top10")
    if own and _several_sources(m):
        cards.append(_card(_num(own.get("mean")), f"own-source share of top 10 (random {_num(own.get('random_ranking'))})"))
    parts.append('<h2 id="summary">Summary</h2><div class="cards">' + "".join(cards) + "</div>")

    # ---- PR + P@n
    pr = m.get("pr_curve") or {}
    rec = pr.get("recall") or [i / 10 for i in range(11)]
    parts.append('<h2 id="pr">Precision–recall and precision at n</h2><div class="row">')
    parts.append('<div class="panel">' + _line_chart([("all queries", rec, pr.get("precision") or [], _PALETTE[0])],
                                                     title="11-point interpolated PR, all queries") + "</div>")
    bars = [(f"P@{k}", pn[k]) for k in fillable]
    parts.append('<div class="panel">' + _bar_chart(bars, title="precision at n") + "</div></div>")
    per_class_pr = m.get("per_class_pr") or {}
    per_class_map = m.get("per_class_map") or {}
    if per_class_pr:
        parts.append('<h2 id="pr-class">Precision–recall per class</h2>'
                     '<p class="sub">orange: the class\'s queries; grey: all queries</p><div class="grid">')
        for i, (c, ys) in enumerate(sorted(per_class_pr.items())):
            t = f"{c}  (MAP {_num(per_class_map.get(c))})"
            parts.append('<div class="panel">' + _line_chart(
                [(c, rec, ys, _PALETTE[1]), ("all", rec, pr.get("precision") or [], "#c8d0d8")][::-1],
                width=210, height=160, title=t, small=True) + "</div>")
        parts.append("</div>")

    # ---- confusion
    conf = m.get("confusion") or {}
    parts.append('<h2 id="confusion">Top-1 confusion (rows: query label, columns: label of the best clip)</h2>')
    parts.append('<div class="panel" style="display:inline-block">' +
                 _confusion_svg(conf.get("labels") or [], conf.get("matrix") or []) + "</div>")

    # ---- per class table
    per_class = m.get("per_class") or {}
    if per_class:
        ns = [k for k in sorted({k for v in per_class.values() for k in (v.get("p_at_n") or {})}, key=int) if k in fillable]
        head = "".join(f"<th>P@{_e(n)}</th>" for n in ns)
        parts.append('<h2 id="classes">Per class</h2><table><tr><th>class</th><th>queries</th><th>index clips</th>'
                     f'<th>MAP</th>{head}<th>top-1</th></tr>')
        for c, v in sorted(per_class.items(), key=lambda kv: (-(kv[1].get("map") or 0), kv[0])):
            mp = v.get("map") or 0.0
            cells = "".join(f'<td class="n">{_num((v.get("p_at_n") or {}).get(n))}</td>' for n in ns)
            parts.append(f'<tr><td>{_e(c)}</td><td class="n">{_num(v.get("n_queries"))}</td>'
                         f'<td class="n">{_num(v.get("n_index_clips"))}</td>'
                         f'<td class="n"><span class="bar" style="width:{60 * mp:.0f}px"></span>{_num(v.get("map"))}</td>'
                         f'{cells}<td class="n">{_num(v.get("top1_accuracy"))}</td></tr>')
        parts.append("</table>")

    # ---- worst queries
    pq = [q for q in (m.get("per_query") or []) if q.get("ap") is not None]
    if pq:
        pq = sorted(pq, key=lambda q: (q["ap"], str(q.get("query_id"))))[:worst]
        parts.append(f'<h2 id="worst">Worst {len(pq)} queries (lowest AP) and their top 5</h2><table>'
                     "<tr><th>query</th><th>label</th><th>AP</th><th>relevant in index</th><th>first relevant rank</th>"
                     "<th>top 5 (green: same label)</th></tr>")
        for q in pq:
            tags = []
            for t in q.get("top5") or []:
                cls = "rel" if t.get("relevant") else "irr"
                dist = f" d={_num(t.get('distance'))}" if t.get("distance") is not None else ""
                tags.append(f'<span class="tag {cls}" title="{_e(t.get("clip"))}{_e(dist)}">{_e(t.get("label") or "(unlabelled)")}</span>')
            parts.append(f'<tr><td>{_e(q.get("query_id"))}</td><td>{_e(q.get("label"))}</td>'
                         f'<td class="n">{_num(q.get("ap"))}</td><td class="n">{_num(q.get("n_relevant"))}</td>'
                         f'<td class="n">{_num(q.get("first_relevant_rank"))}</td><td>{"".join(tags)}</td></tr>')
        parts.append("</table>")

    # ---- excluded
    ex = m.get("excluded_queries") or []
    if ex:
        parts.append(f'<h2 id="excluded">Queries left out of the means ({len(ex)})</h2><table>'
                     "<tr><th>query</th><th>label</th><th>reason</th></tr>")
        for q in ex[:200]:
            parts.append(f'<tr><td>{_e(q.get("query_id"))}</td><td>{_e(q.get("label"))}</td><td>{_e(q.get("reason"))}</td></tr>')
        parts.append("</table>")
        if len(ex) > 200:
            parts.append(f'<p class="muted">… and {len(ex) - 200} more (see metrics.json)</p>')
    parts.append('<p class="muted" style="margin-top:28px">AP = (1/R) Σ I<sub>j</sub> R<sub>j</sub>/j over the whole '
                 "ranking (README, The method 4); macro MAP averages the class MAPs; PR curves are 11-point "
                 "interpolated.</p>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(path: str, metrics: Mapping, title: str = "Retrieval report", **kw) -> None:
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(render_report(metrics, title, **kw))
