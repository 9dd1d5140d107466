"""A self-contained HTML dashboard: one file, images as base64 data URIs, curves as inline SVG, no network.

Sections: warnings, unreadable run folders, then per recipe group (one section each when the runs follow several
recipes) the two tables (ours / paper / difference or the deviations from the paper's recipe, run time
beside the paper's), the ablation's statistics per dataset (mean +- std (n), difference to the full model with its
interval, verdict, Kendall's tau), the ablation's learning curves overlaid (train loss, validation MAE, learning
rate), inference time per run, a qualitative figure per table (the runs' newest validation figures, one row per
dataset as in the paper), the list of runs with their status and recipe, and training / validation curves per run.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Mapping, Sequence
from datetime import datetime
from pathlib import Path

from romnistereo.report.collect import METRICS, RunRecord
from romnistereo.report.stats import FULL, LEVEL, AblationStats, FinetuneEffect, Summary, t_quantile
from romnistereo.report.tables import (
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

# Sets data-images-loaded="<ok>/<total>" on <body> once every image reports a decoded size, and
# data-charts-drawn="<ok>/<total>" for the SVG charts laid out with a size and lines (checked by the browser test);
# a failed image counts as not ok.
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


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values (1, 2, 2.5, 5 x 10^k steps) covering [lo, hi] with about ``count`` ticks."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(1, count - 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    value = first
    while value <= hi + 1e-9 * step:
        ticks.append(round(value, 12))
        value += step
    return ticks


def log_ticks(lo: float, hi: float) -> list[float]:
    """Ticks of a log10 axis spanning [lo, hi] (log10 values) at 1, 2, 5 x 10^k (only 10^k over many decades)."""
    marks = (1.0, 2.0, 5.0) if hi - lo < 3 else (1.0,)
    ticks = [k + math.log10(m) for k in range(math.floor(lo), math.ceil(hi) + 1) for m in marks]
    ticks = [t for t in ticks if lo - 1e-9 <= t <= hi + 1e-9]
    return ticks if len(ticks) >= 2 else [lo, hi]


def _tick_text(value: float) -> str:
    return f"{value:.3g}" if value != 0 else "0"


def svg_chart(series: Mapping[str, Sequence[tuple[float, float]]], title: str, xlabel: str = "step",
              width: int = 380, height: int = 200, ylabel: str = "",
              styles: Mapping[str, tuple[str, str]] | None = None,
              legend: Sequence[tuple[str, str]] | None = None, log_y: bool = False) -> str:
    """Line chart of ``{name: [(x, y)]}`` as inline SVG: axes with round ticks and grid lines, axis labels, legend.

    ``styles`` maps a series to (colour, SVG dash pattern); ``legend`` lists (label, colour) entries, by default one
    per series. ``log_y`` plots log10(y) for positive values (losses spanning decades).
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
        x1 = x0 + 1
    if y1 == y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    left, right, top, bottom = 58, 10, 22, 36
    pw, ph = width - left - right, height - top - bottom

    def px(x: float) -> float:
        return left + (x - x0) / (x1 - x0) * pw

    def py(y: float) -> float:
        return top + (1 - (y - y0) / (y1 - y0)) * ph

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="chart" '
             f'data-title="{_e(title)}" data-series="{len(lines)}">',
             f'<text x="{left}" y="14" font-size="12" font-weight="600">{_e(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#999"/>']
    for value in log_ticks(y0, y1) if log_y else nice_ticks(y0, y1):
        y = py(value)
        label = _tick_text(10 ** value) if log_y else _tick_text(value)
        parts.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e4e4e4"/>'
                     f'<line x1="{left - 3}" x2="{left}" y1="{y:.1f}" y2="{y:.1f}" stroke="#666"/>'
                     f'<text x="{left - 5}" y="{y + 3:.1f}" font-size="10" text-anchor="end" class="ytick">'
                     f'{label}</text>')
    for value in nice_ticks(x0, x1):
        x = px(value)
        parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{top + ph}" y2="{top + ph + 3}" stroke="#666"/>'
                     f'<text x="{x:.1f}" y="{top + ph + 13}" font-size="10" text-anchor="middle" class="xtick">'
                     f'{_tick_text(value)}</text>')
    parts.append(f'<text x="{left + pw / 2}" y="{height - 4}" font-size="10" text-anchor="middle">{_e(xlabel)}</text>')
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
    entries = list(legend) if legend is not None else [
        (name, (styles or {}).get(name, (_COLORS[i % len(_COLORS)], ""))[0]) for i, name in enumerate(lines)]
    for i, (label, color) in enumerate(entries):
        parts.append(f'<text x="{left + pw - 4}" y="{top + 12 + 12 * i}" font-size="10" text-anchor="end" '
                     f'fill="{color}" class="legend">{_e(label)}</text>')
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
               'unfinished runs are counted in brackets and never averaged in. ours &minus; paper only for rows whose '
               'runs record the paper&rsquo;s recipe (config.yaml <code>recipe.paper</code>); other rows name their '
               'deviations instead.'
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
               '(fisheye montage, predicted inverse depth, GT, error map) for the first validation frame, so the '
               'same frame for every run with the same validation split.</p>')
    return "\n".join(out)


