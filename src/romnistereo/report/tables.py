"""The paper's two tables (Table III ablation, Table IV main comparison) filled with our runs, beside its numbers.

Rows are identified from the run configs (variant, C = ``model.base_channel``, stage); a cell's value is the mean
over the finished runs of that row (seeds), with their count. The paper's numbers ship with the package
(``paper_results.csv``, long form ``table,method,setting,dataset,metric,value``). Every difference is
``ours - paper``; all metrics are errors, so a negative difference is better than the paper. A difference is given
only for rows whose runs all record ``recipe: {paper: true}`` in their config (data, epochs, validation frames,
iterations as the paper's); other rows name their deviations instead, and stand beside the paper's numbers.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from romnistereo.report.collect import RunRecord

DATASETS = ("omnithings", "omnihouse", "sunny", "cloudy", "sunset")
DATASET_TITLES = {"omnithings": "OmniThings", "omnihouse": "OmniHouse", "sunny": "Sunny", "cloudy": "Cloudy",
                  "sunset": "Sunset"}
MAIN_METRICS = (">1", ">3", ">5", "MAE", "RMS")
ABLATION_DATASETS = ("omnithings", "omnihouse", "sunny")
ABLATION_METRICS = (">1", "MAE")
#: conf/variant name -> the row title of Table III, in the paper's order.
VARIANTS = (("interleaving", "opposite interleaving"), ("all_weighting", "all-weighting"),
            ("no_grid_embedding", "w/o grid embedding"), ("zero_context", "w/o adaptive context"),
            ("full", "full model"))
CHANNELS = (4, 8, 32, 64)
STAGES = ("pretrain", "finetune")
RUNTIME_METRIC = "runtime_s_1080ti"
PAPER_MACHINE = "NVIDIA GTX 1080 Ti"
ABLATION, MAIN = "ablation", "main"

#: Config keys that legitimately differ between the runs of one table (the swept keys and per-run bookkeeping).
IGNORED_KEYS = ("variant", "variant_detail", "model.base_channel", "stage",
                "seed", "data.seed", "paths", "task_name", "group", "tags",
                "lineage", "run_name", "code", "resume", "resumes", "overwrite", "init_from",
                # derived from trainer / data / module keys, which warn themselves; a row names its deviations
                "recipe",
                # the wandb logger's copies of run_name / tags / group / stage
                "logger.wandb.name", "logger.wandb.tags", "logger.wandb.group", "logger.wandb.job_type")
#: ... and what a variant implies (ablation table).
VARIANT_KEYS = ("model.volume_generator", "model.context")
#: ... and what the stage implies (main table: pretrain on OmniThings 30 epochs vs finetune on OmniHouse+Sunny 15;
#: the synthetic profile sets each stage's steps and warm-up).
STAGE_KEYS = ("data.train_sets", "data.val_mode", "trainer.max_epochs", "trainer.max_steps", "module.pct_start")


@dataclass(frozen=True)
class PaperValue:
    """One number of the paper (``paper_results.csv``)."""

    table: str
    method: str
    setting: str
    dataset: str
    metric: str
    value: float


def load_paper_results() -> list[PaperValue]:
    """Every number of the paper's tables, from the packaged ``paper_results.csv``."""
    text = resources.files("romnistereo.report").joinpath("paper_results.csv").read_text(encoding="utf-8")
    return [PaperValue(r["table"], r["method"], r["setting"], r["dataset"], r["metric"], float(r["value"]))
            for r in csv.DictReader(io.StringIO(text))]


def paper_index(values: Iterable[PaperValue]) -> dict[tuple[str, str, str, str], float]:
    """(table, method, dataset, metric) -> value."""
    return {(v.table, v.method, v.dataset, v.metric): v.value for v in values}


def main_method(channels: int, stage: str) -> str:
    """The paper's method name of one main-table row: ``RomniStereo_4``, ``RomniStereo_4-ft``."""
    return f"RomniStereo_{channels}" + ("-ft" if stage == "finetune" else "")


