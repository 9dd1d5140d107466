"""What the ablation resolved: per variant the mean, sample std and number of seeds; per ablation row the difference
to the full model with a 95 % Welch interval over seeds and a verdict against the paper's direction; per dataset and
metric Kendall's tau between our five rows and the paper's.

Runs are the finished runs of the ablation table (:func:`romnistereo.report.tables.build_ablation` maps runs to rows),
so this module adds statistics, not a second mapping. All metrics are errors in % of N; a difference is
``variant - full`` (positive: the ablated variant is worse, as the paper finds for every row). Student's t quantile
is computed here (regularised incomplete beta + bisection): scipy is not a dependency and torch's StudentT has no
``icdf``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist

from romnistereo.report.collect import METRICS, RunRecord
from romnistereo.report.tables import ABLATION, CHANNELS, DATASETS, VARIANTS, Table

FULL = "full"
LEVEL = 0.95
PAPERS_DIRECTION, AGAINST_PAPER, NOT_RESOLVED = "paper's direction", "against the paper", "not resolved"
#: The paper has no number for this dataset / metric (or its two rows are equal): there is no direction to test.
NO_PAPER_DIRECTION = "no paper direction"


# -- Student's t ------------------------------------------------------------------------------------------------------


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz)."""
    tiny, eps = 1e-300, 1e-15
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 1000):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)), -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    # The fraction converges fast on this side of the mean; use the symmetry I_x(a, b) = 1 - I_{1-x}(b, a) otherwise.
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _betacf(a, b, x) / a
    return 1.0 - front * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with ``df`` (> 0, not necessarily whole) degrees of freedom."""
    tail = 0.5 * betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The ``p`` quantile of Student's t with ``df`` degrees of freedom (bisection on :func:`t_cdf`)."""
    if not 0.0 < p < 1.0 or not df > 0:
        raise ValueError(f"t_quantile needs 0 < p < 1 and df > 0, got p={p}, df={df}")
    if math.isinf(df) or df > 1e7:
        return NormalDist().inv_cdf(p)
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, hi * 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


# -- summaries, intervals, verdicts, tau ------------------------------------------------------------------------------


@dataclass
class Summary:
    """One variant on one dataset and metric: mean, sample std (n - 1; 0.0 for a single seed) and n over seeds."""

    values: list[float]

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return sum(self.values) / len(self.values)

    @property
    def std(self) -> float:
        if len(self.values) < 2:
            return 0.0
        mean = self.mean
        return math.sqrt(sum((v - mean) ** 2 for v in self.values) / (len(self.values) - 1))


@dataclass
class Difference:
    """``variant - full`` with its Welch interval (None when a group has fewer than two seeds) and the verdict."""

    diff: float
    low: float | None
    high: float | None
    df: float | None
    paper_diff: float | None
    verdict: str


def welch_interval(a: Sequence[float], b: Sequence[float], level: float = LEVEL
                   ) -> tuple[float, float | None, float | None, float | None]:
    """(mean(a) - mean(b), low, high, Welch-Satterthwaite df); the bounds and df are None when n < 2 in a group.

    Groups without spread (every seed gave the same number) give a zero-width interval at the difference.
    """
    sa, sb = Summary(list(a)), Summary(list(b))
    diff = sa.mean - sb.mean
    if sa.n < 2 or sb.n < 2:
        return diff, None, None, None
    va, vb = sa.std ** 2 / sa.n, sb.std ** 2 / sb.n
    se = math.sqrt(va + vb)
    if se == 0.0:
        return diff, diff, diff, float(sa.n + sb.n - 2)
    df = (va + vb) ** 2 / (va ** 2 / (sa.n - 1) + vb ** 2 / (sb.n - 1))
    half = t_quantile(0.5 + level / 2.0, df) * se
    return diff, diff - half, diff + half, df


def verdict(low: float | None, high: float | None, paper_diff: float | None) -> str:
    """Whether an interval of ``variant - full`` excludes 0 on the paper's side, on the other, or not at all."""
    if paper_diff is None or paper_diff == 0.0:
        return NO_PAPER_DIRECTION
    if low is None or high is None:
        return NOT_RESOLVED
    if low > 0.0 or high < 0.0:
        return PAPERS_DIRECTION if (low > 0.0) == (paper_diff > 0.0) else AGAINST_PAPER
    return NOT_RESOLVED


def kendall_tau(x: Sequence[float], y: Sequence[float]) -> float | None:
    """Kendall's tau-b of paired values (tau-a without ties); None for fewer than two pairs or a constant side."""
    if len(x) != len(y):
        raise ValueError(f"kendall_tau needs paired values, got {len(x)} and {len(y)}")
    concordant = discordant = ties_x = ties_y = 0
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            dx, dy = x[i] - x[j], y[i] - y[j]
            if dx == 0 and dy == 0:
                continue  # tied on both sides: in neither the numerator nor either denominator factor
            if dx == 0:
                ties_x += 1
            elif dy == 0:
                ties_y += 1
            elif (dx > 0) == (dy > 0):
                concordant += 1
            else:
                discordant += 1
    denominator = math.sqrt((concordant + discordant + ties_x) * (concordant + discordant + ties_y))
    return (concordant - discordant) / denominator if denominator > 0 else None


# -- the ablation ----------------------------------------------------------------------------------------------------


