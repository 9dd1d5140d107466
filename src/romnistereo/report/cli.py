"""``romni-report RUN_OR_SWEEP_DIR... --out DIR [--overwrite]``: our runs beside the paper's tables.

Writes into DIR: ``report.md`` (tables, warnings, every run with its status), ``ablation.md`` / ``main_table.md``,
``ablation.tex`` / ``main_table.tex`` (LaTeX tabulars), ``index.html`` (a self-contained dashboard: open it
offline), ``report.json`` (the numbers the page shows: the ablation's statistics, the constant predictor, the
paper's numbers, every run) and ``runs.json`` (what was read from every run folder).

Runs of different recipes (:mod:`romnistereo.report.groups`) are never averaged or compared together: each recipe
group gets its own tables and statistics (report.json ``groups``; the top-level numbers are the largest group's).
Folders that look like runs but whose config cannot be read are listed (``unreadable``) and counted nowhere else.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import webbrowser
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from romnistereo.report.collect import RunRecord, Unreadable, scan
from romnistereo.report.groups import RecipeGroup, group_runs, mixed_recipe_warning, one_run_per_cell
from romnistereo.report.html import render_html
from romnistereo.report.stats import (
    AblationStats,
    FinetuneEffect,
    SanityFlag,
    ablation_stats,
    finetune_document,
    finetune_effects,
    sanity_flags,
    stats_document,
    stats_markdown,
)
from romnistereo.report.tables import (
    Table,
    build_tables,
    load_paper_results,
    paper_index,
    report_markdown,
    table_latex,
    table_markdown,
    table_of,
)

DEFAULT_TITLE = "RomniStereo: our runs beside the paper"
#: Every file the report writes (and, with --overwrite, replaces).
OUTPUTS = ("report.md", "ablation.md", "main_table.md", "ablation.tex", "main_table.tex", "index.html", "report.json",
           "runs.json")


class ReportError(RuntimeError):
    """A report that cannot be written as asked; the message says why and what to do."""


@dataclass
class GroupReport:
    """One recipe group's tables and statistics (:mod:`romnistereo.report.groups`)."""

    group: RecipeGroup
    tables: list[Table]
    stats: AblationStats
    finetune: dict[int, dict[str, dict[str, FinetuneEffect]]]
    #: Runs and rows not better than the constant predictor (:func:`romnistereo.report.stats.sanity_flags`).
    sanity: list[SanityFlag] = field(default_factory=list)


@dataclass
class Report:
    """What :func:`build_report` read and wrote; ``tables`` and ``stats`` are the first (largest) group's."""

    out: Path
    runs: list[RunRecord]
    tables: list[Table]
    files: list[Path]
    stats: AblationStats
    groups: list[GroupReport] = field(default_factory=list)
    unreadable: list[Unreadable] = field(default_factory=list)
    #: The report's own warnings (several recipes, unreadable folders); each table adds its own.
    warnings: list[str] = field(default_factory=list)
    #: Every group's sanity flags.
    sanity: list[SanityFlag] = field(default_factory=list)

    @property
    def html(self) -> Path:
        return self.out / "index.html"


