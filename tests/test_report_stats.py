"""The ablation's statistics (mean / std / n, Welch intervals, verdicts, Kendall's tau) against hand computations,
and report.json's layout, on five variants x three seeds of fabricated run folders."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from romnistereo.report.cli import build_report, main
from romnistereo.report.collect import METRICS, collect
from romnistereo.report.planning import (
    holm_adjust,
    holm_reject,
    planned_looks,
    seeds_needed,
    sequential_look,
    welch_power,
)
from romnistereo.report.stats import (
    AGAINST_PAPER,
    NO_PAPER_DIRECTION,
    NO_SPREAD,
    NOT_RESOLVED,
    PAPERS_DIRECTION,
    TAU_EXACT,
    TAU_PERMUTATION,
    Interval,
    Summary,
    Tau,
    ablation_stats,
    holm_verdict,
    kendall_tau,
    paired_interval,
    sanity_flags,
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


def _p_df2(t: float) -> float:
    """Two-sided p of Student's t with 2 df, closed form: the cdf is 1/2 + t / (2 sqrt(2 + t^2))."""
    return 1.0 - abs(t) / math.sqrt(2.0 + t * t)


def _p_df4(t: float) -> float:
    """Two-sided p of Student's t with 4 df, closed form: F(t) = 1/2 + 3/8 t / sqrt(u) (1 - t^2 / (12 u)),
    u = 1 + t^2 / 4."""
    t, u = abs(t), 1.0 + t * t / 4.0
    return 2.0 * (0.5 - 0.375 * t / math.sqrt(u) * (1.0 - t * t / (12.0 * u)))


def test_t_quantiles_match_the_tables() -> None:
    for df, expected in ((1, 12.706), (2, 4.303), (4, 2.776), (30, 2.042)):
        assert t_quantile(0.975, df) == pytest.approx(expected, abs=5e-4)
    assert t_quantile(0.025, 4) == pytest.approx(-2.776, abs=5e-4)
    with pytest.raises(ValueError, match="0 < p < 1"):
        t_quantile(1.0, 3)


def test_summary_and_welch_interval_by_hand() -> None:
    s = Summary([10.0, 12.0, 14.0])
    assert (s.mean, s.std, s.n) == (12.0, 2.0, 3)
    # One seed has no spread estimate: null, not 0.0.
    assert (Summary([7.0]).std, Summary([7.0]).n) == (None, 1)
    assert Summary([7.0]).document() == {"mean": 7.0, "std": None, "n": 1}
    # Equal variances 4, n = 3 each: se = sqrt(4/3 + 4/3), Welch df = (8/3)^2 / (2 (4/3)^2 / 2) = 4.
    w = welch_interval([20.0, 22.0, 24.0], [10.0, 12.0, 14.0])
    half = t_quantile(0.975, 4) * math.sqrt(8.0 / 3.0)
    assert (w.diff, w.df, w.spread) == (10.0, pytest.approx(4.0), True)
    assert (w.low, w.high) == (pytest.approx(10.0 - half, abs=1e-9), pytest.approx(10.0 + half, abs=1e-9))
    assert w.p == pytest.approx(_p_df4(10.0 / math.sqrt(8.0 / 3.0)), rel=1e-9)
    # One group without spread: se = sqrt(4/3), df = (4/3)^2 / ((4/3)^2 / 2) = 2.
    w = welch_interval([18.0] * 3, [10.0, 12.0, 14.0])
    assert w.df == pytest.approx(2.0) and w.high - w.diff == pytest.approx(t_quantile(0.975, 2) * math.sqrt(4 / 3))
    assert w.p == pytest.approx(_p_df2(6.0 / math.sqrt(4.0 / 3.0)), rel=1e-9)  # 0.0351
    # Neither group has spread: no interval, no p, and the verdict says why.
    w = welch_interval([1.8] * 3, [1.2] * 3)
    assert (w.low, w.high, w.df, w.p, w.spread) == (None, None, None, None, False)
    assert verdict(w.low, w.high, 0.5, w.spread) == NO_SPREAD
    assert welch_interval([5.0], [10.0, 12.0, 14.0]) == Interval(-7.0, None, None, None, None)


