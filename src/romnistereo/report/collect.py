"""Find the run folders made by ``romni-train`` and read what each one holds, without any server.

A run folder is recognised by its ``config.yaml`` (the resolved config ``romni-train`` saves: it has ``task_name``,
``model`` and ``data``; dataset folders and wandb's own ``config.yaml`` do not). Test metrics come from
``metrics.json``, else from the last ``test/<dataset>/<metric>`` values of the CSV log, else from wandb's offline
files (``files/wandb-summary.json`` where wandb wrote one, else the ``run-*.wandb`` transaction log). A run without
test metrics is reported as failed or unfinished, with the evidence, and never enters a table's averages.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import struct
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from romnistereo.training.variants import CUSTOM, VARIANT_PARTS, builtin_variant_models, identify_variant

METRICS = (">1", ">3", ">5", "MAE", "RMS")
RUN_CONFIG = "config.yaml"
METRICS_FILE = "metrics.json"
BASELINE_FILE = "baseline_metrics.json"
TIMING_FILE = "timing.json"

#: Status of a run: only ``finished`` runs enter the tables; ``duplicate``: a finished run of a cell (variant, C,
#: stage, seed, recipe) that has a newer finished run, which counts instead.
FINISHED, FAILED, UNFINISHED, UNTESTED, DUPLICATE = "finished", "failed", "unfinished", "untested", "duplicate"

#: A run whose folder changed within this many seconds may still be running.
RECENT_S = 15 * 60

_VIS_NAME = re.compile(r"^epoch(\d+)_(.+)\.png$")
_TEST_KEY = re.compile(r"^test/([^/]+)/(.+)$")
_EPOCH_CKPT = re.compile(r"^epoch(\d+)(?:-v\d+)?\.ckpt$")


@dataclass
class WandbInfo:
    """What a run's offline wandb folder says (read from local files only)."""

    path: Path
    group: str | None = None
    job_type: str | None = None
    tags: list[str] = field(default_factory=list)
    name: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)
    exit_code: int | None = None


@dataclass
class RunRecord:
    """One run folder: its saved config, its results and, when it has none, why."""

    path: Path
    config: dict[str, Any]
    status: str
    reason: str = ""
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    metrics_source: str | None = None
    #: The constant predictor's test metrics (``baseline_metrics.json``), same layout as ``metrics``.
    baseline: dict[str, dict[str, float]] = field(default_factory=dict)
    timing: dict[str, Any] = field(default_factory=dict)
    #: CSV columns (``train/loss``, ``val/MAE``, ``val/<dataset>/MAE``, ...) -> [(step, value)] in logging order.
    curves: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    #: Dataset -> the newest validation figure ``vis/epochNNN_<dataset>.png``.
    images: dict[str, Path] = field(default_factory=dict)
    wandb: WandbInfo | None = None
    #: The report row of the run's model (:func:`run_variant`); empty: worked out from the config when asked.
    variant_row: str = ""

    @property
    def finished(self) -> bool:
        return self.status == FINISHED

    @property
    def task_name(self) -> str:
        return str(self.config.get("task_name") or "")

    @property
    def base_channel(self) -> int | None:
        value = (self.config.get("model") or {}).get("base_channel")
        return int(value) if value is not None else None

    @property
    def seed(self) -> Any:
        return self.config.get("seed")

    @property
    def group(self) -> str | None:
        return self.config.get("group")

    @property
    def stage(self) -> str:
        """``stage`` of the config; older runs without one: finetune when they have a lineage, else pretrain."""
        stage = self.config.get("stage")
        if stage:
            return str(stage)
        return "finetune" if self.config.get("lineage") or self.config.get("init_from") else "pretrain"

    @property
    def variant(self) -> str:
        """The built-in variant the run's model is, else its ``custom (...)`` label (:func:`run_variant`)."""
        return self.variant_row or run_variant(self.config)

    @property
    def recipe(self) -> dict[str, Any]:
        """The config's ``recipe`` (``{paper: bool, deviations: [...]}``), or ``{}`` when the run recorded none."""
        recipe = self.config.get("recipe")
        return dict(recipe) if isinstance(recipe, Mapping) else {}

    @property
    def paper_recipe(self) -> bool:
        """Whether the run says it followed the paper's recipe; a run that does not say is taken as not."""
        return self.recipe.get("paper") is True

    @property
    def deviations(self) -> list[str]:
        """How the run departs from the paper's recipe, as it records them (or that it records nothing)."""
        if not self.recipe:
            return ["no recipe recorded in config.yaml"]
        found = [str(d) for d in self.recipe.get("deviations") or []]
        return found or ([] if self.paper_recipe else ["recipe.paper is false (no deviations listed)"])

    @property
    def code(self) -> str:
        """``<version>@<commit[:7]>`` (``+dirty`` for uncommitted changes) or ``unknown``."""
        code = self.config.get("code") or {}
        if not code:
            return "unknown"
        commit = code.get("git_commit")
        text = f"{code.get('version', '?')}@{commit[:7]}" if commit else str(code.get("version", "?"))
        return text + ("+dirty" if code.get("git_dirty") else "")

    @property
    def label(self) -> str:
        """A short name for listings: task, variant, C, stage, seed."""
        return f"{self.task_name} [{self.variant}, C={self.base_channel}, {self.stage}, seed {self.seed}]"