def _json_safe(value: Any) -> Any:
    """``value`` with NaN / inf (a failed run's metrics) as null: strict JSON readers reject them."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _lineage(run: RunRecord) -> Any:
    """The run's lineage without the parent's whole config (it sits in the parent's own folder)."""
    lineage = run.config.get("lineage")
    return {k: v for k, v in lineage.items() if k != "parent_config"} if isinstance(lineage, dict) else lineage


def _run_summary(run: RunRecord) -> dict[str, object]:
    return {"path": str(run.path), "status": run.status, "reason": run.reason, "table": table_of(run),
            "task_name": run.task_name,
            "variant": run.variant, "variant_detail": run.config.get("variant_detail"),
            "C": run.base_channel, "stage": run.stage, "seed": run.seed, "group": run.group,
            "code": run.code, "recipe": {**run.recipe, "paper": run.paper_recipe, "deviations": run.deviations},
            "lineage": _lineage(run), "metrics_source": run.metrics_source, "metrics": run.metrics,
            "timing": run.timing,
            "baseline": run.baseline, "images": {k: str(v) for k, v in run.images.items()},
            "wandb": None if run.wandb is None else {"path": str(run.wandb.path), "group": run.wandb.group,
                                                     "job_type": run.wandb.job_type, "tags": run.wandb.tags,
                                                     "exit_code": run.wandb.exit_code}}


def build_report(paths: Sequence[str | Path], out: str | Path, overwrite: bool = False,
                 title: str = DEFAULT_TITLE, study: Mapping[str, Any] | None = None) -> Report:
    """Collect the runs under ``paths`` and write the report files into ``out``; ``study``: the cells of the study
    the runs belong to (``romni-study report``), shown first on the page and kept as ``study`` in report.json.

    Raises:
        ReportError: ``out`` is a non-empty folder (without ``overwrite``) or a file, a path does not exist, or
            no run folder was found.
    """
    out = Path(out).expanduser()
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} is a file; name a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise ReportError(f"--out {out} is not empty; pass --overwrite to replace the report files in it "
                          f"({', '.join(OUTPUTS)}), or name a new folder")
    try:
        runs, unreadable = scan(paths)
    except FileNotFoundError as err:
        raise ReportError(str(err)) from err
    if not runs:
        found = "".join(f"; unreadable: {u.path}: {u.reason}" for u in unreadable)
        raise ReportError(f"no run folders (a config.yaml saved by romni-train) under "
                          f"{', '.join(map(str, paths))}{found}")
    duplicates = one_run_per_cell(runs)
    paper = paper_index(load_paper_results())
    groups = []
    for group in group_runs(runs):
        tables = build_tables(group.runs, paper)
        by_name = {t.name: t for t in tables}
        stats = ablation_stats(by_name["ablation"], paper)
        # The pairing's warnings (children without a finished parent) join the group's statistics warnings.
        finetune = finetune_effects(by_name["main"], warnings=stats.warnings)
        groups.append(GroupReport(group, tables, stats, finetune, sanity_flags(tables)))
    warnings = [w for w in [mixed_recipe_warning([g.group for g in groups])] if w]
    warnings += [f"unreadable run folder {u.path}: {u.reason}; it is in no table" for u in unreadable]
    warnings += duplicates
    first = groups[0]
    by_name = {t.name: t for t in first.tables}

    def numbers(g: GroupReport) -> dict[str, Any]:
        ablation = {t.name: t for t in g.tables}["ablation"]
        return {**stats_document(g.stats, ablation), "finetune": finetune_document(g.finetune),
                "sanity": [f.document() for f in g.sanity]}

    group_of = {id(r): g.group.index for g in groups for r in g.group.runs}
    summaries = [{**_run_summary(r), "recipe_group": group_of[id(r)]} for r in runs]
    document = {**numbers(first), "runs": summaries,
                "groups": [{**g.group.document(), **numbers(g)} for g in groups],
                "unreadable": [{"path": str(u.path), "reason": u.reason} for u in unreadable]}
    document["warnings"] = [*warnings, *first.stats.warnings]
    if study is not None:
        document["study"] = dict(study)
    # Every group's flags (runs belong to one group each), with the group they were found in.
    document["sanity"] = [{**f.document(), "recipe_group": g.group.index} for g in groups for f in g.sanity]
    sanity = [f.text + (f" [recipe group {g.group.index}]" if len(groups) > 1 else "")
              for g in groups for f in g.sanity]
    stats_warnings = [w + (f" [recipe group {g.group.index}]" if len(groups) > 1 else "")
                      for g in groups for w in g.stats.warnings]
    sections = [(_group_title(g, len(groups)), g.tables) for g in groups]

    def per_group(render: Any, name: str, comment: str) -> str:
        if len(groups) == 1:
            return str(render({t.name: t for t in first.tables}[name]))
        return "\n".join(f"{comment} {title}\n\n" + str(render({t.name: t for t in tables}[name]))
                         for title, tables in sections)

    texts = {
        "report.md": report_markdown(runs, first.tables, title, sections=sections if len(groups) > 1 else None,
                                     warnings=[*warnings, *stats_warnings],
                                     unreadable=[(str(u.path), u.reason) for u in unreadable], sanity=sanity,
                                     statistics=[_heading(g, len(groups)) + text for g in groups
                                                 if (text := stats_markdown(g.stats))]),
        "ablation.md": per_group(table_markdown, "ablation", "##"),
        "main_table.md": per_group(table_markdown, "main", "##"),
        "ablation.tex": per_group(table_latex, "ablation", "%"),
        "main_table.tex": per_group(table_latex, "main", "%"),
        "index.html": render_html(runs, first.tables, paper, title, [str(p) for p in paths], first.stats,
                                  first.finetune, groups=[(_group_title(g, len(groups)), g.group.runs, g.tables,
                                                           g.stats, g.finetune) for g in groups],
                                  warnings=warnings, sanity=sanity, study=study,
                                  unreadable=[(str(u.path), u.reason) for u in unreadable],
                                  run_groups={str(r.path): group_of[id(r)] for r in runs}),
        "report.json": json.dumps(_json_safe(document), indent=2, default=str, allow_nan=False) + "\n",
        "runs.json": json.dumps(summaries, indent=2, default=str) + "\n",
    }
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, text in texts.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        files.append(path)
    return Report(out, runs, first.tables, files, first.stats, groups, unreadable, warnings,
                  [f for g in groups for f in g.sanity])


