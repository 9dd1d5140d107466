"""The ablation's statistics (mean / std / n, Welch intervals, verdicts, Kendall's tau) against hand computations,
and report.json's layout, on five variants x three seeds of fabricated run folders."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from romnistereo.report.cli import build_report, main
from romnistereo.report.collect import METRICS, collect
from romnistereo.report.stats import (
    AGAINST_PAPER,
    NO_PAPER_DIRECTION,
    NOT_RESOLVED,
    PAPERS_DIRECTION,
    Summary,
    ablation_stats,
    kendall_tau,
    t_cdf,
    t_quantile,
    verdict,
    welch_interval,
)
from romnistereo.report.tables import build_tables, load_paper_results, paper_index, table_markdown

from test_report import make_run

#: OmniThings >1 per seed; the other metrics are fixed fractions of it (MAE = >1 / 10, ...).
VALUES = {
    "interleaving": [20.0, 22.0, 24.0],       # mean 22, std 2
    "all_weighting": [11.0, 13.0, 15.0],      # mean 13, std 2
    "no_grid_embedding": [2.0, 4.0, 6.0],     # mean 4, std 2
    "zero_context": [18.0, 18.0, 18.0],       # mean 18, std 0
    "full": [10.0, 12.0, 14.0],               # mean 12, std 2
}
FRACTION = {">1": 1.0, ">3": 0.5, ">5": 0.25, "MAE": 0.1, "RMS": 0.2}
CONSTANT = {"omnithings": {">1": 80.0, ">3": 60.0, ">5": 50.0, "MAE": 9.5, "RMS": 14.0}}
#: interleaving records deviations from the paper's recipe, all_weighting records no recipe at all.
RECIPES: dict[str, dict[str, Any] | None] = {
    "interleaving": {"paper": False, "deviations": ["synthetic data", "2 epochs instead of 30"]},
    "all_weighting": None,
}


def make_seeds(root: Path) -> Path:
    """5 variants x 3 seeds, finished, tested on OmniThings, with the constant predictor beside each."""
    for i, (variant, values) in enumerate(VALUES.items()):
        for seed, value in enumerate(values):
            metrics = {"omnithings": {m: value * f for m, f in FRACTION.items()}}
            run = make_run(root, f"ablation/multirun/t/{i}_{seed}", variant, seed=seed, metrics=metrics,
                           recipe=RECIPES.get(variant, {"paper": True, "deviations": []}), baseline=CONSTANT)
            if variant == "full" and seed == 0:
                # A resumed segment logging the learning rate (LearningRateMonitor's column).
                (run / "csv" / "resume_1").mkdir()
                (run / "csv" / "resume_1" / "metrics.csv").write_text(
                    "epoch,step,lr-AdamW\n2,11,0.0005\n2,12,0.00025\n")
    return root


@pytest.fixture(scope="module")
def seeds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_seeds(tmp_path_factory.mktemp("stats") / "runs")


@pytest.fixture(scope="module")
def paper() -> dict[tuple[str, str, str, str], float]:
    return paper_index(load_paper_results())


def test_t_quantiles_match_the_tables() -> None:
    for df, expected in ((1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (10, 2.228), (30, 2.042)):
        assert t_quantile(0.975, df) == pytest.approx(expected, abs=5e-4)
    assert t_quantile(0.025, 4) == pytest.approx(-2.776, abs=5e-4)
    assert t_quantile(0.975, math.inf) == pytest.approx(1.95996, abs=1e-5)
    # df = 1 is the Cauchy distribution: P(T <= 1) = 3/4 exactly.
    assert t_cdf(1.0, 1.0) == pytest.approx(0.75, abs=1e-12)
    # A fractional df (Welch) lies between its neighbours.
    assert t_quantile(0.975, 3) > t_quantile(0.975, 3.5) > t_quantile(0.975, 4)
    with pytest.raises(ValueError, match="0 < p < 1"):
        t_quantile(1.0, 3)


def test_summary_and_welch_interval_by_hand() -> None:
    s = Summary([10.0, 12.0, 14.0])
    assert (s.mean, s.std, s.n) == (12.0, 2.0, 3)
    assert (Summary([7.0]).std, Summary([7.0]).n) == (0.0, 1)
    # Equal variances 4, n = 3 each: se = sqrt(4/3 + 4/3), Welch df = (8/3)^2 / (2 (4/3)^2 / 2) = 4.
    diff, low, high, df = welch_interval([20.0, 22.0, 24.0], [10.0, 12.0, 14.0])
    half = 2.776445 * math.sqrt(8.0 / 3.0)
    assert (diff, df) == (10.0, pytest.approx(4.0))
    assert (low, high) == (pytest.approx(10.0 - half, abs=1e-5), pytest.approx(10.0 + half, abs=1e-5))
    # One group without spread: se = sqrt(4/3), df = (4/3)^2 / ((4/3)^2 / 2) = 2.
    diff, low, high, df = welch_interval([18.0] * 3, [10.0, 12.0, 14.0])
    assert df == pytest.approx(2.0) and high - diff == pytest.approx(4.302653 * math.sqrt(4.0 / 3.0), abs=1e-5)
    assert welch_interval([5.0], [10.0, 12.0, 14.0]) == (-7.0, None, None, None)


def test_verdicts() -> None:
    assert verdict(1.0, 3.0, 0.5) == PAPERS_DIRECTION
    assert verdict(-3.0, -1.0, -0.5) == PAPERS_DIRECTION
    assert verdict(1.0, 3.0, -0.5) == AGAINST_PAPER
    assert verdict(-1.0, 3.0, 0.5) == NOT_RESOLVED
    assert verdict(None, None, 0.5) == NOT_RESOLVED
    assert verdict(1.0, 3.0, None) == NO_PAPER_DIRECTION


def test_kendall_tau_by_hand() -> None:
    assert kendall_tau([1, 2, 3, 4, 5], [1, 2, 3, 4, 5]) == 1.0
    assert kendall_tau([1, 2, 3, 4, 5], [5, 4, 3, 2, 1]) == -1.0
    # One swapped neighbour pair of 10: (9 - 1) / 10.
    assert kendall_tau([1, 2, 3, 4, 5], [1, 3, 2, 4, 5]) == pytest.approx(0.8)
    # Ties (tau-b): pairs C = 4, D = 0, one tied only in x, one only in y: 4 / sqrt(5 * 5).
    assert kendall_tau([1, 2, 2, 3], [1, 2, 3, 3]) == pytest.approx(0.8)
    assert kendall_tau([1.0], [2.0]) is None and kendall_tau([1, 1], [1, 2]) is None


def test_ablation_statistics_by_hand(seeds: Path, paper: dict[tuple[str, str, str, str], float]) -> None:
    ablation, _ = build_tables(collect([seeds]), paper)
    stats = ablation_stats(ablation, paper)
    full = stats.summaries["full"]["omnithings"][">1"]
    assert (full.mean, full.std, full.n) == (12.0, 2.0, 3)
    zero = stats.summaries["zero_context"]["omnithings"]["MAE"]
    assert (zero.mean, zero.std, zero.n) == (pytest.approx(1.8), 0.0, 3)

    half4 = 2.776445 * math.sqrt(8.0 / 3.0)  # n = 3 vs 3, both std 2: df = 4
    half2 = 4.302653 * math.sqrt(4.0 / 3.0)  # zero_context has no spread: df = 2
    # (variant, diff of >1, half-width, paper's >1 of the variant, verdict); the paper's full model: 35.61.
    expected = [("interleaving", 10.0, half4, 38.84, PAPERS_DIRECTION),
                ("all_weighting", 1.0, half4, 41.41, NOT_RESOLVED),
                ("no_grid_embedding", -8.0, half4, 36.75, AGAINST_PAPER),
                ("zero_context", 6.0, half2, 37.46, PAPERS_DIRECTION)]
    for variant, diff, half, paper_value, outcome in expected:
        d = stats.differences[variant]["omnithings"][">1"]
        assert d.diff == pytest.approx(diff)
        assert (d.low, d.high) == (pytest.approx(diff - half, abs=1e-5), pytest.approx(diff + half, abs=1e-5))
        assert d.paper_diff == pytest.approx(paper_value - 35.61)
        assert d.verdict == outcome, variant
        # MAE is >1 / 10 for every run: the same verdict at a tenth of the scale.
        m = stats.differences[variant]["omnithings"]["MAE"]
        assert m.diff == pytest.approx(diff / 10) and m.verdict == outcome
        # The paper gives no >3 in Table III: no direction to test.
        assert stats.differences[variant]["omnithings"][">3"].verdict == NO_PAPER_DIRECTION

    # Ours I 22, A 13, N 4, Z 18, F 12 vs the paper's 38.84, 41.41, 36.75, 37.46, 35.61:
    # discordant pairs I-A, A-Z, N-F, concordant the other 7 -> tau = (7 - 3) / 10.
    assert stats.tau["omnithings"][">1"] == (pytest.approx(0.4), 5)
    assert stats.tau["omnithings"]["MAE"] == (pytest.approx(0.4), 5)  # the paper's MAE ranks the rows alike
    assert ">3" not in stats.tau["omnithings"]
    assert stats.constant == CONSTANT and not stats.warnings


def test_single_seed_is_not_resolved_and_repeated_seeds_warn(tmp_path: Path,
                                                              paper: dict[tuple[str, str, str, str], float]) -> None:
    root = tmp_path / "runs"
    for seed, value in enumerate([10.0, 12.0, 14.0]):
        make_run(root, f"f{seed}", "full", seed=seed, metrics={"omnithings": {">1": value}},
                 baseline={"omnithings": {">1": 80.0 + seed}})
    make_run(root, "i0", "interleaving", seed=0, metrics={"omnithings": {">1": 50.0}})
    make_run(root, "i1", "interleaving", seed=0, metrics={"omnithings": {">1": 52.0}})
    make_run(root, "z0", "zero_context", seed=0, metrics={"omnithings": {">1": 50.0}})
    ablation, _ = build_tables(collect([root]), paper)
    stats = ablation_stats(ablation, paper)
    d = stats.differences["zero_context"]["omnithings"][">1"]
    assert (d.diff, d.low, d.high, d.verdict) == (38.0, None, None, NOT_RESOLVED)
    assert stats.summaries["zero_context"]["omnithings"][">1"].std == 0.0
    text = "\n".join(stats.warnings)
    assert "interleaving has several finished runs with seed 0" in text
    # The constant predictor depends on the test frames only: different numbers mean different frames.
    assert stats.constant["omnithings"][">1"] == pytest.approx(81.0)
    assert "constant predictor: omnithings >1 differs between runs (80 .. 82)" in text


def test_report_json_holds_the_contract(seeds: Path, tmp_path: Path) -> None:
    report = build_report([seeds], tmp_path / "report")
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    variants = {"interleaving", "all_weighting", "no_grid_embedding", "zero_context", "full"}
    assert {"ablation", "constant", "paper"} <= set(doc)
    assert set(doc["ablation"]) == variants
    for variant, per_dataset in doc["ablation"].items():
        assert set(per_dataset) == {"omnithings"}
        assert set(per_dataset["omnithings"]) == set(METRICS)
        for cell in per_dataset["omnithings"].values():
            assert set(cell) == {"mean", "std", "n"}
            assert type(cell["mean"]) is float and type(cell["std"]) is float and type(cell["n"]) is int
    assert doc["ablation"]["full"]["omnithings"][">1"] == {"mean": 12.0, "std": 2.0, "n": 3}
    assert doc["ablation"]["no_grid_embedding"]["omnithings"]["RMS"] == {"mean": pytest.approx(0.8), "std":
                                                                        pytest.approx(0.4), "n": 3}
    assert doc["constant"] == CONSTANT
    assert set(doc["paper"]) == {"ablation"} and set(doc["paper"]["ablation"]) == variants
    assert doc["paper"]["ablation"]["full"]["omnithings"] == {">1": 35.61, "MAE": 2.52}
    assert doc["paper"]["ablation"]["zero_context"]["sunny"] == {">1": 18.11, "MAE": 1.12}

    d = doc["differences"]["no_grid_embedding"]["omnithings"][">1"]
    assert d["verdict"] == AGAINST_PAPER and d["diff"] == pytest.approx(-8.0) and d["df"] == pytest.approx(4.0)
    assert set(doc["differences"]) == variants - {"full"}
    assert doc["tau"]["omnithings"][">1"] == {"tau": pytest.approx(0.4), "rows": 5}
    # ours - paper only for rows that follow the paper's recipe; the others name their deviations.
    assert set(doc["ours_minus_paper"]) == {"no_grid_embedding", "zero_context", "full"}
    assert doc["ours_minus_paper"]["full"]["omnithings"][">1"] == pytest.approx(12.0 - 35.61)
    assert doc["deviations"] == {"interleaving": ["synthetic data", "2 epochs instead of 30"],
                                 "all_weighting": ["no recipe recorded in config.yaml"]}
    runs = {Path(r["path"]).name: r for r in doc["runs"]}
    assert len(runs) == 15 and runs["0_1"]["recipe"] == {"paper": False,
                                                         "deviations": ["synthetic data", "2 epochs instead of 30"]}
    assert runs["4_0"]["recipe"] == {"paper": True, "deviations": []} and runs["4_0"]["baseline"] == CONSTANT
    assert report.html == tmp_path / "report" / "index.html"


def test_non_recipe_rows_show_deviations_not_a_difference(seeds: Path,
                                                          paper: dict[tuple[str, str, str, str], float]) -> None:
    ablation, _ = build_tables(collect([seeds]), paper)
    cells = {row.key: row.cells[("omnithings", ">1")] for row in ablation.rows}
    assert cells["interleaving"].diff is None and cells["all_weighting"].diff is None
    assert cells["interleaving"].ours == 22.0 and cells["interleaving"].paper == 38.84  # still side by side
    assert cells["full"].diff == pytest.approx(12.0 - 35.61)
    assert not [w for w in ablation.warnings if "recipe" in w], ablation.warnings  # named per row, not warned
    md = table_markdown(ablation)
    lines = md.splitlines()
    at = next(i for i, ln in enumerate(lines) if ln.startswith("| **opposite interleaving** (ours)"))
    assert lines[at + 2].startswith("| not the paper's recipe |  | synthetic data; 2 epochs instead of 30 |")
    at = next(i for i, ln in enumerate(lines) if ln.startswith("| **all-weighting** (ours)"))
    assert "no recipe recorded in config.yaml" in lines[at + 2]
    at = next(i for i, ln in enumerate(lines) if ln.startswith("| **full model** (ours)"))
    assert lines[at + 2].startswith(f"| ours - paper |  | {12.0 - 35.61:+.2f} |")


def test_dashboard_has_statistics_and_overlaid_curves(seeds: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[str] = []
    monkeypatch.setattr("webbrowser.open", lambda url: opened.append(url) or False)
    assert main([str(seeds), "--out", str(tmp_path / "report"), "--open"]) == 0
    captured = capsys.readouterr()
    page_path = tmp_path / "report" / "index.html"
    assert f"report: {page_path}" in captured.out
    assert opened == [page_path.resolve().as_uri()] and "no web browser found" in captured.err
    page = page_path.read_text()
    assert ('data-row="no_grid_embedding" data-kind="stats" data-col="omnithings/&gt;1" '
            'data-verdict="against the paper"') in page
    assert "12.00 &plusmn; 2.00 (n=3)" in page and "&Delta; -8.00 [" in page
    assert 'data-row="tau" data-kind="tau" data-col="omnithings/&gt;1">&tau; = +0.40 (5 rows)' in page
    assert 'data-row="constant" data-kind="constant" data-col="omnithings/MAE">9.50<' in page
    assert 'data-kind="deviations"' in page and "synthetic data; 2 epochs instead of 30" in page
    # One chart per curve, every run of the ablation on it (15 runs; the learning rate from one resumed segment).
    for key, count in (("train/loss", 15), ("val/MAE", 15), ("lr-AdamW", 1)):
        at = page.index(f'<figure data-curve="{key}">')
        assert f'data-series="{count}"' in page[at:at + 400], key
    assert 'class="legend">full model<' in page and 'class="ytick"' in page and "MAE (% of N)" in page


def test_bars_show_each_variants_interval(seeds: Path, paper: dict[tuple[str, str, str, str], float]) -> None:
    from romnistereo.report.html import mean_interval, svg_bars

    # Seeds 10, 12, 14: 12 +- t(0.975, 2) * 2 / sqrt(3).
    low, high = mean_interval(Summary([10.0, 12.0, 14.0]))
    assert (low, high) == (pytest.approx(12.0 - 4.302653 * 2 / math.sqrt(3), abs=1e-5),
                           pytest.approx(12.0 + 4.302653 * 2 / math.sqrt(3), abs=1e-5))
    assert mean_interval(Summary([3.0])) is None
    ablation, _ = build_tables(collect([seeds]), paper)
    stats = ablation_stats(ablation, paper)
    bars = [(v, stats.summaries[v]["omnithings"][">1"], "#000") for v in VALUES]
    svg = svg_bars(bars, "OmniThings >1", ">1 (% of pixels)", stats.constant["omnithings"][">1"])
    assert svg.count("<rect") == 1 + 5 and svg.count('class="errorbar"') == 5 and 'class="reference"' in svg
    assert svg_bars([("one seed", Summary([3.0]), "#000")], "t", "y").count('class="errorbar"') == 0


def test_axis_ticks_are_round() -> None:
    from romnistereo.report.html import log_ticks, nice_ticks

    assert nice_ticks(0.0, 82.0) == [0.0, 20.0, 40.0, 60.0, 80.0]
    assert nice_ticks(0.5, 1.0) == [0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
    assert [round(10 ** t, 9) for t in log_ticks(0.0, 1.0)] == [1.0, 2.0, 5.0, 10.0]
    assert [round(10 ** t, 9) for t in log_ticks(-4.0, 1.0)] == [1e-4, 1e-3, 1e-2, 0.1, 1.0, 10.0]


def test_finetune_effect_by_hand(tmp_path: Path) -> None:
    """Parents and children of C = 4 side by side: MAE on OmniHouse 10, 12, 14 -> 6, 7, 8 (mean 12 -> 7)."""
    from romnistereo.report.stats import LOWER, finetune_effects

    parents, children = [10.0, 12.0, 14.0], [6.0, 7.0, 8.0]
    for seed, (before, after) in enumerate(zip(parents, children)):
        for stage, value in (("pretrain", before), ("finetune", after)):
            metrics = {"omnihouse": {m: value for m in METRICS}, "sunny": {m: 5.0 for m in METRICS}}
            make_run(tmp_path, f"main_table_{stage}_C4/multirun/t/{seed}", channels=4, stage=stage,
                     group="main_table", seed=seed, metrics=metrics)
    main_table = {t.name: t for t in build_tables(collect([tmp_path]))}["main"]
    effect = finetune_effects(main_table)[4]["omnihouse"]["MAE"]
    assert (effect.pretrain.mean, effect.finetune.mean, effect.pretrain.n) == (12.0, 7.0, 3)
    # Welch: variances 4/3 and 1/3, se = sqrt(5/3), df = (5/3)^2 / ((4/3)^2/2 + (1/3)^2/2) = 50/17.
    half = t_quantile(0.975, 50 / 17) * math.sqrt(5 / 3)
    assert effect.diff == pytest.approx(-5.0)
    assert (effect.low, effect.high) == pytest.approx((-5.0 - half, -5.0 + half)) and -5.0 + half < 0
    assert effect.verdict == LOWER
    sunny = finetune_effects(main_table)[4]["sunny"]["MAE"]
    assert sunny.diff == 0.0 and sunny.verdict == NOT_RESOLVED

    report = build_report([tmp_path], tmp_path / "report")
    doc = json.loads((report.out / "report.json").read_text())
    assert doc["finetune"]["C4"]["omnihouse"]["MAE"]["pretrain"] == {"mean": 12.0, "std": 2.0, "n": 3}
    assert doc["finetune"]["C4"]["omnihouse"]["MAE"]["verdict"] == LOWER
    page = (report.out / "index.html").read_text()
    assert 'id="finetune-effect"' in page and "12.00 &plusmn; 2.00 (n=3)" in page and "7.00 &plusmn; 1.00 (n=3)" in page


def test_stage_budgets_in_steps_are_no_config_warning(tmp_path: Path) -> None:
    """The synthetic profile's stages differ in trainer.max_steps and module.pct_start as the paper's differ in
    epochs: no warning."""
    import yaml

    for stage, steps, warmup in (("pretrain", 2000, 0.05), ("finetune", 500, 0.01)):
        run = make_run(tmp_path, f"main_table_{stage}_C4/multirun/t/0", channels=4, stage=stage, group="main_table",
                       metrics={"omnihouse": {m: 5.0 for m in METRICS}})
        config = yaml.safe_load((run / "config.yaml").read_text())
        config["trainer"]["max_steps"] = steps
        config.setdefault("module", {})["pct_start"] = warmup
        (run / "config.yaml").write_text(yaml.safe_dump(config))
    main_table = {t.name: t for t in build_tables(collect([tmp_path]))}["main"]
    assert not [w for w in main_table.warnings if "max_steps" in w or "pct_start" in w], main_table.warnings
