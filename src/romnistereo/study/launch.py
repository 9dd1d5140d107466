"""Launch what a study still needs, through ``romni-train -m`` with the study's sweep config and launcher.

``resume``: killed runs with a checkpoint continue in their own folders (``resume=<folder>``, their own config);
failed runs, killed runs without a checkpoint and missing cells start again in new folders (the old folder is kept
and named); finished and running cells are left alone. ``extend``: new values of a swept key (more seeds, more
variants, another C) or single cells are added to the study's record and launched. Either way the jobs go to
Hydra's multirun as a plan file (``hydra/sweeper=study``), so the configured launcher (basic, cpu_parallel,
submitit, slurm) runs them as it runs any sweep.
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml

from romnistereo.atomic import write_text
from romnistereo.report.collect import FAILED
from romnistereo.study.spec import (
    Cell,
    Study,
    StudyError,
    compose_sweep,
    config_value,
    key_of,
    override_values,
    parse_overrides,
)
from romnistereo.study.status import KILLED, MISSING, StudyStatus


@dataclass
class Plan:
    """The jobs of one launch: each job's overrides, and what each one does to which cell."""

    jobs: list[list[str]] = field(default_factory=list)
    #: (cell, run folder) continued in its own folder.
    resumed: list[tuple[Cell, Path]] = field(default_factory=list)
    #: (cell, why, the folder kept or None) started in a new folder.
    started: list[tuple[Cell, str, Path | None]] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"resume {_cell_text(c)} in its own folder {p}" for c, p in self.resumed]
        out += [f"start {_cell_text(c)} in a new folder ({why}" + (f"; {kept} is kept)" if kept else ")")
                for c, why, kept in self.started]
        return out


def _cell_text(cell: Cell) -> str:
    return " ".join(f"{k}={v}" for k, v in cell)


def resume_plan(status: StudyStatus, only: Sequence[Cell] | None = None) -> Plan:
    """The jobs that finish the study (or only the cells ``only``): see the module docstring."""
    plan = Plan()
    wanted = set(only) if only is not None else None
    for cell in status.cells:
        if wanted is not None and cell.cell not in wanted:
            continue
        base = status.study.cell_overrides(cell.cell)
        if cell.resumable:
            assert cell.run is not None
            plan.jobs.append([*base, f"resume={cell.run.path}"])
            plan.resumed.append((cell.cell, cell.run.path))
        elif cell.state in (FAILED, KILLED, MISSING):
            why = {FAILED: "its run failed", KILLED: "its run stopped before its first checkpoint",
                   MISSING: "no run yet"}[cell.state]
            plan.jobs.append(base)
            plan.started.append((cell.cell, why, cell.run.path if cell.run else None))
    return plan


def new_cells_plan(study: Study, cells: Sequence[Cell]) -> Plan:
    """The jobs of cells just added to ``study`` (:meth:`Study.add_cells` after :func:`study_status`: none has a
    run yet), each in a new folder."""
    plan = Plan()
    for cell in cells:
        plan.jobs.append(study.cell_overrides(cell))
        plan.started.append((cell, "no run yet", None))
    return plan


def extension_cells(study: Study, overrides: Sequence[str]) -> list[Cell]:
    """The cells that ``key=v1,v2`` overrides add: each given value with every combination of the other keys'
    values the study has (``seed=3,4``: seeds 3 and 4 of every variant). A key not swept yet becomes a swept key
    whose value so far is the config's (``model.base_channel=8`` adds C = 8 beside the C the config sets).

    Raises:
        StudyError: an override that is not ``key=values`` of a task key.
    """
    added: dict[str, tuple[str, ...]] = {}
    for override in parse_overrides(overrides):
        if override.is_hydra_override() or override.get_key_element() != key_of(override):
            raise StudyError(f"--add {override.input_line}: extend adds values of task keys (seed=3,4, "
                             "variant=full, model.base_channel=8), not Hydra settings or +/~ keys")
        added[key_of(override)] = override_values(override)
    if not added:
        raise StudyError("extend needs values to add, e.g. --add seed=3,4 (or --until-resolved)")
    new_keys = [k for k in added if k not in study.keys]
    if new_keys:
        cfg = compose_sweep(study.config_dir, study.config_name, list(study.fixed))
        for key in new_keys:
            study.add_key(key, config_value(cfg, key))
    others = [k for k in study.keys if k not in added]
    combos = list(dict.fromkeys(tuple((k, dict(c)[k]) for k in others) for c in study.cells))
    cells = []
    for combo in combos:
        for values in itertools.product(*added.values()):
            given = dict(zip(added, values))
            cells.append(tuple((k, given[k] if k in given else dict(combo)[k]) for k in study.keys))
    return cells


def romni_train() -> list[str]:
    """The ``romni-train`` of this interpreter's environment (else the one on PATH, else the module)."""
    script = Path(sys.executable).with_name("romni-train")
    found = str(script) if script.is_file() else shutil.which("romni-train")
    return [found] if found else [sys.executable, "-m", "romnistereo.apps.train"]


def launch_command(study: Study, plan_file: Path, hydra: Sequence[str]) -> list[str]:
    return [*romni_train(), "-m", "--config-dir", str(study.config_dir), "--config-name", study.config_name,
            *study.fixed, *hydra, "hydra/sweeper=study", f"hydra.sweeper.plan={plan_file}"]


def launch(study: Study, plan: Plan, how: str, hydra: Sequence[str], dry_run: bool = False,
           extra: dict[str, Any] | None = None) -> int:
    """Write the plan, record the launch in the study's record and run it; the command's exit status (0 for a
    dry run or an empty plan)."""
    if not plan.jobs:
        return 0
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S-%f")
    plan_file = study.folder / "plans" / f"{stamp}_{how}.yaml"
    command = launch_command(study, plan_file, hydra)
    if dry_run:
        print("dry run, nothing launched; the command would be:\n  " + " ".join(command))
        return 0
    plan_file.parent.mkdir(parents=True, exist_ok=True)
    write_text(plan_file, yaml.safe_dump({"study": str(study.folder), "how": how, "jobs": plan.jobs},
                                         sort_keys=False))
    study.launches.append({"time": stamp, "how": how, "plan": str(plan_file), "jobs": len(plan.jobs),
                           "resumed": [str(p) for _, p in plan.resumed],
                           "started_again": [str(k) for _, _, k in plan.started if k is not None],
                           **(extra or {})})
    study.save()
    print(f"launching {len(plan.jobs)} job(s): " + " ".join(command), flush=True)
    return subprocess.run(command, check=False).returncode