def _runs_html(runs: Sequence[RunRecord], run_groups: Mapping[str, int] | None = None) -> str:
    group_head = "<th>recipe group</th>" if run_groups else ""
    out = ['<table class="num" id="runs"><tr><th>status</th><th>table</th>' + group_head
           + '<th>run folder</th><th>variant</th><th>C</th><th>stage</th><th>seed</th><th>code</th><th>recipe</th>'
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
                   + f"<td>{_e(run.path)}</td>"
                   f"<td>{_e(run.variant)}</td><td>{_e(run.base_channel)}</td><td>{_e(run.stage)}</td>"
                   f"<td>{_e(run.seed)}</td><td>{_e(run.code)}</td>"
                   f'<td data-kind="recipe">{_e(recipe)}</td><td>{_e(parent)}</td>'
                   f"<td>{_e(run.metrics_source or '-')}</td>"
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


_VERDICT_CLASS = {"paper's direction": "better", "against the paper": "worse"}
_DASHES = ("", "5,3", "2,2", "8,3,2,3", "1,3")


def _finetune_html(effects: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]]) -> str:
    """Per C: the pretrained parents and the fine-tuned children side by side on the finetune's datasets, with
    ``finetune - pretrain`` and its interval over seeds."""
    if not effects:
        return ('<p class="small">No C of the main table has finished runs in both stages: no pretrain -&gt; '
                'finetune comparison.</p>')
    out = ['<table class="num stats" id="finetune-effect"><tr><th>C</th><th>dataset</th><th>metric</th>'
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
                    f"<td>{e.pretrain.mean:.2f} &plusmn; {fmt(e.pretrain.std)} (n={e.pretrain.n})</td>"
                    f"<td>{e.finetune.mean:.2f} &plusmn; {fmt(e.finetune.std)} (n={e.finetune.n})</td>"
                    f"<td>{e.diff:+.2f} {interval}</td><td>{_e(e.verdict)}</td></tr>")
    out.append("</table>")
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
        out.append(f'<table class="num stats" id="stats-{_e(dataset)}"><tr><th>variant</th>'
                   + "".join(f"<th>{_e(m)}</th>" for m in metrics) + "</tr>")
        for variant, title in titles.items():
            cells = []
            for metric in metrics:
                summary = stats.summaries.get(variant, {}).get(dataset, {}).get(metric)
                if summary is None:
                    cells.append("<td>-</td>")
                    continue
                lines = [f"{summary.mean:.2f} &plusmn; {fmt(summary.std)} (n={summary.n})"]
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
        out.append(f"<tr><td>Kendall&rsquo;s &tau; vs the paper</td>{''.join(tau_cells)}</tr></table>")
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
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" class="chart bars" '
             f'data-title="{_e(title)}" data-series="{len(bars)}">',
             f'<text x="{left}" y="14" font-size="12" font-weight="600">{_e(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafafa" stroke="#999"/>']
    for value in ticks:
        y = py(value)
        parts.append(f'<line x1="{left}" x2="{left + pw}" y1="{y:.1f}" y2="{y:.1f}" stroke="#e4e4e4"/>'
                     f'<text x="{left - 5}" y="{y + 3:.1f}" font-size="10" text-anchor="end" class="ytick">'
                     f'{_tick_text(value)}</text>')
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
    legend = [(dict(VARIANTS).get(v, v), colors[v]) for v in variants]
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
            + f'<p class="small">One colour per variant, one dash pattern per seed (seeds in order: '
            + _e(", ".join(seeds)) + "). Hover a line for its run.</p>")


