"""The Hydra sweeper of ``hydra/sweeper=study``: launches the jobs of a plan file that ``romni-study`` wrote.

A study's cells need not form a Cartesian product (seeds added only to some variants, one killed job to resume), so
the plan lists each job's overrides; the sweeper adds the command line's fixed overrides to each job and hands the
batch to the configured launcher (basic, cpu_parallel, slurm), as Hydra's basic sweeper does with a product.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from hydra.plugins.sweeper import Sweeper
from hydra.types import HydraContext, TaskFunction
from omegaconf import DictConfig, OmegaConf


def read_plan(path: str | Path) -> list[list[str]]:
    """The jobs of a plan file: ``jobs: [[key=value, ...], ...]``.

    Raises:
        HydraException: the file is missing or not a plan.
    """
    file = Path(path)
    try:
        doc = yaml.safe_load(file.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise HydraException(f"hydra.sweeper.plan={path}: cannot read the plan ({err})") from err
    jobs = doc.get("jobs") if isinstance(doc, dict) else None
    if not isinstance(jobs, list) or not all(isinstance(j, list) for j in jobs):
        raise HydraException(f"hydra.sweeper.plan={path}: expected `jobs:` as a list of override lists")
    return [[str(o) for o in job] for job in jobs]


class StudySweeper(Sweeper):
    """Runs the jobs of ``plan``; ``params`` (the sweep file's ``hydra.sweeper.params``) is accepted and unused: the
    plan already holds the cells ``romni-study`` chose from it."""

    def __init__(self, plan: str | None = None, params: dict[str, Any] | None = None,
                 max_batch_size: int | None = None) -> None:
        super().__init__()
        self.plan = plan
        self.params = params or {}
        self.max_batch_size = max_batch_size
        self.config: DictConfig | None = None
        self.launcher: Any = None
        self.hydra_context: HydraContext | None = None

    def setup(self, *, hydra_context: HydraContext, task_function: TaskFunction, config: DictConfig) -> None:
        from hydra.core.plugins import Plugins

        self.hydra_context, self.config = hydra_context, config
        self.launcher = Plugins.instance().instantiate_launcher(hydra_context=hydra_context,
                                                                task_function=task_function, config=config)

    def sweep(self, arguments: list[str]) -> Any:
        assert self.config is not None and self.launcher is not None and self.hydra_context is not None
        if not self.plan:
            raise HydraException("hydra/sweeper=study runs the plan romni-study writes (hydra.sweeper.plan=<file>); "
                                 "launch it with romni-study resume / extend")
        parser = OverridesParser.create(config_loader=self.hydra_context.config_loader)
        fixed = []
        for override in parser.parse_overrides(arguments):
            if override.is_sweep_override():
                raise HydraException(f"{override.input_line}: a study's launch takes fixed overrides only (its "
                                     "cells are in the plan); add values with romni-study extend")
            fixed.append(f"{override.get_key_element()}={override.get_value_element_as_str()}")
        jobs = read_plan(self.plan)
        batch = [[*job, *(o for o in fixed if o.split("=", 1)[0] not in {j.split("=", 1)[0] for j in job})]
                 for job in jobs]
        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")
        size = self.max_batch_size or len(batch) or 1
        returns = []
        for start in range(0, len(batch), size):
            results = self.launcher.launch(batch[start:start + size], initial_job_idx=start)
            returns.append(results)
        # As Hydra's basic sweeper: every job of the batch ran; a failed one fails the command afterwards.
        for results in returns:
            for result in results:
                _ = result.return_value
        return returns
