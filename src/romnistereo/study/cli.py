"""``romni-study``: the state of a study (a sweep and all its runs), and launching what it still needs.

  romni-study status sweeps/ablation.yaml profile=synthetic [--json]    # or a runs folder instead of the file
  romni-study resume sweeps/ablation.yaml profile=synthetic [--dry-run]
  romni-study extend sweeps/ablation.yaml profile=synthetic --add seed=3,4 [--dry-run]
  romni-study extend sweeps/ablation.yaml profile=synthetic --until-resolved --max-seeds 8
  romni-study report sweeps/ablation.yaml profile=synthetic --out report/

Exit status: 0 when the study is complete (status) or the launch succeeded (resume, extend), 1 when cells are
left unfinished or a launched job failed, 2 for bad input (a file, an override), named in one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from romnistereo.study.launch import extension_cells, launch, new_cells_plan, resume_plan
from romnistereo.study.spec import Study, StudyError, parse_target, study_from_config
from romnistereo.study.status import StudyStatus, status_document, status_table, studies_in, study_status


def _studies(target: str, overrides: Sequence[str]) -> list[Study]:
    path = Path(target).expanduser()
    if path.is_dir():
        if overrides:
            raise StudyError(f"{target} is a runs folder: its runs name their sweep config and overrides; give "
                             "overrides only with a sweep config file")
        studies = studies_in(path)
        if not studies:
            raise StudyError(f"{target}: no run of a sweep config here (a study's runs have .hydra/ files naming "
                             "the sweep config they were launched with)")
        return studies
    if not path.exists():
        raise StudyError(f"{target}: no such sweep config file or runs folder")
    return [study_from_config(*parse_target(target, overrides))]


def _one(target: str, overrides: Sequence[str]) -> Study:
    studies = _studies(target, overrides)
    if len(studies) > 1:
        raise StudyError(f"{target} holds runs of {len(studies)} studies ({'; '.join(s.title for s in studies)}): "
                         "name one by its sweep config file and overrides")
    return studies[0]


def _search(target: str) -> list[Path] | None:
    path = Path(target).expanduser()
    return [path] if path.is_dir() else None


def cmd_status(args: argparse.Namespace) -> int:
    statuses: list[StudyStatus] = [study_status(s, _search(args.target)) for s in _studies(args.target,
                                                                                             args.overrides)]
    from romnistereo.study.rounds import verdict_lines, verdicts_document

    if args.json:
        docs = [{**status_document(s), "comparisons": verdicts_document(s)} for s in statuses]
        print(json.dumps(docs[0] if len(docs) == 1 else docs, indent=2))
    else:
        print("\n\n".join("\n".join([status_table(s), *verdict_lines(s)]) for s in statuses))
    return 0 if all(s.complete for s in statuses) else 1


def _launch_and_report(status: StudyStatus, plan_lines: list[str], run: Callable[[], int]) -> int:
    for line in plan_lines:
        print(line)
    from romnistereo.study.rounds import verdict_lines

    code = run()
    after = study_status(status.study)
    print("\n".join([status_table(after), *verdict_lines(after)]))
    return code if code else (0 if after.complete else 1)


def cmd_resume(args: argparse.Namespace) -> int:
    study = _one(args.target, args.overrides)
    status = study_status(study, _search(args.target))
    plan = resume_plan(status)
    if not plan.jobs:
        totals = status.totals
        print(f"nothing to resume in study {study.title}: " +
              ", ".join(f"{n} {s}" for s, n in totals.items() if n) + "; nothing launched")
        return 0
    hydra = study.hydra or status.hydra
    return _launch_and_report(status, plan.lines(),
                              lambda: launch(study, plan, "resume", hydra, dry_run=args.dry_run))


def cmd_extend(args: argparse.Namespace) -> int:
    study = _one(args.target, args.overrides)
    if args.until_resolved:
        from romnistereo.study.rounds import until_resolved

        return until_resolved(study, max_seeds=args.max_seeds, per_round=args.per_round, metric=args.metric,
                              dry_run=args.dry_run, search=_search(args.target))
    if not args.add:
        raise StudyError("extend needs --add KEY=VALUES (e.g. --add seed=3,4) or --until-resolved --max-seeds K")
    # The runs' own cells first, so that a cell with a run is never taken for a new one.
    status = study_status(study, _search(args.target))
    new = study.add_cells(extension_cells(study, args.add))
    if not new:
        print(f"study {study.title} has every cell of {' '.join(args.add)} already; nothing launched")
        return 0
    plan = new_cells_plan(study, new)
    hydra = study.hydra or status.hydra
    if args.dry_run:
        for line in plan.lines():
            print(line)
        return launch(study, plan, "extend", hydra, dry_run=True)
    study.save()
    return _launch_and_report(status, plan.lines(), lambda: launch(study, plan, "extend", hydra,
                                                                     extra={"added": list(args.add)}))


def cmd_report(args: argparse.Namespace) -> int:
    from romnistereo.report.cli import ReportError, build_report

    study = _one(args.target, args.overrides)
    status = study_status(study, _search(args.target))
    folders = [a.path for c in status.cells for a in c.attempts]
    if not folders:
        raise StudyError(f"study {study.title} has no runs yet: nothing to report")
    doc = status_document(status)
    summary = {"title": study.title, "name": study.name, "totals": doc["totals"], "complete": doc["complete"],
               "cells": doc["cells"]}
    try:
        report = build_report(folders, args.out, overwrite=args.overwrite, study=summary)
    except ReportError as err:
        raise StudyError(str(err)) from err
    print(f"study {study.title}: {len(status.cells)} cells; report: {report.html} (and report.json, report.md)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="romni-study", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def target(p: argparse.ArgumentParser) -> None:
        p.add_argument("target", help="a sweep config file (sweeps/ablation.yaml) or a folder holding a study's runs")
        p.add_argument("overrides", nargs="*", help="the sweep's fixed overrides, as given to romni-train -m")

    p = sub.add_parser("status", help="every cell's state, totals; exit 0 only when the study is complete")
    target(p)
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.set_defaults(func=cmd_status)
    p = sub.add_parser("resume", help="launch the unfinished cells only (killed runs continue in their folders)")
    target(p)
    p.add_argument("--dry-run", action="store_true", help="print the plan and the command, launch nothing")
    p.set_defaults(func=cmd_resume)
    p = sub.add_parser("extend", help="add seeds, variants or another C to the study and launch them")
    target(p)
    p.add_argument("--add", action="append", default=[], metavar="KEY=VALUES",
                   help="values to add, e.g. seed=3,4 or variant=full or model.base_channel=8 (repeatable)")
    p.add_argument("--until-resolved", action="store_true",
                   help="add seeds in rounds to the variants whose verdict is still open (ablation studies)")
    p.add_argument("--max-seeds", type=int, default=8, help="with --until-resolved: at most this many seeds per arm")
    p.add_argument("--per-round", type=int, default=2, help="with --until-resolved: seeds added per round")
    p.add_argument("--metric", default=None,
                   help="with --until-resolved: DATASET/METRIC of the verdict (default: the first test set's MAE)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the command, launch nothing")
    p.set_defaults(func=cmd_extend)
    p = sub.add_parser("report", help="romni-report of the study's runs, its cells' states on the first screen")
    target(p)
    p.add_argument("--out", required=True, type=Path, help="folder to write the report into")
    p.add_argument("--overwrite", action="store_true", help="replace the report files in a non-empty --out")
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point (``romni-study``)."""
    args = build_parser().parse_args(argv)
    try:
        code = args.func(args)
    except (StudyError, FileNotFoundError) as err:
        print(f"romni-study: error: {err}", file=sys.stderr)
        raise SystemExit(2) from err
    raise SystemExit(code)


if __name__ == "__main__":
    main()
