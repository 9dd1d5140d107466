"""Which ablation variant a run's model is: the ``variant`` record of its config.yaml, read off the model itself.

A built-in variant's name (a ``conf/variant`` option) is recorded only when the run's model parts equal exactly what
that option composes to; any other model is ``custom``, with its parts named::

    variant: custom
    variant_detail:
      volume_generator: romnistereo.model.OppositeAdaptive(grid_embedding=False)
      context: romnistereo.model.ZeroContext

The compared parts are ``model.volume_generator``, ``model.context`` and any other ``model`` key on which the
variants differ; keys that no variant sets (``base_channel``, ``iters``, ...) belong to the recipe, not the variant.
"""

from __future__ import annotations

import copy
import functools
import logging
from collections.abc import Mapping
from typing import Any

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf

CUSTOM = "custom"
#: The model parts every variant is told apart by (more are added where the variants differ on other keys).
VARIANT_PARTS = ("volume_generator", "context")
CONF_PACKAGE = "romnistereo.conf"

_log = logging.getLogger(__name__)


def _plain(value: Any) -> Any:
    """A config node as plain Python (DictConfig / ListConfig resolved), anything else unchanged."""
    if isinstance(value, DictConfig) or OmegaConf.is_config(value):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _compose_variants() -> dict[str, dict[str, Any]]:
    loader = GlobalHydra.instance().config_loader()
    models: dict[str, dict[str, Any]] = {}
    for name in loader.get_group_options("variant"):
        cfg = compose(None, overrides=["+model=romnistereo", f"+variant={name}"])
        model = OmegaConf.to_container(cfg.model, resolve=False)
        assert isinstance(model, dict)
        models[str(name)] = model
    parts = list(VARIANT_PARTS)
    for key in sorted({k for m in models.values() for k in m}):
        if key not in parts and len({repr(m.get(key)) for m in models.values()}) > 1:
            parts.append(key)
    return {name: {k: m.get(k) for k in parts} for name, m in models.items()}


def builtin_variant_models() -> dict[str, dict[str, Any]]:
    """Variant name -> its model parts, as each ``variant`` option composes them with Hydra.

    Inside a Hydra app (``romni-train``) the app's own config search path is used (a user's added variant options
    count as built-in there); elsewhere the packaged configs (``pkg://romnistereo.conf``).
    """
    if GlobalHydra.instance().is_initialized():
        try:
            found = _compose_variants()
            if found:
                return found
        except (HydraException, OSError) as err:  # an app whose search path lacks model/ or variant/
            _log.warning("variant options not composable from this app's config path (%s); using the packaged ones",
                         " ".join(str(err).split()))
    return copy.deepcopy(_packaged_variant_models())


@functools.cache
def _packaged_variant_models() -> dict[str, dict[str, Any]]:
    # Memoised: the packaged files do not change within a process, and romni-report asks once per collection.
    with initialize_config_module(CONF_PACKAGE, version_base="1.3"):
        return _compose_variants()


def describe_part(node: Any) -> str:
    """A model part as one line: its ``_target_`` with its other non-underscore keys, e.g.
    ``romnistereo.model.OppositeAdaptive(grid_embedding=False)``; ``none`` for a missing part."""
    node = _plain(node)
    if node is None:
        return "none"
    if not isinstance(node, Mapping):
        return repr(node)
    args = ", ".join(f"{k}={v!r}" for k, v in sorted(node.items()) if not str(k).startswith("_"))
    target = node.get("_target_")
    if target is None:
        return "{" + args + "}"
    return f"{target}({args})" if args else str(target)


def identify_variant(model: Mapping[str, Any], references: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The variant record of a model config: ``{"variant": <name>}`` for the built-in variant whose parts it equals
    exactly, else ``{"variant": "custom", "variant_detail": {part: description}}``.

    Args:
        model: the run's ``model`` config (resolved; plain or DictConfig).
        references: :func:`builtin_variant_models` (variant name -> its model parts).
    """
    model = _plain(model) or {}
    parts = list(dict.fromkeys(k for ref in references.values() for k in ref)) or list(VARIANT_PARTS)
    for name in sorted(references):
        reference = references[name]
        if all(_plain(model.get(k)) == _plain(reference.get(k)) for k in parts):
            return {"variant": name}
    return {"variant": CUSTOM, "variant_detail": {k: describe_part(model.get(k)) for k in parts}}


def recorded_variant(model: Mapping[str, Any], requested: str | None = None,
                     references: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The ``variant`` (and, for a custom model, ``variant_detail``) keys to save in a run's config.yaml.

    ``requested`` is the ``variant`` key the run was composed with; where the model says otherwise, a warning is
    logged naming both.
    """
    record = identify_variant(model, builtin_variant_models() if references is None else references)
    if requested is not None and record["variant"] != requested:
        detail = record.get("variant_detail")
        _log.warning("variant=%s, but the model is %s; recorded as variant: %s", requested,
                     "none of conf/variant: " + ", ".join(f"{k} {v}" for k, v in detail.items()) if detail
                     else f"that of variant {record['variant']}", record["variant"])
    return record
