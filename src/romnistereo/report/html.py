"""A self-contained HTML dashboard: one file, images as base64 data URIs, curves as inline SVG, no network.

Sections: warnings, the two tables (ours / paper / difference, run time beside the paper's), inference time per
run, a qualitative figure per table (the runs' newest validation figures, one row per dataset as in the paper),
the list of runs with their status, and training / validation curves per run.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path

from romnistereo.report.collect import RunRecord
from romnistereo.report.tables import (
    DATASET_TITLES,
    MAIN,
    PAPER_MACHINE,
    Row,
    Table,
    fmt,
    main_method,
    ours_text,
    row_status,
    runtime_texts,
    table_of,
    table_parts,
)

_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")
_MAX_POINTS = 400

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; } h3 { margin-bottom: .3em; }
table.num { border-collapse: collapse; font-size: 12px; margin: .5em 0 1em; }
table.num th, table.num td { border: 1px solid #ddd; padding: 2px 6px; text-align: right; white-space: nowrap; }
table.num th:first-child, table.num td:first-child { text-align: left; }
tr.ours td { background: #f4f8ff; font-weight: 600; } tr.paper td { color: #555; } tr.diff td { color: #555; }
td.better { color: #137333 !important; } td.worse { color: #b3261e !important; }
tr.section td { background: #eee; font-style: italic; text-align: left; }
.status-finished { color: #137333; } .status-failed { color: #b3261e; font-weight: 600; }
.status-unfinished, .status-untested { color: #a15c00; font-weight: 600; }
.warn { background: #fff4e5; border-left: 4px solid #f0a020; padding: .4em .8em; margin: .3em 0; }
.curves { display: flex; flex-wrap: wrap; gap: 12px; } .curves figure { margin: 0; }
figcaption { font-size: 12px; color: #444; }
table.qual td { vertical-align: top; text-align: center; font-size: 11px; padding: 3px; }
table.qual img { width: 300px; display: block; image-rendering: auto; }
.small { font-size: 12px; color: #555; }
"""

# Sets data-images-loaded="<ok>/<total>" on <body> once every image reports a decoded size (checked by the browser
# test); a failed image counts as not ok.
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-loaded', ok + '/' + imgs.length);
  document.body.setAttribute('data-rendered', 'true');
});
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def data_uri(path: Path) -> str | None:
    """A PNG as a ``data:`` URI, or None when it cannot be read."""
    try:
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")
    except OSError:
        return None


