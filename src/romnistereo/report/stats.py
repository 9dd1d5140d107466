"""What the ablation resolved: per variant the mean, sample std and number of seeds; per ablation row the difference
to the full model with a 95 % Welch interval and p-value over seeds, a verdict against the paper's direction and a
Holm-corrected verdict over the table; per dataset and metric Kendall's tau between our rows and the paper's, with
its p-value; pretrain -> finetune as paired differences (each child with its own parent); sanity flags for runs and
rows that are not better than the constant predictor.

Runs are the finished runs of the tables (:func:`romnistereo.report.tables.build_ablation` maps runs to rows), so
this module adds statistics, not a second mapping. All metrics are errors in % of N; a difference is
``variant - full`` (positive: the ablated variant is worse, as the paper finds for every row). The tests are
``scipy.stats``' (Welch's ``ttest_ind``, ``ttest_rel``, ``kendalltau``, ``permutation_test``); Holm's correction and
the seeds a difference needs are in :mod:`romnistereo.report.planning`.
"""

from __future__ import annotations

import math
import os
import warnings as pywarnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as st

from romnistereo.report.collect import METRICS, RunRecord
from romnistereo.report.planning import ALPHA, SeedsNeeded, holm_adjust, seeds_needed
from romnistereo.report.tables import ABLATION, CHANNELS, DATASETS, VARIANTS, Table

FULL = "full"
LEVEL = 1.0 - ALPHA  # 0.95: the intervals; verdicts test at ALPHA (0.05, two-sided)
PAPERS_DIRECTION, AGAINST_PAPER, NOT_RESOLVED = "paper's direction", "against the paper", "not resolved"
#: Both groups gave the same number on every seed: there is no spread to test a difference against.
NO_SPREAD = "not resolved (no spread)"
#: The paper has no number for this dataset / metric (or its two rows are equal): there is no direction to test.
NO_PAPER_DIRECTION = "no paper direction"
#: Kendall's tau p-value methods: scipy's exact null distribution (no ties), all n! pairings (ties, n <= 7), or the
#: normal approximation with the tie-corrected variance (ties, more rows).
TAU_EXACT, TAU_PERMUTATION, TAU_ASYMPTOTIC = "exact", "exact permutation (ties)", "asymptotic (ties)"
#: Up to this many rows a tied tau's p-value enumerates every pairing (7! = 5,040).
TAU_PERMUTATION_ROWS = 7
#: The metrics the sanity flags compare with the constant predictor (the headline metric).
SANITY_METRICS = ("MAE",)


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (``scipy.stats.t.ppf``).

    Raises:
        ValueError: ``p`` outside (0, 1) or ``df`` <= 0.
    """
    if not 0.0 < p < 1.0 or not df > 0:
        raise ValueError(f"t_quantile needs 0 < p < 1 and df > 0, got p={p}, df={df}")
    return float(st.t.ppf(p, df))


def _quiet(test: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``test(*args)`` without scipy's precision warning for a group whose seeds all agree (handled here)."""
    with pywarnings.catch_warnings():
        pywarnings.filterwarnings("ignore", message="Precision loss occurred", category=RuntimeWarning)
        return test(*args, **kwargs)


def _finite(value: Any) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


# -- summaries, intervals, verdicts, tau ------------------------------------------------------------------------------


@dataclass
class Summary:
    """One variant on one dataset and metric: mean, sample std (n - 1; None for a single seed) and n over seeds."""

    values: list[float]

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return sum(self.values) / len(self.values)

    @property
    def std(self) -> float | None:
        if len(self.values) < 2:
            return None
        mean = self.mean
        return math.sqrt(sum((v - mean) ** 2 for v in self.values) / (len(self.values) - 1))

    def document(self) -> dict[str, object]:
        """``{mean, std, n}`` for ``report.json`` (std null for a single seed)."""
        return {"mean": self.mean, "std": self.std, "n": self.n}


@dataclass(frozen=True)
class Interval:
    """A difference of means with its t interval and two-sided p-value.

    ``low``, ``high``, ``df``, ``p`` are None when a group has fewer than two seeds (pairs) or when there is no spread
    (``spread`` False: every seed of both groups, or every paired difference, is the same number).
    """

    diff: float
    low: float | None
    high: float | None
    df: float | None
    p: float | None
    spread: bool = True


