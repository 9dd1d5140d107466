"""Seeds until the ablation answers: each variant's difference to the full model on one test metric, the seeds its
spread implies, and ``romni-study extend --until-resolved``, which adds seeds in rounds to the open comparisons.

The stopping rule is :func:`romnistereo.report.planning.sequential_look`: R looks are planned up front (the seeds
run now, then one look per round of ``--per-round`` seeds up to ``--max-seeds``), each look tests the comparisons
still open with Holm's procedure at alpha / R, and a comparison resolved at a look is closed for good. The
family-wise error rate over every look and comparison then stays at or below alpha = 0.05. The plan (R, the looks
made, what each resolved) is kept in the study's record, so a second invocation continues the same plan instead of
spending alpha again. A round adds seeds to the open variants and to the full model (the other arm of every
comparison); every open comparison gets the same seeds.
"""

from __future__ import annotations

import os
import statistics
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from romnistereo.report.collect import FINISHED, METRICS_FILE, RUN_CONFIG, RunRecord
from romnistereo.report.planning import ALPHA, SeedsNeeded, planned_looks, seeds_needed, sequential_look
from romnistereo.report.stats import FULL, welch_interval
from romnistereo.study.launch import launch, new_cells_plan
from romnistereo.study.spec import Study, StudyError
from romnistereo.study.status import StudyStatus, status_table, study_status

VARIANT, SEED = "variant", "seed"


@dataclass
class Comparison:
    """``variant - full`` on the metric over the finished seeds of both arms."""

    variant: str
    diff: float | None
    low: float | None
    high: float | None
    p: float | None
    seeds: tuple[int, int]
    needed: SeedsNeeded | None
    #: Seconds of training the seeds still needed would take (both arms), from the study's run times.
    compute_s: float | None
    #: The two-sided level the seeds needed are planned at.
    alpha: float = ALPHA

    @property
    def text(self) -> str:
        if self.diff is None:
            return f"{self.variant}: no finished runs in one of the arms"
        interval = f"[{self.low:+.2f}, {self.high:+.2f}]" if self.low is not None and self.high is not None else \
            "[no interval]"
        p = f"p = {self.p:.3g}" if self.p is not None else "p -"
        need = self.needed.text if self.needed is not None else "-"
        hours = f", about {self.compute_s / 3600:.1f} h of runs" if self.compute_s else ""
        return (f"{self.variant} - full = {self.diff:+.2f} {interval} ({p}; seeds {self.seeds[0]} and "
                f"{self.seeds[1]}; seeds per arm to resolve at alpha {self.alpha:.3g}, power 0.8: {need}{hours})")


def _metric_of(status: StudyStatus, metric: str | None) -> tuple[str, str]:
    if metric:
        dataset, _, name = metric.partition("/")
        if not name:
            raise StudyError(f"--metric {metric}: expected DATASET/METRIC, e.g. omnithings/MAE")
        return dataset, name
    for cell in status.cells:
        if cell.run is not None and cell.state == FINISHED:
            tests = (cell.run.record.config.get("data") or {}).get("test_sets") or list(cell.run.record.metrics)
            if tests:
                return str(tests[0]), "MAE"
    raise StudyError("the study has no finished run yet to read its test sets from; pass --metric DATASET/METRIC")


def run_seconds(record: RunRecord) -> float | None:
    """Wall time of a run from its start (config.yaml) to its test results; None for a resumed run (its time is
    not one span) or one without results."""
    if record.config.get("resumes"):
        return None
    try:
        return (record.path / METRICS_FILE).stat().st_mtime - (record.path / RUN_CONFIG).stat().st_mtime
    except OSError:
        return None


