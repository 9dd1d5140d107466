"""The applications' process defaults: a console script run gets ``OMP_WAIT_POLICY=PASSIVE`` (OpenMP's idle threads
sleep) before torch loads, unless the user set a policy; importing an application module sets nothing."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ENVWATCH = Path(__file__).resolve().parent / "helpers" / "envwatch.py"
APP_SCRIPTS = ("romni-train", "romni-eval", "romni-predict", "romni-bench")

#: Runs a console script's entry point until it imports torch or the application module (which imports torch),
#: whichever comes first, and prints the policy at that moment.
PROBE = """
import importlib, os, sys

class StopAtTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or (name.startswith("romnistereo.apps.") and name != "romnistereo.apps.entry"):
            print("policy as the application loads:", os.environ.get("OMP_WAIT_POLICY"), flush=True)
            os._exit(0)

sys.meta_path.insert(0, StopAtTorch())
module, _, function = sys.argv[1].partition(":")
sys.argv = [sys.argv[2], "--help"]
getattr(importlib.import_module(module), function)()
print("torch never imported", flush=True)
"""


def _scripts() -> dict[str, str]:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]


def _env(policy: str | None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    return env


def _policy_at_torch_import(script: str, policy: str | None) -> str:
    target = _scripts()[script]
    out = subprocess.run([sys.executable, "-c", PROBE, target, script], env=_env(policy), capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


@pytest.mark.parametrize("script", APP_SCRIPTS)
def test_a_console_script_defaults_openmp_to_passive_before_torch(script: str) -> None:
    assert _policy_at_torch_import(script, None) == "policy as the application loads: PASSIVE"


@pytest.mark.parametrize("script", ["romni-train", "romni-bench"])
def test_a_console_script_keeps_a_policy_the_user_set(script: str) -> None:
    assert _policy_at_torch_import(script, "ACTIVE") == "policy as the application loads: ACTIVE"


def test_importing_the_applications_sets_nothing() -> None:
    """Only the entry points set defaults: a program importing an app module keeps its own environment. The
    watcher's own check: calling the entry module's default-setter is seen."""
    # The SLURM launcher needs its extra (pip install -e '.[slurm]'); without it Hydra never imports that module.
    extra = {"slurm_launcher": "hydra_plugins.hydra_submitit_launcher"}
    apps = sorted(f"romnistereo.apps.{p.stem}" for p in (REPO / "src" / "romnistereo" / "apps").glob("*.py")
                  if p.stem not in ("__init__", "__main__")
                  and (p.stem not in extra or importlib.util.find_spec(extra[p.stem]) is not None))
    modules = ["romnistereo.apps", *apps, "romnistereo.apps.entry:set_process_defaults"]
    out = subprocess.run([sys.executable, str(ENVWATCH), *modules], env=_env(None), capture_output=True, text=True,
                         timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    writes = json.loads(out.stdout.strip().splitlines()[-1])
    assert [(w["importing"], w["variable"], w["value"]) for w in writes] == [
        ("romnistereo.apps.entry:set_process_defaults", "OMP_WAIT_POLICY", "PASSIVE")], writes


def test_the_entry_module_does_not_import_torch() -> None:
    """OpenMP reads the variable when torch loads it: the entry points' module must not import torch first."""
    code = "import romnistereo, romnistereo.apps, romnistereo.apps.entry, sys; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