def _constant(values: Sequence[float]) -> bool:
    return max(values) == min(values)


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = LEVEL) -> Interval:
    """``mean(a) - mean(b)`` with Welch's interval, df and p (``scipy.stats.ttest_ind(equal_var=False)``)."""
    a, b = [float(v) for v in a], [float(v) for v in b]
    diff = sum(a) / len(a) - sum(b) / len(b)
    if len(a) < 2 or len(b) < 2:
        return Interval(diff, None, None, None, None)
    if _constant(a) and _constant(b):
        return Interval(diff, None, None, None, None, spread=False)
    result = _quiet(st.ttest_ind, a, b, equal_var=False)
    ci = result.confidence_interval(level)
    return Interval(diff, _finite(ci.low), _finite(ci.high), _finite(result.df), _finite(result.pvalue))


def paired_interval(after: Sequence[float], before: Sequence[float], level: float = LEVEL) -> Interval:
    """``mean(after - before)`` over pairs with the paired t interval, df and p (``scipy.stats.ttest_rel``)."""
    if len(after) != len(before):
        raise ValueError(f"paired_interval needs pairs, got {len(after)} and {len(before)} values")
    a, b = [float(v) for v in after], [float(v) for v in before]
    deltas = [x - y for x, y in zip(a, b)]
    diff = sum(deltas) / len(deltas)
    if len(deltas) < 2:
        return Interval(diff, None, None, None, None)
    if _constant(deltas):
        return Interval(diff, None, None, None, None, spread=False)
    result = _quiet(st.ttest_rel, a, b)
    ci = result.confidence_interval(level)
    return Interval(diff, _finite(ci.low), _finite(ci.high), _finite(result.df), _finite(result.pvalue))


def verdict(low: float | None, high: float | None, paper_diff: float | None, spread: bool = True) -> str:
    """Whether an interval of ``variant - full`` excludes 0 on the paper's side, on the other, or not at all
    (:data:`NO_SPREAD` when neither group has any spread)."""
    if paper_diff is None or paper_diff == 0.0:
        return NO_PAPER_DIRECTION
    if not spread:
        return NO_SPREAD
    if low is None or high is None:
        return NOT_RESOLVED
    if low > 0.0 or high < 0.0:
        return PAPERS_DIRECTION if (low > 0.0) == (paper_diff > 0.0) else AGAINST_PAPER
    return NOT_RESOLVED


def holm_verdict(diff: float, p_holm: float | None, paper_diff: float | None, spread: bool = True,
                 alpha: float = ALPHA) -> str:
    """The verdict of a difference whose Holm-adjusted p-value is ``p_holm``: resolved when ``p_holm <= alpha``."""
    if paper_diff is None or paper_diff == 0.0:
        return NO_PAPER_DIRECTION
    if not spread:
        return NO_SPREAD
    if p_holm is None or p_holm > alpha or diff == 0.0:
        return NOT_RESOLVED
    return PAPERS_DIRECTION if (diff > 0.0) == (paper_diff > 0.0) else AGAINST_PAPER


@dataclass(frozen=True)
class Tau:
    """Kendall's tau-b of our row means against the paper's numbers, its two-sided p-value and how it was
    computed (:data:`TAU_EXACT`, ...); ``tau`` and ``p`` are None for fewer than two rows or a constant side."""

    tau: float | None
    p: float | None
    rows: int
    method: str | None = None

    def document(self) -> dict[str, object]:
        return {"tau": self.tau, "p": self.p, "rows": self.rows, "method": self.method}


def _tau_b(x: np.ndarray, y: np.ndarray) -> float:
    return float(st.kendalltau(x, y).statistic)


