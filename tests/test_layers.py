"""The package's layers import one way (downwards), read from the sources with ``ast`` (nothing is imported).

Layers, lowest first; a module may import its own package and anything in a lower layer, never a higher one nor
a sibling on its own layer:

* the root package ``romnistereo`` (its version);
* ``atomic`` | ``locks``: the atomic file write every writer uses | the ``flock`` that says a process is at work;
* ``geometry``: cameras, rigs, sweeps;
* ``formats``: the on-disk dataset format that the loaders and the renderer share;
* ``data`` | ``synth``: reading datasets | rendering synthetic ones (siblings: they share files, not code);
* ``model``: the network;
* ``accel``: the speed paths, which patch the model (the model never knows of them);
* ``metrics`` | ``visualize``: what training and the apps compute and draw from a prediction;
* ``training``: the Lightning module, callbacks, checkpoints and lineage, one training run;
* ``inference``: a trained network loaded for inference, its metrics over a dataset and its prediction files;
* ``benchmarking``: the harness behind romni-bench;
* ``apps``: the Hydra applications and the console entry points;
* ``report``: romni-report, which reads what the apps wrote;
* ``study``: romni-study, which reads a sweep's runs (with the report's readers) and launches what it still needs.
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "romnistereo"
ENVWATCH = Path(__file__).resolve().parent / "helpers" / "envwatch.py"

#: Lowest first; names in one tuple are siblings (neither imports the other). "" is the root package.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("",),
    ("atomic", "locks"),
    ("geometry",),
    ("formats",),
    ("data", "synth"),
    ("model",),
    ("accel",),
    ("metrics", "visualize"),
    ("training",),
    ("inference",),
    ("benchmarking",),
    ("apps",),
    ("report",),
    ("study",),
)
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}


@dataclass(frozen=True)
class Import:
    file: Path
    line: int
    module: str  # absolute, e.g. romnistereo.data.io


def module_name(path: Path, src: Path = SRC) -> str:
    parts = list(path.relative_to(src.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _package_of(path: Path, src: Path) -> str:
    name = module_name(path, src)
    return name if path.name == "__init__.py" else name.rpartition(".")[0]


def imports_of(path: Path, src: Path = SRC) -> list[Import]:
    """Every import of a ``romnistereo`` module in ``path`` (a file of the ``romnistereo`` folder ``src``): absolute
    and relative, at any depth (in functions too), and ``importlib.import_module`` / ``__import__`` of a literal."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[Import] = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package_of(path, src).split(".")
                base = base[: len(base) - (node.level - 1)]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            # ``from romnistereo import synth`` imports the subpackage: count each imported name that is one.
            names = [stem]
            names += [f"{stem}.{alias.name}" for alias in node.names
                      if alias.name != "*" and _is_package_or_module(f"{stem}.{alias.name}", src)]
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                names = [node.args[0].value]
        found += [Import(path, node.lineno, n) for n in names if n == "romnistereo" or n.startswith("romnistereo.")]
    return found


def _is_package_or_module(name: str, src: Path) -> bool:
    rel = Path(*name.split(".")[1:])
    return (src / rel / "__init__.py").is_file() or (src / rel).with_suffix(".py").is_file()


def layer_of(module: str) -> str:
    """The layer name of a ``romnistereo[.X...]`` module: ``X`` (a subpackage or top-level module), "" for the root."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def sources() -> list[Path]:
    return sorted(SRC.rglob("*.py"))


def _describe(name: str) -> str:
    return repr(name) if name else "the root package"


def test_every_top_level_name_has_a_layer() -> None:
    names = {p.name for p in SRC.iterdir() if (p / "__init__.py").is_file()}
    names |= {p.stem for p in SRC.glob("*.py") if p.name != "__init__.py"}
    missing = sorted(names - set(RANK))
    assert not missing, f"src/romnistereo/{{{', '.join(missing)}}} has no layer: add it to LAYERS in {__file__}"


def test_nothing_imports_upwards_or_sideways() -> None:
    problems: list[str] = []
    for path in sources():
        own = layer_of(module_name(path))
        for imp in imports_of(path):
            target = layer_of(imp.module)
            if target == own or target not in RANK or own not in RANK:
                continue  # unknown names fail test_every_top_level_name_has_a_layer
            if RANK[target] > RANK[own]:
                why = f"layer {_describe(target)} above {_describe(own)}"
            elif RANK[target] == RANK[own]:
                why = f"layer {_describe(target)} is a sibling of {_describe(own)}"
            else:
                continue
            problems.append(f"{path.relative_to(REPO)}:{imp.line} imports {imp.module} ({why})")
    assert not problems, "imports against the layer order:\n" + "\n".join(problems)


def test_the_model_knows_nothing_of_accel() -> None:
    model = SRC / "model"
    bad = [f"{imp.file.relative_to(REPO)}:{imp.line} imports {imp.module}"
           for path in sorted(model.rglob("*.py")) for imp in imports_of(path)
           if imp.module == "romnistereo.accel" or imp.module.startswith("romnistereo.accel.")]
    assert not bad, "the model must not import romnistereo.accel (accel patches the model):\n" + "\n".join(bad)
    kernels = sorted(str(p.relative_to(REPO)) for p in model.rglob("*") if p.suffix in (".c", ".h"))
    assert not kernels, f"native kernels belong in src/romnistereo/accel/native, not in the model: {kernels}"


def test_the_import_scanner_sees_every_form(tmp_path: Path) -> None:
    """The scanner resolves relative imports and sees imports inside functions (a file of a model package)."""
    src = tmp_path / "romnistereo"
    for package in ("model", "synth"):
        (src / package).mkdir(parents=True)
        (src / package / "__init__.py").write_text("")
    probe = src / "model" / "probe.py"
    probe.write_text("from ..accel import registry\nfrom . import loss\n"
                     "def f():\n    import romnistereo.apps.entry\n    from romnistereo import synth\n")
    found = {(i.line, i.module) for i in imports_of(probe, src)}
    assert (1, "romnistereo.accel") in found
    assert (2, "romnistereo.model") in found
    assert (4, "romnistereo.apps.entry") in found
    assert (5, "romnistereo.synth") in found


def _top_level_modules() -> list[str]:
    packages = sorted(f"romnistereo.{p.name}" for p in SRC.iterdir() if (p / "__init__.py").is_file())
    modules = sorted(f"romnistereo.{p.stem}" for p in SRC.glob("*.py") if p.name != "__init__.py")
    return ["romnistereo", *packages, *modules]


def test_importing_a_subpackage_sets_no_environment_variable() -> None:
    """Each top-level subpackage (and module), imported in a fresh process, writes nothing into ``os.environ``."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, str(ENVWATCH), *_top_level_modules()], capture_output=True, text=True,
                         env=env, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    writes = json.loads(out.stdout.strip().splitlines()[-1])
    assert not writes, "importing a module must set no environment variable:\n" + "\n".join(
        f"import {w['importing']}: {w['where']} sets {w['variable']}={w['value']!r}" for w in writes)


