"""The applications' process defaults: OpenMP's idle threads sleep unless the environment chooses otherwise."""

from __future__ import annotations

import os
import subprocess
import sys


def _policy_seen_by_an_app(env_policy: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    code = "import romnistereo.apps.bench, os; print(os.environ['OMP_WAIT_POLICY'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_apps_default_openmp_to_passive_waiting() -> None:
    assert _policy_seen_by_an_app(None) == "PASSIVE"


def test_apps_keep_a_policy_the_user_set() -> None:
    assert _policy_seen_by_an_app("ACTIVE") == "ACTIVE"


def test_the_policy_is_set_before_torch_is_imported() -> None:
    """OpenMP reads the variable when torch loads it: importing the package must not import torch first."""
    code = "import romnistereo, romnistereo.apps, sys; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
