"""romni-report on hand-made run folders: cells, paper numbers, differences, failed runs, config warnings."""

from __future__ import annotations

import csv
import json
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from romnistereo.report import collect as collect_mod
from romnistereo.report.cli import ReportError, build_report, main
from romnistereo.report.collect import FAILED, FINISHED, UNFINISHED, collect, find_run_dirs, infer_variant
from romnistereo.report.tables import (
    DATASETS,
    MAIN_METRICS,
    build_tables,
    load_paper_results,
    paper_index,
    table_latex,
    table_markdown,
)

from conftest import VARIANT_MODELS


#: The ``recipe`` key of a run that follows the paper's recipe (only such runs get an ``ours - paper`` difference).
PAPER_RECIPE: dict[str, Any] = {"paper": True, "deviations": []}


def run_config(run_dir: Path, variant: str, channels: int, stage: str, group: str, seed: int = 0,
               lr: float = 5e-4, commit: str = "a" * 40, recipe: dict[str, Any] | None = PAPER_RECIPE
               ) -> dict[str, Any]:
    """A saved config as romni-train writes it (the keys the report reads, plus a few that must not matter).

    ``recipe=None`` leaves the key out, as in runs saved before runs recorded their recipe.
    """
    generator, context = VARIANT_MODELS[variant]
    extra = {} if recipe is None else {"recipe": recipe}
    return {**extra,
        "task_name": f"{group}_{stage}_C{channels}", "seed": seed, "stage": stage, "group": group, "variant": variant,
        "run_name": f"{group}-{variant}-C{channels}", "tags": [group, variant, f"C={channels}", stage],
        "init_from": f"latest:{group}_pretrain_C{channels}" if stage == "finetune" else None,
        "model": {"_target_": "romnistereo.model.RomniStereo", "base_channel": channels, "iters": 12,
                  "volume_generator": generator, "context": {"_target_": f"romnistereo.model.{context}",
                                                             "_partial_": True}},
        "data": {"train_sets": ["omnithings"] if stage == "pretrain" else ["omnihouse", "sunny"],
                 "test_sets": list(DATASETS), "seed": seed, "cache_dir": "/cache"},
        "module": {"lr": lr, "weight_decay": 1e-5},
        "trainer": {"max_epochs": 30 if stage == "pretrain" else 15, "default_root_dir": str(run_dir)},
        "logger": {"wandb": {"name": f"{group}-{variant}", "tags": [variant], "group": group, "job_type": stage,
                             "save_dir": str(run_dir)}},
        "paths": {"run_dir": str(run_dir), "runs_dir": str(run_dir.parent)},
        "code": {"version": "0.1.0", "git_commit": commit, "git_dirty": False},
    }


def metrics_for(base: float) -> dict[str, dict[str, float]]:
    """Distinct, recognisable numbers: dataset d, metric m -> base + 10 d + m (as in DATASETS, MAIN_METRICS)."""
    return {d: {m: base + 10 * i + j for j, m in enumerate(MAIN_METRICS)} for i, d in enumerate(DATASETS)}


