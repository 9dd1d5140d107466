"""What a study is: a sweep config, its fixed overrides, and the cells (one run each) of every launch of it.

A study is identified by the sweep config (its folder and name) and the overrides that apply to every job
(``profile=synthetic``); the swept keys (``variant``, ``seed``, ``model.base_channel``, ...) name its cells. Every
launch adds the Cartesian product of its swept values; ``romni-study extend`` adds values or single cells, kept in
the study's record ``<runs_dir>/studies/<study>/study.yaml``. A run belongs to the study when its saved Hydra files
(``.hydra/hydra.yaml``, ``.hydra/overrides.yaml``) name the same config and the same fixed overrides; its cell is
read from its own overrides (a key it does not override has the config's value).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from romnistereo.apps.common import CONF_PACKAGE, register_resolvers
from romnistereo.atomic import write_text

STUDIES = "studies"
RECORD = "study.yaml"
#: Overrides of a run that are not part of what it trains (they never separate two studies).
_NOT_IDENTITY = frozenset({"resume", "overwrite"})

Cell = tuple[tuple[str, str], ...]
#: Hydra overrides of a launch that a later launch of the study does not repeat: the mode and the sweeper are the
#: study's own, and a fixed sweep folder would put the new jobs into the numbered folders of the old ones.
NOT_RELAUNCHED = ("hydra.mode", "hydra.sweeper", "hydra/sweeper", "hydra.sweep.", "hydra.run.")


class StudyError(ValueError):
    """A study that cannot be read or launched as asked; the message names the file or argument."""


def parse_overrides(overrides: Sequence[str]) -> list[Override]:
    """Hydra's parse of command-line overrides.

    Raises:
        StudyError: one does not parse.
    """
    try:
        return OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as err:
        raise StudyError(f"cannot parse the overrides {' '.join(overrides)}: {err}") from err


def key_of(override: Override) -> str:
    """The config key or group an override sets, without ``+``/``~``/``++``."""
    return str(override.key_or_group)


def override_values(override: Override) -> tuple[str, ...]:
    """The values an override sets: each of a sweep's (``seed=0,1,2``), or its one value."""
    if override.is_sweep_override():
        return tuple(override.sweep_string_iterator())
    return (override.get_value_element_as_str(),)


def normalized(override: Override) -> str:
    """The override as Hydra writes it into a job's ``overrides.yaml`` (``data.augment=False``)."""
    return f"{override.get_key_element()}={override.get_value_element_as_str()}"


@dataclass(frozen=True)
class Launch:
    """Overrides of one launch of a sweep: the fixed ones, the swept ones (key -> values) and Hydra's own."""

    fixed: tuple[str, ...]
    swept: tuple[tuple[str, tuple[str, ...]], ...]
    hydra: tuple[str, ...]

    def cells(self, keys: Sequence[str], defaults: Mapping[str, str]) -> list[Cell]:
        """The Cartesian product of the swept values, each cell over ``keys`` (others at their default)."""
        swept = dict(self.swept)
        axes = [swept.get(k, (defaults.get(k, ""),)) for k in keys]
        return [tuple(zip(keys, values)) for values in itertools.product(*axes)]


def split_overrides(overrides: Sequence[str], params: Mapping[str, Any] | None = None) -> Launch:
    """A launch's overrides split into fixed, swept and Hydra's; ``params`` (a sweep file's
    ``hydra.sweeper.params``) come first and a swept key on the command line replaces its list."""
    fixed: list[str] = []
    hydra: list[str] = []
    swept: dict[str, tuple[str, ...]] = {}
    for key, value in (params or {}).items():
        (override,) = parse_overrides([f"{key}={value}"])
        swept[key_of(override)] = override_values(override)
    for override in parse_overrides(overrides):
        key = key_of(override)
        if override.is_hydra_override():
            if not key.startswith(NOT_RELAUNCHED):
                hydra.append(override.input_line or normalized(override))
        elif override.is_sweep_override() or key in swept:
            swept[key] = override_values(override)
        else:
            fixed.append(override.input_line or normalized(override))
    return Launch(tuple(fixed), tuple(swept.items()), tuple(hydra))


def identity_of(fixed: Iterable[str], swept_keys: Iterable[str]) -> tuple[str, ...]:
    """The fixed overrides that define the study (normalised, sorted; swept and resume keys left out)."""
    leave = set(swept_keys) | _NOT_IDENTITY
    return tuple(sorted(normalized(o) for o in parse_overrides(list(fixed)) if key_of(o) not in leave))