def kendall_tau(x: Sequence[float], y: Sequence[float]) -> Tau:
    """Kendall's tau-b of paired values with its two-sided p-value.

    Without ties the p-value is exact (``scipy.stats.kendalltau(method='exact')``). With ties scipy has no exact
    null distribution: up to :data:`TAU_PERMUTATION_ROWS` rows the p-value counts every pairing of x with y
    (``scipy.stats.permutation_test``, all n! of them, so still exact, tie-aware); beyond, scipy's normal
    approximation with the tie-corrected variance.
    """
    if len(x) != len(y):
        raise ValueError(f"kendall_tau needs paired values, got {len(x)} and {len(y)}")
    n = len(x)
    xa, ya = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if n < 2 or _constant(list(xa)) or _constant(list(ya)):
        return Tau(None, None, n)
    if len(set(xa)) == n and len(set(ya)) == n:
        result = st.kendalltau(xa, ya, method="exact")
        return Tau(float(result.statistic), float(result.pvalue), n, TAU_EXACT)
    if n <= TAU_PERMUTATION_ROWS:
        result = st.permutation_test((xa, ya), _tau_b, permutation_type="pairings", n_resamples=math.inf,
                                     alternative="two-sided")
        return Tau(float(result.statistic), float(min(1.0, result.pvalue)), n, TAU_PERMUTATION)
    result = st.kendalltau(xa, ya, method="asymptotic")
    return Tau(float(result.statistic), float(result.pvalue), n, TAU_ASYMPTOTIC)


# -- the ablation ----------------------------------------------------------------------------------------------------


@dataclass
class Difference:
    """``variant - full`` with its Welch interval, df and p (None when a group has fewer than two seeds or there is
    no spread), the paper's difference and the verdict; ``p_holm`` / ``verdict_holm``: the same comparison with
    Holm's correction over the table's family (every variant x dataset x metric with a paper direction; None /
    :data:`NO_PAPER_DIRECTION` outside it); ``seeds_needed``: seeds per arm that the observed difference and spread
    imply for a 95 % two-sided test with power 0.8 (:func:`romnistereo.report.planning.seeds_needed`)."""

    diff: float
    low: float | None
    high: float | None
    df: float | None
    paper_diff: float | None
    verdict: str
    p: float | None = None
    p_holm: float | None = None
    verdict_holm: str = NOT_RESOLVED
    seeds_needed: SeedsNeeded | None = None
    #: Seeds of (the variant, the full model).
    n: tuple[int, int] = (0, 0)

    def document(self) -> dict[str, object]:
        """The difference's object in ``report.json``."""
        return {"diff": self.diff, "low": self.low, "high": self.high, "df": self.df, "level": LEVEL, "p": self.p,
                "paper_diff": self.paper_diff, "verdict": self.verdict, "p_holm": self.p_holm,
                "verdict_holm": self.verdict_holm, "n": list(self.n),
                "seeds_needed": self.seeds_needed.document() if self.seeds_needed is not None else None}


@dataclass
class AblationStats:
    """What :func:`ablation_stats` measured, keyed variant -> dataset -> metric (datasets as the runs name them)."""

    summaries: dict[str, dict[str, dict[str, Summary]]]
    differences: dict[str, dict[str, dict[str, Difference]]]
    #: dataset -> metric -> Kendall's tau over the rows with both our mean and the paper's number.
    tau: dict[str, dict[str, Tau]]
    constant: dict[str, dict[str, float]]
    paper: dict[str, dict[str, dict[str, float]]]
    warnings: list[str] = field(default_factory=list)
    #: How many differences Holm's correction covers (those with a paper direction).
    holm_family: int = 0


def _dataset_order(names: set[str]) -> list[str]:
    return [d for d in DATASETS if d in names] + sorted(names - set(DATASETS))