@dataclass
class Cell:
    """Our mean over ``n`` finished runs, the paper's value, and ``ours - paper`` when the runs followed its recipe."""

    values: list[float] = field(default_factory=list)
    paper: float | None = None
    #: Whether every run behind the cell followed the paper's recipe (only then is ``ours - paper`` like with like).
    paper_recipe: bool = False

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def ours(self) -> float | None:
        return sum(self.values) / len(self.values) if self.values else None

    @property
    def std(self) -> float | None:
        if len(self.values) < 2:
            return None
        mean = sum(self.values) / len(self.values)
        return math.sqrt(sum((v - mean) ** 2 for v in self.values) / (len(self.values) - 1))

    @property
    def diff(self) -> float | None:
        ours = self.ours
        if ours is None or self.paper is None or not self.paper_recipe:
            return None
        return ours - self.paper


@dataclass
class Runtime:
    """Our measured seconds per frame (median of each run's test phase, mean over runs) and the paper's."""

    values: list[float] = field(default_factory=list)
    devices: list[str] = field(default_factory=list)
    paper: float | None = None

    @property
    def ours(self) -> float | None:
        return sum(self.values) / len(self.values) if self.values else None

    @property
    def machine(self) -> str:
        return "; ".join(dict.fromkeys(self.devices)) or "-"


@dataclass
class Row:
    """One row of a table: its key (variant, or (C, stage)), the paper's title, cells and the runs behind them."""

    key: str
    title: str
    paper_method: str
    cells: dict[tuple[str, str], Cell]
    runtime: Runtime
    runs: list[RunRecord] = field(default_factory=list)
    not_finished: list[RunRecord] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.runs)

    @property
    def paper_recipe(self) -> bool:
        """Whether the row has finished runs and every one of them followed the paper's recipe."""
        return bool(self.runs) and all(r.paper_recipe for r in self.runs)

    @property
    def deviations(self) -> list[str]:
        """The deviations from the paper's recipe that the row's finished runs record, each once."""
        return list(dict.fromkeys(d for r in self.runs if not r.paper_recipe for d in r.deviations))


@dataclass
class Table:
    """A filled table in the paper's layout, with the warnings about the runs behind it."""

    name: str
    title: str
    columns: list[tuple[str, str]]
    rows: list[Row]
    warnings: list[str] = field(default_factory=list)
    sections: dict[str, str] = field(default_factory=dict)  # row key -> section title starting there

    @property
    def runs(self) -> list[RunRecord]:
        return [r for row in self.rows for r in [*row.runs, *row.not_finished]]


# -- which run goes where ----------------------------------------------------------------------------------------


def table_of(run: RunRecord) -> str | None:
    """``ablation``, ``main`` or None for a run that fits neither table.

    A run of a sweep goes to that sweep's table (``group`` ablation / main_table*); any other run by its config:
    a non-full model (a built-in variant or a custom one) at C = 4 after pretraining -> ablation, the full model
    -> main table.
    """
    group = str(run.group or "")
    if group == "ablation":
        return ABLATION
    if group.startswith("main_table"):
        return MAIN
    if run.variant == "full":
        return MAIN if run.base_channel in CHANNELS and run.stage in STAGES else None
    if run.base_channel == 4 and run.stage == "pretrain":
        return ABLATION  # a built-in variant's row, or a row of its own for any other model
    return None


def _fill(row: Row, runs: Sequence[RunRecord]) -> None:
    for run in runs:
        if not run.finished:
            row.not_finished.append(run)
            continue
        row.runs.append(run)
        for (dataset, metric), cell in row.cells.items():
            value = run.metrics.get(dataset, {}).get(metric)
            if value is not None:
                cell.values.append(value)
        seconds = run.timing.get("seconds_per_frame_median")
        if isinstance(seconds, (int, float)) and math.isfinite(seconds):
            row.runtime.values.append(float(seconds))
            row.runtime.devices.append(str(run.timing.get("device") or "?"))
    for cell in row.cells.values():
        cell.paper_recipe = row.paper_recipe


