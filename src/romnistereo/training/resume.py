"""Resuming a run as the run it is: its own configuration, the few settings a resume may change, and the record.

``romni-train resume=<run>`` composes the run's own command again: the config name and folder it was composed
from and its overrides (Hydra's ``<run>/.hydra/hydra.yaml`` and ``overrides.yaml``), then what the resume adds.
A resumed run's resolved configuration must equal the run's ``config.yaml`` except for :data:`RESUME_MAY_CHANGE`,
the settings that cannot change what is trained; every resume appends an entry to the ``resumes`` list of the
run's ``config.yaml``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import yaml

from romnistereo.atomic import atomic_write

from romnistereo.training.lineage import RUN_CONFIG, RunFolderError

#: Keys (a key or a whole group, dotted) a resume may set to other values than the run had: where and how it logs,
#: how it loads, how often it saves, its wall-clock limit, whether it tests at the end, its SLURM handling and
#: Hydra's own settings. ``paths`` follow the environment (``ROMNI_*_DIR``): where the data, caches and runs lie.
RESUME_MAY_CHANGE: tuple[str, ...] = (
    "resume", "overwrite", "logger", "paths", "data.num_workers", "trainer.max_time", "trainer.enable_progress_bar",
    "trainer.enable_model_summary", "trainer.log_every_n_steps", "checkpoint_every_n_steps", "test", "objective",
    "cluster", "tags", "group", "callbacks.progress_bar", "hydra",
)

#: What ``romni-train`` records in ``config.yaml`` beside the resolved config, not compared on a resume: the code,
#: recipe, lineage and resumes, and the variant, which is read off the model (whose settings are compared).
RECORD_KEYS: tuple[str, ...] = ("code", "recipe", "lineage", "resumes", "variant", "variant_detail")

_ARGS_WITH_VALUE = ("--config-name", "-cn", "--config-dir", "-cd", "--config-path", "-cp")


def _may_change(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in RESUME_MAY_CHANGE)


def _override_key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def _hydra_file(run_dir: Path, name: str) -> Path:
    path = run_dir / ".hydra" / name
    if not path.is_file():
        raise RunFolderError(f"{path}: missing; resume= composes a run's own command from its .hydra/ files "
                             "(written by romni-train). Start a new run from its weights with init_from= instead")
    return path


def resume_arguments(args: Sequence[str], run_dir: Path) -> list[str]:
    """The command line that resumes ``run_dir``: the run's own config name, config folders and overrides, then
    ``args`` (the user's, with ``resume=``); a key given in both takes the user's value.

    Command lines of a multirun (``-m``) are returned unchanged: each job checks its own configuration.
    """
    if "-m" in args or "--multirun" in args:
        return list(args)
    hydra_cfg = yaml.safe_load(_hydra_file(run_dir, "hydra.yaml").read_text()) or {}
    original = [str(o) for o in yaml.safe_load(_hydra_file(run_dir, "overrides.yaml").read_text()) or []]
    hydra = hydra_cfg.get("hydra", {})
    flags, overrides = _split_args(args)
    given = {_override_key(o) for o in overrides}
    prefix: list[str] = []
    if not {"--config-name", "-cn"} & set(flags):
        prefix += ["--config-name", str(hydra.get("job", {}).get("config_name") or "train")]
    if not {"--config-dir", "-cd"} & set(flags):
        for source in hydra.get("runtime", {}).get("config_sources", []) or []:
            if source.get("provider") == "command-line" and source.get("schema") == "file":
                prefix += ["--config-dir", str(source["path"])]
    kept = [o for o in original if _override_key(o) not in given and _override_key(o) != "resume"]
    return [*prefix, *flags, *kept, *overrides]


def _split_args(args: Sequence[str]) -> tuple[list[str], list[str]]:
    """(flags with their values, overrides) of a Hydra command line."""
    flags: list[str] = []
    overrides: list[str] = []
    it = iter(args)
    for arg in it:
        if arg in _ARGS_WITH_VALUE:
            flags += [arg, next(it, "")]
        elif arg.startswith("-"):
            flags.append(arg)
        else:
            overrides.append(arg)
    return flags, overrides


def flatten(doc: Any, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; lists stay values."""
    if not isinstance(doc, Mapping):
        return {prefix: doc}
    out: dict[str, Any] = {}
    for key, value in doc.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        out.update(flatten(value, name) if isinstance(value, Mapping) and value else {name: value})
    return out


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{key: (saved value, current value)}`` for every key whose value differs (absent: ``None``), without the
    record keys (:data:`RECORD_KEYS`)."""
    a = flatten({k: v for k, v in saved.items() if k not in RECORD_KEYS})
    b = flatten({k: v for k, v in current.items() if k not in RECORD_KEYS})
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def check_resume_config(run_dir: Path, current: Mapping[str, Any], how: str = "resume") -> dict[str, tuple[Any, Any]]:
    """The differences between ``run_dir``'s ``config.yaml`` and the resumed configuration ``current`` that a resume
    may make (:data:`RESUME_MAY_CHANGE`); ``how`` names the resume in the message (``resume`` or ``requeue``).

    Raises:
        RunFolderError: the run has no config.yaml, or ``current`` differs in a key a resume may not change (the
            message names each key with both values).
    """
    path = run_dir / RUN_CONFIG
    if not path.is_file():
        raise RunFolderError(f"{path}: missing; a run resumes with its own configuration. Start a new run from "
                             "its weights with init_from= instead")
    saved = yaml.safe_load(path.read_text()) or {}
    differences = config_differences(saved, current)
    refused = {k: v for k, v in differences.items() if not _may_change(k)}
    if refused:
        named = "; ".join(f"{k}={b!r} (the run has {a!r})" for k, (a, b) in refused.items())
        who = f"resume={run_dir}" if how == "resume" else f"the requeued job of {run_dir}"
        raise RunFolderError(
            f"{who} continues the run with its own configuration ({path}); these settings differ from "
            f"it: {named}. Drop them, or start a new run from the run's weights with init_from={run_dir}. A resume "
            f"may change only: {', '.join(RESUME_MAY_CHANGE)}"
        )
    return {k: v for k, v in differences.items() if not k.startswith(("resume", "paths.run_dir"))}


def record_resume(run_dir: Path, checkpoint: Path, step: int, changed: Mapping[str, tuple[Any, Any]],
                  how: str, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Append this resume to the ``resumes`` list of ``run_dir``'s ``config.yaml`` (written atomically); the entry.

    Args:
        checkpoint: the checkpoint resumed from; ``step`` its global step.
        changed: what this part runs with differently, ``{key: (before, now)}`` (see :func:`check_resume_config`).
        how: ``"resume"`` (``resume=``) or ``"requeue"`` (a requeued SLURM job).
    """
    path = run_dir / RUN_CONFIG
    doc = yaml.safe_load(path.read_text()) or {}
    entry: dict[str, Any] = {"how": how, "checkpoint": str(checkpoint), "step": int(step),
                             "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                             "changed": {k: {"run": a, "now": b} for k, (a, b) in changed.items()}}
    entry.update(extra or {})
    doc["resumes"] = [*(doc.get("resumes") or []), entry]
    with atomic_write(path) as tmp:
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False))
    return entry