def ablation_stats(table: Table, paper: Mapping[tuple[str, str, str, str], float]) -> AblationStats:
    """The statistics of a built ablation table's finished runs, over every test set and metric they have."""
    if table.name != ABLATION:
        raise ValueError(f"ablation_stats needs the ablation table, got {table.name!r}")
    titles = dict(VARIANTS)
    rows = {row.key: row for row in table.rows}
    warnings: list[str] = []
    summaries: dict[str, dict[str, dict[str, Summary]]] = {}
    for variant in titles:
        runs: list[RunRecord] = rows[variant].runs if variant in rows else []
        seeds = [r.seed for r in runs]
        repeated = sorted({str(s) for s in seeds if seeds.count(s) > 1})
        if repeated:
            warnings.append(f"ablation statistics: {variant} has several finished runs with seed "
                            f"{', '.join(repeated)}; they are counted as separate seeds but are not independent")
        datasets = _dataset_order({d for r in runs for d in r.metrics})
        summaries[variant] = {}
        for dataset in datasets:
            per_metric = {}
            for metric in METRICS:
                values = [r.metrics[dataset][metric] for r in runs if metric in r.metrics.get(dataset, {})]
                if values:
                    per_metric[metric] = Summary(values)
            if per_metric:
                summaries[variant][dataset] = per_metric

    paper_numbers: dict[str, dict[str, dict[str, float]]] = {}
    for variant, title in titles.items():
        for (tab, method, dataset, metric), value in paper.items():
            if tab == ABLATION and method == title and metric in METRICS:
                paper_numbers.setdefault(variant, {}).setdefault(dataset, {})[metric] = value

    def paper_of(variant: str, dataset: str, metric: str) -> float | None:
        return paper_numbers.get(variant, {}).get(dataset, {}).get(metric)

    differences: dict[str, dict[str, dict[str, Difference]]] = {}
    no_spread: dict[str, list[str]] = {}
    full = summaries.get(FULL, {})
    for variant in titles:
        if variant == FULL:
            continue
        differences[variant] = {}
        for dataset, per_metric in summaries[variant].items():
            for metric, summary in per_metric.items():
                reference = full.get(dataset, {}).get(metric)
                if reference is None:
                    continue
                found = welch_interval(summary.values, reference.values)
                ours_full, ours_variant = paper_of(FULL, dataset, metric), paper_of(variant, dataset, metric)
                paper_diff = (ours_variant - ours_full) if ours_full is not None and ours_variant is not None else None
                word = verdict(found.low, found.high, paper_diff, found.spread)
                if word == NO_SPREAD:
                    no_spread.setdefault(variant, []).append(f"{dataset} {metric}")
                differences[variant].setdefault(dataset, {})[metric] = Difference(
                    found.diff, found.low, found.high, found.df, paper_diff, word, p=found.p,
                    verdict_holm=NO_PAPER_DIRECTION if word == NO_PAPER_DIRECTION else NOT_RESOLVED,
                    seeds_needed=seeds_needed(found.diff, summary.std, reference.std, alpha=ALPHA),
                    n=(summary.n, reference.n))
    for variant, cells in no_spread.items():
        warnings.append(f"ablation statistics: {variant} and the full model give the same number on every seed on "
                        f"{', '.join(cells)}: no spread to test the difference against; not resolved")

    # Holm over the table: every difference with a paper direction is one hypothesis of the family.
    family = [d for per_dataset in differences.values() for per_metric in per_dataset.values()
              for d in per_metric.values() if d.verdict != NO_PAPER_DIRECTION]
    for d, adjusted in zip(family, holm_adjust([d.p for d in family])):
        d.p_holm = adjusted if d.p is not None else None
        d.verdict_holm = holm_verdict(d.diff, d.p_holm, d.paper_diff, d.verdict != NO_SPREAD)

    tau: dict[str, dict[str, Tau]] = {}
    for dataset in _dataset_order({d for per in summaries.values() for d in per}):
        for metric in METRICS:
            pairs = [(summaries[v][dataset][metric].mean, paper_of(v, dataset, metric)) for v in titles
                     if metric in summaries[v].get(dataset, {}) and paper_of(v, dataset, metric) is not None]
            if pairs:
                tau.setdefault(dataset, {})[metric] = kendall_tau([a for a, _ in pairs], [b for _, b in pairs])

    return AblationStats(summaries, differences, tau, constant_predictor(table.runs, warnings), paper_numbers,
                         warnings, holm_family=len(family))


def constant_predictor(runs: Sequence[RunRecord], warnings: list[str]) -> dict[str, dict[str, float]]:
    """The constant predictor's metrics per test set over the finished runs' ``baseline_metrics.json``.

    It depends only on the test frames, so every run should report the same numbers; where they differ (different
    test frames) the mean is given and a warning added.
    """
    values: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        if not run.finished:
            continue
        for dataset, per_metric in run.baseline.items():
            for metric, value in per_metric.items():
                if metric in METRICS and math.isfinite(value):
                    values.setdefault(dataset, {}).setdefault(metric, []).append(value)
    out: dict[str, dict[str, float]] = {}
    for dataset in _dataset_order(set(values)):
        out[dataset] = {}
        for metric in METRICS:
            found = values[dataset].get(metric)
            if not found:
                continue
            out[dataset][metric] = sum(found) / len(found)
            if max(found) - min(found) > 1e-6 * max(1.0, abs(out[dataset][metric])):
                warnings.append(f"constant predictor: {dataset} {metric} differs between runs "
                                f"({min(found):.4g} .. {max(found):.4g}): the runs were tested on different frames")
    return out