def make_run(root: Path, name: str, variant: str = "full", channels: int = 4, stage: str = "pretrain",
             group: str = "ablation", metrics: dict[str, dict[str, float]] | None = None, seed: int = 0,
             lr: float = 5e-4, commit: str = "a" * 40, timing: float | None = 0.5,
             vis: bool = False, epochs_done: int = 2, recipe: dict[str, Any] | None = PAPER_RECIPE,
             baseline: dict[str, dict[str, float]] | None = None) -> Path:
    """A run folder: config.yaml, csv/metrics.csv, checkpoints/, and metrics.json + timing.json when finished."""
    run = root / name
    (run / "csv").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    (run / "config.yaml").write_text(yaml.safe_dump(run_config(run, variant, channels, stage, group, seed, lr,
                                                               commit, recipe)))
    with (run / "csv" / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["epoch", "step", "train/loss", "val/MAE", "val/omnithings/MAE"])
        for step in range(1, 5 * epochs_done + 1):
            writer.writerow([step // 5, step, 10.0 / step, "", ""])
            if step % 5 == 0:
                writer.writerow([step // 5, step, "", 5.0 / step, 5.0 / step])
    for epoch in range(epochs_done):
        (run / "checkpoints" / f"epoch{epoch:03d}.ckpt").write_bytes(b"x")
    if metrics is not None:
        (run / "metrics.json").write_text(json.dumps(metrics))
        if baseline is not None:
            (run / "baseline_metrics.json").write_text(json.dumps(baseline))
        if timing is not None:
            (run / "timing.json").write_text(json.dumps({"seconds_per_frame_median": timing, "frames_timed": 9,
                                                         "device": "Test CPU, 2 threads", "iters": 12}))
    if vis:
        import cv2

        (run / "vis").mkdir()
        image = np.zeros((20, 40, 3), np.uint8)
        image[:, :20] = (0, 128, 255)
        cv2.imwrite(str(run / "vis" / "epoch000_omnithings.png"), image)
        cv2.imwrite(str(run / "vis" / "epoch001_omnithings.png"), image[:, ::-1].copy())
    return run


def make_ablation(root: Path) -> dict[str, Path]:
    """Five variants (one value base each), a second seed of the full model, and two runs that did not finish."""
    runs = {}
    for i, variant in enumerate(VARIANT_MODELS):
        runs[variant] = make_run(root, f"ablation/{i}", variant, metrics=metrics_for(100.0 * (i + 1)), vis=True)
    runs["full_seed1"] = make_run(root, "ablation/5", "full", metrics=metrics_for(510.0), seed=1)
    runs["full_unfinished"] = make_run(root, "ablation/6", "full", seed=2, epochs_done=3)
    runs["full_nan"] = make_run(root, "ablation/7", "full", seed=3,
                                metrics={"omnithings": {">1": float("nan"), "MAE": 1.0}})
    return runs


def make_main(root: Path) -> dict[str, Path]:
    """C in {4, 32} x {pretrain, finetune}, finished, tested on all five datasets."""
    runs = {}
    for k, (channels, stage) in enumerate([(4, "pretrain"), (32, "pretrain"), (4, "finetune"), (32, "finetune")]):
        runs[f"C{channels}-{stage}"] = make_run(root, f"main_table_{stage}_C{channels}/multirun/t/{k}", "full",
                                                channels, stage, "main_table", metrics=metrics_for(1000.0 * (k + 1)),
                                                timing=0.25 * (k + 1))
    return runs


def cell(table: Any, row_key: str, dataset: str, metric: str) -> Any:
    row = next(r for r in table.rows if r.key == row_key)
    return row.cells[(dataset, metric)]


def test_paper_numbers_ship_with_the_package() -> None:
    paper = paper_index(load_paper_results())
    assert paper[("ablation", "full model", "omnithings", ">1")] == 35.61
    assert paper[("ablation", "opposite interleaving", "sunny", "MAE")] == 1.22
    assert paper[("main", "RomniStereo_64-ft", "sunset", "RMS")] == 1.49
    assert paper[("main", "RomniStereo_32", "", "runtime_s_1080ti")] == 0.21
    assert len(load_paper_results()) == 497


def test_ablation_cells_sit_beside_the_paper(tmp_path: Path) -> None:
    made = make_ablation(tmp_path / "runs")
    runs = collect([tmp_path / "runs"])
    assert len(runs) == 8
    status = {r.path: r.status for r in runs}
    assert status[made["full_unfinished"].resolve()] == UNFINISHED
    assert status[made["full_nan"].resolve()] == FAILED
    ablation, _ = build_tables(runs)

    # Row 1 (interleaving) got base 100: OmniThings >1 = 100; paper 38.84.
    c = cell(ablation, "interleaving", "omnithings", ">1")
    assert (c.ours, c.n, c.paper) == (100.0, 1, 38.84)
    assert c.diff == pytest.approx(100.0 - 38.84)
    c = cell(ablation, "zero_context", "sunny", "MAE")  # base 400, sunny = dataset 2, MAE = metric 3
    assert (c.ours, c.paper) == (423.0, 1.12)
    # The full model: two seeds (500, 510) averaged, the unfinished and the NaN run left out.
    c = cell(ablation, "full", "omnithings", ">1")
    assert c.n == 2 and c.ours == pytest.approx(505.0) and c.paper == 35.61
    assert c.diff == pytest.approx(505.0 - 35.61)
    full = next(r for r in ablation.rows if r.key == "full")
    assert sorted(r.status for r in full.not_finished) == [FAILED, UNFINISHED]

    md = table_markdown(ablation)
    line = next(ln for ln in md.splitlines() if ln.startswith("| **full model** (ours)"))
    assert "505.00 (n=2)" in line and "2 (+2 not finished)" in line
    assert "| paper |  | 35.61 | 2.52 | 21.82 | 1.33 | 17.34 | 1.06 |" in md
    assert f"{505.0 - 35.61:+.2f}" in md
    tex = table_latex(ablation)
    assert "35.61 & 2.52 & 21.82 & 1.33 & 17.34 & 1.06" in tex and "\\textgreater{}1" in tex


def test_failed_and_unfinished_runs_say_why(tmp_path: Path) -> None:
    made = make_ablation(tmp_path / "runs")
    crashed = make_run(tmp_path / "runs", "ablation/8", "full", seed=4, epochs_done=0)
    (crashed / "train.log").write_text("Traceback (most recent call last):\n  ...\nRuntimeError: boom\n")
    runs = {r.path: r for r in collect([tmp_path / "runs"])}
    assert runs[crashed.resolve()].status == FAILED
    reason = runs[crashed.resolve()].reason
    assert "an error in train.log" in reason and "no checkpoint" in reason
    unfinished = runs[made["full_unfinished"].resolve()]
    assert "no metrics.json" in unfinished.reason and "last epoch checkpoint 3 of 30" in unfinished.reason
    assert "non-finite" in runs[made["full_nan"].resolve()].reason


def test_main_table_rows_from_c_and_stage(tmp_path: Path) -> None:
    make_main(tmp_path / "runs")
    _, main_table = build_tables(collect([tmp_path / "runs"]))
    # k = 3: C=32 finetune, base 4000; sunset = dataset 4, RMS = metric 4.
    c = cell(main_table, "C32-finetune", "sunset", "RMS")
    assert (c.ours, c.paper) == (4044.0, 1.61) and c.diff == pytest.approx(4044.0 - 1.61)
    c = cell(main_table, "C4-pretrain", "omnithings", ">1")
    assert (c.ours, c.paper) == (1000.0, 35.61)
    assert cell(main_table, "C8-pretrain", "omnithings", ">1").ours is None  # no run: paper only
    assert cell(main_table, "C8-pretrain", "omnithings", ">1").paper == 28.67
    row = next(r for r in main_table.rows if r.key == "C32-pretrain")
    assert row.runtime.ours == 0.5 and row.runtime.paper == 0.21 and row.runtime.machine == "Test CPU, 2 threads"
    md = table_markdown(main_table)
    assert "0.500 s (Test CPU, 2 threads)" in md and "0.21 s (NVIDIA GTX 1080 Ti)" in md
    assert "*Finetuned on OmniHouse and Sunny*" in md
    # Pretrain and finetune legitimately differ in train sets and epochs: no warning for those.
    assert not [w for w in main_table.warnings if "differ in config key" in w], main_table.warnings


def test_config_and_code_differences_are_reported(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    for i, variant in enumerate(VARIANT_MODELS):
        make_run(root, f"a/{i}", variant, metrics=metrics_for(1.0))
    make_run(root, "a/5", "full", metrics=metrics_for(1.0), seed=1, lr=1e-3, commit="b" * 40)
    ablation, _ = build_tables(collect([root]))
    text = "\n".join(ablation.warnings)
    assert "module.lr" in text and "0.0005" in text and "0.001" in text
    assert "different code versions" in text and "0.1.0@aaaaaaa" in text and "0.1.0@bbbbbbb" in text
    # What the variant implies and the bookkeeping keys are not differences.
    assert "volume_generator" not in text and "model.context" not in text and "seed" not in text
    assert "run_dir" not in text and "logger.wandb" not in text


def test_variant_inferred_from_the_model_settings() -> None:
    # The model parts as romni-train saves them; a built-in name only for an exact match.
    for variant, (generator, context) in VARIANT_MODELS.items():
        cfg = {"model": {"volume_generator": generator, "context": {"_target_": f"romnistereo.model.{context}",
                                                                    "_partial_": True}}}
        assert infer_variant(cfg) == variant
    cfg["model"]["context"]["hidden"] = 3
    assert infer_variant(cfg) == "custom"


def test_metrics_fall_back_to_wandb_summary(tmp_path: Path) -> None:
    wandb_run = make_run(tmp_path / "runs", "wandb_only", "interleaving")
    files = wandb_run / "wandb" / "offline-run-20250101_000000-abc" / "files"
    files.mkdir(parents=True)
    (files / "wandb-summary.json").write_text(json.dumps({"test/sunny/MAE": 0.5, "test/sunny/>1": 9.0}))
    runs = {r.path.name: r for r in collect([tmp_path / "runs"])}
    assert runs["wandb_only"].status == FINISHED and runs["wandb_only"].metrics_source == "wandb"
    assert runs["wandb_only"].metrics == {"sunny": {"MAE": 0.5, ">1": 9.0}}


def test_csv_test_values_when_metrics_json_is_missing(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "r", "full")
    rows = list(csv.reader((run / "csv" / "metrics.csv").open()))
    header = rows[0] + ["test/omnithings/>1", "test/omnithings/MAE"]
    with (run / "csv" / "metrics.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(r + ["", ""] for r in rows[1:])
        writer.writerow(["2", "10", "", "", "", "12.5", "0.75"])
    (record,) = collect([tmp_path / "runs"])
    assert record.status == FINISHED and record.metrics_source == "csv"
    assert record.metrics == {"omnithings": {">1": 12.5, "MAE": 0.75}}
    assert "read from the csv log" in record.reason
    assert record.curves["train/loss"][0] == (1.0, 10.0)


def test_wandb_transaction_log_is_read_offline(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    wandb = pytest.importorskip("wandb")
    run_dir = make_run(tmp_path / "runs", "r", "full", group="ablation")
    monkeypatch.setenv("WANDB_MODE", "offline")
    wb = wandb.init(dir=str(run_dir), project="romnistereo", group="ablation", job_type="pretrain",
                    tags=["ablation", "full", "C=4", "pretrain"], mode="offline")
    wb.log({"test/omnihouse/>1": 7.5, "test/omnihouse/MAE": 0.25})
    wb.finish()
    (record,) = collect([tmp_path / "runs"])
    assert record.wandb is not None
    assert (record.wandb.group, record.wandb.job_type) == ("ablation", "pretrain")
    assert record.wandb.tags == ["ablation", "full", "C=4", "pretrain"] and record.wandb.exit_code == 0
    assert record.metrics_source == "wandb" and record.metrics == {"omnihouse": {">1": 7.5, "MAE": 0.25}}


def test_only_run_folders_are_found(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "r", "full", metrics=metrics_for(0.0))
    (run / ".hydra").mkdir()
    (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"task_name": "x", "model": {}, "data": {}}))
    dataset = tmp_path / "runs" / "data" / "omnithings"
    dataset.mkdir(parents=True)
    (dataset / "config.yaml").write_text(yaml.safe_dump({"cameras": [], "dataset": {}}))
    assert find_run_dirs([tmp_path / "runs"]) == [run.resolve()]
    assert find_run_dirs([run]) == [run.resolve()]
    with pytest.raises(FileNotFoundError, match="no such run or sweep folder"):
        find_run_dirs([tmp_path / "nope"])


def test_run_folders_come_in_job_order(tmp_path: Path) -> None:
    # A multirun's job folders are numbered: job 10 comes after job 2, not between 1 and 2.
    sweep = tmp_path / "runs" / "multirun" / "2026-12-24_04-18-11"
    runs = [make_run(sweep, str(job), "full", metrics=metrics_for(0.0)) for job in (10, 2, 0, 1)]
    assert find_run_dirs([tmp_path / "runs"]) == [runs[i].resolve() for i in (2, 3, 1, 0)]


def test_report_files_and_overwrite_refusal(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    make_ablation(tmp_path / "runs")
    make_main(tmp_path / "runs")
    out = tmp_path / "report"
    assert main([str(tmp_path / "runs"), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"report.md", "ablation.md", "main_table.md", "ablation.tex",
                                                "main_table.tex", "index.html", "report.json", "runs.json"}
    printed = capsys.readouterr().out
    assert "12 runs (1 failed, 10 finished, 1 unfinished)" in printed
    page = (out / "index.html").read_text()
    assert 'data-row="full" data-kind="paper" data-col="omnithings/&gt;1">35.61<' in page
    assert "data:image/png;base64," in page and "<polyline" in page and "http://" not in page.replace(
        'xmlns="http://www.w3.org/2000/svg"', "")
    summary = json.loads((out / "runs.json").read_text())
    assert sorted(r["status"] for r in summary).count("finished") == 10

    before = (out / "report.md").read_text()
    assert main([str(tmp_path / "runs"), "--out", str(out)]) == 2
    assert "not empty; pass --overwrite" in capsys.readouterr().err
    with pytest.raises(ReportError, match="not empty"):
        build_report([tmp_path / "runs"], out)
    assert (out / "report.md").read_text() == before
    assert main([str(tmp_path / "runs"), "--out", str(out), "--overwrite"]) == 0


def test_no_runs_is_an_error(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match="no run folders"):
        build_report([tmp_path / "empty"], tmp_path / "out")


def test_console_script_is_declared() -> None:
    scripts = {ep.name: ep.value for ep in metadata.entry_points(group="console_scripts")}
    assert scripts.get("romni-report") == "romnistereo.report.cli:main"


def test_newest_vis_figure_per_dataset(tmp_path: Path) -> None:
    run = make_run(tmp_path / "runs", "r", "full", metrics=metrics_for(0.0), vis=True)
    assert collect_mod.newest_images(run) == {"omnithings": run / "vis" / "epoch001_omnithings.png"}
