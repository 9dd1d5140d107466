"""Runs of one recipe together: the report's means, differences, verdicts and Kendall's tau never mix recipes.

A run's recipe is read from its saved config.yaml in two parts. The keys of :data:`RECIPE_KEYS` (data source and
profile, precision, iterations, world size = ``trainer.devices * trainer.num_nodes``, gradient accumulation, batch
size, ...) must agree between every run of a group. The keys of :data:`STAGE_RECIPE_KEYS` (training sets, schedule,
optimiser) are set per stage, so they must agree between the runs of one slot of a group: a table and a stage
(``ablation:pretrain``, ``main:pretrain``, ``main:finetune``; the ablation slot adds ``model.base_channel``).
Runs that agree on the first part are a group when each slot holds runs of one stage recipe; a slot with several
stage recipes gives one group per stage recipe (the largest first, the other slots with the first group).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from romnistereo.report.collect import DUPLICATE, METRICS_FILE, RunRecord
from romnistereo.report.tables import ABLATION, table_of

#: Keys every run of a group shares (``world_size`` is derived: trainer.devices x trainer.num_nodes).
RECIPE_KEYS = ("data._target_", "profile.name", "data.equirect_size", "data.num_invdepth", "data.batch_size",
               "precision", "trainer.precision", "model.iters", "module.train_iters", "module.eval_iters",
               "model.encoder_centred_init", "world_size", "trainer.accumulate_grad_batches",
               "trainer.sync_batchnorm")
#: Keys the runs of one table and stage share (pretraining and fine-tuning differ on them by design).
STAGE_RECIPE_KEYS = ("data.train_sets", "trainer.max_epochs", "trainer.max_steps", "trainer.max_time",
                     "module.schedule_steps", "module.lr", "module.weight_decay", "module.eps", "module.pct_start",
                     "module.loss_gamma", "data.shared_grids")
#: ... and, in the ablation table's slot, the one C all its rows are trained at.
ABLATION_SLOT_KEYS = ("model.base_channel",)
ABSENT = "<absent>"


def _select(config: Mapping[str, Any], dotted: str) -> Any:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return ABSENT
        node = node[part]
    return node


def world_size(config: Mapping[str, Any]) -> Any:
    """``trainer.devices * trainer.num_nodes`` (devices as a count, a list of ids, or a numeric string); the raw
    setting where it is not a count (``auto``, -1: decided by the machine)."""
    trainer = config.get("trainer") or {}
    devices = trainer.get("devices", 1)
    nodes = trainer.get("num_nodes", 1) or 1
    if isinstance(devices, (list, tuple)):
        count: Any = len(devices)
    elif isinstance(devices, str) and devices.strip().isdigit():
        count = int(devices)
    elif isinstance(devices, int) and not isinstance(devices, bool) and devices > 0:
        count = devices
    else:
        return f"devices={devices} x num_nodes={nodes}"
    return count * int(nodes) if isinstance(nodes, int) else f"{count} x num_nodes={nodes}"


def _values(config: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    return {k: world_size(config) if k == "world_size" else _select(config, k) for k in keys}


def recipe_key(run: RunRecord) -> dict[str, Any]:
    """The stage-independent part of a run's recipe (:data:`RECIPE_KEYS` -> value, ``<absent>`` if unset)."""
    return _values(run.config, RECIPE_KEYS)


def slot_of(run: RunRecord) -> str:
    """``<table>:<stage>`` (``other:<stage>`` for a run of no table): the runs one stage recipe applies to."""
    return f"{table_of(run) or 'other'}:{run.stage}"


def stage_key(run: RunRecord) -> dict[str, Any]:
    """The stage part of a run's recipe (:data:`STAGE_RECIPE_KEYS`, plus C in the ablation's slot)."""
    keys = [*STAGE_RECIPE_KEYS, *(ABLATION_SLOT_KEYS if table_of(run) == ABLATION else ())]
    return _values(run.config, keys)


def _text(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str)


@dataclass
class RecipeGroup:
    """Runs of one recipe: its shared keys, each slot's stage keys, the runs (in folder order) and a short label
    naming what sets it apart from the other groups."""

    index: int
    recipe: dict[str, Any]
    stages: dict[str, dict[str, Any]]
    runs: list[RunRecord] = field(default_factory=list)
    label: str = "all runs"

    def document(self) -> dict[str, Any]:
        """The group's recipe for ``report.json``."""
        return {"index": self.index, "label": self.label, "recipe": self.recipe, "stages": self.stages,
                "runs": [str(r.path) for r in self.runs]}