def _unreadable_html(unreadable: Sequence[tuple[str, str]]) -> str:
    rows = "".join(f'<tr data-unreadable="{_e(path)}"><td>{_e(path)}</td><td>{_e(why)}</td></tr>'
                   for path, why in unreadable)
    return f'<table class="num" id="unreadable"><tr><th>folder</th><th>why it is in no table</th></tr>{rows}</table>'


def _group_parts(runs: Sequence[RunRecord], tables: Sequence[Table], stats: AblationStats | None,
                 finetune: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None) -> list[str]:
    parts = ["<h2>Tables</h2>", *(_table_html(t) for t in tables)]
    if stats is not None:
        parts += ["<h2>Ablation: what was resolved</h2>", _stats_html(stats), _bars_html(stats),
                  "<h2>Ablation: learning curves</h2>", _overlay_html(runs)]
    if finetune is not None:
        parts += ["<h2>Pretrain -&gt; finetune: what fine-tuning changed</h2>", _finetune_html(finetune)]
    return parts


def render_html(runs: Sequence[RunRecord], tables: Sequence[Table], paper: Mapping[tuple[str, str, str, str], float],
                title: str, inputs: Sequence[str], stats: AblationStats | None = None,
                finetune: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None = None,
                groups: Sequence[tuple[str, Sequence[RunRecord], Sequence[Table], AblationStats | None,
                                       Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]] | None]] = (),
                warnings: Sequence[str] = (), unreadable: Sequence[tuple[str, str]] = (),
                run_groups: Mapping[str, int] | None = None) -> str:
    """The dashboard as one HTML document.

    ``groups``: (title, runs, tables, stats, finetune) per recipe group; with more than one, each gets its own
    section (``<section data-group>``) and ``tables`` / ``stats`` / ``finetune`` are unused. ``warnings``: the
    report's own; ``unreadable``: (folder, why); ``run_groups``: run folder -> its group's number.
    """
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    several = len(groups) > 1
    all_tables = [t for g in groups for t in g[2]] if several else list(tables)
    all_stats = [g[3] for g in groups if g[3] is not None] if several else ([stats] if stats is not None else [])
    found = [*warnings, *(w for t in all_tables for w in t.warnings), *(w for s in all_stats for w in s.warnings)]
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">', f"<title>{_e(title)}</title>",
             f"<style>{_CSS}</style>", f"<script>{_SCRIPT}</script>", "</head>",
             f'<body data-runs="{len(runs)}" data-groups="{max(1, len(groups))}">', f"<h1>{_e(title)}</h1>",
             f'<p class="small">Generated {datetime.now():%Y-%m-%d %H:%M} from {_e(", ".join(inputs))}. '
             f"{len(runs)} run folders: " + _e(", ".join(f"{n} {s}" for s, n in sorted(counts.items()))) + "</p>"]
    if found:
        parts.append('<h2>Warnings</h2><div id="warnings">' + "".join(f'<div class="warn">{_e(w)}</div>'
                                                                       for w in found) + "</div>")
    if unreadable:
        parts += ["<h2>Unreadable run folders</h2>", _unreadable_html(unreadable)]
    if several:
        for index, (heading, group_runs, group_tables, group_stats, group_finetune) in enumerate(groups, 1):
            parts += [f'<section data-group="{index}"><h2 class="group">{_e(heading)}</h2>',
                      *_group_parts(group_runs, group_tables, group_stats, group_finetune), "</section>"]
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