def comparisons(status: StudyStatus, metric: str | None = None, alpha: float = ALPHA
                ) -> tuple[str, list[Comparison]]:
    """(``dataset/metric``, each variant's comparison to the full model) over the finished cells; ``alpha``: the
    level the seeds needed are planned at (the stopping rule's alpha / R in a round)."""
    if VARIANT not in status.study.keys:
        raise StudyError(f"study {status.study.title} does not sweep variant: there is no comparison to the full model")
    dataset, name = _metric_of(status, metric)
    values: dict[str, list[float]] = {}
    times = []
    for cell in status.cells:
        if cell.state != FINISHED or cell.run is None:
            continue
        value = cell.run.record.metrics.get(dataset, {}).get(name)
        if value is not None:
            values.setdefault(cell.values[VARIANT], []).append(value)
        if (seconds := run_seconds(cell.run.record)) is not None:
            times.append(seconds)
    mean_s = statistics.fmean(times) if times else None
    full = values.get(FULL, [])
    out = []
    for variant in dict.fromkeys(c.values[VARIANT] for c in status.cells):
        if variant == FULL:
            continue
        mine = values.get(variant, [])
        if not mine or not full:
            out.append(Comparison(variant, None, None, None, None, (len(mine), len(full)), None, None, alpha))
            continue
        interval = welch_interval(mine, full)
        sd_v = statistics.stdev(mine) if len(mine) > 1 else None
        sd_f = statistics.stdev(full) if len(full) > 1 else None
        needed = seeds_needed(interval.diff, sd_v, sd_f, alpha=alpha)
        more = 0 if needed.per_arm is None else max(0, needed.per_arm - len(mine)) + max(0, needed.per_arm - len(full))
        compute = more * mean_s if mean_s is not None and needed.per_arm is not None else None
        out.append(Comparison(variant, interval.diff, interval.low, interval.high, interval.p, (len(mine), len(full)),
                              needed, compute, alpha))
    return f"{dataset}/{name}", out


def _has_comparisons(status: StudyStatus) -> bool:
    return VARIANT in status.study.keys and any(c.values.get(VARIANT) == FULL for c in status.cells)


def verdict_lines(status: StudyStatus) -> list[str]:
    """The comparisons of a variant study for ``romni-study status`` (none for a study without variants)."""
    if not _has_comparisons(status) or not any(c.state == FINISHED for c in status.cells):
        return []
    name, found = comparisons(status)
    return ["", f"variant - full on {name}, 95 % Welch intervals over the finished seeds (per comparison; "
                "romni-report gives the Holm-corrected verdicts):", *(f"  {c.text}" for c in found)]


def verdicts_document(status: StudyStatus) -> list[dict[str, Any]]:
    """The comparisons for ``romni-study status --json``."""
    if not _has_comparisons(status) or not any(c.state == FINISHED for c in status.cells):
        return []
    name, found = comparisons(status)
    return [{"variant": c.variant, "metric": name, "diff": c.diff, "low": c.low, "high": c.high, "p": c.p,
             "seeds": list(c.seeds), "seeds_needed": c.needed.document() if c.needed else None,
             "compute_s": c.compute_s} for c in found]


def _seeds_of(status: StudyStatus, variant: str) -> list[int]:
    return sorted(int(c.values[SEED]) for c in status.cells if c.values.get(VARIANT) == variant)