def _heading(group: GroupReport, count: int) -> str:
    """A line naming the recipe group above its statistics in report.md, when there are several."""
    return f"*{_group_title(group, count)}*\n\n" if count > 1 else ""


def _group_title(group: GroupReport, count: int) -> str:
    g = group.group
    return f"Recipe group {g.index} of {count} ({len(g.runs)} runs): {g.label}"


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point (``romni-report``)."""
    parser = argparse.ArgumentParser(
        prog="romni-report",
        description="Tables (Markdown, LaTeX) and an offline HTML dashboard of romni-train runs beside the paper's "
                    "numbers. Runs are found by their config.yaml anywhere below the given folders.")
    parser.add_argument("paths", nargs="+", metavar="RUN_OR_SWEEP_DIR", help="run folders, sweep folders, runs_dir")
    parser.add_argument("--out", required=True, type=Path, help="folder to write the report into")
    parser.add_argument("--overwrite", action="store_true", help="replace the report files in a non-empty --out")
    parser.add_argument("--title", default=DEFAULT_TITLE, help="title of the report")
    parser.add_argument("--open", action="store_true", help="open index.html in a web browser where one exists")
    args = parser.parse_args(argv)
    try:
        report = build_report(args.paths, args.out, overwrite=args.overwrite, title=args.title)
    except ReportError as err:
        print(f"romni-report: error: {err}", file=sys.stderr)
        return 2
    counts: dict[str, int] = {}
    for run in report.runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    print(f"{len(report.runs)} runs (" + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())) + ")")
    for run in report.runs:
        if not run.finished:
            print(f"  {run.status}: {run.path}: {run.reason}")
    for item in report.unreadable:
        print(f"  unreadable: {item.path}: {item.reason}")
    if len(report.groups) > 1:
        for group in report.groups:
            print(f"  recipe group {group.group.index} ({len(group.group.runs)} runs): {group.group.label}")
    for warning in report.warnings:
        print(f"  warning: {warning}")
    for flag in report.sanity:
        print(f"  sanity: {flag.text}")
    for group in report.groups:
        for table in group.tables:
            for warning in table.warnings:
                print(f"  warning: {warning}" + (f" [recipe group {group.group.index}]"
                                                 if len(report.groups) > 1 else ""))
    print(f"report: {report.html} (and report.json, report.md, *.tex)")
    if args.open and not _open_in_browser(report.html):
        print("  --open: no web browser found here; open the file above by hand", file=sys.stderr)
    return 0


def _open_in_browser(page: Path) -> bool:
    """Open ``page`` in the default browser; False where none is available (a headless machine)."""
    try:
        return bool(webbrowser.open(page.resolve().as_uri()))
    except webbrowser.Error:
        return False


if __name__ == "__main__":
    sys.exit(main())