def infer_variant(config: Mapping[str, Any], references: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """The conf/variant option whose model parts a saved config's model equals exactly, or ``custom``."""
    refs = builtin_variant_models() if references is None else references
    return str(identify_variant(config.get("model") or {}, refs)["variant"])


def custom_label(detail: Mapping[str, Any]) -> str:
    """The row of a custom model: ``custom (volume_generator=..., context=...)``; one row per distinct detail
    (its parts in a fixed order, however the file orders them)."""
    order = [*(k for k in VARIANT_PARTS if k in detail), *sorted(k for k in detail if k not in VARIANT_PARTS)]
    return f"{CUSTOM} (" + ", ".join(f"{k}={detail[k]}" for k in order) + ")"


def run_variant(config: Mapping[str, Any], references: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """The report row of a run's model: a built-in variant's name only when the saved model equals it exactly.

    A run that records ``variant: custom`` (with ``variant_detail``) or whose model matches no built-in variant gets
    its :func:`custom_label`, whatever its ``variant`` key says (runs saved before the record was read off the model
    say ``full`` for any model). A ``variant`` key that names no built-in option (a user's own option) is kept.
    """
    refs = builtin_variant_models() if references is None else references
    recorded = config.get("variant")
    detail = config.get("variant_detail")
    if recorded == CUSTOM and isinstance(detail, Mapping):
        return custom_label({str(k): str(v) for k, v in detail.items()})
    if recorded and str(recorded) not in refs and recorded != CUSTOM:
        return str(recorded)
    found = identify_variant(config.get("model") or {}, refs)
    if found["variant"] == CUSTOM:
        return custom_label(found["variant_detail"])
    return str(found["variant"])


# -- finding run folders ------------------------------------------------------------------------------------------


_RUN_KEYS = frozenset({"task_name", "model", "data"})


@dataclass(frozen=True)
class Unreadable:
    """A folder that looks like a run folder but whose config cannot be read: it enters no table."""

    path: Path
    reason: str


def _load_run_config(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(the saved run config at ``path`` or None, why not: empty when the file is some other ``config.yaml``)."""
    try:
        doc = yaml.safe_load(path.read_text())
    except OSError as err:
        return None, f"{RUN_CONFIG} cannot be read: {err.strerror or err}"
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(err, "problem", None) or str(err).strip().splitlines()[0]
        return None, f"{RUN_CONFIG} does not parse as YAML: {problem}{where}"
    if isinstance(doc, dict) and _RUN_KEYS <= set(doc):
        return doc, ""
    if isinstance(doc, dict) and _RUN_KEYS & set(doc):
        return None, f"{RUN_CONFIG} lacks the key(s) {', '.join(sorted(_RUN_KEYS - set(doc)))} of a romni-train config"
    return None, ""


def _read_run_config(path: Path) -> dict[str, Any] | None:
    """The saved run config at ``path``, or None when the file is some other ``config.yaml`` or unreadable."""
    return _load_run_config(path)[0]


def _run_evidence(folder: Path, filenames: Sequence[str], dirnames: Sequence[str]) -> bool:
    """Whether a folder holds what only a run writes (results, checkpoints, its CSV log)."""
    return METRICS_FILE in filenames or "checkpoints" in dirnames or (folder / "csv" / "metrics.csv").is_file()


def scan_run_dirs(paths: Iterable[str | os.PathLike]) -> tuple[list[Path], list[Unreadable]]:
    """Every run folder at or below ``paths`` (sorted, each once), and the folders that look like runs but whose
    config cannot be read: a ``config.yaml`` that does not parse, one with only some of a run config's keys, or a
    folder with a run's results or checkpoints and no ``config.yaml`` (another file's ``config.yaml``, a dataset's,
    is passed over in silence).

    Raises:
        FileNotFoundError: a given path does not exist.
    """
    found: dict[Path, None] = {}
    unreadable: dict[Path, str] = {}
    for given in paths:
        root = Path(given).expanduser()
        if not root.exists():
            raise FileNotFoundError(f"{root}: no such run or sweep folder")
        for dirpath, dirnames, filenames in os.walk(root):
            here = Path(dirpath)
            reason = ""
            if RUN_CONFIG in filenames:
                config, reason = _load_run_config(here / RUN_CONFIG)
                if config is not None:
                    found[here.resolve()] = None
                    dirnames[:] = []  # a run folder holds no further runs (its wandb/ and .hydra/ have config files)
                    continue
                if not reason and _run_evidence(here, filenames, dirnames):
                    reason = f"{RUN_CONFIG} is not a romni-train run config (no task_name, model, data keys)"
            elif _run_evidence(here, filenames, dirnames):
                reason = f"no {RUN_CONFIG} (romni-train saves it before training): results or checkpoints only"
            if reason:
                unreadable.setdefault(here.resolve(), reason)
                dirnames[:] = []
                continue
            # Hidden folders (.hydra, caches) and wandb folders never hold runs.
            dirnames[:] = sorted(d for d in dirnames if not d.startswith(".") and d != "wandb")
    return (sorted(found, key=_natural_key),
            [Unreadable(p, r) for p, r in sorted(unreadable.items(), key=lambda item: _natural_key(item[0]))])


def find_run_dirs(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Every run folder at or below ``paths`` (sorted, each once); see :func:`scan_run_dirs`.

    Raises:
        FileNotFoundError: a given path does not exist.
    """
    return scan_run_dirs(paths)[0]


def _natural_key(path: Path) -> tuple[tuple[int, int | str], ...]:
    """Sort key that orders a multirun's job folders 0, 1, 2, ..., 10 rather than 0, 1, 10, 2."""
    return tuple((0, int(part)) if part.isdigit() else (1, part)
                 for name in path.parts for part in re.split(r"(\d+)", name) if part)


# -- reading one run -------------------------------------------------------------------------------------------


def _float(text: str | None) -> float | None:
    if text is None or text == "":
        return None
    try:
        return float(text)
    except ValueError:
        return None


def csv_logs(run_dir: Path) -> list[Path]:
    """The CSV logs of a run in order: ``csv/metrics.csv``, then each resume's ``csv/resume_*/metrics.csv``."""
    base = run_dir / "csv"
    first = [base / "metrics.csv"] if (base / "metrics.csv").is_file() else []
    # version_* folders: runs logged with CSVLogger's default versioning.
    later = sorted(p for p in base.glob("*/metrics.csv") if p.parent.name.startswith(("resume_", "version_")))
    return first + later


def read_csv_logs(paths: Iterable[Path]) -> tuple[dict[str, list[tuple[float, float]]], dict[str, float]]:
    """Curves (column -> [(step, value)]) and the last value of every column over the CSV logs, in order."""
    curves: dict[str, list[tuple[float, float]]] = {}
    last: dict[str, float] = {}
    for path in paths:
        try:
            with path.open(newline="") as f:
                rows = list(csv.DictReader(f))
        except (OSError, csv.Error):
            continue
        for row in rows:
            step = _float(row.get("step"))
            for key, text in row.items():
                if key in ("step", "epoch") or key is None:
                    continue
                value = _float(text)
                if value is None:
                    continue
                last[key] = value
                if step is not None:
                    curves.setdefault(key, []).append((step, value))
    return curves, last


def test_metrics_from(values: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """``{dataset: {metric: value}}`` from flat ``test/<dataset>/<metric>`` keys (CSV columns, wandb summary)."""
    out: dict[str, dict[str, float]] = {}
    for key, value in values.items():
        match = _TEST_KEY.match(str(key))
        if match and match.group(2) in METRICS and isinstance(value, (int, float)):
            out.setdefault(match.group(1), {})[match.group(2)] = float(value)
    return out


def _leveldb_records(data: bytes) -> Iterator[bytes]:
    """Payloads of a LevelDB-style log (wandb's ``.wandb`` format: 7-byte header, 32 KiB blocks, chunked records)."""
    block, pos, pending = 32768, 7, b""
    while pos + 7 <= len(data):
        left = block - pos % block
        if left < 7:  # the block's tail is zero padding
            pos += left
            continue
        _crc, length, kind = struct.unpack_from("<IHB", data, pos)
        chunk = data[pos + 7:pos + 7 + length]
        pos += 7 + length
        if kind == 1:  # full
            yield chunk
        elif kind == 2:  # first
            pending = chunk
        elif kind == 3:  # middle
            pending += chunk
        elif kind == 4:  # last
            yield pending + chunk
            pending = b""
        else:
            return


def _read_wandb_log(path: Path, info: WandbInfo) -> None:
    """Fill ``info`` from a ``run-*.wandb`` file with wandb's own protobuf classes; silently partial on a new format."""
    try:
        from wandb.proto import wandb_internal_pb2 as pb
    except Exception:  # noqa: BLE001 - wandb absent or changed: the other sources remain
        return
    data = path.read_bytes()
    if not data.startswith(b":W&B"):
        return
    history: dict[str, Any] = {}
    for payload in _leveldb_records(data):
        record = pb.Record()
        try:
            record.ParseFromString(payload)
        except Exception:  # noqa: BLE001 - a torn last record of a killed run
            continue
        kind = record.WhichOneof("record_type")
        if kind == "run":
            run = record.run
            info.group = run.run_group or info.group
            info.job_type = run.job_type or info.job_type
            info.tags = list(run.tags) or info.tags
            info.name = run.display_name or info.name
        elif kind == "history":
            for item in record.history.item:
                key = item.key or "/".join(item.nested_key)
                try:
                    history[key] = json.loads(item.value_json)
                except ValueError:
                    continue
        elif kind == "summary":
            for item in record.summary.update:
                key = item.key or "/".join(item.nested_key)
                try:
                    info.summary[key] = json.loads(item.value_json)
                except ValueError:
                    continue
        elif kind == "exit":
            info.exit_code = int(record.exit.exit_code)
    # The summary defaults to each key's last logged value (what wandb shows after a sync).
    info.summary = {**history, **info.summary}


def read_wandb(run_dir: Path) -> WandbInfo | None:
    """The newest offline (or synced) wandb run inside ``<run>/wandb/``, or None."""
    candidates = sorted((run_dir / "wandb").glob("*run-*"), key=lambda p: p.name)
    candidates = [p for p in candidates if p.is_dir() and not p.is_symlink()]
    if not candidates:
        return None
    folder = candidates[-1]
    info = WandbInfo(path=folder)
    logs = sorted(folder.glob("run-*.wandb"))
    if logs:
        try:
            _read_wandb_log(logs[-1], info)
        except OSError:
            pass
    summary = folder / "files" / "wandb-summary.json"
    if summary.is_file():
        try:
            info.summary.update(json.loads(summary.read_text()))
        except (OSError, ValueError):
            pass
    return info


def newest_images(run_dir: Path) -> dict[str, Path]:
    """Dataset -> the figure of the latest epoch among ``vis/epochNNN_<dataset>.png`` (other PNGs: by file stem)."""
    best: dict[str, tuple[int, Path]] = {}
    for png in sorted((run_dir / "vis").glob("*.png")):
        match = _VIS_NAME.match(png.name)
        epoch, name = (int(match.group(1)), match.group(2)) if match else (-1, png.stem)
        if name not in best or epoch >= best[name][0]:
            best[name] = (epoch, png)
    return {name: path for name, (_, path) in sorted(best.items())}


def _why_not_finished(run_dir: Path, config: Mapping[str, Any], wandb: WandbInfo | None,
                      curves: Mapping[str, list[tuple[float, float]]]) -> tuple[str, str]:
    """(status, reason) of a run without test metrics, from the evidence its folder holds."""
    notes: list[str] = []
    failed = False
    if wandb is not None and wandb.exit_code not in (None, 0):
        failed = True
        notes.append(f"wandb recorded exit code {wandb.exit_code}")
    for log in sorted(run_dir.glob("*.log")):
        try:
            text = log.read_text(errors="replace")
        except OSError:
            continue
        if "Traceback (most recent call last)" in text or "[ERROR]" in text:
            failed = True
            notes.append(f"an error in {log.name}")
    epochs = sorted(int(m.group(1)) for p in (run_dir / "checkpoints").glob("*.ckpt")
                    if (m := _EPOCH_CKPT.match(p.name)))
    max_epochs = (config.get("trainer") or {}).get("max_epochs")
    if epochs:
        notes.append(f"last epoch checkpoint {epochs[-1] + 1} of {max_epochs}")
    elif (run_dir / "checkpoints" / "last.ckpt").is_file():
        notes.append(f"a step checkpoint (last.ckpt) but no completed epoch of {max_epochs}")
    else:
        notes.append("no checkpoint")
    steps = [s for values in curves.values() for s, _ in values]
    if steps:
        notes.append(f"logged up to step {int(max(steps))}")
    try:
        newest = max(p.stat().st_mtime for p in run_dir.rglob("*") if p.is_file())
    except ValueError:
        newest = 0.0
    if not failed and time.time() - newest < RECENT_S:
        notes.append("files changed in the last 15 min: may still be running")
    return (FAILED if failed else UNFINISHED), "no test metrics (no metrics.json, no test values in the logs); " + \
        "; ".join(notes)


def read_run(run_dir: str | os.PathLike, references: Mapping[str, Mapping[str, Any]] | None = None) -> RunRecord:
    """Everything the report needs from one run folder (``references``: :func:`builtin_variant_models`)."""
    path = Path(run_dir)
    config = _read_run_config(path / RUN_CONFIG) or {}
    curves, last = read_csv_logs(csv_logs(path))
    wandb = read_wandb(path)
    record = RunRecord(path=path, config=config, status=UNFINISHED, curves=curves, images=newest_images(path),
                       wandb=wandb, variant_row=run_variant(config, references) if config else "")
    if (path / TIMING_FILE).is_file():
        try:
            record.timing = dict(json.loads((path / TIMING_FILE).read_text()))
        except (OSError, ValueError):
            pass

    if (path / BASELINE_FILE).is_file():
        try:
            doc = json.loads((path / BASELINE_FILE).read_text())
            record.baseline = {str(d): {str(k): float(v) for k, v in vals.items()} for d, vals in dict(doc).items()}
        except (OSError, ValueError, TypeError, AttributeError):
            pass  # the reference is optional; the run's own metrics still count

    metrics: dict[str, dict[str, float]] = {}
    if (path / METRICS_FILE).is_file():
        try:
            doc = json.loads((path / METRICS_FILE).read_text())
            metrics = {str(d): {str(k): float(v) for k, v in vals.items()} for d, vals in dict(doc).items()}
            record.metrics_source = METRICS_FILE
        except (OSError, ValueError, TypeError, AttributeError) as err:
            record.status, record.reason = FAILED, f"{METRICS_FILE} unreadable: {err}"
            return record
    if not metrics and test_metrics_from(last):
        metrics, record.metrics_source = test_metrics_from(last), "csv"
    if not metrics and wandb is not None and test_metrics_from(wandb.summary):
        metrics, record.metrics_source = test_metrics_from(wandb.summary), "wandb"

    if metrics:
        record.metrics = metrics
        bad = [f"{d}/{k}" for d, vals in metrics.items() for k, v in vals.items() if not math.isfinite(v)]
        if bad:
            record.status, record.reason = FAILED, f"non-finite test metrics: {', '.join(bad)}"
        else:
            record.status = FINISHED
            if record.metrics_source != METRICS_FILE:
                record.reason = f"no {METRICS_FILE}; test metrics read from the {record.metrics_source} log"
    elif record.metrics_source == METRICS_FILE:
        record.status, record.reason = UNTESTED, f"{METRICS_FILE} is empty (run with test=false or no test sets)"
    else:
        record.status, record.reason = _why_not_finished(path, config, wandb, curves)
    return record


def collect(paths: Iterable[str | os.PathLike]) -> list[RunRecord]:
    """The records of every run folder at or below ``paths``."""
    return scan(paths)[0]


def scan(paths: Iterable[str | os.PathLike]) -> tuple[list[RunRecord], list[Unreadable]]:
    """The records of every run folder at or below ``paths``, and the folders whose config cannot be read."""
    dirs, unreadable = scan_run_dirs(paths)
    references = builtin_variant_models() if dirs else {}
    return [read_run(p, references) for p in dirs], unreadable