def until_resolved(study: Study, max_seeds: int, per_round: int = 2, metric: str | None = None,
                   dry_run: bool = False, search: Sequence[str | os.PathLike] | None = None) -> int:
    """Add seeds in rounds until every comparison is resolved or ``max_seeds`` per arm is reached (module
    docstring); 0 when it stopped by its rule, the launch's exit status when a round's jobs failed."""
    if SEED not in study.keys or VARIANT not in study.keys:
        raise StudyError(f"--until-resolved adds seeds to variants: study {study.title} must sweep variant and seed")
    others = [k for k in study.keys if k not in (VARIANT, SEED)]
    if others:
        raise StudyError(f"--until-resolved compares variants over seeds; study {study.title} also sweeps "
                         f"{', '.join(others)} (one study per value of it)")
    while True:
        status = study_status(study, search)
        unfinished = [c for c in status.cells if c.state != FINISHED]
        if unfinished:
            raise StudyError(f"{len(unfinished)} cell(s) of study {study.title} are not finished "
                             f"({', '.join(sorted({c.state for c in unfinished}))}): wait for the running and "
                             "pending ones and romni-study resume the others first, so that every round looks at "
                             "finished seeds only")
        plan = _plan(study, status, max_seeds, per_round)
        looks, done = int(plan["looks"]), len(plan["history"])
        name, found = comparisons(status, metric or plan.get("metric"), alpha=ALPHA / looks)
        plan["metric"] = name
        closed = set(plan["resolved"])
        open_now = {c.variant: c.p for c in found if c.variant not in closed}
        seeds_now = min(len(_seeds_of(status, v)) for v in [FULL, *open_now])
        if done and (done >= looks or plan["history"][-1]["seeds"] == seeds_now):
            # No new seeds since the last look (or every look made): looking again would spend alpha twice.
            print(f"the plan's look {done} of {looks} stands (no new seeds since): resolved "
                  f"{', '.join(plan['resolved']) or 'none'}")
            for comparison in found:
                print(f"  [{'resolved' if comparison.variant in closed else 'open'}] {comparison.text}")
            return 0
        resolved = sequential_look(open_now, looks=looks)
        plan["history"].append({"look": done + 1, "seeds": seeds_now, "resolved": sorted(resolved)})
        plan["resolved"] = sorted(closed | resolved)
        still = [v for v in open_now if v not in resolved]
        print(f"look {done + 1} of {looks} (Holm at alpha / {looks} = {ALPHA / looks:.4f}), {name}:")
        for comparison in found:
            state = "resolved" if comparison.variant in plan["resolved"] else "open"
            print(f"  [{state}] {comparison.text}")
        seeds_full = len(_seeds_of(status, FULL))
        if not still:
            print("every comparison is resolved; no seeds added")
            return _finish(study, plan, dry_run)
        if done + 1 >= looks or seeds_full >= max_seeds:
            print(f"--max-seeds {max_seeds} reached; still unresolved: {', '.join(still)}")
            return _finish(study, plan, dry_run)
        start = max(int(c.values[SEED]) for c in status.cells) + 1
        count = min(per_round, max_seeds - seeds_full)
        new_seeds = [str(s) for s in range(start, start + count)]
        cells = [tuple((k, {VARIANT: v, SEED: s}[k]) for k in study.keys) for v in [*still, FULL] for s in new_seeds]
        jobs = new_cells_plan(study, study.add_cells(cells))
        print(f"round {done + 1}: seeds {', '.join(new_seeds)} for {', '.join([*still, FULL])} "
              f"({len(jobs.jobs)} runs)")
        for line in jobs.lines():
            print(f"  {line}")
        if dry_run:
            return launch(study, jobs, "until-resolved", study.hydra or status.hydra, dry_run=True)
        study.until_resolved = plan
        code = launch(study, jobs, "until-resolved", study.hydra or status.hydra, extra={"look": done + 1})
        if code:
            print(status_table(study_status(study)))
            return code


def _plan(study: Study, status: StudyStatus, max_seeds: int, per_round: int) -> dict[str, Any]:
    """The study's round plan from its record, or a new one planned from the seeds run now."""
    plan = study.until_resolved
    if plan:
        if int(plan["max_seeds"]) != max_seeds or int(plan["per_round"]) != per_round:
            raise StudyError(f"this study's rounds were planned with --max-seeds {plan['max_seeds']} --per-round "
                             f"{plan['per_round']} ({plan['looks']} looks, {len(plan['history'])} made): continue "
                             "with those; a new plan would spend the error rate again")
        return plan
    seeds = min(len(_seeds_of(status, v)) for v in dict.fromkeys(c.values[VARIANT] for c in status.cells))
    return {"max_seeds": max_seeds, "per_round": per_round, "alpha": ALPHA,
            "looks": planned_looks(seeds, max_seeds, per_round), "history": [], "resolved": []}


def _finish(study: Study, plan: dict[str, Any], dry_run: bool) -> int:
    if not dry_run:
        study.until_resolved = plan
        study.save()
    return 0