def _number(value: float | None) -> float | None:
    """JSON has no NaN / inf: they become null."""
    return value if value is not None and math.isfinite(value) else None


def stats_document(stats: AblationStats, table: Table) -> dict[str, object]:
    """The ablation part of ``report.json``: the contract keys (``ablation``, ``constant``, ``paper``) and the rest.

    ``ablation[variant][dataset][metric]`` is ``{mean, std, n}`` (std null for a single seed). ``differences``
    holds each comparison with its interval, p, verdict, Holm-corrected p and verdict and the seeds it needs;
    ``holm`` the size and level of the correction's family. ``ours_minus_paper`` holds a cell only where its row's
    runs all follow the paper's recipe; ``deviations`` names what the other rows' runs record instead.
    """
    titles = dict(VARIANTS)
    rows = {row.key: row for row in table.rows}
    ours_minus_paper: dict[str, dict[str, dict[str, float]]] = {}
    deviations: dict[str, list[str]] = {}
    for variant in titles:
        row = rows.get(variant)
        if row is None or not row.runs:
            continue
        if not row.paper_recipe:
            deviations[variant] = row.deviations
            continue
        for variant_dataset, per_metric in stats.summaries[variant].items():
            for metric, summary in per_metric.items():
                reference = stats.paper.get(variant, {}).get(variant_dataset, {}).get(metric)
                if reference is not None:
                    ours_minus_paper.setdefault(variant, {}).setdefault(variant_dataset, {})[metric] = \
                        summary.mean - reference
    return {
        "ablation": {v: {d: {m: s.document() for m, s in per.items()} for d, per in stats.summaries[v].items()}
                     for v in titles},
        "constant": stats.constant,
        "paper": {"ablation": {v: stats.paper.get(v, {}) for v in titles}},
        "differences": {v: {d: {m: x.document() for m, x in per.items()} for d, per in stats.differences[v].items()}
                        for v in stats.differences},
        "holm": {"family": stats.holm_family, "alpha": ALPHA,
                 "covers": "every variant x dataset x metric with a paper direction"},
        "tau": {d: {m: t.document() for m, t in per.items()} for d, per in stats.tau.items()},
        "ours_minus_paper": ours_minus_paper,
        "deviations": deviations,
        "warnings": stats.warnings,
    }


def _p_text(p: float | None) -> str:
    if p is None:
        return "-"
    return f"{p:.3g}"