def group_runs(runs: Sequence[RunRecord]) -> list[RecipeGroup]:
    """The runs split by recipe (see the module's docstring); largest group first; one group for one recipe."""
    buckets: dict[str, list[RunRecord]] = {}
    for run in runs:
        buckets.setdefault(_text(recipe_key(run)), []).append(run)
    found: list[tuple[dict[str, Any], dict[str, dict[str, Any]], list[RunRecord]]] = []
    for members in buckets.values():
        cohorts: dict[tuple[str, str], list[RunRecord]] = {}
        for run in members:
            cohorts.setdefault((slot_of(run), _text(stage_key(run))), []).append(run)
        bucket_groups: list[tuple[dict[str, Any], dict[str, dict[str, Any]], list[RunRecord]]] = []
        for (slot, _), cohort in sorted(cohorts.items(), key=lambda item: -len(item[1])):
            home = next((g for g in bucket_groups if slot not in g[1]), None)
            if home is None:
                home = (recipe_key(cohort[0]), {}, [])
                bucket_groups.append(home)
            home[1][slot] = stage_key(cohort[0])
            home[2].extend(cohort)
        found += bucket_groups
    found.sort(key=lambda g: -len(g[2]))
    order = {id(r): i for i, r in enumerate(runs)}
    groups = [RecipeGroup(i + 1, recipe, dict(sorted(stages.items())), sorted(members, key=lambda r: order[id(r)]))
              for i, (recipe, stages, members) in enumerate(found)]
    _label(groups)
    return groups


def one_run_per_cell(runs: Sequence[RunRecord]) -> list[str]:
    """Count each cell once: of several finished runs with the same variant, C, stage, seed and recipe (a cell
    launched twice, a study resumed by hand), the newest (by its ``metrics.json``) stays finished and the others
    become ``duplicate``, naming it. Returns one warning per duplicate."""
    cells: dict[str, list[RunRecord]] = {}
    for run in runs:
        if run.finished:
            key = _text([recipe_key(run), slot_of(run), stage_key(run), run.variant, run.base_channel, run.seed])
            cells.setdefault(key, []).append(run)
    warnings = []
    for members in cells.values():
        if len(members) < 2:
            continue
        members.sort(key=lambda r: _finished_at(r))
        kept = members[-1]
        for run in members[:-1]:
            run.status, run.reason = DUPLICATE, f"the same cell has a newer finished run, {kept.path}, which counts"
            warnings.append(f"{run.label}: two finished runs of one cell; {kept.path} counts, {run.path} does not")
    return warnings


def _finished_at(run: RunRecord) -> float:
    try:
        return (run.path / METRICS_FILE).stat().st_mtime
    except OSError:
        return 0.0


def _label(groups: Sequence[RecipeGroup]) -> None:
    """Name each group by the recipe keys on which the groups differ."""
    if len(groups) < 2:
        return
    shared = [k for k in groups[0].recipe if len({_text(g.recipe.get(k)) for g in groups}) > 1]
    slots = sorted({s for g in groups for s in g.stages})
    for group in groups:
        parts = [f"{k}={_plain(group.recipe[k])}" for k in shared]
        for slot in slots:
            keys = sorted({k for g in groups for k in g.stages.get(slot, {})})
            differing = [k for k in keys if len({_text(g.stages.get(slot, {}).get(k)) for g in groups
                                                 if slot in g.stages}) > 1]
            if slot in group.stages:
                parts += [f"{slot} {k}={_plain(group.stages[slot].get(k))}" for k in differing]
        group.label = ", ".join(parts) or "the same recipe keys, other slots"


def _plain(value: Any) -> str:
    return value if isinstance(value, str) else _text(value)


def mixed_recipe_warning(groups: Sequence[RecipeGroup]) -> str | None:
    """The warning for a folder whose runs follow more than one recipe, or None."""
    if len(groups) < 2:
        return None
    return (f"the runs follow {len(groups)} different recipes: each is reported as its own group (means, "
            "differences, verdicts and Kendall's tau never mix groups): "
            + "; ".join(f"group {g.index} ({len(g.runs)} runs): {g.label}" for g in groups))