@pytest.mark.parametrize("module", ["romnistereo.data", "romnistereo.synth", "romnistereo.model"])
def test_lower_layers_load_without_the_higher_ones(module: str) -> None:
    """Importing a lower layer loads none of the layers above it (no lazy upward import at import time)."""
    rank = RANK[layer_of(module)]
    higher = sorted(f"romnistereo.{n}" for n, r in RANK.items() if r > rank and n)
    code = (f"import sys, {module}; print(' '.join(m for m in {higher!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == "", f"importing {module} loaded {out.stdout.strip()}"


#: Tensor attributes that are torch internals (the version counter, the storage's base) rather than API.
PRIVATE_TENSOR_ATTRS = frozenset({"_version", "_base", "_cdata"})


def private_torch_uses(path: Path) -> list[tuple[int, str]]:
    """(line, name) of every private torch name that ``path`` reaches: ``torch._x`` at any depth
    (``torch.nn._x``), ``from torch._x import ...`` / ``import torch._x``, and a tensor's private attributes."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[tuple[int, str]] = []

    def dotted(node: ast.expr) -> list[str] | None:
        parts: list[str] = []
        while isinstance(node, ast.Attribute):
            parts.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name):
            return [node.id, *reversed(parts)]
        return None

    def private(parts: list[str]) -> bool:
        return any(p.startswith("_") and not p.startswith("__") for p in parts[1:])

    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            parts = dotted(node)
            # The innermost private name of a chain only (torch.nn._reduction, not also torch.nn._reduction.get_enum).
            if parts and parts[0] == "torch" and private(parts) and not private(parts[:-1]):
                found.append((node.lineno, ".".join(parts)))
            elif node.attr in PRIVATE_TENSOR_ATTRS:
                found.append((node.lineno, f"<tensor>.{node.attr}"))
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            parts = node.module.split(".")
            if parts[0] == "torch" and private(parts):
                found.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "torch" and private(parts):
                    found.append((node.lineno, alias.name))
    return found


def test_the_private_api_scanner_sees_every_form(tmp_path: Path) -> None:
    code = tmp_path / "m.py"
    code.write_text(
        "import torch\nimport torch._dynamo\nfrom torch._C import _x\nfrom torch.nn import functional\n"
        "a = torch._nnpack_available()\nb = torch.nn._reduction.get_enum\nc = x._version\n"
        "d = torch.nn.functional.conv2d\ne = torch.__version__\n")
    assert sorted(private_torch_uses(code)) == [(2, "torch._dynamo"), (3, "torch._C"), (5, "torch._nnpack_available"),
                                        (6, "torch.nn._reduction"), (7, "<tensor>._version")]


#: Private torch names allowed outside accel/, each with why: (file under src/romnistereo, name).
PRIVATE_OUTSIDE_ACCEL = {
    # romni-bench's op counter: a dispatch mode is torch's only per-aten-op hook (FlopCounterMode is built on it);
    # a measuring tool, never on a training or inference path.
    ("benchmarking/instrument.py", "torch.utils._python_dispatch"),
}


def test_private_torch_apis_stay_inside_accel() -> None:
    """Only the accelerations (behind their version checks) touch torch internals: the network, training and the
    apps use public API only, so a torch upgrade can break nothing but an acceleration, which falls back."""
    outside = [(f"{p.relative_to(REPO)}:{line}", name) for p in sorted(SRC.rglob("*.py"))
               if "accel" not in p.relative_to(SRC).parts for line, name in private_torch_uses(p)
               if (p.relative_to(SRC).as_posix(), name) not in PRIVATE_OUTSIDE_ACCEL]
    assert not outside, "private torch API outside src/romnistereo/accel/:\n" + "\n".join(
        f"{where}: {name}" for where, name in outside)