def stats_markdown(stats: AblationStats) -> str:
    """The ablation's differences as a Markdown table: per variant, dataset and metric with a paper direction the
    difference with its interval, p, verdict, Holm's verdict and the seeds per arm it needs."""
    lines = ["### Ablation: what was resolved", "",
             "| variant | dataset | metric | variant (mean ± std, n) | full (mean ± std, n) | variant − full "
             f"[{LEVEL:.0%} interval] | p | verdict | Holm p | Holm verdict | seeds needed per arm |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def side(s: Summary | None) -> str:
        if s is None:
            return "-"
        return f"{s.mean:.2f} ± {'-' if s.std is None else f'{s.std:.2f}'} (n={s.n})"

    for variant, per_dataset in stats.differences.items():
        for dataset, per_metric in per_dataset.items():
            for metric, d in per_metric.items():
                if d.verdict == NO_PAPER_DIRECTION:
                    continue
                interval = f"[{d.low:+.2f}, {d.high:+.2f}]" if d.low is not None and d.high is not None else "[-]"
                lines.append(f"| {variant} | {dataset} | {metric} "
                             f"| {side(stats.summaries.get(variant, {}).get(dataset, {}).get(metric))} "
                             f"| {side(stats.summaries.get(FULL, {}).get(dataset, {}).get(metric))} "
                             f"| {d.diff:+.2f} {interval} | {_p_text(d.p)} | {d.verdict} | {_p_text(d.p_holm)} "
                             f"| {d.verdict_holm} | {d.seeds_needed.text if d.seeds_needed else '-'} |")
    if len(lines) == 4:
        return ""
    lines += ["", f"Welch intervals and p over seeds; Holm's correction over the table's {stats.holm_family} "
              f"differences with a paper direction. Seeds needed: per arm, for a two-sided test at "
              f"{ALPHA:.0%} to resolve the observed difference with power 0.8 given the observed spread.", ""]
    return "\n".join(lines)


# -- pretrain -> finetune -------------------------------------------------------------------------------------------

LOWER, HIGHER = "lower after finetuning", "higher after finetuning"
#: The finetune's training sets: where fine-tuning should lower the error.
FINETUNE_SETS = ("omnihouse", "sunny")


@dataclass
class FinetuneEffect:
    """One C on one dataset and metric: the paired pretrained parents and fine-tuned children, the mean of
    ``child - its parent`` with its paired t interval, df and p over the pairs, and whether the interval says lower,
    higher or not resolved."""

    pretrain: Summary
    finetune: Summary
    diff: float
    low: float | None
    high: float | None
    verdict: str
    df: float | None = None
    p: float | None = None

    @property
    def pairs(self) -> int:
        return self.finetune.n


def _recorded_dirs(run: RunRecord) -> set[str]:
    """The folders a run is known by: where it lies now and where it was trained (``paths.run_dir``)."""
    out = {os.path.normpath(str(run.path))}
    recorded = (run.config.get("paths") or {}).get("run_dir")
    if recorded:
        out.add(os.path.normpath(str(recorded)))
    return out


def parent_dir_of(child: RunRecord) -> str | None:
    """The run folder of a fine-tuned run's parent, from its ``lineage``: ``parent_run_dir``, else the folder above
    ``checkpoints/`` in ``parent_checkpoint``; None without a lineage."""
    lineage = child.config.get("lineage")
    if not isinstance(lineage, Mapping):
        return None
    if lineage.get("parent_run_dir"):
        return os.path.normpath(str(lineage["parent_run_dir"]))
    ckpt = lineage.get("parent_checkpoint")
    if not ckpt:
        return None
    parts = Path(str(ckpt)).parts
    if "checkpoints" not in parts:
        return None
    cut = len(parts) - 1 - parts[::-1].index("checkpoints")
    return os.path.normpath(str(Path(*parts[:cut])))


def pair_with_parents(parents: Sequence[RunRecord], children: Sequence[RunRecord]
                      ) -> tuple[list[tuple[RunRecord, RunRecord]], list[RunRecord]]:
    """(parent, child) pairs, each child with the parent its lineage names, and the children whose parent is not
    among ``parents``."""
    by_dir = {d: p for p in parents for d in _recorded_dirs(p)}
    pairs, unpaired = [], []
    for child in children:
        parent = by_dir.get(parent_dir_of(child) or "")
        if parent is None:
            unpaired.append(child)
        else:
            pairs.append((parent, child))
    return pairs, unpaired


def finetune_effects(table: Table, datasets: Sequence[str] = FINETUNE_SETS, warnings: list[str] | None = None
                     ) -> dict[int, dict[str, dict[str, FinetuneEffect]]]:
    """C -> dataset -> metric -> :class:`FinetuneEffect`, for every C of the main table (``C<c>-pretrain`` and
    ``C<c>-finetune`` rows) with finished runs in both stages.

    Each fine-tuned child is paired with its own parent (its config's ``lineage``); children whose parent is not a
    finished run of the C's pretrain row are left out, and ``warnings`` gets a line counting them.
    """
    rows = {row.key: row for row in table.rows}
    out: dict[int, dict[str, dict[str, FinetuneEffect]]] = {}
    for channels in CHANNELS:
        parent, child = rows.get(f"C{channels}-pretrain"), rows.get(f"C{channels}-finetune")
        if parent is None or child is None or not parent.runs or not child.runs:
            continue
        pairs, unpaired = pair_with_parents(parent.runs, child.runs)
        if warnings is not None and unpaired:
            warnings.append(f"pretrain -> finetune, C = {channels}: {len(unpaired)} of {len(child.runs)} fine-tuned "
                            f"run(s) have no finished parent among the C = {channels} pretrain runs (lineage."
                            f"parent_checkpoint); left out of the paired comparison: "
                            + ", ".join(str(r.path) for r in unpaired[:3]) + (", ..." if len(unpaired) > 3 else ""))
        shared = [p for p, _ in pairs]
        if warnings is not None and len({id(p) for p in shared}) < len(shared):
            warnings.append(f"pretrain -> finetune, C = {channels}: several fine-tuned runs share one parent; "
                            "their pairs are counted separately but are not independent")
        for dataset in datasets:
            for metric in METRICS:
                both = [(b, a) for p, c in pairs if (b := p.metrics.get(dataset, {}).get(metric)) is not None
                        and (a := c.metrics.get(dataset, {}).get(metric)) is not None]
                if not both:
                    continue
                before, after = [b for b, _ in both], [a for _, a in both]
                found = paired_interval(after, before)
                if not found.spread:
                    word = NO_SPREAD
                elif found.low is None or found.high is None or (found.low <= 0.0 <= found.high):
                    word = NOT_RESOLVED
                else:
                    word = LOWER if found.high < 0.0 else HIGHER
                out.setdefault(channels, {}).setdefault(dataset, {})[metric] = FinetuneEffect(
                    Summary(before), Summary(after), found.diff, found.low, found.high, word, found.df, found.p)
    return out


def finetune_document(effects: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]]) -> dict[str, object]:
    """The ``finetune`` part of ``report.json``: per ``C<c>``, dataset and metric the two stages over the pairs and
    the paired change."""
    return {f"C{c}": {d: {m: {"pretrain": e.pretrain.document(), "finetune": e.finetune.document(), "diff": e.diff,
                              "low": _number(e.low), "high": _number(e.high), "df": _number(e.df), "p": _number(e.p),
                              "pairs": e.pairs, "paired": True, "level": LEVEL, "verdict": e.verdict}
                          for m, e in per.items()} for d, per in per_dataset.items()}
            for c, per_dataset in effects.items()}