def test_paired_interval_by_hand() -> None:
    # Differences -4, -5, -6: mean -5, sd 1, se 1/sqrt(3), df 2.
    w = paired_interval([6.0, 7.0, 8.0], [10.0, 12.0, 14.0])
    half = t_quantile(0.975, 2) / math.sqrt(3.0)
    assert (w.diff, w.df) == (pytest.approx(-5.0), pytest.approx(2.0))
    assert (w.low, w.high) == (pytest.approx(-5.0 - half), pytest.approx(-5.0 + half))
    assert w.p == pytest.approx(_p_df2(-5.0 * math.sqrt(3.0)), rel=1e-9)  # 0.0131
    # The same numbers unpaired (Welch) give a wider interval: pairing removes the parents' spread.
    assert welch_interval([6.0, 7.0, 8.0], [10.0, 12.0, 14.0]).high > w.high
    assert paired_interval([6.0, 7.0, 8.0], [10.0, 11.0, 12.0]).spread is False  # every pair moved by -4
    with pytest.raises(ValueError, match="pairs"):
        paired_interval([1.0, 2.0], [1.0])


def test_verdicts() -> None:
    assert verdict(1.0, 3.0, 0.5) == PAPERS_DIRECTION
    assert verdict(-3.0, -1.0, -0.5) == PAPERS_DIRECTION
    assert verdict(1.0, 3.0, -0.5) == AGAINST_PAPER
    assert verdict(-1.0, 3.0, 0.5) == NOT_RESOLVED
    assert verdict(None, None, 0.5) == NOT_RESOLVED
    assert verdict(1.0, 3.0, None) == NO_PAPER_DIRECTION
    assert verdict(None, None, 0.5, spread=False) == NO_SPREAD
    assert holm_verdict(2.0, 0.04, 0.5) == PAPERS_DIRECTION and holm_verdict(2.0, 0.04, -0.5) == AGAINST_PAPER
    assert holm_verdict(2.0, 0.06, 0.5) == NOT_RESOLVED and holm_verdict(2.0, None, 0.5) == NOT_RESOLVED


def test_kendall_tau_by_hand() -> None:
    # Perfect agreement of five rows: tau 1, and only 1 of the 5! orders is as extreme each way: p = 2 / 120.
    assert kendall_tau([1, 2, 3, 4, 5], [1, 2, 3, 4, 5]) == Tau(pytest.approx(1.0), pytest.approx(2 / 120), 5,
                                                             TAU_EXACT)
    assert kendall_tau([1, 2, 3, 4, 5], [5, 4, 3, 2, 1]).tau == pytest.approx(-1.0)
    # One swapped neighbour pair of 10: (9 - 1) / 10; 1 + 4 orders of 120 have at most one discordant pair.
    assert kendall_tau([1, 2, 3, 4, 5], [1, 3, 2, 4, 5]) == Tau(pytest.approx(0.8), pytest.approx(10 / 120), 5,
                                                             TAU_EXACT)
    # Ties (tau-b): pairs C = 4, D = 0, one tied only in x, one only in y: 4 / sqrt(5 * 5). Its p counts pairings:
    # 4 of the 24 put y's 1 at x's 1 and a 3 at x's 3 (the only way to reach 0.8): p = 2 * 4 / 24.
    tied = kendall_tau([1, 2, 2, 3], [1, 2, 3, 3])
    assert (tied.tau, tied.p, tied.method) == (pytest.approx(0.8), pytest.approx(1 / 3), TAU_PERMUTATION)
    assert kendall_tau([1.0], [2.0]) == Tau(None, None, 1) and kendall_tau([1, 1], [1, 2]).tau is None


