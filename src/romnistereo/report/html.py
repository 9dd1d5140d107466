"""A self-contained HTML dashboard: one file, images as base64 data URIs, curves as inline SVG, no network.

The first screen gives the answer: the study's status (how many runs finished, failed, are unfinished) and its
verdicts (per ablation variant the difference to the full model on the headline metric, the first test set's MAE,
with its interval, the verdict, the Holm-corrected verdict, seeds done and seeds needed where the statistics give
them). Then warnings and unreadable run folders, then per recipe group (one section each when the runs follow several
recipes) the two tables (ours / paper / difference or the deviations from the paper's recipe, run time beside the
paper's; a table without runs, and the rows without runs of the others, folded away), the ablation's statistics per
dataset (mean +- std (n), difference to the full model with its interval, verdict, Kendall's tau), the ablation's
learning curves overlaid (train loss, validation MAE, learning rate), inference time per run, a qualitative figure
per table (the runs' newest validation figures, scaled to their display size, one row per dataset as in the paper),
the list of runs with their status and recipe, and training / validation curves per run.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from romnistereo.report.collect import FAILED, FINISHED, METRICS, UNFINISHED, UNTESTED, RunRecord
from romnistereo.report.stats import (
    AGAINST_PAPER,
    FULL,
    LEVEL,
    PAPERS_DIRECTION,
    AblationStats,
    Difference,
    FinetuneEffect,
    Summary,
    t_quantile,
)
from romnistereo.report.tables import (
    ABLATION,
    DATASET_TITLES,
    MAIN,
    PAPER_MACHINE,
    Row,
    VARIANTS,
    Table,
    deviations_text,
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
#: CSS width of a qualitative figure, and the pixel density it is embedded for (a 2x display stays sharp).
QUAL_WIDTH = 300
PIXEL_RATIO = 2
#: The headline metric of the verdicts (on the runs' first test set).
HEADLINE_METRIC = "MAE"

_CSS = """
body { font-family: -apple-system, 'Segoe UI', Helvetica, Arial, sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.4em; margin: 0 0 .3em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; }
h3 { margin-bottom: .3em; }
p, li, .warn, .sanity, summary { overflow-wrap: anywhere; }
.wide { max-width: 100%; overflow-x: auto; }
table.num { border-collapse: collapse; font-size: 12px; margin: .5em 0 1em; }
table.num th, table.num td { border: 1px solid #ddd; padding: 2px 6px; text-align: right; white-space: nowrap; }
table.num th:first-child, table.num td:first-child { text-align: left; }
table#runs td, table#runs th { white-space: normal; }
table#runs td.path { overflow-wrap: anywhere; min-width: 12em; text-align: left; }
table.stats td { white-space: normal; }
tr.ours td { background: #f4f8ff; font-weight: 600; } tr.paper td { color: #555; } tr.diff td { color: #555; }
td.better { color: #137333 !important; } td.worse { color: #b3261e !important; }
tr.section td { background: #eee; font-style: italic; text-align: left; }
.status-finished { color: #137333; } .status-failed { color: #b3261e; font-weight: 600; }
.status-unfinished, .status-untested { color: #a15c00; font-weight: 600; }
#status { font-size: 15px; margin: .4em 0; } #status p { margin: .2em 0; }
#verdicts h2 { margin-top: .6em; } #verdicts h3 { font-size: 1em; margin: .6em 0 0; }
table.verdicts { font-size: 13px; }
table.verdicts td.verdict, table.verdicts th.verdict { text-align: left; }
.warn { background: #fff4e5; border-left: 4px solid #f0a020; padding: .4em .8em; margin: .3em 0; }
.sanity { background: #fdecea; border-left: 4px solid #b3261e; padding: .4em .8em; margin: .3em 0; }
details.fold { margin: .5em 0 1em; } details.fold > summary { cursor: pointer; color: #444; }
.curves { display: flex; flex-wrap: wrap; gap: 12px; } .curves figure { margin: 0; max-width: 100%; }
svg.chart { max-width: 100%; height: auto; }
figcaption { font-size: 12px; color: #444; }
table.qual { table-layout: fixed; border-collapse: collapse; }
table.qual td, table.qual th { vertical-align: top; text-align: center; font-size: 11px; padding: 3px; }
table.qual img { width: 100%; max-width: 300px; height: auto; display: block; margin: 0 auto; image-rendering: auto; }
.small { font-size: 12px; color: #555; }
"""

# Sets on <body>, for the browser test: data-images-loaded="<ok>/<total>" once every image reports a decoded size (a
# failed image counts as not ok), data-charts-drawn="<ok>/<total>" for the SVG charts laid out with a size and
# lines, and data-layout (JSON: the viewport, the document's scroll width, the page boxes of the elements marked
# data-box and whether they show).
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-images-loaded', ok + '/' + imgs.length);
  var charts = Array.prototype.slice.call(document.querySelectorAll('svg.chart'));
  var drawn = charts.filter(function (c) {
    var box = c.getBoundingClientRect();
    return box.width > 0 && box.height > 0 && c.querySelectorAll('polyline, circle, rect.bar').length > 0;
  }).length;
  document.body.setAttribute('data-charts-drawn', drawn + '/' + charts.length);
  var boxes = {};
  document.querySelectorAll('[data-box]').forEach(function (el) {
    var b = el.getBoundingClientRect();
    // checkVisibility: false inside a closed <details>, whose content keeps a layout size in Chromium.
    boxes[el.getAttribute('data-box')] = {top: b.top + window.scrollY, bottom: b.bottom + window.scrollY,
                                         left: b.left, right: b.right, height: b.height,
                                         visible: el.checkVisibility ? el.checkVisibility() : b.height > 0};
  });
  document.body.setAttribute('data-layout', JSON.stringify({
    viewport: [window.innerWidth, window.innerHeight], scrollWidth: document.documentElement.scrollWidth,
    clientWidth: document.documentElement.clientWidth, boxes: boxes}));
  document.body.setAttribute('data-rendered', 'true');
});
"""


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def data_uri(path: Path, max_width: int | None = None) -> str | None:
    """An image as a PNG ``data:`` URI, scaled down (area interpolation) to at most ``max_width`` pixels wide;
    None when it cannot be read. An image already that narrow is embedded as its own bytes."""
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    if max_width is not None:
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            return None
        height, width = image.shape[:2]
        if width > max_width:
            size = (max_width, max(1, round(height * max_width / width)))
            ok, encoded = cv2.imencode(".png", cv2.resize(image, size, interpolation=cv2.INTER_AREA),
                                       [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if not ok:
                return None
            raw = encoded.tobytes()
    return "data:image/png;base64," + base64.b64encode(raw).decode("ascii")


def _thin(points: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    finite = [(x, y) for x, y in points if math.isfinite(x) and math.isfinite(y)]
    if len(finite) <= _MAX_POINTS:
        return finite
    stride = len(finite) / _MAX_POINTS
    return [finite[int(i * stride)] for i in range(_MAX_POINTS)] + [finite[-1]]


def nice_step(lo: float, hi: float, count: int = 5) -> float:
    """The smallest step of 1, 2 or 5 x 10^k that cuts [lo, hi] into at most ``count`` intervals."""
    raw = (hi - lo) / max(1, count)
    power = 10.0 ** math.floor(math.log10(raw))
    return next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw * (1 - 1e-9))


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values (multiples of a 1-2-5 x 10^k step, :func:`nice_step`) inside [lo, hi]: about ``count``
    intervals, e.g. 0, 2000, ..., 10000 for [0, 10000] and 11.2, 11.22, ..., 11.3 for [11.2, 11.3]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    step = nice_step(lo, hi, count)
    first, last = math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9)
    return [round(k * step, 12) for k in range(first, last + 1)]


def nice_axis(lo: float, hi: float, count: int = 5, min_step: float = 0.0) -> tuple[float, float, list[float]]:
    """[lo, hi] widened to the enclosing multiples of its :func:`nice_step` (at least ``min_step``: 1 for whole
    training steps), and the ticks at every step."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return lo, hi, [lo]
    step = max(nice_step(lo, hi, count), min_step)
    first, last = math.floor(lo / step + 1e-9), math.ceil(hi / step - 1e-9)
    ticks = [round(k * step, 12) for k in range(first, last + 1)]
    return ticks[0], ticks[-1], ticks


def _decimals(step: float) -> int:
    """Decimals that show a multiple of ``step`` exactly (2 for 0.05 or 0.02, 0 for 2000)."""
    for digits in range(0, 13):
        if abs(round(step, digits) - step) <= 1e-9 * abs(step):
            return digits
    return 12


def _number(value: float, digits: int) -> str:
    text = f"{value:,.{digits}f}"
    return "0" if text.lstrip("-").strip("0.,") == "" else text


def tick_labels(ticks: Sequence[float]) -> list[str]:
    """Labels of linear-axis ticks with thousands separators and one number of decimals, as many as the spacing
    needs: "0", "2,000", ..., "10,000"; "11.20", "11.25", "11.30" (never 1e+03 or 11.2 for 11.25)."""
    if len(ticks) < 2:
        return [value_label(t) for t in ticks]
    step = min(abs(b - a) for a, b in zip(ticks, ticks[1:]))
    return [_number(t, _decimals(step)) for t in ticks]


def value_label(value: float) -> str:
    """One round number as a label with as few decimals as show it exactly: "1,000", "0.0005", "2.5"."""
    if value == 0 or not math.isfinite(value):
        return "0" if value == 0 else str(value)
    if abs(value) < 1e-6:
        return f"{value:.0e}"
    significant = f"{value:.6g}"  # the value to six significant digits, then its decimals
    return _number(value, _decimals(float(significant)))


def log_ticks(lo: float, hi: float) -> list[float]:
    """Ticks of a log10 axis spanning [lo, hi] (log10 values) at 1, 2, 5 x 10^k (only 10^k over many decades);
    within less than a decade, round linear values (:func:`nice_ticks`) at their log10 positions."""
    marks = (1.0, 2.0, 5.0) if hi - lo < 3 else (1.0,)
    ticks = [k + math.log10(m) for k in range(math.floor(lo), math.ceil(hi) + 1) for m in marks]
    ticks = [t for t in ticks if lo - 1e-9 <= t <= hi + 1e-9]
    if len(ticks) >= 2:
        return ticks
    linear = [math.log10(v) for v in nice_ticks(10 ** lo, 10 ** hi, 4) if v > 0]
    return linear if len(linear) >= 2 else [lo, hi]


#: A legend entry: (label, colour, SVG dash pattern; "" for a solid line).
LegendEntry = tuple[str, str, str]


def _legend_svg(entries: Sequence[LegendEntry], left: int, top: float, width: int) -> tuple[list[str], float]:
    """Legend entries (a line sample and its label) flowed in rows from (left, top) within ``width``; returns the
    SVG parts and the height they take."""
    parts, x, y, row_height = [], float(left), top + 10, 14
    for label, color, dash in entries:
        span = 26 + 6.2 * len(label) + 12  # sample, label at about 6.2 px a character (10 px font), gap
        if x > left and x + span > left + width:
            x, y = float(left), y + row_height
        dash_attr = f' stroke-dasharray="{dash}"' if dash else ""
        parts.append(f'<line x1="{x:.1f}" x2="{x + 22:.1f}" y1="{y - 3:.1f}" y2="{y - 3:.1f}" stroke="{color}" '
                     f'stroke-width="2"{dash_attr} class="legend-sample"/>'
                     f'<text x="{x + 26:.1f}" y="{y:.1f}" font-size="10" fill="#222" class="legend">{_e(label)}'
                     "</text>")
        x += span
    return parts, (y - top + 6 if entries else 0.0)


def svg_chart(series: Mapping[str, Sequence[tuple[float, float]]], title: str, xlabel: str = "step",
              width: int = 380, height: int = 200, ylabel: str = "",
              styles: Mapping[str, tuple[str, str]] | None = None,
              legend: Sequence[tuple[str, str] | LegendEntry] | None = None, log_y: bool = False) -> str:
    """Line chart of ``{name: [(x, y)]}`` as inline SVG: axes with round ticks and grid lines, axis labels, and a
    legend below the plot area (the SVG grows by its height beyond ``height``).

    ``styles`` maps a series to (colour, SVG dash pattern); ``legend`` lists (label, colour[, dash]) entries, by
    default one per series when there are several. Linear axes run from tick to tick (:func:`nice_ticks`); ``log_y``
    plots log10(y) for positive values (losses spanning decades).
    """
    lines = {name: _thin(points) for name, points in series.items()}
    if log_y:
        lines = {name: [(x, math.log10(y)) for x, y in pts if y > 0] for name, pts in lines.items()}
    lines = {name: pts for name, pts in lines.items() if pts}
    if not lines:
        return ""
    xs = [x for pts in lines.values() for x, _ in pts]
    ys = [y for pts in lines.values() for _, y in pts]
    x0, x1 = min(xs), max(xs)
    y0, y1 = min(ys), max(ys)
    if x1 == x0:
        x0, x1 = x0 - 0.5, x0 + 0.5
    if y1 == y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    # Linear axes end on round values, so the first and last tick sit at the plot's edges.
    x0, x1, x_ticks = nice_axis(x0, x1, min_step=1.0 if all(float(x).is_integer() for x in xs) else 0.0)
    if log_y:
        y_ticks = log_ticks(y0, y1)
        y_labels = [value_label(10 ** t) for t in y_ticks]
    else:
        y0, y1, y_ticks = nice_axis(y0, y1)
        y_labels = tick_labels(y_ticks)
    left, right, top, bottom = 58, 12, 22, 36
    pw, ph = width - left - right, height - top - bottom

    def px(x: float) -> float:
        return left + (x - x0) / (x1 - x0) * pw

    def py(y: float) -> float:
        return top + (1 - (y - y0) / (y1 - y0)) * ph

    entries: list[LegendEntry] = [(e[0], e[1], e[2] if len(e) > 2 else "") for e in legend] if legend is not None \
        else [(name, *(styles or {}).get(name, (_COLORS[i % len(_COLORS)], ""))) for i, name in enumerate(lines)]
    if legend is None and len(entries) < 2:
        entries = []  # one line: the title names it
    legend_parts, legend_height = _legend_svg(entries, left, height - 2, pw)
    total = round(height + legend_height)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{total}" '
             f'viewBox="0 0 {width} {total}" class="chart" data-title="{_e(title)}" data-series="{len(lines)}">',
             f'<text x="{left}" y="14" font-size="12" font-weight="600">{_e(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#999"/>']
    for value, label in zip(y_ticks, y_labels):
        y = py(value)
        parts.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e4e4e4"/>'
                     f'<line x1="{left - 3}" x2="{left}" y1="{y:.1f}" y2="{y:.1f}" stroke="#666"/>'
                     f'<text x="{left - 5}" y="{y + 3:.1f}" font-size="10" text-anchor="end" class="ytick">'
                     f'{_e(label)}</text>')
    for value, label in zip(x_ticks, tick_labels(x_ticks)):
        x = px(value)
        parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{top + ph}" y2="{top + ph + 3}" stroke="#666"/>'
                     f'<text x="{x:.1f}" y="{top + ph + 13}" font-size="10" text-anchor="middle" class="xtick">'
                     f'{_e(label)}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{height - 8}" font-size="10" text-anchor="middle">{_e(xlabel)}</text>')
    if ylabel:
        parts.append(f'<text x="11" y="{top + ph / 2}" font-size="10" text-anchor="middle" '
                     f'transform="rotate(-90 11 {top + ph / 2})">{_e(ylabel + (" (log)" if log_y else ""))}</text>')
    for i, (name, pts) in enumerate(lines.items()):
        color, dash = (styles or {}).get(name, (_COLORS[i % len(_COLORS)], ""))
        dash_attr = f' stroke-dasharray="{dash}"' if dash else ""
        if len(pts) == 1:
            x, y = pts[0]
            parts.append(f'<circle cx="{px(x):.1f}" cy="{py(y):.1f}" r="3" fill="{color}"><title>{_e(name)}</title>'
                         '</circle>')
        else:
            coords = " ".join(f"{px(x):.1f},{py(y):.1f}" for x, y in pts)
            parts.append(f'<polyline fill="none" stroke="{color}" stroke-width="1.5"{dash_attr} points="{coords}">'
                         f'<title>{_e(name)}</title></polyline>')
    parts += legend_parts
    parts.append("</svg>")
    return "".join(parts)


def _diff_class(diff: float | None) -> str:
    if diff is None:
        return ""
    return "better" if diff < 0 else "worse" if diff > 0 else ""


def _rows_table_html(table: Table, rows: Sequence[Row], suffix: str = "") -> str:
    """The given rows of ``table`` in the paper's layout (one HTML table per part, :func:`table_parts`)."""
    out = []
    for part, (columns, runtime) in enumerate(table_parts(table)):
        datasets = list(dict.fromkeys(d for d, _ in columns))
        per = len(columns) // len(datasets)
        out.append(f'<div class="wide"><table class="num" id="table-{table.name}-{part}{suffix}" '
                   f'data-table="{table.name}" data-box="table-{table.name}-{part}{suffix}">')
        out.append("<tr><th>Dataset</th><th></th>" + "".join(
            f'<th colspan="{per}">{_e(DATASET_TITLES.get(d, d))}</th>' for d in datasets)
            + ("<th>Run time</th>" if runtime else "") + "</tr>")
        out.append("<tr><th>Metric</th><th>runs</th>" + "".join(f"<th>{_e(m)}</th>" for _, m in columns)
                   + ("<th>s / frame</th>" if runtime else "") + "</tr>")
        width = 2 + len(columns) + (1 if runtime else 0)
        shown, section = {id(r) for r in rows}, None
        for row in table.rows:
            section = table.sections.get(row.key, section)
            if id(row) not in shown:
                continue
            if section is not None:  # the section's title before its first shown row
                out.append(f'<tr class="section"><td colspan="{width}">{_e(section)}</td></tr>')
                section = None
            out.append(_row_html(table, row, columns, runtime))
        out.append("</table></div>")
    return "\n".join(out)


def _table_note(table: Table) -> str:
    return ('<p class="small">Values in % of N. Rows: ours (mean over the finished runs, n = their number), '
            'the paper, ours &minus; paper (green: better than the paper; all metrics are errors). Failed or '
            'unfinished runs are counted in brackets and never averaged in. ours &minus; paper only for rows whose '
            'runs record the paper&rsquo;s recipe (config.yaml <code>recipe.paper</code>); other rows name their '
            'deviations instead.'
            + (f' Run time: ours on the machine named (timing.json), the paper&rsquo;s on an {PAPER_MACHINE}.'
               if table.name == MAIN else "") + "</p>")


def _table_html(table: Table) -> str:
    """A table with runs in full except its rows without runs, which are folded into a closed ``<details>``; a
    table without any run (finished or not) folded whole, under a one-line summary of what it holds."""
    with_runs = [row for row in table.rows if row.runs or row.not_finished]
    empty = [row for row in table.rows if not (row.runs or row.not_finished)]
    if not with_runs:
        return (f'<details class="fold" data-fold="table" data-table="{table.name}" id="fold-{table.name}" '
                f'data-box="fold-{table.name}"><summary>{_e(table.title)}: no runs in these folders, only the '
                f'paper&rsquo;s numbers ({len(table.rows)} rows)</summary>'
                + _rows_table_html(table, table.rows) + _table_note(table) + "</details>")
    out = [f'<h3>{_e(table.title)}</h3>', _rows_table_html(table, with_runs)]
    if empty:
        names = ", ".join(row.title for row in empty)
        out.append(f'<details class="fold" data-fold="rows" data-table="{table.name}" id="fold-{table.name}-rows" '
                   f'data-box="fold-{table.name}-rows"><summary>{len(empty)} rows without runs, only the '
                   f'paper&rsquo;s numbers: {_e(names)}</summary>'
                   + _rows_table_html(table, empty, "-empty") + "</details>")
    out.append(_table_note(table))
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

    if row.runs and not row.paper_recipe:
        # Unlike recipes give no like-with-like difference: the deviations stand in its place.
        last = (f'<tr class="diff"><td>not the paper&rsquo;s recipe</td><td></td>'
                f'<td colspan="{len(columns) + (1 if runtime else 0)}" data-table="{table.name}" '
                f'data-row="{_e(row.key)}" data-kind="deviations" data-col="deviations" style="text-align:left">'
                f'{_e(deviations_text(row))}</td></tr>')
    else:
        last = (f'<tr class="diff"><td>ours &minus; paper</td><td></td>{"".join(diff)}'
                + ("<td></td>" if runtime else "") + "</tr>")
    return "\n".join([
        f'<tr class="ours"><td>{_e(row.title)} (ours)</td><td>{_e(row_status(row))}</td>{"".join(ours)}'
        + (rt("ours", ours_rt) if runtime else "") + "</tr>",
        f'<tr class="paper"><td>paper</td><td></td>{"".join(paper)}' + (rt("paper", paper_rt) if runtime else "")
        + "</tr>", last])


def _runtime_html(runs: Sequence[RunRecord], paper: Mapping[tuple[str, str, str, str], float]) -> str:
    rows = ['<div class="wide"><table class="num" id="runtime"><tr><th>run</th><th>ours (s / frame)</th>'
            '<th>frames timed</th>'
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
    rows.append("</table></div>")
    return "\n".join(rows) if len(rows) > 2 else '<p class="small">No timing.json in any run.</p>'


def _qualitative_html(table: Table) -> str:
    """Rows = datasets, columns = the table's rows with a finished run that has validation figures."""
    columns = [(row, row.runs[0]) for row in table.rows if row.runs and row.runs[0].images]
    if not columns:
        return f'<p class="small">{_e(table.title)}: no validation figures (vis/*.png) in the finished runs.</p>'
    datasets = list(dict.fromkeys(d for _, run in columns for d in run.images))
    # Columns share the page's width (never wider than the figures' display width): the row never overflows.
    width = 90 + len(columns) * (QUAL_WIDTH + 8)
    out = [f'<h3>Qualitative: {_e(table.title)}</h3>',
           f'<table class="qual" id="qual-{table.name}" data-box="qual-{table.name}" '
           f'style="width: min(100%, {width}px)"><tr><th style="width: 84px"></th>'
           + "".join(f"<th>{_e(row.title)}</th>" for row, _ in columns) + "</tr>"]
    for dataset in datasets:
        cells = []
        for row, run in columns:
            path = run.images.get(dataset)
            uri = data_uri(path, QUAL_WIDTH * PIXEL_RATIO) if path is not None else None
            cells.append(f'<td><img src="{uri}" alt="{_e(row.title)} on {_e(dataset)}" data-row="{_e(row.key)}" '
                         f'data-dataset="{_e(dataset)}"><span>{_e(path.name)}</span></td>' if uri
                         else "<td>-</td>")
        out.append(f"<tr><th>{_e(DATASET_TITLES.get(dataset, dataset))}</th>{''.join(cells)}</tr>")
    out.append("</table>")
    out.append('<p class="small">Each figure: the newest validation figure of the row&rsquo;s first finished run '
               '(fisheye montage, predicted inverse depth, GT, error map) for the first validation frame, so the '
               'same frame for every run with the same validation split.</p>')
    return "\n".join(out)


def _runs_html(runs: Sequence[RunRecord], run_groups: Mapping[str, int] | None = None) -> str:
    group_head = "<th>recipe group</th>" if run_groups else ""
    out = ['<div class="wide"><table class="num" id="runs" data-box="runs"><tr><th>status</th><th>table</th>'
           + group_head + '<th>run folder</th><th>variant</th><th>C</th><th>stage</th><th>seed</th><th>code</th>'
           '<th>recipe</th>'
           '<th>lineage (parent)</th><th>metrics from</th><th>wandb (group / job type / tags)</th><th>note</th></tr>']
    for run in runs:
        wb = run.wandb
        wandb_text = f"{wb.group} / {wb.job_type} / {', '.join(wb.tags)}" if wb is not None else "-"
        recipe = "paper" if run.paper_recipe else "deviates: " + "; ".join(run.deviations)
        lineage = run.config.get("lineage") or {}
        parent = str(lineage.get("parent_run_dir") or lineage.get("parent_checkpoint") or "-") \
            if isinstance(lineage, dict) else str(lineage)
        out.append(f'<tr data-status="{_e(run.status)}" data-run="{_e(run.path)}">'
                   f'<td class="status-{_e(run.status)}">{_e(run.status)}</td><td>{_e(table_of(run) or "-")}</td>'
                   + (f'<td data-kind="group">{_e(run_groups.get(str(run.path), "-"))}</td>' if run_groups else "")
                   + f'<td class="path">{_e(run.path)}</td>'
                   f"<td>{_e(run.variant)}</td><td>{_e(run.base_channel)}</td><td>{_e(run.stage)}</td>"
                   f"<td>{_e(run.seed)}</td><td>{_e(run.code)}</td>"
                   f'<td data-kind="recipe">{_e(recipe)}</td><td>{_e(parent)}</td>'
                   f"<td>{_e(run.metrics_source or '-')}</td>"
                   f'<td>{_e(wandb_text)}</td><td class="path">{_e(run.reason)}</td></tr>')
    out.append("</table></div>")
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


_VERDICT_CLASS = {"paper's direction": "better", "against the paper": "worse"}
_DASHES = ("", "5,3", "2,2", "8,3,2,3", "1,3")


def std_text(std: float | None) -> str:
    """A standard deviation with two decimals; a dash where there is none (a single run)."""
    return "&ndash;" if std is None or not math.isfinite(std) else f"{std:.2f}"


def summary_text(summary: Summary) -> str:
    """``mean &plusmn; std (n=...)`` as HTML."""
    return f"{summary.mean:.2f} &plusmn; {std_text(summary.std)} (n={summary.n})"


def _finetune_html(effects: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]]) -> str:
    """Per C: the pretrained parents and the fine-tuned children side by side on the finetune's datasets, with
    ``finetune - pretrain`` and its interval over seeds."""
    if not effects:
        return ('<p class="small">No C of the main table has finished runs in both stages: no pretrain -&gt; '
                'finetune comparison.</p>')
    out = ['<div class="wide"><table class="num stats" id="finetune-effect"><tr><th>C</th><th>dataset</th>'
           '<th>metric</th>'
           '<th>pretrained (parent)</th><th>fine-tuned (child)</th><th>finetune &minus; pretrain '
           f'[{LEVEL:.0%} interval]</th><th>verdict</th></tr>']
    for channels, per_dataset in sorted(effects.items()):
        for dataset, per_metric in per_dataset.items():
            for metric, e in per_metric.items():
                interval = (f"[{e.low:+.2f}, {e.high:+.2f}]" if e.low is not None and e.high is not None
                            else "[no interval: n &lt; 2]")
                out.append(
                    f'<tr data-kind="finetune" data-row="C{channels}" data-col="{_e(dataset)}/{_e(metric)}">'
                    f"<td>{channels}</td><td>{_e(DATASET_TITLES.get(dataset, dataset))}</td><td>{_e(metric)}</td>"
                    f"<td>{summary_text(e.pretrain)}</td><td>{summary_text(e.finetune)}</td>"
                    f"<td>{e.diff:+.2f} {interval}</td><td>{_e(e.verdict)}</td></tr>")
    out.append("</table></div>")
    return "".join(out)


def _stats_html(stats: AblationStats) -> str:
    """Per dataset: each variant's mean +- std (n), its difference to the full model with the interval, the verdict;
    then the constant predictor and Kendall's tau against the paper's rows."""
    titles = dict(VARIANTS)
    datasets = list(dict.fromkeys(d for per in stats.summaries.values() for d in per))
    if not datasets:
        return '<p class="small">No finished ablation runs: no statistics.</p>'
    out = []
    for dataset in datasets:
        metrics = [m for m in METRICS if any(m in per.get(dataset, {}) for per in stats.summaries.values())]
        out.append(f"<h3>{_e(DATASET_TITLES.get(dataset, dataset))}</h3>")
        out.append(f'<div class="wide"><table class="num stats" id="stats-{_e(dataset)}"><tr><th>variant</th>'
                   + "".join(f"<th>{_e(m)}</th>" for m in metrics) + "</tr>")
        for variant, title in titles.items():
            cells = []
            for metric in metrics:
                summary = stats.summaries.get(variant, {}).get(dataset, {}).get(metric)
                if summary is None:
                    cells.append("<td>-</td>")
                    continue
                lines = [summary_text(summary)]
                diff = stats.differences.get(variant, {}).get(dataset, {}).get(metric)
                cls = ""
                if diff is not None:
                    interval = (f"[{diff.low:+.2f}, {diff.high:+.2f}]" if diff.low is not None and diff.high is not None
                                else "[no interval: n &lt; 2]")
                    paper = f"; paper &Delta; {diff.paper_diff:+.2f}" if diff.paper_diff is not None else ""
                    lines.append(f"&Delta; {diff.diff:+.2f} {interval}{paper}")
                    lines.append(_e(diff.verdict) + f" (Holm: {_e(diff.verdict_holm)})")
                    cls = _VERDICT_CLASS.get(diff.verdict, "")
                elif variant == FULL:
                    lines.append("reference")
                cells.append(f'<td data-table="stats" data-row="{_e(variant)}" data-kind="stats" '
                             f'data-col="{_e(dataset)}/{_e(metric)}"'
                             + (f' data-verdict="{_e(diff.verdict)}"' if diff is not None else "")
                             + (f' class="{cls}"' if cls else "") + ">" + "<br>".join(lines) + "</td>")
            out.append(f"<tr><td>{_e(title)}</td>{''.join(cells)}</tr>")
        constant = stats.constant.get(dataset, {})
        out.append("<tr><td>constant predictor</td>" + "".join(
            f'<td data-table="stats" data-row="constant" data-kind="constant" data-col="{_e(dataset)}/{_e(m)}">'
            f"{fmt(constant.get(m))}</td>" for m in metrics) + "</tr>")
        taus = stats.tau.get(dataset, {})
        tau_cells = []
        for metric in metrics:
            found = taus.get(metric)
            text = (f"&tau; = {found.tau:+.2f} ({found.rows} rows, p = {fmt(found.p)})"
                    if found and found.tau is not None else (f"- ({found.rows} rows)" if found else "no paper value"))
            tau_cells.append(f'<td data-table="stats" data-row="tau" data-kind="tau" data-col="{_e(dataset)}/'
                             f'{_e(metric)}">{text}</td>')
        out.append(f"<tr><td>Kendall&rsquo;s &tau; vs the paper</td>{''.join(tau_cells)}</tr></table></div>")
    out.append(f'<p class="small">Per variant: mean &plusmn; sample standard deviation over seeds (n = seeds). '
               f'&Delta; = variant &minus; full model with its {LEVEL:.0%} Welch interval over the two groups of '
               f'seeds, and the paper&rsquo;s &Delta;. Verdict: the interval excludes 0 on the paper&rsquo;s side '
               f'(paper&rsquo;s direction), on the other side (against the paper), or not at all / fewer than two '
               f'seeds (not resolved); in brackets the verdict with Holm&rsquo;s correction over the table. '
               f'&tau;: rank agreement of our row means with the paper&rsquo;s numbers (exact p).</p>')
    return "\n".join(out)


def mean_interval(summary: Summary, level: float = LEVEL) -> tuple[float, float] | None:
    """The t interval of a variant's mean over its seeds, or None for a single seed."""
    if summary.n < 2 or summary.std is None:
        return None
    half = t_quantile(0.5 + level / 2.0, summary.n - 1) * summary.std / math.sqrt(summary.n)
    return summary.mean - half, summary.mean + half


def svg_bars(bars: Sequence[tuple[str, Summary, str]], title: str, ylabel: str, reference: float | None = None,
             width: int = 300, height: int = 220) -> str:
    """Bars of (label, summary, colour): the mean with its 95 % interval over seeds as an error bar, and a dashed
    line at ``reference`` (the constant predictor)."""
    if not bars:
        return ""
    intervals = [mean_interval(s) for _, s, _ in bars]
    tops = [hi for iv in intervals if iv for hi in iv[1:]] + [s.mean for _, s, _ in bars]
    tops += [reference] if reference is not None else []
    lows = [iv[0] for iv in intervals if iv] + [0.0]
    y0, y1 = min(lows), max(tops)
    y1 = y1 if y1 > y0 else y0 + 1.0
    ticks = nice_ticks(y0, y1)
    if len(ticks) > 1 and ticks[-1] < y1:  # end the axis on a tick above the highest bar / reference
        ticks.append(ticks[-1] + ticks[1] - ticks[0])
    y1 = max(y1, ticks[-1])
    left, right, top, bottom = 50, 8, 22, 34
    pw, ph = width - left - right, height - top - bottom

    def py(y: float) -> float:
        return top + (1 - (y - y0) / (y1 - y0)) * ph

    slot = pw / len(bars)
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
             f'viewBox="0 0 {width} {height}" class="chart bars" '
             f'data-title="{_e(title)}" data-series="{len(bars)}">',
             f'<text x="{left}" y="14" font-size="12" font-weight="600">{_e(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#999"/>']
    for value, label in zip(ticks, tick_labels(ticks)):
        y = py(value)
        parts.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e4e4e4"/>'
                     f'<text x="{left - 5}" y="{y + 3:.1f}" font-size="10" text-anchor="end" class="ytick">'
                     f'{_e(label)}</text>')
    parts.append(f'<text x="11" y="{top + ph / 2}" font-size="10" text-anchor="middle" '
                 f'transform="rotate(-90 11 {top + ph / 2})">{_e(ylabel)}</text>')
    for i, ((label, summary, color), interval) in enumerate(zip(bars, intervals)):
        x = left + slot * i + slot * 0.15
        w = slot * 0.7
        y = py(summary.mean)
        base = py(max(y0, 0.0))
        parts.append(f'<rect x="{x:.1f}" y="{min(y, base):.1f}" width="{w:.1f}" height="{abs(base - y):.1f}" '
                     f'fill="{color}" opacity="0.8" class="bar">'
                     f"<title>{_e(label)}: {summary.mean:.3g} (n={summary.n})</title>"
                     "</rect>")
        if interval is not None:
            cx = x + w / 2
            lo, hi = py(interval[0]), py(interval[1])
            parts.append(f'<line x1="{cx:.1f}" x2="{cx:.1f}" y1="{lo:.1f}" y2="{hi:.1f}" stroke="#222" '
                         f'class="errorbar"/><line x1="{cx - 4:.1f}" x2="{cx + 4:.1f}" y1="{lo:.1f}" y2="{lo:.1f}" '
                         f'stroke="#222"/><line x1="{cx - 4:.1f}" x2="{cx + 4:.1f}" y1="{hi:.1f}" y2="{hi:.1f}" '
                         'stroke="#222"/>')
        lx = x + w / 2
        parts.append(f'<text x="{lx:.1f}" y="{top + ph + 12}" font-size="9" text-anchor="middle">{_e(label)}</text>'
                     f'<text x="{lx:.1f}" y="{top + ph + 23}" font-size="9" text-anchor="middle">n={summary.n}</text>')
    if reference is not None:
        y = py(reference)
        parts.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#555" '
                     f'stroke-dasharray="4,3" class="reference"/><text x="{left + pw - 3}" y="{y - 3:.1f}" '
                     f'font-size="9" text-anchor="end" fill="#555">constant predictor</text>')
    parts.append("</svg>")
    return "".join(parts)


#: Bar labels short enough for a bar's width.
_SHORT = {"interleaving": "interleave", "all_weighting": "all-weight", "no_grid_embedding": "w/o grid",
          "zero_context": "w/o context", "full": "full"}


def _bars_html(stats: AblationStats) -> str:
    """Per dataset and metric: each variant's mean with its 95 % interval over seeds, beside the constant predictor."""
    titles = _SHORT
    colors = {v: _COLORS[i % len(_COLORS)] for i, v in enumerate(titles)}
    out = []
    for dataset in dict.fromkeys(d for per in stats.summaries.values() for d in per):
        charts = []
        for metric in METRICS:
            bars = [(titles[v], stats.summaries[v][dataset][metric], colors[v]) for v in titles
                    if metric in stats.summaries.get(v, {}).get(dataset, {})]
            unit = "% of N" if metric in ("MAE", "RMS") else "% of pixels"
            chart = svg_bars(bars, f"{DATASET_TITLES.get(dataset, dataset)} {metric}", f"{metric} ({unit})",
                             stats.constant.get(dataset, {}).get(metric), width=340)
            if chart:
                charts.append(f'<figure data-bars="{_e(dataset)}/{_e(metric)}">{chart}</figure>')
        if charts:
            out.append('<div class="curves">' + "".join(charts) + "</div>")
    if not out:
        return ""
    return "\n".join(out) + ('<p class="small">Bars: mean over seeds; error bars: its 95 % t interval (none for a '
                              'single seed); dashed: the constant predictor on the same test frames.</p>')


def _overlay_html(runs: Sequence[RunRecord]) -> str:
    """Train loss, validation MAE and learning rate of every finished-or-not ablation run on shared axes: one colour
    per variant, one dash pattern per seed."""
    order = [v for v, _ in VARIANTS]
    chosen = [r for r in runs if table_of(r) == "ablation" and r.curves]
    if not chosen:
        return '<p class="small">No CSV curves (csv/metrics.csv) in the ablation runs.</p>'
    variants = [v for v in order if any(r.variant == v for r in chosen)] + sorted(
        {r.variant for r in chosen} - set(order))
    colors = {v: _COLORS[i % len(_COLORS)] for i, v in enumerate(variants)}
    seeds = list(dict.fromkeys(str(r.seed) for r in chosen))
    # Colours name the variants, dash patterns the seeds: both in the legend below each plot.
    legend = [(dict(VARIANTS).get(v, v), colors[v], "") for v in variants] + [
        (f"seed {s}", "#555", _DASHES[i % len(_DASHES)]) for i, s in enumerate(seeds)]
    charts = []
    specs = [("train loss", "train/loss", "loss", True), ("validation MAE", "val/MAE", "MAE (% of N)", False)]
    lr_keys = sorted({k for r in chosen for k in r.curves if k.startswith("lr-")})
    specs += [(f"learning rate ({k[3:]})", k, "learning rate", True) for k in lr_keys]
    for title, key, ylabel, log_y in specs:
        series, styles = {}, {}
        for run in chosen:
            if key in run.curves:
                name = f"{run.variant} seed {run.seed} ({run.path.name})"
                series[name] = run.curves[key]
                styles[name] = (colors[run.variant], _DASHES[seeds.index(str(run.seed)) % len(_DASHES)])
        chart = svg_chart(series, title, "training step", 560, 260, ylabel, styles, legend, log_y) if series else ""
        if chart:
            charts.append(f'<figure data-curve="{_e(key)}">{chart}</figure>')
    return ('<div class="curves" id="overlay">' + "".join(charts) + "</div>"
            + '<p class="small">One colour per variant, one dash pattern per seed (both in the legend under each '
              "plot). Hover a line for its run.</p>")


def _study_html(study: Mapping[str, Any]) -> str:
    """A study's cells (``romni-study report``): the totals per state and the cells not finished (folded)."""
    totals = {str(k): int(v) for k, v in dict(study.get("totals") or {}).items() if v}
    cells = list(study.get("cells") or [])
    line = (f'<strong>Study</strong> {_e(study.get("title", ""))}: {len(cells)} cells, '
            + ", ".join(f'<span class="status-{_e(k)}" data-cell-count="{_e(k)}">{n} {_e(k)}</span>'
                        for k, n in totals.items())
            + (" &mdash; complete." if study.get("complete") else " &mdash; not complete."))
    out = [f"<p>{line}</p>"]
    pending = [c for c in cells if c.get("state") != FINISHED]
    if pending:
        items = "".join(f'<li><span class="status-{_e(c["state"])}">{_e(c["state"])}</span>: '
                        + _e(" ".join(f"{k}={v}" for k, v in dict(c.get("cell") or {}).items()))
                        + f' <span class="small">{_e(c.get("run_dir") or "no run yet")}'
                        + (f': {_e(c["detail"])}' if c.get("detail") else "") + "</span></li>" for c in pending)
        out.append(f'<details class="fold" data-fold="cells"><summary>{len(pending)} cells not finished: which and '
                   f'why</summary><ul class="small">{items}</ul></details>')
    return "".join(out)


def _status_html(runs: Sequence[RunRecord], unreadable: Sequence[tuple[str, str]],
                 study: Mapping[str, Any] | None = None) -> str:
    """The study's status: its cells when ``study`` gives them (``romni-study report``), then from the run records
    how many finished, failed, are unfinished (or untested), whether that is complete, and the runs that are not
    finished with why (folded)."""
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    order = [FINISHED, FAILED, UNFINISHED, UNTESTED, *sorted(set(counts) - {FINISHED, FAILED, UNFINISHED, UNTESTED})]
    finished = counts.get(FINISHED, 0)
    rest = [f'<span class="status-{_e(s)}" data-count="{_e(s)}">{counts[s]} {_e(s)}</span>'
            for s in order[1:] if counts.get(s)]
    if unreadable:
        rest.append(f'<span class="status-failed" data-count="unreadable">{len(unreadable)} unreadable</span>')
    complete = finished == len(runs) and not unreadable
    line = (f'<strong>Status:</strong> <span class="status-finished" data-count="{FINISHED}">{finished} of '
            f'{len(runs)} runs finished</span>' + (", " + ", ".join(rest) if rest else "")
            + (" &mdash; complete." if complete else " &mdash; not complete."))
    if study is not None:
        complete = complete and bool(study.get("complete"))
    out = [f'<section id="status" data-box="status" data-complete="{str(complete).lower()}">',
           _study_html(study) if study is not None else "", f"<p>{line}</p>"]
    pending = [r for r in runs if not r.finished]
    if pending:
        items = "".join(f'<li><span class="status-{_e(r.status)}">{_e(r.status)}</span>: {_e(r.label)} '
                        f'<span class="small">{_e(r.path)}: {_e(r.reason)}</span></li>' for r in pending)
        out.append(f'<details class="fold" data-fold="pending"><summary>{len(pending)} runs not finished: which '
                   f'and why</summary><ul class="small">{items}</ul></details>')
    out.append("</section>")
    return "".join(out)


def headline_dataset(stats: AblationStats, runs: Sequence[RunRecord]) -> str | None:
    """The verdicts' test set: the first of ``data.test_sets`` of the finished ablation runs that has a
    difference, else the first test set with one (None without any difference)."""
    candidates = list(dict.fromkeys(d for per in stats.differences.values() for d in per))
    for run in runs:
        if run.finished and table_of(run) == ABLATION:
            sets = (run.config.get("data") or {}).get("test_sets") or []
            if sets and str(sets[0]) in candidates:
                return str(sets[0])
    return candidates[0] if candidates else None


def _p_text(p: object) -> str:
    if not isinstance(p, (int, float)) or not math.isfinite(p):
        return "&ndash;"
    return "&lt; 0.001" if p < 0.001 else f"{p:.3f}"


def _seeds_needed_text(d: Difference) -> str:
    """Seeds per arm that the observed spread implies to resolve an open difference; a dash once it is resolved."""
    if d.verdict in (PAPERS_DIRECTION, AGAINST_PAPER):
        return "&ndash;"
    return _e(d.seeds_needed.text)


def _interval_text(low: float | None, high: float | None) -> str:
    return f"[{low:+.2f}, {high:+.2f}]" if low is not None and high is not None else "none (n &lt; 2)"


def _ablation_verdicts(stats: AblationStats, runs: Sequence[RunRecord], suffix: str = "") -> str:
    """Per ablation variant on the headline metric: variant - full with its interval, p, the verdict, the Holm
    verdict, seeds done and seeds needed (the last three columns only where the statistics give them)."""
    dataset = headline_dataset(stats, runs)
    if dataset is None:
        return ""
    present = [m for m in METRICS if any(m in per.get(dataset, {}) for per in stats.differences.values())]
    metric = HEADLINE_METRIC if HEADLINE_METRIC in present else present[0]
    col = f"{dataset}/{metric}"
    titles = dict(VARIANTS)
    found = [(v, per[dataset][metric]) for v, per in stats.differences.items() if metric in per.get(dataset, {})]
    name = f"{DATASET_TITLES.get(dataset, dataset)} {metric}"
    head = (f"<tr><th>variant</th><th>&Delta; {_e(name)}<br>(variant &minus; full)</th>"
            f"<th>{LEVEL:.0%} interval</th><th>p</th>" + '<th class="verdict">verdict</th>'
            + '<th class="verdict">verdict, Holm-corrected</th>'
            + "<th>seeds<br>(variant / full)</th><th>seeds needed<br>(per arm)</th></tr>")
    full = stats.summaries.get(FULL, {}).get(dataset, {}).get(metric)
    rows = []
    for variant, d in found:
        mine = stats.summaries.get(variant, {}).get(dataset, {}).get(metric)

        def td(kind: str, text: str, cls: str = "", variant: str = variant) -> str:
            return (f'<td data-table="verdicts" data-row="{_e(variant)}" data-kind="{kind}" data-col="{_e(col)}"'
                    + (f' class="{cls}"' if cls else "") + f">{text}</td>")

        def verdict_td(kind: str, text: str | None) -> str:
            cls = " ".join(c for c in ("verdict", _VERDICT_CLASS.get(text or "", "")) if c)
            return td(kind, _e(text) if text else "&ndash;", cls)

        rows.append(
            f"<tr><td>{_e(titles.get(variant, variant))}</td>" + td("diff", f"{d.diff:+.2f}")
            + td("interval", _interval_text(d.low, d.high))
            + td("p", _p_text(d.p)) + verdict_td("verdict", d.verdict) + verdict_td("holm", d.verdict_holm)
            + td("seeds", f"{mine.n if mine else 0} / {full.n if full else 0}")
            + td("needed", _seeds_needed_text(d)) + "</tr>")
    constant = stats.constant.get(dataset, {}).get(metric)
    note = (f"full model {summary_text(full)}" if full is not None else "")
    note += (f"; constant predictor {fmt(constant)} on the same test frames" if constant is not None else "")
    return (f"<h3>Ablation: each variant against the full model on {_e(name)}</h3>"
            f'<div class="wide"><table class="num verdicts" id="verdicts-ablation{suffix}" '
            f'data-box="verdicts-table{suffix}">'
            f"{head}{''.join(rows)}</table></div>"
            f'<p class="small">{note}. Verdict: whether the {LEVEL:.0%} interval of the difference excludes 0 on the '
            f"paper&rsquo;s side, on the other, or not at all. Every test set and metric: "
            f'<a href="#ablation-stats{suffix}">the ablation&rsquo;s statistics</a>.</p>')


def _finetune_verdicts(effects: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]], suffix: str = "") -> str:
    """Per C and fine-tuning set: finetune - pretrain on the headline metric with its interval and verdict."""
    rows = []
    for channels, per_dataset in sorted(effects.items()):
        for dataset, per_metric in per_dataset.items():
            e = per_metric.get(HEADLINE_METRIC)
            if e is None:
                continue
            rows.append(f'<tr data-kind="finetune-verdict" data-row="C{channels}" data-col="{_e(dataset)}">'
                        f"<td>C = {channels}</td><td>{_e(DATASET_TITLES.get(dataset, dataset))}</td>"
                        f"<td>{e.diff:+.2f}</td><td>{_interval_text(e.low, e.high)}</td>"
                        f'<td class="verdict">{_e(e.verdict)}</td><td>{e.pretrain.n} / {e.finetune.n}</td></tr>')
    if not rows:
        return ""
    return (f"<h3>Fine-tuning: finetune against pretrain on {HEADLINE_METRIC}</h3>"
            f'<div class="wide"><table class="num verdicts" id="verdicts-finetune{suffix}" '
            f'data-box="verdicts-finetune{suffix}">'
            f"<tr><th>C</th><th>test set</th><th>&Delta; {HEADLINE_METRIC}<br>(finetune &minus; pretrain)</th>"
            f'<th>{LEVEL:.0%} interval</th><th class="verdict">verdict</th><th>seeds<br>(pretrain / finetune)</th></tr>'
            + "".join(rows) + "</table></div>")


def _verdicts_html(groups: Sequence[tuple[str, Sequence[RunRecord], AblationStats | None,
                                          Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None]]) -> str:
    """The verdicts of each recipe group (title, runs, stats, finetune effects): the ablation's, then
    fine-tuning's."""
    out = ['<section id="verdicts" data-box="verdicts"><h2>Verdicts</h2>']
    for index, (title, runs, stats, finetune) in enumerate(groups, 1):
        suffix = _suffix(index, len(groups))
        found = [part for part in (_ablation_verdicts(stats, runs, suffix) if stats is not None else "",
                                   _finetune_verdicts(finetune, suffix) if finetune else "") if part]
        if len(groups) > 1:
            out.append(f"<h3>{_e(title)}</h3>")
        out += found or ['<p class="small">No verdicts yet: no finished ablation runs of a variant beside the full '
                         "model, and no C with finished runs of both stages.</p>"]
    out.append("</section>")
    return "".join(out)


def _unreadable_html(unreadable: Sequence[tuple[str, str]]) -> str:
    rows = "".join(f'<tr data-unreadable="{_e(path)}"><td>{_e(path)}</td><td>{_e(why)}</td></tr>'
                   for path, why in unreadable)
    return (f'<div class="wide"><table class="num" id="unreadable"><tr><th>folder</th><th>why it is in no table</th>'
            f"</tr>{rows}</table></div>")


def _suffix(index: int, count: int) -> str:
    """What tells one recipe group's element ids from another's (nothing for a single group)."""
    return f"-{index}" if count > 1 else ""


def _group_parts(runs: Sequence[RunRecord], tables: Sequence[Table], stats: AblationStats | None,
                 finetune: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None,
                 suffix: str = "") -> list[str]:
    parts = ["<h2>Tables</h2>", *(_table_html(t) for t in tables)]
    if stats is not None:
        parts += [f'<h2 id="ablation-stats{suffix}">Ablation: every test set and metric</h2>', _stats_html(stats),
                  _bars_html(stats), "<h2>Ablation: learning curves</h2>", _overlay_html(runs)]
    if finetune is not None:
        parts += ["<h2>Pretrain -&gt; finetune: what fine-tuning changed</h2>", _finetune_html(finetune)]
    return parts


def render_html(runs: Sequence[RunRecord], tables: Sequence[Table], paper: Mapping[tuple[str, str, str, str], float],
                title: str, inputs: Sequence[str], stats: AblationStats | None = None,
                finetune: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None = None,
                groups: Sequence[tuple[str, Sequence[RunRecord], Sequence[Table], AblationStats | None,
                                       Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None]] = (),
                warnings: Sequence[str] = (), unreadable: Sequence[tuple[str, str]] = (),
                run_groups: Mapping[str, int] | None = None, sanity: Sequence[str] = (),
                study: Mapping[str, Any] | None = None) -> str:
    """The dashboard as one HTML document.

    ``groups``: (title, runs, tables, stats, finetune) per recipe group; with more than one, each gets its own
    section (``<section data-group>``) and ``tables`` / ``stats`` / ``finetune`` are unused. ``warnings``: the
    report's own; ``unreadable``: (folder, why); ``run_groups``: run folder -> its group's number; ``sanity``: the
    runs and rows not better than the constant predictor; ``study``: the cells of a study (``romni-study report``:
    title, totals, complete, cells with state, run_dir and detail).
    """
    several = len(groups) > 1
    all_tables = [t for g in groups for t in g[2]] if several else list(tables)
    all_stats = [g[3] for g in groups if g[3] is not None] if several else ([stats] if stats is not None else [])
    found = [*warnings, *(w for t in all_tables for w in t.warnings), *(w for s in all_stats for w in s.warnings)]
    verdict_groups = ([(g[0], g[1], g[3], g[4]) for g in groups] if several
                      else [(title, runs, stats, finetune)])
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             '<meta name="viewport" content="width=device-width, initial-scale=1">', f"<title>{_e(title)}</title>",
             f"<style>{_CSS}</style>", f"<script>{_SCRIPT}</script>", "</head>",
             f'<body data-runs="{len(runs)}" data-groups="{max(1, len(groups))}">', f"<h1>{_e(title)}</h1>",
             _status_html(runs, unreadable, study), _verdicts_html(verdict_groups),
             f'<p class="small">Generated {datetime.now():%Y-%m-%d %H:%M} from {_e(", ".join(inputs))}.</p>']
    if found or sanity:
        parts.append('<h2>Warnings</h2><div id="warnings">'
                     + ("<h3>Not better than the constant predictor</h3>" if sanity else "")
                     + "".join(f'<div class="sanity">{_e(t)}</div>' for t in sanity)
                     + "".join(f'<div class="warn">{_e(w)}</div>' for w in found) + "</div>")
    if unreadable:
        parts += ["<h2>Unreadable run folders</h2>", _unreadable_html(unreadable)]
    if several:
        for index, (heading, group_runs, group_tables, group_stats, group_finetune) in enumerate(groups, 1):
            parts += [f'<section data-group="{index}"><h2 class="group">{_e(heading)}</h2>',
                      *_group_parts(group_runs, group_tables, group_stats, group_finetune,
                                    _suffix(index, len(groups))), "</section>"]
    else:
        parts += _group_parts(runs, tables, stats, finetune)
    parts += ["<h2>Inference time per frame</h2>", _runtime_html(runs, paper)]
    parts.append("<h2>Qualitative comparison</h2>")
    parts += [_qualitative_html(t) for t in all_tables]
    parts += ["<h2>Runs</h2>", _runs_html(runs, run_groups if several else None),
              "<h2>Training and validation curves</h2>"]
    parts += [_curves_html(r) for r in runs]
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
