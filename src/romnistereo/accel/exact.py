"""The rule that keeps a fast path from bypassing code it was not written for.

A fast path replaces a module's forward and, for some accelerations, also reads the weights of the module's
submodules (or computes their forward itself) instead of calling them. It was written for exact classes: a subclass
may compute something else, and a hook on a submodule it does not call would not run. :func:`refusal` says why a
module (and its submodules) must stay on the reference path, or None where the fast path may replace it.
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import nn
from torch.nn.modules import module as torch_module

# Per-module hook dicts, and the global ones (torch.nn.modules.module.register_module_forward_hook ...); private
# torch names, read with a default so that a torch without one of them has none.
_HOOKS = {"_forward_pre_hooks": "forward pre-hook", "_forward_hooks": "forward hook",
          "_backward_pre_hooks": "backward pre-hook", "_backward_hooks": "backward hook"}
_GLOBAL_HOOKS = {"_global_forward_pre_hooks": "forward pre-hook", "_global_forward_hooks": "forward hook",
                 "_global_backward_pre_hooks": "backward pre-hook", "_global_backward_hooks": "backward hook"}


def class_name(cls: type) -> str:
    """``module.QualName`` of a class, as a message names it."""
    return f"{cls.__module__}.{cls.__qualname__}"


def hooks(module: nn.Module) -> list[str]:
    """The kinds of hooks registered on ``module`` itself (e.g. ['forward hook'])."""
    return [kind for attr, kind in _HOOKS.items() if getattr(module, attr, None)]


def global_hooks() -> list[str]:
    """The kinds of global module hooks registered (they run on every module's call)."""
    return [kind for attr, kind in _GLOBAL_HOOKS.items() if getattr(torch_module, attr, None)]


def _type_refusal(name: str, module: nn.Module, allowed: tuple[type[nn.Module], ...]) -> str | None:
    cls = type(module)
    if cls in allowed:
        return None
    bases = [a.__name__ for a in allowed if isinstance(module, a)]
    kind = f"a subclass of {bases[0]}" if bases else "not one of " + ", ".join(sorted(a.__name__ for a in allowed))
    return f"{name} is a {class_name(cls)} ({kind})"


def refusal(module: nn.Module, children: Iterable[type[nn.Module]], itself: bool = False,
            name: str = "") -> str | None:
    """Why a fast path must leave ``module`` on the reference path, or None.

    Args:
        module: the module it would replace (its own type is the caller's to check).
        children: the exact types the fast path was written for among the module's submodules. Empty: it reads no
            submodule (calls each through its own forward), so none is checked. Otherwise every submodule, at any
            depth, must be exactly one of these types and carry no hooks, and no global module hook may be
            registered.
        itself: the fast path also bypasses ``module``'s own forward (e.g. a generator the fused cost volume
            computes): ``module`` must carry no hooks either.
        name: how the message names ``module`` ('' for "the module").
    """
    allowed = tuple(children)
    bypassed: list[tuple[str, nn.Module]] = [(name or "the module", module)] if itself else []
    if allowed:
        for sub, child in module.named_modules(prefix=name):
            if child is module:
                continue
            reason = _type_refusal(sub, child, allowed)
            if reason is not None:
                return reason
            bypassed.append((sub, child))
    for sub, child in bypassed:
        kinds = hooks(child)
        if kinds:
            return f"{sub} has a {kinds[0]}, which the fast path would not run"
    kinds = global_hooks()
    if bypassed and kinds:
        return f"a global module {kinds[0]} is registered, which the fast path would not run on {bypassed[0][0]}"
    return None


__all__ = ["class_name", "global_hooks", "hooks", "refusal"]
