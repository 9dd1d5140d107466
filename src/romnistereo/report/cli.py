"""``romni-report RUN_OR_SWEEP_DIR... --out DIR [--overwrite]``: our runs beside the paper's tables.

Writes into DIR: ``report.md`` (tables, warnings, every run with its status), ``ablation.md`` / ``main_table.md``,
``ablation.tex`` / ``main_table.tex`` (LaTeX tabulars), ``index.html`` (a self-contained dashboard: open it
offline) and ``runs.json`` (what was read from every run folder).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from romnistereo.report.collect import RunRecord, collect
from romnistereo.report.html import render_html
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
OUTPUTS = ("report.md", "ablation.md", "main_table.md", "ablation.tex", "main_table.tex", "index.html", "runs.json")


class ReportError(RuntimeError):
    """A report that cannot be written as asked; the message says why and what to do."""


@dataclass
class Report:
    """What :func:`build_report` read and wrote."""

    out: Path
    runs: list[RunRecord]
    tables: list[Table]
    files: list[Path]


def _run_summary(run: RunRecord) -> dict[str, object]:
    return {"path": str(run.path), "status": run.status, "reason": run.reason, "table": table_of(run),
            "task_name": run.task_name,
            "variant": run.variant, "C": run.base_channel, "stage": run.stage, "seed": run.seed, "group": run.group,
            "code": run.code, "metrics_source": run.metrics_source, "metrics": run.metrics, "timing": run.timing,
            "images": {k: str(v) for k, v in run.images.items()},
            "wandb": None if run.wandb is None else {"path": str(run.wandb.path), "group": run.wandb.group,
                                                     "job_type": run.wandb.job_type, "tags": run.wandb.tags,
                                                     "exit_code": run.wandb.exit_code}}


def build_report(paths: Sequence[str | Path], out: str | Path, overwrite: bool = False,
                 title: str = DEFAULT_TITLE) -> Report:
    """Collect the runs under ``paths`` and write the report files into ``out``.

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
        runs = collect(paths)
    except FileNotFoundError as err:
        raise ReportError(str(err)) from err
    if not runs:
        raise ReportError(f"no run folders (a config.yaml saved by romni-train) under {', '.join(map(str, paths))}")
    paper = paper_index(load_paper_results())
    tables = build_tables(runs, paper)
    by_name = {t.name: t for t in tables}
    texts = {
        "report.md": report_markdown(runs, tables, title),
        "ablation.md": table_markdown(by_name["ablation"]),
        "main_table.md": table_markdown(by_name["main"]),
        "ablation.tex": table_latex(by_name["ablation"]),
        "main_table.tex": table_latex(by_name["main"]),
        "index.html": render_html(runs, tables, paper, title, [str(p) for p in paths]),
        "runs.json": json.dumps([_run_summary(r) for r in runs], indent=2, default=str) + "\n",
    }
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, text in texts.items():
        path = out / name
        path.write_text(text, encoding="utf-8")
        files.append(path)
    return Report(out, runs, tables, files)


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
    for table in report.tables:
        for warning in table.warnings:
            print(f"  warning: {warning}")
    print(f"report: {report.out / 'index.html'} (and report.md, *.tex)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
