"""README's "Add a volume generator", run as written: a generator defined outside the package, its YAML in the user's
own config folder, one romni-train command (on the tiny dataset, so that it takes seconds)."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import yaml
from conftest import TINY_EQUI, TINY_N

README = Path(__file__).resolve().parents[1] / "README.md"


def walkthrough() -> tuple[dict[str, str], str]:
    """The section's files (from the first-line ``# path`` comment of each python / yaml block) and its command."""
    text = README.read_text()
    section = text.split("## Add a volume generator", 1)[1].split("\n## ", 1)[0]
    files: dict[str, str] = {}
    commands: list[str] = []
    for lang, body in re.findall(r"```(\w+)\n(.*?)```", section, flags=re.S):
        if lang in ("python", "yaml"):
            first, _, rest = body.partition("\n")
            assert first.startswith("# "), f"a {lang} block of the walk-through names no file: {first!r}"
            files[first[2:].strip()] = body
        elif lang == "bash":
            commands.append(body.strip())
    assert len(commands) == 1, commands
    return files, commands[0]


def test_the_walkthrough_trains_a_new_generator(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    files, command = walkthrough()
    work = tmp_path / "user"
    for rel, body in files.items():
        path = work / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(body)
    words = shlex.split(command)
    env = dict(os.environ)
    while "=" in words[0] and not words[0].startswith("-"):
        key, value = words.pop(0).split("=", 1)
        env[key] = str((work / value).resolve()) if key == "PYTHONPATH" else value
    assert words[0] == "romni-train"
    script = Path(sys.executable).with_name("romni-train")
    words[0] = str(script) if script.is_file() else shutil.which("romni-train") or "romni-train"
    root = tiny_dataset("omnithings").parent
    tiny = ["data=omnithings", f"paths.data_root={root}", "data.train_sets=[omnithings]", "data.test_sets=[omnithings]",
            f"data.equirect_size=[{TINY_EQUI[0]},{TINY_EQUI[1]}]", f"data.num_invdepth={TINY_N}", "data.num_workers=0", "data.val_fraction=0.25", "data.max_val_frames=null",
            "model.iters=2", "trainer=cpu", "trainer.max_steps=3", "callbacks=minimal", "logger=csv"]
    proc = subprocess.run([*words, *tiny], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-4000:]
    (checkpoint,) = Path(env["ROMNI_RUNS_DIR"]).glob("**/checkpoints/last.ckpt")
    resolved = yaml.safe_load((checkpoint.parents[1] / "config.yaml").read_text())
    assert resolved["model"]["volume_generator"]["_target_"] == "my_generators.VisibilityAverage"
