"""The console scripts' entry points: set the process defaults, then import and run the application.

Nothing here imports torch at import time, so the defaults are in place before torch loads OpenMP. A program that
imports an application module directly keeps its own environment.
"""

from __future__ import annotations

import os

#: What every romni-* application runs with unless the environment says otherwise.
PROCESS_DEFAULTS = {
    # On CPU the model's Winograd convs run on NNPACK's own thread pool and everything else on OpenMP's; with
    # OpenMP's default waiting its idle workers spin for milliseconds after every parallel region and take the
    # cores NNPACK's threads need (BENCHMARKS.md). OpenMP reads the variable when torch loads it.
    "OMP_WAIT_POLICY": "PASSIVE",
}


def set_process_defaults() -> None:
    """Set each of :data:`PROCESS_DEFAULTS` that the environment does not set already."""
    for name, value in PROCESS_DEFAULTS.items():
        os.environ.setdefault(name, value)


def train() -> None:
    """``romni-train``."""
    set_process_defaults()
    from romnistereo.apps.train import main

    main()


def evaluate() -> None:
    """``romni-eval``."""
    set_process_defaults()
    from romnistereo.apps.eval import main

    main()


def predict() -> None:
    """``romni-predict``."""
    set_process_defaults()
    from romnistereo.apps.predict import main

    main()


def bench() -> int | None:
    """``romni-bench``; its exit status."""
    set_process_defaults()
    from romnistereo.apps.bench import main

    return main()