def test_holm_by_hand() -> None:
    # Sorted: 0.005 (x4), 0.01 (x3), 0.03 (x2), 0.04 (x1) -> 0.02, 0.03, 0.06, max(0.04, 0.06).
    assert holm_adjust([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert holm_reject([0.01, 0.04, 0.03, 0.005]) == [True, False, False, True]
    # An untestable comparison stays in the family as p = 1; adjusted values are capped at 1.
    assert holm_adjust([0.01, None]) == pytest.approx([0.02, 1.0])
    assert holm_adjust([0.6, 0.7]) == pytest.approx([1.0, 1.0]) and holm_adjust([]) == []


def test_seeds_needed_matches_cohens_table() -> None:
    # Cohen's power tables (two-sided 0.05, power 0.8, equal n): d = 0.5 -> 64, 0.8 -> 26, 1.0 -> 17 per group.
    assert [seeds_needed(d, 1.0, 1.0).per_arm for d in (0.5, 0.8, 1.0)] == [64, 26, 17]
    assert seeds_needed(-2.0, 4.0, 4.0).per_arm == 64  # only |diff| / sd matters
    assert welch_power(1.0, 1.0, 1.0, 16) < 0.8 <= welch_power(1.0, 1.0, 1.0, 17)
    # One arm without spread: Welch is the one-sample t test, whose table gives n = 10 for d = 1.
    assert seeds_needed(1.0, 1.0, 0.0).per_arm == 10
    # An arm of one seed has no spread estimate: the other arm's stands for both.
    assert seeds_needed(1.0, None, 1.0).per_arm == 17
    assert seeds_needed(0.0, 1.0, 1.0).text == "unknown (no difference observed)"
    assert seeds_needed(1.0, 0.0, None).per_arm is None and seeds_needed(1.0, 0.0, 0.0).why == "no spread"
    capped = seeds_needed(0.01, 1.0, 1.0, max_seeds=200)
    assert (capped.per_arm, capped.more_than, capped.text) == (None, 200, "more than 200")
    assert seeds_needed(1.0, 1.0, 1.0).document() == {"per_arm": 17, "more_than": None, "why": None, "text": "17",
                                                       "alpha": 0.05, "power": 0.8}


def test_planned_looks() -> None:
    assert planned_looks(3, 9, 2) == 4  # looks at 3, 5, 7, 9 seeds
    assert planned_looks(3, 8, 2) == 4  # 3, 5, 7, 8: the last round is short
    assert planned_looks(3, 3, 1) == 1
    with pytest.raises(ValueError, match="--max-seeds 2 is below the 3 seeds"):
        planned_looks(3, 2)
    with pytest.raises(ValueError, match="round_size >= 1"):
        planned_looks(3, 9, 0)


def _false_resolution_rate(studies: int, looks_tested: int | None) -> float:
    """Null studies: 4 variants and a shared full model, all N(0, 1), 3 seeds then rounds of 2 up to 9 (R = 4).
    The share of studies in which the rule resolves any comparison (each one false); ``looks_tested`` None: the
    rule's alpha / R per look, 1: the naive rule (alpha at every look)."""
    from scipy import stats as st

    variants, start, most, size, alpha = 4, 3, 9, 2, 0.05
    looks = planned_looks(start, most, size)
    data = np.random.default_rng(0).standard_normal((studies, variants + 1, most))
    seeds = [min(start + k * size, most) for k in range(looks)]
    p = np.stack([st.ttest_ind(data[:, 1:, :n], data[:, :1, :n], axis=-1, equal_var=False).pvalue
                  for n in seeds], axis=1)  # study, look, variant
    wrong = 0
    for s in range(studies):
        still_open = set(range(variants))
        for k in range(looks):
            resolved = sequential_look({i: float(p[s, k, i]) for i in still_open},
                                       looks if looks_tested is None else looks_tested, alpha)
            still_open -= resolved
            if resolved:  # every effect is null: any resolution is false
                wrong += 1
                break
    return wrong / studies


def test_sequential_rule_keeps_the_error_rate_across_looks() -> None:
    studies, alpha = 4000, 0.05
    margin = 3.0 * math.sqrt(alpha * (1.0 - alpha) / studies)  # 3 binomial standard errors
    assert _false_resolution_rate(studies, None) <= alpha + margin
    # The naive rule (Holm at alpha at every look) resolves false differences more often than alpha.
    assert _false_resolution_rate(studies, 1) > alpha + margin
    assert sequential_look({"a": 0.004, "b": 0.03, "c": None}, looks=4) == {"a"}  # 0.004 <= 0.0125 / 3
    assert sequential_look({"a": 0.004, "b": 0.03, "c": None}, looks=1) == {"a"}  # 0.03 > 0.05 / 2
    assert sequential_look({"a": 0.004, "b": 0.02}, looks=1) == {"a", "b"}


def test_ablation_statistics_by_hand(seeds: Path, paper: dict[tuple[str, str, str, str], float]) -> None:
    ablation, _ = build_tables(collect([seeds]), paper)
    stats = ablation_stats(ablation, paper)
    full = stats.summaries["full"]["omnithings"][">1"]
    assert (full.mean, full.std, full.n) == (12.0, 2.0, 3)
    zero = stats.summaries["zero_context"]["omnithings"]["MAE"]
    assert (zero.mean, zero.std, zero.n) == (pytest.approx(1.8), 0.0, 3)

    se4, se2 = math.sqrt(8.0 / 3.0), math.sqrt(4.0 / 3.0)  # n = 3 vs 3, both std 2: df 4; zero_context: no spread, df 2
    half4, half2 = t_quantile(0.975, 4) * se4, t_quantile(0.975, 2) * se2
    p_i, p_a, p_n, p_z = _p_df4(10.0 / se4), _p_df4(1.0 / se4), _p_df4(8.0 / se4), _p_df2(6.0 / se2)
    # Holm over the 8 differences with a paper direction (4 variants x OmniThings x {>1, MAE}; MAE is >1 / 10, so
    # each p comes twice): 0.0036 x 8, 0.0081 x 6, 0.0351 x 4, 0.573 x 2 (capped at 1), each at least the one before.
    holm_i, holm_n, holm_z = 8 * p_i, 6 * p_n, 4 * p_z
    assert holm_n < 0.05 < holm_z  # zero_context resolves per comparison, not over the table
    # (variant, diff of >1, half-width, p, paper's >1 of the variant, verdict, Holm's p, Holm's verdict, its std).
    expected = [("interleaving", 10.0, half4, p_i, 38.84, PAPERS_DIRECTION, holm_i, PAPERS_DIRECTION, 2.0),
                ("all_weighting", 1.0, half4, p_a, 41.41, NOT_RESOLVED, 1.0, NOT_RESOLVED, 2.0),
                ("no_grid_embedding", -8.0, half4, p_n, 36.75, AGAINST_PAPER, holm_n, AGAINST_PAPER, 2.0),
                ("zero_context", 6.0, half2, p_z, 37.46, PAPERS_DIRECTION, holm_z, NOT_RESOLVED, 0.0)]
    for variant, diff, half, p, paper_value, outcome, p_holm, outcome_holm, std in expected:
        for metric, scale in ((">1", 1.0), ("MAE", 0.1)):  # MAE: the same verdicts at a tenth of the scale
            d = stats.differences[variant]["omnithings"][metric]
            assert d.diff == pytest.approx(diff * scale)
            assert (d.low, d.high) == (pytest.approx((diff - half) * scale), pytest.approx((diff + half) * scale))
            assert d.p == pytest.approx(p, rel=1e-6) and d.p_holm == pytest.approx(p_holm, rel=1e-6)
            assert d.paper_diff == pytest.approx(paper_value - 35.61 if metric == ">1" else d.paper_diff)
            assert (d.verdict, d.verdict_holm) == (outcome, outcome_holm), variant
            assert d.n == (3, 3) and d.seeds_needed == seeds_needed(diff * scale, std * scale, 2.0 * scale)
        # The paper gives no >3 in Table III: no direction to test, and it is outside Holm's family.
        d = stats.differences[variant]["omnithings"][">3"]
        assert (d.verdict, d.verdict_holm, d.p_holm) == (NO_PAPER_DIRECTION, NO_PAPER_DIRECTION, None)
    assert stats.holm_family == 8
    # all_weighting: diff 1 against std 2 and 2 is d = 0.5: Cohen's table says 64 seeds per arm.
    assert stats.differences["all_weighting"]["omnithings"][">1"].seeds_needed.per_arm == 64

    # Ours I 22, A 13, N 4, Z 18, F 12 vs the paper's 38.84, 41.41, 36.75, 37.46, 35.61:
    # discordant pairs I-A, A-Z, N-F, concordant the other 7 -> tau = (7 - 3) / 10. Exact p: 1 + 4 + 9 + 15 of the
    # 120 orders have at most 3 discordant pairs, two-sided 2 * 29 / 120 = 0.4833.
    for metric in (">1", "MAE"):  # the paper's MAE ranks the rows alike
        assert stats.tau["omnithings"][metric] == Tau(pytest.approx(0.4), pytest.approx(0.48333, abs=5e-6), 5,
                                                      TAU_EXACT)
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
    assert (d.diff, d.low, d.high, d.p, d.verdict, d.verdict_holm) == (38.0, None, None, None, NOT_RESOLVED,
                                                                        NOT_RESOLVED)
    assert stats.summaries["zero_context"]["omnithings"][">1"].std is None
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
    assert doc["tau"]["omnithings"][">1"] == {"tau": pytest.approx(0.4), "p": pytest.approx(29 / 60), "rows": 5,
                                              "method": "exact"}
    d = doc["differences"]["zero_context"]["omnithings"]["MAE"]
    assert (d["verdict"], d["verdict_holm"], d["n"]) == (PAPERS_DIRECTION, NOT_RESOLVED, [3, 3])
    assert d["p"] == pytest.approx(_p_df2(6.0 / math.sqrt(4.0 / 3.0))) and d["p_holm"] == pytest.approx(4 * d["p"])
    assert doc["differences"]["all_weighting"]["omnithings"][">1"]["seeds_needed"]["per_arm"] == 64
    assert doc["differences"]["all_weighting"]["omnithings"][">3"]["p_holm"] is None
    assert doc["holm"]["family"] == 8 and doc["holm"]["alpha"] == 0.05
    assert doc["sanity"] == []  # every run's MAE is below the constant predictor's 9.5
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
    assert 'data-row="tau" data-kind="tau" data-col="omnithings/&gt;1">&tau; = +0.40 (5 rows, p = 0.48)' in page
    assert "paper&#x27;s direction (Holm: not resolved)" in page  # zero_context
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


def set_parent(child: Path, parent: Path) -> None:
    """Record ``parent`` as ``child``'s lineage, as romni-train does for ``init_from`` (a checkpoint of the parent)."""
    import yaml

    config = yaml.safe_load((child / "config.yaml").read_text())
    config["lineage"] = {"parent_checkpoint": str(parent / "checkpoints" / "epoch001.ckpt"), "parent_sha256": "0" * 64}
    (child / "config.yaml").write_text(yaml.safe_dump(config))


def make_chain(root: Path, parents: list[float], children: list[float], order: list[int]) -> list[Path]:
    """C = 4 parents and children with OmniHouse metrics ``parents`` / ``children`` (Sunny 5.0 everywhere);
    child i's lineage names parent ``order[i]``."""
    made = []
    for seed, value in enumerate(parents):
        metrics = {"omnihouse": {m: value for m in METRICS}, "sunny": {m: 5.0 for m in METRICS}}
        made.append(make_run(root, f"main_table_pretrain_C4/multirun/t/{seed}", channels=4, stage="pretrain",
                             group="main_table", seed=seed, metrics=metrics))
    for seed, value in enumerate(children):
        metrics = {"omnihouse": {m: value for m in METRICS}, "sunny": {m: 5.0 for m in METRICS}}
        child = make_run(root, f"main_table_finetune_C4/multirun/t/{seed}", channels=4, stage="finetune",
                         group="main_table", seed=seed, metrics=metrics)
        set_parent(child, made[order[seed]])
    return made


def test_finetune_effect_by_hand(tmp_path: Path) -> None:
    """Each child paired with its own parent: MAE on OmniHouse 10, 12, 14 -> 6, 7, 8 (mean 12 -> 7)."""
    from romnistereo.report.stats import LOWER, finetune_effects

    make_chain(tmp_path, [10.0, 12.0, 14.0], [6.0, 7.0, 8.0], [0, 1, 2])
    # A fourth child whose parent is not among the runs (another folder): left out and counted.
    stray = make_run(tmp_path, "main_table_finetune_C4/multirun/t/3", channels=4, stage="finetune",
                     group="main_table", seed=3, metrics={"omnihouse": {m: 1.0 for m in METRICS}})
    set_parent(stray, tmp_path / "elsewhere" / "0")
    main_table = {t.name: t for t in build_tables(collect([tmp_path]))}["main"]
    warnings: list[str] = []
    effect = finetune_effects(main_table, warnings=warnings)[4]["omnihouse"]["MAE"]
    assert (effect.pretrain.mean, effect.finetune.mean, effect.pairs) == (12.0, 7.0, 3)
    # Paired: differences -4, -5, -6, mean -5, sd 1, se 1/sqrt(3), df 2.
    half = t_quantile(0.975, 2) / math.sqrt(3.0)
    assert effect.diff == pytest.approx(-5.0) and effect.df == pytest.approx(2.0)
    assert (effect.low, effect.high) == pytest.approx((-5.0 - half, -5.0 + half)) and -5.0 + half < 0
    assert effect.p == pytest.approx(_p_df2(-5.0 * math.sqrt(3.0)), rel=1e-9)
    assert effect.verdict == LOWER
    assert len(warnings) == 1 and "C = 4: 1 of 4 fine-tuned run(s) have no finished parent" in warnings[0]
    assert "main_table_finetune_C4/multirun/t/3" in warnings[0]
    # Sunny: every child equals its parent, no spread in the differences.
    sunny = finetune_effects(main_table)[4]["sunny"]["MAE"]
    assert sunny.diff == 0.0 and sunny.verdict == NO_SPREAD

    report = build_report([tmp_path], tmp_path / "report")
    doc = json.loads((report.out / "report.json").read_text())
    cell = doc["finetune"]["C4"]["omnihouse"]["MAE"]
    assert cell["pretrain"] == {"mean": 12.0, "std": 2.0, "n": 3} and cell["pairs"] == 3 and cell["paired"] is True
    assert cell["verdict"] == LOWER and cell["p"] == pytest.approx(effect.p)
    assert any("1 of 4 fine-tuned run(s)" in w for w in doc["warnings"])
    assert "1 of 4 fine-tuned run(s)" in (report.out / "report.md").read_text()
    page = (report.out / "index.html").read_text()
    assert 'id="finetune-effect"' in page and "12.00 &plusmn; 2.00 (n=3)" in page and "7.00 &plusmn; 1.00 (n=3)" in page


def test_finetune_pairs_follow_the_lineage_not_the_folder_order(tmp_path: Path) -> None:
    """Child 0 (6) is the child of parent 2 (14), child 2 (8) of parent 0 (10): differences -8, -5, -2, sd 3."""
    from romnistereo.report.stats import finetune_effects

    make_chain(tmp_path, [10.0, 12.0, 14.0], [6.0, 7.0, 8.0], [2, 1, 0])
    main_table = {t.name: t for t in build_tables(collect([tmp_path]))}["main"]
    effect = finetune_effects(main_table)[4]["omnihouse"]["MAE"]
    half = t_quantile(0.975, 2) * 3.0 / math.sqrt(3.0)
    assert (effect.low, effect.high) == pytest.approx((-5.0 - half, -5.0 + half))
    assert effect.verdict == NOT_RESOLVED  # paired by folder order it would be -4, -5, -6: lower
    # Moved to another folder (copied off the cluster): the lineage names the old paths, and so does each parent's
    # saved paths.run_dir, so the pairs stay.
    import shutil

    shutil.copytree(tmp_path / "main_table_pretrain_C4", tmp_path / "moved" / "main_table_pretrain_C4")
    shutil.copytree(tmp_path / "main_table_finetune_C4", tmp_path / "moved" / "main_table_finetune_C4")
    main_table = {t.name: t for t in build_tables(collect([tmp_path / "moved"]))}["main"]
    warnings: list[str] = []
    moved = finetune_effects(main_table, warnings=warnings)[4]["omnihouse"]["MAE"]
    assert (moved.low, moved.high, moved.pairs, warnings) == (effect.low, effect.high, 3, [])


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


def test_single_run_std_is_null_and_no_spread_is_not_resolved(tmp_path: Path) -> None:
    """zero_context: one run (std unknown, not 0.0); interleaving and the full model: three seeds that all give the
    same numbers (no spread: not the paper's direction however far apart)."""
    root = tmp_path / "runs"
    for seed in range(3):
        make_run(root, f"f{seed}", "full", seed=seed, metrics={"omnithings": {">1": 12.0, "MAE": 1.2}})
        make_run(root, f"i{seed}", "interleaving", seed=seed, metrics={"omnithings": {">1": 20.0, "MAE": 2.0}})
    make_run(root, "z0", "zero_context", seed=0, metrics={"omnithings": {">1": 50.0, "MAE": 5.0}})
    report = build_report([root], tmp_path / "report")
    d = report.stats.differences["interleaving"]["omnithings"][">1"]
    assert (d.verdict, d.verdict_holm, d.low, d.p) == (NO_SPREAD, NO_SPREAD, None, None)
    assert d.seeds_needed is not None and d.seeds_needed.text == "unknown (no spread)"
    assert ("ablation statistics: interleaving and the full model give the same number on every seed on "
            "omnithings >1, omnithings MAE: no spread to test the difference against; not resolved") \
        in report.stats.warnings
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    assert doc["ablation"]["zero_context"]["omnithings"][">1"] == {"mean": 50.0, "std": None, "n": 1}
    assert doc["ablation"]["full"]["omnithings"][">1"] == {"mean": 12.0, "std": 0.0, "n": 3}
    assert doc["differences"]["interleaving"]["omnithings"]["MAE"]["verdict"] == NO_SPREAD
    page = (tmp_path / "report" / "index.html").read_text()
    assert "50.00 &plusmn; &ndash; (n=1)" in page and "not resolved (no spread)" in page
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| zero_context | omnithings | >1 | 50.00 ± - (n=1) | 12.00 ± 0.00 (n=3) | +38.00 [-] | - |" in md
    assert "give the same number on every seed" in md


def test_sanity_flags_runs_and_rows_not_better_than_the_constant_predictor(tmp_path: Path) -> None:
    """all_weighting's MAE 8, 11, 12 on OmniHouse against the constant predictor's 10: seeds 1 and 2 and the row's
    mean (10.33) are flagged; the full model (5, 6, 7) and OmniThings (all below 9.5) are not. A tie is flagged."""
    root = tmp_path / "runs"
    constant = {"omnithings": {"MAE": 9.5, ">1": 80.0}, "omnihouse": {"MAE": 10.0, ">1": 70.0}}
    for seed, (ours, full) in enumerate(zip([8.0, 11.0, 12.0], [5.0, 6.0, 7.0])):
        for variant, value in (("all_weighting", ours), ("full", full)):
            # >1 is above its constant everywhere: only MAE is compared.
            make_run(root, f"{variant}/{seed}", variant, seed=seed, baseline=constant,
                     metrics={"omnithings": {"MAE": 1.0, ">1": 90.0}, "omnihouse": {"MAE": value, ">1": 90.0}})
    make_run(root, "main/0", "full", 4, "pretrain", "main_table", baseline=constant,
             metrics={"omnithings": {"MAE": 9.5}})
    tables = build_tables(collect([root]))
    flags = sanity_flags(tables)
    assert [(f.table, f.row, Path(f.run).parts[-2:] if f.run else None, f.dataset, f.ours, f.constant, f.n)
            for f in flags] == [
        ("ablation", "all_weighting", ("all_weighting", "1"), "omnihouse", 11.0, 10.0, 1),
        ("ablation", "all_weighting", ("all_weighting", "2"), "omnihouse", 12.0, 10.0, 1),
        ("ablation", "all_weighting", None, "omnihouse", pytest.approx(31.0 / 3.0), 10.0, 3),
        ("main", "C4-pretrain", ("main", "0"), "omnithings", 9.5, 9.5, 1),
        ("main", "C4-pretrain", None, "omnithings", 9.5, 9.5, 1)]
    assert {f.metric for f in flags} == {"MAE"}
    assert flags[2].text == ("ablation row all_weighting (mean of 3 runs): omnihouse MAE 10.33 is not better than "
                             "the constant predictor's 10.00")

    report = build_report([root], tmp_path / "report")
    doc = json.loads((tmp_path / "report" / "report.json").read_text())
    assert [(s["kind"], s["row"], s["dataset"], s["ours"]) for s in doc["sanity"]][:3] == [
        ("run", "all_weighting", "omnihouse", 11.0), ("run", "all_weighting", "omnihouse", 12.0),
        ("row", "all_weighting", "omnihouse", pytest.approx(31.0 / 3.0))]
    assert doc["groups"][0]["sanity"] == [{k: v for k, v in s.items() if k != "recipe_group"} for s in doc["sanity"]]
    md = (tmp_path / "report" / "report.md").read_text()
    head = md.index("## Not better than the constant predictor")
    assert head < md.index("### Ablation study (Table III)") and f"- {flags[2].text}" in md
    page = (tmp_path / "report" / "index.html").read_text()
    assert "ablation row all_weighting (mean of 3 runs): omnihouse MAE 10.33" in page[page.index('class="sanity"'):]
    assert len(report.sanity) == 5
