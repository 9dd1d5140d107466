"""What ``pip install`` asks for: torch as the range of tested releases (an installed CUDA build stays), the extras
the README names, the README's test command as CI runs it, and every logger config once its extra is installed."""

from __future__ import annotations

import re
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from packaging.requirements import Requirement
from packaging.version import Version

from romnistereo.accel.fastconv import NNPACK_TORCH_VERSIONS

from conftest import compose_tiny_train

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
README = (ROOT / "README.md").read_text()


def _requirement(name: str) -> Requirement:
    reqs = [Requirement(r) for r in PYPROJECT["project"]["dependencies"]]
    found = [r for r in reqs if r.name == name]
    assert len(found) == 1, f"pyproject.toml: {len(found)} requirements of {name}"
    return found[0]


def test_torch_is_the_range_of_tested_releases() -> None:
    spec = _requirement("torch").specifier
    assert not any(s.operator in ("==", "===") for s in spec), f"torch is pinned ({spec}): a CUDA build would go"
    (lo_major, lo_minor), (hi_major, hi_minor) = NNPACK_TORCH_VERSIONS
    assert Version(f"{lo_major}.{lo_minor}.0") in spec and Version(f"{hi_major}.{hi_minor - 1}.99") in spec
    assert Version(f"{lo_major}.{lo_minor - 1}.99") not in spec and Version(f"{hi_major}.{hi_minor}.0") not in spec
    # A local build label (2.13.0+cpu, 2.13.0+cu128) is the same release to pip's specifiers.
    installed = Version(torch.__version__)
    assert installed in spec and Version(f"{installed.base_version}+cu128") in spec


def test_every_extra_the_readme_names_exists() -> None:
    extras = set(PYPROJECT["project"]["optional-dependencies"])
    named = {x.strip() for group in re.findall(r"\.\[([a-z0-9_,-]+)\]", README) for x in group.split(",")}
    assert {"test", "slurm", "tensorboard"} <= named, named
    assert named <= extras, f"the README names extras pyproject.toml lacks: {sorted(named - extras)}"


def test_readme_test_command_is_what_ci_runs() -> None:
    block = re.search(r"Tests:\s*```bash\n(.+?)\n```", README, re.S)
    assert block, "README.md: no 'Tests:' command block"
    command = block.group(1).strip()
    ci = (ROOT / ".ci" / "run").read_text()
    # CI adds -q to pip only, to keep its log short.
    assert command.replace("pip install -e", "pip install -q -e") in ci, (command, ci)


def test_logger_configs_name_the_extra_they_need() -> None:
    for path in sorted((ROOT / "conf" / "logger").glob("*.yaml")):
        text = path.read_text()
        if "TensorBoardLogger" in text:
            assert "pip install -e '.[tensorboard]'" in text, path
    assert "tensorboard" in PYPROJECT["project"]["optional-dependencies"]["tensorboard"][0]


def test_tensorboard_logger_writes_events(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    pytest.importorskip("tensorboard", reason="logger=tensorboard needs the extra: pip install -e '.[tensorboard]'")
    from romnistereo.training import run as train_run

    cfg = compose_tiny_train(tiny_dataset().parent, tmp_path / "run", "logger=tensorboard", "trainer.max_steps=2",
                             "trainer.log_every_n_steps=1", "test=false")
    run_dir = train_run.run(cfg)
    events = list((run_dir / "tensorboard").glob("**/events.out.tfevents.*"))
    assert events and all(e.stat().st_size > 0 for e in events), sorted(run_dir.rglob("*"))
    assert list(run_dir.glob("csv/**/metrics.csv"))


def test_setup_commands_are_single_lines() -> None:
    setup = README.split("## Set-up", 1)[1].split("\n## ", 1)[0]
    commands = re.findall(r"```bash\n(.+?)\n```", setup, re.S)
    assert len(commands) == 2 and all("\n" not in c for c in commands), commands
    assert all(c.startswith("python3 -m venv .venv && . .venv/bin/activate && pip install") for c in commands)