def compose_sweep(config_dir: Path, config_name: str, overrides: Sequence[str]) -> DictConfig:
    """The sweep config as ``romni-train -m --config-dir DIR --config-name NAME OVERRIDES`` composes it (with
    Hydra's own config), for its ``hydra.sweeper.params``, ``paths.runs_dir`` and swept keys' values.

    Raises:
        StudyError: the config or an override does not compose.
    """
    register_resolvers()
    try:
        with initialize_config_dir(str(config_dir), version_base="1.3"):
            return compose(config_name, overrides=[*overrides, f"hydra.searchpath=[pkg://{CONF_PACKAGE}]"],
                           return_hydra_config=True)
    except (HydraException, OmegaConfBaseException, ValueError) as err:
        raise StudyError(f"{config_dir / config_name}.yaml with {' '.join(overrides) or 'no overrides'} does not "
                         f"compose: {' '.join(str(err).split())}") from err


def config_value(cfg: DictConfig, key: str) -> str:
    """The value of ``key`` in a composed config as a job override would write it (empty for a missing key)."""
    try:
        value = OmegaConf.select(cfg, key, throw_on_missing=False)
    except OmegaConfBaseException:
        return ""
    if isinstance(value, DictConfig):
        return ""
    return str(OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value)


@dataclass
class Study:
    """A study: the sweep config, its identity, the cells of its launches and extensions, and where its runs go."""

    config_dir: Path
    config_name: str
    #: The fixed overrides as the user gave them (for launching) and their normalised identity.
    fixed: tuple[str, ...]
    identity: tuple[str, ...]
    #: Hydra overrides of its launches (``hydra/launcher=slurm``, ``hydra.launcher.partition=gpu``).
    hydra: tuple[str, ...]
    #: Swept keys in order and each one's value when a launch does not sweep it.
    keys: tuple[str, ...]
    defaults: dict[str, str]
    cells: list[Cell]
    runs_dir: Path
    #: What the record adds: launches made by romni-study (for the report of what ran when).
    launches: list[dict[str, Any]] = field(default_factory=list)
    #: The plan of ``extend --until-resolved`` (looks planned, made, what each resolved), once there is one.
    until_resolved: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        """``<config name>`` plus a short hash of the config folder and the fixed overrides."""
        digest = hashlib.sha1(json.dumps([str(self.config_dir), list(self.identity)]).encode()).hexdigest()[:8]
        return f"{self.config_name}-{digest}"

    @property
    def title(self) -> str:
        return f"{self.config_name} ({' '.join(self.identity) or 'no fixed overrides'})"

    @property
    def folder(self) -> Path:
        """``<runs_dir>/studies/<name>``: the record and the plans of its launches."""
        return self.runs_dir / STUDIES / self.name

    def cell_overrides(self, cell: Cell) -> list[str]:
        return [f"{k}={v}" for k, v in cell]

    def add_cells(self, cells: Iterable[Cell]) -> list[Cell]:
        """Add cells not yet in the study (each once); return the new ones."""
        existing = set(self.cells)
        new = [c for c in dict.fromkeys(cells) if c not in existing]
        self.cells.extend(new)
        return new

    def add_key(self, key: str, default: str) -> None:
        """A key swept from now on: every cell so far has the value the config gives it."""
        if key in self.keys:
            return
        self.keys = (*self.keys, key)
        self.defaults[key] = default
        self.cells = [(*c, (key, default)) for c in self.cells]

    # -- the record ---------------------------------------------------------------------------------------------

    def save(self) -> Path:
        """Write the study's record (config, identity, cells, launches) to ``<folder>/study.yaml``."""
        doc = {"config_dir": str(self.config_dir), "config_name": self.config_name, "fixed": list(self.fixed),
               "identity": list(self.identity), "hydra": list(self.hydra), "keys": list(self.keys),
               "defaults": self.defaults, "cells": [dict(c) for c in self.cells], "launches": self.launches,
               "until_resolved": self.until_resolved}
        path = self.folder / RECORD
        path.parent.mkdir(parents=True, exist_ok=True)
        write_text(path, yaml.safe_dump(doc, sort_keys=False))
        return path

    def merge_record(self) -> None:
        """Take in the cells, keys and launches of the saved record (a study extended before)."""
        path = self.folder / RECORD
        if not path.is_file():
            return
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as err:
            raise StudyError(f"{path}: the study's record cannot be read ({err}); move it away to start the "
                             "record again from the runs") from err
        for key in doc.get("keys") or []:
            self.add_key(str(key), str((doc.get("defaults") or {}).get(key, "")))
        cells = []
        for entry in doc.get("cells") or []:
            values = {str(k): str(v) for k, v in dict(entry).items()}
            cells.append(tuple((k, values.get(k, self.defaults.get(k, ""))) for k in self.keys))
        self.add_cells(cells)
        self.launches = list(doc.get("launches") or [])
        self.until_resolved = doc.get("until_resolved") or None
        if not self.hydra and doc.get("hydra"):
            self.hydra = tuple(doc["hydra"])


def runs_dir_of(cfg: DictConfig) -> Path:
    return Path(str(OmegaConf.select(cfg, "paths.runs_dir"))).expanduser()