@dataclass
class AblationStats:
    """What :func:`ablation_stats` measured, keyed variant -> dataset -> metric (datasets as the runs name them)."""

    summaries: dict[str, dict[str, dict[str, Summary]]]
    differences: dict[str, dict[str, dict[str, Difference]]]
    #: dataset -> metric -> (tau, number of rows with both our mean and the paper's number).
    tau: dict[str, dict[str, tuple[float | None, int]]]
    constant: dict[str, dict[str, float]]
    paper: dict[str, dict[str, dict[str, float]]]
    warnings: list[str] = field(default_factory=list)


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
                diff, low, high, df = welch_interval(summary.values, reference.values)
                ours_full, ours_variant = paper_of(FULL, dataset, metric), paper_of(variant, dataset, metric)
                paper_diff = (ours_variant - ours_full) if ours_full is not None and ours_variant is not None else None
                differences[variant].setdefault(dataset, {})[metric] = Difference(
                    diff, low, high, df, paper_diff, verdict(low, high, paper_diff))

    tau: dict[str, dict[str, tuple[float | None, int]]] = {}
    for dataset in _dataset_order({d for per in summaries.values() for d in per}):
        for metric in METRICS:
            pairs = [(summaries[v][dataset][metric].mean, paper_of(v, dataset, metric)) for v in titles
                     if metric in summaries[v].get(dataset, {}) and paper_of(v, dataset, metric) is not None]
            if pairs:
                tau.setdefault(dataset, {})[metric] = (kendall_tau([a for a, _ in pairs], [b for _, b in pairs]),
                                                       len(pairs))

    return AblationStats(summaries, differences, tau, constant_predictor(table.runs, warnings), paper_numbers,
                         warnings)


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

    ``ours_minus_paper`` holds a cell only where its row's runs all follow the paper's recipe; ``deviations`` names
    what the other rows' runs record instead.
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
        "ablation": {v: {d: {m: {"mean": s.mean, "std": s.std, "n": s.n} for m, s in per.items()}
                         for d, per in stats.summaries[v].items()} for v in titles},
        "constant": stats.constant,
        "paper": {"ablation": {v: stats.paper.get(v, {}) for v in titles}},
        "differences": {v: {d: {m: {"diff": x.diff, "low": _number(x.low), "high": _number(x.high), "df": _number(x.df),
                                    "level": LEVEL, "paper_diff": x.paper_diff, "verdict": x.verdict}
                                for m, x in per.items()} for d, per in stats.differences[v].items()}
                        for v in stats.differences},
        "tau": {d: {m: {"tau": _number(t), "rows": n} for m, (t, n) in per.items()} for d, per in stats.tau.items()},
        "ours_minus_paper": ours_minus_paper,
        "deviations": deviations,
        "warnings": stats.warnings,
    }


# -- pretrain -> finetune -------------------------------------------------------------------------------------------

LOWER, HIGHER = "lower after finetuning", "higher after finetuning"
#: The finetune's training sets: where fine-tuning should lower the error.
FINETUNE_SETS = ("omnihouse", "sunny")


@dataclass
class FinetuneEffect:
    """One C on one dataset and metric: the pretrained parents, the fine-tuned children, ``finetune - pretrain``
    with its Welch interval over seeds, and whether the interval says lower, higher or not resolved."""

    pretrain: Summary
    finetune: Summary
    diff: float
    low: float | None
    high: float | None
    verdict: str


def finetune_effects(table: Table, datasets: Sequence[str] = FINETUNE_SETS
                     ) -> dict[int, dict[str, dict[str, FinetuneEffect]]]:
    """C -> dataset -> metric -> :class:`FinetuneEffect`, for every C of the main table (``C<c>-pretrain`` and
    ``C<c>-finetune`` rows) with finished runs in both stages."""
    rows = {row.key: row for row in table.rows}
    out: dict[int, dict[str, dict[str, FinetuneEffect]]] = {}
    for channels in CHANNELS:
        parent, child = rows.get(f"C{channels}-pretrain"), rows.get(f"C{channels}-finetune")
        if parent is None or child is None or not parent.runs or not child.runs:
            continue
        for dataset in datasets:
            for metric in METRICS:
                before = [v for r in parent.runs if (v := r.metrics.get(dataset, {}).get(metric)) is not None]
                after = [v for r in child.runs if (v := r.metrics.get(dataset, {}).get(metric)) is not None]
                if not before or not after:
                    continue
                diff, low, high, _ = welch_interval(after, before)
                if low is None or high is None or (low <= 0.0 <= high):
                    word = NOT_RESOLVED
                else:
                    word = LOWER if high < 0.0 else HIGHER
                out.setdefault(channels, {}).setdefault(dataset, {})[metric] = FinetuneEffect(
                    Summary(before), Summary(after), diff, low, high, word)
    return out


def finetune_document(effects: Mapping[int, Mapping[str, Mapping[str, FinetuneEffect]]]) -> dict[str, object]:
    """The ``finetune`` part of ``report.json``: per ``C<c>``, dataset and metric the two stages and the change."""

    def side(s: Summary) -> dict[str, object]:
        return {"mean": s.mean, "std": s.std, "n": s.n}

    return {f"C{c}": {d: {m: {"pretrain": side(e.pretrain), "finetune": side(e.finetune), "diff": e.diff,
                              "low": _number(e.low), "high": _number(e.high), "level": LEVEL, "verdict": e.verdict}
                          for m, e in per.items()} for d, per in per_dataset.items()}
            for c, per_dataset in effects.items()}
