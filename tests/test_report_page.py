"""The dashboard's page as a string: what comes first (status, verdicts, then warnings), which tables are folded,
readable round axis ticks, the legend under the plot, and figures scaled to their display size."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path

import cv2
import numpy as np

from romnistereo.report.cli import build_report
from romnistereo.report.collect import collect
from romnistereo.report.html import (
    PIXEL_RATIO,
    QUAL_WIDTH,
    data_uri,
    log_ticks,
    nice_axis,
    nice_ticks,
    render_html,
    svg_chart,
    tick_labels,
    value_label,
)
from romnistereo.report.stats import ablation_stats
from romnistereo.report.tables import build_tables, load_paper_results, paper_index

from test_report import make_ablation, make_main, make_run, metrics_for
from test_report_stats import make_seeds, set_parent


def test_ticks_are_round_and_labelled_in_full() -> None:
    ticks = nice_ticks(0.0, 10_000.0)
    assert ticks == [0.0, 2000.0, 4000.0, 6000.0, 8000.0, 10000.0]
    assert tick_labels(ticks) == ["0", "2,000", "4,000", "6,000", "8,000", "10,000"]
    # A narrow range: steps of 0.02, every label with the two decimals that tell them apart.
    narrow = tick_labels(nice_ticks(11.2, 11.3))
    assert narrow == ["11.20", "11.22", "11.24", "11.26", "11.28", "11.30"]
    # Steps of 0.05: 11.25 is written out, not rounded to 11.2.
    assert tick_labels(nice_ticks(11.0, 11.25)) == ["11.00", "11.05", "11.10", "11.15", "11.20", "11.25"]
    # 1,000 .. 1,010 (which %.3g prints as 1e+03, 1e+03, 1.01e+03): six different labels.
    assert tick_labels(nice_ticks(1000.0, 1010.0)) == ["1,000", "1,002", "1,004", "1,006", "1,008", "1,010"]
    assert tick_labels(nice_ticks(-1.0, 1.0)) == ["-1.0", "-0.5", "0", "0.5", "1.0"]
    # The axis widens to the enclosing steps, so its ends carry ticks: 5 .. 15 in steps of 2 -> 4 .. 16.
    assert nice_axis(5.0, 15.0) == (4.0, 16.0, [4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0])
    # Whole training steps 11 .. 12 get whole ticks, not 11.2, 11.4, ...
    assert nice_axis(11.0, 12.0, min_step=1.0) == (11.0, 12.0, [11.0, 12.0])
    # Log axes: 1-2-5 per decade, labels as plain numbers.
    assert [value_label(10 ** t) for t in log_ticks(-4.0, -3.0)] == ["0.0001", "0.0002", "0.0005", "0.001"]
    assert [value_label(10 ** t) for t in log_ticks(0.0, 3.0)] == ["1", "10", "100", "1,000"]
    # Less than one 1-2-5 mark inside: round linear values at their log positions (1.0 .. 1.5).
    assert [value_label(10 ** t) for t in log_ticks(0.0, 0.2)] == ["1", "1.2", "1.4"]


def test_chart_ticks_and_legend_sit_outside_the_plot() -> None:
    series = {"a seed 0": [(0.0, 10.0), (10_000.0, 1.0)], "a seed 1": [(0.0, 9.0), (10_000.0, 2.0)]}
    styles = {"a seed 0": ("#1f77b4", ""), "a seed 1": ("#1f77b4", "5,3")}
    legend = [("variant a", "#1f77b4", ""), ("seed 0", "#555", ""), ("seed 1", "#555", "5,3")]
    svg = svg_chart(series, "t", "training step", 400, 200, "y", styles, legend)
    xticks = re.findall(r'class="xtick">([^<]*)<', svg)
    assert xticks == ["0", "2,000", "4,000", "6,000", "8,000", "10,000"]
    assert re.findall(r'class="ytick">([^<]*)<', svg) == ["0", "2", "4", "6", "8", "10"]
    assert "e+" not in svg
    plot = re.search(r'<rect x="(\d+)" y="(\d+)" width="(\d+)" height="(\d+)"', svg)
    plot_bottom = int(plot.group(2)) + int(plot.group(4))
    labels = re.findall(r'<text x="[\d.]+" y="([\d.]+)"[^>]*class="legend">([^<]*)<', svg)
    assert [name for _, name in labels] == ["variant a", "seed 0", "seed 1"]
    # Below the plot and its axis label, inside the SVG, which grew to hold it.
    height = int(re.search(r'<svg[^>]* height="(\d+)"', svg).group(1))
    assert all(plot_bottom + 20 < float(y) <= height for y, _ in labels) and height > 200
    samples = re.findall(r'<line [^>]*class="legend-sample"/>', svg)
    assert len(samples) == 3 and 'stroke-dasharray="5,3"' in samples[2] and "dasharray" not in samples[0]


def _order(page: str, *needles: str) -> list[int]:
    return [page.index(n) for n in needles]


def test_ablation_only_page_leads_with_status_and_verdicts(tmp_path: Path) -> None:
    root = make_seeds(tmp_path / "runs")
    make_run(root, "ablation/multirun/t/late", "full", seed=3, epochs_done=1)  # unfinished
    make_run(root, "ablation/multirun/t/new", "full", seed=4, commit="b" * 40, metrics={"omnithings": {"MAE": 1.2}})
    build_report([root], tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    status = re.search(r'<section id="status".*?</section>', page, re.S).group(0)
    assert "16 of 17 runs finished" in re.sub(r"<[^>]+>", "", status)
    assert 'data-count="unfinished">1 unfinished<' in status and "not complete" in status
    # Status, verdicts, warnings (seed 4 ran other code), then the tables.
    positions = _order(page, 'id="status"', 'id="verdicts"', 'id="warnings"', "<h2>Tables</h2>")
    assert positions == sorted(positions)
    assert "different code versions" in page[positions[2]:positions[3]]

    def cell(variant: str, kind: str) -> str:
        return re.search(f'data-table="verdicts" data-row="{variant}" data-kind="{kind}" '
                         f'data-col="omnithings/MAE"[^>]*>([^<]*)<', page).group(1)

    # MAE = >1 / 10. all_weighting 1.1, 1.3, 1.5 vs the full model 1.0, 1.2, 1.4 (and 1.2 from seed 4):
    # diff 1.3 - 1.2 = 0.10; Welch with s^2 = 0.04 (n = 3) and 0.08 / 3 (n = 4): se = sqrt(0.02), df = 3.857,
    # t(0.975, 3.857) = 2.82 -> 0.10 -+ 0.398 = [-0.30, +0.50].
    assert cell("all_weighting", "diff") == "+0.10" and cell("all_weighting", "interval") == "[-0.30, +0.50]"
    assert cell("all_weighting", "verdict") == "not resolved" and cell("all_weighting", "seeds") == "3 / 4"
    assert cell("interleaving", "verdict") == "paper&#x27;s direction"
    assert "Ablation: each variant against the full model on OmniThings MAE" in page
    # The ablation's Table III is shown; Table IV (no runs) is folded, closed, under a one-line summary.
    fold = re.search(r'<details class="fold" data-fold="table" data-table="main"[^>]*>\s*<summary>([^<]*)<', page)
    assert fold is not None and "no runs in these folders" in fold.group(1) and "(8 rows)" in fold.group(1)
    assert not re.search(r"<details[^>]* open", page)
    assert page.index('id="table-ablation-0"') < page.index('data-table="main" id="fold-main"')
    assert 'data-fold="table" data-table="ablation"' not in page


def test_rows_without_runs_are_folded_below_the_rows_with_runs(tmp_path: Path) -> None:
    made = make_main(tmp_path / "runs")
    set_parent(made["C4-finetune"], made["C4-pretrain"])  # a fine-tune effect needs its pair
    make_ablation(tmp_path / "runs")
    build_report([tmp_path / "runs"], tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    shown = page[page.index('id="table-main-0"'):page.index('id="fold-main-rows"')]
    folded = page[page.index('id="fold-main-rows"'):page.index("</details>", page.index('id="fold-main-rows"'))]
    assert 'data-row="C4-pretrain"' in shown and 'data-row="C32-finetune"' in shown
    assert 'data-row="C8-pretrain"' not in shown and 'data-row="C64-finetune"' not in shown
    summary = re.search(r"<summary>([^<]*)</summary>", folded).group(1)
    assert summary.startswith("4 rows without runs") and "RomniStereo_8, RomniStereo_64, RomniStereo_8-ft" in summary
    assert 'data-row="C8-pretrain" data-kind="paper" data-col="omnithings/&gt;1">28.67<' in folded
    # Each section's title comes before its first shown row.
    assert shown.index("Trained on OmniThings only") < shown.index('data-row="C4-pretrain"')
    assert shown.index("Finetuned on OmniHouse and Sunny") < shown.index('data-row="C4-finetune"')
    # The fine-tuning verdicts on the first screen: C = 4 on OmniHouse MAE, 3013 - 1013.
    assert re.search(r'data-kind="finetune-verdict" data-row="C4" data-col="omnihouse"><td>C = 4</td>'
                     r"<td>OmniHouse</td><td>\+2000.00</td>", page)


def test_verdict_table_gives_p_holm_verdict_seeds_needed_and_sanity(tmp_path: Path) -> None:
    """Each variant's p-value, Holm verdict and seeds needed (a dash once resolved), as the statistics give them;
    the runs and rows not better than the constant predictor under their own heading."""
    paper = paper_index(load_paper_results())
    runs = collect([make_seeds(tmp_path / "runs")])
    tables = build_tables(runs, paper)
    stats = ablation_stats(tables[0], paper)
    flag = "ablation row all_weighting (mean of 3 runs): sunny MAE 23.87 is not better than the constant predictor"
    page = render_html(runs, tables, paper, "t", ["runs"], stats, {}, sanity=[flag])
    verdicts = page[page.index('id="verdicts"'):page.index("</section>", page.index('id="verdicts"'))]
    assert "verdict, Holm-corrected" in verdicts and "seeds needed" in verdicts and "<th>p</th>" in verdicts

    def cell(variant: str, kind: str) -> str:
        return re.search(rf'data-row="{variant}" data-kind="{kind}" data-col="omnithings/MAE"[^>]*>([^<]*)<',
                         verdicts).group(1)

    for variant, per in stats.differences.items():
        d = per["omnithings"]["MAE"]
        assert cell(variant, "p") == ("&lt; 0.001" if d.p < 0.001 else f"{d.p:.3f}")
        assert cell(variant, "holm") == html.escape(d.verdict_holm)
        resolved = d.verdict in ("paper's direction", "against the paper")
        assert cell(variant, "needed") == ("&ndash;" if resolved else html.escape(d.seeds_needed.text))
    sanity = page.index('class="sanity"')
    assert page.index('id="verdicts"') < sanity and flag in page[sanity:]
    assert 'class="sanity"' not in render_html(runs, tables, paper, "t", ["runs"], stats, {})


def test_figures_are_embedded_at_their_display_size(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "r", "interleaving", metrics=metrics_for(1.0), vis=True)
    big = np.zeros((900, 1800, 3), np.uint8)
    big[:, 900:] = (0, 128, 255)
    cv2.imwrite(str(run / "vis" / "epoch002_omnithings.png"), big)
    raw = (run / "vis" / "epoch002_omnithings.png").stat().st_size
    build_report([tmp_path / "runs"], tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    (uri,) = re.findall(r'<img src="(data:image/png;base64,[^"]+)"', page)
    image = cv2.imdecode(np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (300, QUAL_WIDTH * PIXEL_RATIO, 3)  # 1800 x 900 -> 600 x 300, the aspect kept
    assert tuple(image[150, 450]) == (0, 128, 255) and tuple(image[150, 100]) == (0, 0, 0)
    assert len(uri) < raw  # the page carries less than the file
    # A figure already that narrow goes in unchanged.
    small = run / "vis" / "epoch000_omnithings.png"
    assert base64.b64decode(data_uri(small, 600).split(",", 1)[1]) == small.read_bytes()
    assert data_uri(tmp_path / "missing.png", 600) is None


def test_each_recipe_group_has_its_own_verdicts(tmp_path: Path) -> None:
    root = make_seeds(tmp_path / "runs")
    # Another learning rate: a second recipe group, never pooled with the first.
    for i, (variant, value) in enumerate([("full", 1.0), ("interleaving", 2.0), ("full", 3.0), ("interleaving", 4.0)]):
        make_run(root, f"other/{i}", variant, seed=i // 2, lr=1e-3, metrics={"omnithings": {"MAE": value}})
    build_report([root], tmp_path / "report")
    page = (tmp_path / "report" / "index.html").read_text()
    verdicts = page[page.index('id="verdicts"'):page.index("</section>", page.index('id="verdicts"'))]
    assert 'id="verdicts-ablation-1"' in verdicts and 'id="verdicts-ablation-2"' in verdicts
    assert verdicts.index("Recipe group 1 of 2 (15 runs)") < verdicts.index("Recipe group 2 of 2 (4 runs)")
    second = verdicts[verdicts.index('id="verdicts-ablation-2"'):]
    # Group 2: interleaving 2, 4 against full 1, 3 -> +1.00 over 2 / 2 seeds, its own statistics linked.
    assert 'data-row="interleaving" data-kind="diff" data-col="omnithings/MAE">+1.00<' in second
    assert 'data-kind="seeds" data-col="omnithings/MAE">2 / 2<' in second and 'href="#ablation-stats-2"' in second
    assert 'id="ablation-stats-2"' in page and 'data-row="all_weighting"' not in second