# -- sanity: better than the constant predictor? ----------------------------------------------------------------------


@dataclass(frozen=True)
class SanityFlag:
    """A run, or a row's mean, that is not better (not lower) than the constant predictor on a test set.

    ``run``: the run folder (None for a row's mean); ``ours`` / ``constant``: the run's metric and its own
    ``baseline_metrics.json`` value, or the row's mean over its runs and the mean of those runs' constant
    predictors; ``n``: runs behind the numbers.
    """

    table: str
    row: str
    run: str | None
    dataset: str
    metric: str
    ours: float
    constant: float
    n: int = 1

    @property
    def text(self) -> str:
        what = f"run {self.run} ({self.table} {self.row})" if self.run else f"{self.table} row {self.row} (mean of " \
            f"{self.n} run{'s' if self.n > 1 else ''})"
        return (f"{what}: {self.dataset} {self.metric} {self.ours:.2f} is not better than the constant "
                f"predictor's {self.constant:.2f}")

    def document(self) -> dict[str, object]:
        return {"kind": "run" if self.run else "row", "table": self.table, "row": self.row, "run": self.run,
                "dataset": self.dataset, "metric": self.metric, "ours": self.ours, "constant": self.constant,
                "n": self.n, "text": self.text}


def sanity_flags(tables: Sequence[Table], metrics: Sequence[str] = SANITY_METRICS) -> list[SanityFlag]:
    """Every finished run, and every row's mean, that is not better than the constant predictor on a test set.

    Compared on ``metrics`` (the headline metric MAE by default) on every test set where the run has both its own
    metric and its constant predictor's (``baseline_metrics.json``); all metrics are errors, so "not better" is
    ``ours >= constant``. A row's mean is over its runs with both numbers, against the mean of their constant
    predictors.
    """
    flags: list[SanityFlag] = []
    for table in tables:
        for row in table.rows:
            sums: dict[tuple[str, str], list[tuple[float, float]]] = {}
            for run in row.runs:
                for dataset, per_metric in run.metrics.items():
                    for metric in metrics:
                        ours, constant = per_metric.get(metric), run.baseline.get(dataset, {}).get(metric)
                        if ours is None or constant is None or not (math.isfinite(ours) and math.isfinite(constant)):
                            continue
                        sums.setdefault((dataset, metric), []).append((ours, constant))
                        if ours >= constant:
                            flags.append(SanityFlag(table.name, row.key, str(run.path), dataset, metric, ours,
                                                    constant))
            for (dataset, metric), found in sums.items():
                ours = sum(o for o, _ in found) / len(found)
                constant = sum(c for _, c in found) / len(found)
                if ours >= constant:
                    flags.append(SanityFlag(table.name, row.key, None, dataset, metric, ours, constant, len(found)))
    return flags