def study_from_config(config_dir: str | os.PathLike, config_name: str, overrides: Sequence[str]) -> Study:
    """The study of ``romni-train -m --config-dir DIR --config-name NAME OVERRIDES``: the file's swept product,
    with the record's extensions (the runs found under its runs folder add theirs in
    :func:`romnistereo.study.status.study_status`)."""
    folder = Path(config_dir).expanduser().resolve()
    if not (folder / f"{config_name}.yaml").is_file():
        raise StudyError(f"{folder / config_name}.yaml: no such sweep config")
    pre = split_overrides(overrides)
    cfg = compose_sweep(folder, config_name, [*pre.fixed, *pre.hydra])
    params = OmegaConf.to_container(cfg.hydra.sweeper.get("params") or {}, resolve=False)
    launch = split_overrides(overrides, params if isinstance(params, dict) else {})
    keys = tuple(k for k, _ in launch.swept)
    if not keys:
        raise StudyError(f"{folder / config_name}.yaml sweeps nothing (no hydra.sweeper.params, no swept override): "
                         "a study needs swept keys such as variant and seed")
    defaults = {k: config_value(cfg, k) for k in keys}
    study = Study(config_dir=folder, config_name=config_name, fixed=launch.fixed,
                  identity=identity_of(launch.fixed, keys), hydra=launch.hydra, keys=keys, defaults=defaults,
                  cells=launch.cells(keys, defaults), runs_dir=runs_dir_of(cfg))
    study.merge_record()
    return study


def parse_target(target: str, overrides: Sequence[str]) -> tuple[Path, str, list[str]]:
    """(config folder, config name, overrides) of a command's target: a sweep file ``sweeps/ablation.yaml``."""
    path = Path(target).expanduser()
    if path.suffix in (".yaml", ".yml"):
        return path.parent, path.stem, list(overrides)
    raise StudyError(f"{target}: expected a sweep config file (sweeps/ablation.yaml) or a runs folder")


@dataclass(frozen=True)
class JobFiles:
    """What Hydra saved in a job folder about how the job was launched."""

    config_dir: Path | None
    config_name: str
    #: The job's own overrides (its cell's values included).
    overrides: tuple[str, ...]
    #: The launch's overrides as typed (``seed=0,1,2`` included) from the sweep's ``multirun.yaml``, else the job's;
    #: None for a romni-study launch (the cells it ran are in the study's record).
    launch: tuple[str, ...] | None
    #: Hydra overrides of the launch (``hydra/launcher=slurm``), without the mode and the sweeper.
    hydra: tuple[str, ...] = ()


def read_job_files(run_dir: Path) -> JobFiles | None:
    """The first ``.hydra/`` of a run folder (later resumes add sub-folders), or None without one."""
    hydra_file, overrides_file = run_dir / ".hydra" / "hydra.yaml", run_dir / ".hydra" / "overrides.yaml"
    try:
        doc = (yaml.safe_load(hydra_file.read_text()) or {}).get("hydra") or {}
        overrides = [str(o) for o in yaml.safe_load(overrides_file.read_text()) or []]
    except (OSError, yaml.YAMLError, AttributeError):
        return None
    sources = (doc.get("runtime") or {}).get("config_sources") or []
    given = [s.get("path") for s in sources if s.get("provider") == "command-line" and s.get("schema") == "file"]
    launch: list[str] | None = overrides
    multirun = run_dir.parent / "multirun.yaml"
    if multirun.is_file():
        try:
            typed = (yaml.safe_load(multirun.read_text()) or {}).get("hydra") or {}
            launch = [str(o) for o in (typed.get("overrides") or {}).get("task") or []]
            if "Study" in str((typed.get("sweeper") or {}).get("_target_", "")):
                launch = None  # a romni-study launch: its cells are in the study's record
        except (OSError, yaml.YAMLError, AttributeError):
            pass
    hydra = [str(o) for o in (doc.get("overrides") or {}).get("hydra") or []]
    return JobFiles(config_dir=Path(given[0]).resolve() if given else None,
                    config_name=str((doc.get("job") or {}).get("config_name") or ""),
                    overrides=tuple(overrides), launch=None if launch is None else tuple(launch),
                    hydra=tuple(o for o in hydra if not o.startswith(NOT_RELAUNCHED)))


def run_cell(study: Study, files: JobFiles) -> Cell | None:
    """The run's cell in ``study``, or None when the run belongs to another study (another config, or fixed
    overrides that differ: a value of a key the study does not sweep separates two studies)."""
    if files.config_name != study.config_name or files.config_dir != study.config_dir:
        return None
    parsed = [o for o in parse_overrides(list(files.overrides)) if not o.is_hydra_override()]
    fixed = [normalized(o) for o in parsed if key_of(o) not in set(study.keys) | _NOT_IDENTITY]
    if tuple(sorted(fixed)) != study.identity:
        return None
    values = {key_of(o): o.get_value_element_as_str() for o in parsed}
    return tuple((k, values.get(k, study.defaults.get(k, ""))) for k in study.keys)
