"""The state of every cell of a study, read from its run folders.

A cell is ``finished`` when one of its runs has test metrics; otherwise its newest run says what happened:
``running`` (a process holds the run's lock, or its SLURM job is still queued), ``failed`` (the run raised: its
``error.log``, or non-finite metrics), ``killed`` (stopped without an error: SIGKILL, a preemption past the requeue
limit, a node lost; resumable from its newest checkpoint when it has one); a cell without any run is ``missing``.
A cell that a live launch (its process holds ``<sweep dir>/launch.lock``, or SLURM still queues one of the jobs it
submitted) will run and has not started yet is ``pending``, whatever its earlier runs say: ``romni-study resume``
leaves it to that launch.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from hydra.errors import HydraException

from romnistereo.apps.launch_lock import LAUNCH_LOCK
from romnistereo.apps.study_sweeper import read_plan
from romnistereo.locks import lock_holder, lock_record
from romnistereo.report.collect import FAILED, FINISHED, UNTESTED, RunRecord, read_run, scan_run_dirs
from romnistereo.report.stats import sanity_flags
from romnistereo.report.tables import build_tables
from romnistereo.study.spec import (
    Cell,
    Study,
    StudyError,
    identity_of,
    key_of,
    parse_overrides,
    read_job_files,
    run_cell,
    split_overrides,
    study_from_config,
)
from romnistereo.training.lineage import RUN_CONFIG, RunFolderError, checkpoint_step, newest_checkpoint
from romnistereo.training.liveness import ERROR_LOG, last_error, run_activity
from romnistereo.training.slurm import is_active, squeue_states

RUNNING, PENDING, KILLED, MISSING = "running", "pending", "killed", "missing"
STATES = (FINISHED, RUNNING, PENDING, FAILED, KILLED, MISSING)
#: A study's headline test metric (the ablation's): the first test set's MAE.
METRIC = "MAE"


@dataclass
class Attempt:
    """One run folder of a cell and what it says."""

    path: Path
    state: str
    detail: str
    started: float
    record: RunRecord
    #: The step of the newest checkpoint (killed runs), else None.
    step: int | None = None
    #: ``error.log`` or the log that shows the failure.
    log: Path | None = None


@dataclass
class CellStatus:
    """A cell, its state and its runs (oldest first); ``run`` is the one that counts."""

    cell: Cell
    state: str
    attempts: list[Attempt] = field(default_factory=list)
    run: Attempt | None = None
    #: Test sets on which the counted run is not better than the constant predictor (MAE).
    not_better: list[str] = field(default_factory=list)
    #: For a pending cell: the live launch that will run it.
    pending: str = ""

    @property
    def values(self) -> dict[str, str]:
        return dict(self.cell)

    @property
    def resumable(self) -> bool:
        return self.state == KILLED and self.run is not None and self.run.step is not None


@dataclass
class StudyStatus:
    study: Study
    cells: list[CellStatus]
    #: Run folders of this study's config that belong to none of its cells (other fixed overrides): named, not used.
    others: list[Path] = field(default_factory=list)
    #: The Hydra overrides (the launcher) of the study's newest run.
    hydra: tuple[str, ...] = ()

    @property
    def totals(self) -> dict[str, int]:
        return {s: sum(c.state == s for c in self.cells) for s in STATES}

    @property
    def complete(self) -> bool:
        return all(c.state == FINISHED for c in self.cells)


def _started(path: Path, activity_started: float | None) -> float:
    if activity_started is not None:
        return activity_started
    try:
        return (path / RUN_CONFIG).stat().st_mtime
    except OSError:
        return 0.0


def read_attempt(path: Path) -> Attempt:
    """What one run folder says: finished, running, failed (with the error's last line), or killed."""
    record = read_run(path)
    activity = run_activity(path)
    started = _started(path, activity.started)
    if record.status in (FINISHED, UNTESTED):
        detail = "" if record.status == FINISHED else record.reason
        return Attempt(path, FINISHED, detail, started, record)
    if activity.running:
        return Attempt(path, RUNNING, activity.queued or "a process holds its run.lock", started, record)
    error = path / ERROR_LOG
    if error.is_file() and (activity.started is None or error.stat().st_mtime >= activity.started):
        return Attempt(path, FAILED, last_error(path) or "", started, record, log=error)
    # Non-finite metrics; or a run from before the lock (no run.lock) whose logs show an error.
    if record.status == FAILED and ("non-finite" in record.reason or activity.started is None):
        return Attempt(path, FAILED, record.reason, started, record)
    try:
        checkpoint = newest_checkpoint(path)
        step: int | None = checkpoint_step(checkpoint)
        detail = f"stopped without an error; newest checkpoint {checkpoint.name} at step {step}"
    except (RunFolderError, OSError, KeyError, RuntimeError):
        step, detail = None, "stopped without an error before its first checkpoint"
    requeues = sum(1 for r in record.config.get("resumes") or [] if isinstance(r, dict) and r.get("how") == "requeue")
    if requeues:
        detail += f" (preempted: SLURM requeued it {requeues} time{'s' if requeues > 1 else ''} before)"
    return Attempt(path, KILLED, detail, started, record, step=step)


@dataclass(frozen=True)
class LiveLaunch:
    """A launch of the study whose process is still running its jobs."""

    sweep_dir: Path
    started: float
    cells: tuple[Cell, ...]
    holder: str

    @property
    def text(self) -> str:
        return f"waiting in the live launch {self.sweep_dir} ({self.holder})"


def _launch_cells(study: Study, info: dict[str, Any]) -> list[Cell] | None:
    """The cells a launch's lock file says it runs, or None when the launch is not one of ``study``'s."""
    config_dir = info.get("config_dir")
    if info.get("config_name") != study.config_name or not config_dir or Path(config_dir) != study.config_dir:
        return None
    overrides = [str(o) for o in info.get("overrides") or []]
    plan = info.get("plan")
    try:
        launch = split_overrides(overrides, None if plan else info.get("params") or {})
        if any(k not in study.keys for k, _ in launch.swept) or identity_of(launch.fixed, study.keys) != \
                study.identity:
            return None
        if not plan:
            return launch.cells(study.keys, study.defaults)
        cells = []
        for job in read_plan(str(plan)):
            values = {key_of(o): o.get_value_element_as_str() for o in parse_overrides(job)}
            cells.append(tuple((k, values.get(k, study.defaults.get(k, ""))) for k in study.keys))
        return cells
    except (StudyError, HydraException):
        return None


#: Where Hydra's submitit launcher keeps one folder per SLURM job it submitted (named by the job's id).
SUBMITIT = ".submitit"


def launches(study: Study, roots: Sequence[Path]) -> tuple[list[Cell], list[LiveLaunch]]:
    """Every cell a launch of the study under ``roots`` set out to run (from each ``<sweep dir>/launch.lock``, held
    or not: the jobs a launch never started are cells too), and the launches that will still run jobs: their process
    holds the lock, or (the submitting process gone) SLURM still has one of the jobs they submitted queued or
    running."""
    records: list[tuple[Path, dict[str, Any], bool]] = []
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            if RUN_CONFIG in filenames:
                dirnames[:] = []  # a run folder holds no launch
                continue
            if LAUNCH_LOCK in filenames:
                here = Path(dirpath)
                info = lock_holder(here / LAUNCH_LOCK)
                held = info is not None
                records.append((here, info if held else (lock_record(here / LAUNCH_LOCK) or {}), held))
    jobs = {here: sorted(p.name for p in (here / SUBMITIT).iterdir() if p.is_dir())
            for here, _, held in records if not held and (here / SUBMITIT).is_dir()}
    states = squeue_states([j for ids in jobs.values() for j in ids]) if jobs else {}
    cells: list[Cell] = []
    live: list[LiveLaunch] = []
    for here, info, held in records:
        found = _launch_cells(study, info)
        if found is None:
            continue
        cells += found
        # submitit names a folder by its job's id, or by an array's id for all its tasks (<id>_<task> in squeue)
        queued = [k for j in jobs.get(here, []) for k, (state, _) in sorted(states.items())
                  if (k == j or k.startswith(f"{j}_")) and is_active(state)]
        if not held and not queued:
            continue
        started = info.get("started")
        started = float(started) if isinstance(started, (int, float)) else 0.0
        since = datetime.fromtimestamp(started).strftime("%Y-%m-%d %H:%M:%S") if started else "?"
        holder = (f"slurm job{'s' if len(queued) > 1 else ''} {', '.join(queued)} still queued or running"
                  if not held else f"pid {info.get('pid', '?')} on {info.get('host', '?')}")
        live.append(LiveLaunch(here.resolve(), started, tuple(found), f"{holder}, since {since}"))
    return cells, live


def _not_better(record: RunRecord) -> list[str]:
    out = []
    for dataset, values in record.metrics.items():
        ours, constant = values.get(METRIC), record.baseline.get(dataset, {}).get(METRIC)
        if ours is not None and constant is not None and math.isfinite(ours) and not ours < constant:
            out.append(dataset)
    return out


def study_status(study: Study, search: Sequence[str | os.PathLike] | None = None) -> StudyStatus:
    """Every cell's state from the run folders under ``search`` (default: the study's runs folder). Runs of the
    study whose cell the study does not list yet (a manual launch with more seeds) become cells of it."""
    roots = [Path(p) for p in search] if search else [study.runs_dir]
    attempts: dict[Cell, list[Attempt]] = {}
    others: list[Path] = []
    launched: list[tuple[float, tuple[str, ...]]] = []
    dirs: list[Path] = []
    for root in roots:
        if root.exists():
            dirs += scan_run_dirs([root])[0]
    for path in dict.fromkeys(dirs):
        files = read_job_files(path)
        if files is None:
            continue
        cell = run_cell(study, files)
        if cell is None:
            if files.config_name == study.config_name and files.config_dir == study.config_dir:
                others.append(path)
            continue
        attempt = read_attempt(path)
        attempts.setdefault(cell, []).append(attempt)
        launched.append((attempt.started, files.hydra))
    study.add_cells(sorted(attempts, key=lambda c: [v for _, v in c]))
    set_out, live = launches(study, roots)
    study.add_cells(set_out)
    cells = []
    for cell in study.cells:
        found = sorted(attempts.get(cell, []), key=lambda a: a.started)
        finished = [a for a in found if a.state == FINISHED]
        counted = finished[-1] if finished else (found[-1] if found else None)
        status = CellStatus(cell, counted.state if counted else MISSING, found, counted)
        if counted is not None and counted.state == FINISHED:
            status.not_better = _not_better(counted.record)
        if status.state in (FAILED, KILLED, MISSING):
            # A live launch that started after the cell's last run will run it (again).
            owner = [launch for launch in live if cell in launch.cells
                     and (counted is None or launch.started >= counted.started)]
            if owner:
                status.state, status.pending = PENDING, owner[-1].text
        cells.append(status)
    return StudyStatus(study, cells, others, max(launched)[1] if launched else ())


def studies_in(folder: Path) -> list[Study]:
    """The studies whose runs lie under ``folder`` (each run's ``.hydra/`` names its sweep config and launch)."""
    dirs, _ = scan_run_dirs([folder])
    found: dict[str, Study] = {}
    seen: set[tuple[Any, ...]] = set()
    for path in dirs:
        files = read_job_files(path)
        if files is None or files.config_dir is None or files.launch is None:
            continue
        key = (files.config_dir, files.config_name, files.launch)
        if key in seen:
            continue
        seen.add(key)
        try:
            study = study_from_config(files.config_dir, files.config_name, list(files.launch))
        except StudyError:
            continue
        if study.name in found:
            found[study.name].add_cells(study.cells)
        else:
            found[study.name] = study
    return list(found.values())


def row_flags(status: StudyStatus) -> list[str]:
    """The report rows (a variant's, a C's mean over its finished cells) not better than the constant predictor."""
    records = [c.run.record for c in status.cells if c.state == FINISHED and c.run is not None]
    if not records:
        return []
    return [f.text for f in sanity_flags(build_tables(records)) if f.run is None]


def describe(cell: CellStatus) -> str:
    """The detail column of a cell: what the counted run says, and the earlier runs kept."""
    if cell.pending:
        return cell.pending + ("; earlier runs: " + ", ".join(f"{a.state} {a.path}" for a in cell.attempts)
                               if cell.attempts else "")
    if cell.run is None:
        return "no run yet"
    parts = [cell.run.detail] if cell.run.detail else []
    if cell.run.log is not None:
        parts.append(f"log: {cell.run.log}")
    earlier = [a for a in cell.attempts if a is not cell.run]
    if earlier:
        parts.append("earlier runs: " + ", ".join(f"{a.state} {a.path}" for a in earlier))
    if cell.not_better:
        parts.append("NOT BETTER THAN THE CONSTANT PREDICTOR on " + ", ".join(cell.not_better))
    return "; ".join(parts)


def status_document(status: StudyStatus) -> dict[str, Any]:
    """``romni-study status --json``."""
    study = status.study
    return {
        "study": {"name": study.name, "config": str(study.config_dir / f"{study.config_name}.yaml"),
                  "fixed_overrides": list(study.identity), "keys": list(study.keys), "runs_dir": str(study.runs_dir),
                  "record": str(study.folder / "study.yaml")},
        "complete": status.complete,
        "totals": status.totals,
        "cells": [{"cell": c.values, "state": c.state, "run_dir": str(c.run.path) if c.run else None,
                   "detail": c.pending or (c.run.detail if c.run else ""),
                   "checkpoint_step": c.run.step if c.run else None,
                   "log": str(c.run.log) if c.run and c.run.log else None,
                   "not_better_than_constant": c.not_better,
                   "attempts": [{"run_dir": str(a.path), "state": a.state, "detail": a.detail} for a in c.attempts]}
                  for c in status.cells],
        "other_runs": [str(p) for p in status.others],
        "rows_not_better_than_constant": row_flags(status),
    }


def status_table(status: StudyStatus, columns: Iterable[str] | None = None) -> str:
    """The cells as an aligned text table, then the totals."""
    keys = list(columns or status.study.keys)
    header = [*keys, "state", "run folder", "detail"]
    rows = [[*(c.values.get(k, "") for k in keys), c.state.upper() if c.state != FINISHED else c.state,
             str(c.run.path) if c.run else "-", describe(c)] for c in status.cells]
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header) - 1)]
    lines = ["  ".join(str(v).ljust(w) for v, w in zip(r[:-1], widths)) + "  " + str(r[-1]) for r in [header, *rows]]
    totals = status.totals
    lines.append("")
    lines.append(f"study {status.study.title}: {len(status.cells)} cells, " +
                 ", ".join(f"{n} {s}" for s, n in totals.items() if n) +
                 (" - complete" if status.complete else " - not complete"))
    flags = row_flags(status)
    if flags:
        lines += ["NOT BETTER THAN THE CONSTANT PREDICTOR:", *(f"  {f}" for f in flags)]
    if status.others:
        lines.append(f"{len(status.others)} run(s) of {status.study.config_name} with other fixed overrides are not "
                     "part of this study (romni-study status <their folder> shows theirs)")
    return "\n".join(lines)
