"""The Hydra callback that marks a multirun as live: its process holds ``<sweep dir>/launch.lock`` until its jobs end.

``romni-study`` reads the lock to tell a cell that a live launch has not started yet (``pending``) from a cell that
nobody launched (``missing``), so that ``romni-study resume`` never launches a cell a second time while the sweep
that owns it is still working through its jobs. The file names what the launch runs: its config, the overrides as
typed, the sweep's params and, for a ``romni-study`` launch, its plan.
"""

from __future__ import annotations

import atexit
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from romnistereo.locks import hold_lock

LAUNCH_LOCK = "launch.lock"


def _plain(node: Any) -> Any:
    """A config node as plain Python (a missing or empty node as it is: None, ``[]``, ``{}``)."""
    return OmegaConf.to_container(node, resolve=False) if OmegaConf.is_config(node) else node


def launch_info(config: DictConfig) -> dict[str, Any]:
    """What a launch's lock file records: the sweep config (folder, name), the overrides as typed, the sweeper's
    ``params`` and ``plan``."""
    hydra = config.hydra
    sources = _plain(OmegaConf.select(hydra, "runtime.config_sources")) or []
    given = [s.get("path") for s in sources if isinstance(s, dict) and s.get("provider") == "command-line"
             and s.get("schema") == "file"]
    params = _plain(OmegaConf.select(hydra, "sweeper.params")) or {}
    return {"config_dir": str(Path(given[0]).resolve()) if given else None,
            "config_name": str(OmegaConf.select(hydra, "job.config_name") or ""),
            "overrides": [str(o) for o in _plain(OmegaConf.select(hydra, "overrides.task")) or []],
            "params": {str(k): str(v) for k, v in params.items()} if isinstance(params, dict) else {},
            "plan": OmegaConf.select(hydra, "sweeper.plan", default=None)}


def _tidy(path: Path, created: list[Path]) -> None:
    """Remove the lock file and the folders made for it when the launch wrote nothing else (it was refused)."""
    folder = path.parent
    try:
        if [p.name for p in folder.iterdir()] != [LAUNCH_LOCK]:
            return
        path.unlink()
        for d in created:  # deepest first
            d.rmdir()
    except OSError:
        return


class LaunchLock(Callback):
    """Holds ``<hydra.sweep.dir>/launch.lock`` from the start of a multirun to its end (the kernel drops it when the
    launching process ends in any other way). Pickled with Hydra's context into launcher workers without the lock."""

    def __init__(self) -> None:
        self._held: ExitStack | None = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_held": None}

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        path = sweep_dir / LAUNCH_LOCK
        created = [d for d in (sweep_dir, *sweep_dir.parents) if not d.exists()]
        held = ExitStack()
        held.callback(_tidy, path, created)
        held.enter_context(hold_lock(path, launch_info(config),
                                     f"another launch is writing its jobs into {sweep_dir} (it holds {path}); set "
                                     "hydra.sweep.dir to another folder or wait for it to end"))
        # Hydra calls no end hook when the sweep raises (a launcher refusing its config): let go at exit then.
        atexit.register(held.close)
        self._held = held

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        if self._held is not None:
            self._held.close()
            self._held = None