def build_ablation(runs: Sequence[RunRecord], paper: Mapping[tuple[str, str, str, str], float]) -> Table:
    """Table III: the five variants (C = 4, pretrained on OmniThings) x {OmniThings, OmniHouse, Sunny} x {>1, MAE}."""
    columns = [(d, m) for d in ABLATION_DATASETS for m in ABLATION_METRICS]
    mine = [r for r in runs if table_of(r) == ABLATION]
    rows = []
    # The paper's five rows, then one row per other model (a custom generator / context), never pooled with them.
    others = list(dict.fromkeys(r.variant for r in mine if r.variant not in dict(VARIANTS)))
    for key, title in [*VARIANTS, *((v, v) for v in others)]:
        row = Row(key, title, title, {c: Cell(paper=paper.get((ABLATION, title, *c))) for c in columns},
                  Runtime())
        _fill(row, [r for r in mine if r.variant == key])
        rows.append(row)
    table = Table(ABLATION, "Ablation study (Table III): C = 4, trained on OmniThings", columns, rows)
    table.warnings += list(config_warnings(table.runs, [*IGNORED_KEYS, *VARIANT_KEYS], "ablation table").values())
    table.warnings += _common_warnings(table.runs, "ablation table", expect_c=4)
    return table


def build_main(runs: Sequence[RunRecord], paper: Mapping[tuple[str, str, str, str], float]) -> Table:
    """Table IV: RomniStereo_C (C = 4, 8, 32, 64), pretrained and fine-tuned, on five datasets x five metrics."""
    columns = [(d, m) for d in DATASETS for m in MAIN_METRICS]
    mine = [r for r in runs if table_of(r) == MAIN]
    rows, sections = [], {}
    for stage in STAGES:
        for channels in CHANNELS:
            method = main_method(channels, stage)
            row = Row(f"C{channels}-{stage}", f"RomniStereo_{channels}" + ("-ft" if stage == "finetune" else ""),
                      method, {c: Cell(paper=paper.get((MAIN, method, *c))) for c in columns},
                      Runtime(paper=paper.get((MAIN, method, "", RUNTIME_METRIC))))
            _fill(row, [r for r in mine if r.base_channel == channels and r.stage == stage])
            rows.append(row)
        sections[f"C{CHANNELS[0]}-{stage}"] = ("Trained on OmniThings only" if stage == "pretrain"
                                               else "Finetuned on OmniHouse and Sunny")
    table = Table(MAIN, "Quantitative comparison (Table IV): RomniStereo_C", columns, rows, sections=sections)
    strays = [r for r in mine if r.base_channel not in CHANNELS or r.stage not in STAGES or r.variant != "full"]
    table.warnings += [f"main table: {r.path}: {r.label} is none of its rows; left out" for r in strays]
    # Within a stage everything but C must agree; across stages also what the stage implies may differ.
    found: dict[str, str] = {}
    for stage in STAGES:
        stage_runs = [r for r in table.runs if r.stage == stage]
        for key, text in config_warnings(stage_runs, IGNORED_KEYS, f"main table ({stage})").items():
            found.setdefault(key, text)
    for key, text in config_warnings(table.runs, [*IGNORED_KEYS, *STAGE_KEYS], "main table (all rows)").items():
        found.setdefault(key, text)
    table.warnings += list(found.values())
    table.warnings += _common_warnings(table.runs, "main table")
    return table


def build_tables(runs: Sequence[RunRecord], paper: Mapping[tuple[str, str, str, str], float] | None = None
                 ) -> list[Table]:
    """The ablation table and the main table from the collected runs."""
    paper = paper if paper is not None else paper_index(load_paper_results())
    return [build_ablation(runs, paper), build_main(runs, paper)]


# -- consistency checks ---------------------------------------------------------------------------------------------