def _thin(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    finite = [(x, y) for x, y in points if math.isfinite(x) and math.isfinite(y)]
    if len(finite) <= _MAX_POINTS:
        return finite
    stride = len(finite) / _MAX_POINTS
    return [finite[int(i * stride)] for i in range(_MAX_POINTS)] + [finite[-1]]


def svg_chart(series: Mapping[str, Sequence[tuple[float, float]]], title: str, xlabel: str = "step",
              width: int = 380, height: int = 200) -> str:
    """Line chart of ``{name: [(x, y)]}`` as inline SVG polylines, with axes, min/max ticks and a legend."""
    lines = {name: _thin(points) for name, points in series.items()}
    lines = {name: pts for name, pts in lines.items() if pts}
    if not lines:
        return ""
    xs = [x for pts in lines.values() for x, _ in pts]
    ys = [y for pts in lines.values() for _, y in pts]
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(ys), max(ys)
    if x1 == x0:
        x1 = x0 + 1
    if y1 == y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    left, right, top, bottom = 52, 10, 22, 34
    pw, ph = width - left - right, height - top - bottom

    def px(x: float) -> float:
        return left + (x - x0) / (x1 - x0) * pw

    def py(y: float) -> float:
        return top + (1 - (y - y0) / (y1 - y0)) * ph

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="chart" '
             f'data-title="{_e(title)}">',
             f'<text x="{left}" y="14" font-size="12" font-weight="600">{_e(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#999"/>']
    for value, y in ((y1, top + 4), (y0, top + ph)):
        parts.append(f'<text x="{left - 4}" y="{y}" font-size="10" text-anchor="end">{value:.3g}</text>')
    for value, anchor in ((x0, "start"), (x1, "end")):
        parts.append(f'<text x="{px(value):.1f}" y="{top + ph + 12}" font-size="10" text-anchor="{anchor}">'
                     f'{value:.0f}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{height - 6}" font-size="10" text-anchor="middle">{_e(xlabel)}</text>')
    for i, (name, pts) in enumerate(lines.items()):
        color = _COLORS[i % len(_COLORS)]
        coords = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in pts)
        if len(pts) == 1:
            x, y = pts[0]
            parts.append(f'<circle cx="{px(x):.1f}" cy="{py(y):.1f}" r="3" fill="{color}"/>')
        else:
            parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.5" points="{coords}"/>')
        parts.append(f'<text x="{left + pw - 4}" y="{top + 12 + 12 * i}" font-size="10" text-anchor="end" '
                     f'fill="{color}">{_e(name)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _diff_class(diff: float | None) -> str:
    if diff is None:
        return ""
    return "better" if diff < 0 else "worse" if diff > 0 else ""


def _table_html(table: Table) -> str:
    out = [f'<h3>{_e(table.title)}</h3>']
    for part, (columns, runtime) in enumerate(table_parts(table)):
        datasets = list(dict.fromkeys(d for d, _ in columns))
        per = len(columns) // len(datasets)
        out.append(f'<table class="num" id="table-{table.name}-{part}" data-table="{table.name}">')
        out.append("<tr><th>Dataset</th><th></th>" + "".join(
            f'<th colspan="{per}">{_e(DATASET_TITLES.get(d, d))}</th>' for d in datasets)
            + ("<th>Run time</th>" if runtime else "") + "</tr>")
        out.append("<tr><th>Metric</th><th>runs</th>" + "".join(f"<th>{_e(m)}</th>" for _, m in columns)
                   + ("<th>s / frame</th>" if runtime else "") + "</tr>")
        width = 2 + len(columns) + (1 if runtime else 0)
        for row in table.rows:
            if row.key in table.sections:
                out.append(f'<tr class="section"><td colspan="{width}">{_e(table.sections[row.key])}</td></tr>')
            out.append(_row_html(table, row, columns, runtime))
        out.append("</table>")
    out.append('<p class="small">Values in % of N. Rows: ours (mean over the finished runs, n = their number), '
               'the paper, ours &minus; paper (green: better than the paper; all metrics are errors). Failed or '
               'unfinished runs are counted in brackets and never averaged in.'
               + (f' Run time: ours on the machine named (timing.json), the paper&rsquo;s on an {PAPER_MACHINE}.'
                  if table.name == MAIN else "") + "</p>")
    return "\n".join(out)


def _row_html(table: Table, row: Row, columns: Sequence[tuple[str, str]], runtime: bool) -> str:
    def cell(kind: str, col: tuple[str, str], text: str, cls: str = "") -> str:
        css = f' class="{cls}"' if cls else ""
        return (f'<td data-table="{table.name}" data-row="{_e(row.key)}" data-kind="{kind}" '
                f'data-col="{_e(col[0])}/{_e(col[1])}"{css}>{_e(text)}</td>')

    ours_rt, paper_rt = runtime_texts(row)
    ours = [cell("ours", c, ours_text(row.cells[c])) for c in columns]
    paper = [cell("paper", c, fmt(row.cells[c].paper)) for c in columns]
    diff = [cell("diff", c, fmt(row.cells[c].diff, True), _diff_class(row.cells[c].diff)) for c in columns]
    def rt(kind: str, text: str) -> str:
        return (f'<td data-table="{table.name}" data-row="{_e(row.key)}" data-kind="{kind}" '
                f'data-col="runtime">{_e(text)}</td>')

    return "\n".join([
        f'<tr class="ours"><td>{_e(row.title)} (ours)</td><td>{_e(row_status(row))}</td>{"".join(ours)}'
        + (rt("ours", ours_rt) if runtime else "") + "</tr>",
        f'<tr class="paper"><td>paper</td><td></td>{"".join(paper)}' + (rt("paper", paper_rt) if runtime else "")
        + "</tr>",
        f'<tr class="diff"><td>ours &minus; paper</td><td></td>{"".join(diff)}' + ("<td></td>" if runtime else "")
        + "</tr>"])


def _runtime_html(runs: Sequence[RunRecord], paper: Mapping[tuple[str, str, str, str], float]) -> str:
    rows = ['<table class="num" id="runtime"><tr><th>run</th><th>ours (s / frame)</th><th>frames timed</th>'
            '<th>iters</th><th>machine</th><th>paper (s / frame, ' + _e(PAPER_MACHINE) + ')</th></tr>']
    for run in runs:
        seconds = run.timing.get("seconds_per_frame_median")
        if not isinstance(seconds, (int, float)):
            continue
        method = main_method(run.base_channel or 0, run.stage)
        ref = paper.get(("main", method, "", "runtime_s_1080ti"))
        rows.append(f"<tr><td>{_e(run.label)}</td><td>{seconds:.3f}</td><td>{_e(run.timing.get('frames_timed', '-'))}"
                    f"</td><td>{_e(run.timing.get('iters', '-'))}</td><td>{_e(run.timing.get('device', '?'))}</td>"
                    f"<td>{fmt(ref)}</td></tr>")
    rows.append("</table>")
    return "\n".join(rows) if len(rows) > 2 else '<p class="small">No timing.json in any run.</p>'


def _qualitative_html(table: Table) -> str:
    """Rows = datasets, columns = the table's rows with a finished run that has validation figures."""
    columns = [(row, row.runs[0]) for row in table.rows if row.runs and row.runs[0].images]
    if not columns:
        return f'<p class="small">{_e(table.title)}: no validation figures (vis/*.png) in the finished runs.</p>'
    datasets = list(dict.fromkeys(d for _, run in columns for d in run.images))
    out = [f'<h3>Qualitative: {_e(table.title)}</h3>', f'<table class="qual" id="qual-{table.name}"><tr><th></th>'
           + "".join(f"<th>{_e(row.title)}</th>" for row, _ in columns) + "</tr>"]
    for dataset in datasets:
        cells = []
        for row, run in columns:
            path = run.images.get(dataset)
            uri = data_uri(path) if path is not None else None
            cells.append(f'<td><img src="{uri}" alt="{_e(row.title)} on {_e(dataset)}" data-row="{_e(row.key)}" '
                         f'data-dataset="{_e(dataset)}"><span>{_e(path.name)}</span></td>' if uri
                         else "<td>-</td>")
        out.append(f"<tr><th>{_e(DATASET_TITLES.get(dataset, dataset))}</th>{''.join(cells)}</tr>")
    out.append("</table>")
    out.append('<p class="small">Each figure: the newest validation figure of the row&rsquo;s first finished run '
               '(fisheye montage, predicted inverse depth, error map).</p>')
    return "\n".join(out)


def _runs_html(runs: Sequence[RunRecord]) -> str:
    out = ['<table class="num" id="runs"><tr><th>status</th><th>table</th><th>run folder</th><th>variant</th><th>C</th>'
           '<th>stage</th><th>seed</th><th>code</th><th>metrics from</th><th>wandb (group / job type / tags)</th>'
           '<th>note</th></tr>']
    for run in runs:
        wb = run.wandb
        wandb_text = f"{wb.group} / {wb.job_type} / {', '.join(wb.tags)}" if wb is not None else "-"
        out.append(f'<tr data-status="{_e(run.status)}" data-run="{_e(run.path)}">'
                   f'<td class="status-{_e(run.status)}">{_e(run.status)}</td><td>{_e(table_of(run) or "-")}</td>'
                   f"<td>{_e(run.path)}</td>"
                   f"<td>{_e(run.variant)}</td><td>{_e(run.base_channel)}</td><td>{_e(run.stage)}</td>"
                   f"<td>{_e(run.seed)}</td><td>{_e(run.code)}</td><td>{_e(run.metrics_source or '-')}</td>"
                   f"<td>{_e(wandb_text)}</td><td>{_e(run.reason)}</td></tr>")
    out.append("</table>")
    return "\n".join(out)


def _curves_html(run: RunRecord) -> str:
    train = {k: v for k, v in run.curves.items() if k in ("train/loss", "train/MAE")}
    val = {k: v for k, v in run.curves.items() if k == "val/MAE" or (k.startswith("val/") and k.endswith("/MAE"))}
    charts = [svg_chart({k: v}, k) for k, v in train.items()]
    if val:
        charts.append(svg_chart(val, "validation MAE (% of N)"))
    charts = [c for c in charts if c]
    body = "".join(f"<figure>{c}</figure>" for c in charts) or '<p class="small">no curves in the CSV log</p>'
    return (f'<h3 class="status-{_e(run.status)}">{_e(run.label)} &mdash; {_e(run.status)}</h3>'
            f'<p class="small">{_e(run.path)}</p><div class="curves">{body}</div>')


def render_html(runs: Sequence[RunRecord], tables: Sequence[Table], paper: Mapping[tuple[str, str, str, str], float],
                title: str, inputs: Sequence[str]) -> str:
    """The dashboard as one HTML document."""
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    warnings = [w for t in tables for w in t.warnings]
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{_e(title)}</title>",
             f"<style>{_CSS}</style>", f"<script>{_SCRIPT}</script>", "</head>",
             f'<body data-runs="{len(runs)}">', f"<h1>{_e(title)}</h1>",
             f'<p class="small">Generated {datetime.now():%Y-%m-%d %H:%M} from {_e(", ".join(inputs))}. '
             f"{len(runs)} run folders: " + _e(", ".join(f"{n} {s}" for s, n in sorted(counts.items()))) + "</p>"]
    if warnings:
        parts.append('<h2>Warnings</h2><div id="warnings">' + "".join(f'<div class="warn">{_e(w)}</div>'
                                                                       for w in warnings) + "</div>")
    parts.append("<h2>Tables</h2>")
    parts += [_table_html(t) for t in tables]
    parts += ["<h2>Inference time per frame</h2>", _runtime_html(runs, paper)]
    parts.append("<h2>Qualitative comparison</h2>")
    parts += [_qualitative_html(t) for t in tables]
    parts += ["<h2>Runs</h2>", _runs_html(runs), "<h2>Training and validation curves</h2>"]
    parts += [_curves_html(r) for r in runs]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
