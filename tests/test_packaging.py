"""A non-editable install works: the wheel ships the Hydra configs (as ``romnistereo.conf``) and the C kernel sources,
and from a folder outside the checkout ``romni-train --cfg job`` prints the resolved config.

The wheel is built from a copy of the checkout's build inputs (so no ``build/`` folder lands in the checkout) and
installed with ``--no-deps`` into a fresh venv that sees this interpreter's site-packages for torch and the rest.
Building fetches setuptools into pip's isolated build environment (from the pip cache or PyPI).
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BUILD_INPUTS = ("pyproject.toml", "setup.py", "README.md", "src", "conf")
SCRIPTS = ("romni-train", "romni-eval", "romni-predict", "romni-synth", "romni-report", "romni-bench")


def _run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(cmd, capture_output=True, text=True, **kwargs)  # type: ignore[call-overload]
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} failed ({out.returncode}):\n{(out.stdout + out.stderr)[-4000:]}"
    return out


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("wheel")
    source = root / "source"
    source.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc", "*.so", "build")
    for name in BUILD_INPUTS:
        path = REPO / name
        if path.is_dir():
            shutil.copytree(path, source / name, ignore=ignore)
        else:
            shutil.copy2(path, source / name)
    dist = root / "dist"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--disable-pip-version-check", "-w", str(dist),
          str(source)], timeout=600)
    (built,) = dist.glob("romnistereo-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with the wheel installed, then given this interpreter's site-packages (for the dependencies).

    The wheel is installed before those are visible, so pip never sees (nor touches) this environment's own
    romnistereo install.
    """
    env_dir = tmp_path_factory.mktemp("venv") / "env"
    _run([sys.executable, "-m", "venv", "--without-pip", str(env_dir)], timeout=300)
    python = env_dir / "bin" / "python"
    _run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-index",
          "--disable-pip-version-check", str(wheel)], timeout=300)
    purelib = _run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip()
    # Appended after the venv's own site-packages: the wheel's romnistereo comes first; .pth files of the added
    # folders (this checkout's editable install among them) are not run.
    Path(purelib, "outer-site-packages.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    return env_dir


def _outside_env(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(HOME=str(tmp_path / "home"), ROMNI_RUNS_DIR=str(tmp_path / "runs"), WANDB_MODE="offline")
    return elsewhere, env


def test_the_wheel_ships_the_configs_and_the_kernel_sources(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "romnistereo/conf/__init__.py" in names
    for config in sorted(p.relative_to(REPO / "conf") for p in (REPO / "conf").rglob("*.yaml")):
        assert f"romnistereo/conf/{config.as_posix()}" in names, f"{config} is missing from the wheel"
    kernels = sorted(p.name for p in (REPO / "src" / "romnistereo" / "accel" / "native").glob("*.c"))
    assert kernels, "no C kernel sources in src/romnistereo/accel/native"
    for kernel in kernels:
        assert f"romnistereo/accel/native/{kernel}" in names, f"accel/native/{kernel} is missing from the wheel"
    assert "romnistereo/synth/rigs/urban.yaml" in names and "romnistereo/report/paper_results.csv" in names


def test_romni_train_prints_the_resolved_config_outside_the_checkout(venv: Path, tmp_path: Path) -> None:
    elsewhere, env = _outside_env(tmp_path)
    where = _run([str(venv / "bin" / "python"), "-c", "import romnistereo.conf as c; print(c.__file__)"],
                 cwd=elsewhere, env=env).stdout.strip()
    assert Path(where).is_relative_to(venv), f"romnistereo.conf came from {where}, not from the installed wheel"
    out = _run([str(venv / "bin" / "romni-train"), "--cfg", "job"], cwd=elsewhere, env=env, timeout=300).stdout
    assert "_target_: romnistereo.model.RomniStereo" in out, out[-3000:]
    assert "_target_: romnistereo.data.datamodule.SyntheticDataModule" in out, out[-3000:]


@pytest.mark.slow
def test_every_console_script_runs_outside_the_checkout(venv: Path, tmp_path: Path) -> None:
    """Each romni-* script of the wheel starts from another folder; user configs come in through --config-dir."""
    elsewhere, env = _outside_env(tmp_path)
    bin_dir = venv / "bin"
    for script in SCRIPTS:
        assert (bin_dir / script).is_file(), f"the wheel installed no {script}"
    for script in ("romni-eval", "romni-predict"):
        out = _run([str(bin_dir / script), "--cfg", "job"], cwd=elsewhere, env=env, timeout=300).stdout
        assert "ckpt_path: ???" in out, out[-3000:]
    for script in ("romni-synth", "romni-report", "romni-bench"):
        out = _run([str(bin_dir / script), "--help"], cwd=elsewhere, env=env, timeout=300).stdout
        assert f"usage: {script}" in out, out[-3000:]
    mine = tmp_path / "my_configs"
    (mine / "data").mkdir(parents=True)
    (mine / "data" / "my_synthetic.yaml").write_text("defaults:\n  - synthetic\n  - _self_\nframes: 7\n")
    out = _run([str(bin_dir / "romni-train"), "--config-dir", str(mine), "data=my_synthetic", "--cfg", "job"],
               cwd=elsewhere, env=env, timeout=300).stdout
    assert "frames: 7" in out, out[-3000:]