def _flatten(doc: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(doc, Mapping):
        out: dict[str, Any] = {}
        for key, value in doc.items():
            out.update(_flatten(value, f"{prefix}{key}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: doc}


def _ignored(key: str, ignore: Sequence[str]) -> bool:
    return any(key == p or key.startswith(p + ".") for p in ignore)


def _normalised(run: RunRecord) -> dict[str, str]:
    """The run's flattened config with its own folders replaced by placeholders (they always differ)."""
    paths = run.config.get("paths") or {}
    swaps = [(str(paths[k]), f"<{k}>") for k in ("run_dir", "runs_dir", "data_root", "cache_dir") if paths.get(k)]
    swaps.append((str(run.path), "<run_dir>"))
    out = {}
    for key, value in _flatten(run.config).items():
        text = json.dumps(value, sort_keys=True, default=str)
        for old, new in sorted(swaps, key=lambda s: -len(s[0])):
            text = text.replace(old, new)
        out[key] = text
    return out


def config_differences(runs: Sequence[RunRecord], ignore: Sequence[str]) -> dict[str, dict[str, list[RunRecord]]]:
    """Config key -> {value: runs} for every key (outside ``ignore``) whose value is not the same in all runs."""
    flat = [(_normalised(r), r) for r in runs]
    keys = sorted({k for f, _ in flat for k in f if not _ignored(k, ignore)})
    diffs: dict[str, dict[str, list[RunRecord]]] = {}
    for key in keys:
        by_value: dict[str, list[RunRecord]] = {}
        for f, run in flat:
            by_value.setdefault(f.get(key, "<absent>"), []).append(run)
        if len(by_value) > 1:
            diffs[key] = by_value
    return diffs


def config_warnings(runs: Sequence[RunRecord], ignore: Sequence[str], where: str) -> dict[str, str]:
    """Config key -> a warning, for every key that differs between the runs of one table beyond the swept keys."""
    out = {}
    for key, by_value in config_differences(runs, ignore).items():
        parts = [f"{value} ({len(rs)} run{'s' if len(rs) > 1 else ''}: {', '.join(_short(r) for r in rs[:3])}"
                 f"{', ...' if len(rs) > 3 else ''})" for value, rs in by_value.items()]
        out[key] = f"{where}: runs differ in config key {key}: " + " vs ".join(parts)
    return out


def _short(run: RunRecord) -> str:
    return "/".join(run.path.parts[-3:])


def _common_warnings(runs: Sequence[RunRecord], where: str, expect_c: int | None = None) -> list[str]:
    out = []
    versions: dict[str, list[RunRecord]] = {}
    for run in runs:
        versions.setdefault(run.code, []).append(run)
    if len(versions) > 1:
        out.append(f"{where}: runs come from different code versions: " + ", ".join(
            f"{v} ({len(rs)} run{'s' if len(rs) > 1 else ''})" for v, rs in versions.items()))
    dirty = [r for r in runs if r.code.endswith("+dirty")]
    if dirty:
        out.append(f"{where}: {len(dirty)} run(s) were made from a checkout with uncommitted changes (+dirty)")
    for run in runs:
        recorded = run.config.get("variant")
        if recorded and recorded != run.variant and not (recorded == "custom" and run.variant.startswith("custom")):
            out.append(f"{where}: {run.path}: variant key says {recorded!r} but the model settings "
                       f"are those of {run.variant!r}; it is reported as {run.variant!r}")
        if expect_c is not None and run.base_channel != expect_c:
            out.append(f"{where}: {run.path}: C = {run.base_channel}, the paper's ablation uses C = {expect_c}")
    return out


# -- rendering -------------------------------------------------------------------------------------------------------


def fmt(value: float | None, signed: bool = False) -> str:
    """Two decimals as in the paper; ``-`` for a missing value."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:+.2f}" if signed else f"{value:.2f}"


def ours_text(cell: Cell) -> str:
    """Our value, with the number of runs averaged when more than one."""
    if cell.ours is None:
        return "-"
    return fmt(cell.ours) + (f" (n={cell.n})" if cell.n > 1 else "")


def deviations_text(row: Row) -> str:
    """The deviations from the paper's recipe of a row's runs, for the line that replaces ``ours - paper``."""
    return "; ".join(row.deviations) or "-"


def runtime_texts(row: Row) -> tuple[str, str]:
    """(ours with the machine it was measured on, the paper's with its machine)."""
    rt = row.runtime
    ours = f"{rt.ours:.3f} s ({rt.machine})" if rt.ours is not None else "-"
    paper = f"{rt.paper:.2f} s ({PAPER_MACHINE})" if rt.paper is not None else "-"
    return ours, paper


def table_parts(table: Table) -> list[tuple[list[tuple[str, str]], bool]]:
    """The paper's split of a table: (columns, with run time) per part.

    The main table is two tables in the paper: OmniThings + OmniHouse with the run time, then Sunny, Cloudy, Sunset.
    """
    if table.name != MAIN:
        return [(table.columns, False)]
    top = [c for c in table.columns if c[0] in ("omnithings", "omnihouse")]
    return [(top, True), ([c for c in table.columns if c not in top], False)]


def row_status(row: Row) -> str:
    """``<finished runs>`` and, when some are not finished, how many."""
    return f"{row.n}" + (f" (+{len(row.not_finished)} not finished)" if row.not_finished else "")


def table_markdown(table: Table) -> str:
    """The table in Markdown, in the paper's layout: per row three lines, ours (n runs), paper, ours - paper."""
    lines = [f"### {table.title}", ""]
    for columns, runtime in table_parts(table):
        header = ["", "runs", *(f"{DATASET_TITLES.get(d, d)} {m}" for d, m in columns),
                  *(["run time / frame"] if runtime else [])]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for row in table.rows:
            if row.key in table.sections:
                lines.append(f"| *{table.sections[row.key]}* |" + " |" * (len(header) - 1))
            ours_rt, paper_rt = runtime_texts(row)
            lines.append("| " + " | ".join([f"**{row.title}** (ours)", row_status(row),
                                             *(ours_text(row.cells[c]) for c in columns),
                                             *([ours_rt] if runtime else [])]) + " |")
            lines.append("| " + " | ".join(["paper", "", *(fmt(row.cells[c].paper) for c in columns),
                                             *([paper_rt] if runtime else [])]) + " |")
            if row.runs and not row.paper_recipe:
                lines.append("| " + " | ".join(["not the paper's recipe", "", deviations_text(row),
                                                 *([""] * (len(columns) - 1 + (1 if runtime else 0)))]) + " |")
            else:
                lines.append("| " + " | ".join(["ours - paper", "", *(fmt(row.cells[c].diff, True) for c in columns),
                                                 *([""] if runtime else [])]) + " |")
        lines.append("")
    lines.append("Values in % of N (the paper's metrics); ours - paper < 0 is better than the paper. "
                 "(n=k): mean over k finished runs (seeds); failed or unfinished runs are not averaged in. "
                 "ours - paper only for rows whose runs record the paper's recipe; other rows name their deviations, "
                 "and what carries across data is the ordering of the rows.")
    if table.name == MAIN:
        lines.append(f"Run time: our median seconds per frame of the test phase on the machine named; the paper's "
                     f"on an {PAPER_MACHINE}.")
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    return (text.replace("\\", "\\textbackslash{}").replace("_", "\\_").replace("%", "\\%").replace("&", "\\&")
            .replace("#", "\\#").replace(">", "\\textgreater{}"))


def table_latex(table: Table) -> str:
    """The table as LaTeX ``tabular`` s (booktabs) in the paper's layout: per row ours, paper and the difference."""
    out = [f"% {table.title} -- generated by romni-report; Delta = ours - paper (negative: better than the paper)"]
    for columns, runtime in table_parts(table):
        datasets = list(dict.fromkeys(d for d, _ in columns))
        per = len(columns) // len(datasets)
        spec = "l|" + "|".join("r" * per for _ in datasets) + ("|r" if runtime else "")
        heads = [f"\\multicolumn{{{per}}}{{c{'|' if i < len(datasets) - 1 or runtime else ''}}}"
                 f"{{{DATASET_TITLES.get(d, d)}}}" for i, d in enumerate(datasets)]
        out += [f"\\begin{{tabular}}{{{spec}}}", "\\toprule",
                "Dataset & " + " & ".join(heads) + (" & Run time (s)" if runtime else "") + " \\\\",
                "Metric & " + " & ".join(_tex(m) for _, m in columns) + (" & " if runtime else "") + " \\\\",
                "\\midrule"]
        ncols = 1 + len(columns) + (1 if runtime else 0)
        for row in table.rows:
            if row.key in table.sections:
                out.append(f"\\multicolumn{{{ncols}}}{{l}}{{\\it {_tex(table.sections[row.key])}}} \\\\")
            label = _tex(row.title) + (f" (ours, n={row.n})" if row.n != 1 else " (ours)")
            rt = row.runtime
            out.append(label + " & " + " & ".join(fmt(row.cells[c].ours) for c in columns)
                       + (f" & {fmt(rt.ours)}" if runtime else "") + " \\\\")
            out.append("\\quad paper & " + " & ".join(fmt(row.cells[c].paper) for c in columns)
                       + (f" & {fmt(rt.paper)}" if runtime else "") + " \\\\")
            if row.runs and not row.paper_recipe:
                out.append(f"\\quad not the paper's recipe & \\multicolumn{{{ncols - 1}}}{{l}}"
                           f"{{{_tex(deviations_text(row))}}} \\\\")
            else:
                out.append("\\quad $\\Delta$ & " + " & ".join(fmt(row.cells[c].diff, True) for c in columns)
                           + (" & " if runtime else "") + " \\\\")
            out.append("\\midrule" if row is not table.rows[-1] else "\\bottomrule")
        out += ["\\end{tabular}", ""]
    if table.name == MAIN:
        machines = sorted({d for row in table.rows for d in row.runtime.devices})
        out.append(f"% Run time: ours on {', '.join(machines) or '-'}; the paper's on an {PAPER_MACHINE}.")
    return "\n".join(out) + "\n"


def runs_markdown(runs: Sequence[RunRecord]) -> str:
    """Every run found, its status and, for a run that did not finish, why."""
    lines = ["| status | table | run | variant | C | stage | seed | metrics from | note |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run in runs:
        lines.append(f"| {run.status} | {table_of(run) or '-'} | `{run.path}` | {run.variant} | {run.base_channel} "
                     f"| {run.stage} | {run.seed} | {run.metrics_source or '-'} | {run.reason.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def report_markdown(runs: Sequence[RunRecord], tables: Sequence[Table], title: str,
                    sections: Sequence[tuple[str, Sequence[Table]]] | None = None, warnings: Sequence[str] = (),
                    unreadable: Sequence[tuple[str, str]] = (), sanity: Sequence[str] = (),
                    statistics: Sequence[str] = ()) -> str:
    """The whole report in Markdown: counts, sanity flags, warnings, the statistics, the tables, the run list.

    ``sections``: (title, tables) per recipe group when the runs follow several recipes (then ``tables`` is
    unused); ``warnings``: the report's own (several recipes, unreadable folders, the statistics'); ``unreadable``:
    (folder, why); ``sanity``: one line per run or row not better than the constant predictor; ``statistics``:
    Markdown blocks (the ablation's verdicts) placed before the tables.
    """
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.status] = counts.get(run.status, 0) + 1
    parts = [f"# {title}", "", f"{len(runs)} run folders: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())),
             ""]
    groups = list(sections) if sections else [("", tables)]
    if sanity:
        parts += ["## Not better than the constant predictor", "", *(f"- {s}" for s in sanity), ""]
    found = [*warnings, *(w for _, group in groups for t in group for w in t.warnings)]
    if found:
        parts += ["## Warnings", "", *(f"- {w}" for w in found), ""]
    if unreadable:
        parts += ["## Unreadable run folders", "", *(f"- `{path}`: {why}" for path, why in unreadable), ""]
    if statistics:
        parts += ["## Statistics", "", *statistics, ""]
    for heading, group in groups:
        if heading:
            parts += [f"## {heading}", ""]
        for table in group:
            parts += [table_markdown(table), ""]
    parts += ["## Runs", "", runs_markdown(runs)]
    return "\n".join(parts)
